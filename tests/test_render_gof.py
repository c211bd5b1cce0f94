"""The GoF ray-Gaussian rasterizer: definitions, kernels vs reference, gradients, geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffs.geometry.se3 import se3_exp
from gsffs.geometry.so3 import quat_to_matrix
from gsffs.render import bin_gaussians, project_gaussians, rasterize
from gsffs.render.gof import (
    gof_ray_params,
    gof_ray_params_reference,
    rasterize_gof,
    ray_bounds,
    ray_bounds_reference,
)
from gsffs.render.reference import GOF_FAR, GOF_NEAR, pixel_rays, rasterize_gof_reference

FIELDS = ("render", "alpha", "depth", "median_depth", "normal", "distortion")


def make_scene(n: int, n_ch: int, dtype=torch.float64, seed: int = 0):
    """Random Gaussians in front of the camera, with every awkward kind mixed in."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([1.4, 1.0, 1.0], dtype=dtype)
    means[:, 2] += 5.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = 0.03 + 0.3 * torch.rand(n, 3, generator=g, dtype=dtype)
    opac = 0.05 + 0.9 * torch.rand(n, generator=g, dtype=dtype)
    k = n // 10
    scales[:k] = 0.004 + 0.01 * torch.rand(k, 3, generator=g, dtype=dtype)  # tiny
    scales[k : 2 * k, 2] = 1e-4  # flat (surfels)
    scales[2 * k : 2 * k + 3] = 2.5  # huge
    means[2 * k + 3 : 2 * k + 8, 2] = -2.0  # behind the camera (culled)
    opac[2 * k + 8 : 2 * k + 12] = 0.0  # zero opacity
    means[2 * k + 12 : 2 * k + 16, 0] = 40.0  # off-image
    channels = torch.rand(n, n_ch, generator=g, dtype=dtype)
    return means, quats, scales, opac, channels


CAM = (52.0, 55.0, 27.3, 21.1, 64, 44)  # fx, fy, cx, cy (off-center), width, height


def _bins(means, quats, scales, opac, viewmat, cam=CAM):
    fx, fy, cx, cy, w, h = cam
    with torch.no_grad():
        proj = project_gaussians(means, quats, scales, opac, viewmat, fx, fy, cx, cy, w, h,
                                 near=GOF_NEAR)  # fmt: skip
        return bin_gaussians(proj.means2d, proj.radii, proj.depths, w, h)


def _gof(means, quats, scales, opac, channels, viewmat, cam=CAM, backend="numba", **kw):
    """The GoF pixel stage on the EWA bins (16-px tiles) through the host glue directly: the
    ray parameters' own center rays (``rasterize(mode="gof")`` takes them from the 2D means,
    tested at the end). ``kw`` go to the rasterizer (background, stats)."""
    fx, fy, cx, cy = cam[:4]
    bins = _bins(means, quats, scales, opac, viewmat, cam)
    params = gof_ray_params(means, quats, scales, viewmat)
    if backend == "reference":
        return rasterize_gof_reference(params, opac, channels, bins, fx, fy, cx, cy, **kw)
    return rasterize_gof(params, opac, channels, bins, fx, fy, cx, cy, **kw)


def _assert_maps_close(a, b, tol=1e-5):
    """Max error <= tol x the map's scale (max |value|, at least 1; the distortion, ~1e-4 in
    NDC depth, relative to its own maximum)."""
    for name in FIELDS:
        x, y = getattr(a, name).double(), getattr(b, name).double()
        scale = float(y.abs().max())
        scale = scale if name == "distortion" else max(1.0, scale)
        err = float((x - y).abs().max())
        assert err <= tol * scale, f"{name}: max error {err:.3g} (scale {scale:.3g})"


