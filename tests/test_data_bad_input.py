"""Broken scenes, built on the fly in tmp_path, and what each must give (issue #20, readers).

Every row of ``CASES`` builds one broken scene, from a shared sample (copied text files,
symlinked images) or from small synthetic files, and names the expected outcome: an
InputError whose message holds ``words`` (and whose ``path`` / ``line`` are ``file`` /
``line`` when given), or, with ``warn=True``, a scene that loads and a warning on stderr
holding ``words`` (also kept in ``scene.notes``).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from gsffs.data import load_scene
from gsffs.errors import InputError

LATIN1 = "\xe9".encode("latin-1")  # 'é' in Latin-1: not valid UTF-8 on its own

Built = tuple[Path, dict]


@dataclass(frozen=True)
class Case:
    id: str
    build: Callable[[Path, Path | None], Built]  # (tmp folder, shared sample) -> (path, opts)
    words: tuple[str, ...]
    data: str | None = None  # shared sample: 'fox', 'dino', 'stairs'
    file: str | None = None  # expected InputError.path.name
    line: int | None = None  # expected InputError.line
    warn: bool = False  # expect a scene and a warning on stderr instead of an error
    images: int | None = None  # with warn: the images left in the scene


# ---- building blocks ------------------------------------------------------------------------


def _mirror(src: Path, dst: Path) -> Path:
    """dst = src with its text files copied (to be broken) and everything else symlinked."""
    for p in sorted(src.rglob("*")):
        q = dst / p.relative_to(src)
        if p.is_dir():
            q.mkdir(parents=True, exist_ok=True)
            continue
        q.parent.mkdir(parents=True, exist_ok=True)
        if p.suffix in (".txt", ".json"):
            shutil.copyfile(p, q)
        else:
            q.symlink_to(p)
    return dst


def _bytes(text: str) -> bytes:
    """UTF-8, with lone surrogates (U+DC80..U+DCFF) written as the raw bytes they stand for."""
    return text.encode("utf-8", "surrogateescape")


def _set_line(path: Path, lineno: int, text: str | bytes) -> None:
    """Replace line ``lineno`` (1-based) of a text file, keeping the others byte for byte."""
    lines = path.read_bytes().split(b"\n")
    lines[lineno - 1] = text if isinstance(text, bytes) else _bytes(text)
    path.write_bytes(b"\n".join(lines))


def _edit_line(path: Path, lineno: int, field: int, value: str) -> None:
    """Set field ``field`` (0-based, whitespace-separated) of line ``lineno``."""
    parts = path.read_text().splitlines()[lineno - 1].split()
    parts[field] = value
    _set_line(path, lineno, " ".join(parts))


def _folder_instead(path: Path) -> None:
    path.unlink(missing_ok=True)
    path.mkdir()


def _image(path: Path, w: int = 64, h: int = 48) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((h, w, 3), 100, np.uint8)).save(path)


# ---- COLMAP ---------------------------------------------------------------------------------
# dino_sparse_ring/sparse/0: cameras.txt has camera k on line 2 + k; images.txt has image k on
# line 2 k + 2 and its (empty) POINTS2D line right after.


def _dino(tmp: Path, src: Path | None) -> Path:
    assert src is not None
    return _mirror(src, tmp)


def _dino_model(tmp: Path, src: Path | None) -> tuple[Path, Path]:
    root = _dino(tmp, src)
    return root, root / "sparse" / "0"


def _colmap_text(root: Path, cams: str, images: str) -> Path:
    """A tiny COLMAP text model with 64x48 images a.png, b.png in images/."""
    m = root / "sparse" / "0"
    m.mkdir(parents=True)
    (m / "cameras.txt").write_text(cams)
    (m / "images.txt").write_text(images)
    (m / "points3D.txt").write_text("")
    for n in ("a.png", "b.png"):
        _image(root / "images" / n)
    return m


_CAM = "1 PINHOLE 64 48 50 50 32 24\n"
_IMGS = "1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0.1 0 0 1 b.png\n\n"


def _colmap_binary(tmp: Path, cams: str = _CAM, images: str = _IMGS) -> Path:
    """The same tiny model written by pycolmap as a binary model (the text one removed)."""
    m = _colmap_text(tmp, cams, images)
    rec = pycolmap.Reconstruction(str(m))
    for f in m.iterdir():
        f.unlink()
    rec.write_binary(str(m))
    return m


def colmap_images_line(lineno: int, field: int, value: str) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root, m = _dino_model(tmp, src)
        _edit_line(m / "images.txt", lineno, field, value)
        return root, {}

    return build


def colmap_cameras_line(lineno: int, text: str | bytes) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root, m = _dino_model(tmp, src)
        _set_line(m / "cameras.txt", lineno, text)
        return root, {}

    return build


def colmap_images_set(lineno: int, text: str | bytes) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root, m = _dino_model(tmp, src)
        _set_line(m / "images.txt", lineno, text)
        return root, {}

    return build


def colmap_quat_zero(tmp: Path, src: Path | None) -> Built:
    root, m = _dino_model(tmp, src)
    for f in (1, 2, 3, 4):
        _edit_line(m / "images.txt", 6, f, "0")
    return root, {}


def colmap_camera_params(tmp: Path, src: Path | None) -> Built:
    return colmap_cameras_line(3, "1 PINHOLE 640 480 3310.4 3325.5 316.73")(tmp, src)


def colmap_no_points_line(tmp: Path, src: Path | None) -> Built:
    _colmap_text(tmp, _CAM, "1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0.1 0 0 1 b.png")
    return tmp, {}


def colmap_bom(tmp: Path, src: Path | None) -> Built:
    root, m = _dino_model(tmp, src)
    p = m / "cameras.txt"
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    return root, {}


def colmap_no_points3d(tmp: Path, src: Path | None) -> Built:
    root, m = _dino_model(tmp, src)
    (m / "points3D.txt").unlink()
    return root, {}


def colmap_points3d_bad(tmp: Path, src: Path | None) -> Built:
    root, m = _dino_model(tmp, src)
    (m / "points3D.txt").write_text("# points\n1 0.5 0.5\n")
    return root, {}


def colmap_split_folder(tmp: Path, src: Path | None) -> Built:
    root = _dino(tmp, src)
    _folder_instead(root / "split_query.txt")
    return root, {}


def colmap_split_latin1(tmp: Path, src: Path | None) -> Built:
    root = _dino(tmp, src)
    _set_line(root / "split_mapping.txt", 3, b"dinoSR000" + LATIN1 + b".png")
    return root, {}


def colmap_split_empty(tmp: Path, src: Path | None) -> Built:
    root = _dino(tmp, src)
    (root / "split_query.txt").write_text("# nothing yet\n")
    return root, {}


def colmap_binary_quat_zero(tmp: Path, src: Path | None) -> Built:
    _colmap_binary(tmp, images="1 1 0 0 0 0 0 0 1 a.png\n\n2 0 0 0 0 0.1 0 0 1 b.png\n\n")
    return tmp, {}


def colmap_binary_width_wrap(tmp: Path, src: Path | None) -> Built:
    # pycolmap reads -64 as 2^64 - 64 and writes that into cameras.bin
    _colmap_binary(tmp, cams="1 PINHOLE -64 48 50 50 32 24\n")
    return tmp, {}


def colmap_binary_truncated(tmp: Path, src: Path | None) -> Built:
    p = _colmap_binary(tmp) / "cameras.bin"
    p.write_bytes(p.read_bytes()[:20])
    return tmp, {}


def colmap_binary_unknown_camera(tmp: Path, src: Path | None) -> Built:
    p = _colmap_binary(tmp) / "images.bin"
    data = bytearray(p.read_bytes())
    # images.bin: uint64 count, then uint32 image_id, 7 doubles (q, t), uint32 camera_id
    data[8 + 4 + 56 : 8 + 4 + 56 + 4] = (7).to_bytes(4, "little")
    p.write_bytes(bytes(data))
    return tmp, {}


# ---- NeRF -----------------------------------------------------------------------------------


def _fox(tmp: Path, src: Path | None, edit: Callable[[dict], object]) -> Built:
    assert src is not None
    root = _mirror(src, tmp)
    meta = json.loads((root / "transforms.json").read_text())
    edit(meta)
    (root / "transforms.json").write_text(json.dumps(meta, indent=2))
    return root, {"downscale": 4}


def fox_edit(edit: Callable[[dict], object]) -> Callable[..., Built]:
    return lambda tmp, src: _fox(tmp, src, edit)


def _scale_rotation(meta: dict, k: int, s: float) -> None:
    m = np.array(meta["frames"][k]["transform_matrix"])
    m[:3, :3] *= s
    meta["frames"][k]["transform_matrix"] = m.tolist()


def _set_matrix(meta: dict, k: int, i: int, j: int, v: float) -> None:
    meta["frames"][k]["transform_matrix"][i][j] = v


def fox_bytes(old: bytes, new: bytes) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root, opts = _fox(tmp, src, lambda m: None)
        p = root / "transforms.json"
        p.write_bytes(p.read_bytes().replace(old, new, 1))
        return root, opts

    return build


def fox_split(edit: Callable[[Path], None]) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root, opts = _fox(tmp, src, lambda m: None)
        edit(root / "split_query.txt")
        return root, opts

    return build


def fox_json_folder(tmp: Path, src: Path | None) -> Built:
    root, opts = _fox(tmp, src, lambda m: None)
    _folder_instead(root / "transforms.json")
    return root, {**opts, "format": "nerf"}


def _nerf(tmp: Path, meta: dict, frame: dict | None = None) -> Built:
    _image(tmp / "a.png")
    f = {"file_path": "a.png", "transform_matrix": np.eye(4).tolist(), **(frame or {})}
    (tmp / "transforms.json").write_text(json.dumps({**meta, "frames": [f]}))
    return tmp, {}


def nerf(meta: dict, frame: dict | None = None) -> Callable[..., Built]:
    return lambda tmp, src: _nerf(tmp, meta, frame)


def nerf_top_list(tmp: Path, src: Path | None) -> Built:
    _image(tmp / "a.png")
    (tmp / "transforms.json").write_text(json.dumps([{"file_path": "a.png"}]))
    return tmp, {}


# ---- 7-Scenes -------------------------------------------------------------------------------
# 7scenes_stairs_sample: seq-01..04 with frames 000000..000002; TrainSplit 2, 3; TestSplit 1, 4.


def _stairs(tmp: Path, src: Path | None) -> Path:
    assert src is not None
    return _mirror(src, tmp)


def stairs_pose(seq: int, frame: int, text: str | bytes) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root = _stairs(tmp, src)
        p = root / f"seq-{seq:02d}" / f"frame-{frame:06d}.pose.txt"
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        return root, {}

    return build


def _pose_text(m: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.6e}" for v in row) for row in m) + "\n"


def stairs_drop_poses(seq: int, frames: list[int], **opts: object) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root = _stairs(tmp, src)
        for s in [seq] if seq else [1, 2, 3, 4]:
            for f in frames:
                (root / f"seq-{s:02d}" / f"frame-{f:06d}.pose.txt").unlink()
        return root, dict(opts)

    return build


def stairs_split(name: str, edit: Callable[[Path], None]) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        root = _stairs(tmp, src)
        edit(root / name)
        return root, {}

    return build


def stairs_pgt(lineno: int, field: int, value: str) -> Callable[..., Built]:
    """An SfM pseudo-GT list (identity poses, f = 525) with one field broken."""

    def build(tmp: Path, src: Path | None) -> Built:
        root = _stairs(tmp, src)
        names = sorted(f"{p.parent.name}/{p.name}" for p in root.glob("seq-*/frame-*.color.*"))
        lines = [f"{n} 1 0 0 0 0 0 0 525" for n in names]
        parts = lines[lineno - 1].split()
        parts[field] = value
        lines[lineno - 1] = " ".join(parts)
        (tmp.parent / "pgt.txt").write_bytes(_bytes("\n".join(lines) + "\n"))
        return root, {"pgt": tmp.parent / "pgt.txt"}

    return build


def _write_lines(text: str | bytes) -> Callable[[Path], None]:
    return lambda p: p.write_bytes(text if isinstance(text, bytes) else text.encode())


# ---- Cambridge ------------------------------------------------------------------------------


def cambridge(
    row: str | bytes = "seq1/frame00001.png 1 2 3 1 0 0 0",
    focal: float | None = 50.0,
    nvm: str | None = None,
) -> Callable[..., Built]:
    def build(tmp: Path, src: Path | None) -> Built:
        _image(tmp / "seq1" / "frame00001.png")
        head = b"Cambridge Landmarks\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
        (tmp / "dataset_train.txt").write_bytes(
            head + (row if isinstance(row, bytes) else row.encode())
        )
        if nvm is not None:
            (tmp / "reconstruction.nvm").write_text(nvm)
        return tmp, {} if focal is None else {"focal": focal}

    return build


def cambridge_train_folder(tmp: Path, src: Path | None) -> Built:
    _image(tmp / "seq1" / "frame00001.png")
    (tmp / "dataset_test.txt").write_text("h\nh\n\nseq1/frame00001.png 1 2 3 1 0 0 0\n")
    (tmp / "dataset_train.txt").mkdir()
    return tmp, {"focal": 50.0}


# ---- the table ------------------------------------------------------------------------------

DINO, FOX, STAIRS = "dino", "fox", "stairs"
C = Case
NAN = float("nan")
# One row per broken scene: id, builder, words the message must hold, shared sample, file, line.
# fmt: off
CASES: list[Case] = [
    # 1. poses: zero / non-finite / non-unit quaternions, non-rotations, NaN, last row
    C("colmap-quat-zero", colmap_quat_zero, ("quaternion", "zero"), DINO, "images.txt", 6),
    C("colmap-quat-nan", colmap_images_line(8, 1, "nan"), ("non-finite",), DINO, "images.txt", 8),
    C("colmap-quat-norm-2", colmap_images_line(4, 1, "2"), ("norm", "not 1"), DINO,
      "images.txt", 4),
    C("colmap-bin-quat-zero", colmap_binary_quat_zero, ("'b.png'", "zero"), None, "images.bin"),
    C("nerf-nan", fox_edit(lambda m: _set_matrix(m, 3, 0, 3, NAN)),
      ("frames[3]", "non-finite"), FOX, "transforms.json"),
    C("nerf-not-rotation", fox_edit(lambda m: _scale_rotation(m, 5, 2.0)),
      ("frames[5]", "not a rotation"), FOX, "transforms.json"),
    C("nerf-last-row", fox_edit(lambda m: _set_matrix(m, 0, 3, 2, 1.0)),
      ("frames[0]", "last row"), FOX, "transforms.json"),
    C("7s-pose-nan", stairs_pose(2, 1, _pose_text(np.diag([1.0, NAN, 1, 1]))),
      ("non-finite",), STAIRS, "frame-000001.pose.txt"),
    C("7s-pose-not-rotation", stairs_pose(3, 2, _pose_text(np.diag([1.1, 1, 1, 1]))),
      ("not a rotation",), STAIRS, "frame-000002.pose.txt"),
    C("7s-pgt-quat-zero", stairs_pgt(3, 1, "0"), ("zero",), STAIRS, "pgt.txt", 3),
    C("cambridge-quat-zero", cambridge("seq1/frame00001.png 1 2 3 0 0 0 0"),
      ("quaternion", "zero"), None, "dataset_train.txt", 4),
    C("cambridge-center-nan", cambridge("seq1/frame00001.png nan 2 3 1 0 0 0"),
      ("non-finite",), None, "dataset_train.txt", 4),
    # 2. 7-Scenes frames without a pose file
    C("7s-missing-poses", stairs_drop_poses(2, [1, 2]),
      ("2 frame(s)", "seq-02", "frame-000001.color.jpg", "no pose file"), STAIRS, warn=True,
      images=12 - 2),
    C("7s-seq-without-poses", stairs_drop_poses(3, [0, 1, 2]),
      ("seq-03", "no pose file"), STAIRS, "seq-03"),
    C("7s-no-poses-at-all", stairs_drop_poses(0, [0, 1, 2], format="7scenes"),
      ("no pose file", "frame-000000.color.jpg"), STAIRS),
    # 3. text that is not UTF-8 (and a byte-order mark COLMAP cannot read)
    C("colmap-cameras-latin1", colmap_cameras_line(2, b"# cam" + LATIN1 + b"ras"),
      ("not UTF-8",), DINO, "cameras.txt", 2),
    C("colmap-images-latin1", colmap_images_line(8, 9, "dinoSR0003\udce9.png"),
      ("not UTF-8",), DINO, "images.txt", 8),
    C("colmap-split-latin1", colmap_split_latin1, ("not UTF-8",), DINO, "split_mapping.txt", 3),
    C("nerf-json-latin1", fox_bytes(b'"camera_angle_x"', b'"camera_angl' + LATIN1 + b'_x"'),
      ("not UTF-8",), FOX, "transforms.json", 2),
    C("nerf-split-latin1", fox_split(_write_lines(b"0005\n001" + LATIN1 + b"\n")),
      ("not UTF-8",), FOX, "split_query.txt", 2),
    C("7s-pose-latin1", stairs_pose(1, 0, b"1 0 0 0\n0 1 0 0 " + LATIN1 + b"\n"),
      ("not UTF-8",), STAIRS, "frame-000000.pose.txt", 2),
    C("7s-split-latin1", stairs_split("TestSplit.txt", _write_lines(b"sequence1\n" + LATIN1)),
      ("not UTF-8",), STAIRS, "TestSplit.txt", 2),
    C("7s-pgt-latin1", stairs_pgt(2, 0, "seq-01/frame-000001\udce9.color.jpg"),
      ("not UTF-8",), STAIRS, "pgt.txt", 2),
    C("cambridge-latin1", cambridge(b"seq1/frame0000" + LATIN1 + b".png 1 2 3 1 0 0 0"),
      ("not UTF-8",), None, "dataset_train.txt", 4),
    C("colmap-bom", colmap_bom, ("byte-order mark",), DINO, "cameras.txt", 1),
    # 4. a folder where a file should be
    C("colmap-split-folder", colmap_split_folder, ("folder",), DINO, "split_query.txt"),
    C("nerf-split-folder", fox_split(_folder_instead), ("folder",), FOX, "split_query.txt"),
    C("nerf-json-folder", fox_json_folder, ("folder",), FOX, "transforms.json"),
    C("7s-split-folder", stairs_split("TrainSplit.txt", _folder_instead),
      ("folder",), STAIRS, "TrainSplit.txt"),
    C("cambridge-train-folder", cambridge_train_folder, ("folder",), None, "dataset_train.txt"),
    # 5. malformed COLMAP text / binary models
    C("colmap-camera-id-unknown", colmap_images_line(12, 8, "99"),
      ("camera 99", "cameras.txt"), DINO, "images.txt", 12),
    C("colmap-image-9-fields", colmap_images_set(4, "1 0.65 0.07 0.23 -0.72 0 0 1 dinoSR0001.png"),
      ("10 fields", "got 9"), DINO, "images.txt", 4),
    C("colmap-image-name-space", colmap_images_line(4, 9, "dino SR0001.png"),
      ("spaces",), DINO, "images.txt", 4),
    C("colmap-image-non-numeric", colmap_images_line(4, 5, "abc"),
      ("'abc'",), DINO, "images.txt", 4),
    C("colmap-image-id-twice", colmap_images_line(6, 0, "1"),
      ("image id 1", "twice"), DINO, "images.txt", 6),
    C("colmap-image-name-twice", colmap_images_line(6, 9, "dinoSR0001.png"),
      ("'dinoSR0001.png'", "twice"), DINO, "images.txt", 6),
    C("colmap-no-points2d-line", colmap_no_points_line, ("POINTS2D",), None, "images.txt", 3),
    C("colmap-points2d-count", colmap_images_set(5, "1.0 2.0"),
      ("POINTS2D", "multiple of 3"), DINO, "images.txt", 5),
    C("colmap-camera-params", colmap_camera_params,
      ("PINHOLE", "4 parameters", "got 3"), DINO, "cameras.txt", 3),
    C("colmap-camera-param-text", colmap_cameras_line(4, "2 PINHOLE 640 480 f 3325 316 200"),
      ("'f'",), DINO, "cameras.txt", 4),
    C("colmap-camera-param-nan", colmap_cameras_line(4, "2 PINHOLE 640 480 nan 3325 316 200"),
      ("non-finite",), DINO, "cameras.txt", 4),
    C("colmap-camera-focal-zero", colmap_cameras_line(5, "3 PINHOLE 640 480 0 3325 316 200"),
      ("focal", "> 0"), DINO, "cameras.txt", 5),
    C("colmap-camera-id-twice", colmap_cameras_line(4, "1 PINHOLE 640 480 3310 3325 316 200"),
      ("camera id 1", "twice"), DINO, "cameras.txt", 4),
    C("colmap-no-points3d", colmap_no_points3d, ("points3D.txt", "missing"), DINO),
    C("colmap-points3d-short", colmap_points3d_bad, ("fields",), DINO, "points3D.txt", 2),
    C("colmap-bin-truncated", colmap_binary_truncated, ("truncated",), None, "cameras.bin"),
    C("colmap-bin-camera-unknown", colmap_binary_unknown_camera,
      ("camera 7", "cameras.bin"), None, "images.bin"),
    # 6. width / height / focal that cannot be
    C("colmap-width-negative", colmap_cameras_line(3, "1 PINHOLE -640 480 3310 3325 316 200"),
      ("width", "-640"), DINO, "cameras.txt", 3),
    C("colmap-width-fraction", colmap_cameras_line(3, "1 PINHOLE 640.5 480 3310 3325 316 200"),
      ("width", "whole number"), DINO, "cameras.txt", 3),
    C("colmap-height-zero", colmap_cameras_line(6, "4 PINHOLE 640 0 3310 3325 316 200"),
      ("height", "> 0"), DINO, "cameras.txt", 6),
    C("colmap-bin-width-wrap", colmap_binary_width_wrap,
      ("width", "18446744073709551552"), None, "cameras.bin"),
    C("nerf-width-negative", fox_edit(lambda m: m.update(w=-1080)),
      ("width", "-1080"), FOX, "transforms.json"),
    C("nerf-width-fraction", fox_edit(lambda m: m.update(w=1080.5)),
      ("width", "whole number"), FOX, "transforms.json"),
    C("nerf-focal-zero", fox_edit(lambda m: m.update(fl_x=0)),
      ("focal", "> 0"), FOX, "transforms.json"),
    C("nerf-angle-zero", nerf({"camera_angle_x": 0}), ("camera_angle_x",), None,
      "transforms.json"),
    C("7s-pgt-focal-negative", stairs_pgt(2, 8, "-525"), ("focal", "> 0"), STAIRS, "pgt.txt", 2),
    C("cambridge-focal-zero", cambridge(focal=0.0), ("focal", "> 0")),
    C("cambridge-nvm-focal-nan",
      cambridge(focal=None, nvm="NVM_V3\n\n1\nseq1/frame00001.png nan 1 0 0 0 0 0 0 0 0\n"),
      ("focal", "non-finite"), None, "reconstruction.nvm", 4),
    # same kinds, found while reading
    C("nerf-top-level-list", nerf_top_list, ("JSON object",), None, "transforms.json"),
    C("nerf-depth-scale-text", nerf({"fl_x": 50, "depth_unit_scale_factor": "mm"}),
      ("depth_unit_scale_factor",), None, "transforms.json"),
    C("nerf-file-path-null", nerf({"fl_x": 50}, {"file_path": None}),
      ("file_path",), None, "transforms.json"),
    C("split-empty", colmap_split_empty, ("split_query.txt", "no images"), DINO, warn=True,
      images=16),
    C("7s-split-overlap", stairs_split("TestSplit.txt", _write_lines("sequence1\nsequence2\n")),
      ("both",), STAIRS, "TestSplit.txt"),
]
# fmt: on


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(
    case: Case, tmp_path: Path, request: pytest.FixtureRequest, capsys: pytest.CaptureFixture
) -> None:
    src = request.getfixturevalue(f"{case.data}_dir") if case.data else None
    path, opts = case.build(tmp_path / "scene", src)
    if case.warn:
        scene = load_scene(path, **opts)
        err = capsys.readouterr().err
        for w in case.words:
            assert w in err, f"{w!r} not in stderr {err!r}"
        assert any(case.words[-1] in n for n in scene.notes), scene.notes
        assert len(scene) == case.images
        return
    with pytest.raises(InputError) as info:
        load_scene(path, **opts)
    msg = str(info.value)
    for w in case.words:
        assert w in msg, f"{w!r} not in {msg!r}"
    if case.file is not None:
        assert info.value.path is not None and info.value.path.name == case.file, msg
    if case.line is not None:
        assert info.value.line == case.line, msg


def test_table_is_wide() -> None:
    assert len(CASES) >= 20 and len({c.id for c in CASES}) == len(CASES)
