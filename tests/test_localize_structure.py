"""The structure-based baseline (SIFT + triangulated points + PnP): accuracy from retrieval on
the textured room, the retrieval fallback, and the pose conventions at the pycolmap boundary."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from PIL import Image

from gsffs.data import load_scene
from gsffs.data.synthetic_room import RoomConfig, generate_room
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera, rotation_error_deg, so3_exp, translation_error
from gsffs.localize.structure import (
    StructureConfig,
    absolute_pose,
    build_structure_map,
    localize_structure,
)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """The room at 320x240 (at 160x120 SIFT finds too few points) and its structure map."""
    root = tmp_path_factory.mktemp("room")
    scene = load_scene(generate_room(root, RoomConfig(width=320, height=240, n_views=32)))
    return scene, build_structure_map(scene)


def _project(cam: PinholeCamera, w2c: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """gsffs's own projection (OpenCV world-to-camera, COLMAP pixel centers): pixels, depths."""
    pc = xyz @ w2c[:3, :3].T + w2c[:3, 3]
    uv = pc @ cam.K.T
    return uv[:, :2] / uv[:, 2:], pc[:, 2]


def test_absolute_pose_conventions() -> None:
    """PnP on exact projections under a rotated, translated camera returns that w2c itself:
    an inverted pose, a transposed rotation or a quaternion-order slip would not."""
    rng = np.random.default_rng(1)
    cam = PinholeCamera(200.0, 190.0, 161.3, 118.2, 320, 240)
    w2c = np.eye(4)
    w2c[:3, :3] = so3_exp(torch.tensor([0.3, -0.5, 0.2], dtype=torch.float64)).numpy()
    w2c[:3, 3] = [0.4, -0.2, 1.5]
    # points in front of the camera, written in the world frame
    pc = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(2, 5, 200)]
    xyz = (pc - w2c[:3, 3]) @ w2c[:3, :3]
    xy, z = _project(cam, w2c, xyz)
    assert (z > 0).all()
    est, inliers = absolute_pose(xy, xyz, cam, StructureConfig())
    assert est is not None and inliers.all()
    np.testing.assert_allclose(est, w2c, atol=1e-6)
    # too few correspondences: no pose
    assert absolute_pose(xy[:3], xyz[:3], cam, StructureConfig())[0] is None


def test_map_observations_reproject(room) -> None:
    """Each observation's 3D point projects onto its mapping keypoint with the scene's pose."""
    scene, smap = room
    assert smap.stats["num_points"] > 500 and len(smap.points) == smap.stats["num_points"]
    n_obs = 0
    for i in smap.mapping:
        f, pid = smap.features[i], smap.point_of[i]
        has = np.nonzero(pid >= 0)[0]
        n_obs += len(has)
        xy, z = _project(f.camera, scene.w2c[i], smap.points[pid[has]])
        assert (z > 0).all()
        assert np.max(np.linalg.norm(xy - f.xy[has], axis=1)) < 2.0  # SfmOptions.max_reproj_px
    assert n_obs == smap.stats["num_observations"] >= 2 * len(smap.points)


def test_recovers_query_poses_from_retrieval(room) -> None:
    scene, smap = room
    queries = scene.split("query")
    results = localize_structure(scene, queries, structure_map=smap)
    assert [r.index for r in results] == queries
    for r in results:
        gt = scene.w2c[r.index]
        start = scene.w2c[scene.index(r.retrieved[0])]
        assert r.status == "ok", r.reason
        assert len(r.retrieved) == 10 and r.num_inliers >= StructureConfig().min_inliers
        assert r.num_matches >= r.num_inliers and r.seconds > 0
        # the room is metric: within 2 cm and 0.5 deg, from starts tens of cm away
        assert translation_error(r.w2c, gt) < 0.02, r.name
        assert rotation_error_deg(r.w2c, gt) < 0.5, r.name
        assert translation_error(start, gt) > 0.1
        # the inliers reproject under gsffs's own projection with the returned pose
        xy, z = _project(r.inliers["camera"], r.w2c, r.inliers["xyz"])
        assert (z > 0).all()
        assert np.median(np.linalg.norm(xy - r.inliers["xy"], axis=1)) < 1.0
    assert set(results[0].record()) >= {"name", "status", "num_matches", "num_inliers", "seconds"}


def test_textureless_query_falls_back_to_retrieval(room, tmp_path) -> None:
    scene, smap = room
    q = scene.split("query")[0]
    cam = scene.cameras[q]
    flat = tmp_path / "flat.png"
    Image.fromarray(np.full((cam.height, cam.width, 3), 128, np.uint8)).save(flat)
    paths = list(scene.image_paths)
    paths[q] = flat
    blank = dataclasses.replace(scene, image_paths=paths)
    (r,) = localize_structure(blank, [q], structure_map=smap)
    assert r.status == "failed" and r.num_matches == 0 and r.num_inliers == 0
    assert "no pose" in r.reason
    np.testing.assert_array_equal(r.w2c, scene.w2c[scene.index(r.retrieved[0])])


def test_too_few_inliers_falls_back(room) -> None:
    scene, smap = room
    q = scene.split("query")[1]
    (r,) = localize_structure(scene, [q], StructureConfig(min_inliers=100_000), structure_map=smap)
    assert r.status == "failed" and "too few" in r.reason and r.num_inliers > 0
    np.testing.assert_array_equal(r.w2c, scene.w2c[scene.index(r.retrieved[0])])


def test_pairs_and_custom_retrieval(room) -> None:
    scene, smap = room
    q = scene.split("query")[2]
    name = scene.names[q]
    near = [q - 1, q + 1, q - 2]  # mapping neighbours along the loop
    pairs = {name: [scene.names[j] for j in near]}
    cfg = StructureConfig(top_k=2)
    (r,) = localize_structure(scene, [q], cfg, pairs=pairs, structure_map=smap)
    assert r.retrieved == [scene.names[j] for j in near[:2]]
    assert r.status == "ok" and translation_error(r.w2c, scene.w2c[q]) < 0.02

    (r,) = localize_structure(
        scene, [q], cfg, retrieve=lambda image, k: near[:k], structure_map=smap
    )
    assert r.retrieved == pairs[name][:2] and r.status == "ok"

    with pytest.raises(InputError, match="no database image"):
        localize_structure(scene, [q], cfg, pairs={}, structure_map=smap)
    with pytest.raises(InputError, match="not mapping images"):
        localize_structure(scene, [q], cfg, retrieve=lambda image, k: [q], structure_map=smap)


def test_needs_a_mapping_split(room) -> None:
    scene, _ = room
    with pytest.raises(InputError, match="mapping split"):
        build_structure_map(dataclasses.replace(scene, splits={"mapping": [0]}))
