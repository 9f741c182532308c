"""``genie4d capture-server``: the ``ingest`` node with ``source:=capture`` — phones and desktop clients stream over
WebSocket, the node publishes ``camera/image_raw``, ``camera/camera_info``, ``imu/data_raw`` and ``/tf_static``.

Private by default: binds 127.0.0.1, prints a fresh pairing token (URL), stores nothing. ``--host 0.0.0.0 --tls``
serves a phone on the local network over https/wss with a self-signed certificate (see docs/capture_protocol.md).
"""
from __future__ import annotations

import argparse


def cmd_capture_server(args: argparse.Namespace) -> int:
    from genie4d_ros.nodes import ingest

    params = {"source": "capture", "capture_host": args.host, "capture_port": args.port,
              "capture_tls": str(args.tls).lower(), "capture_max_sessions": args.max_sessions,
              "capture_stamps": args.stamps, "capture_blur_faces": str(args.blur_faces).lower(),
              "capture_exit_after_sessions": args.exit_after_sessions, "image_queue_depth": args.frame_queue_depth,
              "capture_max_frame_bytes": args.max_frame_bytes}
    if args.token:
        params["capture_token"] = args.token
    if args.cert:
        params["capture_cert"], params["capture_key"] = args.cert, args.key
    if args.record_dir:
        params["capture_record_dir"] = args.record_dir
        params["capture_retention_max_age_s"] = float(args.max_age_days * 86400.0)
        params["capture_retention_max_bytes"] = int(args.max_total_gb * 1024**3)
    argv = ["genie4d-capture-server", "--ros-args"]
    for k, v in params.items():
        argv += ["-p", f"{k}:={v}"]
    return ingest.main(argv + list(args.ros_args or []))


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default loopback only; 0.0.0.0 = "
                                                             "the network, use with --tls)")
    parser.add_argument("--port", type=int, default=8765, help="TCP port (default 8765)")
    parser.add_argument("--token", help="pairing token (default: a fresh random one, printed)")
    parser.add_argument("--tls", action="store_true", help="https/wss (phones need it); self-signed unless --cert")
    parser.add_argument("--cert", help="PEM certificate for --tls")
    parser.add_argument("--key", help="PEM private key for --cert")
    parser.add_argument("--max-sessions", type=int, default=1, help="concurrent sessions (default 1)")
    parser.add_argument("--stamps", choices=("host", "device"), default="host",
                        help="publish host-aligned stamps (live) or the device's own (replays faster than real time)")
    parser.add_argument("--blur-faces", action="store_true", help="blur faces before publishing or storing")
    parser.add_argument("--record-dir", help="record each session to MCAP here (default: store nothing)")
    parser.add_argument("--max-age-days", type=float, default=7.0, help="retention: delete older recordings")
    parser.add_argument("--max-total-gb", type=float, default=10.0, help="retention: total size, oldest deleted first")
    parser.add_argument("--frame-queue-depth", type=int, default=4, help="frames buffered before dropping")
    parser.add_argument("--max-frame-bytes", type=int, default=8 * 1024 * 1024, help="largest accepted message")
    parser.add_argument("--exit-after-sessions", type=int, default=0, help="stop after N sessions (0 = never)")
    parser.add_argument("ros_args", nargs=argparse.REMAINDER, help="extra ROS arguments (remappings, -p ...)")
    parser.set_defaults(func=cmd_capture_server)
