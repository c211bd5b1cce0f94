"""Package-wide settings a user gets by importing gsffs."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

SNIPPET = """
import numba, numpy as np
{first}
from gsffs.model.triplane import SceneBox, TriplaneField
import torch
box = SceneBox(torch.zeros(3), torch.ones(3))
field = TriplaneField(box, 8, 4, generator=torch.Generator().manual_seed(0))
field(torch.rand(64, 3), (torch.full((64, 3), 0.1), torch.tensor([[1.0, 0, 0, 0]]).repeat(64, 1)))
print(numba.threading_layer())
"""


def _layer(first: str) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    out = subprocess.run(
        [sys.executable, "-c", SNIPPET.format(first=first)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    return out.stdout.strip().splitlines()[-1]


def test_numba_kernels_use_the_sleeping_workqueue_layer():
    """numba's default omp layer spins between kernels and starves torch on small CPUs (a
    joint training step went from ~2 s to ~25 s); gsffs selects workqueue, whether numba was
    imported before gsffs or not."""
    assert _layer("import gsffs") == "workqueue"
    assert _layer("pass") == "workqueue"  # numba imported first (line one), gsffs afterwards


def _spincount(code: str, **extra: str) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    out = subprocess.run(
        [sys.executable, "-c", f"import os\n{code}\nprint(os.environ.get('GOMP_SPINCOUNT'))"],
        capture_output=True,
        text=True,
        env={**env, **extra},
        check=True,
    )
    return out.stdout.strip().splitlines()[-1]


def test_torch_threads_spin_briefly_unless_the_user_chose():
    """torch's OpenMP threads spin long at every barrier, which stalls the job beside another
    busy process (benchmarks/results/contention.md); gsffs shortens the spin when it is
    imported before torch, and leaves a user's own setting alone."""
    assert _spincount("import gsffs, torch") == "3000"
    assert _spincount("import gsffs", GOMP_SPINCOUNT="50") == "50"
    assert _spincount("import gsffs", OMP_WAIT_POLICY="ACTIVE") == "None"
    assert _spincount("import torch, gsffs") == "None"  # too late: libgomp has read it


def test_free_cores_sees_a_busy_process_beside():
    """With one process spinning on a core beside it, the thread count adapted to the free
    cores is one less than the usable cores (a 2-core machine: one thread)."""
    import time

    from gsffs.threads import free_cores, usable_cores

    if usable_cores() < 2:
        pytest.skip("needs 2 usable cores")
    idle = free_cores(0.3)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        loaded = free_cores(0.5)
    finally:
        busy.kill()
        busy.wait()
    assert loaded <= usable_cores() - 1
    assert loaded < idle or idle < usable_cores()  # unless the machine was already loaded
