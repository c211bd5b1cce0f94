"""Shared fixtures. Real-data tests read ../shared/data beside the repository.

Outside CI a missing data folder skips those tests with a clear reason; in CI (CI=true) it is
an error, so real-data tests can never silently stop running there.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# A fixed thread count (the default one) turns off gsffs's adaptation to the free cores
# (gsffs.threads.adapt_threads): tests that compare two runs bit for bit must not see the
# count change with the machine's load between them.
os.environ.setdefault("OMP_NUM_THREADS", str(len(os.sched_getaffinity(0))))

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("GSFFS_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def _data_dir(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        reason = f"real data folder {path} is absent (set GSFFS_SHARED_DATA to its parent's data/)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"CI=true but {reason}")
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def fox_dir() -> Path:
    return _data_dir("fox")


@pytest.fixture(scope="session")
def dino_dir() -> Path:
    return _data_dir("dino_sparse_ring")


@pytest.fixture(scope="session")
def stairs_dir() -> Path:
    return _data_dir("7scenes_stairs_sample")
