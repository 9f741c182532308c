"""Covariance of the published odometry from the VIO's fixed-lag smoother (ROS-free; the ``vigs_slam`` node fills
``nav_msgs/Odometry`` with it).

At every ``keyframe_stride``-th keyframe, the smoother's marginals of the keyframe pose (GTSAM tangent: rotation then
translation, both in the body frame), velocity (world) and gyro bias
(:meth:`~genie4d_core.slam.estimator.SlidingWindowEstimator.marginal_covariances`); from there they are propagated
to each image stamp with the IMU preintegration covariance of the interval (first order, pose-velocity cross terms of
the marginal ignored; keyframes between two marginals get the IMU-only propagation, an over-statement of their
uncertainty). The marginal (tens of ms of GTSAM) is taken by :meth:`OdometryCovariance.refresh` after its keyframe's
odometry is published, so it never delays a pose; that keyframe's own covariance is the propagation from the
previous marginal. Output in the nav_msgs convention: pose covariance over (x y z rot_x rot_y rot_z) in the parent
(odom) frame, twist covariance over (vx vy vz wx wy wz) in the child (body) frame; the angular twist variance is the
discrete gyro noise plus the bias marginal. None = unknown (not tracking, the batch smoother, a failed marginal).
"""
from __future__ import annotations

from collections import deque

import numpy as np

from genie4d_core.geometry.so3_batch import hat
from genie4d_core.slam.estimator import Status
from genie4d_core.slam.imu import ImuIntegrator, bias_from_arrays
from genie4d_core.slam.vio import VioOutput, VioPipeline
from genie4d_core.types import ImuNoise, ImuSample


