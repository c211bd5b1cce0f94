"""COLMAP sparse models (text or binary, through pycolmap), hloc / Cambridge list files too.

Layout: the model in ``PATH``, ``PATH/sparse/0`` or ``PATH/sparse``; images in ``images/``
beside the model's dataset folder (or the folder itself, as hloc's Cambridge layout has them,
or ``images=``); splits from ``split_mapping.txt`` / ``split_query.txt`` or hloc's
``list_db.txt`` / ``list_query.txt`` (or ``mapping_list=`` / ``query_list=``); masks from
``masks/NAME.png`` when that folder exists (COLMAP's convention).

Camera models: PINHOLE and SIMPLE_PINHOLE as they are; SIMPLE_RADIAL, RADIAL and OPENCV are
undistorted to the pinhole with the same focal and principal point when images are loaded.

Models are checked here before pycolmap reads them, so a bad one is refused naming the file
(and, for text, the line): text models line by line (field counts, numbers, ids defined and
unique, camera models and their parameter counts, sizes > 0, focal lengths > 0, quaternions
non-zero and unit to 1e-3, the POINTS2D line of every image); binary models walked once for
their structure (truncation, camera ids, sizes, quaternions). What pycolmap still refuses
becomes an InputError naming the folder. Quaternions are normalised (pycolmap keeps them as
written). pycolmap reads the binary files when both kinds are there, and so do we.
"""

from __future__ import annotations

import functools
import re
import struct
from pathlib import Path

import numpy as np
import pycolmap

from gsffs.data.common import (
    Where,
    build_scene,
    check_pose,
    finite,
    first_existing,
    make_camera,
    pixels,
    read_bytes,
    read_text,
    splits_from_files,
)
from gsffs.data.scene import Scene
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera
from gsffs.geometry.conventions import quaternion_rotation

SUPPORTED_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


def find_model_dir(path: Path) -> Path | None:
    """The folder holding cameras/images files, among PATH, PATH/sparse/0, PATH/sparse."""
    for cand in (path, path / "sparse" / "0", path / "sparse"):
        for ext in ("txt", "bin"):
            if (cand / f"cameras.{ext}").is_file() and (cand / f"images.{ext}").is_file():
                return cand
    return None


def camera_to_pinhole(
    model: str,
    params: list[float],
    width: int,
    height: int,
    where: str,
    path: Path,
    line: int | None = None,
) -> tuple[PinholeCamera, np.ndarray | None]:
    """A COLMAP camera -> pinhole intrinsics and OpenCV distortion (k1, k2, p1, p2) or None."""
    if model not in SUPPORTED_MODELS:
        raise InputError(
            f"{where}: unsupported camera model {model!r} (supported: "
            f"{', '.join(SUPPORTED_MODELS)})",
            path,
            line,
        )
    p = [float(v) for v in params]
    if len(p) != _num_params(model):
        raise InputError(
            f"{where}: camera model {model} takes {_num_params(model)} parameters, got {len(p)}",
            path,
            line,
        )
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if model.startswith(("SIMPLE", "RADIAL")) else p[:4]
    cam = make_camera(fx, fy, cx, cy, width, height, path, line, where)
    if model in ("PINHOLE", "SIMPLE_PINHOLE"):
        return cam, None
    dist = {"SIMPLE_RADIAL": p[3:4] + [0, 0, 0], "RADIAL": p[3:5] + [0, 0], "OPENCV": p[4:8]}
    dist_arr = np.asarray(dist[model], dtype=np.float64)
    if not np.all(np.isfinite(dist_arr)):
        raise InputError(f"{where}: non-finite distortion parameter {p}", path, line)
    return cam, (dist_arr if np.any(dist_arr != 0) else None)


@functools.cache
def _num_params(model: str) -> int:
    return len(pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1).params)


def model_format(model_dir: Path) -> str:
    """'bin' or 'txt': the files pycolmap will read (binary first, as it does)."""
    for ext in ("bin", "txt"):
        if all((model_dir / f"{n}.{ext}").is_file() for n in ("cameras", "images", "points3D")):
            return ext
    ext = "txt" if (model_dir / "images.txt").is_file() else "bin"
    raise InputError(
        f"points3D.{ext} missing (COLMAP needs it beside cameras.{ext} and images.{ext}; an "
        "empty one will do)",
        model_dir / f"points3D.{ext}",
    )


# ---- text models: every line checked here, so errors name file and line ------------------
# (pycolmap's own messages are "Check failed: ..." without either, or IndexError.)


