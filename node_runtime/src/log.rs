//! Console logging as rclcpp does it: the `--log-level` of `--ros-args` (global or
//! `LOGGER:=LEVEL`), `--disable-stdout-logs` / `--disable-rosout-logs`, and lines in the ROS 2
//! console format (`RCUTILS_CONSOLE_OUTPUT_FORMAT`, default `[{severity}] [{time}]
//! [{name}]: {message}`) on standard error. Repeated messages can be throttled per key.

use std::collections::HashMap;
use std::sync::Mutex;

pub use ros2_client::ros2::LogLevel;

/// The environment variable rcutils reads for the console format.
pub const FORMAT_ENV: &str = "RCUTILS_CONSOLE_OUTPUT_FORMAT";
/// rcutils' default console format.
pub const DEFAULT_FORMAT: &str = "[{severity}] [{time}] [{name}]: {message}";

/// Where and from which severity a node logs.
#[derive(Debug, Clone, PartialEq)]
pub struct LogConfig {
    /// Messages below this level are dropped (console and `/rosout`).
    pub level: LogLevel,
    /// Print to standard error.
    pub console: bool,
    /// Publish on `/rosout`.
    pub rosout: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self { level: LogLevel::Info, console: true, rosout: true }
    }
}

impl LogConfig {
    /// The configuration `--ros-args` gives the logger `logger` (ROS 2's name of a node's
    /// logger: namespace and name joined by dots, `p1.sim_node`); a logger-specific
    /// level wins over the global one, later over earlier.
    pub fn from_ros_args(ros: &ros2args::Ros2Args, logger: &str, base_name: &str) -> Self {
        let pick = |named: bool| {
            ros.log_levels.iter().rev().find(|l| match &l.logger_name {
                Some(n) => named && (n == logger || n == base_name),
                None => !named,
            })
        };
        let level = pick(true).or_else(|| pick(false)).map_or(LogLevel::Info, |l| level_of(l.level));
        Self { level, console: ros.logging_output.stdout.unwrap_or(true), rosout: ros.logging_output.rosout.unwrap_or(true) }
    }

    pub fn enabled(&self, level: LogLevel) -> bool {
        level as u8 >= self.level as u8
    }
}

fn level_of(l: ros2args::LogLevel) -> LogLevel {
    match l {
        ros2args::LogLevel::Debug => LogLevel::Debug,
        ros2args::LogLevel::Info => LogLevel::Info,
        ros2args::LogLevel::Warn => LogLevel::Warn,
        ros2args::LogLevel::Error => LogLevel::Error,
        ros2args::LogLevel::Fatal => LogLevel::Fatal,
    }
}

/// The severity as rcutils prints it.
pub fn severity(level: LogLevel) -> &'static str {
    match level {
        LogLevel::Debug => "DEBUG",
        LogLevel::Info => "INFO",
        LogLevel::Warn => "WARN",
        LogLevel::Error => "ERROR",
        LogLevel::Fatal => "FATAL",
    }
}

/// ROS 2's logger name of the node `name` in `namespace`: `/p1` and `sim_node` give
/// `p1.sim_node`.
pub fn logger_name(namespace: &str, name: &str) -> String {
    namespace.split('/').filter(|p| !p.is_empty()).chain([name]).collect::<Vec<_>>().join(".")
}

/// One console line in `format` (rcutils' tokens `{severity}`, `{name}`, `{message}`,
/// `{time}` (seconds since the epoch), `{time_as_nanoseconds}`); `time_ns` is the
/// system time, as rcutils uses.
pub fn format_line(format: &str, level: LogLevel, name: &str, message: &str, time_ns: i64) -> String {
    format
        .replace("{severity}", severity(level))
        .replace("{name}", name)
        .replace("{time_as_nanoseconds}", &time_ns.to_string())
        .replace("{time}", &format!("{}.{:09}", time_ns.div_euclid(1_000_000_000), time_ns.rem_euclid(1_000_000_000)))
        .replace("{message}", message)
}

/// The system time [ns since the epoch].
pub fn system_time_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

