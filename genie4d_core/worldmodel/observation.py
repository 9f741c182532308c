"""What the world model observes of a ``genie4d/points4d`` cloud (torch-free, so the ROS node can import it at start-up
without the model): the newest time slice's finite points with their labels. Shared by the ``world_model`` node and
``perception_eval``, so the evaluation feeds the model exactly what the node graph does."""
from __future__ import annotations

import numpy as np

OBS_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<u4")])


def observed_state(cloud: np.ndarray) -> np.ndarray:
    """A points4d structured array (``semantic4d`` output, ``Points4D.to_structured``) -> the observation the world
    model reads (x y z label): the newest slice only when the cloud has a ``t`` field, and of it the newest keyframe's
    own surface (``track_id`` 0) when the cloud carries one; non-finite points dropped. ValueError when x, y, z or
    label is missing."""
    names = cloud.dtype.names or ()
    missing = [f for f in ("x", "y", "z", "label") if f not in names]
    if missing:
        raise ValueError(f"points4d cloud lacks field(s) {', '.join(missing)} (has {', '.join(names)})")
    if "t" in names and len(cloud):
        cloud = cloud[cloud["t"] >= cloud["t"].max() - 1e-6]
    if "track_id" in names and np.any(cloud["track_id"] == 0):
        cloud = cloud[cloud["track_id"] == 0]
    ok = np.isfinite(cloud["x"]) & np.isfinite(cloud["y"]) & np.isfinite(cloud["z"])
    cloud = cloud[ok]
    out = np.zeros(len(cloud), OBS_DTYPE)
    for f in ("x", "y", "z", "label"):
        out[f] = cloud[f]
    return out
