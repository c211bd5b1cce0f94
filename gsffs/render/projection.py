"""EWA projection of 3D Gaussians to the image plane: fused numba kernels, torch reference.

Follows 3DGS / gsplat (``fully_fused_projection``): camera-frame transform, near/far culling,
covariance R S S^T R^T projected with the Jacobian of the perspective projection (the
projected x/z, y/z clamped a little beyond the field of view so that Gaussians far outside
the image do not get exploding Jacobians), a 0.3 px^2 low-pass dilation, the inverse 2D
covariance ("conic") and integer 3-sigma radii. Optional: Mip-Splatting's 3D smoothing
filter (docs/method.md §4) and the antialiased 2D filter (gsplat ``rasterize_mode="antialiased"``).

:func:`project_gaussians_reference` is the plain differentiable torch version and defines the
semantics. :func:`project_gaussians` runs CPU float32 / float64 tensors through the numba
kernels of ``kernels_projection`` (forward and a hand-written backward behind a
``torch.autograd.Function``; the same values and the same gradients as autograd on the
reference, writing only the input gradients autograd asks for) and falls back to the
reference otherwise (CUDA, other dtypes, mixed dtypes). The 3D filter stays in torch in both.

Culled Gaussians keep their slot ([N]-sized outputs) with radius 0; their other outputs are
finite but meaningless, and the rasterizer never reads them. Every division uses a safe
denominator, so that no NaN can reach the gradients of culled Gaussians through the masks.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from gsffs.geometry.so3 import quat_to_matrix
from gsffs.render import kernels_projection as K
from gsffs.render.kernels_common import as_numpy
from gsffs.threads import kernel_threads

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


def project_gaussians_reference(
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
    """The plain torch projection (autograd); see :func:`project_gaussians`."""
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


class _ProjectGaussians(torch.autograd.Function):
    """The fused projection. ``opacities`` is None unless antialiased (otherwise the output
    opacities are the input's, and the caller passes them on without a backward)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, consts, n_threads):
        antialiased = opacities is not None
        n, dtype = means.shape[0], consts.dtype
        # [N, k] arrays go in and out flattened: constant strides let LLVM vectorise.
        arrays = [as_numpy(x).reshape(-1) for x in (means, quats, scales)]
        opac = as_numpy(opacities) if antialiased else np.zeros(1, dtype)
        view = as_numpy(viewmat)
        means2d = np.empty((n, 2), dtype)
        conics = np.empty((n, 3), dtype)
        depths = np.empty(n, dtype)
        opac_out = np.empty(n if antialiased else 1, dtype)
        radii = np.empty(n, np.int32)
        cov2d = np.empty((n, 3), dtype)
        with kernel_threads(n_threads):
            K.forward_kernel(
                *arrays, opac, view, consts, antialiased, means2d.reshape(-1),
                conics.reshape(-1), depths, opac_out, radii, cov2d.reshape(-1),
            )  # fmt: skip
        ctx.arrays = (*arrays, opac, view)
        ctx.n, ctx.consts, ctx.n_threads, ctx.antialiased = n, consts, n_threads, antialiased
        # The numpy views share the inputs' memory: saving the tensors lets autograd catch
        # an in-place edit of an input before backward.
        ctx.save_for_backward(means, quats, scales, opacities, viewmat)
        radii_t = torch.from_numpy(radii)
        ctx.mark_non_differentiable(radii_t)
        outs = [torch.from_numpy(x) for x in (means2d, conics, depths)]
        outs += [radii_t, torch.from_numpy(cov2d)]
        if antialiased:
            outs.append(torch.from_numpy(opac_out))
        return tuple(outs)

    @staticmethod
    @once_differentiable
    def backward(ctx, v_means2d, v_conics, v_depths, _v_radii, v_cov2d, v_opac=None):
        ctx.saved_tensors  # noqa: B018  (raises if an input was modified in place)
        means, quats, scales, opac, view = ctx.arrays
        consts, antialiased = ctx.consts, ctx.antialiased
        dtype, n = consts.dtype, ctx.n
        need = ctx.needs_input_grad
        need_gauss = need[0] or need[1] or need[2]
        need_opac, need_view = antialiased and need[3], need[4]
        # The kernel writes means, quats and scales gradients together (module docstring of
        # kernels_projection): fresh arrays for those asked for, scratch for the others.
        g_gauss = [
            np.empty(k * n, dtype) if flag else _scratch(j, k * n if need_gauss else 1, dtype)
            for j, (flag, k) in enumerate(((need[0], 3), (need[1], 4), (need[2], 3)))
        ]
        g_opac = np.empty(n if need_opac else 1, dtype)
        # The viewmat gradient per Gaussian, [N_VIEW, N], then summed over fixed chunks.
        n_rows = n if need_view else 1
        view_rows = _scratch(3, K.N_VIEW * n_rows, dtype).reshape(K.N_VIEW, n_rows)
        # Upstream gradients: autograd materialises the unused ones as zeros.
        ups = [as_numpy(v).reshape(-1) for v in (v_means2d, v_conics, v_depths, v_cov2d)]
        v_opac_np = as_numpy(v_opac) if antialiased else np.zeros(1, dtype)
        with kernel_threads(ctx.n_threads):
            K.backward_kernel(
                means, quats, scales, opac, view, consts, antialiased,
                ups[0], ups[1], ups[2], v_opac_np, ups[3],
                need_gauss, need_opac, need_view, *g_gauss, g_opac, *view_rows,
            )  # fmt: skip
            if need_view:
                partial = np.empty(((n + K.CHUNK - 1) // K.CHUNK, K.N_VIEW), dtype)
                K.view_chunk_sums(view_rows, consts[K.C_ZERO], partial)
        g_view = None
        if need_view:
            total = partial.sum(0)  # fixed chunks, fixed order: thread-count independent
            g_view = torch.zeros((4, 4), dtype=v_means2d.dtype)
            g_view[:3, :3] = torch.from_numpy(total[:9].reshape(3, 3))
            g_view[:3, 3] = torch.from_numpy(total[9:])
        grads = [
            torch.from_numpy(g.reshape(n, k)) if flag else None
            for g, flag, k in zip(g_gauss, need[:3], (3, 4, 3), strict=True)
        ]
        return (*grads, torch.from_numpy(g_opac) if need_opac else None, g_view, None, None)


# Reused scratch arrays of the backward (per thread, grown as needed): a fresh array of a few
# MiB is mapped and page-faulted anew by the OS on every call.
_SCRATCH = threading.local()


def _scratch(slot: int, size: int, dtype: np.dtype) -> np.ndarray:
    """A [size] array of ``dtype`` from scratch slot ``slot`` (contents undefined)."""
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    nbytes = size * np.dtype(dtype).itemsize
    buf = bufs.get(slot)
    if buf is None or buf.nbytes < nbytes:
        buf = bufs[slot] = np.empty(int(nbytes * 1.25) + 64, np.uint8)
    return buf[:nbytes].view(dtype)


def _fused_inputs(means, quats, scales, opacities, viewmat) -> bool:
    """Whether the kernels take these tensors: CPU, one float32/float64 dtype, the shapes."""
    dtype = means.dtype
    if dtype not in (torch.float32, torch.float64) or means.device.type != "cpu":
        return False
    tensors = (means, quats, scales, opacities, viewmat)
    if any(x.dtype != dtype or x.device != means.device for x in tensors):
        return False
    n = means.shape[0]
    shapes = ((n, 3), (n, 4), (n, 3), (n,), (4, 4))
    return all(tuple(x.shape) == s for x, s in zip(tensors, shapes, strict=True))


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmat: Tensor,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 1e10,
    filter_3d: Tensor | None = None,
    antialiased: bool = False,
    eps2d: float = EPS2D,
    n_threads: int | None = None,
) -> Projected:
    """Project N Gaussians with a world-to-camera ``viewmat`` [4, 4] and pinhole intrinsics.

    Inputs are assumed valid (``gsffs.render.rasterize`` checks them). quats are (w, x, y, z)
    and normalised here; scales are linear. Differentiable in all tensor inputs. CPU
    float32 / float64 inputs run the numba kernels (``n_threads``: numba threads for this
    call, forward and backward, ``None`` keeps the current count); anything else runs
    :func:`project_gaussians_reference`.
    """
    if filter_3d is not None:
        scales, opacities = apply_3d_filter(scales, opacities, filter_3d)
    if not _fused_inputs(means, quats, scales, opacities, viewmat):
        return project_gaussians_reference(
            means, quats, scales, opacities, viewmat, fx, fy, cx, cy, width, height,
            near=near, far=far, antialiased=antialiased, eps2d=eps2d,
        )  # fmt: skip
    consts = K.make_consts(
        np.float32 if means.dtype == torch.float32 else np.float64,
        float(fx), float(fy), float(cx), float(cy), int(width), int(height),
        float(near), float(far), float(eps2d), FOV_CLAMP,
    )  # fmt: skip
    outs = _ProjectGaussians.apply(
        means, quats, scales, opacities if antialiased else None, viewmat, consts, n_threads
    )
    means2d, conics, depths, radii, cov2d = outs[:5]
    return Projected(means2d, conics, depths, outs[5] if antialiased else opacities, radii, cov2d)
