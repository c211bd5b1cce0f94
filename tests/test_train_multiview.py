"""Multi-view correspondences on analytic geometry; nearby poses; pair swapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffs.geometry.camera import PinholeCamera
from gsffs.geometry.pose_error import rotation_error_deg, translation_error
from gsffs.geometry.se3 import make_transform
from gsffs.geometry.so3 import so3_exp
from gsffs.train.multiview import (
    cycle_correspondences,
    random_nearby_pose,
    sample_pixels,
    swap_pairs,
)

# A slanted plane n . X = c in world coordinates, seen by two cameras ~4 units away.
PLANE_N = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
PLANE_C = 4.0
CAM = PinholeCamera(fx=70.0, fy=72.0, cx=40.3, cy=29.8, width=80, height=60)


def _pose(rotvec, t) -> np.ndarray:
    rot = so3_exp(torch.tensor(rotvec, dtype=torch.float64))
    return make_transform(rot, torch.tensor(t, dtype=torch.float64)).numpy()


W2C_A = _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
W2C_B = _pose([0.02, -0.08, 0.03], [-0.5, 0.1, 0.05])


def _rays_world(cam: PinholeCamera, w2c: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, ...]:
    """Camera center and world ray directions with camera z = 1 for [M, 2] pixels."""
    d_cam = np.stack(
        [(px[:, 0] - cam.cx) / cam.fx, (px[:, 1] - cam.cy) / cam.fy, np.ones(len(px))], -1
    )
    rot, t = w2c[:3, :3], w2c[:3, 3]
    return -rot.T @ t, d_cam @ rot  # d_world = R^T d_cam, row-wise


def _plane_depth(cam: PinholeCamera, w2c: np.ndarray) -> np.ndarray:
    """Analytic camera-z depth of the plane at every pixel center."""
    ys, xs = np.mgrid[0 : cam.height, 0 : cam.width] + 0.5
    px = np.stack([xs.ravel(), ys.ravel()], -1)
    center, d = _rays_world(cam, w2c, px)
    s = (PLANE_C - PLANE_N @ center) / (d @ PLANE_N)
    return s.reshape(cam.height, cam.width)


def _analytic_map(px_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the plane point seen at pixel u of A appears in B (pixels, camera-B z)."""
    center, d = _rays_world(CAM, W2C_A, px_a)
    s = (PLANE_C - PLANE_N @ center) / (d @ PLANE_N)
    xw = center + s[:, None] * d
    xb = xw @ W2C_B[:3, :3].T + W2C_B[:3, 3]
    return np.stack(
        [CAM.fx * xb[:, 0] / xb[:, 2] + CAM.cx, CAM.fy * xb[:, 1] / xb[:, 2] + CAM.cy], -1
    ), xb[:, 2]


# B sees an occluder (a patch at z = 0.4 in front of it) over these pixel rows/cols.
OCC_ROWS, OCC_COLS = slice(20, 36), slice(30, 50)
OCC_Z = 0.4


def _scene() -> tuple[torch.Tensor, torch.Tensor]:
    depth_a = _plane_depth(CAM, W2C_A)
    depth_b = _plane_depth(CAM, W2C_B)
    depth_b[OCC_ROWS, OCC_COLS] = OCC_Z
    return torch.tensor(depth_a), torch.tensor(depth_b)


def _in_occluder(v: np.ndarray, margin: float) -> np.ndarray:
    r, c = OCC_ROWS, OCC_COLS
    return (
        (v[:, 0] > c.start - margin)
        & (v[:, 0] < c.stop + margin)
        & (v[:, 1] > r.start - margin)
        & (v[:, 1] < r.stop + margin)
    )


