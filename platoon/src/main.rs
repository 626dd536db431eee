//! `platoon`: run the platoon pipeline and print the paper's metrics.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use clap::{Parser, Subcommand, ValueEnum};
use platoon::config::RunConfig;
use platoon::controllers::Controller;
use platoon::launch::{Observations, Plant};
use platoon::nodes::{LEARNER_NODE, SIM_NODE};
use platoon::paths::project_file;
use platoon::pipeline::{self, RunRecord};
use platoon::sweep;
use platoon_plant::metrics::{self, MetricWindow, RunMetrics};
use platoon_plant::robots::emulator::EmulatorConfig;

#[derive(Parser)]
#[command(name = "platoon", version, about = "PERL platoon control: launcher and tools")]
struct Cli {
    /// The folder of reference files (the paper's sample trajectories, from its public
    /// repository): relative `reference_csv` names are looked up there. Sets PLATOON_DATA
    /// for this command and the nodes it starts.
    #[arg(long, global = true, value_name = "DIR")]
    data: Option<PathBuf>,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum ErrorModel {
    None,
    Affine,
    Quadratic,
}

impl ErrorModel {
    /// Its value of `sim_node.sim.error_model.kind`.
    fn name(self) -> &'static str {
        match self {
            ErrorModel::None => "none",
            ErrorModel::Affine => "affine",
            ErrorModel::Quadratic => "quadratic",
        }
    }
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum PlantKind {
    Sim,
    Robots,
}

#[derive(Subcommand)]
enum ParamCmd {
    /// Write each node's JSON Schema (params/schema/), its parameter file with every
    /// default (params/NODE.param.yaml) and the README's parameter tables, from the code.
    Generate {
        /// The repository to write into.
        #[arg(long, default_value = ".")]
        repo: PathBuf,
        /// Write nothing; fail if any generated file differs from what is there.
        #[arg(long)]
        check: bool,
    },
    /// Set a parameter of a running node through its parameter services; the node checks
    /// it as at start and applies it at its next step, or refuses it with the reason.
    Set {
        /// Fully qualified node name, e.g. /platoon_mpc_node.
        node: String,
        /// Dotted parameter name, e.g. weights.speed.
        name: String,
        /// The value, as YAML (as after `-p NAME:=`).
        value: String,
        /// Give up after this many seconds [s].
        #[arg(long, default_value_t = 10.0)]
        timeout: f64,
    },
    /// Print every parameter of a running node with its value (`name: value`, YAML).
    List {
        /// Fully qualified node name, e.g. /sim_node.
        node: String,
        /// Give up after this many seconds [s].
        #[arg(long, default_value_t = 10.0)]
        timeout: f64,
    },
    /// Print one parameter of a running node, as `ros2 param get` does.
    Get {
        /// Fully qualified node name, e.g. /platoon_mpc_node.
        node: String,
        /// Dotted parameter name, e.g. weights.speed.
        name: String,
        /// Print the value only (YAML), not its type.
        #[arg(long)]
        hide_type: bool,
        /// Give up after this many seconds [s].
        #[arg(long, default_value_t = 10.0)]
        timeout: f64,
    },
    /// Print every parameter of a running node as a parameter file (YAML as `ros2 param
    /// dump` writes it, which --params-file and `param load` read back).
    Dump {
        /// Fully qualified node name, e.g. /platoon_mpc_node.
        node: String,
        /// Give up after this many seconds [s].
        #[arg(long, default_value_t = 10.0)]
        timeout: f64,
    },
    /// Set the parameters a file gives a running node (its section or `/**`), as `ros2 param
    /// load` does: each is applied or refused with the node's reason.
    Load {
        /// Fully qualified node name, e.g. /platoon_mpc_node.
        node: String,
        /// A parameter file (as `param dump` writes).
        file: PathBuf,
        /// Give up after this many seconds [s].
        #[arg(long, default_value_t = 10.0)]
        timeout: f64,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum CompressionFormat {
    Zstd,
    Lz4,
    None,
}

#[derive(Subcommand)]
enum BagCmd {
    /// Record topics to an MCAP bag until Ctrl-C, like `ros2 bag record` (runs
    /// platoon_recorder; give topics, -a or -e).
    Record {
        /// Topics to record (a relative name is taken as absolute: `platoon/state` is /platoon/state).
        topics: Vec<String>,
        /// Record every topic whose message type is known.
        #[arg(short = 'a', long)]
        all: bool,
        /// Also record the topics this regular expression matches.
        #[arg(short = 'e', long, value_name = "REGEX")]
        regex: Option<String>,
        /// Leave out the topics this regular expression matches.
        #[arg(short = 'x', long, value_name = "REGEX")]
        exclude: Option<String>,
        /// The bag (default: bags/run_<UTC date>_<time>.mcap).
        #[arg(short = 'o', long, value_name = "FILE.mcap")]
        output: Option<PathBuf>,
        /// Replace the bag if it exists (by default it is refused).
        #[arg(long)]
        overwrite: bool,
        /// Start a new file (`<output stem>_0.mcap`, `_1`, ...) at this size [bytes].
        #[arg(short = 'b', long, value_name = "BYTES")]
        max_bag_size: Option<u64>,
        /// Start a new file after this much log time [s].
        #[arg(short = 'd', long, value_name = "SECONDS")]
        max_bag_duration: Option<f64>,
        /// How chunks are compressed.
        #[arg(long, value_enum, default_value = "zstd")]
        compression_format: CompressionFormat,
        /// Log messages at /clock time, as nodes under use_sim_time see it.
        #[arg(long)]
        use_sim_time: bool,
        /// Read volatile topics best effort: the recorder never sets a writer's pace (killed
        /// or stalled, it cannot hold a run back); what it misses is counted and fails the
        /// recording. By default it reads as the topics are offered.
        #[arg(long)]
        best_effort: bool,
    },
    /// Duration, topics with types, counts and rates, like `ros2 bag info`.
    Info { file: PathBuf },
    /// Republish a bag's messages with their recorded timing and QoS, like `ros2 bag play`.
    Play {
        file: PathBuf,
        /// Speed factor of the recorded timing; 0: as fast as subscribers acknowledge.
        #[arg(long, default_value_t = 1.0)]
        rate: f64,
        /// Publish /clock with the recorded times (the bag's own /clock is left out).
        #[arg(long)]
        clock: bool,
        /// Only these topics.
        #[arg(long, num_args = 1..)]
        topics: Vec<String>,
        /// Rename a topic: FROM:=TO (repeatable).
        #[arg(long, value_name = "FROM:=TO")]
        remap: Vec<String>,
        /// Leave out the topics this regular expression matches.
        #[arg(long, value_name = "REGEX")]
        exclude: Option<String>,
        /// Play again from the start until Ctrl-C.
        #[arg(long = "loop")]
        repeat: bool,
        /// Before the first message, wait for the subscribers already running (always, so
        /// that a recorder started just before misses nothing) and for up to this long for
        /// one on every topic [s]; 0 starts at once without waiting.
        #[arg(long, value_name = "SECONDS")]
        wait_for_subscribers: Option<f64>,
        /// Start this far into the bag [s].
        #[arg(long, default_value_t = 0.0, value_name = "SECONDS")]
        start_offset: f64,
        /// Sleep this long before playing [s].
        #[arg(long, short = 'd', default_value_t = 0.0, value_name = "SECONDS")]
        delay: f64,
        /// Start paused; Enter on standard input starts playing.
        #[arg(long)]
        start_paused: bool,
        /// Play only this much of the bag [s].
        #[arg(long, value_name = "SECONDS")]
        playback_duration: Option<f64>,
    },
    /// The paper's metrics, solver and learner statistics of recorded runs, side by side.
    Eval {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[arg(long)]
        json: bool,
        /// d_min the gaps are counted against [m] (the MPC's default; robots use their own).
        #[arg(long, value_name = "M", default_value_t = platoon_plant::metrics::DEFAULT_GAP_MIN_M)]
        gap_min: f64,
        /// Compare bags of different lengths (by default refused: a shorter run's errors are
        /// summed over fewer steps).
        #[arg(long)]
        allow_different_lengths: bool,
    },
    /// PNG and SVG figures of recorded runs: trajectories, errors, residual and losses,
    /// and one comparing the bags.
    Plot {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// Replay recorded states and commands to the residual learner open-loop, with other
    /// learner parameters, and score its residuals against the realized ones.
    ReplayLearner {
        file: PathBuf,
        /// ROS 2 parameter file(s) for residual_learner_node, in order.
        #[arg(long = "params", value_name = "FILE")]
        params: Vec<PathBuf>,
        /// Override a learner parameter: residual_learner_node.PARAM=VALUE.
        #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
        set: Vec<String>,
        #[arg(long)]
        json: bool,
    },
}

/// `platoon run`'s options.
#[derive(clap::Args)]
struct RunArgs {
    /// ROS 2 parameter file(s), applied in order (later wins).
    #[arg(long = "params", value_name = "FILE")]
    params: Vec<PathBuf>,
    /// Override one parameter: NODE.PARAM=VALUE, e.g. platoon_mpc_node.horizon=10.
    #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
    set: Vec<String>,
    /// Reference speed CSV (`Time,Speed_1,...`); default: the built-in IDM scenario.
    #[arg(long, value_name = "CSV")]
    reference: Option<PathBuf>,
    /// Actuator error model of the simulator.
    #[arg(long, value_enum)]
    error_model: Option<ErrorModel>,
    /// The controller: the MPC alone, or with a learner. Several (`physics,offset_free`)
    /// run one after the other on the same scenario and seed, compared in one table.
    #[arg(long, default_value = "physics", value_delimiter = ',', value_parser = Controller::value_parser())]
    controller: Vec<&'static Controller>,
    /// Seed of the actuator noise and of the learner's initialization and shuffling.
    #[arg(long)]
    seed: Option<u32>,
    /// What produces the state: the simulator, or robots through robot_bridge_node.
    #[arg(long, value_enum, default_value = "sim")]
    plant: PlantKind,
    /// With --plant robots: serve the robots with zumo_emulator and this configuration.
    #[arg(long, value_name = "YAML")]
    emulator: Option<PathBuf>,
    /// Run the cores in this process instead of as ROS 2 nodes over DDS. With --plant
    /// robots: emulated robots in virtual time (default robots where the bridge expects
    /// them, unless --emulator gives a configuration).
    #[arg(long)]
    in_process: bool,
    /// The MCAP bag the run is recorded to (default: bags/run_<UTC date>_<time>.mcap):
    /// every topic, by platoon_recorder; an in-process run writes the messages its nodes
    /// would publish. An existing bag is refused unless --overwrite.
    #[arg(long, value_name = "FILE.mcap", num_args = 0..=1, conflicts_with = "no_record")]
    record: Option<Option<PathBuf>>,
    /// Record nothing.
    #[arg(long)]
    no_record: bool,
    /// Replace the bag given by --record if it exists.
    #[arg(long, requires = "record")]
    overwrite: bool,
    /// ROS 2 namespace of all nodes (DDS runs only).
    #[arg(long, default_value = "/")]
    namespace: String,
    /// Also wait for this many subscribers of the state from outside the launch (a ROS 2
    /// monitor, say) before the first step, so that they see every step (DDS runs only).
    #[arg(long, value_name = "N", default_value_t = 0)]
    external_subscribers: u32,
    /// Run the launcher and its nodes in a network namespace of their own with only
    /// loopback (DDS runs): nothing outside the run can reach their sockets, which DDS
    /// binds to every address; nothing outside sees the run either.
    #[arg(long)]
    isolate_network: bool,
    /// DDS Security (DDS runs): every node authenticated with its enclave of KEYSTORE
    /// (`platoon security create-keystore` and `create-enclaves`), every message signed and
    /// encrypted, each node allowed its own topics only. Without KEYSTORE, one made for
    /// this run alone in a private temporary directory, deleted after it.
    #[arg(long, value_name = "KEYSTORE", num_args = 0..=1)]
    secure: Option<Option<PathBuf>>,
    /// Log level of every node (`warn`), or of one (`sim_node:=debug`), as after
    /// `--ros-args --log-level` (repeatable; DDS runs).
    #[arg(long, value_name = "[NODE:=]LEVEL")]
    log_level: Vec<String>,
    /// Print JSON instead of a table: one object, or an array of them with several controllers.
    #[arg(long)]
    json: bool,
}

/// `platoon paper-table`'s options.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
struct PaperTableArgs {
    #[command(subcommand)]
    command: Option<PaperTableCmd>,
    /// Seeds 1..=K.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    seeds: u32,
    /// Write table.md and results.csv here.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Scenario 1 reference (default: params/paper/scenario1_*.yaml's, IDM_trajectory_1.csv of --data).
    #[arg(long, value_name = "CSV")]
    scenario1: Option<PathBuf>,
    /// Scenario 2 reference (default: params/paper/scenario2_*.yaml's, OpenACC_trajectory_1.csv of --data).
    #[arg(long, value_name = "CSV")]
    scenario2: Option<PathBuf>,
    /// Parameter files applied before the scenario settings (default:
    /// params/reference_code.yaml, the paper's physics model).
    #[arg(long = "params", value_name = "FILE")]
    params: Vec<PathBuf>,
    /// Parallel runs (default: the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Run only part K of N of the table's runs (those whose index is K-1 modulo N), for a
    /// batch scheduler; writes paper_shard_K_of_N.json to --out, which `paper-table merge`
    /// joins.
    #[arg(long, value_name = "K/N", requires = "out")]
    shard: Option<platoon::sweep::Shard>,
}

#[derive(Subcommand)]
enum PaperTableCmd {
    /// Join the files of every part of the table (`paper-table --shard K/N`) into the table
    /// and results.csv one run gives.
    Merge {
        /// Folders with paper_shard_K_of_N.json files, or the files themselves.
        #[arg(required = true)]
        parts: Vec<PathBuf>,
        /// Write table.md and results.csv here.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
}

/// `platoon tune`'s options.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct TuneArgs {
    #[command(subcommand)]
    command: Option<TuneCmd>,
    /// The space file: base, scenarios, controller, search, parameters, objective, constraints.
    #[arg(required = true)]
    space: Option<PathBuf>,
    /// Run every configuration with seeds 1..=K (the simulator's noise and the learner).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    seeds: u32,
    /// Parallel runs (default: the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Write results.csv, table.md and best.param.yaml here (default: tuning/<space file name>).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Rows of the printed ranking.
    #[arg(long, default_value_t = 10)]
    top: usize,
    /// Run only part K of N of the configurations (those whose index is K-1 modulo N), for a
    /// batch scheduler; writes shard_K_of_N.json to --out, which `tune merge` joins.
    #[arg(long, value_name = "K/N")]
    shard: Option<platoon::sweep::Shard>,
}

#[derive(Subcommand)]
enum TuneCmd {
    /// Join the shard files of every part of a search (`tune --shard K/N`) into the ranking,
    /// results.csv, table.md and best.param.yaml the search would give in one run.
    Merge {
        /// Folders with shard_K_of_N.json files, or the files themselves.
        #[arg(required = true)]
        parts: Vec<PathBuf>,
        /// Write the results here (default: the first folder given).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Rows of the printed ranking.
        #[arg(long, default_value_t = 10)]
        top: usize,
    },
}

// The verbs of `ros2 security`, which all begin with `create-`.
#[allow(clippy::enum_variant_names)]
#[derive(Subcommand)]
enum SecurityCmd {
    /// Make an SROS2 keystore in a new directory: a CA (identity and permissions) and the
    /// signed domain governance (everything authenticated, encrypted and signed).
    CreateKeystore {
        dir: PathBuf,
        /// Lifetime of the CA [days].
        #[arg(long, default_value_t = node_runtime::security::DEFAULT_VALID_DAYS)]
        valid_days: u32,
    },
    /// Make the enclave of one node (`/platoon/sim_node`): its certificate and key, and
    /// permissions signed by the CA for the node's own topics in the namespace.
    CreateEnclave {
        dir: PathBuf,
        /// `/platoon/<node>`, for one of the platoon's nodes or tools.
        enclave: String,
        /// The namespace the node runs in (topics resolve in it).
        #[arg(long, default_value = "/")]
        namespace: String,
        /// Lifetime of the certificate and of the grant [days]; 0 makes them expire at once.
        #[arg(long, default_value_t = node_runtime::security::DEFAULT_VALID_DAYS)]
        valid_days: u32,
    },
    /// Make the enclaves of every node `platoon run` starts (and of `platoon param`).
    CreateEnclaves {
        dir: PathBuf,
        /// The namespace the run's nodes run in.
        #[arg(long, default_value = "/")]
        namespace: String,
        /// Lifetime of the certificates and of the grants [days].
        #[arg(long, default_value_t = node_runtime::security::DEFAULT_VALID_DAYS)]
        valid_days: u32,
    },
    /// Make a robot's pre-shared key for the authenticated Zumo link (PROTOCOL.md,
    /// version 2) in a new file readable by its owner only: the robot's firmware (or the
    /// emulator's `key_file`) and robot_bridge_node's `link.key_files` take the same file.
    CreateRobotKey { file: PathBuf },
}

#[derive(Subcommand)]
enum Cmd {
    /// Recorded runs (MCAP bags).
    #[command(subcommand)]
    Bag(BagCmd),
    /// Physics, NN and PERL on the paper's four tests over several seeds (Table 2 layout).
    PaperTable(PaperTableArgs),
    /// Parameters of running nodes, through the ROS 2 parameter services.
    #[command(subcommand)]
    Param(ParamCmd),
    /// DDS Security keystores and enclaves, as `ros2 security` makes them.
    #[command(subcommand)]
    Security(SecurityCmd),
    /// Search a parameter space with in-process runs; rank the configurations by an objective.
    Tune(TuneArgs),
    /// Run a scenario in lockstep and print CAE, maximum error and MSE of position and speed;
    /// with several controllers, one after the other and side by side.
    Run(RunArgs),
    /// The measured string-stability gain |Gamma(jw)| of every pair of vehicles: the leader
    /// drives a sinusoid at each frequency of a sweep (in-process runs); with the analytic
    /// gain of the per-vehicle laws.
    StringStability(StringStabilityArgs),
    /// Every controller on the sinusoid, braking, stop-and-go and the paper's Scenario 1,
    /// over ideal links and over 0.1 s with bursty loss (in-process runs): CAE_p, CAE_v,
    /// smallest gap and head-to-tail gain as Markdown tables.
    RoadTable(RoadTableArgs),
}

/// The parameters and the parallelism of a command made of in-process runs.
#[derive(clap::Args)]
struct RunsArgs {
    /// ROS 2 parameter file(s), applied in order (later wins).
    #[arg(long = "params", value_name = "FILE")]
    params: Vec<PathBuf>,
    /// Override one parameter: NODE.PARAM=VALUE.
    #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
    set: Vec<String>,
    /// Parallel runs (default: the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
}

impl RunsArgs {
    /// The parameter files, without the `--set` overrides.
    fn files(&self) -> RunConfig {
        RunConfig { param_files: project_files(&self.params), ..Default::default() }
    }

    /// Applies the `--set` overrides to `config`.
    fn apply_sets(&self, config: &mut RunConfig) -> anyhow::Result<()> {
        self.set.iter().try_for_each(|s| config.add_set(s))
    }

    fn jobs(&self) -> usize {
        self.jobs.unwrap_or_else(sweep::cores)
    }
}

/// `platoon road-table`'s options.
#[derive(clap::Args)]
struct RoadTableArgs {
    #[command(flatten)]
    runs: RunsArgs,
    /// Put the tables into FILE between its road-table marker lines.
    #[arg(long, value_name = "FILE", conflicts_with = "check")]
    write: Option<PathBuf>,
    /// Fail, saying where, if FILE's tables differ from this run's.
    #[arg(long, value_name = "FILE")]
    check: Option<PathBuf>,
}

/// `platoon string-stability`'s options.
#[derive(clap::Args)]
struct StringStabilityArgs {
    /// The controllers swept, one table each.
    #[arg(long, default_value = "physics", value_delimiter = ',', value_parser = Controller::value_parser())]
    controller: Vec<&'static Controller>,
    /// The leader's frequencies [Hz].
    #[arg(long, value_delimiter = ',', default_value = "0.02,0.05,0.1,0.2,0.5,1")]
    frequencies_hz: Vec<f64>,
    /// The leader's mean speed [m/s] (100 km/h).
    #[arg(long, default_value_t = 100.0 / 3.6)]
    speed_mps: f64,
    /// The leader's largest amplitude [m/s] (10 km/h); at a frequency f it is at most
    /// --peak-acceleration-mps2 / (2 pi f).
    #[arg(long, default_value_t = 10.0 / 3.6)]
    amplitude_mps: f64,
    /// The leader's largest acceleration [m/s^2].
    #[arg(long, default_value_t = 1.0)]
    peak_acceleration_mps2: f64,
    /// Time before the fit [s]: a slow mode of the start (ACC's lambda = 0.1 /s) has to have
    /// died out below the motion of the last follower at the highest frequency.
    #[arg(long, default_value_t = 150.0)]
    settle_s: f64,
    /// Periods fitted (at least 20 s of them).
    #[arg(long, default_value_t = 10)]
    periods: u32,
    /// Followers.
    #[arg(long, default_value_t = 4)]
    followers: usize,
    /// Seed of the actuator noise and the learner.
    #[arg(long, default_value_t = 1)]
    seed: u32,
    /// Actuator error model of the simulator (default: the parameter files').
    #[arg(long, value_enum)]
    error_model: Option<ErrorModel>,
    #[command(flatten)]
    runs: RunsArgs,
    /// Draw the gains against frequency into DIR (string_stability.png and .svg).
    #[arg(long, value_name = "DIR")]
    plot: Option<PathBuf>,
    /// Print JSON instead of tables: an object per controller.
    #[arg(long)]
    json: bool,
}

/// One run as the JSON object `--json` prints.
fn run_json(o: &Outcome) -> serde_json::Value {
    let (record, seen) = (&o.record, o.seen.as_ref());
    let solver = platoon::bag_eval::solver_stats(record);
    let mut v = serde_json::to_value(&o.metrics).expect("metrics serialize");
    let obj = v.as_object_mut().expect("object");
    obj.insert("controller".into(), o.controller.name.into());
    obj.insert("steps".into(), record.states.len().into());
    obj.insert("mode".into(), if seen.is_some() { "dds" } else { "in-process" }.into());
    obj.insert("wall_time_s".into(), o.wall_s.into());
    obj.insert("solve_time_median_s".into(), solver.solve_time_median_s.into());
    obj.insert("solve_time_p99_s".into(), solver.solve_time_p99_s.into());
    obj.insert("fallbacks".into(), solver.fallbacks.into());
    obj.insert("relaxed".into(), solver.relaxed.into());
    obj.insert("full_braking".into(), solver.full_braking.into());
    obj.insert("emergency_braking".into(), solver.emergency_braking.into());
    obj.insert("safety_braking".into(), solver.safety_braking.into());
    obj.insert("bag".into(), o.bag.as_ref().map(|b| b.display().to_string()).into());
    let retrains: Vec<serde_json::Value> = record
        .retrains
        .iter()
        .map(|r| {
            serde_json::json!({"step": r.step, "model_version": r.model_version, "samples": r.samples, "train_loss": r.train_loss,
                "validation_loss": r.validation_loss, "train_time_s": r.train_time_s, "accepted": r.accepted, "reason": r.reason})
        })
        .collect();
    obj.insert("retrains".into(), retrains.into());
    if let Some(signal) = seen.and_then(|s| s.stopped_by) {
        obj.insert("partial".into(), true.into());
        obj.insert("stopped_by".into(), signal.name().into());
    }
    if let Some(seen) = seen {
        let diag: serde_json::Map<String, serde_json::Value> =
            seen.sim_status.iter().flat_map(|s| s.values.iter().map(|kv| (kv.key.clone(), kv.value.clone().into()))).collect();
        obj.insert("sim_diagnostics".into(), diag.into());
        obj.insert("clock_ns".into(), seen.clock_ns.clone().into());
        obj.insert("memory".into(), serde_json::to_value(&seen.memory).expect("memory serializes"));
        if let Some(counts) = &seen.recorded {
            obj.insert("recorded".into(), serde_json::to_value(counts).expect("counts serialize"));
        }
        let rosout: Vec<serde_json::Value> = seen.rosout.iter().map(|(t, name, msg)| serde_json::json!({"stamp_ns": t, "name": name, "msg": msg})).collect();
        obj.insert("rosout".into(), rosout.into());
        obj.insert("foreign_messages".into(), serde_json::to_value(&seen.foreign).expect("counts serialize"));
    }
    for (what, in_process) in [("commands", o.record.commands_sent_lost), ("states", o.record.states_sent_lost)] {
        let (sent, lost) = sent_lost(o, what, in_process);
        obj.insert(format!("{what}_sent"), sent.into());
        obj.insert(format!("{what}_lost"), lost.into());
    }
    v
}

/// The `what` (`commands` or `states`) the simulator's links carried and lost: `in_process`
/// as one process counted them, from the simulator's `/diagnostics` over DDS.
fn sent_lost(o: &Outcome, what: &str, in_process: (u64, u64)) -> (u64, u64) {
    let Some(status) = o.seen.as_ref().and_then(|s| s.sim_status.as_ref()) else { return in_process };
    let count = |key: String| status.values.iter().find(|kv| kv.key == key).and_then(|kv| kv.value.parse().ok()).unwrap_or_default();
    (count(format!("{what}_sent")), count(format!("{what}_lost")))
}

/// One run as a table per vehicle, with the run's statistics.
fn report(o: &Outcome) {
    let (m, record, seen) = (&o.metrics, &o.record, o.seen.as_ref());
    let solver = platoon::bag_eval::solver_stats(record);
    if let Some(signal) = seen.and_then(|s| s.stopped_by) {
        println!("partial run: stopped by {} after {} steps; the metrics cover those", signal.name(), record.states.len());
    }
    let mode = if seen.is_some() { "dds" } else { "in-process" };
    println!("{mode} run of {}: {} steps in {:.3} s; errors over steps {}..={}", o.controller.name, record.states.len(), o.wall_s, m.first_step, m.last_step);
    println!("{:<8} {:>10} {:>10} {:>9} {:>9} {:>11} {:>11}", "vehicle", "CAE_p [m]", "CAE_v[m/s]", "max|e_p|", "max|e_v|", "MSE_p", "MSE_v");
    let row = |name: String, e: &metrics::ErrorMetrics| {
        println!(
            "{name:<8} {:>10.1} {:>10.1} {:>9.3} {:>9.3} {:>11} {:>11}",
            e.cae_p,
            e.cae_v,
            e.max_e_p,
            e.max_e_v,
            significant(e.mse_p),
            significant(e.mse_v)
        );
    };
    for (i, e) in m.per_vehicle.iter().enumerate() {
        row(format!("{}", i + 1), e);
    }
    row("total".into(), &m.total);
    println!(
        "min gap to the vehicle ahead: {:.2} m; below d_min = {} m: {} ({:.1} s); collisions (gap <= {} m): {}; min time to collision: {}",
        m.min_gap_m,
        m.gap_min_m,
        m.below_gap_min,
        m.below_gap_min_s,
        m.vehicle_length_m,
        m.collisions,
        m.min_time_to_collision_s.map_or_else(|| "none closed in".into(), |t| format!("{t:.2} s"))
    );
    let s = &m.string_stability;
    println!(
        "spacing error L2 gain, follower to follower: {}; head to tail: {}; RMS acceleration {:.3} m/s^2, jerk {:.3} m/s^3",
        s.gains_text(),
        s.head_to_tail_text(),
        m.rms_acceleration_mps2,
        m.rms_jerk_mps3
    );
    println!(
        "MPC solve time: median {:.0} us, p99 {:.0} us; relaxed solves: {}; fallback commands: {}; full braking: {} follower-steps",
        solver.solve_time_median_s * 1e6,
        solver.solve_time_p99_s * 1e6,
        solver.relaxed,
        solver.fallbacks,
        solver.full_braking
    );
    if solver.emergency_braking > 0 {
        println!(
            "braked beyond the comfort limit a_min (a_min could not keep the gap; at most accel_emergency_mps2): {} follower-steps",
            solver.emergency_braking
        );
    }
    if solver.safety_braking > 0 {
        println!("braked by the plant's rule (the command would have closed the gap below its minimum): {} follower-steps", solver.safety_braking);
    }
    let (sent, lost) = sent_lost(o, "commands", record.commands_sent_lost);
    if lost > 0 {
        println!("commands lost on the links (sim.channel; the follower drove on its last plan, or held its last command): {lost} of {sent}");
    }
    let (sent, lost) = sent_lost(o, "states", record.states_sent_lost);
    if lost > 0 {
        println!("states lost on the links (sim.channel; the controller predicted from the newest it had): {lost} of {sent}");
    }
    if let Some(status) = seen.and_then(|s| s.sim_status.as_ref()) {
        println!("{}: {}", status.name.trim_start_matches('/'), status.message);
        let value = |k: &str| status.values.iter().find(|kv| kv.key == k).map(|kv| kv.value.clone());
        if let (Some(p50), Some(p99), Some(max)) = (value("step_time_p50_ms"), value("step_time_p99_ms"), value("step_time_max_ms")) {
            println!("step time: median {p50} ms, p99 {p99} ms, max {max} ms");
        }
    }
    if let Some(foreign) = seen.map(|s| &s.foreign).filter(|f| !f.is_empty()) {
        let counts: Vec<String> = foreign.iter().map(|(topic, n)| format!("{topic} {n}")).collect();
        println!("refused, from participants outside the run (counted nowhere else): {}", counts.join(", "));
    }
    for m in seen.map_or(&[][..], |s| &s.memory) {
        println!(
            "{}: resident {} / {} / {} KiB at the first, middle and last state; peak {} KiB, {} KiB at the first",
            m.node, m.start_rss_kib, m.middle_rss_kib, m.end_rss_kib, m.end_peak_rss_kib, m.start_peak_rss_kib
        );
    }
    if let Some(path) = &o.bag {
        println!("recorded to {}", path.display());
    }
}

/// Several controllers' runs of one scenario side by side, each total against the first's.
fn compare(outcomes: &[Outcome]) {
    let first = &outcomes[0];
    let mode = if first.seen.is_some() { "dds" } else { "in-process" };
    println!(
        "{mode} runs: {} steps each; errors over steps {}..={}, all followers",
        first.record.states.len(),
        first.metrics.first_step,
        first.metrics.last_step
    );
    println!(
        "{:<12} {:>10} {:>10} {:>9} {:>9} {:>11} {:>11} {:>9} {:>9}  bag",
        "controller", "CAE_p [m]", "CAE_v[m/s]", "max|e_p|", "max|e_v|", "MSE_p", "MSE_v", "min gap", "L2 h->t"
    );
    for o in outcomes {
        let e = &o.metrics.total;
        println!(
            "{:<12} {:>10.1} {:>10.1} {:>9.3} {:>9.3} {:>11} {:>11} {:>9.2} {:>9}  {}",
            o.controller.name,
            e.cae_p,
            e.cae_v,
            e.max_e_p,
            e.max_e_v,
            significant(e.mse_p),
            significant(e.mse_v),
            o.metrics.min_gap_m,
            o.metrics.string_stability.head_to_tail_text(),
            o.bag.as_ref().map_or_else(|| "-".into(), |b| b.display().to_string())
        );
    }
    let base = &first.metrics.total;
    for o in &outcomes[1..] {
        let e = &o.metrics.total;
        println!("{} against {}: CAE_p {}, CAE_v {}", o.controller.name, first.controller.name, ratio(e.cae_p, base.cae_p), ratio(e.cae_v, base.cae_v));
    }
}

/// `x` with four significant digits (an MSE spans many decades).
fn significant(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let digits = (3 - x.abs().log10().floor() as i32).max(0) as usize;
    if digits > 6 {
        format!("{x:.3e}")
    } else {
        format!("{x:.digits$}")
    }
}

/// How `x` compares with `base`: `62.3x lower` or `1.4x higher`.
fn ratio(x: f64, base: f64) -> String {
    if x <= base {
        format!("{:.1}x lower", base / x)
    } else {
        format!("{:.1}x higher", x / base)
    }
}

/// A size in bytes as `ros2 bag info` gives it: `12.3 KiB`.
fn size(bytes: u64) -> String {
    const UNITS: [&str; 3] = ["KiB", "MiB", "GiB"];
    if bytes < 1024 {
        return format!("{bytes} B");
    }
    let (mut value, mut unit) = (bytes as f64 / 1024.0, 0);
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    format!("{value:.1} {}", UNITS[unit])
}

/// Each of `paths` as [`project_file`] finds it.
fn project_files(paths: &[PathBuf]) -> Vec<PathBuf> {
    paths.iter().map(|p| project_file(p)).collect()
}

/// Ends a bag command with `code` (a [`platoon_bag::Finding`]'s) where it is not 0.
fn finish(code: i32) {
    if code != 0 {
        std::process::exit(code);
    }
}

fn main() -> anyhow::Result<()> {
    // Started in the background of a script, the launcher inherits SIGINT ignored. Its own
    // handler takes the signal once a run starts; before that, the default action, so that a
    // SIGINT sent at once is not lost.
    // SAFETY: no other thread runs yet, and the default action needs no handler.
    unsafe { nix::sys::signal::signal(nix::sys::signal::Signal::SIGINT, nix::sys::signal::SigHandler::SigDfl) }?;
    // A corrupt bag ends the tools with its finding's code, not the generic 1.
    run().inspect_err(|e| {
        if let Some(corrupt) = e.downcast_ref::<platoon::bag_eval::CorruptBag>() {
            eprintln!("Error: {e:?}");
            std::process::exit(corrupt.finding.exit_code());
        }
    })
}

fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    if let Some(dir) = &cli.data {
        if !dir.is_dir() {
            anyhow::bail!("--data {}: not a folder", dir.display());
        }
        let dir = std::fs::canonicalize(dir)?;
        // SAFETY: no other thread runs yet; the nodes it starts inherit the variable.
        unsafe { std::env::set_var(platoon_plant::scenario::DATA_ENV, dir) };
    }
    match cli.command {
        Cmd::Bag(BagCmd::Record {
            topics,
            all,
            regex,
            exclude,
            output,
            overwrite,
            max_bag_size,
            max_bag_duration,
            compression_format,
            use_sim_time,
            best_effort,
        }) => {
            if topics.is_empty() && !all && regex.is_none() {
                anyhow::bail!("name the topics to record, or give -a (every topic) or -e REGEX");
            }
            if all && (!topics.is_empty() || regex.is_some()) {
                anyhow::bail!("-a records every topic: drop the topic names and -e, or -a");
            }
            let text = |v: &str| serde_json::to_string(v).expect("strings serialize");
            let mut params = vec![format!("use_sim_time:={use_sim_time}"), format!("overwrite:={overwrite}")];
            if !topics.is_empty() {
                params.push(format!("topics:=[{}]", topics.iter().map(|t| text(t)).collect::<Vec<_>>().join(", ")));
            }
            params.extend(regex.map(|r| format!("topic_regex:={}", text(&r))));
            params.extend(exclude.map(|r| format!("exclude_regex:={}", text(&r))));
            params.extend(output.map(|o| format!("output:={}", text(&o.display().to_string()))));
            params.extend(max_bag_size.map(|b| format!("max_bag_size_bytes:={b}")));
            params.extend(max_bag_duration.map(|d| format!("max_bag_duration_s:={d:?}")));
            let compression = match compression_format {
                CompressionFormat::Zstd => "zstd",
                CompressionFormat::Lz4 => "lz4",
                CompressionFormat::None => "none",
            };
            params.push(format!("compression:={compression}"));
            params.push(format!("reliability:={}", if best_effort { "best_effort" } else { "offered" }));
            let mut command = std::process::Command::new(platoon::launch::node_binary(platoon::nodes::RECORDER_NODE)?);
            command.arg("--ros-args");
            for p in params {
                command.args(["-p", &p]);
            }
            // The recorder in this process's place: Ctrl-C and SIGTERM reach it directly.
            use std::os::unix::process::CommandExt as _;
            let err = command.exec();
            anyhow::bail!("cannot start {}: {err}", platoon::nodes::RECORDER_NODE);
        }
        Cmd::Bag(BagCmd::Info { file }) => {
            let info = platoon_bag::info(&file)?;
            let d = info.duration_s();
            let when = |ns: u64| {
                let t = std::time::UNIX_EPOCH + std::time::Duration::from_nanos(ns);
                format!("{} ({:.3} s)", humantime::format_rfc3339_millis(t).to_string().replace('T', " ").replace('Z', " UTC"), ns as f64 / 1e9)
            };
            println!("Files:       {}", file.display());
            println!("Bag size:    {}", size(info.size_bytes));
            println!("Storage id:  mcap");
            println!("Compression: {}", if info.compression.is_empty() { "-".into() } else { info.compression.join(", ") });
            println!("Duration:    {d:.3} s");
            println!("Start:       {}", when(info.start_ns));
            println!("End:         {}", when(info.end_ns));
            println!("Messages:    {}", info.messages);
            if let Some(f) = &info.finding {
                println!("Finding:     {f}");
            }
            println!("Topics:");
            for t in &info.topics {
                let rate = if d > 0.0 { format!("{:.1} Hz", t.count as f64 / d) } else { "-".into() };
                println!("  {:<32} {:<40} {:>7} msgs  {rate}", t.topic, t.type_name, t.count);
            }
            finish(platoon::bag_eval::exit_code([info.finding.as_ref()]));
        }
        Cmd::Bag(BagCmd::Play {
            file,
            rate,
            clock,
            topics,
            remap,
            exclude,
            repeat,
            wait_for_subscribers,
            start_offset,
            delay,
            start_paused,
            playback_duration,
        }) => {
            let bag = platoon::bag_eval::open(&file)?;
            let remaps = remap
                .iter()
                .map(|r| r.split_once(":=").map(|(a, b)| (a.to_owned(), b.to_owned())).ok_or_else(|| anyhow::anyhow!("--remap `{r}`: expected FROM:=TO")))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let exclude = exclude.map(|r| regex::Regex::new(&r).map_err(|e| anyhow::anyhow!("--exclude `{r}`: {e}"))).transpose()?;
            let wait = match wait_for_subscribers {
                None => platoon::play::SubscriberWait::Present,
                Some(0.0) => platoon::play::SubscriberWait::Nobody,
                Some(timeout_s) => platoon::play::SubscriberWait::OnEveryTopic { timeout_s },
            };
            let opts = platoon::play::PlayOptions {
                rate,
                clock,
                topics,
                remaps,
                exclude,
                repeat,
                wait,
                start_offset_s: start_offset,
                delay_s: delay,
                start_paused,
                playback_duration_s: playback_duration,
            };
            let rt = tokio::runtime::Runtime::new()?;
            let counts = rt.block_on(async {
                tokio::select! {
                    r = platoon::play::play(&bag, &opts) => r.map(Some),
                    _ = tokio::signal::ctrl_c() => Ok(None),
                }
            })?;
            let counts = counts.unwrap_or_default();
            let topics: std::collections::BTreeSet<&String> = counts.published.keys().chain(counts.dropped.keys()).collect();
            for topic in topics {
                let n = |m: &std::collections::BTreeMap<String, u64>| m.get(topic).copied().unwrap_or(0);
                eprintln!("{topic}: {} messages published, {} dropped", n(&counts.published), n(&counts.dropped));
            }
            finish(platoon::bag_eval::exit_code([bag.finding.as_ref()]));
        }
        Cmd::Bag(BagCmd::Eval { files, json, gap_min, allow_different_lengths }) => {
            let window = MetricWindow { gap_min_m: gap_min, ..MetricWindow::default() };
            let evals =
                files.iter().map(|f| platoon::bag_eval::open(f).and_then(|b| platoon::bag_eval::evaluate(&b, window))).collect::<anyhow::Result<Vec<_>>>()?;
            if !allow_different_lengths && evals.iter().any(|e| e.steps != evals[0].steps) {
                let lengths: Vec<String> = evals.iter().map(|e| format!("{}: {} steps", e.file, e.steps)).collect();
                anyhow::bail!(
                    "the bags differ in length ({}), so their metrics do not compare; --allow-different-lengths compares them anyway",
                    lengths.join(", ")
                );
            }
            for e in evals.iter().filter(|e| e.missing_steps > 0) {
                let text =
                    format!("{}: {} of the steps up to its last have no state: the metrics are those of the {} it holds", e.file, e.missing_steps, e.steps);
                node_runtime::log::console(node_runtime::log::LogLevel::Warn, "bag eval", &text);
            }
            for e in &evals {
                platoon::bag_eval::warn_unreferenced(&e.file, e.unreferenced_states);
            }
            if json {
                println!("{}", serde_json::to_string(&evals)?);
            } else {
                print!("{}", platoon::bag_eval::render(&evals));
            }
            finish(platoon::bag_eval::exit_code(evals.iter().map(|e| e.finding.as_ref())));
        }
        Cmd::Bag(BagCmd::Plot { files, out }) => {
            let (mut runs, mut findings) = (Vec::new(), Vec::new());
            for f in &files {
                let bag = platoon::bag_eval::open(f)?;
                let name = f.file_stem().map_or_else(|| "bag".into(), |s| s.to_string_lossy().into_owned());
                let run = platoon::bag_eval::RecordedRun::from_bag(&bag)?;
                platoon::bag_eval::warn_unreferenced(&f.display().to_string(), run.unreferenced_states);
                runs.push((name, run));
                findings.push(bag.finding);
            }
            for f in platoon::plot::plot(&runs, &out)? {
                println!("{}", f.display());
            }
            // Drawn as far as the bags go, and ended as `bag eval` ends on them.
            finish(platoon::bag_eval::exit_code(findings.iter().map(Option::as_ref)));
        }
        Cmd::Bag(BagCmd::ReplayLearner { file, params, set, json }) => {
            let mut config = RunConfig { param_files: project_files(&params), ..Default::default() };
            if let Some(other) = set.iter().find(|s| !s.starts_with(&format!("{LEARNER_NODE}."))) {
                anyhow::bail!("--set `{other}`: the replay runs {LEARNER_NODE} alone; its parameters are {LEARNER_NODE}.PARAM=VALUE");
            }
            for s in &set {
                config.add_set(s)?;
            }
            let bag = platoon::bag_eval::open(&file)?;
            let r = platoon::bag_eval::replay_learner(&bag, config.resolve()?.learner()?)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: {} vehicle-steps replayed, {} retrains ({} accepted)",
                    r.file,
                    r.samples,
                    r.retrains.len(),
                    r.retrains.iter().filter(|s| s.accepted).count()
                );
                println!("MSE against the realized residual [(m/s)^2]:");
                println!("  replayed learner   {:.6}", r.mse_replayed_vs_realized);
                match r.mse_recorded_vs_realized {
                    Some(mse) => println!("  recorded residual  {mse:.6}"),
                    None => println!("  recorded residual  none: the bag holds no platoon/residual (a run without a learner)"),
                }
                println!("  no correction      {:.6}", r.mse_zero_vs_realized);
                if let (Some(mse), Some(max)) = (r.mse_replayed_vs_recorded, r.max_abs_replayed_vs_recorded) {
                    println!("replayed vs recorded residual: MSE {mse:.3e} (m/s)^2, max |diff| {max:.3e} m/s");
                }
            }
        }
        Cmd::PaperTable(PaperTableArgs { command: Some(PaperTableCmd::Merge { parts, out }), .. }) => {
            let loaded: Vec<(PathBuf, platoon::paper_table::TableShard)> = load_shards(&shard_files(&parts, "paper_shard")?)?;
            let merged = platoon::paper_table::TableShard::merge(&loaded)?;
            eprintln!("{} shard files", loaded.len());
            paper_table_results(&merged.tests, &merged.seeds, &merged.results, out)?;
        }
        Cmd::PaperTable(PaperTableArgs { command: None, seeds, out, scenario1, scenario2, params, jobs, shard }) => {
            let params = project_files(&if params.is_empty() { vec![PathBuf::from("params/reference_code.yaml")] } else { params });
            let base = RunConfig { param_files: params.clone(), ..Default::default() };
            let scenario_dir = project_file(Path::new("params/paper"));
            let tests = platoon::paper_table::paper_tests(&scenario_dir, scenario1.as_deref(), scenario2.as_deref());
            let seed_list: Vec<u32> = (1..=seeds).collect();
            let jobs = jobs.unwrap_or_else(sweep::cores);
            let started = Instant::now();
            let all = tests.len() * platoon::controllers::CONTROLLERS.len() * seed_list.len();
            let taken = shard.map_or(all, |s| (0..all).filter(|&i| s.takes(i)).count());
            let bar = sweep::progress_bar(taken);
            let runs = platoon::paper_table::run_part(&base, &tests, &seed_list, jobs, shard, |n| bar.set_position(n as u64));
            bar.finish_and_clear();
            let runs = runs?;
            eprintln!("{taken} runs in {:.1} s on {jobs} threads", started.elapsed().as_secs_f64());
            match (shard, out) {
                (Some(shard), Some(dir)) => {
                    let part =
                        platoon::paper_table::TableShard::new((&scenario_dir, scenario1.as_deref(), scenario2.as_deref()), &params, &seed_list, shard, &runs);
                    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
                    let file = dir.join(shard.file_name("paper_shard"));
                    std::fs::write(&file, serde_json::to_string_pretty(&part)?).with_context(|| format!("cannot write {}", file.display()))?;
                    eprintln!("shard {}/{} in {}; `platoon paper-table merge {}` joins the parts", shard.index, shard.count, file.display(), dir.display());
                }
                (_, out) => {
                    let results = platoon::paper_table::assemble(tests.len(), seed_list.len(), runs)?;
                    paper_table_results(&tests, &seed_list, &results, out)?;
                }
            }
        }
        Cmd::Tune(TuneArgs { command: Some(TuneCmd::Merge { parts, out, top }), .. }) => tune_merge(&parts, out, top)?,
        Cmd::Tune(TuneArgs { command: None, space, seeds, jobs, out, top, shard }) => {
            let space = space.expect("clap requires the space without a subcommand");
            tune(&project_file(&space), seeds, jobs.unwrap_or_else(sweep::cores), out, top, shard)?
        }
        Cmd::Param(ParamCmd::Generate { repo, check }) => {
            let changed = platoon::param_docs::generate(&repo, check)?;
            for path in &changed {
                println!("{} {}", if check { "differs:" } else { "wrote" }, path.display());
            }
            if check && !changed.is_empty() {
                anyhow::bail!("{} generated files differ from the parameter structs: run `platoon param generate`", changed.len());
            }
        }
        Cmd::Param(ParamCmd::Set { node, name, value, timeout }) => {
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(platoon::param_tool::set(&node, &name, &value, std::time::Duration::from_secs_f64(timeout)))?;
            println!("{node}: {name} = {value}");
        }
        Cmd::Param(ParamCmd::List { node, timeout }) => {
            let rt = tokio::runtime::Runtime::new()?;
            let params = rt.block_on(platoon::param_tool::list(&node, std::time::Duration::from_secs_f64(timeout)))?;
            for (name, value) in params {
                println!("{name}: {}", platoon::param_tool::yaml(&value));
            }
        }
        Cmd::Param(ParamCmd::Get { node, name, hide_type, timeout }) => {
            let rt = tokio::runtime::Runtime::new()?;
            let params = rt.block_on(platoon::param_tool::list(&node, std::time::Duration::from_secs_f64(timeout)))?;
            let Some((_, value)) = params.iter().find(|(n, _)| *n == name) else {
                anyhow::bail!("{node} has no parameter `{name}` (`platoon param list {node}` lists them)");
            };
            let text = platoon::param_tool::yaml(value);
            if hide_type {
                println!("{text}");
            } else {
                println!("{} value is: {text}", platoon::param_tool::type_name(value));
            }
        }
        Cmd::Param(ParamCmd::Dump { node, timeout }) => {
            let rt = tokio::runtime::Runtime::new()?;
            let params = rt.block_on(platoon::param_tool::list(&node, std::time::Duration::from_secs_f64(timeout)))?;
            print!("{}", platoon::param_tool::dump(&node, &params));
        }
        Cmd::Param(ParamCmd::Load { node, file, timeout }) => {
            let given = platoon::param_tool::from_file(&file, &node)?;
            let rt = tokio::runtime::Runtime::new()?;
            let results = rt.block_on(platoon::param_tool::set_all(&node, given, std::time::Duration::from_secs_f64(timeout)))?;
            let refused = results.iter().filter(|(_, r)| r.is_err()).count();
            for (name, result) in &results {
                match result {
                    Ok(()) => println!("Set parameter {name} successful"),
                    Err(reason) => println!("Set parameter {name} failed: {reason}"),
                }
            }
            if refused > 0 {
                anyhow::bail!("{node} refused {refused} of {} parameters of {}", results.len(), file.display());
            }
        }
        Cmd::Run(args) => run_cmd(args)?,
        Cmd::StringStability(args) => string_stability(args)?,
        Cmd::RoadTable(args) => road_table(args)?,
        Cmd::Security(cmd) => security(cmd)?,
    }
    Ok(())
}

fn road_table(args: RoadTableArgs) -> anyhow::Result<()> {
    use platoon::road_table::{replaced, tables};
    let mut config = args.runs.files();
    args.runs.apply_sets(&mut config)?;
    let started = Instant::now();
    let jobs = args.runs.jobs();
    let tables = tables(&config, project_file, jobs)?;
    eprintln!("{} runs in {:.1} s on {jobs} threads", platoon::road_table::run_count(), started.elapsed().as_secs_f64());
    let read = |path: &Path| std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()));
    match (args.write, args.check) {
        (Some(path), _) => {
            let text = read(&path)?;
            std::fs::write(&path, replaced(&text, &tables).with_context(|| path.display().to_string())?)
                .with_context(|| format!("cannot write {}", path.display()))?;
            eprintln!("wrote the tables into {}", path.display());
        }
        (None, Some(path)) => {
            let text = read(&path)?;
            let fresh = replaced(&text, &tables).with_context(|| path.display().to_string())?;
            if fresh != text {
                let differing: Vec<String> = text
                    .lines()
                    .zip(fresh.lines())
                    .enumerate()
                    .filter(|(_, (a, b))| a != b)
                    .take(5)
                    .map(|(i, (a, b))| format!("line {}: `{a}`, a fresh run: `{b}`", i + 1))
                    .collect();
                anyhow::bail!(
                    "{}: the road tables differ from a fresh run (`platoon road-table --write {}` updates them):\n{}",
                    path.display(),
                    path.display(),
                    differing.join("\n")
                );
            }
            eprintln!("{}: the road tables are a fresh run's", path.display());
        }
        (None, None) => println!("{tables}"),
    }
    Ok(())
}

