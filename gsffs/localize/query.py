"""What a client sends in privacy mode: the label maps of its query, never the image.

The client runs the scene's query-side nets (the 2D encoders and segmentation heads a private
scene file carries) on its own device and keeps the argmax per pixel and level
(:func:`query_labels`). That is all privacy localization reads of a query: the refinement
aligns rendered one-hot labels with these maps (``objectives.label_objective``), and
retrieval compares label-histogram descriptors (``retrieval.label_descriptor``) of the query's
coarse map with those of label maps rendered from the private scene at the mapping poses,
so no image of the map is read either.

Files: ``save_query_labels`` / ``load_query_labels`` write one safetensors file per query
(an integer map per level; the image size, the class count and, where known, the query's
name and pinhole intrinsics in the metadata: everything a privacy server needs of a query).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.model.encoders import FeatureEncoders

LABELS_KIND = "gsffs.query_labels"
# The label of a pixel the client masked (sky, a passer-by): localization leaves it out.
IGNORE_LABEL = -1


@dataclass
class QueryLabels:
    """Per level, the [h, w] label map of one query (coarse at the encoder's stride)."""

    labels: dict[str, np.ndarray]  # level -> [h, w] int64 in [0, num_classes), or IGNORE_LABEL
    width: int  # the image the maps were computed from
    height: int
    num_classes: int
    camera: PinholeCamera | None = None  # its intrinsics, at width x height
    name: str | None = None  # the query image's name, for pose files


def query_labels(
    encoders: FeatureEncoders,
    image: np.ndarray,
    camera: PinholeCamera | None = None,
    name: str | None = None,
    levels: Sequence[str] | None = None,
    mask: np.ndarray | None = None,
) -> QueryLabels:
    """The label maps of ``image`` ([H, W, 3] float in [0, 1]) under the scene's nets, with
    the image's intrinsics and name where given (they travel with the maps); of ``levels``
    only where given (a private scene's levels: a client sends no map the scene cannot use).
    ``mask`` [H, W] bool (True = use): elsewhere the maps hold ``IGNORE_LABEL``."""
    if camera is not None and (camera.width, camera.height) != image.shape[1::-1]:
        raise InputError(
            f"the image is {image.shape[1]}x{image.shape[0]}, its camera "
            f"{camera.width}x{camera.height}"
        )
    h, w = image.shape[:2]
    with torch.no_grad():
        out = encoders(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None])
    maps = {
        key[: -len("_logits")]: out[key][0].argmax(0).numpy().astype(np.int64)
        for key in out
        if key.endswith("_logits") and (levels is None or key[: -len("_logits")] in levels)
    }
    if not maps:
        raise InputError(f"the nets have none of the levels {list(levels or [])}")
    if mask is not None:
        if mask.shape != (h, w):
            raise InputError(f"the mask is {mask.shape[1]}x{mask.shape[0]}, the image {w}x{h}")
        for m in maps.values():
            m[~level_mask(mask, m.shape)] = IGNORE_LABEL
    k = int(next(v for key, v in out.items() if key.endswith("_logits")).shape[1])
    return QueryLabels(maps, w, h, k, camera, name)


def save_query_labels(path: str | Path, q: QueryLabels) -> None:
    """Write the label maps (what the client sends) as one safetensors file, atomically."""
    from gsffs.checkpoint import save_checkpoint

    tensors = {f"labels.{lv}": torch.from_numpy(m.astype(np.int32)) for lv, m in q.labels.items()}
    meta = {
        "kind": LABELS_KIND,
        "width": q.width,
        "height": q.height,
        "num_classes": q.num_classes,
        "levels": list(q.labels),
    }
    if q.camera is not None:
        meta["camera"] = q.camera.to_dict()
    if q.name is not None:
        meta["name"] = q.name
    save_checkpoint(path, tensors, meta)


def load_query_labels(path: str | Path) -> QueryLabels:
    """Read a file of :func:`save_query_labels`, checking what localization relies on."""
    from gsffs.checkpoint import load_checkpoint

    tensors, meta = load_checkpoint(path)
    if meta.get("kind") != LABELS_KIND:
        raise InputError(f"not a query label file (kind={meta.get('kind')!r})", path)
    try:
        k, w, h = int(meta["num_classes"]), int(meta["width"]), int(meta["height"])
        levels = [str(lv) for lv in meta["levels"]]
    except (KeyError, TypeError, ValueError):
        raise InputError("metadata needs num_classes, width, height and levels", path) from None
    labels = {}
    for lv in levels:
        m = tensors.get(f"labels.{lv}")
        if m is None or m.dim() != 2 or m.is_floating_point():
            raise InputError(f"tensor 'labels.{lv}' must be a 2D integer map", path)
        if m.numel() and (int(m.min()) < IGNORE_LABEL or int(m.max()) >= k):
            raise InputError(
                f"tensor 'labels.{lv}' holds labels outside [0, {k}) (or {IGNORE_LABEL}: masked)",
                path,
            )
        labels[lv] = m.numpy().astype(np.int64)
    extra = set(tensors) - {f"labels.{lv}" for lv in levels}
    if extra:
        raise InputError(f"unexpected tensors {sorted(extra)}", path)
    camera = None
    if "camera" in meta:
        camera = camera_from_dict(meta["camera"], path)
        if (camera.width, camera.height) != (w, h):
            raise InputError(
                f"the camera is {camera.width}x{camera.height}, the label maps' image {w}x{h}",
                path,
            )
    name = meta.get("name")
    if name is not None and (not isinstance(name, str) or not name):
        raise InputError("metadata 'name' must be a non-empty string", path)
    return QueryLabels(labels, w, h, k, camera, name)


def level_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A [H, W] bool mask (True = use) on a level's [h, w] grid: a cell is used where most of
    the pixels it covers are (area average; the coarse grid at the encoder's stride)."""
    if tuple(mask.shape) == tuple(shape):
        return np.asarray(mask, dtype=bool)
    t = torch.from_numpy(np.asarray(mask, dtype=np.float32))[None, None]
    return (torch.nn.functional.interpolate(t, size=shape, mode="area")[0, 0] > 0.5).numpy()


def camera_from_dict(d: object, path: str | Path | None = None) -> PinholeCamera:
    """Pinhole intrinsics from ``PinholeCamera.to_dict``'s JSON, checked (positive, finite)."""
    keys = ("fx", "fy", "cx", "cy", "width", "height")
    if not isinstance(d, dict) or set(d) != set(keys):
        raise InputError(f"a camera must be an object with exactly {list(keys)}", path)
    vals = [d[k] for k in keys]
    ok = all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals)
    if not ok or not all(np.isfinite(v) and v > 0 for v in vals):
        raise InputError(f"camera values must be finite numbers > 0, got {d}", path)
    if any(float(d[k]) != int(d[k]) for k in ("width", "height")):
        raise InputError("camera width and height must be whole numbers", path)
    return PinholeCamera(*(float(d[k]) for k in keys[:4]), int(d["width"]), int(d["height"]))
