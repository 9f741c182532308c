"""4-DoF keyframe pose graph (x, y, z, yaw in the gravity-aligned frame; roll and pitch stay as the VIO observed
them, from gravity).

The 4-DoF relative measurement between keyframes i and j, ``R_z(yaw_i)^T (p_j - p_i)`` and ``yaw_j - yaw_i``,
splits exactly into a planar part (x, y, yaw: a ``Pose2`` between factor) and the height difference (a 1-vector
between factor), so the graph is GTSAM ``Pose2`` keys ``P(k)`` beside ``Vector1`` keys ``Z(k)``. Yaw is the twist of
the attitude about the world z axis (swing-twist), defined for any attitude but upside down.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from genie4d_core.geometry.so3 import make_T, matrix_to_quat_xyzw


def yaw_of(R_world_body: np.ndarray) -> float:
    """Twist angle of an attitude about the world z axis [rad]."""
    _x, _y, z, w = matrix_to_quat_xyzw(np.asarray(R_world_body, float))
    return float(2.0 * np.arctan2(z, w))


def rot_z(yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap(angle_rad: float) -> float:
    return float((angle_rad + np.pi) % (2 * np.pi) - np.pi)


def relative_4dof(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """(4,) [dx, dy, dz, dyaw] of pose b in the yaw frame of pose a."""
    ya, yb = yaw_of(T_a[:3, :3]), yaw_of(T_b[:3, :3])
    d = rot_z(ya).T @ (T_b[:3, 3] - T_a[:3, 3])
    return np.array([d[0], d[1], d[2], wrap(yb - ya)])


def shift_4dof(T_to: np.ndarray, T_from: np.ndarray) -> np.ndarray:
    """The frame shift (4x4: a yaw about world z and a translation) that carries pose ``T_from`` onto ``T_to``
    (their roll and pitch agree up to noise, both being gravity-aligned): G with G @ T_from ≈ T_to."""
    G = np.asarray(T_to, float) @ np.linalg.inv(np.asarray(T_from, float))
    return make_T(rot_z(yaw_of(G[:3, :3])), G[:3, 3])


def _pkey(k: int) -> int:
    return gtsam.symbol("p", k)


def _zkey(k: int) -> int:
    return gtsam.symbol("z", k)


@dataclass(frozen=True)
class EdgeNoise:
    """Standard deviations of one edge: planar position [m], height [m], yaw [rad]."""

    xy_m: float
    z_m: float
    yaw_rad: float


UNRELATED = EdgeNoise(100.0, 100.0, 3.0)
"""Noise of the edge between keyframes whose relation the VIO does not know (either side of a lost segment, a new run
and a loaded map): it keeps the graph connected (the later one stays where the VIO anchored it) and gives way to any
loop."""


class PoseGraph4Dof:
    """Keyframes (their VIO poses) joined by odometry edges and loop edges; :meth:`optimise` returns the corrected
    poses."""

    def __init__(self, loop_huber_k: float = 1.0) -> None:
        self.loop_huber_k = loop_huber_k
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.T_odom: dict[int, np.ndarray] = {}  # key -> T_odom_body (4, 4) as the VIO gave it
        self.corrected: dict[int, np.ndarray] = {}  # key -> T_map_body after the last optimisation
        self.loops: list[tuple[int, int, np.ndarray]] = []
        self._odometry: dict[tuple[int, int], tuple[int, EdgeNoise]] = {}  # (a, b) -> (first factor index, noise)

    def __len__(self) -> int:
        return len(self.T_odom)

    def add_node(self, key: int, T_odom_body: np.ndarray) -> None:
        T = np.asarray(T_odom_body, float)
        first = not self.T_odom
        # A new node starts where the last correction puts it (the map frame), so an optimisation starts near.
        T_init = self.map_from_odom_latest() @ T if not first else T
        self.T_odom[key] = T
        self.corrected[key] = T_init
        p, yaw = T_init[:3, 3], yaw_of(T_init[:3, :3])
        self.values.insert(_pkey(key), gtsam.Pose2(p[0], p[1], yaw))
        self.values.insert(_zkey(key), np.array([p[2]]))
        if first:  # the gauge: the first keyframe is the map origin (map = odom there)
            self.graph.add(gtsam.PriorFactorPose2(_pkey(key), gtsam.Pose2(p[0], p[1], yaw),
                                                  gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
            self.graph.add(gtsam.PriorFactorVector(_zkey(key), np.array([p[2]]),
                                                   gtsam.noiseModel.Isotropic.Sigma(1, 1e-6)))

    def add_fixed_node(self, key: int, T_map_body: np.ndarray, sigma_m: float = 1e-3,
                       sigma_yaw_rad: float = 1e-4) -> None:
        """A keyframe of a loaded map: its pose is already in the map frame and held there by a tight prior (the
        map is localised against, not re-optimised)."""
        T = np.asarray(T_map_body, float)
        self.T_odom[key] = T
        self.corrected[key] = T
        p, yaw = T[:3, 3], yaw_of(T[:3, :3])
        self.values.insert(_pkey(key), gtsam.Pose2(p[0], p[1], yaw))
        self.values.insert(_zkey(key), np.array([p[2]]))
        self.graph.add(gtsam.PriorFactorPose2(_pkey(key), gtsam.Pose2(p[0], p[1], yaw),
                                              gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_m, sigma_m,
                                                                                          sigma_yaw_rad]))))
        self.graph.add(gtsam.PriorFactorVector(_zkey(key), np.array([p[2]]),
                                               gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)))

    def set_estimate(self, key: int, T_map_body: np.ndarray) -> None:
        """Move a keyframe's current estimate (the start of the next optimisation), e.g. a whole segment onto the
        map it was just matched into, so the optimiser starts near the answer."""
        T = np.asarray(T_map_body, float)
        p, yaw = T[:3, 3], yaw_of(T[:3, :3])
        self.values.update(_pkey(key), gtsam.Pose2(p[0], p[1], yaw))
        self.values.update(_zkey(key), np.array([p[2]]))
        self.corrected[key] = make_T(rot_z(yaw - yaw_of(self.T_odom[key][:3, :3])) @ self.T_odom[key][:3, :3], p)

    def _between_factors(self, a: int, b: int, rel: np.ndarray, noise: EdgeNoise, robust: bool) -> tuple:
        m2 = gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.xy_m, noise.xy_m, noise.yaw_rad]))
        m1 = gtsam.noiseModel.Isotropic.Sigma(1, noise.z_m)
        if robust:
            m2 = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.loop_huber_k), m2)
            m1 = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.loop_huber_k), m1)
        return (gtsam.BetweenFactorPose2(_pkey(a), _pkey(b), gtsam.Pose2(rel[0], rel[1], rel[3]), m2),
                gtsam.BetweenFactorVector(_zkey(a), _zkey(b), np.array([rel[2]]), m1))

    def _between(self, a: int, b: int, rel: np.ndarray, noise: EdgeNoise, robust: bool) -> int:
        """Add the edge's two factors; returns the first one's index."""
        first = self.graph.size()
        for f in self._between_factors(a, b, rel, noise, robust):
            self.graph.add(f)
        return first

    def add_odometry(self, a: int, b: int, noise: EdgeNoise) -> None:
        """An edge from the VIO's relative pose between keyframes a and b (across a lost segment, with
        :data:`UNRELATED` noise: it only keeps the graph connected until a loop relates the two)."""
        self._odometry[(a, b)] = (self._between(a, b, relative_4dof(self.T_odom[a], self.T_odom[b]), noise,
                                                robust=False), noise)

    def refine_odometry(self, a: int, b: int, T_odom_a: np.ndarray, T_odom_b: np.ndarray) -> bool:
        """Re-measure the odometry edge a -> b from better estimates of both poses (the smoother's, after later
        observations), same noise. The nodes' ``T_odom`` (what corrections apply to) stay as the VIO first gave
        them. Returns False when there is no such edge."""
        edge = self._odometry.get((a, b))
        if edge is None:
            return False
        first, noise = edge
        for i, f in enumerate(self._between_factors(a, b, relative_4dof(T_odom_a, T_odom_b), noise, robust=False)):
            self.graph.replace(first + i, f)
        return True

    def add_loop(self, a: int, b: int, T_a_b: np.ndarray, noise: EdgeNoise, T_odom_a: np.ndarray | None = None
                 ) -> None:
        """A loop edge: keyframe b's pose in keyframe a's frame (4x4, as a place match measured it); ``T_odom_a``:
        the pose of a that the match was measured against (default: a's node pose)."""
        # p_b - p_a in a's yaw frame is R_z(yaw_a)^T R_a t_ab = R_tilt_a t_ab (a's roll and pitch from the VIO).
        T_a_b = np.asarray(T_a_b, float)
        Ta = self.T_odom[a] if T_odom_a is None else np.asarray(T_odom_a, float)
        R_tilt = rot_z(yaw_of(Ta[:3, :3])).T @ Ta[:3, :3]
        d = R_tilt @ T_a_b[:3, 3]
        yaw_b = yaw_of(Ta[:3, :3] @ T_a_b[:3, :3])
        rel = np.array([d[0], d[1], d[2], wrap(yaw_b - yaw_of(Ta[:3, :3]))])
        self._between(a, b, rel, noise, robust=True)
        self.loops.append((a, b, np.asarray(T_a_b, float)))

    def optimise(self, max_iterations: int = 50) -> None:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        result = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, params).optimize()
        self.values = result
        for key, T in self.T_odom.items():
            pose = result.atPose2(_pkey(key))
            z = float(result.atVector(_zkey(key))[0])
            dyaw = pose.theta() - yaw_of(T[:3, :3])
            self.corrected[key] = make_T(rot_z(dyaw) @ T[:3, :3], np.array([pose.x(), pose.y(), z]))

    def map_from_odom(self, key: int) -> np.ndarray:
        """T_map_odom at keyframe ``key`` (4x4, a yaw rotation and a translation)."""
        return self.corrected[key] @ np.linalg.inv(self.T_odom[key])

    def map_from_odom_latest(self) -> np.ndarray:
        if not self.T_odom:
            return np.eye(4)
        return self.map_from_odom(next(reversed(self.T_odom)))