def test_the_occluder_is_physically_consistent():
    # The occluder's points lie outside A's view, so A's depth map rightly does not show it.
    ys, xs = np.mgrid[OCC_ROWS, OCC_COLS] + 0.5
    px = np.stack([xs.ravel(), ys.ravel()], -1)
    center, d = _rays_world(CAM, W2C_B, px)
    pts = center + OCC_Z * d
    uvz = pts @ W2C_A[:3, :3].T + W2C_A[:3, 3]
    u = CAM.fx * uvz[:, 0] / uvz[:, 2] + CAM.cx
    assert ((u < 0) | (u >= CAM.width) | (uvz[:, 2] <= 0)).all()


@pytest.mark.parametrize("threshold", [2.0, 4.0])
def test_cycle_correspondences_match_the_analytic_mapping(threshold):
    depth_a, depth_b = _scene()
    ys, xs = np.mgrid[0 : CAM.height, 0 : CAM.width] + 0.5
    px_a = np.stack([xs.ravel(), ys.ravel()], -1)
    pixels = torch.tensor(px_a, dtype=torch.float32)
    pa, pb, valid = cycle_correspondences(
        depth_a.float(), CAM, torch.tensor(W2C_A).float(), depth_b.float(), CAM,
        torch.tensor(W2C_B).float(), pixels, threshold,
    )  # fmt: skip
    assert pa.dtype == torch.float32 and pb.shape == pa.shape and valid.shape == (len(px_a),)
    v_true, z_true = _analytic_map(px_a)
    valid_np = valid.numpy()
    # Accuracy of every accepted correspondence.
    err = np.linalg.norm(pb.double().numpy() - v_true[valid_np], axis=1)
    assert err.max() < 0.01, err.max()
    assert np.array_equal(pa.numpy(), px_a[valid_np].astype(np.float32))
    inside = (
        (v_true[:, 0] >= 0) & (v_true[:, 0] < CAM.width)
        & (v_true[:, 1] >= 0) & (v_true[:, 1] < CAM.height) & (z_true > 0)
    )  # fmt: skip
    # Every pixel whose plane point B sees behind the occluder (all four depth taps on it) is
    # rejected by the cycle check.
    occluded = inside & _in_occluder(v_true, margin=-0.5)
    assert occluded.sum() > 100
    assert not valid_np[occluded].any()
    # Every unoccluded pixel inside B whose taps miss the occluder is kept (only the 1 px band
    # where bilinear taps straddle the occluder's edge may go either way).
    clear = inside & ~_in_occluder(v_true, margin=0.5)
    assert clear.sum() > 1000
    assert valid_np[clear].all()
    # Nothing outside B is kept.
    assert not valid_np[~inside].any()
    assert (~inside).sum() > 50


def test_invalid_depths_are_rejected():
    depth_a, depth_b = _scene()
    depth_a[0, :10] = float("nan")
    depth_a[1, :10] = 0.0
    depth_a[2, :10] = float("inf")
    depth_b[40:, :] = 0.0  # nothing rendered in B's bottom third
    px = torch.tensor([[c + 0.5, r + 0.5] for r in range(3) for c in range(10)])
    _, _, valid = cycle_correspondences(
        depth_a, CAM, torch.tensor(W2C_A), depth_b, CAM, torch.tensor(W2C_B), px, 4.0
    )
    assert not valid.any()
    ys, xs = np.mgrid[0 : CAM.height, 0 : CAM.width] + 0.5
    px_all = np.stack([xs.ravel(), ys.ravel()], -1)
    _, pb, valid = cycle_correspondences(
        depth_a, CAM, torch.tensor(W2C_A), depth_b, CAM, torch.tensor(W2C_B),
        torch.tensor(px_all), 4.0,
    )  # fmt: skip
    v_true, _ = _analytic_map(px_all)
    assert valid.any()
    # A v needs four valid taps: no accepted v reads the zero rows (centers from 40.5 down).
    assert (pb[:, 1] < 40.5).all()
    assert not valid.numpy()[v_true[:, 1] > 40.5].any()


