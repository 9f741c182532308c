"""ROS-free sub-commands of the ``genie4d`` CLI (they call genie4d_core only)."""
