"""Sparse visual front-end: Shi–Tomasi corners, pyramidal KLT with a forward–backward check, grid bucketing,
radtan undistortion to normalised coordinates, essential-matrix RANSAC, optional gyro-aided prediction, and the
keyframe decision (parallax and track survival).

Pixel coordinates ``px`` are (x right, y down) in the distorted image; ``norm`` are undistorted normalised image
coordinates (x/z, y/z) in the camera optical frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from genie4d_core.types import CameraModel


@dataclass(frozen=True)
class FrontendConfig:
    """Feature detection, tracking and keyframe settings."""

    max_features: int = 200
    """Target number of tracked features per frame."""
    grid_cols: int = 6
    """Bucketing grid columns: new corners are detected per cell so tracks cover the image."""
    grid_rows: int = 4
    """Bucketing grid rows."""
    min_distance_px: float = 20.0
    """Minimum distance between corners (and from existing tracks) [px]."""
    quality_level: float = 0.01
    """Shi–Tomasi quality relative to the best corner of the cell."""
    klt_window_px: int = 21
    """KLT window side [px]."""
    pyramid_levels: int = 3
    """KLT pyramid levels above the base image (OpenCV maxLevel)."""
    fb_threshold_px: float = 1.0
    """Forward–backward check: a track is kept when tracking back lands within this distance [px]."""
    ransac_threshold_px: float = 1.0
    """Essential-matrix RANSAC inlier threshold, converted to normalised units with the mean focal length [px]."""
    use_ransac: bool = True
    """Reject outliers with an essential-matrix RANSAC between consecutive frames."""
    border_px: int = 8
    """Tracks that leave this margin of the image are dropped [px]."""
    keyframe_min_parallax_px: float = 12.0
    """A frame becomes a keyframe when the median rotation-compensated parallax to the last keyframe reaches this
    [px]."""
    keyframe_min_survival: float = 0.6
    """... or when fewer than this fraction of the last keyframe's tracks survive."""
    keyframe_max_interval_s: float = 0.5
    """... or when this long has passed since the last keyframe [s] (bounds the IMU preintegration span)."""
    keyframe_min_tracks: int = 30
    """... or when fewer tracks than this remain."""


@dataclass(frozen=True)
class FrameFeatures:
    """Tracks of one frame. ``ids`` (N,) int64 persistent track ids; ``px`` (N, 2) distorted pixels;
    ``norm`` (N, 2) undistorted normalised coordinates."""

    t_ns: int
    ids: np.ndarray
    px: np.ndarray
    norm: np.ndarray
    is_keyframe: bool = False
    parallax_px: float = 0.0
    """Median rotation-compensated parallax to the previous keyframe [px] (0 for the first frame, inf when too few
    tracks are common with it)."""


def undistort_points(camera: CameraModel, px: np.ndarray) -> np.ndarray:
    """(N, 2) distorted pixels -> (N, 2) undistorted normalised coordinates (radtan via cv2.undistortPoints)."""
    px = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
    if len(px) == 0:
        return np.zeros((0, 2))
    if camera.distortion_model == "radtan" and camera.distortion:
        dist = np.asarray(camera.distortion, dtype=np.float64)
        # More iterations than cv2.undistortPoints' default 5: EuRoC's strong barrel needs them at the corners.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
        return cv2.undistortPoints(px, camera.K, dist, None, None, None, crit).reshape(-1, 2)
    K = camera.K
    out = px.reshape(-1, 2).copy()
    out[:, 0] = (out[:, 0] - K[0, 2]) / K[0, 0]
    out[:, 1] = (out[:, 1] - K[1, 2]) / K[1, 1]
    return out


def project_normalised(camera: CameraModel, norm: np.ndarray) -> np.ndarray:
    """(N, 2) normalised -> (N, 2) distorted pixels."""
    norm = np.asarray(norm, dtype=np.float64).reshape(-1, 2)
    if len(norm) == 0:
        return np.zeros((0, 2))
    pts = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
    dist = np.asarray(camera.distortion, dtype=np.float64) if camera.distortion_model == "radtan" else np.zeros(4)
    px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), camera.K, dist)
    return px.reshape(-1, 2)


