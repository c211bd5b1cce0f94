"""Tile binning: which square tiles each projected Gaussian touches, sorted by (tile, depth).

The result is one :class:`TileBins`, the tile lists every rasterize-to-pixels stage reads.

A Gaussian covers the tiles of its 3-sigma square box (center +- radius), as gsplat's
``isect_tiles``: tiles [floor((m - r) / T), ceil((m + r) / T)) in x and y, clamped to the
image. Given the conics and opacities (the EWA mode), the box is intersected with the box
of the ellipse where the Gaussian's alpha can pass the 1/255 cut. That is exact (an entry
whose tile holds no pixel that can pass the cut adds nothing) and drops the tiles of faint
Gaussians and of the box's corners.

The sort is a counting sort in numba (two O(N + M) passes after a stable sort of the
depths, itself a radix sort on their float bits): numpy's lexsort on (tile, depth) cost as
much as the forward pass at 30k Gaussians (docs/method.md §5), and numpy's stable argsort of
the depths alone was the largest cost of binning a fox view.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
import torch


class TileBins(NamedTuple):
    """Each tile's Gaussians, front to back: tile t (row-major, t = ty * tiles_x + tx, tiles of
    ``tile_size`` pixels over a ``width`` x ``height`` image) lists
    ``flatten_ids[tile_offsets[t]:tile_offsets[t + 1]]``."""

    tile_offsets: torch.Tensor  # [n_tiles + 1] int64 (int32 accepted)
    flatten_ids: torch.Tensor  # [M] int32 Gaussian ids (int64 accepted)
    width: int
    height: int
    tile_size: int

    @property
    def tiles_x(self) -> int:
        return (self.width + self.tile_size - 1) // self.tile_size

    @property
    def tiles_y(self) -> int:
        return (self.height + self.tile_size - 1) // self.tile_size

    @property
    def n_tiles(self) -> int:
        return self.tiles_x * self.tiles_y

    @property
    def n_intersections(self) -> int:
        """(tile, Gaussian) entries M."""
        return int(self.flatten_ids.numel())

    def check(self) -> None:
        """ValueError unless ``tile_offsets`` has one entry per tile, plus one."""
        if self.tile_offsets.shape != (self.n_tiles + 1,):
            raise ValueError(
                f"tile_offsets must have {self.n_tiles + 1} entries for a {self.width}x"
                f"{self.height} image in tiles of {self.tile_size}, got "
                f"{tuple(self.tile_offsets.shape)}"
            )


@numba.njit(cache=True, nogil=True, inline="always")
def _alpha_extents(ca, cb, cc, op, alpha_min):  # pragma: no cover (jit)
    """Half-extents (x, y) in pixels of the ellipse where opacity * exp(-sigma) >= alpha_min.

    sigma = t with t = ln(opacity / alpha_min) bounds the pixels whose alpha passes the cut; on
    it the largest |dx| is sqrt(2 t c / (ac - b^2)) and |dy| sqrt(2 t a / (ac - b^2)).
    Computed in float64 with a 0.1% opacity slack and a 1-pixel margin (as the kernels' row
    test), so no pixel outside can pass the kernels' float32 alpha test. (-1, -1) if alpha
    never reaches the cut; (inf, inf) for a degenerate conic (no tightening).
    """
    v = 1.001 * np.float64(op) / alpha_min
    if not v > 1.0:  # also catches NaN
        return -1.0, -1.0
    a = np.float64(ca)
    c = np.float64(cc)
    det = a * c - np.float64(cb) * np.float64(cb)
    if not (det > 0.0 and a > 0.0 and c > 0.0):
        return np.inf, np.inf
    t2 = 2.0 * np.log(v) / det
    return np.sqrt(t2 * c) + 1.0, np.sqrt(t2 * a) + 1.0


RADIX_BITS = 11  # three passes over 32-bit keys


@numba.njit(cache=True, nogil=True)
def depth_order(depths, idx):  # pragma: no cover (jit)
    """``idx`` sorted by ``depths[idx]`` (float32), stable: ``idx[np.argsort(depths[idx],
    kind="stable")]`` for non-NaN depths, as an LSD radix sort on the float bits (mapped to
    unsigned integers in the floats' order: negatives bit-flipped, positives sign-set; -0 and
    +0 therefore order -0 first)."""
    n = idx.shape[0]
    bits = depths.view(np.uint32)
    keys = np.empty(n, np.uint32)
    for i in range(n):
        b = bits[idx[i]]
        keys[i] = ~b if b >> np.uint32(31) else b | np.uint32(0x80000000)
    order = idx.copy()
    keys_out = np.empty(n, np.uint32)
    order_out = np.empty_like(order)
    n_bins = 1 << RADIX_BITS
    mask = np.uint32(n_bins - 1)
    for shift in range(0, 32, RADIX_BITS):
        sh = np.uint32(shift)
        pos = np.zeros(n_bins + 1, np.int64)
        for i in range(n):
            pos[((keys[i] >> sh) & mask) + 1] += 1
        for d in range(n_bins):
            pos[d + 1] += pos[d]
        for i in range(n):
            d = (keys[i] >> sh) & mask
            keys_out[pos[d]] = keys[i]
            order_out[pos[d]] = order[i]
            pos[d] += 1
        keys, keys_out = keys_out, keys
        order, order_out = order_out, order
    return order


@numba.njit(cache=True, nogil=True, parallel=True)
def _tile_rects(
    means2d, radii, order, tile_size, tiles_x, tiles_y, conics, opacities, alpha_min
):  # pragma: no cover (jit)
    n = order.shape[0]
    tight = conics.shape[0] > 0
    rect = np.empty((n, 4), dtype=np.int32)  # x0, x1, y0, y1 (half-open)
    for k in numba.prange(n):
        g = order[k]
        r = np.float64(radii[g])
        mx = np.float64(means2d[g, 0])
        my = np.float64(means2d[g, 1])
        x0 = int(np.floor((mx - r) / tile_size))
        x1 = int(np.ceil((mx + r) / tile_size))
        y0 = int(np.floor((my - r) / tile_size))
        y1 = int(np.ceil((my + r) / tile_size))
        if tight:
            ex, ey = _alpha_extents(
                conics[g, 0], conics[g, 1], conics[g, 2], opacities[g], alpha_min
            )
            if ex < 0.0:  # alpha never reaches the cut: no tile
                x1 = x0
            elif ex < np.inf:
                # Pixel centers sit at +0.5; a pixel x can be reached if |x + 0.5 - mx| <= ex.
                x0 = max(x0, int(np.floor((mx - 0.5 - ex) / tile_size)))
                x1 = min(x1, int(np.floor((mx - 0.5 + ex) / tile_size)) + 1)
                y0 = max(y0, int(np.floor((my - 0.5 - ey) / tile_size)))
                y1 = min(y1, int(np.floor((my - 0.5 + ey) / tile_size)) + 1)
        rect[k, 0] = min(max(x0, 0), tiles_x)
        rect[k, 1] = min(max(x1, 0), tiles_x)
        rect[k, 2] = min(max(y0, 0), tiles_y)
        rect[k, 3] = min(max(y1, 0), tiles_y)
    return rect


@numba.njit(cache=True, nogil=True)
def _counting_sort(order, rect, tiles_x, n_tiles):  # pragma: no cover (jit)
    n = order.shape[0]
    counts = np.zeros(n_tiles + 1, dtype=np.int64)
    for k in range(n):
        for ty in range(rect[k, 2], rect[k, 3]):
            for tx in range(rect[k, 0], rect[k, 1]):
                counts[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    offsets = counts.copy()
    cursor = counts[:-1].copy()
    flat = np.empty(offsets[n_tiles], dtype=np.int32)
    # Visiting the Gaussians front to back keeps every tile's list depth-sorted (stable).
    for k in range(n):
        g = order[k]
        for ty in range(rect[k, 2], rect[k, 3]):
            for tx in range(rect[k, 0], rect[k, 1]):
                t = ty * tiles_x + tx
                flat[cursor[t]] = g
                cursor[t] += 1
    return offsets, flat


def tile_grid(width: int, height: int, tile_size: int = 16) -> tuple[int, int]:
    """(tiles_x, tiles_y) covering a width x height image."""
    return (width + tile_size - 1) // tile_size, (height + tile_size - 1) // tile_size


def bin_gaussians(
    means2d: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
    tile_size: int = 16,
    conics: torch.Tensor | None = None,
    opacities: torch.Tensor | None = None,
    alpha_min: float = 1.0 / 255.0,
) -> TileBins:
    """Sort the (tile, Gaussian) intersections by tile, then depth (front to back).

    Gaussians with radius 0 are skipped. ``conics`` [N, 3] and ``opacities`` [N] (both or
    neither) drop the tiles of a Gaussian's box where its EWA alpha cannot reach
    ``alpha_min`` (see the module docstring). Returns :class:`TileBins` with ``tile_offsets``
    [n_tiles + 1] int64 and ``flatten_ids`` [M] int32 (CPU tensors). Depth ties keep index
    order, so the result is deterministic.
    """
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    n_tiles = tiles_x * tiles_y
    radii_np = radii.detach().cpu().numpy()
    vis = np.flatnonzero(radii_np > 0)
    if vis.size == 0:
        empty = torch.zeros(n_tiles + 1, dtype=torch.int64), torch.zeros(0, dtype=torch.int32)
        return TileBins(*empty, int(width), int(height), int(tile_size))
    depth_np = np.ascontiguousarray(depths.detach().cpu().numpy(), dtype=np.float32)
    order = depth_order(depth_np, vis.astype(np.int64))
    means_np = np.ascontiguousarray(means2d.detach().cpu().numpy())
    if conics is not None and opacities is not None:
        conics_np = np.ascontiguousarray(conics.detach().cpu().numpy())
        opac_np = np.ascontiguousarray(opacities.detach().cpu().numpy())
    else:
        conics_np, opac_np = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    rect = _tile_rects(
        means_np, radii_np, order, tile_size, tiles_x, tiles_y, conics_np, opac_np, alpha_min
    )
    offsets, flat = _counting_sort(order, rect, tiles_x, n_tiles)
    offsets_t, flat_t = torch.from_numpy(offsets), torch.from_numpy(flat)
    return TileBins(offsets_t, flat_t, int(width), int(height), int(tile_size))
