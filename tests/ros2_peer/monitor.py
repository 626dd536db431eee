"""A ROS 2 (rclpy, Fast DDS) node that watches a running platoon pipeline: it subscribes to
every platoon topic with reliable QoS (and /clock both ways), lists the ROS graph and reads
a few parameters of the MPC node before the run starts, and writes what it saw as one JSON
object.

    python monitor.py --steps N --out FILE [--nodes /a /b ...] [--timeout S]

The state is subscribed to last, once every other subscription has matched its publisher:
a simulator told to wait for this subscriber (`platoon run --external-subscribers 1`) then
starts only when nothing of the run can be missed. It stops after the command of step N-1.
"""

import argparse
import json
import math
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from platoon_msgs.msg import LearnerStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection
from rcl_interfaces.msg import Log
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock


def plain(v):
    """A message as JSON values, field by field, in the names of its .msg file."""
    if hasattr(v, "get_fields_and_field_types"):
        return {f: plain(getattr(v, f)) for f in v.get_fields_and_field_types()}
    if isinstance(v, (bytes, bytearray)):  # a `byte` field
        return v[0] if len(v) == 1 else list(v)
    if isinstance(v, (list, tuple)) or type(v).__name__ in ("array", "ndarray"):
        return [plain(x) for x in v]
    if hasattr(v, "item"):  # a NumPy scalar
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None  # as serde_json writes NaN and infinities
    return v


def qos(reliable=True, transient_local=False):
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        # Deep enough that no message of a lockstep run is dropped while Python catches up.
        depth=5000,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE,
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--nodes", nargs="*", default=[], help="wait until these nodes are in the graph")
    args = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("ros2_monitor")
    seen = {}

    def keep(name):
        seen[name] = []
        return lambda msg: seen[name].append(plain(msg))

    topics = [
        ("/platoon/reference", PlatoonReference, qos()),
        ("/platoon/physics_command", PlatoonCommand, qos()),
        ("/platoon/residual", ResidualCorrection, qos()),
        ("/platoon/learner_status", LearnerStatus, qos(transient_local=True)),
        ("/diagnostics", DiagnosticArray, qos()),
        ("/rosout", Log, qos()),
        ("/clock", Clock, qos(reliable=False)),
    ]
    subs = {name: node.create_subscription(t, name, keep(name), q) for name, t, q in topics}
    # /clock is best effort: a reliable subscriber must never match it (QoS rules).
    node.create_subscription(Clock, "/clock", keep("/clock reliable"), qos())
    deadline = time.monotonic() + args.timeout
    needed = ["/platoon/reference", "/platoon/physics_command", "/platoon/residual", "/platoon/learner_status"]
    while not all(subs[n].get_publisher_count() > 0 for n in needed):
        rclpy.spin_once(node, timeout_sec=0.05)
        if time.monotonic() > deadline:
            raise SystemExit(f"no publishers on {[n for n in needed if subs[n].get_publisher_count() == 0]}")
    # Every node is up now, the simulator waiting for this node's state subscription; their
    # names reach the graph a little after their endpoints.
    def node_names():
        return sorted(f"{ns.rstrip('/')}/{n}" for n, ns in node.get_node_names_and_namespaces())

    while not set(args.nodes) <= set(node_names()) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    graph = {
        "nodes": node_names(),
        "topics": {n: t for n, t in node.get_topic_names_and_types()},
    }
    names = ["horizon", "weights.speed", "control_change_cost"]
    client = AsyncParameterClient(node, "/platoon_mpc_node")
    parameters = {}
    if client.wait_for_services(timeout_sec=10.0):
        future = client.get_parameters(names)
        rclpy.spin_until_future_complete(node, future, timeout_sec=10.0)
        if future.done():
            parameters = dict(zip(names, plain(future.result().values)))
    node.create_subscription(PlatoonState, "/platoon/state", keep("/platoon/state"), qos())

    last = args.steps - 1
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        if any(c["step"] == last for c in seen["/platoon/physics_command"]):
            break
    # Whatever is still in flight.
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    with open(args.out, "w") as f:
        json.dump({"messages": seen, "graph": graph, "parameters": parameters}, f)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
