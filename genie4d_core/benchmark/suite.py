"""Every evaluation of genie4d on the held-out synthetic benchmark, as tables for ``genie4d eval all``.

A stage is a table of the seed paper (tracking APD, reconstruction Chamfer, ablation, runtime, latency vs T, ATE,
world model). A stage whose module or entry point is not installed is reported as *not available* (decided at run
time), the others run: every number comes from this run, none from a file of constants.

Entry-point contract of a stage: ``module:function(ctx: SuiteContext) -> Table`` (see :data:`PLANNED`). The held-out
benchmark uses generator seeds from :data:`HELDOUT_SEED_BASE` up; training code must use seeds below it.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genie4d_core.benchmark.table import Table
from genie4d_core.synth.inputs import OdometryInputs, synthetic_odometry_inputs
from genie4d_core.types import ImuSample

HELDOUT_SEED_BASE = 1000
"""Generator seeds >= this are the held-out benchmark; training and tuning use smaller seeds."""


@dataclass
class SuiteContext:
    """What every stage gets: the benchmark definition and where to write figures."""

    out_dir: Path
    presets: tuple[str, ...] = ("euroc",)
    seeds: tuple[int, ...] = (HELDOUT_SEED_BASE, HELDOUT_SEED_BASE + 1)
    duration_s: float = 20.0
    command: str = "genie4d eval all"
    machine: str = ""
    cache: dict = field(default_factory=dict)  # shared between stages (e.g. generated sequences, ATE results)

    def data_text(self) -> str:
        seeds = ", ".join(str(s) for s in self.seeds)
        which = "held-out benchmark" if min(self.seeds) >= HELDOUT_SEED_BASE else "sequences (NOT the held-out seeds)"
        return (f"genie4d synthetic {which}: presets {', '.join(self.presets)}; seeds {seeds}; "
                f"{self.duration_s:g} s each (generated in this run, full preset resolution)")

    def meta(self, alignment: str, **extra) -> dict:
        return {"machine": self.machine, "data": self.data_text(), "alignment": alignment, "command": self.command,
                **extra}


def machine_description() -> str:
    """CPU model, logical cores, OS and Python of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}; {os.cpu_count()} logical cores; {platform.system()} {platform.release()}; "
            f"Python {platform.python_version()}; no GPU used")


def _inputs(ctx: SuiteContext, preset: str, seed: int) -> OdometryInputs:
    key = ("inputs", preset, seed)
    if key not in ctx.cache:
        ctx.cache[key] = synthetic_odometry_inputs(preset, seed, ctx.duration_s)
    return ctx.cache[key]


# --- ATE: VIO vs vision-only vs IMU-only ----------------------------------------------------------------------
ATE_METHODS = (("vio", "VIO (visual-inertial)"), ("mono_vo", "vision-only (mono VO)"), ("imu_only", "IMU-only"))
ATE_COLUMNS = ["sequence", "method", "ATE SE(3) [m]", "ATE Sim(3) [m]", "Sim(3) scale", "RPE [m/m]", "realtime x",
               "poses"]


