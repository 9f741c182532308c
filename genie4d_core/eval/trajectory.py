"""Trajectory metrics, evo-style: timestamp association, Umeyama alignment, ATE and RPE (pure numpy, no file I/O).

Conventions (``docs/metrics.md``):

- A trajectory is ``t_ns`` (N,) int64 stamps [ns], ``p_m`` (N, 3) positions [m] of the body in the parent frame and
  ``q_xyzw`` (N, 4) unit quaternions (Hamilton, x y z w) of the body orientation in the parent frame.
- Association pairs every pose of the sparser trajectory with the nearest-in-time pose of the other one, within
  ``max_diff_ns`` (default 0.01 s, evo's default), one-to-one and in time order.
- Alignment maps the estimate into the reference frame: ``p_ref ≈ s · R_ref_est @ p_est + t_ref_est_m`` (Umeyama 1991,
  least squares over the associated positions). ``se3``: s = 1; ``sim3``: s free (monocular systems); ``origin``: the
  first associated estimated pose is moved onto the first reference pose (no fit); ``none``: identity.
- ATE = per-pose ‖p_est_aligned − p_ref‖ [m], reported as RMSE / mean / median / std / min / max.
- RPE compares relative motions over pose pairs (i, j) picked on the reference: ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)``,
  translation error ‖t(E)‖ [m], rotation error angle(R(E)) [deg] (TUM RGB-D benchmark / evo's ``RPE``).

Loading files: :mod:`genie4d_core.eval.trajectory_io`; plots: :mod:`genie4d_core.eval.plot`.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np

from genie4d_core.eval.errors import AlignmentError, AssociationError, DeltaError, TrajectoryInputError
from genie4d_core.geometry.so3 import quat_xyzw_to_matrix
from genie4d_core.types import PoseSample

Alignment = Literal["se3", "sim3", "none", "origin"]
DeltaUnit = Literal["m", "s", "frames"]

DEFAULT_MAX_DIFF_NS = 10_000_000  # 0.01 s, evo's default for associating stamps
MIN_PAIRS_FOR_FIT = 3  # Umeyama needs 3 non-collinear points to fix a rotation
_NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------------------------------- trajectories
def _first_rows(mask: np.ndarray, limit: int = 5) -> str:
    rows = np.flatnonzero(mask)
    shown = ", ".join(str(int(r)) for r in rows[:limit])
    return shown + (f", ... ({len(rows)} rows)" if len(rows) > limit else "")


def _as_stamps_ns(t_ns: Any, name: str) -> np.ndarray:
    """Validate (N,) integer nanosecond stamps, strictly increasing; returns an int64 copy."""
    t = np.asarray(t_ns)
    if t.ndim != 1:
        raise TrajectoryInputError(f"{name}: t_ns must be a 1-D array of N stamps [ns], got shape {t.shape}")
    if t.size == 0:
        raise TrajectoryInputError(f"{name}: the trajectory has no poses (empty t_ns); check the file or the filter "
                                   "that produced it")
    if t.dtype.kind == "f":
        bad = ~np.isfinite(t)
        if bad.any():
            raise TrajectoryInputError(f"{name}: t_ns has NaN/inf at rows {_first_rows(bad)}; drop those poses")
        if np.any(t != np.round(t)):
            raise TrajectoryInputError(
                f"{name}: t_ns must be integer nanoseconds, got fractional values such as {t[t != np.round(t)][0]!r} "
                "(seconds? convert with round(t_s * 1e9), or parse text stamps with "
                "genie4d_core.io.groundtruth.seconds_str_to_ns)")
        t = t.astype(np.int64)
    elif t.dtype.kind in "iu":
        t = t.astype(np.int64)
    else:
        raise TrajectoryInputError(f"{name}: t_ns must be integer nanoseconds, got dtype {t.dtype}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise TrajectoryInputError(
            f"{name}: t_ns must be strictly increasing, but row {k} ({int(t[k])} ns) is not after row {k - 1} "
            f"({int(t[k - 1])} ns); sort the poses by time and drop duplicate stamps")
    return t


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timestamped poses of a body in a parent frame, as arrays (validated, copied; iterate to unpack).

    t_ns: (N,) int64 stamps [ns], strictly increasing.
    p_m: (N, 3) float64 positions of the body in the parent frame [m].
    q_xyzw: (N, 4) float64 unit quaternions x y z w (normalised here), or None for a positions-only trajectory
        (enough for ATE with ``se3`` / ``sim3`` / ``none`` alignment, not for RPE or ``origin`` alignment).
    name: label used in error messages and plots.

    ``t_ns, p_m, q_xyzw = traj`` unpacks the arrays.
    """

    t_ns: np.ndarray
    p_m: np.ndarray
    q_xyzw: np.ndarray | None = None
    name: str = "trajectory"

    def __post_init__(self) -> None:
        name = self.name
        t = _as_stamps_ns(self.t_ns, name)
        n = len(t)
        p = np.array(self.p_m, dtype=float)
        if p.shape != (n, 3):
            raise TrajectoryInputError(f"{name}: p_m must have shape (N, 3) = ({n}, 3) to match t_ns, got {p.shape}")
        bad = ~np.isfinite(p).all(axis=1)
        if bad.any():
            raise TrajectoryInputError(f"{name}: p_m has NaN/inf at rows {_first_rows(bad)}; drop or repair those "
                                       "poses (e.g. frames where tracking was lost)")
        q = None
        if self.q_xyzw is not None:
            q = np.array(self.q_xyzw, dtype=float)
            if q.shape != (n, 4):
                raise TrajectoryInputError(
                    f"{name}: q_xyzw must have shape (N, 4) = ({n}, 4) to match t_ns, got {q.shape}")
            bad = ~np.isfinite(q).all(axis=1)
            if bad.any():
                raise TrajectoryInputError(f"{name}: q_xyzw has NaN/inf at rows {_first_rows(bad)}; drop or repair "
                                           "those poses")
            norm = np.linalg.norm(q, axis=1)
            bad = norm < 1e-9
            if bad.any():
                raise TrajectoryInputError(f"{name}: q_xyzw has zero-norm quaternions at rows {_first_rows(bad)}; "
                                           "a rotation needs a unit quaternion x y z w")
            q = q / norm[:, None]
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "p_m", p)
        object.__setattr__(self, "q_xyzw", q)

    @classmethod
    def from_poses(cls, poses: Sequence[PoseSample], name: str = "trajectory") -> Trajectory:
        """Stack a list of :class:`PoseSample` (time order) into arrays."""
        if len(poses) == 0:
            raise TrajectoryInputError(f"{name}: the trajectory has no poses (empty list)")
        try:
            p = np.array([np.asarray(s.p_parent_m, dtype=float) for s in poses])
            q = np.array([np.asarray(s.quat_xyzw, dtype=float) for s in poses])
        except ValueError as exc:  # ragged: some pose has a position or quaternion of another length
            raise TrajectoryInputError(f"{name}: every PoseSample needs p_parent_m (3,) and quat_xyzw (4,) ({exc})") \
                from None
        return cls(np.array([int(s.t_ns) for s in poses], dtype=np.int64), p, q, name)

    def __len__(self) -> int:
        return len(self.t_ns)

    def __iter__(self) -> Iterator[np.ndarray | None]:
        return iter((self.t_ns, self.p_m, self.q_xyzw))

    @property
    def has_rotation(self) -> bool:
        return self.q_xyzw is not None

    @property
    def R_parent_body(self) -> np.ndarray:
        """(N, 3, 3) rotation matrices of the body in the parent frame."""
        return quat_xyzw_to_matrix(self._require_rotation("R_parent_body"))

    def _require_rotation(self, what: str) -> np.ndarray:
        if self.q_xyzw is None:
            raise TrajectoryInputError(f"{self.name}: {what} needs orientations, but the trajectory has positions "
                                       "only; pass q_xyzw (N, 4)")
        return self.q_xyzw

    def subset(self, idx: np.ndarray) -> Trajectory:
        """The poses at ``idx`` (increasing indices), same name."""
        idx = np.asarray(idx, dtype=np.intp)
        return Trajectory(self.t_ns[idx], self.p_m[idx], None if self.q_xyzw is None else self.q_xyzw[idx],
                          self.name)


