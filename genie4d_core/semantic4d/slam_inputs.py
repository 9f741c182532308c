"""What the graph's SLAM knows about a synthetic sequence: the VIO's metric camera poses and dense-BA depth of its
keyframes, computed the way the ``vigs_slam`` node computes them (no ground truth), for the ``classical_slam``
baseline of the semantic-4D evaluation and as the inputs a SLAM-conditioned model is trained and evaluated on.

:func:`slam_geometry` renders the preset at full resolution with its IMU (the same world, trajectory and frame
stamps as the evaluation's :class:`~genie4d_core.semantic4d.data.SequenceFrames`), runs
:class:`~genie4d_core.slam.vio.VioPipeline` over it, and keeps every keyframe's pose as the smoother last held it
(the moving-start initialisation's window reaches back to the first frames). The dense BA of the node's mapping
profile then runs over the keyframes in order (one window per odometry segment), each keyframe's depth taken from
the solve after its successor arrived (seen from both sides, as the node's map does).

:class:`SlamGeometry` answers a camera pose at any frame stamp (interpolated between the keyframes of one
segment; ``None`` outside them) and a depth image at any frame (the dense depth of the nearest keyframes moved into
it with the poses, their per-pixel median: static geometry, holes where nothing was seen; landmark depth nearby).
Cached as ``.npz`` (:meth:`SlamGeometry.save`, :meth:`SlamGeometry.load`).
"""
from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.geometry import T_inverse, interpolate_T

log = logging.getLogger(__name__)

LANDMARK_RADIUS = 0.04
"""A pixel without dense depth takes a landmark's depth within this fraction of the image width (the
``classical_slam`` baseline and :meth:`SlamGeometry.prior`)."""

MAPPING_PROFILE = "online"
"""The dense-BA settings used: those of the ``vigs_slam`` node's on-line map (``map.profile``)."""


