"""Declare a node's ROS parameters from its typed settings schema (:mod:`genie4d_core.config`).

``settings = declare_settings(node, VigsSlamSettings)`` declares one parameter per schema field (dotted names for
groups: ``map.enable``) with a ``ParameterDescriptor``: the field's docstring + unit + range as the description,
``IntegerRange`` / ``FloatingPointRange`` from the field's min/max, ``additional_constraints`` listing the choices of
a str field, and ``read_only`` for settings the node reads once. Overrides from ``--ros-args -p`` / ``--params-file``
are then validated by the same code as the YAML loader and returned as the frozen settings dataclass; anything
invalid (wrong type, out of range, not a choice) raises ConfigError naming the node and parameter, which
``run_node`` turns into exit code 2 with the message on stderr.
"""
from __future__ import annotations

from typing import Any, TypeVar

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from genie4d_core.config import flatten, validate_flat
from genie4d_core.config.schema import ParamSpec
from genie4d_core.errors import ConfigError

S = TypeVar("S")

_FLOAT_LIMIT = 1.0e300  # FloatingPointRange needs finite bounds: an open side gets this


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS descriptor of one schema parameter."""
    d = ParameterDescriptor(name=spec.name, description=spec.description, read_only=spec.read_only)
    if spec.choices:
        d.additional_constraints = "one of: " + ", ".join(map(str, spec.choices))
    if spec.type is int and (spec.min is not None or spec.max is not None):
        lo = int(spec.min) if spec.min is not None else -(2**63)
        hi = int(spec.max) if spec.max is not None else 2**63 - 1
        d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
    elif spec.type is float and (spec.min is not None or spec.max is not None):
        lo = float(spec.min) if spec.min is not None else -_FLOAT_LIMIT
        hi = float(spec.max) if spec.max is not None else _FLOAT_LIMIT
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    return d


def declare_settings(node: Node, schema: type[S]) -> S:
    """Declare every parameter of ``schema`` on ``node`` and return the validated settings instance."""
    where = f"{node.get_name()}: parameter"
    values: dict[str, Any] = {}
    for spec in flatten(schema):
        try:
            param = node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except InvalidParameterTypeException as exc:
            raise ConfigError(f"{where} {spec.name}: expected {spec.type.__name__} "
                              f"(ROS parameters are typed, e.g. write 2.0 for a float): {exc}") from exc
        except InvalidParameterValueException as exc:
            raise ConfigError(f"{where} {spec.name}: out of range ({spec.description}): {exc}") from exc
        value = param.value
        if spec.type is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        values[spec.name] = value
    return validate_flat(schema, values, f"{node.get_name()}")


def settings_summary(settings: Any) -> str:
    """One line 'name=value ...' of the non-default parameters (for a start-up log line)."""
    from genie4d_core.config import to_flat

    defaults = to_flat(type(settings)())
    changed = {k: v for k, v in to_flat(settings).items() if defaults.get(k) != v}
    return " ".join(f"{k}={v}" for k, v in changed.items()) or "(defaults)"


__all__ = ["declare_settings", "descriptor", "settings_summary"]
