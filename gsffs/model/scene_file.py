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
  argmax of its soft assignment to the prototypes), the coarse stride and working downscale
  the labels were made at and, optionally, the mapping views (:class:`MapViews`: the poses
  and intrinsics of the mapping cameras and the scene's median camera distance, so that
  retrieval and refinement need no data folder; no image, no image name).
  :class:`PrivateScene` renders label maps and refuses RGB or feature rendering. The
  query-side nets (2D encoders and segmentation heads) are NOT in it: they go to a file of
  their own (``gsffs.model.query_nets``), the clients' part, so that whoever holds the map
  does not also hold the means to read its labels.

Both kinds answer the same questions, so that localization, rendering and the audit need not
ask which one they hold: ``splats()`` (the Gaussians ready for ``rasterize``, 3D filter
applied), ``levels``, ``level_channels(level)`` (per-Gaussian features of a full model,
one-hot labels of a private one) and ``downscale``. ``load_model`` reads
either; ``SceneModel.load`` / ``PrivateScene.load`` insist on one kind.

A file may come from someone else, so it is validated whole before any model is built from
it (:func:`validate_scene`, :func:`validate_private`: the schema of each kind, run by
``gsffs.model.validate``): a wrong shape, dtype, metadata type, missing or extra tensor or a
bad value is one ``InputError`` naming the file and the problem.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from gsffs.checkpoint import load_checkpoint, read_checkpoint_meta, save_checkpoint
from gsffs.configs import from_dict
from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.model.encoders import EncoderConfig, FeatureEncoders
from gsffs.model.feature_field import FeatureConfig, FeatureField
from gsffs.model.gaussians import MAX_SH_DEGREE, GaussianModel
from gsffs.model.query_nets import (
    ENCODER_RULES,
    LEVELS,
    NETS_KIND,
    QueryNets,
    encoders_from_config,
    nets_path,
)
from gsffs.model.validate import (
    FLOAT,
    INT,
    MetaSpec,
    Rule,
    TensorSpec,
    Validator,
    above,
    at_least,
    class_labels,
    finite,
    no_zero_rows,
    non_negative,
    one_of,
    positive,
    rigid_transforms,
    within,
)
from gsffs.render import RenderOutput, apply_3d_filter, rasterize

if TYPE_CHECKING:
    from gsffs.data import Scene

SCENE_KIND = "gsffs.scene"
PRIVATE_KIND = "gsffs.private_scene"
# The only metadata a private scene file carries (gsffs.audit.storage checks it).
PRIVATE_META_KEYS = (
    "kind",
    "levels",
    "num_classes",
    "coarse_stride",
    "num_gaussians",
    "downscale",
    "median_camera_distance",
    "render_mode",
)
GEOMETRY_KEYS = ("geometry.means", "geometry.scales", "geometry.quats", "geometry.opacities")
VIEW_KEYS = ("views.w2c", "views.intrinsics")  # the mapping cameras (MapViews)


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
    return byte_class(name, levels) is not None


