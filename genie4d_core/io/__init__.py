"""Sensor data in and out: one reader for every source (:func:`open_source`) and a writer for every format
(:func:`open_writer`). This module is the format registry; the base classes are in :mod:`genie4d_core.io.base`."""
from __future__ import annotations

from pathlib import Path

from genie4d_core.errors import ConfigError
from genie4d_core.io.asl import AslSource, AslWriter, is_asl_folder
from genie4d_core.io.bag import BagSource
from genie4d_core.io.base import SensorSource, SensorWriter, SourceOptions, StreamInfo, WriteReport
from genie4d_core.io.errors import CalibrationError, SourceError, UnsupportedEncodingError
from genie4d_core.io.tum import TumFolderSource, TumFolderWriter, is_tum_folder
from genie4d_core.io.writers import McapWriter, Ros1Writer
from genie4d_core.types import CameraModel, ImuNoise

FORMATS = ("mcap", "ros1", "asl", "tum")
"""Output formats of :func:`open_writer`."""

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


def open_source(path: str | Path, options: SourceOptions | None = None, **overrides: object) -> SensorSource:
    """Open any supported recording: EuRoC/TUM ROS 1 bag, EuRoC ASL folder, TUM folder, rosbag2 folder
    (sqlite3 or MCAP), or a bare ``.mcap`` file. Keyword overrides set :class:`SourceOptions` fields."""
    path = Path(path)
    opts = options or SourceOptions()
    for key, value in overrides.items():
        if not hasattr(opts, key):
            raise TypeError(f"open_source() got an unknown option {key!r}")
        setattr(opts, key, value)
    if not path.exists():
        raise SourceError("no such file or folder", path=path)
    if path.is_file():
        if path.suffix in (".bag", ".mcap", ".db3"):
            return BagSource(path, opts)
        raise SourceError(f"unknown file type {path.suffix!r} (expected .bag, .mcap, or a folder)", path=path)
    if (path / "metadata.yaml").is_file():
        return BagSource(path, opts)
    if is_asl_folder(path):
        return AslSource(path, opts)
    if is_tum_folder(path):
        return TumFolderSource(path, opts)
    bags = sorted(path.glob("*.bag")) + sorted(path.glob("*.mcap"))
    if len(bags) == 1:
        return BagSource(bags[0], opts)
    raise SourceError("not a recognised recording: expected a .bag/.mcap file, a rosbag2 folder (metadata.yaml), "
                      "an EuRoC ASL folder (mav0/) or a TUM folder (rgb.txt)", path=path)


def open_writer(fmt: str, path: str | Path, cameras: dict[str, CameraModel], imu_noise: ImuNoise | None = None,
                *, layout: str | None = None, camera_rate_hz: float | None = None) -> SensorWriter:
    """Writer for ``fmt`` in FORMATS. ``layout`` (ros1 only): ``euroc`` or ``tum``."""
    if fmt == "mcap":
        return McapWriter(path, cameras, imu_noise, camera_rate_hz=camera_rate_hz)
    if fmt == "ros1":
        return Ros1Writer(path, cameras, imu_noise, camera_rate_hz=camera_rate_hz, layout=layout or "euroc")
    if fmt == "asl":
        return AslWriter(path, cameras, imu_noise, camera_rate_hz=camera_rate_hz)
    if fmt == "tum":
        return TumFolderWriter(path, cameras, imu_noise, camera_rate_hz=camera_rate_hz)
    raise ConfigError(f"unknown output format {fmt!r} (known: {', '.join(FORMATS)})")
