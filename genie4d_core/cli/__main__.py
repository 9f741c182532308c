"""``python -m genie4d_core.cli COMMAND ...``: the ROS-free commands of ``genie4d`` without ROS installed."""
import sys

from genie4d_core.cli import COMMANDS, run

if __name__ == "__main__":
    sys.exit(run(COMMANDS))
