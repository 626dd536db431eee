//! Starting a node: the ROS 2 command line, its parameters, a DDS participant that stays on
//! loopback unless told otherwise, and typed publishers and subscriptions.

use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Mutex};

pub use crate::log::LogLevel;
use anyhow::{bail, Context as _};
use platoon_msgs::{RosMessage, Time};
use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions, ParameterValue, Publisher, QosProfile, RosoutRaw, Subscription};
use rustdds::DomainParticipantBuilder;
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use crate::log::{logger_name, LogConfig, Throttle};
use crate::params::{ParamError, ParamSet};
use crate::qos::TopicKind;

/// What ros2-client calls to validate or apply one parameter change.
type ParameterFunc = dyn Fn(&str, &ParameterValue) -> Result<(), String> + Send + Sync;

/// Environment variable that opts in to DDS on other interfaces: a comma-separated list of
/// local IP addresses, or `all` for RustDDS's default (every interface, multicast).
/// Unset, every participant uses 127.0.0.1 only.
pub const DDS_INTERFACES_ENV: &str = "PLATOON_DDS_INTERFACES";

/// A write that has waited this long for its send window is reported [s].
pub const STALLED_WRITE_S: f64 = 1.0;

/// Parameters every node has, handled here rather than by the node's own struct.
pub const RUNTIME_KEYS: &[&str] = &["use_sim_time", "dds_interfaces"];

/// A node's command line: name, namespace, remappings, parameter sources.
#[derive(Debug, Clone)]
pub struct NodeArgs {
    pub name: String,
    pub namespace: String,
    /// `from:=to` topic remappings (already filtered to this node).
    pub remaps: Vec<(String, String)>,
    pub param_files: Vec<PathBuf>,
    /// `name:=value` texts of `-p`, in order.
    pub param_assignments: Vec<String>,
    /// The DDS domain; `None`: `ROS_DOMAIN_ID` ([`domain_id`]).
    pub domain: Option<u16>,
    /// Level and outputs of the node's log (`--log-level`, `--disable-*-logs`).
    pub log: LogConfig,
    /// The DDS Security enclave (`--enclave`); see [`crate::security`].
    pub enclave: Option<String>,
}

/// The usage line every node shares; `--help` prints it after the node's own text.
const USAGE: &str = "[--ros-args [--params-file FILE]... [-p NAME:=VALUE]... [-r FROM:=TO]... [-r __node:=NAME] [-r __ns:=NAMESPACE]
        [--log-level [LOGGER:=]debug|info|warn|error|fatal] [--disable-stdout-logs] [--disable-rosout-logs] [--enclave PATH]]";

impl NodeArgs {
    /// Parses `argv` (program name first) as `ros2 run` passes it.
    pub fn parse(default_name: &str, argv: &[String]) -> anyhow::Result<Self> {
        let (ros, other) = ros2args::parse_ros2_args(argv).map_err(|e| anyhow::anyhow!("invalid --ros-args: {e}"))?;
        let mut name = default_name.to_owned();
        let mut namespace = "/".to_owned();
        // `__node` and `__ns` are remappings of the node itself and come first.
        for r in &ros.remap_rules {
            match r.from.as_str() {
                "__node" | "__name" => name = r.to.clone(),
                "__ns" => namespace = r.to.clone(),
                _ => {}
            }
        }
        ros2args::validate_node_name(&name).map_err(|e| anyhow::anyhow!("node name `{name}`: {e}"))?;
        if !namespace.starts_with('/') {
            namespace = format!("/{namespace}");
        }
        ros2args::validate_namespace(&namespace).map_err(|e| anyhow::anyhow!("namespace `{namespace}`: {e}"))?;
        let remaps = ros
            .remap_rules
            .iter()
            .filter(|r| !r.from.starts_with("__") && r.node_name.as_deref().is_none_or(|n| n == name))
            .map(|r| (r.from.clone(), r.to.clone()))
            .collect();
        let param_assignments = ros
            .param_assignments
            .iter()
            .filter(|p| p.node_name.as_deref().is_none_or(|n| n == name))
            .map(|p| format!("{}:={}", p.name, yaml_text(&p.value)))
            .collect();
        if let Some(arg) = other.get(1) {
            bail!("unexpected argument `{}` (node arguments go after --ros-args; --help lists them)", param_schema::shown(arg));
        }
        let log = LogConfig::from_ros_args(&ros, &logger_name(&namespace, &name), &name);
        Ok(Self { name, namespace, remaps, param_files: ros.param_files.clone(), param_assignments, domain: None, log, enclave: ros.enclave.clone() })
    }

