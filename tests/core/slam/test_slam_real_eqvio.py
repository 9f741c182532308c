"""Real-data check on GTSAM's ``eqvio_processed_30s.csv``: 30 s of EuRoC V1_01_easy (real ADIS16448 IMU, real
feature tracks from EqVIO in normalised coordinates). No ground truth ships with the file, so the checks are physical:
no divergence, a timely initialisation, a plausible path length, and a trajectory inside the Vicon room."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.slam.estimator import EstimatorConfig, Status
from genie4d_core.slam.external import read_eqvio_csv
from genie4d_core.slam.frontend import FrontendConfig
from genie4d_core.slam.vio import VioConfig, VioPipeline
from genie4d_core.types import ImuSample

# EqVIO's tracks are few (12–40 per frame) and their measured noise is ~2 px (variance 3.7 px² in the file's meta).
EQVIO_CONFIG = VioConfig(estimator=EstimatorConfig(pixel_sigma_px=2.0), frontend=FrontendConfig(keyframe_min_tracks=8))


@pytest.fixture(scope="module")
def eqvio_run():
    try:
        rec = read_eqvio_csv()
    except (FileNotFoundError, RuntimeError, OSError) as exc:  # gtsam built without its data files
        pytest.skip(f"eqvio file not available: {exc}")
    vio = VioPipeline(rec.camera, None, EQVIO_CONFIG)
    outs = []
    for s in rec.samples():
        if isinstance(s, ImuSample):
            vio.add_imu(s)
        else:
            o = vio.add_tracks(*s)
            if o is not None:
                outs.append(o)
    return rec, vio, outs


def test_eqvio_file_layout(eqvio_run):
    rec, _, _ = eqvio_run
    assert len(rec.imu) == 6001 and len(rec.frames) == 601
    assert rec.camera.fx == pytest.approx(458.654)
    # The file's camera–IMU extrinsic is EuRoC's cam0 T_BS.
    assert rec.camera.T_body_cam[:3, 3] == pytest.approx([-0.0216401454975, -0.064676986768, 0.00981073058949])


def test_eqvio_tracks_without_divergence(eqvio_run):
    rec, vio, outs = eqvio_run
    report = vio.report()
    t0 = rec.frames[0][0]
    tracked = [o for o in outs if o.status == Status.TRACKING]
    init_time_s = (tracked[0].t_ns - t0) * 1e-9
    P = np.array([o.T_world_body[:3, 3] for o in tracked])
    V = np.array([o.v_world_mps for o in tracked])
    path_m = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))
    extent_m = P.max(axis=0) - P.min(axis=0)
    print(f"\neqvio V1_01 30 s: init after {init_time_s:.2f} s, tracked {len(tracked)}/{len(outs)} frames, "
          f"path {path_m:.2f} m, extent {np.round(extent_m, 2)} m, max speed {np.linalg.norm(V, axis=1).max():.2f} "
          f"m/s, segments {len(report['segments'])}, estimator {report['estimator']}")
    assert report["counts"].get("lost_segments", 0) == 0
    assert init_time_s < 3.0  # the MAV sits still for the first seconds: static initialisation
    assert len(tracked) > 0.9 * len(outs)
    assert np.all(np.isfinite(P)) and np.all(np.isfinite(V))
    assert np.linalg.norm(V, axis=1).max() < 2.5  # V1_01 "easy": < 1 m/s typical
    assert 4.0 < path_m < 20.0
    assert np.all(extent_m < 6.0)  # the Vicon room is about 8 m x 8 m x 4 m; the flight stays within a few metres
    assert np.abs(P[:, 2]).max() < 2.5  # height above the start
    # The accelerometer bias settles at a few tenths of m/s² at most (ADIS16448).
    assert np.linalg.norm(tracked[-1].accel_bias_mps2) < 0.5
