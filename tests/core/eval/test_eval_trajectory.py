"""genie4d_core.eval on synthetic trajectories: exact recovery, noise statistics, association, RPE, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.errors import Genie4DError
from genie4d_core.eval import (
    AlignmentError,
    AssociationError,
    DeltaError,
    Trajectory,
    TrajectoryInputError,
    associate,
    ate,
    load_euroc_trajectory,
    load_trajectory,
    load_tum_trajectory,
    plot_trajectories,
    rpe,
    umeyama,
)
from genie4d_core.geometry.so3 import matrix_to_quat_xyzw, quat_xyzw_to_matrix, quat_xyzw_to_wxyz, so3_exp
from genie4d_core.io.groundtruth import write_euroc_state_csv, write_tum_trajectory
from genie4d_core.types import GroundTruthState, PoseSample

T0_NS = 1_403_715_524_907_143_168  # an EuRoC-like epoch stamp


def smooth_trajectory(n: int = 600, dt_ns: int = 10_000_000, seed: int = 0) -> Trajectory:
    """A smooth 3-D path (sum of sinusoids) with a smoothly varying orientation, stamped every dt_ns."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, n)[:, None]
    freq = rng.uniform(0.5, 2.0, size=(1, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, 3))
    p = 2.0 * np.sin(2 * np.pi * freq * s + phase) + rng.normal(size=(1, 3))
    rotvec = 0.8 * np.sin(2 * np.pi * 0.7 * s + phase)
    q = matrix_to_quat_xyzw(np.array([so3_exp(w) for w in rotvec]))
    return Trajectory(T0_NS + dt_ns * np.arange(n, dtype=np.int64), p, q, "ref")


def transformed(traj: Trajectory, R: np.ndarray, t: np.ndarray, s: float) -> Trajectory:
    """The trajectory seen from a frame in which ``traj = s · R @ est + t``: est = Rᵀ (traj − t) / s."""
    p = (traj.p_m - t) @ R / s
    q = matrix_to_quat_xyzw(R.T @ quat_xyzw_to_matrix(traj.q_xyzw))
    return Trajectory(traj.t_ns, p, q, "est")


@pytest.fixture(scope="module")
def ref() -> Trajectory:
    return smooth_trajectory()


@pytest.fixture(scope="module")
def sim3() -> tuple[np.ndarray, np.ndarray, float]:
    return so3_exp(np.array([0.3, -1.1, 2.0])), np.array([4.0, -2.5, 0.7]), 1.7


# ------------------------------------------------------------------------------------------------------- Umeyama
def test_umeyama_recovers_known_sim3(ref, sim3) -> None:
    R, t, s = sim3
    est = transformed(ref, R, t, s)
    R_f, t_f, s_f = umeyama(est.p_m, ref.p_m, with_scale=True)
    np.testing.assert_allclose(R_f, R, atol=1e-9)
    np.testing.assert_allclose(t_f, t, atol=1e-9)
    assert s_f == pytest.approx(s, abs=1e-9)
    assert np.linalg.det(R_f) == pytest.approx(1.0, abs=1e-12)


def test_umeyama_se3_has_unit_scale(ref, sim3) -> None:
    R, t, _ = sim3
    R_f, t_f, s_f = umeyama(transformed(ref, R, t, 1.0).p_m, ref.p_m, with_scale=False)
    np.testing.assert_allclose(R_f, R, atol=1e-9)
    np.testing.assert_allclose(t_f, t, atol=1e-9)
    assert s_f == 1.0


def test_umeyama_planar_points_rank_two() -> None:
    """Coplanar points (covariance of rank 2): the sign of the third axis comes from det(U)·det(V), not from Σ."""
    rng = np.random.default_rng(3)
    src = np.c_[rng.normal(size=(50, 2)), np.zeros(50)]
    R = so3_exp(np.array([1.2, 0.4, -0.9]))
    dst = 0.5 * src @ R.T + np.array([1.0, 2.0, 3.0])
    R_f, t_f, s_f = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R_f, R, atol=1e-9)
    np.testing.assert_allclose(t_f, [1.0, 2.0, 3.0], atol=1e-9)
    assert s_f == pytest.approx(0.5, abs=1e-12)


