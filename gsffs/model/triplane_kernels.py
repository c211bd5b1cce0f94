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
def _axis(u, consts):
    """Normalised coordinate -> (i0, frac, d pixel / d u) along one plane axis; the taps are
    i0 and i0 + 1 (always distinct and in range, so the D-loops below never alias)."""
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
    # At x = R - 1 the cell is (R - 2, R - 1) with frac 1: the same value as grid_sample's
    # (R - 1, out of range) with frac 0. The cell stays a float until the end: float32 minus
    # an integer would promote the weights, and so the whole D-loop, to float64.
    x0 = min(np.floor(x), lim - consts[C_ONE])
    return int(x0), x - x0, dx


@njit(parallel=True, fastmath=_FM, cache=True)
def sample_forward(planes, uv, weights, order, consts, out):
    """out[n] = sum_p sum_k weights[k] bilinear(planes[p], uv[n, p, k])  (out: [N, D]).

    One pass per plane, items in that plane's ``order[p]``; each pass adds to each row once.
    Plain 4-index reads (no row views: a numba view per sample costs more than the taps).
    """
    n_items = uv.shape[0]
    n_k = uv.shape[2]
    n_d = planes.shape[3]
    one = consts[C_ONE]
    out[:] = consts[C_ZERO]
    for p in range(3):
        for s in prange(n_items):
            i = order[p, s]
            for k in range(n_k):
                x0, fx, _ = _axis(uv[i, p, k, 0], consts)
                y0, fy, _ = _axis(uv[i, p, k, 1], consts)
                w = weights[k]
                w00 = w * (one - fx) * (one - fy)
                w01 = w * fx * (one - fy)
                w10 = w * (one - fx) * fy
                w11 = w * fx * fy
                for d in range(n_d):
                    out[i, d] += (w00 * planes[p, y0, x0, d] + w01 * planes[p, y0, x0 + 1, d]) + (
                        w10 * planes[p, y0 + 1, x0, d] + w11 * planes[p, y0 + 1, x0 + 1, d]
                    )


@njit(parallel=True, fastmath=_FM, cache=True)
def sample_backward_uv(planes, uv, weights, order, consts, grad_out, duv):
    """dL/dg [N, D] -> dL/duv [N, 3, K, 2]; per item (parallel over items, race-free)."""
    n_items = uv.shape[0]
    n_k = uv.shape[2]
    n_d = planes.shape[3]
    one = consts[C_ONE]
    zero = consts[C_ZERO]
    for p in range(3):
        for s in prange(n_items):
            i = order[p, s]
            for k in range(n_k):
                x0, fx, dx = _axis(uv[i, p, k, 0], consts)
                y0, fy, dy = _axis(uv[i, p, k, 1], consts)
                gx = one - fx
                gy = one - fy
                sx = zero
                sy = zero
                for d in range(n_d):
                    g = grad_out[i, d]
                    v00 = planes[p, y0, x0, d]
                    v01 = planes[p, y0, x0 + 1, d]
                    v10 = planes[p, y0 + 1, x0, d]
                    v11 = planes[p, y0 + 1, x0 + 1, d]
                    sx += g * (gy * (v01 - v00) + fy * (v11 - v10))
                    sy += g * (gx * (v10 - v00) + fx * (v11 - v01))
                duv[i, p, k, 0] = weights[k] * sx * dx
                duv[i, p, k, 1] = weights[k] * sy * dy


@njit(inline="always", fastmath=_FM)
def _axpy(dst, a, src):
    for d in range(src.shape[0]):
        dst[d] += a * src[d]


@njit(parallel=True, fastmath=_FM, cache=True)
def sample_backward_planes(uv, weights, order, consts, grad_out, edges, grad_planes):
    """dL/dg [N, D] -> dL/dplanes [3, R, R, D] (``grad_planes``, fully overwritten).

    Tasks (plane p, row band b) own rows edges[p, b] <= row < edges[p, b + 1] of plane p:
    each walks all items of its plane in ``order[p]``, skips samples whose two rows are
    outside its band (the cheap row coordinate only) and writes only rows of its band, so
    no two tasks write the same element. Row bands rather than channel blocks: a channel
    split repeats the whole per-sample work in every block (measured ~2x the time for 2
    blocks), a band split only the row test.
    """
    n_items = uv.shape[0]
    n_k = uv.shape[2]
    n_bands = edges.shape[1] - 1
    one = consts[C_ONE]
    zero = consts[C_ZERO]
    for t in prange(3 * n_bands):
        p = t // n_bands
        r_lo = edges[p, t % n_bands]
        r_hi = edges[p, t % n_bands + 1]
        # Zeroed by the task that owns the rows: in parallel, and the fresh pages are first
        # touched by the thread that then writes them.
        grad_planes[p, r_lo:r_hi] = zero
        for s in range(n_items):
            i = order[p, s]
            go = grad_out[i]
            for k in range(n_k):
                y0, fy, _ = _axis(uv[i, p, k, 1], consts)
                top = r_lo <= y0 < r_hi
                bottom = r_lo <= y0 + 1 < r_hi
                if not (top or bottom):
                    continue
                x0, fx, _ = _axis(uv[i, p, k, 0], consts)
                w = weights[k]
                gx = w * (one - fx)
                fx = w * fx
                # Separate axpy loops (one contiguous D-stream each, which LLVM vectorises).
                if top:
                    row = grad_planes[p, y0]
                    _axpy(row[x0], gx * (one - fy), go)
                    _axpy(row[x0 + 1], fx * (one - fy), go)
                if bottom:
                    row = grad_planes[p, y0 + 1]
                    _axpy(row[x0], gx * fy, go)
                    _axpy(row[x0 + 1], fx * fy, go)