@dataclass(frozen=True)
class SlamGeometry:
    """Keyframe poses and dense depth of one sequence, as the SLAM estimated them (world = the VIO's odom frame of
    each segment)."""

    keyframe_t_ns: np.ndarray
    """(K,) int64 keyframe stamps, increasing."""
    segment: np.ndarray
    """(K,) int64 odometry segment of each keyframe (poses of different segments are in unrelated frames)."""
    T_world_cam: np.ndarray
    """(K, 4, 4) camera poses (the smoother's last estimate of the body pose, times the camera mount)."""
    depth_m: np.ndarray
    """(K, h, w) float32 dense-BA depth z [m] on the BA grid; 0 = no confident depth."""
    confidence: np.ndarray
    """(K, h, w) float32 dense-BA confidence in [0, 1]."""
    K_depth: np.ndarray
    """(3, 3) intrinsics of the BA grid (the undistorted pinhole camera)."""
    landmark_keyframe: np.ndarray
    """(M,) int64 index of the keyframe that observed each landmark row (keyframes after the initialisation)."""
    landmarks_world_m: np.ndarray
    """(M, 3) those landmarks in the segment's world frame (the smoother's last estimate of each)."""
    frame_t_ns: np.ndarray
    """(F,) int64 stamps of every frame the VIO gave a metric pose to, as it published them (causal)."""
    T_world_cam_frames: np.ndarray
    """(F, 4, 4) those camera poses."""
    frame_segment: np.ndarray
    """(F,) int64 their segments."""
    first_pose_s: float
    """Seconds from the first image to the VIO's first metric pose (NaN: never)."""
    seconds: float = 0.0
    """Wall time of the VIO + dense BA run."""

    FUSED_KEYFRAMES = 3
    """:meth:`depth_into` takes the per-pixel median of this many nearest keyframes' depth."""

    def __post_init__(self) -> None:
        n = len(self.keyframe_t_ns)
        if not (len(self.segment) == len(self.T_world_cam) == len(self.depth_m) == len(self.confidence) == n):
            raise ConfigError("SlamGeometry: keyframe arrays of different lengths")
        if n > 1 and np.any(np.diff(self.keyframe_t_ns) <= 0):
            raise ConfigError("SlamGeometry: keyframe stamps must increase")

    def pose_at(self, t_ns: int) -> tuple[np.ndarray, int] | None:
        """(T_world_cam (4, 4), segment) at ``t_ns``: a keyframe's pose, or interpolated between the two keyframes
        of one segment around it; outside them (after a segment's last keyframe) the pose the VIO published for that
        frame; None where neither exists."""
        t = self.keyframe_t_ns
        i = int(np.searchsorted(t, t_ns))
        if i < len(t) and t[i] == t_ns:
            return self.T_world_cam[i], int(self.segment[i])
        if 0 < i < len(t) and self.segment[i - 1] == self.segment[i]:
            alpha = (t_ns - t[i - 1]) / (t[i] - t[i - 1])
            return interpolate_T(self.T_world_cam[i - 1], self.T_world_cam[i], float(alpha)), int(self.segment[i])
        j = int(np.searchsorted(self.frame_t_ns, t_ns))
        if j < len(self.frame_t_ns) and self.frame_t_ns[j] == t_ns:
            return self.T_world_cam_frames[j], int(self.frame_segment[j])
        return None

    def depth_into(self, t_ns: int, K: np.ndarray, width: int, height: int,
                   landmark_radius_px: float = 0.0, fill: bool = False) -> np.ndarray:
        """(height, width) depth [m] at frame ``t_ns`` for a camera of intrinsics ``K`` (the same pinhole at another
        resolution): the dense depth of the :attr:`FUSED_KEYFRAMES` keyframes of its segment nearest in time, each
        moved into the frame's pose (:meth:`pose_at`) and splatted (each BA cell covers the pixels it spans; the
        nearest surface wins), and their per-pixel median over those that see the pixel. With ``landmark_radius_px``
        > 0, a pixel still without depth takes the depth of the nearest landmark projected within that radius (the
        landmarks of the nearest keyframe that has any: where nothing denser exists). ``fill``: every pixel still
        unknown then takes the depth of the nearest known pixel, stored negated (so a caller tells measured depth,
        > 0, from filled, < 0). 0 where unknown, and everywhere when the frame has no pose or nothing is known."""
        out = np.zeros((height, width), np.float32)
        pose = self.pose_at(t_ns)
        if pose is None:
            return out
        T_wc, seg = pose
        T_cw = T_inverse(T_wc)
        idx = np.flatnonzero(self.segment == seg)
        near = idx[np.argsort(np.abs(self.keyframe_t_ns[idx] - t_ns), kind="stable")[:self.FUSED_KEYFRAMES]]
        r = max(1, round(K[0, 0] / self.K_depth[0, 0]))  # a BA cell's footprint in output pixels
        layers = []
        for k in near:
            d = self.depth_m[k]
            v, u = np.nonzero(d > 0)
            layer = np.zeros_like(out)
            if len(u):
                Xk = ((np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ np.linalg.inv(self.K_depth).T)
                      * d[v, u].astype(np.float64)[:, None])
                T = T_cw @ self.T_world_cam[k]
                _splat(layer, Xk @ T[:3, :3].T + T[:3, 3], K, r)
            layers.append(layer)
        if layers:
            stack = np.stack(layers)
            stack[stack <= 0] = np.nan
            with warnings.catch_warnings():  # a pixel no keyframe saw is all-NaN: unknown (0)
                warnings.simplefilter("ignore", RuntimeWarning)
                fused = np.nanmedian(stack, axis=0) if len(layers) > 1 else stack[0]
            out[:] = np.nan_to_num(fused, nan=0.0)
        if landmark_radius_px > 0:
            self._landmark_fill(out, t_ns, seg, T_cw, K, landmark_radius_px)
        if fill and np.any(out > 0) and np.any(out <= 0):
            from scipy.ndimage import distance_transform_edt

            _, (iv, iu) = distance_transform_edt(out <= 0, return_indices=True)
            holes = out <= 0
            out[holes] = -out[iv[holes], iu[holes]]
        return out

    def _landmark_fill(self, out: np.ndarray, t_ns: int, seg: int, T_cw: np.ndarray, K: np.ndarray,
                       radius_px: float) -> None:
        from scipy.spatial import cKDTree

        kfs = np.unique(self.landmark_keyframe)
        kfs = kfs[self.segment[kfs] == seg] if len(kfs) else kfs
        if not len(kfs):
            return
        k = int(kfs[np.argmin(np.abs(self.keyframe_t_ns[kfs] - t_ns))])
        X = self.landmarks_world_m[self.landmark_keyframe == k] @ T_cw[:3, :3].T + T_cw[:3, 3]
        X = X[X[:, 2] > 0.05]
        if not len(X):
            return
        uv = np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], 1)
        vv, uu = np.nonzero(out <= 0)
        dist, idx = cKDTree(uv).query(np.stack([uu, vv], 1).astype(float), distance_upper_bound=radius_px)
        ok = np.isfinite(dist)
        out[vv[ok], uu[ok]] = X[idx[ok], 2]

    def prior(self, t_ns: int, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """(2, height, width) float32 depth prior of a frame, the input of a SLAM-conditioned model: inverse depth
        [1/m] where the SLAM measured depth at the pixel (dense BA, or a landmark within :data:`LANDMARK_RADIUS` of
        the width), and a 0/1 mask of those pixels; zeros where nothing is known."""
        d = self.depth_into(t_ns, K, width, height, LANDMARK_RADIUS * width)
        known = d > 0
        inv = np.zeros_like(d)
        inv[known] = 1.0 / d[known]
        return np.stack([inv, known.astype(np.float32)])

    def relative_pose(self, t_i_ns: int, t_j_ns: int) -> np.ndarray | None:
        """(4, 4) T_j_i (camera i -> camera j [m]) from the SLAM's poses, None unless both frames have a pose in one
        segment."""
        a, b = self.pose_at(t_i_ns), self.pose_at(t_j_ns)
        if a is None or b is None or a[1] != b[1]:
            return None
        return T_inverse(b[0]) @ a[0]

    def save(self, path: str | Path) -> Path:
        """Write the geometry as ``.npz`` (what :meth:`load` reads)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(p, keyframe_t_ns=self.keyframe_t_ns, segment=self.segment, T_world_cam=self.T_world_cam,
                            depth_m=self.depth_m, confidence=self.confidence, K_depth=self.K_depth,
                            landmark_keyframe=self.landmark_keyframe, landmarks_world_m=self.landmarks_world_m,
                            frame_t_ns=self.frame_t_ns, T_world_cam_frames=self.T_world_cam_frames,
                            frame_segment=self.frame_segment,
                            first_pose_s=np.float64(self.first_pose_s), seconds=np.float64(self.seconds))
        return p

    @classmethod
    def load(cls, path: str | Path) -> SlamGeometry:
        """A geometry written by :meth:`save` (ConfigError for anything else)."""
        try:
            with np.load(Path(path)) as z:
                return cls(z["keyframe_t_ns"].astype(np.int64), z["segment"].astype(np.int64), z["T_world_cam"],
                           z["depth_m"], z["confidence"], z["K_depth"], z["landmark_keyframe"].astype(np.int64),
                           z["landmarks_world_m"], z["frame_t_ns"].astype(np.int64), z["T_world_cam_frames"],
                           z["frame_segment"].astype(np.int64), float(z["first_pose_s"]), float(z["seconds"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ConfigError(f"{path}: not a SLAM geometry cache ({exc})") from exc


def _splat(out: np.ndarray, X_cam: np.ndarray, K: np.ndarray, r: int) -> None:
    """Write the depth of the camera-frame points ``X_cam`` (N, 3) into ``out`` at their pixels (r x r blocks
    around each), the nearest surface winning a pixel."""
    X = X_cam[X_cam[:, 2] > 0.05]
    order = np.argsort(-X[:, 2])  # nearest written last: it wins the pixel
    X = X[order]
    u0 = np.round(K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]).astype(int)
    v0 = np.round(K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]).astype(int)
    h, w = out.shape
    for du in range(-(r // 2), r - r // 2):
        for dv in range(-(r // 2), r - r // 2):
            ui, vi = u0 + du, v0 + dv
            ok = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            out[vi[ok], ui[ok]] = X[ok, 2]


def slam_geometry(preset: str, seed: int, duration_s: float, cache_dir: str | Path | None = None,
                  profile: str = MAPPING_PROFILE) -> SlamGeometry:
    """The SLAM geometry of the synthetic ``preset`` / ``seed`` / ``duration_s`` sequence (module docstring), the
    dense BA with the settings of the mapping ``profile``; read from / written to ``cache_dir``
    (``<preset>_<seed>_<duration>s_<profile>.npz``) when given; a cache file that can not be
    read is computed again (logged) and rewritten."""
    cache = Path(cache_dir) / f"{preset}_{seed}_{duration_s:g}s_{profile}.npz" if cache_dir is not None else None
    if cache is not None and cache.is_file():
        try:
            return SlamGeometry.load(cache)
        except ConfigError as exc:
            log.warning("%s; computing it again", exc)
    geo = _compute(preset, seed, duration_s, profile)
    if cache is not None:
        geo.save(cache)
    return geo


def _compute(preset: str, seed: int, duration_s: float, profile: str) -> SlamGeometry:
    from genie4d_core.slam.dense_ba import DenseBA
    from genie4d_core.slam.mapping import profile_config
    from genie4d_core.slam.vio import VioConfig, VioPipeline
    from genie4d_core.synth.inputs import synthetic_odometry_inputs
    from genie4d_core.types import ImageFrame, ImuSample

    t0 = time.perf_counter()
    inp = synthetic_odometry_inputs(preset, seed, duration_s)
    camera = inp.camera
    T_body_cam = np.asarray(camera.T_body_cam, float)
    vio = VioPipeline(camera, inp.imu_noise, VioConfig())
    images: dict[int, np.ndarray] = {}
    poses: dict[int, tuple[np.ndarray, int]] = {}  # keyframe stamp -> (T_world_body, segment), last estimate
    observed: dict[int, np.ndarray] = {}  # keyframe stamp -> ids of the landmarks it observed
    landmarks: dict[tuple[int, int], np.ndarray] = {}  # (segment, id) -> world position, last estimate
    t_first = first_pose = None
    frames: list[tuple[int, np.ndarray, int]] = []  # (stamp, T_world_cam, segment) as published
    for s in inp.samples:
        if isinstance(s, ImuSample):
            vio.add_imu(s)
            continue
        if not isinstance(s, ImageFrame) or s.sensor != "cam0":
            continue
        t_first = s.t_ns if t_first is None else t_first
        images[int(s.t_ns)] = s.image
        out = vio.add_image(s)
        if out is None or out.T_world_body is None:
            continue
        if first_pose is None:
            first_pose = (s.t_ns - t_first) * 1e-9
        frames.append((int(s.t_ns), np.asarray(out.T_world_body, float) @ T_body_cam, int(out.segment)))
        if out.is_keyframe:
            w = vio.window_estimate()
            if w is not None:
                for t_k, T_k in zip(w.keyframe_t_ns, w.T_world_body, strict=True):
                    poses[int(t_k)] = (np.asarray(T_k, float), int(out.segment))
                for i, p in zip(w.landmark_ids, w.landmarks_world_m, strict=True):
                    landmarks[(int(out.segment), int(i))] = np.asarray(p, float)
            _, p_world, ids = vio.keyframe_landmarks()
            observed[int(out.t_ns)] = np.asarray(ids, np.int64)
            for i, p in zip(ids, p_world, strict=True):
                landmarks.setdefault((int(out.segment), int(i)), np.asarray(p, float))
    stamps = sorted(poses)
    pinhole, undistort = camera.undistorter()
    ba_cfg = profile_config(profile).dense_ba
    depth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    T_cam = {t: poses[t][0] @ T_body_cam for t in stamps}
    ba, seg, pending, K_depth = None, None, [], None

    def take(res, ts: list[int]) -> None:
        for t in ts:
            i = int(np.searchsorted(res.t_ns, t))
            if i < len(res.t_ns) and res.t_ns[i] == t:
                depth[t] = (res.depth_m[i].astype(np.float32), res.confidence[i].astype(np.float32))

    for t in stamps:
        if poses[t][1] != seg:  # a new odometry segment: a new BA window
            if ba is not None and pending and ba._frames:
                take(ba.solve(), pending)
            ba, seg, pending = DenseBA(pinhole, ba_cfg), poses[t][1], []
        res = ba.add_keyframe(t, undistort(images[t]), T_cam[t])
        pending.append(t)
        if res is not None:
            K_depth = res.K
            take(res, pending[:-1])  # the keyframe before the newest: seen from both sides
            pending = pending[-1:]
    if ba is not None and pending and len(ba._frames) > 1:
        take(ba.solve(), pending)
    if ba is not None and K_depth is None:
        K_depth = ba.K
    h, w = (ba.h, ba.w) if ba is not None else (1, 1)
    lm_kf, lm_world = [], []
    for k, t in enumerate(stamps):
        for i in observed.get(t, ()):
            lm_kf.append(k)
            lm_world.append(landmarks[(poses[t][1], int(i))])
    zeros = np.zeros((h, w), np.float32)
    geo = SlamGeometry(
        np.array(stamps, np.int64), np.array([poses[t][1] for t in stamps], np.int64),
        np.array([T_cam[t] for t in stamps]).reshape(-1, 4, 4),
        np.array([depth.get(t, (zeros, zeros))[0] for t in stamps], np.float32).reshape(-1, h, w),
        np.array([depth.get(t, (zeros, zeros))[1] for t in stamps], np.float32).reshape(-1, h, w),
        np.asarray(K_depth if K_depth is not None else np.eye(3), float),
        np.array(lm_kf, np.int64), np.array(lm_world, float).reshape(-1, 3),
        np.array([f[0] for f in frames], np.int64), np.array([f[1] for f in frames]).reshape(-1, 4, 4),
        np.array([f[2] for f in frames], np.int64),
        float("nan") if first_pose is None else float(first_pose), time.perf_counter() - t0)
    log.info("SLAM geometry of %s seed %d: %d keyframes (%d with dense depth), first pose after %.2f s, %.1f s",
             preset, seed, len(stamps), len(depth), geo.first_pose_s, geo.seconds)
    return geo
