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
def center_orders(centers, bits, resolutions, n_bands):
    """Per plane, the items in 2D Morton order of their center (``centers`` [N, 3, 2], float64,
    in plane coordinates [-1, 1]): orders [3, N]; and per resolution row-band edges
    [L, 3, n_bands + 1] that split those centers into bands of ~equal count.

    A 3D order of the Gaussians only keeps the three projections partly local (items with
    the same (x, y) but different z lie far apart in it); one 2D order per plane keeps each
    plane's reads and writes local. Counting sort over 4^bits cells (stable: within a cell
    the input order), centers clamped onto the plane, NaN to the center cell.
    """
    n = centers.shape[0]
    top = (1 << bits) - 1
    half = 0.5 * (top + 1)
    n_cells = 1 << (2 * bits)
    n_res = resolutions.shape[0]
    orders = np.empty((3, n), dtype=np.int64)
    edges = np.empty((n_res, 3, n_bands + 1), dtype=np.int64)
    for p in prange(3):
        keys = np.empty(n, dtype=np.int64)
        start = np.zeros(n_cells + 1, dtype=np.int64)
        for i in range(n):
            key = 0
            for a in range(2):
                c = centers[i, p, a]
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
        for li in range(n_res):
            resolution = resolutions[li]
            edges[li, p, 0] = 0
            c = 0
            for b in range(1, n_bands):
                while rows[c + 1] * n_bands < b * n:
                    c += 1
                edges[li, p, b] = max(
                    edges[li, p, b - 1], min(resolution, (c * resolution) >> bits)
                )
            edges[li, p, n_bands] = resolution
    return orders, edges


@njit(parallel=True, cache=True)
def tap_centers(uv):
    """The mean sample position of each item on each plane: [N, 3, 2] float64 from uv
    [N, 3, K, 2]."""
    n = uv.shape[0]
    n_k = uv.shape[2]
    out = np.empty((n, 3, 2), dtype=np.float64)
    for i in prange(n):
        for p in range(3):
            for a in range(2):
                c = 0.0
                for k in range(n_k):
                    c += uv[i, p, k, a]
                out[i, p, a] = c / n_k
    return out


def plane_orders(uv: np.ndarray, bits: int, resolution: int, n_bands: int):
    """:func:`center_orders` of the items' mean sample positions at one resolution:
    (orders [3, N], edges [3, n_bands + 1])."""
    orders, edges = center_orders(
        tap_centers(uv), bits, np.array([resolution], dtype=np.int64), n_bands
    )
    return orders, edges[0]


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


# --- kernel frames: the sample positions as (center, 2x2 axes) per item and plane ------------
#
# ``frames [N, 3, 6]`` holds per item and plane (cu, cv, a00, a01, a10, a11): the kernel grid
# is uv_k = (cu, cv) + A @ offsets[k] with A = [[a00, a01], [a10, a11]]. The kernels expand
# the K positions themselves, so the [N, 3, K, 2] position tensor (and its autograd) never
# exists; the expansion is the same arithmetic as the torch path's
# ``center + einsum("nij,kj->nki", A, offsets)``, so positions (and features) agree bitwise.


@njit
def _tap(frames, i, p, o0, o1):
    """Position of one kernel tap. Not fast-math and not inlined at the numba level, so its
    instructions keep strict IEEE semantics (no reassociation) inside the fast-math callers:
    the rounding then matches the torch path's."""
    u = frames[i, p, 0] + (frames[i, p, 2] * o0 + frames[i, p, 3] * o1)
    v = frames[i, p, 1] + (frames[i, p, 4] * o0 + frames[i, p, 5] * o1)
    return u, v


def frame_orders(frames: np.ndarray, bits: int, resolutions: np.ndarray, n_bands: int):
    """:func:`center_orders` of the kernel centers (``frames[:, :, :2]``): the levels of a
    feature field share the positions, so they share the order too."""
    centers = np.ascontiguousarray(frames[:, :, :2], dtype=np.float64)
    return center_orders(centers, bits, np.asarray(resolutions, dtype=np.int64), n_bands)


