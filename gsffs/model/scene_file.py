"""Trained scenes as files: the full scene model and the privacy-preserving scene, one loader.

Two kinds of file, both safetensors + JSON (``gsffs.checkpoint``), told apart by the
metadata's ``kind``:

* ``gsffs.scene`` (``RUN/model/scene.safetensors``, written by training): the Gaussians with
  their SH colours, the 3D filter and, once the joint phase has run, the feature field
  (triplanes, 2D encoders, prototypes). :class:`SceneModel`.
* ``gsffs.private_scene`` (``gsffs export-private``; paper sec. 4, "GSFFs-PR Privacy"):
  everything that carries appearance is dropped: SH colours, the triplane feature field, the
  prototypes and the per-Gaussian features. What remains is geometry (centers, scales,
  rotations, opacities, with the 3D filter folded into scales and opacities so no
  camera-derived quantity is stored), ONE integer label per Gaussian per level (the hard
  argmax of its soft assignment to the prototypes), the weights of the 2D encoders and
  segmentation heads that the query side runs, and the working downscale.
  :class:`PrivateScene` renders label maps and refuses RGB or feature rendering.

Both kinds answer the same questions, so that localization, rendering and the audit need not
ask which one they hold: ``splats()`` (the Gaussians ready for ``rasterize``, 3D filter
applied), ``levels``, ``level_channels(level)`` (per-Gaussian features of a full model,
one-hot labels of a private one), ``encoders`` and ``downscale``. ``load_model`` reads
either; ``SceneModel.load`` / ``PrivateScene.load`` insist on one kind.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import torch

from gsffs.checkpoint import load_checkpoint, read_checkpoint_meta, save_checkpoint
from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.model.encoders import FeatureEncoders
from gsffs.model.feature_field import FeatureField
from gsffs.model.gaussians import GaussianModel
from gsffs.render import RenderOutput, apply_3d_filter, rasterize

SCENE_KIND = "gsffs.scene"
PRIVATE_KIND = "gsffs.private_scene"
# The only metadata a private scene file carries (gsffs.audit.storage checks it).
PRIVATE_META_KEYS = ("kind", "levels", "num_classes", "encoders", "num_gaussians", "downscale")
GEOMETRY_KEYS = ("geometry.means", "geometry.scales", "geometry.quats", "geometry.opacities")


class PrivacyError(RuntimeError):
    """A private scene was asked for something it deliberately does not hold."""


class Splats(NamedTuple):
    """Gaussians as ``rasterize`` takes them: ``rasterize(*splats, channels, w2c, camera)``.

    Detached, unit quaternions, the 3D filter already folded into scales and opacities.
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor


def allowed_private_tensor(name: str, levels: list[str]) -> bool:
    """The only tensors a private scene file may hold."""
    return (
        name in GEOMETRY_KEYS
        or name in {f"labels.{lv}" for lv in levels}
        or name.startswith("encoders.")
    )


