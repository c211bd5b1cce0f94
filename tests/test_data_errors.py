"""Every bad input raises one InputError naming the file / line / image and the problem."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from gsffs.data import load_scene
from gsffs.errors import InputError


def _image(path: Path, w: int = 64, h: int = 48) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((h, w, 3), 100, np.uint8)).save(path)


def _colmap(root: Path, model: str = "PINHOLE 64 48 50 50 32 24", size=(64, 48)) -> Path:
    """A 2-image COLMAP text model with images/ beside it."""
    m = root / "sparse" / "0"
    m.mkdir(parents=True)
    (m / "cameras.txt").write_text(f"# cams\n1 {model}\n")
    (m / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0.1 0 0 1 b.png\n\n")
    (m / "points3D.txt").write_text("")
    for n in ("a.png", "b.png"):
        _image(root / "images" / n, *size)
    return root


def _nerf(root: Path, frames: list[dict] | None = None, **meta) -> Path:
    _image(root / "a.png")
    if frames is None:
        frames = [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]
    (root / "transforms.json").write_text(json.dumps({"fl_x": 50, **meta, "frames": frames}))
    return root


def _seven(root: Path, pose: str | None = None) -> Path:
    seq = root / "seq-01"
    _image(seq / "frame-000000.color.png", 640, 480)
    text = "\n".join(" ".join(map(str, r)) for r in np.eye(4))
    (seq / "frame-000000.pose.txt").write_text(pose if pose is not None else text)
    (root / "TrainSplit.txt").write_text("sequence1\n")
    return root


def _raises(match: str, path: Path | str, **opts) -> InputError:
    with pytest.raises(InputError, match=match) as info:
        load_scene(path, **opts)
    return info.value


def test_colmap_ok_baseline(tmp_path: Path) -> None:
    assert len(load_scene(_colmap(tmp_path))) == 2


def test_missing_image(tmp_path: Path) -> None:
    root = _colmap(tmp_path)
    (root / "images" / "b.png").unlink()
    err = _raises("image file not found", root)
    assert err.path == root / "images" / "b.png"


def test_missing_image_nerf(tmp_path: Path) -> None:
    root = _nerf(tmp_path, [{"file_path": "nope.png", "transform_matrix": np.eye(4).tolist()}])
    assert _raises("not found", root).path == root / "nope.png"


def test_image_size_disagrees_with_intrinsics(tmp_path: Path) -> None:
    root = _colmap(tmp_path, size=(80, 60))
    err = _raises(r"'a.png' is 80x60 but its intrinsics are for 64x48", root)
    assert err.path == root / "images" / "a.png"


def test_image_size_disagrees_nerf(tmp_path: Path) -> None:
    _raises("is 64x48 but its intrinsics are for 100x48", _nerf(tmp_path, w=100, h=48))


def test_unknown_camera_model(tmp_path: Path) -> None:
    err = _raises("unknown camera model 'FOOBAR'", _colmap(tmp_path, "FOOBAR 64 48 50 32 24"))
    assert err.line == 2 and err.path.name == "cameras.txt"


def test_unsupported_camera_model(tmp_path: Path) -> None:
    root = _colmap(tmp_path, "OPENCV_FISHEYE 64 48 50 50 32 24 0 0 0 0")
    assert _raises("unsupported camera model 'OPENCV_FISHEYE'", root).line == 2


def test_unsupported_camera_model_binary(tmp_path: Path) -> None:
    """Binary models have no lines: the error names the camera, its image and the file."""
    import pycolmap

    src = _colmap(tmp_path / "src", "SIMPLE_PINHOLE 64 48 50 32 24")
    rec = pycolmap.Reconstruction(str(src / "sparse" / "0"))
    cam = rec.cameras[1]
    cam.model = pycolmap.CameraModelId.FOV
    cam.params = [50, 50, 32, 24, 0.1]
    out = tmp_path / "bin"
    (out / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(out / "sparse" / "0"))
    (out / "images").symlink_to(src / "images")
    err = _raises(r"camera 1 of image 'a.png': unsupported camera model 'FOV'", out)
    assert err.path.name == "cameras.bin"


def test_nerf_not_a_rotation(tmp_path: Path) -> None:
    m = np.eye(4)
    m[:3, :3] *= 1.01
    root = _nerf(tmp_path, [{"file_path": "a.png", "transform_matrix": m.tolist()}])
    _raises(r"frames\[0\] \(a.png\) transform_matrix: not a rotation", root)


def test_nerf_reflection_is_not_a_rotation(tmp_path: Path) -> None:
    m = np.diag([1.0, 1.0, -1.0, 1.0])  # orthonormal, det -1
    root = _nerf(tmp_path, [{"file_path": "a.png", "transform_matrix": m.tolist()}])
    _raises("not a rotation.*det = -1", root)


def test_sevenscenes_not_a_rotation(tmp_path: Path) -> None:
    pose = "\n".join(" ".join(map(str, r)) for r in np.diag([2.0, 1, 1, 1]))
    _raises(r"seq-01/frame-000000.pose.txt: not a rotation", _seven(tmp_path, pose))


def test_sevenscenes_pose_not_4x4(tmp_path: Path) -> None:
    err = _raises("expected 4 numbers per line", _seven(tmp_path, "1 0 0 0\n0 1 0\n0 0 1 0\n"))
    assert err.line == 2 and err.path.name == "frame-000000.pose.txt"
    _raises("expected 4 lines", _seven(tmp_path / "b", "1 0 0 0\n0 1 0 0\n"))
    _raises("non-numeric", _seven(tmp_path / "c", "1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n"))


def test_sevenscenes_bad_split_line(tmp_path: Path) -> None:
    root = _seven(tmp_path)
    (root / "TestSplit.txt").write_text("sequence1\nseq 2\n")
    err = _raises("expected 'sequenceN'", root)
    assert err.line == 2 and err.path.name == "TestSplit.txt"
    (root / "TestSplit.txt").write_text("sequence7\n")
    _raises("seq-07 is not here", root)


def test_nerf_missing_keys(tmp_path: Path) -> None:
    root = _nerf(tmp_path, [{"file_path": "a.png"}])
    err = _raises(r"frames\[0\]: missing key 'transform_matrix'", root)
    assert err.path.name == "transforms.json"
    (root / "transforms.json").write_text(
        json.dumps({"frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]})
    )
    _raises("missing key 'fl_x' or 'camera_angle_x'", root)
    (root / "transforms.json").write_text(json.dumps({"fl_x": 50}))
    _raises("missing key 'frames'", root)
    (root / "transforms.json").write_text("{ not json")
    assert _raises("not valid JSON", root).line == 1


def test_nerf_bad_matrix(tmp_path: Path) -> None:
    root = _nerf(tmp_path, [{"file_path": "a.png", "transform_matrix": [[1, 0], [0, 1]]}])
    _raises("transform_matrix must be 4x4", root)


def test_split_names_unknown_image(tmp_path: Path) -> None:
    root = _colmap(tmp_path)
    (root / "split_mapping.txt").write_text("a\n")
    (root / "split_query.txt").write_text("b.png\n\nzebra.png\n")
    err = _raises("split names an image that is not in the scene: 'zebra.png'", root)
    assert err.line == 3 and err.path.name == "split_query.txt"


def test_split_overlap(tmp_path: Path) -> None:
    root = _colmap(tmp_path)
    (root / "split_mapping.txt").write_text("a\nb\n")
    (root / "split_query.txt").write_text("b.png\n")
    _raises("in both mapping and query", root)


def test_cambridge_malformed_line(tmp_path: Path) -> None:
    _image(tmp_path / "seq1" / "frame00001.png")
    (tmp_path / "dataset_train.txt").write_text("h\nh\n\nseq1/frame00001.png 1 2 3 1 0\n")
    err = _raises("8 fields", tmp_path, focal=50.0)
    assert err.line == 4


def test_nothing_recognised(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("hello")
    msg = str(_raises("no known scene format", tmp_path))
    for looked in ("transforms.json", "pose.txt", "cameras.{txt,bin}", "dataset_train.txt"):
        assert looked in msg


def test_path_not_found(tmp_path: Path) -> None:
    _raises("path not found", tmp_path / "nothing")


def test_unknown_option_and_format(tmp_path: Path) -> None:
    root = _colmap(tmp_path)
    _raises("unexpected keyword argument 'focal'", root, focal=3)
    _raises("unknown format 'ply'", root, format="ply")


def test_missing_depth_map(tmp_path: Path) -> None:
    root = _seven(tmp_path)
    seq = root / "seq-01"
    _image(seq / "frame-000001.color.png", 640, 480)
    (seq / "frame-000001.pose.txt").write_text((seq / "frame-000000.pose.txt").read_text())
    Image.fromarray(np.full((480, 640), 1000, np.uint16)).save(seq / "frame-000000.depth.png")
    _raises("depth map of image 'seq-01/frame-000001.color.png' not found", root)
