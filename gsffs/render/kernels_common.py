"""Numba scaffolding shared by the EWA and GoF tile kernels (``kernels_ewa``, ``kernels_gof``).

Both modes run the same tile layout (docs/method.md §5): ``prange`` over tiles of
``tile_size`` pixels, row-major; the tile's front-to-back list outer, its pixels inner. This
module holds what the two share:

* :func:`tile_box`: the pixel rectangle of a tile;
* :func:`composite`: one front-to-back compositing step of a pixel (transmittance update and
  the termination test, which forward and backward must agree on bit for bit), and
  :func:`latest`, the select-free update of a pixel's list positions;
* :func:`row_span`: the rows of a tile a list entry can reach (the pixel loop's bounds);
* the channel stage: a pixel blends a Gaussian's whole channel vector with one weight, so
  per tile the channels are matrix products (``np.dot``, BLAS) of the entries' weights over
  the tile's pixels and the entries' channel rows (:func:`gather_rows`,
  :func:`add_blended_channels`, :func:`write_channel_grads`), block by block of
  ``BLOCK`` entries;
* :func:`fexp`: exp for the kernels, a float32 polynomial (numba has no SVML here, so
  ``math.exp`` does not vectorise) and ``math.exp`` in float64 (used by gradcheck);
* the per-entry gradients: a backward kernel writes, per intersection entry (each entry
  belongs to exactly one tile, so parallel tiles never race), its Gaussian's gradient summed
  over the tile's pixels into one row of an [M, n_cols] array, flagged as written; the rows
  come from a reused per-thread workspace (:func:`entry_buffers`) and are summed per Gaussian
  id in a fixed order (:func:`group_entries_by_id`, :func:`reduce_entries`,
  :func:`sum_entries`), so results do not depend on the thread count;
* :func:`as_numpy`: the host glue's tensor -> contiguous numpy array.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit, prange, types
from numba.extending import overload
from torch import Tensor


def as_numpy(x: Tensor) -> np.ndarray:
    """A contiguous numpy view (or copy) of a CPU tensor, outside autograd."""
    return x.detach().contiguous().numpy()


@njit(inline="always")
def tile_box(t, tiles_x, tile_size, width, height):
    """Tile ``t`` (row-major) -> its first pixel (x0, y0) and its size (tw, th), clipped to
    the image."""
    ty = t // tiles_x
    tx = t - ty * tiles_x
    x0 = tx * tile_size
    y0 = ty * tile_size
    return x0, y0, min(x0 + tile_size, width) - x0, min(y0 + tile_size, height) - y0


@njit(inline="always")
def composite(t_before, alpha, active, t_min, zero, one):
    """A pixel still ``active`` (> 0) meets an entry of opacity ``alpha``: returns the
    transmittance behind it, whether the entry is blended, and whether the pixel terminates
    here instead (the entry whose blending would take T to ``t_min`` or below is not blended;
    the CUDA reference's rule)."""
    t_after = t_before * (one - alpha)
    ok = (active > zero) & (alpha > zero)
    return t_after, ok & (t_after > t_min), ok & (t_after <= t_min)


@njit(inline="always")
def latest(pos, jj, cond):
    """``jj`` where ``cond`` else ``pos``, for list positions that only grow (jj > pos).

    The kernels update per-pixel state with arithmetic like this, never as
    ``x[p] = v if c else x[p]``: LLVM turns that form into masked stores, which are slow on
    AMD's Zen cores (the EWA forward's pixel loop ran 1.6x slower with them on a Zen 2).
    """
    return max(pos, jj * np.int32(cond))


@njit(inline="always")
def gather_rows(table, ids, n):
    """table[ids[:n]] as a fresh contiguous [max(n, 1), C] array (rows n.. unset)."""
    rows = np.empty((max(n, 1), table.shape[1]), table.dtype)
    for e in range(n):
        rows[e] = table[ids[e]]
    return rows


@njit(inline="always")
def row_span(rows, gid, y0, th):
    """The rows [r0, r1) of a tile (top row ``y0``, ``th`` rows) where Gaussian ``gid`` can
    reach the alpha cut, as unsigned ints; r1 <= r0 when none.

    ``rows`` [N, 2] (first, last) image rows, a conservative float bound (see
    ``kernels_ewa.row_extents``, ``gof.rasterize_gof``). Pixels off the span have alpha 0:
    the kernels skip them, which changes no output. In the tile's row-major pixels the span
    is one contiguous range, so the pixel loop keeps its one vectorised form, only its bounds
    change. (Its index must be unsigned: numba wraps negative indices around, and that
    select in every address stops LLVM vectorising the loop.)
    """
    lo = max(np.float64(rows[gid, 0]) - y0, 0.0)
    hi = min(np.float64(rows[gid, 1]) - y0, th - 1.0)
    if not hi >= lo:  # also catches NaN
        return np.uint64(0), np.uint64(0)
    return np.uint64(math.ceil(lo)), np.uint64(math.floor(hi) + 1)


# Entries per block of the channel products: the weight and product buffers of a tile are
# [BLOCK, pixels], whatever the length of its list (a dense scene lists thousands of entries
# per tile; buffers that size cost more in page faults than the products save).
BLOCK = 64


@njit(inline="always")
def add_blended_channels(acc, weights, gids, n_used, colors):
    """acc [n_pix, C] += sum over the block's used entries e of weights[e, p] * colors[gids[e]]."""
    if n_used > 0:
        acc += np.dot(weights[:n_used].T, gather_rows(colors, gids, n_used)[:n_used])


@njit(inline="always")
def write_channel_grads(out_entry_grads, col0, weights, used, n_used, dout):
    """out_entry_grads[used[i], col0:] = weights[i] @ dout (dL/dcolour of each used entry)."""
    if n_used == 0:
        return
    dcols = np.dot(weights[:n_used], dout)
    for i in range(n_used):
        j = used[i]
        for k in range(dcols.shape[1]):
            out_entry_grads[j, col0 + k] = dcols[i, k]


def fexp(x):  # pragma: no cover - replaced by the overload inside jitted code
    return math.exp(x)


@overload(fexp, inline="always", fastmath=True)
def _fexp_overload(x):
    if isinstance(x, types.Float) and x.bitwidth == 32:

        def impl(x):
            # Cephes expf: exp(x) = 2^k exp(r), |r| <= ln2 / 2, degree-6 polynomial
            # (relative error ~1e-7). The input is clamped to [-30, 88]: exp(-30) ~ 1e-13
            # keeps opacity * exp(-sigma) far from denormals (which cost ~100 cycles each)
            # and still far below the 1/255 alpha cut for any opacity below 1e10.
            x = min(max(x, np.float32(-30.0)), np.float32(88.0))
            fk = np.floor(x * np.float32(1.44269504088896341) + np.float32(0.5))
            r = x - fk * np.float32(0.693359375) - fk * np.float32(-2.12194440e-4)
            z = r * r
            y = np.float32(1.9875691500e-4)
            y = y * r + np.float32(1.3981999507e-3)
            y = y * r + np.float32(8.3334519073e-3)
            y = y * r + np.float32(4.1665795894e-2)
            y = y * r + np.float32(1.6666665459e-1)
            y = y * r + np.float32(5.0000001201e-1)
            y = y * z + r + np.float32(1.0)
            bits = (np.int32(fk) + np.int32(127)) << np.int32(23)
            return y * np.int32(bits).view(np.float32)

        return impl

    def impl64(x):
        return math.exp(x)

    return impl64


@njit(cache=True)
def group_entries_by_id(flatten_ids, n_gaussians):
    """Counting sort of the entries by Gaussian id: (offsets [N + 1], entry order [M])."""
    offsets = np.zeros(n_gaussians + 1, np.int64)
    for j in range(flatten_ids.shape[0]):
        offsets[flatten_ids[j] + 1] += 1
    for g in range(n_gaussians):
        offsets[g + 1] += offsets[g]
    pos = offsets[:-1].copy()
    order = np.empty(flatten_ids.shape[0], np.int64)
    for j in range(flatten_ids.shape[0]):
        g = flatten_ids[j]
        order[pos[g]] = j
        pos[g] += 1
    return offsets, order


@njit(parallel=True, fastmath=True, cache=True)
def reduce_entries(entry_grads, written, offsets, order, out):
    """out[g] += sum of entry_grads over the written entries of Gaussian g (fixed order)."""
    n_cols = entry_grads.shape[1]
    for g in prange(out.shape[0]):
        for e in range(offsets[g], offsets[g + 1]):
            j = order[e]
            if written[j] == 0:
                continue
            for k in range(n_cols):
                out[g, k] += entry_grads[j, k]


# Per-thread scratch memory for the entry rows of the backward kernels (see entry_buffers).
_WORKSPACE = threading.local()
_WORKSPACE_GROWTH = 1.25


def entry_buffers(n_entries: int, n_cols: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Per intersection entry, a gradient row for a backward kernel and its written flag.

    The kernels fill (and flag) only the rows of entries that reach a pixel with a gradient,
    and :func:`sum_entries` reads only flagged rows, so the big array is not zeroed. Nor is
    it allocated per call: the rows are a view into a per-thread workspace that grows to the
    largest size asked for (x1.25) and is kept. A fresh array of this size (tens to hundreds
    of MiB) lies above the allocator's mmap threshold, so the OS would map and fault in its
    pages anew on every backward. Stale rows from an earlier call are never read (the flags
    are fresh zeros).
    """
    dtype = np.dtype(dtype)
    nbytes = n_entries * n_cols * dtype.itemsize
    buf = getattr(_WORKSPACE, "buffer", None)
    if buf is None or buf.nbytes < nbytes:
        buf = np.empty(int(nbytes * _WORKSPACE_GROWTH) + 64, np.uint8)
        _WORKSPACE.buffer = buf
    rows = buf[:nbytes].view(dtype).reshape(n_entries, n_cols)
    return rows, np.zeros(n_entries, np.uint8)


def sum_entries(
    entry_grads: np.ndarray, written: np.ndarray, flatten_ids: np.ndarray, out: np.ndarray
) -> None:
    """out[g] += the written entry rows of Gaussian g, in a fixed order (deterministic)."""
    offsets, order = group_entries_by_id(flatten_ids, out.shape[0])
    reduce_entries(entry_grads, written, offsets, order, out)
