//! ROS 2 parameters: YAML parameter files and `-p` overrides loaded into typed structs.
//!
//! `ros2args` parses the command line, but its YAML reader neither flattens nested keys
//! (`weights: {speed: 1.0}` is the parameter `weights.speed`), nor resolves node names
//! under namespaces, nor keeps the file a value came from; that part is written here.
//!
//! A node's parameters are a serde struct with `Default` (the documented defaults). Values
//! are applied one key at a time onto the defaults, so an error names the exact key, its
//! value, where it came from, and what is allowed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

/// Where a parameter value came from.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// A parameter file, and the line of the key where it is known.
    File {
        path: PathBuf,
        line: Option<usize>,
    },
    CommandLine,
    /// A `set_parameters` request to the running node.
    Service,
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Source::File { path, line: Some(line) } => write!(f, "{}:{line}", path.display()),
            Source::File { path, line: None } => write!(f, "{}", path.display()),
            Source::CommandLine => write!(f, "command line"),
            Source::Service => write!(f, "set_parameters"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ParamError {
    #[error("{path}: cannot read parameter file: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path}: YAML syntax error: {message}")]
    Syntax { path: PathBuf, message: String },
    #[error("{path}:{second}: `{key}` is given twice in one mapping, also at line {first}: which one was meant is not known")]
    Duplicate { path: PathBuf, key: String, first: usize, second: usize },
    #[error("{path}: {message} (expected `node_name:` or `/**:` keys holding `ros__parameters:`)")]
    Layout { path: PathBuf, message: String },
    #[error("{origin}: unknown parameter `{}` for node {node}{suggestion}", param_schema::shown(.key))]
    Unknown { origin: Source, node: String, key: String, suggestion: String },
    #[error("{origin}: parameter `{}` = {}: {}", param_schema::shown(.key), param_schema::shown(.value), param_schema::shown_quotes(.message))]
    Invalid { origin: Source, key: String, value: String, message: String },
    #[error("{origin}: bad `-p` assignment `{}`: {}", param_schema::shown(.text), param_schema::shown_quotes(.message))]
    Assignment { origin: Source, text: String, message: String },
}

/// One value for one parameter, with its origin.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamValue {
    pub key: String,
    pub value: Value,
    pub source: Source,
    /// From a section that names nodes by a wildcard (`/**`, `*`): as in ROS 2, a node
    /// takes from it the parameters it declares and passes over the others.
    pub wildcard: bool,
}

/// All values addressed to one node, in the order they apply (later wins).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParamSet {
    pub values: Vec<ParamValue>,
}

impl ParamSet {
    pub fn push(&mut self, key: impl Into<String>, value: Value, source: Source) {
        self.values.push(ParamValue { key: key.into(), value, source, wildcard: false });
    }

    /// Where the value in force for `key` came from: a file, the command line, or the default.
    pub fn origin_of(&self, key: &str) -> String {
        self.values.iter().rev().find(|v| v.key == key || v.key.starts_with(&format!("{key}."))).map_or_else(|| "default".to_owned(), |v| v.source.to_string())
    }

    /// An error about parameter `key` (if it is about one), prefixed with where that
    /// parameter's value came from.
    pub fn blame(&self, key: Option<&str>, error: impl std::fmt::Display) -> anyhow::Error {
        match key {
            Some(key) => anyhow::anyhow!("{}: {error}", self.origin_of(key)),
            None => anyhow::anyhow!("{error}"),
        }
    }

