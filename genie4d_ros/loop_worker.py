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


class LoopWorker:
    """Loop closure in a thread. ``on_loop(event, path)`` runs on the worker thread after each accepted loop, with
    the corrected keyframes ``[(t_ns, T_map_body)]``."""

    def __init__(self, camera: CameraModel, settings: LoopClosureSettings, logger,
                 on_loop: Callable[[LoopEvent, list[tuple[int, np.ndarray]]], None],
                 vocabulary: Vocabulary | None = None) -> None:
        self.closer = LoopCloser(camera, settings, vocabulary)
        self.settings = settings
        self.logger = logger
        self.on_loop = on_loop
        self.inbox: DropOldestInbox = DropOldestInbox(settings.queue_depth)
        self._T_map_odom = np.eye(4)
        self._lock = threading.Lock()
        self.errors = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name="vigs-slam-loop", daemon=True)
        self._thread.start()

    @property
    def T_map_odom(self) -> np.ndarray:
        with self._lock:
            return self._T_map_odom.copy()

    def put(self, t_ns: int, image: np.ndarray, T_odom_body: np.ndarray, lm_px: np.ndarray, lm_world: np.ndarray,
            track_px: np.ndarray | None) -> None:
        """Queue a keyframe; never blocks."""
        self.inbox.put((t_ns, image, np.array(T_odom_body, float), np.array(lm_px), np.array(lm_world),
                        None if track_px is None else np.array(track_px)))

    def _run(self) -> None:
        while True:
            item = self.inbox.get(timeout_s=0.2)
            if item is None:
                if self.inbox.closed:
                    return
                continue
            try:
                event = self.closer.add_keyframe(*item[:5], track_px=item[5])
                with self._lock:
                    self._T_map_odom = self.closer.map_from_odom()
                if event is not None:
                    self.on_loop(event, self.closer.corrected_keyframes())
            except Exception as exc:  # a failing keyframe is counted; the odometry and later keyframes go on
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                self.logger.warning(f"loop closure: keyframe skipped: {self.last_error}", throttle_duration_sec=5.0)
            finally:
                self.inbox.done()

    def counts(self) -> dict:
        r = self.closer.report()
        out = {k if k.startswith("loop_") else f"loop_{k}": v for k, v in r.items()
               if k not in ("rejected", "ms_per_keyframe")}
        out.update({f"loop_rejected_{k.replace(' ', '_')}": v for k, v in r["rejected"].items()})
        out["loop_ms_per_keyframe"] = f"{r['ms_per_keyframe']:.1f}"
        out["loop_keyframes_dropped"] = self.inbox.dropped
        out["loop_errors"] = self.errors
        return out

    def close(self, timeout_s: float = 0.5) -> None:
        deadline = time.monotonic() + timeout_s
        while self.inbox.pending and time.monotonic() < deadline:
            time.sleep(0.02)
        self.inbox.close()
        self._thread.join(timeout=max(0.0, deadline - time.monotonic()) + 0.1)
