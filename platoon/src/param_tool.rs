//! `platoon param list NODE` and `platoon param set NODE NAME VALUE`: a running node's
//! parameters through the ROS 2 parameter services (`list_parameters`, `get_parameters`,
//! `set_parameters`), as `ros2 param dump` and `ros2 param set` would.

use std::time::Duration;

use anyhow::{bail, Context as _};
use node_runtime::{NodeArgs, ParamSet, RosNode};
use ros2_client::parameters::ParameterValue;
use ros2_client::qos::History;
use ros2_client::parameters::Parameter;
use ros2_client::rcl_interfaces::{
    GetParametersRequest, GetParametersResponse, ListParametersRequest, ListParametersResponse, SetParametersRequest, SetParametersResponse,
};
use ros2_client::{Message, Name, QosProfile, ServiceMapping, ServiceTypeName};

async fn call<Req, Resp>(node: &mut RosNode, target: &str, service: &str, ty: &str, request: Req, timeout: Duration) -> anyhow::Result<Resp>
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
    let work = async {
        client.wait_for_service(&node.node).await;
        // The server may answer before its reply writer has matched this client's reader
        // (discovery is not symmetric in time), and a volatile reply is then lost: ask again.
        loop {
            let attempt = client.async_call_service(request.clone());
            if let Ok(reply) = tokio::time::timeout(Duration::from_secs(1), attempt).await {
                return reply.map_err(|e| anyhow::anyhow!("{service}: {e:?}"));
            }
        }
    };
    match tokio::time::timeout(timeout, work).await {
        Ok(r) => r,
        Err(_) => bail!("no answer from {target}/{service} within {:.0} s", timeout.as_secs_f64()),
    }
}

fn client() -> anyhow::Result<RosNode> {
    let argv: Vec<String> = ["platoon", "--ros-args", "-r", "__node:=platoon_param_client"].map(String::from).into();
    RosNode::start(NodeArgs::parse("platoon_param_client", &argv)?, ParamSet::default(), &())
}

/// Sets parameter `name` of `target` to `value` (YAML, as after `-p name:=`); the node's
/// refusal comes back as the error.
pub async fn set(target: &str, name: &str, value: &str, timeout: Duration) -> anyhow::Result<()> {
    let json: serde_json::Value = serde_yaml_ng::from_str(value).with_context(|| format!("value `{value}`"))?;
    let Some((_, mut value)) = node_runtime::node::ros_parameters(&json).into_iter().next() else { bail!("value `{value}`: not a parameter value") };
    let mut node = client()?;
    // A parameter keeps its type: `20` for a double parameter means 20.0.
    let current: GetParametersResponse = call(&mut node, target, "get_parameters", "GetParameters", GetParametersRequest { names: vec![name.to_owned()] }, timeout).await?;
    if let Some(current) = current.values.into_iter().next().map(ParameterValue::from) {
        value = match (current, value) {
            (ParameterValue::Double(_), ParameterValue::Integer(i)) => ParameterValue::Double(i as f64),
            (ParameterValue::DoubleArray(_), ParameterValue::IntegerArray(a)) => ParameterValue::DoubleArray(a.into_iter().map(|i| i as f64).collect()),
            (_, v) => v,
        };
    }
    let request = SetParametersRequest { parameter: vec![Parameter { name: name.to_owned(), value }.into()] };
    let reply: SetParametersResponse = call(&mut node, target, "set_parameters", "SetParameters", request, timeout).await?;
    match reply.results.first() {
        Some(r) if r.successful => Ok(()),
        Some(r) => bail!("{target} refused {name}: {}", r.reason),
        None => bail!("{target} gave no result for {name}"),
    }
}

/// Names and values of all parameters of `target` (a fully qualified node name).
pub async fn list(target: &str, timeout: Duration) -> anyhow::Result<Vec<(String, ParameterValue)>> {
    let mut node = client()?;
    let listed: ListParametersResponse =
        call(&mut node, target, "list_parameters", "ListParameters", ListParametersRequest { prefixes: vec![], depth: 0 }, timeout).await?;
    let mut names = listed.result.names;
    names.sort();
    let values: GetParametersResponse =
        call(&mut node, target, "get_parameters", "GetParameters", GetParametersRequest { names: names.clone() }, timeout).await?;
    Ok(names.into_iter().zip(values.values.into_iter().map(ParameterValue::from)).collect())
}