def test_params_reproduce_gof_definitions():
    """t*, power and normal from the 20 numbers equal GoF's M, B, C formulas (float64)."""
    means, quats, scales, _, _ = make_scene(50, 1)
    means = means[:40]
    quats, scales = quats[:40], scales[:40]
    viewmat = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.05, -0.1, 0.02], dtype=torch.float64))
    params = gof_ray_params(means, quats, scales, viewmat)
    # GoF: view-to-Gaussian rotation Rv2g = (R_w2c R_q)^T, camera center t2 = -Rv2g mu.
    mu = means @ viewmat[:3, :3].T + viewmat[:3, 3]
    rv2g = (viewmat[:3, :3] @ quat_to_matrix(quats)).transpose(1, 2)
    t2 = -(rv2g @ mu[:, :, None])[..., 0]
    s_inv2 = 1.0 / (scales**2 + 1e-7)
    m_mat = rv2g.transpose(1, 2) @ (s_inv2[:, :, None] * rv2g)
    b_vec = ((t2 * s_inv2)[:, None, :] @ rv2g)[:, 0]
    c_val = (t2 * t2 * s_inv2).sum(-1)
    r = torch.cat(
        [0.4 * torch.randn(40, 2, dtype=torch.float64), torch.ones(40, 1, dtype=torch.float64)], 1
    )
    a = (r[:, None, :] @ m_mat @ r[:, :, None])[:, 0, 0]
    b = 2 * (b_vec * r).sum(-1)
    t_gof = -b / (2 * a)
    power_gof = -0.5 * (c_val - b * b / (4 * a))
    normal_gof = -torch.nn.functional.normalize((m_mat @ r[:, :, None])[..., 0], dim=-1)

    w = params[:, :9].reshape(-1, 3, 3)
    d = (w @ r[:, :, None])[..., 0]
    e = (params[:, 9:15].reshape(-1, 3, 2) @ (r[:, :2] - params[:, 15:17])[:, :, None])[..., 0]
    t_ours = -(params[:, 17:20] * r).sum(-1) / (d * d).sum(-1)
    power_ours = -0.5 * (e * e).sum(-1) / (d * d).sum(-1)
    normal_ours = -torch.nn.functional.normalize(
        (w.transpose(1, 2) @ d[:, :, None])[..., 0], dim=-1
    )
    torch.testing.assert_close(t_ours, t_gof, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(power_ours, power_gof, rtol=1e-7, atol=1e-6)
    torch.testing.assert_close(normal_ours, normal_gof, rtol=1e-9, atol=1e-9)


def test_pose_only_params_match_the_reference_and_its_pose_gradient():
    """Where no Gaussian input needs a gradient, gof_ray_params runs the numba kernel: its
    numbers and their gradient to the pose equal the torch reference's in float64 (a
    Gaussian at camera z = 0 included); in float32, closer to the float64 values of the same
    inputs than the reference's float32 arithmetic; with the Gaussians needing gradients it
    is the reference (they receive them)."""
    means, quats, scales, _, _ = make_scene(300, 1, seed=4)
    means[0] = torch.tensor([0.3, 0.2, 0.0], dtype=torch.float64)
    base = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.05, -0.1, 0.02], dtype=torch.float64))
    w = torch.randn(300, 20, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def run(fn, *gaussians):
        xi = torch.tensor([0.01, -0.02, 0.03, 0.05, 0.02, -0.04], dtype=base.dtype)
        xi.requires_grad_(True)
        params = fn(*gaussians, se3_exp(xi) @ base)
        (params * w.to(params.dtype)).sum().backward()
        return params.detach(), xi.grad

    fast, fast_grad = run(gof_ray_params, means, quats, scales)
    ref, ref_grad = run(gof_ray_params_reference, means, quats, scales)
    torch.testing.assert_close(fast, ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(fast_grad, ref_grad, rtol=1e-10, atol=1e-8)

    single = [x.float() for x in (means, quats, scales)]
    base = base.float()
    fast32, grad32 = run(gof_ray_params, *single)
    ref32, _ = run(gof_ray_params_reference, *single)
    xi = torch.tensor([0.01, -0.02, 0.03, 0.05, 0.02, -0.04])
    truth = gof_ray_params_reference(*(x.double() for x in single), (se3_exp(xi) @ base).double())
    scale = truth.abs() + 1e-3
    err_fast = float(((fast32.double() - truth).abs() / scale).max())
    err_ref = float(((ref32.double() - truth).abs() / scale).max())
    assert err_fast < 1e-6 and err_fast < err_ref / 10, (err_fast, err_ref)
    torch.testing.assert_close(
        grad32.double(), ref_grad, rtol=1e-3, atol=1e-3 * float(ref_grad.abs().max())
    )

    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales)]
    gof_ray_params(*leaves, base.double()).sum().backward()
    assert all(x.grad is not None and bool(x.grad.abs().sum() > 0) for x in leaves)


