"""Gaussian Opacity Fields (GoF) ray-Gaussian rasterization: the second rasterizer mode.

Instead of splatting the EWA-projected 2D Gaussian, every (pixel ray, Gaussian) pair is
evaluated in 3D, as GoF's CUDA rasterizer does (docs/method.md §4): in the Gaussian's frame,
with the pixel ray r = ((x + 0.5 - cx) / fx, (y + 0.5 - cy) / fy, 1) in the camera frame
(the real principal point; GoF hard-codes the image center), the Gaussian's value along the
ray peaks at depth t* = -b / 2a with value exp(power), power = -(c - b^2 / 4a) / 2
(a = r^T M r, b = 2 B.r, c = C; M = R^T S^-2 R, B = t^T S^-2 R, C = t^T S^-2 t, t the camera
center in the Gaussian's frame, S^-2 = 1 / (s^2 + 1e-7) as GoF). alpha = min(0.99,
opacity exp(power)); pairs with t* <= near or alpha < 1/255 are skipped; compositing,
termination, pixel centers and the median contributor follow ``reference`` (the EWA path).

Outputs (:class:`GofMaps`), all from one pass, weights w_i = T_i alpha_i:

* ``render`` [H, W, C]: sum w c + T_final background; ``alpha`` [H, W] = 1 - T_final;
* ``depth`` [H, W]: expected depth sum(w t*) / alpha, normalised (0 where alpha = 0) as the
  EWA ``rasterize``'s depth (GoF itself renders no expected depth);
* ``median_depth`` [H, W]: t* (along this pixel's ray, a camera z since r_z = 1) of the
  median contributor (the last blended Gaussian whose T before it was > 0.5), 0 if none:
  GoF's "depth" channel, the one its depth-normal loss uses;
* ``normal`` [H, W, 3]: sum w n_i, camera frame (x right, y down, z forward), NOT
  normalised (GoF normalises after rendering), n_i = -normalise(M r) (GoF: length
  sqrt(|M r|^2 + 1e-7)); for a flat Gaussian that is its plane normal turned towards the
  camera (n . r < 0);
* ``distortion`` [H, W]: GoF's / 2DGS' distortion sum_i w_i sum_{j<i} w_j (m_i - m_j)^2
  in NDC depth m = far (t - near) / ((far - near) t) with GoF's near = 0.2, far = 100,
  divided by alpha^2 + 1e-7 (GoF's normalisation);
* ``median_ids`` [H, W] int64: the median contributor, -1 where none.

Pieces: :func:`gof_ray_params` (per-Gaussian precompute, plain differentiable torch),
:func:`rasterize_gof_reference` (dense pure torch, autograd; defines the semantics),
:func:`rasterize_gof` (numba kernels, ``_numba_gof``, behind a ``torch.autograd.Function``
with exact gradients to the ray-space parameters, opacities, channels and background) and
:func:`render_gof` (the whole pipeline: EWA projection for the tile binning, GoF's choice,
then one of the two rasterizers).

Deviation from GoF's backward: GoF drops the distortion's dependence on the weights
(``dL_dweight = 0``) and on its normalisation; here every output has its exact gradient.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from gsffs.geometry.so3 import quat_to_matrix
from gsffs.render import _numba_gof as G
from gsffs.render.binning import bin_gaussians
from gsffs.render.projection import project_gaussians
from gsffs.render.rasterize_pixels import _entry_buffers, _np, _sum_entries
from gsffs.render.reference import ALPHA_MAX, ALPHA_MIN, T_MIN
from gsffs.threads import numba_threads

__all__ = [
    "GOF_FAR",
    "GOF_NEAR",
    "GofMaps",
    "gof_ray_params",
    "pixel_rays",
    "rasterize_gof",
    "rasterize_gof_reference",
    "render_gof",
]

GOF_NEAR = 0.2  # GoF's NEAR_PLANE: pair depth cut, NDC mapping and frustum culling
GOF_FAR = 100.0  # GoF's FAR_PLANE: NDC mapping of the distortion
SCALE_EPS2 = 1e-7  # GoF: S^-2 = 1 / (s^2 + 1e-7)
DIST_EPS = 1e-7  # GoF: distortion / ((1 - T)^2 + 1e-7)
N_PARAMS = G.N_PARAMS


class GofMaps(NamedTuple):
    """Per-pixel outputs of the GoF rasterizer; see the module docstring for semantics."""

    render: Tensor  # [H, W, C]
    alpha: Tensor  # [H, W] 1 - T_final
    depth: Tensor  # [H, W] expected depth sum(w t) / alpha, 0 where alpha == 0
    median_depth: Tensor  # [H, W] t of the median contributor, 0 where none
    normal: Tensor  # [H, W, 3] sum w n, camera frame, unnormalised
    distortion: Tensor  # [H, W] GoF distortion (NDC depth), normalised by alpha^2 + 1e-7
    median_ids: Tensor  # [H, W] int64, -1 where none


def gof_ray_params(
    means: Tensor, quats: Tensor, scales: Tensor, viewmat: Tensor, eps: float = 1e-6
) -> Tensor:
    """Per-Gaussian ray-space numbers [N, 20] for a world-to-camera ``viewmat`` [4, 4].

    means [N, 3], quats [N, 4] (w, x, y, z; normalised here), scales [N, 3] linear, after the
    3D filter (the caller applies it). Plain torch: autograd carries gradients to the
    Gaussians and the pose. Columns: W (0..8) = S^-1 R_cg (rows: the Gaussian's axes in the
    camera frame over their scales), so d = W r is the ray direction in the Gaussian's
    normalised frame and M = W^T W; K (9..14) = first two columns of [o]_x W with
    o = -W mu the camera center in that frame (mu: camera-frame center); u (15..16) =
    mu_xy / mu_z; B (17..19) = W^T o (GoF's B). No division can give NaN: Gaussians with
    |mu_z| <= ``eps`` get u = mu_xy (they are behind the near plane, never rasterized).
    """
    rot, trans = viewmat[:3, :3], viewmat[:3, 3]
    mu = means @ rot.T + trans  # [N, 3] camera frame
    r_cg = rot @ quat_to_matrix(quats)  # [N, 3, 3]: columns = local axes in the camera frame
    s_inv = (scales * scales + SCALE_EPS2).rsqrt()
    w = s_inv[:, :, None] * r_cg.transpose(-1, -2)  # [N, 3, 3]
    o = -(w @ mu[:, :, None])[..., 0]  # camera center, normalised Gaussian frame
    kmat = torch.linalg.cross(o[:, :, None].expand_as(w), w, dim=1)  # column j = o x w_j
    z = mu[:, 2]
    z_safe = torch.where(z.abs() > eps, z, torch.ones_like(z))
    u = mu[:, :2] / z_safe[:, None]
    b = (w.transpose(-1, -2) @ o[:, :, None])[..., 0]
    n = means.shape[0]
    return torch.cat([w.reshape(n, 9), kmat[:, :, :2].reshape(n, 6), u, b], 1)


def pixel_rays(
    width: int, height: int, fx: float, fy: float, cx: float, cy: float, dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """(rays_x [W], rays_y [H]): ray r = (rays_x[x], rays_y[y], 1) through pixel centers."""
    rays_x = ((torch.arange(width, dtype=dtype) + 0.5) - cx) / fx
    rays_y = ((torch.arange(height, dtype=dtype) + 0.5) - cy) / fy
    return rays_x, rays_y


def _normalise(
    render: Tensor,
    alpha: Tensor,
    normal: Tensor,
    depth_sum: Tensor,
    median_depth: Tensor,
    dist_raw: Tensor,
    median_ids: Tensor,
) -> GofMaps:
    """Expected depth and distortion normalisation in torch (autograd does their gradient)."""
    has = alpha > 0
    depth = torch.where(has, depth_sum / torch.where(has, alpha, 1.0), 0.0)
    distortion = dist_raw / (alpha * alpha + DIST_EPS)
    return GofMaps(render, alpha, depth, median_depth, normal, distortion, median_ids)


def rasterize_gof_reference(
    params: Tensor,
    opacities: Tensor,
    colors: Tensor,
    tile_offsets: Tensor,
    flatten_ids: Tensor,
    width: int,
    height: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    tile_size: int = 16,
    background: Tensor | None = None,
    near: float = GOF_NEAR,
    far: float = GOF_FAR,
) -> GofMaps:
    """Pure-torch GoF rasterization, dense per tile (slow, obviously right; autograd).

    ``params`` [N, 20] from :func:`gof_ray_params`, opacities [N], colors [N, C]; tiles as
    in ``reference.rasterize_to_pixels_reference`` (``tile_offsets`` [n_tiles + 1],
    ``flatten_ids`` [M] front to back per tile). Returns :class:`GofMaps`.
    """
    dtype = colors.dtype
    n_ch = colors.shape[1]
    params, opacities = params.to(dtype), opacities.to(dtype)
    rays_x, rays_y = pixel_rays(width, height, fx, fy, cx, cy, dtype)
    ndc = far / (far - near)
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    names = ("render", "alpha", "normal", "dsum", "median", "dist", "ids")
    rows: dict[str, list] = {k: [] for k in names}
    for ty in range(tiles_y):
        row: dict[str, list] = {k: [] for k in names}
        y0, y1 = ty * tile_size, min((ty + 1) * tile_size, height)
        for tx in range(tiles_x):
            x0, x1 = tx * tile_size, min((tx + 1) * tile_size, width)
            t = ty * tiles_x + tx
            ids = flatten_ids[int(tile_offsets[t]) : int(tile_offsets[t + 1])].long()
            shape = (y1 - y0, x1 - x0)
            ry, rx = torch.meshgrid(rays_y[y0:y1], rays_x[x0:x1], indexing="ij")
            rx, ry = rx.reshape(-1, 1), ry.reshape(-1, 1)  # [P, 1]
            if ids.numel() == 0:
                zeros = colors.new_zeros(shape)
                render = colors.new_zeros(*shape, n_ch)
                row["render"].append(render if background is None else render + background)
                row["normal"].append(colors.new_zeros(*shape, 3))
                for k in ("alpha", "dsum", "median", "dist"):
                    row[k].append(zeros)
                row["ids"].append(torch.full(shape, -1, dtype=torch.long))
                continue
            g = params[ids].T[:, None, :]  # [20, 1, m]
            w3 = g[0:9].reshape(3, 3, 1, -1)  # W[i][j]
            d = w3[:, 0] * rx + w3[:, 1] * ry + w3[:, 2]  # [3, P, m]
            dx, dy = rx - g[15], ry - g[16]
            e = g[9:15].reshape(3, 2, 1, -1)
            e = e[:, 0] * dx + e[:, 1] * dy  # [3, P, m]
            b = g[17] * rx + g[18] * ry + g[19]
            a = (d * d).sum(0)
            depth = -b / a
            power = -0.5 * (e * e).sum(0) / a
            alpha = torch.clamp(opacities[ids] * torch.exp(power), max=ALPHA_MAX)
            used = (depth > near) & (alpha >= ALPHA_MIN)
            alpha = torch.where(used, alpha, torch.zeros_like(alpha))
            t_after = torch.cumprod(1 - alpha, dim=1)
            keep = (t_after > T_MIN).detach()
            alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
            t_after = torch.cumprod(1 - alpha, dim=1)
            t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], 1)
            wts = alpha * t_before  # [P, m]
            blended = (used & keep).detach()
            t_final = t_after[:, -1]
            render = wts @ colors[ids]
            if background is not None:
                render = render + t_final[:, None] * background
            # Normal -(M r) / |M r| with M r = W^T d.
            nm = (w3 * d[:, None]).sum(0)  # [3, P, m]: sum_i W[i][j] d_i
            nm = -nm / torch.sqrt((nm * nm).sum(0) + G.NORMAL_EPS)
            normal = (wts[None] * nm).sum(-1)  # [3, P]
            dsum = (wts * depth).sum(-1)
            # Median contributor: last blended Gaussian with T_before > 0.5.
            cand = blended & (t_before.detach() > 0.5)
            pos = torch.arange(ids.numel()).expand_as(cand)
            last = torch.where(cand, pos, torch.full_like(pos, -1)).max(dim=1).values
            found = last >= 0
            med_depth = depth.gather(1, last.clamp(min=0)[:, None])[:, 0]
            med_depth = torch.where(found, med_depth, torch.zeros_like(med_depth))
            median = torch.where(found, ids[last.clamp(min=0)], torch.full_like(last, -1))
            # 2DGS/GoF distortion in NDC depth, A = 1 - T before the Gaussian (as GoF), every m
            # measured from the NDC depth of the tile's front entry on its first ray (the sum
            # is invariant to the shift, float32 cancellation is not): a constant, as in the
            # kernels.
            depth_safe = torch.where(blended, depth, torch.ones_like(depth))
            m = ndc * (1 - near / depth_safe)
            t0 = depth[0, 0].detach()
            m = m - (ndc * (1 - near / t0) if t0 > near else 0.0)
            wm, wm2 = wts * m, wts * m * m
            d1 = torch.cumsum(wm, 1) - wm  # exclusive sums over the Gaussians in front
            d2 = torch.cumsum(wm2, 1) - wm2
            dist = (wts * (m * m * (1 - t_before) + d2 - 2 * m * d1)).sum(-1)
            row["render"].append(render.reshape(*shape, n_ch))
            row["alpha"].append((1 - t_final).reshape(shape))
            row["normal"].append(normal.T.reshape(*shape, 3))
            row["dsum"].append(dsum.reshape(shape))
            row["median"].append(med_depth.reshape(shape))
            row["dist"].append(dist.reshape(shape))
            row["ids"].append(median.reshape(shape))
        for k in names:
            rows[k].append(torch.cat(row[k], 1))
    out = {k: torch.cat(v, 0) for k, v in rows.items()}
    return _normalise(
        out["render"], out["alpha"], out["normal"], out["dsum"], out["median"], out["dist"],
        out["ids"],
    )  # fmt: skip


_CONSTS: dict = {}
BOUNDS_SLACK = 0.01  # bounds hold alpha >= (1/255) / 1.01: float32 error is far smaller


@torch.no_grad()
def _ray_bounds(params: Tensor, opacities: Tensor, margin_x: float, margin_y: float) -> np.ndarray:
    """Per Gaussian a ray-space box (rx0, rx1, ry0, ry1) [N, 4] float64 holding every ray
    whose alpha can reach 1/255, widened by (margin_x, margin_y); the kernels skip a tile's
    entry when its box misses the tile.

    alpha >= 1/255 needs q <= tau a with tau = 2 ln(255 opacity): with p = (rx, ry) - u,
    |K p|^2 <= tau |W2 p + c0|^2 (W2 = W's first two columns, c0 = W (u, 1)), a conic
    p^T A p - 2 tau p.v - tau |c0|^2 <= 0 with A = K^T K - tau W2^T W2, v = W2^T c0. For a
    positive definite A it is the ellipse around p* = tau A^-1 v with
    h = tau |c0|^2 + tau^2 v^T A^-1 v (a sum of positive terms: no cancellation), half
    extents sqrt(h (A^-1)_ii). Otherwise (camera inside or beside the ellipsoid, a
    hyperbola) the box is everything; opacity below 1/255 gives an empty box.
    """
    p = params.detach().double()
    op = opacities.detach().double()
    n = p.shape[0]
    w = p[:, :9].reshape(n, 3, 3)
    kp = p[:, 9:15].reshape(n, 3, 2)
    u = p[:, 15:17]
    tau = 2.0 * (torch.log((255.0 * op).clamp(min=1e-300)) + BOUNDS_SLACK)
    w2 = w[:, :, :2]
    c0 = w[:, :, 0] * u[:, :1] + w[:, :, 1] * u[:, 1:] + w[:, :, 2]
    amat = kp.transpose(1, 2) @ kp - tau[:, None, None] * (w2.transpose(1, 2) @ w2)
    a00, a01, a11 = amat[:, 0, 0], amat[:, 0, 1], amat[:, 1, 1]
    det = a00 * a11 - a01 * a01
    pd = (a00 > 0) & (a11 > 0) & (det > 1e-9 * a00 * a11)
    det_s = torch.where(pd, det, torch.ones_like(det))
    i00, i01, i11 = a11 / det_s, -a01 / det_s, a00 / det_s
    v = (w2.transpose(1, 2) @ c0[:, :, None])[..., 0]
    px = tau * (i00 * v[:, 0] + i01 * v[:, 1])
    py = tau * (i01 * v[:, 0] + i11 * v[:, 1])
    vav = i00 * v[:, 0] ** 2 + 2 * i01 * v[:, 0] * v[:, 1] + i11 * v[:, 1] ** 2
    h = (tau * (c0 * c0).sum(-1) + tau * tau * vav).clamp(min=0)
    ex = (h * i00).clamp(min=0).sqrt() * (1 + 1e-6) + margin_x
    ey = (h * i11).clamp(min=0).sqrt() * (1 + 1e-6) + margin_y
    cx, cy = u[:, 0] + px, u[:, 1] + py
    box = torch.stack([cx - ex, cx + ex, cy - ey, cy + ey], 1)
    everything = torch.tensor([-np.inf, np.inf, -np.inf, np.inf], dtype=torch.float64)
    ok = pd & torch.isfinite(box).all(1)
    box = torch.where(ok[:, None], box, everything)
    box = torch.where((tau > 0)[:, None], box, -everything)  # never reaches 1/255: empty
    return np.ascontiguousarray(box.numpy())


def _consts(dtype: np.dtype, near: float, far: float) -> np.ndarray:
    key = (np.dtype(dtype), float(near), float(far))
    if key not in _CONSTS:
        _CONSTS[key] = G.make_consts(dtype, ALPHA_MIN, ALPHA_MAX, T_MIN, near, far)
    return _CONSTS[key]


class _RasterizeGof(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx,
        params,
        bounds,
        opacities,
        colors,
        background,
        rays_x,
        rays_y,
        tile_offsets,
        flatten_ids,
        width,
        height,
        tile_size,
        near,
        far,
        n_threads,
        stats,
    ):
        n_ch = colors.shape[1]
        arrays = [_np(x) for x in (params, opacities, colors)]
        dtype = arrays[0].dtype
        bg = np.zeros(n_ch, dtype) if background is None else _np(background)
        offs = np.ascontiguousarray(_np(tile_offsets), dtype=np.int64)
        ids = np.ascontiguousarray(_np(flatten_ids), dtype=np.int32)
        rx, ry = _np(rays_x), _np(rays_y)
        consts = _consts(dtype, near, far)
        tiles_x = (width + tile_size - 1) // tile_size
        tiles_y = (height + tile_size - 1) // tile_size
        hw = (height, width)
        render = np.empty((*hw, n_ch), dtype)
        normal = np.empty((*hw, 3), dtype)
        t_final, dsum, med_depth, dist, d1, d2 = (np.empty(hw, dtype) for _ in range(6))
        mref = np.zeros(tiles_x * tiles_y, dtype)
        last = np.empty(hw, np.int32)
        med_pos = np.empty(hw, np.int32)
        median = np.empty(hw, np.int64)
        tile_pairs = np.zeros(tiles_x * tiles_y, np.int64)
        with numba_threads(n_threads):
            if height > 0 and width > 0:
                G.forward_kernel(
                    arrays[0], bounds, *arrays[1:], bg, rx, ry, offs, ids, width, height,
                    tile_size, consts,
                    render, t_final, normal, dsum, med_depth, dist, d1, d2, mref, last, med_pos,
                    median, tile_pairs,
                )  # fmt: skip
        if stats is not None:
            stats["pairs"] = int(tile_pairs.sum())
        ctx.arrays = (arrays[0], bounds, *arrays[1:], bg, rx, ry, offs, ids)
        ctx.geometry = (width, height, tile_size, near, far, n_threads)
        ctx.stats = stats
        ctx.has_background = background is not None
        t_final_t = torch.from_numpy(t_final)
        ctx.save_for_backward(
            t_final_t, *(torch.from_numpy(x) for x in (d1, d2, mref, last, med_pos))
        )
        median_t = torch.from_numpy(median)
        ctx.mark_non_differentiable(median_t)
        return (
            torch.from_numpy(render),
            1 - t_final_t,
            torch.from_numpy(normal),
            torch.from_numpy(dsum),
            torch.from_numpy(med_depth),
            torch.from_numpy(dist),
            median_t,
        )

    @staticmethod
    def backward(ctx, v_render, v_alpha, v_normal, v_dsum, v_median, v_dist, _v_ids):
        t_final_t, d1, d2, mref, last, med_pos = ctx.saved_tensors
        params, bounds, opac, colors, bg, rx, ry, offs, ids = ctx.arrays
        width, height, tile_size, near, far, n_threads = ctx.geometry
        dtype = t_final_t.dtype
        n, n_ch = colors.shape
        hw = (height, width)

        def grad(v, shape):
            return np.zeros(shape, colors.dtype) if v is None else _np(v.to(dtype))

        vs = (
            grad(v_render, (*hw, n_ch)),
            grad(v_alpha, hw),
            grad(v_normal, (*hw, 3)),
            grad(v_dsum, hw),
            grad(v_median, hw),
            grad(v_dist, hw),
        )
        grads = np.zeros((n, G.N_GRAD_FIXED + n_ch), colors.dtype)
        with numba_threads(n_threads):
            if ids.shape[0] > 0 and height > 0 and width > 0:
                entry, written = _entry_buffers(len(ids), G.N_GRAD_FIXED + n_ch, colors.dtype)
                G.backward_kernel(
                    params, bounds, opac, colors, bg, rx, ry, offs, ids, width, height, tile_size,
                    _consts(colors.dtype, near, far), t_final_t.numpy(), d1.numpy(),
                    d2.numpy(), mref.numpy(), last.numpy(), med_pos.numpy(), *vs, entry, written,
                )  # fmt: skip
                _sum_entries(entry, written, ids, grads)
        if ctx.stats is not None:
            ctx.stats["pairs_backward"] = int(last.sum())
        g = torch.from_numpy(grads)
        v_bg = None
        if ctx.has_background and ctx.needs_input_grad[3] and v_render is not None:
            v_bg = (t_final_t[..., None] * v_render).sum((0, 1))
        nfix = G.N_GRAD_FIXED
        return (g[:, : nfix - 1], None, g[:, nfix - 1], g[:, nfix:], v_bg) + (None,) * 11


def rasterize_gof(
    params: Tensor,
    opacities: Tensor,
    colors: Tensor,
    tile_offsets: Tensor,
    flatten_ids: Tensor,
    width: int,
    height: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    tile_size: int = 16,
    background: Tensor | None = None,
    near: float = GOF_NEAR,
    far: float = GOF_FAR,
    n_threads: int | None = None,
    stats: dict | None = None,
) -> GofMaps:
    """GoF rasterization with the numba CPU kernels; same arguments and outputs as
    :func:`rasterize_gof_reference`.

    Differentiable in ``params``, ``opacities``, ``colors`` and ``background``. The float
    inputs are cast to ``colors``' dtype (float32 fast path, float64 for gradchecks).
    ``flatten_ids`` must not list Gaussians with camera z <= ``near`` (``project_gaussians``
    with the same near culls them). ``n_threads``: numba threads for this call (None keeps
    the current). ``stats``, a dict, receives ``"pairs"`` (pairs tested in forward, each
    pixel up to its terminating entry, as the EWA kernels count) and, after backward,
    ``"pairs_backward"``.
    """
    dtype = colors.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"colors must be float32 or float64, got {dtype}")
    n = params.shape[0]
    if params.shape != (n, N_PARAMS) or opacities.shape != (n,) or colors.shape[0] != n:
        raise ValueError(
            f"expected params [N, {N_PARAMS}], opacities [N], colors [N, C], got "
            f"{tuple(params.shape)}, {tuple(opacities.shape)}, {tuple(colors.shape)}"
        )
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    if tile_offsets.shape != (tiles_x * tiles_y + 1,):
        raise ValueError(
            f"tile_offsets must have {tiles_x * tiles_y + 1} entries, got "
            f"{tuple(tile_offsets.shape)}"
        )
    params, opacities = params.to(dtype), opacities.to(dtype)
    if background is not None:
        background = background.to(dtype)
    rays_x, rays_y = pixel_rays(width, height, fx, fy, cx, cy, dtype)
    bounds = _ray_bounds(params, opacities, 1.0 / fx, 1.0 / fy)
    raw = _RasterizeGof.apply(
        params, bounds, opacities, colors, background, rays_x, rays_y, tile_offsets, flatten_ids,
        int(width), int(height), int(tile_size), float(near), float(far), n_threads, stats,
    )  # fmt: skip
    return _normalise(*raw)


def render_gof(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    channels: Tensor,
    viewmat: Tensor,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    background: Tensor | None = None,
    near: float = GOF_NEAR,
    far: float = GOF_FAR,
    backend: str = "numba",
    tile_size: int = 16,
    n_threads: int | None = None,
    stats: dict | None = None,
) -> GofMaps:
    """The whole GoF pipeline for Gaussians already through the 3D filter.

    EWA projection (``project_gaussians`` with ``near``: GoF culls z <= 0.2) only for the
    tile binning (3-sigma radius and 2D mean, as GoF), :func:`gof_ray_params`, then
    ``backend`` "numba" (:func:`rasterize_gof`) or "reference". Differentiable in every
    tensor input, the pose included.
    """
    proj = project_gaussians(
        means, quats, scales, opacities, viewmat, fx, fy, cx, cy, width, height, near=near
    )
    tile_offsets, flatten_ids = bin_gaussians(
        proj.means2d, proj.radii, proj.depths, width, height, tile_size
    )
    params = gof_ray_params(means, quats, scales, viewmat)
    args = (params, opacities, channels, tile_offsets, flatten_ids, width, height)
    kwargs = dict(tile_size=tile_size, background=background, near=near, far=far)
    if backend == "reference":
        return rasterize_gof_reference(*args, fx, fy, cx, cy, **kwargs)
    if backend != "numba":
        raise ValueError(f"backend must be 'numba' or 'reference', got {backend!r}")
    return rasterize_gof(*args, fx, fy, cx, cy, **kwargs, n_threads=n_threads, stats=stats)
