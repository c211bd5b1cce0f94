"""Pure-torch references of rasterize-to-pixels, EWA and GoF: slow, simple, obviously right.

They define the semantics the numba kernels (``kernels_ewa`` / ``kernels_gof`` behind
``ewa`` / ``gof``) must reproduce; tests compare them. Both read the tile lists of a
``TileBins`` (``binning``).

EWA (:func:`rasterize_to_pixels_reference`), the splatting of the projected 2D Gaussian:

* Pixel (x, y) has its center at (x + 0.5, y + 0.5) (COLMAP / gsplat convention).
* ``bins.tile_offsets`` [n_tiles + 1] and ``bins.flatten_ids`` [M]: the Gaussians of tile t
  (row-major, t = ty * tiles_x + tx, tiles of ``bins.tile_size`` pixels) are
  ``flatten_ids[tile_offsets[t]:tile_offsets[t + 1]]``, sorted front to back.
* For each pixel, front to back over its tile's list:
    sigma = 0.5 (a dx^2 + c dy^2) + b dx dy        (conic = (a, b, c), d = pixel - mean)
    skip if sigma < 0;  alpha = min(0.99, opacity * exp(-sigma));  skip if alpha < 1/255
    stop (without blending this Gaussian) if T * (1 - alpha) <= 1e-4
    blend: colour += T * alpha * c_i;  T *= (1 - alpha)
  render = colour + T * background; accumulated alpha = 1 - T.
* ``median_ids`` [H, W]: the last blended Gaussian whose transmittance *before* it was
  above 0.5 (GoF's median contributor: where T crosses 0.5, or the last one if it never
  does); -1 where no Gaussian was blended.

GoF (:func:`rasterize_gof_reference`), Gaussian Opacity Fields' ray-Gaussian evaluation.
Instead of splatting the EWA-projected 2D Gaussian, every (pixel ray, Gaussian) pair is
evaluated in 3D, as GoF's CUDA rasterizer does (docs/method.md §4): in the Gaussian's frame,
with the pixel ray r = ((x + 0.5 - cx) / fx, (y + 0.5 - cy) / fy, 1) in the camera frame
(the real principal point; GoF hard-codes the image center), the Gaussian's value along the
ray peaks at depth t* = -b / 2a with value exp(power), power = -(c - b^2 / 4a) / 2
(a = r^T M r, b = 2 B.r, c = C; M = R^T S^-2 R, B = t^T S^-2 R, C = t^T S^-2 t, t the camera
center in the Gaussian's frame, S^-2 = 1 / (s^2 + 1e-7) as GoF). alpha = min(0.99,
opacity exp(power)); pairs with t* <= near or alpha < 1/255 are skipped; compositing,
termination, pixel centers and the median contributor follow the EWA rules above.

Outputs (``output.GofMaps``), all from one pass, weights w_i = T_i alpha_i:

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

Deviation from GoF's backward: GoF drops the distortion's dependence on the weights
(``dL_dweight = 0``) and on its normalisation; here every output has its exact gradient.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gsffs.render.binning import TileBins
from gsffs.render.output import GofMaps

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
GOF_NEAR = 0.2  # GoF's NEAR_PLANE: pair depth cut, NDC mapping and frustum culling
GOF_FAR = 100.0  # GoF's FAR_PLANE: NDC mapping of the distortion
NORMAL_EPS = 1e-7  # GoF: |M r| = sqrt(|M r|^2 + 1e-7)


def _composite(alpha: Tensor, used: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Front-to-back blending of the opacities ``alpha`` [P, m] of each pixel's entries (in
    depth order) where ``used``: termination drops the entry that would take the
    transmittance to ``T_MIN`` or below, and every entry behind it (the kernels' rule).

    Returns the blending weights [P, m], the transmittance before each entry [P, m], the final
    transmittance [P], which entries were blended [P, m] and the position of the median
    contributor [P] (the last blended entry whose transmittance before it was > 0.5; -1 if
    none).
    """
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    t_after = torch.cumprod(1 - alpha, dim=1)
    keep = (t_after > T_MIN).detach()
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    t_after = torch.cumprod(1 - alpha, dim=1)
    t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], 1)
    blended = (used & keep).detach()
    cand = blended & (t_before.detach() > 0.5)
    pos = torch.arange(alpha.shape[1]).expand_as(cand)
    last = torch.where(cand, pos, torch.full_like(pos, -1)).max(dim=1).values
    return alpha * t_before, t_before, t_after[:, -1], blended, last


