"""Sensor data in and out: one reader for every source (:func:`open_source`) and writers for every format."""
from genie4d_core.io.errors import CalibrationError, SourceError, UnsupportedEncodingError
from genie4d_core.io.source import SensorSource, SourceOptions, StreamInfo, open_source
from genie4d_core.io.writers import FORMATS, SensorWriter, WriteReport, open_writer

__all__ = [
    "FORMATS",
    "CalibrationError",
    "SensorSource",
    "SensorWriter",
    "SourceError",
    "SourceOptions",
    "StreamInfo",
    "UnsupportedEncodingError",
    "WriteReport",
    "open_source",
    "open_writer",
]