def test_background_gradient_with_constant_channels():
    """The background's gradient does not depend on whether the channels need one."""
    means, quats, scales, opac, channels = make_scene(200, 3, seed=6)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    grads = []
    for backend in ("numba", "reference"):
        leaf = bg.clone().requires_grad_(True)
        maps = _gof(means, quats, scales, opac, channels, torch.eye(4, dtype=torch.float64),
                    backend=backend, background=leaf)  # fmt: skip
        (maps.render * torch.arange(3.0, dtype=torch.float64)).sum().backward()
        grads.append(leaf.grad)
    assert grads[0] is not None and float(grads[1].abs().sum()) > 0
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("with_bg", [False, True])
def test_kernels_match_reference_float32(with_bg):
    means, quats, scales, opac, channels = (x.float() for x in make_scene(400, 5))
    viewmat = torch.eye(4)
    bg = torch.rand(5) if with_bg else None
    stats: dict = {}
    kw = dict(background=bg)
    out = _gof(means, quats, scales, opac, channels, viewmat, CAM, **kw, stats=stats)
    ref = _gof(means, quats, scales, opac, channels, viewmat, CAM, **kw, backend="reference")
    _assert_maps_close(out, ref)
    assert (out.median_ids == ref.median_ids).float().mean() > 0.999
    assert stats["pairs"] > 0
    assert float(out.alpha.max()) > 0.9 and float(out.distortion.max()) > 0


def test_bounds_kernel_matches_the_reference_boxes():
    """The numba boxes equal the torch reference's, the empty box of a Gaussian that never
    reaches 1/255 and the unbounded one of a Gaussian around the camera included."""
    means, quats, scales, opac, _ = (x.float() for x in make_scene(400, 1, seed=3))
    means[0], scales[0] = torch.tensor([0.0, 0.0, 0.5]), torch.tensor([2.0, 2.0, 2.0])
    opac[1] = 0.002  # below 1/255
    params = gof_ray_params(means, quats, scales, torch.eye(4))
    for margins in ((0.0, 0.0), (0.01, 0.02)):
        box = ray_bounds(params, opac, *margins)
        ref = ray_bounds_reference(params, opac, *margins)
        assert np.array_equal(np.isinf(box), np.isinf(ref)), "empty / unbounded boxes differ"
        assert list(box[0]) == [-np.inf, np.inf, -np.inf, np.inf]
        assert list(box[1]) == [np.inf, -np.inf, np.inf, -np.inf]
        finite = np.isfinite(ref)
        assert finite.sum() > 1000
        np.testing.assert_allclose(box[finite], ref[finite], rtol=1e-12, atol=1e-12)


def test_bounds_hold_every_visible_ray():
    """The ray-space boxes the kernels skip entries with contain every alpha >= 1/255 ray."""
    means, quats, scales, opac, _ = (x.float() for x in make_scene(400, 1, seed=3))
    fx, fy, cx, cy, w, h = CAM
    params = gof_ray_params(means, quats, scales, torch.eye(4))
    box = torch.from_numpy(ray_bounds(params, opac, 0.0, 0.0))
    rays_x, rays_y = pixel_rays(w, h, fx, fy, cx, cy, torch.float32)
    ry, rx = torch.meshgrid(rays_y, rays_x, indexing="ij")
    rx, ry = rx.reshape(-1, 1), ry.reshape(-1, 1)
    g = params.T[:, None, :]
    d = [g[3 * i] * rx + g[3 * i + 1] * ry + g[3 * i + 2] for i in range(3)]
    e = [g[9 + 2 * i] * (rx - g[15]) + g[10 + 2 * i] * (ry - g[16]) for i in range(3)]
    alpha = opac * torch.exp(-0.5 * sum(x * x for x in e) / sum(x * x for x in d))
    seen = alpha >= 1 / 255
    inside = (rx >= box[:, 0]) & (rx <= box[:, 1]) & (ry >= box[:, 2]) & (ry <= box[:, 3])
    assert seen.any()
    assert not (seen & ~inside).any()
    assert (~inside).float().mean() > 0.5  # and the boxes do skip most pairs


