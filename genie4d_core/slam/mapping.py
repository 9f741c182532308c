"""One keyframe-mapping pipeline: keyframes with metric poses -> depth -> the incremental Gaussian mapper.

Used by ``genie4d map`` (offline, with held-out scoring around it) and by the ``vigs_slam`` node's mapping process
(on-line). Depth comes from one of :data:`DEPTH_SOURCES`:

- ``dense_ba``: the DROID-style dense BA over a sliding window of keyframes. A keyframe is mapped one behind the
  newest (seen from both sides, its depth is better); :meth:`KeyframeMapping.finish` maps the rest at the end.
  With ``landmark_fallback`` a keyframe without confident dense depth (and the very first one, before the window
  has two keyframes) is seeded from the VIO's landmarks instead, so an on-line map exists after one keyframe.
- ``sensor``: the recording's depth image at the keyframe's stamp.
- ``landmarks``: the VIO's landmarks projected into the keyframe (sparse, cheap).

Images and depth given to :meth:`KeyframeMapping.add_keyframe` are already undistorted with
:meth:`KeyframeMapping.undistort` (the camera's own undistortion onto a pinhole with the same K).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from genie4d_core.config import MapSettings
from genie4d_core.errors import ConfigError, Genie4DError
from genie4d_core.slam.dense_ba import DenseBA, DenseBAConfig
from genie4d_core.slam.gaussians.mapper import GaussianMapper, MapperConfig
from genie4d_core.types import CameraModel

DEPTH_SOURCES = ("dense_ba", "sensor", "landmarks")


@dataclass(frozen=True)
class MappingConfig:
    """Depth source, dense-BA and mapper settings of one mapping run."""

    depth: str = "dense_ba"
    """One of :data:`DEPTH_SOURCES`."""
    dense_ba: DenseBAConfig = field(default_factory=DenseBAConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    landmark_fallback: bool = False
    """dense_ba: seed a keyframe without confident dense depth from the VIO landmarks instead of skipping it."""
    background_iters_per_keyframe: int = 0
    """Most background steps after each mapped keyframe (:meth:`KeyframeMapping.background`): optimisation steps on
    keyframes drawn uniformly from the whole map, at constant learning rates and without densification, run while
    the mapper would otherwise wait for the next keyframe. The fitting that an off-line run leaves to a final
    refinement, spread over the run (0 = off)."""

    def __post_init__(self) -> None:
        if self.depth not in DEPTH_SOURCES:
            raise ConfigError(f"mapping depth must be one of {', '.join(DEPTH_SOURCES)}, got {self.depth!r}")
        if self.background_iters_per_keyframe < 0:
            raise ConfigError(f"background_iters_per_keyframe must be >= 0, got {self.background_iters_per_keyframe}")


@dataclass(frozen=True)
class MappedKeyframe:
    """What happened to one keyframe: mapped with ``depth_m`` from ``source``, or refused (``error``)."""

    t_ns: int
    T_world_cam: np.ndarray
    depth_m: np.ndarray | None
    source: str
    error: str | None = None


def landmark_depth(p_cam_m: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 3) landmarks in the camera frame -> (height, width) depth [m] at intrinsics ``K`` (0 = unknown). Each
    landmark fills a 2x2 block, so that every landmark meets the mapper's seeding grid; the nearest wins a pixel."""
    d = np.zeros((height, width), np.float32)
    p = p_cam_m[p_cam_m[:, 2] > 0.1] if len(p_cam_m) else np.zeros((0, 3))
    if len(p):
        u = np.round(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(int)
        v = np.round(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(int)
        order = np.argsort(-p[:, 2])  # nearest written last (per block offset): it wins the pixel
        for du in (0, 1):
            for dv in (0, 1):
                uu, vv = u[order] + du, v[order] + dv
                ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
                d[vv[ok], uu[ok]] = p[order, 2][ok]
    return d


class KeyframeMapping:
    """Dense BA (or another depth source) -> :class:`GaussianMapper`, keyframe by keyframe."""

    def __init__(self, camera: CameraModel, config: MappingConfig) -> None:
        self.config = config
        self.camera, self._undistort = camera.undistorter()
        self.ba = DenseBA(self.camera, config.dense_ba) if config.depth == "dense_ba" else None
        self.mapper = GaussianMapper(self.camera, config.mapper)
        self.seconds_dense_ba = 0.0
        self.seconds_mapper = 0.0
        self.rejected = 0
        self.background_steps = 0
        self.seconds_background = 0.0
        self._background_left = 0
        self._pending: list[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]] = []

    def undistort(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """An image of the input camera on the pinhole the map uses (``nearest`` for depth and label images)."""
        return self._undistort(image, nearest=nearest)

    def add_keyframe(self, t_ns: int, image: np.ndarray, T_world_cam: np.ndarray, depth_m: np.ndarray | None = None,
                     landmarks_cam_m: np.ndarray | None = None) -> list[MappedKeyframe]:
        """Take one keyframe (undistorted ``image``, camera pose in the map's world); ``depth_m`` for the ``sensor``
        source, ``landmarks_cam_m`` (N, 3) for ``landmarks`` and the fallback. Returns the keyframes mapped (or
        refused) by this call: with the dense BA, usually the one before this."""
        src = self.config.depth
        if src == "sensor":
            if depth_m is None:
                raise ConfigError("mapping depth 'sensor' needs the keyframe's depth image")
            return [self._map(t_ns, image, T_world_cam, depth_m, None, "sensor")]
        if src == "landmarks":
            return [self._map(t_ns, image, T_world_cam, self._landmark_depth(landmarks_cam_m), None, "landmarks")]
        t0 = time.perf_counter()
        res = self.ba.add_keyframe(t_ns, image, T_world_cam)
        self.seconds_dense_ba += time.perf_counter() - t0
        self._pending.append((int(t_ns), image, np.asarray(T_world_cam, float), landmarks_cam_m))
        if res is None:
            if self.config.landmark_fallback and len(self.mapper.model) == 0:
                t_k, im_k, T_k, p_k = self._pending.pop()  # no dense depth yet: the map starts from the landmarks
                return [self._map(t_k, im_k, T_k, self._landmark_depth(p_k), None, "landmarks")]
            return []
        done = []
        while len(self._pending) > 1:
            done.append(self._from_result(res, *self._pending.pop(0)))
        return [d for d in done if d is not None]

    def finish(self) -> list[MappedKeyframe]:
        """Map the keyframes still waiting for the dense BA (a last solve of the window)."""
        if self.ba is None or not self._pending or not self.ba._frames:
            return []
        t0 = time.perf_counter()
        res = self.ba.solve()
        self.seconds_dense_ba += time.perf_counter() - t0
        done = [self._from_result(res, *item) for item in self._pending]
        self._pending = []
        return [d for d in done if d is not None]

    def background(self, budget_s: float = float("inf"), stop: Callable[[], bool] | None = None) -> int:
        """Background steps in the mapper's idle time: up to what is left of ``background_iters_per_keyframe`` since
        the last mapped keyframe, each on a keyframe drawn uniformly from the map, until ``budget_s`` seconds are
        spent or ``stop()`` says that new work waits. Returns the steps run."""
        t0 = time.perf_counter()
        n = 0
        while self._background_left > 0 and time.perf_counter() - t0 < budget_s and not (stop and stop()):
            self.mapper.refine(1, final_lr_scale=1.0, densify=False)
            self._background_left -= 1
            n += 1
        self.background_steps += n
        self.seconds_background += time.perf_counter() - t0
        return n

    @property
    def background_pending(self) -> bool:
        """True while background steps of the last mapped keyframe are left."""
        return self._background_left > 0

    def _from_result(self, res, t_k: int, im_k: np.ndarray, T_k: np.ndarray, p_k) -> MappedKeyframe | None:
        idx = int(np.searchsorted(res.t_ns, t_k))
        found = idx < len(res.t_ns) and res.t_ns[idx] == t_k
        if found and (not self.config.landmark_fallback or np.any(res.depth_m[idx] > 0)):
            return self._map(t_k, im_k, res.T_world_cam[idx], res.depth_m[idx], res.confidence[idx], "dense_ba")
        if self.config.landmark_fallback:
            return self._map(t_k, im_k, T_k, self._landmark_depth(p_k), None, "landmarks")
        return None

    def _landmark_depth(self, p_cam_m: np.ndarray | None) -> np.ndarray:
        m = self.mapper
        return landmark_depth(np.zeros((0, 3)) if p_cam_m is None else np.asarray(p_cam_m, float),
                              m.K.numpy().astype(float), m.width, m.height)

    def _map(self, t_ns: int, image: np.ndarray, T_world_cam: np.ndarray, depth_m: np.ndarray,
             confidence: np.ndarray | None, source: str) -> MappedKeyframe:
        t0 = time.perf_counter()
        try:
            self.mapper.add_keyframe(t_ns, image, T_world_cam, depth_m, confidence)
            self._background_left = self.config.background_iters_per_keyframe
            error = None
        except Genie4DError as exc:
            self.rejected += 1
            error = str(exc)
        self.seconds_mapper += time.perf_counter() - t0
        return MappedKeyframe(int(t_ns), np.asarray(T_world_cam, float), depth_m, source, error)


def profile_config(name: str, depth: str = "dense_ba", *, dense_ba: dict | None = None,
                   mapper: dict | None = None) -> MappingConfig:
    """The mapping config of a named preset (:data:`~genie4d_core.config.mapping_profiles.MAPPING_PROFILES`), with
    further ``dense_ba`` / ``mapper`` field overrides on top."""
    from dataclasses import replace

    from genie4d_core.config.mapping_profiles import MAPPING_PROFILES

    if name not in MAPPING_PROFILES:
        raise ConfigError(f"unknown mapping profile {name!r} (profiles: {', '.join(MAPPING_PROFILES)})")
    p = MAPPING_PROFILES[name]
    return MappingConfig(depth=depth, dense_ba=replace(DenseBAConfig(), **{**p["dense_ba"], **(dense_ba or {})}),
                         mapper=replace(MapperConfig(), **{**p["mapper"], **(mapper or {})}))


def online_mapping_config(settings: MapSettings) -> MappingConfig:
    """The ``vigs_slam`` node's on-line mapping (``VigsSlamSettings.map``, the same config that
    ``genie4d map --node-settings`` benchmarks): the named profile's dense-BA and mapper settings with the node's
    resolution, steps and cap on top, the landmark fallback, a static map."""
    from dataclasses import replace

    cfg = profile_config(settings.profile, settings.depth,
                         mapper={"downscale": settings.downscale, "iters_per_keyframe": settings.iters_per_keyframe,
                                 "max_gaussians": settings.max_gaussians})
    return replace(cfg, landmark_fallback=True, background_iters_per_keyframe=settings.background_iters_per_keyframe)