fn string_stability(args: StringStabilityArgs) -> anyhow::Result<()> {
    use platoon::string_stability::{sweep, table, SweepSpec};
    let mut config = args.runs.files();
    if let Some(e) = args.error_model {
        config.set(SIM_NODE, "sim.error_model.kind", e.name());
    }
    args.runs.apply_sets(&mut config)?;
    let spec = SweepSpec {
        frequencies_hz: args.frequencies_hz,
        speed_mps: args.speed_mps,
        amplitude_mps: args.amplitude_mps,
        peak_acceleration_mps2: args.peak_acceleration_mps2,
        settle_s: args.settle_s,
        periods: args.periods,
        followers: args.followers,
        seed: args.seed,
    };
    let jobs = args.runs.jobs();
    let mut results = Vec::new();
    for controller in &args.controller {
        let swept = sweep(&config, controller, &spec, jobs).with_context(|| format!("string stability of {}", controller.name))?;
        results.push((*controller, swept));
    }
    if args.json {
        let all: Vec<&platoon::string_stability::Sweep> = results.iter().map(|(_, s)| s).collect();
        println!("{}", serde_json::to_string_pretty(&all)?);
    } else {
        for (c, swept) in &results {
            println!("{}", table(c, swept));
        }
    }
    if let Some(dir) = &args.plot {
        for file in platoon::plot::string_stability(&results, dir)? {
            eprintln!("wrote {}", file.display());
        }
    }
    Ok(())
}

