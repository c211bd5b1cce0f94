"""Multi-view regularisation (paper sec. 3.2, "Multi-view consistency").

Render at a random pose near a training pose, find cycle-consistent pixel correspondences
between the two views with the two rendered depths, and swap a subset of the (F3D, F2D) pairs
of the NCE / PRO losses with cross-view ones.

Conventions: poses are world-to-camera [4, 4] (OpenCV axes, as COLMAP); depths are camera z
(what the rasterizer renders), 0 / NaN / inf where nothing was rendered; pixel positions are
(x, y) in the COLMAP convention, the center of the top-left pixel at (0.5, 0.5), so pixel
(col, row) has center (col + 0.5, row + 0.5) and ``pixels.long()`` gives (col, row).
"""

from __future__ import annotations

import math

import torch

from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.geometry.se3 import invert_transform, make_transform
from gsffs.geometry.so3 import so3_exp

# A point this close to (or behind) a camera's plane does not project.
_MIN_Z = 1e-6


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm().clamp(min=1e-12)


def random_nearby_pose(
    w2c: torch.Tensor,
    max_rot_deg: float,
    max_trans: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A random world-to-camera pose near ``w2c``: delta @ w2c, delta = [R t; 0 1].

    R: a rotation about a uniformly random axis by an angle uniform in [0, max_rot_deg];
    t: a uniformly random direction times a length uniform in [0, max_trans]. Left-multiplied,
    R turns the camera about its own center, and the center moves by exactly |t|, so both
    bounds hold for the relative pose (rotation angle, camera-center distance).
    """
    dtype = w2c.dtype if w2c.is_floating_point() else torch.float64
    axis = _unit(torch.randn(3, generator=generator, dtype=torch.float64))
    angle = math.radians(max_rot_deg) * torch.rand((), generator=generator, dtype=torch.float64)
    direction = _unit(torch.randn(3, generator=generator, dtype=torch.float64))
    length = max_trans * torch.rand((), generator=generator, dtype=torch.float64)
    delta = make_transform(so3_exp(axis * angle), direction * length)
    return (delta @ w2c.to(torch.float64)).to(dtype)


def sample_pixels(
    height: int,
    width: int,
    n: int,
    generator: torch.Generator | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """n distinct random pixel centers [n, 2] (x, y) as float32, from ``mask`` [H, W] (True =
    allowed) when given. Returns fewer than n (all allowed pixels, shuffled) if fewer exist."""
    if mask is not None:
        if tuple(mask.shape) != (height, width):
            raise InputError(f"mask shape {list(mask.shape)} is not [{height}, {width}]")
        candidates = mask.reshape(-1).nonzero()[:, 0]
    else:
        candidates = torch.arange(height * width)
    order = torch.randperm(candidates.numel(), generator=generator)[:n]
    flat = candidates[order]
    rows, cols = flat // width, flat % width
    return torch.stack([cols, rows], -1).to(torch.float32) + 0.5


def _intrinsics(cam: PinholeCamera) -> tuple[float, float, float, float]:
    return float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy)


def _lookup_depth(depth: torch.Tensor, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth at [M, 2] continuous pixel positions -> (z [M], valid [M]).

    Bilinear interpolation of *inverse* depth: on a plane 1/z is an affine function of the
    pixel position, so the lookup is exact wherever the four taps see one plane; nearest would
    be off by half a pixel's depth gradient. A position is valid when it lies in the image and
    all four taps hold a finite positive depth, so a cell straddling an unrendered pixel is
    rejected; a cell straddling a depth edge mixes depths, and the cycle check rejects it.
    """
    h, w = depth.shape
    x, y = pixels[:, 0], pixels[:, 1]
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    # Tap positions in index space (pixel center at index + 0.5), clamped at the border so
    # the half pixel between the outermost centers and the image edge extrapolates flat.
    xi, yi = (x - 0.5).clamp(0, w - 1), (y - 0.5).clamp(0, h - 1)
    x0 = xi.floor().clamp(max=max(w - 2, 0)).long()
    y0 = yi.floor().clamp(max=max(h - 2, 0)).long()
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    fx, fy = xi - x0, yi - y0
    d = depth.to(pixels.dtype)
    taps = torch.stack([d[y0, x0], d[y0, x1], d[y1, x0], d[y1, x1]], -1)
    ok = inside & (torch.isfinite(taps) & (taps > 0)).all(-1)
    inv = torch.where(ok[:, None], 1.0 / torch.where(taps > 0, taps, 1.0), 0.0)
    weights = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    inv_z = (weights * inv).sum(-1)
    ok = ok & (inv_z > 0)
    return torch.where(ok, 1.0 / torch.where(ok, inv_z, 1.0), 0.0), ok


def _backproject(pixels: torch.Tensor, z: torch.Tensor, cam: PinholeCamera) -> torch.Tensor:
    fx, fy, cx, cy = _intrinsics(cam)
    x = (pixels[:, 0] - cx) / fx * z
    y = (pixels[:, 1] - cy) / fy * z
    return torch.stack([x, y, z], -1)


def _project(points: torch.Tensor, cam: PinholeCamera) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame [M, 3] -> (pixels [M, 2], in front [M])."""
    fx, fy, cx, cy = _intrinsics(cam)
    z = points[:, 2]
    front = z > _MIN_Z
    zs = torch.where(front, z, torch.ones_like(z))
    uv = torch.stack([fx * points[:, 0] / zs + cx, fy * points[:, 1] / zs + cy], -1)
    return uv, front


def _transform(t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    return points @ t[:3, :3].T + t[:3, 3]


def cycle_correspondences(
    depth_a: torch.Tensor,
    cam_a: PinholeCamera,
    w2c_a: torch.Tensor,
    depth_b: torch.Tensor,
    cam_b: PinholeCamera,
    w2c_b: torch.Tensor,
    pixels_a: torch.Tensor,
    threshold_px: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cycle-consistent correspondences u (in A) -> v (in B) (paper sec. 3.2).

    u is back-projected with depth A, moved to B, projected to v (rejected if behind B or
    outside it); v is back-projected with depth B, moved back to A and projected to u';
    (u, v) is kept if |u - u'| < threshold_px (paper: 2 px fine level, 4 px coarse level).
    Depth lookups: bilinear in inverse depth, all four taps valid (see ``_lookup_depth``).
    Computed in float64; no gradient (correspondences are data for the losses).

    Returns (pixels_a[valid] [M', 2], pixels_b [M', 2], valid [M] bool); pixels in the dtype
    of ``pixels_a``.
    """
    if pixels_a.dim() != 2 or pixels_a.shape[1] != 2:
        raise InputError(f"pixels_a must be [M, 2] (x, y), got {list(pixels_a.shape)}")
    for name, depth, cam in (("depth_a", depth_a, cam_a), ("depth_b", depth_b, cam_b)):
        if tuple(depth.shape) != (cam.height, cam.width):
            raise InputError(
                f"{name} is {list(depth.shape)}, its camera is {cam.height}x{cam.width}"
            )
    with torch.no_grad():
        f64 = torch.float64
        u = pixels_a.to(f64)
        w2c_a, w2c_b = w2c_a.to(f64), w2c_b.to(f64)
        a_to_b = w2c_b @ invert_transform(w2c_a)
        b_to_a = w2c_a @ invert_transform(w2c_b)

        z_a, valid = _lookup_depth(depth_a, u)
        v, front_b = _project(_transform(a_to_b, _backproject(u, z_a, cam_a)), cam_b)
        inside_b = (v[:, 0] >= 0) & (v[:, 0] < cam_b.width)
        inside_b &= (v[:, 1] >= 0) & (v[:, 1] < cam_b.height)
        valid &= front_b & inside_b

        z_b, ok_b = _lookup_depth(depth_b, v)
        u_back, front_a = _project(_transform(b_to_a, _backproject(v, z_b, cam_b)), cam_a)
        valid &= ok_b & front_a & ((u_back - u).norm(dim=-1) < threshold_px)
        return pixels_a[valid], v[valid].to(pixels_a.dtype), valid


def swap_pairs(
    f3d_a: torch.Tensor,
    f2d_a: torch.Tensor,
    f3d_b_at_v: torch.Tensor,
    f2d_b_at_v: torch.Tensor,
    fraction: float,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace round(fraction * N) of the N correspondence pairs (F3D_u, F2D_u) by a cross-view
    pair: (F3D^_v, F2D_u) or (F3D_u, F2D^_v), which one by a fair coin per pair.

    Rows are any per-pixel vectors [N, C]: concatenate features and rendered label scores
    (e.g. [F3D | S3D] and [F2D | logits2D]) to swap labels together with features, as
    algorithm 1 does. Differentiable with respect to all four inputs (torch.where).
    """
    n = f3d_a.shape[0]
    shapes = {tuple(t.shape) for t in (f3d_a, f2d_a, f3d_b_at_v, f2d_b_at_v)}
    if len(shapes) != 1 and not (
        f3d_a.shape == f3d_b_at_v.shape and f2d_a.shape == f2d_b_at_v.shape
    ):
        raise InputError(f"swap_pairs needs matching shapes, got {sorted(shapes)}")
    if not 0.0 <= fraction <= 1.0:
        raise InputError(f"fraction must be in [0, 1], got {fraction}")
    k = int(round(fraction * n))
    chosen = torch.zeros(n, dtype=torch.bool)
    chosen[torch.randperm(n, generator=generator)[:k]] = True
    coin = torch.rand(n, generator=generator) < 0.5
    swap_3d = (chosen & coin).to(f3d_a.device)[:, None]
    swap_2d = (chosen & ~coin).to(f2d_a.device)[:, None]
    return torch.where(swap_3d, f3d_b_at_v, f3d_a), torch.where(swap_2d, f2d_b_at_v, f2d_a)
