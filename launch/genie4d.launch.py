"""ROS 2 launch file for full ROS installs: ``ros2 launch genie4d genie4d.launch.py [config:=euroc] [path:=BAG]``.

It reads the same graph description as ``genie4d launch`` (config/graph.yaml), so there is one list of nodes.
"""
from __future__ import annotations

from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from genie4d_ros.launcher import load_graph, resolve_params_file
from launch import LaunchDescription


def _nodes(context, *args, **kwargs):
    config = LaunchConfiguration("config").perform(context) or None
    path = LaunchConfiguration("path").perform(context)
    params_file = resolve_params_file(config)
    graph = load_graph()
    others = ",".join(s.name for s in graph if s.name != "ingest")
    nodes = []
    for spec in graph:
        parameters = [str(params_file)] if params_file else []
        if spec.name == "ingest" and path:  # a recording: replayed once every other node is ready
            parameters.append({"path": path, "wait_for_ready_nodes": others})
        # required: the graph ends with that node (the replay finished), as `genie4d launch` does
        nodes.append(Node(package="genie4d", executable=spec.executable, name=spec.name, parameters=parameters,
                          output="screen", respawn=spec.max_restarts > 0 and not spec.required,
                          on_exit=Shutdown(reason=f"{spec.name} exited") if spec.required else None))
    return nodes


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="euroc", description="preset (euroc, tum, phone) or YAML"),
        DeclareLaunchArgument("path", default_value="", description="recording replayed by the ingest node"),
        OpaqueFunction(function=_nodes),
    ])