    /// Parses `argv` and resolves the node's typed parameters `T` from its parameter files
    /// and `-p` assignments (the runtime's own keys left out). With `-h` or `--help` (before
    /// `--ros-args`) it prints `about`, the usage and every parameter with its default,
    /// unit and range, and exits with 0, before any DDS.
    pub fn load<T>(default_name: &'static str, about: &str, argv: &[String]) -> anyhow::Result<(Self, ParamSet, T)>
    where
        T: Serialize + DeserializeOwned + Default + schemars::JsonSchema,
    {
        if argv.iter().skip(1).take_while(|a| *a != "--ros-args").any(|a| a == "-h" || a == "--help") {
            let params = param_schema::docs::NodeParams::of::<T>(default_name);
            print!("{default_name}: {about}\n\nUsage: {default_name} {USAGE}\n\nParameters:\n{}", params.help());
            std::process::exit(0);
        }
        let args = Self::parse(default_name, argv)?;
        let set = args.param_set()?;
        let params = set.resolve(&args.fully_qualified_name(), RUNTIME_KEYS)?;
        Ok((args, set, params))
    }

    pub fn fully_qualified_name(&self) -> String {
        if self.namespace == "/" {
            format!("/{}", self.name)
        } else {
            format!("{}/{}", self.namespace, self.name)
        }
    }

    /// Parameter values from the files (in order) then from `-p` (later wins).
    pub fn param_set(&self) -> Result<ParamSet, ParamError> {
        let mut set = ParamSet::default();
        let fqn = self.fully_qualified_name();
        for f in &self.param_files {
            set.add_file(f, &fqn)?;
        }
        for a in &self.param_assignments {
            set.add_assignment(a)?;
        }
        Ok(set)
    }

    /// The absolute name of `topic` for this node: resolved in the namespace, then remapped
    /// (a rule matches when its `from` resolves to the same name).
    pub fn resolve_topic(&self, topic: &str) -> String {
        let absolute = self.in_namespace(topic);
        self.remaps.iter().find(|(from, _)| self.in_namespace(from) == absolute).map(|(_, to)| self.in_namespace(to)).unwrap_or(absolute)
    }

    fn in_namespace(&self, name: &str) -> String {
        if name.starts_with('/') {
            name.to_owned()
        } else if self.namespace == "/" {
            format!("/{name}")
        } else {
            format!("{}/{name}", self.namespace)
        }
    }
}

/// `-p` values come back from ros2args as parsed YAML; turn them into YAML text again.
fn yaml_text(y: &yaml_rust2::Yaml) -> String {
    use yaml_rust2::Yaml as Y;
    match y {
        Y::Real(s) => s.clone(),
        Y::Integer(i) => i.to_string(),
        Y::String(s) => serde_json::to_string(s).expect("string"),
        Y::Boolean(b) => b.to_string(),
        Y::Array(a) => format!("[{}]", a.iter().map(yaml_text).collect::<Vec<_>>().join(", ")),
        Y::Null => "null".into(),
        _ => "null".into(),
    }
}

/// `ROS_DOMAIN_ID` (default 0), as ROS 2 reads it.
pub fn domain_id() -> anyhow::Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if !s.trim().is_empty() => {
            let id: u16 = s.trim().parse().with_context(|| format!("ROS_DOMAIN_ID=`{s}` is not a number"))?;
            // Port arithmetic of the RTPS spec leaves 0..=232 usable.
            if id > 232 {
                bail!("ROS_DOMAIN_ID={id} is out of range [0, 232]");
            }
            Ok(id)
        }
        _ => Ok(0),
    }
}

