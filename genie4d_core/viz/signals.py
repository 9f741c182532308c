"""Front-end signals of a camera stream, as images: dense optical flow (Farneback), its HSV colour-wheel rendering,
motion-magnitude maps, and Shi–Tomasi + KLT corner trajectories within a time window.

Every image here is uint8 RGB (H, W, 3) unless said otherwise; flow is (H, W, 2) float32 [px/frame], x right, y down.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.types import CameraModel, ImageFrame


@dataclass(frozen=True)
class Frames:
    """Images of one camera stream in time order. ``images``: list of (H, W, 3) uint8 RGB; ``t_ns``: (N,) int64."""

    t_ns: np.ndarray
    images: list[np.ndarray]
    camera: CameraModel
    sensor: str
    source_encoding: str
    source: str = ""
    skipped: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.images)

    @property
    def t_s(self) -> np.ndarray:
        """(N,) seconds since the first frame."""
        return (self.t_ns - self.t_ns[0]) * 1e-9 if len(self.t_ns) else np.zeros(0)


def to_rgb(image: np.ndarray) -> np.ndarray:
    """mono8 (H, W) or rgb8 (H, W, 3) -> contiguous uint8 RGB (H, W, 3)."""
    img = image if image.dtype == np.uint8 else np.clip(image, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    return np.ascontiguousarray(img[:, :, :3])


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 RGB or mono -> (H, W) uint8."""
    return image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def pinhole_guess(width: int, height: int, name: str = "cam0") -> CameraModel:
    """A camera model for recordings without calibration (focal = width: ~53° field of view); the corner tracker
    only needs it for its keyframe bookkeeping, never for the drawn pixels."""
    return CameraModel(name, width, height, float(width), float(width), width / 2.0, height / 2.0)


def load_frames(path: str | Path, sensor: str = "cam0", max_frames: int = 400, stride: int = 1,
                start_s: float = 0.0) -> Frames:
    """Read the colour/mono images of ``sensor`` from any source genie4d reads (bag, MCAP, folder).

    Keeps every ``stride``-th frame from ``start_s`` seconds after the first, at most ``max_frames`` (memory grows
    with them: 400 VGA RGB frames are ~370 MB)."""
    from genie4d_core.io import open_source
    from genie4d_core.io.base import SourceOptions

    if stride < 1 or max_frames < 2:
        raise ConfigError("viz: stride must be >= 1 and max_frames >= 2")
    stamps: list[int] = []
    images: list[np.ndarray] = []
    encoding = ""
    first_ns: int | None = None
    index = 0
    with open_source(Path(path), SourceOptions(require_calibration=False)) as src:
        camera = src.cameras.get(sensor)
        for s in src:
            if not isinstance(s, ImageFrame) or s.sensor != sensor or s.encoding not in ("mono8", "rgb8"):
                continue
            first_ns = s.t_ns if first_ns is None else first_ns
            if (s.t_ns - first_ns) * 1e-9 < start_s:
                continue
            if index % stride == 0:
                stamps.append(s.t_ns)
                images.append(to_rgb(s.image))
                encoding = s.encoding
            index += 1
            if len(images) >= max_frames:
                break
        skipped = dict(src.skips)
    if len(images) < 2:
        raise ConfigError(f"{path}: fewer than 2 mono8/rgb8 images on camera '{sensor}' (found {len(images)})")
    h, w = images[0].shape[:2]
    return Frames(np.asarray(stamps, np.int64), images, camera or pinhole_guess(w, h, sensor), sensor, encoding,
                  str(path), skipped)


# --- dense flow ----------------------------------------------------------------------------------------------------
def dense_flow(prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
    """Farneback dense optical flow from ``prev`` to ``next``: (H, W, 2) float32 [px/frame]."""
    return cv2.calcOpticalFlowFarneback(to_gray(prev_rgb), to_gray(next_rgb), None, pyr_scale=0.5, levels=4,
                                        winsize=15, iterations=3, poly_n=5, poly_sigma=1.2, flags=0)


def flow_magnitude(flow: np.ndarray) -> np.ndarray:
    """(H, W) float32 flow length [px/frame]."""
    return np.sqrt(flow[..., 0] ** 2 + flow[..., 1] ** 2).astype(np.float32)


def flow_to_rgb(flow: np.ndarray, max_px: float | None = None) -> np.ndarray:
    """HSV colour wheel: hue = direction, saturation = 1, value = magnitude / ``max_px`` (default: the 99th
    percentile of this flow), so a still region is black. (H, W, 3) uint8 RGB."""
    mag = flow_magnitude(flow)
    ang = np.arctan2(flow[..., 1], flow[..., 0])  # [-pi, pi], y down: +pi/2 = downwards
    scale = float(max_px) if max_px else max(float(np.percentile(mag, 99)), 1e-6)
    hsv = np.empty((*flow.shape[:2], 3), np.uint8)
    hsv[..., 0] = ((ang + np.pi) / (2 * np.pi) * 180.0).astype(np.uint8) % 180  # OpenCV hue is 0..179
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / scale * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def colour_wheel(size: int = 64) -> np.ndarray:
    """The legend of :func:`flow_to_rgb`: a disc whose colour at (dx, dy) is that of flow (dx, dy). (S, S, 3)."""
    r = (size - 1) / 2.0
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    flow = np.stack([xx - r, yy - r], axis=-1)
    img = flow_to_rgb(flow, max_px=r)
    img[flow_magnitude(flow) > r] = 255
    return img


def magnitude_to_rgb(mag: np.ndarray, max_px: float, colormap: int = cv2.COLORMAP_INFERNO) -> np.ndarray:
    """(H, W) magnitude [px/frame] -> (H, W, 3) RGB through ``colormap`` scaled to [0, max_px]."""
    u8 = np.clip(mag / max(max_px, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(u8, colormap), cv2.COLOR_BGR2RGB)


# --- corner trajectories -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tracks:
    """Corner trajectories in a window: ``px[i]`` (K_i, 2) pixels of track i at frames ``frames[i]`` (K_i,) indices
    into the window (0 = the window's first frame); ``t_s`` (N,) seconds since the window start."""

    px: list[np.ndarray]
    frames: list[np.ndarray]
    t_s: np.ndarray

    def __len__(self) -> int:
        return len(self.px)


def corner_tracks(images: Sequence[np.ndarray], t_ns: Sequence[int], camera: CameraModel, max_corners: int = 200,
                  min_length: int = 3) -> Tracks:
    """Shi–Tomasi corners tracked by pyramidal KLT (genie4d's front-end, forward–backward check, no RANSAC so that
    moving objects keep their tracks) through ``images``; tracks shorter than ``min_length`` frames are dropped."""
    from genie4d_core.slam.frontend import FeatureTracker, FrontendConfig

    tracker = FeatureTracker(camera, FrontendConfig(max_features=max_corners, use_ransac=False, min_distance_px=10.0,
                                                    grid_cols=8, grid_rows=6, keyframe_min_tracks=0))
    hist: dict[int, tuple[list[int], list[np.ndarray]]] = {}
    for k, (t, img) in enumerate(zip(t_ns, images, strict=True)):
        feats = tracker.track(int(t), to_gray(img))
        for i, p in zip(feats.ids.tolist(), feats.px, strict=True):
            fr, pts = hist.setdefault(i, ([], []))
            fr.append(k)
            pts.append(p)
    keep = [(np.asarray(f), np.asarray(p)) for f, p in hist.values() if len(f) >= min_length]
    t = np.asarray(t_ns, np.int64)
    return Tracks([p for _, p in keep], [f for f, _ in keep], (t - t[0]) * 1e-9)