@njit(parallel=True, fastmath=_FM, cache=True)
def frames_forward(planes, frames, offsets, weights, order, consts, out):
    """out[n] = sum_p sum_k weights[k] bilinear(planes[p], uv_k(frames[n, p]))  ([N, D]);
    the same loop as :func:`sample_forward` with the positions expanded from the frames."""
    n_items = frames.shape[0]
    n_k = offsets.shape[0]
    n_d = planes.shape[3]
    one = consts[C_ONE]
    out[:] = consts[C_ZERO]
    for p in range(3):
        for s in prange(n_items):
            i = order[p, s]
            for k in range(n_k):
                u, v = _tap(frames, i, p, offsets[k, 0], offsets[k, 1])
                x0, fx, _ = _axis(u, consts)
                y0, fy, _ = _axis(v, consts)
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
def frames_backward_frames(planes, frames, offsets, weights, order, consts, grad_out, dframes):
    """dL/dg [N, D] -> dL/dframes [N, 3, 6] (per item, parallel over items, race-free):
    d center = sum_k duv_k, d A[r, c] = sum_k duv_k[r] offsets[k, c]."""
    n_items = frames.shape[0]
    n_k = offsets.shape[0]
    n_d = planes.shape[3]
    one = consts[C_ONE]
    zero = consts[C_ZERO]
    for p in range(3):
        for s in prange(n_items):
            i = order[p, s]
            acc0 = zero
            acc1 = zero
            acc2 = zero
            acc3 = zero
            acc4 = zero
            acc5 = zero
            for k in range(n_k):
                o0 = offsets[k, 0]
                o1 = offsets[k, 1]
                u, v = _tap(frames, i, p, o0, o1)
                x0, fx, dx = _axis(u, consts)
                y0, fy, dy = _axis(v, consts)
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
                du = weights[k] * sx * dx
                dv = weights[k] * sy * dy
                acc0 += du
                acc1 += dv
                acc2 += du * o0
                acc3 += du * o1
                acc4 += dv * o0
                acc5 += dv * o1
            dframes[i, p, 0] = acc0
            dframes[i, p, 1] = acc1
            dframes[i, p, 2] = acc2
            dframes[i, p, 3] = acc3
            dframes[i, p, 4] = acc4
            dframes[i, p, 5] = acc5


@njit(parallel=True, fastmath=_FM, cache=True)
def frames_backward_planes(frames, offsets, weights, order, consts, grad_out, edges, grad_planes):
    """dL/dg [N, D] -> ADDS dL/dplanes into ``grad_planes`` [3, R, R, D] (which the caller
    zeroed, at least where the taps land); row-band tasks as :func:`sample_backward_planes`."""
    n_items = frames.shape[0]
    n_k = offsets.shape[0]
    n_bands = edges.shape[1] - 1
    one = consts[C_ONE]
    for t in prange(3 * n_bands):
        p = t // n_bands
        r_lo = edges[p, t % n_bands]
        r_hi = edges[p, t % n_bands + 1]
        for s in range(n_items):
            i = order[p, s]
            go = grad_out[i]
            for k in range(n_k):
                u, v = _tap(frames, i, p, offsets[k, 0], offsets[k, 1])
                y0, fy, _ = _axis(v, consts)
                top = r_lo <= y0 < r_hi
                bottom = r_lo <= y0 + 1 < r_hi
                if not (top or bottom):
                    continue
                x0, fx, _ = _axis(u, consts)
                w = weights[k]
                gx = w * (one - fx)
                fx = w * fx
                if top:
                    row = grad_planes[p, y0]
                    _axpy(row[x0], gx * (one - fy), go)
                    _axpy(row[x0 + 1], fx * (one - fy), go)
                if bottom:
                    row = grad_planes[p, y0 + 1]
                    _axpy(row[x0], gx * fy, go)
                    _axpy(row[x0 + 1], fx * fy, go)