/// Interfaces DDS may use: from the `dds_interfaces` parameter if set, else the
/// environment; loopback only by default. `None` means every interface.
pub fn dds_interfaces(params: &ParamSet) -> anyhow::Result<Option<Vec<IpAddr>>> {
    let text = match params.get("dds_interfaces") {
        Some(Value::String(s)) => s.clone(),
        Some(other) => bail!("parameter `dds_interfaces` = {other}: expected a string such as \"127.0.0.1\" or \"all\""),
        None => std::env::var(DDS_INTERFACES_ENV).unwrap_or_default(),
    };
    let text = text.trim();
    if text.is_empty() {
        return Ok(Some(vec![IpAddr::from([127, 0, 0, 1])]));
    }
    if text == "all" {
        return Ok(None);
    }
    text.split(',')
        .map(|s| s.trim().parse::<IpAddr>().with_context(|| format!("dds_interfaces: `{s}` is not an IP address")))
        .collect::<anyhow::Result<Vec<_>>>()
        .map(Some)
}

/// A started node: its DDS context and node, and what it was started with.
pub struct RosNode {
    pub args: NodeArgs,
    pub use_sim_time: bool,
    pub context: Context,
    pub node: Node,
    /// The simulation time this node published itself [ns] (`set_sim_time`), or
    /// `i64::MIN` while it published none.
    sim_time_ns: AtomicI64,
    /// The node's logger name (`p1.sim_node`), as ROS 2 names it.
    logger: String,
    throttle: Throttle,
    /// The run's participants, handed over by the launcher that started the node.
    peers: crate::peers::Peers,
    /// Whether the participant's DDS threads still run.
    health: crate::dds_health::DdsHealth,
}

impl RosNode {
    /// Creates the participant and the node, declaring `declared` (the node's typed
    /// parameters, flattened) so the parameter services show them. Spawns the spinner.
    pub fn start(args: NodeArgs, params: ParamSet, declared: &impl Serialize) -> anyhow::Result<Self> {
        // Values are read once into the typed parameters at start, so a change through the
        // parameter services would not take effect: once the node runs, refuse it rather
        // than accept it silently.
        let running = Arc::new(AtomicBool::new(false));
        let running_in_validator = running.clone();
        let validator: Box<ParameterFunc> = Box::new(move |name, _| {
            if name == "use_sim_time" || !running_in_validator.load(Ordering::Relaxed) {
                Ok(())
            } else {
                Err(format!("parameter `{name}` is read at start only; restart the node with -p {name}:=VALUE"))
            }
        });
        Self::start_with(args, params, declared, validator, None, &running)
    }

    /// Starts a node whose parameters may change while it runs, through the ROS 2
    /// parameter services. A change is checked like a value at start (known key, type, the
    /// schema's range) and then by `check(candidate)`; a refused change leaves the
    /// node as it was and the caller gets the reason. An accepted one is announced on
    /// `/parameter_events` and handed out by [`LiveParams::changed`], so the node applies
    /// it at a point of its own choosing (its next step).
    pub fn start_live<T>(
        args: NodeArgs,
        params: ParamSet,
        current: &T,
        check: impl Fn(&T) -> Result<(), String> + Send + Sync + 'static,
    ) -> anyhow::Result<(Self, LiveParams<T>)>
    where
        T: Serialize + DeserializeOwned + Clone + Send + 'static,
    {
        let live = LiveParams { shared: Arc::new(Mutex::new((current.clone(), 0))), seen: 0 };
        let running = Arc::new(AtomicBool::new(false));
        let node_name = args.name.clone();
        let candidate = {
            let shared = live.shared.clone();
            move |name: &str, value: &ParameterValue| -> Result<T, String> {
                let Some(json) = json_of(value) else { return Err(format!("parameter `{name}`: unsupported value {value:?}")) };
                let mut change = ParamSet::default();
                change.push(name, json, crate::params::Source::Service);
                let base = shared.lock().expect("parameter lock").0.clone();
                let next = change.apply_onto(&node_name, &base, &[]).map_err(|e| e.to_string())?;
                check(&next)?;
                Ok(next)
            }
        };
        let candidate = Arc::new(candidate);
        let (validate_with, apply_with) = (candidate.clone(), candidate);
        let (running_v, running_a, shared) = (running.clone(), running.clone(), live.shared.clone());
        let validator: Box<ParameterFunc> = Box::new(move |name, value| {
            if name == "use_sim_time" || !running_v.load(Ordering::Relaxed) {
                return Ok(());
            }
            validate_with(name, value).map(|_| ())
        });
        let set_action: Box<ParameterFunc> = Box::new(move |name, value| {
            if name == "use_sim_time" || !running_a.load(Ordering::Relaxed) {
                return Ok(());
            }
            let next = apply_with(name, value)?;
            let mut guard = shared.lock().expect("parameter lock");
            *guard = (next, guard.1 + 1);
            Ok(())
        });
        let node = Self::start_with(args, params, current, validator, Some(set_action), &running)?;
        Ok((node, live))
    }

