"""genie4d_ros: the thin rclpy layer of genie4d (nodes, message conversions, launcher, CLI).

Importing this package does not import rclpy; each module that needs it imports it itself, so that
``genie4d --help`` and the ROS-free commands work where ROS 2 is not installed.
"""
