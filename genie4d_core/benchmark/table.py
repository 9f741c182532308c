"""One table of a benchmark report (``genie4d eval all``): raw values, formats, status, provenance."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class Table:
    """One table of the report. ``rows`` hold raw values (floats, ints, strings, None for "-"); ``formats`` maps a
    column to a format spec for the HTML (default ``.4f`` for floats). ``status`` is ``ok`` or ``not_available``."""

    key: str
    title: str
    columns: list[str] = field(default_factory=list)
    rows: list[list] = field(default_factory=list)
    formats: dict[str, str] = field(default_factory=dict)
    status: str = "ok"
    reason: str = ""
    meta: dict = field(default_factory=dict)  # machine, data, alignment, command, notes
    figures: list[str] = field(default_factory=list)  # PNG file names beside the report

    def cell(self, column: str, value) -> str:
        """The text of one cell as the report prints it."""
        return format_value(value, self.formats.get(column, ".4f"))

    def to_json(self) -> dict:
        return asdict(self)


def format_value(value, spec: str = ".4f") -> str:
    if value is None:
        return "-"
    if isinstance(value, bool) or isinstance(value, int | np.integer):
        return str(int(value)) if not isinstance(value, bool) else str(value)
    if isinstance(value, float | np.floating):
        return format(float(value), spec) if np.isfinite(value) else str(float(value))
    return str(value)
