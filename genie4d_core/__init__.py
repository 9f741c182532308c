"""genie4d_core: the ROS-free library of genie4d (numpy, torch, OpenCV, GTSAM, rosbags, mcap).

Never imports rclpy or any ``*_msgs`` package; ``tests/core/test_no_ros_imports.py`` enforces it.
"""
from genie4d_core.errors import Genie4DError

__version__ = "0.1.0"

__all__ = ["Genie4DError", "__version__"]
