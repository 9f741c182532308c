"""Keyframe sliding-window visual-inertial smoother (GTSAM fixed-lag smoother).

States per keyframe k: ``X(k)`` Pose3 = T_world_body, ``V(k)`` velocity v_world_mps, ``B(k)`` imuBias.ConstantBias.
Between consecutive keyframes one ``CombinedImuFactor``; landmarks ``L(track_id)`` are explicit Point3 in the world
with one ``GenericProjectionFactorCal3_S2`` (Huber) per keyframe observation, ``body_P_sensor = T_body_cam``.
Measurements arrive as undistorted normalised coordinates and are scaled by the mean focal length onto a distortion-free
``Cal3_S2(f, f, 0, 0, 0)`` so the noise stays in pixels. The graph only ever grows by new factors (no smart factors
to re-create), which is what lets the fixed-lag smoother marginalise old keyframes and landmarks correctly.

The estimator takes external feature tracks (``add_keyframe(t_ns, ids, norm)``): the image front-end and the
real-data check (GTSAM's EqVIO file with its own tracks) feed the same entry point.

IMU samples are kept in a time-ordered history and preintegrated only when a keyframe asks for them: a keyframe's
factor spans exactly (previous keyframe, its stamp], however far the IMU stream runs ahead of the images (a ROS node
that gets a burst of IMU before a late image, or images held while the IMU stalled), and a segment can start in the
past (a moving initialisation's window) from the same history.
"""
from __future__ import annotations

import logging
import re
from collections import deque
from dataclasses import dataclass, field
from enum import Enum

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from genie4d_core.slam.imu import ImuConfig, ImuIntegrator, ImuPropagator, make_preintegration_params
from genie4d_core.types import ImuNoise, ImuSample

log = logging.getLogger("genie4d.slam")

IMU_HISTORY_S = 30.0
"""IMU kept for preintegration and for starting a segment in the past [s] (keyframes come far more often)."""


class Status(str, Enum):
    INITIALISING = "INITIALISING"
    TRACKING = "TRACKING"
    LOST = "LOST"


@dataclass(frozen=True)
class EstimatorConfig:
    """Back-end settings."""

    lag_s: float = 2.0
    """Fixed-lag window [s]: keyframes and landmarks older than this are marginalised."""
    smoother: str = "isam2"
    """``batch`` (BatchFixedLagSmoother, LM over the window) or ``isam2`` (IncrementalFixedLagSmoother)."""
    isam2_relinearize_threshold: float = 0.05
    """iSAM2: a variable is relinearised when its update exceeds this (tangent-space norm)."""
    isam2_relinearize_skip: int = 1
    """iSAM2: check for relinearisation every N updates."""
    lm_max_iterations: int = 6
    """LM iterations per update (batch smoother)."""
    pixel_sigma_px: float = 1.0
    """Reprojection noise [px]."""
    huber_k: float = 1.5
    """Huber threshold in units of sigma."""
    min_observations: int = 3
    """Keyframe observations a track needs before its landmark is triangulated."""
    min_parallax_deg: float = 1.0
    """Smallest ray angle between the extreme observations for triangulation [deg]."""
    min_depth_m: float = 0.1
    """Closest valid landmark depth [m]."""
    max_depth_m: float = 60.0
    """Farthest valid landmark depth [m]."""
    max_triangulation_error_px: float = 3.0
    """Largest reprojection error of a freshly triangulated landmark in any observing keyframe [px]."""
    gate_px: float = 12.0
    """A new observation of an existing landmark is rejected when it reprojects farther than this from the
    IMU-predicted position [px]."""
    prior_rot_sigma_rad: float = 0.01
    """Initial-state prior: attitude [rad]."""
    prior_pos_sigma_m: float = 0.001
    """Initial-state prior: position [m] (gauge)."""
    prior_vel_sigma_mps: float = 0.05
    """Initial-state prior: velocity [m/s] (static start; moving starts pass their own)."""
    prior_accel_bias_sigma_mps2: float = 0.1
    """Initial-state prior: accelerometer bias [m/s²]."""
    prior_gyro_bias_sigma_radps: float = 0.01
    """Initial-state prior: gyro bias [rad/s]."""
    max_speed_mps: float = 15.0
    """A faster estimate is a divergence (status LOST)."""
    imu_gap_velocity_sigma_mps: float = 1.0
    """Across an IMU dropout: sigma of the keyframe's velocity about the mean velocity its PnP pose gives (else of
    the velocity change from the previous keyframe) [m/s]."""
    imu_gap_pnp_min_inliers: int = 12
    """Across an IMU dropout (and on the next keyframe, when its prediction gates out most of the observed
    landmarks) the keyframe starts at the camera pose the landmarks give (RANSAC PnP) when at least this many
    agree, instead of at the prediction (constant velocity and attitude across a dropout, far off after a turn)
    [1]."""
    imu_gap_pnp_threshold_px: float = 3.0
    """RANSAC inlier threshold of that PnP [px]."""
    pnp_on_disagreement: bool = True
    """Any keyframe whose IMU prediction gates out most of the landmarks it observes starts at their PnP pose, when
    that pose is within ``pnp_max_shift_m`` and ``pnp_max_rotation_deg`` of the prediction. A slow motion with
    little acceleration (a hand circling a desk) lets scale and the accelerometer bias drift; when it accelerates
    again the metric prediction and the drifted map part by more than the gate, and without this every landmark was
    gated out and the segment lost."""
    pnp_max_shift_m: float = 0.5
    """Largest distance of that PnP pose from the prediction [m] (tracks re-found after a camera pause can give a
    PnP pose metres off)."""
    pnp_max_rotation_deg: float = 5.0
    """Largest rotation of that PnP pose from the prediction [deg] (the gyro's rotation is good over a keyframe
    interval, whatever the velocity)."""
    zupt_vel_sigma_mps: float = 0.01
    """Zero-velocity update: velocity prior on a keyframe flagged stationary [m/s]."""
    zupt_pose_sigma: float = 0.002
    """Zero-velocity update: no-motion (identity between-pose) sigma to the previous keyframe [rad, m]."""
    landmark_prior_rel: float = 1.0
    """Weak prior on a new landmark at its triangulated position, sigma = this x its depth (at least 1 m) [1];
    0 disables it."""
    low_parallax_below_observed: int = 20
    """Low-parallax landmarks are placed only while the previous keyframe observed fewer landmarks than this (a
    depth guess biases the scale where real triangulations exist)."""
    low_parallax_min_observations: int = 3
    """Keyframe observations a track needs before it is placed as a low-parallax landmark."""
    low_parallax_depth_prior_rel: float = 0.5
    """Depth prior of a low-parallax landmark, sigma = this x the median depth it is placed at; 0 disables them."""
    max_vision_gap_s: float = 3.0
    """Keyframes without any landmark observation for longer than this, after landmarks existed, mean LOST; a
    shorter visual gap is bridged by the IMU alone. Time without images (a camera pause the pipeline bridges, see
    :meth:`SlidingWindowEstimator.exclude_from_vision_gap`) does not count."""
    restart_vel_sigma_mps: float = 0.1
    """Smoother restart after a failed solve: prior on the last good keyframe's velocity [m/s]."""
    restart_rot_sigma_rad: float = 0.01
    """... on its attitude [rad]."""
    restart_accel_bias_sigma_mps2: float = 0.05
    """... on its accelerometer bias [m/s²]."""
    restart_gyro_bias_sigma_radps: float = 0.002
    """... on its gyro bias [rad/s]."""
    imu: ImuConfig = field(default_factory=ImuConfig)
    """Preintegration settings."""