    fn start_with(
        args: NodeArgs,
        params: ParamSet,
        declared: &impl Serialize,
        validator: Box<ParameterFunc>,
        set_action: Option<Box<ParameterFunc>>,
        running: &AtomicBool,
    ) -> anyhow::Result<Self> {
        let use_sim_time = match params.get("use_sim_time") {
            None => false,
            Some(Value::Bool(b)) => *b,
            Some(v) => bail!("parameter `use_sim_time` = {v}: expected true or false"),
        };
        let domain = args.domain.map_or_else(domain_id, Ok)?;
        let mut builder = DomainParticipantBuilder::new(domain);
        if let Some(addrs) = dds_interfaces(&params)? {
            builder = builder.with_only_networks(addrs);
        }
        let enclave = match crate::security::from_env(&args.name, args.enclave.as_deref())? {
            Some((enclave, crate::security::Strategy::Permissive)) if !enclave.exists() => {
                crate::log::console(
                    LogLevel::Warn,
                    &logger_name(&args.namespace, &args.name),
                    &format!("no enclave {} in {}: running WITHOUT DDS Security (ROS_SECURITY_STRATEGY=Permissive)", enclave.name, enclave.keystore.display()),
                );
                None
            }
            Some((enclave, _)) => {
                enclave.check()?;
                builder = enclave.configure(builder);
                Some(enclave)
            }
            None => None,
        };
        let before = crate::dds_health::dds_threads();
        let participant = builder.build().with_context(|| match &enclave {
            Some(e) => format!("cannot create the DDS participant with DDS Security (enclave {})", e.dir.display()),
            None => "cannot create the DDS participant".into(),
        })?;
        let health = crate::dds_health::DdsHealth::watch_new(&before);
        let peers = if std::env::var_os(crate::peers::LINK_ENV).is_some() {
            crate::peers::Peers::from_launcher(crate::peers::Participant::of_guid(rustdds::RTPSEntity::guid(&participant)))?
        } else {
            crate::peers::Peers::alone()
        };
        let context = Context::from_domain_participant(participant).context("cannot create the ROS 2 context")?;
        let mut options = NodeOptions::new().enable_rosout(args.log.rosout).parameter_validator(validator);
        if let Some(action) = set_action {
            options = options.parameter_set_action(action);
        }
        for (key, value) in ros_parameters(declared) {
            options = options.declare_parameter(&key, value);
        }
        let mut node = context
            .new_node(NodeName::new(&args.namespace, &args.name).map_err(|e| anyhow::anyhow!("node name: {e:?}"))?, options)
            .context("cannot create the node")?;
        if use_sim_time {
            node.set_parameter("use_sim_time", ParameterValue::Boolean(true)).map_err(|e| anyhow::anyhow!("use_sim_time: {e}"))?;
        }
        running.store(true, Ordering::Relaxed);
        let spinner = node.spinner().context("cannot start the node's spinner")?;
        let logger = logger_name(&args.namespace, &args.name);
        let who = logger.clone();
        let mut spin = Box::pin(async move {
            if let Err(e) = spinner.spin().await {
                crate::log::console(LogLevel::Error, &who, &format!("the ROS 2 spinner stopped (parameter services, graph): {e}"));
            }
        });
        // Under DDS Security, RustDDS 0.15.1 creates a reader holding its security plugins
        // and then takes the participant's lock, and a topic the other way round: the
        // spinner's first readers, created on a runtime worker while this thread created the
        // node's topics, deadlocked a node at start (about one start in a hundred; RELIABILITY.md).
        // The spinner creates them before its first await, so one poll here creates them
        // before anything else of the node's; the runtime polls the task again at once.
        if std::future::Future::poll(spin.as_mut(), &mut std::task::Context::from_waker(std::task::Waker::noop())).is_pending() {
            tokio::spawn(spin);
        }
        let this = Self { args, use_sim_time, context, node, sim_time_ns: AtomicI64::new(i64::MIN), logger, throttle: Throttle::default(), peers, health };
        if let Some(e) = &enclave {
            this.log(LogLevel::Info, &format!("DDS Security: enclave {} of keystore {}", e.name, e.keystore.display()));
        }
        Ok(this)
    }

