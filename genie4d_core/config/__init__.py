"""One typed config schema: frozen dataclass settings per node, loaded from ``config/*.yaml`` (``ros__parameters``
form) and validated with errors that name the file and the key. ROS-free: ``genie4d_ros.params`` turns a schema
into declared ROS parameters with descriptors and ranges."""
from genie4d_core.config.loader import load_params_file, load_preset, preset_path, validate_flat
from genie4d_core.config.nodes import (
    NODE_SCHEMAS,
    IngestSettings,
    MapSettings,
    Semantic4DSettings,
    VigsSlamSettings,
    WorldModelSettings,
    register_schema,
)
from genie4d_core.config.schema import ParamSpec, build, field_docs, flatten, group, setting, to_flat

__all__ = [
    "NODE_SCHEMAS",
    "IngestSettings",
    "MapSettings",
    "ParamSpec",
    "Semantic4DSettings",
    "VigsSlamSettings",
    "WorldModelSettings",
    "build",
    "field_docs",
    "flatten",
    "group",
    "load_params_file",
    "load_preset",
    "preset_path",
    "register_schema",
    "setting",
    "to_flat",
    "validate_flat",
]
