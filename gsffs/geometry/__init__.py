"""Geometry at the floor of gsffs: SE(3), rotations, conventions, cameras, pose errors."""

from gsffs.geometry.camera import PinholeCamera
from gsffs.geometry.conventions import (
    c2w_opencv_to_w2c_opencv,
    c2w_opengl_to_w2c_opencv,
    camera_center,
    invert_pose,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    w2c_opencv_to_c2w_opengl,
)
from gsffs.geometry.pose_error import rotation_error_deg, translation_error
from gsffs.geometry.posefile import read_poses, write_poses
from gsffs.geometry.se3 import (
    apply_transform,
    invert_transform,
    left_update,
    make_transform,
    orthonormalize,
    se3_exp,
    se3_log,
)
from gsffs.geometry.so3 import (
    matrix_to_quat,
    quat_to_matrix,
    skew,
    so3_exp,
    so3_log,
)

__all__ = [
    "PinholeCamera",
    "apply_transform",
    "c2w_opencv_to_w2c_opencv",
    "c2w_opengl_to_w2c_opencv",
    "camera_center",
    "invert_pose",
    "invert_transform",
    "left_update",
    "make_transform",
    "matrix_to_quat",
    "matrix_to_quat_wxyz",
    "orthonormalize",
    "quat_to_matrix",
    "quat_wxyz_to_matrix",
    "read_poses",
    "rotation_error_deg",
    "se3_exp",
    "se3_log",
    "skew",
    "so3_exp",
    "so3_log",
    "translation_error",
    "w2c_opencv_to_c2w_opengl",
    "write_poses",
]