def _int(s: str, name: str, path: Path, line: int) -> int:
    try:
        v = int(s)
    except ValueError:
        raise InputError(f"{name} must be an integer, got {s!r}", path, line) from None
    if not 0 <= v < 2**32:  # COLMAP ids are uint32
        raise InputError(f"{name} must be in [0, 2^32), got {v}", path, line)
    return v


def _floats(parts: list[str], name: str, path: Path, line: int, what: str = "") -> list[float]:
    return [finite(x, f"{name} {k + 1}", path, line, what) for k, x in enumerate(parts)]


def _data_lines(path: Path) -> list[tuple[int, str]]:
    text = read_text(path, path.name, allow_bom=False)
    return [(k, raw) for k, raw in enumerate(text.splitlines(), start=1)]


def _scan_cameras_txt(path: Path) -> dict[int, int]:
    """{camera id: line} after checking every camera line."""
    known = set(pycolmap.CameraModelId.__members__) - {"INVALID"}
    out: dict[int, int] = {}
    for lineno, raw in _data_lines(path):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 5:
            raise InputError(
                f"malformed camera line {raw!r} (expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[])",
                path,
                lineno,
            )
        cid = _int(parts[0], "camera id", path, lineno)
        if cid in out:
            raise InputError(
                f"camera id {cid} appears twice (first on line {out[cid]})", path, lineno
            )
        model = parts[1]
        if model not in known:
            raise InputError(f"unknown camera model {model!r}", path, lineno)
        where = f"camera {cid}"
        w = pixels(parts[2], "width", path, lineno, where)
        h = pixels(parts[3], "height", path, lineno, where)
        params = _floats(parts[4:], "parameter", path, lineno, where)
        camera_to_pinhole(model, params, w, h, where, path, lineno)
        out[cid] = lineno
    return out


def _scan_images_txt(path: Path, cameras: dict[int, int], cameras_path: Path) -> None:
    """Check every image line and the POINTS2D line after it (two lines per image)."""
    lines = _data_lines(path)
    ids: dict[int, int] = {}
    names: dict[str, int] = {}
    k = 0
    while k < len(lines):
        lineno, raw = lines[k]
        k += 1
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        parts = raw.split()
        if len(parts) != 10:
            extra = " (COLMAP image names cannot hold spaces)" if len(parts) > 10 else ""
            raise InputError(
                "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME (10 fields), "
                f"got {len(parts)}{extra}",
                path,
                lineno,
            )
        iid = _int(parts[0], "image id", path, lineno)
        if iid in ids:
            raise InputError(
                f"image id {iid} appears twice (first on line {ids[iid]})", path, lineno
            )
        name = parts[9]
        values = [finite(x, f, path, lineno) for x, f in zip(parts[1:8], _POSE_FIELDS, strict=True)]
        quaternion_rotation(values[:4], path, lineno, f"image {name!r}")
        cid = _int(parts[8], "camera id", path, lineno)
        if cid not in cameras:
            raise InputError(
                f"image {name!r} names camera {cid}, which {cameras_path.name} does not define",
                path,
                lineno,
            )
        if name in names:
            raise InputError(
                f"image name {name!r} appears twice (first on line {names[name]})", path, lineno
            )
        ids[iid], names[name] = lineno, lineno
        if k >= len(lines):
            # pycolmap drops such an image without a word
            raise InputError(
                f"image {name!r} has no POINTS2D line after it (COLMAP expects two lines per "
                "image; the second may be empty)",
                path,
                lineno,
            )
        pts_line, pts_text = lines[k]
        k += 1
        pts = pts_text.split()
        if len(pts) % 3:
            raise InputError(
                f"POINTS2D line of image {name!r} must hold (X, Y, POINT3D_ID) triples: "
                f"{len(pts)} values is not a multiple of 3",
                path,
                pts_line,
            )
        _check_numbers(pts_text, "POINTS2D", path, pts_line)


def _check_numbers(text: str, name: str, path: Path, line: int) -> None:
    """Every field of ``text`` a finite number. A C-speed character test first (POINTS2D and
    points3D files can hold millions of values); only a line that fails it is parsed field by
    field. What passes the test but is still no number (say '1.2.3') pycolmap refuses."""
    if not _NUMERIC.fullmatch(text):
        for t in text.split():
            finite(t, f"{name} value", path, line)  # raises, naming the field


