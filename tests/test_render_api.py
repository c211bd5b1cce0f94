"""The public ``rasterize`` API: backends agree, gradients, pose refinement, bad input."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from gsffs.errors import InputError
from gsffs.geometry import (
    PinholeCamera,
    left_update,
    make_transform,
    rotation_error_deg,
    se3_exp,
    so3_exp,
    translation_error,
)
from gsffs.localize.refine import PoseParameter
from gsffs.render import RenderOutput, rasterize

CAM = PinholeCamera(fx=90.0, fy=85.0, cx=43.7, cy=27.1, width=80, height=60)  # off center


def _pose(seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rot = so3_exp(0.1 * torch.randn(3, generator=g, dtype=torch.float64))
    return make_transform(rot, 0.1 * torch.randn(3, generator=g, dtype=torch.float64)).to(dtype)


def _mixed_scene(n: int = 300, n_ch: int = 5, seed: int = 0, dtype=torch.float32):
    """Random Gaussians in front of the camera plus the awkward cases, world = camera frame."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    means = torch.stack([(rand(n) - 0.5) * 3.0, (rand(n) - 0.5) * 2.2, 1.5 + 3 * rand(n)], -1)
    scales = 0.02 + 0.15 * rand(n, 3)
    opac = 0.05 + 0.9 * rand(n)
    k = n // 10
    scales[:k] = 0.001 + 0.002 * rand(k, 3)  # tiny: sub-pixel, radius ~1
    scales[k : k + 5] = 1.0 + rand(5, 3)  # huge: cover the image
    means[k + 5 : k + 15, 2] = -1 - rand(10)  # behind the camera
    opac[k + 15 : k + 25] = 0.0  # zero opacity
    means[k + 25 : k + 35, 0] = 4 + 3 * rand(10)  # off-image
    means[k + 35 : k + 45, :2] = means[k + 45 : k + 55, :2]  # overlapping pairs
    opac[k + 55 : k + 65] = 1.0  # opaque: clamp at 0.99 and early termination
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    channels = rand(n, n_ch) * 2 - 0.5
    out = (means, quats, scales, opac, channels)
    return tuple(x.to(dtype) for x in out)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("mode", ["plain", "antialiased+filter3d+background"])
def test_numba_matches_reference_forward(dtype, mode):
    means, quats, scales, opac, ch = _mixed_scene(dtype=dtype, seed=1)
    kw = {}
    if mode != "plain":
        g = torch.Generator().manual_seed(2)
        kw = dict(
            antialiased=True,
            filter_3d=(0.01 * torch.rand(len(means), generator=g)).to(dtype),
            background=torch.linspace(0.1, 0.9, ch.shape[1], dtype=dtype),
        )
    viewmat = _pose(3, dtype)
    fast = rasterize(means, quats, scales, opac, ch, viewmat, CAM, backend="numba", **kw)
    ref = rasterize(means, quats, scales, opac, ch, viewmat, CAM, backend="reference", **kw)
    assert fast.backend == "numba" and ref.backend == "reference"
    assert fast.visible.sum() < len(means)  # some were culled
    assert 0 < fast.n_pairs and fast.n_intersections == ref.n_intersections
    for name in ("render", "alpha", "depth", "median_depth"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5, msg=name)
    assert torch.equal(fast.median_ids, ref.median_ids)
    assert fast.render.shape == (CAM.height, CAM.width, ch.shape[1])
    assert (fast.alpha > 0.5).float().mean() > 0.5  # the scene covers the image


def test_numba_matches_reference_gradients_float32():
    means, quats, scales, opac, ch = _mixed_scene(seed=4)
    viewmat = _pose(5, torch.float32)
    w = torch.randn(CAM.height, CAM.width, ch.shape[1], generator=torch.Generator().manual_seed(6))
    grads = {}
    for backend in ("numba", "reference"):
        leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, ch)]
        xi = torch.zeros(6, requires_grad=True)
        out = rasterize(*leaves, left_update(xi, viewmat), CAM, backend=backend)
        loss = (out.render * w).sum() + out.alpha.sum() + 0.1 * out.depth.sum()
        loss.backward()
        grads[backend] = [x.grad for x in leaves] + [xi.grad, out.means2d.grad]
    names = ["means", "quats", "scales", "opacities", "channels", "xi", "means2d"]
    for name, a, b in zip(names, grads["numba"], grads["reference"], strict=True):
        scale = b.abs().max()
        assert scale > 0, name
        assert (a - b).abs().max() <= 1e-4 * scale, (name, (a - b).abs().max(), scale)


@pytest.mark.parametrize("depth_weight", [0.0, 0.1])
def test_pose_gradient_on_constant_channels_matches_reference(depth_weight):
    """Pose refinement renders fixed channels: the kernel then skips dL/dcolour unless the
    depth (which moves with the pose) has a gradient; the pose gradient must not change."""
    means, quats, scales, opac, ch = _mixed_scene(seed=7)
    viewmat = _pose(8, torch.float32)
    w = torch.randn(CAM.height, CAM.width, ch.shape[1], generator=torch.Generator().manual_seed(9))
    grads = {}
    for backend in ("numba", "reference"):
        xi = torch.zeros(6, requires_grad=True)
        out = rasterize(
            means, quats, scales, opac, ch, left_update(xi, viewmat), CAM, backend=backend
        )
        loss = (out.render * w).sum() + out.alpha.sum() + depth_weight * out.depth.sum()
        loss.backward()
        grads[backend] = xi.grad
    scale = grads["reference"].abs().max()
    assert scale > 0
    assert (grads["numba"] - grads["reference"]).abs().max() <= 1e-4 * scale


def _gradcheck_scene():
    """Few large, semi-transparent Gaussians that cover every tile of a small image, so that
    no finite-difference step can change the binning, cross the 1/255 cut, the 0.99 clamp or
    the termination threshold."""
    means = torch.tensor(
        [[0.1, -0.05, 2.0], [-0.15, 0.1, 2.4], [0.05, 0.12, 3.0], [0.2, 0.1, 2.7]],
        dtype=torch.float64,
    )
    quats = torch.tensor(
        [[0.9, 0.1, -0.2, 0.3], [0.7, -0.3, 0.4, 0.1], [1.0, 0.2, 0.1, -0.1], [0.5, 0.5, 0.3, 0.6]],
        dtype=torch.float64,
    )
    scales = torch.tensor(
        [[1.0, 0.8, 0.9], [0.9, 1.2, 0.7], [1.3, 1.0, 1.2], [0.9, 0.9, 1.4]],
        dtype=torch.float64,
    )
    opac = torch.tensor([0.55, 0.4, 0.7, 0.35], dtype=torch.float64)
    ch = torch.tensor([[0.2, 0.9], [0.7, -0.3], [0.5, 0.4], [-0.2, 0.8]], dtype=torch.float64)
    return means, quats, scales, opac, ch


GC_CAM = (30.0, 28.0, 17.3, 11.6, 32, 24)  # 2 x 2 tiles of 16 px, off-center principal point


@pytest.mark.parametrize(
    "backend, mode",
    [("numba", "classic"), ("numba", "antialiased+filter3d"), ("reference", "classic")],
)
def test_gradcheck_full_pipeline(backend, mode):
    base = _gradcheck_scene()
    viewmat = _pose(7)
    gen = torch.Generator().manual_seed(8)
    h, w = GC_CAM[5], GC_CAM[4]
    wr = torch.randn(h, w, 2, generator=gen, dtype=torch.float64)
    wa, wd, wm = (torch.randn(h, w, generator=gen, dtype=torch.float64) for _ in range(3))
    kw = dict(tile_size=16)
    if mode != "classic":
        kw.update(
            antialiased=True, filter_3d=torch.tensor([0.02, 0.05, 0.01, 0.03], dtype=torch.float64)
        )

    def f(means, quats, scales, opac, ch, xi):
        pose = left_update(xi, viewmat)
        out = rasterize(means, quats, scales, opac, ch, pose, GC_CAM, backend=backend, **kw)
        # Random projections of every output keep gradcheck to a few backward passes.
        return torch.stack(
            [(out.render * wr).sum(), (out.alpha * wa).sum(), (out.depth * wd).sum(),
             (out.median_depth * wm).sum()]
        )  # fmt: skip

    out = rasterize(*base, viewmat, GC_CAM, backend=backend, **kw)
    assert out.visible.all() and out.n_intersections == 4 * 4  # every Gaussian in every tile
    # Far from every threshold: each (pixel, Gaussian) alpha in [2/255, 0.9], T > 1e-3.
    ys, xs = torch.meshgrid(torch.arange(24.0) + 0.5, torch.arange(32.0) + 0.5, indexing="ij")
    d = torch.stack([xs, ys], -1)[..., None, :] - out.means2d.detach()  # [H, W, N, 2]
    a, b, c = out.conics.detach().unbind(-1)
    sigma = 0.5 * (a * d[..., 0] ** 2 + c * d[..., 1] ** 2) + b * d[..., 0] * d[..., 1]
    alpha = out.opacities.detach() * torch.exp(-sigma)
    assert alpha.min() > 2 / 255 and alpha.max() < 0.9 and out.alpha.max() < 0.999
    xi = torch.tensor([0.01, -0.02, 0.015, 0.01, 0.02, -0.01], dtype=torch.float64)
    inputs = [x.clone().requires_grad_(True) for x in (*base, xi)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("mode", ["ewa", "gof"])
def test_tile_size_changes_only_the_speed(mode):
    """Tiles of 16, 8 and 5 px (not dividing the image) give the same maps and gradients
    (up to float32 rounding: a tile's vectorised loop and its scalar remainder round
    differently, which can flip a threshold test at a rare pixel)."""
    means, quats, scales, opac, ch = _mixed_scene(seed=4)
    outs, entries = [], []
    for tile in (16, 8, 5):
        m = means.clone().requires_grad_(True)
        out = rasterize(m, quats, scales, opac, ch, _pose(3, torch.float32), CAM, mode=mode,
                        tile_size=tile)  # fmt: skip
        (out.render.sum() + out.alpha.sum()).backward()
        outs.append((out.render.detach(), out.alpha.detach(), out.depth.detach(), m.grad))
        entries.append(out.n_intersections)
    assert entries[0] < entries[1] < entries[2]  # the tile size was used: smaller, more entries
    for other in outs[1:]:
        for a, b in zip(outs[0], other, strict=True):
            off = (a - b).abs() > 1e-3 * a.abs().max()
            assert off.float().mean() < 0.005, off.float().mean()


def test_view_space_gradient_retained():
    means, quats, scales, opac, ch = _mixed_scene(n=100, seed=9)
    means.requires_grad_(True)
    out = rasterize(means, quats, scales, opac, ch, torch.eye(4), CAM)
    out.render.sum().backward()
    grad = out.means2d_grad()
    assert grad is not None and grad.shape == (100, 2)
    assert (grad[~out.visible] == 0).all() and grad[out.visible].abs().sum() > 0


def _smooth_scene(n: int, n_ch: int, seed: int, z_range: tuple[float, float]):
    """Gaussians filling a box in front of the camera, channels smooth in position."""
    g = torch.Generator().manual_seed(seed)
    z0, z1 = z_range
    lo = torch.tensor([-0.45 * z1, -0.35 * z1, z0])
    hi = torch.tensor([0.45 * z1, 0.35 * z1, z1])
    means = lo + (hi - lo) * torch.rand(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    scales = 0.05 + 0.1 * torch.rand(n, 3, generator=g)
    opac = 0.5 + 0.5 * torch.rand(n, generator=g)
    freq = 3.0 * torch.randn(3, n_ch, generator=g)
    phase = 2 * math.pi * torch.rand(n_ch, generator=g)
    return means, quats, scales, opac, torch.sin(means @ freq + phase)


@pytest.fixture
def one_torch_thread():
    """The projection's [N]-sized ops are too small to gain from threads, and on a shared
    2-core machine an OpenMP barrier waiting for a busy core costs milliseconds per op."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def test_pose_recovery(one_torch_thread):
    """Refine a pose perturbed by 5 deg and 10% of the scene depth on a 32-channel map."""
    t0 = time.perf_counter()
    z_range = (3.0, 9.0)
    depth = sum(z_range) / 2  # scene depth
    scene = _smooth_scene(2000, 32, seed=10, z_range=z_range)
    cam = PinholeCamera(70.0, 70.0, 41.3, 28.7, 80, 60)
    gt = make_transform(so3_exp(torch.tensor([0.05, -0.08, 0.03])), torch.tensor([0.1, -0.05, 0.2]))
    target = rasterize(*scene, gt, cam).render.detach()
    assert target.abs().mean() > 0.1
    g = torch.Generator().manual_seed(11)
    axis = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0)
    direction = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0)
    delta = torch.cat([0.1 * depth * direction, math.radians(5.0) * axis])
    init = se3_exp(delta) @ gt
    gt_np = gt.double().numpy()
    assert abs(rotation_error_deg(init.double().numpy(), gt_np) - 5.0) < 1e-3
    assert abs(translation_error(init.double().numpy(), gt_np) - 0.1 * depth) < 1e-3

    # Translation in units of the scene depth: one learning rate fits both parts (notes 3).
    pose = PoseParameter(init, translation_scale=depth)
    steps = 150
    opt = torch.optim.Adam(pose.parameters(), lr=0.02)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.05 ** (i / steps))
    for _ in range(steps):
        opt.zero_grad()
        out = rasterize(*scene, pose.matrix(), cam)
        loss = ((out.render - target) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
        pose.commit()  # left update folded into the pose, xi back to 0
    est = pose.base.double().numpy()
    rot_err = float(rotation_error_deg(est, gt_np))
    trans_err = float(translation_error(est, gt_np))
    elapsed = time.perf_counter() - t0
    print(f"pose recovery: {rot_err:.4f} deg, {trans_err / depth:.2e} x depth, {elapsed:.1f} s")
    assert rot_err < 0.1, (rot_err, trans_err)
    assert trans_err < 0.005 * depth, (rot_err, trans_err)


def test_empty_scene_renders_background():
    n_ch = 4
    bg = torch.tensor([0.1, 0.2, 0.3, 0.4])
    empty = [
        torch.zeros(0, 3),
        torch.zeros(0, 4),
        torch.zeros(0, 3),
        torch.zeros(0),
        torch.zeros(0, n_ch),
    ]
    for backend in ("numba", "reference"):
        xi = torch.zeros(6, requires_grad=True)
        pose = left_update(xi, torch.eye(4))
        out = rasterize(*empty, pose, CAM, background=bg, backend=backend)
        assert isinstance(out, RenderOutput)
        assert out.render.shape == (CAM.height, CAM.width, n_ch)
        assert torch.equal(out.render, bg.expand_as(out.render))
        assert (out.alpha == 0).all() and (out.depth == 0).all() and (out.median_depth == 0).all()
        assert out.n_pairs == 0 and out.radii.shape == (0,)
        out.render.sum().backward()  # a well-defined (zero) pose gradient
        assert torch.equal(xi.grad, torch.zeros(6))
    # Everything culled (behind the camera): the same.
    means, quats, scales, opac, ch = _mixed_scene(n=100)
    means[:, 2] = -means[:, 2].abs() - 1
    out = rasterize(means, quats, scales, opac, ch, torch.eye(4), CAM)
    assert (out.render == 0).all() and (out.alpha == 0).all() and not out.visible.any()


def _good():
    means, quats, scales, opac, ch = _mixed_scene(n=100, n_ch=3)
    return dict(
        means=means, quats=quats, scales=scales, opacities=opac, channels=ch, viewmat=torch.eye(4)
    )


def _with(name, fn):
    kw = _good()
    kw[name] = fn(kw[name])
    return kw


def _set(i, v):
    def fn(x):
        x = x.clone()
        x.view(-1)[i] = v
        return x

    return fn


BAD = {
    "means NaN": (_with("means", _set(4, float("nan"))), "means: contains NaN"),
    "means Inf": (_with("means", _set(0, float("inf"))), "means: contains NaN or Inf"),
    "quats NaN": (_with("quats", _set(3, float("nan"))), "quats: contains NaN"),
    "quats zero": (
        _with("quats", lambda q: torch.cat([torch.zeros(1, 4), q[1:]])),
        "quats: a quaternion has zero norm",
    ),
    "scales zero": (_with("scales", _set(2, 0.0)), "scales: must be > 0"),
    "scales negative": (_with("scales", _set(5, -0.1)), "scales: must be > 0"),
    "scales Inf": (_with("scales", _set(5, float("inf"))), "scales: contains NaN or Inf"),
    "opacity > 1": (_with("opacities", _set(1, 1.5)), "opacities: must lie in [0, 1]"),
    "opacity NaN": (_with("opacities", _set(1, float("nan"))), "opacities: contains NaN"),
    "channels Inf": (_with("channels", _set(7, float("-inf"))), "channels: contains NaN"),
    "viewmat NaN": (_with("viewmat", _set(3, float("nan"))), "viewmat: contains NaN"),
    "viewmat scaled": (
        _with("viewmat", lambda v: v * torch.tensor([1.1, 1.1, 1.1, 1.0])[:, None]),
        "viewmat: the 3x3 block is not a rotation",
    ),
    "viewmat reflection": (
        _with("viewmat", lambda v: torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0]))),
        "not a rotation",
    ),
    "viewmat last row": (_with("viewmat", _set(12, 0.5)), "viewmat: last row"),
    "viewmat shape": (_with("viewmat", lambda v: v[:3]), "viewmat: expected shape [4, 4]"),
    "means shape": (_with("means", lambda m: m[:, :2]), "means: expected shape [*, 3]"),
    "mismatched N": (_with("scales", lambda s: s[:-1]), "scales: expected shape [100, 3]"),
    "channels N": (_with("channels", lambda c: c[:-2]), "channels: expected shape [100, *]"),
    "opacities 2d": (_with("opacities", lambda o: o[:, None]), "opacities: expected shape [100]"),
    "int dtype": (_with("quats", lambda q: q.long()), "quats: expected a floating-point tensor"),
    "mixed dtype": (_with("scales", lambda s: s.double()), "scales: dtype torch.float64 differs"),
    "not a tensor": (_with("means", lambda m: m.numpy()), "means: expected a torch.Tensor"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_names_the_problem(case):
    kw, message = BAD[case]
    with pytest.raises(InputError, match=None) as info:
        rasterize(camera=CAM, **kw)
    assert message in str(info.value), str(info.value)


def test_bad_arguments_other_than_tensors():
    kw = _good()
    with pytest.raises(InputError, match="camera: fx, fy must be finite and > 0"):
        rasterize(camera=(0.0, 1.0, 2.0, 2.0, 4, 4), **kw)
    with pytest.raises(InputError, match="camera: width and height"):
        rasterize(camera=(1.0, 1.0, 2.0, 2.0, 0, 4), **kw)
    with pytest.raises(InputError, match="camera: expected"):
        rasterize(camera=(1.0, 1.0, 2.0), **kw)
    with pytest.raises(InputError, match="backend: expected one of"):
        rasterize(camera=CAM, backend="cuda", **kw)
    with pytest.raises(InputError, match="background: expected shape \\[3\\]"):
        rasterize(camera=CAM, background=torch.zeros(4), **kw)
    with pytest.raises(InputError, match="filter_3d: must be >= 0"):
        rasterize(camera=CAM, filter_3d=-torch.ones(100), **kw)
    with pytest.raises(InputError, match="near/far"):
        rasterize(camera=CAM, near=0.0, **kw)
    with pytest.raises(InputError, match="tile_size: expected a positive int"):
        rasterize(camera=CAM, tile_size=0, **kw)
    with pytest.raises(InputError, match="xi: expected a \\[6\\] tensor"):
        left_update(torch.zeros(3), kw["viewmat"])


def test_numpy_viewmat_is_accepted():
    kw = _good()
    a = rasterize(camera=CAM, **kw)
    kw["viewmat"] = np.eye(4)
    b = rasterize(camera=CAM, **kw)
    assert torch.equal(a.render, b.render)


def test_gsplat_backend_on_cuda():
    if not torch.cuda.is_available():
        pytest.skip("gsplat backend needs CUDA; torch.cuda.is_available() is False here")
    pytest.importorskip("gsplat", reason="gsplat is not installed (pip install 'gsffs[cuda]')")
    means, quats, scales, opac, ch = _mixed_scene(n_ch=40)  # > 32 channels: gsplat chunks
    viewmat = _pose(12, torch.float32)
    ref = rasterize(means, quats, scales, opac, ch, viewmat, CAM, backend="numba")
    dev = [x.cuda().requires_grad_(True) for x in (means, quats, scales, opac, ch)]
    out = rasterize(*dev, viewmat.cuda(), CAM)  # auto -> gsplat on CUDA
    assert out.backend == "gsplat" and out.median_depth is None
    torch.testing.assert_close(out.render.cpu(), ref.render, rtol=0, atol=2e-3)
    torch.testing.assert_close(out.alpha.cpu(), ref.alpha, rtol=0, atol=2e-3)
    torch.testing.assert_close(out.depth.cpu(), ref.depth, rtol=0, atol=2e-2)
    out.render.sum().backward()
    assert out.means2d_grad() is not None and torch.isfinite(dev[0].grad).all()


def test_gsplat_backend_needs_cuda_tensors():
    from gsffs.render.gsplat_backend import rasterize_gsplat

    means, quats, scales, opac, ch = _mixed_scene(n=100)
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        rasterize_gsplat(means, quats, scales, opac, ch, torch.eye(4), (1.0, 1.0, 1.0, 1.0, 4, 4))


def test_gsplat_missing_gives_a_clear_error():
    try:
        import gsplat  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("gsplat is installed here; the missing-package message cannot be tested")
    from gsffs.render.gsplat_backend import import_gsplat

    with pytest.raises(ImportError, match="pip install 'gsffs\\[cuda\\]'"):
        import_gsplat()
