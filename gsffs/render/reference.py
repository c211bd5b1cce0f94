"""Pure-torch reference of rasterize-to-pixels: slow, simple, obviously right.

It defines the semantics the numba kernels must reproduce (tests compare them):

* Pixel (x, y) has its center at (x + 0.5, y + 0.5) (COLMAP / gsplat convention).
* ``tile_offsets`` [n_tiles + 1] and ``flatten_ids`` [M]: the Gaussians of tile t
  (row-major, t = ty * tiles_x + tx, tiles of ``tile_size`` pixels) are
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
"""

from __future__ import annotations

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def rasterize_to_pixels_reference(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    tile_offsets: torch.Tensor,
    flatten_ids: torch.Tensor,
    width: int,
    height: int,
    tile_size: int = 16,
    background: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Blend [N, C] ``colors`` into an [H, W, C] map; see the module docstring for semantics.

    Returns (render [H, W, C], alpha [H, W], median_ids [H, W] int64). Differentiable
    (autograd) in means2d, conics, opacities and colors.
    """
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
            alpha = torch.where(used, alpha, torch.zeros_like(alpha))
            # Transmittance after each Gaussian; termination drops that Gaussian and the rest.
            t_after = torch.cumprod(1 - alpha, dim=1)
            keep = (t_after > T_MIN).detach()
            alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
            t_after = torch.cumprod(1 - alpha, dim=1)
            t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], 1)
            weights = alpha * t_before  # [P, m]
            render = weights @ colors[ids]  # [P, C]
            t_final = t_after[:, -1]
            # Median contributor: last blended Gaussian with T_before > 0.5.
            blended = (used & keep).detach()
            cand = blended & (t_before.detach() > 0.5)
            pos = torch.arange(ids.numel()).expand_as(cand)
            last = torch.where(cand, pos, torch.full_like(pos, -1)).max(dim=1).values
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
