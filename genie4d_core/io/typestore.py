"""rosbags typestores for reading and writing bags: ROS 2 Kilted and ROS 1 Noetic, each extended with
``genie4d_msgs`` (registered from the ``msg_defs/msg/*.msg`` text) and the tf message types the stores lack."""
from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from genie4d_core.errors import ConfigError

TF_MESSAGE_DEF = "geometry_msgs/TransformStamped[] transforms\n"


def genie4d_msg_dirs() -> list[Path]:
    """Where ``genie4d_msgs`` ``.msg`` files may be: the source tree, then installed ``share/genie4d_msgs/msg``."""
    candidates = [Path(__file__).resolve().parents[2] / "msg_defs" / "msg"]
    prefixes = [sys.prefix] + [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    candidates += [Path(p) / "share" / "genie4d_msgs" / "msg" for p in prefixes]
    return [c for c in candidates if c.is_dir() and any(c.glob("*.msg"))]


def _genie4d_types(ros_version: int) -> dict:
    dirs = genie4d_msg_dirs()
    if not dirs:
        raise ConfigError("genie4d_msgs .msg definitions not found (looked in msg_defs/msg and share/genie4d_msgs/msg)")
    types: dict = {}
    for msg in sorted(dirs[0].glob("*.msg")):
        text = msg.read_text(encoding="utf-8")
        if ros_version == 1:
            text = text.replace("std_msgs/Header", "Header")
        types.update(get_types_from_msg(text, f"genie4d_msgs/msg/{msg.stem}"))
    return types


@functools.cache
def ros2_typestore() -> Typestore:
    """Kilted message definitions + genie4d_msgs (CDR serialisation, rosbag2 / MCAP)."""
    store = get_typestore(Stores.ROS2_KILTED)
    store.register(_genie4d_types(2))
    return store


@functools.cache
def ros1_typestore() -> Typestore:
    """Noetic message definitions + genie4d_msgs + ``tf/tfMessage`` and ``tf2_msgs/TFMessage`` (ROS 1 bags)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    types = _genie4d_types(1)
    for name in ("tf/msg/tfMessage", "tf2_msgs/msg/TFMessage"):
        if name not in store.types:
            types.update(get_types_from_msg(TF_MESSAGE_DEF, name))
    store.register(types)
    return store
