"""The standard 3DGS PLY writer on plain arrays (no torch import: the odometry process saves its map with it).

Layout (binary little-endian, one ``vertex`` element, float32 properties in :data:`PLY_PROPERTIES` order): raw
parameters — opacity is the logit, ``scale_*`` the log standard deviation [log m], ``rot_*`` the quaternion w x y z
(unnormalised), normals zero (unused by 3DGS, kept for viewer compatibility). SH degree 0: no ``f_rest_*``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

PLY_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                  "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


def ply_array(raw: dict[str, np.ndarray]) -> np.ndarray:
    """Gaussian parameters (``means`` (N, 3), ``quats_wxyz`` (N, 4), ``log_scales`` (N, 3), ``opacity_logits`` (N,),
    ``f_dc`` (N, 3)) -> (N,) structured float32 array with :data:`PLY_PROPERTIES`."""
    n = len(raw["means"])
    arr = np.zeros(n, dtype=np.dtype([(p, "<f4") for p in PLY_PROPERTIES]))
    for i, c in enumerate("xyz"):
        arr[c] = raw["means"][:, i]
    for i in range(3):
        arr[f"f_dc_{i}"] = raw["f_dc"][:, i]
        arr[f"scale_{i}"] = raw["log_scales"][:, i]
    for i in range(4):
        arr[f"rot_{i}"] = raw["quats_wxyz"][:, i]
    arr["opacity"] = np.asarray(raw["opacity_logits"]).reshape(n)
    return arr


def write_ply_arrays(raw: dict[str, np.ndarray], path: str | Path) -> Path:
    """Write Gaussian parameters (see :func:`ply_array`) as a binary 3DGS PLY; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = ply_array(raw)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(arr)}"]
    header += [f"property float {p}" for p in PLY_PROPERTIES]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(arr.tobytes())
    return path
