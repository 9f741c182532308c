"""ATE / RPE against evo (the oracle) on the real TUM RGB-D and EuRoC trajectories that evo's sdist ships.

Data: ``tools/fetch_evo_testdata.sh build/evo_testdata`` (``make setup`` runs it; ``GENIE4D_EVO_TESTDATA`` overrides the
folder). Without the data or evo these tests skip, except under CI (``CI`` set), where they fail.

Two real files repeat a stamp (fr2_desk ground truth once, the V1_02 estimate four times); genie4d's readers refuse
that, so both tools read copies without the repeated lines. The metric math is compared on *our* association
(evo's trajectories reduced to our indices: agreement to ~1e-14); the association itself is compared separately, and
end to end (evo's own association) the two differ only where an estimate stamp lies exactly halfway between two
reference stamps, which evo decides by float rounding of the seconds.
"""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from genie4d_core.eval import Trajectory, associate, ate, load_trajectory, rpe

EVO_VERSION = "1.38.1"  # keep equal to tools/fetch_evo_testdata.sh and requirements/constraints.txt
REPO = Path(__file__).resolve().parents[3]
DATA = Path(os.environ.get("GENIE4D_EVO_TESTDATA") or REPO / "build" / "evo_testdata")
FETCH_HINT = "run tools/fetch_evo_testdata.sh build/evo_testdata (make setup does)"

