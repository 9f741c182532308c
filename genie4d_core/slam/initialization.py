"""Visual-inertial initialisation for a moving start: up-to-scale monocular SfM over the window's frames on the
gyro's rotations (two-point translation, linear positions, a small bundle adjustment), gyro bias from rotation
consistency, then a linear alignment anchored at the first frame with preintegrated IMU for gravity, metric scale and
velocities (the VINS-Mono / ORB-SLAM3 inertial-init idea, written here from the equations), refined on the gravity
sphere, and refused when the IMU does not cover the window, the excitation is too low or the scale's own fit calls
it noise.

Frames: ``c0`` is the first keyframe's camera frame (the SfM reference); body = IMU; world z up. Static starts are in
:mod:`genie4d_core.slam.imu` (``static_initialise``).
"""
from __future__ import annotations

import bisect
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
    min_parallax_px: float = 8.0
    """Median rotation-compensated parallax between the SfM pair [px] (the rotation comes from the gyro, so the
    translation direction is a linear, two-point problem and a few pixels of true parallax suffice)."""
    min_accel_excitation_mps2: float = 0.2
    """RMS variation of the acceleration over the window (:func:`acceleration_excitation`) below which scale counts
    as unobservable [m/s²]."""
    min_tracks: int = 20
    """Common tracks the SfM pair needs."""
    max_gravity_norm_error: float = 0.15
    """Relative error of the unconstrained gravity norm that still counts as consistent."""
    max_reprojection_px: float = 3.0
    """Inlier threshold for SfM (pair translation, per-frame position) [px]."""
    gyro_rotation_sigma_rad: float = 0.05
    """Prior on the window's gyro-integrated rotations in the SfM bundle adjustment [rad]."""
    accel_bias_prior_sigma_mps2: float = 0.1
    """Prior standard deviation of the accelerometer bias the alignment estimates [m/s²] (0: the bias is left out
    of the alignment, as a zero)."""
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
    accel_bias_mps2: np.ndarray  # (3,) body frame
    scale: float  # metric metres per SfM unit
    gravity_c0: np.ndarray  # (3,) gravity in the c0 frame [m/s²]
    points_world: dict[int, np.ndarray]  # track id -> (3,) metric landmark


@dataclass
class _Preint:
    dt_s: float
    dR: np.ndarray  # noqa: N815 - maths name (ΔR)
    dv: np.ndarray
    dp: np.ndarray
    J_v_ba: np.ndarray  # (3, 3) ∂Δv/∂b_a: Δv(b_a) ≈ Δv + J_v_ba b_a
    J_p_ba: np.ndarray  # (3, 3) ∂Δp/∂b_a


def _preintegrate(samples: Sequence[ImuSample], t0_ns: int, t1_ns: int, bg: np.ndarray) -> _Preint:
    """Zero-order-hold preintegration in numpy over [t0, t1] at accelerometer bias zero, with the Jacobians of Δv and
    Δp with respect to that bias (first order: the bias does not change the gyro's rotations)."""
    dR, dv, dp = np.eye(3), np.zeros(3), np.zeros(3)
    Jv, Jp = np.zeros((3, 3)), np.zeros((3, 3))
    held = None
    t = t0_ns

    def step(a: np.ndarray, w: np.ndarray, dt: float) -> None:
        nonlocal dR, dv, dp, Jv, Jp
        dp = dp + dv * dt + 0.5 * dR @ a * dt * dt
        Jp = Jp + Jv * dt - 0.5 * dR * dt * dt
        dv = dv + dR @ a * dt
        Jv = Jv - dR * dt
        dR = dR @ so3_exp((w - bg) * dt)

    for s in samples:
        if s.t_ns <= t0_ns:
            held = s
            continue
        if held is not None:
            dt = (min(s.t_ns, t1_ns) - t) * 1e-9
            if dt > 0:
                step(held.accel_mps2, held.gyro_radps, dt)
        t = min(s.t_ns, t1_ns)
        held = s
        if s.t_ns >= t1_ns:
            break
    if held is not None and t < t1_ns:
        step(held.accel_mps2, held.gyro_radps, (t1_ns - t) * 1e-9)
    return _Preint((t1_ns - t0_ns) * 1e-9, dR, dv, dp, Jv, Jp)


