"""Visual-inertial initialisation for a moving start: up-to-scale monocular SfM over the first keyframes, gyro bias
from rotation consistency, then a linear alignment with preintegrated IMU for gravity, metric scale and velocities
(the VINS-Mono / ORB-SLAM3 inertial-init idea, written here from the equations), refined on the gravity sphere.

Frames: ``c0`` is the first keyframe's camera frame (the SfM reference); body = IMU; world z up. Static starts are in
:mod:`genie4d_core.slam.imu` (``static_initialise``).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from genie4d_core.geometry.so3 import so3_exp, so3_log
from genie4d_core.slam.imu import GRAVITY_MPS2
from genie4d_core.types import ImuSample

SFM_FAILED = "visual SfM failed"
"""Start of the reason when the window's frames give no SfM (too little parallax, or the first frame's tracks are
gone): the caller slides the window instead of growing it."""


@dataclass(frozen=True)
class MovingInitConfig:
    """When and how the moving-start initialisation runs."""

    n_keyframes: int = 10
    """Frames in the initialisation window when it is first tried; they are taken at least
    ``min_window_s / (n_keyframes - 1)`` apart, so a fast camera (a keyframe every frame) still spans the window."""
    min_window_s: float = 1.0
    """Shortest window [s] (scale needs acceleration over time)."""
    max_window_s: float = 3.0
    """A failed attempt retries with more frames: the window grows up to this long, then slides [s]."""
    min_parallax_px: float = 20.0
    """Median parallax between the SfM pair [px]."""
    min_accel_excitation_mps2: float = 0.2
    """RMS variation of the acceleration over the window (:func:`acceleration_excitation`) below which scale counts
    as unobservable [m/s²]."""
    min_tracks: int = 20
    """Common tracks the SfM pair needs."""
    max_gravity_norm_error: float = 0.15
    """Relative error of the unconstrained gravity norm that still counts as consistent."""
    max_reprojection_px: float = 3.0
    """Inlier threshold for SfM (essential matrix, PnP) [px]."""
    max_scale_rel_std: float = 0.5
    """The scale's standard deviation from the alignment's own residuals, relative to the scale, above which the
    window is refused (a noise-dominated fit, typically far scenes with little translation)."""


@dataclass(frozen=True)
class MovingInit:
    """Result: metric, gravity-aligned states of the window's keyframes (world = c0 rotated so that z is up,
    origin at the first keyframe's body)."""

    t_ns: np.ndarray  # (K,)
    T_world_body: np.ndarray  # (K, 4, 4)
    v_world_mps: np.ndarray  # (K, 3)
    gyro_bias_radps: np.ndarray  # (3,)
    scale: float  # metric metres per SfM unit
    gravity_c0: np.ndarray  # (3,) gravity in the c0 frame [m/s²]
    points_world: dict[int, np.ndarray]  # track id -> (3,) metric landmark


@dataclass
class _Preint:
    dt_s: float
    dR: np.ndarray  # noqa: N815 - maths name (ΔR)
    dv: np.ndarray
    dp: np.ndarray


def _preintegrate(samples: Sequence[ImuSample], t0_ns: int, t1_ns: int, bg: np.ndarray) -> _Preint:
    """Zero-order-hold preintegration in numpy over [t0, t1] (accel bias neglected, as the init does)."""
    dR, dv, dp = np.eye(3), np.zeros(3), np.zeros(3)
    held = None
    t = t0_ns
    for s in samples:
        if s.t_ns <= t0_ns:
            held = s
            continue
        if held is not None:
            dt = (min(s.t_ns, t1_ns) - t) * 1e-9
            if dt > 0:
                a = held.accel_mps2
                dp = dp + dv * dt + 0.5 * dR @ a * dt * dt
                dv = dv + dR @ a * dt
                dR = dR @ so3_exp((held.gyro_radps - bg) * dt)
        t = min(s.t_ns, t1_ns)
        held = s
        if s.t_ns >= t1_ns:
            break
    if held is not None and t < t1_ns:
        dt = (t1_ns - t) * 1e-9
        a = held.accel_mps2
        dp = dp + dv * dt + 0.5 * dR @ a * dt * dt
        dv = dv + dR @ a * dt
        dR = dR @ so3_exp((held.gyro_radps - bg) * dt)
    return _Preint((t1_ns - t0_ns) * 1e-9, dR, dv, dp)


