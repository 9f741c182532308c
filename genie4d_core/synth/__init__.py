"""Deterministic synthetic worlds with full ground truth (numpy + OpenCV, CPU only).

``generate(preset, seed, duration_s)`` -> :class:`SyntheticSequence`: a procedural street (textured façades,
crosswalk, foliage, textureless walls, sky) with dynamic objects driven by discrete actions, seen by a camera + IMU
on a smooth (or given) trajectory. It streams ImuSample / ImageFrame (``iter_samples``) and gives ground truth:
states, camera poses, depth / labels / instances, 3D point tracks, actions (``write_ground_truth``).

Modules: ``presets`` (sensor setups), ``trajectory`` (analytic kinematics), ``scene`` (geometry, classes, actions),
``textures``, ``camera`` (radtan, ray tables), ``render`` (ray caster), ``realism`` (blur, exposure, noise),
``imu`` (IMU synthesis), ``tracks`` (3D point tracks), ``sequence`` (generate), ``export`` (files, README).
"""
from genie4d_core.synth.imu import ImuData, ideal_imu, sample_times_ns, synthesize_imu
from genie4d_core.synth.presets import PRESETS, SynthPreset, get_preset
from genie4d_core.synth.render import Renderer, RenderOutput
from genie4d_core.synth.scene import ACTION_NAMES, CLASS_TABLE, Scene, SemanticClass, build_scene
from genie4d_core.synth.sequence import ActionSpan, SyntheticSequence, SynthFrame, generate
from genie4d_core.synth.tracks import PointTracks
from genie4d_core.synth.trajectory import (
    GRAVITY_WORLD_MPS2,
    ConstantTwistTrajectory,
    KinematicState,
    SmoothTrajectory,
    SplineTrajectory,
    Trajectory,
)

__all__ = [
    "ACTION_NAMES",
    "CLASS_TABLE",
    "GRAVITY_WORLD_MPS2",
    "PRESETS",
    "ActionSpan",
    "ConstantTwistTrajectory",
    "ImuData",
    "KinematicState",
    "PointTracks",
    "RenderOutput",
    "Renderer",
    "Scene",
    "SemanticClass",
    "SmoothTrajectory",
    "SplineTrajectory",
    "SynthFrame",
    "SynthPreset",
    "SyntheticSequence",
    "Trajectory",
    "build_scene",
    "generate",
    "get_preset",
    "ideal_imu",
    "sample_times_ns",
    "synthesize_imu",
]