def _translation_known_rotation(a: np.ndarray, b: np.ndarray, R_ba: np.ndarray, thr: float,
                                rng: np.random.Generator, iterations: int = 200
                                ) -> tuple[np.ndarray, np.ndarray] | None:
    """Unit translation t (b's frame) between two views with known rotation ``R_ba`` from normalised points a, b:
    the epipolar constraint ``b·(t × R a) = 0`` is linear in t (``(R a × b)·t = 0``), so two points fix it. RANSAC
    over pairs, least squares on the inliers. Returns (t, inlier mask) or None."""
    ah = np.concatenate([a, np.ones((len(a), 1))], axis=1) @ R_ba.T
    bh = np.concatenate([b, np.ones((len(b), 1))], axis=1)
    rows = np.cross(ah, bh)  # (N, 3): rows · t = 0
    norms = np.linalg.norm(rows, axis=1) + 1e-12
    best = None
    for _ in range(iterations):
        i, j = rng.choice(len(a), 2, replace=False)
        t = np.cross(rows[i], rows[j])
        if np.linalg.norm(t) < 1e-9:
            continue
        t /= np.linalg.norm(t)
        # Distance of b from the epipolar line of a (normalised units), as the threshold is.
        inl = np.abs(rows @ t) / np.linalg.norm(np.cross(t, ah)[:, :2], axis=1).clip(1e-9) < thr
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < 5:
        return None
    _, _, Vt = np.linalg.svd(rows[best] / norms[best, None])
    return Vt[-1], best


def _sfm(frames: Sequence[tuple[int, np.ndarray, np.ndarray]], R_c0_ci: list[np.ndarray], focal_px: float,
         cfg: MovingInitConfig) -> tuple[list[np.ndarray], dict[int, np.ndarray]] | str | None:
    """Up-to-scale camera poses T_c0_ci (one per frame) and points in c0 from normalised tracks, the rotations
    ``R_c0_ci`` given (integrated gyro, camera frame). With the rotation known, the translation of the SfM pair
    follows linearly from two points and each frame's position linearly from its 2D-3D matches: far more robust on
    the short, slow baselines of a start than a five-point essential matrix (whose translation direction flips or
    tilts when the parallax is a few pixels or movers fill part of the view). A string says why no pair was found;
    None means the geometry did not hold."""
    thr = cfg.max_reprojection_px / focal_px
    rng = np.random.default_rng(0)
    ids0, n0 = frames[0][1], frames[0][2]
    # SfM pair: the first keyframe and the last one that shares enough tracks with it and has enough parallax
    # (rotation-compensated with the gyro).
    pair = None
    best_par = 0.0
    for j in range(len(frames) - 1, 0, -1):
        common, ia, ib = np.intersect1d(ids0, frames[j][1], return_indices=True)
        if len(common) < cfg.min_tracks:
            continue
        R_j0 = R_c0_ci[j].T
        rot = np.concatenate([n0[ia], np.ones((len(ia), 1))], axis=1) @ R_j0.T
        par = np.median(np.linalg.norm(rot[:, :2] / rot[:, 2:3] - frames[j][2][ib], axis=1)) * focal_px
        best_par = max(best_par, float(par))
        if par >= cfg.min_parallax_px:
            pair = (j, common, ia, ib)
            break
    if pair is None:
        return (f"too little parallax ({best_par:.1f} px < {cfg.min_parallax_px:g} px)" if best_par > 0 else
                f"fewer than {cfg.min_tracks} tracks common with the first frame")
    j, common, ia, ib = pair
    a, b = n0[ia].astype(np.float64), frames[j][2][ib].astype(np.float64)
    R_j0 = R_c0_ci[j].T
    sol = _translation_known_rotation(a, b, R_j0, thr, rng)
    if sol is None:
        return None
    t_j0, inl = sol
    if inl.sum() < cfg.min_tracks // 2:
        return None
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    best_points: dict[int, np.ndarray] = {}
    for sign in (1.0, -1.0):  # the sign of t: the one that puts the points in front of both cameras
        P1 = np.hstack([R_j0, sign * t_j0.reshape(3, 1)])
        Xh = cv2.triangulatePoints(P0, P1, a[inl].T, b[inl].T)
        Xc0 = (Xh[:3] / Xh[3]).T
        depth1 = (Xc0 @ R_j0.T + sign * t_j0.reshape(1, 3))[:, 2]
        good = (Xc0[:, 2] > 0) & (depth1 > 0)
        if good.sum() > len(best_points):
            best_points = {int(t): p for t, p, g in zip(common[inl], Xc0, good, strict=True) if g}
    points = best_points
    if len(points) < cfg.min_tracks // 2:
        return None
    # Every frame's position, linear in t_i with the rotation known: x_i × (R_i0 X + t_i) = 0; one re-fit without
    # the points farther than the threshold.
    poses: list[np.ndarray] = []
    for (_t, ids, nrm), R_c0_c in zip(frames, R_c0_ci, strict=True):
        sel = [(k, p) for k, p in enumerate(ids.tolist()) if p in points]
        if len(sel) < 6:
            return None
        X = np.array([points[p] for _, p in sel]) @ R_c0_c  # R_i0 X  (R_i0 = R_c0_ciᵀ)
        x = np.concatenate([nrm[[k for k, _ in sel]], np.ones((len(sel), 1))], axis=1)
        keep = np.ones(len(sel), bool)
        for _ in range(2):
            # x × (R X + t) = 0  ->  [x]× t = -x × R X
            Ax = np.stack([np.cross(x[keep], e) for e in np.eye(3)], axis=2).reshape(-1, 3)
            rhs = -np.cross(x[keep], X[keep]).reshape(-1)
            t_i = np.linalg.lstsq(Ax, rhs, rcond=None)[0]
            pc = X + t_i
            err = np.linalg.norm(pc[:, :2] / np.maximum(pc[:, 2:3], 1e-6) - x[:, :2], axis=1)
            keep = (err < thr) & (pc[:, 2] > 0)
            if keep.sum() < 6:
                return None
        T = np.eye(4)
        T[:3, :3] = R_c0_c
        T[:3, 3] = -R_c0_c @ t_i
        poses.append(T)  # T_c0_ci
    return _refine(frames, poses, points, R_c0_ci, j, focal_px, cfg)


