"""The ROS half of ``genie4d doctor``, run in its own process; prints one JSON check per line.

``--echo PREFIX`` turns it into the far end of the DDS self-test: it subscribes ``PREFIX/ping`` and answers every
``genie4d_msgs/ActionToken`` on ``PREFIX/pong`` with the same stamp and ``action + 1``.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import subprocess
import sys
import time
import uuid

MESSAGE_PACKAGES = (
    "std_msgs.msg",
    "builtin_interfaces.msg",
    "rosgraph_msgs.msg",
    "sensor_msgs.msg",
    "geometry_msgs.msg",
    "nav_msgs.msg",
    "visualization_msgs.msg",
    "diagnostic_msgs.msg",
    "std_srvs.srv",
    "tf2_msgs.msg",
    "genie4d_msgs.msg",
    "genie4d_msgs.srv",
)


def emit(name: str, ok: bool, detail: str) -> None:
    print(json.dumps({"name": name, "ok": ok, "detail": detail}), flush=True)


def _rclpy_version() -> str:
    for dist in ("ros-rclpy", "rclpy"):
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return "unknown (installed by a ROS distribution)"


def echo_main(prefix: str, lifetime_s: float) -> int:
    import rclpy
    from genie4d_msgs.msg import ActionToken

    rclpy.init()
    node = rclpy.create_node(f"genie4d_doctor_echo_{uuid.uuid4().hex[:8]}")
    pong = node.create_publisher(ActionToken, f"{prefix}/pong", 10)

    def on_ping(msg: ActionToken) -> None:
        reply = ActionToken(header=msg.header, action=(msg.action + 1) % 256, codebook_size=msg.codebook_size,
                            probabilities=list(msg.probabilities), source=msg.source, horizon=msg.horizon)
        pong.publish(reply)

    node.create_subscription(ActionToken, f"{prefix}/ping", on_ping, 10)
    deadline = time.monotonic() + lifetime_s
    try:
        while rclpy.ok() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def dds_round_trip(timeout_s: float) -> tuple[bool, str]:
    """Ping a child echo process over DDS; return (ok, detail with the round-trip latency)."""
    import rclpy
    from genie4d_msgs.msg import ActionToken

    prefix = f"/genie4d_doctor_{uuid.uuid4().hex[:8]}"
    peer = subprocess.Popen([sys.executable, "-m", "genie4d_ros.ros_probe", "--echo", prefix,
                             "--timeout-s", str(timeout_s + 5.0)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    rclpy.init()
    node = rclpy.create_node(f"genie4d_doctor_{uuid.uuid4().hex[:8]}")
    got: list[tuple[ActionToken, float]] = []
    node.create_subscription(ActionToken, f"{prefix}/pong", lambda m: got.append((m, time.monotonic())), 10)
    ping = node.create_publisher(ActionToken, f"{prefix}/ping", 10)
    sent_at: dict[int, float] = {}
    start = time.monotonic()
    seq = 0
    try:
        while time.monotonic() - start < timeout_s and not got:
            msg = ActionToken(action=seq % 200, codebook_size=8, probabilities=[0.25] * 4, source="user", horizon=seq)
            sent_at[seq] = time.monotonic()
            ping.publish(msg)
            seq += 1
            end = time.monotonic() + 0.1
            while time.monotonic() < end and not got:
                rclpy.spin_once(node, timeout_sec=0.02)
            if peer.poll() is not None:
                err = peer.stderr.read().decode(errors="replace").strip().splitlines()[-1:] if peer.stderr else []
                return False, f"echo process exited with {peer.returncode}: {' '.join(err)}"
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        peer.terminate()
        try:
            peer.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            peer.kill()
    if not got:
        return False, (f"no reply within {timeout_s:.0f} s from a second process "
                       f"(ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}, discovery range "
                       f"{os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', 'default')}); "
                       "is multicast or shared memory blocked?")
    reply, t_recv = got[0]
    t_sent = sent_at.get(reply.horizon)
    if reply.action != (reply.horizon % 200 + 1) % 256 or t_sent is None:
        return False, f"reply does not match the ping (action {reply.action}, horizon {reply.horizon})"
    return True, (f"ActionToken ping/pong between two processes in {1e3 * (t_recv - t_sent):.1f} ms "
                  f"(first reply after {t_recv - start:.2f} s, discovery included)")


def probe_main(timeout_s: float) -> int:
    try:
        import rclpy  # noqa: F401  (an unknown RMW makes this import exit the process: the doctor reports it)
        from rclpy.utilities import get_rmw_implementation_identifier
    except Exception as exc:
        emit("rclpy", False, f"{type(exc).__name__}: {exc} (make setup installs the ROS 2 Kilted wheels)")
        return 1
    emit("rclpy", True, _rclpy_version())
    try:
        emit("rmw", True, get_rmw_implementation_identifier())
    except Exception as exc:
        emit("rmw", False, f"{type(exc).__name__}: {exc}")
        return 1
    all_ok = True
    for module in MESSAGE_PACKAGES:
        try:
            importlib.import_module(module)
            emit(module, True, "imports")
        except Exception as exc:
            all_ok = False
            hint = " (make setup builds it from msg_defs/ or msg_compat/)" if module.split(".")[0] in (
                "genie4d_msgs", "tf2_msgs") else ""
            emit(module, False, f"{type(exc).__name__}: {exc}{hint}")
    if not all_ok:
        emit("dds self-test", False, "skipped: a message package is missing")
        return 1
    try:
        ok, detail = dds_round_trip(timeout_s)
    except Exception as exc:
        ok, detail = False, f"{type(exc).__name__}: {exc}"
    emit("dds self-test", ok, detail)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m genie4d_ros.ros_probe", description=__doc__)
    parser.add_argument("--echo", metavar="PREFIX", help="run as the echo peer of the DDS self-test")
    parser.add_argument("--timeout-s", type=float, default=20.0)
    args = parser.parse_args(argv)
    if args.echo:
        return echo_main(args.echo, args.timeout_s)
    return probe_main(args.timeout_s)


if __name__ == "__main__":
    sys.exit(main())