class KeyframeSelector:
    """Keyframe decision on any tracks (this front-end's or external ones in normalised coordinates)."""

    def __init__(self, config: FrontendConfig, focal_px: float) -> None:
        self.config = config
        self.focal_px = focal_px
        self._kf_ids: np.ndarray | None = None
        self._kf_norm: np.ndarray | None = None
        self._kf_t_ns = 0
        self._R_kf_cur_cam = np.eye(3)

    def reset(self) -> None:
        self._kf_ids = None

    def add_rotation(self, R_prev_cur_cam: np.ndarray) -> None:
        """Accumulate the camera rotation since the last keyframe (from the gyro) for parallax compensation."""
        self._R_kf_cur_cam = self._R_kf_cur_cam @ R_prev_cur_cam

    def decide(self, t_ns: int, ids: np.ndarray, norm: np.ndarray) -> tuple[bool, float]:
        """(is_keyframe, median parallax [px]) for a frame; a keyframe becomes the new reference. The parallax is
        inf when fewer than ``keyframe_min_tracks`` tracks are common with the reference (not measurable)."""
        cfg = self.config
        if self._kf_ids is None:
            self._set(t_ns, ids, norm)
            return True, 0.0
        _, ia, ib = np.intersect1d(self._kf_ids, ids, assume_unique=True, return_indices=True)
        # Too few common tracks measure no parallax (inf, not 0: a covered lens is not a camera at rest).
        parallax = float("inf")
        if len(ia) >= cfg.keyframe_min_tracks:
            # Rotate the current bearings into the keyframe's camera orientation so pure rotation gives no parallax.
            b = np.concatenate([norm[ib], np.ones((len(ib), 1))], axis=1) @ self._R_kf_cur_cam.T
            b = b[:, :2] / np.maximum(b[:, 2:3], 1e-6)
            parallax = float(np.median(np.linalg.norm(b - self._kf_norm[ia], axis=1))) * self.focal_px
        survival = len(ia) / max(len(self._kf_ids), 1)
        is_kf = (parallax >= cfg.keyframe_min_parallax_px or survival < cfg.keyframe_min_survival
                 or (t_ns - self._kf_t_ns) * 1e-9 >= cfg.keyframe_max_interval_s or len(ids) < cfg.keyframe_min_tracks)
        if is_kf:
            self._set(t_ns, ids, norm)
        return is_kf, parallax

    def _set(self, t_ns: int, ids: np.ndarray, norm: np.ndarray) -> None:
        order = np.argsort(ids)
        self._kf_ids, self._kf_norm, self._kf_t_ns = ids[order], norm[order], t_ns
        self._R_kf_cur_cam = np.eye(3)


