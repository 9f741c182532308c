"""Body trajectories with analytic derivatives, for rendering and IMU synthesis.

Conventions: world frame z up, gravity ``GRAVITY_WORLD_MPS2 = (0, 0, -9.81)``; body = IMU frame. Every trajectory is
evaluated at ``t_s``: float seconds since the trajectory's own origin (``t0_ns`` when it has an absolute one, e.g. a
spline built from a ground-truth file). Angular velocity is in the **body** frame (what a gyro measures); velocity
and acceleration are in the **world** frame. Quaternions are named by order (``quat_xyzw``).

- :class:`SmoothTrajectory`: seeded sum of sinusoids in position and in yaw/pitch/roll (hand-held / MAV-like).
- :class:`SplineTrajectory`: follows given poses exactly at their stamps (natural cubic spline in position, C¹ cubic
  Hermite in the local tangent space of SO(3) for rotation).
- :class:`ConstantTwistTrajectory`: constant body twist, equal to GTSAM's ``ConstantTwistScenario`` (test oracle).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from genie4d_core.geometry import so3_batch as _so3
from genie4d_core.geometry.so3 import T_inverse, quat_xyzw_to_matrix

GRAVITY_WORLD_MPS2 = np.array([0.0, 0.0, -9.81])
"""Gravity in the z-up world frame [m/s²]."""

RECORDED_SMOOTHING_S = 0.025
"""Gaussian low-pass of a recorded motion before it drives the renderer and the IMU [s] (half power near 5 Hz)."""
RECORDED_KNOT_RATE_HZ = 100.0
"""Knot rate of the spline along a recorded motion [Hz]."""

# Optical camera axes in a REP-103 "look" frame (x forward, y left, z up):
# cam z = look x, cam x = -look y, cam y = -look z.
R_LOOK_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class KinematicState:
    """Body kinematics at T instants (all arrays share the leading dimension T)."""

    t_s: np.ndarray
    """(T,) evaluation times [s] since the trajectory origin."""
    R_world_body: np.ndarray
    """(T, 3, 3) orientation of the body in the world."""
    p_world_m: np.ndarray
    """(T, 3) body origin in the world [m]."""
    v_world_mps: np.ndarray
    """(T, 3) body velocity in the world frame [m/s]."""
    a_world_mps2: np.ndarray
    """(T, 3) body acceleration in the world frame [m/s²] (kinematic, gravity not included)."""
    omega_body_radps: np.ndarray
    """(T, 3) angular velocity of the body expressed in the body frame [rad/s]."""

    @property
    def T_world_body(self) -> np.ndarray:
        """(T, 4, 4) homogeneous pose of the body in the world."""
        T = np.zeros((len(self.t_s), 4, 4))
        T[:, :3, :3] = self.R_world_body
        T[:, :3, 3] = self.p_world_m
        T[:, 3, 3] = 1.0
        return T

    @property
    def quat_world_body_xyzw(self) -> np.ndarray:
        """(T, 4) orientation as Hamilton quaternions x y z w (w >= 0)."""
        return _so3.matrix_to_quat_xyzw(self.R_world_body)


@runtime_checkable
class Trajectory(Protocol):
    """Anything that gives analytic body kinematics at float seconds ``t_s`` since its origin."""

    @property
    def duration_s(self) -> float | None:
        """Length of the valid time range [s] starting at t_s = 0; None = unbounded."""
        ...

    @property
    def t0_ns(self) -> int | None:
        """Absolute stamp [ns] of t_s = 0 when the trajectory has one (from a file), else None."""
        ...

    def evaluate(self, t_s: np.ndarray | float) -> KinematicState:
        """All kinematic quantities at (T,) times [s]."""
        ...


class TrajectoryMixin:
    """Convenience accessors on top of ``evaluate`` (each takes float seconds ``t_s``, scalar or (T,))."""

    def evaluate(self, t_s: np.ndarray | float) -> KinematicState:  # pragma: no cover - overridden
        raise NotImplementedError

    def T_world_body(self, t_s: np.ndarray | float) -> np.ndarray:
        """(T, 4, 4) pose of the body in the world."""
        return self.evaluate(t_s).T_world_body

    def v_world_mps(self, t_s: np.ndarray | float) -> np.ndarray:
        """(T, 3) world-frame velocity [m/s]."""
        return self.evaluate(t_s).v_world_mps

    def a_world_mps2(self, t_s: np.ndarray | float) -> np.ndarray:
        """(T, 3) world-frame acceleration [m/s²]."""
        return self.evaluate(t_s).a_world_mps2

    def omega_body_radps(self, t_s: np.ndarray | float) -> np.ndarray:
        """(T, 3) body-frame angular velocity [rad/s]."""
        return self.evaluate(t_s).omega_body_radps


def _times(t_s: np.ndarray | float) -> np.ndarray:
    return np.atleast_1d(np.asarray(t_s, dtype=float))


def _sinusoids(t: np.ndarray, amp: np.ndarray, freq_hz: np.ndarray, phase: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Σ_k A sin(2π f t + φ) and its first two time derivatives; amp/freq/phase (C, K) -> three (T, C)."""
    w = 2.0 * np.pi * freq_hz  # (C, K)
    arg = t[:, None, None] * w[None] + phase[None]
    s, c = np.sin(arg), np.cos(arg)
    f = np.sum(amp * s, axis=-1)
    df = np.sum(amp * w * c, axis=-1)
    ddf = -np.sum(amp * w * w * s, axis=-1)
    return f, df, ddf


