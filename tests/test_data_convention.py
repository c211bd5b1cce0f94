"""Pose conventions checked geometrically: SIFT matches of two views, verified without the
poses (RANSAC fundamental matrix), triangulated with the loaded poses and intrinsics, must
reproject within 2 px and lie in front of both cameras. A wrong convention must fail.

7-Scenes is not checked this way: the sample's neighbouring frames are ~1 mm apart (no
baseline) and frames of different sequences barely overlap.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gsffs.data import Scene, load_scene
from gsffs.data.triangulate import two_view_check

pytestmark = pytest.mark.realdata

FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


def _pair(scene: Scene, lo: float = 8.0, hi: float = 30.0) -> tuple[int, int]:
    """Two mapping views whose optical axes differ by lo..hi degrees (a real baseline)."""
    m = scene.split("mapping")
    axes = scene.w2c[m, 2, :3]
    ang = np.degrees(np.arccos(np.clip(axes @ axes.T, -1, 1)))
    a, b = np.argwhere((ang > lo) & (ang < hi))[0]
    return m[a], m[b]


def _passes(r: dict) -> bool:
    return r["n"] >= 10 and r["median_error_px"] < 2.0 and r["in_front"] > 0.9


@pytest.fixture(scope="module")
def fox(fox_dir: Path) -> Scene:
    return load_scene(fox_dir, downscale=4)


@pytest.fixture(scope="module")
def dino(dino_dir: Path) -> Scene:
    return load_scene(dino_dir)


@pytest.mark.parametrize("name", ["fox", "dino"])
def test_loaded_poses_triangulate(name: str, request: pytest.FixtureRequest) -> None:
    scene = request.getfixturevalue(name)
    i, j = _pair(scene)
    r = two_view_check(scene, i, j)
    assert _passes(r), r
    assert r["median_error_px"] < 1.0, r


@pytest.mark.parametrize("name", ["fox", "dino"])
def test_wrong_conventions_fail(name: str, request: pytest.FixtureRequest) -> None:
    scene = request.getfixturevalue(name)
    i, j = _pair(scene)
    # Forgetting the OpenGL -> OpenCV axis flip, and using camera-to-world as world-to-camera.
    for wrong in (FLIP_YZ @ scene.w2c, np.linalg.inv(scene.w2c)):
        r = two_view_check(scene, i, j, w2c=wrong)
        assert not _passes(r), r


def test_wrong_intrinsics_scale_fails(fox: Scene) -> None:
    """A principal point left at native resolution on working-resolution images must fail."""
    import dataclasses

    i, j = _pair(fox)
    bad = [dataclasses.replace(c, cx=c.cx * 4, cy=c.cy * 4) for c in fox.cameras]
    assert not _passes(two_view_check(dataclasses.replace(fox, cameras=bad), i, j))
