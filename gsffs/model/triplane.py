"""Triplane feature field with the scale-aware covariance-kernel encoding (paper 3.1, app. A.3).

Three planes H_xy, H_xz, H_yz, each [D, R, R], cover a normalised scene box [-1, 1]^3. Plane
layout (what ``grid_sample`` sees as (x=column, y=row)): H_xy = (x, y), H_xz = (x, z),
H_yz = (y, z), all in normalised box coordinates; lookups use ``align_corners=False`` so the R
texels tile [-1, 1] exactly, and ``padding_mode="border"`` so points outside the box read the
border texels (i.e. they are clamped onto the box).

Kernel encoding of a Gaussian (mean m, covariance S, both in box coordinates): on each plane
take the 2D center and the 2x2 block of S (orthographic projection), place a 5x5 grid at
{-2..2} sigma along the block's principal axes, weight each sample by exp(-0.5 (a^2 + b^2))
(= the Gaussian kernel at that grid point, since the grid is in units of sigma) normalised to
sum 1, and sum the three per-plane features (appendix A.3 says summed; section 3.1 says
averaged: that is the same up to a factor 3, which the learned planes absorb).

Backends: ``"numba"`` (CPU; default there) runs the lookups in the kernels of
``triplane_kernels`` through :class:`TriplaneSample` (race-free, no atomics; ~10-30x faster
than grid_sample on CPU, whose backward scatters with atomics); ``"torch"`` is the
``F.grid_sample`` reference (default on CUDA). Both compute the same function; the sample
positions and kernel weights are built by the same torch code, so gradients reach means,
covariances / scales / quaternions through autograd in both.

Parameter layout: ``planes`` has the logical shape [3, D, R, R] (what ``grid_sample`` and
checkpoints use) but is stored channels-last (``torch.channels_last``: physically
[3, R, R, D]), so ``planes.permute(0, 2, 3, 1)`` is the kernels' contiguous [3, R, R, D]
without a copy and a texel's D-vector is one cache line for D=16 float32. Checkpoints
(:meth:`TriplaneField.tensors`) hold the ordinary contiguous [3, D, R, R] tensor, as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from gsffs.errors import InputError
from gsffs.geometry.so3 import quat_to_matrix
from gsffs.model import triplane_kernels as kernels

# (axis for the plane's column coordinate, axis for its row coordinate) per plane.
PLANE_AXES: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (1, 2))
PLANE_NAMES: tuple[str, ...] = ("xy", "xz", "yz")

_GRID_STEPS = torch.arange(-2.0, 3.0)  # -2, -1, 0, 1, 2 sigma
_KERNEL_OFFSETS = torch.stack(torch.meshgrid(_GRID_STEPS, _GRID_STEPS, indexing="ij"), -1).reshape(
    25, 2
)  # [25, 2] (a, b) in units of sigma along (axis 1, axis 2)
_KERNEL_WEIGHTS = torch.exp(-0.5 * (_KERNEL_OFFSETS**2).sum(-1))
_KERNEL_WEIGHTS = _KERNEL_WEIGHTS / _KERNEL_WEIGHTS.sum()  # the paper's 1/Z: constants


def kernel_offsets() -> torch.Tensor:
    """The 25 grid offsets [25, 2] in units of sigma (row-major over (a, b))."""
    return _KERNEL_OFFSETS.clone()


def kernel_weights() -> torch.Tensor:
    """The 25 normalised kernel weights [25] that go with :func:`kernel_offsets`."""
    return _KERNEL_WEIGHTS.clone()


class SceneBox:
    """Axis-aligned box (center, per-axis half-size) mapped affinely onto [-1, 1]^3.

    Per-axis half-sizes use the full plane resolution along every axis; covariances are mapped
    with the same diagonal scaling, so anisotropy this introduces is accounted for exactly.
    """

    def __init__(self, center: torch.Tensor, half_size: torch.Tensor) -> None:
        center = torch.as_tensor(center, dtype=torch.float64).reshape(3)
        half_size = torch.as_tensor(half_size, dtype=torch.float64).reshape(3)
        if not (torch.isfinite(center).all() and torch.isfinite(half_size).all()):
            raise InputError("scene box center/half-size must be finite")
        if (half_size <= 0).any():
            raise InputError(f"scene box half-sizes must be > 0, got {half_size.tolist()}")
        self.center = center
        self.half_size = half_size

    @classmethod
    def from_points(
        cls,
        points: torch.Tensor,
        lower_pct: float = 1.0,
        upper_pct: float = 99.0,
        pad: float = 0.05,
        min_rel_half: float = 0.05,
    ) -> SceneBox:
        """Robust box of points [P, 3]: per-axis percentiles, padded by ``pad`` of the extent.

        Outlier Gaussians (floaters, far background) then do not squeeze the scene into a few
        texels; they read the border instead. A degenerate (flat) axis gets a half-size of at
        least ``min_rel_half`` of the largest one, so its normalised coordinates stay bounded.
        """
        pts = torch.as_tensor(points).detach().to(torch.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise InputError(f"need a non-empty [P, 3] point array, got shape {tuple(pts.shape)}")
        if not torch.isfinite(pts).all():
            raise InputError("points contain NaN or Inf")
        lo = torch.quantile(pts, lower_pct / 100.0, dim=0)
        hi = torch.quantile(pts, upper_pct / 100.0, dim=0)
        half = 0.5 * (hi - lo) * (1.0 + 2.0 * pad)
        floor = max(float(half.max()) * min_rel_half, 1e-6)
        return cls(0.5 * (lo + hi), half.clamp(min=floor))

    def normalize(self, xyz: torch.Tensor) -> torch.Tensor:
        """World points [..., 3] -> box coordinates (inside the box: [-1, 1]^3; not clamped)."""
        c = self.center.to(xyz)
        h = self.half_size.to(xyz)
        return (xyz - c) / h

    def to_dict(self) -> dict:
        """JSON-able form."""
        return {"center": self.center.tolist(), "half_size": self.half_size.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> SceneBox:
        return cls(
            torch.tensor(d["center"], dtype=torch.float64),
            torch.tensor(d["half_size"], dtype=torch.float64),
        )

    def __repr__(self) -> str:
        return f"SceneBox(center={self.center.tolist()}, half_size={self.half_size.tolist()})"


def _covariance(scales: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """R diag(s^2) R^T [N, 3, 3] from scales [N, 3] and (w, x, y, z) quaternions [N, 4]."""
    m = quat_to_matrix(quats) * scales[:, None, :]
    return m @ m.transpose(1, 2)


def _principal_axes(
    sxx: torch.Tensor, sxy: torch.Tensor, syy: torch.Tensor, eps: float
) -> torch.Tensor:
    """Closed-form E diag(sqrt(l)) of a batch of 2x2 SPD blocks -> [N, 2, 2] (columns = axes).

    Eigenvector angle theta = atan2(2 sxy, sxx - syy) / 2. At (near-)isotropy the axes are
    undefined; there theta = 0 (plane axes) and no gradient flows through theta, which avoids
    the NaN of atan2'(0, 0). Note the gradient through theta grows like 1/(l1 - l2) close to
    isotropy: the principal-axis grid itself jumps there (a rotated square grid is a different
    point set), which is inherent to the paper's construction.
    """
    half_diff = 0.5 * (sxx - syy)
    mean = 0.5 * (sxx + syy)
    r2 = half_diff * half_diff + sxy * sxy
    iso = r2 <= (eps * mean.abs().clamp(min=1e-30)) ** 2
    safe_hd = torch.where(iso, torch.ones_like(half_diff), half_diff)
    safe_xy = torch.where(iso, torch.zeros_like(sxy), sxy)
    theta = 0.5 * torch.atan2(safe_xy, safe_hd)
    theta = torch.where(iso, torch.zeros_like(theta), theta)
    r = torch.sqrt(torch.where(iso, torch.ones_like(r2), r2))
    r = torch.where(iso, torch.zeros_like(r), r)
    # Floors keep sqrt differentiable for degenerate (needle seen end-on) Gaussians.
    tiny = torch.finfo(sxx.dtype).tiny ** 0.5
    l1 = (mean + r).clamp(min=tiny)
    l2 = (mean - r).clamp(min=tiny)
    s1, s2 = l1.sqrt(), l2.sqrt()
    c, s = torch.cos(theta), torch.sin(theta)
    # E = [[c, -s], [s, c]]; A = E diag(s1, s2).
    return torch.stack([torch.stack([c * s1, -s * s2], -1), torch.stack([s * s1, c * s2], -1)], -2)


def _sqrtm_axes(sxx: torch.Tensor, sxy: torch.Tensor, syy: torch.Tensor) -> torch.Tensor:
    """Symmetric square root of 2x2 SPD blocks, smooth everywhere: (S + sqrt(det) I) / t."""
    tiny = torch.finfo(sxx.dtype).tiny ** 0.5
    det = (sxx * syy - sxy * sxy).clamp(min=tiny)
    sd = det.sqrt()
    t = (sxx + syy + 2 * sd).clamp(min=tiny).sqrt()
    return torch.stack(
        [torch.stack([(sxx + sd) / t, sxy / t], -1), torch.stack([sxy / t, (syy + sd) / t], -1)],
        -2,
    )


MORTON_BITS = 8  # per axis, for the kernels' per-plane visiting order (256 x 256 cells)
BACKENDS: tuple[str, ...] = ("auto", "numba", "torch")


class TriplaneSample(torch.autograd.Function):
    """g [N, D] = sum_p sum_k weights[k] bilinear(planes[p], uv[n, p, k]) on CPU (numba).

    ``planes`` [3, R, R, D] channels-last, ``uv`` [N, 3, K, 2] normalised (column, row)
    positions with grid_sample(align_corners=False, padding_mode="border") semantics,
    ``weights`` [K] constants (no gradient), ``n_bands`` row bands per plane for the
    race-free parallel plane-gradient (tasks = 3 * n_bands). float32 or float64, the dtype
    of ``planes`` (``uv`` and ``weights`` must match it). Gradients: planes and uv.
    """

    @staticmethod
    def forward(ctx, planes, uv, weights, n_bands):  # noqa: D102
        if planes.device.type != "cpu" or uv.device.type != "cpu":
            raise InputError("the numba triplane backend needs CPU tensors")
        if planes.ndim != 4 or planes.shape[0] != 3 or planes.shape[1] != planes.shape[2]:
            raise InputError(f"planes must be [3, R, R, D], got {tuple(planes.shape)}")
        if uv.ndim != 4 or uv.shape[1] != 3 or uv.shape[3] != 2:
            raise InputError(f"uv must be [N, 3, K, 2], got {tuple(uv.shape)}")
        if planes.dtype not in (torch.float32, torch.float64) or uv.dtype != planes.dtype:
            raise InputError(f"need float32/float64 planes and uv alike, got {planes.dtype}")
        if weights.shape != (uv.shape[2],) or weights.dtype != planes.dtype:
            raise InputError(f"weights must be [{uv.shape[2]}] {planes.dtype}")
        planes_c = planes.detach().contiguous()
        uv_c = uv.detach().contiguous()
        w = weights.detach().contiguous().numpy()
        res = planes.shape[1]
        pl, u = planes_c.numpy(), uv_c.numpy()
        orders, edges = kernels.plane_orders(u, MORTON_BITS, res, int(n_bands))
        consts = kernels.make_consts(pl.dtype, res)
        out = np.empty((uv.shape[0], planes.shape[3]), dtype=pl.dtype)
        kernels.sample_forward(pl, u, w, orders, consts, out)
        ctx.save_for_backward(planes_c, uv_c, weights)
        ctx.kernel_state = (orders, edges, consts)
        return torch.from_numpy(out)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # noqa: D102
        planes, uv, weights = ctx.saved_tensors
        orders, edges, consts = ctx.kernel_state
        go = grad_out.to(planes.dtype).contiguous().numpy()
        w = weights.detach().contiguous().numpy()
        u = uv.numpy()
        grad_planes = grad_uv = None
        if ctx.needs_input_grad[0]:
            grad_planes = torch.empty(planes.shape, dtype=planes.dtype)
            kernels.sample_backward_planes(u, w, orders, consts, go, edges, grad_planes.numpy())
        if ctx.needs_input_grad[1]:
            grad_uv = torch.empty(uv.shape, dtype=uv.dtype)
            kernels.sample_backward_uv(planes.numpy(), u, w, orders, consts, go, grad_uv.numpy())
        return grad_planes, grad_uv, None, None


class _TotalVariation(torch.autograd.Function):
    """0.5 (mean row-diff^2 + mean col-diff^2) of planes [3, R, R, D] (numba, CPU)."""

    @staticmethod
    def forward(ctx, planes):  # noqa: D102
        pc = planes.detach().contiguous()
        _, n_r, n_c, n_d = pc.shape
        rows, cols = kernels.tv_forward(pc.numpy())
        n_rows, n_cols = 3 * max(n_r - 1, 0) * n_c * n_d, 3 * n_r * max(n_c - 1, 0) * n_d
        ctx.save_for_backward(pc)
        ctx.counts = (n_rows, n_cols)
        return planes.new_tensor(0.5 * (rows / n_rows + cols / n_cols))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):  # noqa: D102
        (pc,) = ctx.saved_tensors
        n_rows, n_cols = ctx.counts
        g = float(grad)
        scales = np.array([0.5 * g / n_rows, 0.5 * g / n_cols, 0.0], dtype=pc.numpy().dtype)
        out = torch.empty_like(pc)
        kernels.tv_backward(pc.numpy(), scales, out.numpy())
        return out


class FrameSample(torch.autograd.Function):
    """g [N, D] = sum_p sum_k weights[k] bilinear(planes[p], uv_k) with the positions given as
    kernel frames (see :meth:`TriplaneField.kernel_frames`); numba, CPU.

    ``planes`` [3, R, R, D] channels-last, ``frames`` [N, 3, 6], ``offsets`` [K, 2] and
    ``weights`` [K] constants, ``plan`` a :class:`SampleOrder` of these frames. With a
    ``grad_sink`` ([3, R, R, D] numpy array, zero where the taps land) the plane gradient is
    added into it and autograd gets none, so ``planes.grad`` stays untouched (the sparse
    optimiser reads the sink); without, it is returned as usual. Gradients: frames (and
    planes without a sink).
    """

    @staticmethod
    def forward(ctx, planes, frames, offsets, weights, plan, grad_sink):  # noqa: D102
        if planes.device.type != "cpu" or frames.device.type != "cpu":
            raise InputError("the numba triplane backend needs CPU tensors")
        if frames.ndim != 3 or frames.shape[1:] != (3, 6) or frames.dtype != planes.dtype:
            raise InputError(f"frames must be [N, 3, 6] {planes.dtype}, got {tuple(frames.shape)}")
        pc = planes.detach().contiguous()
        fc = frames.detach().contiguous()
        off = offsets.to(planes.dtype).contiguous()
        w = weights.to(planes.dtype).contiguous()
        consts = kernels.make_consts(pc.numpy().dtype, planes.shape[1])
        out = np.empty((frames.shape[0], planes.shape[3]), dtype=pc.numpy().dtype)
        kernels.frames_forward(
            pc.numpy(), fc.numpy(), off.numpy(), w.numpy(), plan.orders, consts, out
        )
        ctx.save_for_backward(pc, fc, off, w)
        ctx.state = (plan.orders, plan.edges[planes.shape[1]], consts, grad_sink)
        return torch.from_numpy(out)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # noqa: D102
        pc, fc, off, w = ctx.saved_tensors
        orders, edges, consts, sink = ctx.state
        go = grad_out.to(pc.dtype).contiguous().numpy()
        grad_planes = grad_frames = None  # with a sink, None: planes.grad stays untouched
        if sink is not None or ctx.needs_input_grad[0]:
            target = sink
            if target is None:
                grad_planes = torch.zeros(pc.shape, dtype=pc.dtype)
                target = grad_planes.numpy()
            kernels.frames_backward_planes(
                fc.numpy(), off.numpy(), w.numpy(), orders, consts, go, edges, target
            )
        if ctx.needs_input_grad[1]:
            grad_frames = torch.empty(fc.shape, dtype=fc.dtype)
            kernels.frames_backward_frames(
                pc.numpy(),
                fc.numpy(),
                off.numpy(),
                w.numpy(),
                orders,
                consts,
                go,
                grad_frames.numpy(),
            )
        return grad_planes, grad_frames, None, None, None, None


class _SubsetTotalVariation(torch.autograd.Function):
    """The TV term of :class:`_TotalVariation` on the neighbour pairs that touch a texel subset,
    its gradient (the full TV gradient at those texels, nowhere else) added into a sink."""

    @staticmethod
    def forward(ctx, planes, member, texels, grad_sink):  # noqa: D102
        pc = planes.detach().contiguous()
        _, n_r, n_c, n_d = pc.shape
        rows, cols = kernels.tv_forward_subset(pc.numpy(), member, texels)
        n_rows, n_cols = 3 * max(n_r - 1, 0) * n_c * n_d, 3 * n_r * max(n_c - 1, 0) * n_d
        ctx.state = (pc, texels, grad_sink, n_rows, n_cols)
        return planes.new_tensor(0.5 * (rows / n_rows + cols / n_cols))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):  # noqa: D102
        pc, texels, sink, n_rows, n_cols = ctx.state
        g = float(grad)
        scales = np.array([0.5 * g / n_rows, 0.5 * g / n_cols, 0.0], dtype=pc.numpy().dtype)
        kernels.tv_backward_subset(pc.numpy(), texels, scales, sink)
        return None, None, None, None


@dataclass
class SampleOrder:
    """The kernels' visiting order of a set of kernel frames: per plane a Morton order of the
    items ([3, N]) and, per plane resolution, the row bands of the plane gradient."""

    orders: np.ndarray
    edges: dict[int, np.ndarray]

    @classmethod
    def of(cls, frames: torch.Tensor, resolutions: list[int], n_bands: int = 2) -> SampleOrder:
        res = sorted(set(int(r) for r in resolutions))
        orders, edges = kernels.frame_orders(
            frames.detach().contiguous().numpy(), MORTON_BITS, np.array(res, np.int64), n_bands
        )
        return cls(orders, {r: edges[i] for i, r in enumerate(res)})


def dilate_texels(mark: np.ndarray) -> np.ndarray:
    """[3, R, R] uint8 texel mask grown by its 4-neighbours (the TV term's pairs)."""
    out = np.empty_like(mark)
    kernels.dilate_marks(mark, out)
    return out


def sample_planes(
    planes_cl: torch.Tensor, uv: torch.Tensor, weights: torch.Tensor, n_bands: int = 2
) -> torch.Tensor:
    """Differentiable numba lookup: planes [3, R, R, D], uv [N, 3, K, 2], weights [K] ->
    [N, D] (see :class:`TriplaneSample`)."""
    return TriplaneSample.apply(planes_cl, uv, weights, n_bands)


def _spread_bits(v: torch.Tensor) -> torch.Tensor:
    """10-bit integers -> bits spread to every third position (Morton interleave)."""
    out = torch.zeros_like(v)
    for b in range(10):
        out |= ((v >> b) & 1) << (3 * b)
    return out


def _unpermute(values: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """values[r] belongs to item order[r]: back to item order (differentiable)."""
    inv = torch.empty_like(order)
    inv[order] = torch.arange(len(order), device=order.device)
    return values[inv]


class TriplaneField(torch.nn.Module):
    """Three [D, R, R] feature planes over a :class:`SceneBox`; per-Gaussian features g [N, D].

    ``axes`` picks the grid orientation of the kernel encoding: "principal" (paper, default)
    or "sqrtm" (symmetric square root: same Mahalanobis positions up to a rotation of the
    grid, smooth in the covariance; an option for when the isotropic jumps hurt training).

    ``backend``: "auto" (numba kernels for CPU planes, grid_sample otherwise), "numba" or
    "torch"; ``forward`` / ``query_points`` take a per-call override. ``n_bands``: row bands
    per plane of the numba plane-gradient (3 * n_bands parallel tasks). ``chunk_size`` bounds
    the memory of the torch path only (the numba path holds [N, 3, 25, 2] positions, 600 bytes
    per Gaussian in float32, and must not chunk: every chunk's backward would make a dense
    plane gradient). ``planes`` is stored channels-last (see the module docstring).
    """

    def __init__(
        self,
        box: SceneBox,
        resolution: int = 256,
        dim: int = 16,
        init_std: float = 0.1,
        axes: str = "principal",
        chunk_size: int = 65536,
        generator: torch.Generator | None = None,
        backend: str = "auto",
        n_bands: int = 2,
    ) -> None:
        super().__init__()
        if resolution < 2 or dim < 1:
            raise ValueError(f"need resolution >= 2 and dim >= 1, got {resolution}, {dim}")
        if axes not in ("principal", "sqrtm"):
            raise ValueError(f"axes must be 'principal' or 'sqrtm', got {axes!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if n_bands < 1:
            raise ValueError(f"n_bands must be >= 1, got {n_bands}")
        self.backend = backend
        self.n_bands = int(n_bands)
        self.resolution = int(resolution)
        self.dim = int(dim)
        self.axes = axes
        self.chunk_size = int(chunk_size)
        # TensoRF-style small random init: symmetric, so no direction is preferred at start,
        # and non-zero, so features of different places differ from iteration one.
        planes = torch.randn(3, dim, resolution, resolution, generator=generator) * init_std
        # channels-last storage: .to()/.double()/copy_/optimizer state keep it (preserve_format).
        self.planes = torch.nn.Parameter(planes.contiguous(memory_format=torch.channels_last))
        self.register_buffer("box_center", box.center.clone().float())
        self.register_buffer("box_half_size", box.half_size.clone().float())

    # --- box --------------------------------------------------------------------------------
    @property
    def box(self) -> SceneBox:
        return SceneBox(self.box_center.detach().cpu(), self.box_half_size.detach().cpu())

    def normalize(self, xyz: torch.Tensor) -> torch.Tensor:
        return (xyz - self.box_center.to(xyz)) / self.box_half_size.to(xyz)

    def plane(self, name: str) -> torch.Tensor:
        """The [D, R, R] plane 'xy', 'xz' or 'yz' (a channels-last view)."""
        return self.planes[PLANE_NAMES.index(name)]

    def _use_numba(self, backend: str | None) -> bool:
        b = self.backend if backend is None else backend
        if b not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {b!r}")
        cpu = self.planes.device.type == "cpu"
        if b == "numba" and not cpu:
            raise InputError("backend='numba' needs the planes on the CPU")
        return b == "numba" or (b == "auto" and cpu)

    def _planes_cl(self) -> torch.Tensor:
        """planes as [3, R, R, D] contiguous: a view when stored channels-last (a copy, still
        differentiable, otherwise, e.g. for planes swapped in by ``functional_call``)."""
        pc = self.planes.permute(0, 2, 3, 1)
        return pc if pc.is_contiguous() else pc.contiguous()

    def _sample_numba(self, uv: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """uv [N, 3, K, 2] -> sum over planes and samples [N, D] (numba kernels)."""
        dtype = self.planes.dtype
        return sample_planes(
            self._planes_cl(), uv.to(dtype).contiguous(), weights.to(dtype), self.n_bands
        )

    # --- lookups ------------------------------------------------------------------------------
    def _sample(self, uv: torch.Tensor) -> torch.Tensor:
        """uv [3, P, 2] (column, row) per plane in [-1, 1] -> features [3, P, D]."""
        out = F.grid_sample(
            self.planes,
            uv[:, None].to(self.planes.dtype),
            mode="bilinear",
            padding_mode="border",
            align_corners=False,
        )  # [3, D, 1, P]
        return out[:, :, 0].transpose(1, 2)

    def _center_uv(self, xyz_n: torch.Tensor) -> torch.Tensor:
        return torch.stack([xyz_n[:, list(ax)] for ax in PLANE_AXES], 0)  # [3, P, 2]

    def query_points(self, xyz: torch.Tensor, backend: str | None = None) -> torch.Tensor:
        """Center lookup for arbitrary world points [P, 3] -> [P, D] (sum over the planes)."""
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InputError(f"points must be [P, 3], got {tuple(xyz.shape)}")
        if self._use_numba(backend):
            xyz_n = self.normalize(xyz.to(self.planes.dtype))
            uv = torch.stack([xyz_n[:, list(ax)] for ax in PLANE_AXES], 1)[:, :, None]
            return self._sample_numba(uv, torch.ones(1, dtype=self.planes.dtype))
        order = self._spatial_order(xyz)
        outs = []
        for start in range(0, len(xyz), self.chunk_size * 25):
            part = self.normalize(xyz[order[start : start + self.chunk_size * 25]])
            outs.append(self._sample(self._center_uv(part)).sum(0))
        if not outs:
            return xyz.new_zeros(0, self.dim)
        return _unpermute(torch.cat(outs, 0), order)

    def _spatial_order(self, xyz: torch.Tensor) -> torch.Tensor:
        """Morton (z-order) permutation of the points (torch path): neighbouring lookups then
        touch neighbouring texels, which makes grid_sample (and above all its scatter-add
        backward) about 1.7x faster at R=1024 than in the Gaussians' arbitrary order. The
        numba path orders inside the kernels instead (one 2D order per plane)."""
        n = len(xyz)
        if n < 4096:
            return torch.arange(n, device=xyz.device)
        with torch.no_grad():
            q = ((self.normalize(xyz.detach()).clamp(-1, 1) + 1) * 511.5).long()
            key = (
                _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << 1) | (_spread_bits(q[:, 2]) << 2)
            )
            return torch.argsort(key)

    def forward(
        self,
        means: torch.Tensor,
        cov: torch.Tensor | tuple[torch.Tensor, torch.Tensor] | None = None,
        mode: str = "kernel",
        backend: str | None = None,
    ) -> torch.Tensor:
        """Features g [N, D] of Gaussians with world means [N, 3].

        ``cov`` is the world covariance [N, 3, 3] or a (scales [N, 3], quats [N, 4] wxyz) pair;
        ``mode`` "kernel" = scale-aware 5x5 kernel encoding, "center" = one lookup per plane at
        the projected center (the "No SE" ablation; ``cov`` is then ignored). ``backend``
        overrides the field's ("auto" / "numba" / "torch") for this call.
        """
        if means.ndim != 2 or means.shape[1] != 3:
            raise InputError(f"means must be [N, 3], got {tuple(means.shape)}")
        if mode == "center":
            return self.query_points(means, backend=backend)
        if mode != "kernel":
            raise ValueError(f"mode must be 'kernel' or 'center', got {mode!r}")
        if cov is None:
            raise InputError("kernel mode needs covariances or (scales, quats)")
        n = len(means)
        if isinstance(cov, (tuple, list)):
            scales, quats = cov
            if scales.shape != (n, 3) or quats.shape != (n, 4):
                raise InputError(
                    f"scales/quats must be [{n}, 3]/[{n}, 4], got "
                    f"{tuple(scales.shape)}/{tuple(quats.shape)}"
                )
            get_cov_idx = lambda i: _covariance(scales[i], quats[i])  # noqa: E731
        else:
            if cov.shape != (n, 3, 3):
                raise InputError(f"covariances must be [{n}, 3, 3], got {tuple(cov.shape)}")
            get_cov_idx = lambda i: cov[i]  # noqa: E731
        if self._use_numba(backend):
            dtype = self.planes.dtype
            full = slice(None)
            uv = self._kernel_uv(means, get_cov_idx(full))  # [N, 3, 25, 2]
            return self._sample_numba(uv, _KERNEL_WEIGHTS.to(dtype))
        order = self._spatial_order(means)
        outs = []
        for s in range(0, n, self.chunk_size):
            idx = order[s : s + self.chunk_size]
            outs.append(self._kernel_chunk(means[idx], get_cov_idx(idx)))
        if not outs:
            return means.new_zeros(0, self.dim)
        return _unpermute(torch.cat(outs, 0), order)

    def _plane_frames(
        self, means: torch.Tensor, cov: torch.Tensor
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per plane (center [N, 2], kernel axes A [N, 2, 2]) in normalised plane coordinates:
        the 5x5 grid's tap k sits at center + A @ offset_k (differentiable)."""
        dtype = self.planes.dtype
        h = self.box_half_size.to(dtype)
        m_n = self.normalize(means.to(dtype))
        cov_n = cov.to(dtype) / (h[:, None] * h[None, :])  # diag(1/h) S diag(1/h)
        out = []
        for i, j in PLANE_AXES:
            sxx, sxy, syy = cov_n[:, i, i], cov_n[:, i, j], cov_n[:, j, j]
            if self.axes == "principal":
                a = _principal_axes(sxx, sxy, syy, eps=1e-6)
            else:
                a = _sqrtm_axes(sxx, sxy, syy)
            out.append((torch.stack([m_n[:, i], m_n[:, j]], -1), a))
        return out

    def _kernel_uv(self, means: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
        """Sample positions [N, 3, 25, 2] (normalised (column, row) per plane) of the 5x5
        kernel grids (differentiable in means and covariances)."""
        offsets = _KERNEL_OFFSETS.to(dtype=self.planes.dtype, device=means.device)  # [25, 2]
        # point_k = center + A @ offset_k  -> [N, 25, 2] per plane
        uvs = [
            center[:, None, :] + torch.einsum("nij,kj->nki", a, offsets)
            for center, a in self._plane_frames(means, cov)
        ]
        return torch.stack(uvs, 1)

    def kernel_frames(
        self, means: torch.Tensor, cov: torch.Tensor | tuple[torch.Tensor, torch.Tensor], mode: str
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The sample positions of Gaussians as kernel frames: (frames [N, 3, 6], offsets
        [K, 2], weights [K]); tap k of plane p sits at frames[:, p, :2] + A @ offsets[k] with
        A = frames[:, p, 2:].reshape(2, 2) (differentiable in means and covariances).

        The same positions as the "kernel" / "center" lookups of :meth:`forward` (kernel:
        the 5x5 grid; center: one tap at the center), without the [N, 3, K, 2] tensor.
        Fields over the same box with the same ``axes`` share them (:meth:`same_frames_as`).
        """
        dtype = self.planes.dtype
        m_n = self.normalize(means.to(dtype))
        if mode == "center":
            centers = torch.stack([m_n[:, list(ax)] for ax in PLANE_AXES], 1)  # [N, 3, 2]
            frames = torch.cat([centers, centers.new_zeros(len(means), 3, 4)], 2)
            return frames, torch.zeros(1, 2, dtype=dtype), torch.ones(1, dtype=dtype)
        if mode != "kernel":
            raise ValueError(f"mode must be 'kernel' or 'center', got {mode!r}")
        if isinstance(cov, (tuple, list)):
            cov = _covariance(*cov)
        per_plane = [
            torch.cat([center, a.reshape(-1, 4)], -1)  # [N, 6]
            for center, a in self._plane_frames(means, cov)
        ]
        offsets = _KERNEL_OFFSETS.to(dtype)
        return torch.stack(per_plane, 1), offsets, _KERNEL_WEIGHTS.to(dtype)

    def same_frames_as(self, other: TriplaneField) -> bool:
        """Whether ``other`` computes the same kernel frames (same box, axes and dtype)."""
        return (
            self.axes == other.axes
            and self.planes.dtype == other.planes.dtype
            and torch.equal(self.box_center, other.box_center)
            and torch.equal(self.box_half_size, other.box_half_size)
        )

    def sample_frames(
        self,
        frames: torch.Tensor,
        offsets: torch.Tensor,
        weights: torch.Tensor,
        order: SampleOrder,
        grad_sink: np.ndarray | None = None,
    ) -> torch.Tensor:
        """Features [N, D] at kernel frames (numba; see :class:`FrameSample`). With a
        ``grad_sink`` the plane gradient goes there instead of to ``planes.grad``."""
        return FrameSample.apply(self._planes_cl(), frames, offsets, weights, order, grad_sink)

    def touched_texels(self, frames: torch.Tensor, offsets: torch.Tensor) -> np.ndarray:
        """[3, R, R] uint8: 1 where a bilinear tap of the frames reads a texel."""
        dtype = self.planes.dtype
        mark = np.zeros((3, self.resolution, self.resolution), dtype=np.uint8)
        fr = frames.detach().to(dtype).contiguous().numpy()
        consts = kernels.make_consts(fr.dtype, self.resolution)
        kernels.frames_touch(fr, offsets.to(dtype).contiguous().numpy(), consts, mark)
        return mark

    def total_variation_subset(
        self, member: np.ndarray, texels: np.ndarray, grad_sink: np.ndarray
    ) -> torch.Tensor:
        """L_TVL on the neighbour pairs with an end in a texel subset (``member`` [3, R, R]
        uint8, ``texels`` its flat indices); the backward adds the full TV gradient at those
        texels (and only there) into ``grad_sink`` (numba, CPU)."""
        return _SubsetTotalVariation.apply(self._planes_cl(), member, texels, grad_sink)

    def _kernel_chunk(self, means: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
        dtype = self.planes.dtype
        uv = self._kernel_uv(means, cov).transpose(0, 1).reshape(3, -1, 2)  # [3, N*25, 2]
        feats = self._sample(uv).reshape(3, len(means), 25, self.dim)
        w = _KERNEL_WEIGHTS.to(dtype=dtype, device=feats.device)
        return torch.einsum("pnkd,k->nd", feats, w)

    def encode_gaussians(self, gaussians, mode: str = "kernel") -> torch.Tensor:
        """Features of a :class:`~gsffs.model.gaussians.GaussianModel` (its activated scales)."""
        return self(gaussians.means, (gaussians.scales, gaussians.unit_quats), mode=mode)

    # --- regulariser ------------------------------------------------------------------------
    def total_variation(self, backend: str | None = None) -> torch.Tensor:
        """L_TVL: mean squared difference of neighbouring texels, both axes, all planes.

        The numba path (CPU default) is ~20-50x faster at R=1024 than the torch expression
        (a dozen full-plane temporaries), which cost ~2 s per call there."""
        if self._use_numba(backend):
            return _TotalVariation.apply(self._planes_cl())
        p = self.planes
        dr = (p[:, :, 1:, :] - p[:, :, :-1, :]).pow(2).mean()
        dc = (p[:, :, :, 1:] - p[:, :, :, :-1]).pow(2).mean()
        return 0.5 * (dr + dc)

    # --- checkpoints ------------------------------------------------------------------------
    def tensors(self, prefix: str = "triplane.") -> dict[str, torch.Tensor]:
        """Named tensors for a safetensors checkpoint (planes, box center and half-size)."""
        return {
            f"{prefix}planes": self.planes.detach().contiguous(),
            f"{prefix}box_center": self.box_center.detach().contiguous(),
            f"{prefix}box_half_size": self.box_half_size.detach().contiguous(),
        }

    def meta(self) -> dict:
        """JSON-able settings that are not tensors (for the checkpoint metadata)."""
        return {
            "resolution": self.resolution,
            "dim": self.dim,
            "axes": self.axes,
            "box": self.box.to_dict(),
        }

    @classmethod
    def from_tensors(
        cls, tensors: dict[str, torch.Tensor], prefix: str = "triplane.", axes: str = "principal"
    ) -> TriplaneField:
        try:
            planes = tensors[f"{prefix}planes"]
            # files written before the spelling was unified say "box_centre"
            center = tensors.get(f"{prefix}box_center", tensors.get(f"{prefix}box_centre"))
            if center is None:
                raise KeyError(f"{prefix}box_center")
            box = SceneBox(center, tensors[f"{prefix}box_half_size"])
        except KeyError as exc:
            raise InputError(f"checkpoint lacks triplane tensor {exc}") from None
        if planes.ndim != 4 or planes.shape[0] != 3 or planes.shape[2] != planes.shape[3]:
            raise InputError(f"triplane planes must be [3, D, R, R], got {tuple(planes.shape)}")
        if axes not in ("principal", "sqrtm"):
            raise InputError(f"triplane axes must be 'principal' or 'sqrtm', got {axes!r}")
        field = cls(box, resolution=planes.shape[2], dim=planes.shape[1], init_std=0.0, axes=axes)
        with torch.no_grad():
            field.planes.copy_(planes)
        return field
