"""Image retrieval for the initial pose: global descriptors, nearest mapping images, pairs files.

The initial pose of a query is the pose of its best retrieved mapping image (paper sec. 3.3;
the method is agnostic to the descriptor). Descriptors here:

* ``thumbnail``: the image shrunk to 16x12, zero-mean, unit-norm (the classic tiny-image
  baseline; needs nothing trained);
* ``encoder``: GeM-pooled coarse features of the trained 2D encoder (the offline default
  once a feature model exists);
* ``labels``: class histograms of a coarse label map (:func:`label_descriptor`), the
  privacy mode's: the query's map from the client, the mapping views' rendered from the
  private scene, so no image of the map is read;
* external retrieval: a pairs file in the hloc format (``query db`` per line, e.g. from
  NetVLAD or DenseVLAD), read with ``read_pairs``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gsffs.errors import InputError

Descriptor = Callable[[np.ndarray], np.ndarray]  # image [H, W, 3] in [0, 1] -> [D] unit vector


def thumbnail_descriptor(image: np.ndarray, size: tuple[int, int] = (16, 12)) -> np.ndarray:
    """A tiny, zero-mean, unit-norm version of the image."""
    t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()
    small = F.adaptive_avg_pool2d(t, (size[1], size[0])).flatten()
    small = small - small.mean()
    return (small / small.norm().clamp(min=1e-12)).numpy()


def gem_pool(features: torch.Tensor, p: float = 3.0) -> torch.Tensor:
    """Generalised-mean pooling of a [D, h, w] map -> unit [D] (of the features' magnitudes)."""
    x = features.clamp(min=1e-6).pow(p).mean(dim=(1, 2)).pow(1.0 / p)
    return x / x.norm().clamp(min=1e-12)


def label_descriptor(labels: np.ndarray, num_classes: int, grid: int = 2) -> np.ndarray:
    """A unit vector describing a label map: class histograms of the whole map and of a
    ``grid`` x ``grid`` split (where things are, coarsely), square-rooted (Hellinger, so
    that cosine similarity compares distributions) and normalised.

    Pixels with a negative label (nothing rendered) are left out.
    """
    t = torch.as_tensor(labels, dtype=torch.long)
    valid = t >= 0
    one_hot = F.one_hot(t.clamp(min=0), num_classes).float() * valid[..., None]
    maps = one_hot.permute(2, 0, 1)[None]  # [1, K, h, w]
    parts = [maps.sum((2, 3)).flatten()]
    if grid > 1:
        parts.append(F.adaptive_avg_pool2d(maps, grid).flatten())
    desc = torch.cat([p / p.sum().clamp(min=1e-12) for p in parts]).sqrt()
    return (desc / desc.norm().clamp(min=1e-12)).numpy()


def describe(images: Sequence[np.ndarray], descriptor: Descriptor) -> np.ndarray:
    return np.stack([descriptor(im) for im in images])


def top_k(query: np.ndarray, database: np.ndarray, k: int) -> np.ndarray:
    """Indices [Q, k] of the k most similar database rows (cosine similarity), best first."""
    sim = np.asarray(query) @ np.asarray(database).T
    k = min(k, database.shape[0])
    order = np.argsort(-sim, axis=1, kind="stable")
    return order[:, :k]


def read_pairs(
    path: str | Path, query_names: Sequence[str], db_names: Sequence[str]
) -> dict[str, list[str]]:
    """An hloc pairs file -> {query: [db images, in file order]}; unknown names are errors."""
    path = Path(path)
    if not path.is_file():
        raise InputError("pairs file not found", path)
    queries, dbs = set(query_names), set(db_names)
    pairs: dict[str, list[str]] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise InputError(
                f"expected 'query db' (2 names), got {len(parts)}: {raw!r}", path, lineno
            )
        q, d = parts
        if q not in queries:
            raise InputError(f"query image {q!r} is not a query of the scene", path, lineno)
        if d not in dbs:
            raise InputError(
                f"database image {d!r} is not a mapping image of the scene", path, lineno
            )
        pairs.setdefault(q, []).append(d)
    return pairs
