"""The scenes a server holds: every private scene file of one folder, checked at start.

A scene's id is its file's stem (``DIR/office.safetensors`` serves scene ``office``). Each file
is validated whole by ``PrivateScene.load``; a full scene (one with appearance) is refused
with the reason, as is a private scene without its mapping cameras (the server has no data
folder to take them from). Its query-side nets, ``DIR/office.nets.safetensors`` (written by
``gsffs export-private``), are what a client downloads: the *client bundle* is made here once
from them, the nets and the conventions (:mod:`gsffs.service.wire`), nothing else. The
localizer replicas get the map alone: they refine label maps and never run the nets.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

from gsffs.errors import InputError
from gsffs.service.security import check_scene_id
from gsffs.service.wire import BUNDLE_KIND, CONVENTIONS, WIRE_VERSION, bundle_digest


@dataclass(frozen=True)
class SceneFacts:
    """What the HTTP front end knows of a scene: enough to check a request and to hand out the
    client bundle, no geometry."""

    id: str
    levels: tuple[str, ...]
    num_classes: int
    coarse_stride: int
    downscale: float
    num_gaussians: int
    num_views: int
    file_bytes: int
    bundle: bytes
    etag: str  # wire.bundle_digest of the bundle

    @property
    def descriptor_dim(self) -> int:
        """Length of a retrieval descriptor (``retrieval.label_descriptor``: 1 + 2x2 cells)."""
        return 5 * self.num_classes

    def info(self) -> dict:
        """The public summary (``GET /scenes``)."""
        return {
            "id": self.id,
            "bytes": self.file_bytes,
            "num_gaussians": self.num_gaussians,
            "levels": list(self.levels),
            "num_classes": self.num_classes,
            "coarse_stride": self.coarse_stride,
            "downscale": self.downscale,
            "mapping_views": self.num_views,
            "client_bytes": len(self.bundle),
            "nets": self.etag,
        }


@dataclass(frozen=True)
class ServedScene:
    """A private scene as loaded at start, and its facts."""

    facts: SceneFacts
    private: object  # gsffs.model.scene_file.PrivateScene (kept untyped: picklable payload)
    path: Path


def client_bundle(scene_id: str, nets) -> tuple[bytes, str]:
    """The client bundle of a scene's query nets (``gsffs.model.query_nets.QueryNets``) and
    its digest (the ETag): the nets file with the scene id, wire version and conventions."""
    from gsffs.checkpoint import save_checkpoint

    tensors, meta = nets.tensors_and_meta()
    meta = {
        **meta,
        "kind": BUNDLE_KIND,
        "wire": WIRE_VERSION,
        "scene": scene_id,
        "conventions": CONVENTIONS,
    }
    # save_checkpoint writes files only; the bytes are the file's (one format, one writer).
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bundle.safetensors"
        save_checkpoint(path, tensors, meta)
        return path.read_bytes(), bundle_digest(tensors, meta)


def load_scene_file(path: Path) -> ServedScene:
    """One private scene file, validated, with its client bundle (from the nets beside it)."""
    from gsffs.checkpoint import read_checkpoint_meta
    from gsffs.model.query_nets import QueryNets, nets_path
    from gsffs.model.scene_file import SCENE_KIND, PrivateScene

    scene_id = check_scene_id(path.stem, path)
    if read_checkpoint_meta(path).get("kind") == SCENE_KIND:
        raise InputError(
            "a full scene (it holds appearance: colours and features) is never served; "
            "serve its private scene instead (gsffs export-private)",
            path,
        )
    private = PrivateScene.load(path)
    if private.views is None:
        raise InputError(
            "this private scene holds no mapping cameras, and a server has no data folder to "
            "take them from: export it again with gsffs export-private (it stores them)",
            path,
        )
    nets = QueryNets.load(nets_path(path))
    nets.check_matches(private)
    bundle, etag = client_bundle(scene_id, nets)
    facts = SceneFacts(
        id=scene_id,
        levels=tuple(private.levels),
        num_classes=int(private.num_classes),
        coarse_stride=int(private.coarse_stride),
        downscale=float(private.downscale),
        num_gaussians=int(len(private.means)),
        num_views=len(private.views),
        file_bytes=path.stat().st_size,
        bundle=bundle,
        etag=etag,
    )
    return ServedScene(facts, private, path)


def load_scene_dir(folder: str | Path) -> dict[str, ServedScene]:
    """Every ``*.safetensors`` file of ``folder`` (hidden files and the maps' nets files
    aside) by scene id."""
    from gsffs.model.query_nets import NETS_SUFFIX

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("scene folder not found", folder)
    files = sorted(
        p
        for p in folder.glob("*.safetensors")
        if p.is_file() and not p.name.startswith(".") and not p.name.endswith(NETS_SUFFIX)
    )
    if not files:
        raise InputError("no private scene files (*.safetensors) in this folder", folder)
    return {s.facts.id: s for s in map(load_scene_file, files)}
