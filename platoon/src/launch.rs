//! Running the nodes as separate processes in one DDS domain, as `ros2 launch` would, and
//! observing the run from a node of the launcher's own.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use futures::{FutureExt as _, StreamExt};
use node_runtime::log::LogLevel;
use node_runtime::stop::{Stop, StopSignals};
use node_runtime::{NodeArgs, ParamSet, RosNode, TopicKind};
use platoon_msgs::{Clock, DiagnosticArray, DiagnosticStatus, LearnerStatus, PlatoonCommand, PlatoonState, ResidualCorrection};
use platoon_plant::RECEIVED_STATE;
use ros2_client::Log;
use tokio::process::{Child, Command};

use crate::config::RunConfig;
use crate::controllers::Controller;
use crate::nodes::{BRIDGE_NODE, EMULATOR, RECORDER_NODE, SIM_NODE};
use crate::pipeline::RunRecord;
use node_runtime::peers::Participant;
use node_runtime::security::SecuredParticipants;

/// Where the node binaries are: next to this executable (cargo puts them together).
pub fn node_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot locate the platoon executable")?;
    let path = exe.parent().context("executable has no folder")?.join(name);
    if !path.exists() {
        bail!("node binary {} not found; build the workspace first (cargo build --release)", path.display());
    }
    Ok(path)
}

/// Starts a process that dies with the launcher: it gets SIGTERM when the launcher
/// ends, even by SIGKILL (the parent-death signal), and is killed if dropped. It runs in a
/// process group of its own, so that Ctrl-C at the terminal (or `timeout`, which signals
/// its whole group) reaches the launcher alone, which then stops the nodes in order.
fn spawn(name: &str, args: Vec<String>, stderr: Stdio, domain: u16) -> anyhow::Result<Child> {
    spawn_with(name, args, stderr, domain, false)
}

/// [`spawn`] for a DDS node of the run, which speaks the launcher link
/// ([`node_runtime::peers`]) on its standard input and output.
fn spawn_with(name: &str, args: Vec<String>, stderr: Stdio, domain: u16, linked: bool) -> anyhow::Result<Child> {
    let mut command = Command::new(node_binary(name)?);
    command.args(args).env("ROS_DOMAIN_ID", domain.to_string()).stdin(Stdio::null()).stderr(stderr).kill_on_drop(true).process_group(0);
    if linked {
        command.env(node_runtime::peers::LINK_ENV, "1").stdin(Stdio::piped()).stdout(Stdio::piped());
    }
    let launcher = nix::unistd::getpid();
    // SAFETY: the closure runs in the child between fork and exec and calls only prctl,
    // sigaction and getppid, all async-signal-safe.
    unsafe {
        command.pre_exec(move || {
            use nix::sys::signal::{signal, SigHandler, Signal};
            // A launcher started in the background of a script ignores SIGINT, and an ignored
            // signal stays ignored across exec: the nodes must stop on it all the same.
            signal(Signal::SIGINT, SigHandler::SigDfl)?;
            nix::sys::prctl::set_pdeathsig(Signal::SIGTERM)?;
            // The launcher may have died before the signal was armed.
            if nix::unistd::getppid() != launcher {
                return Err(std::io::Error::other("the launcher is gone"));
            }
            Ok(())
        });
    }
    command.spawn().with_context(|| format!("cannot start {name}"))
}

/// How long a node has to announce its participant [s].
const JOIN_TIMEOUT_S: u64 = 30;

/// A node of the run, started: its process, the participant it announced, and the link's
/// end that hands it the run's participants.
struct Joined {
    child: Child,
    participant: Participant,
    link: tokio::process::ChildStdin,
}

/// Starts node `name` of the run; the future it gives waits for the node's participant. A
/// node that exits first (a bad parameter, a bag that exists) fails the run with its status;
/// its reason is on its standard error.
fn join(name: &str, args: Vec<String>, domain: u16) -> anyhow::Result<impl std::future::Future<Output = anyhow::Result<Joined>>> {
    use tokio::io::AsyncBufReadExt as _;
    let mut child = spawn_with(name, args, Stdio::inherit(), domain, true)?;
    let link = child.stdin.take().context("the node's standard input")?;
    let mut lines = tokio::io::BufReader::new(child.stdout.take().context("the node's standard output")?).lines();
    let name = name.to_owned();
    Ok(async move {
        let participant = tokio::select! {
            line = lines.next_line() => match line? {
                Some(line) => node_runtime::peers::parse_hello(&line)
                    .with_context(|| format!("{name} said `{}` where it names its DDS participant", param_schema::shown(&line)))?,
                None => bail!("{name} exited before it joined the run ({}); see its messages above", child.wait().await?),
            },
            _ = tokio::time::sleep(Duration::from_secs(JOIN_TIMEOUT_S)) => bail!("{name} did not name its DDS participant within {JOIN_TIMEOUT_S} s"),
        };
        // Whatever else it prints goes where its standard output would have gone.
        tokio::spawn(async move {
            while let Ok(Some(line)) = lines.next_line().await {
                println!("{line}");
            }
        });
        Ok(Joined { child, participant, link })
    })
}

/// How often the launcher starts a controller again that exited during a run, as `respawn`
/// in a ROS 2 launch file: a node whose DDS ended (see [`node_runtime::dds_health`]) exits,
/// and its successor joins the run under a new participant.
const RESPAWNS: u32 = 3;

