"""Small recordings for the io tests."""
from __future__ import annotations

import numpy as np

from genie4d_core.types import ImageFrame, ImuSample, PoseSample

T0_NS = 1_403_636_579_763_555_584


def make_samples(n_imu: int = 60, image_every: int = 10, depth: bool = True, seed: int = 0, shape=(48, 64),
                 color: bool = False):
    """A small time-ordered recording: IMU at 200 Hz, images every `image_every` IMU samples, poses at 100 Hz."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_imu):
        t = T0_NS + i * 5_000_000
        out.append(ImuSample(t, rng.normal(size=3), rng.normal(size=3) + np.array([9.81, 0, 0]), "imu0"))
        if i % image_every == 0:
            if color:
                out.append(ImageFrame(t, rng.integers(0, 256, (*shape, 3), dtype=np.uint8), "rgb8", "cam0", "cam0"))
            else:
                out.append(ImageFrame(t, rng.integers(0, 256, shape, dtype=np.uint8), "mono8", "cam0", "cam0"))
            if depth:
                out.append(ImageFrame(t, rng.uniform(0.5, 5.0, shape).astype(np.float32), "32FC1", "depth", "cam0"))
        if i % 2 == 0:
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            out.append(PoseSample(t + 1, rng.normal(size=3), q * np.sign(q[3]), "world", "body"))
    return out
