"""The VIO stage object: :class:`VioPipeline` chains input validation, the KLT front-end (or external tracks),
initialisation (static or moving start), the fixed-lag smoother and IMU-rate prediction.

Robustness policy: non-finite or out-of-order IMU samples and out-of-order images are dropped and counted; an IMU gap
is bridged by holding the last reading (preintegration covariance grows); a visual gap (no landmark observed) up to
``EstimatorConfig.max_vision_gap_s`` is bridged by the IMU; a failed solve restarts the smoother at the last good
state within the same segment. A camera gap longer than ``max_camera_gap_s``, a divergence, a second failed solve
on the same keyframe or a longer visual gap ends the segment: the pipeline re-initialises and starts a new segment
anchored at the last good pose (position and yaw), so the published trajectory continues.
"""
from __future__ import annotations

import logging
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genie4d_core.geometry import so3_batch
from genie4d_core.geometry.so3 import make_T, matrix_to_quat_xyzw, quat_xyzw_to_wxyz, so3_exp
from genie4d_core.slam.estimator import EstimatorConfig, SlidingWindowEstimator, Status, WindowEstimate
from genie4d_core.slam.frontend import FeatureTracker, FrameFeatures, FrontendConfig, KeyframeSelector
from genie4d_core.slam.imu import StaticInitConfig, is_still, static_initialise
from genie4d_core.slam.initialization import SFM_FAILED, MovingInit, MovingInitConfig, align_visual_inertial
from genie4d_core.types import CameraModel, GroundTruthState, ImageFrame, ImuNoise, ImuSample, PoseSample

log = logging.getLogger("genie4d.slam")


