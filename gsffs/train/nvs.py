"""Rendering a trained scene at a split's poses, and novel-view evaluation (PSNR, SSIM)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gsffs.atomic import write_png_atomic
from gsffs.data import Scene
from gsffs.model.scene_file import SceneModel
from gsffs.render import RenderOutput, rasterize
from gsffs.train.losses import psnr, ssim


def render_image(
    model: SceneModel, scene: Scene, i: int, n_threads: int | None = None
) -> RenderOutput:
    """Render image i of ``scene`` (its pose and working-resolution camera) from ``model``."""
    w2c = torch.as_tensor(scene.w2c[i], dtype=torch.float32)
    center = -(w2c[:3, :3].T @ w2c[:3, 3])
    with torch.no_grad():
        return rasterize(
            *model.splats(),
            model.colors(center),
            w2c,
            scene.cameras[i],
            n_threads=n_threads,
            mode=model.render_mode,
        )


def depth_to_rgb(depth: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Colour-map a depth image (turbo, near = red... far = blue), background black."""
    import matplotlib

    valid = alpha > 0.5
    out = np.zeros((*depth.shape, 3), np.float32)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [2, 98])
        t = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
        out = matplotlib.colormaps["turbo"](1 - t)[..., :3].astype(np.float32)
        out[~valid] = 0
    return out


def output_stems(names: list[str]) -> dict[str, Path]:
    """Scene image names -> their renders' path stems relative to the output folder.

    Folders the names share are dropped, the others kept (``seq-01/frame-000000.color.png``
    -> ``seq-01/frame-000000.color``): names are unique within a scene, stems alone are not
    (7-Scenes numbers the frames of every sequence from 0).
    """
    rels = {}
    for name in names:
        rel = Path(name)
        rels[name] = Path(rel.name) if rel.is_absolute() or ".." in rel.parts else rel
    parents = [r.parent.parts for r in rels.values()]
    common = 0
    while (
        parents
        and all(len(p) > common for p in parents)
        and (len({p[common] for p in parents}) == 1)
    ):
        common += 1
    return {n: Path(*r.parts[common:]).with_suffix("") for n, r in rels.items()}


def render_split(
    model: SceneModel, scene: Scene, indices: list[int], out_dir: str | Path
) -> list[Path]:
    """Write RGB and depth PNGs (and normals where the render provides them) per image."""
    out_dir = Path(out_dir)
    written = []
    stems = output_stems([scene.names[i] for i in indices])
    for i in indices:
        out = render_image(model, scene, i)
        base = out_dir / stems[scene.names[i]]
        files = {
            "rgb": out.render.clamp(0, 1).numpy(),
            "depth": depth_to_rgb(out.depth.numpy(), out.alpha.numpy()),
        }
        normals = out.extras.get("normals")
        if normals is not None:
            files["normal"] = (normals.numpy() + 1) / 2
        for kind, img in files.items():
            path = base.with_name(f"{base.name}_{kind}.png")
            write_png_atomic(path, img)
            written.append(path)
        if model.features is not None:
            from gsffs.train.inspect import save_inspection

            written += save_inspection(model, scene, i, out_dir, stems[scene.names[i]])
    return written


def evaluate_nvs(model: SceneModel, scene: Scene, indices: list[int]) -> dict:
    """PSNR and SSIM per image and their means, against the scene's real images."""
    per_image = []
    for i in indices:
        out = render_image(model, scene, i)
        target = torch.from_numpy(scene.load_image(i))
        pred = out.render.clamp(0, 1)
        per_image.append(
            {"name": scene.names[i], "psnr": psnr(pred, target), "ssim": float(ssim(pred, target))}
        )
    report = {
        "num_images": len(per_image),
        "mean_psnr": float(np.mean([r["psnr"] for r in per_image])) if per_image else float("nan"),
        "mean_ssim": float(np.mean([r["ssim"] for r in per_image])) if per_image else float("nan"),
        "lpips": None,  # no LPIPS weights can be downloaded here; see the issue note
        "images": per_image,
    }
    if model.features is not None:
        from gsffs.train.inspect import agreement

        report["feature_agreement"] = agreement(model, scene, indices)
    return report