    /// The node's logger name (`p1.sim_node`), as ROS 2 names it.
    pub fn logger(&self) -> &str {
        &self.logger
    }

    /// The participant of this node.
    pub fn participant(&self) -> crate::peers::Participant {
        crate::peers::Participant::of_guid(rustdds::RTPSEntity::guid(&self.context.domain_participant()))
    }

    /// The participants the node takes messages from (every one, started alone).
    pub fn peers(&self) -> &crate::peers::Peers {
        &self.peers
    }

    /// Says once, at start, whom the node takes `topics` from: the run's participants, or,
    /// started alone, whoever publishes them first (a warning: anything in the domain can
    /// feed it).
    pub fn announce_sources(&self, topics: &[&str]) {
        let topics = topics.join(", ");
        match self.peers.count() {
            Some(n) => self.log(LogLevel::Info, &format!("takes {topics} from the {n} participants of its run alone")),
            None => self.log(
                LogLevel::Warn,
                &format!(
                    "started alone: takes {topics} from the first publisher heard, and from another after {} s of its silence; \
                     anything in this DDS domain and namespace can feed it (nodes that `platoon run` starts hear only each other)",
                    crate::writers::TAKE_OVER_AFTER.as_secs_f64()
                ),
            ),
        }
    }

    /// Resolves once the node's DDS threads have ended (see [`crate::dds_health`]) with the
    /// error a node stops with; pending for ever while they run.
    pub async fn dds_lost(&self) -> anyhow::Error {
        self.health.lost().await;
        self.log(LogLevel::Fatal, crate::dds_health::LOST);
        anyhow::anyhow!(crate::dds_health::LOST)
    }

    /// For the node that publishes `/clock` itself (its own messages never reach it):
    /// the simulation time it just published.
    pub fn set_sim_time(&self, t: &Time) {
        self.sim_time_ns.store(t.to_nanos(), Ordering::Relaxed);
    }

    /// The node's time: the latest `/clock` (rosgraph_msgs/Clock) under `use_sim_time`,
    /// else the system clock. The `/clock` is the one ros2-client's spinner reads for
    /// every node: a second reader of it in the participant would, under DDS Security, keep
    /// the clock's writer from reaching anyone (RustDDS 0.15.1, RELIABILITY.md).
    pub fn now(&self) -> Time {
        if self.use_sim_time {
            match self.sim_time_ns.load(Ordering::Relaxed) {
                i64::MIN => Time::from_nanos(self.node.time_now().to_nanos()),
                own => Time::from_nanos(own),
            }
        } else {
            let since_epoch = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
            Time::from_nanos(since_epoch.as_nanos() as i64)
        }
    }

    /// Logs to `/rosout` (stamped with [`RosNode::now`]) and to standard error in the ROS 2
    /// console format, where `--log-level` and the `--disable-*-logs` flags let it.
    pub fn log(&self, level: LogLevel, message: &str) {
        if !self.args.log.enabled(level) {
            return;
        }
        if self.args.log.console {
            crate::log::console(level, &self.logger, message);
        }
        if self.args.log.rosout {
            let stamp = ros2_client::builtin_interfaces::Time::from_nanos(self.now().to_nanos());
            self.node.rosout_raw(stamp, level, &self.logger, message, file!(), "", line!());
        }
    }