def _smoothstep5(t: np.ndarray, t_start: float, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic 0→1 ramp over [t_start, t_start + length] and its derivatives (C² at both ends)."""
    if length <= 0.0:
        one = np.where(t >= t_start, 1.0, 0.0)
        return one, np.zeros_like(t), np.zeros_like(t)
    x = np.clip((t - t_start) / length, 0.0, 1.0)
    s = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
    ds = 30.0 * x**2 * (1.0 - x) ** 2 / length
    dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / length**2
    return s, ds, dds


def euler_zyx_body_rates(angles: np.ndarray, rates: np.ndarray) -> np.ndarray:
    """Body angular velocity of R = Rz(yaw) Ry(pitch) Rx(roll); angles/rates (T, 3) as (yaw, pitch, roll)."""
    _, pitch, roll = angles[:, 0], angles[:, 1], angles[:, 2]
    dyaw, dpitch, droll = rates[:, 0], rates[:, 1], rates[:, 2]
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.stack([droll - dyaw * sp, dpitch * cr + dyaw * cp * sr, -dpitch * sr + dyaw * cp * cr], axis=-1)


@dataclass(frozen=True, eq=False)
class SmoothTrajectory(TrajectoryMixin):
    """Sum-of-sinusoids motion of the body origin, and of yaw/pitch/roll of a REP-103 "look" frame.

    R_world_body(t) = Rz(yaw) Ry(pitch) Rx(roll) · R_look_body, so the camera (mounted by T_body_cam) looks along the
    look frame's x axis (yaw 0 = world +x, pitch > 0 = looking down). The motion starts at rest: it is still for
    ``still_s`` seconds and then fades in over ``ramp_s`` seconds (quintic ramp, analytic derivatives throughout).
    Build one with :meth:`random`.
    """

    center_m: np.ndarray
    """(3,) mean body position in the world [m]."""
    pos_amp_m: np.ndarray
    """(3, K) sinusoid amplitudes per axis [m]."""
    pos_freq_hz: np.ndarray
    """(3, K) sinusoid frequencies [Hz]."""
    pos_phase_rad: np.ndarray
    """(3, K) sinusoid phases [rad]."""
    angle_mean_rad: np.ndarray
    """(3,) mean (yaw, pitch, roll) of the look frame [rad]."""
    angle_amp_rad: np.ndarray
    """(3, K) amplitudes of the (yaw, pitch, roll) oscillations [rad]."""
    angle_freq_hz: np.ndarray
    """(3, K) frequencies of the angle oscillations [Hz]."""
    angle_phase_rad: np.ndarray
    """(3, K) phases of the angle oscillations [rad]."""
    R_look_body: np.ndarray = field(default_factory=lambda: np.eye(3))
    """(3, 3) fixed rotation of the body in the look frame (see :func:`look_mount`)."""
    still_s: float = 0.0
    """Seconds at rest (at the mean pose) before the motion fades in."""
    ramp_s: float = 0.0
    """Seconds over which the motion fades in after ``still_s``."""

    @property
    def duration_s(self) -> float | None:
        return None

    @property
    def t0_ns(self) -> int | None:
        return None

    @classmethod
    def random(cls, seed: int, *, center_m: Sequence[float], amplitude_m: Sequence[float],
               angle_mean_rad: Sequence[float], angle_amplitude_rad: Sequence[float],
               period_range_s: tuple[float, float] = (3.0, 12.0), n_harmonics: int = 3,
               R_look_body: np.ndarray | None = None, still_s: float = 0.0, ramp_s: float = 0.0
               ) -> SmoothTrajectory:
        """Seeded trajectory whose excursion per axis is bounded by ``amplitude_m`` (position) and
        ``angle_amplitude_rad`` (yaw, pitch, roll): the amplitudes of the K harmonics sum to these bounds."""
        rng = np.random.default_rng([int(seed), 0x7A1])

        def bank(bounds: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            weights = rng.uniform(0.3, 1.0, size=(3, n_harmonics))
            amp = weights / weights.sum(axis=1, keepdims=True) * np.asarray(bounds, dtype=float)[:, None]
            periods = rng.uniform(period_range_s[0], period_range_s[1], size=(3, n_harmonics))
            phase = rng.uniform(0.0, 2.0 * np.pi, size=(3, n_harmonics))
            return amp, 1.0 / periods, phase

        pa, pf, pp = bank(amplitude_m)
        aa, af, ap = bank(angle_amplitude_rad)
        return cls(np.asarray(center_m, dtype=float), pa, pf, pp, np.asarray(angle_mean_rad, dtype=float), aa, af, ap,
                   np.eye(3) if R_look_body is None else np.asarray(R_look_body, dtype=float), float(still_s),
                   float(ramp_s))

    def evaluate(self, t_s: np.ndarray | float) -> KinematicState:
        t = _times(t_s)
        s, ds, dds = _smoothstep5(t, self.still_s, self.ramp_s)
        s, ds, dds = s[:, None], ds[:, None], dds[:, None]
        f, df, ddf = _sinusoids(t, self.pos_amp_m, self.pos_freq_hz, self.pos_phase_rad)
        p = self.center_m + s * f
        v = ds * f + s * df
        a = dds * f + 2.0 * ds * df + s * ddf
        g, dg, _ = _sinusoids(t, self.angle_amp_rad, self.angle_freq_hz, self.angle_phase_rad)
        angles = self.angle_mean_rad + s * g
        rates = ds * g + s * dg
        R_world_look = _so3.rot_z(angles[:, 0]) @ _so3.rot_y(angles[:, 1]) @ _so3.rot_x(angles[:, 2])
        omega_look = euler_zyx_body_rates(angles, rates)
        # + 0.0 turns the -0.0 of the still phase into 0.0 (cleaner files, same values).
        return KinematicState(t, R_world_look @ self.R_look_body, p + 0.0, v + 0.0, a + 0.0,
                              omega_look @ self.R_look_body + 0.0)


def look_mount(R_body_cam: np.ndarray) -> np.ndarray:
    """R_look_body that makes a camera mounted with R_body_cam look along the look frame's +x with its image upright."""
    return R_LOOK_CAM @ np.asarray(R_body_cam, dtype=float).T


@dataclass(frozen=True, eq=False)
class ConstantTwistTrajectory(TrajectoryMixin):
    """Constant body twist: T_world_body(t) = T_world_body0 · Exp([ω t, v t]) (GTSAM ``ConstantTwistScenario``).

    The body moves with constant body-frame velocity ``v_body_mps`` while turning at ``w_body_radps``.
    """

    w_body_radps: np.ndarray
    """(3,) constant angular velocity in the body frame [rad/s]."""
    v_body_mps: np.ndarray
    """(3,) constant linear velocity in the body frame [m/s]."""
    T_world_body0: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) pose at t = 0."""

    @property
    def duration_s(self) -> float | None:
        return None

    @property
    def t0_ns(self) -> int | None:
        return None

    def evaluate(self, t_s: np.ndarray | float) -> KinematicState:
        t = _times(t_s)
        w = np.asarray(self.w_body_radps, dtype=float)
        v = np.asarray(self.v_body_mps, dtype=float)
        R0, p0 = self.T_world_body0[:3, :3], self.T_world_body0[:3, 3]
        phi = t[:, None] * w
        R_rel = _so3.exp(phi)
        # SE(3) exponential: translation = J_l(φ) (v t), with J_l(φ) = J_r(-φ).
        trans = np.einsum("tij,tj->ti", _so3.right_jacobian(-phi), t[:, None] * v)
        R = R0 @ R_rel
        return KinematicState(t, R, p0 + trans @ R0.T, R @ v, R @ np.cross(w, v), np.tile(w, (len(t), 1)))


def _natural_cubic_second_derivatives(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Second derivatives M (n, D) of the natural cubic spline through (t, y) (Thomas algorithm, M_0 = M_n-1 = 0)."""
    n = len(t)
    M = np.zeros_like(y)
    if n < 3:
        return M
    h = np.diff(t)
    slope = np.diff(y, axis=0) / h[:, None]
    rhs = 6.0 * (slope[1:] - slope[:-1])  # (n-2, D)
    diag = 2.0 * (h[:-1] + h[1:])
    lower, upper = h[:-1], h[1:]
    c = np.zeros(n - 2)
    d = np.zeros_like(rhs)
    c[0] = upper[0] / diag[0]
    d[0] = rhs[0] / diag[0]
    for i in range(1, n - 2):
        denom = diag[i] - lower[i] * c[i - 1]
        c[i] = upper[i] / denom
        d[i] = (rhs[i] - lower[i] * d[i - 1]) / denom
    x = np.zeros_like(rhs)
    x[-1] = d[-1]
    for i in range(n - 4, -1, -1):
        x[i] = d[i] - c[i] * x[i + 1]
    M[1:-1] = x
    return M


