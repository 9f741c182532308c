"""Ground-truth and trajectory files: EuRoC ``state_groundtruth_estimate0/data.csv`` and TUM ``groundtruth.txt``.

EuRoC: ``#timestamp [ns], p_RS_R_x [m] .. z, q_RS_w [] x y z (w first), v_RS_R_x [m s^-1] .. z,
b_w_RS_S_x [rad s^-1] .. z, b_a_RS_S_x [m s^-2] .. z`` (pose of the body/IMU in the reference frame).
TUM: ``timestamp tx ty tz qx qy qz qw`` (float seconds, x y z w), ``#`` comments.
"""
from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from genie4d_core.io.errors import SourceError
from genie4d_core.types import GroundTruthState, PoseSample

EUROC_STATE_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
    "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"

log = logging.getLogger("genie4d.io")
DUPLICATE_POLICIES = ("keep_first", "error")


def _check_order(path: Path, line_no: int, t_ns: int, prev_ns: int | None, on_duplicate: str) -> bool:
    """True to keep the row. Real published files repeat a stamp now and then (TUM fr2_desk, some EuRoC
    estimates): by default the first row of a stamp is kept and the repeat logged; stamps going back are an error."""
    if on_duplicate not in DUPLICATE_POLICIES:
        raise ValueError(f"on_duplicate must be one of {DUPLICATE_POLICIES}, got {on_duplicate!r}")
    if prev_ns is None or t_ns > prev_ns:
        return True
    if t_ns == prev_ns and on_duplicate == "keep_first":
        log.warning("%s line %d: repeated timestamp %d, row skipped", path, line_no, t_ns)
        return False
    what = "repeated" if t_ns == prev_ns else "not increasing"
    raise SourceError(f"line {line_no}: timestamps {what} ({t_ns} after {prev_ns})", path=path)


def _data_rows(path: Path, sep: str | None) -> list[tuple[int, list[str]]]:
    rows = []
    with open(path, encoding="utf-8") as f:
        for line_no, line in enumerate(f, start=1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            rows.append((line_no, [c.strip() for c in line.split(sep)] if sep else line.split()))
    return rows


def read_euroc_state_csv(path: str | Path, on_duplicate: str = "keep_first") -> list[GroundTruthState]:
    """Read an EuRoC state CSV (17 columns; a pose-only CSV with 8 columns gives zero velocity and biases).
    on_duplicate: ``keep_first`` (skip a repeated stamp, logged) or ``error``."""
    path = Path(path)
    states: list[GroundTruthState] = []
    for line_no, cols in _data_rows(path, ","):
        if len(cols) not in (8, 17):
            raise SourceError(f"line {line_no}: expected 17 (or 8) comma-separated columns, got {len(cols)}", path=path)
        try:
            t_ns = int(cols[0])
            v = np.array([float(c) for c in cols[1:]])
        except ValueError as exc:
            raise SourceError(f"line {line_no}: not a number ({exc})", path=path) from None
        if len(cols) == 8:
            v = np.concatenate([v, np.zeros(9)])
        if not _check_order(path, line_no, t_ns, states[-1].t_ns if states else None, on_duplicate):
            continue
        states.append(GroundTruthState(t_ns, v[0:3], v[3:7], v[7:10], v[10:13], v[13:16]))
    if not states:
        raise SourceError("no ground-truth rows", path=path)
    return states


def write_euroc_state_csv(path: str | Path, states: Iterable[GroundTruthState]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(EUROC_STATE_HEADER + "\n")
        for s in states:
            vals = np.concatenate([s.p_world_m, s.quat_world_body_wxyz, s.v_world_mps, s.gyro_bias_radps,
                                   s.accel_bias_mps2])
            f.write(f"{int(s.t_ns)}," + ",".join(f"{x:.9g}" for x in vals) + "\n")


def read_tum_trajectory(path: str | Path, parent_frame: str = "world", child_frame: str = "camera",
                        on_duplicate: str = "keep_first") -> list[PoseSample]:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw``, seconds). on_duplicate as for the EuRoC CSV."""
    path = Path(path)
    poses: list[PoseSample] = []
    for line_no, cols in _data_rows(path, None):
        if len(cols) != 8:
            raise SourceError(f"line {line_no}: expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(cols)}",
                              path=path)
        try:
            t_ns = seconds_str_to_ns(cols[0])
            v = np.array([float(c) for c in cols[1:]])
        except ValueError as exc:
            raise SourceError(f"line {line_no}: not a number ({exc})", path=path) from None
        if not _check_order(path, line_no, t_ns, poses[-1].t_ns if poses else None, on_duplicate):
            continue
        poses.append(PoseSample(t_ns, v[0:3], v[3:7], parent_frame, child_frame))
    if not poses:
        raise SourceError("no trajectory rows", path=path)
    return poses


def write_tum_trajectory(path: str | Path, poses: Iterable[PoseSample]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(TUM_HEADER + "\n")
        for p in poses:
            vals = np.concatenate([p.p_parent_m, p.quat_xyzw])
            f.write(ns_to_seconds_str(p.t_ns) + " " + " ".join(f"{x:.9g}" for x in vals) + "\n")


def ns_to_seconds_str(t_ns: int) -> str:
    """Exact decimal seconds with 9 digits (no float rounding): 1305031102175304000 -> '1305031102.175304000'."""
    t_ns = int(t_ns)
    sign = "-" if t_ns < 0 else ""
    sec, frac = divmod(abs(t_ns), 1_000_000_000)
    return f"{sign}{sec}.{frac:09d}"


def seconds_str_to_ns(text: str) -> int:
    """Parse decimal seconds exactly ('1305031102.175304' -> 1305031102175304000)."""
    text = text.strip()
    sign = -1 if text.startswith("-") else 1
    text = text.lstrip("+-")
    if "e" in text.lower():
        return round(float(text) * 1e9) * sign
    whole, _, frac = text.partition(".")
    if not (whole or frac) or not (whole or "0").isdigit() or (frac and not frac.isdigit()):
        raise ValueError(f"not a timestamp: {text!r}")
    return sign * (int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9]))