class FeatureTracker:
    """KLT tracker with bucketed re-detection. Call :meth:`track` once per image, in time order."""

    def __init__(self, camera: CameraModel, config: FrontendConfig | None = None) -> None:
        self.camera = camera
        self.config = config or FrontendConfig()
        self.focal_px = 0.5 * (camera.fx + camera.fy)
        self.keyframes = KeyframeSelector(self.config, self.focal_px)
        self.reset()

    def reset(self) -> None:
        self._prev_img: np.ndarray | None = None
        self._prev_px = np.zeros((0, 2), np.float32)
        self._prev_ids = np.zeros(0, np.int64)
        self._prev_norm = np.zeros((0, 2))  # the previous frame's tracks undistorted (reused, not recomputed)
        self._next_id = 0
        self.keyframes.reset()
        self.stats = {"tracked": 0, "fb_rejected": 0, "ransac_rejected": 0, "detected": 0}

    def track(self, t_ns: int, image: np.ndarray, R_prev_cur_cam: np.ndarray | None = None) -> FrameFeatures:
        """Track the previous frame's features into ``image`` (mono8), top up with new corners.

        R_prev_cur_cam: optional gyro-integrated rotation of the current camera in the previous camera's frame;
        it seeds KLT (large rotations) and compensates the keyframe parallax."""
        cfg = self.config
        img = image if image.dtype == np.uint8 else np.clip(image, 0, 255).astype(np.uint8)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        px = np.zeros((0, 2), np.float32)
        ids = np.zeros(0, np.int64)
        if self._prev_img is not None and len(self._prev_px):
            px, ids = self._track_klt(img, R_prev_cur_cam)
        if R_prev_cur_cam is not None:
            self.keyframes.add_rotation(R_prev_cur_cam)
        if len(px) < cfg.max_features:
            new_px = self._detect(img, px, cfg.max_features - len(px))
            if len(new_px):
                new_ids = np.arange(self._next_id, self._next_id + len(new_px), dtype=np.int64)
                self._next_id += len(new_px)
                px = np.concatenate([px, new_px.astype(np.float32)])
                ids = np.concatenate([ids, new_ids])
                self.stats["detected"] += len(new_px)
        norm = undistort_points(self.camera, px)
        is_kf, parallax = self.keyframes.decide(t_ns, ids, norm)
        self._prev_img, self._prev_px, self._prev_ids, self._prev_norm = img, px, ids, norm
        return FrameFeatures(t_ns, ids.copy(), px.astype(np.float64), norm, is_kf, parallax)

    # --- internals -----------------------------------------------------------------------------------------------
    def _track_klt(self, img: np.ndarray, R_prev_cur_cam: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        p0 = self._prev_px.reshape(-1, 1, 2).astype(np.float32)
        win = (cfg.klt_window_px, cfg.klt_window_px)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
        flags = 0
        p1_init = None
        if R_prev_cur_cam is not None:
            # Rotation-only prediction: x_cur ~ R_cur_prev x_prev (depth-independent for pure rotation).
            n0 = self._prev_norm
            b = np.concatenate([n0, np.ones((len(n0), 1))], axis=1) @ R_prev_cur_cam  # (R^T b^T)^T
            ok = b[:, 2] > 0.1
            pred = self._prev_px.astype(np.float64).copy()
            if ok.any():
                pred[ok] = project_normalised(self.camera, b[ok, :2] / b[ok, 2:3])
            p1_init = pred.reshape(-1, 1, 2).astype(np.float32)
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev_img, img, p0, p1_init, winSize=win,
                                             maxLevel=cfg.pyramid_levels, criteria=crit, flags=flags)
        p0r, st_b, _ = cv2.calcOpticalFlowPyrLK(img, self._prev_img, p1, p0.copy(), winSize=win,
                                                maxLevel=cfg.pyramid_levels, criteria=crit,
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        p1, p0r = p1.reshape(-1, 2), p0r.reshape(-1, 2)
        fb_err = np.linalg.norm(p0r - p0.reshape(-1, 2), axis=1)
        h, w = img.shape[:2]
        b = cfg.border_px
        inside = (p1[:, 0] >= b) & (p1[:, 0] < w - b) & (p1[:, 1] >= b) & (p1[:, 1] < h - b)
        good_klt = (st.ravel() == 1) & (st_b.ravel() == 1) & inside
        good = good_klt & (fb_err < cfg.fb_threshold_px)
        self.stats["fb_rejected"] += int(np.count_nonzero(good_klt & ~good))
        if cfg.use_ransac and np.count_nonzero(good) >= 8:
            n_prev = self._prev_norm[good]
            n_cur = undistort_points(self.camera, p1[good])
            E, mask = cv2.findEssentialMat(n_prev, n_cur, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                           threshold=cfg.ransac_threshold_px / self.focal_px)
            if E is not None and mask is not None:
                inl = mask.ravel().astype(bool)
                # Near-zero motion makes E degenerate (all points inliers of anything): only trust a clear majority.
                if inl.sum() >= 0.5 * len(inl):
                    idx = np.flatnonzero(good)
                    self.stats["ransac_rejected"] += int(np.count_nonzero(~inl))
                    good[idx[~inl]] = False
        self.stats["tracked"] += int(np.count_nonzero(good))
        return p1[good].astype(np.float32), self._prev_ids[good]

    def _detect(self, img: np.ndarray, existing_px: np.ndarray, n_wanted: int) -> np.ndarray:
        """Shi–Tomasi corners per grid cell, away from existing tracks; cells with fewest tracks first."""
        cfg = self.config
        h, w = img.shape[:2]
        mask = np.full((h, w), 255, np.uint8)
        b = cfg.border_px
        mask[:b, :], mask[-b:, :], mask[:, :b], mask[:, -b:] = 0, 0, 0, 0
        r = int(cfg.min_distance_px)
        for x, y in existing_px.astype(int):
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
        n_cells = cfg.grid_cols * cfg.grid_rows
        per_cell_target = int(np.ceil(cfg.max_features / n_cells))
        cw, ch = w / cfg.grid_cols, h / cfg.grid_rows
        counts = np.zeros((cfg.grid_rows, cfg.grid_cols), int)
        if len(existing_px):
            ci = np.clip((existing_px[:, 0] / cw).astype(int), 0, cfg.grid_cols - 1)
            ri = np.clip((existing_px[:, 1] / ch).astype(int), 0, cfg.grid_rows - 1)
            np.add.at(counts, (ri, ci), 1)
        found = []
        for idx in np.argsort(counts.ravel(), kind="stable"):
            if n_wanted <= 0:
                break
            ri, ci = divmod(int(idx), cfg.grid_cols)
            need = min(per_cell_target - counts[ri, ci], n_wanted)
            if need <= 0:
                continue
            x0, x1 = int(ci * cw), int((ci + 1) * cw)
            y0, y1 = int(ri * ch), int((ri + 1) * ch)
            corners = cv2.goodFeaturesToTrack(img[y0:y1, x0:x1], maxCorners=int(need), qualityLevel=cfg.quality_level,
                                              minDistance=cfg.min_distance_px, mask=mask[y0:y1, x0:x1], blockSize=5)
            if corners is not None:
                c = corners.reshape(-1, 2) + np.array([x0, y0], np.float32)
                found.append(c)
                n_wanted -= len(c)
        if not found:
            return np.zeros((0, 2), np.float32)
        pts = np.concatenate(found)
        # Sub-pixel refinement of new corners keeps the first observation of each track as accurate as the KLT ones.
        pts = pts.reshape(-1, 1, 2).astype(np.float32)
        cv2.cornerSubPix(img, pts, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
        return pts.reshape(-1, 2)
