"""Face blurring: the Haar cascade (Debian opencv-data; opencv 5 wheels ship none) finds drawn faces, the faces
are pixelated and everything else is left untouched."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from genie4d_core.capture import faceblur
from genie4d_core.errors import ConfigError

try:
    faceblur.find_cascade()
    HAVE_CASCADE = True
except ConfigError:
    HAVE_CASCADE = False


def draw_face(img: np.ndarray, cx: int, cy: int, s: int) -> None:
    cv2.ellipse(img, (cx, cy), (int(s * 0.42), int(s * 0.55)), 0, 0, 360, 200, -1)
    for dx in (-1, 1):
        cv2.ellipse(img, (cx + dx * int(s * 0.18), cy - int(s * 0.12)), (int(s * 0.09), int(s * 0.05)), 0, 0, 360, 40,
                    -1)
        cv2.line(img, (cx + dx * int(s * 0.08), cy - int(s * 0.24)), (cx + dx * int(s * 0.3), cy - int(s * 0.26)), 60,
                 max(2, int(s * 0.04)))
    cv2.line(img, (cx, cy - int(s * 0.05)), (cx, cy + int(s * 0.15)), 150, max(2, int(s * 0.03)))
    cv2.ellipse(img, (cx, cy + int(s * 0.28)), (int(s * 0.16), int(s * 0.05)), 0, 0, 360, 80, -1)


@pytest.mark.skipif(not HAVE_CASCADE, reason="no Haar cascade: apt-get install opencv-data")
def test_faces_are_found_and_pixelated() -> None:
    rng = np.random.default_rng(0)
    img = np.clip(110 + rng.integers(0, 30, (240, 376)), 0, 255).astype(np.uint8)
    draw_face(img, 120, 120, 110)
    img = cv2.GaussianBlur(img, (5, 5), 0)
    rgb = np.dstack([img] * 3)
    blurrer = faceblur.FaceBlurrer(detect_max_side=376)
    out, n = blurrer.blur(rgb)
    assert n >= 1
    x, y, w, h = blurrer.faces(rgb)[0]
    assert abs(x + w / 2 - 120) < 25 and abs(y + h / 2 - 120) < 30
    assert not np.array_equal(out[100:140, 100:140], rgb[100:140, 100:140])
    np.testing.assert_array_equal(out[:, 300:], rgb[:, 300:])  # far from the face: untouched
    blank = np.full((120, 160), 90, np.uint8)
    same, n0 = blurrer.blur(blank)
    assert n0 == 0 and same is blank


def test_missing_cascade_is_a_clear_error(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("GENIE4D_HAAR_CASCADE", str(tmp_path / "missing.xml"))
    monkeypatch.setattr(faceblur, "SEARCH_DIRS", ())
    with pytest.raises(ConfigError, match="opencv-data"):
        faceblur.find_cascade()


def test_pixelate_only_touches_the_box() -> None:
    img = np.random.default_rng(1).integers(0, 255, (50, 60), dtype=np.uint8)
    out = img.copy()
    faceblur.pixelate(out, 10, 10, 20, 20, margin=0.0, block_px=5)
    np.testing.assert_array_equal(out[:10], img[:10])
    np.testing.assert_array_equal(out[:, 31:], img[:, 31:])
    assert len(np.unique(out[10:30, 10:30])) <= 16