def test_umeyama_reflection_gives_a_proper_rotation() -> None:
    """Mirrored points: the unconstrained optimum is a reflection; Umeyama returns the best rotation instead."""
    rng = np.random.default_rng(4)
    src = rng.normal(size=(200, 3)) * [3.0, 2.0, 0.5]
    dst = src * [1.0, 1.0, -1.0]
    R_f, _, s_f = umeyama(src, dst, with_scale=True)
    assert np.linalg.det(R_f) == pytest.approx(1.0, abs=1e-12)
    u, _, vt = np.linalg.svd((dst - dst.mean(0)).T @ (src - src.mean(0)))
    assert np.linalg.det(u @ vt) < 0  # the uncorrected SVD solution is the mirror: the case is exercised
    assert 0.0 < s_f < 1.0
    def residual(R: np.ndarray) -> float:  # with the best translation for R
        return float(np.linalg.norm(s_f * src @ R.T + (dst.mean(0) - s_f * R @ src.mean(0)) - dst))

    best = residual(R_f)
    assert all(residual(R_f @ so3_exp(w)) >= best for w in rng.normal(scale=0.1, size=(20, 3)))


# ----------------------------------------------------------------------------------------------------------- ATE
@pytest.mark.parametrize(("alignment", "scale"), [("sim3", 1.7), ("se3", 1.0)])
def test_ate_zero_after_exact_transform(ref, sim3, alignment, scale) -> None:
    R, t, _ = sim3
    res = ate(transformed(ref, R, t, scale), ref, alignment)
    assert res.rmse_m < 1e-9 and res.max_m < 1e-9
    assert res.n_pairs == len(ref) == res.n_est == res.n_ref
    assert res.scale == pytest.approx(scale, abs=1e-9)
    np.testing.assert_allclose(res.R_ref_est, R, atol=1e-9)
    np.testing.assert_allclose(res.t_ref_est_m, t, atol=1e-9)
    np.testing.assert_allclose(res.p_est_aligned_m, ref.p_m, atol=1e-9)
    assert res.errors_m.shape == (len(ref),) and res.p_ref_m.shape == (len(ref), 3)


def test_ate_alignment_none_and_origin(ref, sim3) -> None:
    R, t, _ = sim3
    est = transformed(ref, R, t, 1.0)
    assert ate(est, ref, "none").rmse_m > 1.0
    res = ate(est, ref, "origin")  # an SE(3)-transformed copy is recovered from its first pose alone
    assert res.rmse_m < 1e-9
    assert ate(ref, ref, "none").rmse_m == 0.0


def test_ate_se3_on_scaled_copy_is_not_zero(ref, sim3) -> None:
    R, t, _ = sim3
    est = transformed(ref, R, t, 1.7)
    assert ate(est, ref, "se3").rmse_m > 0.1
    res = ate(est, ref, "sim3")
    assert res.scale_error == pytest.approx(0.7, abs=1e-9)


@pytest.mark.parametrize("alignment", ["se3", "sim3"])
def test_ate_noise_of_known_sigma(alignment) -> None:
    """Isotropic noise σ per axis: E[ATE²] = σ² (3N − k)/N (k = 6 or 7 fitted parameters) → RMSE ≈ σ√3."""
    ref = smooth_trajectory(n=3000, seed=1)
    sigma = 0.02
    rng = np.random.default_rng(7)
    noisy = Trajectory(ref.t_ns, ref.p_m + rng.normal(scale=sigma, size=ref.p_m.shape), ref.q_xyzw)
    res = ate(noisy, ref, alignment)
    expected = sigma * np.sqrt(3.0)
    assert res.rmse_m == pytest.approx(expected, rel=0.03)  # relative std of the estimate ≈ 0.6 %
    # the error norm is chi-distributed with 3 dof: mean σ·2√(2/π)
    assert res.mean_m == pytest.approx(sigma * 2 * np.sqrt(2 / np.pi), rel=0.03)
    assert res.scale == pytest.approx(1.0, abs=0.01)