@njit(inline="always")
def _spread2(q, bits):
    """Integer -> its bits at every second position (2D Morton interleave)."""
    out = 0
    for b in range(bits):
        out |= ((q >> b) & 1) << (2 * b)
    return out


@njit(parallel=True, cache=True)
def plane_orders(uv, bits, resolution, n_bands):
    """Per plane, the items in 2D Morton order of their mean sample position ([3, N]), and
    row-band edges [3, n_bands + 1] that split those positions into bands of ~equal count.

    A 3D order of the Gaussians only keeps the three projections partly local (items with
    the same (x, y) but different z lie far apart in it); one 2D order per plane keeps each
    plane's reads and writes local. Counting sort over 4^bits cells (stable: within a cell
    the input order), positions clamped onto the plane, NaN to the center cell.
    """
    n = uv.shape[0]
    n_k = uv.shape[2]
    top = (1 << bits) - 1
    half = 0.5 * (top + 1)
    n_cells = 1 << (2 * bits)
    orders = np.empty((3, n), dtype=np.int64)
    edges = np.empty((3, n_bands + 1), dtype=np.int64)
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
        # Band edges: quantiles of the items' row cell (the v bits of the key), in rows.
        rows = np.zeros(top + 2, dtype=np.int64)
        for i in range(n):
            q = 0
            for b in range(bits):
                q |= ((keys[i] >> (2 * b + 1)) & 1) << b
            rows[q + 1] += 1
        for c in range(top + 1):
            rows[c + 1] += rows[c]
        edges[p, 0] = 0
        c = 0
        for b in range(1, n_bands):
            while rows[c + 1] * n_bands < b * n:
                c += 1
            edges[p, b] = max(edges[p, b - 1], min(resolution, (c * resolution) >> bits))
        edges[p, n_bands] = resolution
    return orders, edges


@njit(parallel=True, fastmath=_FM, cache=True)
def tv_forward(planes):
    """Sums of squared row and column neighbour differences of planes [3, R, R, D]:
    (rows, cols) in float64. Per-row partial sums, added in a fixed order."""
    n_r = planes.shape[1]
    n_c = planes.shape[2]
    n_d = planes.shape[3]
    part_r = np.zeros(3 * n_r)
    part_c = np.zeros(3 * n_r)
    for t in prange(3 * n_r):
        p = t // n_r
        r = t % n_r
        acc_r = 0.0
        acc_c = 0.0
        for c in range(n_c):
            for d in range(n_d):
                v = planes[p, r, c, d]
                if r + 1 < n_r:
                    e = planes[p, r + 1, c, d] - v
                    acc_r += e * e
                if c + 1 < n_c:
                    e = planes[p, r, c + 1, d] - v
                    acc_c += e * e
        part_r[t] = acc_r
        part_c[t] = acc_c
    return part_r.sum(), part_c.sum()


@njit(parallel=True, fastmath=_FM, cache=True)
def tv_backward(planes, scales, grad):
    """grad = d/dplanes (scales[0] * rows + scales[1] * cols) of :func:`tv_forward`
    (``scales`` in the planes' dtype), per texel from its own neighbours: a gather, so
    race-free and without atomics."""
    n_r = planes.shape[1]
    n_c = planes.shape[2]
    n_d = planes.shape[3]
    s_r = scales[0] + scales[0]
    s_c = scales[1] + scales[1]
    for t in prange(3 * n_r):
        p = t // n_r
        r = t % n_r
        for c in range(n_c):
            for d in range(n_d):
                v = planes[p, r, c, d]
                g = scales[2]  # zero
                if r > 0:
                    g += s_r * (v - planes[p, r - 1, c, d])
                if r + 1 < n_r:
                    g -= s_r * (planes[p, r + 1, c, d] - v)
                if c > 0:
                    g += s_c * (v - planes[p, r, c - 1, d])
                if c + 1 < n_c:
                    g -= s_c * (planes[p, r, c + 1, d] - v)
                grad[p, r, c, d] = g
