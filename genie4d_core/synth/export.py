"""Ground-truth files of a synthetic sequence (``<out_dir>/gt/``) and their README. Byte-identical for one seed:
fixed float formatting, sorted JSON keys, and ``.npz`` archives written with fixed zip timestamps."""
from __future__ import annotations

import io
import json
import zipfile
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

GT_README = """\
# Synthetic ground truth (genie4d_core.synth)

Made by `genie4d_core.synth.generate(preset, seed, duration_s)` + `SyntheticSequence.write_ground_truth(out_dir)`.
The same preset, seed, duration and overrides give byte-identical files.

Conventions: stamps are integer nanoseconds; the first stamp is the preset's epoch `t0_ns` (see `scene.json`, e.g.
1403636579763555584 for `euroc`, EuRoC MH_01's first stamp), or the given trajectory's first stamp. World frame z up,
gravity (0, 0, -9.81) m/s². body = IMU frame. Camera = OpenCV optical frame (x right, y down, z forward);
`T_body_cam` in `scene.json` is the camera pose in the body frame (EuRoC `T_BS`).

Files:

- `state_groundtruth.csv` — EuRoC `state_groundtruth_estimate0/data.csv` at the IMU rate:
  `#timestamp, p_RS_R_x..z [m], q_RS_w, q_RS_x..z (w first), v_RS_R_x..z [m/s], b_w_RS_S_x..z [rad/s],
  b_a_RS_S_x..z [m/s²]`: body pose in the world, world-frame velocity and the true IMU biases.
- `groundtruth_body_tum.txt` — TUM `timestamp tx ty tz qx qy qz qw` (seconds, quaternion x y z w): body in the world
  at the IMU rate.
- `groundtruth_camera_tum.txt` — TUM format: camera optical frame in the world at the frame stamps (like TUM's
  `groundtruth.txt`).
- `actions.csv` — `instance_id,action,action_name,t_start_ns,t_end_ns`: the discrete actions of every dynamic object;
  per object the spans tile [first stamp, first stamp + duration]. Action ids index the 8-entry action set
  (`actions` in `scene.json`).
- `scene.json` — preset (all fields), seed, duration, `t0_ns`, frame / IMU counts, camera (size, intrinsics,
  distortion, `T_body_cam`), IMU noise, class table (`classes`: id, name, dynamic, colour), action set, materials,
  dynamic objects (instance id, class, kind, parts).
- `tracks.npz` — 3D point tracks over T frames and N points: `t_ns (T,) int64`; `p_world_m (T,N,3) float32` [m];
  `uv_px (T,N,2) float32` pixel coordinates in the output image (lens model applied, NaN behind the camera);
  `depth_m (T,N) float32` camera z; `visible (T,N) bool` (in view, in front, not occluded: the pixel shows the
  point's own surface and the rendered depth agrees); `instance_id (N,) int32` (0 = static); `label (N,) int32`
  (class id); `prim_id (N,) int32` (surface quad); `object_index (N,) int32` (-1 = static).
- `frames/<t_ns>.npz` — one per camera frame: `depth_m (H,W) float32` metres along the optical axis
  (**0 = no surface / sky**), `labels (H,W) uint8` class ids (0 = sky), `instances (H,W) uint16` (0 = static or sky),
  `t_ns ()` int64. Same pixels as the images (lens distortion included). Load with `numpy.load`.

The images and IMU samples themselves are sensor data: stream them with `SyntheticSequence.iter_samples()` (sensor
names: the image stream `cam0` (euroc) / `rgb`, and `depth` 32FC1 metres, `labels` mono8, `instances` mono16).
"""

ACTIONS_HEADER = "instance_id,action,action_name,t_start_ns,t_end_ns"


def write_npz_deterministic(path: str | Path, compress: bool = True, **arrays: np.ndarray) -> Path:
    """Like ``numpy.savez_compressed`` but byte-identical for identical arrays (sorted names, fixed zip dates)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    tmp = path.with_name(path.name + ".part")
    with zipfile.ZipFile(tmp, "w", compression=method) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            info.external_attr = 0o644 << 16
            info.create_system = 3
            zf.writestr(info, buf.getvalue(), compress_type=method, compresslevel=1 if compress else None)
    tmp.replace(path)
    return path


def write_frame_npz(frames_dir: str | Path, t_ns: int, depth_m: np.ndarray, labels: np.ndarray,
                    instances: np.ndarray) -> Path:
    """``frames_dir/<t_ns>.npz`` with depth_m (float32), labels (uint8), instances (uint16), t_ns."""
    return write_npz_deterministic(Path(frames_dir) / f"{int(t_ns)}.npz", depth_m=depth_m.astype(np.float32),
                                   labels=labels.astype(np.uint8), instances=instances.astype(np.uint16),
                                   t_ns=np.array(int(t_ns), np.int64))


class FrameWriter:
    """Writes ``frames/<t_ns>.npz`` files on background threads (zlib releases the GIL, so compression overlaps
    with rendering), at most ``max_pending`` frames queued. Every file is independent, so the bytes do not depend on
    the scheduling. Use as a context manager; errors surface on exit (or on a later submit)."""

    def __init__(self, frames_dir: str | Path, max_pending: int = 6, workers: int = 2) -> None:
        self.frames_dir = Path(frames_dir)
        self.max_pending = max_pending
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="synth-frames")
        self._pending: deque[Future] = deque()

    def submit(self, t_ns: int, depth_m: np.ndarray, labels: np.ndarray, instances: np.ndarray) -> None:
        while len(self._pending) >= self.max_pending:
            self._pending.popleft().result()
        self._pending.append(self._pool.submit(write_frame_npz, self.frames_dir, int(t_ns), depth_m, labels,
                                               instances))

    def close(self) -> None:
        try:
            while self._pending:
                self._pending.popleft().result()
        finally:
            self._pool.shutdown(wait=True)

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_actions_csv(path: str | Path, actions: Sequence[tuple[int, int, str, int, int]]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(ACTIONS_HEADER + "\n")
        for inst, act, name, t0, t1 in actions:
            f.write(f"{int(inst)},{int(act)},{name},{int(t0)},{int(t1)}\n")
    return path


def read_actions_csv(path: str | Path) -> list[tuple[int, int, str, int, int]]:
    out = []
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip()
        if header != ACTIONS_HEADER:
            raise ValueError(f"{path}: header {header!r}, expected {ACTIONS_HEADER!r}")
        for line in f:
            if line.strip():
                a, b, name, c, d = line.strip().split(",")
                out.append((int(a), int(b), name, int(c), int(d)))
    return out


def _jsonable(x: object) -> object:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def write_json(path: str | Path, data: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(json.dumps(_jsonable(data), indent=2, sort_keys=True, allow_nan=False) + "\n")
    return path


def write_readme(gt_dir: str | Path) -> Path:
    path = Path(gt_dir) / "README.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(GT_README, encoding="utf-8", newline="\n")
    return path
