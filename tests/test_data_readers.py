"""Scene readers on the real data sets and on small synthetic layouts written to tmp_path."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from gsffs.data import detect_format, load_scene
from gsffs.data.cambridge import read_cambridge
from gsffs.data.colmap import read_colmap
from gsffs.errors import InputError
from gsffs.geometry import camera_center, matrix_to_quat_wxyz, quat_wxyz_to_matrix

pytestmark = pytest.mark.realdata


def _assert_rigid(w2c: np.ndarray) -> None:
    r = w2c[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", r, r), np.eye(3), atol=1e-6)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-6)
    assert np.allclose(w2c[:, 3], [0, 0, 0, 1])


def test_fox_nerf(fox_dir: Path) -> None:
    scene = load_scene(fox_dir, downscale=4)
    assert scene.source["format"] == "nerf"
    assert len(scene) == 67
    assert len(scene.split("mapping")) == 50 and len(scene.split("query")) == 17
    assert not set(scene.split("mapping")) & set(scene.split("query"))
    assert scene.w2c.dtype == np.float64 and scene.w2c.shape == (67, 4, 4)
    _assert_rigid(scene.w2c)
    cam = scene.cameras[0]
    assert (cam.width, cam.height) == (270, 480)
    assert cam.fx == pytest.approx(1375.52 / 4) and cam.cy == pytest.approx(965.268 / 4)
    assert all(d is not None for d in scene.distortion)  # k1 k2 p1 p2 removed on load
    img = scene.load_image(scene.split("query")[0])
    assert img.shape == (480, 270, 3) and img.dtype == np.float32
    assert 0.0 <= img.min() and img.max() <= 1.0 and img.std() > 0.05
    assert not scene.has_depth and scene.points is None
    # transform_matrix is camera-to-world OpenGL: the center is its last column.
    frame = json.loads((fox_dir / "transforms.json").read_text())["frames"][0]
    i = scene.index(frame["file_path"])
    assert np.allclose(scene.centers[i], np.array(frame["transform_matrix"])[:3, 3])
    scale = scene.scale_facts()
    assert scale["median_camera_distance"] > 0


def test_dino_colmap_text(dino_dir: Path) -> None:
    scene = load_scene(dino_dir)
    assert scene.source["format"] == "colmap" and scene.source["model_format"] == "text"
    assert len(scene) == 16
    assert len(scene.split("mapping")) == 12 and len(scene.split("query")) == 4
    assert scene.names[scene.split("query")[0]] == "dinoSR0004.png"
    _assert_rigid(scene.w2c)
    # images.txt line of dinoSR0001: quaternion wxyz + translation, world-to-camera.
    q = [0.650321349623, 0.071411959137, 0.231009460355, -0.720151060677]
    t = [-0.010415508744, -0.029427888367, 0.673097816109]
    i = scene.index("dinoSR0001.png")
    assert np.allclose(scene.w2c[i, :3, :3], quat_wxyz_to_matrix(q), atol=1e-9)
    assert np.allclose(scene.w2c[i, :3, 3], t)
    assert scene.cameras[i].fx == pytest.approx(3310.4)
    assert scene.points is None and "no 3D points" in " ".join(scene.notes)
    assert scene.load_image(i).shape == (480, 640, 3)


def test_dino_colmap_binary_roundtrip(dino_dir: Path, tmp_path: Path) -> None:
    rec = pycolmap.Reconstruction(str(dino_dir / "sparse" / "0"))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    rec.write_binary(str(model))
    (tmp_path / "images").symlink_to(dino_dir / "images")
    for f in ("split_mapping.txt", "split_query.txt"):
        (tmp_path / f).write_text((dino_dir / f).read_text())
    text = load_scene(dino_dir)
    binary = load_scene(tmp_path)
    assert binary.source["model_format"] == "binary"
    assert binary.names == text.names
    assert np.allclose(binary.w2c, text.w2c, atol=1e-12)
    assert binary.cameras == text.cameras
    assert binary.splits == text.splits
    # The model folder given directly finds the dataset two levels up.
    assert read_colmap(model).names == text.names


def test_stairs_sevenscenes(stairs_dir: Path) -> None:
    scene = load_scene(stairs_dir)
    assert scene.source["format"] == "7scenes" and scene.source["pseudo_gt"] == "dslam"
    assert len(scene) == 12
    mapping = {scene.names[i].split("/")[0] for i in scene.split("mapping")}
    query = {scene.names[i].split("/")[0] for i in scene.split("query")}
    assert mapping == {"seq-02", "seq-03"} and query == {"seq-01", "seq-04"}
    _assert_rigid(scene.w2c)
    c = scene.cameras[0]
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (525, 525, 320, 240, 640, 480)
    # pose.txt is camera-to-world: its last column is the center.
    p = np.loadtxt(stairs_dir / "seq-01" / "frame-000000.pose.txt")
    i = scene.index("seq-01/frame-000000.color.jpg")
    assert np.allclose(scene.centers[i], p[:3, 3])
    assert scene.source["depth"]["registered_to_colour"] is False
    depth = scene.load_depth(i)
    raw = np.asarray(Image.open(stairs_dir / "seq-01" / "frame-000000.depth.png"))
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    invalid = (raw == 0) | (raw == 65535)
    assert invalid.any() and np.isnan(depth[invalid]).all()
    assert not np.isnan(depth[~invalid]).any()
    assert 0.3 < np.nanmin(depth) and np.nanmax(depth) < 8.0  # metres, indoor stairs
    assert 1.0 < np.nanmedian(depth) < 4.0
    assert np.allclose(depth[~invalid], raw[~invalid] / 1000.0)
    half = load_scene(stairs_dir, downscale=2)
    d2 = half.load_depth(i)
    assert d2.shape == (240, 320)
    assert np.nanmin(d2) >= np.nanmin(depth) and np.nanmax(d2) <= np.nanmax(depth)


def test_stairs_sfm_pseudo_gt(stairs_dir: Path, tmp_path: Path) -> None:
    """An SfM pseudo-GT list file replaces the dslam poses and is recorded in source."""
    scene = load_scene(stairs_dir)
    lines = []
    for n, w2c in zip(scene.names, scene.w2c, strict=True):
        q = matrix_to_quat_wxyz(w2c[:3, :3])
        t = w2c[:3, 3] + 0.01  # a different pose set
        lines.append(" ".join([n.replace(".jpg", ".png"), *map(str, q), *map(str, t), "520"]))
    pgt = tmp_path / "stairs_all.txt"
    pgt.write_text("\n".join(lines) + "\n")
    sfm = load_scene(stairs_dir, pgt=pgt)
    assert sfm.source["pseudo_gt"] == "sfm"
    assert np.allclose(sfm.w2c[:, :3, 3], scene.w2c[:, :3, 3] + 0.01)
    assert sfm.cameras[0].fx == 520
    assert load_scene(stairs_dir).summary()["source"]["pseudo_gt"] == "dslam"


def _write_image(path: Path, w: int, h: int, seed: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path)


def _cambridge(tmp_path: Path) -> tuple[Path, list[tuple[str, np.ndarray, np.ndarray]]]:
    """A tiny Cambridge scene: 2 train + 1 test frames, 64x36 images."""
    rng = np.random.default_rng(1)
    rows = []
    for k, split in enumerate(["train", "train", "test"]):
        name = f"seq1/frame{k + 1:05d}.png"
        _write_image(tmp_path / name, 64, 36, k)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        c = rng.normal(size=3)
        rows.append((split, name, c, q))
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for split in ("train", "test"):
        body = "".join(
            f"{n} {' '.join(map(str, c))} {' '.join(map(str, q))}\n"
            for s, n, c, q in rows
            if s == split
        )
        (tmp_path / f"dataset_{split}.txt").write_text(header + body)
    return tmp_path, [(n, c, q) for _, n, c, q in rows]


def test_cambridge_original(tmp_path: Path) -> None:
    root, rows = _cambridge(tmp_path)
    assert detect_format(root) == "cambridge"
    scene = load_scene(root, focal=50.0)
    assert scene.source["format"] == "cambridge"
    assert [len(scene.split(s)) for s in ("mapping", "query")] == [2, 1]
    for name, c, q in rows:
        i = scene.index(name)
        assert np.allclose(scene.centers[i], c)  # X Y Z is the camera center
        assert np.allclose(scene.w2c[i, :3, :3], quat_wxyz_to_matrix(q))  # WPQR is w2c
    cam = scene.cameras[0]
    assert (cam.fx, cam.cx, cam.cy, cam.width, cam.height) == (50.0, 32, 18, 64, 36)
    # The NVM supplies per-image focals when no focal is given.
    nvm = "NVM_V3\n\n3\n" + "".join(
        f"{n.replace('.png', '.jpg')} {40 + k} 1 0 0 0 0 0 0 0 0\n"
        for k, (n, _, _) in enumerate(rows)
    )
    (root / "reconstruction.nvm").write_text(nvm)
    scene = read_cambridge(root)
    assert [c.fx for c in scene.cameras] == [40, 41, 42]


def test_cambridge_needs_intrinsics(tmp_path: Path) -> None:
    root, _ = _cambridge(tmp_path)
    with pytest.raises(InputError, match="no intrinsics"):
        load_scene(root)


def test_nerf_synthetic_layout(tmp_path: Path) -> None:
    """camera_angle_x only, extension-less file paths, train/test json files as splits."""
    for split, n in (("train", 3), ("test", 2)):
        frames = []
        for k in range(n):
            _write_image(tmp_path / split / f"r_{k}.png", 40, 30, k)
            c2w = np.eye(4)
            c2w[:3, 3] = [k, 0, 4]
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": c2w.tolist()})
        (tmp_path / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": 0.69, "frames": frames})
        )
    scene = load_scene(tmp_path)
    assert scene.source["format"] == "nerf"
    assert [len(scene.split(s)) for s in ("mapping", "query")] == [3, 2]
    cam = scene.cameras[0]
    assert cam.fx == pytest.approx(20 / math.tan(0.345)) and (cam.cx, cam.cy) == (20, 15)
    # OpenGL identity camera looks down -z: in OpenCV axes its optical axis is -z too.
    assert np.allclose(scene.w2c[0, 2, :3], [0, 0, -1])
    assert np.allclose(camera_center(scene.w2c[1]), [1, 0, 4])
    assert "no split" not in " ".join(scene.notes)


def test_no_split_means_all_mapping(tmp_path: Path) -> None:
    _write_image(tmp_path / "a.png", 40, 30)
    (tmp_path / "transforms.json").write_text(
        json.dumps(
            {"fl_x": 30, "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}
        )
    )
    scene = load_scene(tmp_path)
    assert scene.splits == {"mapping": [0]}
    assert any("no split" in n for n in scene.notes)


def test_simple_radial_is_undistorted(tmp_path: Path) -> None:
    """A SIMPLE_RADIAL camera: the loaded image equals cv2's undistortion to the pinhole."""
    import cv2

    _write_image(tmp_path / "images" / "a.png", 80, 60)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 SIMPLE_RADIAL 80 60 70 40 30 -0.2\n")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (model / "points3D.txt").write_text("")
    scene = load_scene(tmp_path)
    assert scene.distortion[0] is not None
    img = scene.load_image(0)
    raw = np.asarray(Image.open(tmp_path / "images" / "a.png")).astype(np.float32) / 255
    k = np.array([[70, 0, 39.5], [0, 70, 29.5], [0, 0, 1.0]])
    ref = cv2.undistort(raw, k, np.array([-0.2, 0, 0, 0]))
    inner = (slice(10, 50), slice(10, 70))
    # cv2 interpolates uint8 in fixed point: a few grey levels off on a noise image.
    assert np.abs(img[inner] - ref[inner]).max() < 0.04
    assert np.abs(img[inner] - ref[inner]).mean() < 0.005
    assert np.abs(img[inner] - raw[inner]).mean() > 0.05  # it really changed