    /// The last value given for `key`, if any.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.values.iter().rev().find(|v| v.key == key).map(|v| &v.value)
    }

    /// Adds the values of a parameter file that apply to the node `node_fqn`
    /// (e.g. `/sim_node` or `/ns/sim_node`).
    pub fn add_file(&mut self, path: &Path, node_fqn: &str) -> Result<(), ParamError> {
        let text = std::fs::read_to_string(path).map_err(|e| ParamError::Read { path: path.to_owned(), message: e.to_string() })?;
        self.add_yaml(path, &text, node_fqn)
    }

    pub fn add_yaml(&mut self, path: &Path, text: &str, node_fqn: &str) -> Result<(), ParamError> {
        check_nesting(text).map_err(|message| ParamError::Syntax { path: path.to_owned(), message })?;
        let doc: Value = serde_yaml_ng::from_str(text).map_err(|e| ParamError::Syntax { path: path.to_owned(), message: e.to_string() })?;
        let layout = |message: String| ParamError::Layout { path: path.to_owned(), message };
        let root = match doc {
            Value::Null => return Ok(()),
            Value::Object(map) => map,
            _ => return Err(layout("the top level is not a mapping".into())),
        };
        let mut found = Vec::new();
        collect_node_sections(&root, "", &[], &mut found).map_err(layout)?;
        let (lines, duplicates) = keys_and_duplicates(text);
        if let Some((key, first, second)) = duplicates.into_iter().next() {
            return Err(ParamError::Duplicate { path: path.to_owned(), key: key.join("."), first, second });
        }
        for (pattern, section, params) in found {
            if node_matches(&pattern, node_fqn) {
                let mut flat = Vec::new();
                flatten("", params, &mut flat);
                for (key, value) in flat {
                    let mut at = section.clone();
                    at.extend(key.split('.').map(str::to_owned));
                    let line = lines.get(&at).copied();
                    let source = Source::File { path: path.to_owned(), line };
                    self.values.push(ParamValue { key, value, source, wildcard: pattern.contains('*') });
                }
            }
        }
        Ok(())
    }

    /// Adds a `name:=value` assignment (value parsed as YAML, as `ros2 run ... -p` does).
    pub fn add_assignment(&mut self, text: &str) -> Result<(), ParamError> {
        self.add_assignment_from(text, Source::CommandLine)
    }

    /// [`Self::add_assignment`] of an assignment that came from `origin`, which errors name.
    pub fn add_assignment_from(&mut self, text: &str, origin: Source) -> Result<(), ParamError> {
        let fail = |message: &str| ParamError::Assignment { origin: origin.clone(), text: text.to_owned(), message: message.to_owned() };
        let (key, raw) = text.split_once(":=").ok_or_else(|| fail("expected `name:=value`"))?;
        if key.is_empty() {
            return Err(fail("empty parameter name"));
        }
        let value: Value = serde_yaml_ng::from_str(raw).map_err(|e| fail(&e.to_string()))?;
        self.push(key, value, origin);
        Ok(())
    }

    /// Applies the values onto `T::default()` and returns the typed parameters. Keys in
    /// `runtime_keys` belong to the node runtime and are skipped here.
    pub fn resolve<T>(&self, node: &str, runtime_keys: &[&str]) -> Result<T, ParamError>
    where
        T: Serialize + DeserializeOwned + Default,
    {
        self.apply_onto(node, &T::default(), runtime_keys)
    }

    /// Applies the values onto `base`, checking each key and type against it.
    pub fn apply_onto<T>(&self, node: &str, base: &T, runtime_keys: &[&str]) -> Result<T, ParamError>
    where
        T: Serialize + DeserializeOwned,
    {
        let defaults = serde_json::to_value(base).expect("parameters serialize");
        let mut known = Vec::new();
        flatten("", &defaults, &mut known);
        let known: BTreeMap<String, Value> = known.into_iter().collect();
        let mut tree = defaults;
        for v in &self.values {
            if runtime_keys.contains(&v.key.as_str()) {
                continue;
            }
            let Some(default) = known.get(&v.key) else {
                if v.wildcard {
                    continue;
                }
                return Err(ParamError::Unknown {
                    origin: v.source.clone(),
                    node: node.to_owned(),
                    key: v.key.clone(),
                    suggestion: suggest(&v.key, known.keys()),
                });
            };
            let invalid = |message: String| ParamError::Invalid { origin: v.source.clone(), key: v.key.clone(), value: v.value.to_string(), message };
            match &v.value {
                Value::String(text) if text.len() > MAX_STRING_BYTES => {
                    return Err(invalid(format!("a string of {} bytes, above the limit of {MAX_STRING_BYTES}", text.len())))
                }
                Value::Array(items) if items.len() > MAX_ARRAY_ITEMS => {
                    return Err(invalid(format!("{} entries, above the limit of {MAX_ARRAY_ITEMS}", items.len())))
                }
                _ => {}
            }
            if !same_kind(default, &v.value) {
                return Err(invalid(format!("expected {}", describe_kind(default))));
            }
            let previous = set_path(&mut tree, &v.key, v.value.clone());
            if let Err(e) = serde_json::from_value::<T>(tree.clone()) {
                set_path(&mut tree, &v.key, previous);
                return Err(invalid(e.to_string()));
            }
        }
        Ok(serde_json::from_value(tree).expect("checked key by key"))
    }
}

/// The longest string a parameter may hold [bytes], at start and in a live change alike: a
/// path or a name, never data.
pub const MAX_STRING_BYTES: usize = 4096;
/// The most entries a parameter array may hold (per-vehicle values of a long platoon).
pub const MAX_ARRAY_ITEMS: usize = 10_000;

