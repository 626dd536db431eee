//! Parameter schemas: each node's parameter struct derives [`JsonSchema`], whose doc
//! comments, ranges and units (`x-unit`) are the one statement of what a parameter is.
//! [`check`] validates values against that schema; `platoon param schema` writes it out as
//! JSON Schema, the defaults as a parameter file, and the README's tables from it.

pub mod docs;

use schemars::JsonSchema;
use serde::Serialize;
use serde_json::Value;

/// Longest piece of a user's input an error message repeats [characters].
pub const SHOWN_CHARS: usize = 120;

/// `text` as an error message may repeat it: control characters escaped (a message must not
/// move the terminal's cursor or ring its bell), and cut after [`SHOWN_CHARS`] characters
/// with the full length said.
pub fn shown(text: &str) -> String {
    let mut out = shown_all(&text.chars().take(SHOWN_CHARS).collect::<String>());
    if text.chars().nth(SHOWN_CHARS).is_some() {
        out += &format!("... ({} bytes in all)", text.len());
    }
    out
}

/// A message that quotes input between backticks (as serde's do), each quote [`shown`] and
/// control characters escaped throughout.
pub fn shown_quotes(message: &str) -> String {
    message.split('`').enumerate().map(|(i, part)| if i % 2 == 1 { shown(part) } else { shown_all(part) }).collect::<Vec<_>>().join("`")
}

/// `text` with its control characters escaped, whole.
fn shown_all(text: &str) -> String {
    text.chars().flat_map(|c| if c.is_control() { c.escape_default().collect::<Vec<_>>() } else { vec![c] }).collect()
}

/// A value outside what its schema allows.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("parameter {} = {} is out of range: {allowed}", shown(.key), shown(.value))]
pub struct RangeError {
    /// Dotted path of the parameter, e.g. `weights.position`.
    pub key: String,
    pub value: String,
    pub allowed: String,
}

/// The JSON Schema of `T`.
pub fn schema_of<T: JsonSchema>() -> Value {
    serde_json::to_value(schemars::schema_for!(T)).expect("schemas serialize")
}

/// A value as a parameter file spells it (`net`, `5.0`), for messages.
pub fn spelled<T: Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(Value::String(s)) => s,
        Ok(v) => v.to_string(),
        Err(e) => e.to_string(),
    }
}

/// The first value of `params` that its schema refuses.
pub fn check<T: Serialize + JsonSchema>(params: &T) -> Result<(), RangeError> {
    let schema = schema_of::<T>();
    let instance = serde_json::to_value(params).expect("parameters serialize");
    // Non-finite numbers serialize as null; name them rather than report a type error (a
    // null where the schema allows one is an absent optional value).
    let mut nulls = Vec::new();
    nulls_in(&instance, "", &mut nulls);
    if let Some(key) = nulls.into_iter().find(|k| !allows_null(&schema, k)) {
        return Err(RangeError { key, value: "NaN or infinite".into(), allowed: "a finite number".into() });
    }
    let validator = jsonschema::validator_for(&schema).expect("schemars emits valid schemas");
    let Some(error) = validator.iter_errors(&instance).next() else { return Ok(()) };
    let pointer = error.instance_path.to_string();
    // An array element is reported as its array, with the element's value.
    let key = pointer.split('/').filter(|p| !p.is_empty() && p.parse::<usize>().is_err()).collect::<Vec<_>>().join(".");
    let value = instance.pointer(&pointer).map_or_else(String::new, Value::to_string);
    let field = subschema(&schema, &key).unwrap_or(&Value::Null);
    Err(RangeError { key, value, allowed: allowed(field, &schema).unwrap_or_else(|| error.to_string()) })
}

/// Dotted keys of the nulls in `v` (an array element is reported as its array).
fn nulls_in(v: &Value, prefix: &str, out: &mut Vec<String>) {
    match v {
        Value::Null => out.push(prefix.to_owned()),
        Value::Object(map) => map.iter().for_each(|(k, v)| nulls_in(v, &join(prefix, k), out)),
        Value::Array(items) => items.iter().for_each(|v| nulls_in(v, prefix, out)),
        _ => {}
    }
}

/// Whether the schema of `key` (or of its elements) admits null. Inside an array of tagged
/// variants (`disturbances`) the key is not a property path, and nulls are the variants'
/// optional fields.
fn allows_null(root: &Value, key: &str) -> bool {
    let Some(field) = subschema(root, key) else { return true };
    let field = resolve(field, root);
    let field = field.get("items").map_or(field, |items| resolve(items, root));
    let admits = |f: &Value| match f.get("type") {
        Some(Value::String(t)) => t == "null",
        Some(Value::Array(ts)) => ts.iter().any(|t| t == "null"),
        None => true,
        _ => false,
    };
    admits(field)
}

fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_owned()
    } else {
        format!("{prefix}.{key}")
    }
}

/// Follows `$ref` into the root's `$defs`.
fn resolve<'a>(node: &'a Value, root: &'a Value) -> &'a Value {
    match node.get("$ref").and_then(Value::as_str).and_then(|r| r.strip_prefix("#/")) {
        Some(path) => root.pointer(&format!("/{path}")).unwrap_or(node),
        None => node,
    }
}

/// The schema of the parameter at dotted `key`, as its parent declares it (a `$ref` with
/// the field's own description stays unresolved).
pub fn subschema<'a>(root: &'a Value, key: &str) -> Option<&'a Value> {
    let mut node = root;
    for part in key.split('.').filter(|p| !p.is_empty()) {
        node = resolve(node, root).get("properties")?.get(part)?;
    }
    Some(node)
}

