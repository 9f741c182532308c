"""Face blurring before anything is published or stored.

opencv-python(-headless) 5 no longer ships ``cv2.CascadeClassifier`` nor the Haar cascade files
(``cv2.data.haarcascades`` is empty), and its ``FaceDetectorYN`` needs an ONNX model that no wheel bundles. So this
module evaluates OpenCV's Haar cascade XML itself (Viola-Jones: integral images, variance-normalised stumps,
stage rejection, vectorised over all windows of a scale with numpy). The cascade file is looked up in
``$GENIE4D_HAAR_CASCADE``, ``cv2.data.haarcascades`` (older OpenCV), then the Debian/Ubuntu package
``opencv-data`` (``/usr/share/opencv4/haarcascades``); without one, enabling blurring fails with a clear error —
it never silently publishes unblurred faces.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from genie4d_core.errors import ConfigError

CASCADE_NAME = "haarcascade_frontalface_default.xml"
SEARCH_DIRS = ("/usr/share/opencv4/haarcascades", "/usr/share/opencv/haarcascades",
               "/usr/local/share/opencv4/haarcascades")


def find_cascade(name: str = CASCADE_NAME) -> Path:
    env = os.environ.get("GENIE4D_HAAR_CASCADE")
    candidates = [Path(env)] if env else []
    try:
        candidates.append(Path(cv2.data.haarcascades) / name)
    except AttributeError:
        pass
    candidates += [Path(d) / name for d in SEARCH_DIRS]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"face blurring needs the Haar cascade {name}: install the 'opencv-data' package "
                      "(apt-get install opencv-data) or set GENIE4D_HAAR_CASCADE to the XML file")


@dataclass
class _Stage:
    threshold: float
    feat: np.ndarray  # (n,) feature index per stump
    thr: np.ndarray  # (n,)
    left: np.ndarray  # (n,)
    right: np.ndarray  # (n,)


class HaarCascade:
    """A BOOST/HAAR cascade in OpenCV's XML format (stumps only, upright features)."""

    def __init__(self, path: Path | str):
        root = ET.parse(path).getroot().find("cascade")
        if root is None or root.findtext("featureType", "").strip() != "HAAR":
            raise ConfigError(f"{path} is not an OpenCV HAAR cascade")
        self.width, self.height = int(root.findtext("width")), int(root.findtext("height"))
        self.stages: list[_Stage] = []
        for st in root.find("stages"):
            nodes = []
            for wc in st.find("weakClassifiers"):
                inner = wc.findtext("internalNodes").split()
                leaves = [float(v) for v in wc.findtext("leafValues").split()]
                if len(inner) != 4:
                    raise ConfigError(f"{path}: only stump cascades are supported")
                nodes.append((int(inner[2]), float(inner[3]), leaves[0], leaves[1]))
            a = np.array(nodes)
            self.stages.append(_Stage(float(st.findtext("stageThreshold")), a[:, 0].astype(int), a[:, 1], a[:, 2],
                                      a[:, 3]))
        self.rects = []  # per feature: (k, 5) x y w h weight
        for f in root.find("features"):
            if f.findtext("tilted", "0").strip() == "1":
                raise ConfigError(f"{path}: tilted Haar features are not supported")
            self.rects.append(np.array([[float(v) for v in r.text.split()] for r in f.find("rects")]))

    def detect(self, gray: np.ndarray, scale_factor: float = 1.2, min_size: int = 30,
               min_neighbors: int = 3) -> list[tuple[int, int, int, int]]:
        """Faces in a uint8 grayscale image as (x, y, w, h) boxes in its pixels."""
        W, H = self.width, self.height
        raw: list[tuple[int, int, int, int]] = []
        gray = cv2.equalizeHist(gray)
        scale = max(1.0, min_size / W)
        while gray.shape[1] / scale >= W + 1 and gray.shape[0] / scale >= H + 1:
            img = cv2.resize(gray, (int(gray.shape[1] / scale), int(gray.shape[0] / scale)),
                             interpolation=cv2.INTER_LINEAR)
            for x, y in self._detect_at(img):
                raw.append((int(x * scale), int(y * scale), int(W * scale), int(H * scale)))
            scale *= scale_factor
        return _group(raw, min_neighbors)

    def _detect_at(self, img: np.ndarray) -> np.ndarray:
        W, H = self.width, self.height
        ii, sq = cv2.integral2(img, sdepth=cv2.CV_64F)
        step = 2
        ys, xs = np.mgrid[0:img.shape[0] - H:step, 0:img.shape[1] - W:step]
        ys, xs = ys.ravel(), xs.ravel()

        def box(x0, y0, w, h):
            return ii[y0 + h, x0 + w] - ii[y0, x0 + w] - ii[y0 + h, x0] + ii[y0, x0]

        # variance normalisation over the window's inner rectangle, as OpenCV does
        area = (W - 2) * (H - 2)
        s = box(xs + 1, ys + 1, W - 2, H - 2)
        s2 = sq[ys + 1 + H - 2, xs + 1 + W - 2] - sq[ys + 1, xs + 1 + W - 2] - sq[ys + 1 + H - 2, xs + 1] + \
            sq[ys + 1, xs + 1]
        nf = area * s2 - s * s
        nf = np.where(nf > 0, np.sqrt(np.maximum(nf, 0)), 1.0)
        for stage in self.stages:
            if xs.size == 0:
                break
            total = np.zeros(xs.size)
            for fi, thr, lv, rv in zip(stage.feat, stage.thr, stage.left, stage.right, strict=True):
                val = np.zeros(xs.size)
                for rx, ry, rw, rh, wt in self.rects[fi]:
                    val += wt * box(xs + int(rx), ys + int(ry), int(rw), int(rh))
                total += np.where(val < thr * nf,
                                  lv, rv)
            keep = total >= stage.threshold
            xs, ys, nf = xs[keep], ys[keep], nf[keep]
        return np.stack([xs, ys], axis=1) if xs.size else np.zeros((0, 2), int)


