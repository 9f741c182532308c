"""The ``vigs_slam`` node's loop closure off the odometry path: keyframes go into a bounded drop-oldest inbox; a pump
thread hands them one at a time to a niced child process (its own interpreter, so the loop closer never holds the
VIO's GIL) that runs :class:`~genie4d_core.slam.loop.LoopCloser`. The child sends back, per keyframe, the current
``T_map_odom``, the closer's counts and any accepted loop with the corrected keyframes. The node reads
:attr:`LoopWorker.T_map_odom` whenever it publishes a pose and is called back with each loop."""
from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from genie4d_core.config.nodes import LoopClosureSettings
from genie4d_core.errors import ConfigError
from genie4d_core.slam.estimator import WindowEstimate
from genie4d_core.slam.loop import DEFAULT_VOCABULARY, LoopEvent, Vocabulary
from genie4d_core.types import CameraModel
from genie4d_ros.child_process import ChildProcess, requests_until_stop
from genie4d_ros.inbox import DropOldestInbox

SAVE_TIMEOUT_S = 30.0
"""Longest wait of ``~/save_map`` for the child to write the place map [s]."""


def load_vocabulary(settings: LoopClosureSettings) -> Vocabulary:
    """The place vocabulary the settings name (empty: the shipped one); ConfigError with the parameter's name when it
    cannot be read, so a bad path stops the node at start-up instead of its worker later."""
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


def _loop_process(camera: CameraModel, settings: LoopClosureSettings, vocabulary: Vocabulary, requests,
                  results) -> None:
    """Child process of :class:`LoopWorker`. Sends ``("ready", report)`` once set up (``("error", message)`` when it
    cannot start), then per request ``("keyframe", (t_ns, image, T, lm_px, lm_world, track_px, segment, lm_ids,
    window))`` a ``("state", (T_map_odom, report, event or None, corrected keyframes or None))`` or
    ``("error", message)``, and per ``("save", folder)`` a ``("saved", keyframes written)`` or
    ``("error", message)``; None stops it."""
    import os

    from genie4d_core.slam.loop import LoopCloser

    requests_in = requests_until_stop(requests)
    try:
        os.nice(10)  # the VIO keeps priority on a busy machine
    except OSError:
        pass
    try:
        closer = LoopCloser(camera, settings, vocabulary)
        if settings.map_path:
            closer.load_map(settings.map_path)
    except Exception as exc:
        results.put(("error", f"cannot start the loop closer: {type(exc).__name__}: {exc}"))
        return
    results.put(("ready", closer.report()))
    for kind, payload in requests_in:
        try:
            if kind == "save":
                results.put(("saved", closer.save_map(payload)))
                continue
            t_ns, image, T, lm_px, lm_world, track_px, segment, lm_ids, window = payload
            event = closer.add_keyframe(t_ns, image, T, lm_px, lm_world, track_px=track_px, segment=segment,
                                        lm_ids=lm_ids, window=window)
            results.put(("state", (closer.map_from_odom(), closer.report(), event,
                                   closer.corrected_keyframes() if event is not None else None)))
        except Exception as exc:  # a failing keyframe is counted; later keyframes go on
            results.put(("error", f"{type(exc).__name__}: {exc}"))