def _pose_function(scene, bins, bg, dtype, backend="numba"):
    """(means, quats, scales, opac, channels, xi) -> all differentiable maps, fixed bins."""
    fx, fy, cx, cy = CAM[:4]
    fn = rasterize_gof if backend == "numba" else rasterize_gof_reference

    def f(means, quats, scales, opac, channels, xi):
        viewmat = se3_exp(xi) @ torch.eye(4, dtype=dtype)
        params = gof_ray_params(means, quats, scales, viewmat)
        out = fn(params, opac, channels, bins, fx, fy, cx, cy, background=bg)
        return tuple(getattr(out, k) for k in FIELDS)

    return f


def test_gradcheck_float64():
    """torch.autograd.gradcheck (fast mode) of every map wrt every input, through the pose."""
    means, quats, scales, opac, channels = make_scene(30, 2, seed=1)
    keep = (means[:, 2] > 1.0) & (opac > 0.1) & (means[:, 0].abs() < 4.0)
    means, quats, scales, opac, channels = (x[keep] for x in (means, quats, scales, opac, channels))
    scales = scales.clamp(min=0.05)  # keep alpha changes smooth at gradcheck's eps
    opac = opac * 0.6  # no early termination inside the finite differences
    bins = _bins(means, quats, scales, opac, torch.eye(4, dtype=torch.float64))
    bg = torch.tensor([0.3, 0.7], dtype=torch.float64)
    f = _pose_function((means,), bins, bg, torch.float64)
    xi = torch.zeros(6, dtype=torch.float64)
    inputs = tuple(
        x.clone().requires_grad_(True) for x in (means, quats, scales, opac, channels, xi)
    )
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gradients_match_reference(dtype):
    """Elementwise kernel gradients vs the reference's autograd for every input."""
    scene = [x.to(dtype) for x in make_scene(200, 3, seed=2)]
    bins = _bins(*scene[:4], torch.eye(4, dtype=dtype))
    g = torch.Generator().manual_seed(5)
    bg = torch.rand(3, generator=g, dtype=dtype)
    xi = torch.tensor([0.01, -0.02, 0.03, 0.01, 0.02, -0.01], dtype=dtype)
    h, w = CAM[5], CAM[4]
    weights = (
        [torch.randn(h, w, 3, generator=g, dtype=dtype)]
        + [torch.randn(h, w, generator=g, dtype=dtype) for _ in range(3)]
        + [
            torch.randn(h, w, 3, generator=g, dtype=dtype),
            torch.randn(h, w, generator=g, dtype=dtype),
        ]
    )

    def grads(backend):
        leaves = [x.clone().requires_grad_(True) for x in (*scene, xi, bg)]
        f = _pose_function(None, bins, leaves[6], dtype, backend)
        maps = f(*leaves[:6])
        sum((m * wt).sum() for m, wt in zip(maps, weights, strict=True)).backward()
        return [x.grad for x in leaves]

    names = ("means", "quats", "scales", "opacities", "channels", "xi", "background")
    tol = 1e-9 if dtype == torch.float64 else 2e-4
    for name, a, b in zip(names, grads("numba"), grads("reference"), strict=True):
        scale = max(1.0, float(b.abs().max()))
        err = float((a - b).abs().max())
        assert err <= tol * scale, f"{name}: max error {err:.3g} (scale {scale:.3g})"


