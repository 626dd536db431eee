//! Message types of the PERL platoon nodes.
//!
//! Each Rust type mirrors one `.msg` file: this crate's own in `msg/` (the folder is also a
//! genuine ROS 2 interface package, `platoon_msgs`), the standard ones it uses in `ros_std/`.
//! Field order is the `.msg` order because CDR serializes fields in declaration order.
//! `tests/msg_files.rs` checks every type against its file, field for field.

pub mod type_hash;

use serde::{Deserialize, Serialize};

/// The `.msg` type of one field, as a ROS 2 interface file writes it.
pub trait RosField {
    /// E.g. `float64`, `string`, `std_msgs/Header`, `VehicleState[]`.
    fn ros_type() -> String;
}

/// A ROS 2 message type with its fully qualified name and `.msg` definition.
pub trait RosMessage: Serialize + serde::de::DeserializeOwned + Clone + Default + std::fmt::Debug + 'static {
    /// Fully qualified type name, e.g. `platoon_msgs/msg/PlatoonState`.
    const TYPE_NAME: &'static str;
    /// Text of the `.msg` file (comments included).
    const DEFINITION: &'static str;
    /// Field names and `.msg` types in declaration order.
    fn fields() -> Vec<(&'static str, String)>;
}

macro_rules! primitive {
    ($($t:ty => $name:literal),* $(,)?) => {
        $(impl RosField for $t { fn ros_type() -> String { $name.to_string() } })*
    };
}
primitive!(bool => "bool", u8 => "uint8", u32 => "uint32", i32 => "int32", u64 => "uint64",
           i64 => "int64", f64 => "float64", String => "string");

impl<T: RosField> RosField for Vec<T> {
    fn ros_type() -> String {
        format!("{}[]", T::ros_type())
    }
}

