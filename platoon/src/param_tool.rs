//! `platoon param list NODE` and `platoon param set NODE NAME VALUE`: a running node's
//! parameters through the ROS 2 parameter services (`list_parameters`, `get_parameters`,
//! `set_parameters`), as `ros2 param dump` and `ros2 param set` would.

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

/// Sets parameter `name` of `target` to `value` (YAML, as after `-p name:=`); the node's
/// refusal comes back as the error.
pub async fn set(target: &str, name: &str, value: &str, timeout: Duration) -> anyhow::Result<()> {
    let json: serde_json::Value = serde_yaml_ng::from_str(value).with_context(|| format!("value `{value}`"))?;
    let Some((_, given)) = node_runtime::node::ros_parameters(&json).into_iter().next() else { bail!("value `{value}`: not a parameter value") };
    let reply: SetParametersResponse = with_client(target, timeout, |mut node| {
        let given = given.clone();
        async move {
            // A parameter keeps its type: `20` for a double parameter means 20.0.
            let current: GetParametersResponse =
                call(&mut node, target, "get_parameters", "GetParameters", GetParametersRequest { names: vec![name.to_owned()] }).await?;
            let value = match (current.values.into_iter().next().map(ParameterValue::from), given) {
                (Some(ParameterValue::Double(_)), ParameterValue::Integer(i)) => ParameterValue::Double(i as f64),
                (Some(ParameterValue::DoubleArray(_)), ParameterValue::IntegerArray(a)) => {
                    ParameterValue::DoubleArray(a.into_iter().map(|i| i as f64).collect())
                }
                (_, v) => v,
            };
            let request = SetParametersRequest { parameter: vec![Parameter { name: name.to_owned(), value }.into()] };
            call(&mut node, target, "set_parameters", "SetParameters", request).await
        }
    })
    .await?;
    match reply.results.first() {
        Some(r) if r.successful => Ok(()),
        Some(r) => bail!("{target} refused {name}: {}", r.reason),
        None => bail!("{target} gave no result for {name}"),
    }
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
