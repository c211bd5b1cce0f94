"""GoF 3D filter: nearest seeing camera, visibility window, unseen Gaussians."""

from __future__ import annotations

import numpy as np
import torch

from gsffs.geometry.camera import PinholeCamera
from gsffs.model.filter3d import compute_3d_filter


def test_filter_uses_nearest_camera_that_sees_the_gaussian():
    cam = PinholeCamera(100.0, 100.0, 50.0, 50.0, 100, 100)
    near, far = np.eye(4), np.eye(4)
    near[2, 3], far[2, 3] = 1.0, 4.0  # the world origin at depth 2 and 5
    means = torch.tensor([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0], [100.0, 0.0, 1.0]])
    f = compute_3d_filter(means, [near, far], [cam, cam])
    scale = 0.2**0.5 / 100.0
    # Point 0 at depth 2 / 5; x = 1/2 * 100 + 50 = 100 px: inside the 115% window for both.
    assert torch.isclose(f[0], torch.tensor(2.0 * scale))
    assert torch.isclose(f[1], torch.tensor(1.0 * scale))
    # Point 2 projects far outside every image: it gets the largest filter of the seen ones.
    assert torch.isclose(f[2], torch.tensor(2.0 * scale))
