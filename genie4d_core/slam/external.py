"""External feature tracks: the reader for GTSAM's ``eqvio_processed_30s.csv`` (30 s of real EuRoC V1_01_easy IMU at
200 Hz with EqVIO's feature tracks in undistorted normalised coordinates, cam0 intrinsics and the camera–IMU extrinsic)
and a runner that feeds any ``(imu, frames)`` pair through :class:`VioPipeline.add_tracks`.

File format (one CSV, column ``row_type``): ``meta`` rows carry ``key,value`` (``camera_fx`` …, ``T_ci_t{x,y,z}``,
``T_ci_q{w,x,y,z}`` = pose of the camera in the IMU frame, ``t0_abs``); ``imu`` rows ``t_abs,gx..gz,ax..az``;
``vision_feature`` rows ``t_abs,frame_idx,landmark_id,u_norm,v_norm``.
"""
from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genie4d_core.geometry.so3 import make_T, quat_xyzw_to_matrix
from genie4d_core.types import CameraModel, ImuSample

EQVIO_FILE = "eqvio_processed_30s.csv"


@dataclass(frozen=True)
class TrackRecording:
    """IMU samples plus per-frame feature tracks ``(t_ns, ids (N,), norm (N, 2))`` and the camera model."""

    camera: CameraModel
    imu: list[ImuSample]
    frames: list[tuple[int, np.ndarray, np.ndarray]]
    meta: dict[str, str]

    def samples(self) -> Iterator[ImuSample | tuple[int, np.ndarray, np.ndarray]]:
        """IMU samples and frames merged in time order (IMU first on equal stamps)."""
        i = 0
        for f in self.frames:
            while i < len(self.imu) and self.imu[i].t_ns <= f[0]:
                yield self.imu[i]
                i += 1
            yield f
        yield from self.imu[i:]


def eqvio_path() -> Path:
    import gtsam

    return Path(gtsam.findExampleDataFile(EQVIO_FILE))


def _stamp_ns(t_abs: str) -> int:
    # Seconds with ~1e-7 s resolution: round to 0.1 ms so camera and IMU stamps that coincide stay equal.
    return int(np.rint(float(t_abs) * 1e4)) * 100000


def read_eqvio_csv(path: str | Path | None = None) -> TrackRecording:
    path = Path(path) if path is not None else eqvio_path()
    meta: dict[str, str] = {}
    imu: list[ImuSample] = []
    frames: dict[int, tuple[int, list[int], list[tuple[float, float]]]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            kind = r["row_type"]
            if kind == "meta":
                meta[r["key"]] = r["value"]
            elif kind == "imu":
                imu.append(ImuSample(_stamp_ns(r["t_abs"]),
                                     np.array([float(r["gx"]), float(r["gy"]), float(r["gz"])]),
                                     np.array([float(r["ax"]), float(r["ay"]), float(r["az"])])))
            elif kind == "vision_feature":
                k = int(r["frame_idx"])
                entry = frames.setdefault(k, (_stamp_ns(r["t_abs"]), [], []))
                entry[1].append(int(r["landmark_id"]))
                entry[2].append((float(r["u_norm"]), float(r["v_norm"])))
    q_xyzw = np.array([float(meta[f"T_ci_q{a}"]) for a in "xyzw"])
    t = np.array([float(meta[f"T_ci_t{a}"]) for a in "xyz"])
    cam = CameraModel("cam0", 752, 480, float(meta["camera_fx"]), float(meta["camera_fy"]), float(meta["camera_cx"]),
                      float(meta["camera_cy"]), "none", (), make_T(quat_xyzw_to_matrix(q_xyzw), t))
    fr = [(ts, np.array(ids, np.int64), np.array(nv, float).reshape(-1, 2))
          for _, (ts, ids, nv) in sorted(frames.items())]
    imu.sort(key=lambda s: s.t_ns)
    return TrackRecording(cam, imu, fr, meta)
