"""The Mip-Splatting 3D smoothing filter, computed as GoF does (docs/method.md §4).

For each Gaussian: z_min = the smallest depth over training cameras that see it (depth >
0.2, projection inside -15%..115% of the image), filter = z_min / f_max * sqrt(0.2), where
f_max is the largest focal length among the cameras. The renderer applies it
(gsffs.render.projection.apply_3d_filter).
Gaussians no camera sees get the largest filter of the visible ones (GoF does the same).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from gsffs.geometry.camera import PinholeCamera


@torch.no_grad()
def compute_3d_filter(
    means: torch.Tensor,
    w2cs: Sequence[np.ndarray] | torch.Tensor,
    cameras: Sequence[PinholeCamera],
    chunk: int = 16,
) -> torch.Tensor:
    """Per-Gaussian 3D filter size [N] (world units) from the training cameras."""
    means = means.detach().float()
    n = means.shape[0]
    w2c = torch.as_tensor(np.asarray(w2cs), dtype=torch.float32)
    z_min = torch.full((n,), float("inf"))
    f_max = max(max(c.fx, c.fy) for c in cameras)
    for start in range(0, len(cameras), chunk):
        rot = w2c[start : start + chunk, :3, :3]
        t = w2c[start : start + chunk, :3, 3]
        cam_pts = torch.einsum("cij,nj->cni", rot, means) + t[:, None]  # [C, N, 3]
        z = cam_pts[..., 2]
        safe_z = z.clamp(min=1e-6)
        for local, cam in enumerate(cameras[start : start + chunk]):
            x = cam_pts[local, :, 0] / safe_z[local] * cam.fx + cam.cx
            y = cam_pts[local, :, 1] / safe_z[local] * cam.fy + cam.cy
            inside = (
                (x >= -0.15 * cam.width)
                & (x <= 1.15 * cam.width)
                & (y >= -0.15 * cam.height)
                & (y <= 1.15 * cam.height)
                & (z[local] > 0.2)
            )
            z_min = torch.where(inside, torch.minimum(z_min, z[local]), z_min)
    seen = torch.isfinite(z_min)
    if seen.any():
        z_min[~seen] = z_min[seen].max()
    else:
        z_min[:] = 1.0
    return z_min / f_max * (0.2**0.5)