    /// Logs messages of one kind (`key`) at most once per `period_s` of the node's time
    /// [s], as `RCLCPP_WARN_THROTTLE`; a message that passes says how many were held back.
    pub fn log_throttled(&self, level: LogLevel, key: &str, period_s: f64, message: &str) {
        if !self.args.log.enabled(level) {
            return;
        }
        match self.throttle.pass(key, self.now().to_nanos(), (period_s * 1e9) as i64) {
            Some(0) => self.log(level, message),
            Some(held) => self.log(level, &format!("{message} ({held} more like it since the last)")),
            None => {}
        }
    }

    fn topic<M: RosMessage>(&mut self, topic: &str, kind: TopicKind) -> anyhow::Result<(rustdds::Topic, QosProfile)> {
        let name = self.args.resolve_topic(topic);
        let (package, ty) = split_type(M::TYPE_NAME);
        let qos = kind.qos();
        let t = self
            .node
            .create_topic(&Name::parse(&name).map_err(|e| anyhow::anyhow!("topic `{name}`: {e:?}"))?, MessageTypeName::new(package, ty), &qos)
            .with_context(|| format!("cannot create topic {name}"))?;
        Ok((t, qos))
    }

    pub fn publisher<M: RosMessage>(&mut self, topic: &str, kind: TopicKind) -> anyhow::Result<Publisher<M>> {
        let (t, qos) = self.topic::<M>(topic, kind)?;
        self.node.create_publisher(&t, Some(qos)).with_context(|| format!("cannot publish on {topic}"))
    }

    /// Publishes `msg` on the reliable `topic`, however long its send window stays full.
    ///
    /// RustDDS holds a reliable writer back once its slowest matched reader leaves 8192
    /// samples unacknowledged, and a reader whose node was killed stays matched until its
    /// participant lease ends (50 s). A run in lockstep fills that window within seconds of
    /// such a kill; the write then waits, and fails if polled after its blocking time (0.1 s).
    /// Here the message is kept and written again until it goes out, so no step is lost: the
    /// node waits until the silent reader acknowledges or is dropped, and says so when a write
    /// has waited [`STALLED_WRITE_S`] and when it goes out.
    pub async fn publish_reliably<M: Serialize>(&self, publisher: &Publisher<M>, topic: &str, mut msg: M) -> anyhow::Result<()> {
        let started = std::time::Instant::now();
        let mut warned = false;
        loop {
            let write = publisher.async_publish(msg);
            tokio::pin!(write);
            let written = loop {
                tokio::select! {
                    written = &mut write => break written,
                    _ = tokio::time::sleep(std::time::Duration::from_secs_f64(STALLED_WRITE_S)), if !warned => {
                        self.log(
                            LogLevel::Warn,
                            &format!(
                                "{topic}: a subscriber has stopped acknowledging (a node killed without leaving?): \
                                 waiting until it does or DDS drops it (participant lease, 50 s)"
                            ),
                        );
                        warned = true;
                    }
                }
            };
            match written {
                Ok(()) => break,
                Err(ros2_client::WriteError::WouldBlock { data }) => msg = data,
                Err(e) => bail!("publish {topic}: {e}"),
            }
        }
        if warned {
            self.log(LogLevel::Info, &format!("{topic}: publishing again after {:.1} s", started.elapsed().as_secs_f64()));
        }
        Ok(())
    }

    pub fn subscription<M: RosMessage + DeserializeOwned + 'static>(&mut self, topic: &str, kind: TopicKind) -> anyhow::Result<Subscription<M>> {
        let (t, qos) = self.topic::<M>(topic, kind)?;
        self.node.create_subscription(&t, Some(qos)).with_context(|| format!("cannot subscribe to {topic}"))
    }

    /// A subscription for an observer that must see every message but sets no pace (the
    /// launcher): the topic's QoS with a deep history, so that a busy moment of the
    /// observer drops nothing the writer sent.
    pub fn observer<M: RosMessage + DeserializeOwned + 'static>(&mut self, topic: &str, kind: TopicKind) -> anyhow::Result<Subscription<M>> {
        let (t, qos) = self.topic::<M>(topic, kind)?;
        self.node.create_subscription(&t, Some(crate::raw::observer_qos(&qos))).with_context(|| format!("cannot subscribe to {topic}"))
    }
}