@njit(parallel=True, fastmath=_FM, cache=True)
def frames_touch(frames, offsets, consts, mark):
    """mark[p, y, x] = 1 for every texel a bilinear tap of the frames reads ([3, R, R] uint8;
    one task per plane, so no two threads write the same plane). The same arithmetic and
    flags as the sampling kernels, in the same dtype, so it marks the texels they read."""
    n_items = frames.shape[0]
    n_k = offsets.shape[0]
    for p in prange(3):
        for i in range(n_items):
            for k in range(n_k):
                u, v = _tap(frames, i, p, offsets[k, 0], offsets[k, 1])
                x0, _, _ = _axis(u, consts)
                y0, _, _ = _axis(v, consts)
                mark[p, y0, x0] = 1
                mark[p, y0, x0 + 1] = 1
                mark[p, y0 + 1, x0] = 1
                mark[p, y0 + 1, x0 + 1] = 1


@njit(parallel=True, cache=True)
def dilate_marks(mark, out):
    """out = mark or any of its 4 neighbours (per plane, [3, R, R] uint8)."""
    n_r = mark.shape[1]
    n_c = mark.shape[2]
    for t in prange(3 * n_r):
        p = t // n_r
        r = t % n_r
        for c in range(n_c):
            hit = mark[p, r, c]
            if not hit and r > 0:
                hit = mark[p, r - 1, c]
            if not hit and r + 1 < n_r:
                hit = mark[p, r + 1, c]
            if not hit and c > 0:
                hit = mark[p, r, c - 1]
            if not hit and c + 1 < n_c:
                hit = mark[p, r, c + 1]
            out[p, r, c] = 1 if hit else 0


