"""SE(3)/so(3), quaternions, conventions, pose errors and pose files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffs.errors import InputError
from gsffs.geometry import (
    c2w_opengl_to_w2c_opencv,
    camera_center,
    invert_pose,
    matrix_to_quat,
    quat_to_matrix,
    read_poses,
    rotation_error_deg,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
    translation_error,
    w2c_opencv_to_c2w_opengl,
    write_poses,
)

torch.manual_seed(0)


def _random_twists(n: int, scale: float = 1.0) -> torch.Tensor:
    xi = torch.randn(n, 6, dtype=torch.float64) * scale
    return xi


def test_se3_exp_log_round_trip_over_angle_range():
    # Angles from 1e-9 rad to just below pi, translations of all sizes.
    for angle in [1e-9, 1e-5, 1e-3, 0.1, 1.0, 2.5, math.pi - 1e-3]:
        xi = _random_twists(20)
        xi[:, 3:] = xi[:, 3:] / xi[:, 3:].norm(dim=1, keepdim=True) * angle
        back = se3_log(se3_exp(xi))
        assert torch.allclose(back, xi, atol=1e-9), angle


def test_se3_exp_is_rigid_and_matches_matrix_exponential():
    xi = _random_twists(10, 0.7)
    transform = se3_exp(xi)
    rot = transform[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(rot)
    assert torch.allclose(rot.transpose(1, 2) @ rot, eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(10, dtype=torch.float64))
    # exp of the 4x4 twist matrix, computed independently by torch.linalg.matrix_exp.
    hat = torch.zeros(10, 4, 4, dtype=torch.float64)
    w = xi[:, 3:]
    hat[:, 0, 1], hat[:, 0, 2], hat[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    hat[:, 1, 0], hat[:, 2, 0], hat[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    hat[:, :3, 3] = xi[:, :3]
    assert torch.allclose(transform, torch.linalg.matrix_exp(hat), atol=1e-10)


def test_small_angle_stability_and_finite_gradients_at_zero():
    for fn in (se3_exp, lambda x: se3_log(se3_exp(x))):
        xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
        fn(xi).sum().backward()
        assert torch.all(torch.isfinite(xi.grad))
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    so3_log(so3_exp(w)).sum().backward()
    assert torch.allclose(w.grad, torch.ones(3, dtype=torch.float64))
    # d exp(xi)/d xi at 0 is the generator basis: translation part d t / d rho = I.
    jac = torch.autograd.functional.jacobian(lambda x: se3_exp(x)[:3, 3], torch.zeros(6).double())
    assert torch.allclose(jac[:, :3], torch.eye(3, dtype=torch.float64))


def test_gradcheck_exp_log():
    xi = (torch.randn(4, 6, dtype=torch.float64) * 0.5).requires_grad_()
    assert torch.autograd.gradcheck(se3_exp, (xi,))
    assert torch.autograd.gradcheck(lambda x: se3_log(se3_exp(x)), (xi,))
    tiny = (torch.randn(2, 6, dtype=torch.float64) * 1e-5).requires_grad_()
    assert torch.autograd.gradcheck(se3_exp, (tiny,))


def test_quaternion_matrix_round_trip_including_180_degrees():
    q = torch.randn(100, 4, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    assert torch.allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-10)
    # 180 degree rotations, where the naive trace formula breaks down.
    for axis in torch.eye(3, dtype=torch.float64):
        r = so3_exp(axis * math.pi)
        assert torch.allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-10)
        assert torch.isclose(so3_log(r).norm(), torch.tensor(math.pi, dtype=torch.float64))


def test_opengl_opencv_conversion():
    # A camera at (0, 0, 5) looking down -z in OpenGL = looking at the origin.
    c2w_gl = np.eye(4)
    c2w_gl[2, 3] = 5.0
    w2c = c2w_opengl_to_w2c_opencv(c2w_gl)
    origin_cam = w2c[:3, :3] @ np.zeros(3) + w2c[:3, 3]
    assert origin_cam[2] == pytest.approx(5.0)  # in front of the camera (OpenCV z forward)
    assert np.allclose(camera_center(w2c), [0, 0, 5])
    assert np.allclose(w2c_opencv_to_c2w_opengl(w2c), c2w_gl)
    assert np.allclose(invert_pose(invert_pose(w2c)), w2c)


def test_pose_errors_against_direct_computation():
    gt = se3_exp(_random_twists(5)).numpy()
    delta = np.eye(4)
    delta[:3, :3] = so3_exp(torch.tensor([0.0, 0.0, math.radians(7.0)]).double()).numpy()
    est = gt.copy()
    est[:, :3, :3] = delta[:3, :3] @ gt[:, :3, :3]
    est[:, :3, 3] = gt[:, :3, 3]
    assert np.allclose(rotation_error_deg(est, gt), 7.0)
    # Same rotation, camera center moved by 0.3 along x.
    moved = gt.copy()
    centers = camera_center(gt) + np.array([0.3, 0.0, 0.0])
    moved[:, :3, 3] = -np.einsum("nij,nj->ni", gt[:, :3, :3], centers)
    assert np.allclose(translation_error(moved, gt), 0.3)
    flip = gt.copy()
    flip[:, :3, :3] = np.diag([-1.0, -1.0, 1.0]) @ gt[:, :3, :3]
    assert np.allclose(rotation_error_deg(flip, gt), 180.0)


def test_pose_file_round_trip_and_errors(tmp_path):
    poses = {f"q{i}.jpg": se3_exp(_random_twists(1)[0]).numpy() for i in range(4)}
    path = tmp_path / "poses.txt"
    write_poses(path, poses)
    back = read_poses(path)
    assert list(back) == list(poses)
    for name in poses:
        assert np.allclose(back[name], poses[name], atol=1e-9)
    bad = tmp_path / "bad.txt"
    bad.write_text("a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"bad.txt, line 2: expected"):
        read_poses(bad)
    bad.write_text("a.jpg 1 0 0 0 0 0 x\n")
    with pytest.raises(InputError, match="line 1: non-numeric"):
        read_poses(bad)
    bad.write_text("a.jpg 2 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match="quaternion norm"):
        read_poses(bad)
    with pytest.raises(InputError, match="not found"):
        read_poses(tmp_path / "missing.txt")