TrajectoryLike = Trajectory | Sequence[PoseSample] | tuple[Any, ...]


def as_trajectory(x: TrajectoryLike, name: str = "trajectory") -> Trajectory:
    """A :class:`Trajectory` from one, a list of :class:`PoseSample` or ``(t_ns (N,), p_m (N, 3)[, q_xyzw (N, 4)])``."""
    if isinstance(x, Trajectory):
        return x
    if isinstance(x, np.ndarray):
        raise TrajectoryInputError(f"{name}: got a bare array of shape {x.shape}; pass a tuple (t_ns (N,), "
                                   "p_m (N, 3)[, q_xyzw (N, 4)]) so the stamps are known")
    if isinstance(x, Sequence) and not isinstance(x, str | bytes):
        if len(x) == 0:
            raise TrajectoryInputError(f"{name}: the trajectory has no poses (empty sequence)")
        if all(isinstance(s, PoseSample) for s in x):
            return Trajectory.from_poses(x, name)
        if len(x) in (2, 3) and not any(isinstance(s, PoseSample) for s in x):
            return Trajectory(*x, name=name)
    raise TrajectoryInputError(f"{name}: expected a Trajectory, a list of PoseSample or a tuple (t_ns (N,), "
                               f"p_m (N, 3)[, q_xyzw (N, 4)]), got {type(x).__name__}")


