"""Looking inside a trained feature model: feature maps (PCA to RGB) and segmentation maps for
both levels, extracted (2D encoder) beside rendered (3D field), as in the paper's figures, and
the agreement report: mean cosine similarity of rendered vs extracted features and the label
agreement of S2D (segmentation head) vs S3D (rendered soft assignments) on a split.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gsffs.atomic import write_png_atomic
from gsffs.data import Scene
from gsffs.model.scene_file import SceneModel
from gsffs.render import rasterize


@torch.no_grad()
def level_maps(model: SceneModel, scene: Scene, i: int) -> dict[str, dict[str, torch.Tensor]]:
    """Per level: rendered features f3d [h,w,D] (unit), rendered scores s3d [h,w,K], alpha,
    extracted features f2d [h,w,D] (unit) and logits2d [h,w,K], on the level's grid."""
    field = model.features
    if field is None:
        raise ValueError("the model has no feature field")
    splats = model.splats()
    w2c = torch.as_tensor(scene.w2c[i], dtype=torch.float32)
    image = torch.from_numpy(scene.load_image(i))
    enc = field.encoders(image.permute(2, 0, 1)[None])
    stride = field.encoders.coarse_stride
    out = {}
    for lv in model.levels:
        feats = model.level_channels(lv)
        scores = field.prototypes[lv].soft_assign(feats)
        cam = scene.cameras[i].at_stride(stride) if lv == "coarse" else scene.cameras[i]
        r = rasterize(*splats, torch.cat([feats, scores], 1), w2c, cam)
        d = feats.shape[1]
        h, w = r.alpha.shape
        out[lv] = {
            "f3d": F.normalize(r.render[..., :d], dim=-1),
            "s3d": r.render[..., d:],
            "alpha": r.alpha,
            "f2d": enc[lv][0].permute(1, 2, 0)[:h, :w],
            "logits2d": enc[f"{lv}_logits"][0].permute(1, 2, 0)[:h, :w],
        }
    return out


def agreement(model: SceneModel, scene: Scene, indices: list[int], min_alpha: float = 0.5) -> dict:
    """Mean cosine(F3D, F2D) and label agreement argmax S2D == argmax S3D, per level."""
    sums: dict[str, list[float]] = {}
    for i in indices:
        maps = level_maps(model, scene, i)
        for lv, m in maps.items():
            valid = m["alpha"] > min_alpha
            if not valid.any():
                continue
            cos = (m["f3d"] * m["f2d"]).sum(-1)[valid].mean()
            agree = (m["s3d"].argmax(-1) == m["logits2d"].argmax(-1))[valid].float().mean()
            sums.setdefault(f"{lv}_cosine", []).append(float(cos))
            sums.setdefault(f"{lv}_label_agreement", []).append(float(agree))
    return {k: float(np.mean(v)) for k, v in sums.items()} | {"num_images": len(indices)}


def pca_rgb(features: list[torch.Tensor]) -> list[np.ndarray]:
    """Project [h,w,D] maps onto the first 3 principal components shared by all of them."""
    flat = torch.cat([f.reshape(-1, f.shape[-1]) for f in features])
    mean = flat.mean(0)
    _, _, v = torch.linalg.svd(flat - mean, full_matrices=False)
    proj = [((f.reshape(-1, f.shape[-1]) - mean) @ v[:3].T) for f in features]
    allp = torch.cat(proj)
    lo, hi = allp.quantile(0.01, dim=0), allp.quantile(0.99, dim=0)
    return [
        ((p - lo) / (hi - lo).clamp(min=1e-6)).clamp(0, 1).reshape(*f.shape[:2], 3).numpy()
        for p, f in zip(proj, features, strict=True)
    ]


def label_colors(labels: torch.Tensor, k: int) -> np.ndarray:
    rng = np.random.default_rng(12345)
    palette = rng.uniform(0.1, 1.0, (k, 3))
    return palette[labels.numpy()]


def save_inspection(
    model: SceneModel, scene: Scene, i: int, out_dir: str | Path, stem: str | Path | None = None
) -> list[Path]:
    """Per level: a PNG strip [image | F2D | F3D | S2D | S3D] (features by PCA), upscaled,
    as ``out_dir / f"{stem}_{level}_features.png"`` (``stem``: the image name's stem)."""
    import cv2

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    image = scene.load_image(i)
    h_full, w_full = image.shape[:2]
    written = []
    k = model.features.cfg.num_classes
    for lv, m in level_maps(model, scene, i).items():
        f2d_rgb, f3d_rgb = pca_rgb([m["f2d"], m["f3d"]])
        bg = (m["alpha"] < 0.5).numpy()
        f3d_rgb[bg] = 0
        s2d = label_colors(m["logits2d"].argmax(-1), k)
        s3d = label_colors(m["s3d"].argmax(-1), k)
        s3d[bg] = 0
        tiles = [image] + [
            cv2.resize(t.astype(np.float32), (w_full, h_full), interpolation=cv2.INTER_NEAREST)
            for t in (f2d_rgb, f3d_rgb, s2d, s3d)
        ]
        strip = np.concatenate(tiles, 1)
        base = out_dir / (Path(scene.names[i]).stem if stem is None else stem)
        path = base.with_name(f"{base.name}_{lv}_features.png")
        write_png_atomic(path, strip)
        written.append(path)
    return written