fn security(cmd: SecurityCmd) -> anyhow::Result<()> {
    use node_runtime::security::Keystore;
    let made = match cmd {
        SecurityCmd::CreateKeystore { dir, valid_days } => vec![Keystore::create(dir, valid_days)?.root],
        SecurityCmd::CreateEnclave { dir, enclave, namespace, valid_days } => vec![Keystore::open(dir).create_enclave(&enclave, &namespace, valid_days)?],
        SecurityCmd::CreateEnclaves { dir, namespace, valid_days } => Keystore::open(dir).create_run_enclaves(&namespace, valid_days)?,
        SecurityCmd::CreateRobotKey { file } => {
            platoon_plant::robots::link::LinkKey::create(&file)?;
            vec![file]
        }
    };
    for path in made {
        println!("{}", path.display());
    }
    Ok(())
}

/// One controller's run, checked before any run starts.
struct Prepared {
    controller: &'static Controller,
    config: RunConfig,
    params: platoon::config::RunParams,
    sim: Option<platoon_plant::SimCore>,
    scenario: platoon_plant::scenario::Scenario,
    steps: u64,
    plant: Plant,
    bag: Option<platoon::launch::Recording>,
}

/// What a run gave.
struct Outcome {
    controller: &'static Controller,
    metrics: RunMetrics,
    record: RunRecord,
    wall_s: f64,
    seen: Option<Observations>,
    /// The bag, where it was written.
    bag: Option<PathBuf>,
    steps: u64,
}

