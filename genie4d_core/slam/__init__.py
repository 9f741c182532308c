"""Metric monocular visual-inertial odometry on the CPU with GTSAM.

Modules: ``frontend`` (Shi–Tomasi + KLT tracks, keyframes), ``imu`` (preintegration, IMU-rate prediction, static
initialisation), ``initialization`` (moving start: SfM + visual-inertial alignment), ``estimator`` (fixed-lag smoother
over keyframes with explicit landmarks), ``vio`` (the stage object :class:`VioPipeline`), ``baselines`` (IMU-only dead
reckoning, monocular VO), ``external`` (external feature tracks: GTSAM's EqVIO EuRoC file), ``simulation`` (a landmark
world for back-end tests).
"""
from genie4d_core.slam.estimator import EstimatorConfig, KeyframeState, SlidingWindowEstimator, Status
from genie4d_core.slam.frontend import FeatureTracker, FrameFeatures, FrontendConfig, KeyframeSelector
from genie4d_core.slam.imu import ImuConfig, StaticInit, StaticInitConfig, static_initialise
from genie4d_core.slam.initialization import MovingInit, MovingInitConfig, align_visual_inertial
from genie4d_core.slam.vio import VioConfig, VioOutput, VioPipeline, write_trajectory

__all__ = [
    "EstimatorConfig",
    "FeatureTracker",
    "FrameFeatures",
    "FrontendConfig",
    "ImuConfig",
    "KeyframeSelector",
    "KeyframeState",
    "MovingInit",
    "MovingInitConfig",
    "SlidingWindowEstimator",
    "StaticInit",
    "StaticInitConfig",
    "Status",
    "VioConfig",
    "VioOutput",
    "VioPipeline",
    "align_visual_inertial",
    "static_initialise",
    "write_trajectory",
]
