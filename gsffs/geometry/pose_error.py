"""Pose errors as hloc / pixloc report them (docs/method.md §4).

translation error = distance between camera centers (in the scene's units);
rotation error = arccos((trace(R_gt^T R) - 1) / 2) in degrees.
"""

from __future__ import annotations

import numpy as np

from gsffs.geometry.conventions import camera_center


def translation_error(w2c_est: np.ndarray, w2c_gt: np.ndarray) -> np.ndarray:
    """Camera-center distance for [..., 4, 4] world-to-camera poses."""
    return np.linalg.norm(camera_center(w2c_est) - camera_center(w2c_gt), axis=-1)


def rotation_error_deg(w2c_est: np.ndarray, w2c_gt: np.ndarray) -> np.ndarray:
    """Angle of R_gt^T R_est in degrees for [..., 4, 4] (or [..., 3, 3]) poses."""
    r_est = np.asarray(w2c_est, dtype=np.float64)[..., :3, :3]
    r_gt = np.asarray(w2c_gt, dtype=np.float64)[..., :3, :3]
    trace = np.einsum("...ji,...ji->...", r_gt, r_est)
    cos = np.clip((trace - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))
