"""Per-session MCAP recording (after face blurring, with the published stamps) under a retention policy."""
from __future__ import annotations

import datetime as dt
import logging
import threading
from pathlib import Path

from genie4d_core.capture.config import RecordingConfig
from genie4d_core.capture.retention import apply_retention
from genie4d_core.io import open_writer
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

log = logging.getLogger("genie4d.capture.recording")


class RecordingManager:
    """Knows which recordings are open (so retention never deletes them) and applies the policy."""

    def __init__(self, config: RecordingConfig):
        if config.directory is None:
            raise ValueError("RecordingManager needs a directory")
        self.config = config
        self.directory = Path(config.directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._open: set[Path] = set()
        self._lock = threading.Lock()

    def new_recorder(self) -> SessionRecorder:
        return SessionRecorder(self)

    def enforce(self) -> list[Path]:
        with self._lock:
            protect = set(self._open)
        return apply_retention(self.directory, self.config.retention, protect=protect).deleted

    def _opened(self, path: Path) -> None:
        with self._lock:
            self._open.add(path.resolve())

    def _closed(self, path: Path) -> None:
        with self._lock:
            self._open.discard(path.resolve())


class SessionRecorder:
    def __init__(self, manager: RecordingManager):
        self.manager = manager
        self.path: Path | None = None
        self._writer = None

    def start(self, info) -> None:
        stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S")
        self.path = self.manager.directory / f"capture_{stamp}_{info.session_id}.mcap"
        noise = ImuNoise(rate_hz=info.imu_rate_hz) if info.imu_rate_hz > 0 else None
        self.manager._opened(self.path)
        self._writer = open_writer("mcap", self.path, {"cam0": info.camera}, noise)
        self.manager.enforce()
        log.info("recording session %s to %s", info.session_id, self.path)

    def imu(self, samples: list[ImuSample]) -> None:
        for s in samples:
            self._writer.write(s)

    def frame(self, frame: ImageFrame) -> None:
        self._writer.write(frame)

    def stop(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            self.manager._closed(self.path)
            self.manager.enforce()
