"""A small posed scene made in the test: coloured Gaussians rendered by gsffs's own rasterizer,
written as a COLMAP text model (with the Gaussian centers as SfM points) + PNG images, so the
ordinary reader path loads it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from gsffs.configs import apply_overrides
from gsffs.geometry import matrix_to_quat_wxyz
from gsffs.render import rasterize
from gsffs.train.config import TRAIN_PROFILES, TrainConfig


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera (OpenCV axes) of a camera at ``center`` looking at ``target``, y down."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    w2c = np.eye(4)
    w2c[:3, :3] = rot
    w2c[:3, 3] = -rot @ center
    return w2c


def _fmt(values) -> str:
    return " ".join(f"{v:.12f}" for v in values)


def make_scene(
    root: Path,
    n_views: int = 8,
    n_gaussians: int = 400,
    width: int = 64,
    height: int = 48,
    seed: int = 0,
    focal: float = 60.0,
    layout: str = "box",
) -> Path:
    """``n_gaussians`` coloured Gaussians seen by ``n_views`` cameras on an arc 3 units away
    (looking at the origin), fx = fy = ``focal`` px; every fourth view from the second is a
    query. ``layout``: "box" fills a 2 x 1.4 x 0.6 box; "layers" puts 60 % of them on a back
    wall (z 0.5..0.7) and the rest in six clumps in front (z -0.9..-0.4), so that what the
    cameras see spans depths 2.3..3.7 with gaps between them (parallax, as in a room)."""
    rng = np.random.default_rng(seed)
    if layout == "box":
        means = rng.uniform(-1, 1, (n_gaussians, 3)) * np.array([1.0, 0.7, 0.3])
    elif layout == "layers":
        n_wall = int(0.6 * n_gaussians)
        wall = rng.uniform(-1, 1, (n_wall, 3)) * np.array([1.4, 0.9, 0.1]) + [0, 0, 0.6]
        clumps = rng.uniform(-1, 1, (6, 3)) * np.array([0.8, 0.45, 0.25]) + [0, 0, -0.65]
        front = clumps[rng.integers(0, 6, n_gaussians - n_wall)]
        front = front + rng.normal(scale=0.12, size=front.shape)
        means = np.concatenate([wall, front])
    else:
        raise ValueError(f"layout must be 'box' or 'layers', got {layout!r}")
    scales = np.exp(rng.uniform(np.log(0.04), np.log(0.12), (n_gaussians, 3)))
    quats = rng.normal(size=(n_gaussians, 4))
    colors = rng.uniform(0.05, 0.95, (n_gaussians, 3))
    opac = rng.uniform(0.6, 0.95, n_gaussians)
    fx = fy = focal
    cx, cy = width / 2 + 1.3, height / 2 - 0.7
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    lines_img = []
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    for k in range(n_views):
        ang = -0.5 + k / max(n_views - 1, 1)
        center = np.array([3.0 * np.sin(ang), 0.2 * np.cos(3 * ang), -3.0 * np.cos(ang)])
        w2c = look_at(center, np.zeros(3))
        out = rasterize(
            t(means),
            t(quats),
            t(scales),
            t(opac),
            t(colors),
            t(w2c),
            (fx, fy, cx, cy, width, height),
        )
        img = (out.render.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        name = f"view{k:03d}.png"
        Image.fromarray(img).save(root / "images" / name)
        q = matrix_to_quat_wxyz(w2c[:3, :3])
        lines_img.append(f"{k + 1} {_fmt(q)} {_fmt(w2c[:3, 3])} 1 {name}\n\n")
    (root / "sparse" / "0" / "cameras.txt").write_text(
        f"1 PINHOLE {width} {height} {fx} {fy} {cx} {cy}\n"
    )
    (root / "sparse" / "0" / "images.txt").write_text("".join(lines_img))
    noisy = means + rng.normal(scale=0.02, size=means.shape)
    pts = [
        f"{i + 1} {_fmt(p)} {' '.join(str(int(v * 255)) for v in c)} 0.5\n"
        for i, (p, c) in enumerate(zip(noisy, colors, strict=True))
    ]
    (root / "sparse" / "0" / "points3D.txt").write_text("".join(pts))
    names = [f"view{k:03d}" for k in range(n_views)]
    (root / "split_query.txt").write_text("\n".join(names[1::4]) + "\n")
    (root / "split_mapping.txt").write_text(
        "\n".join(n for n in names if n not in names[1::4]) + "\n"
    )
    return root


# Short training schedules for tests: densify often, no previews, checkpoints only at the end.
SHORT_GEOMETRY = {
    "geometry.downscale_until": 20,
    "geometry.densify_from": 30,
    "geometry.densify_interval": 30,
    "geometry.densify_interval_late": 30,
    "geometry.densify_until": 150,
    "geometry.render_mode": "ewa",
    "preview_interval": 0,
    "checkpoint_interval": 1000,
}


def perturb_pose(w2c: np.ndarray, deg: float, shift: float, seed: int) -> np.ndarray:
    """``w2c`` moved by ``shift`` (scene units) and rotated by ``deg`` about random axes."""
    import math

    from gsffs.geometry import se3_exp

    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(3, generator=g, dtype=torch.float64)
    direction = torch.randn(3, generator=g, dtype=torch.float64)
    xi = torch.cat([direction / direction.norm() * shift, axis / axis.norm() * math.radians(deg)])
    return se3_exp(xi).numpy() @ w2c


# The localization pipeline's test scene and training (tests/test_localize_pipeline.py; the
# benchmark benchmarks/synthetic_refinement.py trains the same). Focal length 100 px: ~1.7 px
# per degree on the 96x72 image.
PIPELINE_SCENE = dict(n_views=12, width=96, height=72, focal=100.0, layout="layers")
PIPELINE_TRAINING = {
    **SHORT_GEOMETRY,
    "geometry.iterations": 200,
    "total_iterations": 700,
    "n_threads": 1,
    "features.coarse_resolution": 32,
    "features.fine_resolution": 64,
    "features.num_classes": 8,
    "features.num_pairs": 256,
}


def perturbed_trials(localizer, scene, deg: float = 5.0, shift: float = 0.08) -> list[dict]:
    """Refine two random perturbations of each query (``deg`` degrees, ``shift`` times the
    median camera distance); per trial the pose errors before and after, and the result."""
    from gsffs.geometry import rotation_error_deg, translation_error

    dist = scene.scale_facts()["median_camera_distance"]
    queries = scene.split("query")
    trials = []
    for k, i in enumerate(queries + queries):
        gt = scene.w2c[i]
        init = perturb_pose(gt, deg, shift * dist, seed=k)
        result, info = localizer.localize(i, [init])
        trials.append(
            {
                "query": i,
                "init": init,
                "w2c": result.w2c,
                "info": info,
                "r_before": rotation_error_deg(init, gt),
                "t_before": translation_error(init, gt),
                "r_after": rotation_error_deg(result.w2c, gt),
                "t_after": translation_error(result.w2c, gt),
            }
        )
    return trials


def small_joint_config(
    geometry: int, total: int, densify_every: int, regularize_from: int, **extra
) -> TrainConfig:
    """The cpu profile shrunk for the tests of the joint phase: ``geometry`` GoF iterations
    densifying every ``densify_every`` from that iteration on, GoF regularisers from
    ``regularize_from``, ``total`` iterations in all, tiny triplanes and few classes, one
    thread, no previews; ``extra`` overrides any field (dotted keys)."""
    base = {
        "geometry.iterations": geometry,
        "total_iterations": total,
        "geometry.downscale_until": 10,
        "geometry.densify_from": densify_every,
        "geometry.densify_interval": densify_every,
        "geometry.densify_interval_late": densify_every,
        "geometry.densify_until": geometry,
        "geometry.render_mode": "gof",
        "geometry.regularize_from": regularize_from,
        "preview_interval": 0,
        "checkpoint_interval": 1000,
        "n_threads": 1,
        "features.coarse_resolution": 16,
        "features.fine_resolution": 32,
        "features.num_classes": 6,
        "features.num_pairs": 128,
    }
    return apply_overrides(TRAIN_PROFILES["cpu"], {**base, **extra})


def one_line_error(rc: int, err: str, *words: str) -> None:
    """What the CLI does with bad input: exit 2 and one error line naming each of ``words``
    (a path, the problem), no traceback."""
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, err)


def run_cli(capsys, *argv) -> tuple[int, str]:
    """``gsffs.cli.main`` in this process: (exit code, what it wrote to stderr)."""
    from gsffs import cli

    try:
        rc = cli.main([str(a) for a in argv])
    except SystemExit as e:  # argparse refusing an argument
        rc = e.code
    return rc, capsys.readouterr().err
