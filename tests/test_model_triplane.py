"""Triplane feature field: kernel encoding vs a loop reference, scale awareness, center mode,
gradients, total variation, checkpoints, the numba backend vs the grid_sample reference
(values, gradients, gradcheck, thread-count independence, empty input) and the 100k / R=1024
budget."""

from __future__ import annotations

import time

import numba
import numpy as np
import pytest
import torch

from gsffs.errors import InputError
from gsffs.geometry.so3 import quat_to_matrix
from gsffs.model.gaussians import GaussianModel
from gsffs.model.triplane import PLANE_AXES, SceneBox, TriplaneField, sample_planes

UNIT_BOX = SceneBox(torch.zeros(3), torch.ones(3))


def _field(r: int = 16, d: int = 3, box: SceneBox = UNIT_BOX, seed: int = 0, **kw) -> TriplaneField:
    g = torch.Generator().manual_seed(seed)
    return TriplaneField(box, resolution=r, dim=d, generator=g, **kw).double()


def _bilinear(plane: np.ndarray, u: float, v: float) -> np.ndarray:
    """Hand bilinear lookup on [D, R, R] at normalised (column u, row v), align_corners=False,
    border padding (pixel coordinates clipped to [0, R-1])."""
    _, rows, cols = plane.shape
    x = np.clip(((u + 1) * cols - 1) / 2, 0, cols - 1)
    y = np.clip(((v + 1) * rows - 1) / 2, 0, rows - 1)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    x1, y1 = min(x0 + 1, cols - 1), min(y0 + 1, rows - 1)
    fx, fy = x - x0, y - y0
    return (
        plane[:, y0, x0] * (1 - fx) * (1 - fy)
        + plane[:, y0, x1] * fx * (1 - fy)
        + plane[:, y1, x0] * (1 - fx) * fy
        + plane[:, y1, x1] * fx * fy
    )


