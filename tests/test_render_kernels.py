"""The numba rasterize-to-pixels kernels against the pure-torch reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffs.render.binning import TileBins
from gsffs.render.ewa import count_pairs, rasterize_to_pixels
from gsffs.render.reference import (
    ALPHA_MAX,
    ALPHA_MIN,
    T_MIN,
    rasterize_to_pixels_reference,
)


def bin_gaussians(means2d, conics, depths, width, height, tile_size=16):
    """(tile_offsets int64 [n_tiles + 1], flatten_ids int32 [M]) sorted by (tile, depth).

    A Gaussian covers the tiles overlapped by [mean - r, mean + r] with
    r = ceil(3 sqrt(max eigenvalue of its 2D covariance)).
    """
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    conics = conics.detach().double().numpy()
    means = means2d.detach().double().numpy()
    a, b, c = conics[:, 0], conics[:, 1], conics[:, 2]
    det = a * c - b * b
    cov = np.stack([c / det, -b / det, a / det], 1)  # inverse of [[a, b], [b, c]]
    mid = 0.5 * (cov[:, 0] + cov[:, 2])
    lmax = mid + np.sqrt(np.maximum(mid**2 - (cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2), 0.0))
    radius = np.ceil(3.0 * np.sqrt(lmax))
    tile_ids, gauss_ids = [], []
    for i in range(means.shape[0]):
        tx0 = max(int(math.floor((means[i, 0] - radius[i]) / tile_size)), 0)
        tx1 = min(int(math.floor((means[i, 0] + radius[i]) / tile_size)), tiles_x - 1)
        ty0 = max(int(math.floor((means[i, 1] - radius[i]) / tile_size)), 0)
        ty1 = min(int(math.floor((means[i, 1] + radius[i]) / tile_size)), tiles_y - 1)
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                tile_ids.append(ty * tiles_x + tx)
                gauss_ids.append(i)
    tile_ids = np.asarray(tile_ids, np.int64)
    gauss_ids = np.asarray(gauss_ids, np.int64)
    depths = depths.numpy()
    order = np.lexsort((depths[gauss_ids], tile_ids)) if len(tile_ids) else np.zeros(0, int)
    counts = np.bincount(tile_ids, minlength=tiles_x * tiles_y)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    return torch.from_numpy(offsets.astype(np.int64)), torch.from_numpy(
        gauss_ids[order].astype(np.int32)
    )


def make_scene(
    n,
    width,
    height,
    n_ch,
    seed=0,
    dtype=torch.float32,
    special=True,
    scale_range=(0.3, 12.0),
    opacity_range=(0.0, 1.0),
    tile_size=16,
):
    """Random 2D Gaussians binned into tiles; ``special`` adds the corner cases.

    Corner cases: tiny (sub-pixel), huge (covering the image), zero-opacity, off-image
    (center outside, footprint partly inside and wholly outside) Gaussians; many overlap.
    """
    gen = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=gen, dtype=torch.float64)

    means = rand(n, 2) * torch.tensor([width + 20.0, height + 20.0]) - 10.0
    lo, hi = math.log(scale_range[0]), math.log(scale_range[1])
    scales = torch.exp(lo + (hi - lo) * rand(n, 2))
    theta = rand(n) * math.pi
    opac = opacity_range[0] + (opacity_range[1] - opacity_range[0]) * rand(n)
    if special and n >= 12:
        scales[0:3] = 0.15 + 0.1 * rand(3, 2)  # tiny
        scales[3:5] = 0.7 * max(width, height) * (1 + rand(2, 2))  # huge
        opac[5:7] = 0.0  # zero opacity
        means[7] = torch.tensor([-15.0, height / 2])  # center left of the image
        means[8] = torch.tensor([width + 8.0, height + 8.0])  # center off a corner
        means[9] = torch.tensor([-300.0, -300.0])  # wholly outside
        opac[10:12] = 1.0  # alpha clamped at 0.99
        scales[10:12] = 6.0
    cos, sin = torch.cos(theta), torch.sin(theta)
    rot = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)
    cov = rot @ torch.diag_embed(scales**2) @ rot.transpose(-1, -2)
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    colors = rand(n, n_ch) * 2 - 0.5
    depths = rand(n)
    offsets, ids = bin_gaussians(means, conics, depths, width, height, tile_size)
    cast = {"dtype": dtype}
    return dict(
        means2d=means.to(**cast),
        conics=conics.to(**cast),
        opacities=opac.to(**cast),
        colors=colors.to(**cast),
        tile_offsets=offsets,
        flatten_ids=ids,
        width=width,
        height=height,
        tile_size=tile_size,
    )


def brute_force_pairs(scene):
    """Pairs tested per pixel (up to and including its termination), in float64 numpy."""
    w, h, ts = scene["width"], scene["height"], scene["tile_size"]
    tiles_x = (w + ts - 1) // ts
    m, q, o = (scene[k].double().numpy() for k in ("means2d", "conics", "opacities"))
    offs, ids = scene["tile_offsets"].numpy(), scene["flatten_ids"].numpy()
    total = 0
    for y in range(h):
        for x in range(w):
            t = (y // ts) * tiles_x + x // ts
            lst = ids[offs[t] : offs[t + 1]]
            trans = 1.0
            for n_tested, g in enumerate(lst, 1):
                dx, dy = x + 0.5 - m[g, 0], y + 0.5 - m[g, 1]
                sigma = 0.5 * (q[g, 0] * dx * dx + q[g, 2] * dy * dy) + q[g, 1] * dx * dy
                alpha = min(ALPHA_MAX, o[g] * math.exp(-sigma))
                if sigma < 0 or alpha < ALPHA_MIN:
                    continue
                if trans * (1 - alpha) <= T_MIN:
                    total += n_tested
                    break
                trans *= 1 - alpha
            else:
                total += len(lst)
    return total


def _bins(scene):
    keys = ("tile_offsets", "flatten_ids", "width", "height", "tile_size")
    return TileBins(*(scene[k] for k in keys))


def _args(scene):
    keys = ("means2d", "conics", "opacities", "colors")
    return [scene[k] for k in keys] + [_bins(scene)]


SHAPES = [(37, 29, 1), (48, 32, 3), (50, 45, 16), (33, 20, 50), (16, 16, 3)]


@pytest.mark.parametrize("width,height,n_ch", SHAPES)
@pytest.mark.parametrize("with_bg", [False, True])
def test_forward_matches_reference(width, height, n_ch, with_bg):
    scene = make_scene(300, width, height, n_ch, seed=width * 7 + n_ch)
    bg = torch.linspace(-0.3, 0.8, n_ch) if with_bg else None
    ref = rasterize_to_pixels_reference(*_args(scene), background=bg)
    out = rasterize_to_pixels(*_args(scene), background=bg)
    assert out[0].shape == (height, width, n_ch) and out[0].dtype == torch.float32
    assert out[1].shape == (height, width) and out[2].dtype == torch.int64
    torch.testing.assert_close(out[0], ref[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(out[1], ref[1], atol=1e-5, rtol=0)
    assert torch.equal(out[2], ref[2])
    assert (out[2] >= 0).any()


def test_forward_dense_scene_terminates_like_reference():
    """Many opaque layers: most pixels terminate early; medians must still agree."""
    scene = make_scene(400, 40, 35, 3, seed=5, scale_range=(3.0, 20.0), opacity_range=(0.5, 1))
    ref = rasterize_to_pixels_reference(*_args(scene))
    out = rasterize_to_pixels(*_args(scene))
    assert (out[1] > 1 - 2e-4).float().mean() > 0.5  # most pixels reached T <= ~1e-4
    torch.testing.assert_close(out[0], ref[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(out[1], ref[1], atol=1e-5, rtol=0)
    assert torch.equal(out[2], ref[2])


def test_float64_forward_matches_reference():
    scene = make_scene(200, 35, 30, 3, seed=11, dtype=torch.float64)
    ref = rasterize_to_pixels_reference(*_args(scene))
    out = rasterize_to_pixels(*_args(scene))
    assert out[0].dtype == torch.float64
    torch.testing.assert_close(out[0], ref[0], atol=1e-12, rtol=0)
    torch.testing.assert_close(out[1], ref[1], atol=1e-12, rtol=0)
    assert torch.equal(out[2], ref[2])


def test_index_dtypes():
    scene = make_scene(150, 40, 30, 3, seed=2)
    base = rasterize_to_pixels(*_args(scene))
    scene["tile_offsets"] = scene["tile_offsets"].int()
    scene["flatten_ids"] = scene["flatten_ids"].long()
    other = rasterize_to_pixels(*_args(scene))
    for a, b in zip(base, other, strict=True):
        assert torch.equal(a, b)


def _grads(fn, scene, bg, v_render, v_alpha):
    leaves = [
        scene[k].clone().requires_grad_(True) for k in ("means2d", "conics", "opacities", "colors")
    ] + [bg.clone().requires_grad_(True)]
    render, alpha, _ = fn(*leaves[:4], _bins(scene), background=leaves[4])
    ((render * v_render).sum() + (alpha * v_alpha).sum()).backward()
    return [x.grad for x in leaves]


@pytest.mark.parametrize("width,height,n_ch", [(37, 29, 3), (33, 20, 50), (48, 32, 1)])
@pytest.mark.parametrize("density", [1.0, 0.05])
def test_backward_matches_reference(width, height, n_ch, density):
    """Dense upstream gradients, and sparse ones (a loss on sampled pixels: the kernel skips
    the pixels whose upstream gradient is zero; colour-only and alpha-only pixels among them)."""
    scene = make_scene(250, width, height, n_ch, seed=3 + n_ch)
    gen = torch.Generator().manual_seed(1)
    v_render = torch.randn(height, width, n_ch, generator=gen)
    v_alpha = torch.randn(height, width, generator=gen)
    if density < 1:
        keep = torch.rand(height, width, 2, generator=gen) < density
        v_render = v_render * keep[..., :1]
        v_alpha = v_alpha * keep[..., 1]
        assert 0 < int(keep.sum()) < keep.numel() // 4
    bg = torch.rand(n_ch, generator=gen)
    ref = _grads(rasterize_to_pixels_reference, scene, bg, v_render, v_alpha)
    out = _grads(rasterize_to_pixels, scene, bg, v_render, v_alpha)
    for name, g_ref, g_out in zip(
        ("means2d", "conics", "opacities", "colors", "bg"), ref, out, strict=True
    ):
        assert g_out.shape == g_ref.shape and g_out.dtype == g_ref.dtype, name
        scale = g_ref.abs().max().clamp(min=1e-6)
        err = (g_out - g_ref).abs().max() / scale
        assert err < 1e-4, f"{name}: max error {err:.2e} of max |grad| {scale:.2e}"
        # elementwise too, so small gradients are checked and not drowned by the large ones
        torch.testing.assert_close(g_out, g_ref, rtol=2e-3, atol=2e-5 * float(scale))


def test_gradcheck_float64():
    scene = make_scene(
        30,
        20,
        18,
        3,
        seed=4,
        dtype=torch.float64,
        special=False,
        scale_range=(1.5, 5.0),
        opacity_range=(0.2, 0.8),
    )
    scene["means2d"] = scene["means2d"] * 0.8 + 2.0  # keep them near the image
    bg = torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64)
    offsets, ids = scene["tile_offsets"], scene["flatten_ids"]
    assert ids.numel() > 30
    bins = TileBins(offsets, ids, 20, 18, 16)

    def fn(means2d, conics, opacities, colors, background):
        render, alpha, _ = rasterize_to_pixels(
            means2d, conics, opacities, colors, bins, background=background
        )
        return render, alpha

    inputs = tuple(
        x.clone().requires_grad_(True)
        for x in (scene["means2d"], scene["conics"], scene["opacities"], scene["colors"], bg)
    )
    # fast_mode checks random projections of the Jacobian (one backward each) instead of
    # one backward per output element, which takes ~40 s here.
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


def test_threads_give_identical_results():
    scene = make_scene(300, 70, 50, 16, seed=8)
    gen = torch.Generator().manual_seed(2)
    v_render = torch.randn(50, 70, 16, generator=gen)
    results = []
    for n_threads in (1, 2):
        leaves = [
            scene[k].clone().requires_grad_(True)
            for k in ("means2d", "conics", "opacities", "colors")
        ]
        bins = TileBins(scene["tile_offsets"], scene["flatten_ids"], 70, 50, 16)
        render, alpha, median = rasterize_to_pixels(*leaves, bins, n_threads=n_threads)
        ((render * v_render).sum() + alpha.sum()).backward()
        results.append([render, alpha, median] + [x.grad for x in leaves])
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


def test_backward_workspace_carries_nothing_between_calls():
    """The backward's entry rows live in a reused workspace: a call after bigger, smaller
    and float64 ones (which grow it and leave other values in it) gives the same gradients."""
    small, big = make_scene(120, 40, 30, 3, seed=4), make_scene(500, 70, 50, 50, seed=9)
    wide = make_scene(60, 30, 20, 7, seed=2, dtype=torch.float64)

    def grads(scene):
        gen = torch.Generator().manual_seed(0)
        h, w, c = scene["height"], scene["width"], scene["colors"].shape[1]
        v_render = torch.randn(h, w, c, generator=gen, dtype=scene["colors"].dtype)
        bg = torch.zeros(c, dtype=scene["colors"].dtype)
        return _grads(rasterize_to_pixels, scene, bg, v_render, torch.ones(h, w, dtype=bg.dtype))

    first = grads(small)
    grads(big)  # grows the workspace and fills it with other rows
    grads(wide)  # float64 rows over the same memory
    for a, b in zip(first, grads(small), strict=True):
        assert torch.equal(a, b)


def test_n_threads_restored():
    import numba

    before = numba.get_num_threads()
    scene = make_scene(20, 20, 20, 3, seed=1)
    rasterize_to_pixels(*_args(scene), n_threads=1)
    assert numba.get_num_threads() == before


def test_blas_single_threaded_inside_the_kernels_and_restored():
    """The kernels' per-tile matrix products run on numba's threads; BLAS threads on top would
    oversubscribe the cores. Inside ``kernel_threads`` every BLAS library runs one thread, and
    the user's setting is back afterwards."""
    from threadpoolctl import threadpool_info

    from gsffs.threads import kernel_threads

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    with kernel_threads(None):  # loads scipy's BLAS, the one numba's np.dot calls
        pass
    before = blas_threads()
    assert before, "no BLAS library found"
    with kernel_threads(2):
        assert blas_threads() == [1] * len(before)
    assert blas_threads() == before