@dataclass(frozen=True)
class MapViews:
    """The mapping cameras of a scene: where localization starts from and what bounds it.

    A private scene stores them so that a server localizes from the file alone: retrieval
    compares a query's label maps with label maps rendered at these poses, the refinement
    starts at the retrieved ones and scales its steps by ``distance``. They are geometry (the
    path the mapping camera took), not appearance, and carry no image name.
    """

    w2c: np.ndarray  # [M, 4, 4] float64, world to camera
    cameras: list[PinholeCamera]  # at the working resolution
    distance: float  # the scene's median camera distance (Scene.scale_facts)

    def __len__(self) -> int:
        return len(self.cameras)

    @classmethod
    def from_scene(cls, scene: Scene) -> MapViews:
        """The mapping split of ``scene`` (all its images when it has no split)."""
        idx = scene.split("mapping") or list(range(len(scene)))
        return cls(
            np.asarray(scene.w2c[idx], dtype=np.float64),
            [scene.cameras[i] for i in idx],
            float(scene.scale_facts()["median_camera_distance"]),
        )

    def tensors(self) -> dict[str, torch.Tensor]:
        k = [[c.fx, c.fy, c.cx, c.cy, c.width, c.height] for c in self.cameras]
        return {
            "views.w2c": torch.from_numpy(np.ascontiguousarray(self.w2c, dtype=np.float64)),
            "views.intrinsics": torch.tensor(k, dtype=torch.float64).reshape(-1, 6),
        }

    @classmethod
    def from_tensors(cls, tensors: dict, distance: float) -> MapViews:
        k = tensors["views.intrinsics"].double().numpy()
        cameras = [PinholeCamera(*map(float, r[:4]), int(r[4]), int(r[5])) for r in k]
        return cls(tensors["views.w2c"].double().numpy(), cameras, float(distance))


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

    def private(self, views: MapViews | None = None) -> PrivateScene:
        """The private scene of this model, in memory (what ``export_private`` writes)."""
        tensors, meta = private_tensors(self, views)
        return PrivateScene.from_tensors(tensors, meta, self.path)

    def query_nets(self, levels: Sequence[str] | None = None) -> QueryNets:
        """The query-side nets of its private scene (what ``export_private`` writes beside it),
        labelling ``levels`` (default: all the model's; a private scene of fewer levels gets
        nets that label those only, so its clients send no more than the map holds)."""
        if self.features is None:
            raise InputError(
                "this model has no feature field (train the joint phase: gsffs train --stage all)",
                self.path,
            )
        self.features.sync_prototype_heads()  # No SOpt: the query side assigns to these
        return QueryNets(
            self.features.encoders,
            list(self.levels) if levels is None else list(levels),
            int(self.features.cfg.num_classes),
            self.downscale,
            self.path,
        )