/// The configuration every controller of a `platoon run` shares.
fn base_config(args: &RunArgs) -> anyhow::Result<RunConfig> {
    let mut config = RunConfig { param_files: project_files(&args.params), ..Default::default() };
    for level in &args.log_level {
        let argv = ["platoon", "--ros-args", "--log-level", level].map(String::from);
        ros2args::parse_ros2_args(&argv).map_err(|e| anyhow::anyhow!("--log-level `{level}`: {e}"))?;
        config.log_levels.push(level.clone());
    }
    if let Some(r) = &args.reference {
        let path = std::fs::canonicalize(r).unwrap_or_else(|_| r.clone());
        config.set(SIM_NODE, "scenario.reference_csv", &serde_json::to_string(&path.display().to_string())?);
    }
    if let Some(e) = args.error_model {
        config.set(SIM_NODE, "sim.error_model.kind", e.name());
    }
    if let Some(s) = args.seed {
        config.set(SIM_NODE, "sim.seed", &s.to_string());
        config.set(LEARNER_NODE, "seed", &s.to_string());
    }
    for s in &args.set {
        config.add_set(s)?;
    }
    Ok(config)
}

/// Checks one controller's run as far as it can be without running it.
fn prepare(args: &RunArgs, mut config: RunConfig, controller: &'static Controller, bag: Option<platoon::launch::Recording>) -> anyhow::Result<Prepared> {
    let (params, sim, scenario, steps, plant) = match args.plant {
        PlantKind::Sim => {
            if args.emulator.is_some() {
                anyhow::bail!("--emulator serves robots: add --plant robots");
            }
            let params = config.prepare(controller)?;
            let sim = params.sim()?;
            let (scenario, steps) = (sim.scenario().clone(), sim.steps());
            (params, Some(sim), scenario, steps, Plant::Sim)
        }
        PlantKind::Robots => {
            if args.reference.is_some() || args.error_model.is_some() {
                anyhow::bail!("--plant robots: drop --reference and --error-model (the reference is the bridge's, the errors the robots')");
            }
            if controller.oracle {
                anyhow::bail!("--controller {} reads the simulator's error map: simulator runs only", controller.name);
            }
            config.add_controller(controller);
            let params = config.resolve()?;
            let bridge = params.bridge()?;
            let need = params.mpc.reference_len();
            if bridge.reference.preview_steps < need {
                anyhow::bail!(
                    "robot_bridge_node reference.preview_steps = {}, but platoon_mpc_node needs {need} reference entries",
                    bridge.reference.preview_steps
                );
            }
            let emulator = args
                .emulator
                .as_ref()
                .map(|e| std::fs::canonicalize(project_file(e)).map_err(|err| anyhow::anyhow!("--emulator {}: {err}", e.display())))
                .transpose()?;
            if let Some(file) = &emulator {
                let robots = EmulatorConfig::load(file)?.robots.len();
                if robots != bridge.robot_start_m.len() {
                    anyhow::bail!(
                        "--emulator {} serves {robots} robots, but robot_bridge_node drives {} (robot_start_m)",
                        file.display(),
                        bridge.robot_start_m.len()
                    );
                }
            }
            let (scenario, steps) = (bridge.scenario()?, bridge.steps() as u64);
            (params, None, scenario, steps, Plant::Robots { emulator })
        }
    };
    let metric_from = MetricWindow::default().first_step;
    if steps <= metric_from {
        anyhow::bail!(
            "{}: {steps} steps, but the metrics count from step {metric_from}: give a longer reference ({} rows less the preview)",
            scenario.source,
            scenario.len()
        );
    }
    // The problem of this platoon set up once, as the MPC's first step will.
    params.mpc()?.prepare(scenario.followers.len(), scenario.dt_s).map_err(|e| params.blame_mpc(&e))?;
    // Checked here even for DDS runs, so a bad learner parameter stops nothing midway.
    if controller.learns() {
        params.learner()?;
    }
    Ok(Prepared { controller, config, params, sim, scenario, steps, plant, bag })
}

