"""Reading a trained scene: RUN/model/scene.safetensors (Gaussians + 3D filter + JSON meta)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from gsffs.checkpoint import load_checkpoint
from gsffs.errors import InputError
from gsffs.model.feature_field import FeatureField
from gsffs.model.gaussians import GaussianModel


@dataclass
class SceneModel:
    gaussians: GaussianModel
    filter_3d: torch.Tensor | None
    meta: dict
    path: Path
    features: FeatureField | None = None  # present once the joint phase has run

    @property
    def render_mode(self) -> str:
        """The rasterizer mode the scene was trained with ("gof" or "ewa")."""
        return self.meta.get("render_mode", "ewa")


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


def load_scene_model(path: str | Path) -> SceneModel:
    """Load a trained scene from a run folder or its scene.safetensors."""
    file = resolve_model_path(path)
    tensors, meta = load_checkpoint(file)
    if meta.get("kind") == "gsffs.private_scene":
        raise InputError(
            "this is a private scene (geometry and labels only): it supports --mode privacy only",
            file,
        )
    if meta.get("kind") != "gsffs.scene":
        raise InputError(f"not a gsffs scene file (kind={meta.get('kind')!r})", file)
    try:
        gaussians = GaussianModel.from_tensors(tensors)
    except KeyError as exc:
        raise InputError(f"scene file lacks tensor {exc}", file) from None
    features = FeatureField.from_tensors(tensors, meta["features"]) if "features" in meta else None
    return SceneModel(gaussians, tensors.get("filter_3d"), meta, file, features)