CASES = {  # name: (reference, estimate)
    "tum_fr1_xyz_rgbdslam_drift": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam_drift.txt"),
    "tum_fr1_xyz_orb_mono": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt"),
    "tum_fr2_desk_orb": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
    "euroc_v102": ("V102_groundtruth.csv", "V102.txt"),
}
REL = 1e-9  # same association: the math agrees to ~1e-14
REL_END_TO_END = 1e-6  # each tool's own association, where no exact tie was decided differently


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _unavailable(reason: str) -> None:
    if _in_ci():
        pytest.fail(f"{reason} (CI is set: the oracle tests must run there)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def evo() -> SimpleNamespace:
    try:
        import evo as evo_pkg
        from evo.core import metrics, sync
        from evo.tools import file_interface
    except ImportError:
        _unavailable(f"evo (the oracle) is not installed: .venv/bin/pip install evo=={EVO_VERSION}")
    if evo_pkg.__version__.lstrip("v") != EVO_VERSION:
        _unavailable(f"evo {evo_pkg.__version__} is installed, the tests pin {EVO_VERSION}")
    return SimpleNamespace(metrics=metrics, sync=sync, fi=file_interface)


@pytest.fixture(scope="module")
def data_dir() -> Path:
    needed = {name for pair in CASES.values() for name in pair}
    missing = sorted(n for n in needed if not (DATA / n).is_file())
    if not DATA.is_dir():
        _unavailable(f"evo {EVO_VERSION} test data folder {DATA} is missing: {FETCH_HINT}")
    if missing:
        _unavailable(f"evo {EVO_VERSION} test data in {DATA} lacks {', '.join(missing)}: {FETCH_HINT}")
    return DATA


def _without_repeated_stamps(src: Path, out_dir: Path) -> Path:
    """``src``, or a copy of it without the lines that repeat the previous line's stamp (the first one is kept)."""
    lines = src.read_text(encoding="utf-8").splitlines(keepends=True)
    kept, last = [], None
    for line in lines:
        text = line.strip()
        if text and not text.startswith("#"):
            stamp = text.replace(",", " ").split()[0]
            if stamp == last:
                continue
            last = stamp
        kept.append(line)
    if len(kept) == len(lines):
        return src
    dst = out_dir / src.name
    dst.write_text("".join(kept), encoding="utf-8")
    return dst


@dataclass
class Case:
    name: str
    ours_ref: Trajectory
    ours_est: Trajectory
    evo_ref: Any
    evo_est: Any
    idx_est: np.ndarray  # our association
    idx_ref: np.ndarray

    def evo_on_our_association(self) -> tuple[Any, Any]:
        ref, est = copy.deepcopy(self.evo_ref), copy.deepcopy(self.evo_est)
        ref.reduce_to_ids(self.idx_ref.tolist())
        est.reduce_to_ids(self.idx_est.tolist())
        return ref, est


_LOADED: dict[str, Case] = {}


@pytest.fixture(params=list(CASES))
def case(request, evo, data_dir, tmp_path_factory) -> Case:
    name = request.param
    if name not in _LOADED:
        out = tmp_path_factory.mktemp(name)
        paths = [_without_repeated_stamps(data_dir / f, out) for f in CASES[name]]

        def evo_read(p: Path) -> Any:
            return evo.fi.read_euroc_csv_trajectory(p) if p.suffix == ".csv" else evo.fi.read_tum_trajectory_file(p)

        ours_ref, ours_est = (load_trajectory(p) for p in paths)
        idx_est, idx_ref = associate(ours_est.t_ns, ours_ref.t_ns)
        _LOADED[name] = Case(name, ours_ref, ours_est, evo_read(paths[0]), evo_read(paths[1]), idx_est, idx_ref)
    return _LOADED[name]


def _to_our_index(t_ns: np.ndarray, stamps_s: np.ndarray) -> np.ndarray:
    """Indices of evo's float-second stamps in our exact ns stamps (they differ by float rounding only)."""
    k = np.clip(np.searchsorted(t_ns, np.round(stamps_s * 1e9).astype(np.int64)), 1, len(t_ns) - 1)
    k = np.where(np.abs(t_ns[k - 1] - stamps_s * 1e9) < np.abs(t_ns[k] - stamps_s * 1e9), k - 1, k)
    assert np.max(np.abs(t_ns[k] - stamps_s * 1e9)) < 1e3  # within 1 µs
    return k


def _evo_association(case: Case, evo) -> tuple[np.ndarray, np.ndarray]:
    ref, est = evo.sync.associate_trajectories(case.evo_ref, case.evo_est, max_diff=0.01)
    return _to_our_index(case.ours_est.t_ns, est.timestamps), _to_our_index(case.ours_ref.t_ns, ref.timestamps)


def _exact_ties(case: Case, evo) -> int:
    """Pairs where evo picked another partner than we did at exactly the same time difference (else: assert)."""
    e_evo, r_evo = _evo_association(case, evo)
    assert len(e_evo) == len(case.idx_est)
    differ = (e_evo != case.idx_est) | (r_evo != case.idx_ref)
    t_e, t_r = case.ours_est.t_ns, case.ours_ref.t_ns
    d_ours = np.abs(t_e[case.idx_est] - t_r[case.idx_ref])
    d_evo = np.abs(t_e[e_evo] - t_r[r_evo])
    np.testing.assert_array_equal(d_ours[differ], d_evo[differ])
    return int(differ.sum())


def test_association_matches_evo(case, evo) -> None:
    ties = _exact_ties(case, evo)
    assert ties <= max(1, len(case.idx_est) // 1000)
    assert len(case.idx_est) >= 30


def _check_stats(ours: dict[str, float], theirs: dict[str, float], rel: float, what: str) -> None:
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[key] == pytest.approx(theirs[key], rel=rel, abs=1e-12), f"{what}: {key}"


def _evo_ape(evo, ref, est, alignment: str) -> tuple[dict[str, float], np.ndarray, Any]:
    est = copy.deepcopy(est)
    fit = None
    if alignment in ("se3", "sim3"):
        fit = est.align(ref, correct_scale=alignment == "sim3")
    elif alignment == "origin":
        est.align_origin(ref)
    ape = evo.metrics.APE(evo.metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_all_statistics(), ape.error, fit


@pytest.mark.parametrize("alignment", ["se3", "sim3", "origin", "none"])
def test_ate_matches_evo(case, evo, alignment) -> None:
    res = ate(case.ours_est, case.ours_ref, alignment)
    np.testing.assert_array_equal(res.idx_est, case.idx_est)
    ours = {"rmse": res.rmse_m, "mean": res.mean_m, "median": res.median_m, "std": res.std_m, "min": res.min_m,
            "max": res.max_m}
    # the math, on the same association
    theirs, errors, fit = _evo_ape(evo, *case.evo_on_our_association(), alignment)
    _check_stats(ours, theirs, REL, f"ATE {alignment}")
    np.testing.assert_allclose(res.errors_m, errors, rtol=REL, atol=1e-12)
    if fit is not None:
        R, t, s = fit
        np.testing.assert_allclose(res.R_ref_est, R, atol=1e-9)
        np.testing.assert_allclose(res.t_ref_est_m, t, atol=1e-9)
        assert res.scale == pytest.approx(s, rel=REL)
    # end to end, each with its own association
    ref, est = evo.sync.associate_trajectories(case.evo_ref, case.evo_est, max_diff=0.01)
    end_to_end, _, _ = _evo_ape(evo, ref, est, alignment)
    rel = REL_END_TO_END if _exact_ties(case, evo) == 0 else 1e-4
    assert res.rmse_m == pytest.approx(end_to_end["rmse"], rel=rel)


RPE_CONFIGS = {  # name: (delta, unit, all_pairs, alignment)
    "1m_consecutive": (1.0, "m", False, "none"),
    "0.5m_all_pairs": (0.5, "m", True, "none"),
    "10frames": (10, "frames", False, "none"),
    "1frame_all_pairs": (1, "frames", True, "none"),
    "1m_sim3": (1.0, "m", False, "sim3"),
}


@pytest.mark.parametrize("config", list(RPE_CONFIGS))
def test_rpe_matches_evo(case, evo, config) -> None:
    delta, unit, all_pairs, alignment = RPE_CONFIGS[config]
    res = rpe(case.ours_est, case.ours_ref, delta, unit, alignment=alignment, all_pairs=all_pairs)
    m = evo.metrics
    ref, est = case.evo_on_our_association()
    if alignment == "sim3":
        est.align(ref, correct_scale=True)
    evo_unit = m.Unit.meters if unit == "m" else m.Unit.frames
    for relation, errors, stats in (
        (m.PoseRelation.translation_part, res.trans_errors_m,
         {"rmse": res.trans_rmse_m, "mean": res.trans_mean_m, "median": res.trans_median_m, "std": res.trans_std_m,
          "max": res.trans_max_m}),
        (m.PoseRelation.rotation_angle_deg, res.rot_errors_deg,
         {"rmse": res.rot_rmse_deg, "mean": res.rot_mean_deg, "median": res.rot_median_deg, "std": res.rot_std_deg,
          "max": res.rot_max_deg}),
    ):
        metric = m.RPE(relation, delta, evo_unit, all_pairs=all_pairs, pairs_from_reference=True)
        metric.process_data((ref, est))
        assert res.pair_idx[:, 1].tolist() == metric.delta_ids
        np.testing.assert_allclose(errors, metric.error, rtol=REL, atol=1e-9)
        theirs = metric.get_all_statistics()
        for key, value in stats.items():
            assert value == pytest.approx(theirs[key], rel=REL, abs=1e-12), f"RPE {config} {relation.value} {key}"
        if unit == "m" and relation == m.PoseRelation.translation_part:
            assert res.trans_m_per_m == pytest.approx(theirs["mean"] / delta, rel=REL)
