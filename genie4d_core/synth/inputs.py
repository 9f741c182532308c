"""A synthetic sequence rendered once into memory for odometry: IMU + camera samples (the camera named ``cam0``) and
the ground-truth body poses. Shared by ``genie4d eval vio``, ``genie4d eval all`` and the benchmarks, so that they
score the very same samples."""
from __future__ import annotations

from dataclasses import dataclass

from genie4d_core.types import ImageFrame, ImuNoise, PoseSample


@dataclass
class OdometryInputs:
    name: str
    samples: list
    camera: object
    imu_noise: ImuNoise
    gt: list[PoseSample]
    duration_s: float
    frames: int


def synthetic_odometry_inputs(preset: str, seed: int, duration_s: float, trajectory=None,
                              sensor_seed: int | None = None) -> OdometryInputs:
    """Render a preset once (along ``trajectory`` when given; the sensors' noise from ``sensor_seed``, default
    ``seed``) and keep IMU + camera samples in memory (the camera renamed ``cam0``), with the ground-truth body
    poses."""
    from genie4d_core.geometry import quat_wxyz_to_xyzw
    from genie4d_core.synth import generate

    seq = generate(preset, seed, duration_s, trajectory, sensor_seed=sensor_seed)
    sensor = seq.preset.image_sensor
    cached = [s if not (isinstance(s, ImageFrame) and s.sensor == sensor) else
              ImageFrame(s.t_ns, s.image, s.encoding, "cam0", s.frame_id) for s in seq.iter_samples(["imu", sensor])]
    gt = [PoseSample(g.t_ns, g.p_world_m, quat_wxyz_to_xyzw(g.quat_world_body_wxyz)) for g in seq.states()]
    frames = sum(1 for s in cached if isinstance(s, ImageFrame) and s.sensor == "cam0")
    return OdometryInputs(f"{preset} seed {seed}", cached, seq.camera, seq.imu_noise, gt, seq.duration_s, frames)
