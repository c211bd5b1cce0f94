"""Points for a scene without SfM points but with depth maps registered to its images
(RGB-D captures, the embedded room): back-project a pixel grid of the mapping images."""

from __future__ import annotations

import numpy as np

from gsffs.data.scene import Scene


def points_from_depth(
    scene: Scene,
    indices: list[int] | None = None,
    stride: int = 4,
    max_points: int = 100_000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """World points [P, 3] and colours [P, 3] uint8 from every ``stride``-th pixel's depth."""
    if scene.depth is None or not scene.depth.registered:
        raise ValueError("points_from_depth needs depth maps registered to the images")
    indices = scene.split("mapping") if indices is None else indices
    pts, cols = [], []
    for i in indices:
        depth = scene.load_depth(i)
        image = scene.load_image(i)
        cam, w2c = scene.cameras[i], scene.w2c[i]
        ys, xs = np.mgrid[stride // 2 : cam.height : stride, stride // 2 : cam.width : stride]
        z = depth[ys, xs]
        ok = np.isfinite(z) & (z > 0)
        x_cam = np.stack(
            [
                (xs[ok] + 0.5 - cam.cx) / cam.fx * z[ok],
                (ys[ok] + 0.5 - cam.cy) / cam.fy * z[ok],
                z[ok],
            ],
            1,
        )
        pts.append((x_cam - w2c[:3, 3]) @ w2c[:3, :3])  # R^T (x - t), row-wise
        cols.append((image[ys[ok], xs[ok]] * 255 + 0.5).astype(np.uint8))
    points, colors = np.concatenate(pts), np.concatenate(cols)
    if len(points) > max_points:
        keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points, colors = points[keep], colors[keep]
    return points, colors