@dataclass
class SceneModel:
    """A trained scene: Gaussians, 3D filter, and the feature field once the joint phase ran."""

    gaussians: GaussianModel
    filter_3d: torch.Tensor | None
    meta: dict
    path: Path
    features: FeatureField | None = None

    @classmethod
    def load(cls, path: str | Path) -> SceneModel:
        """The full scene model of a run folder or scene file (a private scene is refused)."""
        model = load_model(path)
        if isinstance(model, PrivateScene):
            raise InputError(
                "this is a private scene (geometry and labels only): it supports --mode "
                "privacy only",
                model.path,
            )
        return model

    @property
    def render_mode(self) -> str:
        """The rasterizer mode the scene was trained with ("gof" or "ewa")."""
        return self.meta.get("render_mode", "ewa")

    @property
    def downscale(self) -> float:
        """The working resolution it was trained at: native size / this."""
        return float(self.meta.get("config", {}).get("image_downscale", 1.0))

    @property
    def levels(self) -> list[str]:
        """The feature levels ("coarse", "fine"); none before the joint phase."""
        return [] if self.features is None else list(self.features.cfg.levels)

    @property
    def encoders(self) -> FeatureEncoders | None:
        return None if self.features is None else self.features.encoders

    @torch.no_grad()
    def splats(self) -> Splats:
        g = self.gaussians
        scales, opacities = g.scales.detach(), g.opacities.detach()
        if self.filter_3d is not None:
            scales, opacities = apply_3d_filter(scales, opacities, self.filter_3d.detach())
        return Splats(g.means.detach(), g.unit_quats.detach(), scales, opacities)

    @torch.no_grad()
    def level_channels(self, level: str) -> torch.Tensor:
        """Per-Gaussian features [N, D] of one level (the triplane encoding of each Gaussian)."""
        if self.features is None:
            raise InputError(
                "this model has no feature field (train the joint phase: gsffs train --stage all)",
                self.path,
            )
        g = self.gaussians
        return self.features.gaussian_features(level, g.means, g.scales, g.unit_quats).detach()

    @torch.no_grad()
    def colors(self, camera_center: torch.Tensor) -> torch.Tensor:
        """RGB [N, 3] of every Gaussian seen from ``camera_center`` (its SH colours)."""
        return self.gaussians.colors(camera_center).detach()

    def private(self) -> PrivateScene:
        """The private scene of this model, in memory (what ``export_private`` writes)."""
        tensors, meta = private_tensors(self)
        return PrivateScene.from_tensors(tensors, meta, self.path)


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
    downscale: float = 1.0

    @classmethod
    def load(cls, path: str | Path) -> PrivateScene:
        """A private scene file (from ``gsffs export-private``); anything else is refused."""
        path = Path(path)
        if path.is_dir():
            raise InputError("expected a private scene file (from gsffs export-private)", path)
        tensors, meta = load_checkpoint(path)
        return cls.from_tensors(tensors, meta, path)

    @classmethod
    def from_tensors(cls, tensors: dict, meta: dict, path: Path) -> PrivateScene:
        if meta.get("kind") != PRIVATE_KIND:
            raise InputError(f"not a private scene file (kind={meta.get('kind')!r})", path)
        levels = list(meta["levels"])
        extra = [k for k in tensors if not allowed_private_tensor(k, levels)]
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
            # files written before the downscale was recorded were localized at native size
            float(meta.get("downscale", 1.0)),
        )

    @property
    def levels(self) -> list[str]:
        return list(self.labels)

    def splats(self) -> Splats:
        return Splats(self.means, self.quats, self.scales, self.opacities)

    def level_channels(self, level: str) -> torch.Tensor:
        """One-hot labels [N, K] of one level: what a label render blends."""
        return torch.nn.functional.one_hot(self.labels[level], self.num_classes).float()

    def render_labels(
        self, level: str, w2c: torch.Tensor, camera: PinholeCamera, n_threads: int | None = None
    ) -> RenderOutput:
        """Alpha-blended one-hot labels S3D [H, W, K] at a pose (differentiable in the pose)."""
        return rasterize(
            *self.splats(), self.level_channels(level), w2c, camera, n_threads=n_threads
        )

    def render_rgb(self, *args, **kwargs):
        raise PrivacyError(f"{self.path}: a private scene holds no colour and cannot render RGB")

    def render_features(self, *args, **kwargs):
        raise PrivacyError(f"{self.path}: a private scene holds no features and cannot render them")


def resolve_model_path(path: str | Path) -> Path:
    """A run folder or a scene file -> the scene file's path."""
    path = Path(path)
    if path.is_dir():
        candidate = path / "model" / "scene.safetensors"
        if not candidate.is_file():
            raise InputError(
                "no trained model here (expected model/scene.safetensors; did training finish?)",
                path,
            )
        return candidate
    if not path.is_file():
        raise InputError("model not found", path)
    return path


def load_model(path: str | Path) -> SceneModel | PrivateScene:
    """A run folder or scene file -> SceneModel; a private scene file -> PrivateScene."""
    file = resolve_model_path(path)
    kind = read_checkpoint_meta(file).get("kind")
    if kind == PRIVATE_KIND:
        return PrivateScene.load(file)
    if kind != SCENE_KIND:
        raise InputError(f"not a gsffs scene file (kind={kind!r})", file)
    tensors, meta = load_checkpoint(file)
    try:
        gaussians = GaussianModel.from_tensors(tensors)
    except KeyError as exc:
        raise InputError(f"scene file lacks tensor {exc}", file) from None
    features = FeatureField.from_tensors(tensors, meta["features"]) if "features" in meta else None
    return SceneModel(gaussians, tensors.get("filter_3d"), meta, file, features)


@torch.no_grad()
def private_tensors(model: SceneModel) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors and metadata of the private scene of a trained feature model."""
    if model.features is None:
        raise InputError(
            "this model has no feature field (train the joint phase: gsffs train --stage all)",
            model.path,
        )
    splats = model.splats()
    tensors = {
        "geometry.means": splats.means.contiguous(),
        "geometry.scales": splats.scales.contiguous(),
        "geometry.quats": splats.quats.contiguous(),
        "geometry.opacities": splats.opacities.contiguous(),
    }
    field = model.features
    for lv in model.levels:
        labels = field.prototypes[lv].hard_labels(model.level_channels(lv))
        tensors[f"labels.{lv}"] = labels.to(torch.int32).contiguous()
    tensors.update({f"encoders.{k}": v for k, v in field.encoders.tensors().items()})
    meta = {
        "kind": PRIVATE_KIND,
        "levels": model.levels,
        "num_classes": field.cfg.num_classes,
        "encoders": field.encoders.config,
        "num_gaussians": len(model.gaussians),
        "downscale": model.downscale,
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
