"""Pose conventions. Internally gsffs keeps world-to-camera 4x4 poses with OpenCV axes
(x right, y down, z forward), as COLMAP does. These functions convert from the others.

NumPy float64 throughout: readers and evaluation work on the CPU in double precision.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gsffs.errors import InputError

# Flip y and z: OpenGL camera axes (x right, y up, z backward) <-> OpenCV (x right, y down, z fwd).
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def invert_pose(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    rot, t = transform[:3, :3], transform[:3, 3]
    out = np.eye(4)
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ t
    return out


def c2w_opengl_to_w2c_opencv(c2w_gl: np.ndarray) -> np.ndarray:
    """NeRF / instant-ngp ``transform_matrix`` -> gsffs world-to-camera (OpenCV axes)."""
    return invert_pose(np.asarray(c2w_gl, dtype=np.float64) @ OPENGL_TO_OPENCV)


def w2c_opencv_to_c2w_opengl(w2c: np.ndarray) -> np.ndarray:
    """gsffs world-to-camera -> NeRF ``transform_matrix`` (camera-to-world, OpenGL axes)."""
    return invert_pose(np.asarray(w2c, dtype=np.float64)) @ OPENGL_TO_OPENCV


def c2w_opencv_to_w2c_opencv(c2w: np.ndarray) -> np.ndarray:
    """7-Scenes ``pose.txt`` (camera-to-world, OpenCV axes) -> gsffs world-to-camera."""
    return invert_pose(np.asarray(c2w, dtype=np.float64))


def camera_center(w2c: np.ndarray) -> np.ndarray:
    """Camera center in world coordinates, -R^T t, for [..., 4, 4] poses."""
    w2c = np.asarray(w2c, dtype=np.float64)
    rot, t = w2c[..., :3, :3], w2c[..., :3, 3]
    return -np.einsum("...ji,...j->...i", rot, t)


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation (NumPy, normalised here)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_wxyz(r: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z), w >= 0 (NumPy wrapper of the torch one)."""
    import torch

    from gsffs.geometry.so3 import matrix_to_quat

    return matrix_to_quat(torch.from_numpy(np.array(r, dtype=np.float64))).numpy()


# Quaternions are stored unit to a few decimals; within this they are normalised, beyond it
# the file is taken to be wrong (COLMAP, Cambridge, pseudo-GT lists and hloc pose files alike).
QUATERNION_NORM_TOL = 1e-3


def quaternion_rotation(
    q: object,
    path: str | Path | None,
    line: int | None = None,
    what: str = "",
    tol: float = QUATERNION_NORM_TOL,
) -> np.ndarray:
    """3x3 rotation of a (w, x, y, z) quaternion: refused if non-finite, zero (which would
    otherwise pass as the identity or NaN) or not of unit norm to ``tol``."""
    lead = f"{what}: " if what else ""
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise InputError(f"{lead}quaternion has non-finite values: {q.tolist()}", path, line)
    norm = float(np.linalg.norm(q))
    if norm < 1e-12:
        raise InputError(f"{lead}quaternion is zero (0 0 0 0): not a rotation", path, line)
    if abs(norm - 1) > tol:
        raise InputError(f"{lead}quaternion norm is {norm:.6f}, not 1", path, line)
    return quat_wxyz_to_matrix(q / norm)