@njit(parallel=True, fastmath=_FM, cache=True)
def tv_forward_subset(planes, member, texels):
    """The sums of :func:`tv_forward` restricted to the neighbour pairs with at least one end
    in the subset (``member`` [3, R, R] uint8, ``texels`` its flat indices): (rows, cols) in
    float64, each pair counted once."""
    n_r = planes.shape[1]
    n_c = planes.shape[2]
    n_d = planes.shape[3]
    n = texels.shape[0]
    part_r = np.zeros(n)
    part_c = np.zeros(n)
    for s in prange(n):
        t = texels[s]
        p = t // (n_r * n_c)
        r = (t // n_c) % n_r
        c = t % n_c
        acc_r = 0.0
        acc_c = 0.0
        up = r > 0 and member[p, r - 1, c] == 0  # else the texel above counts the pair
        left = c > 0 and member[p, r, c - 1] == 0
        for d in range(n_d):
            v = planes[p, r, c, d]
            if r + 1 < n_r:
                e = planes[p, r + 1, c, d] - v
                acc_r += e * e
            if up:
                e = v - planes[p, r - 1, c, d]
                acc_r += e * e
            if c + 1 < n_c:
                e = planes[p, r, c + 1, d] - v
                acc_c += e * e
            if left:
                e = v - planes[p, r, c - 1, d]
                acc_c += e * e
        part_r[s] = acc_r
        part_c[s] = acc_c
    return part_r.sum(), part_c.sum()


@njit(parallel=True, fastmath=_FM, cache=True)
def tv_backward_subset(planes, texels, scales, grad):
    """ADDS to ``grad`` [3, R, R, D], at the given flat texels only, the full gradient of
    :func:`tv_backward` there (each texel from its own neighbours: race-free)."""
    n_r = planes.shape[1]
    n_c = planes.shape[2]
    n_d = planes.shape[3]
    s_r = scales[0] + scales[0]
    s_c = scales[1] + scales[1]
    for s in prange(texels.shape[0]):
        t = texels[s]
        p = t // (n_r * n_c)
        r = (t // n_c) % n_r
        c = t % n_c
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
            grad[p, r, c, d] += g


# --- Adam on a subset of texels, with the skipped steps caught up -----------------------------
#
# A texel not in a step's subset had a zero gradient at that step. Adam's step with g = 0 is
# m <- b1 m, v <- b2 v, p <- p - lr / (1 - b1^s) * m / (sqrt(v) / sqrt(1 - b2^s) + eps): it
# still moves p. The bias corrections (and eps) make the sum of those moves no closed form,
# so the skipped steps are replayed per element when the texel is next needed, in the dense
# optimiser's float32 arithmetic. The replay stops once a step no longer changes p in
# float32 (the moves shrink like (b1 / sqrt(b2))^j, so every later one rounds away as well,
# as in the dense optimiser); m and v then take their remaining decay in one power.
ADAM_MAX_REPLAY = 4000  # a bound on the replay; reached only by p == 0 exactly


@njit(inline="always")
def _replay(p, m, v, first, last, lr, b1d, b2d, eps):
    """Zero-gradient Adam steps first..last (1-based step numbers) on one float32 element;
    betas as float64 (the bias corrections use them so, as torch does)."""
    b1 = np.float32(b1d)
    b2 = np.float32(b2d)
    step = first
    while step <= last and step - first < ADAM_MAX_REPLAY:
        m = m * b1
        v = v * b2
        size = np.float32(lr / (1.0 - b1d ** float(step)))
        bc2 = np.float32(np.sqrt(1.0 - b2d ** float(step)))
        q = p - size * (m / (np.sqrt(v) / bc2 + eps))
        step += 1
        if q == p:
            break
        p = q
    if step <= last:  # the rest of the decay, in one power each (float64, then rounded)
        rest = float(last - step + 1)
        m = np.float32(m * b1d**rest)
        v = np.float32(v * b2d**rest)
    return p, m, v


@njit(parallel=True, cache=True)
def adam_catch_up(param, exp_avg, exp_avg_sq, last, texels, target, hyper):
    """Bring the given flat texels up to step ``target``: replay their zero-gradient steps
    last[t] + 1 .. target. ``param`` / ``exp_avg`` / ``exp_avg_sq`` [T, D] float32 (T texels),
    ``last`` [T] int64, ``hyper`` = (lr, beta1, beta2, eps) float64."""
    lr, b1d, b2d = hyper[0], hyper[1], hyper[2]
    eps = np.float32(hyper[3])
    n_d = param.shape[1]
    for s in prange(texels.shape[0]):
        t = texels[s]
        first = last[t] + 1
        if first > target:
            continue
        for d in range(n_d):
            p, m, v = _replay(
                param[t, d], exp_avg[t, d], exp_avg_sq[t, d], first, target, lr, b1d, b2d, eps
            )
            param[t, d] = p
            exp_avg[t, d] = m
            exp_avg_sq[t, d] = v
        last[t] = target


@njit(parallel=True, cache=True)
def adam_step_subset(param, exp_avg, exp_avg_sq, grad, last, texels, step, hyper):
    """Adam step ``step`` on the given flat texels with their gradients ``grad`` [T, D]
    (zeroed after use, so the buffer is clean for the next step); skipped steps first."""
    lr, b1d, b2d = hyper[0], hyper[1], hyper[2]
    b1 = np.float32(b1d)
    b2 = np.float32(b2d)
    c1 = np.float32(1.0 - b1d)  # as torch: 1 - beta in float64, then rounded
    c2 = np.float32(1.0 - b2d)
    eps = np.float32(hyper[3])
    zero = np.float32(0.0)
    size = np.float32(lr / (1.0 - hyper[1] ** float(step)))
    bc2 = np.float32(np.sqrt(1.0 - hyper[2] ** float(step)))
    n_d = param.shape[1]
    for s in prange(texels.shape[0]):
        t = texels[s]
        first = last[t] + 1
        for d in range(n_d):
            p, m, v = param[t, d], exp_avg[t, d], exp_avg_sq[t, d]
            if first < step:
                p, m, v = _replay(p, m, v, first, step - 1, lr, b1d, b2d, eps)
            g = grad[t, d]
            grad[t, d] = zero
            m = b1 * m + c1 * g
            v = b2 * v + c2 * g * g
            param[t, d] = p - size * (m / (np.sqrt(v) / bc2 + eps))
            exp_avg[t, d] = m
            exp_avg_sq[t, d] = v
        last[t] = step