/// The bags of a run of `controllers`: none with --no-record; one per controller, named
/// after it where there are several.
fn bag_paths(args: &RunArgs, controllers: &[&'static Controller]) -> anyhow::Result<Vec<Option<platoon::launch::Recording>>> {
    if args.no_record {
        return Ok(vec![None; controllers.len()]);
    }
    let Some(given) = args.record.clone().flatten() else {
        return reserve_default_bags(controllers);
    };
    let mut bags = Vec::new();
    for c in controllers {
        let path = match controllers.len() {
            1 => given.clone(),
            _ => given.with_file_name(format!("{}_{}.mcap", given.file_stem().unwrap_or_default().to_string_lossy(), c.name)),
        };
        if path.exists() && !args.overwrite {
            anyhow::bail!("{}: the bag exists already; give another --record name, or add --overwrite", path.display());
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty() && !d.exists()) {
            std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.display()))?;
        }
        bags.push(Some(platoon::launch::Recording { path, overwrite: args.overwrite, title: String::new() }));
    }
    Ok(bags)
}

/// The bags of a run: where a run ends before it writes one (a refused parameter, a node
/// that cannot start), the empty file that reserved its name is removed.
struct Reserved(Vec<std::path::PathBuf>);

impl Drop for Reserved {
    fn drop(&mut self) {
        for path in &self.0 {
            if std::fs::metadata(path).is_ok_and(|m| m.len() == 0) {
                std::fs::remove_file(path).ok();
            }
        }
    }
}

