"""Schema machinery: typed parameter fields, their documentation, and the flat ``a.b.c`` view ROS parameters use.

A node's settings are one frozen dataclass. Every field is declared with :func:`setting` (units, range, choices,
read-only flag) and documented by the string literal right below it (the nerfstudio / attribute-docstring style); the
same text becomes the ROS ``ParameterDescriptor.description``. A field whose type is another such dataclass is a
group: its fields are the parameters ``<group>.<name>`` (``map.enable``), written as nested mappings in YAML.
"""
from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import math
import textwrap
import typing
from dataclasses import dataclass
from typing import Any

SCALAR_TYPES = (bool, int, float, str)


def setting(default: Any, *, unit: str = "", min: float | None = None, max: float | None = None,
            choices: tuple = (), read_only: bool = True) -> Any:
    """A dataclass field with parameter metadata.

    unit: physical unit shown in the description (``s``, ``m/s^2/sqrt(Hz)``); min/max: inclusive range of an int or
    float field; choices: the allowed values of a str field; read_only: the node reads it once at start-up, so
    changing it at run time is refused by ROS instead of silently ignored."""
    meta = {"unit": unit, "min": min, "max": max, "choices": tuple(choices), "read_only": read_only}
    return dataclasses.field(default=default, metadata=meta)


def group(cls: type) -> Any:
    """A nested settings group (its fields become ``<name>.<field>`` parameters)."""
    return dataclasses.field(default_factory=cls, metadata={"group": True})


@dataclass(frozen=True)
class ParamSpec:
    """One flat parameter of a schema."""

    name: str
    """Dotted ROS parameter name (``map.enable``)."""
    type: type
    """One of bool, int, float, str."""
    default: Any
    """Default value (of ``type``)."""
    doc: str
    """The field's docstring."""
    unit: str = ""
    """Physical unit, '' when dimensionless."""
    min: float | None = None
    """Inclusive lower bound (int / float)."""
    max: float | None = None
    """Inclusive upper bound (int / float)."""
    choices: tuple = ()
    """Allowed values (str)."""
    read_only: bool = True
    """Refuse changes after start-up."""

    @property
    def description(self) -> str:
        """The docstring with the unit, range and choices appended (the ROS descriptor text)."""
        parts = [self.doc]
        if self.unit:
            parts.append(f"[{self.unit}]")
        if self.min is not None or self.max is not None:
            lo = "-inf" if self.min is None else self.min
            hi = "inf" if self.max is None else self.max
            parts.append(f"range {lo}..{hi}")
        if self.choices:
            parts.append("one of: " + ", ".join(map(str, self.choices)))
        return " ".join(p for p in parts if p)

    def check(self, value: Any) -> str | None:
        """None when ``value`` is valid for this parameter, else what is wrong (for an error message)."""
        t = self.type
        if t is bool and not isinstance(value, bool):
            return f"expected true/false, got {value!r} ({type(value).__name__})"
        if t is int and (isinstance(value, bool) or not isinstance(value, int)):
            return f"expected an integer, got {value!r} ({type(value).__name__})"
        if t is float:
            if isinstance(value, bool) or not isinstance(value, float):
                hint = f" (write {value}.0: ROS parameters are typed)" if isinstance(value, int) and \
                    not isinstance(value, bool) else ""
                return f"expected a float, got {value!r} ({type(value).__name__}){hint}"
            if not math.isfinite(value):
                return f"expected a finite float, got {value!r}"
        if t is str and not isinstance(value, str):
            return f"expected a string, got {value!r} ({type(value).__name__})"
        if t in (int, float):
            if self.min is not None and value < self.min:
                return f"{value!r} is below the minimum {self.min}"
            if self.max is not None and value > self.max:
                return f"{value!r} is above the maximum {self.max}"
        if self.choices and value not in self.choices:
            return f"{value!r} is not available (available: {', '.join(map(str, self.choices))}; {self.doc})"
        return None


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass: {field name: the string literal that follows its declaration}, the
    fields inherited from a base settings class included."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if dataclasses.is_dataclass(base):
            docs.update(field_docs(base))
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):  # no source (frozen app, REPL): descriptions without docs
        return docs
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for stmt, nxt in itertools.pairwise(body):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and isinstance(nxt, ast.Expr) \
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def is_schema(cls: Any) -> bool:
    return isinstance(cls, type) and dataclasses.is_dataclass(cls)


@functools.cache
def flatten(cls: type, prefix: str = "") -> tuple[ParamSpec, ...]:
    """All parameters of schema ``cls`` in declaration order, groups expanded to dotted names."""
    if not is_schema(cls):
        raise TypeError(f"{cls!r} is not a settings dataclass")
    hints, docs, out = _field_types(cls), field_docs(cls), []
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        name = prefix + f.name
        if is_schema(t):
            out.extend(flatten(t, name + "."))
            continue
        if t not in SCALAR_TYPES:
            raise TypeError(f"{cls.__name__}.{f.name}: parameter type {t!r} is not one of bool, int, float, str")
        if f.default is dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: every parameter needs a default")
        m = f.metadata
        out.append(ParamSpec(name, t, f.default, docs.get(f.name, ""), m.get("unit", ""), m.get("min"),
                             m.get("max"), tuple(m.get("choices", ())), bool(m.get("read_only", True))))
    return tuple(out)


def build(cls: type, flat: dict[str, Any], prefix: str = "") -> Any:
    """Instantiate schema ``cls`` from a flat {dotted name: value} mapping (missing names keep their defaults).
    Values are not checked here: see :func:`genie4d_core.config.loader.validate_flat`."""
    hints, kwargs = _field_types(cls), {}
    for f in dataclasses.fields(cls):
        name = prefix + f.name
        t = hints[f.name]
        if is_schema(t):
            kwargs[f.name] = build(t, flat, name + ".")
        elif name in flat:
            kwargs[f.name] = flat[name]
    return cls(**kwargs)


def to_flat(settings: Any, prefix: str = "") -> dict[str, Any]:
    """Settings instance -> {dotted name: value}."""
    out = {}
    for f in dataclasses.fields(settings):
        v = getattr(settings, f.name)
        if dataclasses.is_dataclass(v):
            out.update(to_flat(v, prefix + f.name + "."))
        else:
            out[prefix + f.name] = v
    return out
