"""The privacy objective against a direct computation of its formula on a small render."""

from __future__ import annotations

import math

import torch

from gsffs.geometry.camera import PinholeCamera
from gsffs.localize.objectives import label_objective
from gsffs.render import rasterize


def _two_label_scene():
    """Two overlapping Gaussians with labels 0 and 1 in front of a 16x12 camera."""
    means = torch.tensor([[-0.3, 0.0, 2.0], [0.3, 0.05, 2.2]])
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2)
    scales = torch.full((2, 3), 0.4)
    opacities = torch.tensor([0.9, 0.8])
    one_hot = torch.eye(3)[[0, 1]]  # K = 3, label 2 never rendered
    camera = PinholeCamera(12.0, 12.0, 8.0, 6.0, 16, 12)
    return (means, quats, scales, opacities), one_hot, camera


def test_label_objective_is_the_smoothed_cross_entropy():
    geometry, one_hot, camera = _two_label_scene()
    w2c = torch.eye(4)
    labels2d = torch.zeros(12, 16, dtype=torch.int64)
    labels2d[:, 8:] = 1
    labels2d[6, 6] = 2  # a label the render cannot show: bounded by the smoothing
    out = rasterize(*geometry, one_hot, w2c, camera)
    valid = out.alpha > 0.5
    s3d = out.render / out.render.sum(-1, keepdim=True)
    p = s3d.gather(-1, labels2d[..., None])[..., 0]
    for eps in (0.0, 0.5):
        got = label_objective(geometry, one_hot, labels2d, camera, smoothing=eps)(w2c)
        mixed = ((1 - eps) * p + eps / 3).clamp(min=1e-6)
        assert torch.allclose(got, -mixed.log()[valid].mean(), atol=1e-5), eps
    # a pixel with a label the render does not show costs at most log(K / eps)
    assert bool(valid[6, 6]) and valid.sum() > 20
    worst = -math.log(0.5 / 3)
    one = torch.zeros_like(labels2d)
    one[:] = 2
    got = label_objective(geometry, one_hot, one, camera, smoothing=0.5)(w2c)
    assert abs(float(got) - worst) < 1e-5
