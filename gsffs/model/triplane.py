"""Triplane feature field with the scale-aware covariance-kernel encoding (paper 3.1, app. A.3).

Three planes H_xy, H_xz, H_yz, each [D, R, R], cover a normalised scene box [-1, 1]^3. Plane
layout (what ``grid_sample`` sees as (x=column, y=row)): H_xy = (x, y), H_xz = (x, z),
H_yz = (y, z), all in normalised box coordinates; lookups use ``align_corners=False`` so the R
texels tile [-1, 1] exactly, and ``padding_mode="border"`` so points outside the box read the
border texels (i.e. they are clamped onto the box).

Kernel encoding of a Gaussian (mean m, covariance S, both in box coordinates): on each plane
take the 2D centre and the 2x2 block of S (orthographic projection), place a 5x5 grid at
{-2..2} sigma along the block's principal axes, weight each sample by exp(-0.5 (a^2 + b^2))
(= the Gaussian kernel at that grid point, since the grid is in units of sigma) normalised to
sum 1, and sum the three per-plane features (appendix A.3 says summed; section 3.1 says
averaged: that is the same up to a factor 3, which the learned planes absorb).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from gsffs.errors import InputError
from gsffs.geometry.so3 import quat_to_matrix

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
    """Axis-aligned box (centre, per-axis half-size) mapped affinely onto [-1, 1]^3.

    Per-axis half-sizes use the full plane resolution along every axis; covariances are mapped
    with the same diagonal scaling, so anisotropy this introduces is accounted for exactly.
    """

    def __init__(self, centre: torch.Tensor, half_size: torch.Tensor) -> None:
        centre = torch.as_tensor(centre, dtype=torch.float64).reshape(3)
        half_size = torch.as_tensor(half_size, dtype=torch.float64).reshape(3)
        if not (torch.isfinite(centre).all() and torch.isfinite(half_size).all()):
            raise InputError("scene box centre/half-size must be finite")
        if (half_size <= 0).any():
            raise InputError(f"scene box half-sizes must be > 0, got {half_size.tolist()}")
        self.centre = centre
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
        c = self.centre.to(xyz)
        h = self.half_size.to(xyz)
        return (xyz - c) / h

    def to_dict(self) -> dict:
        """JSON-able form."""
        return {"centre": self.centre.tolist(), "half_size": self.half_size.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> SceneBox:
        return cls(
            torch.tensor(d["centre"], dtype=torch.float64),
            torch.tensor(d["half_size"], dtype=torch.float64),
        )

    def __repr__(self) -> str:
        return f"SceneBox(centre={self.centre.tolist()}, half_size={self.half_size.tolist()})"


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
    ) -> None:
        super().__init__()
        if resolution < 2 or dim < 1:
            raise ValueError(f"need resolution >= 2 and dim >= 1, got {resolution}, {dim}")
        if axes not in ("principal", "sqrtm"):
            raise ValueError(f"axes must be 'principal' or 'sqrtm', got {axes!r}")
        self.resolution = int(resolution)
        self.dim = int(dim)
        self.axes = axes
        self.chunk_size = int(chunk_size)
        # TensoRF-style small random init: symmetric, so no direction is preferred at start,
        # and non-zero, so features of different places differ from iteration one.
        planes = torch.randn(3, dim, resolution, resolution, generator=generator) * init_std
        self.planes = torch.nn.Parameter(planes)
        self.register_buffer("box_centre", box.centre.clone().float())
        self.register_buffer("box_half_size", box.half_size.clone().float())

    # --- box --------------------------------------------------------------------------------
    @property
    def box(self) -> SceneBox:
        return SceneBox(self.box_centre.detach().cpu(), self.box_half_size.detach().cpu())

    def normalize(self, xyz: torch.Tensor) -> torch.Tensor:
        return (xyz - self.box_centre.to(xyz)) / self.box_half_size.to(xyz)

    def plane(self, name: str) -> torch.Tensor:
        """The [D, R, R] plane 'xy', 'xz' or 'yz'."""
        return self.planes[PLANE_NAMES.index(name)]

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

    def _centre_uv(self, xyz_n: torch.Tensor) -> torch.Tensor:
        return torch.stack([xyz_n[:, list(ax)] for ax in PLANE_AXES], 0)  # [3, P, 2]

    def query_points(self, xyz: torch.Tensor) -> torch.Tensor:
        """Centre lookup for arbitrary world points [P, 3] -> [P, D] (sum over the planes)."""
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InputError(f"points must be [P, 3], got {tuple(xyz.shape)}")
        order = self._spatial_order(xyz)
        outs = []
        for start in range(0, len(xyz), self.chunk_size * 25):
            part = self.normalize(xyz[order[start : start + self.chunk_size * 25]])
            outs.append(self._sample(self._centre_uv(part)).sum(0))
        if not outs:
            return xyz.new_zeros(0, self.dim)
        return _unpermute(torch.cat(outs, 0), order)

    def _spatial_order(self, xyz: torch.Tensor) -> torch.Tensor:
        """Morton (z-order) permutation of the points: neighbouring lookups then touch
        neighbouring texels, which makes grid_sample (and above all its scatter-add backward)
        about 1.7x faster at R=1024 than in the Gaussians' arbitrary order."""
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
    ) -> torch.Tensor:
        """Features g [N, D] of Gaussians with world means [N, 3].

        ``cov`` is the world covariance [N, 3, 3] or a (scales [N, 3], quats [N, 4] wxyz) pair;
        ``mode`` "kernel" = scale-aware 5x5 kernel encoding, "center" = one lookup per plane at
        the projected centre (the "No SE" ablation; ``cov`` is then ignored).
        """
        if means.ndim != 2 or means.shape[1] != 3:
            raise InputError(f"means must be [N, 3], got {tuple(means.shape)}")
        if mode == "center":
            return self.query_points(means)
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
        order = self._spatial_order(means)
        outs = []
        for s in range(0, n, self.chunk_size):
            idx = order[s : s + self.chunk_size]
            outs.append(self._kernel_chunk(means[idx], get_cov_idx(idx)))
        if not outs:
            return means.new_zeros(0, self.dim)
        return _unpermute(torch.cat(outs, 0), order)

    def _kernel_chunk(self, means: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
        dtype = self.planes.dtype
        h = self.box_half_size.to(dtype)
        m_n = self.normalize(means.to(dtype))
        cov_n = cov.to(dtype) / (h[:, None] * h[None, :])  # diag(1/h) S diag(1/h)
        offsets = _KERNEL_OFFSETS.to(dtype=dtype, device=m_n.device)  # [25, 2]
        uvs = []
        for i, j in PLANE_AXES:
            sxx, sxy, syy = cov_n[:, i, i], cov_n[:, i, j], cov_n[:, j, j]
            if self.axes == "principal":
                a = _principal_axes(sxx, sxy, syy, eps=1e-6)
            else:
                a = _sqrtm_axes(sxx, sxy, syy)
            centre = torch.stack([m_n[:, i], m_n[:, j]], -1)  # [N, 2]
            # point_k = centre + A @ offset_k  -> [N, 25, 2]
            uvs.append(centre[:, None, :] + torch.einsum("nij,kj->nki", a, offsets))
        uv = torch.stack(uvs, 0).reshape(3, -1, 2)  # [3, N*25, 2]
        feats = self._sample(uv).reshape(3, len(means), 25, self.dim)
        w = _KERNEL_WEIGHTS.to(dtype=dtype, device=feats.device)
        return torch.einsum("pnkd,k->nd", feats, w)

    def encode_gaussians(self, gaussians, mode: str = "kernel") -> torch.Tensor:
        """Features of a :class:`~gsffs.model.gaussians.GaussianModel` (its activated scales)."""
        return self(gaussians.means, (gaussians.scales, gaussians.unit_quats), mode=mode)

    # --- regulariser ------------------------------------------------------------------------
    def total_variation(self) -> torch.Tensor:
        """L_TVL: mean squared difference of neighbouring texels, both axes, all planes."""
        p = self.planes
        dr = (p[:, :, 1:, :] - p[:, :, :-1, :]).pow(2).mean()
        dc = (p[:, :, :, 1:] - p[:, :, :, :-1]).pow(2).mean()
        return 0.5 * (dr + dc)

    # --- checkpoints ------------------------------------------------------------------------
    def tensors(self, prefix: str = "triplane.") -> dict[str, torch.Tensor]:
        """Named tensors for a safetensors checkpoint (planes, box centre and half-size)."""
        return {
            f"{prefix}planes": self.planes.detach().contiguous(),
            f"{prefix}box_centre": self.box_centre.detach().contiguous(),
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
            box = SceneBox(tensors[f"{prefix}box_centre"], tensors[f"{prefix}box_half_size"])
        except KeyError as exc:
            raise InputError(f"checkpoint lacks triplane tensor {exc}") from None
        if planes.ndim != 4 or planes.shape[0] != 3 or planes.shape[2] != planes.shape[3]:
            raise InputError(f"triplane planes must be [3, D, R, R], got {tuple(planes.shape)}")
        field = cls(box, resolution=planes.shape[2], dim=planes.shape[1], init_std=0.0, axes=axes)
        with torch.no_grad():
            field.planes.copy_(planes)
        return field