@dataclass
class PrivateScene:
    """Geometry + one label per Gaussian per level (the query-side nets are a file apart)."""

    means: torch.Tensor
    scales: torch.Tensor
    quats: torch.Tensor
    opacities: torch.Tensor
    labels: dict[str, torch.Tensor]  # level -> [N] int64
    num_classes: int
    coarse_stride: int  # of the encoders the labels were made for: the coarse level's pixels
    path: Path
    downscale: float = 1.0
    views: MapViews | None = None  # the mapping cameras, where the file holds them
    render_mode: str = "ewa"  # the rasterizer mode the geometry was trained with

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
        validate_private(tensors, meta, path)
        levels = list(meta["levels"])
        # float32 whatever float type the file used: rasterize takes one dtype for all
        return cls(
            tensors["geometry.means"].float(),
            tensors["geometry.scales"].float(),
            tensors["geometry.quats"].float(),
            tensors["geometry.opacities"].float(),
            {lv: tensors[f"labels.{lv}"].long() for lv in levels},
            int(meta["num_classes"]),
            int(meta["coarse_stride"]),
            path,
            # files written before the downscale was recorded were localized at native size
            float(meta.get("downscale", 1.0)),
            MapViews.from_tensors(tensors, meta["median_camera_distance"])
            if "views.w2c" in tensors
            else None,
            # files written before the mode was recorded were localized with EWA
            str(meta.get("render_mode", "ewa")),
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
            *self.splats(),
            self.level_channels(level),
            w2c,
            camera,
            n_threads=n_threads,
            mode=self.render_mode,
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
    validate_scene(tensors, meta, file)
    gaussians = GaussianModel.from_tensors(tensors)
    features = FeatureField.from_tensors(tensors, meta["features"]) if "features" in meta else None
    filter_3d = tensors["filter_3d"].float() if "filter_3d" in tensors else None
    return SceneModel(gaussians, filter_3d, meta, file, features)


def load_query_nets(path: str | Path) -> QueryNets:
    """The query-side nets at ``path``: a nets file; a private map (its
    ``NAME.nets.safetensors`` beside it); or a run folder / full scene file (its own)."""
    file = resolve_model_path(path)
    kind = read_checkpoint_meta(file).get("kind")
    if kind == NETS_KIND:
        return QueryNets.load(file)
    if kind == PRIVATE_KIND:
        return QueryNets.load(nets_path(file))
    model = load_model(file)
    return model.query_nets()


@torch.no_grad()
def private_tensors(
    model: SceneModel, views: MapViews | None = None, levels: Sequence[str] | None = None
) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors and metadata of the private scene of a trained feature model, with the
    mapping ``views`` where given, keeping the labels of ``levels`` (default: all the model's;
    fewer levels leak less and localize with those alone)."""
    if model.features is None:
        raise InputError(
            "this model has no feature field (train the joint phase: gsffs train --stage all)",
            model.path,
        )
    kept = list(model.levels) if not levels else list(dict.fromkeys(levels))
    if [lv for lv in kept if lv not in model.levels]:
        raise InputError(f"private levels must be among {list(model.levels)}, got {kept}")
    splats = model.splats()
    tensors = {
        "geometry.means": splats.means.contiguous(),
        "geometry.scales": splats.scales.contiguous(),
        "geometry.quats": splats.quats.contiguous(),
        "geometry.opacities": splats.opacities.contiguous(),
    }
    field = model.features
    for lv in kept:
        labels = field.prototypes[lv].hard_labels(model.level_channels(lv))
        tensors[f"labels.{lv}"] = labels.to(torch.int32).contiguous()
    meta = {
        "kind": PRIVATE_KIND,
        "levels": kept,
        "num_classes": field.cfg.num_classes,
        "coarse_stride": int(field.encoders.coarse_stride),
        "num_gaussians": len(model.gaussians),
        "downscale": model.downscale,
        "render_mode": model.render_mode,
    }  # no source path: a shared scene file should not tell where or by whom it was built
    if views is not None:
        tensors.update(views.tensors())
        meta["median_camera_distance"] = views.distance
    return tensors, meta


# What each tensor of a private scene file is, for the storage report and audit.
BYTE_CLASSES = {
    "geometry": "centers, scales, rotations, opacities of the Gaussians",
    "labels": "one integer label per Gaussian per level",
    "views": "poses and intrinsics of the mapping cameras",
}


def byte_class(name: str, levels: list[str]) -> str | None:
    """The class (a key of ``BYTE_CLASSES``) of a private scene's tensor; None: not allowed."""
    if name in GEOMETRY_KEYS:
        return "geometry"
    if name in {f"labels.{lv}" for lv in levels}:
        return "labels"
    if name in VIEW_KEYS:
        return "views"
    return None


def bytes_by_class(tensors: dict[str, torch.Tensor], levels: list[str]) -> dict[str, int]:
    """Bytes of tensor data per class ("other" for tensors no class admits)."""
    out = dict.fromkeys(BYTE_CLASSES, 0)
    for name, t in tensors.items():
        cls = byte_class(name, levels) or "other"
        out[cls] = out.get(cls, 0) + t.numel() * t.element_size()
    return out


def export_private(
    model: SceneModel,
    path: str | Path,
    views: MapViews | None = None,
    levels: Sequence[str] | None = None,
    nets: str | Path | None = None,
) -> dict:
    """Write the private scene of a trained feature model to ``path`` (with the mapping
    ``views`` where given: a server then localizes from the file alone; the labels of
    ``levels``, default all) and its query-side nets to ``nets`` (default
    ``query_nets.nets_path(path)``, a file apart: the clients' part); returns a storage
    report."""
    tensors, meta = private_tensors(model, views, levels)
    nets_file = Path(nets) if nets is not None else nets_path(path)
    if nets_file.resolve() == Path(path).resolve():
        raise InputError("the query nets need a file of their own, not the map's", nets_file)
    save_checkpoint(path, tensors, meta)
    model.query_nets(meta["levels"]).save(nets_file)
    n = meta["num_gaussians"]
    classes = bytes_by_class(tensors, meta["levels"])
    per_gaussian = classes["geometry"] + classes["labels"]
    return {
        "full_scene_bytes": Path(model.path).stat().st_size,
        "private_scene_bytes": Path(path).stat().st_size,
        "bytes_by_class": classes,
        "private_geometry_and_labels_bytes": per_gaussian,
        "view_bytes": classes["views"],
        "nets_path": str(nets_file),
        "nets_bytes": nets_file.stat().st_size,
        "num_gaussians": n,
        "bytes_per_gaussian_private": per_gaussian / max(n, 1),
        "bytes_per_gaussian_full": Path(model.path).stat().st_size / max(n, 1),
    }


# ---- what a scene file must hold (checked whole before anything is built) -------------------
def _level_names(levels: list[str]) -> str | None:
    if not levels:
        return "names no levels"
    unknown = [lv for lv in levels if lv not in LEVELS]
    if unknown:
        return f"names unknown levels {unknown} (a scene has {list(LEVELS)})"
    if len(set(levels)) != len(levels):
        return f"names a level twice: {levels}"
    return None


PRIVATE_META = (
    MetaSpec("kind", "str"),
    MetaSpec("levels", "list[str]", rule=_level_names),
    MetaSpec("num_classes", "int", rule=at_least(1)),
    MetaSpec("num_gaussians", "int", rule=at_least(0)),
    MetaSpec("coarse_stride", "int", rule=at_least(1)),
    MetaSpec("downscale", "number", required=False, rule=above(0)),
    MetaSpec("median_camera_distance", "number", required=False, rule=above(0)),
    MetaSpec("render_mode", "str", required=False, rule=one_of("gof", "ewa")),
)
SCENE_META = (
    MetaSpec("kind", "str"),
    MetaSpec("render_mode", "str", required=False, rule=one_of("gof", "ewa")),
    MetaSpec("sh_degree", "int", required=False, rule=one_of(*range(MAX_SH_DEGREE + 1))),
    MetaSpec("has_features", "bool", required=False),
    MetaSpec("config", "object", required=False),
    MetaSpec("config.image_downscale", "number", required=False, rule=above(0)),
    MetaSpec("features", "object", required=False),
    MetaSpec("features.feature_config", "object"),
    MetaSpec("features.encoders", "object"),
    MetaSpec("features.triplanes", "object", required=False),
    MetaSpec("iteration", "int", required=False),
    MetaSpec("extent", "number?", required=False),
    MetaSpec("data", "str", required=False),
)
FEATURE_RULES: dict[str, Rule] = {
    "levels": _level_names,
    "dim": at_least(1),
    "num_classes": at_least(1),
    "coarse_resolution": at_least(2),
    "fine_resolution": at_least(2),
}


def _private_geometry() -> list[TensorSpec]:
    """Activated, the 3D filter folded in: what ``rasterize`` takes as it is."""
    return [
        TensorSpec("geometry.means", FLOAT, ("N", 3), (finite,)),
        TensorSpec("geometry.scales", FLOAT, ("N", 3), (finite, positive("stored linear"))),
        TensorSpec("geometry.quats", FLOAT, ("N", 4), (finite, no_zero_rows("quaternion"))),
        TensorSpec("geometry.opacities", FLOAT, ("N",), (finite, within(0, 1, "activated"))),
    ]


def _map_views() -> list[TensorSpec]:
    """The optional mapping cameras (``MapViews``): poses and pinhole intrinsics."""
    return [
        TensorSpec("views.w2c", FLOAT, ("M", 4, 4), (finite, rigid_transforms), False),
        TensorSpec(
            "views.intrinsics",
            FLOAT,
            ("M", 6),
            (finite, positive("fx, fy, cx, cy, width, height")),
            False,
            note="fx, fy, cx, cy, width, height",
        ),
    ]


def _scene_gaussians() -> list[TensorSpec]:
    """Unconstrained parameters (log-scales, opacity logits): any finite value is valid; raw
    quaternions are normalised when used, so only an all-zero one is not."""
    return [
        TensorSpec("gaussians.means", FLOAT, ("N", 3), (finite,)),
        TensorSpec("gaussians.log_scales", FLOAT, ("N", 3), (finite,)),
        TensorSpec("gaussians.quats", FLOAT, ("N", 4), (finite, no_zero_rows("quaternion"))),
        TensorSpec("gaussians.opacity_logits", FLOAT, ("N",), (finite,)),
        TensorSpec("gaussians.sh_dc", FLOAT, ("N", 3), (finite,)),
        TensorSpec("gaussians.sh_rest", FLOAT, ("N", "S", 3), (finite,)),
        TensorSpec("filter_3d", FLOAT, ("N",), (finite, non_negative("3D filter sizes")), False),
    ]


def validate_private(tensors: dict[str, torch.Tensor], meta: dict, path: str | Path | None) -> None:
    """Everything a private scene must hold and nothing more; else one InputError."""
    v = Validator(path)
    if "encoders" in meta or any(name.startswith("encoders.") for name in tensors):
        # gsffs before the map and its nets were split wrote them into one file
        raise InputError(
            "this private scene holds the query-side nets (encoder weights): a private map "
            "holds geometry and labels only; export it again with gsffs export-private, which "
            "writes the nets to a file of their own (NAME.nets.safetensors)",
            path,
        )
    v.meta(meta, PRIVATE_META)
    extra_meta = sorted(set(meta) - set(PRIVATE_META_KEYS))
    if extra_meta:
        v.add(
            f"metadata a private scene must not hold: {extra_meta} (only {list(PRIVATE_META_KEYS)})"
        )
    v.done()
    k, levels = meta["num_classes"], meta["levels"]
    v.symbols["N"] = (meta["num_gaussians"], "metadata num_gaussians")
    specs = _private_geometry() + _map_views()
    specs += [TensorSpec(f"labels.{lv}", INT, ("N",), (class_labels(k),)) for lv in levels]
    held = [key in tensors for key in VIEW_KEYS] + ["median_camera_distance" in meta]
    if any(held) and not all(held):
        v.add(
            "the mapping views need all of tensors 'views.w2c', 'views.intrinsics' and metadata "
            "'median_camera_distance'"
        )
        v.done()

    def unexpected(names: list[str]) -> str:
        return (
            f"holds tensors a private scene must not hold: {names[:5]} (only geometry, one "
            "label per Gaussian per level and the mapping cameras)"
        )

    v.tensors(tensors, specs, unexpected)


def validate_scene(tensors: dict[str, torch.Tensor], meta: dict, path: str | Path | None) -> None:
    """Everything a full scene file must hold and nothing more; else one InputError."""
    v = Validator(path)
    v.meta(meta, SCENE_META)
    has = meta.get("has_features")
    if isinstance(has, bool) and has != ("features" in meta):
        entry = "no 'features' entry" if has else "a 'features' entry"
        v.add(f"metadata 'has_features' is {str(has).lower()}, but the metadata has {entry}")
    v.done()
    specs = _scene_gaussians()
    v.choices["S"] = tuple((d + 1) ** 2 - 1 for d in range(MAX_SH_DEGREE + 1))
    if "sh_degree" in meta:
        d = meta["sh_degree"]
        v.symbols["S"] = ((d + 1) ** 2 - 1, f"metadata sh_degree {d}")
    levels: list[str] = []
    if "features" in meta:
        where = "features.feature_config"
        v.config(FeatureConfig, meta["features"]["feature_config"], where, FEATURE_RULES)
        v.config(EncoderConfig, meta["features"]["encoders"], "features.encoders", ENCODER_RULES)
        v.done()
        try:  # well typed by now; what the config classes still refuse is the file's problem
            cfg = from_dict(FeatureConfig, meta["features"]["feature_config"])
            enc = EncoderConfig.from_dict(meta["features"]["encoders"])
        except InputError as exc:
            raise InputError(f"metadata 'features': {exc.problem}", path) from None
        for key in ("dim", "num_classes"):
            if getattr(enc, key) != getattr(cfg, key):
                v.add(
                    f"metadata 'features.encoders.{key}' is {getattr(enc, key)}, but "
                    f"'{where}.{key}' is {getattr(cfg, key)}"
                )
        specs += v.module(
            "encoders.",
            lambda: encoders_from_config(meta["features"]["encoders"]),
            "features.encoders",
        )
        v.done()
        levels = list(cfg.levels)
        v.symbols["D"] = (cfg.dim, f"metadata {where}.dim")
        v.symbols["K"] = (cfg.num_classes, f"metadata {where}.num_classes")
        for lv in levels:
            r = f"R_{lv}"
            v.symbols[r] = (getattr(cfg, f"{lv}_resolution"), f"metadata {where}.{lv}_resolution")
            tp, pr = f"triplane_{lv}.", f"prototypes_{lv}."
            specs += [
                TensorSpec(tp + "planes", FLOAT, (3, "D", r, r), (finite,)),
                # files written before the spelling was unified say "box_centre"
                TensorSpec(tp + "box_center", FLOAT, (3,), (finite,), aliases=(tp + "box_centre",)),
                TensorSpec(tp + "box_half_size", FLOAT, (3,), (finite, positive("a box size"))),
                TensorSpec(pr + "features", FLOAT, ("K", "D"), (finite,)),
                TensorSpec(pr + "labels", INT, ("N",), (class_labels(cfg.num_classes),)),
            ]
    what = f"levels {levels}" if levels else "no feature field"
    v.tensors(
        tensors, specs, lambda names: f"holds unexpected tensors {names[:5]} (a scene with {what})"
    )