@dataclass(frozen=True)
class VioConfig:
    """Whole-pipeline settings."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    """Feature tracking and keyframe selection."""
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    """Fixed-lag smoother."""
    static_init: StaticInitConfig = field(default_factory=StaticInitConfig)
    """Still-window detection for a static start."""
    moving_init: MovingInitConfig = field(default_factory=MovingInitConfig)
    """Visual-inertial alignment for a moving start."""
    init_mode: str = "auto"
    """``static`` (wait for a still window), ``moving`` (always visual-inertial alignment) or ``auto``
    (static when the IMU is still at the first frames, else moving)."""
    camera_sensor: str = "cam0"
    """Sensor name of the images to use; other ImageFrames (depth, labels...) are ignored."""
    max_camera_gap_s: float = 4.0
    """A pause between images up to this is bridged by the IMU (the tracks start again after it; the off time does
    not count toward the estimator's ``max_vision_gap_s``); a longer one ends the segment [s]."""
    use_gyro_prediction: bool = True
    """Seed KLT with the gyro-integrated rotation and compensate the keyframe parallax."""
    imu_buffer_s: float = 8.0
    """IMU history kept for initialisation [s]; it must cover the longest moving-start window."""
    zupt_max_parallax_px: float = 0.7
    """A keyframe whose rotation-compensated parallax to the previous keyframe is below this did not translate
    (zero-velocity update; with a still IMU in between also no rotation) [px]; 0 disables zero-velocity updates."""
    zupt_max_speed_mps: float = 0.15
    """... and only when the estimated speed is below this [m/s]: a zero-velocity update corrects drift at rest, it
    must not stop a camera the IMU and the landmarks see moving."""
    zupt_max_translation_m: float = 0.01
    """... and only when that parallax at the window's median landmark depth bounds the translation below this [m]
    (0.5 px on a façade 40 m away is 4 cm of motion, not rest)."""

    def __post_init__(self) -> None:
        window_s = self.moving_init.max_window_s + self.frontend.keyframe_max_interval_s
        if self.imu_buffer_s < window_s:
            raise ValueError(f"imu_buffer_s {self.imu_buffer_s} s is shorter than the longest moving-start window "
                             f"(max_window_s {self.moving_init.max_window_s} s + one frame interval)")


@dataclass(frozen=True)
class VioOutput:
    """Per-frame result. Pose fields are None unless ``status`` is TRACKING (no metric pose before scale is known)."""

    t_ns: int
    status: Status
    reason: str
    is_keyframe: bool
    segment: int
    T_world_body: np.ndarray | None = None  # (4, 4)
    v_world_mps: np.ndarray | None = None  # (3,)
    accel_bias_mps2: np.ndarray | None = None  # (3,)
    gyro_bias_radps: np.ndarray | None = None  # (3,)
    covariance: np.ndarray | None = None  # (6, 6) pose covariance when computed (not by default)
    num_tracks: int = 0
    num_landmarks: int = 0


class VioPipeline:
    """Metric monocular visual-inertial odometry. Feed ``add_imu`` and ``add_image`` (or ``add_tracks``) in time
    order."""

    def __init__(self, camera: CameraModel, imu_noise: ImuNoise | None = None, config: VioConfig | None = None,
                 max_outputs: int | None = None) -> None:
        """``max_outputs``: keep only the newest outputs in ``outputs`` (a long-running node keeps its trajectory
        compactly itself); None keeps every output (offline evaluation)."""
        self.camera = camera
        self.max_outputs = max_outputs
        self.imu_noise = imu_noise or ImuNoise()
        self.config = config or VioConfig()
        self.focal_px = 0.5 * (camera.fx + camera.fy)
        self.R_body_cam = np.asarray(camera.T_body_cam)[:3, :3]
        self.estimator = SlidingWindowEstimator(camera.T_body_cam, self.focal_px, self.imu_noise, self.config.estimator)
        self.tracker = FeatureTracker(camera, self.config.frontend)
        self.keyframes = KeyframeSelector(self.config.frontend, self.focal_px)  # for external tracks
        self.counts: Counter = Counter()
        self.segment_log: list[dict] = []
        self.outputs: list[VioOutput] | deque[VioOutput] = []
        self.reset()

    def reset(self) -> None:
        self.estimator.reset()
        self.tracker.reset()
        self.keyframes.reset()
        self._imu: deque[ImuSample] = deque()
        self._last_imu_ns: int | None = None
        self._last_image_ns: int | None = None
        self._frame_interval_ns: float | None = None  # the camera's usual interval (a running average)
        self._last_frame_imu_ns: int | None = None
        self._init_frames: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._segment = 0
        self._anchor: tuple[np.ndarray, float] | None = None  # last good (position, yaw) for the next segment
        self._first_frame = True
        self.last_features: FrameFeatures | None = None
        """The tracks of the last image (pixels and ids), for stages that use the keyframes' landmarks."""
        self.counts.clear()
        self.segment_log = []
        self.outputs = deque(maxlen=self.max_outputs) if self.max_outputs else []

    # --- IMU -----------------------------------------------------------------------------------------------------
    def add_imu(self, sample: ImuSample) -> None:
        if not (np.all(np.isfinite(sample.gyro_radps)) and np.all(np.isfinite(sample.accel_mps2))):
            self.counts["imu_non_finite"] += 1
            return
        if self._last_imu_ns is not None and sample.t_ns <= self._last_imu_ns:
            self.counts["imu_out_of_order"] += 1
            return
        if self._last_imu_ns is not None and (sample.t_ns - self._last_imu_ns) * 1e-9 > 0.1:
            self.counts["imu_gaps"] += 1
        self._last_imu_ns = sample.t_ns
        self._imu.append(sample)
        while self._imu and (sample.t_ns - self._imu[0].t_ns) * 1e-9 > self.config.imu_buffer_s:
            self._imu.popleft()
        self.estimator.add_imu(sample)
        self.counts["imu"] += 1

    def predict(self, t_ns: int | None = None) -> np.ndarray | None:
        """IMU-rate T_world_body (4x4) at ``t_ns`` (default: last IMU stamp), None unless tracking."""
        if self.estimator.status != Status.TRACKING:
            return None
        nav = self.estimator.predict(t_ns)
        return None if nav is None else nav.pose().matrix()

    # --- images / tracks -----------------------------------------------------------------------------------------
    def add_image(self, frame: ImageFrame) -> VioOutput | None:
        """Process one camera image; None for frames of other sensors or dropped frames."""
        if frame.sensor != self.config.camera_sensor:
            return None
        if not self._accept_frame(frame.t_ns):
            return None
        R_prev_cur_cam = self._gyro_rotation(frame.t_ns) if self.config.use_gyro_prediction else None
        feats = self.tracker.track(frame.t_ns, frame.image, R_prev_cur_cam)
        self.last_features = feats
        return self._process(frame.t_ns, feats.ids, feats.norm, feats.is_keyframe, feats.parallax_px)

    def add_tracks(self, t_ns: int, ids: np.ndarray, norm: np.ndarray) -> VioOutput | None:
        """Process external feature tracks of one frame: ids (N,), undistorted normalised coordinates (N, 2)."""
        if not self._accept_frame(t_ns):
            return None
        ids = np.asarray(ids, np.int64)
        norm = np.asarray(norm, float).reshape(-1, 2)
        ok = np.all(np.isfinite(norm), axis=1)
        ids, norm = ids[ok], norm[ok]
        if self.config.use_gyro_prediction:
            R = self._gyro_rotation(t_ns)
            if R is not None:
                self.keyframes.add_rotation(R)
        is_kf, parallax_px = self.keyframes.decide(t_ns, ids, norm)
        return self._process(t_ns, ids, norm, is_kf, parallax_px)

    def _accept_frame(self, t_ns: int) -> bool:
        if self._last_image_ns is not None and t_ns <= self._last_image_ns:
            self.counts["image_out_of_order"] += 1
            return False
        if self._last_image_ns is not None:
            dt_ns = t_ns - self._last_image_ns
            if dt_ns * 1e-9 > self.config.max_camera_gap_s:
                self.counts["camera_gaps"] += 1
                self._end_segment(f"camera gap of {dt_ns * 1e-9:.2f} s")
            elif self._frame_interval_ns is not None and dt_ns > 3.0 * self._frame_interval_ns:
                # Images stopped and came back: the IMU bridged it, and the camera's off time is not a starving
                # tracker (the estimator's max_vision_gap_s counts the time images came without landmarks).
                self.counts["camera_gaps_bridged"] += 1
                self.estimator.exclude_from_vision_gap(int(dt_ns - self._frame_interval_ns))
                log.warning("camera pause of %.2f s: bridged by the IMU (the tracks start again)", dt_ns * 1e-9)
            else:
                self._frame_interval_ns = float(dt_ns) if self._frame_interval_ns is None else \
                    0.9 * self._frame_interval_ns + 0.1 * dt_ns
        self._last_image_ns = t_ns
        self.counts["frames"] += 1
        return True

    def _gyro_rotation(self, t_ns: int) -> np.ndarray | None:
        """R_prev_cur_cam from the gyro between the previous frame and ``t_ns`` (bias-corrected when known)."""
        t0 = self._last_frame_imu_ns
        self._last_frame_imu_ns = t_ns
        if t0 is None or not self._imu:
            return None
        st = self.estimator.last_state
        bg = st.gyro_bias_radps if st is not None else np.zeros(3)
        prev_t = t0
        held = None
        recent = []  # the samples after t0 and the one in force at t0, from the newest end (~10 between frames)
        for s in reversed(self._imu):
            recent.append(s)
            if s.t_ns <= t0:
                break
        steps = []  # the held reading's rotation vector over each interval, in time order
        for s in reversed(recent):
            if s.t_ns <= t0:
                held = s
                continue
            if held is not None:
                steps.append((held.gyro_radps - bg) * (min(s.t_ns, t_ns) - prev_t) * 1e-9)
            prev_t = min(s.t_ns, t_ns)
            held = s
            if s.t_ns >= t_ns:
                break
        R = np.eye(3)
        for dR in so3_batch.exp(np.array(steps).reshape(-1, 3)):  # one batched exponential per frame
            R = R @ dR
        return self.R_body_cam.T @ R @ self.R_body_cam

    def _no_motion(self, t_ns: int, parallax_px: float) -> tuple[bool, bool]:
        """(stationary, no_translation) of a keyframe: no rotation-compensated parallax to the previous keyframe
        (measured on enough tracks) means no translation; with a still IMU too, no motion at all."""
        cfg = self.config
        st = self.estimator.last_state
        if cfg.zupt_max_parallax_px <= 0 or st is None or not parallax_px < cfg.zupt_max_parallax_px:
            return False, False
        if np.linalg.norm(st.v_world_mps) > cfg.zupt_max_speed_mps:
            return False, False  # the estimate moves: little parallax is a far scene, not rest
        depth = self.estimator.median_depth_m
        if depth is not None and parallax_px / self.focal_px * depth > cfg.zupt_max_translation_m:
            return False, False  # a far scene shows little parallax for a real translation
        window = [s for s in self._imu if st.t_ns <= s.t_ns <= t_ns]
        still = is_still(window, cfg.static_init, cfg.estimator.imu.gravity_mps2)
        return still, not still

    def _process(self, t_ns: int, ids: np.ndarray, norm: np.ndarray, is_kf: bool, parallax_px: float) -> VioOutput:
        est = self.estimator
        if not est.initialised:
            out = self._try_initialise(t_ns, ids, norm, is_kf)
        elif is_kf:
            st = est.add_keyframe(t_ns, ids, norm, *self._no_motion(t_ns, parallax_px))
            if st is None:
                self._end_segment(est.reason)
                out = self._output(t_ns, is_kf, len(ids))
            else:
                out = self._output(t_ns, True, len(ids))
        else:
            out = self._output(t_ns, False, len(ids))
        self.outputs.append(out)
        if out.status == Status.TRACKING:
            self.counts["tracked_frames"] += 1
        return out

    def _output(self, t_ns: int, is_kf: bool, n_tracks: int) -> VioOutput:
        est = self.estimator
        if est.status != Status.TRACKING:
            return VioOutput(t_ns, est.status, est.reason, is_kf, self._segment, num_tracks=n_tracks)
        st = est.last_state
        assert st is not None
        if st.t_ns == t_ns:
            T, v = st.T_world_body, st.v_world_mps
        else:
            nav = est.predict(t_ns)
            T, v = nav.pose().matrix(), np.asarray(nav.velocity())
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(v))):
            self._end_segment("non-finite prediction")
            return VioOutput(t_ns, est.status, est.reason, is_kf, self._segment, num_tracks=n_tracks)
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        self._anchor = (T[:3, 3].copy(), yaw)
        return VioOutput(t_ns, Status.TRACKING, est.reason, is_kf, self._segment, T.copy(), np.asarray(v).copy(),
                         st.accel_bias_mps2.copy(), st.gyro_bias_radps.copy(), None, n_tracks,
                         st.landmarks_in_window)

    def keyframe_landmarks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The last image's tracks that are landmarks now: (pixels (M, 2) in that image, positions (M, 3) in the
        world/odom frame, track ids (M,)). Call right after ``add_image`` returned a keyframe."""
        f = self.last_features
        if f is None or not self.estimator.initialised:
            return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64)
        mask, pts = self.estimator.landmark_positions(f.ids)
        return f.px[mask], pts, np.asarray(f.ids, np.int64)[mask]

    def window_estimate(self) -> WindowEstimate | None:
        """The smoother's window (keyframe poses, landmarks) after the last keyframe; None before initialisation."""
        return self.estimator.window_estimate() if self.estimator.initialised else None

    # --- initialisation and segments -----------------------------------------------------------------------------
    def _anchored(self, T_world_body: np.ndarray) -> np.ndarray:
        """Move a freshly initialised pose (origin, arbitrary yaw) onto the previous segment's last pose."""
        if self._anchor is None:
            return T_world_body
        p, yaw = self._anchor
        yaw0 = float(np.arctan2(T_world_body[1, 0], T_world_body[0, 0]))
        Rz = so3_exp(np.array([0.0, 0.0, yaw - yaw0]))
        return make_T(Rz @ T_world_body[:3, :3], p + Rz @ T_world_body[:3, 3])

    def _try_initialise(self, t_ns: int, ids: np.ndarray, norm: np.ndarray, is_kf: bool) -> VioOutput:
        cfg = self.config
        est = self.estimator
        mode = cfg.init_mode
        samples = [s for s in self._imu if s.t_ns <= t_ns]
        if mode in ("static", "auto"):
            si = static_initialise(samples, cfg.static_init, cfg.estimator.imu.gravity_mps2)
            if si is not None:
                T = self._anchored(make_T(si.R_world_body, np.zeros(3)))
                est.initialise(t_ns, T, np.zeros(3), np.zeros(3), si.gyro_bias_radps)
                self._start_segment(t_ns, "static")
                self._reset_keyframe_reference(t_ns, ids, norm)
                return self._output(t_ns, True, len(ids))
        if mode in ("moving", "auto") and self._take_init_frame(t_ns):
            mi = cfg.moving_init
            self._init_frames.append((t_ns, ids, norm))
            span_s = (t_ns - self._init_frames[0][0]) * 1e-9
            if len(self._init_frames) >= mi.n_keyframes and span_s >= mi.min_window_s:
                res, reason = align_visual_inertial(self._init_frames, samples, self.camera.T_body_cam,
                                                    self.focal_px, mi, cfg.estimator.imu.gravity_mps2)
                if res is not None and self._start_from_window(res):
                    self._start_segment(t_ns, f"moving (scale {res.scale:.3f}, {len(res.t_ns)} frames, "
                                              f"{(res.t_ns[-1] - res.t_ns[0]) * 1e-9:.1f} s)")
                    self._reset_keyframe_reference(t_ns, ids, norm)
                    return self._output(t_ns, True, len(ids))
                self.counts["init_attempts_failed"] += 1
                est.reason = f"initialising: {reason}"
                if reason.startswith(SFM_FAILED):  # no SfM from the first frame: slide by one
                    self._init_frames.pop(0)
                else:  # retry with more frames: the window grows to max_window_s, then slides
                    while (t_ns - self._init_frames[0][0]) * 1e-9 > mi.max_window_s:
                        self._init_frames.pop(0)
        return VioOutput(t_ns, Status.INITIALISING if est.status != Status.LOST else Status.LOST,
                         est.reason, is_kf, self._segment, num_tracks=len(ids))

    def _take_init_frame(self, t_ns: int) -> bool:
        """Frames for the moving-start window are taken at least min_window_s / (n_keyframes - 1) apart."""
        mi = self.config.moving_init
        if not self._init_frames:
            return True
        spacing_s = mi.min_window_s / max(mi.n_keyframes - 1, 1)
        return (t_ns - self._init_frames[-1][0]) * 1e-9 >= 0.999 * spacing_s

    def _start_from_window(self, res: MovingInit) -> bool:
        """Start the smoother at the window's first keyframe with the aligned state (loose velocity prior, so the
        smoother re-estimates scale; the alignment's accelerometer bias) and replay the window's keyframes through it
        (the estimator holds the IMU), each started at the alignment's pose and velocity: their landmarks are
        triangulated and gated against poses that agree with the images."""
        est = self.estimator
        Ts = self._anchored_window(res.T_world_body)
        R_fix = Ts[0][:3, :3] @ res.T_world_body[0][:3, :3].T  # yaw change of the anchoring
        frames = self._init_frames
        est.initialise(frames[0][0], Ts[0], R_fix @ res.v_world_mps[0], res.accel_bias_mps2, res.gyro_bias_radps,
                       vel_sigma_mps=0.3, rot_sigma_rad=0.02, gyro_bias_sigma_radps=0.005)
        for i, (t_k, ids_k, norm_k) in enumerate(frames[1:], start=1):
            if est.add_keyframe(t_k, ids_k, norm_k, guess=(Ts[i], R_fix @ res.v_world_mps[i])) is None:
                self.counts["init_window_failed"] += 1
                est.reset()
                return False
        return True

    def _anchored_window(self, Ts: np.ndarray) -> np.ndarray:
        if self._anchor is None:
            return Ts
        # The whole window moves rigidly so that its last pose lands where the previous segment ended.
        last = Ts[-1]
        A = self._anchored(last) @ np.linalg.inv(last)
        return np.array([A @ T for T in Ts])

    def _reset_keyframe_reference(self, t_ns: int, ids: np.ndarray, norm: np.ndarray) -> None:
        self.keyframes.reset()
        self.keyframes.decide(t_ns, ids, norm)

    def _start_segment(self, t_ns: int, how: str) -> None:
        self._init_frames = []
        self.segment_log.append({"segment": self._segment, "start_t_ns": t_ns, "init": how})
        log.info("VIO segment %d initialised at %.3f s (%s)", self._segment, t_ns * 1e-9, how)

    def _end_segment(self, reason: str) -> None:
        if not self.estimator.initialised and self.estimator.status != Status.LOST:
            self._init_frames = []
            return
        self.counts["lost_segments"] += 1
        if self.segment_log:
            self.segment_log[-1].update(end_reason=reason, frames=self.counts["frames"])
        log.warning("VIO segment %d ended: %s; re-initialising", self._segment, reason)
        self.estimator.reset()
        self.estimator.status = Status.LOST
        self.estimator.reason = f"lost: {reason}; re-initialising"
        self.tracker.reset()
        self.keyframes.reset()
        self._init_frames = []
        self._segment += 1

    # --- results -------------------------------------------------------------------------------------------------
    @property
    def status(self) -> Status:
        return self.estimator.status

    def report(self) -> dict:
        """Counts and segments for logs and benchmarks."""
        return {"counts": dict(self.counts), "estimator": dict(self.estimator.counts),
                "segments": list(self.segment_log), "frontend": dict(self.tracker.stats)}


