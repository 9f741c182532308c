"""DROID-style dense bundle adjustment over a keyframe window (numpy, vectorised).

Structure (as the dense BA layer of DROID-SLAM, Teed & Deng 2021, with classical flow in place of the learned update):

* a window of keyframes with a **co-visibility graph**: an edge i→j when enough of frame i's pixels, back-projected with
  the current depth and poses, land inside frame j (plus all pairs within ``frame_gap`` in keyframe order);
* **dense correspondence** per edge from OpenCV DIS optical flow at ``1/flow_downscale`` resolution, started from the
  flow the current depth and poses predict (``flow_guided``), resampled to the BA grid (``1/downscale``), with a
  forward–backward consistency weight (the "confidence" of the flow); the older → newer flow of a co-visibility pair
  can run coarser (``covis_flow_downscale``); numpy's BLAS at one thread throughout (``genie4d_core.blas``);
* **Gauss–Newton** over the keyframe poses (6 DoF each, left perturbation of ``T_cam_world``) and one inverse depth per
  BA pixel and keyframe, minimising the robust (Huber) reprojection error against the flow targets; the pose block is
  solved through the **Schur complement on the depths** (the depth block is diagonal), then depths are back-substituted;
  per pixel only the Jacobian of frame j's pose is formed, frame i's follows from the adjoint of T_ji on the 6 × 6 sums;
* the **VIO poses as priors** (information from ``prior_sigma_*``) keep metric scale and fix the gauge;
* a hard **outlier gate** on the reprojection residual in the second half of the iterations, and a **multi-view
  consistency filter** on the returned depths (a pixel must agree with at least two other keyframes of the window).

Output: refined poses and, per keyframe, depth [m] and a confidence in [0, 1] from the marginal inverse-depth
information (``1 / (1 + (σ_ρ / ρ / conf_rel_std)²)``, 0 where no edge observes the pixel).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from genie4d_core.blas import single_threaded_blas
from genie4d_core.errors import Genie4DError
from genie4d_core.geometry.resample import resize_nearest
from genie4d_core.geometry.so3 import so3_exp, so3_log
from genie4d_core.geometry.so3_batch import hat
from genie4d_core.types import CameraModel


class DenseBAError(Genie4DError):
    """Bad input to the dense BA (non-finite pose, wrong image size, too few keyframes)."""


@dataclass(frozen=True)
class DenseBAConfig:
    """Dense bundle-adjustment settings."""

    downscale: int = 8
    """BA grid = image resolution / downscale (one inverse depth per grid pixel)."""
    flow_downscale: int = 4
    """Optical flow is computed at image resolution / flow_downscale. Finer flow gives much better depth at a higher
    cost (synthetic EuRoC dev seed, median AbsRel 0.053 / 0.033 / 0.018 at 4 / 2 / 1; the DIS MEDIUM call ~2.6 /
    10 / 44 ms): ``genie4d map`` uses 1 (in both profiles), the ``vigs_slam`` node's on-line budget keeps 4."""
    dis_preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM
    """OpenCV DIS preset (ULTRAFAST / FAST / MEDIUM)."""
    dis_refine_iters: int | None = None
    """Variational-refinement iterations of DIS at each scale (None = the preset's, 5 for MEDIUM). The refinement is
    most of a MEDIUM call's time (half resolution: 10.5 ms at 5, 7.1 at 1, 5.2 at 0); on the synthetic EuRoC dev seed
    7 (flow 1/2) the BA depth median AbsRel was 0.030 / 0.025 / 0.029 / 0.026 / 0.029 / 0.029 at 0 / 1 / 2 / 3 / 4 / 5
    (odd counts better, with coverage 48 / 50 / 51 / 51 / 52 / 52 %)."""
    dis_patch_stride: int | None = None
    """DIS patch stride [px at the finest scale] (None = the preset's, 3 for MEDIUM; 4: ~30 % cheaper a call)."""
    dis_grad_iters: int | None = None
    """DIS gradient-descent iterations per patch (None = the preset's, 25 for MEDIUM)."""
    covis_flow_downscale: int | None = None
    """Flow resolution divisor of one of the two DIS calls of a co-visibility pair (keyframes more than
    ``frame_gap`` apart; None = ``flow_downscale``): the one from the older keyframe to the newer. Each pair's flows
    are computed once, when its newer keyframe arrives; the newer one's own flow (from zero, unguided) gives the depth
    of the keyframe mapped next and stays at ``flow_downscale``; the older one's (guided) is the backward half of its
    forward–backward check, a test at ~``flow_fb_px`` grid pixels, and otherwise constrains the depth of a keyframe
    mapped some keyframes ago. A DIS call at half resolution costs about a quarter. On the synthetic EuRoC benchmark
    (seed 0, BA alone, middle setting of the trials) 2: BA depth median AbsRel 0.0119 -> 0.0125 at coverage 42 ->
    42 %, BA time -17 %; both calls of those pairs at 1/2 instead: 0.0147 / 41 %, -24 %."""
    flow_guided: bool = True
    """Start the DIS flow of an edge i→j from the flow that frame i's current depth and the window's poses predict
    (once frame i has been solved; the newest keyframe's own edges start from zero), as DROID-SLAM revises its flow
    around the current geometry instead of matching from scratch. Between keyframes far apart DIS from zero can be
    consistent forward–backward and still wrong by many pixels, and those edges carry the most parallax: on the
    synthetic EuRoC dev seed 7 (flow 1/1) the depth median AbsRel of keyframes 3–5 behind the newest went from
    0.022–0.027 to 0.012, and of the mapped one (1 behind) from 0.0150 to 0.0127 at the same coverage. The newest
    keyframe's edges stay unguided on purpose, so that one flow of each pair is independent of the geometry and the
    forward–backward check still tests it: guiding them too (from the previous keyframe's depth moved into the
    newest) raised the coverage from 54 to 67 % with those extra pixels wrong more often (map depth AbsRel 0.035 ->
    0.038)."""
    window: int = 6
    """Keyframes kept in the sliding window."""
    frame_gap: int = 2
    """Keyframes within this distance in keyframe order are always connected."""
    min_overlap: float = 0.4
    """Co-visibility: fraction of frame i's grid landing in frame j (and in front of it) needed for an edge
    (``math.inf``: no co-visibility edges, only those within ``frame_gap``)."""
    iterations: int = 3
    """Gauss–Newton iterations per solve. The window is re-solved at every keyframe from the previous solution, so
    few are needed: on the synthetic EuRoC dev seed 7 (flow at 1/1) 2, 3 and 6 iterations gave the same depth (median
    AbsRel 0.018, coverage 56 %), 3 costs half the solver time of 6."""
    huber_px: float = 1.0
    """Huber threshold of the reprojection residual [BA-grid px]."""
    flow_fb_px: float = 1.0
    """Forward–backward flow inconsistency at which the flow weight is 1/e [BA-grid px]; 3x this rejects."""
    outlier_px: float = 3.0
    """Hard outlier gate: in the second half of the Gauss–Newton iterations (after the depths of new keyframes have
    left their constant initial value), measurements whose reprojection residual exceeds this get zero weight
    [BA-grid px] (0 = off: Huber only). DIS flow between distant keyframes can be consistent
    forward-backward and still wrong by many pixels; Huber alone lets those pull the depths."""
    flow_sigma_px: float = 2.0
    """Std. dev. of one flow measurement [BA-grid px] (dense flow errors are correlated: keep it pessimistic so that
    the VIO priors are not swamped by thousands of pixels)."""
    prior_sigma_rot_rad: float = 5e-4
    """Std. dev. of the VIO rotation prior [rad]. Tight on purpose: with looser priors (5e-3 rad / 1e-2 m) the
    correlated errors of thousands of flow pixels (moving objects, low parallax) pulled the poses and biased whole
    windows' depth by 20–30 %; with these the BA depth median error on synthetic EuRoC (dev seed) fell from
    0.17–0.30 to 0.05–0.07, the same as with the poses held fixed."""
    prior_sigma_trans_m: float = 1e-3
    """Std. dev. of the VIO translation prior [m] (see ``prior_sigma_rot_rad``)."""
    init_depth_m: float = 3.0
    """Initial depth of pixels never estimated before [m] (DROID initialises to a constant too)."""
    depth_prior_weight: float = 1e-3
    """Weight of a weak prior pulling inverse depth to its initial value (defines unobserved pixels)."""
    min_depth_m: float = 0.1
    """Inverse depths are clamped to [1/max_depth_m, 1/min_depth_m]."""
    max_depth_m: float = 100.0
    """See ``min_depth_m``."""
    damping: float = 1e-4
    """Levenberg damping added to the diagonal of the pose Schur complement and the depth block (relative)."""
    conf_rel_std: float = 0.1
    """Relative depth std. dev. at which the confidence is 0.5."""
    min_confidence: float = 0.05
    """Depth pixels with a confidence below this are returned as 0 (unknown)."""
    consistency_rel: float = 0.05
    """Multi-view consistency filter (0 = off): a depth pixel is kept only if, moved into at least
    ``consistency_min_views`` other keyframes of the window, its depth there agrees with theirs within this relative
    error. Removes depths that fit their own flow edges but not the rest of the window. On the synthetic EuRoC dev
    seed (80 keyframes) it took the map's held-out depth AbsRel from 0.131 to 0.103 and PSNR from 19.4 to 19.9 dB,
    with 40 % fewer Gaussians."""
    consistency_min_views: int = 2
    """See ``consistency_rel``."""
    edge_rel: float = 0.0
    """Depth-discontinuity filter (0 = off): a depth pixel is returned as 0 when a returned depth within
    ``edge_px`` grid pixels of it is nearer or farther by more than this relative amount. DIS flow is smoothed across
    occlusion boundaries, so depths on both sides of a silhouette are the least reliable ones."""
    edge_px: int = 1
    """Radius of the depth-discontinuity filter [BA-grid px] (see ``edge_rel``)."""


