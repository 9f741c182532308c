"""Load and validate ``config/*.yaml`` in ROS 2 ``ros__parameters`` form against the node schemas.

Accepted layout (what ``--params-file`` takes)::

    vigs_slam:                 # node name (or /namespace/vigs_slam, or /** for every node)
      ros__parameters:
        imu_rate_hz: 200.0
        map:                   # a group: nested mapping, or the dotted key map.enable
          enable: true

Every error is a :class:`~genie4d_core.errors.ConfigError` naming the file, the node and the key: unknown node or
key (with the close names), a value of the wrong type (ROS parameters are typed: ``1`` is not a float) and a value
out of range or not among the choices.
"""
from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

import yaml

from genie4d_core.config.nodes import NODE_SCHEMAS
from genie4d_core.config.schema import build, flatten
from genie4d_core.errors import ConfigError

ROS_BUILTIN_PARAMETERS = {"use_sim_time": bool, "start_type_description_service": bool}
"""Parameters every rclpy node declares itself; allowed in any section."""

PRESET_DIR = Path(__file__).resolve().parents[2] / "config"
"""The source tree's config folder (presets ``euroc``, ``tum``, ``phone``)."""


def _close(name: str, known: list[str]) -> str:
    near = difflib.get_close_matches(name, known, n=3)
    return f" (did you mean {', '.join(near)}?)" if near else ""


def _flatten_yaml(mapping: Any, where: str, prefix: str = "") -> dict[str, Any]:
    if not isinstance(mapping, dict):
        raise ConfigError(f"{where}: expected a mapping of parameters, got {type(mapping).__name__}")
    out = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten_yaml(value, where, name + "."))
        else:
            out[name] = value
    return out


def validate_flat(schema: type, flat: dict[str, Any], where: str) -> Any:
    """Check a flat {dotted name: value} mapping against ``schema`` and build the settings instance.

    where: prefix of every error message (e.g. ``config/euroc.yaml: vigs_slam``)."""
    specs = {s.name: s for s in flatten(schema)}
    values = {}
    for name, value in flat.items():
        if name in ROS_BUILTIN_PARAMETERS:
            if not isinstance(value, ROS_BUILTIN_PARAMETERS[name]):
                raise ConfigError(f"{where}: {name}: expected {ROS_BUILTIN_PARAMETERS[name].__name__}, got {value!r}")
            continue
        spec = specs.get(name)
        if spec is None:
            raise ConfigError(f"{where}: unknown parameter {name!r}{_close(name, list(specs))}")
        problem = spec.check(value)
        if problem is not None:
            raise ConfigError(f"{where}: {name}: {problem}")
        values[name] = value
    return build(schema, values)


def _node_name(section: str) -> str:
    return section.strip("/").rsplit("/", 1)[-1] if section.strip("/") != "**" else "**"


def load_params_file(path: str | Path, schemas: dict[str, type] | None = None) -> dict[str, Any]:
    """Parse and validate a ``ros__parameters`` YAML file.

    Returns {node name: settings instance} for every node section of the file (a ``/**`` section is validated
    against every schema). Raises ConfigError for anything a node would refuse or silently ignore."""
    path = Path(path)
    schemas = NODE_SCHEMAS if schemas is None else schemas
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected node sections at the top level, got {type(doc).__name__}")
    flat_by_node: dict[str, dict[str, Any]] = {}
    wildcard: dict[str, Any] = {}
    for section, body in doc.items():
        where = f"{path}: {section}"
        if not isinstance(body, dict) or set(body) != {"ros__parameters"}:
            raise ConfigError(f"{where}: a node section must hold exactly one key 'ros__parameters'")
        flat = _flatten_yaml(body["ros__parameters"] or {}, where)
        node = _node_name(str(section))
        if node == "**":
            wildcard.update(flat)
            continue
        if node not in schemas:
            raise ConfigError(f"{where}: unknown node {node!r}{_close(node, list(schemas))} "
                              f"(nodes with a schema: {', '.join(sorted(schemas))})")
        flat_by_node.setdefault(node, {}).update(flat)
    out = {}
    for node in schemas if wildcard else ():
        validate_flat(schemas[node], wildcard, f"{path}: /** (applies to {node})")
    for node, flat in flat_by_node.items():
        out[node] = validate_flat(schemas[node], {**wildcard, **flat}, f"{path}: {node}")
    return out


def preset_path(name_or_path: str | Path) -> Path:
    """``euroc`` / ``tum`` / ``phone`` -> ``config/<name>.yaml``; an existing path is returned as is."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        return p
    candidate = PRESET_DIR / f"{name_or_path}.yaml"
    if not candidate.is_file():
        known = sorted(q.stem for q in PRESET_DIR.glob("*.yaml") if q.stem != "graph")
        raise ConfigError(f"unknown preset {name_or_path!r} (presets: {', '.join(known)})")
    return candidate


def load_preset(name_or_path: str | Path) -> dict[str, Any]:
    """:func:`load_params_file` of a preset name or a YAML path."""
    return load_params_file(preset_path(name_or_path))
