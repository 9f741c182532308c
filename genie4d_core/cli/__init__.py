"""The ROS-free sub-commands of ``genie4d`` (synth, info, convert, eval, train, map, viz, capture, world-model):
argparse front-ends over the library, importable and testable without ROS. The ``genie4d`` entry point
(``genie4d_ros.cli``) dispatches to them beside the commands that need ROS (run, launch, doctor, view,
capture-server)."""
