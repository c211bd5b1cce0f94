"""Training views: a scene's images with their cameras as tensors, cached in memory, at the
working resolution or downscaled from it by an integer factor."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from gsffs.data.scene import Scene
from gsffs.geometry.camera import PinholeCamera


@dataclass
class View:
    """One training image at one resolution, cached in memory."""

    index: int
    image: torch.Tensor  # [H, W, 3] float32
    camera: PinholeCamera
    w2c: torch.Tensor  # [4, 4] float32
    center: torch.Tensor  # [3]
    depth: torch.Tensor | None  # [H, W] metres, NaN invalid
    mask: torch.Tensor | None  # [H, W] bool


def load_views(scene: Scene, indices: list[int]) -> list[View]:
    """The images of ``indices`` at the scene's working resolution, with depth and masks."""
    views = []
    for i in indices:
        img = scene.load_image(i)
        depth = scene.load_depth(i) if scene.has_depth else None
        mask = scene.load_mask(i) if scene.has_masks else None
        w2c = torch.as_tensor(scene.w2c[i], dtype=torch.float32)
        center = -(w2c[:3, :3].T @ w2c[:3, 3])
        views.append(
            View(
                i,
                torch.from_numpy(np.ascontiguousarray(img)),
                scene.cameras[i],
                w2c,
                center,
                None if depth is None else torch.from_numpy(depth),
                None if mask is None else torch.from_numpy(mask),
            )
        )
    return views


def downscale_image(img: np.ndarray, factor: int, nearest: bool = False) -> np.ndarray:
    """``img`` at (W // factor, H // factor): area averaging, or nearest for depth and masks
    (so no value mixes valid and invalid samples)."""
    h, w = img.shape[:2]
    size = (max(1, w // factor), max(1, h // factor))
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(img, size, interpolation=interp)


def downscale_views(views: list[View], factor: int) -> list[View]:
    """``views`` downscaled by an integer ``factor``: one resize of the pixels already loaded
    (not a second decode and resize from the file), the camera scaled to the new size."""
    if factor <= 1:
        return list(views)
    out = []
    for v in views:
        img = downscale_image(v.image.numpy(), factor)
        depth = mask = None
        if v.depth is not None:
            depth = torch.from_numpy(downscale_image(v.depth.numpy(), factor, nearest=True))
        if v.mask is not None:
            small = downscale_image(v.mask.numpy().astype(np.uint8), factor, nearest=True)
            mask = torch.from_numpy(small.astype(bool))
        out.append(
            replace(
                v,
                image=torch.from_numpy(np.ascontiguousarray(img)),
                camera=v.camera.scaled(img.shape[1], img.shape[0]),
                depth=depth,
                mask=mask,
            )
        )
    return out


def camera_extent(scene: Scene, indices: list[int]) -> float:
    """3DGS's scene extent: 1.1 x the largest distance of a camera center from their mean."""
    c = scene.centers[indices]
    return float(1.1 * np.linalg.norm(c - c.mean(0), axis=1).max()) or 1.0
