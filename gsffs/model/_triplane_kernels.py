"""Numba CPU kernels of the triplane lookups (forward and backward); see ``triplane``.

What they compute: planes ``[3, R, R, D]`` (plane, row, column, channel: channels-last so a
texel's D-vector is one contiguous run), sample positions ``uv [N, 3, K, 2]`` (per item, per
plane, K points of normalised (column u, row v) in [-1, 1]) and fixed weights ``w [K]``:

    g[n] = sum_p sum_k w_k bilinear(plane_p, uv[n, p, k])                      [N, D]

with ``F.grid_sample(align_corners=False, padding_mode="border")`` semantics: pixel
x = (u + 1) R/2 - 1/2, clamped to [0, R - 1]; the derivative of the clamp is 0 on and beyond
the border (as grid_sample's, which counts the border itself as out of bounds).

Parallel layout (race-free, no atomics, no per-thread plane copies):

* forward: ``prange`` over items, each writes only its own output row;
* backward: ``prange`` over (plane, channel block) tasks. Each task walks all items and
  samples of its plane and writes only its plane's channel slice of dL/dplanes, and its own
  slice ``duv_part[block]`` of the per-block partial dL/duv (summed over blocks afterwards
  in a fixed order). Gather (for dL/duv) and scatter (for dL/dplanes) of a sample share one
  pass, so each touched texel line comes from memory once. Task t = (plane t // B, block
  t % B): with the static schedule the tasks running at the same time are on different
  planes, so the channel halves of one texel's cache line are not written concurrently.

Items are visited in a caller-given ``order`` (a Morton order of the Gaussians) so that
consecutive lookups touch neighbouring texels; the order changes only the memory access
pattern, never a result (each output row and each task's accumulation order is fixed by
``order`` alone, so results do not depend on the thread count).

Float arithmetic is done in the planes' dtype (float32 fast path, float64 for gradcheck):
constants come in a typed ``consts`` array because a Python float literal would promote
float32 arithmetic to float64. ``fastmath`` leaves out ``nnan``/``ninf`` so that the
NaN-safe clamp below (``not (x > 0)``) cannot be optimised away: a non-finite position
reads texel 0 instead of indexing out of bounds.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# All fast-math flags except nnan / ninf (see the module docstring).
_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}

# Index of each constant in ``consts``.
C_SCALE, C_HALF, C_LIMIT, C_ZERO, C_ONE = range(5)


def make_consts(dtype: np.dtype, resolution: int) -> np.ndarray:
    """The kernels' constants in ``dtype``: R/2, 1/2, R - 1, 0, 1."""
    return np.array([resolution / 2.0, 0.5, resolution - 1.0, 0.0, 1.0], dtype=dtype)


@njit(inline="always", fastmath=_FM)
def _axis(u, consts, last):
    """Normalised coordinate -> (i0, i1, frac, d pixel / d u) along one plane axis."""
    scale = consts[C_SCALE]
    zero = consts[C_ZERO]
    lim = consts[C_LIMIT]
    # Same expression as grid_sample's CPU kernel ((u + 1) * R/2 - 1/2), so texel corners
    # fall into the same cell and the piecewise-linear derivatives agree there.
    x = (u + consts[C_ONE]) * scale - consts[C_HALF]
    dx = scale
    if not (x > zero):  # also NaN
        x = zero
        dx = zero
    elif not (x < lim):
        x = lim
        dx = zero
    i0 = int(x)  # x >= 0: truncation is floor
    f = x - i0
    i1 = i0 + 1 if i0 < last else i0  # at x = R - 1 the second tap has weight 0
    return i0, i1, f, dx


@njit(parallel=True, fastmath=_FM, cache=True)
def sample_forward(planes, uv, weights, order, consts, out):
    """out[n] = sum_p sum_k weights[k] bilinear(planes[p], uv[n, p, k])  (out: [N, D]).

    One pass per plane, items in that plane's ``order[p]``; each pass writes each row once.
    """
    n_items = uv.shape[0]
    n_k = uv.shape[2]
    last = planes.shape[1] - 1
    n_d = planes.shape[3]
    one = consts[C_ONE]
    out[:] = consts[C_ZERO]
    for p in range(3):
        for s in prange(n_items):
            i = order[p, s]
            for k in range(n_k):
                x0, x1, fx, _ = _axis(uv[i, p, k, 0], consts, last)
                y0, y1, fy, _ = _axis(uv[i, p, k, 1], consts, last)
                w = weights[k]
                w00 = w * (one - fx) * (one - fy)
                w01 = w * fx * (one - fy)
                w10 = w * (one - fx) * fy
                w11 = w * fx * fy
                for d in range(n_d):
                    out[i, d] += (
                        w00 * planes[p, y0, x0, d]
                        + w01 * planes[p, y0, x1, d]
                        + w10 * planes[p, y1, x0, d]
                        + w11 * planes[p, y1, x1, d]
                    )