/// Hands each node of `links` the run's participants: theirs and the launcher's, which
/// takes messages from those alone too. A node that cannot be reached has exited, which
/// the launcher sees by its exit.
async fn hand_over(launcher: &RosNode, links: &mut [(Participant, tokio::process::ChildStdin)]) {
    use tokio::io::AsyncWriteExt as _;
    let run: Vec<Participant> = std::iter::once(launcher.participant()).chain(links.iter().map(|(p, _)| *p)).collect();
    let line = format!("{}\n", node_runtime::peers::peers_line(&run));
    for (_, link) in links {
        if link.write_all(line.as_bytes()).await.is_ok() {
            link.flush().await.ok();
        }
    }
    launcher.peers().set(run);
}

/// How long the plant's first step waits for the launcher and the recorder [s]: under DDS
/// Security handshakes or keys that never come are the usual cause, and another start the
/// cure.
fn first_step_s() -> f64 {
    if node_runtime::security::enabled() {
        // RustDDS 0.15.1 completes a participant's pending handshakes about one a second
        // (RELIABILITY.md, "Handshakes that stall"): the plant, started last, takes 3-5 s
        // with four peers. It resends an unanswered handshake message 10 times, once a
        // second, and then gives up: a start not cleared by then will not be.
        12.0
    } else {
        30.0
    }
}

/// What of the first step the launcher and the recorder still lack, and whether the plant
/// was told to go on. A subscriber may match a writer before it has the writer's keys
/// (DDS Security): it then takes none of its messages until they come, and of those sent
/// before only what the writer still holds (the last 10). So the plant holds its first
/// step until both have that step's message on each topic of the pipeline (see
/// [`node_runtime::peers::Peers::cleared`]).
struct FirstStep {
    /// Topics (relative) the launcher has no message of yet.
    launcher: Vec<&'static str>,
    /// Topics (resolved) the recorder has no message of yet.
    recorder: Vec<String>,
    said: bool,
    /// When the plant was started.
    since: Instant,
}

impl FirstStep {
    fn new(namespace: &str, learns: bool, recording: bool) -> Self {
        let mut launcher = vec!["platoon/state", "platoon/physics_command"];
        if learns {
            launcher.push("platoon/residual");
        }
        let resolved = |t: &str| format!("{}/{t}", namespace.trim_end_matches('/'));
        let recorder = if recording { launcher.iter().map(|t| resolved(t)).chain([resolved("platoon/reference")]).collect() } else { Vec::new() };
        Self { launcher, recorder, said: false, since: Instant::now() }
    }

    /// The launcher has a message of `topic`.
    fn taken(&mut self, topic: &str) {
        self.launcher.retain(|t| *t != topic);
    }

    /// What the recorder says it has written, from its status.
    fn recorded(&mut self, status: &DiagnosticStatus) {
        self.recorder.retain(|t| !status.values.iter().any(|kv| kv.key == *t && !kv.value.starts_with("0 ")));
    }

    /// Why the first step cannot go on.
    fn lacking(&self) -> String {
        let mut what: Vec<String> = self.launcher.iter().map(|t| format!("the launcher has no message of {t}")).collect();
        what.extend(self.recorder.iter().map(|t| format!("{RECORDER_NODE} has no message of {t}")));
        let cause = if node_runtime::security::enabled() { " (a subscriber that never got the writer's keys: RustDDS's key exchange)" } else { "" };
        format!("the first step held for {} s: {}{cause}", first_step_s(), what.join(", "))
    }

    /// Tells the plant to go on once neither lacks anything.
    async fn go(&mut self, links: &mut [(Participant, tokio::process::ChildStdin)], plant: Participant) {
        use tokio::io::AsyncWriteExt as _;
        if self.said || !self.launcher.is_empty() || !self.recorder.is_empty() {
            return;
        }
        self.said = true;
        if node_runtime::security::enabled() {
            // The time the run's handshakes and key exchanges took: what a held start waits out.
            log(LogLevel::Info, &format!("the first step reached every observer {:.2} s after the plant started", self.since.elapsed().as_secs_f64()));
        }
        if let Some((_, link)) = links.iter_mut().find(|(p, _)| *p == plant) {
            // A plant that cannot be reached has exited, which the launcher sees by its exit.
            if link.write_all(format!("{}\n", node_runtime::peers::GO).as_bytes()).await.is_ok() {
                link.flush().await.ok();
            }
        }
    }
}

/// How many steps `steps` names: a step's message sent again (a held first step, a
/// lockstep resend) counts once.
fn distinct_steps(steps: impl Iterator<Item = u64>) -> usize {
    steps.collect::<std::collections::BTreeSet<u64>>().len()
}

/// What the bag lacks of what the launcher took (steps with a message, per topic): a
/// recording that lost messages is incomplete, not a bag of the run.
fn missing_from_bag(recorded: &std::collections::BTreeMap<String, u64>, namespace: &str, taken: &[(&str, usize)]) -> Option<String> {
    let lacking: Vec<String> = taken
        .iter()
        .map(|(topic, n)| (format!("{}/{topic}", namespace.trim_end_matches('/')), *n as u64))
        .filter_map(|(topic, n)| {
            let have = recorded.get(&topic).copied().unwrap_or(0);
            (have < n).then(|| format!("{topic}: {have} of {n}"))
        })
        .collect();
    (!lacking.is_empty()).then(|| format!("the bag lacks messages the run sent ({})", lacking.join(", ")))
}

/// How long a node has after SIGINT before it is killed [s].
const STOP_GRACE_S: u64 = 5;

/// Where standard error is a terminal, a line every [`Progress::PERIOD_S`] saying how far
/// a run is; the nodes' own lines pass between them, so a bar redrawn in place would break.
struct Progress {
    steps: u64,
    started: Instant,
    last: Instant,
    on_terminal: bool,
}

impl Progress {
    const PERIOD_S: f64 = 10.0;