# Digits, signs, points and exponents only: no nan / inf / words.
_NUMERIC = re.compile(r"[-+0-9.eE \t\r]*")
_POSE_FIELDS = ("QW", "QX", "QY", "QZ", "TX", "TY", "TZ")


def _scan_points3d_txt(path: Path) -> None:
    for lineno, raw in _data_lines(path):
        parts = raw.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 8 or (len(parts) - 8) % 2:
            raise InputError(
                "expected POINT3D_ID X Y Z R G B ERROR TRACK[] (8 fields, then "
                f"IMAGE_ID POINT2D_IDX pairs), got {len(parts)} fields",
                path,
                lineno,
            )
        _check_numbers(raw, "points3D", path, lineno)


# ---- binary models: walked once for their structure, so a truncated or inconsistent file is
# named (pycolmap reads past the end of a truncated cameras.bin without a word).


class _Bytes:
    def __init__(self, path: Path) -> None:
        self.path, self.data, self.off = path, read_bytes(path, path.name), 0

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.off + size > len(self.data):
            raise InputError(
                f"truncated or corrupt: ends at byte {len(self.data)} inside {what}", self.path
            )
        out = struct.unpack_from(fmt, self.data, self.off)
        self.off += size
        return out

    def skip(self, size: int, what: str) -> None:
        if self.off + size > len(self.data):
            raise InputError(
                f"truncated or corrupt: ends at byte {len(self.data)} inside {what}", self.path
            )
        self.off += size

    def end(self) -> None:
        if self.off != len(self.data):
            raise InputError(
                f"corrupt: {len(self.data) - self.off} unexpected bytes after the last record",
                self.path,
            )


def _scan_cameras_bin(path: Path) -> set[int]:
    ids = {int(m): name for name, m in pycolmap.CameraModelId.__members__.items()}
    f = _Bytes(path)
    (n,) = f.take("<Q", "the camera count")
    out = set()
    for k in range(n):
        what = f"camera {k + 1} of {n}"
        cid, model_id, w, h = f.take("<IiQQ", what)
        if model_id not in ids or ids[model_id] == "INVALID":
            raise InputError(f"camera {cid}: unknown camera model id {model_id}", path)
        pixels(w, "width", path, None, f"camera {cid}")
        pixels(h, "height", path, None, f"camera {cid}")
        params = f.take(f"<{_num_params(ids[model_id])}d", what)
        if not np.all(np.isfinite(params)):
            raise InputError(f"camera {cid}: non-finite parameter {list(params)}", path)
        out.add(cid)
    f.end()
    return out


def _scan_images_bin(path: Path, cameras: set[int], cameras_path: Path) -> None:
    f = _Bytes(path)
    (n,) = f.take("<Q", "the image count")
    for k in range(n):
        what = f"image {k + 1} of {n}"
        _, *pose, cid = f.take("<I7dI", what)
        end = f.data.find(b"\0", f.off)
        if end < 0:
            raise InputError(f"truncated or corrupt: no end to the name of {what}", path)
        try:
            name = f.data[f.off : end].decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"the name of {what} is not UTF-8", path) from None
        f.off = end + 1
        quaternion_rotation(pose[:4], path, None, f"image {name!r}")
        if not np.all(np.isfinite(pose[4:])):
            raise InputError(f"image {name!r}: non-finite translation {pose[4:]}", path)
        if cid not in cameras:
            raise InputError(
                f"image {name!r} names camera {cid}, which {cameras_path.name} does not define",
                path,
            )
        (num_points,) = f.take("<Q", what)
        f.skip(24 * num_points, f"the points of image {name!r}")  # x, y: double; id: uint64
    f.end()


def check_model_files(model_dir: Path) -> str:
    """Check a model's files ourselves before pycolmap reads them; returns 'txt' or 'bin'."""
    ext = model_format(model_dir)
    cams, images = model_dir / f"cameras.{ext}", model_dir / f"images.{ext}"
    if ext == "txt":
        _scan_images_txt(images, _scan_cameras_txt(cams), cams)
        _scan_points3d_txt(model_dir / "points3D.txt")
    else:
        _scan_images_bin(images, _scan_cameras_bin(cams), cams)
    return ext


def read_reconstruction(model_dir: Path) -> pycolmap.Reconstruction:
    """pycolmap.Reconstruction of a model checked first (errors name file and line); what
    pycolmap still refuses becomes an InputError naming the folder and its files."""
    ext = check_model_files(model_dir)
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises ValueError, RuntimeError, IndexError ...
        raise InputError(
            f"pycolmap cannot read the COLMAP model (cameras.{ext}, images.{ext}, "
            f"points3D.{ext}): {e}",
            model_dir,
        ) from None


