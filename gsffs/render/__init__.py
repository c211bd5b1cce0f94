"""Differentiable Gaussian rasterization on tensors (knows no model).

``rasterize`` is the one entry point; ``render_at_twist`` / ``PoseParameter`` render at a pose
refined by a left-multiplied se(3) twist.
"""

from gsffs.render.binning import bin_gaussians
from gsffs.render.projection import Projected, apply_3d_filter, project_gaussians
from gsffs.render.rasterize import (
    BACKENDS,
    PoseParameter,
    RenderOutput,
    rasterize,
    render_at_twist,
    twist_to_matrix,
)

__all__ = [
    "BACKENDS",
    "PoseParameter",
    "Projected",
    "RenderOutput",
    "apply_3d_filter",
    "bin_gaussians",
    "project_gaussians",
    "rasterize",
    "render_at_twist",
    "twist_to_matrix",
]