def test_in_place_edit_of_the_render_is_caught():
    """The backward reads the forward's render: editing it in place must raise, not silently
    corrupt the gradients."""
    scene = make_scene(60, 24, 20, 3, seed=2)
    leaves = [scene[k].clone().requires_grad_(True) for k in ("means2d", "conics", "opacities")]
    colors = scene["colors"].clone().requires_grad_(True)
    render, alpha, _ = rasterize_to_pixels(*leaves, colors, _bins(scene))
    render.mul_(2.0)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        (render.sum() + alpha.sum()).backward()


def test_pair_count():
    scene = make_scene(200, 37, 29, 3, seed=6)
    stats = {}
    leaves = [scene[k].clone().requires_grad_(True) for k in ("means2d", "colors")]
    bins = TileBins(scene["tile_offsets"], scene["flatten_ids"], 37, 29, 16)
    render, _, _ = rasterize_to_pixels(
        leaves[0], scene["conics"], scene["opacities"], leaves[1], bins, stats=stats
    )
    expected = brute_force_pairs(scene)
    assert stats["pairs"] == expected
    assert count_pairs(scene["means2d"], scene["conics"], scene["opacities"], bins) == expected
    render.sum().backward()
    assert 0 < stats["pairs_backward"] <= expected


@pytest.mark.parametrize("n", [0, 5])
def test_empty(n):
    width, height, n_ch = 21, 17, 4
    tiles = 2 * 2
    bg = torch.tensor([0.1, 0.2, 0.3, 0.4], requires_grad=True)
    means = torch.rand(n, 2, requires_grad=True)
    conics = torch.tensor([[1.0, 0.0, 1.0]]).repeat(n, 1).requires_grad_(True)
    opac = torch.full((n,), 0.5, requires_grad=True)
    colors = torch.rand(n, n_ch, requires_grad=True)
    offsets = torch.zeros(tiles + 1, dtype=torch.int64)  # M = 0: no tile lists anything
    ids = torch.zeros(0, dtype=torch.int32)
    stats = {}
    bins = TileBins(offsets, ids, width, height, 16)
    render, alpha, median = rasterize_to_pixels(
        means, conics, opac, colors, bins, background=bg, stats=stats
    )
    assert torch.equal(render, bg.detach().expand(height, width, n_ch))
    assert torch.equal(alpha, torch.zeros(height, width))
    assert torch.equal(median, torch.full((height, width), -1))
    assert stats["pairs"] == 0
    (render.sum() + alpha.sum()).backward()
    assert torch.equal(bg.grad, torch.full((n_ch,), float(height * width)))
    for x in (means, conics, opac, colors):
        assert x.grad is not None and x.grad.shape == x.shape and not x.grad.any()