def test_ate_with_missing_and_offset_poses(ref, sim3) -> None:
    R, t, s = sim3
    est = transformed(ref, R, t, s)
    rng = np.random.default_rng(2)
    keep = np.sort(rng.choice(len(est), size=len(est) * 2 // 3, replace=False))
    jitter = rng.integers(-3_000_000, 3_000_000, size=len(keep))  # ±3 ms, < half the 10 ms spacing
    est_sub = Trajectory(est.t_ns[keep] + jitter, est.p_m[keep], est.q_xyzw[keep])
    res = ate(est_sub, ref, "sim3")
    np.testing.assert_array_equal(res.idx_ref, keep)
    np.testing.assert_array_equal(res.idx_est, np.arange(len(keep)))
    assert res.rmse_m < 1e-9 and res.scale == pytest.approx(s, abs=1e-9)


def test_ate_accepts_pose_samples_and_tuples(ref) -> None:
    est = Trajectory(ref.t_ns, ref.p_m + np.array([0.1, 0.0, 0.0]), ref.q_xyzw)
    poses = [PoseSample(int(t), p, q) for t, p, q in zip(*est, strict=True)]
    a = ate(poses, ref, "none")
    b = ate((est.t_ns, est.p_m), (ref.t_ns, ref.p_m), "none")  # positions only is enough for ATE
    assert a.rmse_m == pytest.approx(0.1) and b.rmse_m == pytest.approx(0.1)
    assert "ATE (none): rmse 0.1000 m" in a.summary()
    assert a.to_dict()["n_pairs"] == len(ref) and "errors_m" not in a.to_dict()


# --------------------------------------------------------------------------------------------------- association
def test_associate_nearest_within_max_diff() -> None:
    ms = 1_000_000
    ref = np.arange(0, 1000, 10, dtype=np.int64) * ms  # 100 Hz
    est = np.array([1, 14, 26, 39, 109, 209, 211, 305, 1004], dtype=np.int64) * ms
    i_e, i_r = associate(est, ref)
    # 209 and 211 both claim 210 (1 ms each): one-to-one keeps the earlier on a tie; 305 is halfway between 300 and
    # 310: the earlier; 1004 is 14 ms from 990: dropped
    assert i_e.tolist() == [0, 1, 2, 3, 4, 5, 7]
    assert i_r.tolist() == [0, 1, 3, 4, 11, 21, 30]
    i_e2, i_r2 = associate(est, ref, max_diff_ns=0)
    assert len(i_e2) == 0 and len(i_r2) == 0


def test_associate_is_one_to_one_and_ordered() -> None:
    ms = 1_000_000
    ref = np.array([5, 50], dtype=np.int64) * ms
    est = np.array([0, 4, 8, 45], dtype=np.int64) * ms  # ref is sparser: each ref stamp takes its nearest est
    i_e, i_r = associate(est, ref)
    assert i_e.tolist() == [1, 3] and i_r.tolist() == [0, 1]
    i_e, i_r = associate(np.array([4, 6]) * ms, np.array([5, 5000]) * ms)  # both claim 5: the earlier keeps it
    assert i_e.tolist() == [0] and i_r.tolist() == [0]
    i_e, i_r = associate(np.array([3, 6]) * ms, np.array([5, 5000]) * ms)  # the closer keeps it
    assert i_e.tolist() == [1] and i_r.tolist() == [0]
    # symmetric roles: the sparser side drives the matching
    i_r_sw, i_e_sw = associate(ref, est)
    assert i_r_sw.tolist() == [0, 1] and i_e_sw.tolist() == [1, 3]
    rng = np.random.default_rng(5)
    a = np.cumsum(rng.integers(1, 12, size=500)) * ms
    b = np.cumsum(rng.integers(1, 12, size=300)) * ms
    for x, y in ((a, b), (b, a)):
        i, j = associate(x, y)
        assert np.all(np.diff(i) > 0) and np.all(np.diff(j) > 0)
        assert np.all(np.abs(x[i] - y[j]) <= 10 * ms)


def test_associate_time_offset() -> None:
    ms = 1_000_000
    ref = np.arange(100, dtype=np.int64) * 10 * ms
    est = ref[::3] + 250 * ms  # the estimate's clock runs 0.25 s ahead
    assert ate((est, np.zeros((len(est), 3))), (ref, np.zeros((100, 3))), "none", t_offset_ns=-250 * ms).n_pairs == 34
    with pytest.raises(AssociationError, match="same clock"):
        ate((est[:3], np.zeros((3, 3))), (ref[:20], np.zeros((20, 3))), "none")


# ----------------------------------------------------------------------------------------------------------- RPE
def test_rpe_invariant_to_se3_and_zero_for_exact_copies(ref, sim3) -> None:
    R, t, s = sim3
    res = rpe(transformed(ref, R, t, 1.0), ref, delta=1.0, unit="m")
    assert res.trans_rmse_m < 1e-9 and res.rot_rmse_deg < 1e-6
    assert res.n_pairs > 3 and np.all(res.pair_path_m >= 1.0)
    scaled = transformed(ref, R, t, s)
    assert rpe(scaled, ref, 1.0, "m").trans_rmse_m > 0.1
    assert rpe(scaled, ref, 1.0, "m", alignment="sim3").trans_rmse_m < 1e-9


def test_rpe_per_metre_drift_on_a_straight_path() -> None:
    """Scale drift k on a straight line: each pair's error is k × its length, so trans_m_per_m ≈ k."""
    n, k = 1051, 0.02
    p_ref = np.c_[np.linspace(0.0, 10.5, n), np.zeros(n), np.zeros(n)]  # 1 cm steps
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    t = T0_NS + np.arange(n, dtype=np.int64) * 10_000_000
    res = rpe((t, p_ref * (1 + k), q), (t, p_ref, q), delta=1.0, unit="m")
    assert res.n_pairs == 10  # 10.5 m in consecutive pairs of (at least) 1 m
    np.testing.assert_allclose(res.trans_errors_m, k * res.pair_path_m, rtol=1e-9)
    assert res.trans_m_per_m == pytest.approx(k, rel=0.02)
    assert res.trans_m_per_s is None and "drift 0.02" in res.summary()
    all_p = rpe((t, p_ref * (1 + k), q), (t, p_ref, q), delta=1.0, unit="m", all_pairs=True)
    assert all_p.n_pairs in (n - 91, n - 90)  # every pose with a pose 1 m ± 10 % further on
    np.testing.assert_allclose(all_p.pair_path_m[: n - 100], 1.0, atol=1e-9)
    assert np.all(np.abs(all_p.pair_path_m - 1.0) <= 0.1 + 1e-9)


def test_rpe_rotation_drift_frames_and_seconds() -> None:
    """Yaw-only motion with a yaw drift of ε per frame: the relative rotation error over d frames is ε·d."""
    n, eps = 500, np.radians(0.01)
    yaw = np.linspace(0.0, 3.0, n)
    t = T0_NS + np.arange(n, dtype=np.int64) * 10_000_000  # 100 Hz
    p = np.c_[np.cos(yaw), np.sin(yaw), 0.1 * yaw]

    def q_of(angles: np.ndarray) -> np.ndarray:
        return np.c_[np.zeros((len(angles), 2)), np.sin(angles / 2), np.cos(angles / 2)]

    ref = Trajectory(t, p, q_of(yaw))
    est = Trajectory(t, p, q_of(yaw + eps * np.arange(n)))
    res = rpe(est, ref, delta=10, unit="frames")
    np.testing.assert_allclose(res.rot_errors_deg, np.degrees(10 * eps), rtol=1e-6)
    assert res.n_pairs == 49 and np.all(np.diff(res.pair_idx, axis=1) == 10)
    sec = rpe(est, ref, delta=1.0, unit="s")
    np.testing.assert_allclose(sec.pair_dt_s, 1.0)
    np.testing.assert_allclose(sec.rot_errors_deg, np.degrees(100 * eps), rtol=1e-6)
    assert sec.trans_m_per_s == pytest.approx(sec.trans_mean_m) and sec.trans_m_per_m is None
    sec_all = rpe(est, ref, delta=1.0, unit="s", all_pairs=True)
    assert sec_all.n_pairs == n - 90  # nearest to 1 s, within 10 %: up to t = 4.99 s − 0.9 s
    np.testing.assert_allclose(sec_all.pair_dt_s[: n - 100], 1.0)


# ----------------------------------------------------------------------------------------------------- bad input
def _traj(n: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ref = smooth_trajectory(n=max(n, 1))
    return ref.t_ns[:n], ref.p_m[:n], ref.q_xyzw[:n]


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda: Trajectory(np.array([], dtype=np.int64), np.zeros((0, 3))), TrajectoryInputError, "no poses"),
        (lambda: ate([], _traj()), TrajectoryInputError, "no poses"),
        (lambda: Trajectory(_traj()[0], _traj()[1][:-1]), TrajectoryInputError, r"shape \(N, 3\) = \(10, 3\)"),
        (lambda: Trajectory(_traj()[0], _traj()[1], _traj()[2][:, :3]), TrajectoryInputError, "q_xyzw"),
        (lambda: Trajectory(_traj()[0], np.where(np.arange(10)[:, None] == 4, np.nan, _traj()[1])),
         TrajectoryInputError, "NaN/inf at rows 4"),
        (lambda: Trajectory(_traj()[0], _traj()[1], np.zeros((10, 4))), TrajectoryInputError, "zero-norm"),
        (lambda: Trajectory(_traj()[0][::-1], _traj()[1]), TrajectoryInputError, "strictly increasing"),
        (lambda: Trajectory(_traj()[0] / 1e9, _traj()[1]), TrajectoryInputError, "seconds"),
        (lambda: ate(_traj(2), _traj(), "se3"), AssociationError, "needs at least 3"),
        (lambda: ate([PoseSample(0, np.zeros(3), np.array([0, 0, 0, 1.0])), PoseSample(1, np.zeros(2), np.zeros(4))],
                     _traj()), TrajectoryInputError, r"p_parent_m \(3,\)"),
        (lambda: ate(np.zeros((5, 3)), _traj()), TrajectoryInputError, "bare array"),
        (lambda: ate(_traj(), _traj(), "sim4"), AlignmentError, "alignment must be one of"),
        (lambda: ate(_traj(), _traj(), max_diff_ns=0.01), AssociationError, "non-negative integer"),
        (lambda: umeyama(np.zeros((5, 3)), np.zeros((4, 3))), AlignmentError, "same shape|shape"),
        (lambda: umeyama(np.zeros((2, 3)), np.zeros((2, 3))), AlignmentError, "at least 3"),
        (lambda: umeyama(np.c_[np.arange(5.0), np.zeros((5, 2))], np.c_[np.zeros((5, 2)), np.arange(5.0)]),
         AlignmentError, "collinear"),
        (lambda: rpe(_traj()[:2], _traj()), TrajectoryInputError, "orientations"),
        (lambda: rpe(_traj(), _traj(), delta=1000.0), DeltaError, "selects no pose pair"),
        (lambda: rpe(_traj(), _traj(), delta=0), DeltaError, "positive"),
        (lambda: rpe(_traj(), _traj(), delta=1.5, unit="frames"), DeltaError, "whole number"),
        (lambda: rpe(_traj(), _traj(), unit="deg"), DeltaError, "unit must be one of"),
        (lambda: ate(_traj()[:2], _traj(), "origin"), TrajectoryInputError, "orientations"),
    ],
)
def test_bad_input_raises_a_clear_error(make, error, match) -> None:
    with pytest.raises(error, match=match) as info:
        make()
    assert isinstance(info.value, Genie4DError)


