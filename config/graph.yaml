# The genie4d node graph: one process per node, started in this order, stopped in reverse order.
# Read by `genie4d launch` / `genie4d run` (pip path) and by launch/genie4d.launch.py (full ROS installs),
# so there is one list of nodes to keep in sync.
#   module:      Python module with main(); run as `python -m <module> --ros-args ...`
#   executable:  console script name in a colcon install (lib/genie4d/<executable>)
#   restart:     max_restarts within window_s after a crash (non-zero exit); 0 = never restart
#   required:    when a required node exits cleanly, the graph is shut down (the replay finished)
nodes:
  - name: vigs_slam
    module: genie4d_ros.nodes.vigs_slam
    executable: vigs_slam
    restart: {max_restarts: 3, window_s: 60.0}
  - name: semantic4d
    module: genie4d_ros.nodes.semantic4d
    executable: semantic4d
    restart: {max_restarts: 3, window_s: 60.0}
  - name: world_model
    module: genie4d_ros.nodes.world_model
    executable: world_model
    restart: {max_restarts: 3, window_s: 60.0}
  - name: ingest
    module: genie4d_ros.nodes.ingest
    executable: ingest
    restart: {max_restarts: 3, window_s: 60.0}
    required: true