/// Finds `ros__parameters` sections under node keys, possibly nested under namespaces
/// (`/ns: {node: {ros__parameters: ...}}`).
/// Each section is given as (node pattern, YAML keys down to its parameters, parameters).
fn collect_node_sections<'a>(
    map: &'a serde_json::Map<String, Value>,
    prefix: &str,
    keys: &[String],
    out: &mut Vec<(String, Vec<String>, &'a Value)>,
) -> Result<(), String> {
    for (key, value) in map {
        let name = format!("{}/{}", prefix.trim_end_matches('/'), key.trim_start_matches('/'));
        let Value::Object(inner) = value else {
            return Err(format!("`{key}` must be a mapping"));
        };
        let mut path = keys.to_vec();
        path.push(key.clone());
        match inner.get("ros__parameters") {
            Some(p @ Value::Object(_)) => {
                path.push("ros__parameters".into());
                out.push((name, path, p));
            }
            Some(Value::Null) => {}
            Some(_) => return Err(format!("`{key}.ros__parameters` must be a mapping")),
            None => collect_node_sections(inner, &name, &path, out)?,
        }
    }
    Ok(())
}

/// Deepest nesting of flow collections (`[`, `{`) a parameter file may have. The YAML
/// parser reaches its own recursion limit only after tens of seconds on a few hundred
/// kilobytes of brackets, so they are counted first, outside quotes and comments.
pub const MAX_FLOW_DEPTH: usize = 64;

fn check_nesting(text: &str) -> Result<(), String> {
    let mut depth = 0usize;
    let mut quote: Option<char> = None;
    for (n, line) in text.lines().enumerate() {
        let mut chars = line.chars();
        let mut previous = ' ';
        while let Some(c) = chars.next() {
            match quote {
                Some('"') if c == '\\' => {
                    chars.next();
                }
                Some(q) if c == q => quote = None,
                Some(_) => {}
                None => match c {
                    // A quote opens a quoted scalar only where one can begin.
                    '"' | '\'' if previous.is_whitespace() || "[{,:".contains(previous) => quote = Some(c),
                    '#' if previous.is_whitespace() => break,
                    '[' | '{' => {
                        depth += 1;
                        if depth > MAX_FLOW_DEPTH {
                            return Err(format!("line {}: collections nested deeper than {MAX_FLOW_DEPTH} levels", n + 1));
                        }
                    }
                    ']' | '}' => depth = depth.saturating_sub(1),
                    _ => {}
                },
            }
            previous = c;
        }
    }
    Ok(())
}

/// The line (1-based) of every mapping key of a YAML text, by its path of keys. serde's YAML
/// values keep no positions, so the text is read again with yaml-rust2's marked events.
pub fn key_lines(text: &str) -> BTreeMap<Vec<String>, usize> {
    keys_and_duplicates(text).0
}

/// [`key_lines`], and every key given twice in one mapping: (path, first line, second line).
/// Items of a sequence are told apart by their index.
#[allow(clippy::type_complexity)]
fn keys_and_duplicates(text: &str) -> (BTreeMap<Vec<String>, usize>, Vec<(Vec<String>, usize, usize)>) {
    use yaml_rust2::parser::{Event, MarkedEventReceiver, Parser};
    use yaml_rust2::scanner::Marker;

    enum Frame {
        /// A mapping at `path`, with the key whose value comes next.
        Map {
            path: Vec<String>,
            key: Option<String>,
        },
        Seq {
            path: Vec<String>,
            next: usize,
        },
    }
    #[derive(Default)]
    struct Lines {
        stack: Vec<Frame>,
        lines: BTreeMap<Vec<String>, usize>,
        duplicates: Vec<(Vec<String>, usize, usize)>,
    }
    impl Lines {
        /// The path of a value starting here; a mapping's pending key is consumed.
        fn value_path(&mut self) -> Vec<String> {
            match self.stack.last_mut() {
                Some(Frame::Map { path, key }) => {
                    let mut p = path.clone();
                    p.extend(key.take());
                    p
                }
                Some(Frame::Seq { path, next }) => {
                    let mut p = path.clone();
                    p.push(next.to_string());
                    *next += 1;
                    p
                }
                None => Vec::new(),
            }
        }
    }
    impl MarkedEventReceiver for Lines {
        fn on_event(&mut self, ev: Event, mark: Marker) {
            match ev {
                Event::MappingStart(..) => {
                    let path = self.value_path();
                    self.stack.push(Frame::Map { path, key: None });
                }
                Event::SequenceStart(..) => {
                    let path = self.value_path();
                    self.stack.push(Frame::Seq { path, next: 0 });
                }
                Event::MappingEnd | Event::SequenceEnd => {
                    self.stack.pop();
                }
                Event::Scalar(value, ..) => {
                    if let Some(Frame::Map { path, key }) = self.stack.last_mut() {
                        if key.is_none() {
                            let mut at = path.clone();
                            at.push(value.clone());
                            if let Some(first) = self.lines.insert(at.clone(), mark.line()) {
                                self.duplicates.push((at, first, mark.line()));
                            }
                            *key = Some(value);
                            return;
                        }
                    }
                    self.value_path();
                }
                Event::Alias(_) => {
                    self.value_path();
                }
                _ => {}
            }
        }
    }
    let mut lines = Lines::default();
    // A syntax error was reported by the serde parse already; lines are a courtesy.
    Parser::new_from_str(text).load(&mut lines, false).ok();
    (lines.lines, lines.duplicates)
}

