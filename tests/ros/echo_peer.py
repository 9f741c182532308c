"""Second process of the round-trip tests: for each ``pkg/msg/Type`` given, subscribe ``PREFIX/in/<i>`` and
republish every message unchanged on ``PREFIX/out/<i>``. Exits when stdin closes or after --lifetime-s."""
from __future__ import annotations

import argparse
import importlib
import select
import sys
import time


def load_type(name: str):
    pkg, kind, type_name = name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), type_name)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("prefix")
    parser.add_argument("types", nargs="+")
    parser.add_argument("--lifetime-s", type=float, default=60.0)
    args = parser.parse_args()

    import rclpy

    rclpy.init()
    node = rclpy.create_node("genie4d_test_echo")
    for i, type_name in enumerate(args.types):
        msg_type = load_type(type_name)
        pub = node.create_publisher(msg_type, f"{args.prefix}/out/t{i}", 10)
        node.create_subscription(msg_type, f"{args.prefix}/in/t{i}", lambda m, p=pub: p.publish(m), 10)
    print("ready", flush=True)
    deadline = time.monotonic() + args.lifetime_s
    try:
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            readable, _, _ = select.select([sys.stdin], [], [], 0)
            if readable and not sys.stdin.read(1):
                break
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
