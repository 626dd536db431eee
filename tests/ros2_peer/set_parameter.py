"""Sets one parameter of a running node with rclpy's own parameter client, as
`ros2 param set NODE NAME VALUE` does (there is no ros2 CLI on PyPI).

    python set_parameter.py /platoon_mpc_node weights.speed 20.0 [--timeout S]

The value is read as YAML, as `ros2 param set` reads it. Exit status: 0 accepted, 1 refused
(the node's reason on stderr), 2 no answer within the timeout.
"""

import argparse
import sys
import time

import rclpy
import yaml
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("node")
    ap.add_argument("name")
    ap.add_argument("value")
    ap.add_argument("--timeout", type=float, default=20.0)
    args = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("set_parameter_client")
    try:
        deadline = time.monotonic() + args.timeout
        client = AsyncParameterClient(node, args.node)
        if not client.wait_for_services(timeout_sec=args.timeout):
            print(f"{args.node}: no parameter services within {args.timeout} s", file=sys.stderr)
            return 2
        future = client.set_parameters([Parameter(args.name, value=yaml.safe_load(args.value))])
        rclpy.spin_until_future_complete(node, future, timeout_sec=max(0.0, deadline - time.monotonic()))
        if not future.done():
            print(f"{args.node}: set_parameters got no answer within {args.timeout} s", file=sys.stderr)
            return 2
        result = future.result().results[0]
        if not result.successful:
            print(f"{args.node} refused {args.name}: {result.reason}", file=sys.stderr)
            return 1
        print(f"Set parameter {args.name} successful")
        return 0
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
