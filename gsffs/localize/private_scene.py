"""The privacy-preserving scene (paper sec. 4, "GSFFs-PR Privacy").

After training, everything that carries appearance is dropped: SH colours, the triplane
feature field, the prototypes and the per-Gaussian features. What remains is geometry (centers,
scales, rotations, opacities, with the 3D filter folded into scales and opacities so no
camera-derived quantity is stored) and ONE integer label per Gaussian per level, the hard
argmax of its soft assignment to the prototypes, plus the weights of the 2D encoders and
segmentation heads that the query side runs. The file is safetensors + JSON: loading it
cannot run code. ``PrivateScene`` renders label maps and refuses RGB or feature rendering.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from gsffs.checkpoint import load_checkpoint, save_checkpoint
from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.model.encoders import FeatureEncoders
from gsffs.model.scene_file import SceneModel
from gsffs.render import RenderOutput, apply_3d_filter, rasterize

KIND = "gsffs.private_scene"
# The only metadata a private scene file carries (gsffs.audit.storage checks it).
META_KEYS = ("kind", "levels", "num_classes", "encoders", "num_gaussians")
GEOMETRY_KEYS = ("geometry.means", "geometry.scales", "geometry.quats", "geometry.opacities")


class PrivacyError(RuntimeError):
    """A private scene was asked for something it deliberately does not hold."""


def allowed_tensor(name: str, levels: list[str]) -> bool:
    """The only tensors a private scene file may hold."""
    return (
        name in GEOMETRY_KEYS
        or name in {f"labels.{lv}" for lv in levels}
        or name.startswith("encoders.")
    )


@torch.no_grad()
def private_tensors(model: SceneModel) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors and metadata of the private scene of a trained feature model."""
    if model.features is None:
        raise InputError(
            "this model has no feature field (train the joint phase: gsffs train --stage all)",
            model.path,
        )
    g = model.gaussians
    scales, opacities = g.scales, g.opacities
    if model.filter_3d is not None:
        scales, opacities = apply_3d_filter(scales, opacities, model.filter_3d)
    tensors = {
        "geometry.means": g.means.detach().contiguous(),
        "geometry.scales": scales.detach().contiguous(),
        "geometry.quats": g.unit_quats.detach().contiguous(),
        "geometry.opacities": opacities.detach().contiguous(),
    }
    field = model.features
    levels = list(field.cfg.levels)
    for lv in levels:
        feats = field.gaussian_features(lv, g.means, g.scales, g.unit_quats)
        tensors[f"labels.{lv}"] = (
            field.prototypes[lv].hard_labels(feats).to(torch.int32).contiguous()
        )
    tensors.update({f"encoders.{k}": v for k, v in field.encoders.tensors().items()})
    meta = {
        "kind": KIND,
        "levels": levels,
        "num_classes": field.cfg.num_classes,
        "encoders": field.encoders.config,
        "num_gaussians": len(g),
    }  # no source path: a shared scene file should not tell where or by whom it was built
    return tensors, meta


def export_private(model: SceneModel, path: str | Path) -> dict:
    """Write the private scene of a trained feature model; returns a storage report."""
    tensors, meta = private_tensors(model)
    save_checkpoint(path, tensors, meta)
    n = meta["num_gaussians"]
    geometry_bytes = sum(
        t.numel() * t.element_size() for k, t in tensors.items() if not k.startswith("encoders.")
    )
    return {
        "full_scene_bytes": Path(model.path).stat().st_size,
        "private_scene_bytes": Path(path).stat().st_size,
        "private_geometry_and_labels_bytes": geometry_bytes,
        "encoder_bytes": Path(path).stat().st_size - geometry_bytes,
        "num_gaussians": n,
        "bytes_per_gaussian_private": geometry_bytes / max(n, 1),
        "bytes_per_gaussian_full": Path(model.path).stat().st_size / max(n, 1),
    }


@dataclass
class PrivateScene:
    """Geometry + one label per Gaussian per level + the query-side encoders."""

    means: torch.Tensor
    scales: torch.Tensor
    quats: torch.Tensor
    opacities: torch.Tensor
    labels: dict[str, torch.Tensor]  # level -> [N] int64
    num_classes: int
    encoders: FeatureEncoders
    path: Path

    @classmethod
    def load(cls, path: str | Path) -> PrivateScene:
        path = Path(path)
        if path.is_dir():
            raise InputError("expected a private scene file (from gsffs export-private)", path)
        tensors, meta = load_checkpoint(path)
        return cls.from_tensors(tensors, meta, path)

    @classmethod
    def from_model(cls, model: SceneModel) -> PrivateScene:
        """The private scene of a full model, in memory (what export_private would write)."""
        tensors, meta = private_tensors(model)
        return cls.from_tensors(tensors, meta, model.path)

    @classmethod
    def from_tensors(cls, tensors: dict, meta: dict, path: Path) -> PrivateScene:
        if meta.get("kind") != KIND:
            raise InputError(f"not a private scene file (kind={meta.get('kind')!r})", path)
        levels = list(meta["levels"])
        extra = [k for k in tensors if not allowed_tensor(k, levels)]
        if extra:
            raise InputError(f"private scene holds tensors it must not hold: {extra[:5]}", path)
        enc = {k[len("encoders.") :]: v for k, v in tensors.items() if k.startswith("encoders.")}
        return cls(
            tensors["geometry.means"],
            tensors["geometry.scales"],
            tensors["geometry.quats"],
            tensors["geometry.opacities"],
            {lv: tensors[f"labels.{lv}"].long() for lv in levels},
            int(meta["num_classes"]),
            FeatureEncoders.from_tensors(meta["encoders"], enc),
            path,
        )

    def one_hot(self, level: str) -> torch.Tensor:
        return torch.nn.functional.one_hot(self.labels[level], self.num_classes).float()

    def render_labels(
        self, level: str, w2c: torch.Tensor, camera: PinholeCamera, n_threads: int | None = None
    ) -> RenderOutput:
        """Alpha-blended one-hot labels S3D [H, W, K] at a pose (differentiable in the pose)."""
        return rasterize(
            self.means,
            self.quats,
            self.scales,
            self.opacities,
            self.one_hot(level),
            w2c,
            camera,
            n_threads=n_threads,
        )

    def render_rgb(self, *args, **kwargs):
        raise PrivacyError(f"{self.path}: a private scene holds no colour and cannot render RGB")

    def render_features(self, *args, **kwargs):
        raise PrivacyError(f"{self.path}: a private scene holds no features and cannot render them")
