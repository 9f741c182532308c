"""ROS-free figures: front-end signals of a camera stream (key-frames, dense flow, motion magnitude, corner
trajectories, a video of the tracks) for ``genie4d viz``. OpenCV draws every panel, so sizes are exact pixels."""
from genie4d_core.viz.draw import parse_inset
from genie4d_core.viz.figures import VizConfig, VizResult, keyframe_indices, make_figures
from genie4d_core.viz.signals import (
    Frames,
    Tracks,
    colour_wheel,
    corner_tracks,
    dense_flow,
    flow_magnitude,
    flow_to_rgb,
    load_frames,
    magnitude_to_rgb,
)

__all__ = [
    "Frames",
    "Tracks",
    "VizConfig",
    "VizResult",
    "colour_wheel",
    "corner_tracks",
    "dense_flow",
    "flow_magnitude",
    "flow_to_rgb",
    "keyframe_indices",
    "load_frames",
    "magnitude_to_rgb",
    "make_figures",
    "parse_inset",
]
