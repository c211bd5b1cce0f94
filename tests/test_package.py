"""Package-wide settings a user gets by importing gsffs."""

from __future__ import annotations

import os
import subprocess
import sys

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