def _single(mean, quat, scale, opacity=0.9, dtype=torch.float64):
    means = torch.tensor([mean], dtype=dtype)
    quats = torch.tensor([quat], dtype=dtype)
    scales = torch.tensor([scale], dtype=dtype)
    return means, quats, scales, torch.tensor([opacity], dtype=dtype)


def _pixel_of(point, cam=CAM):
    fx, fy, cx, cy = cam[:4]
    return int(fx * point[0] / point[2] + cx), int(fy * point[1] / point[2] + cy)


def test_flat_gaussian_head_on():
    z = 4.0
    mean = (0.3 * z / CAM[0], -0.2 * z / CAM[1], z)
    means, quats, scales, opac = _single(mean, (1, 0, 0, 0), (0.4, 0.3, 1e-6))
    out = _gof(means, quats, scales, opac, torch.ones(1, 1, dtype=torch.float64),
               torch.eye(4, dtype=torch.float64))  # fmt: skip
    x, y = _pixel_of(mean)
    assert out.alpha[y, x] > 0.85
    assert abs(float(out.depth[y, x]) - z) < 1e-6
    assert abs(float(out.median_depth[y, x]) - z) < 1e-6
    n = torch.nn.functional.normalize(out.normal[y, x], dim=0)
    torch.testing.assert_close(n, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    assert float(out.distortion.abs().max()) < 1e-12  # one Gaussian: no distortion


def test_tilted_flat_gaussian_is_a_plane():
    """A surfel renders its plane: ray-plane depths and the plane normal facing the camera."""
    angle = math.radians(35.0)
    quat = (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)  # about the camera x axis
    mean = (0.1, 0.05, 5.0)
    means, quats, scales, opac = _single(mean, quat, (0.8, 0.8, 1e-6))
    out = _gof(means, quats, scales, opac, torch.ones(1, 1, dtype=torch.float64),
               torch.eye(4, dtype=torch.float64))  # fmt: skip
    plane_n = quat_to_matrix(quats)[0][:, 2]  # the flat axis
    plane_n = plane_n if plane_n[2] < 0 else -plane_n  # towards the camera
    fx, fy, cx, cy, w, h = CAM
    x0, y0 = _pixel_of(mean)
    mu = torch.tensor(mean, dtype=torch.float64)
    for dx, dy in ((0, 0), (3, 2), (-2, -4), (1, 5)):
        x, y = x0 + dx, y0 + dy
        assert out.alpha[y, x] > 0.5
        r = torch.tensor([(x + 0.5 - cx) / fx, (y + 0.5 - cy) / fy, 1.0], dtype=torch.float64)
        t_plane = float(plane_n @ mu / (plane_n @ r))
        assert abs(float(out.median_depth[y, x]) - t_plane) < 1e-5
        n = torch.nn.functional.normalize(out.normal[y, x], dim=0)
        torch.testing.assert_close(n, plane_n, atol=1e-6, rtol=0)


def test_distortion_of_two_gaussians_on_one_ray():
    means = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 6.0]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=torch.float64)
    scales = torch.tensor([[0.3, 0.3, 1e-6]] * 2, dtype=torch.float64)
    opac = torch.tensor([0.5, 0.8], dtype=torch.float64)
    cam = (50.0, 50.0, 16.0, 16.0, 32, 32)
    out = _gof(means, quats, scales, opac, torch.ones(2, 1, dtype=torch.float64),
               torch.eye(4, dtype=torch.float64), cam)  # fmt: skip
    y = x = 15  # ray (-0.01, -0.01, 1): both surfels at their own z
    assert float(out.distortion[y, x]) > 0
    # 2DGS/GoF: w1 w2 (m1 - m2)^2 / alpha^2 with m = far (t - near) / ((far - near) t).
    a1, a2 = (
        0.5 * math.exp(-0.5 * (3 * 0.01 / 0.3) ** 2 * 2),
        0.8 * math.exp(-0.5 * (6 * 0.01 / 0.3) ** 2 * 2),
    )
    w1, w2 = a1, (1 - a1) * a2
    m1, m2 = (GOF_FAR * (t - GOF_NEAR) / ((GOF_FAR - GOF_NEAR) * t) for t in (3.0, 6.0))
    expect = w1 * w2 * (m1 - m2) ** 2 / ((w1 + w2) ** 2 + 1e-7)
    assert abs(float(out.distortion[y, x]) - expect) < 1e-6 * expect
    single = _gof(means[:1], quats[:1], scales[:1], opac[:1],
                  torch.ones(1, 1, dtype=torch.float64), torch.eye(4, dtype=torch.float64),
                  cam)  # fmt: skip
    assert float(single.distortion.abs().max()) < 1e-12