def _sfm(frames: Sequence[tuple[int, np.ndarray, np.ndarray]], focal_px: float, cfg: MovingInitConfig
         ) -> tuple[list[np.ndarray], dict[int, np.ndarray]] | None:
    """Up-to-scale camera poses T_c0_ci (one per frame) and points in c0 from normalised tracks."""
    thr = cfg.max_reprojection_px / focal_px
    ids0, n0 = frames[0][1], frames[0][2]
    # SfM pair: the first keyframe and the last one with enough parallax and common tracks.
    pair = None
    for j in range(len(frames) - 1, 0, -1):
        common, ia, ib = np.intersect1d(ids0, frames[j][1], return_indices=True)
        if len(common) < cfg.min_tracks:
            continue
        par = np.median(np.linalg.norm(n0[ia] - frames[j][2][ib], axis=1)) * focal_px
        if par >= cfg.min_parallax_px:
            pair = (j, common, ia, ib)
            break
    if pair is None:
        return None
    j, common, ia, ib = pair
    a, b = n0[ia].astype(np.float64), frames[j][2][ib].astype(np.float64)
    E, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
    if E is None or E.shape != (3, 3):
        return None
    _, R_j0, t_j0, mask2 = cv2.recoverPose(E, a, b, np.eye(3), mask=mask)
    inl = mask2.ravel() > 0
    if inl.sum() < cfg.min_tracks // 2:
        return None
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = np.hstack([R_j0, t_j0.reshape(3, 1)])
    Xh = cv2.triangulatePoints(P0, P1, a[inl].T, b[inl].T)
    Xc0 = (Xh[:3] / Xh[3]).T
    depth1 = (Xc0 @ R_j0.T + t_j0.reshape(1, 3))[:, 2]
    good = (Xc0[:, 2] > 0) & (depth1 > 0)
    points = {int(t): p for t, p, g in zip(common[inl], Xc0, good, strict=True) if g}
    if len(points) < cfg.min_tracks // 2:
        return None
    # Every keyframe by PnP against the points (then triangulate its new tracks with the first frame's rays).
    poses: list[np.ndarray] = []
    for _t, ids, nrm in frames:
        sel = [(k, p) for k, p in enumerate(ids.tolist()) if p in points]
        if len(sel) < 6:
            return None
        obj = np.array([points[p] for _, p in sel])
        img = nrm[[k for k, _ in sel]].astype(np.float64)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, np.eye(3), None, reprojectionError=thr,
                                                     iterationsCount=100, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inliers is None or len(inliers) < 6:
            return None
        R_ci_c0 = cv2.Rodrigues(rvec)[0]
        T = np.eye(4)
        T[:3, :3] = R_ci_c0.T
        T[:3, 3] = -R_ci_c0.T @ tvec.ravel()
        poses.append(T)  # T_c0_ci
    return poses, points


def _estimate_gyro_bias(R_c0_b: list[np.ndarray], imu: Sequence[ImuSample], t_ns: np.ndarray) -> np.ndarray:
    """Gauss–Newton on Σ‖log(ΔR_ij(bg)ᵀ R_biᵀ R_bj)‖² with numerical Jacobians (3 extra integrations per pair)."""
    bg = np.zeros(3)
    for _ in range(3):
        H, g = np.zeros((3, 3)), np.zeros(3)
        for i in range(len(t_ns) - 1):
            R_rel = R_c0_b[i].T @ R_c0_b[i + 1]
            d0 = _preintegrate(imu, int(t_ns[i]), int(t_ns[i + 1]), bg).dR
            r0 = so3_log(d0.T @ R_rel)
            J = np.zeros((3, 3))
            eps = 1e-4
            for k in range(3):
                e = np.zeros(3)
                e[k] = eps
                dk = _preintegrate(imu, int(t_ns[i]), int(t_ns[i + 1]), bg + e).dR
                J[:, k] = (so3_log(dk.T @ R_rel) - r0) / eps
            H += J.T @ J
            g += J.T @ r0
        bg = bg - np.linalg.solve(H + 1e-9 * np.eye(3), g)
    return bg


def _tangent_basis(g: np.ndarray) -> np.ndarray:
    a = g / np.linalg.norm(g)
    tmp = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(a, tmp)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(a, b1)], axis=1)  # (3, 2)


