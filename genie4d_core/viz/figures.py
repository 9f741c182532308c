"""The qualitative figures of ``genie4d viz``: RGB key-frames at increasing time, dense optical flow, motion magnitude,
corner trajectories in an early and a later window, and a video of the tracks over time.

Every PNG is composed from exact-pixel panels (a panel is one camera image, CAPTION_PX rows of caption above it), so
sizes are predictable: a row of n panels is ``n * W + (n - 1) * GAP_PX`` wide (+ a legend) and ``H + CAPTION_PX`` tall.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.viz import draw
from genie4d_core.viz.signals import (
    Frames,
    colour_wheel,
    corner_tracks,
    dense_flow,
    flow_magnitude,
    flow_to_rgb,
    load_frames,
    magnitude_to_rgb,
)

log = logging.getLogger("genie4d.viz")

TRACK_COLORMAP = cv2.COLORMAP_TURBO
MAGNITUDE_COLORMAP = cv2.COLORMAP_INFERNO


@dataclass(frozen=True)
class VizConfig:
    """What ``genie4d viz`` draws."""

    sensor: str = "cam0"
    """Camera role in the source (``cam0`` = the first colour/mono camera)."""
    keyframes: int = 6
    """Key-frames (and flow / magnitude panels) at evenly spaced times."""
    window_frames: int = 20
    """Frames per corner-trajectory window (early window from the first frame, later window ending at the last)."""
    max_corners: int = 200
    """Shi–Tomasi corners tracked per window."""
    inset: tuple[int, int, int, int] | None = None
    """Zoom-in region (x, y, w, h) in source pixels, drawn magnified in a corner of every panel."""
    inset_zoom: float = 2.0
    """Magnification of the inset (shrunk to fit half the panel)."""
    video: str = "mp4"
    """``mp4`` (OpenCV mp4v; falls back to GIF when the writer cannot open), ``gif`` (Pillow), or ``none``."""
    video_max_frames: int = 300
    """Frames written to the video (evenly subsampled beyond)."""
    max_frames: int = 400
    """Frames read from the source."""
    stride: int = 1
    """Keep every stride-th frame."""
    start_s: float = 0.0
    """Skip this long from the first frame [s]."""


@dataclass
class VizResult:
    """Paths of what was written and a JSON-ready summary (sizes, windows, track counts, flow statistics)."""

    paths: dict[str, Path] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _panel(img: np.ndarray, text: str, cfg: VizConfig) -> np.ndarray:
    return draw.caption(draw.add_inset(img, cfg.inset, cfg.inset_zoom), text)


def _legend_panel(legend: np.ndarray, height: int) -> np.ndarray:
    """Legend image centred vertically in a white column of ``height`` rows (height includes the caption row)."""
    out = np.full((height, legend.shape[1], 3), draw.BACKGROUND, np.uint8)
    y = max((height - legend.shape[0]) // 2, 0)
    out[y:y + legend.shape[0]] = legend[:height - y]
    return out


def _write_png(path: Path, rgb: np.ndarray) -> Path:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise ConfigError(f"could not write {path}")
    return path


def keyframe_indices(n_frames: int, count: int) -> np.ndarray:
    """``count`` evenly spaced frame indices in [0, n_frames - 2] (each has a successor for the flow)."""
    count = max(1, min(count, n_frames - 1))
    return np.unique(np.round(np.linspace(0, n_frames - 2, count)).astype(int))


def window_tracks_image(frames: Frames, first: int, last: int, cfg: VizConfig, title: str) -> tuple[np.ndarray, dict]:
    """Corner trajectories of frames[first:last] drawn on the last frame, colour = time within the window."""
    imgs = frames.images[first:last]
    stamps = frames.t_ns[first:last]
    tr = corner_tracks(imgs, stamps, frames.camera, cfg.max_corners)
    dur = float(tr.t_s[-1]) if len(tr.t_s) else 0.0
    times = [tr.t_s[f] for f in tr.frames]
    img = draw.draw_tracks(imgs[-1], tr.px, times, dur, TRACK_COLORMAP)
    t0, t1 = float(frames.t_s[first]), float(frames.t_s[last - 1])
    panel = _panel(img, f"{title}: {t0:.2f}-{t1:.2f} s, {len(tr)} tracks", cfg)
    bar = draw.colour_bar(panel.shape[0], 0.0, dur, "t [s]", TRACK_COLORMAP)
    lengths = [len(f) for f in tr.frames]
    return draw.hstack([panel, bar]), {"t_start_s": t0, "t_end_s": t1, "frames": last - first, "tracks": len(tr),
                                       "mean_track_length_frames": float(np.mean(lengths)) if lengths else 0.0}


def write_track_video(frames: Frames, out_base: Path, cfg: VizConfig) -> tuple[Path | None, dict]:
    """A video of the tracks over time: each frame shows the trails of the last ``window_frames`` frames, colour =
    age. MP4 (mp4v) when OpenCV can write it, else an animated GIF (Pillow)."""
    if cfg.video == "none":
        return None, {}
    n = len(frames)
    tr = corner_tracks(frames.images, frames.t_ns, frames.camera, cfg.max_corners)
    window_s = float(np.median(np.diff(frames.t_ns))) * 1e-9 * max(cfg.window_frames - 1, 1)
    picks = np.unique(np.round(np.linspace(0, n - 1, min(n, cfg.video_max_frames))).astype(int))
    dt = float(np.median(np.diff(frames.t_ns[picks]))) * 1e-9 if len(picks) > 1 else 0.05
    fps = float(np.clip(1.0 / max(dt, 1e-3), 1.0, 60.0))

    def render(k: int) -> np.ndarray:
        px, ages = [], []
        for f, p in zip(tr.frames, tr.px, strict=True):
            m = (f <= k) & (f > k - cfg.window_frames)
            if m.sum() >= 2 and f[m][-1] == k:  # only tracks alive at frame k
                px.append(p[m])
                ages.append(window_s - (tr.t_s[k] - tr.t_s[f[m]]))
        img = draw.draw_tracks(frames.images[k], px, ages, window_s, TRACK_COLORMAP)
        panel = _panel(img, f"t = {frames.t_s[k]:.2f} s, {len(px)} tracks", cfg)
        out = draw.hstack([panel, draw.colour_bar(panel.shape[0], -window_s, 0.0, "age [s]", TRACK_COLORMAP)])
        return np.pad(out, ((0, out.shape[0] % 2), (0, out.shape[1] % 2), (0, 0)), constant_values=255)

    first = render(int(picks[0]))
    h, w = first.shape[:2]
    info = {"video_frames": len(picks), "fps": fps, "width": w, "height": h}
    if cfg.video == "mp4":
        path = out_base.with_suffix(".mp4")
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if writer.isOpened():
            for k in picks:
                writer.write(cv2.cvtColor(render(int(k)) if k != picks[0] else first, cv2.COLOR_RGB2BGR))
            writer.release()
            if path.exists() and path.stat().st_size > 0:
                return path, {**info, "format": "mp4 (mp4v)"}
        log.warning("OpenCV could not write %s with mp4v; writing a GIF instead", path)
    from PIL import Image

    path = out_base.with_suffix(".gif")
    images = [Image.fromarray(first)] + [Image.fromarray(render(int(k))) for k in picks[1:]]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return path, {**info, "format": "gif"}


def make_figures(source: str | Path, out_dir: str | Path, cfg: VizConfig | None = None) -> VizResult:
    """Write the figures of ``source`` (any bag or folder genie4d reads) into ``out_dir``.

    Files: ``keyframes.png``, ``flow.png``, ``motion_magnitude.png``, ``tracks_early.png``, ``tracks_late.png``,
    ``overview.png`` (all rows stacked), ``tracks.mp4`` (or ``.gif``) and ``figures.json``."""
    cfg = cfg or VizConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = load_frames(source, cfg.sensor, cfg.max_frames, cfg.stride, cfg.start_s)
    n = len(frames)
    h, w = frames.images[0].shape[:2]
    res = VizResult()
    idx = keyframe_indices(n, cfg.keyframes)

    # Key-frames, flow to the next frame, magnitude on one scale for the whole figure.
    flows = [dense_flow(frames.images[i], frames.images[i + 1]) for i in idx]
    mags = [flow_magnitude(f) for f in flows]
    scale = max(float(np.percentile(np.concatenate([m.ravel() for m in mags]), 99)), 1e-3)
    key_panels = [_panel(frames.images[i], f"t = {frames.t_s[i]:.2f} s", cfg) for i in idx]
    flow_panels = [_panel(flow_to_rgb(f, scale), f"flow {frames.t_s[i]:.2f} s", cfg) for i, f in zip(idx, flows,
                                                                                                     strict=True)]
    mag_panels = [_panel(magnitude_to_rgb(m, scale), f"|flow| {frames.t_s[i]:.2f} s", cfg) for i, m in zip(idx, mags,
                                                                                                          strict=True)]
    ph = key_panels[0].shape[0]
    wheel = draw.caption(colour_wheel(min(64, h)), f"{scale:.1f} px")
    rows = {
        "keyframes": draw.hstack(key_panels),
        "flow": draw.hstack([*flow_panels, _legend_panel(wheel, ph)]),
        "motion_magnitude": draw.hstack([*mag_panels, draw.colour_bar(ph, 0.0, scale, "px/frame", MAGNITUDE_COLORMAP,
                                                                      fmt="{:.1f}")]),
    }
    for name, img in rows.items():
        res.paths[name] = _write_png(out / f"{name}.png", img)

    # Corner trajectories in an early and a later window.
    win = max(2, min(cfg.window_frames, n))
    early, info_e = window_tracks_image(frames, 0, win, cfg, "early window")
    late, info_l = window_tracks_image(frames, n - win, n, cfg, "later window")
    res.paths["tracks_early"] = _write_png(out / "tracks_early.png", early)
    res.paths["tracks_late"] = _write_png(out / "tracks_late.png", late)
    res.paths["overview"] = _write_png(out / "overview.png", draw.vstack([*rows.values(), draw.hstack([early, late])]))

    video, info_v = write_track_video(frames, out / "tracks", cfg)
    if video is not None:
        res.paths["video"] = video
    res.info = {
        "source": str(source), "sensor": cfg.sensor, "encoding": frames.source_encoding, "frames": n,
        "image_size": [w, h], "duration_s": float(frames.t_s[-1]),
        "keyframe_times_s": [round(float(frames.t_s[i]), 4) for i in idx],
        "flow_scale_px_per_frame": scale,
        "mean_flow_px_per_frame": [float(m.mean()) for m in mags],
        "windows": {"early": info_e, "later": info_l}, "video": info_v, "inset": list(cfg.inset) if cfg.inset else None,
        "files": {k: str(v) for k, v in res.paths.items()},
        "png_sizes": {k: list(cv2.imread(str(v)).shape[1::-1]) for k, v in res.paths.items() if v.suffix == ".png"},
    }
    (out / "figures.json").write_text(json.dumps(res.info, indent=2))
    res.paths["json"] = out / "figures.json"
    return res