@dataclass(frozen=True)
class DenseBAResult:
    """Result over the n keyframes of one window (BA grid h × w)."""

    t_ns: np.ndarray
    """(n,) keyframe stamps."""
    T_world_cam: np.ndarray
    """(n, 4, 4) refined camera poses."""
    depth_m: np.ndarray
    """(n, h, w) float32 depth z [m]; 0 where the confidence is below ``min_confidence``."""
    confidence: np.ndarray
    """(n, h, w) float32 in [0, 1]."""
    edges: np.ndarray
    """(E, 2) int co-visibility edges (i, j) used (window indices)."""
    cost_history: list[float]
    """Robust cost before the first and after every Gauss–Newton iteration."""
    K: np.ndarray
    """(3, 3) intrinsics of the BA grid."""


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return img


def _se3_left_update(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """exp(ξ) · T for ξ = (v, ω) (first-order translation part; steps are small)."""
    out = np.eye(4)
    R = so3_exp(xi[3:])
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ T[:3, 3] + xi[:3]
    return out


def _pose_log(T: np.ndarray) -> np.ndarray:
    """(v, ω) with T ≈ exp((v, ω)) in the left-update convention of :func:`_se3_left_update`."""
    return np.concatenate([T[:3, 3], so3_log(T[:3, :3])])


class DenseBA:
    """Sliding-window dense BA. Feed keyframes with :meth:`add_keyframe`; each call re-solves the window and returns
    the window's :class:`DenseBAResult` (None until two keyframes are in)."""

    def __init__(self, camera: CameraModel, config: DenseBAConfig | None = None) -> None:
        self.config = config or DenseBAConfig()
        c = self.config
        if c.downscale < 1 or c.flow_downscale < 1 or c.window < 2 or c.iterations < 0 or \
                (c.dis_refine_iters is not None and c.dis_refine_iters < 0) or \
                (c.dis_patch_stride is not None and c.dis_patch_stride < 1) or \
                (c.dis_grad_iters is not None and c.dis_grad_iters < 1) or not c.edge_rel >= 0 or c.edge_px < 1 or \
                (c.covis_flow_downscale is not None and c.covis_flow_downscale < 1):
            raise DenseBAError(f"invalid DenseBAConfig: {c}")
        self.camera = camera
        self.w = max(4, round(camera.width / c.downscale))
        self.h = max(4, round(camera.height / c.downscale))
        self.fw = max(8, round(camera.width / c.flow_downscale))
        self.fh = max(8, round(camera.height / c.flow_downscale))
        self.K = camera.scaled_K(self.w, self.h)
        self._dis = self._make_dis()
        # Flow level 1 (only if set and different): the older -> newer flow of the co-visibility pairs.
        self._fsize = [(self.fw, self.fh)]
        self._dis_covis = None
        if c.covis_flow_downscale is not None and c.covis_flow_downscale != c.flow_downscale:
            self._fsize.append((max(8, round(camera.width / c.covis_flow_downscale)),
                                max(8, round(camera.height / c.covis_flow_downscale))))
            self._dis_covis = self._make_dis()
        self._frames: deque[dict] = deque(maxlen=c.window)
        self._flow_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._dis_cache: dict[tuple[int, int], np.ndarray] = {}
        v, u = np.mgrid[0:self.h, 0:self.w].astype(np.float64)
        self._uv = np.stack([u.ravel(), v.ravel()], -1)  # (P, 2)
        Kinv = np.linalg.inv(self.K)
        self._rays = np.c_[self._uv, np.ones(len(self._uv))] @ Kinv.T  # (P, 3), z = 1

    def _make_dis(self) -> cv2.DISOpticalFlow:
        c = self.config
        dis = cv2.DISOpticalFlow_create(c.dis_preset)
        if c.dis_refine_iters is not None:
            dis.setVariationalRefinementIterations(int(c.dis_refine_iters))
        if c.dis_patch_stride is not None:
            dis.setPatchStride(int(c.dis_patch_stride))
        if c.dis_grad_iters is not None:
            dis.setGradientDescentIterations(int(c.dis_grad_iters))
        return dis

    # ------------------------------------------------------------------ input
    def add_keyframe(self, t_ns: int, image: np.ndarray, T_world_cam_prior: np.ndarray,
                     depth_init_m: np.ndarray | None = None) -> DenseBAResult | None:
        """Add a keyframe (image at the camera's size, (4, 4) prior pose from the VIO) and solve the window.

        depth_init_m: optional (h', w') initial depth (any size; 0 = unknown), e.g. from sparse VIO landmarks.

        Runs with one BLAS thread (:func:`genie4d_core.blas.single_threaded_blas`: OpenBLAS threads left spinning
        by a multi-threaded product slow the DIS calls down, and the BA's products gain nothing from two)."""
        with single_threaded_blas():
            return self._add_keyframe(t_ns, image, T_world_cam_prior, depth_init_m)

    def _add_keyframe(self, t_ns: int, image: np.ndarray, T_world_cam_prior: np.ndarray,
                      depth_init_m: np.ndarray | None) -> DenseBAResult | None:
        T = np.asarray(T_world_cam_prior, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DenseBAError(f"keyframe {t_ns}: prior pose must be a finite (4, 4) matrix")
        img = np.asarray(image)
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise DenseBAError(f"keyframe {t_ns}: image is {img.shape[1]}x{img.shape[0]}, the camera is "
                               f"{self.camera.width}x{self.camera.height}")
        gray = self._dis_inputs(img)
        if self._frames:
            prev = self._frames[-1]
            # Warm start: the previous keyframe's depth, rendered as a median (cheap and robust).
            d_prev = 1.0 / prev["rho"]
            rho0 = np.full(self.h * self.w, 1.0 / float(np.median(d_prev)))
        else:
            rho0 = np.full(self.h * self.w, 1.0 / self.config.init_depth_m)
        if depth_init_m is not None:
            d = resize_nearest(np.asarray(depth_init_m, np.float32), (self.w, self.h))
            ok = np.isfinite(d.ravel()) & (d.ravel() > 0)
            rho0[ok] = 1.0 / d.ravel()[ok]
        self._frames.append({"t_ns": int(t_ns), "gray": gray, "T_cw": np.linalg.inv(T), "T_cw_prior": np.linalg.inv(T),
                             "rho": rho0, "rho_prior": rho0.copy(), "solved": False})
        live = {id(f) for f in self._frames}
        self._flow_cache = {k: v for k, v in self._flow_cache.items() if k[0] in live and k[1] in live}
        self._dis_cache = {k: v for k, v in self._dis_cache.items() if k[0] in live and k[1] in live}
        if len(self._frames) < 2:
            return None
        return self._solve()

    # ------------------------------------------------------------------ graph and flow
    def _dis_inputs(self, image: np.ndarray) -> list[np.ndarray]:
        """An image at the camera's size -> the grey images DIS runs on, one per flow level (0: ``flow_downscale``,
        1: ``covis_flow_downscale`` if set), (fh, fw) uint8."""
        g = _gray(image)
        return [cv2.resize(g, size, interpolation=cv2.INTER_AREA) for size in self._fsize]

    def _dis_flow(self, fi: dict, fj: dict, level: int = 0) -> np.ndarray:
        """Raw DIS flow i→j at the flow level's resolution (fh, fw, 2), cached: edge (i, j) needs it forward and edge
        (j, i) backward, so each ordered pair is computed once (a pair's level never changes: it is set by the two
        keyframes' distance in keyframe order). With ``config.flow_guided`` and frame i solved before, DIS starts from
        the flow frame i's depth and the poses predict."""
        key = (id(fi), id(fj))
        if key not in self._dis_cache:
            # OpenCV 5's DIS takes a non-empty flow argument as its initial flow.
            init = self._predicted_flow(fi, fj, level) if self.config.flow_guided and fi["solved"] else None
            dis = self._dis_covis if level else self._dis
            self._dis_cache[key] = dis.calc(fi["gray"][level], fj["gray"][level], init)
        return self._dis_cache[key]

    def _predicted_flow(self, fi: dict, fj: dict, level: int = 0) -> np.ndarray:
        """Flow i→j at the flow level's resolution (fh, fw, 2) [flow px] predicted by frame i's current depth and the
        two current poses (0 where a point lands behind camera j)."""
        p, z = self._transfer(self._rays / fi["rho"][:, None], fj["T_cw"] @ np.linalg.inv(fi["T_cw"]))
        d = np.where((z > 0.05)[:, None], p - self._uv, 0.0).reshape(self.h, self.w, 2).astype(np.float32)
        fw, fh = self._fsize[level]
        return np.ascontiguousarray(cv2.resize(d, (fw, fh), interpolation=cv2.INTER_LINEAR) * (fw / self.w))

    def _flow(self, fi: dict, fj: dict, level_ij: int = 0, level_ji: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Flow i→j on the BA grid (P, 2) [grid px] and its forward–backward weight (P,), from the DIS flow i→j at
        flow level ``level_ij`` and the backward one j→i at ``level_ji``."""
        key = (id(fi), id(fj))
        if key in self._flow_cache:
            return self._flow_cache[key]
        f_ij, f_ji = self._dis_flow(fi, fj, level_ij), self._dis_flow(fj, fi, level_ji)
        fw, fh = self._fsize[level_ij]
        s = self.w / fw
        # Resample to the grid: grid pixel (u, v) sits at flow-res ((u + 0.5)/s - 0.5, ...).
        mx = ((self._uv[:, 0] + 0.5) / s - 0.5).astype(np.float32).reshape(self.h, self.w)
        my = ((self._uv[:, 1] + 0.5) / s - 0.5).astype(np.float32).reshape(self.h, self.w)
        fij = cv2.remap(f_ij, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 2)
        tx, ty = mx.ravel() + fij[:, 0], my.ravel() + fij[:, 1]
        bx, by, sb = tx, ty, s
        if level_ji != level_ij:  # the landing point in the backward flow's pixels
            sb = self.w / self._fsize[level_ji][0]
            bx, by = (tx + 0.5) * (s / sb) - 0.5, (ty + 0.5) * (s / sb) - 0.5
        fji = cv2.remap(f_ji, bx.reshape(self.h, self.w).astype(np.float32),
                        by.reshape(self.h, self.w).astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=(1e3, 1e3)).reshape(-1, 2)
        # forward–backward inconsistency in grid px
        fb = np.linalg.norm(fij + fji, axis=1) * s if sb == s else np.linalg.norm(fij * s + fji * sb, axis=1)
        inside = (tx >= 0) & (tx <= fw - 1) & (ty >= 0) & (ty <= fh - 1)
        sig = self.config.flow_fb_px
        wgt = np.exp(-(fb / sig) ** 2) * (fb < 3 * sig) * inside
        out = (fij.astype(np.float64) * s, wgt)
        self._flow_cache[key] = out
        return out

    def _transfer(self, X_i: np.ndarray, T_ji: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) in camera i -> their pixels (N, 2) on the BA grid of camera j and depth z (N,) there
        (pixels of points with z <= 0.05 m are meaningless: mask them with z)."""
        X_j = X_i @ T_ji[:3, :3].T + T_ji[:3, 3]
        z = X_j[:, 2]
        p = X_j[:, :2] / np.where(z > 0.05, z, 1.0)[:, None] * self.K[[0, 1], [0, 1]] + self.K[:2, 2]
        return p, z

    def _edges(self) -> np.ndarray:
        c = self.config
        n = len(self._frames)
        edges = []
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                if abs(i - j) <= c.frame_gap:
                    edges.append((i, j))
                    continue
                fi, fj = self._frames[i], self._frames[j]
                p, z = self._transfer(self._rays[::7] / fi["rho"][::7, None], fj["T_cw"] @ np.linalg.inv(fi["T_cw"]))
                ok = (z > 0.05) & (p[:, 0] > 0) & (p[:, 0] < self.w - 1) & (p[:, 1] > 0) & (p[:, 1] < self.h - 1)
                if ok.mean() >= c.min_overlap:
                    edges.append((i, j))
        return np.array(edges, dtype=int).reshape(-1, 2)

    # ------------------------------------------------------------------ solver
    def _linearise(self, edges: np.ndarray, targets: np.ndarray, wflow: np.ndarray, T_cw: np.ndarray,
                   rho: np.ndarray, gate: bool = False, pose_jacobians: bool = True) -> tuple:
        """Residuals and Jacobians of every edge × pixel, in closed form and in planes (edge, component, pixel) so
        every product is a contiguous vector operation (this runs for every pixel of every edge, every iteration).
        targets (E, 2, P). Returns r (E, 2, P), w (E, P), Jj (E, 6, 2, P) = ∂r/∂ξ_j, Ad (E, 6, 6), Jr (E, 2, P) =
        ∂r/∂ρ_i, |r| (E, P); ξ = (v, ω) is the left perturbation of T_cam_world.

        Only frame j's pose Jacobian is formed per pixel: r depends on the poses through T_ji = T_j T_i⁻¹, and
        perturbing T_i on the left is T_ji exp(−ξ_i) = exp(−Ad(T_ji) ξ_i) T_ji, so ∂r/∂ξ_i = −(∂r/∂ξ_j) Ad(T_ji)
        with Ad = [[R, [t]× R], [0, R]]; the solver applies Ad to the 6 × 6 sums (half the per-pixel work).
        pose_jacobians False (the evaluation after the last update: cost and depth information only) returns None
        for J and Ad."""
        K = self.K
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        i, j = edges[:, 0], edges[:, 1]
        T_ji = T_cw[j] @ np.linalg.inv(T_cw[i])  # (E, 4, 4)
        R, t = T_ji[:, :3, :3], T_ji[:, :3, 3]
        Xi = self._rays.T[None] / rho[i][:, None, :]  # (E, 3, P)
        Xj = R @ Xi + t[:, :, None]
        x, y, z = Xj[:, 0], Xj[:, 1], Xj[:, 2]
        front = z > 0.05
        iz = 1.0 / np.where(front, z, 1.0)
        r = np.stack([fx * x * iz + cx, fy * y * iz + cy], 1) - targets
        # ∂(u, v)/∂Xj rows: (p, 0, q) and (0, s, m)
        p_, q_ = fx * iz, -fx * x * iz * iz
        s_, m_ = fy * iz, -fy * y * iz * iz
        J = Ad = None
        if pose_jacobians:
            J, Ad = self._pose_jacobians(x, y, z, p_, q_, s_, m_, R, t)
        # ∂Xj/∂ρ_i = R_ji · (−Xi / ρ_i) = −(Xj − t_ji) / ρ_i
        inv_rho = 1.0 / rho[i]
        dx, dy, dz = (-(Xj[:, c] - t[:, c, None]) * inv_rho for c in range(3))
        Jr = np.stack([p_ * dx + q_ * dz, s_ * dy + m_ * dz], 1)
        # Huber IRLS weight x flow weight.
        nr = np.sqrt(r[:, 0] ** 2 + r[:, 1] ** 2)
        hub = np.where(nr <= self.config.huber_px, 1.0, self.config.huber_px / np.maximum(nr, 1e-12))
        w = wflow * hub * front / self.config.flow_sigma_px ** 2
        if gate and self.config.outlier_px > 0:
            w = w * (nr <= self.config.outlier_px)
        return r, w, J, Ad, Jr, nr

    @staticmethod
    def _pose_jacobians(x, y, z, p_, q_, s_, m_, R, t) -> tuple[np.ndarray, np.ndarray]:
        """J (E, 6, 2, P) = ∂r/∂ξ_j from the point Xj = (x, y, z) (E, P) and the projection derivatives (p, q, s, m)
        (see :meth:`_linearise`), and Ad (E, 6, 6) of T_ji = (R, t)."""
        E, P = z.shape
        J = np.empty((E, 6, 2, P))
        # [∂uv/∂Xj, ∂uv/∂Xj · (−[Xj]x)]; a row a gives a·(−[X]x) = (X × a)
        J[:, 0, 0], J[:, 1, 0], J[:, 2, 0] = p_, 0.0, q_
        J[:, 3, 0], J[:, 4, 0], J[:, 5, 0] = y * q_, z * p_ - x * q_, -y * p_
        J[:, 0, 1], J[:, 1, 1], J[:, 2, 1] = 0.0, s_, m_
        J[:, 3, 1], J[:, 4, 1], J[:, 5, 1] = y * m_ - z * s_, -x * m_, x * s_
        Ad = np.zeros((E, 6, 6))
        Ad[:, :3, :3] = Ad[:, 3:, 3:] = R
        Ad[:, :3, 3:] = hat(t) @ R
        return J, Ad

    def _cost(self, nr: np.ndarray, wflow: np.ndarray, front_ok: np.ndarray | None = None) -> float:
        k = self.config.huber_px
        rho_h = np.where(nr <= k, 0.5 * nr ** 2, k * (nr - 0.5 * k))
        return float((wflow * rho_h).sum()) / self.config.flow_sigma_px ** 2

    def _consistent(self, depth: np.ndarray, T_cw: np.ndarray) -> np.ndarray:
        """depth (n, P) with pixels that fewer than ``consistency_min_views`` other keyframes agree with set to 0
        (every ordered pair of the window at once)."""
        c = self.config
        n, P = depth.shape
        ii, jj = np.nonzero(~np.eye(n, dtype=bool))  # (n(n-1),) ordered pairs i != j
        T_ji = T_cw[jj] @ np.linalg.inv(T_cw[ii])  # (Q, 4, 4)
        Xi = self._rays.T[None] * depth[ii][:, None, :]  # (Q, 3, P)
        Xj = T_ji[:, :3, :3] @ Xi + T_ji[:, :3, 3:]
        z = Xj[:, 2]
        zs = np.where(z > 0.05, z, 1.0)
        u = np.rint(Xj[:, 0] / zs * self.K[0, 0] + self.K[0, 2]).astype(np.int64)
        v = np.rint(Xj[:, 1] / zs * self.K[1, 1] + self.K[1, 2]).astype(np.int64)
        inside = (depth[ii] > 0) & (z > 0.05) & (u >= 0) & (u < self.w) & (v >= 0) & (v < self.h)
        flat = np.where(inside, jj[:, None] * P + v * self.w + u, 0)
        d_j = np.where(inside, depth.ravel()[flat], 0.0)
        agree = inside & (d_j > 0) & (np.abs(z - d_j) <= c.consistency_rel * d_j)
        votes = agree.reshape(n, n - 1, P).sum(1)  # the pairs come in row-major order: n - 1 per keyframe i
        return np.where(votes >= c.consistency_min_views, depth, 0.0)

    def _drop_discontinuities(self, depth: np.ndarray) -> np.ndarray:
        """depth (n, P) with the pixels within ``edge_px`` of a relative depth jump above ``edge_rel`` set to 0."""
        c = self.config
        ok = depth > 0
        log_d = np.log(np.where(ok, depth, 1.0)).reshape(-1, self.h, self.w).astype(np.float32)
        ok3 = ok.reshape(log_d.shape)
        kernel = np.ones((2 * c.edge_px + 1, 2 * c.edge_px + 1), np.uint8)
        jump = np.float32(np.log1p(c.edge_rel))
        out = depth.copy()
        for k in range(log_d.shape[0]):
            far = cv2.dilate(np.where(ok3[k], log_d[k], np.float32(-1e9)), kernel)  # borders: replicate = no jump
            near = cv2.erode(np.where(ok3[k], log_d[k], np.float32(1e9)), kernel)
            bad = ok3[k] & ((far - log_d[k] > jump) | (log_d[k] - near > jump))
            out[k][bad.ravel()] = 0.0
        return out

    def solve(self) -> DenseBAResult:
        """Gauss–Newton on the current window; updates the stored poses and depths and returns the result."""
        with single_threaded_blas():
            return self._solve()

    def _solve(self) -> DenseBAResult:
        c = self.config
        frames = list(self._frames)
        n, P = len(frames), self.h * self.w
        edges = self._edges()

        def level(x: int, y: int) -> int:  # flow level of the DIS call x -> y (window indices: older first)
            return int(self._dis_covis is not None and y - x > c.frame_gap)  # co-visibility pair, older to newer

        flows = [self._flow(frames[a], frames[b], level(a, b), level(b, a)) for a, b in edges]
        targets = np.stack([(self._uv + f).T for f, _ in flows])  # (E, 2, P)
        wflow = np.stack([wt for _, wt in flows])  # (E, P)
        T_cw = np.stack([f["T_cw"] for f in frames])
        T_prior = np.stack([f["T_cw_prior"] for f in frames])
        rho = np.stack([f["rho"] for f in frames])  # (n, P)
        rho_prior = np.stack([f["rho_prior"] for f in frames])
        lo, hi = 1.0 / c.max_depth_m, 1.0 / c.min_depth_m
        Lam = np.diag([1 / c.prior_sigma_trans_m ** 2] * 3 + [1 / c.prior_sigma_rot_rad ** 2] * 3)
        costs: list[float] = []
        Hrr_data = np.zeros(n * P)
        gate_from = max(1, c.iterations // 2)
        didx = (edges[:, 0][:, None] * P + np.arange(P)[None]).ravel()  # (E*P,) depth index of each measurement
        for it in range(c.iterations + 1):
            r, w, J, Ad, Jr, nr = self._linearise(edges, targets, wflow, T_cw, rho, gate=it >= gate_from,
                                                  pose_jacobians=it < c.iterations)
            prior_res = np.stack([_pose_log(T_cw[k] @ np.linalg.inv(T_prior[k])) for k in range(n)])
            cost = self._cost(nr, wflow) + 0.5 * float(np.einsum("ka,ab,kb->", prior_res, Lam, prior_res)) + \
                0.5 * c.depth_prior_weight * float(((rho - rho_prior) ** 2).sum())
            costs.append(cost)
            # Depth information of the data term (used for confidence even after the last iteration).
            Hrr_data = np.bincount(didx, (w * (Jr[:, 0] ** 2 + Jr[:, 1] ** 2)).ravel(), n * P)
            if it == c.iterations:
                break
            # ---- normal equations: per edge, frame j's H_jj = Σ_p Jᵀ W J (6 x 6) and b_j = Σ_p Jᵀ W r by batched
            # BLAS; frame i's blocks follow from ∂r/∂ξ_i = −J Ad: H_ii = Adᵀ H_jj Ad, H_ij = −Adᵀ H_jj, b_i = −Adᵀ b_j.
            E = len(edges)
            wJ = J * w[:, None, None]  # (E, 6, 2, P)
            wJf = wJ.reshape(E, 6, 2 * P)
            H_jj = wJf @ J.reshape(E, 6, 2 * P).transpose(0, 2, 1)  # (E, 6, 6)
            b_j = (wJf @ r.reshape(E, 2 * P, 1))[..., 0]
            AdT = Ad.transpose(0, 2, 1)
            H_ij = -AdT @ H_jj
            H_ii = -H_ij @ Ad
            b_i = -(AdT @ b_j[..., None])[..., 0]
            Hpp = np.zeros((6 * n, 6 * n))
            bp = np.zeros(6 * n)
            for e, (a, b) in enumerate(edges):
                ia, ib = slice(6 * a, 6 * a + 6), slice(6 * b, 6 * b + 6)
                Hpp[ia, ia] += H_ii[e]
                Hpp[ia, ib] += H_ij[e]
                Hpp[ib, ia] += H_ij[e].T
                Hpp[ib, ib] += H_jj[e]
                bp[ia] += b_i[e]
                bp[ib] += b_j[e]
            for k in range(n):
                s = slice(6 * k, 6 * k + 6)
                Hpp[s, s] += Lam
                bp[s] += Lam @ prior_res[k]
            Hrr = Hrr_data + c.depth_prior_weight
            br = np.bincount(didx, (w * (Jr[:, 0] * r[:, 0] + Jr[:, 1] * r[:, 1])).ravel(), n * P)
            br += c.depth_prior_weight * (rho - rho_prior).ravel()
            Hrr = Hrr * (1 + c.damping)
            # H_pρ: (6n, nP) dense — small for a window (6n ≤ 60 rows).
            Hpr = np.zeros((6 * n, n * P))
            c_j = wJ[:, :, 0] * Jr[:, None, 0] + wJ[:, :, 1] * Jr[:, None, 1]  # (E, 6, P) pose j × depth of i
            c_i = -AdT @ c_j
            for e, (a, b) in enumerate(edges):
                cols = slice(a * P, (a + 1) * P)
                Hpr[6 * a:6 * a + 6, cols] += c_i[e]
                Hpr[6 * b:6 * b + 6, cols] += c_j[e]
            # Schur complement on the (diagonal) depth block.
            HprD = Hpr / Hrr[None]
            S = Hpp - HprD @ Hpr.T
            rhs = bp - HprD @ br
            S[np.diag_indices_from(S)] *= 1 + c.damping
            S[np.diag_indices_from(S)] += 1e-9
            dxi = np.linalg.solve(S, -rhs)
            drho = -(br + Hpr.T @ dxi) / Hrr
            for k in range(n):
                T_cw[k] = _se3_left_update(T_cw[k], dxi[6 * k:6 * k + 6])
            rho = np.clip(rho + drho.reshape(n, P), lo, hi)
        for k, f in enumerate(frames):
            f["T_cw"], f["rho"] = T_cw[k], rho[k]
            f["solved"] = True
        sigma_rho = 1.0 / np.sqrt(Hrr_data + c.depth_prior_weight)
        rel = (sigma_rho / rho.ravel()).reshape(n, P)
        conf = 1.0 / (1.0 + (rel / c.conf_rel_std) ** 2)
        conf[Hrr_data.reshape(n, P) <= 0] = 0.0
        depth = np.where(conf >= c.min_confidence, 1.0 / rho, 0.0)
        if c.consistency_rel > 0:
            depth = self._consistent(depth, T_cw)
        if c.edge_rel > 0:
            depth = self._drop_discontinuities(depth)
        return DenseBAResult(
            t_ns=np.array([f["t_ns"] for f in frames], np.int64),
            T_world_cam=np.stack([np.linalg.inv(T) for T in T_cw]),
            depth_m=depth.reshape(n, self.h, self.w).astype(np.float32),
            confidence=conf.reshape(n, self.h, self.w).astype(np.float32),
            edges=edges, cost_history=costs, K=self.K.copy())
