"""The ``genie4d`` command line: the ROS-free commands of :mod:`genie4d_core.cli` plus the ones that need ROS.

Each sub-command lives in its own module and registers itself through :data:`SUBCOMMANDS`
(``name -> (help line, "module:register")``); only the module of the command that runs is imported, so that a
missing optional dependency breaks only the command that needs it and ``genie4d --help`` imports none.
"""
from __future__ import annotations

import sys
from collections.abc import Sequence

from genie4d_core.cli import COMMANDS, run

ROS_COMMANDS: dict[str, tuple[str, str]] = {
    "doctor": ("check the installation: versions, message packages, a DDS pub/sub self-test",
               "genie4d_ros.doctor:register"),
    "view": ("serve the running graph's topics to Foxglove over a local WebSocket (foxglove-sdk)",
             "genie4d_ros.commands.view:register"),
    "capture-server": ("live capture server: phones/desktop clients stream camera + IMU over WebSocket, published as "
                       "ROS topics", "genie4d_ros.commands.capture_server:register"),
    "run": ("main job: replay a recording through the node graph, record every topic, write a report",
            "genie4d_ros.commands.run:register"),
    "launch": ("run the node graph (config/graph.yaml) as one process per node, restarting crashed nodes",
               "genie4d_ros.commands.launch:register"),
}
SUBCOMMANDS: dict[str, tuple[str, str]] = {"doctor": ROS_COMMANDS["doctor"], **COMMANDS,
                                          **{k: v for k, v in ROS_COMMANDS.items() if k != "doctor"}}


def main(argv: Sequence[str] | None = None) -> int:
    return run(SUBCOMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