def run_ate(ctx: SuiteContext, progress: Callable[[str], None] | None = None) -> Table:
    """Odometry accuracy: :func:`~genie4d_core.slam.evaluate.evaluate_odometry` per held-out sequence."""
    from genie4d_core.slam.evaluate import evaluate_odometry

    rows: list[list] = []
    figures: list[str] = []
    runs: dict[str, dict] = {}
    per_method: dict[str, list[dict]] = {k: [] for k, _ in ATE_METHODS}
    for preset in ctx.presets:
        for seed in ctx.seeds:
            if progress:
                progress(f"ATE: rendering and running {preset} seed {seed}, {ctx.duration_s:g} s")
            inp = _inputs(ctx, preset, seed)
            png = f"ate_{preset}_{seed}.png"
            res = evaluate_odometry(lambda inp=inp: inp.samples, inp.camera, inp.imu_noise, inp.gt, inp.duration_s,
                                    out_png=ctx.out_dir / png, title=f"VIO on {inp.name}")
            res["frames"] = inp.frames
            runs[inp.name] = res
            if "plot" in res:
                figures.append(png)
            for key, label in ATE_METHODS:
                m = res.get(key)
                if m is None:
                    continue
                per_method[key].append(m)
                rows.append([inp.name, label, m.get("ate_rmse_se3_m"), m.get("ate_rmse_sim3_m"), m.get("sim3_scale"),
                             m.get("rpe_trans_m_per_m"), m.get("realtime_factor"), m.get("poses")])
    for key, label in ATE_METHODS:
        ms = per_method[key]
        if len(ms) > 1:
            def mean(k: str, ms=ms):
                v = [m[k] for m in ms if m.get(k) is not None]
                return float(np.mean(v)) if len(v) == len(ms) else None
            rows.append([f"mean of {len(ms)}", label, mean("ate_rmse_se3_m"), mean("ate_rmse_sim3_m"),
                         mean("sim3_scale"), mean("rpe_trans_m_per_m"), mean("realtime_factor"), None])
    ctx.cache["ate_runs"] = runs
    return Table("ate", "Odometry ATE: VIO vs vision-only vs IMU-only", ATE_COLUMNS, rows,
                 formats={"realtime x": ".1f", "poses": "d"}, figures=figures,
                 meta=ctx.meta("ATE RMSE after SE(3) Umeyama alignment (metric: VIO, IMU-only) and after Sim(3) "
                               "(scale free: vision-only VO is scale-ambiguous, its SE(3) number is only indicative); "
                               "RPE over 1 m segments (Sim(3)-aligned for vision-only); poses associated by stamp with "
                               "the ground-truth body poses",
                               notes="IMU-only dead reckoning starts from the VIO's first tracked state (pose, "
                                     "velocity, biases). 'realtime x' = sequence duration / wall time on this "
                                     "machine."))


# --- runtime ---------------------------------------------------------------------------------------------------------
RUNTIME_COLUMNS = ["module", "params", "ms per frame", "frames", "realtime x", "measured on"]


def _timed(fn: Callable, acc: list[float]) -> Callable:
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            acc.append(time.perf_counter() - t0)
    return wrapper


def run_runtime(ctx: SuiteContext, progress: Callable[[str], None] | None = None) -> Table:
    """ms per camera frame of each module, measured now on the first held-out sequence: the VIO split into its
    front-end (Shi–Tomasi + KLT), IMU intake (preintegration) and back-end (initialisation + sliding-window smoother),
    plus the baselines' wall times from the ATE run and the Farneback flow of ``genie4d viz``."""
    from genie4d_core.slam.baselines import MonoVo
    from genie4d_core.slam.vio import VioConfig, VioPipeline
    from genie4d_core.viz.signals import dense_flow, to_rgb

    preset, seed = ctx.presets[0], ctx.seeds[0]
    inp = _inputs(ctx, preset, seed)
    if progress:
        progress(f"runtime: timing the VIO modules on {inp.name}")
    vio = VioPipeline(inp.camera, inp.imu_noise, VioConfig())
    t_front: list[float] = []
    t_imu: list[float] = []
    t_image: list[float] = []
    vio.tracker.track = _timed(vio.tracker.track, t_front)  # instance attribute: this pipeline only
    add_imu, add_image = _timed(vio.add_imu, t_imu), _timed(vio.add_image, t_image)
    images = []
    for s in inp.samples:
        if isinstance(s, ImuSample):
            add_imu(s)
        elif s.sensor == "cam0":
            add_image(s)
            images.append(s)
    n = max(len(t_image), 1)
    front, imu, image = sum(t_front), sum(t_imu), sum(t_image)
    dur = inp.duration_s
    where = f"{inp.name} ({inp.camera.width}x{inp.camera.height})"

    def row(name: str, total_s: float, frames: int, params="0 (classical)") -> list:
        return [name, params, 1000.0 * total_s / max(frames, 1), frames, dur / total_s if total_s > 0 else None,
                where]

    rows = [row("VIO front-end: Shi–Tomasi + KLT (+ keyframe test)", front, n),
            row("VIO IMU intake: buffering + GTSAM preintegration", imu, n),
            row("VIO back-end: initialisation + sliding-window smoother", image - front, n),
            row("VIO total", image + imu, n)]
    vo = MonoVo(inp.camera)
    t0 = time.perf_counter()
    for s in images:
        vo.add_image(s)
    rows.append(row("vision-only mono VO (baseline)", time.perf_counter() - t0, len(images)))
    k = min(len(images) - 1, 40)
    picks = np.linspace(0, len(images) - 2, k).astype(int) if k > 0 else []
    rgb = [(to_rgb(images[i].image), to_rgb(images[i + 1].image)) for i in picks]
    t0 = time.perf_counter()
    for a, b in rgb:
        dense_flow(a, b)
    if len(rgb):
        rows.append(row(f"viz: Farneback dense flow ({len(rgb)} frame pairs)", time.perf_counter() - t0, len(rgb)))
    learned = [m for m in ("genie4d_core.semantic4d", "genie4d_core.worldmodel", "genie4d_core.slam.dense_ba",
                           "genie4d_core.slam.gaussians") if module_exists(m)]
    notes = ("Learned modules (semantic-4D backbone, refiner, world model) and the dense BA / Gaussian map are not "
             "timed: " + ("none of them is installed." if not learned else
                          f"present but without a runtime entry point yet: {', '.join(learned)}."))
    return Table("runtime", "Runtime per module (this machine, this run)", RUNTIME_COLUMNS, rows,
                 formats={"ms per frame": ".2f", "frames": "d", "realtime x": ".1f"},
                 meta=ctx.meta("n/a (wall-clock time.perf_counter around each module call, single process)",
                               notes=notes + " The machine may be shared: treat times as indicative."))


