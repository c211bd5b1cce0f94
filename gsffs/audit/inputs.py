"""What the attacker inverts, and what it learns from.

Scored: per view of a held-out (target) scene, at the working resolution of the real image
(:func:`view_maps`):

* ``rgb``: the full scene's RGB render (the upper bound: the map IS an image);
* ``features``: the full scene's rendered feature maps, per level, unit per pixel as in
  training and localization (the coarse level, rendered at the encoder's stride, is upsampled
  bilinearly to full resolution): D channels per level;
* ``labels``: the PRIVATE scene's rendered label maps, the alpha-blended one-hot of the one
  label per Gaussian (what anyone holding the private file can render; the soft blend is the
  strongest map it yields), coarse upsampled bilinearly: K channels per level;
* ``segmentation``: what a client sends in GSFFs-PR Privacy, the argmax of the segmentation
  head on the real image, as a one-hot (coarse repeated over its 8x8 pixel cells): K channels
  per level;
* ``label_edges`` (on request): the boundaries of the label render's segments, 1 where a
  pixel's label (argmax) differs from its right or lower neighbour's: the partition alone,
  without which label each segment has: one channel per level.

The target of every map is the real image (``scene.load_image(i)``).

Learnt from: images the attacker owns (never the target's), turned into the target's map
spaces by what the attacker holds of the target (:func:`image_maps`): the query-side nets
(the private map's ``NAME.nets.safetensors``) ship to every client, so anyone holding them (a
client, or whoever takes them from one) can compute, for any image, the encoders' features
(what feature renders are trained to reproduce) and the segmentation heads' labels (what
label renders and client maps hold). Each scene's feature space and label numbering are its
own, so maps of other scenes teach little about the target's (``attacker_nets=other``: an
attacker holding the map but not its nets); its own nets on other images do. RGB renders
are images, so the RGB reference learns from the images themselves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from gsffs.audit.config import INPUT_KINDS
from gsffs.data import Scene
from gsffs.errors import InputError
from gsffs.model.encoders import upsample_features
from gsffs.model.query_nets import LEVELS, QueryNets
from gsffs.model.scene_file import PrivateScene, SceneModel
from gsffs.render import rasterize
from gsffs.train.nvs import render_image

KIND_TITLES = {
    "rgb": "RGB render (full scene)",
    "features": "Feature render (full scene, GSFFs-PR Feature)",
    "labels": "Label render (private scene, GSFFs-PR Privacy)",
    "segmentation": "2D segmentation sent by a client (argmax of the head on the real image)",
    "label_edges": "Label boundaries (private scene's label render, segment edges only)",
    "labels_without_nets": "Label render, attacker holding the private map but not its query "
    "nets (decoded through another scene's nets)",
}
# Not an input kind of its own: the label renders scored by another scene's label inverter
# (gsffs.audit.protocol.run_audit), where the audit holds two or more scenes.
MAP_ONLY = "labels_without_nets"


def check_kinds(kinds: list[str]) -> list[str]:
    unknown = [k for k in kinds if k not in INPUT_KINDS]
    if unknown or not kinds:
        raise InputError(f"input kinds must be among {INPUT_KINDS}, got {kinds}")
    return list(dict.fromkeys(kinds))


@dataclass
class ViewMaps:
    """The maps of a set of views of one scene: target images and one map per kind."""

    scene_name: str
    view_names: list[str] = field(default_factory=list)
    targets: list[torch.Tensor] = field(default_factory=list)  # [3, H, W] real images
    maps: dict[str, list[torch.Tensor]] = field(default_factory=dict)  # kind -> [C, H, W]

    def channels(self, kind: str) -> int:
        return int(self.maps[kind][0].shape[0]) if self.maps.get(kind) else 0


def _upsample_nearest(x: torch.Tensor, stride: int, size: tuple[int, int]) -> torch.Tensor:
    """[C, h, w] cells of ``stride`` px -> [C, H, W] (each cell covers its pixel block)."""
    h, w = x.shape[-2:]
    up = F.interpolate(x[None], size=(h * stride, w * stride), mode="nearest")[0]
    return up[:, : size[0], : size[1]]


def label_edges(label_maps: torch.Tensor, num_classes: int) -> torch.Tensor:
    """[K * L, H, W] label maps (one-hot or blended, K per level) -> [L, H, W]: 1 where a
    pixel's label (argmax) differs from its right or lower neighbour's, else 0."""
    labels = label_maps.unflatten(0, (-1, num_classes)).argmax(1)
    edges = torch.zeros(labels.shape, dtype=torch.bool)
    edges[:, :, :-1] |= labels[:, :, 1:] != labels[:, :, :-1]
    edges[:, :-1, :] |= labels[:, 1:, :] != labels[:, :-1, :]
    return edges.float()


def _segmentation_maps(
    nets: QueryNets, image: torch.Tensor, blend: bool, levels: list[str]
) -> torch.Tensor:
    """One-hot argmax of the segmentation heads on ``image`` [H, W, 3], per level of
    ``levels``: the coarse cells repeated over their pixels (``blend`` False: what a client
    sends) or upsampled bilinearly (``blend`` True: as a label render's coarse level is)."""
    size = tuple(image.shape[:2])
    stride = nets.coarse_stride
    enc = nets.encoders(image.permute(2, 0, 1)[None])
    per_level = []
    for lv in levels:
        labels = enc[f"{lv}_logits"][0].argmax(0)
        one_hot = F.one_hot(labels, nets.num_classes).permute(2, 0, 1).float()
        if lv == "coarse":
            if blend:
                one_hot = upsample_features(one_hot[None], stride, size, normalize=False)[0]
            else:
                one_hot = _upsample_nearest(one_hot, stride, size)
        per_level.append(one_hot[:, : size[0], : size[1]])
    return torch.cat(per_level, 0)


@torch.no_grad()
def image_maps(
    nets: QueryNets, image: torch.Tensor, kinds: list[str], levels: list[str] | None = None
) -> dict:
    """The maps of an attacker-owned ``image`` [H, W, 3] in the spaces of ``nets`` (a scene's
    query-side nets): rgb the image, features its encoder features (unit per pixel, coarse
    upsampled as a feature render is), labels and segmentation its heads' one-hot labels, of
    ``levels`` (default: every level the nets head; give the private map's levels)."""
    levels = list(nets.levels) if levels is None else list(levels)
    size = tuple(image.shape[:2])
    out: dict[str, torch.Tensor] = {}
    if "rgb" in kinds:
        out["rgb"] = image.permute(2, 0, 1)
    if "features" in kinds:
        enc = nets.encoders(image.permute(2, 0, 1)[None])
        per_level = []
        for lv in LEVELS:  # a feature render has every level, whatever labels the file keeps
            f = F.normalize(enc[lv][0], dim=0)
            if lv == "coarse":
                f = upsample_features(f[None], nets.coarse_stride, size)[0]
            per_level.append(f[:, : size[0], : size[1]])
        out["features"] = torch.cat(per_level, 0)
    if "labels" in kinds or "label_edges" in kinds:
        blended = _segmentation_maps(nets, image, True, levels)
        if "labels" in kinds:
            out["labels"] = blended
        if "label_edges" in kinds:
            out["label_edges"] = label_edges(blended, nets.num_classes)
    if "segmentation" in kinds:
        out["segmentation"] = _segmentation_maps(nets, image, False, levels)
    return {k: v.contiguous() for k, v in out.items()}


@torch.no_grad()
def view_maps(
    model: SceneModel,
    private: PrivateScene,
    nets: QueryNets,
    scene: Scene,
    i: int,
    kinds: list[str],
    n_threads: int | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Target image [3, H, W] and the requested maps [C, H, W] for view ``i`` of ``scene``
    (``nets``: the scene's own query nets, what its clients run for the ``segmentation``)."""
    if model.features is None:
        raise InputError("this model has no feature field (train the joint phase)", model.path)
    image = torch.from_numpy(scene.load_image(i))
    size = tuple(image.shape[:2])
    cam = scene.cameras[i]
    w2c = torch.as_tensor(scene.w2c[i], dtype=torch.float32)
    stride = private.coarse_stride
    levels = private.levels
    out: dict[str, torch.Tensor] = {}
    if "rgb" in kinds:
        out["rgb"] = render_image(model, scene, i, n_threads).render.clamp(0, 1).permute(2, 0, 1)
    if "features" in kinds:
        splats = model.splats()
        per_level = []
        for lv in model.levels:
            level_cam = cam.at_stride(stride) if lv == "coarse" else cam
            r = rasterize(*splats, model.level_channels(lv), w2c, level_cam, n_threads=n_threads)
            f = F.normalize(r.render, dim=-1).permute(2, 0, 1)
            if lv == "coarse":
                f = upsample_features(f[None], stride, size)[0]
            per_level.append(f)
        out["features"] = torch.cat(per_level, 0)
    if "labels" in kinds or "label_edges" in kinds:
        per_level = []
        for lv in levels:
            level_cam = cam.at_stride(stride) if lv == "coarse" else cam
            s = private.render_labels(lv, w2c, level_cam, n_threads).render.permute(2, 0, 1)
            if lv == "coarse":
                s = upsample_features(s[None], stride, size, normalize=False)[0]
            per_level.append(s)
        rendered = torch.cat(per_level, 0)
        if "labels" in kinds:
            out["labels"] = rendered
        if "label_edges" in kinds:
            out["label_edges"] = label_edges(rendered, private.num_classes)
    if "segmentation" in kinds:
        out["segmentation"] = _segmentation_maps(nets, image, False, levels)
    return image.permute(2, 0, 1).contiguous(), {k: v.contiguous() for k, v in out.items()}


def collect_maps(
    scene_name: str,
    model: SceneModel,
    private: PrivateScene,
    nets: QueryNets,
    scene: Scene,
    indices: list[int],
    kinds: list[str],
    n_threads: int | None = None,
    progress: bool = False,
) -> ViewMaps:
    """``view_maps`` for every index, gathered per kind."""
    from tqdm import tqdm

    result = ViewMaps(scene_name, maps={k: [] for k in kinds})
    for i in tqdm(indices, disable=not progress, desc=f"render {scene_name}", leave=False):
        target, maps = view_maps(model, private, nets, scene, i, kinds, n_threads)
        result.view_names.append(scene.names[i])
        result.targets.append(target)
        for k in kinds:
            # Half precision in memory (a 68-channel one-hot map of a 240x135 view is 8.8 MB in
            # float32); crops are cast back to float32 for the inverter.
            result.maps[k].append(maps[k].to(torch.float16))
    return result


# ---- which views train and which evaluate ----------------------------------------------------


def subsample(indices: list[int], limit: int) -> list[int]:
    """At most ``limit`` of ``indices``, evenly spread (0 = all)."""
    if limit <= 0 or len(indices) <= limit:
        return list(indices)
    pick = np.linspace(0, len(indices) - 1, limit).round().astype(int)
    return [indices[j] for j in dict.fromkeys(pick.tolist())]


def split_views(
    centers: np.ndarray, indices: list[int], gap: float = 0.1
) -> tuple[list[int], list[int], dict]:
    """Two disjoint parts of one scene by camera position: the views on either side of the
    median along the camera centers' main axis (PCA). Views within ``gap / 2`` of the range of
    that axis from the median are dropped, so the parts do not meet where the trajectory
    crosses the cut (a loop crosses it twice). Returns (train, eval, a description)."""
    if len(indices) < 2:
        raise InputError(f"a disjoint split needs at least 2 views, the scene has {len(indices)}")
    c = np.asarray(centers, dtype=np.float64)[indices]
    mean = c.mean(0)
    _, _, vt = np.linalg.svd(c - mean, full_matrices=False)
    axis = vt[0]
    p = (c - mean) @ axis
    median = float(np.median(p))
    half_gap = 0.5 * gap * float(p.max() - p.min())
    train = [i for i, v in zip(indices, p, strict=True) if v < median - half_gap]
    evalv = [i for i, v in zip(indices, p, strict=True) if v > median + half_gap]
    if not train or not evalv:
        # Ties at the median (e.g. two views, or a gap too wide): fall back to halves by rank.
        order = np.argsort(p, kind="stable")
        half = len(order) // 2
        train = sorted(indices[j] for j in order[:half])
        evalv = sorted(indices[j] for j in order[half:])
    info = {
        "method": "camera centers on either side of the median along their main (PCA) axis",
        "axis": axis.tolist(),
        "gap_fraction": gap,
        "num_train_views": len(train),
        "num_eval_views": len(evalv),
        "num_dropped_views": len(indices) - len(train) - len(evalv),
    }
    return train, evalv, info