@dataclass(frozen=True, eq=False)
class SplineTrajectory(TrajectoryMixin):
    """Interpolating trajectory through given body poses (exact at every knot).

    Position: natural cubic spline (C², so the accelerometer signal is continuous). Rotation: on each interval
    R(t) = R_i · Exp(r(t)) with r a cubic Hermite from 0 to Log(R_iᵀ R_i+1) whose end slopes make the body angular
    velocity continuous at the knots (C¹ rotation; knot rates from centred differences). ω(t) = J_r(r) ṙ exactly.
    Times outside [0, duration_s] are clamped to the ends. Build with :meth:`from_poses`.
    """

    knot_t_s: np.ndarray
    """(n,) knot times [s] since ``t0_ns``."""
    knot_p_world_m: np.ndarray
    """(n, 3) knot positions [m]."""
    knot_a_world_mps2: np.ndarray
    """(n, 3) spline second derivatives (accelerations) at the knots [m/s²]."""
    knot_R_world_body: np.ndarray  # noqa: N815 (rotation matrix R)
    """(n, 3, 3) knot orientations."""
    knot_omega_body_radps: np.ndarray
    """(n, 3) body angular velocity at the knots [rad/s]."""
    interval_rotvec: np.ndarray
    """(n-1, 3) Log(R_iᵀ R_i+1) per interval [rad]."""
    start_ns: int = 0
    """Absolute stamp [ns] of knot 0 (``t0_ns``)."""

    @property
    def duration_s(self) -> float | None:
        return float(self.knot_t_s[-1])

    @property
    def t0_ns(self) -> int | None:
        return int(self.start_ns)

    @classmethod
    def from_poses(cls, t_ns: np.ndarray | Sequence[int], p_world_m: np.ndarray, quat_xyzw: np.ndarray
                   ) -> SplineTrajectory:
        """Spline through (n,) integer stamps [ns], (n, 3) positions [m] and (n, 4) quaternions x y z w (n >= 2)."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        p = np.asarray(p_world_m, dtype=float)
        q = np.asarray(quat_xyzw, dtype=float)
        n = len(t_ns)
        if n < 2 or p.shape != (n, 3) or q.shape != (n, 4):
            raise ValueError(f"need n >= 2 stamps with (n, 3) positions and (n, 4) quat_xyzw; got {n}, {p.shape}, "
                             f"{q.shape}")
        if np.any(np.diff(t_ns) <= 0):
            raise ValueError("stamps must be strictly increasing")
        t = (t_ns - t_ns[0]).astype(float) * 1e-9
        R = quat_xyzw_to_matrix(q)
        theta = _so3.log(np.swapaxes(R[:-1], -1, -2) @ R[1:])  # (n-1, 3)
        h = np.diff(t)
        rate = theta / h[:, None]
        omega = np.empty((n, 3))
        omega[0], omega[-1] = rate[0], rate[-1]
        if n > 2:  # centred difference weighted by the opposite interval (exact for constant angular acceleration)
            w_prev = h[1:] / (h[:-1] + h[1:])
            omega[1:-1] = w_prev[:, None] * rate[:-1] + (1.0 - w_prev)[:, None] * rate[1:]
        return cls(t, p.copy(), _natural_cubic_second_derivatives(t, p), R, omega, theta, int(t_ns[0]))

    @classmethod
    def from_recorded(cls, t_ns: np.ndarray | Sequence[int], p_world_m: np.ndarray, quat_xyzw: np.ndarray,
                      smoothing_s: float = RECORDED_SMOOTHING_S, rate_hz: float = RECORDED_KNOT_RATE_HZ
                      ) -> SplineTrajectory:
        """Spline along a *recorded* motion (motion-capture ground truth): resampled onto a uniform ``rate_hz`` grid
        (linear in position, geodesic in rotation; gaps are bridged the same way), low-passed with a Gaussian of
        ``smoothing_s`` [s], then interpolated by :meth:`from_poses`.

        Motion capture jitters by about a millimetre between samples and its stamps are irregular (TUM's fr2_desk
        has rows 0.1 ms apart). An interpolating spline through every row differentiates that noise twice: along
        fr2_desk the synthetic accelerometer then reads 50-150 m/s² of standard deviation on a slow hand-held motion,
        which no real IMU on that camera measured. The low-pass keeps the motion (a hand or a MAV body moves below
        a few Hz) and removes the jitter; ``smoothing_s`` = 0 keeps the rows as they are (exact interpolation)."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        p = np.asarray(p_world_m, dtype=float)
        q = np.asarray(quat_xyzw, dtype=float)
        if smoothing_s <= 0 or len(t_ns) < 2 or np.any(np.diff(t_ns) <= 0):
            return cls.from_poses(t_ns, p, q)  # exact interpolation, or the same clear error
        from scipy.ndimage import gaussian_filter1d

        t = (t_ns - t_ns[0]).astype(float) * 1e-9
        n_grid = max(int(np.floor(t[-1] * rate_hz)) + 1, 2)
        tg = np.minimum(np.arange(n_grid) / rate_hz, t[-1])
        i = np.clip(np.searchsorted(t, tg, side="right") - 1, 0, len(t) - 2)
        w = ((tg - t[i]) / (t[i + 1] - t[i]))[:, None]
        pg = (1.0 - w) * p[i] + w * p[i + 1]
        R = quat_xyzw_to_matrix(q)
        Rg = R[i] @ _so3.exp(w * _so3.log(np.swapaxes(R[i], -1, -2) @ R[i + 1]))
        qg = _so3.matrix_to_quat_xyzw(Rg)
        flip = np.r_[False, np.sum(qg[1:] * qg[:-1], axis=1) < 0]
        qg[np.cumsum(flip) % 2 == 1] *= -1.0
        sigma = smoothing_s * rate_hz
        pg = gaussian_filter1d(pg, sigma, axis=0, mode="nearest")
        qg = gaussian_filter1d(qg, sigma, axis=0, mode="nearest")  # chordal mean: rotations within ±3σ are small
        qg /= np.linalg.norm(qg, axis=1, keepdims=True)
        return cls.from_poses(t_ns[0] + np.round(tg * 1e9).astype(np.int64), pg, qg)

    @classmethod
    def from_pose_samples(cls, poses: Sequence, T_body_child: np.ndarray | None = None) -> SplineTrajectory:
        """Spline through PoseSamples (e.g. ``read_tum_trajectory``). When the poses are of a child frame (a camera),
        pass T_body_child to recover the body: T_world_body = T_world_child · T_body_child⁻¹."""
        t_ns = np.array([int(s.t_ns) for s in poses], dtype=np.int64)
        p = np.array([s.p_parent_m for s in poses], dtype=float)
        q = np.array([s.quat_xyzw for s in poses], dtype=float)
        if T_body_child is not None:
            T_child_body = T_inverse(np.asarray(T_body_child, dtype=float))
            R = quat_xyzw_to_matrix(q)
            p = p + R @ T_child_body[:3, 3]
            q = _so3.matrix_to_quat_xyzw(R @ T_child_body[:3, :3])
        return cls.from_poses(t_ns, p, q)

    def evaluate(self, t_s: np.ndarray | float) -> KinematicState:
        t = np.clip(_times(t_s), 0.0, self.knot_t_s[-1])
        kt = self.knot_t_s
        i = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
        h = (kt[i + 1] - kt[i])[:, None]
        A = (kt[i + 1][:, None] - t[:, None]) / h
        B = 1.0 - A
        y0, y1 = self.knot_p_world_m[i], self.knot_p_world_m[i + 1]
        M0, M1 = self.knot_a_world_mps2[i], self.knot_a_world_mps2[i + 1]
        p = A * y0 + B * y1 + ((A**3 - A) * M0 + (B**3 - B) * M1) * h * h / 6.0
        v = (y1 - y0) / h - (3.0 * A * A - 1.0) / 6.0 * h * M0 + (3.0 * B * B - 1.0) / 6.0 * h * M1
        a = A * M0 + B * M1
        # Rotation: cubic Hermite r(τ) in the tangent space at R_i, slopes in rad/s.
        theta = self.interval_rotvec[i]
        m0 = self.knot_omega_body_radps[i]
        m1 = np.einsum("tij,tj->ti", _so3.right_jacobian_inv(theta), self.knot_omega_body_radps[i + 1])
        tau = B
        h10, h01, h11 = tau**3 - 2 * tau**2 + tau, -2 * tau**3 + 3 * tau**2, tau**3 - tau**2
        d10, d01, d11 = 3 * tau**2 - 4 * tau + 1, -6 * tau**2 + 6 * tau, 3 * tau**2 - 2 * tau
        r = h10 * h * m0 + h01 * theta + h11 * h * m1
        r_dot = d10 * m0 + d01 * theta / h + d11 * m1
        R = self.knot_R_world_body[i] @ _so3.exp(r)
        omega = np.einsum("tij,tj->ti", _so3.right_jacobian(r), r_dot)
        return KinematicState(t, R, p, v, a, omega)