class TrajectoryLog:
    """A compact, growing record of poses (64 bytes each: t_ns + position + quaternion), for long-running nodes
    that must write the whole trajectory at the end without keeping every :class:`VioOutput`."""

    BLOCK = 4096

    def __init__(self, parent_frame: str = "world", child_frame: str = "body") -> None:
        self.parent_frame, self.child_frame = parent_frame, child_frame
        self.clear()

    def clear(self) -> None:
        self._blocks: list[np.ndarray] = []  # each (BLOCK, 8): t_ns (as float64 bits), x y z, qx qy qz qw
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, t_ns: int, T_parent_child: np.ndarray) -> None:
        """Record the pose ``T_parent_child`` (4x4) at ``t_ns``."""
        i = self._n % self.BLOCK
        if i == 0:
            self._blocks.append(np.empty((self.BLOCK, 8)))
        row = self._blocks[-1][i]
        row[0] = np.array(int(t_ns), np.int64).view(np.float64)  # exact: the int64 bits, not a rounded float
        row[1:4] = T_parent_child[:3, 3]
        row[4:] = matrix_to_quat_xyzw(np.asarray(T_parent_child)[:3, :3])
        self._n += 1

    def pose_samples(self) -> list[PoseSample]:
        """Every recorded pose, oldest first."""
        if not self._n:
            return []
        rows = np.concatenate(self._blocks)[: self._n]
        stamps = rows[:, 0].copy().view(np.int64)
        return [PoseSample(int(t), r[1:4].copy(), r[4:].copy(), self.parent_frame, self.child_frame)
                for t, r in zip(stamps, rows, strict=True)]