impl RosNode {
    fn raw_topic(&self, topic: &str, ros_type: &str, qos: &QosProfile) -> anyhow::Result<rustdds::Topic> {
        let (package, ty) = split_type(ros_type);
        self.context
            .create_topic(crate::raw::dds_topic_name(topic), MessageTypeName::new(package, ty), qos)
            .with_context(|| format!("cannot create topic {topic} of type {ros_type}"))
    }

    /// A subscription to the absolute `topic` that yields the serialized messages.
    pub fn raw_subscription(&self, topic: &str, ros_type: &str, qos: &QosProfile) -> anyhow::Result<crate::raw::RawReader> {
        let t = self.raw_topic(topic, ros_type, qos)?;
        let policies = rustdds::QosPolicies::from(qos);
        let subscriber = self.context.domain_participant().create_subscriber(&policies)?;
        subscriber.create_simple_datareader_no_key(&t, Some(policies)).with_context(|| format!("cannot subscribe to {topic}"))
    }

    /// A publisher on the absolute `topic` that sends serialized messages as they are.
    pub fn raw_publisher(&self, topic: &str, ros_type: &str, qos: &QosProfile) -> anyhow::Result<crate::raw::RawWriter> {
        let t = self.raw_topic(topic, ros_type, qos)?;
        let policies = rustdds::QosPolicies::from(qos);
        let publisher = self.context.domain_participant().create_publisher(&policies)?;
        publisher.create_datawriter_no_key(&t, Some(policies)).with_context(|| format!("cannot publish on {topic}"))
    }
}

fn split_type(full: &str) -> (&str, &str) {
    let mut parts = full.split('/');
    let package = parts.next().unwrap_or_default();
    let ty = parts.next_back().unwrap_or_default();
    (package, ty)
}

/// The accepted parameter changes of a node started with [`RosNode::start_live`].
pub struct LiveParams<T> {
    /// The parameters in force and how many changes made them.
    shared: Arc<Mutex<(T, u64)>>,
    seen: u64,
}

impl<T: Clone> LiveParams<T> {
    /// The parameters, when a change was accepted since the last call.
    pub fn changed(&mut self) -> Option<T> {
        let guard = self.shared.lock().expect("parameter lock");
        (guard.1 != self.seen).then(|| {
            self.seen = guard.1;
            guard.0.clone()
        })
    }
}

/// A ROS 2 parameter value as the value of a parameter file (`None`: not set, or a byte
/// array, which no parameter file here holds).
pub fn json_of(v: &ParameterValue) -> Option<Value> {
    Some(match v {
        ParameterValue::Boolean(b) => Value::Bool(*b),
        ParameterValue::Integer(i) => Value::from(*i),
        ParameterValue::Double(x) => serde_json::Number::from_f64(*x).map(Value::Number)?,
        ParameterValue::String(s) => Value::String(s.clone()),
        ParameterValue::BooleanArray(a) => Value::from(a.clone()),
        ParameterValue::IntegerArray(a) => Value::from(a.clone()),
        ParameterValue::DoubleArray(a) => Value::Array(a.iter().map(|x| serde_json::Number::from_f64(*x).map(Value::Number)).collect::<Option<_>>()?),
        ParameterValue::StringArray(a) => Value::from(a.clone()),
        _ => return None,
    })
}

