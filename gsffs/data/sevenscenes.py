"""Microsoft 7-Scenes layout: ``seq-XX/frame-XXXXXX.{color.png|color.jpg, pose.txt, depth.png}``.

``pose.txt`` is a 4x4 camera-to-world with OpenCV axes in metres (the depth-SLAM pseudo ground
truth, "dslam"); its rotations are orthonormal only to ~2e-4 as stored, so up to 1e-3 is
accepted and projected onto the nearest rotation. Colour intrinsics are f = 525,
c = (320, 240) at 640x480.

Depth: ``depth.png`` is uint16 millimetres, 0 and 65535 invalid, read as metres with NaN for
invalid. It is the raw depth-sensor image (f = 585), NOT registered to the colour camera: it is
stored as given and is only fit to serve as a rough prior (scale, near/far), not as per-pixel
colour-aligned depth.

Splits: ``TrainSplit.txt`` -> mapping, ``TestSplit.txt`` -> query (lines ``sequenceN``).

SfM pseudo ground truth (Brachmann et al., ICCV 2021): ``pgt=`` a COLMAP model folder, or one or
more list files with lines ``name qw qx qy qz tx ty tz focal`` (world-to-camera, COLMAP
convention); the poses and focal lengths then replace the dslam ones, and
``source["pseudo_gt"]`` says which was used ("dslam" or "sfm"), as every report must.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gsffs.data.common import build_scene, strip_ext
from gsffs.data.scene import DepthSpec, Scene
from gsffs.errors import InputError
from gsffs.geometry import (
    PinholeCamera,
    c2w_opencv_to_w2c_opencv,
    check_rotation,
    quat_wxyz_to_matrix,
)

FOCAL, CX, CY, WIDTH, HEIGHT = 525.0, 320.0, 240.0, 640, 480
DEPTH_FOCAL = 585.0
# The dslam poses are stored orthonormal only to ~2e-4 (a slight scale in R): accept up to
# this, then project onto the nearest rotation so the Scene holds exact ones.
ROTATION_TOL = 1e-3
_SEQ = re.compile(r"^seq-(\d+)$")
_SPLIT_LINE = re.compile(r"^sequence(\d+)$")


def is_sevenscenes(path: Path) -> bool:
    """A folder with seq-XX sub-folders holding frame-XXXXXX.pose.txt files."""
    return path.is_dir() and any(
        _SEQ.match(d.name) and next(d.glob("frame-*.pose.txt"), None) is not None
        for d in path.iterdir()
        if d.is_dir()
    )


def read_pose_txt(path: Path) -> np.ndarray:
    """A 4x4 matrix of numbers from a 7-Scenes pose.txt."""
    rows = [(k, r.split()) for k, r in enumerate(path.read_text().splitlines(), 1) if r.strip()]
    for k, r in rows:
        if len(r) != 4:
            raise InputError(f"expected 4 numbers per line (a 4x4 pose), got {len(r)}", path, k)
    if len(rows) != 4:
        raise InputError(f"expected 4 lines of 4 numbers (a 4x4 pose), got {len(rows)}", path)
    try:
        return np.array([[float(v) for v in r] for _, r in rows])
    except ValueError:
        raise InputError("pose.txt has a non-numeric value", path) from None


def nearest_rotation(r: np.ndarray) -> np.ndarray:
    """The rotation nearest to r in the Frobenius norm (SVD projection)."""
    u, _, vt = np.linalg.svd(r)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def _read_split(path: Path, seqs: dict[int, list[int]]) -> list[int]:
    out: list[int] = []
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        m = _SPLIT_LINE.match(line)
        if m is None:
            raise InputError(f"expected 'sequenceN', got {raw!r}", path, lineno)
        seq = int(m.group(1))
        if seq not in seqs:
            raise InputError(
                f"split names sequence {seq}, but seq-{seq:02d} is not here", path, lineno
            )
        out.extend(seqs[seq])
    return out


def _read_pgt_lists(paths: list[Path]) -> dict[str, tuple[np.ndarray, float, str]]:
    """{name without extension: (w2c, focal, where)} from SfM pseudo-GT list files."""
    out = {}
    for path in paths:
        if not path.is_file():
            raise InputError("pseudo ground truth file not found", path)
        for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
            parts = raw.split()
            if not parts or parts[0].startswith("#"):
                continue
            if len(parts) != 9:
                raise InputError(
                    f"expected 'name qw qx qy qz tx ty tz focal', got {raw!r}", path, lineno
                )
            try:
                v = np.array([float(x) for x in parts[1:]])
            except ValueError:
                raise InputError(f"non-numeric value in {raw!r}", path, lineno) from None
            w2c = np.eye(4)
            w2c[:3, :3] = quat_wxyz_to_matrix(v[:4])
            w2c[:3, 3] = v[4:7]
            out[strip_ext(parts[0])] = (w2c, float(v[7]), f"{path}, line {lineno}")
    return out


def _read_pgt_model(path: Path) -> dict[str, tuple[np.ndarray, PinholeCamera, str]]:
    from gsffs.data.colmap import find_model_dir, model_poses, read_reconstruction

    model_dir = find_model_dir(path)
    if model_dir is None:
        raise InputError("pseudo ground truth: no COLMAP model here", path)
    posed = model_poses(read_reconstruction(model_dir), model_dir)
    return {
        strip_ext(n): (w2c, cam, f"{model_dir}: image {n!r}") for n, (w2c, cam, _) in posed.items()
    }


def read_sevenscenes(
    path: str | Path,
    *,
    downscale: float = 1.0,
    pgt: str | Path | list[str | Path] | None = None,
) -> Scene:
    """Read one 7-Scenes scene folder (optionally with the SfM pseudo ground truth)."""
    path = Path(path)
    if not path.is_dir():
        raise InputError("7-Scenes scene folder not found", path)
    seq_dirs = sorted(
        (int(m.group(1)), d) for d in path.iterdir() if d.is_dir() and (m := _SEQ.match(d.name))
    )
    names, image_paths, depth_paths, w2cs, where, cams = [], [], [], [], [], []
    seqs: dict[int, list[int]] = {}
    for seq, d in seq_dirs:
        for pose_file in sorted(d.glob("frame-*.pose.txt")):
            stem = pose_file.name[: -len(".pose.txt")]
            color = next(
                (
                    d / f"{stem}.color.{e}"
                    for e in ("png", "jpg")
                    if (d / f"{stem}.color.{e}").is_file()
                ),
                d / f"{stem}.color.png",
            )
            seqs.setdefault(seq, []).append(len(names))
            names.append(f"{d.name}/{color.name}")
            image_paths.append(color)
            depth_paths.append(d / f"{stem}.depth.png")
            c2w = read_pose_txt(pose_file)
            check_rotation(c2w[:3, :3], str(pose_file), tol=ROTATION_TOL)
            c2w[:3, :3] = nearest_rotation(c2w[:3, :3])
            w2cs.append(c2w_opencv_to_w2c_opencv(c2w))
            where.append(f"{pose_file}")
            cams.append(PinholeCamera(FOCAL, FOCAL, CX, CY, WIDTH, HEIGHT))
    if not names:
        raise InputError("no seq-XX/frame-XXXXXX.pose.txt files here", path)
    notes: list[str] = []
    splits: dict[str, list[int]] = {}
    for key, fname in (("mapping", "TrainSplit.txt"), ("query", "TestSplit.txt")):
        if (path / fname).is_file():
            splits[key] = _read_split(path / fname, seqs)
    if not splits:
        notes.append("no TrainSplit.txt/TestSplit.txt: all images are in 'mapping'")
        splits = {"mapping": list(range(len(names)))}

    pseudo_gt = "dslam"
    if pgt is not None:
        pseudo_gt = "sfm"
        pgt_paths = [Path(p) for p in (pgt if isinstance(pgt, list) else [pgt])]
        if len(pgt_paths) == 1 and pgt_paths[0].is_dir():
            table = _read_pgt_model(pgt_paths[0])
            get_cam = lambda entry: entry[1]  # noqa: E731
        else:
            table = _read_pgt_lists(pgt_paths)
            get_cam = lambda entry: PinholeCamera(  # noqa: E731
                entry[1], entry[1], CX, CY, WIDTH, HEIGHT
            )
        for i, n in enumerate(names):
            entry = table.get(strip_ext(n))
            if entry is None:
                raise InputError(
                    f"image {n!r} has no pose in the pseudo ground truth", pgt_paths[0]
                )
            w2cs[i], cams[i], where[i] = entry[0], get_cam(entry), entry[2]
    have_depth = [p.is_file() for p in depth_paths]
    depth = (
        DepthSpec(depth_paths, scale=0.001, invalid=(0, 65535), registered=False)
        if any(have_depth)
        else None
    )
    if depth is None:
        notes.append("no depth maps")
    return build_scene(
        names=names,
        image_paths=image_paths,
        native_cameras=cams,
        w2c=np.stack(w2cs),
        pose_where=where,
        splits=splits,
        source={
            "format": "7scenes",
            "path": str(path),
            "metric": True,
            "pseudo_gt": pseudo_gt,
            "pgt_path": None if pgt is None else str(pgt),
            "depth": None
            if depth is None
            else {
                "registered_to_colour": False,
                "sensor_focal": DEPTH_FOCAL,
                "units": "metres (uint16 mm in file; 0 and 65535 invalid -> NaN)",
                "use": "raw sensor depth, a prior only",
            },
        },
        downscale=downscale,
        depth=depth,
        notes=notes,
    )
