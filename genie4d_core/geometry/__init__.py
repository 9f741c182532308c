"""Rotations and rigid transforms (numpy). Quaternion order is named in every function: ``xyzw`` or ``wxyz``."""
from genie4d_core.geometry.so3 import (
    T_inverse,
    interpolate_T,
    make_T,
    matrix_to_quat_xyzw,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_matrix,
    quat_xyzw_to_wxyz,
    so3_exp,
    so3_log,
)

__all__ = [
    "T_inverse",
    "interpolate_T",
    "make_T",
    "matrix_to_quat_xyzw",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_matrix",
    "quat_xyzw_to_wxyz",
    "so3_exp",
    "so3_log",
]