/// Defines a message struct, its [`RosMessage`] impl and its [`RosField`] impl.
/// The `.msg` file is embedded so that schemas (MCAP, type descriptions) use the same text.
macro_rules! ros_message {
    ($(#[$meta:meta])* $type_name:literal, $file:literal,
     pub struct $name:ident { $($(#[$fmeta:meta])* pub $field:ident : $fty:ty),* $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
        pub struct $name { $($(#[$fmeta])* pub $field: $fty),* }

        impl RosMessage for $name {
            const TYPE_NAME: &'static str = $type_name;
            const DEFINITION: &'static str = include_str!(concat!("../", $file));
            fn fields() -> Vec<(&'static str, String)> {
                // A field named like a Rust keyword is a raw identifier (`r#type`).
                vec![$((stringify!($field).trim_start_matches("r#"), <$fty as RosField>::ros_type())),*]
            }
        }

        impl RosField for $name {
            fn ros_type() -> String {
                // `pkg/msg/Type` is written `pkg/Type` inside a .msg file.
                $type_name.replace("/msg/", "/")
            }
        }
    };
}

ros_message! {
    /// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the epoch (or since the
    /// start of a simulation when `use_sim_time` is set).
    "builtin_interfaces/msg/Time", "ros_std/builtin_interfaces__Time.msg",
    pub struct Time {
        pub sec: i32,
        pub nanosec: u32,
    }
}

impl Time {
    /// The time `nanos` nanoseconds after zero; saturates outside the `i32` seconds range.
    pub fn from_nanos(nanos: i64) -> Self {
        let sec = nanos.div_euclid(1_000_000_000);
        let nanosec = nanos.rem_euclid(1_000_000_000) as u32;
        Time { sec: sec.clamp(i32::MIN as i64, i32::MAX as i64) as i32, nanosec }
    }

    /// Nanoseconds since zero.
    pub fn to_nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

ros_message! {
    /// `std_msgs/msg/Header`.
    "std_msgs/msg/Header", "ros_std/std_msgs__Header.msg",
    pub struct Header {
        pub stamp: Time,
        pub frame_id: String,
    }
}

ros_message! {
    /// `rosgraph_msgs/msg/Clock`, the message of `/clock` under `use_sim_time`.
    "rosgraph_msgs/msg/Clock", "ros_std/rosgraph_msgs__Clock.msg",
    pub struct Clock {
        pub clock: Time,
    }
}

ros_message! {
    /// `rcl_interfaces/msg/Log`, the message of `/rosout` (defined here so bags can carry
    /// its schema).
    "rcl_interfaces/msg/Log", "ros_std/rcl_interfaces__Log.msg",
    pub struct Log {
        pub stamp: Time,
        pub level: u8,
        pub name: String,
        pub msg: String,
        pub file: String,
        pub function: String,
        pub line: u32,
    }
}

impl Log {
    pub const DEBUG: u8 = 10;
    pub const INFO: u8 = 20;
    pub const WARN: u8 = 30;
    pub const ERROR: u8 = 40;
    pub const FATAL: u8 = 50;
}

ros_message! {
    /// `rcl_interfaces/msg/ParameterValue`; `type` is the `ParameterType` of the one value
    /// field that is set (1 bool, 2 integer, 3 double, 4 string, 5 bytes, 6-9 arrays).
    "rcl_interfaces/msg/ParameterValue", "ros_std/rcl_interfaces__ParameterValue.msg",
    pub struct ParameterValue {
        pub r#type: u8,
        pub bool_value: bool,
        pub integer_value: i64,
        pub double_value: f64,
        pub string_value: String,
        pub byte_array_value: Vec<u8>,
        pub bool_array_value: Vec<bool>,
        pub integer_array_value: Vec<i64>,
        pub double_array_value: Vec<f64>,
        pub string_array_value: Vec<String>,
    }
}

ros_message! {
    /// `rcl_interfaces/msg/Parameter`.
    "rcl_interfaces/msg/Parameter", "ros_std/rcl_interfaces__Parameter.msg",
    pub struct Parameter {
        pub name: String,
        pub value: ParameterValue,
    }
}

ros_message! {
    /// `rcl_interfaces/msg/ParameterEvent`, the message of `/parameter_events` (defined
    /// here so bags can carry the parameter changes of a run).
    "rcl_interfaces/msg/ParameterEvent", "ros_std/rcl_interfaces__ParameterEvent.msg",
    pub struct ParameterEvent {
        pub stamp: Time,
        pub node: String,
        pub new_parameters: Vec<Parameter>,
        pub changed_parameters: Vec<Parameter>,
        pub deleted_parameters: Vec<Parameter>,
    }
}

ros_message! {
    /// `diagnostic_msgs/msg/KeyValue`.
    "diagnostic_msgs/msg/KeyValue", "ros_std/diagnostic_msgs__KeyValue.msg",
    pub struct KeyValue {
        pub key: String,
        pub value: String,
    }
}

ros_message! {
    /// `diagnostic_msgs/msg/DiagnosticStatus`; `level` is one of the `LEVEL_*` constants.
    "diagnostic_msgs/msg/DiagnosticStatus", "ros_std/diagnostic_msgs__DiagnosticStatus.msg",
    pub struct DiagnosticStatus {
        pub level: u8,
        pub name: String,
        pub message: String,
        pub hardware_id: String,
        pub values: Vec<KeyValue>,
    }
}

impl DiagnosticStatus {
    pub const LEVEL_OK: u8 = 0;
    pub const LEVEL_WARN: u8 = 1;
    pub const LEVEL_ERROR: u8 = 2;
    pub const LEVEL_STALE: u8 = 3;
}

ros_message! {
    /// `diagnostic_msgs/msg/DiagnosticArray`, the message of `/diagnostics`.
    "diagnostic_msgs/msg/DiagnosticArray", "ros_std/diagnostic_msgs__DiagnosticArray.msg",
    pub struct DiagnosticArray {
        pub header: Header,
        pub status: Vec<DiagnosticStatus>,
    }
}

ros_message! {
    /// Measured state of one follower at one control step.
    "platoon_msgs/msg/VehicleState", "msg/VehicleState.msg",
    pub struct VehicleState {
        /// 1 is the first follower behind the leader.
        pub id: u32,
        /// [m]
        pub position_m: f64,
        /// [m/s]
        pub speed_mps: f64,
        /// [m/s^2]
        pub acceleration_mps2: f64,
        /// Speed the actuator produced during the previous step [m/s].
        pub actuator_speed_mps: f64,
        /// Speed command applied during the previous step (physics + residual) [m/s].
        pub applied_command_mps: f64,
        /// Residual part of that command [m/s].
        pub residual_mps: f64,
        /// Measured distance to the vehicle ahead [m]; NaN when not measured.
        pub gap_ahead_m: f64,
        /// The plant's braking rule lowered the command of the previous step (to
        /// `applied_command_mps`).
        pub safety_braked: bool,
        /// The measurement is not current.
        pub stale: bool,
        /// When it was measured (the header's stamp unless it came late; zero: not given).
        pub measured: Time,
    }
}

impl VehicleState {
    /// When it was measured [ns]: `measured`, or `header_stamp` where that is not given
    /// (zero on a state that is not stale, as a publisher that does not know the field leaves
    /// it; a stale one may be of time zero, a simulation's first step).
    pub fn measured_ns(&self, header_stamp: &Time) -> i64 {
        if self.measured == Time::default() && !self.stale {
            header_stamp.to_nanos()
        } else {
            self.measured.to_nanos()
        }
    }
}

ros_message! {
    /// States of all followers at control step `step`.
    "platoon_msgs/msg/PlatoonState", "msg/PlatoonState.msg",
    pub struct PlatoonState {
        pub header: Header,
        pub step: u64,
        pub vehicles: Vec<VehicleState>,
    }
}

ros_message! {
    /// Reference of one vehicle over a preview window, one entry per control step.
    "platoon_msgs/msg/VehicleReference", "msg/VehicleReference.msg",
    pub struct VehicleReference {
        /// 0 is the leader, 1..I the followers.
        pub id: u32,
        /// [m]
        pub position_m: Vec<f64>,
        /// [m/s]
        pub speed_mps: Vec<f64>,
        /// [m/s^2]
        pub acceleration_mps2: Vec<f64>,
    }
}

ros_message! {
    /// Reference of the platoon for steps `step .. step + len`.
    "platoon_msgs/msg/PlatoonReference", "msg/PlatoonReference.msg",
    pub struct PlatoonReference {
        pub header: Header,
        pub step: u64,
        /// Control period [s].
        pub dt_s: f64,
        pub leader: VehicleReference,
        pub followers: Vec<VehicleReference>,
        /// The closed track's length [m] (ahead of the first follower is the last, a lap
        /// on); 0 on an open road (ahead of it is the leader).
        pub ring_length_m: f64,
        /// Positions are fronts; a follower this close to the front ahead touches it [m].
        pub vehicle_length_m: f64,
    }
}

ros_message! {
    /// Physics (MPC) speed commands at control step `step`.
    "platoon_msgs/msg/PlatoonCommand", "msg/PlatoonCommand.msg",
    pub struct PlatoonCommand {
        pub header: Header,
        pub step: u64,
        /// Per follower [m/s].
        pub speed_command_mps: Vec<f64>,
        /// One of the `STATUS_*` constants.
        pub solver_status: u8,
        pub iterations: u32,
        /// [s]
        pub solve_time_s: f64,
        /// The commands are the documented fallback, not a solution.
        pub fallback: bool,
        /// Per follower: the command brakes at the MPC's a_min; the plant then applies
        /// only a residual that lowers the command. Empty: false for all.
        pub full_braking: Vec<bool>,
        /// Per follower: the command brakes harder than a_min, where a_min could not keep
        /// the gap. Empty: false for all.
        pub emergency_braking: Vec<bool>,
        /// Planned inputs [m/s], follower by follower, each from step `plan_step`; empty:
        /// none (the vehicle holds `speed_command_mps`).
        pub plan_mps: Vec<f64>,
        pub plan_step: u64,
    }
}

impl PlatoonReference {
    /// Entries (steps k, k+1, ...) that every vehicle's reference carries.
    pub fn preview_len(&self) -> usize {
        std::iter::once(&self.leader)
            .chain(&self.followers)
            .map(|v| v.position_m.len().min(v.speed_mps.len()).min(v.acceleration_mps2.len()))
            .min()
            .unwrap_or(0)
    }
}

impl PlatoonCommand {
    pub const STATUS_SOLVED: u8 = 0;
    pub const STATUS_ALMOST_SOLVED: u8 = 1;
    pub const STATUS_MAX_ITERATIONS: u8 = 2;
    pub const STATUS_INFEASIBLE: u8 = 3;
    pub const STATUS_NUMERICAL_ERROR: u8 = 4;
    pub const STATUS_INVALID_INPUT: u8 = 5;
    /// Solved with the speed and gap bounds made soft (the hard problem was infeasible).
    pub const STATUS_RELAXED: u8 = 6;
}

ros_message! {
    /// Learned residual speed correction at control step `step`.
    "platoon_msgs/msg/ResidualCorrection", "msg/ResidualCorrection.msg",
    pub struct ResidualCorrection {
        pub header: Header,
        pub step: u64,
        /// Per follower [m/s].
        pub residual_mps: Vec<f64>,
        pub model_version: u64,
    }
}

ros_message! {
    /// Outcome of one retrain of the residual learner.
    "platoon_msgs/msg/LearnerStatus", "msg/LearnerStatus.msg",
    pub struct LearnerStatus {
        pub header: Header,
        pub step: u64,
        pub model_version: u64,
        pub samples: u32,
        /// [(m/s)^2]
        pub train_loss: f64,
        /// [(m/s)^2]
        pub validation_loss: f64,
        pub epochs: u32,
        /// [s]
        pub train_time_s: f64,
        pub accepted: bool,
        pub reason: String,
    }
}

/// Constants (`NAME=value` lines) of the Rust types, to check against the `.msg` files.
pub fn constants(type_name: &str) -> Vec<(&'static str, u8)> {
    match type_name {
        "platoon_msgs/msg/PlatoonCommand" => vec![
            ("STATUS_SOLVED", PlatoonCommand::STATUS_SOLVED),
            ("STATUS_ALMOST_SOLVED", PlatoonCommand::STATUS_ALMOST_SOLVED),
            ("STATUS_MAX_ITERATIONS", PlatoonCommand::STATUS_MAX_ITERATIONS),
            ("STATUS_INFEASIBLE", PlatoonCommand::STATUS_INFEASIBLE),
            ("STATUS_NUMERICAL_ERROR", PlatoonCommand::STATUS_NUMERICAL_ERROR),
            ("STATUS_INVALID_INPUT", PlatoonCommand::STATUS_INVALID_INPUT),
            ("STATUS_RELAXED", PlatoonCommand::STATUS_RELAXED),
        ],
        "rcl_interfaces/msg/Log" => vec![("DEBUG", Log::DEBUG), ("INFO", Log::INFO), ("WARN", Log::WARN), ("ERROR", Log::ERROR), ("FATAL", Log::FATAL)],
        "diagnostic_msgs/msg/DiagnosticStatus" => vec![
            ("OK", DiagnosticStatus::LEVEL_OK),
            ("WARN", DiagnosticStatus::LEVEL_WARN),
            ("ERROR", DiagnosticStatus::LEVEL_ERROR),
            ("STALE", DiagnosticStatus::LEVEL_STALE),
        ],
        _ => vec![],
    }
}

/// Calls macro `$m` with every message type this crate defines, as a comma-separated list
/// of type paths, so that a table or a test over all of them stays complete.
#[macro_export]
macro_rules! for_all_messages {
    ($m:ident) => {
        $m!(
            $crate::Time,
            $crate::Header,
            $crate::Clock,
            $crate::Log,
            $crate::ParameterValue,
            $crate::Parameter,
            $crate::ParameterEvent,
            $crate::KeyValue,
            $crate::DiagnosticStatus,
            $crate::DiagnosticArray,
            $crate::VehicleState,
            $crate::PlatoonState,
            $crate::VehicleReference,
            $crate::PlatoonReference,
            $crate::PlatoonCommand,
            $crate::ResidualCorrection,
            $crate::LearnerStatus
        )
    };
}

/// The `.msg` text of every type this crate defines, by full name (`pkg/msg/Type`).
pub fn definition_of(type_name: &str) -> Option<&'static str> {
    macro_rules! table {
        ($($t:ty),*) => {
            [$((<$t>::TYPE_NAME, <$t>::DEFINITION)),*]
        };
    }
    let all = for_all_messages!(table);
    all.iter().find(|(n, _)| *n == type_name).map(|(_, d)| *d)
}