# -------------------------------------------------------------------------------------------------- files, plot
def test_loaders_roundtrip_tum_and_euroc(tmp_path, ref) -> None:
    poses = [PoseSample(int(t), p, q) for t, p, q in zip(*ref, strict=True)]
    write_tum_trajectory(tmp_path / "traj.txt", poses)
    states = [GroundTruthState(int(t), p, quat_xyzw_to_wxyz(q), np.zeros(3), np.zeros(3), np.zeros(3))
              for t, p, q in zip(*ref, strict=True)]
    write_euroc_state_csv(tmp_path / "data.csv", states)
    tum = load_tum_trajectory(tmp_path / "traj.txt")
    euroc = load_euroc_trajectory(tmp_path / "data.csv")
    for traj in (tum, euroc, load_trajectory(tmp_path / "data.csv"), load_trajectory(tmp_path / "traj.txt")):
        t_ns, p_m, q_xyzw = traj
        np.testing.assert_array_equal(t_ns, ref.t_ns)
        np.testing.assert_allclose(p_m, ref.p_m, atol=1e-8)
        np.testing.assert_allclose(np.abs(np.sum(q_xyzw * ref.q_xyzw, axis=1)), 1.0, atol=1e-8)
    assert tum.name == "traj" and euroc.name == "data"
    assert ate(tum, euroc, "none").rmse_m < 1e-7


def test_plot_trajectories_writes_png(tmp_path, ref, sim3) -> None:
    R, t, s = sim3
    est = transformed(ref, R, t, s)
    res = ate(est, ref, "sim3")
    out = plot_trajectories(tmp_path / "plots" / "ate.png", ref, res, title="synthetic")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    out2 = plot_trajectories(tmp_path / "ate_arrays.png", ref, (ref.t_ns, ref.p_m + 0.05))
    assert out2.exists()
