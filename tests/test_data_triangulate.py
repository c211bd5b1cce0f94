"""SfM points from known poses: count, reprojection error, cache reuse."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest

from gsffs.data import load_scene
from gsffs.data.triangulate import CACHE_NAME, SfmOptions, cache_key, ensure_points

pytestmark = [pytest.mark.realdata, pytest.mark.slow]


def test_fox_points_and_cache(fox_dir: Path, tmp_path: Path) -> None:
    scene = load_scene(fox_dir, downscale=4)
    # Every other mapping image keeps the test fast and the baselines wider.
    subset = scene.split("mapping")[::2]
    scene = dataclasses.replace(scene, splits={**scene.splits, "mapping": subset})
    t0 = time.perf_counter()
    out = ensure_points(scene, tmp_path)
    first = time.perf_counter() - t0
    stats = out.source["sfm"]
    assert stats["cache"] == "miss" and (tmp_path / CACHE_NAME).is_file()
    assert out.points.shape[0] == stats["num_points"] > 500
    assert stats["mean_reprojection_error_px"] < 1.5
    assert out.colors.dtype == np.uint8 and out.colors.shape == out.points.shape
    assert out.source["points_from"] == "triangulated"
    assert scene.points is None  # the input scene is left alone
    # Points lie in front of the cameras, near the scene center (fox is object-centric).
    z = (
        np.einsum("nij,pj->npi", out.w2c[subset, :3, :3], out.points)[..., 2]
        + out.w2c[subset, None, 2, 3]
    )
    assert (z > 0).mean() > 0.9
    facts = out.scale_facts()
    assert facts["bbox_from"] == "points"
    assert facts["median_camera_distance"] > 0

    t0 = time.perf_counter()
    again = ensure_points(scene, tmp_path)
    assert again.source["sfm"]["cache"] == "hit"
    assert np.array_equal(again.points, out.points)
    assert time.perf_counter() - t0 < first / 5
    # A scene with points is returned as is; other inputs give another cache key.
    assert ensure_points(out, tmp_path) is out
    moved = dataclasses.replace(scene, w2c=scene.w2c + 0)
    moved.w2c[subset[0], 0, 3] += 0.01
    assert cache_key(moved, subset, SfmOptions()) != cache_key(scene, subset, SfmOptions())
    assert cache_key(scene, subset, SfmOptions(max_size=320)) != cache_key(
        scene, subset, SfmOptions()
    )


def test_dino_points(dino_dir: Path, tmp_path: Path) -> None:
    out = ensure_points(load_scene(dino_dir), tmp_path)
    assert out.source["sfm"]["num_points"] > 100
    assert out.source["sfm"]["mean_reprojection_error_px"] < 1.5


def test_needs_two_mapping_images(dino_dir: Path, tmp_path: Path) -> None:
    from gsffs.errors import InputError

    scene = load_scene(dino_dir)
    one = dataclasses.replace(scene, splits={"mapping": [0]})
    with pytest.raises(InputError, match="at least 2 mapping images"):
        ensure_points(one, tmp_path)