def _align(R_c0_b: list[np.ndarray], p_c0_c: list[np.ndarray], p_body_cam: np.ndarray, pre: list[_Preint],
           gravity_mps2: float) -> tuple[float, np.ndarray, np.ndarray, float, float]:
    """Linear alignment: unknowns x = [v_0..v_{K-1} (c0 frame), g_c0, s]. Returns (s, g, v (K,3), |g_free|,
    standard deviation of s from the fit's residuals)."""
    K = len(R_c0_b)

    def build(g_fixed: np.ndarray | None, basis: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        ng = 3 if g_fixed is None else 2
        n = 3 * K + ng + 1
        rows, rhs = [], []
        for i in range(K - 1):
            dt, Ri = pre[i].dt_s, R_c0_b[i]
            # p_bj - p_bi = v_i dt + ½ g dt² + R_bi α   with p_b = s p_c - R_b p_bc
            A = np.zeros((3, n))
            A[:, 3 * i:3 * i + 3] = np.eye(3) * dt
            A[:, -1] = -(p_c0_c[i + 1] - p_c0_c[i])
            r = -Ri @ pre[i].dp - R_c0_b[i + 1] @ p_body_cam + Ri @ p_body_cam
            # v_j = v_i + g dt + R_bi β
            Bm = np.zeros((3, n))
            Bm[:, 3 * i:3 * i + 3] = -np.eye(3)
            Bm[:, 3 * (i + 1):3 * (i + 1) + 3] = np.eye(3)
            rb = Ri @ pre[i].dv
            if g_fixed is None:
                A[:, 3 * K:3 * K + 3] = 0.5 * dt * dt * np.eye(3)
                Bm[:, 3 * K:3 * K + 3] = -dt * np.eye(3)
            else:
                A[:, 3 * K:3 * K + 2] = 0.5 * dt * dt * basis
                Bm[:, 3 * K:3 * K + 2] = -dt * basis
                r = r - 0.5 * dt * dt * g_fixed
                rb = rb + dt * g_fixed
            rows += [A, Bm]
            rhs += [r, rb]
        return np.vstack(rows), np.concatenate(rhs)

    Am, bm = build(None, None)
    x = np.linalg.lstsq(Am, bm, rcond=None)[0]
    g = x[3 * K:3 * K + 3]
    g_free_norm = float(np.linalg.norm(g))
    g = g / max(g_free_norm, 1e-9) * gravity_mps2
    for _ in range(4):  # refine on the sphere |g| = 9.81
        basis = _tangent_basis(g)
        Am, bm = build(g, basis)
        x = np.linalg.lstsq(Am, bm, rcond=None)[0]
        g = g + basis @ x[3 * K:3 * K + 2]
        g = g / np.linalg.norm(g) * gravity_mps2
    Am, bm = build(g, _tangent_basis(g))
    x, *_ = np.linalg.lstsq(Am, bm, rcond=None)
    v = x[:3 * K].reshape(K, 3)
    # Standard deviation of the scale from the fit itself: residual variance times (AᵀA)⁻¹.
    dof = max(Am.shape[0] - Am.shape[1], 1)
    sigma2 = float(np.sum((Am @ x - bm) ** 2)) / dof
    cov = np.linalg.pinv(Am.T @ Am)
    s_std = float(np.sqrt(max(sigma2 * cov[-1, -1], 0.0)))
    return float(x[-1]), g, v, g_free_norm, s_std


def acceleration_excitation(samples: Sequence[ImuSample]) -> float:
    """RMS variation of the specific force over ``samples``, each rotated by the gyro into the first sample's frame
    [m/s²]. Gravity is constant in that frame and cancels, so this is the variation of the kinematic acceleration,
    whatever its direction (the spread of |a| misses horizontal acceleration: it changes |a - g| to second order)."""
    R = np.eye(3)
    rotated = np.empty((len(samples), 3))
    for i, s in enumerate(samples):
        rotated[i] = R @ s.accel_mps2
        if i + 1 < len(samples):
            R = R @ so3_exp(s.gyro_radps * (samples[i + 1].t_ns - s.t_ns) * 1e-9)
    return float(np.sqrt(np.mean(np.sum((rotated - rotated.mean(axis=0)) ** 2, axis=1))))


def align_visual_inertial(frames: Sequence[tuple[int, np.ndarray, np.ndarray]], imu: Sequence[ImuSample],
                          T_body_cam: np.ndarray, focal_px: float, config: MovingInitConfig | None = None,
                          gravity_mps2: float = GRAVITY_MPS2) -> tuple[MovingInit | None, str]:
    """Run the moving-start initialisation on keyframes ``(t_ns, ids, norm)`` and the IMU samples covering them.

    Returns (result, reason); result is None with the reason when scale or gravity is not (yet) observable."""
    cfg = config or MovingInitConfig()
    if len(frames) < 3:
        return None, "too few keyframes"
    t_ns = np.array([f[0] for f in frames], dtype=np.int64)
    if (t_ns[-1] - t_ns[0]) * 1e-9 < cfg.min_window_s:
        return None, "window too short"
    if not imu or imu[0].t_ns > t_ns[0] or imu[-1].t_ns < t_ns[-1] - 100_000_000:
        # A keyframe interval without its IMU would miss gravity for that long (a velocity error of g·Δt).
        return None, "the IMU does not cover the window"
    window = [s for s in imu if t_ns[0] <= s.t_ns <= t_ns[-1]]
    if len(window) < 10:
        return None, "no IMU in the window"
    excitation = acceleration_excitation(window)
    if excitation < cfg.min_accel_excitation_mps2:
        return None, f"insufficient acceleration (RMS {excitation:.2f} m/s²): scale unobservable"
    sfm = _sfm(frames, focal_px, cfg)
    if sfm is None:
        return None, SFM_FAILED + " (parallax or tracks)"
    T_c0_c, points = sfm
    R_bc, p_bc = T_body_cam[:3, :3], T_body_cam[:3, 3]
    R_c0_b = [T[:3, :3] @ R_bc.T for T in T_c0_c]
    p_c0_c = [T[:3, 3] for T in T_c0_c]
    bg = _estimate_gyro_bias(R_c0_b, imu, t_ns)
    if not np.all(np.isfinite(bg)) or np.linalg.norm(bg) > 0.2:
        return None, f"implausible gyro bias {np.round(bg, 3)}"
    pre = [_preintegrate(imu, int(t_ns[i]), int(t_ns[i + 1]), bg) for i in range(len(t_ns) - 1)]
    s, g_c0, v_c0, g_free, s_std = _align(R_c0_b, p_c0_c, p_bc, pre, gravity_mps2)
    if not np.isfinite(s) or s <= 0:
        return None, f"non-positive scale {s:.3g}"
    if abs(g_free / gravity_mps2 - 1.0) > cfg.max_gravity_norm_error:
        return None, f"inconsistent gravity norm {g_free:.2f} m/s²"
    if not np.isfinite(s_std) or s_std > cfg.max_scale_rel_std * s:
        return None, f"scale not observable yet ({s:.3g} ± {s_std:.2g} from the fit's residuals)"
    # World = c0 rotated so that gravity points along -z; origin at the first body.
    down = g_c0 / np.linalg.norm(g_c0)
    z_c0 = -down
    ref = R_c0_b[0][:, 0]  # keep the first body's x axis as world x (projected)
    x_c0 = ref - z_c0 * (ref @ z_c0)
    if np.linalg.norm(x_c0) < 1e-3:
        ref = R_c0_b[0][:, 1]
        x_c0 = ref - z_c0 * (ref @ z_c0)
    x_c0 /= np.linalg.norm(x_c0)
    R_w_c0 = np.stack([x_c0, np.cross(z_c0, x_c0), z_c0])
    p_b = [s * p - R @ p_bc for p, R in zip(p_c0_c, R_c0_b, strict=True)]
    origin = p_b[0]
    Ts = np.zeros((len(t_ns), 4, 4))
    for i in range(len(t_ns)):
        Ts[i] = np.eye(4)
        Ts[i, :3, :3] = R_w_c0 @ R_c0_b[i]
        Ts[i, :3, 3] = R_w_c0 @ (p_b[i] - origin)
    v_w = v_c0 @ R_w_c0.T
    pts = {k: R_w_c0 @ (s * p - origin) for k, p in points.items()}
    return MovingInit(t_ns, Ts, v_w, bg, s, g_c0, pts), "ok"