@dataclass(frozen=True)
class WindowEstimate:
    """The smoother's current estimates of everything still in its window (world = odom frame): what a keyframe and
    its landmarks settle to once later observations have refined them."""

    keyframe_t_ns: np.ndarray  # (K,) int64
    T_world_body: np.ndarray  # (K, 4, 4)
    landmark_ids: np.ndarray  # (M,) int64, sorted
    landmarks_world_m: np.ndarray  # (M, 3)


@dataclass(frozen=True)
class KeyframeState:
    """Optimised state of one keyframe."""

    t_ns: int
    index: int
    T_world_body: np.ndarray  # (4, 4)
    v_world_mps: np.ndarray  # (3,)
    accel_bias_mps2: np.ndarray  # (3,)
    gyro_bias_radps: np.ndarray  # (3,)
    landmarks_observed: int
    landmarks_in_window: int


def _triangulate(T_world_cams: list[np.ndarray], norms: list[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation from normalised coordinates; returns the world point (3,)."""
    A = []
    for T, n in zip(T_world_cams, norms, strict=True):
        R_cw = T[:3, :3].T
        t_cw = -R_cw @ T[:3, 3]
        P = np.hstack([R_cw, t_cw[:, None]])
        A.append(n[0] * P[2] - P[0])
        A.append(n[1] * P[2] - P[1])
    _, _, Vt = np.linalg.svd(np.asarray(A))
    Xh = Vt[-1]
    return Xh[:3] / Xh[3] if abs(Xh[3]) > 1e-12 else np.full(3, np.nan)


class SlidingWindowEstimator:
    """Fixed-lag VIO back-end over keyframes with external feature tracks."""

    def __init__(self, T_body_cam: np.ndarray, focal_px: float, imu_noise: ImuNoise,
                 config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.body_P_cam = gtsam.Pose3(self.T_body_cam)
        self.focal_px = float(focal_px)
        self.cal = gtsam.Cal3_S2(self.focal_px, self.focal_px, 0.0, 0.0, 0.0)
        self.params = make_preintegration_params(imu_noise, self.config.imu)
        self.pixel_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(self.config.huber_k),
            gtsam.noiseModel.Isotropic.Sigma(2, self.config.pixel_sigma_px))
        self.propagator = ImuPropagator(self.params, self.config.imu.max_dt_s)
        self._next_index = 0  # keyframe keys are unique across re-initialisations
        self._imu: deque[ImuSample] = deque()  # time-ordered history (IMU_HISTORY_S), kept across segments
        self.counts = {"keyframes": 0, "landmarks": 0, "gated": 0, "optimiser_failures": 0}
        self._restarting = False
        self._clear()

    # --- lifecycle -----------------------------------------------------------------------------------------------
    def _clear(self) -> None:
        self.status = Status.INITIALISING
        self.reason = "waiting for initialisation"
        self.initialised = False
        self._smoother: gtsam.FixedLagSmoother | None = None
        self._integrator: ImuIntegrator | None = None
        self._kf: list[tuple[int, int]] = []  # (index, t_ns) of keyframes still in the window
        self._kf_pose: dict[int, np.ndarray] = {}  # index -> T_world_cam (latest estimate)
        self._pending: dict[int, list[tuple[int, np.ndarray]]] = {}  # track id -> [(kf index, norm)]
        self._landmarks: dict[int, np.ndarray] = {}  # track id -> p_world (latest estimate)
        self._last: KeyframeState | None = None
        self._last_vision_t_ns: int | None = None
        self._had_landmarks = False
        self._median_depth_m: float | None = None
        self._after_imu_gap = False  # the previous keyframe bridged an IMU dropout (its velocity is a guess)

    def reset(self) -> None:
        self._clear()

    def exclude_from_vision_gap(self, off_ns: int) -> None:
        """The camera was off for ``off_ns``: that time does not count toward ``max_vision_gap_s`` (which detects
        images that come without anything to track, not a pause of the images themselves)."""
        if self._last_vision_t_ns is not None and off_ns > 0:
            self._last_vision_t_ns += int(off_ns)

    def initialise(self, t_ns: int, T_world_body: np.ndarray, v_world_mps: np.ndarray,
                   accel_bias_mps2: np.ndarray, gyro_bias_radps: np.ndarray,
                   vel_sigma_mps: float | None = None, rot_sigma_rad: float | None = None,
                   accel_bias_sigma_mps2: float | None = None, gyro_bias_sigma_radps: float | None = None) -> None:
        """Start a segment with a prior on the first keyframe's state at ``t_ns`` (a camera stamp).

        The IMU reading in force at ``t_ns`` (the last history sample at or before it) starts the preintegration, so
        a segment may start in the past (a moving initialisation's window)."""
        self._clear()
        held = self._held_at(t_ns)
        cfg = self.config
        rs = cfg.prior_rot_sigma_rad if rot_sigma_rad is None else rot_sigma_rad
        vs = cfg.prior_vel_sigma_mps if vel_sigma_mps is None else vel_sigma_mps
        abs_ = cfg.prior_accel_bias_sigma_mps2 if accel_bias_sigma_mps2 is None else accel_bias_sigma_mps2
        gbs = cfg.prior_gyro_bias_sigma_radps if gyro_bias_sigma_radps is None else gyro_bias_sigma_radps
        if cfg.smoother == "isam2":
            p = gtsam.ISAM2Params()
            p.setRelinearizeThreshold(cfg.isam2_relinearize_threshold)
            p.relinearizeSkip = cfg.isam2_relinearize_skip
            # A fixed-lag smoother removes factors all the time (marginalised keyframes, landmarks): without this
            # iSAM2 leaves a null slot per removed factor and its factor graph (and variable index) grows for the
            # whole run — ~2 MB/min of RSS and a slowly rising update time at 1x on the bundled sample.
            p.findUnusedFactorSlots = True
            self._smoother = gtsam.IncrementalFixedLagSmoother(cfg.lag_s, p)
        else:
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(cfg.lm_max_iterations)
            lm.setRelativeErrorTol(1e-4)
            self._smoother = gtsam.BatchFixedLagSmoother(cfg.lag_s, lm)
        k = self._new_index()
        pose = gtsam.Pose3(np.asarray(T_world_body, float))
        vel = np.asarray(v_world_mps, float)
        bias = gtsam.imuBias.ConstantBias(np.asarray(accel_bias_mps2, float), np.asarray(gyro_bias_radps, float))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([rs, rs, rs, cfg.prior_pos_sigma_m, cfg.prior_pos_sigma_m, cfg.prior_pos_sigma_m]))))
        graph.add(gtsam.PriorFactorVector(V(k), vel, gtsam.noiseModel.Isotropic.Sigma(3, vs)))
        graph.add(gtsam.PriorFactorConstantBias(B(k), bias, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([abs_] * 3 + [gbs] * 3))))
        values = gtsam.Values()
        values.insert(X(k), pose)
        values.insert(V(k), vel)
        values.insert(B(k), bias)
        ts = self._t_s(t_ns)
        self._smoother.update(graph, values, {X(k): ts, V(k): ts, B(k): ts})
        self._kf = [(k, t_ns)]
        self._kf_pose[k] = pose.matrix() @ self.T_body_cam
        self._integrator = ImuIntegrator(self.params, bias, t_ns, held, cfg.imu.max_dt_s)
        self.propagator.reset(gtsam.NavState(pose, vel), bias, t_ns, held)
        self._last = KeyframeState(t_ns, k, pose.matrix(), vel, bias.accelerometer(), bias.gyroscope(), 0, 0)
        self.initialised = True
        self.status = Status.TRACKING
        self.reason = "initialised"
        self._last_vision_t_ns = t_ns

    def _new_index(self) -> int:
        k = self._next_index
        self._next_index += 1
        return k

    def _t_s(self, t_ns: int) -> float:
        return t_ns * 1e-9

    # --- inputs --------------------------------------------------------------------------------------------------
    def add_imu(self, sample: ImuSample) -> None:
        """Feed every (validated, time-ordered) IMU sample; one not newer than the last is already held (ignored).
        It is preintegrated when a keyframe at or after its stamp is added."""
        if self._imu and sample.t_ns <= self._imu[-1].t_ns:
            return
        self._imu.append(sample)
        while (sample.t_ns - self._imu[0].t_ns) * 1e-9 > IMU_HISTORY_S:
            self._imu.popleft()
        self.propagator.add(sample)

    def _imu_between(self, after_ns: int, until_ns: int) -> list[ImuSample]:
        """History samples with ``after_ns < t_ns <= until_ns``, oldest first (a scan from the newest end)."""
        out = []
        for s in reversed(self._imu):
            if s.t_ns <= after_ns:
                break
            if s.t_ns <= until_ns:
                out.append(s)
        return out[::-1]

    def _held_at(self, t_ns: int) -> ImuSample | None:
        """The reading in force at ``t_ns``: the last history sample at or before it."""
        for s in reversed(self._imu):
            if s.t_ns <= t_ns:
                return s
        return None

    def predict(self, t_ns: int | None = None) -> gtsam.NavState | None:
        """IMU-propagated state at ``t_ns`` (default: the latest IMU stamp) from the last optimised keyframe."""
        return self.propagator.predict(t_ns)

    def add_keyframe(self, t_ns: int, ids: np.ndarray, norm: np.ndarray,
                     stationary: bool = False, no_translation: bool = False,
                     guess: tuple[np.ndarray, np.ndarray] | None = None) -> KeyframeState | None:
        """Add a keyframe with its tracks (ids (N,), undistorted normalised coordinates (N, 2)) and optimise.

        stationary: the caller saw no image motion and a still IMU since the previous keyframe; the keyframe then
        gets a zero-velocity prior and a no-motion constraint (keeps IMU drift at zero while parked).
        no_translation: the caller saw no rotation-compensated image motion while the IMU turned (rotation in
        place): a zero-velocity prior and a no-translation constraint, rotation left to the gyro. Either counts as a
        visual constraint for the visual-gap limit (no landmark can be triangulated without parallax).
        guess: (T_world_body (4, 4), v_world_mps (3,)) known from elsewhere (the moving start's visual solution):
        the keyframe starts there and is gated and triangulated against it instead of the IMU's prediction, which
        an accelerometer bias not yet estimated moves by centimetres over an initialisation window.

        Returns the optimised state, or None when not initialised or after a failure (status LOST, reason set)."""
        if not self.initialised or self._smoother is None or self._integrator is None:
            return None
        if t_ns <= self._kf[-1][1]:
            return self._last
        cfg = self.config
        k_prev, _ = self._kf[-1]
        k = self._new_index()
        for s in self._imu_between(self._integrator.t_ns, t_ns):
            self._integrator.add(s)
        self._integrator.integrate_until(t_ns)
        pim = self._integrator.pim
        prev = self._last
        assert prev is not None
        prev_bias = gtsam.imuBias.ConstantBias(prev.accel_bias_mps2, prev.gyro_bias_radps)
        pred = pim.predict(gtsam.NavState(gtsam.Pose3(prev.T_world_body), prev.v_world_mps), prev_bias)
        graph = gtsam.NonlinearFactorGraph()
        imu_gap = self._integrator.max_hold_s > cfg.imu.max_gap_s
        if imu_gap:
            # An IMU dropout inside this interval: the held-reading preintegration is wrong by much more than its
            # covariance says. The landmarks place the keyframe (PnP); its velocity is loosely the mean velocity
            # that gives, else the previous one (constant-velocity prediction); the bias stays continuous.
            dt_s = (t_ns - self._kf[-1][1]) * 1e-9
            if guess is None:
                guess = self._pnp_guess(ids, norm, prev, dt_s)
            vel_sigma = gtsam.noiseModel.Isotropic.Sigma(3, cfg.imu_gap_velocity_sigma_mps)
            if guess is not None:
                graph.add(gtsam.PriorFactorVector(V(k), np.asarray(guess[1], float), vel_sigma))
            else:
                graph.add(gtsam.BetweenFactorVector(V(k_prev), V(k), np.zeros(3), vel_sigma))
            graph.add(gtsam.BetweenFactorConstantBias(B(k_prev), B(k), gtsam.imuBias.ConstantBias(),
                                                      gtsam.noiseModel.Isotropic.Sigma(6, 1e-2)))
            pred = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(prev.T_world_body[:3, :3]),
                                              prev.T_world_body[:3, 3] + prev.v_world_mps * dt_s), prev.v_world_mps)
            self.counts["imu_gap_keyframes"] = self.counts.get("imu_gap_keyframes", 0) + 1
        else:
            graph.add(gtsam.CombinedImuFactor(X(k_prev), V(k_prev), X(k), V(k), B(k_prev), B(k), pim))
        if stationary:
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(
                3, cfg.zupt_vel_sigma_mps)))
            graph.add(gtsam.BetweenFactorPose3(X(k_prev), X(k), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(
                6, cfg.zupt_pose_sigma)))
            self.counts["zupt"] = self.counts.get("zupt", 0) + 1
        elif no_translation:
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(
                3, cfg.zupt_vel_sigma_mps)))
            graph.add(gtsam.BetweenFactorPose3(X(k_prev), X(k), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(
                np.array([1e3] * 3 + [cfg.zupt_pose_sigma] * 3))))  # (rotation: free, translation: none)
            self.counts["zero_translation"] = self.counts.get("zero_translation", 0) + 1
        ids = np.asarray(ids, dtype=np.int64)
        norm = np.asarray(norm, dtype=float).reshape(-1, 2)
        T_world_body0, v0 = pred.pose().matrix(), pred.velocity()
        id_list = ids.tolist()
        known = [i for i, tid in enumerate(id_list) if tid in self._landmarks]  # observations of landmarks
        known_p = np.array([self._landmarks[id_list[i]] for i in known]).reshape(-1, 3)
        gate_at_prediction = None  # kept for the observations below while the keyframe starts at the prediction
        if (guess is None and not imu_gap and (self._after_imu_gap or cfg.pnp_on_disagreement)
                and len(known) >= cfg.imu_gap_pnp_min_inliers):
            # After an IMU dropout (the velocity was a guess) and, with pnp_on_disagreement, on every keyframe: a
            # prediction that gates out most of the observed landmarks gives way to their PnP pose instead of
            # losing them all to the gate.
            gate_at_prediction = self._gate_many(known_p, T_world_body0 @ self.T_body_cam, norm[known])
            if np.count_nonzero(gate_at_prediction) < 0.5 * len(known):
                guess = self._pnp_guess(ids, norm, prev, (t_ns - prev.t_ns) * 1e-9)
                if guess is not None and not self._after_imu_gap and not self._near(guess[0], T_world_body0):
                    self.counts["pnp_refused"] = self.counts.get("pnp_refused", 0) + 1
                    guess = None
                elif guess is not None:
                    gate_at_prediction = None
                    if not self._after_imu_gap:
                        self.counts["pnp_keyframes"] = self.counts.get("pnp_keyframes", 0) + 1
        if guess is not None:
            T_world_body0, v0 = np.asarray(guess[0], float), np.asarray(guess[1], float)
        values = gtsam.Values()
        values.insert(X(k), gtsam.Pose3(T_world_body0))
        values.insert(V(k), np.asarray(v0, float))
        values.insert(B(k), prev_bias)
        self._after_imu_gap = imu_gap
        ts = self._t_s(t_ns)
        stamps = {X(k): ts, V(k): ts, B(k): ts}
        T_world_cam_pred = T_world_body0 @ self.T_body_cam
        self._kf_pose[k] = T_world_cam_pred
        self._kf.append((k, t_ns))
        active = {i for i, _ in self._kf}

        observed = 0
        seen = set()
        passes = np.zeros(len(id_list), bool)
        if known:  # the gate on every known landmark at once (computed above when the pose is the prediction)
            passes[known] = imu_gap or (gate_at_prediction if gate_at_prediction is not None
                                        else self._gate_many(known_p, T_world_cam_pred, norm[known]))
        for i, (tid, n) in enumerate(zip(id_list, norm, strict=True)):
            seen.add(tid)
            if tid in self._landmarks:
                if passes[i]:  # after an IMU dropout every landmark passes (no trusted prediction)
                    self._add_projection(graph, k, tid, n)
                    stamps[L(tid)] = ts
                    observed += 1
                else:
                    self.counts["gated"] += 1
            else:
                obs = [o for o in self._pending.get(tid, []) if o[0] in active]
                obs.append((k, n))
                self._pending[tid] = obs
        # Tracks that ended before reaching a landmark are forgotten; new landmarks from the pending ones.
        self._pending = {tid: obs for tid, obs in self._pending.items() if tid in seen}
        for tid in list(self._pending):
            obs = self._pending[tid]
            if len(obs) < cfg.min_observations:
                continue
            p = self._try_triangulate(obs)
            prior_rel = cfg.landmark_prior_rel
            if p is None:
                p = self._place_low_parallax(obs)
                prior_rel = cfg.low_parallax_depth_prior_rel
                if p is None:
                    if len(obs) > 3 * cfg.min_observations:  # never triangulable (far / no parallax): stop retrying
                        obs.pop(0)
                    continue
                self.counts["landmarks_low_parallax"] = self.counts.get("landmarks_low_parallax", 0) + 1
            del self._pending[tid]
            values.insert(L(tid), gtsam.Point3(p))
            stamps[L(tid)] = ts
            if prior_rel > 0:
                # A weak prior (sigma proportional to the depth) keeps the landmark determinate when its
                # observations thin out (marginalised keyframes, a point behind a camera gives no information).
                T_new = self._kf_pose[obs[-1][0]]
                depth = float((T_new[:3, :3].T @ (p - T_new[:3, 3]))[2])
                graph.add(gtsam.PriorFactorPoint3(L(tid), gtsam.Point3(p), gtsam.noiseModel.Isotropic.Sigma(
                    3, prior_rel * max(depth, 1.0))))
            for ki, n in obs:
                self._add_projection(graph, ki, tid, n)
            self._landmarks[tid] = p
            self.counts["landmarks"] += 1
            observed += 1

        try:
            self._smoother.update(graph, values, stamps)
            est = self._smoother.calculateEstimate()
        except RuntimeError as exc:  # IndeterminantLinearSystem and friends
            return self._restart_after_failure(exc, t_ns, ids, norm, stationary, no_translation)
        return self._read_back(est, k, t_ns, observed, stationary or no_translation)

    def _restart_after_failure(self, exc: Exception, t_ns: int, ids: np.ndarray, norm: np.ndarray,
                               stationary: bool, no_translation: bool) -> KeyframeState | None:
        """A solve that fails (GTSAM's indeterminate system: a variable the window no longer constrains) does not end
        the segment: the smoother starts again at the last good keyframe with its state (attitude, velocity, biases,
        so scale and gravity are kept) under moderate priors, and the keyframe is added again. The tracks go on;
        their landmarks are triangulated anew. Only a second failure on the same keyframe loses the segment."""
        text = str(exc)
        found = re.search(r"Symbol: (\w+)", text)
        culprit = found.group(1) if found else ""
        detail = (text.strip().splitlines() or [""])[0][:120]
        reason = f"optimiser failure: {type(exc).__name__}" + (f": {detail}" if detail else "") + \
            (f" (near {culprit})" if culprit else "")
        prev = self._last
        if self._restarting or prev is None:
            self.counts["optimiser_failures"] += 1
            self._fail(reason)
            return None
        self.counts["smoother_restarts"] = self.counts.get("smoother_restarts", 0) + 1
        log.warning("VIO smoother restarted at the last good keyframe after %s", reason)
        cfg = self.config
        self.initialise(prev.t_ns, prev.T_world_body, prev.v_world_mps, prev.accel_bias_mps2, prev.gyro_bias_radps,
                        vel_sigma_mps=cfg.restart_vel_sigma_mps, rot_sigma_rad=cfg.restart_rot_sigma_rad,
                        accel_bias_sigma_mps2=cfg.restart_accel_bias_sigma_mps2,
                        gyro_bias_sigma_radps=cfg.restart_gyro_bias_sigma_radps)
        self._restarting = True
        try:
            return self.add_keyframe(t_ns, ids, norm, stationary, no_translation)
        finally:
            self._restarting = False

    # --- internals -----------------------------------------------------------------------------------------------
    def _add_projection(self, graph: gtsam.NonlinearFactorGraph, k: int, tid: int, n: np.ndarray) -> None:
        graph.add(gtsam.GenericProjectionFactorCal3_S2(
            np.asarray(n, float) * self.focal_px, self.pixel_noise, X(k), L(tid), self.cal, False, False,
            self.body_P_cam))

    def _near(self, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """Two body poses within ``pnp_max_shift_m`` and ``pnp_max_rotation_deg`` of each other."""
        cfg = self.config
        cos = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0
        return bool(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) <= cfg.pnp_max_shift_m
                    and np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) <= cfg.pnp_max_rotation_deg)

    def _pnp_guess(self, ids: np.ndarray, norm: np.ndarray, prev: KeyframeState,
                   dt_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(T_world_body (4, 4), v_world_mps (3,)) from RANSAC PnP on the landmarks this frame observes (ids (N,),
        normalised coordinates (N, 2)), the velocity as the mean over ``dt_s`` since ``prev``; None when fewer
        than ``imu_gap_pnp_min_inliers`` agree."""
        import cv2

        cfg = self.config
        pairs = [(self._landmarks[t], n) for t, n in zip(ids.tolist(), norm, strict=True) if t in self._landmarks]
        if len(pairs) < max(cfg.imu_gap_pnp_min_inliers, 6):
            return None
        p_world = np.array([p for p, _ in pairs], np.float64)
        uv = np.array([n for _, n in pairs], np.float64)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            p_world, uv, np.eye(3), None, reprojectionError=cfg.imu_gap_pnp_threshold_px / self.focal_px,
            iterationsCount=200, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < cfg.imu_gap_pnp_min_inliers:
            return None
        idx = inliers[:, 0]
        ok, rvec, tvec = cv2.solvePnP(p_world[idx], uv[idx], np.eye(3), None, rvec, tvec, True,
                                      cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return None
        R_cam_world = cv2.Rodrigues(rvec)[0]
        T_world_cam = np.eye(4)
        T_world_cam[:3, :3] = R_cam_world.T
        T_world_cam[:3, 3] = -R_cam_world.T @ tvec.ravel()
        T_world_body = T_world_cam @ np.linalg.inv(self.T_body_cam)
        v = (T_world_body[:3, 3] - prev.T_world_body[:3, 3]) / max(dt_s, 1e-3)
        self.counts["pnp_solved"] = self.counts.get("pnp_solved", 0) + 1
        return T_world_body, v

    def _gate_many(self, p_world: np.ndarray, T_world_cam: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(M,) bool: landmarks (M, 3) in front of the camera whose projection lies within ``gate_px`` of their
        observations (M, 2, normalised)."""
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        pc = (np.asarray(p_world, float).reshape(-1, 3) - t) @ R
        front = pc[:, 2] >= self.config.min_depth_m
        err = np.full(len(pc), np.inf)
        err[front] = np.linalg.norm(pc[front, :2] / pc[front, 2:3] - np.asarray(n, float).reshape(-1, 2)[front],
                                    axis=1) * self.focal_px
        return front & (err < self.config.gate_px)

    def _try_triangulate(self, obs: list[tuple[int, np.ndarray]]) -> np.ndarray | None:
        cfg = self.config
        Ts = [self._kf_pose[ki] for ki, _ in obs]
        ns = [n for _, n in obs]
        # Parallax between the extreme rays (world frame).
        r0 = Ts[0][:3, :3] @ np.array([ns[0][0], ns[0][1], 1.0])
        r1 = Ts[-1][:3, :3] @ np.array([ns[-1][0], ns[-1][1], 1.0])
        cosang = r0 @ r1 / (np.linalg.norm(r0) * np.linalg.norm(r1))
        if np.degrees(np.arccos(np.clip(cosang, -1, 1))) < cfg.min_parallax_deg:
            return None
        p = _triangulate(Ts, ns)
        if not np.all(np.isfinite(p)):
            return None
        T = np.array(Ts)  # every observation at once: in front, within range, within the reprojection bound
        pc = np.einsum("kji,kj->ki", T[:, :3, :3], p - T[:, :3, 3])
        if not np.all((pc[:, 2] >= cfg.min_depth_m) & (pc[:, 2] <= cfg.max_depth_m)):
            return None
        if np.any(np.linalg.norm(pc[:, :2] / pc[:, 2:3] - np.array(ns), axis=1) * self.focal_px
                  > cfg.max_triangulation_error_px):
            return None
        return p

    def _place_low_parallax(self, obs: list[tuple[int, np.ndarray]]) -> np.ndarray | None:
        """While vision starves (the previous keyframe observed fewer than ``low_parallax_below_observed``
        landmarks), a track whose rays are too parallel to triangulate (rotation in place): the point on its newest
        ray at the window's median landmark depth, which its own observations must agree with.
        With the depth prior (``low_parallax_depth_prior_rel``) such landmarks still pin the rotation and any
        translation across the rays, so a camera that only turns keeps a visual constraint."""
        cfg = self.config
        starving = self._last is not None and self._last.landmarks_observed < cfg.low_parallax_below_observed
        if cfg.low_parallax_depth_prior_rel <= 0 or not starving or len(obs) < cfg.low_parallax_min_observations \
                or self._median_depth_m is None:
            return None
        T = self._kf_pose[obs[-1][0]]
        n = obs[-1][1]
        p = T[:3, 3] + T[:3, :3] @ np.array([n[0], n[1], 1.0]) * self._median_depth_m
        for ki, ni in obs:
            Ti = self._kf_pose[ki]
            pc = Ti[:3, :3].T @ (p - Ti[:3, 3])
            if pc[2] < cfg.min_depth_m or np.linalg.norm(pc[:2] / pc[2] - ni) * self.focal_px > \
                    cfg.max_triangulation_error_px:
                return None
        return p

    def _read_back(self, est: gtsam.Values, k: int, t_ns: int, observed: int,
                   no_motion_seen: bool = False) -> KeyframeState | None:
        cfg = self.config
        pose = est.atPose3(X(k))
        vel = est.atVector(V(k))
        bias = est.atConstantBias(B(k))
        T = pose.matrix()
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(vel))):
            self._fail("non-finite estimate")
            return None
        if np.linalg.norm(vel) > cfg.max_speed_mps:
            self._fail(f"divergence: speed {np.linalg.norm(vel):.1f} m/s")
            return None
        # Refresh the window's poses and landmarks; forget what the smoother marginalised.
        self._kf = [(i, t) for i, t in self._kf if est.exists(X(i))]
        self._kf_pose = {i: est.atPose3(X(i)).matrix() @ self.T_body_cam for i, _ in self._kf}
        self._landmarks = {tid: est.atPoint3(L(tid)) for tid in self._landmarks if est.exists(L(tid))}
        if len(self._landmarks) >= 10:  # the depth a low-parallax landmark is placed at (kept when none are left)
            T_cw = np.linalg.inv(self._kf_pose[k])
            z = np.array(list(self._landmarks.values())) @ T_cw[:3, :3].T + T_cw[:3, 3]
            z = z[:, 2][z[:, 2] > cfg.min_depth_m]
            if len(z) >= 10:
                self._median_depth_m = float(np.median(z))
        if observed > 0 or no_motion_seen:
            self._last_vision_t_ns = t_ns
            self._had_landmarks = self._had_landmarks or observed > 0
        elif self._had_landmarks and self._last_vision_t_ns is not None and \
                (t_ns - self._last_vision_t_ns) * 1e-9 > cfg.max_vision_gap_s:
            self._fail(f"no landmark observed for {(t_ns - self._last_vision_t_ns) * 1e-9:.1f} s")
            return None
        held = self._integrator.last_sample  # the reading in force at t_ns
        self._integrator = ImuIntegrator(self.params, bias, t_ns, held, cfg.imu.max_dt_s)
        self.propagator.reset(gtsam.NavState(pose, vel), bias, t_ns, held)
        self._last = KeyframeState(t_ns, k, T, np.asarray(vel), bias.accelerometer(), bias.gyroscope(), observed,
                                   len(self._landmarks))
        self.counts["keyframes"] += 1
        self.status = Status.TRACKING
        self.reason = "tracking" if observed else "IMU only (no landmark observed)"
        return self._last

    def _fail(self, reason: str) -> None:
        log.warning("VIO lost: %s", reason)
        self._clear()
        self.status = Status.LOST
        self.reason = reason

    @property
    def last_state(self) -> KeyframeState | None:
        return self._last

    @property
    def median_depth_m(self) -> float | None:
        """Median depth of the window's landmarks in the newest keyframe [m] (None before there were enough)."""
        return self._median_depth_m

    def marginal_covariances(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Marginal covariances of keyframe ``index`` from the smoother: pose (6, 6) in GTSAM's tangent (rotation then
        translation, body frame), velocity (3, 3) world, bias (6, 6) [accel, gyro]. None with the batch smoother (no
        marginals). Raises RuntimeError/IndexError/ValueError where GTSAM cannot give one (a key no longer in the
        window, an indeterminate system). Costs tens of ms (a Bayes-tree shortcut): keep it off the hot path."""
        sm = self._smoother
        if sm is None or not isinstance(sm, gtsam.IncrementalFixedLagSmoother):
            return None
        isam = sm.getISAM2()
        keys = gtsam.KeyVector()
        for key in (X(index), V(index), B(index)):
            keys.append(key)
        joint = isam.jointMarginalCovariance(keys)  # one Bayes-tree query for the three
        return (np.asarray(joint.at(X(index), X(index))), np.asarray(joint.at(V(index), V(index))),
                np.asarray(joint.at(B(index), B(index))))

    def landmark_positions(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mask (N,) bool, positions (M, 3)) of the given track ids that are landmarks in the window (world)."""
        ids = np.asarray(ids, np.int64).ravel()
        mask = np.array([int(t) in self._landmarks for t in ids], bool)
        pts = np.array([self._landmarks[int(t)] for t in ids[mask]]).reshape(-1, 3)
        return mask, pts

    def window_estimate(self) -> WindowEstimate:
        """The window's keyframe poses and landmarks as the last optimisation left them."""
        T_cam_body = np.linalg.inv(self.T_body_cam)
        t = np.array([t for i, t in self._kf if i in self._kf_pose], np.int64)
        T = np.array([self._kf_pose[i] @ T_cam_body for i, _ in self._kf if i in self._kf_pose]).reshape(-1, 4, 4)
        ids = np.array(sorted(self._landmarks), np.int64)
        pts = np.array([self._landmarks[int(i)] for i in ids], float).reshape(-1, 3)
        return WindowEstimate(t, T, ids, pts)

    @property
    def landmarks_world(self) -> np.ndarray:
        """(M, 3) landmark positions in the window."""
        return np.array(list(self._landmarks.values())).reshape(-1, 3)