@njit(parallel=True, fastmath=_FM, cache=True)
def sample_backward(
    planes, uv, weights, order, consts, grad_out, n_blocks, need_uv, grad_planes, duv_part
):
    """dL/dg -> dL/dplanes (``grad_planes`` [3, R, R, D], fully overwritten; pass a
    [3, 0, 0, D] array to skip it) and per-block partial dL/duv (``duv_part``
    [n_blocks, N, 3, K, 2], summed over axis 0 by the caller; only when ``need_uv``)."""
    n_items = uv.shape[0]
    n_k = uv.shape[2]
    last = planes.shape[1] - 1
    n_d = planes.shape[3]
    need_planes = grad_planes.shape[1] > 0
    one = consts[C_ONE]
    zero = consts[C_ZERO]
    for t in prange(3 * n_blocks):
        p = t // n_blocks
        b = t % n_blocks
        d_lo = (b * n_d) // n_blocks
        d_hi = ((b + 1) * n_d) // n_blocks
        if need_planes:
            # Zeroed here, by the task that owns the slice: in parallel, and the fresh pages
            # are first touched by the thread that then writes them.
            for row in range(grad_planes.shape[1]):
                for col in range(grad_planes.shape[2]):
                    for d in range(d_lo, d_hi):
                        grad_planes[p, row, col, d] = zero
        for s in range(n_items):
            i = order[p, s]
            for k in range(n_k):
                x0, x1, fx, dx = _axis(uv[i, p, k, 0], consts, last)
                y0, y1, fy, dy = _axis(uv[i, p, k, 1], consts, last)
                w = weights[k]
                gx = one - fx
                gy = one - fy
                if need_planes:
                    w00 = w * gx * gy
                    w01 = w * fx * gy
                    w10 = w * gx * fy
                    w11 = w * fx * fy
                    for d in range(d_lo, d_hi):
                        g = grad_out[i, d]
                        grad_planes[p, y0, x0, d] += w00 * g
                        grad_planes[p, y0, x1, d] += w01 * g
                        grad_planes[p, y1, x0, d] += w10 * g
                        grad_planes[p, y1, x1, d] += w11 * g
                if need_uv:
                    sx = zero
                    sy = zero
                    for d in range(d_lo, d_hi):
                        g = grad_out[i, d]
                        v00 = planes[p, y0, x0, d]
                        v01 = planes[p, y0, x1, d]
                        v10 = planes[p, y1, x0, d]
                        v11 = planes[p, y1, x1, d]
                        sx += g * (gy * (v01 - v00) + fy * (v11 - v10))
                        sy += g * (gx * (v10 - v00) + fx * (v11 - v01))
                    duv_part[b, i, p, k, 0] = w * sx * dx
                    duv_part[b, i, p, k, 1] = w * sy * dy


@njit(inline="always")
def _spread2(q, bits):
    """Integer -> its bits at every second position (2D Morton interleave)."""
    out = 0
    for b in range(bits):
        out |= ((q >> b) & 1) << (2 * b)
    return out


@njit(parallel=True, cache=True)
def plane_orders(uv, bits):
    """Per plane, the items [N] in 2D Morton order of their mean sample position: [3, N].

    A 3D order of the Gaussians only keeps the three projections partly local (items with
    the same (x, y) but different z lie far apart in it); one 2D order per plane keeps each
    plane's reads and writes local. Counting sort over 4^bits cells (stable: within a cell
    the input order), positions clamped onto the plane, NaN to the centre cell.
    """
    n = uv.shape[0]
    n_k = uv.shape[2]
    top = (1 << bits) - 1
    half = 0.5 * (top + 1)
    n_cells = 1 << (2 * bits)
    orders = np.empty((3, n), dtype=np.int64)
    for p in prange(3):
        keys = np.empty(n, dtype=np.int64)
        start = np.zeros(n_cells + 1, dtype=np.int64)
        for i in range(n):
            key = 0
            for a in range(2):
                c = 0.0
                for k in range(n_k):
                    c += uv[i, p, k, a]
                c /= n_k
                if not (c == c):
                    c = 0.0
                c = min(max(c, -1.0), 1.0)
                q = min(int((c + 1.0) * half), top)
                key |= _spread2(q, bits) << a
            keys[i] = key
            start[key + 1] += 1
        for c in range(n_cells):
            start[c + 1] += start[c]
        for i in range(n):
            orders[p, start[keys[i]]] = i
            start[keys[i]] += 1
    return orders
