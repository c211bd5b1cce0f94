"""Refinement objectives: functions of a world-to-camera pose that render and compare.

Each builder fixes what does not depend on the pose (the Gaussians, their channels, the
query's maps) and returns ``objective(w2c) -> loss``. Pixels count where the render is
opaque enough (alpha above ``min_alpha``) and, for the GoF mode, where the distortion is
below ``max_distortion``; ``mask`` (True = use) removes sky / user-masked pixels.
"""

from __future__ import annotations

import torch

from gsffs.geometry.camera import PinholeCamera
from gsffs.localize.refine import Objective
from gsffs.model.scene_file import SceneModel
from gsffs.render import rasterize


def _valid(out, min_alpha: float, mask: torch.Tensor | None) -> torch.Tensor:
    valid = out.alpha.detach() > min_alpha
    if mask is not None:
        valid &= mask
    return valid


def photometric_objective(
    model: SceneModel,
    image: torch.Tensor,
    camera: PinholeCamera,
    colors_from: torch.Tensor,
    min_alpha: float = 0.5,
    mask: torch.Tensor | None = None,
    n_threads: int | None = None,
) -> Objective:
    """The "Vanilla-GS" baseline: mean squared RGB difference to the query image [H, W, 3].

    Colours are evaluated once, from the SH seen at ``colors_from`` (the initial camera
    centre): the view dependence barely changes over a refinement.
    """
    g = model.gaussians
    with torch.no_grad():
        means, quats, scales, opac = (
            g.means.detach(),
            g.unit_quats.detach(),
            g.scales.detach(),
            g.opacities.detach(),
        )
        colors = g.colors(colors_from).detach()
    filt = None if model.filter_3d is None else model.filter_3d.detach()

    def objective(w2c: torch.Tensor) -> torch.Tensor:
        out = rasterize(
            means, quats, scales, opac, colors, w2c, camera, filter_3d=filt, n_threads=n_threads
        )
        valid = _valid(out, min_alpha, mask)
        if not valid.any():
            return out.render.sum() * float("nan")  # nothing rendered: report divergence
        return ((out.render - image) ** 2)[valid].mean()

    return objective