def test_small_far_gaussians_agree_with_ewa():
    """Small isotropic Gaussians far away: ray-Gaussian and EWA splatting render alike."""
    g = torch.Generator().manual_seed(4)
    n = 60
    cam = (300.0, 300.0, 33.0, 30.0, 64, 64)
    z = 40.0 + 5 * torch.rand(n, generator=g)
    means = torch.stack([(torch.rand(n, generator=g) - 0.5) * 0.2 * z,
                         (torch.rand(n, generator=g) - 0.5) * 0.2 * z, z], 1)  # fmt: skip
    scales = (0.3 + 0.2 * torch.rand(n, 1, generator=g)).expand(n, 3).contiguous()
    quats = torch.randn(n, 4, generator=g)
    opac = 0.2 + 0.6 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    ewa = rasterize(means, quats, scales, opac, colors, torch.eye(4), cam, backend="numba")
    gof = _gof(means, quats, scales, opac, colors, torch.eye(4), cam)
    assert float(gof.alpha.max()) > 0.5
    assert float((ewa.alpha - gof.alpha).abs().max()) < 0.03
    assert float((ewa.render - gof.render).abs().max()) < 0.03


def test_nothing_visible_gives_background_and_zero_gradients():
    means, quats, scales, opac, channels = (x.float() for x in make_scene(20, 2))
    means = means.clone()
    means[:, 2] = -3.0  # all behind the camera
    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, channels)]
    bg = torch.tensor([0.2, 0.4])
    out = _gof(*leaves, torch.eye(4), background=bg)
    torch.testing.assert_close(out.render, bg.expand_as(out.render))
    assert float(out.alpha.detach().abs().max()) == 0.0
    sum(getattr(out, k).sum() for k in FIELDS).backward()
    assert all(float(x.grad.abs().max()) == 0.0 for x in leaves[3:])


def test_public_rasterize_gof_mode_matches_the_host_glue_and_gives_view_space_gradients():
    g = torch.Generator().manual_seed(3)
    n = 200
    means = torch.randn(n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 4.0])
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=1, keepdim=True)
    scales = torch.rand(n, 3, generator=g) * 0.1 + 0.02
    opac = torch.rand(n, generator=g) * 0.7 + 0.2
    ch = torch.rand(n, 4, generator=g)
    w2c = torch.eye(4)
    cam = (70.0, 72.0, 31.3, 22.8, 64, 48)
    ref = _gof(means, quats, scales, opac, ch, w2c, cam)
    m = means.clone().requires_grad_()
    out = rasterize(m, quats, scales, opac, ch, w2c, cam, mode="gof")
    # rasterize takes the center rays from the 2D means (float32 rounding of (f u + c - c) / f),
    # so agreement is to float32 round-off, not bitwise.
    assert torch.allclose(out.render, ref.render, atol=1e-5)
    assert torch.allclose(out.extras["normals"], ref.normal, atol=1e-5)
    scale = float(ref.distortion.abs().max())
    assert (out.extras["distortion"] - ref.distortion).abs().max() < 1e-2 * scale
    assert torch.allclose(out.median_depth, ref.median_depth, atol=1e-4)
    out.render.sum().backward()
    grad = out.means2d_grad()
    assert grad is not None and grad[out.visible].abs().sum() > 0
    assert torch.isfinite(m.grad).all()