def _reference_kernel(field: TriplaneField, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Loop-based appendix A.3: numpy eigenvectors, 25 points, Mahalanobis kernel weights."""
    planes = field.planes.detach().numpy()
    c = field.box_center.numpy().astype(np.float64)
    h = field.box_half_size.numpy().astype(np.float64)
    m = (mean - c) / h
    s = cov / np.outer(h, h)
    out = np.zeros(field.dim)
    for p, (i, j) in enumerate(PLANE_AXES):
        s2 = s[np.ix_([i, j], [i, j])]
        vals, vecs = np.linalg.eigh(s2)
        s2_inv = np.linalg.inv(s2)
        feats, weights = [], []
        for a in range(-2, 3):
            for b in range(-2, 3):
                u = a * np.sqrt(vals[1]) * vecs[:, 1] + b * np.sqrt(vals[0]) * vecs[:, 0]
                weights.append(np.exp(-0.5 * u @ s2_inv @ u))
                feats.append(_bilinear(planes[p], m[i] + u[0], m[j] + u[1]))
        weights = np.array(weights) / np.sum(weights)
        out += (weights[:, None] * np.array(feats)).sum(0)
    return out


def _random_gaussians(n: int, seed: int = 0, log_scale: float = -2.5, spread: float = 0.7):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) * 2 - 1).double() * spread
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.6 + log_scale).double()
    quats = torch.randn(n, 4, generator=g).double()
    quats = quats / quats.norm(dim=-1, keepdim=True)
    return means, scales, quats


def _cov(scales: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    r = quat_to_matrix(quats)
    return r @ torch.diag_embed(scales**2) @ r.transpose(1, 2)


def test_kernel_encoding_matches_loop_reference():
    box = SceneBox(torch.tensor([0.3, -0.2, 1.0]), torch.tensor([2.0, 1.5, 3.0]))
    field = _field(r=12, d=4, box=box)
    means, scales, quats = _random_gaussians(6, seed=1, log_scale=-1.5, spread=1.0)
    means = means * box.half_size + box.center  # world coordinates inside the box
    scales = scales * 2.0
    covs = _cov(scales, quats)
    got_sq = field(means, (scales, quats)).detach().numpy()
    got_cov = field(means, covs).detach().numpy()
    for n in range(len(means)):
        ref = _reference_kernel(field, means[n].numpy(), covs[n].numpy())
        np.testing.assert_allclose(got_sq[n], ref, atol=1e-5)
        np.testing.assert_allclose(got_cov[n], ref, atol=1e-5)


def test_kernel_encoding_of_isotropic_gaussian_is_finite_and_axis_aligned():
    field = _field(r=10, d=2)
    means = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    scales = torch.full((1, 3), 0.15, dtype=torch.float64, requires_grad=True)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    g = field(means, (scales, quats))
    g.sum().backward()
    for t in (means, scales, quats, field.planes):
        assert torch.isfinite(t.grad).all()
    # Isotropic: the grid runs along the plane axes; compare with the (unique) reference.
    cov = np.eye(3) * 0.15**2
    ref = _reference_kernel(field, means[0].detach().numpy(), cov)
    np.testing.assert_allclose(g[0].detach().numpy(), ref, atol=1e-5)


def test_scale_awareness_on_checkerboard():
    r = 64
    field = _field(r=r, d=1)
    rows, cols = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    board = torch.from_numpy(((rows + cols) % 2 * 2 - 1).astype(np.float64))  # +-1, mean 0
    with torch.no_grad():
        field.planes.copy_(board.expand(3, 1, r, r))
    texel = 2.0 / r
    ident = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)

    # Exact: a large Gaussian centerd on a texel corner with sigma = 4 texels samples only
    # texel corners, where bilinear = the mean of 4 texels = the pattern mean 0.
    corner = torch.full((1, 3), -1 + texel * 30, dtype=torch.float64)
    big = torch.full((1, 3), 4 * texel, dtype=torch.float64)
    assert abs(float(field(corner, (big, ident)).detach())) < 1e-9
    # A tiny Gaussian equals the center lookup (+-1 per plane at a texel center).
    center = corner + texel / 2
    tiny = torch.full((1, 3), 1e-6 * texel, dtype=torch.float64)
    g_tiny = field(center, (tiny, ident))
    assert torch.allclose(g_tiny, field(center, mode="center"), atol=1e-6)
    assert abs(float(g_tiny.detach())) == pytest.approx(3.0, abs=1e-4)

    # Statistically, at random places: large Gaussians read the local average.
    gen = torch.Generator().manual_seed(3)
    means = (torch.rand(300, 3, generator=gen) * 1.4 - 0.7).double()
    quats = torch.randn(300, 4, generator=gen).double()
    g_big = field(means, (torch.full((300, 3), 5.3 * texel, dtype=torch.float64), quats))
    g_small = field(means, (torch.full((300, 3), 1e-5 * texel, dtype=torch.float64), quats))
    assert torch.allclose(g_small, field(means, mode="center"), atol=1e-4)
    rms_big, rms_small = g_big.pow(2).mean().sqrt(), g_small.pow(2).mean().sqrt()
    assert rms_big < 0.5 * rms_small, (float(rms_big), float(rms_small))


def test_center_mode_is_plain_bilinear_lookup_and_border_clamps():
    box = SceneBox(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.5, 1.0, 2.0]))
    field = _field(r=9, d=3, box=box)
    gen = torch.Generator().manual_seed(5)
    pts = (torch.rand(20, 3, generator=gen) * 2.6 - 1.3).double()  # some outside the box
    world = pts * box.half_size + box.center
    got = field(world, mode="center").detach().numpy()
    assert torch.allclose(field.query_points(world), torch.from_numpy(got))
    planes = field.planes.detach().numpy()
    for n in range(len(pts)):
        p = pts[n].numpy()
        ref = sum(_bilinear(planes[k], p[i], p[j]) for k, (i, j) in enumerate(PLANE_AXES))
        np.testing.assert_allclose(got[n], ref, atol=1e-10)
    # Outside the box = clamped onto the border.
    far = torch.tensor([[9.0, 9.0, 9.0]], dtype=torch.float64) * box.half_size + box.center
    edge = box.half_size[None] * torch.ones(1, 3, dtype=torch.float64) + box.center
    assert torch.allclose(field.query_points(far), field.query_points(edge))


@pytest.mark.parametrize("axes", ["principal", "sqrtm"])
def test_gradcheck_planes_and_gaussian_parameters(axes):
    field = _field(r=8, d=2, axes=axes, seed=2)
    means, scales, quats = _random_gaussians(3, seed=4, log_scale=-1.8, spread=0.6)
    log_scales = scales.log().requires_grad_()
    means = means.requires_grad_()
    quats = quats.requires_grad_()
    planes = field.planes.detach().clone().requires_grad_()

    def fn(planes_, means_, log_scales_, quats_):
        return torch.func.functional_call(
            field, {"planes": planes_}, (means_, (log_scales_.exp(), quats_))
        )

    assert torch.autograd.gradcheck(
        fn, (planes, means, log_scales, quats), eps=1e-6, atol=1e-5, rtol=1e-4
    )
    # Covariance input: gradients reach the covariance too.
    cov = _cov(log_scales.detach().exp(), quats.detach()).requires_grad_()

    def fn_cov(cov_):
        return torch.func.functional_call(
            field, {"planes": planes.detach()}, (means.detach(), cov_)
        )

    assert torch.autograd.gradcheck(fn_cov, (cov,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_total_variation():
    field = _field(r=6, d=2)
    with torch.no_grad():
        field.planes.fill_(0.7)
    assert float(field.total_variation().detach()) == 0.0
    rows, cols = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
    board = torch.from_numpy(((rows + cols) % 2 * 2 - 1).astype(np.float64))
    with torch.no_grad():
        field.planes.copy_(board.expand(3, 2, 6, 6))
    # Every neighbour differs by 2.
    assert float(field.total_variation().detach()) == pytest.approx(4.0)
    # A ramp along columns only: (1/R)^2 on one axis, 0 on the other -> mean 0.5 / R^2.
    with torch.no_grad():
        field.planes.copy_(torch.arange(6.0).double().div(6).expand(3, 2, 6, 6))
    assert float(field.total_variation().detach()) == pytest.approx(0.5 / 36)
    field.total_variation().backward()
    assert field.planes.grad is not None


def test_total_variation_numba_matches_torch():
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        field = _field(r=9, d=3, seed=4).to(dtype)
        vals, grads = [], []
        for backend in ("numba", "torch"):
            field.zero_grad(set_to_none=True)
            tv = field.total_variation(backend=backend)
            (3.0 * tv).backward()
            vals.append(float(tv.detach()))
            grads.append(field.planes.grad.clone())
        assert vals[0] == pytest.approx(vals[1], rel=tol)
        assert float((grads[0] - grads[1]).abs().max()) <= tol * float(grads[1].abs().max())


def test_scene_box_is_robust_and_round_trips():
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(10000, 3, generator=gen) * torch.tensor([4.0, 2.0, 0.0]) + 1.0
    pts[:5] = 1e6  # floaters must not stretch the box
    box = SceneBox.from_points(pts)
    assert torch.allclose(box.center, torch.tensor([3.0, 2.0, 1.0]).double(), atol=0.05)
    assert box.half_size[0] == pytest.approx(2.0 * 0.98 * 1.1, rel=0.02)
    assert box.half_size[2] == pytest.approx(0.05 * box.half_size[0])  # flat axis floored
    assert SceneBox.from_dict(box.to_dict()).half_size.tolist() == box.half_size.tolist()
    n = box.normalize(pts[5:].double())
    assert n[:, :2].abs().max() <= 1.0
    with pytest.raises(InputError):
        SceneBox.from_points(torch.zeros(0, 3))
    with pytest.raises(InputError):
        SceneBox(torch.zeros(3), torch.tensor([1.0, 0.0, 1.0]))


def test_checkpoint_round_trip_and_gaussian_model_input(tmp_path):
    from gsffs.checkpoint import load_checkpoint, save_checkpoint

    gen = torch.Generator().manual_seed(0)
    pts = torch.randn(200, 3, generator=gen)
    model = GaussianModel.from_points(pts.numpy())
    with torch.no_grad():  # anisotropic: at exact isotropy the rotation has no effect
        model.log_scales.add_(torch.randn(200, 3, generator=gen) * 0.3)
        model.quats.copy_(torch.randn(200, 4, generator=gen))
    field = TriplaneField(SceneBox.from_points(model.means), resolution=32, dim=16)
    path = tmp_path / "ckpt.safetensors"
    save_checkpoint(path, field.tensors("triplane.fine."), {"fine": field.meta()})
    tensors, meta = load_checkpoint(path)
    back = TriplaneField.from_tensors(tensors, "triplane.fine.")
    assert meta["fine"]["resolution"] == 32 and back.resolution == 32 and back.dim == 16
    g1 = field.encode_gaussians(model)
    g2 = back.encode_gaussians(model)
    assert g1.shape == (200, 16) and torch.equal(g1, g2)
    assert torch.equal(back.encode_gaussians(model, "center"), field.query_points(model.means))
    g1.sum().backward()
    assert model.means.grad.abs().sum() > 0 and model.log_scales.grad.abs().sum() > 0
    assert model.quats.grad.abs().sum() > 0 and field.planes.grad.abs().sum() > 0
    with pytest.raises(InputError):
        TriplaneField.from_tensors({}, "triplane.")
    with pytest.raises(InputError):
        field(model.means)  # kernel mode without covariances
    with pytest.raises(ValueError):
        field(model.means, mode="bogus")


def test_chunking_does_not_change_results():
    field = _field(r=16, d=3)
    means, scales, quats = _random_gaussians(50, seed=7)
    full = field(means, (scales, quats))
    field.chunk_size = 7
    assert torch.allclose(field(means, (scales, quats)), full, atol=1e-12)
    # The spatial (Morton) reordering used for large inputs is invisible in the output.
    many = _random_gaussians(5000, seed=8)
    field.chunk_size = 1000
    out = field(many[0], many[1:])
    field.chunk_size = 65536
    ref = torch.cat(
        [
            field(many[0][s : s + 100], (many[1][s : s + 100], many[2][s : s + 100]))
            for s in range(0, 5000, 100)
        ]
    )
    assert torch.allclose(out, ref, atol=1e-12)
    halves = [field.query_points(many[0][:3000]), field.query_points(many[0][3000:])]
    assert torch.allclose(field.query_points(many[0]), torch.cat(halves), atol=1e-12)


def _mixed_gaussians(field: TriplaneField, n: int, seed: int):
    """Random Gaussians in world coordinates: most inside the box, some far outside (border
    clamp), some tiny ones centerd on texel corners (samples exactly on texel edges)."""
    means, scales, quats = _random_gaussians(n, seed=seed, log_scale=-2.5, spread=1.0)
    means[: n // 5] *= 1.6  # ~half of these leave the box on some axis
    r = field.resolution
    corners = torch.randint(1, r - 1, (n // 5, 3), generator=torch.Generator().manual_seed(seed))
    means[-(n // 5) :] = corners.double() * (2.0 / r) - 1.0  # texel corners (exact, R = 2^k)
    scales[-(n // 5) :] = 1e-9
    box = field.box
    means = means * box.half_size + box.center
    return means, scales * box.half_size.min(), quats


def _losses_and_grads(field, means, scales, quats, mode, backend):
    m, s, q = (t.detach().clone().requires_grad_() for t in (means, scales, quats))
    field.zero_grad(set_to_none=True)
    g = field(m, (s, q), mode=mode, backend=backend)
    proj = torch.randn(g.shape, generator=torch.Generator().manual_seed(1), dtype=g.dtype)
    (g * proj).sum().backward()
    return g.detach(), field.planes.grad.clone(), m.grad, s.grad, q.grad


@pytest.mark.parametrize("mode", ["kernel", "center"])
@pytest.mark.parametrize("resolution", [32, 13])
def test_numba_backend_matches_grid_sample_reference(mode, resolution):
    box = SceneBox(torch.tensor([0.5, -1.0, 2.0]), torch.tensor([1.5, 2.0, 1.0]))
    field = TriplaneField(box, resolution=resolution, dim=16)  # float32, the fast path
    means, scales, quats = _mixed_gaussians(field, 400, seed=3)
    means, scales, quats = means.float(), scales.float(), quats.float()
    got = _losses_and_grads(field, means, scales, quats, mode, "numba")
    ref = _losses_and_grads(field, means, scales, quats, mode, "torch")
    assert torch.allclose(got[0], ref[0], atol=1e-5, rtol=0)
    for name, a, b in zip(("planes", "means", "scales", "quats"), got[1:], ref[1:], strict=True):
        if mode == "center" and name in ("scales", "quats"):
            assert a is None and b is None
            continue
        scale = float(b.abs().max())
        assert scale > 0, name
        assert float((a - b).abs().max()) <= 1e-4 * scale, (name, float((a - b).abs().max()))


def test_numba_sample_gradcheck_float64():
    gen = torch.Generator().manual_seed(0)
    planes = torch.randn(3, 6, 6, 3, generator=gen, dtype=torch.float64).requires_grad_()
    uv = (torch.rand(4, 3, 5, 2, generator=gen, dtype=torch.float64) * 2.6 - 1.3).requires_grad_()
    weights = torch.rand(5, generator=gen, dtype=torch.float64)
    for n_bands in (1, 3):
        assert torch.autograd.gradcheck(
            lambda p, u, nb=n_bands: sample_planes(p, u, weights, nb),
            (planes, uv),
            eps=1e-6,
            atol=1e-7,
            rtol=1e-5,
        )


def test_numba_results_do_not_depend_on_threads_or_bands():
    field = TriplaneField(UNIT_BOX, resolution=64, dim=16)
    means, scales, quats = _mixed_gaussians(field, 3000, seed=5)
    means, scales, quats = means.float(), scales.float(), quats.float()
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = _losses_and_grads(field, means, scales, quats, "kernel", "numba")
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        two = _losses_and_grads(field, means, scales, quats, "kernel", "numba")
        field.n_bands = 5
        bands = _losses_and_grads(field, means, scales, quats, "kernel", "numba")
    finally:
        numba.set_num_threads(old)
    for a, b, c in zip(one, two, bands, strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)


def test_numba_empty_input_and_backend_selection():
    field = TriplaneField(UNIT_BOX, resolution=8, dim=4)
    assert field.backend == "auto" and field._use_numba(None) and not field._use_numba("torch")
    means = torch.zeros(0, 3, requires_grad=True)
    scales, quats = torch.ones(0, 3, requires_grad=True), torch.ones(0, 4, requires_grad=True)
    for mode in ("kernel", "center"):
        g = field(means, (scales, quats), mode=mode)
        assert g.shape == (0, 4)
        g.sum().backward()
        assert torch.equal(field.planes.grad, torch.zeros_like(field.planes))
        assert field(means, (scales, quats), mode=mode, backend="torch").shape == (0, 4)
    with pytest.raises(ValueError):
        TriplaneField(UNIT_BOX, resolution=8, backend="cuda")
    with pytest.raises(ValueError):
        field(means, (scales, quats), backend="bogus")


def test_planes_stay_channels_last_and_checkpoints_stay_dense():
    field = TriplaneField(UNIT_BOX, resolution=8, dim=4).double()
    assert field.planes.shape == (3, 4, 8, 8) and field.planes.dtype == torch.float64
    assert field.planes.is_contiguous(memory_format=torch.channels_last)
    t = field.tensors()
    assert t["triplane.planes"].is_contiguous() and t["triplane.planes"].shape == (3, 4, 8, 8)
    back = TriplaneField.from_tensors({k: v.float() for k, v in t.items()})
    assert back.planes.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(back.planes.double(), field.planes)
    # The numba gradient arrives in the parameter's layout (AccumulateGrad takes it as is).
    back(torch.zeros(2, 3), mode="center").sum().backward()
    assert back.planes.grad.is_contiguous(memory_format=torch.channels_last)


@pytest.mark.slow
def test_100k_gaussians_at_r1024_forward_backward():
    torch.manual_seed(0)
    n = 100_000
    means = (torch.rand(n, 3) * 2 - 1).requires_grad_()
    log_scales = (torch.randn(n, 3) * 0.5 - 4.0).requires_grad_()
    quats = torch.randn(n, 4).requires_grad_()
    field = TriplaneField(SceneBox.from_points(means.detach()), resolution=1024, dim=16)
    t0 = time.perf_counter()
    g = field(means, (log_scales.exp(), quats))
    t1 = time.perf_counter()
    (g.square().sum() + field.total_variation()).backward()
    t2 = time.perf_counter()
    print(
        f"\ntriplane 100k Gaussians R=1024 D=16: forward {t1 - t0:.2f} s, backward {t2 - t1:.2f} s"
    )
    assert g.shape == (n, 16)
    assert torch.isfinite(means.grad).all() and torch.isfinite(quats.grad).all()
    assert field.planes.grad.abs().sum() > 0
    # Speed is measured by benchmarks/components.py, not asserted here.
