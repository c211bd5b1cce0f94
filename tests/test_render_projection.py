"""Projection and tile binning against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffs.geometry import make_transform, quat_to_matrix, so3_exp
from gsffs.render.binning import bin_gaussians, depth_order, tile_grid
from gsffs.render.projection import EPS2D, apply_3d_filter, project_gaussians

FX, FY, CX, CY, W, H = 200.0, 180.0, 71.3, 52.9, 160, 120  # principal point off center


def _pose(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rot = so3_exp(0.3 * torch.randn(3, generator=g, dtype=torch.float64))
    return make_transform(rot, 0.2 * torch.randn(3, generator=g, dtype=torch.float64))


def _project(means, quats, scales, opac, viewmat, **kw):
    return project_gaussians(means, quats, scales, opac, viewmat, FX, FY, CX, CY, W, H, **kw)


def test_sphere_projects_to_circle_and_mean_to_k_times_point():
    """A sphere of scale s at depth z on the optical axis -> circle of radius f s / z."""
    s, z = 0.05, 4.0
    viewmat = _pose(1)
    p_cam = torch.tensor([[0.0, 0.0, z], [0.7, -0.4, 3.0]], dtype=torch.float64)
    # World point that lands at p_cam: R^T (p - t).
    rot, t = viewmat[:3, :3], viewmat[:3, 3]
    means = (p_cam - t) @ rot
    quats = torch.tensor([[1.0, 0, 0, 0], [0.3, 0.1, -0.5, 0.2]], dtype=torch.float64)
    scales = torch.full((2, 3), s, dtype=torch.float64)
    proj = _project(means, quats, scales, torch.ones(2, dtype=torch.float64), viewmat)
    # Mean: K applied to the camera-frame point, with the off-center principal point.
    k = torch.tensor([[FX, 0, CX], [0, FY, CY], [0, 0, 1]], dtype=torch.float64)
    uvw = p_cam @ k.T
    torch.testing.assert_close(proj.means2d, uvw[:, :2] / uvw[:, 2:], rtol=0, atol=1e-9)
    torch.testing.assert_close(proj.depths, p_cam[:, 2], rtol=0, atol=1e-12)
    # On the axis: cov2d = diag((f s / z)^2) + 0.3.
    want = torch.tensor(
        [(FX * s / z) ** 2 + EPS2D, 0.0, (FY * s / z) ** 2 + EPS2D], dtype=torch.float64
    )
    torch.testing.assert_close(proj.cov2d[0], want, rtol=1e-10, atol=1e-12)
    a, b, c = proj.conics[0]
    cov = torch.tensor([[want[0], want[1]], [want[1], want[2]]])
    torch.testing.assert_close(
        torch.tensor([[a, b], [b, c]]) @ cov, torch.eye(2, dtype=torch.float64)
    )
    assert int(proj.radii[0]) == math.ceil(3 * math.sqrt(max(want[0], want[2])))


def test_projection_matches_monte_carlo():
    """EWA 2D covariance vs the sample covariance of exactly projected samples (small Gaussians,
    where the linearisation is accurate), for anisotropic rotated Gaussians and a rotated pose."""
    g = torch.Generator().manual_seed(3)
    viewmat = _pose(2)
    rot, t = viewmat[:3, :3], viewmat[:3, 3]
    p_cam = torch.tensor(
        [[0.1, 0.05, 3.0], [-0.6, 0.4, 2.5], [0.5, -0.3, 5.0]], dtype=torch.float64
    )
    means = (p_cam - t) @ rot
    quats = torch.randn(3, 4, generator=g, dtype=torch.float64)
    scales = torch.tensor(
        [[0.02, 0.005, 0.01], [0.01, 0.03, 0.004], [0.05, 0.02, 0.01]], dtype=torch.float64
    )
    proj = _project(means, quats, scales, torch.ones(3, dtype=torch.float64), viewmat)
    n = 400_000
    for i in range(3):
        r = quat_to_matrix(quats[i])
        eps = torch.randn(n, 3, generator=g, dtype=torch.float64)
        pts_w = means[i] + (eps * scales[i]) @ r.T
        pts_c = pts_w @ rot.T + t
        uv = torch.stack(
            [FX * pts_c[:, 0] / pts_c[:, 2] + CX, FY * pts_c[:, 1] / pts_c[:, 2] + CY], -1
        )
        cov_mc = torch.cov(uv.T)
        cov = proj.cov2d[i]
        cov_ewa = torch.tensor([[cov[0] - EPS2D, cov[1]], [cov[1], cov[2] - EPS2D]])
        scale = cov_ewa.diagonal().max()
        assert (cov_mc - cov_ewa).abs().max() / scale < 0.02, (i, cov_mc, cov_ewa)
        torch.testing.assert_close(uv.mean(0), proj.means2d[i], rtol=0, atol=0.02 * scale.sqrt())


def test_culling():
    viewmat = torch.eye(4, dtype=torch.float64)
    p = [
        [0.0, 0.0, 2.0],  # visible
        [0.0, 0.0, -2.0],  # behind the camera
        [0.0, 0.0, 0.005],  # nearer than near
        [0.0, 0.0, 2e10],  # beyond far
        [50.0, 0.0, 2.0],  # far off-image to the right
        [0.0, -30.0, 2.0],  # far off-image above
        [-0.75, 0.0, 2.0],  # center off-image on the left, 3-sigma disc reaches in
    ]
    means = torch.tensor(p, dtype=torch.float64)
    n = len(p)
    quats = torch.tensor([[1.0, 0, 0, 0]] * n, dtype=torch.float64)
    scales = torch.full((n, 3), 0.03, dtype=torch.float64)
    scales[-1] = 0.1
    proj = _project(means, quats, scales, torch.ones(n, dtype=torch.float64), viewmat)
    assert proj.radii.tolist()[:6] == [proj.radii[0].item(), 0, 0, 0, 0, 0]
    assert proj.radii[0] > 0
    assert proj.means2d[-1, 0] < 0 and proj.radii[-1] > 0
    for name in ("means2d", "conics", "opacities", "cov2d"):
        assert torch.isfinite(getattr(proj, name)).all(), name


def test_no_nan_gradient_from_culled_gaussians():
    """Behind-camera and z = 0 Gaussians must not put NaN into any gradient."""
    means = torch.tensor([[0.0, 0.0, 2.0], [0.1, 0.0, 0.0], [0.0, 0.2, -1.0]], requires_grad=True)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 3, requires_grad=True)
    scales = torch.full((3, 3), 0.05, requires_grad=True)
    opac = torch.full((3,), 0.5, requires_grad=True)
    viewmat = torch.eye(4, requires_grad=True)
    proj = project_gaussians(
        means, quats, scales, opac, viewmat, FX, FY, CX, CY, W, H, antialiased=True
    )
    (proj.means2d.sum() + proj.conics.sum() + proj.opacities.sum() + proj.depths.sum()).backward()
    for t in (means, quats, scales, opac, viewmat):
        assert torch.isfinite(t.grad).all()


def test_jacobian_clamp_beyond_fov():
    """Far outside the FOV the Jacobian uses the clamped x/z (1.3x the half FOV), as gsplat."""
    viewmat = torch.eye(4, dtype=torch.float64)
    z = 2.0
    x = 10.0 * z  # x/z = 10, far beyond the limit
    means = torch.tensor([[x, 0.0, z]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    s = 0.1
    proj = _project(
        means,
        quats,
        torch.full((1, 3), s, dtype=torch.float64),
        torch.ones(1, dtype=torch.float64),
        viewmat,
    )
    lim = (W - CX) / FX + 0.3 * 0.5 * W / FX
    jx = torch.tensor([FX / z, 0.0, -FX * lim / z], dtype=torch.float64)
    want_xx = (jx * jx).sum() * s * s + EPS2D
    torch.testing.assert_close(proj.cov2d[0, 0], want_xx)
    assert proj.radii[0] == 0  # and it is off-image


def test_3d_filter_and_antialiased_opacity():
    g = torch.Generator().manual_seed(5)
    scales = torch.rand(6, 3, generator=g, dtype=torch.float64) * 0.1 + 0.01
    opac = torch.rand(6, generator=g, dtype=torch.float64)
    f = torch.rand(6, generator=g, dtype=torch.float64) * 0.05
    s2, o2 = apply_3d_filter(scales, opac, f)
    for i in range(6):
        want_s = np.sqrt(scales[i].numpy() ** 2 + f[i].item() ** 2)
        np.testing.assert_allclose(s2[i].numpy(), want_s, rtol=1e-12)
        want_o = opac[i].item() * np.sqrt(np.prod(scales[i].numpy() ** 2) / np.prod(want_s**2))
        np.testing.assert_allclose(o2[i].item(), want_o, rtol=1e-12)
    # Antialiased: opacity * sqrt(det(S) / det(S + 0.3 I)), S the undilated 2D covariance.
    means = torch.tensor([[0.1, -0.1, 3.0]] * 6, dtype=torch.float64) + 0.1 * torch.rand(
        6, 3, generator=g
    )
    quats = torch.randn(6, 4, generator=g, dtype=torch.float64)
    viewmat = torch.eye(4, dtype=torch.float64)
    plain = _project(means, quats, scales, opac, viewmat)
    aa = _project(means, quats, scales, opac, viewmat, antialiased=True)
    cxx, cxy, cyy = plain.cov2d.unbind(-1)
    det_d = cxx * cyy - cxy**2
    det_u = (cxx - EPS2D) * (cyy - EPS2D) - cxy**2
    torch.testing.assert_close(aa.opacities, opac * (det_u / det_d).sqrt())
    torch.testing.assert_close(aa.conics, plain.conics)
    filt = _project(means, quats, scales, opac, viewmat, filter_3d=f)
    torch.testing.assert_close(filt.opacities, o2)


def _bin_brute_force(means2d, radii, depths, width, height, tile=16):
    tiles_x, tiles_y = tile_grid(width, height, tile)
    lists = [[] for _ in range(tiles_x * tiles_y)]
    for i in range(len(radii)):
        r = int(radii[i])
        if r <= 0:
            continue
        mx, my = float(means2d[i, 0]), float(means2d[i, 1])
        for ty in range(tiles_y):
            for tx in range(tiles_x):
                # Tile rectangle [tx*T, (tx+1)*T) overlaps the open box (m - r, m + r)?
                if (
                    tx * tile < mx + r
                    and (tx + 1) * tile > mx - r
                    and ty * tile < my + r
                    and (ty + 1) * tile > my - r
                ):
                    lists[ty * tiles_x + tx].append(i)
    offsets, flat = [0], []
    for lst in lists:
        lst.sort(key=lambda i: (float(depths[i]), i))
        flat += lst
        offsets.append(len(flat))
    return offsets, flat


@pytest.mark.parametrize("size", [(160, 120), (37, 23)])
def test_binning_matches_brute_force(size):
    width, height = size
    g = torch.Generator().manual_seed(7)
    n = 400
    means2d = torch.rand(n, 2, generator=g) * torch.tensor(
        [width * 1.4, height * 1.4]
    ) - 0.2 * torch.tensor([width, height])
    radii = (torch.rand(n, generator=g) * 30).to(torch.int32)
    radii[::7] = 0
    depths = torch.rand(n, generator=g) * 10
    depths[5] = depths[6]  # a tie: index order decides
    bins = bin_gaussians(means2d, radii, depths, width, height)
    offsets, flat = bins.tile_offsets, bins.flatten_ids
    assert (bins.width, bins.height, bins.tile_size) == (width, height, 16)
    want_off, want_flat = _bin_brute_force(means2d, radii, depths, width, height)
    assert offsets.dtype == torch.int64 and flat.dtype == torch.int32
    assert offsets.tolist() == want_off
    assert flat.tolist() == want_flat


def test_binning_empty():
    bins = bin_gaussians(
        torch.zeros(0, 2), torch.zeros(0, dtype=torch.int32), torch.zeros(0), 40, 30
    )
    offsets, flat = bins.tile_offsets, bins.flatten_ids
    assert offsets.tolist() == [0] * (3 * 2 + 1) and flat.numel() == 0


def test_opacity_bounded_binning_drops_only_entries_that_cannot_blend():
    """With conics and opacities, a tile is dropped from a Gaussian's box only if none of its
    pixels can pass the 1/255 alpha cut; the kept lists are the full ones, filtered in order;
    and the render and its gradients are those of the full lists."""
    width, height, tile = 53, 41, 8
    g = torch.Generator().manual_seed(3)
    n = 300
    means = torch.cat(
        [torch.rand(n, 2, generator=g) * 2 - 1, 2 + 4 * torch.rand(n, 1, generator=g)], 1
    )
    means[:, :2] *= means[:, 2:]
    quats = torch.randn(n, 4, generator=g)
    scales = 0.02 + 0.2 * torch.rand(n, 3, generator=g)
    opac = torch.rand(n, generator=g) ** 3  # many faint Gaussians, some below 1/255
    cam = (40.0, 40.0, 26.0, 21.0, width, height)
    proj = project_gaussians(means, quats, scales, opac, torch.eye(4), *cam)
    full = bin_gaussians(proj.means2d, proj.radii, proj.depths, width, height, tile)
    tight = bin_gaussians(
        proj.means2d, proj.radii, proj.depths, width, height, tile,
        conics=proj.conics, opacities=proj.opacities,
    )  # fmt: skip
    assert 0 < tight.n_intersections < full.n_intersections
    tiles_x = full.tiles_x
    for t in range(full.n_tiles):
        a = full.flatten_ids[full.tile_offsets[t] : full.tile_offsets[t + 1]].tolist()
        b = tight.flatten_ids[tight.tile_offsets[t] : tight.tile_offsets[t + 1]].tolist()
        kept = set(b)
        assert [i for i in a if i in kept] == b  # a filtered, order kept
        ty, tx = divmod(t, tiles_x)
        ys, xs = torch.meshgrid(
            torch.arange(ty * tile, min(ty * tile + tile, height), dtype=torch.float64) + 0.5,
            torch.arange(tx * tile, min(tx * tile + tile, width), dtype=torch.float64) + 0.5,
            indexing="ij",
        )
        for i in set(a) - kept:
            (mx, my), (ca, cb, cc) = proj.means2d[i].double(), proj.conics[i].double()
            dx, dy = xs - mx, ys - my
            sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
            alpha = proj.opacities[i].double() * torch.exp(-sigma)
            assert float(alpha.max()) < 1.0 / 255.0, (t, i)
    from gsffs.render.ewa import rasterize_to_pixels

    colors = torch.rand(n, 5, generator=g)
    w = torch.randn(height, width, 5, generator=g)
    results = []
    for bins in (full, tight):
        leaves = [
            x.detach().clone().requires_grad_(True)
            for x in (proj.means2d, proj.conics, proj.opacities, colors)
        ]
        render, alpha, _ = rasterize_to_pixels(*leaves, bins)
        ((render * w).sum() + alpha.sum()).backward()
        results.append([render.detach(), alpha.detach()] + [x.grad for x in leaves])
    for x, y in zip(*results, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)


def test_depth_order_is_numpys_stable_argsort():
    """Binning's radix sort of the depths gives numpy's stable order, ties and negatives
    included."""
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 5000):
        depths = rng.uniform(0.01, 50.0, n).astype(np.float32)
        depths[: n // 3] = depths[n // 3 : 2 * (n // 3)]  # ties
        depths[: min(n, 4)] *= -1.0
        idx = np.flatnonzero(rng.random(n) > 0.3).astype(np.int64)
        expected = idx[np.argsort(depths[idx], kind="stable")]
        assert np.array_equal(depth_order(depths, idx), expected), n