def model_poses(
    rec: pycolmap.Reconstruction, model_dir: Path
) -> dict[str, tuple[np.ndarray, PinholeCamera, np.ndarray | None]]:
    """{image name: (4x4 world-to-camera, pinhole camera, distortion)} of posed images."""
    ext = model_format(model_dir)
    cams_path, images_path = model_dir / f"cameras.{ext}", model_dir / f"images.{ext}"
    out = {}
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        if image.camera_id not in rec.cameras:
            raise InputError(
                f"image {image.name!r} names camera {image.camera_id}, which "
                f"{cams_path.name} does not define",
                images_path,
            )
        if image.name in out:
            raise InputError(f"image name {image.name!r} appears twice", images_path)
        cam = rec.cameras[image.camera_id]
        pin, dist = camera_to_pinhole(
            cam.model.name,
            list(cam.params),
            cam.width,
            cam.height,
            f"camera {image.camera_id} of image {image.name!r}",
            cams_path,
        )
        pose = image.cam_from_world()
        x, y, z, w = pose.rotation.quat  # Eigen's order
        w2c = np.eye(4)
        # normalised here: pycolmap keeps a text file's quaternion as written
        w2c[:3, :3] = quaternion_rotation([w, x, y, z], images_path, None, f"image {image.name!r}")
        w2c[:3, 3] = pose.translation
        out[image.name] = (check_pose(w2c, images_path, None, f"image {image.name!r}"), pin, dist)
    return out


def read_colmap(
    path: str | Path,
    *,
    downscale: float = 1.0,
    images: str | Path | None = None,
    mapping_list: str | Path | None = None,
    query_list: str | Path | None = None,
) -> Scene:
    """Read a COLMAP sparse model (text or binary) and its images into a Scene."""
    path = Path(path)
    if not path.exists():
        raise InputError("path not found", path)
    model_dir = find_model_dir(path)
    if model_dir is None:
        raise InputError(
            "no COLMAP model (cameras.txt/bin + images.txt/bin) here, in sparse/0 or in sparse",
            path,
        )
    root = path
    if model_dir == path:
        # Given the model folder itself: the dataset is above 'sparse/0' or 'sparse'.
        if model_dir.parent.name == "sparse":
            root = model_dir.parent.parent
        elif model_dir.name == "sparse":
            root = model_dir.parent
    rec = read_reconstruction(model_dir)
    posed = model_poses(rec, model_dir)
    names = sorted(posed)
    if not names:
        raise InputError("the COLMAP model has no posed images", model_dir)
    if images is not None:
        image_dir = Path(images)
    else:
        cands = [root / "images", root, model_dir.parent / "images"]
        image_dir = next((d for d in cands if (d / names[0]).is_file()), cands[0])
    notes: list[str] = []
    split_files = {
        "mapping": Path(mapping_list)
        if mapping_list
        else first_existing(root / "split_mapping.txt", root / "list_db.txt"),
        "query": Path(query_list)
        if query_list
        else first_existing(root / "split_query.txt", root / "list_query.txt"),
    }
    splits = splits_from_files(split_files, names, notes)
    mask_dir = root / "masks"
    mask_paths = [mask_dir / f"{n}.png" for n in names] if mask_dir.is_dir() else None
    points = colors = None
    if rec.num_points3D() > 0:
        pts = list(rec.points3D.values())
        points = np.array([p.xyz for p in pts], dtype=np.float64)
        colors = np.array([p.color for p in pts], dtype=np.uint8)
    else:
        notes.append("the COLMAP model has no 3D points")
    ext = model_format(model_dir)
    return build_scene(
        names=names,
        image_paths=[image_dir / n for n in names],
        native_cameras=[posed[n][1] for n in names],
        w2c=np.stack([posed[n][0] for n in names]),
        distortion=[posed[n][2] for n in names],
        pose_where=[Where(model_dir / f"images.{ext}", None, f"image {n!r}") for n in names],
        splits=splits,
        source={
            "format": "colmap",
            "metric": False,  # SfM models have an arbitrary scale
            "model_format": "text" if ext == "txt" else "binary",
            "path": str(path),
            "model_dir": str(model_dir),
            "image_dir": str(image_dir),
            "split_files": {k: str(v) for k, v in split_files.items() if v is not None},
        },
        downscale=downscale,
        mask_paths=mask_paths,
        points=points,
        colors=colors,
        notes=notes,
    )
