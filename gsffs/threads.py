"""Thread counts of the parallel runtimes gsffs uses: torch (dense maths), numba (the
rasterizer and triplane kernels) and BLAS (the rasterizer kernels' per-tile matrix
products). torch and numba must be set together or one of them silently keeps using every
core; BLAS runs single-threaded inside the kernels, whose numba threads already fill them."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba
import torch
from threadpoolctl import ThreadpoolController

_BLAS: list[ThreadpoolController] = []


def _blas() -> ThreadpoolController:
    """The BLAS libraries of this process, found once after loading the one numba's
    ``np.dot`` calls (scipy's)."""
    if not _BLAS:
        import scipy.linalg.cython_blas  # noqa: F401  (loads scipy's BLAS)

        _BLAS.append(ThreadpoolController())
    return _BLAS[0]


def set_threads(n: int) -> None:
    """Use ``n`` threads in torch and numba (numba is capped at the size of its pool)."""
    n = max(1, int(n))
    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


@contextmanager
def kernel_threads(n: int | None) -> Iterator[None]:
    """For a block of numba kernels: ``numba.set_num_threads(n)`` (``None`` leaves it alone)
    and BLAS held to one thread, both restored after.

    The rasterizer kernels call BLAS (``np.dot``) from each of numba's threads; BLAS's own
    threads on top of those oversubscribe the cores (2.1x slower backward measured on two
    cores with OpenBLAS's default of one thread per core).
    """
    with _blas().limit(limits=1, user_api="blas"):
        if n is None:
            yield
            return
        saved = numba.get_num_threads()
        numba.set_num_threads(min(max(1, int(n)), numba.config.NUMBA_NUM_THREADS))
        try:
            yield
        finally:
            numba.set_num_threads(saved)