/// A field's description, or that of the type it refers to.
pub fn description<'a>(field: &'a Value, root: &'a Value) -> Option<&'a str> {
    field.get("description").or_else(|| resolve(field, root).get("description")).and_then(Value::as_str)
}

/// What a parameter's schema allows, as a reader would write it: `[1, 100000] steps`,
/// `(0, 100] m/s`, `one of residual, command`, `non-empty, each in (0, 100] s`.
pub fn allowed(field: &Value, root: &Value) -> Option<String> {
    let field = resolve(field, root);
    // Plain enums list their values; documented ones are a `oneOf` of constants.
    let options: Option<Vec<&Value>> = match (field.get("enum").and_then(Value::as_array), field.get("oneOf").and_then(Value::as_array)) {
        (Some(values), _) => Some(values.iter().collect()),
        (None, Some(variants)) => variants.iter().map(|v| v.get("const")).collect(),
        _ => None,
    };
    if let Some(options) = options {
        let names: Vec<String> = options.iter().map(|o| o.as_str().map_or_else(|| o.to_string(), str::to_owned)).collect();
        return Some(format!("one of {}", names.join(", ")));
    }
    if let Some(items) = field.get("items") {
        let each = allowed(items, root);
        let sized = match (field.get("minItems").and_then(Value::as_u64), field.get("maxItems").and_then(Value::as_u64)) {
            (Some(1), None) => Some("non-empty".to_owned()),
            (Some(lo), Some(hi)) => Some(format!("{lo} to {hi} entries")),
            (Some(lo), None) => Some(format!("at least {lo} entries")),
            (None, Some(hi)) => Some(format!("at most {hi} entries")),
            (None, None) => None,
        };
        let each = each.map(|e| format!("each in {e}"));
        return match (sized, each) {
            (Some(s), Some(e)) => Some(format!("{s}, {e}")),
            (s, e) => s.or(e),
        };
    }
    // (bound, whether it is inclusive)
    let bound = |inclusive: &str, exclusive: &str| field.get(exclusive).map(|v| (number(v), false)).or_else(|| field.get(inclusive).map(|v| (number(v), true)));
    let (lo, hi) = (bound("minimum", "exclusiveMinimum"), bound("maximum", "exclusiveMaximum"));
    if lo.is_none() && hi.is_none() {
        return None;
    }
    let unit = field.get("x-unit").and_then(Value::as_str).map_or_else(String::new, |u| format!(" {u}"));
    Some(match (lo, hi) {
        (Some((lo, lo_in)), Some((hi, hi_in))) => format!("{}{lo}, {hi}{}{unit}", if lo_in { "[" } else { "(" }, if hi_in { "]" } else { ")" }),
        (Some((lo, lo_in)), None) => format!("{} {lo}{unit}", if lo_in { ">=" } else { ">" }),
        (None, Some((hi, hi_in))) => format!("{} {hi}{unit}", if hi_in { "<=" } else { "<" }),
        (None, None) => unreachable!("checked above"),
    })
}

/// A bound as one would write it: 0, 0.9, 1e-12, 1e6.
fn number(v: &Value) -> String {
    match v.as_f64() {
        Some(x) if x != 0.0 && (x.abs() < 1e-3 || x.abs() >= 1e6) => format!("{x:e}"),
        Some(x) if x.fract() == 0.0 => format!("{}", x as i64),
        Some(x) => format!("{x}"),
        None => v.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Serialize, Deserialize, JsonSchema)]
    #[serde(rename_all = "snake_case")]
    enum Mode {
        Fast,
        Slow,
    }

    #[derive(Debug, Serialize, Deserialize, JsonSchema)]
    struct Inner {
        #[schemars(range(min = 1, max = 100), extend("x-unit" = "steps"))]
        count: u32,
    }

    #[derive(Debug, Serialize, Deserialize, JsonSchema)]
    struct Params {
        #[schemars(range(max = 100.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s"))]
        bound_mps: f64,
        #[schemars(length(min = 1), extend("items" = {"type": "number", "exclusiveMinimum": 0.0, "maximum": 10.0, "x-unit": "s"}))]
        tau_s: Vec<f64>,
        mode: Mode,
        inner: Inner,
    }

    fn params() -> Params {
        Params { bound_mps: 5.0, tau_s: vec![0.15], mode: Mode::Fast, inner: Inner { count: 5 } }
    }

    #[test]
    fn values_are_checked_against_their_ranges_with_key_value_and_range() {
        assert_eq!(check(&params()), Ok(()));
        let e = check(&Params { bound_mps: 0.0, ..params() }).unwrap_err();
        assert_eq!((e.key.as_str(), e.value.as_str(), e.allowed.as_str()), ("bound_mps", "0.0", "(0, 100] m/s"));
        let e = check(&Params { inner: Inner { count: 0 }, ..params() }).unwrap_err();
        assert_eq!((e.key.as_str(), e.allowed.as_str()), ("inner.count", "[1, 100] steps"));
        let e = check(&Params { tau_s: vec![], ..params() }).unwrap_err();
        assert_eq!((e.key.as_str(), e.allowed.as_str()), ("tau_s", "non-empty, each in (0, 10] s"));
        let e = check(&Params { tau_s: vec![0.1, 20.0], ..params() }).unwrap_err();
        assert_eq!((e.key.as_str(), e.value.as_str()), ("tau_s", "20.0"));
        let e = check(&Params { bound_mps: f64::NAN, ..params() }).unwrap_err();
        assert_eq!((e.key.as_str(), e.allowed.as_str()), ("bound_mps", "a finite number"));
        let schema = schema_of::<Params>();
        assert_eq!(allowed(subschema(&schema, "mode").unwrap(), &schema).as_deref(), Some("one of fast, slow"));
    }
}
