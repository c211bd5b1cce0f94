"""The scene's 3D Gaussians: parameters, initialisation from SfM points, PLY and named tensors.

Parameters are stored unconstrained, as 3DGS/GoF do: log-scales, opacity logits, raw
quaternions (w first, normalised when used) and SH coefficients (dc + rest).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from gsffs.atomic import atomic_open
from gsffs.errors import InputError
from gsffs.model.sh import eval_sh, num_sh_bases, rgb_to_sh_dc

MAX_SH_DEGREE = 3


class GaussianModel(torch.nn.Module):
    """N Gaussians with center, anisotropic scale, rotation, opacity and SH colour."""

    def __init__(
        self,
        means: torch.Tensor,
        log_scales: torch.Tensor,
        quats: torch.Tensor,
        opacity_logits: torch.Tensor,
        sh_dc: torch.Tensor,
        sh_rest: torch.Tensor,
    ) -> None:
        super().__init__()
        n = means.shape[0]
        shapes = {
            "means": (means, (n, 3)),
            "log_scales": (log_scales, (n, 3)),
            "quats": (quats, (n, 4)),
            "opacity_logits": (opacity_logits, (n,)),
            "sh_dc": (sh_dc, (n, 3)),
        }
        for name, (tensor, shape) in shapes.items():
            if tuple(tensor.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(tensor.shape)}")
        if sh_rest.ndim != 3 or sh_rest.shape[0] != n or sh_rest.shape[2] != 3:
            raise ValueError(f"sh_rest must have shape ({n}, B-1, 3), got {tuple(sh_rest.shape)}")
        degree = int(round((sh_rest.shape[1] + 1) ** 0.5)) - 1
        if num_sh_bases(degree) != sh_rest.shape[1] + 1 or degree > MAX_SH_DEGREE:
            raise ValueError(f"sh_rest holds {sh_rest.shape[1]} bases: not (d+1)^2-1 for d<=3")
        self.sh_degree = degree
        self.means = torch.nn.Parameter(means.float().contiguous())
        self.log_scales = torch.nn.Parameter(log_scales.float().contiguous())
        self.quats = torch.nn.Parameter(quats.float().contiguous())
        self.opacity_logits = torch.nn.Parameter(opacity_logits.float().contiguous())
        self.sh_dc = torch.nn.Parameter(sh_dc.float().contiguous())
        self.sh_rest = torch.nn.Parameter(sh_rest.float().contiguous())

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_points(
        cls,
        points: np.ndarray,
        colors: np.ndarray | None = None,
        sh_degree: int = 3,
        init_opacity: float = 0.1,
    ) -> GaussianModel:
        """One Gaussian per point; isotropic scale = RMS distance to the 3 nearest neighbours
        (as 3DGS), colours as SH dc (uint8 or [0, 1] floats; grey where none)."""
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise InputError(f"need a non-empty [P, 3] point array, got shape {points.shape}")
        if not np.all(np.isfinite(points)):
            raise InputError("points contain NaN or Inf")
        n = len(points)
        k = min(4, n)
        if n > 1:
            dist, _ = cKDTree(points).query(points, k=k)
            mean_sq = (dist[:, 1:] ** 2).mean(1)
        else:
            mean_sq = np.ones(1)
        # Coincident points would give log(0): floor at a tiny fraction of the scene size.
        extent = float(np.linalg.norm(points.max(0) - points.min(0))) or 1.0
        scale = np.sqrt(np.maximum(mean_sq, (1e-4 * extent) ** 2))
        if colors is None:
            rgb = np.full((n, 3), 0.5)
        else:
            rgb = np.asarray(colors, dtype=np.float64)
            if rgb.max() > 1.0:
                rgb = rgb / 255.0
        means = torch.from_numpy(points).float()
        log_scales = torch.from_numpy(np.log(scale)).float()[:, None].repeat(1, 3)
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1
        opacity_logits = torch.full((n,), float(np.log(init_opacity / (1 - init_opacity))))
        sh_dc = rgb_to_sh_dc(torch.from_numpy(rgb).float())
        sh_rest = torch.zeros(n, num_sh_bases(sh_degree) - 1, 3)
        return cls(means, log_scales, quats, opacity_logits, sh_dc, sh_rest)

    # --- activated views -----------------------------------------------------------------
    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def unit_quats(self) -> torch.Tensor:
        return self.quats / self.quats.norm(dim=-1, keepdim=True)

    def colors(self, camera_center: torch.Tensor, degree: int | None = None) -> torch.Tensor:
        """View-dependent RGB [N, 3] seen from a camera center [3] (world)."""
        degree = self.sh_degree if degree is None else min(degree, self.sh_degree)
        dirs = self.means - camera_center.to(self.means)
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        coeffs = torch.cat([self.sh_dc[:, None], self.sh_rest], 1)
        return eval_sh(degree, coeffs, dirs)

    # --- PLY (standard 3DGS layout) ------------------------------------------------------
    def save_ply(self, path: str | Path) -> None:
        """Write the standard 3DGS PLY: x y z nx ny nz f_dc_* f_rest_* opacity scale_* rot_*."""
        from plyfile import PlyData, PlyElement

        n, n_rest = len(self), self.sh_rest.shape[1]
        # 3DGS stores f_rest channel-major: all bases of R, then G, then B.
        rest = self.sh_rest.detach().transpose(1, 2).reshape(n, 3 * n_rest)
        columns = {
            "x": self.means[:, 0],
            "y": self.means[:, 1],
            "z": self.means[:, 2],
            "nx": torch.zeros(n),
            "ny": torch.zeros(n),
            "nz": torch.zeros(n),
        }
        columns.update({f"f_dc_{i}": self.sh_dc[:, i] for i in range(3)})
        columns.update({f"f_rest_{i}": rest[:, i] for i in range(3 * n_rest)})
        columns["opacity"] = self.opacity_logits
        columns.update({f"scale_{i}": self.log_scales[:, i] for i in range(3)})
        columns.update({f"rot_{i}": self.quats[:, i] for i in range(4)})
        vertex = np.empty(n, dtype=[(name, "f4") for name in columns])
        for name, value in columns.items():
            vertex[name] = value.detach().cpu().numpy()
        with atomic_open(path) as f:
            PlyData([PlyElement.describe(vertex, "vertex")]).write(f)

    @classmethod
    def load_ply(cls, path: str | Path) -> GaussianModel:
        """Read a standard 3DGS PLY (as written by save_ply, 3DGS, GoF or gsplat)."""
        from plyfile import PlyData

        path = Path(path)
        if not path.is_file():
            raise InputError("PLY file not found", path)
        try:
            vertex = PlyData.read(str(path))["vertex"]
        except Exception as exc:  # plyfile raises several types for corrupt files
            raise InputError(f"not a readable PLY with a 'vertex' element ({exc})", path) from None
        names = set(vertex.data.dtype.names)
        required = ["x", "y", "z", "opacity"] + [f"f_dc_{i}" for i in range(3)]
        required += [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
        missing = [r for r in required if r not in names]
        if missing:
            raise InputError(f"not a 3DGS PLY: missing properties {missing}", path)

        def col(name: str) -> torch.Tensor:
            return torch.from_numpy(np.asarray(vertex[name], dtype=np.float32))

        n_rest3 = len([nm for nm in names if nm.startswith("f_rest_")])
        if n_rest3 % 3:
            raise InputError(f"{n_rest3} f_rest properties is not a multiple of 3", path)
        n = len(vertex.data)
        rest = torch.stack([col(f"f_rest_{i}") for i in range(n_rest3)], 1) if n_rest3 else None
        sh_rest = (
            rest.reshape(n, 3, n_rest3 // 3).transpose(1, 2)
            if rest is not None
            else torch.zeros(n, 0, 3)
        )
        try:
            return cls(
                torch.stack([col("x"), col("y"), col("z")], 1),
                torch.stack([col(f"scale_{i}") for i in range(3)], 1),
                torch.stack([col(f"rot_{i}") for i in range(4)], 1),
                col("opacity"),
                torch.stack([col(f"f_dc_{i}") for i in range(3)], 1),
                sh_rest.contiguous(),
            )
        except ValueError as exc:
            raise InputError(str(exc), path) from None

    # --- safetensors ---------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        """Named tensors for a safetensors checkpoint (prefix 'gaussians.')."""
        return {f"gaussians.{k}": v.detach().contiguous() for k, v in self.named_parameters()}

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> GaussianModel:
        keys = ["means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest"]
        return cls(*(tensors[f"gaussians.{k}"] for k in keys))