/// Whether `params` (a node's typed parameters) has the parameter `key` (dotted).
pub fn declares(params: &impl Serialize, key: &str) -> bool {
    let mut known = Vec::new();
    flatten("", &serde_json::to_value(params).expect("parameters serialize"), &mut known);
    known.iter().any(|(k, _)| k == key)
}

/// Full names (`node` is `/node`, as rcl reads it) and the wildcards `*` and `/**`.
fn node_matches(pattern: &str, node_fqn: &str) -> bool {
    pattern == node_fqn || ros2args::match_wildcard_pattern(pattern, node_fqn)
}

fn flatten(prefix: &str, value: &Value, out: &mut Vec<(String, Value)>) {
    match value {
        Value::Object(map) if !map.is_empty() => {
            for (k, v) in map {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        _ => out.push((prefix.to_owned(), value.clone())),
    }
}

fn set_path(tree: &mut Value, key: &str, value: Value) -> Value {
    let mut node = tree;
    let mut parts = key.split('.').peekable();
    while let Some(part) = parts.next() {
        let map = node.as_object_mut().expect("known keys follow the default tree");
        if parts.peek().is_none() {
            return map.insert(part.to_owned(), value).unwrap_or(Value::Null);
        }
        node = map.get_mut(part).expect("known key");
    }
    Value::Null
}

fn same_kind(default: &Value, given: &Value) -> bool {
    match (default, given) {
        (Value::Number(_), Value::Number(_)) | (Value::Bool(_), Value::Bool(_)) | (Value::String(_), Value::String(_)) => true,
        (Value::Array(d), Value::Array(g)) => g.is_empty() || d.first().is_none_or(|d0| g.iter().all(|x| same_kind(d0, x))),
        _ => false,
    }
}

fn describe_kind(v: &Value) -> String {
    match v {
        Value::Number(n) if n.is_f64() => "a number".into(),
        Value::Number(_) => "an integer".into(),
        Value::Bool(_) => "true or false".into(),
        Value::String(_) => "a string".into(),
        Value::Array(a) => match a.first() {
            Some(x) => format!("a list of {}", describe_kind(x).trim_start_matches("a ").trim_start_matches("an ")),
            None => "a list".into(),
        },
        _ => "a value".into(),
    }
}

fn suggest<'a>(key: &str, known: impl Iterator<Item = &'a String>) -> String {
    known
        .map(|k| (strsim::levenshtein(key, k), k))
        .filter(|(d, k)| *d <= 3.max(k.len() / 3))
        .min()
        .map(|(_, k)| format!(" (did you mean `{k}`?)"))
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, Serialize, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        speed: f64,
        kind: Kind,
    }

    #[derive(Debug, Default, Serialize, Deserialize, PartialEq, Clone, Copy)]
    #[serde(rename_all = "snake_case")]
    enum Kind {
        #[default]
        One,
        Two,
    }

    #[derive(Debug, Default, Serialize, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct P {
        horizon: u32,
        tau_s: Vec<f64>,
        weights: Inner,
    }

    const FILE: &str = "
