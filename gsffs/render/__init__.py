"""Differentiable Gaussian rasterization on tensors (knows no model, nor pose optimisation).

``rasterize`` is the one entry point (tensors + a world-to-camera pose -> ``RenderOutput``).
Modules:

* ``rasterize``: the dispatcher (input checks, backend and mode switch);
* ``projection``: EWA projection of 3D Gaussians (numba kernels), the Mip-Splatting 3D filter;
* ``binning``: tile binning -> ``TileBins``;
* ``ewa`` / ``gof``: host glue of the two CPU modes (set-up + ``torch.autograd.Function``
  around the numba kernels ``kernels_ewa`` / ``kernels_gof``, which share
  ``kernels_common``);
* ``reference``: the pure-torch references of both modes (they define the semantics);
* ``gsplat_backend``: ``gsplat.rasterization`` on CUDA;
* ``output``: ``RenderOutput`` and ``GofMaps``.
"""

from gsffs.render.binning import TileBins, bin_gaussians
from gsffs.render.ewa import count_pairs
from gsffs.render.output import RenderOutput
from gsffs.render.projection import Projected, apply_3d_filter, project_gaussians
from gsffs.render.rasterize import BACKENDS, rasterize

__all__ = [
    "BACKENDS",
    "Projected",
    "RenderOutput",
    "TileBins",
    "apply_3d_filter",
    "bin_gaussians",
    "count_pairs",
    "project_gaussians",
    "rasterize",
]
