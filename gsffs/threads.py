"""Thread counts of the parallel runtimes gsffs uses: torch (dense maths), numba (the
rasterizer and triplane kernels) and BLAS (the rasterizer kernels' per-tile matrix
products). torch and numba must be set together or one of them silently keeps using every
core; BLAS runs single-threaded inside the kernels, whose numba threads already fill them."""

from __future__ import annotations

import os
import time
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


def user_set_threads() -> bool:
    """Whether the environment fixes the thread counts (then gsffs does not adapt them)."""
    return any(os.environ.get(k) for k in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS"))


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _busy_ticks() -> tuple[int, int]:
    """(all cores' busy clock ticks, this process's), from /proc (Linux)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    with open("/proc/self/stat") as f:
        own = f.read().rsplit(")", 1)[1].split()
    return sum(fields[:8]) - idle, int(own[11]) + int(own[12])  # utime + stime


def free_cores(sample_s: float = 0.1) -> int:
    """Usable cores less those other processes keep busy, measured over ``sample_s`` (at
    least 1; all usable cores where /proc cannot be read)."""
    usable = usable_cores()
    try:
        busy0, own0 = _busy_ticks()
        t0 = time.perf_counter()
        time.sleep(sample_s)
        busy1, own1 = _busy_ticks()
        elapsed = time.perf_counter() - t0
    except (OSError, ValueError, IndexError):
        return usable
    ticks = os.sysconf("SC_CLK_TCK") * elapsed
    others = max(0.0, (busy1 - busy0) - (own1 - own0)) / ticks
    return max(1, min(usable, usable - int(others + 0.5)))


def adapt_threads(sample_s: float = 0.1) -> int:
    """Use as many threads as there are free cores (:func:`free_cores`) and return it.

    For jobs whose user set no thread count: a parallel region whose threads outnumber the
    free cores waits, at every barrier, for the thread that was descheduled. Called between
    units of work (training steps, queries), so the count follows the machine's load. torch's
    reductions may round differently at another thread count: set one for bit-reproducible
    runs.
    """
    n = free_cores(sample_s)
    if n != torch.get_num_threads():
        set_threads(n)
    return n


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
