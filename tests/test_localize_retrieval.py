"""Retrieval: descriptors, nearest neighbours, hloc pairs files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsffs.errors import InputError
from gsffs.localize.retrieval import describe, gem_pool, read_pairs, thumbnail_descriptor, top_k


def test_thumbnail_retrieval_finds_the_shifted_image():
    rng = np.random.default_rng(0)
    base = [rng.random((48, 64, 3)).astype(np.float32) for _ in range(5)]
    db = describe(base, thumbnail_descriptor)
    query = np.roll(base[3], 1, axis=1) * 0.9 + 0.05  # slightly moved and dimmed
    idx = top_k(describe([query], thumbnail_descriptor), db, k=2)
    assert idx[0, 0] == 3
    assert np.allclose(np.linalg.norm(db, axis=1), 1.0)


def test_gem_pool_is_unit_norm_and_between_mean_and_max():
    f = torch.rand(4, 5, 6)
    g = gem_pool(f, p=3.0)
    assert torch.isclose(g.norm(), torch.tensor(1.0))
    raw = f.pow(3).mean(dim=(1, 2)).pow(1 / 3)
    assert torch.all(raw >= f.mean(dim=(1, 2))) and torch.all(raw <= f.amax(dim=(1, 2)))


def test_read_pairs_and_its_errors(tmp_path):
    p = tmp_path / "pairs.txt"
    p.write_text("# comment\nq1 d1\nq1 d2\nq2 d1\n")
    assert read_pairs(p, ["q1", "q2"], ["d1", "d2"]) == {"q1": ["d1", "d2"], "q2": ["d1"]}
    p.write_text("q1 d1\nq1 dX\n")
    with pytest.raises(InputError, match=r"pairs.txt, line 2: database image 'dX'"):
        read_pairs(p, ["q1"], ["d1"])
    p.write_text("qX d1\n")
    with pytest.raises(InputError, match="line 1: query image 'qX'"):
        read_pairs(p, ["q1"], ["d1"])
    p.write_text("q1 d1 extra\n")
    with pytest.raises(InputError, match="expected 'query db'"):
        read_pairs(p, ["q1"], ["d1"])
