"""OdometryCovariance (genie4d_core.slam.covariance) on a landmark world: positive definite, known after the first
marginal, growing over each IMU-only stretch between two marginals; the marginal is taken after the output (refresh)."""
import itertools

import numpy as np
import pytest

from genie4d_core.slam.covariance import OdometryCovariance
from genie4d_core.slam.simulation import LandmarkWorld, LandmarkWorldConfig
from genie4d_core.slam.vio import VioPipeline


@pytest.mark.parametrize("stride", [1, 3])
def test_odometry_covariance_positive_definite_and_grows_between_keyframes(stride: int) -> None:
    world = LandmarkWorld(LandmarkWorldConfig(duration_s=6.0, still_s=1.5, seed=2))
    noise = world.config.imu_noise
    vio = VioPipeline(world.camera, noise)
    cov = OdometryCovariance(vio, noise, keyframe_stride=stride)
    imu, i = world.imu(), 0
    rows = []  # (keyframe index of the anchor, is keyframe, pose cov, twist cov)
    for t_ns, ids, norm in world.tracks():
        while i < len(imu) and imu[i].t_ns <= t_ns:
            vio.add_imu(imu[i])
            cov.add_imu(imu[i])
            i += 1
        out = vio.add_tracks(t_ns, ids, norm)
        if out is None or out.T_world_body is None:
            continue
        c = cov.for_output(out, imu[i - 1].gyro_radps)
        anchor = cov.anchor_keyframe
        cov.refresh()  # as the node does after publishing: the marginal is taken off the odometry's path
        if c is None:  # unknown only until the first marginal
            assert not rows and anchor is None, out
            continue
        rows.append((anchor, out.is_keyframe, *c))
    keyframes = sum(r[1] for r in rows)
    assert len(rows) > 50 and keyframes / stride - 2 <= cov.counts["marginals"] <= keyframes / stride + 2
    assert cov.counts["unknown"] <= 1
    for _, _, pose, twist in rows:
        for P in (pose, twist):
            assert np.allclose(P, P.T, atol=1e-12) and np.linalg.eigvalsh(P).min() > 0
    # Between two marginals the pose is an IMU-only prediction from the anchor keyframe's marginal (the keyframes in
    # between and the one that makes the next marginal due included): the attitude uncertainty grows with every
    # frame (gyro noise only accumulates). Position is not checked frame to frame: with a well-determined velocity
    # its growth over 0.1 s (~1e-7 m²) is below what the rotation-translation correlation of the marginal moves it by.
    stretches: dict[int, list] = {}
    for row in rows:
        stretches.setdefault(row[0], []).append(row)
    checked = 0
    for stretch in stretches.values():
        if len(stretch) < 2:
            continue
        att = [np.trace(r[2][3:, 3:]) for r in stretch]
        assert all(b > a for a, b in itertools.pairwise(att)), att
        checked += 1
    assert checked > 5, checked
    if stride > 1:  # keyframes inside a stretch: they did not get a marginal of their own
        assert any(sum(r[1] for r in s) > 1 for s in stretches.values())
    # global position is unobservable: the odometry's position uncertainty grows over the run
    assert np.trace(rows[-1][2][:3, :3]) > 4 * np.trace(rows[0][2][:3, :3])
