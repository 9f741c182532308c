"""genie4d_core.geometry against GTSAM's rotations (an independent implementation)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from genie4d_core.geometry import (
    T_inverse,
    interpolate_T,
    make_T,
    matrix_to_quat_xyzw,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_matrix,
    quat_xyzw_to_wxyz,
    so3_batch,
    so3_exp,
    so3_log,
)


@pytest.mark.parametrize("w", [[0.3, -1.2, 2.0], [1e-9, 0, 0], [0, np.pi - 1e-7, 0], [0, 0, 0], [2.5, 0.4, -0.3]])
def test_exp_log_quaternion_match_gtsam(w) -> None:
    w = np.asarray(w, float)
    R = so3_exp(w)
    assert np.allclose(R, gtsam.Rot3.Expmap(w).matrix(), atol=1e-12)
    assert np.allclose(so3_log(R), gtsam.Rot3.Logmap(gtsam.Rot3(R)), atol=1e-6)
    q = matrix_to_quat_xyzw(R)
    ref = gtsam.Rot3(R).toQuaternion().coeffs()  # x y z w
    assert np.allclose(q, ref * np.sign(ref[3] if ref[3] != 0 else 1), atol=1e-9) and q[3] >= 0
    assert np.allclose(quat_xyzw_to_matrix(q), R, atol=1e-12)


def test_quaternion_order_conversions_and_batches() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    assert np.allclose(quat_wxyz_to_xyzw(quat_xyzw_to_wxyz(q)), q)
    R = quat_xyzw_to_matrix(q)
    assert R.shape == (5, 3, 3) and np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    back = matrix_to_quat_xyzw(R)
    assert np.allclose(np.abs(np.einsum("ij,ij->i", back, q)), 1.0)
    assert np.allclose(so3_batch.exp(so3_batch.log(R)), R, atol=1e-9)


def test_transforms() -> None:
    T = make_T(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([1.0, -2.0, 0.5]))
    assert np.allclose(T @ T_inverse(T), np.eye(4), atol=1e-12)



def test_interpolate_T_against_gtsam_geodesic() -> None:
    Ta = make_T(so3_exp(np.array([0.1, -0.2, 0.3])), np.array([1.0, 0.0, 0.0]))
    Tb = make_T(so3_exp(np.array([0.5, 0.4, -0.1])), np.array([3.0, 2.0, -1.0]))
    assert np.allclose(interpolate_T(Ta, Tb, 0.0), Ta) and np.allclose(interpolate_T(Ta, Tb, 1.0), Tb)
    mid = interpolate_T(Ta, Tb, 0.25)
    ref = gtsam.Rot3(Ta[:3, :3]).slerp(0.25, gtsam.Rot3(Tb[:3, :3])).matrix()
    assert np.allclose(mid[:3, :3], ref, atol=1e-9)
    assert np.allclose(mid[:3, 3], [1.5, 0.5, -0.25])