/// Prints one message of logger `name` to standard error in the configured console format.
pub fn console(level: LogLevel, name: &str, message: &str) {
    use std::io::Write as _;
    let format = std::env::var(FORMAT_ENV).ok().filter(|f| !f.is_empty());
    let line = format!("{}\n", format_line(format.as_deref().unwrap_or(DEFAULT_FORMAT), level, name, message, system_time_ns()));
    // One write for the line and its newline: the nodes of a run share the launcher's
    // standard error, and `eprintln!` writes the two apart, so another process's line could
    // land between them (a line of two messages, then an empty one).
    std::io::stderr().write_all(line.as_bytes()).ok();
}

/// Throttling per key, as `RCLCPP_WARN_THROTTLE`: a key's message passes at most once per
/// period; the next one that passes says how many were held back.
#[derive(Debug, Default)]
pub struct Throttle {
    /// Per key: when a message last passed [ns] and how many were held back since.
    last: Mutex<HashMap<String, (i64, u64)>>,
}

impl Throttle {
    /// `Some(held back since the last)` where a message of `key` at `now_ns` passes.
    pub fn pass(&self, key: &str, now_ns: i64, period_ns: i64) -> Option<u64> {
        let mut last = self.last.lock().expect("throttle lock");
        match last.get_mut(key) {
            Some((at, held)) if now_ns - *at < period_ns => {
                *held += 1;
                None
            }
            Some((at, held)) => {
                let n = std::mem::take(held);
                *at = now_ns;
                Some(n)
            }
            None => {
                last.insert(key.to_owned(), (now_ns, 0));
                Some(0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ros(args: &[&str]) -> ros2args::Ros2Args {
        let argv: Vec<String> = ["prog", "--ros-args"].iter().chain(args).map(|s| s.to_string()).collect();
        ros2args::parse_ros2_args(&argv).unwrap().0
    }

    #[test]
    fn levels_from_the_command_line_global_and_per_logger() {
        assert_eq!(LogConfig::from_ros_args(&ros(&[]), "sim_node", "sim_node"), LogConfig::default());
        let warn = LogConfig::from_ros_args(&ros(&["--log-level", "warn"]), "sim_node", "sim_node");
        assert_eq!(warn.level, LogLevel::Warn);
        assert!(!warn.enabled(LogLevel::Info) && warn.enabled(LogLevel::Warn) && warn.enabled(LogLevel::Error));
        let args = ros(&["--log-level", "error", "--log-level", "p1.sim_node:=debug", "--log-level", "other:=fatal"]);
        assert_eq!(LogConfig::from_ros_args(&args, "p1.sim_node", "sim_node").level, LogLevel::Debug);
        assert_eq!(LogConfig::from_ros_args(&args, "p1.platoon_mpc_node", "platoon_mpc_node").level, LogLevel::Error);
        let quiet = LogConfig::from_ros_args(&ros(&["--disable-stdout-logs", "--disable-rosout-logs"]), "a", "a");
        assert!(!quiet.console && !quiet.rosout);
    }

    #[test]
    fn lines_follow_the_rcutils_format() {
        assert_eq!(logger_name("/", "sim_node"), "sim_node");
        assert_eq!(logger_name("/p1/a", "sim_node"), "p1.a.sim_node");
        let line = format_line(DEFAULT_FORMAT, LogLevel::Warn, "sim_node", "late", 1_700_000_000_012_345_678);
        assert_eq!(line, "[WARN] [1700000000.012345678] [sim_node]: late");
        assert_eq!(format_line("{severity} {time_as_nanoseconds} {message}", LogLevel::Info, "n", "m", 5), "INFO 5 m");
    }

    #[test]
    fn a_throttled_key_passes_once_per_period_and_counts_the_rest() {
        let t = Throttle::default();
        assert_eq!(t.pass("a", 0, 10), Some(0));
        assert_eq!(t.pass("a", 3, 10), None);
        assert_eq!(t.pass("b", 3, 10), Some(0));
        assert_eq!(t.pass("a", 9, 10), None);
        assert_eq!(t.pass("a", 10, 10), Some(2));
        assert_eq!(t.pass("a", 12, 10), None);
    }
}
