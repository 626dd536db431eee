//! `platoon param list|get|set|dump|load`: a running node's parameters through the ROS 2
//! parameter services (`list_parameters`, `get_parameters`, `set_parameters`), as the
//! `ros2 param` verbs of the same names use them.

use std::time::Duration;

use anyhow::{bail, Context as _};
use node_runtime::{NodeArgs, ParamSet, RosNode};
use ros2_client::parameters::Parameter;
use ros2_client::parameters::ParameterValue;
use ros2_client::qos::History;
use ros2_client::rcl_interfaces::{
    GetParametersRequest, GetParametersResponse, ListParametersRequest, ListParametersResponse, SetParametersRequest, SetParametersResponse,
};
use ros2_client::{Message, Name, QosProfile, ServiceMapping, ServiceTypeName};

/// One request to `target`'s service, asked again each second until it is answered.
async fn call<Req, Resp>(node: &mut RosNode, target: &str, service: &str, ty: &str, request: Req) -> anyhow::Result<Resp>
where
    Req: Message + Clone + 'static,
    Resp: Message + 'static,
{
    let qos = QosProfile::publisher_default().history(History::KeepLast { depth: 1 });
    let name = Name::parse(&format!("{}/{service}", target.trim_end_matches('/'))).map_err(|e| anyhow::anyhow!("service name: {e:?}"))?;
    let client = node
        .node
        .create_client::<Req, Resp>(ServiceMapping::Enhanced, &name, &ServiceTypeName::new("rcl_interfaces", ty), qos.clone(), qos)
        .context("cannot create the service client")?;
    client.wait_for_service(&node.node).await;
    // The server may answer before its reply writer has matched this client's reader
    // (discovery is not symmetric in time), and a volatile reply is then lost: ask again.
    loop {
        let attempt = client.async_call_service(request.clone());
        if let Ok(reply) = tokio::time::timeout(Duration::from_secs(1), attempt).await {
            return reply.map_err(|e| anyhow::anyhow!("{service}: {e:?}"));
        }
    }
}

/// How long one client participant tries before a fresh one takes over [s]. Now and then a
/// RustDDS client's endpoints are never matched by a busy server, and asking again on the
/// same endpoints does not help, while a new participant is answered at once.
const ATTEMPT: Duration = Duration::from_secs(3);

/// Runs `work` with a client node, with a fresh client after each [`ATTEMPT`] without an
/// answer, until `timeout`.
async fn with_client<T, Fut>(target: &str, timeout: Duration, work: impl Fn(RosNode) -> Fut) -> anyhow::Result<T>
where
    Fut: std::future::Future<Output = anyhow::Result<T>>,
{
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        if left.is_zero() {
            bail!("no answer from {target} within {:.0} s", timeout.as_secs_f64());
        }
        let argv: Vec<String> = ["platoon", "--ros-args", "-r", "__node:=platoon_param_client"].map(String::from).into();
        let node = RosNode::start(NodeArgs::parse("platoon_param_client", &argv)?, ParamSet::default(), &())?;
        if let Ok(result) = tokio::time::timeout(ATTEMPT.min(left), work(node)).await {
            return result;
        }
    }
}

/// A value as the parameter's type takes it: `20` for a double parameter means 20.0.
fn typed_as(current: Option<ParameterValue>, given: ParameterValue) -> ParameterValue {
    match (current, given) {
        (Some(ParameterValue::Double(_)), ParameterValue::Integer(i)) => ParameterValue::Double(i as f64),
        (Some(ParameterValue::DoubleArray(_)), ParameterValue::IntegerArray(a)) => ParameterValue::DoubleArray(a.into_iter().map(|i| i as f64).collect()),
        (_, v) => v,
    }
}

/// Sets the parameters `given` of `target` in one request; returns each one's result: `Ok`
/// or the node's reason for refusing it.
pub async fn set_all(target: &str, given: Vec<(String, ParameterValue)>, timeout: Duration) -> anyhow::Result<Vec<(String, Result<(), String>)>> {
    let names: Vec<String> = given.iter().map(|(n, _)| n.clone()).collect();
    let reply: SetParametersResponse = with_client(target, timeout, |mut node| {
        let given = given.clone();
        async move {
            let current: GetParametersResponse =
                call(&mut node, target, "get_parameters", "GetParameters", GetParametersRequest { names: given.iter().map(|(n, _)| n.clone()).collect() })
                    .await?;
            let parameter = given
                .into_iter()
                .zip(current.values.into_iter().map(ParameterValue::from).map(Some).chain(std::iter::repeat_with(|| None)))
                .map(|((name, value), current)| Parameter { name, value: typed_as(current, value) }.into())
                .collect();
            call(&mut node, target, "set_parameters", "SetParameters", SetParametersRequest { parameter }).await
        }
    })
    .await?;
    if reply.results.len() != names.len() {
        bail!("{target} answered {} results for {} parameters", reply.results.len(), names.len());
    }
    Ok(names.into_iter().zip(reply.results).map(|(n, r)| (n, if r.successful { Ok(()) } else { Err(r.reason) })).collect())
}