def test_sample_pixels():
    g = torch.Generator().manual_seed(0)
    px = sample_pixels(30, 40, 100, g)
    assert px.shape == (100, 2) and px.dtype == torch.float32
    assert torch.equal(px - px.floor(), torch.full_like(px, 0.5))  # pixel centers
    idx = px.long()
    assert idx[:, 0].max() < 40 and idx[:, 1].max() < 30 and idx.min() >= 0
    assert len({(int(x), int(y)) for x, y in idx}) == 100  # distinct
    mask = torch.zeros(30, 40, dtype=torch.bool)
    mask[5, 7] = mask[10, 2] = mask[29, 39] = True
    pm = sample_pixels(30, 40, 10, g, mask)
    assert pm.shape == (3, 2)  # fewer allowed pixels than asked for: all of them
    assert {(int(x), int(y)) for x, y in pm.long()} == {(7, 5), (2, 10), (39, 29)}


def test_random_nearby_pose_respects_its_bounds():
    g = torch.Generator().manual_seed(1)
    w2c = torch.tensor(_pose([0.3, -1.0, 0.2], [1.0, 2.0, -0.5]))
    rots, trans = [], []
    for _ in range(300):
        new = random_nearby_pose(w2c, max_rot_deg=10.0, max_trans=0.2, generator=g)
        assert new.dtype == w2c.dtype
        r = new[:3, :3].numpy()
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-10) and np.linalg.det(r) > 0
        rots.append(float(rotation_error_deg(new.numpy(), w2c.numpy())))
        trans.append(float(translation_error(new.numpy(), w2c.numpy())))
    assert max(rots) <= 10.0 + 1e-9 and max(trans) <= 0.2 + 1e-12
    assert max(rots) > 9.0 and max(trans) > 0.18  # the bounds are reached, not just respected
    assert min(rots) < 1.0 and min(trans) < 0.02
    # The same generator state gives the same pose.
    a = random_nearby_pose(w2c, 5, 0.1, torch.Generator().manual_seed(7))
    b = random_nearby_pose(w2c, 5, 0.1, torch.Generator().manual_seed(7))
    assert torch.equal(a, b)


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.5, 1.0])
def test_swap_pairs_replaces_exactly_the_fraction(fraction):
    n, d = 200, 8
    g = torch.Generator().manual_seed(2)
    f3d_a, f2d_a = torch.randn(n, d, generator=g), torch.randn(n, d, generator=g)
    f3d_b, f2d_b = torch.randn(n, d, generator=g), torch.randn(n, d, generator=g)
    f3d, f2d = swap_pairs(f3d_a, f2d_a, f3d_b, f2d_b, fraction, g)
    from_b_3d = (f3d == f3d_b).all(1)
    from_b_2d = (f2d == f2d_b).all(1)
    kept_3d = (f3d == f3d_a).all(1)
    kept_2d = (f2d == f2d_a).all(1)
    # Each row is either untouched or has exactly one side replaced by the other view's.
    assert ((from_b_3d & kept_2d) | (kept_3d & from_b_2d) | (kept_3d & kept_2d)).all()
    assert not (from_b_3d & from_b_2d).any()
    swapped = from_b_3d | from_b_2d
    assert int(swapped.sum()) == round(fraction * n)
    if 0 < fraction:
        # Both kinds of replacement occur (a fair coin per pair).
        assert 0 < int(from_b_3d.sum()) < int(swapped.sum()) or fraction * n < 10


def test_swap_pairs_keeps_gradients():
    n, d = 10, 4
    tensors = [torch.randn(n, d, requires_grad=True) for _ in range(4)]
    f3d, f2d = swap_pairs(*tensors, fraction=0.5, generator=torch.Generator().manual_seed(0))
    (f3d.sum() + f2d.sum()).backward()
    total = sum(t.grad for t in tensors)
    assert torch.equal(total, torch.full((n, d), 2.0))  # each row's 2 slots came from somewhere
    assert math.isclose(float(tensors[2].grad.sum() + tensors[3].grad.sum()), 5 * d)
