"""The embedded room scene: it loads through the ordinary NeRF reader, metric, with depth that
agrees with its geometry, and deterministic from its seed."""

from __future__ import annotations

import numpy as np
import pytest

from gsffs.data import load_scene
from gsffs.data.depth_points import points_from_depth
from gsffs.data.synthetic_room import ROOM_MAX, ROOM_MIN, RoomConfig, generate_room


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return generate_room(
        tmp_path_factory.mktemp("room"), RoomConfig(width=48, height=36, n_views=8)
    )


def test_room_loads_with_splits_depth_and_metric_units(room):
    scene = load_scene(room)
    assert scene.source["format"] == "nerf" and scene.source["metric"] is True
    assert len(scene.split("mapping")) == 6 and len(scene.split("query")) == 2
    assert scene.has_depth and scene.depth.registered
    depth = scene.load_depth(0)
    assert np.isfinite(depth).all() and 0.3 < depth.min() < depth.max() < 7.0
    # queries lie between mapping views along the loop
    q = scene.split("query")[0]
    assert q - 1 in scene.split("mapping") and q + 1 in scene.split("mapping")


def test_depth_points_lie_inside_the_room(room):
    scene = load_scene(room)
    pts, cols = points_from_depth(scene, stride=2)
    assert len(pts) > 1000 and cols.dtype == np.uint8
    assert np.all(pts >= ROOM_MIN - 0.01) and np.all(pts <= ROOM_MAX + 0.01)
    # Many points sit on the floor plane to the depth's millimetre quantisation: the pose and
    # intrinsics conventions of reader and generator agree.
    assert (np.abs(pts[:, 2]) < 0.005).sum() > 0.1 * len(pts)


def test_room_is_deterministic(tmp_path):
    cfg = RoomConfig(width=32, height=24, n_views=4, seed=3)
    a = generate_room(tmp_path / "a", cfg)
    b = generate_room(tmp_path / "b", cfg)
    for name in ("frame_0000.png", "frame_0003.png"):
        assert (a / "images" / name).read_bytes() == (b / "images" / name).read_bytes()
