"""Photometric and depth losses against direct computations."""

from __future__ import annotations

import math

import torch

from gsffs.train.losses import depth_loss, photometric_loss, psnr, ssim, ssim_map


def test_ssim_matches_direct_formula_at_an_interior_pixel():
    torch.manual_seed(0)
    a, b = torch.rand(21, 23, 2, dtype=torch.float64), torch.rand(21, 23, 2, dtype=torch.float64)
    assert torch.isclose(ssim(a, a), torch.tensor(1.0, dtype=torch.float64))
    # Direct: Gaussian-weighted means, variances and covariance in the 11x11 window at (10, 11).
    x = torch.arange(11, dtype=torch.float64) - 5
    g = torch.exp(-(x**2) / (2 * 1.5**2))
    w = (g[:, None] * g[None, :]) / (g.sum() ** 2)
    pa, pb = a[5:16, 6:17, 1], b[5:16, 6:17, 1]
    mu_a, mu_b = (w * pa).sum(), (w * pb).sum()
    var_a, var_b = (w * pa**2).sum() - mu_a**2, (w * pb**2).sum() - mu_b**2
    cov = (w * pa * pb).sum() - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    direct = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / (
        (mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2)
    )
    assert torch.isclose(ssim_map(a, b)[1, 10, 11], direct)


def test_photometric_loss_l1_part_and_mask():
    target = torch.zeros(16, 16, 3)
    render = torch.full((16, 16, 3), 0.5)
    loss_l1_only = photometric_loss(render, target, lambda_dssim=0.0)
    assert torch.isclose(loss_l1_only, torch.tensor(0.5))
    mask = torch.zeros(16, 16, dtype=torch.bool)
    mask[:8] = True
    render2 = render.clone()
    render2[8:] = 10.0  # masked-out pixels do not count
    assert torch.isclose(
        photometric_loss(render2, target, mask, lambda_dssim=0.0), torch.tensor(0.5)
    )


def test_psnr():
    target = torch.zeros(4, 4, 3)
    assert abs(psnr(torch.full((4, 4, 3), 0.1), target) - 20.0) < 1e-4


def test_depth_to_normal_of_a_tilted_plane():
    from gsffs.train.losses import depth_to_normal

    # Plane n.X = d with n = (0, sin a, -cos a) (tilted about x, facing the camera).
    a = 0.4
    n = torch.tensor([0.0, math.sin(a), -math.cos(a)], dtype=torch.float64)
    d = -2.0
    fx = fy = 50.0
    cx, cy = 20.3, 15.1
    ys, xs = torch.meshgrid(torch.arange(30.0) + 0.5, torch.arange(40.0) + 0.5, indexing="ij")
    rays = torch.stack([(xs - cx) / fx, (ys - cy) / fy, torch.ones_like(xs)], -1).double()
    depth = d / (rays @ n)  # z where the ray meets the plane (ray z = 1)
    normals = depth_to_normal(depth, fx, fy, cx, cy)
    assert torch.allclose(normals[5:-5, 5:-5], n.expand(20, 30, 3), atol=1e-6)


def test_depth_loss_only_where_measured_and_opaque():
    depth = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    target = torch.tensor([[1.5, float("nan")], [2.0, 0.0]])
    alpha = torch.tensor([[0.9, 0.9], [0.9, 0.2]])
    # Valid: (0, 0) (|1 - 1.5|) and (1, 0) (|3 - 2|); NaN and the transparent pixel are out.
    assert torch.isclose(depth_loss(depth, target, alpha), torch.tensor(0.75))
    assert depth_loss(depth, target, torch.zeros(2, 2)) is None
