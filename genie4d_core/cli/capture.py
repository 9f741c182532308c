"""``genie4d capture``: the desktop client. ``--camera N`` (OpenCV; no IMU, the stream is vision-only),
``--video FILE`` or ``--bag FILE`` (any recording genie4d reads, IMU included, its own stamps) to a capture server.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time


def cmd_capture(args: argparse.Namespace) -> int:
    import cv2

    from genie4d_core.capture.client import (
        CaptureClient,
        RecordingClock,
        default_intrinsics,
        first_stamp_ns,
        intrinsics_from_camera,
        recording_samples,
        stream_samples,
        video_frames,
    )
    from genie4d_core.capture.protocol import CameraIntrinsics
    from genie4d_core.capture.tls import client_ssl_context

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    url = args.server if "/ws" in args.server else args.server.rstrip("/") + "/ws"
    ssl_ctx = client_ssl_context(args.cafile, args.insecure) if url.startswith("wss://") else None
    t0 = time.monotonic()
    if args.bag:
        cam, rate_hz, samples = recording_samples(args.bag)
        client = CaptureClient(url, args.token, intrinsics_from_camera(cam), imu_rate_hz=rate_hz,
                               frame_encoding="jpeg" if args.jpeg_quality else "mono8", ssl_context=ssl_ctx,
                               device_clock_ns=RecordingClock(first_stamp_ns(args.bag), args.rate))
        client.connect()
        stream_samples(client, samples, rate=args.rate, jpeg_quality=args.jpeg_quality, duration_s=args.duration)
    else:
        cap = cv2.VideoCapture(int(args.camera) if args.camera is not None else args.video)
        if not cap.isOpened():
            what = f"camera {args.camera}" if args.camera is not None else args.video
            print(f"capture: error: cannot open {what}", file=sys.stderr)
            return 2
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        intr = (CameraIntrinsics(w, h, *args.intrinsics) if args.intrinsics else default_intrinsics(w, h, args.hfov))
        client = CaptureClient(url, args.token, intr, imu_rate_hz=0.0, frame_encoding="jpeg", ssl_context=ssl_ctx)
        client.connect()
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        n_max = int(args.duration * fps) if args.duration else None
        for frame in video_frames(cap, mono=args.mono, max_frames=n_max):
            client.send_image(frame, args.jpeg_quality or 90)
            if args.video and args.rate > 0:
                time.sleep(1.0 / (fps * args.rate))
        cap.release()
    result = client.close()
    print(json.dumps({"frames_sent": result.frames_sent, "imu_sent": result.imu_sent,
                      "wall_s": round(time.monotonic() - t0, 2), "server": result.summary}, indent=1))
    return 0 if result.summary is not None else 1


def register(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--camera", help="OpenCV camera index (0 = default camera)")
    src.add_argument("--video", help="video file")
    src.add_argument("--bag", help="recording (bag, .mcap, rosbag2/ASL/TUM folder): images + IMU + calibration")
    parser.add_argument("--server", required=True, help="ws://HOST:PORT or wss://HOST:PORT (the /ws path is added)")
    parser.add_argument("--token", required=True, help="pairing token the server printed")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="--bag/--video pace (x real time; 0 = as fast as possible)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds of input")
    parser.add_argument("--jpeg-quality", type=int, help="JPEG quality (default: 90 for cameras, raw for bags)")
    parser.add_argument("--mono", action="store_true", help="send grayscale frames")
    parser.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                        help="locked intrinsics [px] (default: from --hfov)")
    parser.add_argument("--hfov", type=float, default=65.0, help="horizontal field of view for default intrinsics")
    parser.add_argument("--cafile", help="CA / self-signed certificate to trust for wss://")
    parser.add_argument("--insecure", action="store_true", help="do not verify the server certificate (testing)")
    parser.set_defaults(func=cmd_capture)
