"""Process launcher for the pip path (no ``launch``/``launch_ros`` wheels): one process per node from
``config/graph.yaml``, restart on crash (bounded, logged; not after exit status 2, a refused configuration), ordered
clean shutdown (reverse start order, SIGINT, then SIGTERM, then SIGKILL after timeouts; the stop time of each node is
measured and a node slower than 2 s is logged as a failure)."""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from genie4d_core.errors import ConfigError

log = logging.getLogger("genie4d.launch")

REPO_CONFIG = Path(__file__).resolve().parents[1] / "config"
STOP_TARGET_S = 2.0
"""Every node must exit within this many seconds of SIGINT or SIGTERM, whatever it is doing."""
NOT_RESTARTED = 2
"""Exit status of a node that refuses its configuration or its inputs (run_node): a restart would refuse again."""


def config_dir() -> Path:
    """The config folder: the source tree's, else the installed ``share/genie4d/config``."""
    for candidate in (REPO_CONFIG, Path(sys.prefix) / "share" / "genie4d" / "config"):
        if (candidate / "graph.yaml").is_file():
            return candidate
    raise ConfigError("config/graph.yaml not found (source tree or share/genie4d/config)")


@dataclass(frozen=True)
class NodeSpec:
    """One entry of graph.yaml."""

    name: str
    module: str
    executable: str
    max_restarts: int = 3
    window_s: float = 60.0
    required: bool = False


def load_graph(path: str | Path | None = None) -> list[NodeSpec]:
    path = Path(path) if path else config_dir() / "graph.yaml"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
        specs = []
        for entry in data["nodes"]:
            restart = entry.get("restart", {}) or {}
            specs.append(NodeSpec(entry["name"], entry["module"], entry.get("executable", entry["name"]),
                                  int(restart.get("max_restarts", 3)), float(restart.get("window_s", 60.0)),
                                  bool(entry.get("required", False))))
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"invalid graph description {path}: {type(exc).__name__}: {exc}") from None
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: node names must be unique, got {names}")
    return specs


def resolve_params_file(config: str | None) -> Path | None:
    """``--config euroc|tum|phone|FILE`` -> a ros__parameters YAML file (or None)."""
    if config is None:
        return None
    candidate = Path(config)
    if candidate.suffix in (".yaml", ".yml"):
        if not candidate.is_file():
            raise ConfigError(f"no config file {candidate}")
        return _validated(candidate)
    preset = config_dir() / f"{config}.yaml"
    if not preset.is_file():
        known = sorted(p.stem for p in config_dir().glob("*.yaml") if p.stem != "graph")
        raise ConfigError(f"unknown config preset {config!r} (presets: {', '.join(known)}; or a .yaml path)")
    return _validated(preset)


def _validated(path: Path) -> Path:
    """Check a parameter file against the typed schema before anything is launched (ConfigError naming the key)."""
    from genie4d_core.config import load_params_file

    load_params_file(path)
    return path


@dataclass
class _Running:
    spec: NodeSpec
    proc: subprocess.Popen
    restarts: deque = field(default_factory=deque)  # monotonic times of recent restarts
    finished: bool = False


