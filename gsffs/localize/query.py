"""What a client sends in privacy mode: the label maps of its query, never the image.

The client runs the scene's query-side nets (the 2D encoders and segmentation heads a private
scene file carries) on its own device and keeps the argmax per pixel and level
(:func:`query_labels`). That is all privacy localization reads of a query: the refinement
aligns rendered one-hot labels with these maps (``objectives.label_objective``), and
retrieval compares label-histogram descriptors (``retrieval.label_descriptor``) of the query's
coarse map with those of label maps rendered from the private scene at the mapping poses,
so no image of the map is read either.

Files: ``save_query_labels`` / ``load_query_labels`` write one safetensors file per query
(an integer map per level, the image size and the class count in the metadata).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsffs.errors import InputError
from gsffs.model.encoders import FeatureEncoders

LABELS_KIND = "gsffs.query_labels"


@dataclass
class QueryLabels:
    """Per level, the [h, w] label map of one query (coarse at the encoder's stride)."""

    labels: dict[str, np.ndarray]  # level -> [h, w] int64 in [0, num_classes)
    width: int  # the image the maps were computed from
    height: int
    num_classes: int


def query_labels(encoders: FeatureEncoders, image: np.ndarray) -> QueryLabels:
    """The label maps of ``image`` ([H, W, 3] float in [0, 1]) under the scene's nets."""
    h, w = image.shape[:2]
    with torch.no_grad():
        out = encoders(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None])
    levels = {
        key[: -len("_logits")]: out[key][0].argmax(0).numpy().astype(np.int64)
        for key in out
        if key.endswith("_logits")
    }
    k = int(next(v for key, v in out.items() if key.endswith("_logits")).shape[1])
    return QueryLabels(levels, w, h, k)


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
        if m.numel() and (int(m.min()) < 0 or int(m.max()) >= k):
            raise InputError(f"tensor 'labels.{lv}' holds labels outside [0, {k})", path)
        labels[lv] = m.numpy().astype(np.int64)
    extra = set(tensors) - {f"labels.{lv}" for lv in levels}
    if extra:
        raise InputError(f"unexpected tensors {sorted(extra)}", path)
    return QueryLabels(labels, w, h, k)