# --- planned stages ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    key: str
    title: str
    entry: str  # "module:function" taking a SuiteContext and returning a Table
    run: Callable[..., Table] | None = None  # built-in stages


def module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


STAGES: tuple[Stage, ...] = (
    Stage("apd", "3D point tracking APD (classical baseline, model variants)",
          "genie4d_core.benchmark.semantic4d:evaluate_tracking"),
    Stage("apd_depth", "Static-track APD@0.3 by reference depth (classical baseline, model variants)",
          "genie4d_core.benchmark.semantic4d:evaluate_tracking_by_depth"),
    Stage("chamfer", "Dense reconstruction Chamfer distance",
          "genie4d_core.benchmark.semantic4d:evaluate_reconstruction"),
    Stage("ablation", "Ablation (semantic encoder, Semantic Injection Adapter, semantic loss, diffusion refiner)",
          "genie4d_core.benchmark.semantic4d:evaluate_ablation"),
    Stage("refiner", "Diffusion refiner: accuracy and latency vs K",
          "genie4d_core.benchmark.semantic4d:evaluate_refiner"),
    Stage("runtime", "Runtime per module (this machine, this run)", "genie4d_core.slam.vio:VioPipeline",
          run_runtime),
    Stage("latency", "Latency vs sequence length T (pairwise vs global attention)",
          "genie4d_core.benchmark.semantic4d:evaluate_latency"),
    Stage("ate", "Odometry ATE: VIO vs vision-only vs IMU-only", "genie4d_core.slam.evaluate:evaluate_odometry",
          run_ate),
    Stage("world_model", "World model (latent actions, rollout error)",
          "genie4d_core.benchmark.world_model:evaluate_world_model"),
)
PLANNED = {s.key: s.entry for s in STAGES if s.run is None}


def resolve(stage: Stage) -> tuple[Callable[..., Table] | None, str]:
    """(callable, "") when the stage can run, else (None, why not)."""
    module, func = stage.entry.split(":")
    if not module_exists(module):
        return None, f"not available: module {module} is not installed"
    if stage.run is not None:
        return stage.run, ""
    fn = getattr(importlib.import_module(module), func, None)
    if fn is None:
        return None, f"not available: {module} has no {func}(ctx) -> Table"
    return fn, ""


def run_suite(ctx: SuiteContext, only: tuple[str, ...] | None = None,
              progress: Callable[[str], None] | None = None) -> list[Table]:
    """Every stage in report order (the ATE stage runs first so that its sequences are rendered once)."""
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    ctx.machine = ctx.machine or machine_description()
    order = sorted(STAGES, key=lambda s: s.key != "ate")
    done: dict[str, Table] = {}
    for stage in order:
        if only is not None and stage.key not in only:
            continue
        fn, why = resolve(stage)
        if fn is None:
            done[stage.key] = Table(stage.key, stage.title, status="not_available", reason=why,
                                    meta=ctx.meta("-"))
            continue
        t0 = time.perf_counter()
        table = fn(ctx, progress) if stage.run is not None else fn(ctx)
        table.meta.setdefault("stage_wall_s", round(time.perf_counter() - t0, 2))
        done[stage.key] = table
    return [done[s.key] for s in STAGES if s.key in done]