/**:
  ros__parameters:
    horizon: 7
other_node:
  ros__parameters:
    horizon: 99
/ns:
  my_node:
    ros__parameters:
      weights:
        speed: 2.5
        kind: two
";

    #[test]
    fn nested_keys_wildcards_and_namespaces_resolve() {
        let mut set = ParamSet::default();
        set.add_yaml(Path::new("f.yaml"), FILE, "/ns/my_node").unwrap();
        set.add_assignment("tau_s:=[0.1, 0.2]").unwrap();
        let p: P = set.resolve("/ns/my_node", &[]).unwrap();
        assert_eq!(p.horizon, 7);
        assert_eq!(p.tau_s, vec![0.1, 0.2]);
        assert_eq!(p.weights, Inner { speed: 2.5, kind: Kind::Two });
        // Another node of the same name outside /ns does not get the /ns section.
        let mut set = ParamSet::default();
        set.add_yaml(Path::new("f.yaml"), FILE, "/my_node").unwrap();
        let p: P = set.resolve("/my_node", &[]).unwrap();
        assert_eq!(p.weights.speed, 0.0);
    }

    #[test]
    fn file_values_carry_the_line_of_their_key() {
        let mut set = ParamSet::default();
        set.add_yaml(Path::new("f.yaml"), FILE, "/ns/my_node").unwrap();
        // FILE begins with a newline: `horizon: 7` is on line 4, `kind: two` on line 13.
        assert_eq!(set.origin_of("horizon"), "f.yaml:4");
        assert_eq!(set.origin_of("weights.kind"), "f.yaml:13");
        let e = set.blame(Some("weights.kind"), "bad").to_string();
        assert_eq!(e, "f.yaml:13: bad");
    }

    #[test]
    fn a_wildcard_section_gives_a_node_what_it_declares_and_passes_over_the_rest() {
        let text = "/**:\n  ros__parameters:\n    horizon: 6\n    gap_m: 3.0\n";
        let mut set = ParamSet::default();
        set.add_yaml(Path::new("w.yaml"), text, "/n").unwrap();
        assert_eq!(set.resolve::<P>("/n", &[]).unwrap().horizon, 6);
        // Named for the node itself, an unknown key is an error still.
        let mut set = ParamSet::default();
        set.add_yaml(Path::new("n.yaml"), "/n:\n  ros__parameters:\n    gap_m: 3.0\n", "/n").unwrap();
        assert!(set.resolve::<P>("/n", &[]).unwrap_err().to_string().contains("unknown parameter `gap_m`"));
        assert!(declares(&P::default(), "weights.speed") && !declares(&P::default(), "gap_m"));
    }

    #[test]
    fn later_values_win() {
        let mut set = ParamSet::default();
        set.add_yaml(Path::new("f.yaml"), FILE, "/ns/my_node").unwrap();
        set.add_assignment("horizon:=3").unwrap();
        assert_eq!(set.resolve::<P>("/ns/my_node", &[]).unwrap().horizon, 3);
    }

    #[test]
    fn errors_name_source_key_value_and_what_is_allowed() {
        let mut set = ParamSet::default();
        set.add_assignment("wieghts.speed:=1.0").unwrap();
        let e = set.resolve::<P>("/n", &[]).unwrap_err().to_string();
        assert!(e.contains("unknown parameter `wieghts.speed`"), "{e}");
        assert!(e.contains("did you mean `weights.speed`"), "{e}");

        let mut set = ParamSet::default();
        set.add_yaml(Path::new("bad.yaml"), "/**:\n  ros__parameters:\n    horizon: fast\n", "/n").unwrap();
        let e = set.resolve::<P>("/n", &[]).unwrap_err().to_string();
        assert!(e.starts_with("bad.yaml:3: parameter `horizon` = \"fast\": expected an integer"), "{e}");

        let mut set = ParamSet::default();
        set.add_assignment("weights.kind:=three").unwrap();
        let e = set.resolve::<P>("/n", &[]).unwrap_err().to_string();
        assert!(e.contains("unknown variant `three`, expected `one` or `two`"), "{e}");

        let mut set = ParamSet::default();
        let e = set.add_yaml(Path::new("s.yaml"), "a: [1,\n", "/n").unwrap_err().to_string();
        assert!(e.starts_with("s.yaml: YAML syntax error"), "{e}");
    }

    #[test]
    fn arrays_and_strings_beyond_their_limits_are_refused_at_start_as_in_a_live_change() {
        let mut set = ParamSet::default();
        set.push("tau_s", Value::from(vec![0.5; MAX_ARRAY_ITEMS]), Source::Service);
        assert_eq!(set.resolve::<P>("/n", &[]).unwrap().tau_s.len(), MAX_ARRAY_ITEMS);
        let mut set = ParamSet::default();
        set.push("tau_s", Value::from(vec![0.5; MAX_ARRAY_ITEMS + 1]), Source::Service);
        let e = set.resolve::<P>("/n", &[]).unwrap_err().to_string();
        assert!(e.contains("10001 entries, above the limit of 10000"), "{e}");
        let mut set = ParamSet::default();
        set.push("weights.kind", Value::from("x".repeat(MAX_STRING_BYTES + 1)), Source::Service);
        let e = set.resolve::<P>("/n", &[]).unwrap_err().to_string();
        assert!(e.contains("a string of 4097 bytes, above the limit of 4096") && e.len() < 400, "{e}");
    }
}
