"""NeRF / instant-ngp / nerfstudio ``transforms.json``.

``transform_matrix`` is camera-to-world with OpenGL axes (x right, y up, z backward); it is
converted to gsffs world-to-camera with OpenCV axes. Intrinsics ``fl_x fl_y cx cy w h`` (or
``camera_angle_x`` / ``camera_angle_y``) are shared at the top level or given per frame;
OpenCV distortion ``k1 k2 p1 p2`` (and nerfstudio's ``k3``) is removed on load.

Splits: ``split_mapping.txt`` / ``split_query.txt`` beside the file (stems or names); or, for
the NeRF-synthetic layout, ``transforms_train.json`` -> mapping, ``transforms_test.json`` ->
query (``transforms_val.json`` is not used).

nerfstudio's ``applied_transform`` (the transform ns-process-data applied to the COLMAP world)
is not undone: any rigid world frame serves, and poses stay consistent among themselves. It is
kept in ``source["applied_transform"]`` for whoever must map back to the COLMAP world.
Per-frame ``mask_path`` and ``depth_file_path`` (scaled by ``depth_unit_scale_factor``,
default 1e-3, 0 = invalid) are read when every frame has them.

Checked as read (an InputError names the file and frame): ``w`` / ``h`` whole and > 0, focal
lengths > 0, ``camera_angle_*`` in (0, pi), every number finite, ``transform_matrix`` rigid with
last row (0, 0, 0, 1), paths strings.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from gsffs.data.common import (
    Where,
    build_scene,
    check_pose,
    finite,
    first_existing,
    image_size,
    make_camera,
    pixels,
    read_text,
    splits_from_files,
)
from gsffs.data.scene import DepthSpec, Scene
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera, c2w_opengl_to_w2c_opencv

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".PNG")
_DIST_KEYS = ("k1", "k2", "p1", "p2", "k3")


def is_nerf(path: Path) -> bool:
    """A transforms.json (or transforms_train.json) in the folder, or a .json file itself."""
    if path.is_file():
        return path.suffix == ".json"
    return (path / "transforms.json").is_file() or (path / "transforms_train.json").is_file()


def _load_json(path: Path) -> dict:
    try:
        data = json.loads(read_text(path, "transforms file"))
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON: {e.msg}", path, e.lineno) from None
    if not isinstance(data, dict):
        raise InputError(
            f"the top level must be a JSON object with a 'frames' list, got a "
            f"{type(data).__name__}",
            path,
        )
    if not isinstance(data.get("frames"), list):
        raise InputError("missing key 'frames' (a list of frames)", path)
    return data


def _resolve_image(base: Path, file_path: str) -> Path:
    p = base / file_path
    if p.suffix or p.is_file():
        return p
    # NeRF-synthetic writes 'train/r_0' without the extension.
    return next((p.with_suffix(e) for e in _IMAGE_EXTS if p.with_suffix(e).is_file()), p)


def _intrinsics(
    meta: dict, frame: dict, size: tuple[int, int], where: str, path: Path
) -> tuple[PinholeCamera, np.ndarray | None]:
    """Pinhole camera and distortion of one frame: frame keys override the shared ones."""

    def get(key: str):
        return frame.get(key, meta.get(key))

    w = pixels(get("w"), "width (w)", path, None, where) if get("w") is not None else size[0]
    h = pixels(get("h"), "height (h)", path, None, where) if get("h") is not None else size[1]
    # Each value is checked where it is used (finite, make_camera): the message names the key.
    if get("fl_x") is not None:
        fx = get("fl_x")
    elif get("camera_angle_x") is not None:
        fx = 0.5 * w / math.tan(0.5 * _angle(get("camera_angle_x"), "camera_angle_x", where, path))
    else:
        raise InputError(f"{where}: missing key 'fl_x' or 'camera_angle_x'", path)
    if get("fl_y") is not None:
        fy = get("fl_y")
    elif get("fl_x") is None and get("camera_angle_y") is not None:
        fy = 0.5 * h / math.tan(0.5 * _angle(get("camera_angle_y"), "camera_angle_y", where, path))
    else:
        fy = fx
    cx = get("cx") if get("cx") is not None else w / 2
    cy = get("cy") if get("cy") is not None else h / 2
    dist = np.array([finite(get(k) or 0.0, k, path, None, where) for k in _DIST_KEYS])
    model = get("camera_model")
    if model not in (None, "OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise InputError(f"{where}: unsupported camera model {model!r}", path)
    cam = make_camera(fx, fy, cx, cy, w, h, path, None, where)
    return cam, (dist if np.any(dist != 0) else None)


def _angle(value: object, key: str, where: str, path: Path) -> float:
    """A field of view in radians, in (0, pi): 0 would make the focal length infinite."""
    v = finite(value, key, path, None, where)
    if not 0 < v < math.pi:
        raise InputError(f"{where}: {key} must be in (0, pi) radians, got {v:g}", path)
    return v


def _frames(path: Path):
    """(shared metadata, frame, 'frames[k]') for each frame, with the required keys."""
    meta = _load_json(path)
    for k, frame in enumerate(meta["frames"]):
        where = f"frames[{k}]"
        if not isinstance(frame, dict):
            raise InputError(f"{where}: a frame must be an object", path)
        for key in ("file_path", "transform_matrix"):
            if key not in frame:
                raise InputError(f"{where}: missing key {key!r}", path)
        for key in ("file_path", "mask_path", "depth_file_path"):
            if key in frame and not isinstance(frame[key], str):
                raise InputError(f"{where}: {key} must be a string, got {frame[key]!r}", path)
        yield meta, frame, where


def read_nerf(path: str | Path, *, downscale: float = 1.0) -> Scene:
    """Read ``transforms.json`` (a file or its folder) into a Scene."""
    path = Path(path)
    if not path.exists():
        raise InputError("path not found", path)
    if path.is_dir():
        json_path = first_existing(path / "transforms.json")
        if json_path is None and (path / "transforms_train.json").is_file():
            json_files = {
                "mapping": path / "transforms_train.json",
                "query": path / "transforms_test.json",
            }
        elif json_path is None:
            raise InputError("no transforms.json here", path)
        else:
            json_files = {None: json_path}
    else:
        json_files = {None: path}
    # Only the NeRF-synthetic test file is optional; a missing or unreadable other one is
    # refused by read_text when it is loaded.
    files = {k: p for k, p in json_files.items() if k != "query" or p.exists()}
    base = next(iter(files.values())).parent

    names, image_paths, cams, dists, w2cs, where_list, split_of = [], [], [], [], [], [], []
    masks, depths = [], []
    depth_scale, applied, metric = 1e-3, None, False
    for split, jpath in files.items():
        for meta, frame, where in _frames(jpath):
            img = _resolve_image(base, str(frame["file_path"]))
            name = str(img.relative_to(base)) if img.is_relative_to(base) else str(img)
            size = image_size(img)  # header only; also checks that the file exists
            cam, dist = _intrinsics(meta, frame, size, where, jpath)
            try:
                c2w = np.array(frame["transform_matrix"], dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(f"{where}: transform_matrix is not numeric", jpath) from None
            if c2w.shape not in ((3, 4), (4, 4)):
                raise InputError(f"{where}: transform_matrix must be 4x4, got {c2w.shape}", jpath)
            c2w = check_pose(c2w, jpath, None, f"{where} ({name}) transform_matrix")
            names.append(name)
            image_paths.append(img)
            cams.append(cam)
            dists.append(dist)
            w2cs.append(c2w_opengl_to_w2c_opencv(c2w))
            where_list.append(Where(jpath, None, f"{where} ({name})"))
            split_of.append(split)
            masks.append(base / frame["mask_path"] if "mask_path" in frame else None)
            depths.append(base / frame["depth_file_path"] if "depth_file_path" in frame else None)
            if "depth_unit_scale_factor" in meta:
                depth_scale = finite(
                    meta["depth_unit_scale_factor"],
                    "depth_unit_scale_factor",
                    jpath,
                    positive=True,
                )
            applied = meta.get("applied_transform", applied)
            # Units are metres only where the file says so ("metric": true, or gsffs's room).
            metric = metric or bool(meta.get("metric", False)) or "gsffs_room" in meta

    notes: list[str] = []
    if None in files:
        d = base
        splits = splits_from_files(
            {
                "mapping": first_existing(d / "split_mapping.txt"),
                "query": first_existing(d / "split_query.txt"),
            },
            names,
            notes,
        )
    else:
        splits = {s: [i for i, x in enumerate(split_of) if x == s] for s in ("mapping", "query")}
    source = {
        "format": "nerf",
        "path": str(path),
        "files": [str(p) for p in files.values()],
        "metric": metric,
    }
    if applied is not None:
        source["applied_transform"] = applied
        notes.append("nerfstudio applied_transform kept in source, not undone")
    return build_scene(
        names=names,
        image_paths=image_paths,
        native_cameras=cams,
        w2c=np.stack(w2cs),
        distortion=dists,
        pose_where=where_list,
        splits=splits,
        source=source,
        downscale=downscale,
        mask_paths=masks if all(m is not None for m in masks) else None,
        depth=DepthSpec(depths, scale=depth_scale, invalid=(0,))
        if all(d is not None for d in depths)
        else None,
        notes=notes,
    )