/// The default bags of a run: the first default name whose files (one per controller, named
/// after it where there are several) are all free, each created empty at once so that a
/// run started in the same second takes the next name; the run writes over them.
fn reserve_default_bags(controllers: &[&'static Controller]) -> anyhow::Result<Vec<Option<platoon::launch::Recording>>> {
    let dir = std::path::Path::new("bags");
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.display()))?;
    'names: for stem in platoon_bag::recorder::default_stems(std::time::SystemTime::now()) {
        let mut bags = Vec::new();
        for c in controllers {
            let path = std::path::PathBuf::from(if controllers.len() == 1 { format!("{stem}.mcap") } else { format!("{stem}_{}.mcap", c.name) });
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(_) => bags.push(Some(platoon::launch::Recording { path, overwrite: true, title: String::new() })),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    // Taken: give back what this name reserved, and try the next.
                    bags.iter().flatten().for_each(|b: &platoon::launch::Recording| drop(std::fs::remove_file(&b.path)));
                    continue 'names;
                }
                Err(e) => anyhow::bail!("{}: cannot create the bag: {e}", path.display()),
            }
        }
        return Ok(bags);
    }
    unreachable!("the default names do not end")
}

/// Runs one prepared run, in this process or as ROS 2 nodes.
fn execute(args: &RunArgs, run: Prepared, rt: Option<&tokio::runtime::Runtime>) -> anyhow::Result<Outcome> {
    let Prepared { controller, config, params, sim, scenario, steps, plant, bag } = run;
    // The bag says what was run, and its figures are titled so.
    let bag = bag.map(|b| platoon::launch::Recording { title: format!("{} on {}", controller.label, scenario.source), ..b });
    let learner = if controller.learns() { Some(params.learner()?) } else { None };
    let started = Instant::now();
    let (record, seen) = match (sim, &plant, rt) {
        (Some(sim), _, None) => (pipeline::run(sim, params.mpc()?, learner)?, None),
        (None, Plant::Robots { emulator }, None) => {
            // Without a file, default robots where the bridge expects them.
            let bridge = params.bridge()?;
            let robots = match emulator {
                Some(file) => EmulatorConfig::load(file)?,
                None => EmulatorConfig::with_robots_at(&bridge.robot_start_m),
            };
            (pipeline::run_robots(bridge, robots, params.mpc()?, learner)?, None)
        }
        (_, _, Some(rt)) => {
            let (record, seen) = rt.block_on(async {
                let mut bag = bag.clone();
                let mut attempt = 1;
                loop {
                    match platoon::launch::run_dds(&config, &plant, steps, &args.namespace, controller, bag.as_ref(), args.external_subscribers).await {
                        Err(e) if attempt < platoon::launch::START_ATTEMPTS && e.downcast_ref::<platoon::launch::StartHeld>().is_some() => {
                            attempt += 1;
                            let text = format!("{e}: starting the run again ({attempt} of {})", platoon::launch::START_ATTEMPTS);
                            node_runtime::log::console(node_runtime::log::LogLevel::Warn, "launch", &text);
                            // The bag the held start began is this run's own.
                            if let Some(b) = bag.as_mut() {
                                b.overwrite = true;
                            }
                        }
                        result => break result,
                    }
                }
            })?;
            (record, Some(seen))
        }
        (None, Plant::Sim, None) => unreachable!("a simulator run has its simulator"),
    };
    let wall_s = started.elapsed().as_secs_f64();
    let window = MetricWindow { gap_min_m: params.mpc.gap_min_m, ..MetricWindow::default() };
    let metrics = metrics::evaluate(&record.states, &scenario, window);
    // An in-process run writes its bag now; a failure is reported after the metrics.
    let bag = match (&seen, bag) {
        (None, Some(b)) => match platoon::run_bag::write(&b, &record, &scenario, params.mpc.reference_len()) {
            Ok(_) => Some(b.path),
            Err(e) => {
                eprintln!("error: {e}");
                None
            }
        },
        (_, b) => b.map(|b| b.path),
    };
    Ok(Outcome { controller, metrics, record, wall_s, seen, bag, steps })
}