    fn new(steps: u64) -> Self {
        use std::io::IsTerminal as _;
        let now = std::time::Instant::now();
        Self { steps, started: now, last: now, on_terminal: std::io::stderr().is_terminal() }
    }

    /// `done` states of the run have come.
    fn step(&mut self, done: u64) {
        if !self.on_terminal || self.last.elapsed().as_secs_f64() < Self::PERIOD_S || done == 0 {
            return;
        }
        self.last = std::time::Instant::now();
        let elapsed = self.started.elapsed().as_secs_f64();
        let left = elapsed * (self.steps.saturating_sub(done)) as f64 / done as f64;
        log(
            LogLevel::Info,
            &format!("step {done} of {} ({:.0}%), {elapsed:.0} s so far, about {left:.0} s left", self.steps, 100.0 * done as f64 / self.steps.max(1) as f64),
        );
    }
}

/// A line of the launcher's own, in the ROS 2 console format under the name `launch`, as
/// `ros2 launch` logs.
fn log(level: LogLevel, message: &str) {
    node_runtime::log::console(level, "launch", message);
}

/// Stops node processes as Ctrl-C stops ROS 2 nodes: SIGINT to each, then SIGKILL to those
/// still running after [`STOP_GRACE_S`].
async fn stop_nodes(children: &mut [(&'static str, &mut Child)]) {
    for (_, child) in children.iter() {
        if let Some(pid) = child.id() {
            nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGINT).ok();
        }
    }
    let deadline = tokio::time::Instant::now() + Duration::from_secs(STOP_GRACE_S);
    for (name, child) in children.iter_mut() {
        if tokio::time::timeout_at(deadline, child.wait()).await.is_err() {
            log(LogLevel::Warn, &format!("{name} did not stop within {STOP_GRACE_S} s of SIGINT: killed"));
            child.start_kill().ok();
            child.wait().await.ok();
        }
    }
}

/// An emulator the launcher started.
struct EmulatorProcess {
    child: Child,
    /// Where its robots listen, in robot order.
    addresses: Vec<String>,
    /// Each robot's key file, in robot order.
    key_files: Vec<String>,
    /// The run's throw-away keys, deleted with it.
    _keys: tempfile::TempDir,
}

/// Starts `zumo_emulator` with `file` and waits until each of its robots listens, passing
/// its messages on. Every robot speaks the authenticated link: one without a `key_file`
/// gets a throw-away key for this run. An emulator that exits first (a port in use, a bad
/// file) fails the run with its reason.
async fn start_emulator(file: &Path, domain: u16) -> anyhow::Result<EmulatorProcess> {
    use tokio::io::AsyncBufReadExt as _;
    let mut config = platoon_plant::robots::emulator::EmulatorConfig::load(file)?;
    let robots = config.robots.len();
    // Only this user can read it (0700), as each key in it (0600).
    let keys = tempfile::Builder::new().prefix("platoon-robot-keys-").tempdir().context("cannot make the run's robot keys")?;
    for robot in config.robots.iter_mut().filter(|r| r.key_file.is_none()) {
        let key = keys.path().join(format!("robot{}.key", robot.id));
        platoon_plant::robots::link::LinkKey::create(&key)?;
        robot.key_file = Some(key);
    }
    let key_files = config.robots.iter().filter_map(|r| r.key_file.as_ref()).map(|k| k.display().to_string()).collect();
    let keyed = keys.path().join("emulator.yaml");
    std::fs::write(&keyed, serde_yaml_ng::to_string(&config)?).with_context(|| format!("cannot write {}", keyed.display()))?;
    let mut child = spawn(EMULATOR, vec![keyed.display().to_string()], Stdio::piped(), domain)?;
    let mut lines = tokio::io::BufReader::new(child.stderr.take().context("the emulator's stderr")?).lines();
    // What it says besides its own log lines: anyhow's error and causes, when it fails.
    let (mut addresses, mut error, mut backtrace) = (Vec::new(), Vec::new(), false);
    let deadline = tokio::time::sleep(Duration::from_secs(30));
    tokio::pin!(deadline);
    while addresses.len() < robots {
        tokio::select! {
            line = lines.next_line() => match line? {
                Some(line) => {
                    eprintln!("{line}");
                    if let Some(address) = line.split(" listening on ").nth(1) {
                        addresses.push(address.trim().to_owned());
                    }
                    let text = line.trim().trim_start_matches("Error:").trim();
                    backtrace |= text == "Stack backtrace:";
                    if !backtrace && !line.starts_with('[') && !text.is_empty() && text != "Caused by:" {
                        error.push(text.to_owned());
                    }
                }
                None => {
                    let status = child.wait().await?;
                    bail!("{EMULATOR} {} exited before its robots listened ({status}): {}", file.display(), error.join(": "));
                }
            },
            _ = &mut deadline => bail!("{EMULATOR} {}: {} of {robots} robots listening after 30 s", file.display(), addresses.len()),
        }
    }
    // Its later messages (connections, counters) go on to this terminal.
    tokio::spawn(async move {
        while let Ok(Some(line)) = lines.next_line().await {
            eprintln!("{line}");
        }
    });
    Ok(EmulatorProcess { child, addresses, key_files, _keys: keys })
}

/// The topics a plant and its controllers publish, relative to the run's namespace: a
/// publisher of one of them already in the domain belongs to another run.
const RUN_TOPICS: [&str; 4] = ["platoon/state", "platoon/reference", "platoon/physics_command", "platoon/residual"];

/// How long the launcher listens for such publishers before it starts its nodes [ms]: five
/// times what discovering one takes here (about 200 ms from the launcher's start).
const FOREIGN_WINDOW_MS: u64 = 1000;

/// The name of the claim a run holds on (domain, namespace) for its lifetime, so that runs
/// on this machine never share both: an abstract unix socket, which the kernel keeps per
/// network namespace (runs in different ones cannot reach each other over loopback) and
/// frees when the launcher ends, however. Unlike a lock file it depends on no temporary
/// folder and cannot be redirected by a link.
fn claim_name(domain: u16, namespace: &str) -> String {
    format!("platoon-run domain={domain} namespace={namespace}")
}

/// Claims (domain, namespace): the socket is held while it lives; `None` where another run
/// holds it.
fn claim(domain: u16, namespace: &str) -> anyhow::Result<Option<std::os::unix::net::UnixListener>> {
    use std::os::linux::net::SocketAddrExt as _;
    let name = claim_name(domain, namespace);
    let address = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).with_context(|| format!("the run's claim `{name}`"))?;
    match std::os::unix::net::UnixListener::bind_addr(&address) {
        Ok(listener) => Ok(Some(listener)),
        Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => Ok(None),
        Err(e) => Err(e).with_context(|| format!("cannot claim `{name}`")),
    }
}

