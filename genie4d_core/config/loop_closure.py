"""Loop-closure settings (:class:`LoopClosureConfig`): one definition for
:class:`~genie4d_core.slam.loop.LoopCloser`, ``genie4d eval vio --loop-closure`` and the ``vigs_slam`` node's
``loop_closure.*`` parameters. Free of heavy imports."""
from __future__ import annotations

from dataclasses import dataclass

from genie4d_core.config.schema import setting


@dataclass(frozen=True)
class LoopClosureConfig:
    """Place recognition, verification and pose-graph settings."""

    vocabulary: str = setting("")
    """Vocabulary file (.npz); empty: the shipped one."""
    orb_features: int = setting(600, min=0, max=1_000_000)
    """ORB keypoints per keyframe (place descriptor and query matches)."""
    min_age_s: float = setting(10.0, unit="s", min=0.0, max=1e6)
    """Only keyframes at least this much older than the query are loop candidates [s]."""
    candidates: int = setting(3, min=1, max=1_000_000)
    """Best-scoring candidates verified per query keyframe."""
    min_score: float = setting(0.04, min=0.0, max=1.0)
    """Smallest bag-of-words score of a candidate [0, 1]."""
    min_score_ratio: float = setting(0.5, min=0.0, max=1.0)
    """... and at least this fraction of the query's score against its previous keyframe."""
    match_ratio: float = setting(0.8, min=0.0, max=1.0)
    """Descriptor ratio test (best / second best Hamming distance)."""
    max_hamming: int = setting(80, min=0, max=256)
    """Largest Hamming distance of a descriptor match [bits of 256]."""
    query_corners: int = setting(1500, min=0, max=1_000_000)
    """Shi–Tomasi corners of a query keyframe matched against older landmarks."""
    query_min_distance_px: float = setting(4.0, unit="px", min=0.0, max=1e6)
    """... at least this far apart [px]."""
    guided_radius_px: float = setting(40.0, unit="px", min=0.0, max=1e6)
    """Guided matching: search radius around a landmark's projection with the query's VIO pose [px]."""
    pnp_threshold_px: float = setting(3.0, unit="px", min=0.0, max=1e6)
    """PnP RANSAC inlier threshold [px]."""
    min_inliers: int = setting(20, min=6, max=1_000_000)
    """PnP inliers a match needs."""
    min_inlier_ratio: float = setting(0.3, min=0.0, max=1.0)
    """... and this fraction of the descriptor matches."""
    match_pixel_sigma_px: float = setting(0.7, unit="px", min=0.01, max=100.0)
    """Smallest reprojection noise assumed for a match's covariance [px]."""
    max_match_sigma_m: float = setting(0.05, unit="m", min=0.0, max=1e6)
    """A match whose position standard deviation (PnP covariance) exceeds this is refused [m]."""
    max_tilt_deg: float = setting(3.0, unit="deg", min=0.0, max=1e6)
    """Largest angle between the matched attitude's and the VIO's gravity directions [deg]."""
    drift_abs_m: float = setting(0.3, unit="m", min=0.0, max=1e6)
    """Drift bound: position correction allowed at any path length [m]."""
    drift_rel: float = setting(0.03, min=0.0, max=1e6)
    """... plus this fraction of the path length since the candidate."""
    drift_yaw_deg: float = setting(3.0, unit="deg", min=0.0, max=1e6)
    """Drift bound: yaw correction allowed at any path length [deg]."""
    drift_yaw_deg_per_m: float = setting(0.2, unit="deg/m", min=0.0, max=1e6)
    """... plus this much per metre of path since the candidate [deg/m]."""
    consistency_keyframes: int = setting(3, min=0, max=1_000_000)
    """A match is accepted when another verified one came within this many query keyframes before it ..."""
    consistency_window_s: float = setting(3.0, unit="s", min=0.0, max=1e6)
    """... to a candidate within this time of this one's candidate [s] ..."""
    consistency_m: float = setting(0.1, unit="m", min=0.0, max=1e6)
    """... with a correction within this distance [m] ..."""
    consistency_deg: float = setting(2.0, unit="deg", min=0.0, max=1e6)
    """... and this yaw [deg] of this one's."""
    odom_sigma_min_m: float = setting(0.005, unit="m", min=0.0, max=1e6)
    """Odometry edge: position sigma floor [m]."""
    odom_sigma_rel: float = setting(0.02, min=0.0, max=1e6)
    """Odometry edge: position sigma per metre between the keyframes [1]."""
    odom_yaw_sigma_rad: float = setting(0.002, unit="rad", min=0.0, max=1e6)
    """Odometry edge: yaw sigma floor [rad]."""
    odom_yaw_sigma_rad_per_m: float = setting(0.003, unit="rad/m", min=0.0, max=1e6)
    """Odometry edge: yaw sigma per metre between the keyframes [rad/m]."""
    loop_sigma_m: float = setting(0.02, unit="m", min=0.0, max=1e6)
    """Loop edge: position sigma added (in quadrature) to the match's own [m] (the landmarks' error)."""
    loop_yaw_sigma_rad: float = setting(0.005, unit="rad", min=0.0, max=1e6)
    """Loop edge: yaw sigma added (in quadrature) to the match's own [rad]."""
    unguided_min_inliers: int = setting(30, min=6, max=1_000_000)
    """A match across frames with no known relation (after a lost segment, or against a loaded map), found without
    the VIO pose's guidance and with no drift bound, needs this many PnP inliers."""
    refine_from_window: bool = setting(True)
    """Keep each keyframe's landmarks, its pose for loop edges, and the odometry edges as the VIO's smoother leaves
    them when they leave its window (refined by every later observation), not as they were when the keyframe was
    new."""
    max_landmarks_per_keyframe: int = setting(400, min=0, max=1_000_000)
    """Landmarks kept per keyframe for later verification (memory per keyframe)."""

    def __post_init__(self) -> None:
        if self.min_inliers < 6 or not 0.0 <= self.min_inlier_ratio <= 1.0 or self.candidates < 1:
            raise ValueError("loop closure: min_inliers >= 6, 0 <= min_inlier_ratio <= 1 and candidates >= 1")