def _refine(frames: Sequence[tuple[int, np.ndarray, np.ndarray]], poses: list[np.ndarray],
            points: dict[int, np.ndarray], R_c0_ci: list[np.ndarray], j_pair: int, focal_px: float,
            cfg: MovingInitConfig) -> tuple[list[np.ndarray], dict[int, np.ndarray]]:
    """Visual bundle adjustment of the window (GTSAM, Huber on pixels): the gyro rotations enter as priors of
    ``gyro_rotation_sigma_rad`` (a start's unknown gyro bias turns them by a fraction of a degree), frame 0 stays
    the origin and the SfM pair's distance stays the unit of length. Keeps the linear solution if the solve fails."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    cal = gtsam.Cal3_S2(focal_px, focal_px, 0.0, 0.0, 0.0)
    pix = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.5),
                                         gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    rs = cfg.gyro_rotation_sigma_rad
    for i, (T, R) in enumerate(zip(poses, R_c0_ci, strict=True)):
        values.insert(X(i), gtsam.Pose3(T))
        sig = np.array([rs, rs, rs, 1e3, 1e3, 1e3]) if i else np.full(6, 1e-6)
        graph.add(gtsam.PriorFactorPose3(X(i), gtsam.Pose3(gtsam.Rot3(R), T[:3, 3]),
                                         gtsam.noiseModel.Diagonal.Sigmas(sig)))
    base = float(np.linalg.norm(poses[j_pair][:3, 3] - poses[0][:3, 3]))
    graph.add(gtsam.RangeFactorPose3(X(0), X(j_pair), base, gtsam.noiseModel.Isotropic.Sigma(1, 1e-4 * base)))
    for tid, pt in points.items():
        values.insert(L(tid), gtsam.Point3(pt))
        graph.add(gtsam.PriorFactorPoint3(L(tid), gtsam.Point3(pt), gtsam.noiseModel.Isotropic.Sigma(
            3, 10.0 * max(float(np.linalg.norm(pt)), base))))  # keeps a point seen once determinate
    for i, (_t, ids, nrm) in enumerate(frames):
        for k, tid in enumerate(ids.tolist()):
            if tid in points:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(np.asarray(nrm[k], float) * focal_px, pix, X(i),
                                                               L(tid), cal, False, False))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(10)
    try:
        est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError:
        return poses, points
    return ([est.atPose3(X(i)).matrix() for i in range(len(poses))],
            {tid: np.asarray(est.atPoint3(L(tid))) for tid in points})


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


def _align(R_c0_b: list[np.ndarray], p_c0_c: list[np.ndarray], p_body_cam: np.ndarray, pre0: list[_Preint],
           gravity_mps2: float, accel_bias_prior_sigma_mps2: float = 0.0
           ) -> tuple[float, np.ndarray, np.ndarray, float, float, np.ndarray]:
    """Linear alignment anchored at the first frame: for every frame j > 0,
    ``p_bj - p_b0 = v_0 Δt_0j + ½ g Δt_0j² + R_b0 α_0j(b_a)`` with ``p_b = s p_c - R_b p_bc`` (``pre0[j-1]``: the
    preintegration from frame 0 to frame j, ``α(b_a) = α + J_p b_a``). Unknowns x = [v_0 (c0 frame), g_c0, s, b_a
    (body)].

    The accelerometer bias: on slow motion (hand-held, accelerations of a few tenths of m/s²) a bias of a few
    hundredths is a tenth of the signal, and leaving it out puts that error into the scale and the velocities
    (10-20 % at 0.05 m/s² on a slow hand-held window). It is estimated under a zero-mean prior of
    ``accel_bias_prior_sigma_mps2`` (0: left out), weighted against the residual level of the fit without it; the
    rotation over the window separates it from gravity, the prior holds it where the window does not.

    Anchoring at frame 0 instead of chaining consecutive frames is what keeps the scale unbiased: s multiplies the SfM
    displacement, which is noisy; between frames a tenth of a second apart that noise is of the displacement's own
    size and least squares shrinks s towards 0 (errors in variables: the chained form gave 0.56-0.84 of the true
    scale on hand-held motion), while the displacements from frame 0 grow with time and the noise does not.

    Returns (s, g, v (K, 3) from v_0 and the preintegrated velocity changes, |g_free|, standard deviation of s from
    the fit's residuals, b_a (3,))."""
    K = len(R_c0_b)
    R0 = R_c0_b[0]

    def build(g_fixed: np.ndarray | None, basis: np.ndarray | None,
              bias_weight: float) -> tuple[np.ndarray, np.ndarray]:
        ng = 3 if g_fixed is None else 2
        nb = 3 if bias_weight > 0 else 0
        i_s = 3 + ng
        A = np.zeros((3 * (K - 1) + nb, 3 + ng + 1 + nb))
        r = np.zeros(3 * (K - 1) + nb)
        for j in range(1, K):
            dt = pre0[j - 1].dt_s
            rows = slice(3 * (j - 1), 3 * j)
            A[rows, 0:3] = np.eye(3) * dt
            A[rows, i_s] = -(p_c0_c[j] - p_c0_c[0])
            r[rows] = -R0 @ pre0[j - 1].dp - R_c0_b[j] @ p_body_cam + R0 @ p_body_cam
            if g_fixed is None:
                A[rows, 3:6] = 0.5 * dt * dt * np.eye(3)
            else:
                A[rows, 3:5] = 0.5 * dt * dt * basis
                r[rows] -= 0.5 * dt * dt * g_fixed
            if nb:
                A[rows, i_s + 1:] = R0 @ pre0[j - 1].J_p_ba
        if nb:  # the prior b_a ~ N(0, sigma²), in the residuals' units
            A[-3:, i_s + 1:] = np.eye(3) * bias_weight
        return A, r

    def solve(bias_weight: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
        Am, bm = build(None, None, bias_weight)
        x = np.linalg.lstsq(Am, bm, rcond=None)[0]
        g = x[3:6]
        g_free_norm = float(np.linalg.norm(g))
        g = g / max(g_free_norm, 1e-9) * gravity_mps2
        for _ in range(4):  # refine on the sphere |g| = 9.81
            basis = _tangent_basis(g)
            Am, bm = build(g, basis, bias_weight)
            x = np.linalg.lstsq(Am, bm, rcond=None)[0]
            g = g + basis @ x[3:5]
            g = g / np.linalg.norm(g) * gravity_mps2
        Am, bm = build(g, _tangent_basis(g), bias_weight)
        x, *_ = np.linalg.lstsq(Am, bm, rcond=None)
        return x, g, g_free_norm, Am, bm

    x, g, g_free_norm, Am, bm = solve(0.0)
    n_fit = 3 * (K - 1)
    dof = max(n_fit - Am.shape[1], 1)
    sigma_fit = float(np.sqrt(np.sum((Am @ x - bm) ** 2) / dof))
    ba = np.zeros(3)
    if accel_bias_prior_sigma_mps2 > 0:
        x, g, g_free_norm, Am, bm = solve(max(sigma_fit, 1e-6) / accel_bias_prior_sigma_mps2)
        ba = x[6:9]
    v0 = x[0:3]
    v = np.array([v0] + [v0 + g * pre0[j - 1].dt_s + R0 @ (pre0[j - 1].dv + pre0[j - 1].J_v_ba @ ba)
                         for j in range(1, K)])
    # Standard deviation of the scale from the fit itself: residual variance times (AᵀA)⁻¹.
    sigma2 = float(np.sum((Am[:n_fit] @ x - bm[:n_fit]) ** 2)) / dof
    cov = np.linalg.pinv(Am.T @ Am)
    s_std = float(np.sqrt(max(sigma2 * cov[5, 5], 0.0)))
    return float(x[5]), g, v, g_free_norm, s_std, ba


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
    # From the reading in force at the first frame on: every preintegration below starts there (a scan of the whole
    # IMU history per frame and per pass cost more than the rest of an attempt).
    imu = list(imu)
    imu = imu[max(bisect.bisect_right([s.t_ns for s in imu], int(t_ns[0])) - 1, 0):]
    window = [s for s in imu if t_ns[0] <= s.t_ns <= t_ns[-1]]
    if len(window) < 10:
        return None, "no IMU in the window"
    excitation = acceleration_excitation(window)
    if excitation < cfg.min_accel_excitation_mps2:
        return None, f"insufficient acceleration (RMS {excitation:.2f} m/s²): scale unobservable"
    R_bc, p_bc = T_body_cam[:3, :3], T_body_cam[:3, 3]
    bg = np.zeros(3)
    for _ in range(2):
        # SfM on the gyro's rotations (bias-corrected from the second pass on); the bundle adjustment's rotations
        # follow the images where they disagree with that prior, and the gyro bias is what turns one into the other.
        R_b0_bi = [np.eye(3)] + [_preintegrate(imu, int(t_ns[0]), int(t), bg).dR for t in t_ns[1:]]
        sfm = _sfm(frames, [R_bc.T @ R @ R_bc for R in R_b0_bi], focal_px, cfg)
        if sfm is None or isinstance(sfm, str):
            return None, f"{SFM_FAILED} ({sfm or 'too few consistent tracks'})"
        T_c0_c, points = sfm
        R_c0_b = [T[:3, :3] @ R_bc.T for T in T_c0_c]
        bg = _estimate_gyro_bias(R_c0_b, imu, t_ns)
        if not np.all(np.isfinite(bg)) or np.linalg.norm(bg) > 0.2:
            return None, f"implausible gyro bias {np.round(bg, 3)}"
    p_c0_c = [T[:3, 3] for T in T_c0_c]
    pre0 = [_preintegrate(imu, int(t_ns[0]), int(t_ns[j]), bg) for j in range(1, len(t_ns))]
    s, g_c0, v_c0, g_free, s_std, ba = _align(R_c0_b, p_c0_c, p_bc, pre0, gravity_mps2,
                                              cfg.accel_bias_prior_sigma_mps2)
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
    return MovingInit(t_ns, Ts, v_w, bg, ba, s, g_c0, pts), "ok"