def rasterize_to_pixels_reference(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    bins: TileBins,
    background: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Blend [N, C] ``colors`` into an [H, W, C] map; see the module docstring (EWA).

    Returns (render [H, W, C], alpha [H, W], median_ids [H, W] int64). Differentiable
    (autograd) in means2d, conics, opacities and colors.
    """
    tile_offsets, flatten_ids, width, height, tile_size = bins
    n_channels = colors.shape[1]
    dtype = colors.dtype
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    render_rows, alpha_rows, median_rows = [], [], []
    for ty in range(tiles_y):
        render_tiles, alpha_tiles, median_tiles = [], [], []
        y0, y1 = ty * tile_size, min((ty + 1) * tile_size, height)
        for tx in range(tiles_x):
            x0, x1 = tx * tile_size, min((tx + 1) * tile_size, width)
            t = ty * tiles_x + tx
            ids = flatten_ids[int(tile_offsets[t]) : int(tile_offsets[t + 1])].long()
            ys, xs = torch.meshgrid(
                torch.arange(y0, y1, dtype=dtype) + 0.5,
                torch.arange(x0, x1, dtype=dtype) + 0.5,
                indexing="ij",
            )
            pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # [P, 2]
            shape = (y1 - y0, x1 - x0)
            if ids.numel() == 0:
                empty = colors.new_zeros(*shape, n_channels)
                render_tiles.append(empty if background is None else empty + background)
                alpha_tiles.append(colors.new_zeros(shape))
                median_tiles.append(torch.full(shape, -1, dtype=torch.long))
                continue
            d = pix[:, None, :] - means2d[ids][None]  # [P, m, 2]
            a, b, c = conics[ids].unbind(-1)
            sigma = 0.5 * (a * d[..., 0] ** 2 + c * d[..., 1] ** 2) + b * d[..., 0] * d[..., 1]
            alpha = torch.clamp(opacities[ids] * torch.exp(-sigma), max=ALPHA_MAX)
            used = (sigma >= 0) & (alpha >= ALPHA_MIN)
            weights, _, t_final, _, last = _composite(alpha, used)
            render = weights @ colors[ids]  # [P, C]
            median = torch.where(last >= 0, ids[last.clamp(min=0)], torch.full_like(last, -1))
            render_tiles.append(render.reshape(*shape, n_channels))
            alpha_tiles.append((1 - t_final).reshape(shape))
            median_tiles.append(median.reshape(shape))
            if background is not None:
                render_tiles[-1] = render_tiles[-1] + t_final.reshape(*shape, 1) * background
        render_rows.append(torch.cat(render_tiles, 1))
        alpha_rows.append(torch.cat(alpha_tiles, 1))
        median_rows.append(torch.cat(median_tiles, 1))
    return torch.cat(render_rows, 0), torch.cat(alpha_rows, 0), torch.cat(median_rows, 0)


def pixel_rays(
    width: int, height: int, fx: float, fy: float, cx: float, cy: float, dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """(rays_x [W], rays_y [H]): ray r = (rays_x[x], rays_y[y], 1) through pixel centers."""
    rays_x = ((torch.arange(width, dtype=dtype) + 0.5) - cx) / fx
    rays_y = ((torch.arange(height, dtype=dtype) + 0.5) - cy) / fy
    return rays_x, rays_y


def rasterize_gof_reference(
    params: Tensor,
    opacities: Tensor,
    colors: Tensor,
    bins: TileBins,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    background: Tensor | None = None,
    near: float = GOF_NEAR,
    far: float = GOF_FAR,
) -> GofMaps:
    """Pure-torch GoF rasterization, dense per tile (slow, obviously right; autograd).

    ``params`` [N, 20] from ``gof.gof_ray_params``, opacities [N], colors [N, C]; ``bins``
    the tile lists (front to back per tile). Returns ``GofMaps``; see the module docstring.
    """
    tile_offsets, flatten_ids, width, height, tile_size = bins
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
            wts, t_before, t_final, blended, last = _composite(alpha, used)
            render = wts @ colors[ids]
            if background is not None:
                render = render + t_final[:, None] * background
            # Normal -(M r) / |M r| with M r = W^T d.
            nm = (w3 * d[:, None]).sum(0)  # [3, P, m]: sum_i W[i][j] d_i
            nm = -nm / torch.sqrt((nm * nm).sum(0) + NORMAL_EPS)
            normal = (wts[None] * nm).sum(-1)  # [3, P]
            dsum = (wts * depth).sum(-1)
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
    return GofMaps.from_sums(
        out["render"], out["alpha"], out["normal"], out["dsum"], out["median"], out["dist"],
        out["ids"],
    )  # fmt: skip
