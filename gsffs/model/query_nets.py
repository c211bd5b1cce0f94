"""The query-side nets of a private scene, as their own file: what a client runs, apart from
what the server keeps.

GSFFs-PR Privacy splits a scene in two. The private map (``gsffs.model.scene_file``,
``PrivateScene``) is geometry and one label per Gaussian per level, and is what a server
stores. The nets that turn a query image into label maps (the 2D encoders and their
segmentation heads, or the prototypes a No-SOpt head assigns to) are what a client holds:
they are trained on the scene's images, and whoever holds them can map any image into the
scene's label space, so a map file that shipped them would hand every holder of the map the
key to reading its labels as a colour code (``benchmarks/results/privacy_audit_rooms``).
The file here, ``gsffs.query_nets`` (written by ``gsffs export-private`` beside the map as
``NAME.nets.safetensors``), holds those weights and the conventions that tie them to the map:
the levels, the class count, the coarse stride and the working downscale.

The service's client bundle (``gsffs.service.wire``) is this file with the scene id and the
wire version added; :func:`validate_query_nets` checks both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from gsffs.checkpoint import load_checkpoint, save_checkpoint
from gsffs.errors import InputError
from gsffs.model.encoders import EncoderConfig, FeatureEncoders
from gsffs.model.validate import MetaSpec, Rule, Validator, above, at_least, each, one_of

if TYPE_CHECKING:  # the map's module imports this one
    from gsffs.model.scene_file import PrivateScene

NETS_KIND = "gsffs.query_nets"
NETS_SUFFIX = ".nets.safetensors"
LEVELS = ("coarse", "fine")  # the encoders have one head each

ENCODER_RULES: dict[str, Rule] = {
    "backbone": one_of("conv", "dinov2"),
    "dim": at_least(1),
    "num_classes": at_least(1),
    "proj_dim": at_least(1),
    "conv_dims": each(at_least(1)),
    "conv_depths": each(at_least(0)),
    "fine_width": at_least(1),
    "head_hidden": at_least(1),
    "head": one_of("learned", "prototypes"),
}

NETS_META = (
    MetaSpec("kind", "str"),
    MetaSpec("encoders", "object"),
    MetaSpec("levels", "list[str]"),
    MetaSpec("num_classes", "int", rule=at_least(1)),
    MetaSpec("coarse_stride", "int", rule=at_least(1)),
    MetaSpec("downscale", "number", rule=above(0)),
)


def encoders_from_config(config: dict) -> FeatureEncoders:
    """The encoders ``FeatureEncoders.from_tensors`` builds before it loads the weights."""
    cfg = EncoderConfig.from_dict(config)
    if cfg.backbone == "dinov2" and cfg.dinov2_config is None:
        raise InputError("backbone 'dinov2' needs 'dinov2_config' (the saved model's config)")
    return FeatureEncoders(cfg, _weights_from_tensors=True)


def nets_path(map_path: str | Path) -> Path:
    """Where ``gsffs export-private`` puts the nets of the map ``map_path``:
    ``DIR/NAME.safetensors`` -> ``DIR/NAME.nets.safetensors``."""
    p = Path(map_path)
    stem = p.name[: -len(".safetensors")] if p.name.endswith(".safetensors") else p.stem
    return p.with_name(stem + NETS_SUFFIX)


@dataclass
class QueryNets:
    """A scene's query-side nets and the conventions that tie them to its private map."""

    encoders: FeatureEncoders
    levels: list[str]
    num_classes: int
    downscale: float  # working resolution = native size / downscale
    path: Path | None = None

    @property
    def coarse_stride(self) -> int:
        return int(self.encoders.coarse_stride)

    def tensors_and_meta(self) -> tuple[dict[str, torch.Tensor], dict]:
        tensors = {f"encoders.{k}": v for k, v in self.encoders.tensors().items()}
        meta = {
            "kind": NETS_KIND,
            "encoders": self.encoders.config,
            "levels": list(self.levels),
            "num_classes": int(self.num_classes),
            "coarse_stride": self.coarse_stride,
            "downscale": float(self.downscale),
        }
        return tensors, meta

    def save(self, path: str | Path) -> None:
        """Write the nets file (atomically: ``save_checkpoint``)."""
        save_checkpoint(path, *self.tensors_and_meta())

    @classmethod
    def load(cls, path: str | Path) -> QueryNets:
        """A nets file (from ``gsffs export-private``), validated whole first."""
        path = Path(path)
        if not path.is_file():
            raise InputError(
                "query nets file not found (gsffs export-private writes NAME.nets.safetensors "
                "beside the private map)",
                path,
            )
        tensors, meta = load_checkpoint(path)
        return cls.from_tensors(tensors, meta, path)

    @classmethod
    def from_tensors(
        cls,
        tensors: dict[str, torch.Tensor],
        meta: dict,
        path: Path | None,
        kind: str = NETS_KIND,
        extra_meta: Sequence[MetaSpec] = (),
    ) -> QueryNets:
        validate_query_nets(tensors, meta, path, kind, extra_meta)
        enc = {k[len("encoders.") :]: t for k, t in tensors.items()}
        encoders = FeatureEncoders.from_tensors(meta["encoders"], enc).eval()
        if encoders.coarse_stride != meta["coarse_stride"]:
            raise InputError(
                f"the nets' coarse stride is {encoders.coarse_stride}, the metadata says "
                f"{meta['coarse_stride']}",
                path,
            )
        return cls(
            encoders, list(meta["levels"]), int(meta["num_classes"]), float(meta["downscale"]), path
        )

    def check_matches(self, private: PrivateScene) -> None:
        """Raise unless these nets label queries the way ``private`` (a ``PrivateScene``)
        labels its Gaussians: same classes, stride and resolution, every map level headed."""
        problems = []
        if self.num_classes != private.num_classes:
            problems.append(f"{self.num_classes} classes, the map {private.num_classes}")
        if self.coarse_stride != private.coarse_stride:
            problems.append(f"coarse stride {self.coarse_stride}, the map {private.coarse_stride}")
        if abs(self.downscale - private.downscale) > 1e-9 * max(1.0, private.downscale):
            problems.append(f"downscale {self.downscale}, the map {private.downscale}")
        missing = [lv for lv in private.levels if lv not in self.levels]
        if missing:
            problems.append(f"no head for the map's levels {missing}")
        if problems:
            raise InputError(
                f"these query nets are not the map {private.path}'s: " + "; ".join(problems),
                self.path,
            )