/// `platoon run`: check every controller's run, run them in turn, report, and end with
/// the exit code of the worst (a collision, a signal, an incomplete recording).
fn run_cmd(args: RunArgs) -> anyhow::Result<()> {
    if args.in_process
        && (args.namespace != "/" || args.external_subscribers > 0 || args.isolate_network || !args.log_level.is_empty() || args.secure.is_some())
    {
        anyhow::bail!("--namespace, --external-subscribers, --isolate-network, --secure and --log-level concern DDS runs: drop them or --in-process");
    }
    let mut controllers = args.controller.clone();
    controllers.dedup();
    let base = base_config(&args)?;
    let bags = bag_paths(&args, &controllers)?;
    let _reserved = Reserved(bags.iter().flatten().map(|b| b.path.clone()).collect());
    // Everything checked before anything starts.
    let runs = controllers.iter().zip(bags).map(|(&c, bag)| prepare(&args, base.clone(), c, bag)).collect::<anyhow::Result<Vec<_>>>()?;
    let first = &runs[0];
    let outside = first.scenario.speeds_outside(first.params.mpc.speed_min_mps, first.params.mpc.speed_max_mps);
    for w in &outside {
        eprintln!("warning: {}: {w}: the MPC keeps its speed bounds, so it cannot follow it there", first.scenario.source);
    }
    for w in first.scenario.accelerations_outside(first.params.mpc.accel_min_mps2, first.params.mpc.accel_max_mps2) {
        eprintln!("warning: {}: {w}: the MPC keeps its acceleration bounds (comfort limits), so it cannot follow it there", first.scenario.source);
    }
    if !outside.is_empty() && args.plant == PlantKind::Robots {
        eprintln!(
            "warning: the MPC's parameters are for cars; robots need theirs: --params params/robots_platoon.yaml (and params/robots_single.yaml for one robot)"
        );
    }
    let mut throwaway = None;
    let rt = if args.in_process {
        None
    } else {
        if args.isolate_network {
            // Before any thread starts: threads and nodes then all live in it.
            platoon::launch::isolate_network()?;
        }
        if let Some(keystore) = &args.secure {
            // Before the runtime's threads exist: it is set in the environment, where the
            // launcher's nodes and every node it starts read it.
            throwaway = platoon::secure::secure_run(keystore.as_deref(), &args.namespace)?;
        }
        Some(tokio::runtime::Runtime::new()?)
    };
    let mut outcomes = Vec::new();
    for run in runs {
        let outcome = execute(&args, run, rt.as_ref())?;
        let stopped = outcome.seen.as_ref().is_some_and(|s| s.stopped_by.is_some());
        outcomes.push(outcome);
        if stopped {
            break;
        }
    }
    if let [one] = &outcomes[..] {
        if args.json {
            println!("{}", run_json(one));
        } else {
            report(one);
        }
    } else if args.json {
        println!("{}", serde_json::Value::Array(outcomes.iter().map(run_json).collect()));
    } else {
        compare(&outcomes);
    }
    let recorded = outcomes.iter().filter(|o| o.bag.is_some()).count();
    let bag_failed = outcomes.iter().any(|o| o.seen.is_none() && o.bag.is_none()) && !args.no_record;
    for o in &outcomes {
        if o.metrics.collisions > 0 {
            anyhow::bail!(
                "{}: {} follower-steps touching or past the vehicle ahead (gap <= {} m; min gap {:.2} m): the run collided",
                o.controller.name,
                o.metrics.collisions,
                o.metrics.vehicle_length_m,
                o.metrics.min_gap_m
            );
        }
    }
    for o in &outcomes {
        if let Some(signal) = o.seen.as_ref().and_then(|s| s.stopped_by) {
            if let Some(e) = o.seen.as_ref().and_then(|s| s.recording_error.as_ref()) {
                eprintln!("the recording is incomplete: {e}");
            }
            eprintln!("stopped by {}: {} of {} steps", signal.name(), o.record.states.len(), o.steps);
            // exit skips the destructors: the run's own keystore goes first.
            drop(throwaway);
            std::process::exit(signal.exit_code());
        }
    }
    if let Some(e) = outcomes.iter().find_map(|o| o.seen.as_ref().and_then(|s| s.recording_error.clone())) {
        anyhow::bail!("the run completed but its recording is incomplete: {e}");
    }
    if bag_failed {
        anyhow::bail!("the run completed but only {recorded} of {} bags were written", outcomes.len());
    }
    Ok(())
}

