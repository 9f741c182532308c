"""Drawing helpers on uint8 RGB images (OpenCV only, so that figure sizes are exact pixels): captions, panels in a
row, colour bars, time-coloured trajectories and a zoom-in inset."""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from genie4d_core.errors import ConfigError

FONT = cv2.FONT_HERSHEY_SIMPLEX
GAP_PX = 4
CAPTION_PX = 20
BACKGROUND = 255


def parse_inset(text: str | None) -> tuple[int, int, int, int] | None:
    """``"x,y,w,h"`` (pixels of the source image) -> a tuple, None for None/empty."""
    if not text:
        return None
    try:
        x, y, w, h = (round(float(v)) for v in text.split(","))
    except ValueError as exc:
        raise ConfigError(f"--inset expects x,y,w,h in pixels, got {text!r}") from exc
    if w <= 1 or h <= 1 or x < 0 or y < 0:
        raise ConfigError(f"--inset {text!r}: x, y must be >= 0 and w, h > 1")
    return x, y, w, h


def caption(img: np.ndarray, text: str) -> np.ndarray:
    """A white strip of CAPTION_PX rows with ``text`` above ``img``."""
    strip = np.full((CAPTION_PX, img.shape[1], 3), BACKGROUND, np.uint8)
    cv2.putText(strip, text, (3, CAPTION_PX - 6), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([strip, img])


def hstack(panels: Sequence[np.ndarray], gap: int = GAP_PX) -> np.ndarray:
    """Panels side by side (same height) with white gaps."""
    h = max(p.shape[0] for p in panels)
    out: list[np.ndarray] = []
    for i, p in enumerate(panels):
        if p.shape[0] < h:
            p = np.vstack([p, np.full((h - p.shape[0], p.shape[1], 3), BACKGROUND, np.uint8)])
        if i:
            out.append(np.full((h, gap, 3), BACKGROUND, np.uint8))
        out.append(p)
    return np.hstack(out)


def vstack(rows: Sequence[np.ndarray], gap: int = GAP_PX) -> np.ndarray:
    """Rows one above the other, padded right to the widest, with white gaps."""
    w = max(r.shape[1] for r in rows)
    out: list[np.ndarray] = []
    for i, r in enumerate(rows):
        if r.shape[1] < w:
            r = np.hstack([r, np.full((r.shape[0], w - r.shape[1], 3), BACKGROUND, np.uint8)])
        if i:
            out.append(np.full((gap, w, 3), BACKGROUND, np.uint8))
        out.append(r)
    return np.vstack(out)


def colormap_rgb(values01: np.ndarray, colormap: int) -> np.ndarray:
    """(N,) values in [0, 1] -> (N, 3) uint8 RGB of an OpenCV colour map."""
    u8 = np.clip(np.asarray(values01, float) * 255.0, 0, 255).astype(np.uint8).reshape(-1, 1)
    return cv2.cvtColor(cv2.applyColorMap(u8, colormap), cv2.COLOR_BGR2RGB).reshape(-1, 3)


def colour_bar(height: int, vmin: float, vmax: float, label: str, colormap: int, width: int = 70,
               ticks: int = 5, fmt: str = "{:.2f}") -> np.ndarray:
    """A vertical colour bar (vmax at the top) with ``ticks`` labels and a ``label`` on top: (height, width, 3)."""
    bar = np.full((height, width, 3), BACKGROUND, np.uint8)
    top, bottom, bw = 16, 6, 14
    span = max(height - top - bottom, 2)
    grad = colormap_rgb(np.linspace(1.0, 0.0, span), colormap)
    bar[top:top + span, 2:2 + bw] = grad[:, None, :]
    cv2.rectangle(bar, (2, top), (1 + bw, top + span - 1), (0, 0, 0), 1)
    cv2.putText(bar, label, (1, 11), FONT, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
    for k in range(ticks):
        frac = k / (ticks - 1)
        y = round(top + (1.0 - frac) * (span - 1))
        cv2.line(bar, (2 + bw, y), (5 + bw, y), (0, 0, 0), 1)
        cv2.putText(bar, fmt.format(vmin + frac * (vmax - vmin)), (7 + bw, y + 4), FONT, 0.34, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return bar


def draw_tracks(base_rgb: np.ndarray, px: Sequence[np.ndarray], times_s: Sequence[np.ndarray], t_max_s: float,
                colormap: int, dim: float = 0.55, thickness: int = 1) -> np.ndarray:
    """Trajectories on a dimmed copy of ``base_rgb``: each segment coloured by its time within [0, t_max_s], a dot
    at each track's newest point."""
    img = (base_rgb.astype(np.float32) * dim + 255.0 * (1.0 - dim) * 0.15).astype(np.uint8)
    scale = max(t_max_s, 1e-9)
    for p, t in zip(px, times_s, strict=True):
        if len(p) < 2:
            continue
        cols = colormap_rgb(t / scale, colormap)
        pts = np.round(p).astype(np.int32)
        for k in range(1, len(pts)):
            c = tuple(int(v) for v in cols[k])
            cv2.line(img, tuple(pts[k - 1]), tuple(pts[k]), c, thickness, cv2.LINE_AA)
        cv2.circle(img, tuple(pts[-1]), 2, tuple(int(v) for v in cols[-1]), -1, cv2.LINE_AA)
    return img


def add_inset(img: np.ndarray, rect: tuple[int, int, int, int] | None, zoom: float = 2.0) -> np.ndarray:
    """Outline ``rect`` (x, y, w, h) and paste it magnified ``zoom`` times into the corner farthest from it.

    The inset is shrunk to at most half the image side so it never covers the whole panel."""
    if rect is None:
        return img
    h_img, w_img = img.shape[:2]
    x, y, w, h = rect
    x, y = min(x, w_img - 2), min(y, h_img - 2)
    w, h = max(min(w, w_img - x), 2), max(min(h, h_img - y), 2)
    crop = img[y:y + h, x:x + w].copy()
    z = min(zoom, 0.5 * w_img / w, 0.5 * h_img / h)
    zw, zh = max(int(w * z), 2), max(int(h * z), 2)
    big = cv2.resize(crop, (zw, zh), interpolation=cv2.INTER_NEAREST if z >= 1 else cv2.INTER_AREA)
    out = img.copy()
    cx, cy = x + w / 2, y + h / 2
    ox = 2 if cx > w_img / 2 else w_img - zw - 2
    oy = 2 if cy > h_img / 2 else h_img - zh - 2
    out[oy:oy + zh, ox:ox + zw] = big
    yellow = (255, 210, 0)
    cv2.rectangle(out, (x, y), (x + w - 1, y + h - 1), yellow, 1)
    cv2.rectangle(out, (ox - 1, oy - 1), (ox + zw, oy + zh), yellow, 1)
    return out
