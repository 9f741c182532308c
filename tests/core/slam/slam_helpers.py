"""Shared helpers of the slam tests: run a pipeline on a LandmarkWorld and score it; load a benchmark script."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from genie4d_core.geometry.so3 import quat_wxyz_to_xyzw
from genie4d_core.slam.simulation import LandmarkWorld
from genie4d_core.slam.vio import VioConfig, VioOutput, VioPipeline
from genie4d_core.types import ImuSample, PoseSample


def gt_poses(world: LandmarkWorld) -> list[PoseSample]:
    return [PoseSample(g.t_ns, g.p_world_m, quat_wxyz_to_xyzw(g.quat_world_body_wxyz)) for g in world.states()]


def run_tracks(world: LandmarkWorld, config: VioConfig | None = None, imu: list[ImuSample] | None = None,
               frames: list | None = None, imu_lead_s: float = 0.0) -> tuple[VioPipeline, list[VioOutput]]:
    """Feed IMU up to each frame's stamp (plus ``imu_lead_s``: the IMU stream running ahead of the images, as on a
    busy ROS node), then the frame's tracks."""
    vio = VioPipeline(world.camera, world.imu_noise, config or VioConfig())
    imu = world.imu() if imu is None else imu
    frames = world.tracks() if frames is None else frames
    outs = []
    i = 0
    lead_ns = int(imu_lead_s * 1e9)
    for f in frames:
        while i < len(imu) and imu[i].t_ns <= f[0] + lead_ns:
            vio.add_imu(imu[i])
            i += 1
        o = vio.add_tracks(*f)
        if o is not None:
            outs.append(o)
    return vio, outs


def assert_finite(outs: list[VioOutput]) -> None:
    for o in outs:
        for a in (o.T_world_body, o.v_world_mps, o.accel_bias_mps2, o.gyro_bias_radps):
            if a is not None:
                assert np.all(np.isfinite(a))


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as a module (registered in sys.modules: dataclasses look their module up there; the
    benchmarks folder on the path: they import each other)."""
    root = Path(__file__).resolve().parents[3]
    if str(root / "benchmarks") not in sys.path:
        sys.path.insert(0, str(root / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, root / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod
