"""The fused numba projection (``project_gaussians``) against the torch reference."""

from __future__ import annotations

import numba
import pytest
import torch

from gsffs.geometry import make_transform, so3_exp
from gsffs.render.projection import FOV_CLAMP, project_gaussians, project_gaussians_reference

FX, FY, CX, CY, W, H = 200.0, 180.0, 71.3, 52.9, 160, 120  # principal point off center
CAM = (FX, FY, CX, CY, W, H)
FAR = 50.0
FIELDS = ("means2d", "conics", "depths", "opacities", "cov2d")
INPUTS = ("means", "quats", "scales", "opacities", "viewmat")


def _scene(n: int, dtype: torch.dtype, seed: int = 0) -> list[torch.Tensor]:
    """n random Gaussians seen by a rotated camera, then the special cases: behind the
    camera, at z = 0, nearer than near, beyond far, far outside the image (beyond the FOV
    clamp, in x and in y, on both sides), just off-image with a disc reaching in, and
    degenerate scales (a needle, a point, a huge one)."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    viewmat = make_transform(
        so3_exp(0.3 * torch.randn(3, generator=g, dtype=f64)),
        0.2 * torch.randn(3, generator=g, dtype=f64),
    )
    z = 1.0 + 8.0 * torch.rand(n, generator=g, dtype=f64)
    # x/z, y/z over the image and beyond the clamped field of view (~[-0.48, 0.56] in x).
    xy = (torch.rand(n, 2, generator=g, dtype=f64) * 1.7 - 0.8) * z[:, None]
    cam = [torch.cat([xy, z[:, None]], 1)]
    scales = [0.01 + 0.3 * torch.rand(n, 3, generator=g, dtype=f64)]
    special = [
        ([0.3, 0.1, -2.0], 0.1),  # behind the camera
        ([0.2, -0.1, 0.0], 0.1),  # z = 0
        ([0.0, 0.0, 0.005], 0.05),  # nearer than near
        ([1.0, 1.0, 60.0], 1.0),  # beyond far
        ([20.0, 0.0, 2.0], 0.1),  # x/z = 10: clamped Jacobian, off-image
        ([-20.0, 0.0, 2.0], 0.1),
        ([0.0, 30.0, 3.0], 0.1),
        ([0.0, -30.0, 3.0], 0.1),
        ([-0.75, 0.0, 2.0], 0.1),  # center off-image on the left, disc reaches in
        ([0.1, 0.1, 3.0], 1e-9),  # a point: only the dilation is left
        ([0.0, 0.2, 4.0], 3.0),  # huge, around the camera's view
    ]
    for p, s in special:
        cam.append(torch.tensor([p], dtype=f64))
        scales.append(torch.full((1, 3), s, dtype=f64))
    cam.append(torch.tensor([[0.2, -0.3, 2.5]], dtype=f64))
    scales.append(torch.tensor([[0.2, 1e-4, 1e-4]], dtype=f64))  # a needle
    cam = torch.cat(cam)
    rot, t = viewmat[:3, :3], viewmat[:3, 3]
    means = (cam - t) @ rot  # world points that land at cam
    m = len(means)
    quats = torch.randn(m, 4, generator=g, dtype=f64)
    opac = torch.rand(m, generator=g, dtype=f64)
    return [x.to(dtype) for x in (means, quats, torch.cat(scales), opac, viewmat)]


def _leaves(inputs, requires=(True,) * 5):
    return [x.detach().clone().requires_grad_(r) for x, r in zip(inputs, requires, strict=True)]


def _loss(proj, weights):
    return sum((getattr(proj, f) * w).sum() for f, w in zip(FIELDS, weights, strict=True))


def _weights(proj, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return [
        torch.randn(getattr(proj, f).shape, generator=g, dtype=proj.conics.dtype) for f in FIELDS
    ]


def _run(fn, inputs, requires=(True,) * 5, seed: int = 1, **kw):
    """(projection, input gradients) of a random linear loss of every float output."""
    leaves = _leaves(inputs, requires)
    proj = fn(*leaves, *CAM, far=FAR, **kw)
    _loss(proj, _weights(proj, seed)).backward()
    return proj, [x.grad for x in leaves]


def _close(a, b, rtol, atol_rel, name=""):
    """Elementwise close, with the absolute tolerance relative to b's largest entry."""
    atol = atol_rel * float(b.abs().max()) if b.numel() else 0.0
    torch.testing.assert_close(a, b, rtol=rtol, atol=atol, msg=lambda m: f"{name}: {m}")


TOLS = {torch.float64: (1e-9, 1e-12), torch.float32: (1e-4, 1e-6)}
GRAD_TOLS = {torch.float64: (1e-8, 1e-11), torch.float32: (2e-2, 2e-4)}


@pytest.mark.parametrize("antialiased", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_forward_matches_reference(dtype, antialiased):
    inputs = _scene(400, dtype)
    with torch.no_grad():
        got = project_gaussians(*inputs, *CAM, far=FAR, antialiased=antialiased)
        want = project_gaussians_reference(*inputs, *CAM, far=FAR, antialiased=antialiased)
    rtol, atol_rel = TOLS[dtype]
    for f in FIELDS:
        x, y = getattr(got, f), getattr(want, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        _close(x, y, rtol, atol_rel, f)
    assert got.radii.dtype == torch.int32
    assert torch.equal(got.radii, want.radii)
    # The scene has what it is meant to have: culled, clamped, visible Gaussians.
    radii = want.radii
    assert (radii[-12:-4] == 0).all() and radii[-4] > 0 and (radii[:-12] > 0).sum() > 80
    assert (radii[:-12] == 0).sum() > 10  # random ones outside the image too


@pytest.mark.parametrize("antialiased", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gradients_match_reference(dtype, antialiased):
    inputs = _scene(400, dtype, seed=2)
    got, g_got = _run(project_gaussians, inputs, antialiased=antialiased)
    want, g_want = _run(project_gaussians_reference, inputs, antialiased=antialiased)
    rtol, atol_rel = GRAD_TOLS[dtype]
    for name, a, b in zip(INPUTS, g_got, g_want, strict=True):
        assert a is not None and a.shape == b.shape and a.dtype == b.dtype, name
        _close(a, b, rtol, atol_rel, name)
    assert g_got[-1][3].abs().max() == 0  # the viewmat's last row is constant


def _field_grads(fn, inputs, field, antialiased):
    leaves = _leaves(inputs)
    proj = fn(*leaves, *CAM, far=FAR, antialiased=antialiased)
    getattr(proj, field).sum().backward()
    return [x.grad for x in leaves]


def test_culled_gaussians_get_the_reference_gradients():
    """Each special Gaussian alone, each output's gradient: the masks route exactly what
    torch autograd routes (e.g. x/z of a culled Gaussian through the safe depth 1)."""
    inputs = _scene(0, torch.float64)
    for aa in (False, True):
        for f in FIELDS:
            for i in range(len(inputs[0])):
                one = [x[i : i + 1] for x in inputs[:4]] + [inputs[4]]
                got = _field_grads(project_gaussians, one, f, aa)
                want = _field_grads(project_gaussians_reference, one, f, aa)
                # Tolerance relative to the largest gradient of this output: some entries
                # are zero up to rounding (e.g. a sphere's quaternion gradient).
                scale = max(float(b.abs().max()) for b in want if b is not None)
                for name, a, b in zip(INPUTS, got, want, strict=True):
                    if b is None:  # no path in the reference; the kernel may give zeros
                        assert a is None or not a.any(), (i, f, name)
                        continue
                    torch.testing.assert_close(
                        a, b, rtol=1e-9, atol=1e-12 * scale, msg=f"{i} {f} {name} aa={aa}"
                    )


def test_gradient_at_the_clamp_bounds():
    """x/z and y/z exactly at the FOV-clamp bounds: torch's clamp passes the gradient there."""
    tan_x, tan_y = 0.5 * W / FX * (FOV_CLAMP - 1), 0.5 * H / FY * (FOV_CLAMP - 1)
    lim = [(W - CX) / FX + tan_x, -(CX / FX + tan_x), (H - CY) / FY + tan_y, -(CY / FY + tan_y)]
    z = 2.0  # x = lim z, then x / z == lim exactly; identity pose: camera = world coordinates
    pts = [[lim[0] * z, 0.1, z], [lim[1] * z, 0.1, z], [0.1, lim[2] * z, z], [0.1, lim[3] * z, z]]
    g = torch.Generator().manual_seed(8)
    inputs = [
        torch.tensor(pts, dtype=torch.float64),
        torch.randn(4, 4, generator=g, dtype=torch.float64),
        0.05 + 0.2 * torch.rand(4, 3, generator=g, dtype=torch.float64),
        torch.rand(4, generator=g, dtype=torch.float64),
        torch.eye(4, dtype=torch.float64),
    ]
    for f in ("conics", "cov2d"):
        got = _field_grads(project_gaussians, inputs, f, False)
        want = _field_grads(project_gaussians_reference, inputs, f, False)
        for name, a, b in zip(INPUTS, got, want, strict=True):
            if name != "opacities":  # no path without antialiasing
                _close(a, b, 1e-9, 1e-12, f"{f} {name}")


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(4)
    f64 = torch.float64
    # Away from the non-smooth points (culling planes, clamp bounds); one behind the camera
    # and one beyond the FOV clamp still exercise the masked paths.
    cam_pts = torch.tensor(
        [[0.1, -0.2, 3.0], [0.5, 0.3, 2.0], [-0.4, 0.1, 4.0], [0.2, 0.1, -2.0], [9.0, 0.2, 2.0]],
        dtype=f64,
    )
    viewmat = make_transform(
        so3_exp(0.2 * torch.randn(3, generator=g, dtype=f64)),
        0.1 * torch.randn(3, generator=g, dtype=f64),
    )
    means = (cam_pts - viewmat[:3, 3]) @ viewmat[:3, :3]
    quats = torch.randn(5, 4, generator=g, dtype=f64)
    scales = 0.05 + 0.2 * torch.rand(5, 3, generator=g, dtype=f64)
    opac = 0.2 + 0.6 * torch.rand(5, generator=g, dtype=f64)
    for aa in (False, True):

        def fn(means, quats, scales, opac, viewmat, aa=aa):
            p = project_gaussians(means, quats, scales, opac, viewmat, *CAM, antialiased=aa)
            return p.means2d, p.conics, p.depths, p.opacities, p.cov2d

        leaves = _leaves([means, quats, scales, opac, viewmat])
        assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_results_do_not_depend_on_thread_count():
    """1 against 2 numba threads (the same count where the pool has one thread)."""
    inputs = _scene(3000, torch.float32, seed=3)  # several chunks of the viewmat sum
    runs = [
        _run(project_gaussians, inputs, antialiased=True, n_threads=k)
        for k in (1, min(2, numba.config.NUMBA_NUM_THREADS))
    ]
    (p1, g1), (p2, g2) = runs
    for f in (*FIELDS, "radii"):
        assert torch.equal(getattr(p1, f), getattr(p2, f)), f
    for a, b in zip(g1, g2, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_pose_only_gradient(dtype):
    """Only the viewmat requires grad (localisation): the same viewmat gradient, bit for bit
    as when every input does, and the reference's."""
    inputs = _scene(1000, dtype, seed=5)
    pose_only = (False, False, False, False, True)
    _, g_pose = _run(project_gaussians, inputs, pose_only, antialiased=True)
    _, g_all = _run(project_gaussians, inputs, antialiased=True)
    _, g_ref = _run(project_gaussians_reference, inputs, pose_only, antialiased=True)
    assert all(g is None for g in g_pose[:4])
    assert torch.equal(g_pose[4], g_all[4])
    rtol, atol_rel = GRAD_TOLS[dtype]
    _close(g_pose[4], g_ref[4], rtol, atol_rel, "viewmat")


def test_3d_filter_gradients_match_reference():
    inputs = _scene(200, torch.float64, seed=6)
    f3d = 0.05 * torch.rand(len(inputs[0]), generator=torch.Generator().manual_seed(0))
    results = []
    for fn in (project_gaussians, project_gaussians_reference):
        leaves = _leaves(inputs)
        filt = f3d.double().requires_grad_(True)
        proj = fn(*leaves, *CAM, far=FAR, filter_3d=filt, antialiased=True)
        _loss(proj, _weights(proj)).backward()
        results.append([getattr(proj, f).detach() for f in FIELDS] + [x.grad for x in leaves])
        results[-1].append(filt.grad)
    for a, b in zip(*results, strict=True):
        _close(a, b, 1e-9, 1e-12)


def test_dispatch_and_no_backward_without_grad():
    inputs = _scene(50, torch.float32)
    leaves = _leaves(inputs)
    proj = project_gaussians(*leaves, *CAM)
    assert "ProjectGaussians" in type(proj.means2d.grad_fn).__name__
    assert proj.opacities is leaves[3]  # no antialiasing: passed through, no kernel backward
    assert not proj.radii.requires_grad
    with torch.no_grad():
        assert project_gaussians(*leaves, *CAM).conics.grad_fn is None
    plain = project_gaussians(*inputs, *CAM)
    assert not plain.conics.requires_grad and plain.conics.grad_fn is None
    # Other dtypes run the reference.
    half = [x.to(torch.bfloat16) for x in inputs]
    got, want = project_gaussians(*half, *CAM), project_gaussians_reference(*half, *CAM)
    for f in (*FIELDS, "radii"):
        assert torch.equal(getattr(got, f), getattr(want, f)), f


def test_empty_input():
    inputs = [x[:0] for x in _scene(0, torch.float32)[:4]] + [torch.eye(4)]
    proj, grads = _run(project_gaussians, inputs)
    assert proj.means2d.shape == (0, 2) and proj.radii.shape == (0,)
    assert torch.equal(grads[4], torch.zeros(4, 4))
