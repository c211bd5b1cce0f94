"""Thread counts of the two parallel runtimes gsffs uses: torch (dense maths) and numba (the
rasterizer and triplane kernels). Both must be set together or one of them silently keeps
using every core."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba
import torch


def set_threads(n: int) -> None:
    """Use ``n`` threads in torch and numba (numba is capped at the size of its pool)."""
    n = max(1, int(n))
    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


@contextmanager
def numba_threads(n: int | None) -> Iterator[None]:
    """``numba.set_num_threads(n)`` for a block, restored after; ``None`` leaves it alone."""
    if n is None:
        yield
        return
    saved = numba.get_num_threads()
    numba.set_num_threads(min(max(1, int(n)), numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        numba.set_num_threads(saved)
