"""Map export: the standard 3DGS PLY (as written by the reference implementation and read by its viewers) and a
structured numpy array for ``sensor_msgs/PointCloud2`` (``genie4d/map``).

PLY layout: :mod:`genie4d_core.slam.ply` (the torch-free writer).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import Genie4DError
from genie4d_core.slam.gaussians.model import GaussianModel
from genie4d_core.slam.ply import PLY_PROPERTIES, write_ply_arrays

POINTCLOUD_DTYPE = np.dtype([
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4"), ("opacity", "<f4"),
    ("scale_x", "<f4"), ("scale_y", "<f4"), ("scale_z", "<f4"),
    ("rot_w", "<f4"), ("rot_x", "<f4"), ("rot_y", "<f4"), ("rot_z", "<f4"),
])
"""PointCloud2 layout of the map: position [m, world], ``rgb`` packed 0x00RRGGBB uint32 bits in a float32 (the PCL
convention RViz reads), opacity in [0, 1], per-axis standard deviation [m], unit quaternion w x y z."""


class PlyError(Genie4DError):
    """A PLY file is not a 3DGS Gaussian file genie4d can read."""


def write_ply(model: GaussianModel, path: str | Path) -> Path:
    """Write ``model`` as a binary 3DGS PLY (:func:`genie4d_core.slam.ply.write_ply_arrays`); returns the path."""
    return write_ply_arrays({k: v.cpu().numpy().astype(np.float32) for k, v in model.detached().items()}, path)


def read_ply(path: str | Path) -> GaussianModel:
    """Read a binary little-endian 3DGS PLY (float properties; extra properties such as ``f_rest_*`` ignored)."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise PlyError(f"{path}: not a PLY file (no 'ply' magic line)")
        props, n, fmt = [], None, None
        while True:
            line = f.readline()
            if not line:
                raise PlyError(f"{path}: header has no end_header")
            tok = line.decode("ascii", "replace").split()
            if not tok:
                continue
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                if tok[1] != "vertex":
                    raise PlyError(f"{path}: unexpected element {tok[1]!r} (a 3DGS PLY has only 'vertex')")
                n = int(tok[2])
            elif tok[0] == "property":
                if tok[1] != "float":
                    raise PlyError(f"{path}: property {tok[-1]} is {tok[1]}; 3DGS PLY properties are float")
                props.append(tok[2])
            elif tok[0] == "end_header":
                break
        if fmt != "binary_little_endian" or n is None:
            raise PlyError(f"{path}: need 'format binary_little_endian' and a vertex element, got {fmt!r}")
        missing = [p for p in PLY_PROPERTIES if p not in props and not p.startswith("n")]
        if missing:
            raise PlyError(f"{path}: missing 3DGS properties {', '.join(missing)}")
        arr = np.frombuffer(f.read(n * 4 * len(props)), dtype=np.dtype([(p, "<f4") for p in props]), count=n)
    col = lambda *names: torch.from_numpy(np.stack([arr[c] for c in names], 1).astype(np.float32))  # noqa: E731
    return GaussianModel(col("x", "y", "z"), col("rot_0", "rot_1", "rot_2", "rot_3"),
                         col("scale_0", "scale_1", "scale_2"), torch.from_numpy(arr["opacity"].astype(np.float32)),
                         col("f_dc_0", "f_dc_1", "f_dc_2"))


def to_pointcloud_array(model: GaussianModel) -> np.ndarray:
    """(N,) structured array with :data:`POINTCLOUD_DTYPE` (``genie4d/map`` PointCloud2 payload)."""
    with torch.no_grad():
        means = model.means.cpu().numpy()
        rgb8 = np.round(model.rgb.cpu().numpy() * 255.0).astype(np.uint32)
        q = model.quats_wxyz / model.quats_wxyz.norm(dim=1, keepdim=True).clamp_min(1e-12)
        q, s, o = q.cpu().numpy(), model.scales.cpu().numpy(), model.opacities.cpu().numpy()
    arr = np.zeros(len(model), dtype=POINTCLOUD_DTYPE)
    arr["x"], arr["y"], arr["z"] = means[:, 0], means[:, 1], means[:, 2]
    packed = (rgb8[:, 0] << 16) | (rgb8[:, 1] << 8) | rgb8[:, 2]
    arr["rgb"] = packed.astype(np.uint32).view(np.float32)
    arr["opacity"] = o
    arr["scale_x"], arr["scale_y"], arr["scale_z"] = s[:, 0], s[:, 1], s[:, 2]
    arr["rot_w"], arr["rot_x"], arr["rot_y"], arr["rot_z"] = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return arr
