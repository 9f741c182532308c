"""Baselines the VIO is compared with: IMU-only dead reckoning from the VIO's initial state, and vision-only
monocular VO on the same front-end (essential-matrix bootstrap, PnP tracking, keyframe triangulation; up to scale).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

from genie4d_core.geometry.so3 import T_inverse, matrix_to_quat_xyzw
from genie4d_core.slam.frontend import FeatureTracker, FrontendConfig
from genie4d_core.slam.imu import ImuConfig, ImuIntegrator, make_preintegration_params
from genie4d_core.types import CameraModel, ImageFrame, ImuNoise, ImuSample, PoseSample


def _pose_sample(t_ns: int, T: np.ndarray) -> PoseSample:
    return PoseSample(int(t_ns), T[:3, 3].copy(), matrix_to_quat_xyzw(T[:3, :3]), "world", "body")


def imu_dead_reckoning(imu: Sequence[ImuSample], t0_ns: int, T_world_body: np.ndarray, v_world_mps: np.ndarray,
                       accel_bias_mps2: np.ndarray, gyro_bias_radps: np.ndarray, out_t_ns: Sequence[int],
                       noise: ImuNoise | None = None, config: ImuConfig | None = None) -> list[PoseSample]:
    """Integrate the IMU alone from a state at ``t0_ns`` and report T_world_body at each stamp of ``out_t_ns``."""
    cfg = config or ImuConfig()
    params = make_preintegration_params(noise or ImuNoise(), cfg)
    bias = gtsam.imuBias.ConstantBias(np.asarray(accel_bias_mps2, float), np.asarray(gyro_bias_radps, float))
    nav0 = gtsam.NavState(gtsam.Pose3(np.asarray(T_world_body, float)), np.asarray(v_world_mps, float))
    held = None
    for s in imu:
        if s.t_ns > t0_ns:
            break
        held = s
    integ = ImuIntegrator(params, bias, t0_ns, held, cfg.max_dt_s)
    out: list[PoseSample] = []
    i = 0
    samples = [s for s in imu if s.t_ns > t0_ns]
    for t in sorted(int(x) for x in out_t_ns if x >= t0_ns):
        while i < len(samples) and samples[i].t_ns <= t:
            integ.add(samples[i])
            i += 1
        integ.integrate_until(t)
        out.append(_pose_sample(t, integ.pim.predict(nav0, bias).pose().matrix()))
    return out


@dataclass(frozen=True)
class MonoVoConfig:
    """Vision-only monocular VO settings."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    """Same front-end as the VIO (no gyro prediction)."""
    init_min_parallax_px: float = 20.0
    """Median parallax needed to bootstrap the map [px]."""
    min_pnp_inliers: int = 12
    """Fewer PnP inliers mean lost (re-bootstrap; the new segment has its own scale)."""
    reprojection_px: float = 2.0
    """RANSAC threshold for E and PnP [px]."""
    min_triangulation_deg: float = 1.0
    """Smallest ray angle for a new map point [deg]."""


class MonoVo:
    """Monocular VO: ``add_image(frame) -> T_world_body | None`` (world = first camera's frame, arbitrary scale)."""

    def __init__(self, camera: CameraModel, config: MonoVoConfig | None = None) -> None:
        self.camera = camera
        self.config = config or MonoVoConfig()
        self.tracker = FeatureTracker(camera, self.config.frontend)
        self.focal_px = 0.5 * (camera.fx + camera.fy)
        self.T_cam_body = T_inverse(np.asarray(camera.T_body_cam, float))
        self.points: dict[int, np.ndarray] = {}
        self.poses: list[PoseSample] = []
        self.segments = 0
        self._ref: tuple[np.ndarray, dict[int, np.ndarray], np.ndarray] | None = None  # (T_world_cam, id->norm)
        self._T_world_cam: np.ndarray | None = None
        self._offset = np.eye(4)  # chains segments: the new segment starts at the last pose

    def add_image(self, frame: ImageFrame) -> np.ndarray | None:
        feats = self.tracker.track(frame.t_ns, frame.image)
        obs = dict(zip(feats.ids.tolist(), feats.norm, strict=True))
        thr = self.config.reprojection_px / self.focal_px
        if self._T_world_cam is None:
            return self._bootstrap(frame.t_ns, obs, thr)
        common = [i for i in obs if i in self.points]
        T_wc = None
        if len(common) >= self.config.min_pnp_inliers:
            obj = np.array([self.points[i] for i in common])
            img = np.array([obs[i] for i in common])
            rvec0, tvec0 = cv2.Rodrigues(self._T_world_cam[:3, :3].T)[0], -self._T_world_cam[:3, :3].T @ \
                self._T_world_cam[:3, 3]
            ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.eye(3), None, rvec0.copy(), tvec0.reshape(3, 1),
                                                     useExtrinsicGuess=True, reprojectionError=thr,
                                                     iterationsCount=60)
            if ok and inl is not None and len(inl) >= self.config.min_pnp_inliers:
                R_cw = cv2.Rodrigues(rvec)[0]
                T_wc = np.eye(4)
                T_wc[:3, :3], T_wc[:3, 3] = R_cw.T, -R_cw.T @ tvec.ravel()
        if T_wc is None:  # lost: re-bootstrap from this frame, continuing from the last pose
            self.segments += 1
            self._offset = self._T_world_cam @ np.eye(4)
            self._T_world_cam = None
            self.points = {}
            self._ref = None
            return self._bootstrap(frame.t_ns, obs, thr)
        self._T_world_cam = T_wc
        if feats.is_keyframe and self._ref is not None:
            self._triangulate_new(T_wc, obs)
            self._ref = (T_wc, obs, np.zeros(0))
        return self._emit(frame.t_ns, T_wc)

    def _emit(self, t_ns: int, T_wc: np.ndarray) -> np.ndarray:
        T_wb = self._offset @ T_wc @ self.T_cam_body
        self.poses.append(_pose_sample(t_ns, T_wb))
        return T_wb

    def _bootstrap(self, t_ns: int, obs: dict[int, np.ndarray], thr: float) -> np.ndarray | None:
        if self._ref is None:
            self._ref = (np.eye(4), obs, np.zeros(0))
            return None
        _, ref_obs, _ = self._ref
        common = [i for i in obs if i in ref_obs]
        if len(common) < 30:
            self._ref = (np.eye(4), obs, np.zeros(0))
            return None
        a = np.array([ref_obs[i] for i in common])
        b = np.array([obs[i] for i in common])
        if np.median(np.linalg.norm(a - b, axis=1)) * self.focal_px < self.config.init_min_parallax_px:
            return None
        E, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
        if E is None or E.shape != (3, 3):
            return None
        _, R, t, mask = cv2.recoverPose(E, a, b, np.eye(3), mask=mask)
        T_c1_c0 = np.eye(4)
        T_c1_c0[:3, :3], T_c1_c0[:3, 3] = R, t.ravel()
        T_wc1 = T_inverse(T_c1_c0)  # world = reference camera, baseline 1
        self.points = {}
        self._T_world_cam = T_wc1
        self._ref = (np.eye(4), ref_obs, np.zeros(0))
        self._triangulate_new(T_wc1, obs)
        self._ref = (T_wc1, obs, np.zeros(0))
        return self._emit(t_ns, T_wc1)

    def _triangulate_new(self, T_wc: np.ndarray, obs: dict[int, np.ndarray]) -> None:
        assert self._ref is not None
        T_wr, ref_obs, _ = self._ref
        new = [i for i in obs if i in ref_obs and i not in self.points]
        if not new:
            return
        P0 = T_inverse(T_wr)[:3]
        P1 = T_inverse(T_wc)[:3]
        a = np.array([ref_obs[i] for i in new]).T
        b = np.array([obs[i] for i in new]).T
        Xh = cv2.triangulatePoints(P0, P1, a, b)
        X = (Xh[:3] / Xh[3]).T
        r0 = X - T_wr[:3, 3]
        r1 = X - T_wc[:3, 3]
        cosang = np.sum(r0 * r1, axis=1) / (np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1) + 1e-12)
        d0 = (X - T_wr[:3, 3]) @ T_wr[:3, 2]
        d1 = (X - T_wc[:3, 3]) @ T_wc[:3, 2]
        ok = (d0 > 0) & (d1 > 0) & (np.degrees(np.arccos(np.clip(cosang, -1, 1))) > self.config.min_triangulation_deg)
        for i, x, g in zip(new, X, ok, strict=True):
            if g:
                self.points[i] = x
