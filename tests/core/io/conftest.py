from __future__ import annotations

from dataclasses import replace

import pytest

from genie4d_core.io.calibration import euroc_cam0


@pytest.fixture
def small_camera():
    """EuRoC cam0's distortion and mount on a 64x48 image (small, fast tests)."""
    return replace(euroc_cam0(), width=64, height=48, fx=45.8, fy=45.7, cx=32.0, cy=24.0)