class Launcher:
    """Starts the nodes, watches them, restarts crashed ones, stops everything in reverse order."""

    def __init__(self, specs: list[NodeSpec], params_file: Path | None = None,
                 overrides: dict[str, list[str]] | None = None, env: dict[str, str] | None = None,
                 log_dir: Path | None = None):
        self.specs, self.params_file = specs, params_file
        self.overrides = overrides or {}
        self.env = dict(os.environ if env is None else env)
        self.log_dir = log_dir
        self.running: dict[str, _Running] = {}
        self.events: list[str] = []  # human-readable log of starts, crashes, restarts
        # stop() may come from another thread while run() polls: once it is set, a child that exits (the stop's own
        # signal) is not taken for a crash and restarted, and run() leaves its loop; the lock keeps a restart and
        # the stop from interleaving.
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self.stop_s: dict[str, float] = {}  # node -> seconds from the stop signal to its exit
        self.escalations: list[str] = []  # "node: SIGTERM|SIGKILL" for each node that ignored the signal before
        self.exit_codes: dict[str, int] = {}  # node -> exit code of its last process that ended on its own

    def command(self, spec: NodeSpec) -> list[str]:
        cmd = [sys.executable, "-m", spec.module, "--ros-args", "-r", f"__node:={spec.name}"]
        if self.params_file is not None:
            cmd += ["--params-file", str(self.params_file)]
        for assignment in self.overrides.get(spec.name, []):
            cmd += ["-p", assignment]
        return cmd

    def _spawn(self, spec: NodeSpec) -> subprocess.Popen:
        out = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{spec.name}.log", "ab")  # the child inherits it; closed below
        proc = subprocess.Popen(self.command(spec), env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
        if out is not subprocess.DEVNULL:
            out.close()
        self._event(f"started {spec.name} (pid {proc.pid})")
        return proc

    def _event(self, text: str) -> None:
        self.events.append(text)
        log.info(text)

    def start(self) -> None:
        for spec in self.specs:
            self.running[spec.name] = _Running(spec, self._spawn(spec))

    def poll(self) -> bool:
        """Check the children once; restart crashed ones. Returns False when the graph should stop (also once
        ``stop`` has begun)."""
        with self._lock:
            return not self._stopping.is_set() and self._poll_children()

    def _poll_children(self) -> bool:
        keep_going = True
        for r in self.running.values():
            if r.finished or r.proc.poll() is None:
                continue
            code = r.proc.returncode
            self.exit_codes[r.spec.name] = code
            if code == NOT_RESTARTED:
                r.finished = True
                self._event(f"{r.spec.name} refused to run (exit {code}: see its log); not restarting")
                if r.spec.required:
                    keep_going = False
                continue
            if code == 0:
                r.finished = True
                self._event(f"{r.spec.name} exited cleanly")
                if r.spec.required:
                    keep_going = False
                continue
            now = time.monotonic()
            while r.restarts and now - r.restarts[0] > r.spec.window_s:
                r.restarts.popleft()
            if len(r.restarts) >= r.spec.max_restarts:
                r.finished = True
                self._event(f"{r.spec.name} crashed (exit {code}); restart limit {r.spec.max_restarts} in "
                            f"{r.spec.window_s:.0f} s reached, not restarting")
                if r.spec.required:
                    keep_going = False
                continue
            r.restarts.append(now)
            self._event(f"{r.spec.name} crashed (exit {code}); restarting ({len(r.restarts)}/{r.spec.max_restarts})")
            r.proc = self._spawn(r.spec)
        return keep_going

    def run(self, timeout_s: float | None = None, poll_s: float = 0.2) -> None:
        self.start()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        try:
            while self.poll():
                if deadline is not None and time.monotonic() > deadline:
                    self._event(f"timeout after {timeout_s:.0f} s")
                    break
                time.sleep(poll_s)
        finally:
            self.stop()

    def stop(self, grace_s: float = 5.0) -> None:
        """Stop every running node, newest first: SIGINT, then SIGTERM after ``grace_s``, then SIGKILL after 5 s.
        Each node's stop time goes to ``stop_s``; a node slower than :data:`STOP_TARGET_S` is logged as a failure,
        and each escalation to SIGTERM/SIGKILL goes to ``escalations``."""
        with self._lock:
            self._stopping.set()
        for r in reversed(list(self.running.values())):
            if r.proc.poll() is not None:
                continue
            t0 = time.monotonic()
            for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
                if r.proc.poll() is not None:
                    break
                if sig != signal.SIGINT:
                    self.escalations.append(f"{r.spec.name}: {sig.name}")
                r.proc.send_signal(sig)
                try:
                    r.proc.wait(timeout=wait_s)
                except subprocess.TimeoutExpired:
                    self._event(f"{r.spec.name} did not stop on {sig.name}")
            took = self.stop_s[r.spec.name] = round(time.monotonic() - t0, 3)
            if took > STOP_TARGET_S:
                self._event(f"FAILURE: {r.spec.name} took {took:.1f} s to stop (target {STOP_TARGET_S:.0f} s)")
        self._event("graph stopped")