def outputs_to_pose_samples(outputs: list[VioOutput], child_frame: str = "body") -> list[PoseSample]:
    """Tracked outputs as PoseSamples (T_world_body) for ``write_tum_trajectory``."""
    out = []
    for o in outputs:
        if o.T_world_body is None:
            continue
        out.append(PoseSample(o.t_ns, o.T_world_body[:3, 3].copy(), matrix_to_quat_xyzw(o.T_world_body[:3, :3]),
                              "world", child_frame))
    return out


def outputs_to_states(outputs: list[VioOutput]) -> list[GroundTruthState]:
    out = []
    for o in outputs:
        if o.T_world_body is None:
            continue
        q = quat_xyzw_to_wxyz(matrix_to_quat_xyzw(o.T_world_body[:3, :3]))
        out.append(GroundTruthState(o.t_ns, o.T_world_body[:3, 3].copy(), q, o.v_world_mps, o.gyro_bias_radps,
                                    o.accel_bias_mps2))
    return out


def write_trajectory(outputs: list[VioOutput], tum_path: str | Path | None = None,
                     euroc_csv_path: str | Path | None = None) -> None:
    """Write the tracked poses as a TUM trajectory and/or an EuRoC state CSV."""
    from genie4d_core.io.groundtruth import write_euroc_state_csv, write_tum_trajectory

    if tum_path is not None:
        write_tum_trajectory(tum_path, outputs_to_pose_samples(outputs))
    if euroc_csv_path is not None:
        write_euroc_state_csv(euroc_csv_path, outputs_to_states(outputs))


__all__ = ["VioConfig", "VioOutput", "VioPipeline", "outputs_to_pose_samples", "outputs_to_states", "write_trajectory"]