/// The publishers of [`RUN_TOPICS`] in `namespace` that `node` discovers within
/// [`FOREIGN_WINDOW_MS`], as "topic (N)"; empty when there are none.
async fn foreign_publishers(node: &RosNode, namespace: &str) -> Vec<String> {
    let prefix = namespace.trim_end_matches('/');
    let deadline = tokio::time::Instant::now() + Duration::from_millis(FOREIGN_WINDOW_MS);
    loop {
        let found: Vec<String> = RUN_TOPICS
            .iter()
            .map(|t| format!("{prefix}/{t}"))
            .filter_map(|t| match node.node.publisher_count(&t) {
                0 => None,
                n => Some(format!("{t} ({n})")),
            })
            .collect();
        if !found.is_empty() || tokio::time::Instant::now() >= deadline {
            return found;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The domain of a run and the launcher's node in it. With `ROS_DOMAIN_ID` set, that domain,
/// or an error if another run (of this machine, or any publisher of the run's topics) is in
/// it under `namespace`; unset, the first domain from 0 on that has none. Under DDS
/// Security a domain with other secured participants is left too where the domain is the
/// launcher's choice, and taken with a warning where it is set ([`SecuredParticipants`]).
async fn claim_domain(args: &NodeArgs, namespace: &str) -> anyhow::Result<(RosNode, u16, std::os::unix::net::UnixListener)> {
    let explicit = std::env::var("ROS_DOMAIN_ID").is_ok_and(|v| !v.trim().is_empty());
    let first = node_runtime::node::domain_id()?;
    let last = if explicit { first } else { 232 };
    for domain in first..=last {
        let lock = match claim(domain, namespace)? {
            Some(lock) => lock,
            None if explicit => {
                bail!("ROS_DOMAIN_ID={domain}: another platoon run of this machine is in namespace {namespace}; give another --namespace, or leave ROS_DOMAIN_ID unset to take a free domain")
            }
            None => continue,
        };
        let node = RosNode::start(NodeArgs { domain: Some(domain), ..args.clone() }, ParamSet::default(), &())?;
        let mut secured = if node_runtime::security::enabled() {
            Some(SecuredParticipants::watch(domain, node_runtime::node::dds_interfaces(&ParamSet::default())?)?)
        } else {
            None
        };
        let foreign = foreign_publishers(&node, namespace).await;
        if foreign.is_empty() {
            // Before any node of the run starts, every other secured participant is a stranger.
            let launcher = Participant::of_guid(rustdds::RTPSEntity::guid(&node.context.domain_participant()));
            let strangers = secured.as_mut().map(|s| s.found(&[launcher])).unwrap_or_default();
            if strangers.is_empty() {
                return Ok((node, domain, lock));
            }
            let what = format!(
                "{} participant(s) with DDS Security outside this run ({}): where a handshake with one cannot complete (an identity of another CA), RustDDS 0.15.1 can stall the run's own (RELIABILITY.md, \"Handshakes that stall\")",
                strangers.len(),
                strangers.iter().map(Participant::to_string).collect::<Vec<_>>().join(", ")
            );
            if explicit {
                log(LogLevel::Warn, &format!("ROS_DOMAIN_ID={domain}: {what}; the start may be held and made again: leave ROS_DOMAIN_ID unset to take a domain without them, or give --isolate-network"));
                return Ok((node, domain, lock));
            }
            log(LogLevel::Info, &format!("domain {domain} has {what}: trying the next domain"));
            continue;
        }
        if explicit {
            bail!(
                "ROS_DOMAIN_ID={domain}: namespace {namespace} already has publishers of {}: another run, or nodes started by hand; give another --namespace, or leave ROS_DOMAIN_ID unset to take a free domain",
                foreign.join(", ")
            );
        }
        log(LogLevel::Info, &format!("domain {domain} has publishers of {}: trying the next domain", foreign.join(", ")));
    }
    let secured = if node_runtime::security::enabled() { " and of other participants with DDS Security" } else { "" };
    bail!("no DDS domain in {first}..={last} is free of other platoon runs in namespace {namespace}{secured}")
}

/// Moves this process into a network namespace of its own whose only interface is
/// loopback, brought up: a user namespace first where the process lacks the privilege.
/// Call it before any thread starts, so that every thread and child is in it.
pub fn isolate_network() -> anyhow::Result<()> {
    use nix::sched::{unshare, CloneFlags};
    let (uid, gid) = (nix::unistd::getuid(), nix::unistd::getgid());
    if unshare(CloneFlags::CLONE_NEWNET).is_err() {
        unshare(CloneFlags::CLONE_NEWUSER | CloneFlags::CLONE_NEWNET)
            .context("--isolate-network: this system allows neither network nor user namespaces here")?;
        // The same user inside, with the namespace's capabilities (to bring loopback up).
        std::fs::write("/proc/self/setgroups", "deny").context("--isolate-network: /proc/self/setgroups")?;
        std::fs::write("/proc/self/uid_map", format!("{uid} {uid} 1")).context("--isolate-network: /proc/self/uid_map")?;
        std::fs::write("/proc/self/gid_map", format!("{gid} {gid} 1")).context("--isolate-network: /proc/self/gid_map")?;
    }
    loopback_up().context("--isolate-network: cannot bring loopback up")
}

/// `ip link set lo up` as two ioctls: no crate of the registries does only this.
fn loopback_up() -> std::io::Result<()> {
    // SAFETY: a plain datagram socket and an ifreq naming "lo", as netdevice(7) documents.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_DGRAM | libc::SOCK_CLOEXEC, 0);
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let mut req: libc::ifreq = std::mem::zeroed();
        for (dst, src) in req.ifr_name.iter_mut().zip(b"lo") {
            *dst = *src as libc::c_char;
        }
        let mut result = libc::ioctl(fd, libc::SIOCGIFFLAGS, &mut req);
        if result == 0 {
            req.ifr_ifru.ifru_flags |= (libc::IFF_UP | libc::IFF_RUNNING) as libc::c_short;
            result = libc::ioctl(fd, libc::SIOCSIFFLAGS, &req);
        }
        let error = std::io::Error::last_os_error();
        libc::close(fd);
        if result < 0 {
            return Err(error);
        }
    }
    Ok(())
}

/// Whether the launcher takes a message of `topic` that `info` describes: from a
/// participant of the run. What it refuses is counted in `foreign`, and warned of once per
/// topic.
fn ours(node: &RosNode, info: &ros2_client::MessageInfo, topic: &str, foreign: &mut std::collections::BTreeMap<String, u64>) -> bool {
    let writer = Participant::of_gid(&info.publisher_gid());
    if node.peers().admits(writer) != Some(false) {
        return true;
    }
    let count = foreign.entry(topic.to_owned()).or_default();
    if *count == 0 {
        log(LogLevel::Warn, &format!("{topic}: refused the messages of participant {writer}, which is not part of this run: they count nowhere"));
    }
    *count += 1;
    false
}

/// What the launcher saw besides the run record.
#[derive(Debug, Clone, Default)]
pub struct Observations {
    /// The simulator's last `/diagnostics` status (its counters).
    pub sim_status: Option<DiagnosticStatus>,
    /// `/clock` messages received [ns of sim time], in arrival order.
    pub clock_ns: Vec<i64>,
    /// `/rosout` records of the nodes: stamp [ns], logger name, message.
    pub rosout: Vec<(i64, String, String)>,
    /// Messages written per topic, when recording.
    pub recorded: Option<std::collections::BTreeMap<String, u64>>,
    /// Why the recording is incomplete, when it is (the run itself went on).
    pub recording_error: Option<String>,
    /// Memory of each node process at the first state and at the last.
    pub memory: Vec<NodeMemory>,
    /// The signal that stopped the run before its end: the record is partial.
    pub stopped_by: Option<Stop>,
    /// Messages on the run's topics from participants outside it, refused, per topic.
    pub foreign: std::collections::BTreeMap<String, u64>,
}

/// A node process's memory over a run, from `/proc/PID/status` [KiB].
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct NodeMemory {
    pub node: String,
    /// Resident set at the first state.
    pub start_rss_kib: u64,
    /// Resident set at the state halfway through the run.
    pub middle_rss_kib: u64,
    /// Resident set at the last state.
    pub end_rss_kib: u64,
    /// Peak resident set up to the first state.
    pub start_peak_rss_kib: u64,
    /// Peak resident set up to the last state.
    pub end_peak_rss_kib: u64,
}

/// (VmRSS, VmHWM) of a process [KiB], where /proc has them.
fn rss_kib(pid: Option<u32>) -> Option<(u64, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{}/status", pid?)).ok()?;
    let field = |name: &str| text.lines().find_map(|l| l.strip_prefix(name)?.trim().strip_suffix("kB")?.trim().parse().ok());
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// Waits for `platoon_recorder` to show it is running (its first `/diagnostics`) or to
/// fail; a recorder that cannot start stops the run before anything else starts.
async fn wait_for_recorder(
    recorder: &mut Child,
    diagnostics: &mut (impl futures::Stream<Item = ros2_client::ReadResult<(DiagnosticArray, ros2_client::MessageInfo)>> + Unpin),
    name: &str,
) -> anyhow::Result<()> {
    let deadline = tokio::time::sleep(Duration::from_secs(30));
    tokio::pin!(deadline);
    loop {
        tokio::select! {
            Some(Ok((d, _))) = diagnostics.next() => if d.status.iter().any(|s| s.name == name) { return Ok(()) },
            status = recorder.wait() => bail!("{RECORDER_NODE} could not start ({})", status?),
            // Under DDS Security its status may never come (see [`FirstStep`]).
            _ = &mut deadline => return Err(if node_runtime::security::enabled() {
                StartHeld(format!("{RECORDER_NODE}'s status did not come within 30 s")).into()
            } else {
                anyhow::anyhow!("{RECORDER_NODE} did not start within 30 s")
            }),
        }
    }
}

/// Ends a recording (SIGINT, as Ctrl-C ends `ros2 bag record`) and returns the messages
/// written per topic, or why the recording is incomplete.
async fn stop_recorder(mut recorder: Child, path: &Path) -> Result<std::collections::BTreeMap<String, u64>, String> {
    if let Some(pid) = recorder.id() {
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGINT).ok();
    }
    match tokio::time::timeout(Duration::from_secs(30), recorder.wait()).await {
        Ok(Ok(status)) if status.success() => {}
        Ok(Ok(status)) => return Err(format!("{RECORDER_NODE} failed ({status}); see its messages above")),
        Ok(Err(e)) => return Err(e.to_string()),
        Err(_) => return Err(format!("{RECORDER_NODE} did not finish within 30 s of SIGINT")),
    }
    let info = platoon_bag::info(path).map_err(|e| e.to_string())?;
    Ok(info.topics.into_iter().map(|t| (t.topic, t.count)).collect())
}

/// What produces the platoon state.
#[derive(Debug, Clone, PartialEq)]
pub enum Plant {
    /// `sim_node`, in simulation time.
    Sim,
    /// `robot_bridge_node` and the robots at its addresses, in real time; with an emulator
    /// configuration, `zumo_emulator` serves them.
    Robots { emulator: Option<PathBuf> },
}

impl Plant {
    /// The plant's node.
    fn node(&self) -> &'static str {
        match self {
            Plant::Sim => SIM_NODE,
            Plant::Robots { .. } => BRIDGE_NODE,
        }
    }
}

/// The bag a run is recorded to.
#[derive(Debug, Clone)]
pub struct Recording {
    pub path: PathBuf,
    /// Replace a bag that exists; by default the recorder refuses it.
    pub overwrite: bool,
    /// What the run is, for the bag's metadata ([`platoon_bag::RUN_METADATA`]).
    pub title: String,
}

/// How often a run is started before a held start ([`StartHeld`]) ends it.
pub const START_ATTEMPTS: u32 = 5;

/// A run that could not take its first step: a subscriber of the run lacks a message of it
/// (under DDS Security: it has not got the writer's keys). Nothing has stepped yet, so the
/// run starts again.
#[derive(Debug)]
pub struct StartHeld(String);

impl std::fmt::Display for StartHeld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for StartHeld {}

/// Runs the configured scenario over DDS and returns what the launcher saw. All nodes,
/// the launcher's own included, run in `namespace`.
/// The nodes of `controller` run beside the plant; with the residual learner among them the
/// plant applies its residual.
/// With `recording`, `platoon_recorder` runs too and writes every topic to that MCAP bag; a
/// recording that fails midway is reported in [`Observations::recording_error`].
/// The plant also waits for `external_subscribers` subscribers of the state from outside.
/// A start the plant's first step was held in ends in [`StartHeld`]: start it again.
pub async fn run_dds(
    config: &RunConfig,
    plant: &Plant,
    steps: u64,
    namespace: &str,
    controller: &Controller,
    recording: Option<&Recording>,
    external_subscribers: u32,
) -> anyhow::Result<(RunRecord, Observations)> {
    // From the start, so that a signal during start-up is not lost.
    let mut stop = StopSignals::new()?;
    let ns_remap = format!("__ns:={namespace}");
    let argv: Vec<String> = ["platoon", "--ros-args", "-r", "__node:=platoon_launcher", "-r", &ns_remap].map(String::from).into();
    let (mut node, domain, _domain_lock) = claim_domain(&NodeArgs::parse("platoon_launcher", &argv)?, namespace).await?;
    log(LogLevel::Info, &format!("DDS domain {domain}, namespace {namespace} (ROS_DOMAIN_ID={domain} to join the run)"));
    // The run's record is what these see: every message, however busy the launcher is.
    let states = node.observer::<PlatoonState>("platoon/state", TopicKind::Data)?;
    let commands = node.observer::<PlatoonCommand>("platoon/physics_command", TopicKind::Data)?;
    let diagnostics = node.observer::<DiagnosticArray>("/diagnostics", TopicKind::Diagnostics)?;
    // Under DDS Security the spinner's `/clock` reader must stay the participant's only one
    // (a second never gets its keys, and the clock's writer then reaches no one: RustDDS
    // 0.15.1, RELIABILITY.md), so a secured run's `clock_ns` stays empty.
    let clock = if node_runtime::security::enabled() { None } else { Some(node.observer::<Clock>("/clock", TopicKind::Clock)?) };
    let residuals = node.observer::<ResidualCorrection>("platoon/residual", TopicKind::Data)?;
    let statuses = node.observer::<LearnerStatus>("platoon/learner_status", TopicKind::Latched)?;
    let rosout = node.node.create_subscription::<Log>(&node.context.get_rosout_topic(), None)?;

    // Over delaying state links the controllers act on the state as it reaches them.
    let received = *plant == Plant::Sim && !config.resolve()?.sim.sim.channel.state_is_ideal();
    let node_args = |name: &str, cfg: &RunConfig| {
        let mut args = cfg.node_args(name);
        args.extend(["-r".to_owned(), ns_remap.clone()]);
        if received && controller.nodes.contains(&name) {
            args.extend(["-r".to_owned(), format!("platoon/state:={RECEIVED_STATE}")]);
        }
        args
    };
    // The streams from the start: the plant may step while the launcher still waits for the
    // recorder, and a stream made later does not yield what came before it.
    let mut diag_stream = std::pin::pin!(diagnostics.async_stream());
    let mut state_stream = std::pin::pin!(states.async_stream());
    let mut command_stream = std::pin::pin!(commands.async_stream());
    let mut clock_stream = std::pin::pin!(match &clock {
        Some(c) => c.async_stream().left_stream(),
        None => futures::stream::pending().right_stream(),
    });
    let mut rosout_stream = std::pin::pin!(rosout.async_stream());
    let mut residual_stream = std::pin::pin!(residuals.async_stream());
    let mut status_stream = std::pin::pin!(statuses.async_stream());
    let recorder_name = format!("{}/{RECORDER_NODE}", namespace.trim_end_matches('/'));
    // Every DDS node of the run names its participant; once all have, each is handed the
    // list, and from then on takes messages from those alone (the launcher too).
    let mut links = Vec::new();
    let mut joined = |j: Joined| {
        links.push((j.participant, j.link));
        (j.child, j.participant)
    };
    let mut recorder = match recording {
        Some(Recording { path, overwrite, title }) => {
            let mut args = node_args(RECORDER_NODE, config);
            // The simulator is the clock: log times are simulation times.
            let sim_time = *plant == Plant::Sim;
            // The run's own topics and the global ones: a platoon under another namespace in
            // the same domain is another run.
            let own = format!("^({}/platoon/.*|/clock|/diagnostics|/rosout|/parameter_events)$", namespace.trim_end_matches('/'));
            args.extend([
                "-p".to_owned(),
                format!("output:={}", serde_json::to_string(&path.display().to_string())?),
                "-p".to_owned(),
                format!("use_sim_time:={sim_time}"),
                "-p".to_owned(),
                format!("topic_regex:={}", serde_json::to_string(&own)?),
                "-p".to_owned(),
                format!("overwrite:={overwrite}"),
                "-p".to_owned(),
                format!("title:={}", serde_json::to_string(title)?),
                // Best effort, so that a recorder killed or stalled cannot hold the run's
                // writers back: the first step waits until it has that step's messages
                // ([`FirstStep`]; under DDS Security it loses what comes before it has the
                // writer's keys, and the plant sends the held step again), it counts the
                // gaps after, and the bag is checked against what this launcher took.
                "-p".to_owned(),
                "reliability:=best_effort".to_owned(),
            ]);
            Some(joined(join(RECORDER_NODE, args, domain)?.await?).0)
        }
        None => None,
    };
    let mut controllers = Vec::new();
    for &name in controller.nodes {
        controllers.push((name, joined(join(name, node_args(name, config), domain)?.await?)));
    }
    let plant_node = plant.node();
    let mut sim_config = config.clone();
    let mut emulator = match plant {
        Plant::Robots { emulator: Some(file) } => {
            let emulator = start_emulator(file, domain).await?;
            // The bridge connects where this emulator listens, with its robots' keys.
            sim_config.set(plant_node, "robot_addresses", &serde_json::to_string(&emulator.addresses)?);
            sim_config.set(plant_node, "link.key_files", &serde_json::to_string(&emulator.key_files)?);
            sim_config.set(plant_node, "link.allow_version_1", "false");
            Some(emulator)
        }
        _ => None,
    };
    // The plant starts once the controllers and this launcher subscribe to the state.
    let subscribers = 1 + controllers.len() as u32 + u32::from(recorder.is_some()) + external_subscribers;
    sim_config.set(plant_node, "timing.wait_for_subscribers", &subscribers.to_string());
    if controller.learns() {
        sim_config.set(plant_node, "residual.enabled", "true");
    }
    // The plant last, once the others run: it steps as soon as their readers match its
    // writer, and a reader that matched it only later would miss the first states (started
    // at once with the others, the launcher missed every state of a 40-step run).
    let (mut sim, sim_participant) = joined(join(plant_node, node_args(plant_node, &sim_config), domain)?.await?);
    hand_over(&node, &mut links).await;
    let mut first_step = FirstStep::new(namespace, controller.learns(), recorder.is_some());
    let mut respawns = 0;
    if let Some(child) = recorder.as_mut() {
        wait_for_recorder(child, &mut diag_stream, &recorder_name).await?;
    }
    let sim_name = format!("{}/{plant_node}", namespace.trim_end_matches('/'));

    let (mut state_msgs, mut retrains) = (Vec::new(), Vec::new());
    let mut progress = Progress::new(steps);
    let mut seen = Observations::default();
    let mut residual_msgs = Vec::new();
    let mut solutions = Vec::new();
    let mut sim_exit = None;
    // Until the simulator exits, then a short drain of messages still in flight.
    let drain = tokio::time::sleep(Duration::from_secs(3600));
    tokio::pin!(drain);
    let first_step_due = tokio::time::sleep(Duration::from_secs_f64(first_step_s()));
    tokio::pin!(first_step_due);
    loop {
        tokio::select! {
            _ = &mut first_step_due, if !first_step.said => return Err(StartHeld(first_step.lacking()).into()),
            Some(Ok((s, info))) = state_stream.next() => {
                if !ours(&node, &info, "platoon/state", &mut seen.foreign) {
                    continue;
                }
                if s.step == 0 || s.step == steps / 2 || s.step + 1 == steps {
                    let children = std::iter::once((plant_node, &sim))
                        .chain(controllers.iter().map(|(name, (c, _))| (*name, c)))
                        .chain(recorder.as_ref().map(|r| (RECORDER_NODE, r)));
                    for (name, child) in children {
                        let Some((rss, peak)) = rss_kib(child.id()) else { continue };
                        let m = match seen.memory.iter_mut().position(|m| m.node == name) {
                            Some(i) => &mut seen.memory[i],
                            None => {
                                seen.memory.push(NodeMemory { node: name.to_owned(), start_rss_kib: rss, start_peak_rss_kib: peak, ..Default::default() });
                                seen.memory.last_mut().expect("just pushed")
                            }
                        };
                        if s.step == steps / 2 {
                            m.middle_rss_kib = rss;
                        }
                        (m.end_rss_kib, m.end_peak_rss_kib) = (rss, peak);
                    }
                }
                first_step.taken("platoon/state");
                first_step.go(&mut links, sim_participant).await;
                state_msgs.push(s);
                progress.step(state_msgs.len() as u64);
            }
            Some(Ok((c, info))) = command_stream.next() => {
                if ours(&node, &info, "platoon/physics_command", &mut seen.foreign) {
                    solutions.push(c);
                    first_step.taken("platoon/physics_command");
                    first_step.go(&mut links, sim_participant).await;
                }
            }
            Some(Ok((d, info))) = diag_stream.next() => {
                if !ours(&node, &info, "/diagnostics", &mut seen.foreign) {
                    continue;
                }
                if let Some(s) = d.status.iter().find(|s| s.name == recorder_name) {
                    first_step.recorded(s);
                    first_step.go(&mut links, sim_participant).await;
                }
                if let Some(s) = d.status.into_iter().find(|s| s.name == sim_name) {
                    seen.sim_status = Some(s);
                }
            }
            Some(Ok((c, info))) = clock_stream.next() => {
                if ours(&node, &info, "/clock", &mut seen.foreign) {
                    seen.clock_ns.push(c.clock.to_nanos());
                }
            }
            Some(Ok((l, info))) = rosout_stream.next() => {
                if ours(&node, &info, "/rosout", &mut seen.foreign) {
                    seen.rosout.push((l.stamp.to_nanos(), l.name, l.msg));
                }
            }
            Some(Ok((r, info))) = residual_stream.next() => {
                if ours(&node, &info, "platoon/residual", &mut seen.foreign) {
                    residual_msgs.push(r);
                    first_step.taken("platoon/residual");
                    first_step.go(&mut links, sim_participant).await;
                }
            }
            Some(Ok((st, info))) = status_stream.next() => {
                if ours(&node, &info, "platoon/learner_status", &mut seen.foreign) {
                    retrains.push(st);
                }
            }
            e = node.dds_lost() => return Err(e.context("the launcher's own DDS participant")),
            status = sim.wait(), if sim_exit.is_none() => {
                sim_exit = Some(status?);
                drain.as_mut().reset(tokio::time::Instant::now() + Duration::from_millis(300));
            }
            Some(status) = async { match recorder.as_mut() { Some(r) => Some(r.wait().await), None => std::future::pending().await } } => {
                // The recording is lost, not the run.
                seen.recording_error = Some(format!("{RECORDER_NODE} exited during the run ({})", status?));
                recorder = None;
            }
            (status, i) = futures::future::select_all(controllers.iter_mut().map(|(_, (c, _))| Box::pin(c.wait()))).map(|(status, i, _)| (status, i)) => {
                let (name, (_, old)) = controllers[i];
                if respawns == RESPAWNS {
                    bail!("{name} exited during the run ({}), after {RESPAWNS} restarts", status?);
                }
                respawns += 1;
                log(LogLevel::Warn, &format!("{name} exited during the run ({}): starting it again ({respawns} of {RESPAWNS} restarts)", status?));
                let j = join(name, node_args(name, config), domain)?.await?;
                links.retain(|(p, _)| *p != old);
                controllers[i].1 = (j.child, j.participant);
                links.push((j.participant, j.link));
                hand_over(&node, &mut links).await;
            }
            Some(status) = async { match emulator.as_mut() { Some(e) => Some(e.child.wait().await), None => std::future::pending().await } } => {
                bail!("{EMULATOR} exited during the run ({}); see its messages above", status?)
            }
            signal = stop.recv(), if seen.stopped_by.is_none() => {
                // The plant first, then what it sent is taken in as at a normal end.
                seen.stopped_by = Some(signal);
                log(LogLevel::Info, &format!("{}: stopping the run after {} states", signal.name(), state_msgs.len()));
                if sim_exit.is_none() {
                    stop_nodes(std::slice::from_mut(&mut (plant_node, &mut sim))).await;
                }
            }
            _ = &mut drain => break,
        }
    }
    // The recorder last, so that it keeps what the others still send.
    let mut nodes: Vec<(&'static str, &mut Child)> = controllers.iter_mut().map(|(name, (c, _))| (*name, c)).collect();
    nodes.extend(emulator.as_mut().map(|e| (EMULATOR, &mut e.child)));
    stop_nodes(&mut nodes).await;
    if let (Some(child), Some(r)) = (recorder.take(), recording) {
        match stop_recorder(child, &r.path).await {
            Ok(counts) => {
                seen.recording_error = missing_from_bag(
                    &counts,
                    namespace,
                    &[
                        ("platoon/state", distinct_steps(state_msgs.iter().map(|s| s.step))),
                        ("platoon/physics_command", distinct_steps(solutions.iter().map(|c| c.step))),
                        ("platoon/residual", distinct_steps(residual_msgs.iter().map(|r| r.step))),
                    ],
                );
                seen.recorded = Some(counts);
            }
            Err(e) => seen.recording_error = Some(e),
        }
    }
    let record = RunRecord::from_messages(state_msgs, solutions, residual_msgs, retrains);
    if seen.stopped_by.is_some() {
        return Ok((record, seen));
    }
    let status = sim_exit.expect("drain starts at the simulator's exit");
    if !status.success() {
        bail!("{plant_node} failed ({status})");
    }
    if record.states.len() as u64 != steps {
        bail!("the launcher saw {} of {steps} states", record.states.len());
    }
    Ok((record, seen))
}