/// The typed parameters as ROS 2 parameter values, with dotted names for nested structs.
pub fn ros_parameters(params: &impl Serialize) -> Vec<(String, ParameterValue)> {
    fn walk(prefix: &str, v: &Value, out: &mut Vec<(String, ParameterValue)>) {
        let value = match v {
            Value::Object(map) => {
                for (k, x) in map {
                    let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                    walk(&key, x, out);
                }
                return;
            }
            Value::Bool(b) => ParameterValue::Boolean(*b),
            Value::Number(n) if n.is_f64() => ParameterValue::Double(n.as_f64().unwrap_or_default()),
            Value::Number(n) => ParameterValue::Integer(n.as_i64().unwrap_or(i64::MAX)),
            Value::String(s) => ParameterValue::String(s.clone()),
            Value::Array(a) if a.iter().all(Value::is_boolean) && !a.is_empty() => ParameterValue::BooleanArray(a.iter().filter_map(Value::as_bool).collect()),
            Value::Array(a) if a.iter().all(|x| x.is_i64() || x.is_u64()) && !a.is_empty() => {
                ParameterValue::IntegerArray(a.iter().filter_map(Value::as_i64).collect())
            }
            Value::Array(a) if a.iter().all(Value::is_number) => ParameterValue::DoubleArray(a.iter().filter_map(Value::as_f64).collect()),
            Value::Array(a) => ParameterValue::StringArray(a.iter().map(|x| x.to_string()).collect()),
            Value::Null => return,
        };
        out.push((prefix.to_owned(), value));
    }
    let mut out = Vec::new();
    walk("", &serde_json::to_value(params).expect("parameters serialize"), &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(list: &[&str]) -> NodeArgs {
        let argv: Vec<String> = std::iter::once("prog").chain(list.iter().copied()).map(String::from).collect();
        NodeArgs::parse("sim_node", &argv).unwrap()
    }

    #[test]
    fn namespace_node_name_and_remaps_resolve_topics() {
        let a =
            args(&["--ros-args", "-r", "__ns:=/p1", "-r", "__node:=sim_a", "-r", "platoon/state:=/other/state", "-p", "sim.seed:=4", "-p", "other_node:x:=1"]);
        assert_eq!(a.fully_qualified_name(), "/p1/sim_a");
        assert_eq!(a.resolve_topic("platoon/state"), "/other/state");
        assert_eq!(a.resolve_topic("platoon/reference"), "/p1/platoon/reference");
        assert_eq!(a.resolve_topic("/clock"), "/clock");
        // Only this node's assignments (by its final name) are kept.
        assert_eq!(a.param_assignments, vec!["sim.seed:=4".to_owned()]);
        let set = a.param_set().unwrap();
        assert_eq!(set.get("sim.seed"), Some(&Value::from(4)));
    }

    #[test]
    fn defaults_and_bad_names() {
        let a = args(&[]);
        assert_eq!(a.fully_qualified_name(), "/sim_node");
        assert_eq!(a.resolve_topic("platoon/state"), "/platoon/state");
        let argv: Vec<String> = ["prog", "--ros-args", "-r", "__node:=bad-name"].map(String::from).into();
        assert!(NodeArgs::parse("sim_node", &argv).is_err());
    }

    #[test]
    fn nested_parameters_become_dotted_ros_parameters() {
        #[derive(Serialize)]
        struct Inner {
            speed: f64,
            kind: &'static str,
        }
        #[derive(Serialize)]
        struct P {
            horizon: u32,
            tau_s: Vec<f64>,
            weights: Inner,
        }
        let got = ros_parameters(&P { horizon: 5, tau_s: vec![0.1], weights: Inner { speed: 1.0, kind: "a" } });
        let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["horizon", "tau_s", "weights.kind", "weights.speed"]);
        assert!(matches!(got[0].1, ParameterValue::Integer(5)));
        assert!(matches!(&got[1].1, ParameterValue::DoubleArray(v) if v == &vec![0.1]));
        assert!(matches!(got[3].1, ParameterValue::Double(x) if x == 1.0));
        assert!(ros_parameters(&()).is_empty());
    }

    #[test]
    fn dds_interfaces_default_to_loopback() {
        let set = ParamSet::default();
        if std::env::var(DDS_INTERFACES_ENV).is_err() {
            assert_eq!(dds_interfaces(&set).unwrap(), Some(vec![IpAddr::from([127, 0, 0, 1])]));
        }
        let mut set = ParamSet::default();
        set.add_assignment("dds_interfaces:=\"all\"").unwrap();
        assert_eq!(dds_interfaces(&set).unwrap(), None);
        let mut set = ParamSet::default();
        set.add_assignment("dds_interfaces:=\"10.77.0.1, 127.0.0.1\"").unwrap();
        assert_eq!(dds_interfaces(&set).unwrap().unwrap().len(), 2);
        let mut set = ParamSet::default();
        set.add_assignment("dds_interfaces:=\"nonsense\"").unwrap();
        assert!(dds_interfaces(&set).is_err());
    }
}