# ---------------------------------------------------------------------------------------------------- association
def _check_max_diff(max_diff_ns: Any) -> int:
    if isinstance(max_diff_ns, bool) or not isinstance(max_diff_ns, int | np.integer) or max_diff_ns < 0:
        raise AssociationError(f"max_diff_ns must be a non-negative integer [ns] (10_000_000 = 0.01 s), "
                               f"got {max_diff_ns!r}")
    return int(max_diff_ns)


def associate(t_est_ns: Any, t_ref_ns: Any, max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
              t_offset_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Match estimated and reference stamps by nearest time; returns ``(idx_est (M,), idx_ref (M,))``.

    t_est_ns, t_ref_ns: (N_est,), (N_ref,) strictly increasing integer stamps [ns].
    max_diff_ns: largest accepted |t_est + t_offset_ns − t_ref| [ns] (default 0.01 s).
    t_offset_ns: constant added to the estimate's stamps before matching (clock offset est → ref).

    As evo's ``associate_trajectories``: every stamp of the trajectory with fewer poses (the estimate on a tie) takes
    the nearest stamp of the other (the earlier on a tie) and keeps it if within ``max_diff_ns``. Unlike evo, the
    result is one-to-one: where two stamps claim the same partner (only possible when the sparser trajectory has
    stamps closer than 2·max_diff_ns), the closer one keeps it. Both index arrays are strictly increasing; M may be 0.
    """
    t_est = _as_stamps_ns(t_est_ns, "est") + int(t_offset_ns)
    t_ref = _as_stamps_ns(t_ref_ns, "ref")
    max_diff = _check_max_diff(max_diff_ns)
    est_is_base = len(t_est) <= len(t_ref)
    base, other = (t_est, t_ref) if est_is_base else (t_ref, t_est)
    k = np.searchsorted(other, base, side="right")  # first other stamp after each base stamp
    hi = np.minimum(k, len(other) - 1)
    lo = np.maximum(k - 1, 0)
    d_hi = np.abs(other[hi] - base)
    d_lo = np.abs(other[lo] - base)
    take_hi = d_hi < d_lo
    j = np.where(take_hi, hi, lo)
    d = np.where(take_hi, d_hi, d_lo)
    keep = d <= max_diff
    i, j, d = np.flatnonzero(keep), j[keep], d[keep]
    if len(j) > 1 and np.any(j[1:] == j[:-1]):
        order = np.lexsort((i, d, j))  # by partner, then time difference, then own index
        first = np.ones(len(order), dtype=bool)
        first[1:] = j[order][1:] != j[order][:-1]
        sel = np.sort(order[first])
        i, j = i[sel], j[sel]
    i, j = i.astype(np.intp), j.astype(np.intp)
    return (i, j) if est_is_base else (j, i)


def _span_s(t: np.ndarray) -> str:
    return f"[{t[0] / _NS_PER_S:.3f}, {t[-1] / _NS_PER_S:.3f}] s"


def _label(traj: Trajectory, role: str) -> str:
    return role if traj.name in (role, "trajectory") else f"{role} '{traj.name}'"


def _associate_checked(est: Trajectory, ref: Trajectory, max_diff_ns: int, t_offset_ns: int,
                       min_pairs: int, why: str) -> tuple[np.ndarray, np.ndarray]:
    idx_est, idx_ref = associate(est.t_ns, ref.t_ns, max_diff_ns, t_offset_ns)
    if len(idx_est) < min_pairs:
        le, lr = _label(est, "est"), _label(ref, "ref")
        raise AssociationError(
            f"only {len(idx_est)} of the {len(est)} {le} poses and {len(ref)} {lr} poses lie within "
            f"{max_diff_ns / _NS_PER_S:g} s of each other; {why} needs at least {min_pairs}. {le} spans "
            f"{_span_s(est.t_ns + int(t_offset_ns))}, {lr} spans {_span_s(ref.t_ns)}: check that both are "
            "stamped on the same clock (pass t_offset_ns for a constant offset), or raise max_diff_ns for sparse "
            "or jittery stamps")
    return idx_est, idx_ref


# ------------------------------------------------------------------------------------------------------ alignment
def umeyama(src: Any, dst: Any, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``dst ≈ s · R @ src + t`` (Umeyama 1991, closed form); returns ``(R, t, s)``.

    src, dst: (N, 3) corresponding points [m], N ≥ 3, not all collinear.
    with_scale: fit s (Sim(3)); else s = 1 (SE(3)).
    R: (3, 3) proper rotation (det +1: the reflection the SVD may give is corrected), t: (3,) [m], s: float.
    """
    x = np.asarray(src, dtype=float)
    y = np.asarray(dst, dtype=float)
    if x.ndim != 2 or x.shape[1:] != (3,) or y.shape != x.shape:
        raise AlignmentError(f"umeyama: src and dst must both have shape (N, 3), got {x.shape} and {y.shape}")
    n = len(x)
    if n < MIN_PAIRS_FOR_FIT:
        raise AlignmentError(f"umeyama: needs at least {MIN_PAIRS_FOR_FIT} point pairs to fix a rotation, got {n}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise AlignmentError("umeyama: src or dst has NaN/inf; drop those points first")
    mu_x, mu_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mu_x, y - mu_y
    var_x = float(np.mean(np.sum(xc * xc, axis=1)))
    cov = yc.T @ xc / n  # (3, 3) Σ_xy of eq. 38
    u, d, vt = np.linalg.svd(cov)
    if var_x <= 0.0 or d[1] <= 1e-12 * d[0]:
        raise AlignmentError(
            f"umeyama: the {n} positions are coincident or collinear (singular values of the covariance "
            f"{d[0]:.3g}, {d[1]:.3g}, {d[2]:.3g}), so no rotation can be fitted; use a trajectory segment that "
            "moves in two directions, or alignment='origin' / 'none'")
    S = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:  # reflection: flip the weakest axis (eq. 43)
        S[2] = -1.0
    R = (u * S) @ vt
    s = float(np.sum(d * S) / var_x) if with_scale else 1.0
    t = mu_y - s * (R @ mu_x)
    return R, t, s


def _check_alignment(alignment: str) -> None:
    if alignment not in get_args(Alignment):
        raise AlignmentError(f"alignment must be one of {get_args(Alignment)}, got {alignment!r} (se3: metric "
                             "systems such as VIO; sim3: monocular; origin: first pose; none: as given)")


def _fit_alignment(est: Trajectory, ref: Trajectory, alignment: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(R_ref_est, t_ref_est_m, s) for associated (equal-length) trajectories."""
    if alignment in ("se3", "sim3"):
        return umeyama(est.p_m, ref.p_m, with_scale=alignment == "sim3")
    if alignment == "origin":
        R_e0 = quat_xyzw_to_matrix(est._require_rotation("alignment='origin'")[0])
        R_r0 = quat_xyzw_to_matrix(ref._require_rotation("alignment='origin'")[0])
        R = R_r0 @ R_e0.T
        return R, ref.p_m[0] - R @ est.p_m[0], 1.0
    return np.eye(3), np.zeros(3), 1.0


def _min_pairs(alignment: str) -> int:
    return MIN_PAIRS_FOR_FIT if alignment in ("se3", "sim3") else 1


# ------------------------------------------------------------------------------------------------------ statistics
def _stats(x: np.ndarray) -> dict[str, float]:
    return {"rmse": float(np.sqrt(np.mean(x * x))), "mean": float(np.mean(x)), "median": float(np.median(x)),
            "std": float(np.std(x)), "min": float(np.min(x)), "max": float(np.max(x))}


def _scalars(obj: object) -> dict[str, Any]:
    return {k: v for k, v in vars(obj).items() if not isinstance(v, np.ndarray)}


# ------------------------------------------------------------------------------------------------------------- ATE
@dataclass(frozen=True, eq=False)
class AteResult:
    """Absolute trajectory error of an estimate against a reference (translation part, metres).

    Scalars: ``rmse_m``, ``mean_m``, ``median_m``, ``std_m``, ``min_m``, ``max_m`` over the ``n_pairs`` associated
    poses; ``scale`` (Sim(3) s, else 1); ``alignment``.
    Alignment: ``R_ref_est`` (3, 3), ``t_ref_est_m`` (3,): ``p_est_aligned = scale · R_ref_est @ p_est + t_ref_est_m``.
    Per pose (M = n_pairs): ``t_ns`` (M,) reference stamps, ``idx_est`` / ``idx_ref`` (M,) indices into the inputs,
    ``p_est_aligned_m`` (M, 3), ``p_ref_m`` (M, 3), ``errors_m`` (M,) = ‖p_est_aligned − p_ref‖.
    """

    alignment: str
    rmse_m: float
    mean_m: float
    median_m: float
    std_m: float
    min_m: float
    max_m: float
    scale: float
    n_pairs: int
    n_est: int
    n_ref: int
    R_ref_est: np.ndarray = field(repr=False)
    t_ref_est_m: np.ndarray = field(repr=False)
    t_ns: np.ndarray = field(repr=False)
    idx_est: np.ndarray = field(repr=False)
    idx_ref: np.ndarray = field(repr=False)
    p_est_aligned_m: np.ndarray = field(repr=False)
    p_ref_m: np.ndarray = field(repr=False)
    errors_m: np.ndarray = field(repr=False)

    @property
    def scale_error(self) -> float:
        """|s − 1| (docs/metrics.md: reported with Sim(3))."""
        return abs(self.scale - 1.0)

    def summary(self) -> str:
        text = (f"ATE ({self.alignment}): rmse {self.rmse_m:.4f} m, mean {self.mean_m:.4f} m, median "
                f"{self.median_m:.4f} m, max {self.max_m:.4f} m over {self.n_pairs} poses")
        return text + (f", scale {self.scale:.4f}" if self.alignment == "sim3" else "")

    def to_dict(self) -> dict[str, Any]:
        """The scalar fields (JSON-ready)."""
        return _scalars(self)


def ate(est: TrajectoryLike, ref: TrajectoryLike, alignment: Alignment = "se3",
        max_diff_ns: int = DEFAULT_MAX_DIFF_NS, t_offset_ns: int = 0) -> AteResult:
    """Absolute trajectory error (docs/metrics.md): associate by time, align, per-pose position error.

    est, ref: :class:`Trajectory`, list of :class:`PoseSample`, or ``(t_ns (N,), p_m (N, 3)[, q_xyzw (N, 4)])``.
    alignment: ``se3`` (metric systems, e.g. VIO), ``sim3`` (monocular; also reports the scale), ``origin`` (first
        associated pose onto the reference's; needs orientations) or ``none``.
    max_diff_ns, t_offset_ns: see :func:`associate`.
    Raises :class:`AssociationError` with fewer than 3 associated poses (1 for ``none`` / ``origin``).
    """
    _check_alignment(alignment)
    est_t, ref_t = as_trajectory(est, "est"), as_trajectory(ref, "ref")
    idx_est, idx_ref = _associate_checked(est_t, ref_t, _check_max_diff(max_diff_ns), t_offset_ns,
                                          _min_pairs(alignment), f"ATE with alignment={alignment!r}")
    e, r = est_t.subset(idx_est), ref_t.subset(idx_ref)
    R, t, s = _fit_alignment(e, r, alignment)
    p_aligned = s * e.p_m @ R.T + t
    err = np.linalg.norm(p_aligned - r.p_m, axis=1)
    st = _stats(err)
    return AteResult(alignment, st["rmse"], st["mean"], st["median"], st["std"], st["min"], st["max"], s,
                     len(err), len(est_t), len(ref_t), R, t, r.t_ns, idx_est, idx_ref, p_aligned, r.p_m, err)


# ------------------------------------------------------------------------------------------------------------- RPE
def _pairs_by_frames(n: int, delta: int, all_pairs: bool) -> np.ndarray:
    if all_pairs:
        i = np.arange(n - delta)
        return np.stack([i, i + delta], axis=1)
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def _nearest_forward(values: np.ndarray, delta: float, tol: float) -> np.ndarray:
    """All pairs (i, j > i) whose ``values[j] − values[i]`` (non-decreasing values) is nearest to delta, within tol."""
    n = len(values)
    i = np.arange(n - 1)
    target = values[i] + delta
    k = np.searchsorted(values, target, side="left")  # first j with values[j] >= target (always > i)
    has_hi = k < n
    has_lo = (k - 1) > i
    # among equal values the earliest index is the nearest one (as argmin over the forward window)
    lo = np.where(has_lo, np.searchsorted(values, values[np.maximum(k - 1, 0)], side="left"), 0)
    lo = np.maximum(lo, i + 1)
    hi = np.minimum(k, n - 1)
    d_lo = np.where(has_lo, np.abs(values[lo] - target), np.inf)
    d_hi = np.where(has_hi, np.abs(values[hi] - target), np.inf)
    j = np.where(d_lo <= d_hi, lo, hi)
    d = np.minimum(d_lo, d_hi)
    keep = d <= tol
    return np.stack([i[keep], j[keep]], axis=1)


def _pairs_by_path(p_ref_m: np.ndarray, delta_m: float, all_pairs: bool, tol_m: float) -> np.ndarray:
    steps = np.linalg.norm(np.diff(p_ref_m, axis=0), axis=1)
    if all_pairs:
        return _nearest_forward(np.concatenate([[0.0], np.cumsum(steps)]), delta_m, tol_m)
    ids = [0]
    travelled = 0.0
    for k, step in enumerate(steps.tolist(), start=1):  # consecutive segments of at least delta_m each
        travelled += step
        if travelled >= delta_m:
            ids.append(k)
            travelled = 0.0
    ids_a = np.asarray(ids)
    return np.stack([ids_a[:-1], ids_a[1:]], axis=1)


def _pairs_by_time(t_ns: np.ndarray, delta_ns: int, all_pairs: bool, tol_ns: float) -> np.ndarray:
    if all_pairs:
        return _nearest_forward(t_ns.astype(float), float(delta_ns), tol_ns)
    ids = [0]
    while True:
        k = int(np.searchsorted(t_ns, t_ns[ids[-1]] + delta_ns, side="left"))
        if k >= len(t_ns):
            break
        ids.append(k)
    ids_a = np.asarray(ids)
    return np.stack([ids_a[:-1], ids_a[1:]], axis=1)


def _rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (...,) angles in [0, π] (atan2 form: accurate near 0 and π)."""
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(0.5 * np.linalg.norm(v, axis=-1), cos)


@dataclass(frozen=True, eq=False)
class RpeResult:
    """Relative pose error over pose pairs (i, j) ``delta`` apart (``unit``: m of reference path, s, or frames).

    Translation [m]: ``trans_rmse_m``, ``trans_mean_m``, ``trans_median_m``, ``trans_std_m``, ``trans_max_m``;
    ``trans_m_per_m`` = trans_mean_m / delta [m/m] for unit ``m`` (drift per metre travelled), ``trans_m_per_s``
    = trans_mean_m / delta [m/s] for unit ``s``, else None.
    Rotation [deg]: ``rot_rmse_deg``, ``rot_mean_deg``, ``rot_median_deg``, ``rot_std_deg``, ``rot_max_deg``.
    ``n_pairs`` = K relative pairs, ``n_associated`` = M associated poses, ``scale`` = Sim(3) s of the alignment.
    Per pair (K): ``pair_idx`` (K, 2) indices into the M associated poses, ``pair_t_ns`` (K, 2) reference stamps,
    ``pair_path_m`` (K,) reference path travelled, ``pair_dt_s`` (K,), ``trans_errors_m`` (K,), ``rot_errors_deg`` (K,).
    ``idx_est`` / ``idx_ref`` (M,): the association, indices into the inputs.
    """

    delta: float
    unit: str
    alignment: str
    all_pairs: bool
    n_pairs: int
    n_associated: int
    scale: float
    trans_rmse_m: float
    trans_mean_m: float
    trans_median_m: float
    trans_std_m: float
    trans_max_m: float
    rot_rmse_deg: float
    rot_mean_deg: float
    rot_median_deg: float
    rot_std_deg: float
    rot_max_deg: float
    trans_m_per_m: float | None
    trans_m_per_s: float | None
    pair_idx: np.ndarray = field(repr=False)
    pair_t_ns: np.ndarray = field(repr=False)
    pair_path_m: np.ndarray = field(repr=False)
    pair_dt_s: np.ndarray = field(repr=False)
    trans_errors_m: np.ndarray = field(repr=False)
    rot_errors_deg: np.ndarray = field(repr=False)
    idx_est: np.ndarray = field(repr=False)
    idx_ref: np.ndarray = field(repr=False)

    def summary(self) -> str:
        drift = ""
        if self.trans_m_per_m is not None:
            drift = f", drift {self.trans_m_per_m:.4f} m/m"
        elif self.trans_m_per_s is not None:
            drift = f", drift {self.trans_m_per_s:.4f} m/s"
        return (f"RPE (delta {self.delta:g} {self.unit}, {self.alignment}): trans rmse {self.trans_rmse_m:.4f} m, "
                f"mean {self.trans_mean_m:.4f} m{drift}; rot rmse {self.rot_rmse_deg:.3f} deg, mean "
                f"{self.rot_mean_deg:.3f} deg over {self.n_pairs} pairs")

    def to_dict(self) -> dict[str, Any]:
        """The scalar fields (JSON-ready)."""
        return _scalars(self)


def _check_delta(delta: Any, unit: str) -> float | int:
    if unit not in get_args(DeltaUnit):
        raise DeltaError(f"unit must be one of {get_args(DeltaUnit)} (metres of reference path, seconds, frames), "
                         f"got {unit!r}")
    if isinstance(delta, bool) or not isinstance(delta, int | float | np.integer | np.floating) \
            or not np.isfinite(delta) or delta <= 0:
        raise DeltaError(f"delta must be a positive finite number of {unit}, got {delta!r}")
    if unit == "frames":
        if float(delta) != int(delta):
            raise DeltaError(f"delta in frames must be a whole number, got {delta!r}")
        return int(delta)
    return float(delta)


def rpe(est: TrajectoryLike, ref: TrajectoryLike, delta: float = 1.0, unit: DeltaUnit = "m",
        alignment: Alignment = "none", max_diff_ns: int = DEFAULT_MAX_DIFF_NS, t_offset_ns: int = 0,
        all_pairs: bool = False, rel_delta_tol: float = 0.1) -> RpeResult:
    """Relative pose error over pose pairs ``delta`` apart, picked on the associated reference poses.

    est, ref: as :func:`ate`, both with orientations.
    delta, unit: ``m`` = metres of reference path travelled (summed over the associated reference poses, as evo with
        ``pairs_from_reference``), ``s`` = seconds of reference time, ``frames`` = associated-pose count.
    all_pairs: False (default, evo's default) → consecutive, non-overlapping pairs: each pair ends at the first pose at
        least delta after its start, the next pair starts there. True → from every pose, the pose whose distance is
        nearest to delta, kept if within ``rel_delta_tol · delta`` (``m`` / ``s``; exact for ``frames``).
    alignment: SE(3) alignment leaves the RPE unchanged (relative motions are invariant to it); ``sim3`` rescales the
        estimate first (monocular systems). Default ``none``.
    max_diff_ns, t_offset_ns: see :func:`associate`.
    """
    _check_alignment(alignment)
    delta_v = _check_delta(delta, unit)
    if isinstance(rel_delta_tol, bool) or not isinstance(rel_delta_tol, int | float | np.integer | np.floating) \
            or not rel_delta_tol >= 0:
        raise DeltaError(f"rel_delta_tol must be a non-negative number, got {rel_delta_tol!r}")
    est_t, ref_t = as_trajectory(est, "est"), as_trajectory(ref, "ref")
    est_t._require_rotation("RPE")
    ref_t._require_rotation("RPE")
    idx_est, idx_ref = _associate_checked(est_t, ref_t, _check_max_diff(max_diff_ns), t_offset_ns,
                                          max(2, _min_pairs(alignment)), f"RPE with alignment={alignment!r}")
    e, r = est_t.subset(idx_est), ref_t.subset(idx_ref)
    R_a, t_a, s = _fit_alignment(e, r, alignment)
    P_R = R_a @ e.R_parent_body  # (M, 3, 3) aligned estimate
    P_p = s * e.p_m @ R_a.T + t_a
    Q_R, Q_p = r.R_parent_body, r.p_m

    m = len(r)
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Q_p, axis=0), axis=1))])
    if unit == "frames":
        pairs = _pairs_by_frames(m, int(delta_v), all_pairs)
    elif unit == "m":
        pairs = _pairs_by_path(Q_p, float(delta_v), all_pairs, rel_delta_tol * float(delta_v))
    else:
        delta_ns = round(float(delta_v) * _NS_PER_S)
        pairs = _pairs_by_time(r.t_ns, delta_ns, all_pairs, rel_delta_tol * delta_ns)
    if len(pairs) == 0:
        raise DeltaError(
            f"RPE delta = {delta_v:g} {unit} selects no pose pair among the {m} associated poses (the reference "
            f"travels {path[-1]:.3f} m over {(r.t_ns[-1] - r.t_ns[0]) / _NS_PER_S:.3f} s); use a smaller delta"
            + (" or a larger rel_delta_tol" if all_pairs else ""))
    i, j = pairs[:, 0], pairs[:, 1]
    # relative motions in the frame of pose i: R_rel = R_i^T R_j, t_rel = R_i^T (p_j - p_i)
    Q_rel_R = np.einsum("kba,kbc->kac", Q_R[i], Q_R[j])
    P_rel_R = np.einsum("kba,kbc->kac", P_R[i], P_R[j])
    Q_rel_t = np.einsum("kba,kb->ka", Q_R[i], Q_p[j] - Q_p[i])
    P_rel_t = np.einsum("kba,kb->ka", P_R[i], P_p[j] - P_p[i])
    # E = Q_rel^-1 P_rel: translation Q_rel_R^T (P_rel_t - Q_rel_t) has the norm of the difference
    trans_err = np.linalg.norm(P_rel_t - Q_rel_t, axis=1)
    rot_err = np.degrees(_rotation_angle_rad(np.einsum("kba,kbc->kac", Q_rel_R, P_rel_R)))
    ts, rs = _stats(trans_err), _stats(rot_err)
    pair_t = np.stack([r.t_ns[i], r.t_ns[j]], axis=1)
    return RpeResult(
        float(delta_v), unit, alignment, bool(all_pairs), len(pairs), m, s,
        ts["rmse"], ts["mean"], ts["median"], ts["std"], ts["max"],
        rs["rmse"], rs["mean"], rs["median"], rs["std"], rs["max"],
        ts["mean"] / float(delta_v) if unit == "m" else None,
        ts["mean"] / float(delta_v) if unit == "s" else None,
        pairs, pair_t, path[j] - path[i], (pair_t[:, 1] - pair_t[:, 0]) / _NS_PER_S, trans_err, rot_err,
        idx_est, idx_ref)