def _group(boxes: list[tuple[int, int, int, int]], min_neighbors: int) -> list[tuple[int, int, int, int]]:
    """Merge overlapping raw detections; keep clusters of at least ``min_neighbors`` (OpenCV's groupRectangles)."""
    clusters: list[list[tuple[int, int, int, int]]] = []
    for b in boxes:
        for c in clusters:
            r = c[0]
            delta = 0.2 * (min(r[2], b[2]) + min(r[3], b[3])) * 0.5
            if (abs(r[0] - b[0]) <= delta and abs(r[1] - b[1]) <= delta and abs(r[0] + r[2] - b[0] - b[2]) <= delta
                    and abs(r[1] + r[3] - b[1] - b[3]) <= delta):
                c.append(b)
                break
        else:
            clusters.append([b])
    return [tuple(int(v) for v in np.mean(c, axis=0)) for c in clusters if len(c) >= min_neighbors]


class FaceBlurrer:
    """``blur(image) -> (image, n_faces)``: detect on a copy at most ``detect_max_side`` pixels wide, pixelate
    each face (box grown by ``margin``) in the full-resolution image. Pixelation, unlike a blur, is not invertible."""

    def __init__(self, cascade: Path | str | None = None, detect_max_side: int = 480, margin: float = 0.25,
                 block_px: int = 12):
        self.cascade = HaarCascade(cascade or find_cascade())
        self.detect_max_side, self.margin, self.block_px = detect_max_side, margin, block_px

    def faces(self, image: np.ndarray) -> list[tuple[int, int, int, int]]:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        k = min(1.0, self.detect_max_side / max(gray.shape[:2]))
        small = cv2.resize(gray, None, fx=k, fy=k, interpolation=cv2.INTER_AREA) if k < 1 else gray
        return [(int(x / k), int(y / k), int(w / k), int(h / k)) for x, y, w, h in self.cascade.detect(small)]

    def blur(self, image: np.ndarray) -> tuple[np.ndarray, int]:
        faces = self.faces(image)
        if not faces:
            return image, 0
        out = image.copy()
        for x, y, w, h in faces:
            pixelate(out, x, y, w, h, self.margin, self.block_px)
        return out, len(faces)


def pixelate(image: np.ndarray, x: int, y: int, w: int, h: int, margin: float = 0.25, block_px: int = 12) -> None:
    """Pixelate the box (grown by ``margin``) in place."""
    mx, my = int(w * margin), int(h * margin)
    x0, y0 = max(0, x - mx), max(0, y - my)
    x1, y1 = min(image.shape[1], x + w + mx), min(image.shape[0], y + h + my)
    roi = image[y0:y1, x0:x1]
    if roi.size == 0:
        return
    small = cv2.resize(roi, (max(1, roi.shape[1] // block_px), max(1, roi.shape[0] // block_px)),
                       interpolation=cv2.INTER_AREA)
    image[y0:y1, x0:x1] = cv2.resize(small, (roi.shape[1], roi.shape[0]), interpolation=cv2.INTER_NEAREST)