class OdometryCovariance:
    """Covariance of the published odometry from the VIO's fixed-lag smoother (see the module docstring).

    Call :meth:`add_imu` with every IMU sample the VIO gets and :meth:`for_output` with every tracked output;
    returns ``(pose_cov, twist_cov)`` as (6, 6) arrays in the ROS order and frames, or None when unknown."""

    def __init__(self, vio: VioPipeline, noise: ImuNoise, keyframe_stride: int = 1) -> None:
        self.vio = vio
        self.keyframe_stride = max(1, int(keyframe_stride))
        self._keyframes_since_anchor = 0
        # Discrete per-sample gyro variance [rad²/s²]: a single reading's noise (continuous density² · rate).
        self.gyro_var = noise.gyro_noise_density ** 2 * noise.rate_hz
        self.counts = {"marginals": 0, "marginal_failures": 0, "unknown": 0}
        self.last_error = ""
        self._buffer: deque[ImuSample] = deque(maxlen=8000)  # samples after the anchor
        self._anchor: tuple | None = None  # (t_ns, index, P9 [rot_b, t_b, v_w], gyro bias cov (3, 3))
        self._anchor_segment = -1
        self._seen_index = -1
        self._integrator: ImuIntegrator | None = None
        self._due: tuple[int, int, int] | None = None  # (t_ns, keyframe index, segment) of a marginal to take

    def add_imu(self, sample: ImuSample) -> None:
        if np.all(np.isfinite(sample.gyro_radps)) and np.all(np.isfinite(sample.accel_mps2)):
            self._buffer.append(sample)

    def _marginals(self, index: int):
        try:
            m = self.vio.estimator.marginal_covariances(index)
        except (RuntimeError, IndexError, ValueError) as exc:  # e.g. a key not in the BayesTree
            self.counts["marginal_failures"] += 1
            self.last_error = f"{type(exc).__name__}: {exc} (keyframe {index})"
            return None
        if m is None:  # batch smoother: no marginals
            return None
        P_pose, P_vel, P_bias = m
        P9 = np.zeros((9, 9))
        P9[:6, :6], P9[6:, 6:] = P_pose, P_vel
        return P9, P_bias[3:, 3:]

    def _anchor_at(self, t_ns: int, index: int) -> bool:
        m = self._marginals(index)
        if m is None:
            self._anchor = None
            return False
        self.counts["marginals"] += 1
        held = None
        while self._buffer and self._buffer[0].t_ns <= t_ns:
            held = self._buffer.popleft()
        st = self.vio.estimator.last_state
        bias = bias_from_arrays(st.accel_bias_mps2, st.gyro_bias_radps)
        self._integrator = ImuIntegrator(self.vio.estimator.params, bias, t_ns, held or self._integrator_last(),
                                         self.vio.estimator.config.imu.max_dt_s)
        self._anchor = (t_ns, index, m[0], m[1])
        return True

    def _integrator_last(self) -> ImuSample | None:
        return None if self._integrator is None else self._integrator.last_sample

    def _propagate(self, t_ns: int, T_world_body: np.ndarray) -> np.ndarray:
        """(9, 9) [rot_b, t_b, v_w] at ``t_ns`` from the anchor's marginal and the preintegration covariance."""
        _, _, P9_a, _ = self._anchor
        integ = self._integrator
        while self._buffer and self._buffer[0].t_ns <= t_ns:
            integ.add(self._buffer.popleft())
        integ.integrate_until(t_ns)
        if integ.dt_s <= 0:
            return P9_a
        pim = integ.pim
        dR = np.asarray(pim.deltaRij().matrix())
        dp = np.asarray(pim.deltaPij())
        dv = np.asarray(pim.deltaVij())
        Sigma = np.asarray(pim.preintMeasCov())[:9, :9]  # [rot, pos, vel] of the preintegrated delta (frame i)
        R_j = np.asarray(T_world_body[:3, :3])
        R_i = R_j @ dR.T
        dt = integ.dt_s
        # state_j = F · state_i + G · delta_noise (right perturbations, see the module docstring)
        F = np.zeros((9, 9))
        F[:3, :3] = dR.T
        F[3:6, 3:6] = R_j.T @ R_i
        F[3:6, :3] = -R_j.T @ R_i @ hat(dp)
        F[3:6, 6:] = R_j.T * dt
        F[6:, :3] = -R_i @ hat(dv)
        F[6:, 6:] = np.eye(3)
        G = np.zeros((9, 9))
        G[:3, :3] = np.eye(3)
        G[3:6, 3:6] = R_j.T @ R_i
        G[6:, 6:] = R_i
        return F @ P9_a @ F.T + G @ Sigma @ G.T

    @property
    def anchor_keyframe(self) -> int | None:
        """Index of the keyframe whose marginal the covariances are propagated from (None: no anchor)."""
        return None if self._anchor is None else self._anchor[1]

    def refresh(self) -> None:
        """Take the marginal that :meth:`for_output` found due (call it after the output is published).

        The marginal of the newest keyframe costs tens of ms (a Bayes-tree shortcut in GTSAM): taken here, off the
        odometry's path, it delays nothing but the next frame's turn on the worker; the output that made it due was
        given the propagation from the previous anchor (an over-statement of its uncertainty, never an
        under-statement)."""
        due, self._due = self._due, None
        if due is None:
            return
        t_ns, index, segment = due
        st = self.vio.estimator.last_state
        if st is None or st.index != index:  # the smoother moved on: the next keyframe makes it due again
            return
        if self._anchor_at(t_ns, index):
            self._keyframes_since_anchor = 0
            self._anchor_segment = segment

    def for_output(self, out: VioOutput, gyro_radps: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
        """Pose and twist covariance (ROS order and frames) of a tracked output, None when unknown.

        Propagates from the current anchor only (no GTSAM call); when a new marginal is due (every
        ``keyframe_stride``-th keyframe, a new VIO segment) it is noted for :meth:`refresh`."""
        st = self.vio.estimator.last_state
        if out.status != Status.TRACKING or out.T_world_body is None or st is None:
            self._anchor = None
            self.counts["unknown"] += 1
            return None
        if st.index != self._seen_index:
            self._seen_index = st.index
            self._keyframes_since_anchor += 1
        usable = self._anchor is not None and self._anchor_segment == out.segment
        if self._anchor is None or self._anchor[1] != st.index:
            # with a stride > 1 the keyframes in between are IMU-propagated from the last marginal (vision ignored:
            # conservative)
            if (not usable or self._keyframes_since_anchor >= self.keyframe_stride) and st.t_ns <= out.t_ns:
                self._due = (st.t_ns, st.index, out.segment)
        if not usable:
            self.counts["unknown"] += 1
            return None
        P9 = self._propagate(out.t_ns, out.T_world_body)
        R = np.asarray(out.T_world_body[:3, :3])
        # pose: position in the parent frame (δp = R δt_b), rotation about the parent's axes (δθ = R δθ_b)
        J = np.zeros((6, 9))
        J[:3, 3:6] = R
        J[3:, :3] = R
        pose = J @ P9 @ J.T
        # twist in the child frame: v_b = Rᵀ v_w -> δv_b = Rᵀ δv_w + [v_b]× δθ_b ; ω_b = gyro − b_g
        v_b = R.T @ np.asarray(out.v_world_mps if out.v_world_mps is not None else np.zeros(3))
        Jv = np.zeros((3, 9))
        Jv[:, 6:] = R.T
        Jv[:, :3] = hat(v_b)
        twist = np.zeros((6, 6))
        twist[:3, :3] = Jv @ P9 @ Jv.T
        twist[3:, 3:] = self.gyro_var * np.eye(3) + self._anchor[3]
        if gyro_radps is None:
            twist[3:, 3:] = -np.eye(3)  # no gyro reading: angular part unknown
        return pose, twist
