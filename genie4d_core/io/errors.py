"""Errors of the readers and writers: each names the file, and where known the topic and message index."""
from __future__ import annotations

from genie4d_core.errors import Genie4DError


class SourceError(Genie4DError):
    """A sensor source cannot be read (unknown layout, corrupt or truncated file, bad content)."""

    def __init__(self, message: str, *, path: object = None, topic: str | None = None, index: int | None = None):
        where = []
        if path is not None:
            where.append(f"file {path}")
        if topic is not None:
            where.append(f"topic {topic}")
        if index is not None:
            where.append(f"message #{index}")
        super().__init__(f"{message} ({', '.join(where)})" if where else message)
        self.path, self.topic, self.index = path, topic, index


class UnsupportedEncodingError(SourceError):
    """An image encoding genie4d does not decode."""


class CalibrationError(SourceError):
    """Calibration is missing or inconsistent."""
