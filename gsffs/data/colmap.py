"""COLMAP sparse models (text or binary, through pycolmap), hloc / Cambridge list files too.

Layout: the model in ``PATH``, ``PATH/sparse/0`` or ``PATH/sparse``; images in ``images/``
beside the model's dataset folder (or the folder itself, as hloc's Cambridge layout has them,
or ``images=``); splits from ``split_mapping.txt`` / ``split_query.txt`` or hloc's
``list_db.txt`` / ``list_query.txt`` (or ``mapping_list=`` / ``query_list=``); masks from
``masks/NAME.png`` when that folder exists (COLMAP's convention).

Camera models: PINHOLE and SIMPLE_PINHOLE as they are; SIMPLE_RADIAL, RADIAL and OPENCV are
undistorted to the pinhole with the same focal and principal point when images are loaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from gsffs.data.common import build_scene, first_existing, splits_from_files
from gsffs.data.scene import Scene
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera

SUPPORTED_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


def find_model_dir(path: Path) -> Path | None:
    """The folder holding cameras/images files, among PATH, PATH/sparse/0, PATH/sparse."""
    for cand in (path, path / "sparse" / "0", path / "sparse"):
        for ext in ("txt", "bin"):
            if (cand / f"cameras.{ext}").is_file() and (cand / f"images.{ext}").is_file():
                return cand
    return None


def camera_to_pinhole(
    model: str, params: list[float], width: int, height: int, where: str, path: Path
) -> tuple[PinholeCamera, np.ndarray | None]:
    """A COLMAP camera -> pinhole intrinsics and OpenCV distortion (k1, k2, p1, p2) or None."""
    p = [float(v) for v in params]
    if model == "PINHOLE":
        return PinholeCamera(p[0], p[1], p[2], p[3], width, height), None
    if model == "SIMPLE_PINHOLE":
        return PinholeCamera(p[0], p[0], p[1], p[2], width, height), None
    if model == "SIMPLE_RADIAL":
        cam, dist = PinholeCamera(p[0], p[0], p[1], p[2], width, height), [p[3], 0, 0, 0]
    elif model == "RADIAL":
        cam, dist = PinholeCamera(p[0], p[0], p[1], p[2], width, height), [p[3], p[4], 0, 0]
    elif model == "OPENCV":
        cam, dist = PinholeCamera(p[0], p[1], p[2], p[3], width, height), p[4:8]
    else:
        raise InputError(
            f"{where}: unsupported camera model {model!r} (supported: "
            f"{', '.join(SUPPORTED_MODELS)})",
            path,
        )
    dist_arr = np.asarray(dist, dtype=np.float64)
    return cam, (dist_arr if np.any(dist_arr != 0) else None)


def _prescan_cameras_txt(path: Path) -> None:
    """Give text models a line number for bad camera lines (pycolmap's error has none)."""
    known = set(pycolmap.CameraModelId.__members__)
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 5:
            raise InputError(f"malformed camera line {raw!r}", path, lineno)
        if parts[1] not in known:
            raise InputError(f"unknown camera model {parts[1]!r}", path, lineno)
        if parts[1] not in SUPPORTED_MODELS:
            raise InputError(
                f"unsupported camera model {parts[1]!r} (supported: {', '.join(SUPPORTED_MODELS)})",
                path,
                lineno,
            )


def read_reconstruction(model_dir: Path) -> pycolmap.Reconstruction:
    """pycolmap.Reconstruction with errors turned into InputError naming the folder."""
    if (model_dir / "cameras.txt").is_file():
        _prescan_cameras_txt(model_dir / "cameras.txt")
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as e:
        raise InputError(f"cannot read COLMAP model: {e}", model_dir) from None


def model_poses(
    rec: pycolmap.Reconstruction, model_dir: Path
) -> dict[str, tuple[np.ndarray, PinholeCamera, np.ndarray | None]]:
    """{image name: (4x4 world-to-camera, pinhole camera, distortion)} of posed images."""
    ext = "txt" if (model_dir / "images.txt").is_file() else "bin"
    out = {}
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        pin, dist = camera_to_pinhole(
            cam.model.name,
            list(cam.params),
            cam.width,
            cam.height,
            f"camera {image.camera_id} of image {image.name!r}",
            model_dir / f"cameras.{ext}",
        )
        w2c = np.eye(4)
        w2c[:3, :] = image.cam_from_world().matrix()
        out[image.name] = (w2c, pin, dist)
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
    for p in split_files.values():
        if p is not None and not p.is_file():
            raise InputError("split file not found", p)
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
    ext = "txt" if (model_dir / "images.txt").is_file() else "bin"
    return build_scene(
        names=names,
        image_paths=[image_dir / n for n in names],
        native_cameras=[posed[n][1] for n in names],
        w2c=np.stack([posed[n][0] for n in names]),
        distortion=[posed[n][2] for n in names],
        pose_where=[f"{model_dir / ('images.' + ext)}: image {n!r}" for n in names],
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
