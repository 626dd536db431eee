"""A ROS 2 (rclpy, Fast DDS) node in the simulator's place: it publishes the platoon states
and references given to it, step by step in lockstep (the next step once the command and,
with --residual, the residual of this one are in), and writes what came back as JSON.

    python play_plant.py --steps FILE.jsonl --out FILE.json [--residual] [--timeout S]

Each line of the steps file is {"state": PlatoonState, "reference": PlatoonReference} as
JSON objects with the fields of the .msg files.
"""

import argparse
import importlib
import json
import math
import time

import rclpy
from platoon_msgs.msg import PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from monitor import plain

# The platoon topics' QoS (README, "QoS"): reliable, volatile, keep last 10.
QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def message_class(type_name):
    package, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def build(cls, values):
    """A message of `cls` from JSON values, the inverse of `plain`."""
    msg = cls()
    for field, type_name in cls.get_fields_and_field_types().items():
        setattr(msg, field, convert(type_name, values[field]))
    return msg


def convert(type_name, value):
    if type_name.startswith("sequence<"):
        inner = type_name[len("sequence<") : -1].split(",")[0]
        return [convert(inner, v) for v in value]
    if "/" in type_name:
        return build(message_class(type_name), value)
    if type_name == "byte":
        return bytes([value])
    if value is None and type_name in ("double", "float"):
        return math.nan  # serde_json writes NaN as null
    return value


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--residual", action="store_true")
    ap.add_argument("--timeout", type=float, default=10.0)
    args = ap.parse_args()
    with open(args.steps) as f:
        steps = [json.loads(line) for line in f if line.strip()]
    rclpy.init()
    node = rclpy.create_node("rclpy_plant")
    state_pub = node.create_publisher(PlatoonState, "/platoon/state", QOS)
    reference_pub = node.create_publisher(PlatoonReference, "/platoon/reference", QOS)
    got = {"commands": {}, "residuals": {}}
    node.create_subscription(PlatoonCommand, "/platoon/physics_command", lambda m: got["commands"].setdefault(m.step, plain(m)), QOS)
    node.create_subscription(ResidualCorrection, "/platoon/residual", lambda m: got["residuals"].setdefault(m.step, plain(m)), QOS)

    # The MPC (and the learner) subscribe to the state, the MPC to the reference.
    state_readers = 2 if args.residual else 1
    deadline = time.monotonic() + 30.0
    while state_pub.get_subscription_count() < state_readers or reference_pub.get_subscription_count() < 1:
        rclpy.spin_once(node, timeout_sec=0.05)
        if time.monotonic() > deadline:
            raise SystemExit(f"only {state_pub.get_subscription_count()} state and {reference_pub.get_subscription_count()} reference subscribers")
    # Discovery is mutual: let the nodes match these publishers too before the first step.
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)

    started = time.monotonic()
    for entry in steps:
        state = build(PlatoonState, entry["state"])
        reference_pub.publish(build(PlatoonReference, entry["reference"]))
        state_pub.publish(state)
        deadline = time.monotonic() + args.timeout
        while state.step not in got["commands"] or (args.residual and state.step not in got["residuals"]):
            rclpy.spin_once(node, timeout_sec=0.01)
            if time.monotonic() > deadline:
                raise SystemExit(f"step {state.step}: no answer within {args.timeout} s")
    wall = time.monotonic() - started
    with open(args.out, "w") as f:
        json.dump({"commands": list(got["commands"].values()), "residuals": list(got["residuals"].values()), "wall_time_s": wall}, f)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