/// `platoon tune`: load and check the space, run it (or its part `shard`) with a progress
/// bar, then rank and write (or write the part's shard file).
fn tune(path: &Path, seeds: u32, jobs: usize, out: Option<PathBuf>, top: usize, shard: Option<platoon::sweep::Shard>) -> anyhow::Result<()> {
    use platoon::tune;
    let space = tune::Space::load(path)?;
    let configs = space.configurations()?;
    space.check(&configs)?;
    let taken: Vec<tune::Configuration> = configs.iter().enumerate().filter(|(i, _)| shard.is_none_or(|s| s.takes(*i))).map(|(_, c)| c.clone()).collect();
    let seed_list: Vec<u32> = (1..=seeds).collect();
    let runs = taken.len() * space.scenarios.len().max(1) * seed_list.len();
    let part = shard.map_or_else(String::new, |s| format!(" (shard {}/{} of {} configurations)", s.index, s.count, configs.len()));
    eprintln!(
        "{}: {} configuration(s){part} x {} scenario(s) x {} seed(s) = {runs} runs on {jobs} threads",
        path.display(),
        taken.len(),
        space.scenarios.len().max(1),
        seed_list.len()
    );
    let bar = sweep::progress_bar(runs);
    let started = Instant::now();
    let evals = space.evaluate(&taken, &seed_list, jobs, |n| bar.set_position(n as u64));
    bar.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    let dir = out.unwrap_or_else(|| Path::new("tuning").join(path.file_stem().unwrap_or_default()));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    eprintln!("{runs} runs in {elapsed:.1} s ({:.2} configurations/s)", taken.len() as f64 / elapsed);
    match shard {
        Some(shard) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read the space file {}", path.display()))?;
            let file = dir.join(shard.file_name("shard"));
            let part = tune::ShardFile::new(&space, text, &seed_list, shard, configs.len(), &evals);
            std::fs::write(&file, serde_json::to_string_pretty(&part)?).with_context(|| format!("cannot write {}", file.display()))?;
            eprintln!("shard {}/{} in {}; `platoon tune merge {}` joins the parts", shard.index, shard.count, file.display(), dir.display());
            Ok(())
        }
        None => tune_results(&space, &configs, &evals, &seed_list, &dir, top),
    }
}

/// The shard files of a sweep of `kind` (`shard`, `paper_shard`) that `parts` give: the files
/// themselves, or every `KIND_K_of_N.json` in the folders.
fn shard_files(parts: &[PathBuf], kind: &str) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for p in parts {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot read {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(&format!("{kind}_")) && n.ends_with(".json")))
                .collect();
            if found.is_empty() {
                anyhow::bail!("{}: no {kind}_K_of_N.json files", p.display());
            }
            found.sort();
            files.extend(found);
        } else {
            files.push(p.clone());
        }
    }
    Ok(files)
}

/// Each of `files` read as a shard file of type `T`.
fn load_shards<T: serde::de::DeserializeOwned>(files: &[PathBuf]) -> anyhow::Result<Vec<(PathBuf, T)>> {
    files
        .iter()
        .map(|f| {
            let text = std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?;
            let part = serde_json::from_str(&text).with_context(|| format!("{}: not a shard file of this sweep", f.display()))?;
            Ok((f.clone(), part))
        })
        .collect()
}

/// Prints the paper's table of `results` and writes table.md and results.csv to `out`.
fn paper_table_results(
    tests: &[platoon::paper_table::Test],
    seeds: &[u32],
    results: &[Vec<Vec<platoon_plant::metrics::ErrorMetrics>>],
    out: Option<PathBuf>,
) -> anyhow::Result<()> {
    let (md, csv) = platoon::paper_table::render(tests, seeds, results);
    println!("{md}");
    if let Some(dir) = out {
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        std::fs::write(dir.join("table.md"), &md)?;
        std::fs::write(dir.join("results.csv"), &csv)?;
    }
    Ok(())
}

/// `platoon tune merge`: the shard files of `parts` (folders or files) joined and ranked.
fn tune_merge(parts: &[PathBuf], out: Option<PathBuf>, top: usize) -> anyhow::Result<()> {
    let loaded: Vec<(PathBuf, platoon::tune::ShardFile)> = load_shards(&shard_files(parts, "shard")?)?;
    let platoon::tune::Merged { space, seeds, configs, evals } = platoon::tune::ShardFile::merge(&loaded)?;
    let dir = out.unwrap_or_else(|| parts[0].clone());
    let dir = if dir.is_file() { dir.parent().map(Path::to_owned).unwrap_or_default() } else { dir };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    eprintln!("{} shard files, {} configurations", loaded.len(), configs.len());
    tune_results(&space, &configs, &evals, &seeds, &dir, top)
}

/// Ranks evaluated configurations; prints the best `top` and writes results.csv, table.md
/// and best.param.yaml to `dir`.
fn tune_results(
    space: &platoon::tune::Space,
    configs: &[platoon::tune::Configuration],
    evals: &[platoon::tune::Evaluation],
    seeds: &[u32],
    dir: &Path,
    top: usize,
) -> anyhow::Result<()> {
    use platoon::tune;
    let order = tune::ranking(evals);
    let table = tune::table(space, configs, evals, &order, top);
    println!("{table}");
    let write = |name: &str, text: &str| {
        let file = dir.join(name);
        std::fs::write(&file, text).with_context(|| format!("cannot write {}", file.display()))
    };
    write("results.csv", &tune::csv(space, configs, evals, &order)?)?;
    write("table.md", &table)?;
    eprintln!("every result in {}", dir.join("results.csv").display());
    let best = order[0];
    if evals[best].error.is_some() || !evals[best].feasible {
        anyhow::bail!("no configuration satisfies the constraints and runs (see {})", dir.join("results.csv").display());
    }
    write("best.param.yaml", &tune::best_param_file(space, &configs[best], &evals[best], seeds)?)?;
    eprintln!("best: configuration {} ({}); parameters in {}", best + 1, space.summary(&configs[best]), dir.join("best.param.yaml").display());
    Ok(())
}