class LoopWorker:
    """Loop closure in a child process. ``on_loop(event, path)`` runs on the pump thread after each accepted loop,
    with the corrected keyframes ``[(t_ns, T_map_body)]``."""

    def __init__(self, camera: CameraModel, settings: LoopClosureSettings, logger,
                 on_loop: Callable[[LoopEvent, list[tuple[int, np.ndarray]]], None],
                 vocabulary: Vocabulary | None = None) -> None:
        self.settings = settings
        self.logger = logger
        self.on_loop = on_loop
        self.inbox: DropOldestInbox = DropOldestInbox(settings.queue_depth)
        self._T_map_odom = np.eye(4)
        self._report: dict = {}
        self._lock = threading.Lock()
        self._saves: queue.Queue = queue.Queue()
        self.errors = 0
        self.last_error = ""
        self.map_loaded = bool(settings.map_path)
        self._child = ChildProcess(_loop_process, (camera, settings, vocabulary or load_vocabulary(settings)),
                                   "vigs-slam-loop")
        self._thread = threading.Thread(target=self._pump, name="vigs-slam-loop", daemon=True)
        self._thread.start()

    @property
    def T_map_odom(self) -> np.ndarray:
        with self._lock:
            return self._T_map_odom.copy()

    def put(self, t_ns: int, image: np.ndarray, T_odom_body: np.ndarray, lm_px: np.ndarray, lm_world: np.ndarray,
            track_px: np.ndarray | None, segment: int = 0, lm_ids: np.ndarray | None = None,
            window: WindowEstimate | None = None) -> None:
        """Queue a keyframe (``segment``: the VIO's; ``lm_ids``, ``window``: as :meth:`LoopCloser.add_keyframe`
        takes them); never blocks."""
        self.inbox.put((int(t_ns), np.ascontiguousarray(image), np.array(T_odom_body, float), np.array(lm_px),
                        np.array(lm_world), None if track_px is None else np.array(track_px), int(segment),
                        None if lm_ids is None else np.array(lm_ids, np.int64), window))

    def save_map(self, folder: str | Path, timeout_s: float = SAVE_TIMEOUT_S) -> int:
        """Write the place map (:meth:`LoopCloser.save_map`) between two keyframes; returns the keyframes written.
        OSError when the child cannot write it or does not answer within ``timeout_s``."""
        done: queue.Queue = queue.Queue(maxsize=1)
        self._saves.put((str(folder), done))
        try:
            ok, value = done.get(timeout=timeout_s)
        except queue.Empty:
            raise OSError(f"the loop closer did not write {folder} within {timeout_s:.1f} s") from None
        if not ok:
            raise OSError(value)
        return int(value)

    def _fail(self, message: str) -> None:
        self.errors += 1
        self.last_error = message
        self.logger.warning(f"loop closure: {message}", throttle_duration_sec=5.0)

    def _pump(self) -> None:
        first = self._child.reply()
        if first is None or first[0] != "ready":
            if first is not None:
                self._fail(f"{first[1]}; loop closure disabled")
            self._refuse_saves("loop closure is not running")
            return
        with self._lock:
            self._report = first[1]
        while not self._child.stopping:
            try:  # a save between two keyframes
                folder, done = self._saves.get_nowait()
            except queue.Empty:
                pass
            else:
                self._child.put(("save", folder))
                reply = self._child.reply()
                if reply is None:
                    done.put((False, "stopping"))
                    return
                done.put((reply[0] == "saved", reply[1]))
                continue
            item = self.inbox.get(timeout_s=0.1)
            if item is None:
                if self.inbox.closed:
                    return
                continue
            self._child.put(("keyframe", item))
            reply = self._child.reply()
            self.inbox.done()
            if reply is None:
                return
            kind, payload = reply
            if kind == "state":
                T_map_odom, report, event, keyframes = payload
                with self._lock:
                    self._T_map_odom, self._report = T_map_odom, report
                if event is not None:
                    try:
                        self.on_loop(event, keyframes)
                    except Exception as exc:  # a publishing failure must not stop the loop closure
                        self._fail(f"publishing a loop: {type(exc).__name__}: {exc}")
            else:
                self._fail(f"keyframe skipped: {payload}")
                if not self._child.alive:
                    self._refuse_saves("the loop-closure process exited")
                    return

    def _refuse_saves(self, why: str) -> None:
        while True:
            try:
                _folder, done = self._saves.get_nowait()
            except queue.Empty:
                return
            done.put((False, why))

    def counts(self) -> dict:
        with self._lock:
            r = dict(self._report)
        out = {k if k.startswith("loop_") else f"loop_{k}": v for k, v in r.items()
               if k not in ("rejected", "ms_per_keyframe", "map_keyframes") or (k == "map_keyframes" and v)}
        out.update({f"loop_rejected_{k.replace(' ', '_')}": v for k, v in r.get("rejected", {}).items()})
        out["loop_ms_per_keyframe"] = f"{r.get('ms_per_keyframe', 0.0):.1f}"
        out["loop_keyframes_dropped"] = self.inbox.dropped
        out["loop_errors"] = self.errors
        if self.map_loaded:
            out["loop_localised"] = bool(r.get("localised", False))
        return out

    def close(self, timeout_s: float = 0.5) -> None:
        """Let the queued keyframes through (up to ``timeout_s``), then stop the pump and the child."""
        deadline = time.monotonic() + timeout_s
        while self.inbox.pending and time.monotonic() < deadline and self._child.alive:
            time.sleep(0.02)
        self.inbox.close()
        self._thread.join(timeout=max(0.0, deadline - time.monotonic()) + 0.3)
        self._child.stop()
        self._child.join(0.5)