def validate_query_nets(
    tensors: dict[str, torch.Tensor],
    meta: dict,
    path: Path | None,
    kind: str = NETS_KIND,
    extra_meta: Sequence[MetaSpec] = (),
) -> None:
    """The metadata, encoder config and every tensor's shape and dtype of a nets file (or of
    a client bundle: ``kind`` and ``extra_meta`` its own), and nothing beyond the nets."""
    if meta.get("kind") != kind:
        raise InputError(f"not a gsffs query nets file (kind={meta.get('kind')!r})", path)
    v = Validator(path)
    v.meta(meta, (*NETS_META, *extra_meta))
    v.done()
    if not meta["levels"] or any(lv not in LEVELS for lv in meta["levels"]):
        v.add(f"metadata 'levels' must name some of {list(LEVELS)}, got {meta['levels']}")
    v.config(EncoderConfig, meta["encoders"], "encoders", ENCODER_RULES)
    v.done()
    enc_k = meta["encoders"].get("num_classes", EncoderConfig.num_classes)
    if enc_k != meta["num_classes"]:
        k = meta["num_classes"]
        v.add(f"metadata 'encoders.num_classes' is {enc_k}, but 'num_classes' is {k}")
    specs = v.module("encoders.", lambda: encoders_from_config(meta["encoders"]), "encoders")
    v.done()
    v.tensors(tensors, specs, lambda names: f"holds tensors beyond the nets: {names[:5]}")