/// Sets parameter `name` of `target` to `value` (YAML, as after `-p name:=`); the node's
/// refusal comes back as the error.
pub async fn set(target: &str, name: &str, value: &str, timeout: Duration) -> anyhow::Result<()> {
    let json: serde_json::Value = serde_yaml_ng::from_str(value).with_context(|| format!("value `{value}`"))?;
    let Some((_, given)) = node_runtime::node::ros_parameters(&json).into_iter().next() else { bail!("value `{value}`: not a parameter value") };
    match set_all(target, vec![(name.to_owned(), given)], timeout).await?.pop() {
        Some((_, Ok(()))) => Ok(()),
        Some((_, Err(reason))) => bail!("{target} refused {name}: {reason}"),
        None => bail!("{target} gave no result for {name}"),
    }
}

/// The parameters of `file` meant for `target` (its section, or a `/**` one), as
/// `ros2 param load` reads them.
pub fn from_file(file: &std::path::Path, target: &str) -> anyhow::Result<Vec<(String, ParameterValue)>> {
    let mut set = ParamSet::default();
    set.add_file(file, target)?;
    if set.values.is_empty() {
        bail!("{}: no parameters for {target} (a `{target}:` or `/**:` section with ros__parameters)", file.display());
    }
    // The last value of each name, in the order of first mention.
    let mut names: Vec<&str> = Vec::new();
    for v in &set.values {
        if !names.contains(&v.key.as_str()) {
            names.push(&v.key);
        }
    }
    names
        .into_iter()
        .map(|name| {
            let value = set.get(name).expect("a listed name has a value");
            let p = node_runtime::node::ros_parameters(value).pop().map(|(_, p)| p);
            p.map(|p| (name.to_owned(), p)).with_context(|| format!("{}: `{name}`: not a parameter value", file.display()))
        })
        .collect()
}

/// A parameter value in YAML flow style (`5`, `0.1`, `[0.15, 0.2]`, `"net"`).
pub fn yaml(value: &ParameterValue) -> String {
    node_runtime::node::json_of(value).map_or_else(|| "null".into(), |v| serde_json::to_string(&v).expect("JSON values serialize"))
}

/// How `ros2 param get` names a value's type.
pub fn type_name(value: &ParameterValue) -> &'static str {
    match value {
        ParameterValue::NotSet => "Not set",
        ParameterValue::Boolean(_) => "Boolean",
        ParameterValue::Integer(_) => "Integer",
        ParameterValue::Double(_) => "Double",
        ParameterValue::String(_) => "String",
        ParameterValue::ByteArray(_) => "Byte values",
        ParameterValue::BooleanArray(_) => "Boolean values",
        ParameterValue::IntegerArray(_) => "Integer values",
        ParameterValue::DoubleArray(_) => "Double values",
        ParameterValue::StringArray(_) => "String values",
    }
}

/// The parameters as `ros2 param dump` writes them: the node's section, `ros__parameters`,
/// the dotted names nested; a file `--params-file` (and `param load`) reads back.
pub fn dump(target: &str, params: &[(String, ParameterValue)]) -> String {
    let mut tree = serde_json::Map::new();
    for (name, value) in params {
        let Some(json) = node_runtime::node::json_of(value) else { continue };
        let mut parts: Vec<&str> = name.split('.').collect();
        let leaf = parts.pop().expect("a name has a part");
        let mut node = &mut tree;
        for part in parts {
            node = node.entry(part.to_owned()).or_insert_with(|| serde_json::Value::Object(Default::default())).as_object_mut().expect("a prefix is a section");
        }
        node.insert(leaf.to_owned(), json);
    }
    let doc = serde_json::json!({ target: { "ros__parameters": tree } });
    serde_yaml_ng::to_string(&doc).expect("parameters serialize")
}

/// Names and values of all parameters of `target` (a fully qualified node name).
pub async fn list(target: &str, timeout: Duration) -> anyhow::Result<Vec<(String, ParameterValue)>> {
    with_client(target, timeout, |mut node| async move {
        let listed: ListParametersResponse =
            call(&mut node, target, "list_parameters", "ListParameters", ListParametersRequest { prefixes: vec![], depth: 0 }).await?;
        let mut names = listed.result.names;
        names.sort();
        let values: GetParametersResponse = call(&mut node, target, "get_parameters", "GetParameters", GetParametersRequest { names: names.clone() }).await?;
        Ok(names.into_iter().zip(values.values.into_iter().map(ParameterValue::from)).collect())
    })
    .await
}
