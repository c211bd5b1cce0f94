"""The search's view of a map: how far apart its mapping cameras look."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffs.geometry.so3 import so3_exp
from gsffs.localize.search import view_spacing_deg


def _ring(n: int, radius: float = 3.0) -> np.ndarray:
    """``n`` cameras on a horizontal ring, each looking at the origin (OpenCV axes)."""
    poses = []
    for k in range(n):
        yaw = 2 * math.pi * k / n
        rot = so3_exp(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64)).numpy()
        w2c = np.eye(4)
        w2c[:3, :3] = rot
        w2c[:3, 3] = [0.0, 0.0, radius]  # the origin lies `radius` ahead of every camera
        poses.append(w2c)
    return np.stack(poses)


@pytest.mark.parametrize("n", [12, 72])
def test_a_ring_of_views_is_spaced_by_its_step(n):
    assert view_spacing_deg(_ring(n)) == pytest.approx(360.0 / n, rel=1e-9)


def test_the_spacing_is_the_median_over_the_views_of_the_nearest_one():
    ring = _ring(12)  # 30 deg apart
    # three more views, turned 5, 10 and 15 deg from view 0: four of the 15 views are now
    # 5 deg from their nearest, eleven still 30 deg
    dense = np.concatenate([ring, ring[:1] @ _ring(72)[1:4]])
    assert view_spacing_deg(dense) == pytest.approx(30.0, rel=1e-9)
    assert view_spacing_deg(ring[:1]) == 0.0
