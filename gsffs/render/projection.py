"""EWA projection of 3D Gaussians to the image plane, in plain differentiable torch.

Follows 3DGS / gsplat (``fully_fused_projection``): camera-frame transform, near/far culling,
covariance R S S^T R^T projected with the Jacobian of the perspective projection (the
projected x/z, y/z clamped a little beyond the field of view so that Gaussians far outside
the image do not get exploding Jacobians), a 0.3 px^2 low-pass dilation, the inverse 2D
covariance ("conic") and integer 3-sigma radii. Optional: Mip-Splatting's 3D smoothing
filter (docs/method.md §4) and the antialiased 2D filter (gsplat ``rasterize_mode="antialiased"``).

Culled Gaussians keep their slot ([N]-sized outputs) with radius 0; their other outputs are
finite but meaningless, and the rasterizer never reads them. Every division uses a safe
denominator, so that no NaN can reach the gradients of culled Gaussians through the masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from gsffs.geometry.so3 import quat_to_matrix

EPS2D = 0.3  # px^2 low-pass dilation (3DGS, gsplat's eps2d)
FOV_CLAMP = 1.3  # clamp x/z, y/z to 1.3x the field of view for the Jacobian (3DGS, gsplat)


@dataclass
class Projected:
    """Per-Gaussian projection results, all [N]-sized (culled ones have radius 0)."""

    means2d: torch.Tensor  # [N, 2] pixel coordinates (pixel centers at +0.5)
    conics: torch.Tensor  # [N, 3] inverse 2D covariance (a, b, c): [[a, b], [b, c]]
    depths: torch.Tensor  # [N] camera-frame z
    opacities: torch.Tensor  # [N] opacity after the optional 3D filter / antialiasing
    radii: torch.Tensor  # [N] int32 3-sigma radius in pixels, 0 where culled
    cov2d: torch.Tensor  # [N, 3] dilated 2D covariance (xx, xy, yy)


def apply_3d_filter(
    scales: torch.Tensor, opacities: torch.Tensor, filter_3d: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mip-Splatting 3D smoothing: s' = sqrt(s^2 + f^2), o' = o sqrt(prod s^2 / prod s'^2)."""
    s2 = scales * scales
    f2 = (filter_3d * filter_3d)[:, None]
    s2f = s2 + f2
    ratio = (s2 / s2f).prod(-1)
    return s2f.sqrt(), opacities * ratio.sqrt()


def project_gaussians(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmat: torch.Tensor,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 1e10,
    filter_3d: torch.Tensor | None = None,
    antialiased: bool = False,
    eps2d: float = EPS2D,
) -> Projected:
    """Project N Gaussians with a world-to-camera ``viewmat`` [4, 4] and pinhole intrinsics.

    Inputs are assumed valid (``gsffs.render.rasterize`` checks them). quats are (w, x, y, z)
    and normalised here; scales are linear. Differentiable in all tensor inputs.
    """
    if filter_3d is not None:
        scales, opacities = apply_3d_filter(scales, opacities, filter_3d)
    rot_w2c, t_w2c = viewmat[:3, :3], viewmat[:3, 3]
    p_cam = means @ rot_w2c.T + t_w2c
    x, y, z = p_cam.unbind(-1)
    in_depth = (z > near) & (z < far)
    # Safe depth: culled Gaussians (z <= near, possibly 0) get z = 1 in every division.
    zs = torch.where(in_depth, z, torch.ones_like(z))

    # Camera-frame covariance factor m = R_cw R_q S, so that cov_cam = m m^T. R_cw @ R_q as
    # one [3, 3] @ [3, 3N] product: a batched matmul of 3x3 blocks is several times slower.
    rq = quat_to_matrix(quats)  # [N, 3, 3]
    n = rq.shape[0]
    a = (rot_w2c @ rq.transpose(0, 1).reshape(3, 3 * n)).reshape(3, n, 3).transpose(0, 1)
    m = a * scales[:, None, :]  # [N, 3 (row), 3 (column)]

    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    # gsplat's limits: the real (possibly off-center) image extent plus 30% of the half FOV.
    lim_x_pos = (width - cx) / fx + (FOV_CLAMP - 1) * tan_fovx
    lim_x_neg = cx / fx + (FOV_CLAMP - 1) * tan_fovx
    lim_y_pos = (height - cy) / fy + (FOV_CLAMP - 1) * tan_fovy
    lim_y_neg = cy / fy + (FOV_CLAMP - 1) * tan_fovy
    xz, yz = x / zs, y / zs
    txz = xz.clamp(-lim_x_neg, lim_x_pos)
    tyz = yz.clamp(-lim_y_neg, lim_y_pos)
    # Jacobian J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]]; t = J m, cov2d = t t^T,
    # written out per row (elementwise ops on [N, 3]).
    inv_z = 1.0 / zs
    t0 = (fx * inv_z)[:, None] * (m[:, 0] - txz[:, None] * m[:, 2])
    t1 = (fy * inv_z)[:, None] * (m[:, 1] - tyz[:, None] * m[:, 2])
    cxx, cxy, cyy = (t0 * t0).sum(-1), (t0 * t1).sum(-1), (t1 * t1).sum(-1)
    det_raw = cxx * cyy - cxy * cxy
    cxx, cyy = cxx + eps2d, cyy + eps2d
    det = cxx * cyy - cxy * cxy
    valid = in_depth & (det > 0)
    det_s = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([cyy / det_s, -cxy / det_s, cxx / det_s], -1)

    if antialiased:
        # Mip-Splatting 2D filter: compensate the opacity for the energy the dilation adds.
        comp = (det_raw.clamp(min=0) / det_s).clamp(max=1.0)
        # sqrt has an infinite derivative at 0: only differentiate where comp > 0.
        comp_pos = comp > 0
        comp = torch.where(comp_pos, torch.where(comp_pos, comp, 1.0).sqrt(), 0.0)
        opacities = opacities * comp

    means2d = torch.stack([fx * xz + cx, fy * yz + cy], -1)

    # Radii: 3 sigma of the larger eigenvalue; integer, computed without gradient.
    with torch.no_grad():
        mid = 0.5 * (cxx + cyy)
        lam = mid + (mid * mid - det).clamp(min=0.01).sqrt()
        radii = torch.ceil(3.0 * lam.clamp(min=0).sqrt())
        mx, my = means2d[:, 0], means2d[:, 1]
        inside = (mx + radii > 0) & (mx - radii < width) & (my + radii > 0) & (my - radii < height)
        keep = valid & inside & (radii > 0) & torch.isfinite(radii)
        radii = torch.where(keep, radii, torch.zeros_like(radii)).to(torch.int32)

    cov2d = torch.stack([cxx, cxy, cyy], -1)
    return Projected(means2d, conics, z, opacities, radii, cov2d)
