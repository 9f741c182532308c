"""The ``vigs_slam`` node's loop closure off the odometry path: keyframes go into a bounded drop-oldest inbox and one
worker thread runs :class:`~genie4d_core.slam.loop.LoopCloser` on them (OpenCV and NumPy release the GIL for the heavy
parts). The node reads :attr:`LoopWorker.T_map_odom` whenever it publishes a pose and is called back with the
corrected keyframe path and each accepted loop."""
from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from genie4d_core.config.nodes import LoopClosureSettings
from genie4d_core.errors import ConfigError
from genie4d_core.slam.loop import DEFAULT_VOCABULARY, LoopCloser, LoopEvent, Vocabulary
from genie4d_core.types import CameraModel
from genie4d_ros.inbox import DropOldestInbox


def load_vocabulary(settings: LoopClosureSettings) -> Vocabulary:
    """The place vocabulary the settings name (empty: the shipped one); ConfigError with the parameter's name when it
    cannot be read, so a bad path stops the node at start-up instead of its worker thread later."""
    path = settings.vocabulary or DEFAULT_VOCABULARY
    try:
        return Vocabulary.load(path)
    except ValueError as exc:
        raise ConfigError(f"loop_closure.vocabulary: {exc}") from exc


def check_place_map(settings: LoopClosureSettings, vocabulary: Vocabulary) -> None:
    """ConfigError with the parameter's name when ``loop_closure.map_path`` is not a place map made with this
    vocabulary (checked at start-up, before the worker loads it)."""
    from genie4d_core.slam.loop.place_map import read_place_map, vocabulary_digest

    try:
        saved = read_place_map(settings.map_path)
    except ConfigError as exc:
        raise ConfigError(f"loop_closure.map_path: {exc}") from exc
    if saved.vocabulary_sha256 != vocabulary_digest(vocabulary):
        raise ConfigError(f"loop_closure.map_path: {settings.map_path} was saved with another place vocabulary than "
                          f"loop_closure.vocabulary")


class LoopWorker:
    """Loop closure in a thread. ``on_loop(event, path)`` runs on the worker thread after each accepted loop, with
    the corrected keyframes ``[(t_ns, T_map_body)]``."""

    def __init__(self, camera: CameraModel, settings: LoopClosureSettings, logger,
                 on_loop: Callable[[LoopEvent, list[tuple[int, np.ndarray]]], None],
                 vocabulary: Vocabulary | None = None) -> None:
        self.closer = LoopCloser(camera, settings, vocabulary)
        if settings.map_path:
            self.closer.load_map(settings.map_path)
        self.settings = settings
        self.logger = logger
        self.on_loop = on_loop
        self.inbox: DropOldestInbox = DropOldestInbox(settings.queue_depth)
        self._T_map_odom = np.eye(4)
        self._lock = threading.Lock()
        self._closer_lock = threading.Lock()  # the closer is used by the worker and by save_map
        self.errors = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name="vigs-slam-loop", daemon=True)
        self._thread.start()

    @property
    def T_map_odom(self) -> np.ndarray:
        with self._lock:
            return self._T_map_odom.copy()

    def put(self, t_ns: int, image: np.ndarray, T_odom_body: np.ndarray, lm_px: np.ndarray, lm_world: np.ndarray,
            track_px: np.ndarray | None, segment: int = 0) -> None:
        """Queue a keyframe (``segment``: the VIO's); never blocks."""
        self.inbox.put((t_ns, image, np.array(T_odom_body, float), np.array(lm_px), np.array(lm_world),
                        None if track_px is None else np.array(track_px), int(segment)))

    def save_map(self, folder) -> int:
        """Write the place map (:meth:`LoopCloser.save_map`) between two keyframes; returns the keyframes written."""
        with self._closer_lock:
            return self.closer.save_map(folder)

    def _run(self) -> None:
        while True:
            item = self.inbox.get(timeout_s=0.2)
            if item is None:
                if self.inbox.closed:
                    return
                continue
            try:
                with self._closer_lock:
                    event = self.closer.add_keyframe(*item[:5], track_px=item[5], segment=item[6])
                    T_map_odom = self.closer.map_from_odom()
                    keyframes = self.closer.corrected_keyframes() if event is not None else None
                with self._lock:
                    self._T_map_odom = T_map_odom
                if event is not None:
                    self.on_loop(event, keyframes)
            except Exception as exc:  # a failing keyframe is counted; the odometry and later keyframes go on
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                self.logger.warning(f"loop closure: keyframe skipped: {self.last_error}", throttle_duration_sec=5.0)
            finally:
                self.inbox.done()

    def counts(self) -> dict:
        r = self.closer.report()
        out = {k if k.startswith("loop_") else f"loop_{k}": v for k, v in r.items()
               if k not in ("rejected", "ms_per_keyframe", "map_keyframes") or (k == "map_keyframes" and v)}
        out.update({f"loop_rejected_{k.replace(' ', '_')}": v for k, v in r["rejected"].items()})
        out["loop_ms_per_keyframe"] = f"{r['ms_per_keyframe']:.1f}"
        out["loop_keyframes_dropped"] = self.inbox.dropped
        if self.closer.loaded_map is not None:
            out["loop_localised"] = self.closer.localised
        out["loop_errors"] = self.errors
        return out

    def close(self, timeout_s: float = 0.5) -> None:
        deadline = time.monotonic() + timeout_s
        while self.inbox.pending and time.monotonic() < deadline:
            time.sleep(0.02)
        self.inbox.close()
        self._thread.join(timeout=max(0.0, deadline - time.monotonic()) + 0.1)
