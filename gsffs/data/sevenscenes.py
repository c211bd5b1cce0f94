"""Microsoft 7-Scenes layout: ``seq-XX/frame-XXXXXX.{color.png|color.jpg, pose.txt, depth.png}``.

``pose.txt`` is a 4x4 camera-to-world with OpenCV axes in metres (the depth-SLAM pseudo ground
truth, "dslam"); its rotations are orthonormal only to ~2e-4 as stored, so up to 1e-3 is
accepted and projected onto the nearest rotation. Colour intrinsics are f = 525,
c = (320, 240) at 640x480.

Depth: ``depth.png`` is uint16 millimetres, 0 and 65535 invalid, read as metres with NaN for
invalid. It is the raw depth-sensor image (f = 585), NOT registered to the colour camera: it is
stored as given and is only fit to serve as a rough prior (scale, near/far), not as per-pixel
colour-aligned depth.

Splits: ``TrainSplit.txt`` -> mapping, ``TestSplit.txt`` -> query (lines ``sequenceN``); a
sequence in both is refused.

A colour frame without its ``pose.txt`` is left out with a warning on stderr
(``[data] warning: ...``, kept in ``Scene.notes``) saying how many, in which sequence, and the
first; a sequence with colour frames and no pose file at all is refused.

SfM pseudo ground truth (Brachmann et al., ICCV 2021): ``pgt=`` a COLMAP model folder, or one or
more list files with lines ``name qw qx qy qz tx ty tz focal`` (world-to-camera, COLMAP
convention); the poses and focal lengths then replace the dslam ones, and
``source["pseudo_gt"]`` says which was used ("dslam" or "sfm"), as every report must.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gsffs.data.common import (
    Where,
    build_scene,
    check_pose,
    finite,
    make_camera,
    read_text,
    strip_ext,
    warn,
)
from gsffs.data.scene import DepthSpec, Scene
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera, c2w_opencv_to_w2c_opencv
from gsffs.geometry.conventions import quaternion_rotation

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
    text = read_text(path, "pose file")
    rows = [(k, r.split()) for k, r in enumerate(text.splitlines(), 1) if r.strip()]
    for k, r in rows:
        if len(r) != 4:
            raise InputError(f"expected 4 numbers per line (a 4x4 pose), got {len(r)}", path, k)
    if len(rows) != 4:
        raise InputError(f"expected 4 lines of 4 numbers (a 4x4 pose), got {len(rows)}", path)
    try:
        m = np.array([[float(v) for v in r] for _, r in rows])
    except ValueError:
        raise InputError("pose.txt has a non-numeric value", path) from None
    return check_pose(m, path, None, "", tol=ROTATION_TOL)


def nearest_rotation(r: np.ndarray) -> np.ndarray:
    """The rotation nearest to r in the Frobenius norm (SVD projection)."""
    u, _, vt = np.linalg.svd(r)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def _read_split(path: Path, seqs: dict[int, list[int]]) -> list[int]:
    out: list[int] = []
    for lineno, raw in enumerate(read_text(path, "split file").splitlines(), start=1):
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


def _no_pose_frames(seq_dir: Path, posed: set[str], notes: list[str]) -> None:
    """Colour frames without a pose file are left out: said on stderr, refused if that
    leaves nothing of the sequence (then it was surely not meant)."""
    colour = {p.name.split(".")[0]: p.name for p in seq_dir.glob("frame-*.color.*")}
    missing = [colour[stem] for stem in sorted(colour) if stem not in posed]
    if not missing:
        return
    if not posed:
        raise InputError(
            f"all {len(missing)} frame(s) have a colour image but no pose file "
            f"(frame-XXXXXX.pose.txt), first {missing[0]}: nothing is left of this sequence",
            seq_dir,
        )
    warn(
        f"{len(missing)} frame(s) have a colour image but no pose file and are left out, "
        f"first {missing[0]}",
        seq_dir,
        notes,
    )


def _read_pgt_lists(paths: list[Path]) -> dict[str, tuple[np.ndarray, PinholeCamera, Where]]:
    """{name without extension: (w2c, camera, where)} from SfM pseudo-GT list files."""
    out = {}
    for path in paths:
        text = read_text(path, "pseudo ground truth file")
        for lineno, raw in enumerate(text.splitlines(), start=1):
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
            w2c[:3, :3] = quaternion_rotation(v[:4], path, lineno)
            w2c[:3, 3] = v[4:7]
            focal = finite(v[7], "focal", path, lineno, positive=True)
            cam = make_camera(focal, focal, CX, CY, WIDTH, HEIGHT, path, lineno)
            out[strip_ext(parts[0])] = (check_pose(w2c, path, lineno), cam, Where(path, lineno))
    return out


def _read_pgt_model(path: Path) -> dict[str, tuple[np.ndarray, PinholeCamera, Where]]:
    from gsffs.data.colmap import find_model_dir, model_format, model_poses, read_reconstruction

    model_dir = find_model_dir(path)
    if model_dir is None:
        raise InputError("pseudo ground truth: no COLMAP model here", path)
    posed = model_poses(read_reconstruction(model_dir), model_dir)
    images = model_dir / f"images.{model_format(model_dir)}"
    return {
        strip_ext(n): (w2c, cam, Where(images, None, f"image {n!r}"))
        for n, (w2c, cam, _) in posed.items()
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
    notes: list[str] = []
    for seq, d in seq_dirs:
        pose_files = sorted(d.glob("frame-*.pose.txt"))
        _no_pose_frames(d, {p.name[: -len(".pose.txt")] for p in pose_files}, notes)
        for pose_file in pose_files:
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
            c2w[:3, :3] = nearest_rotation(c2w[:3, :3])
            w2cs.append(c2w_opencv_to_w2c_opencv(c2w))
            where.append(Where(pose_file))
            cams.append(PinholeCamera(FOCAL, FOCAL, CX, CY, WIDTH, HEIGHT))
    if not names:
        raise InputError("no seq-XX/frame-XXXXXX.pose.txt files here", path)
    splits: dict[str, list[int]] = {}
    for key, fname in (("mapping", "TrainSplit.txt"), ("query", "TestSplit.txt")):
        if (path / fname).exists():  # a folder of that name is refused by read_text
            splits[key] = _read_split(path / fname, seqs)
            if not splits[key]:
                warn("split file lists no sequences", path / fname, notes)
    both = set(splits.get("mapping", [])) & set(splits.get("query", []))
    if both:
        raise InputError(
            f"{len(both)} image(s) are in both TrainSplit.txt and TestSplit.txt, e.g. "
            f"{names[min(both)]!r}",
            path / "TestSplit.txt",
        )
    if not splits:
        notes.append("no TrainSplit.txt/TestSplit.txt: all images are in 'mapping'")
        splits = {"mapping": list(range(len(names)))}

    pseudo_gt = "dslam"
    if pgt is not None:
        pseudo_gt = "sfm"
        pgt_paths = [Path(p) for p in (pgt if isinstance(pgt, list) else [pgt])]
        if len(pgt_paths) == 1 and pgt_paths[0].is_dir():
            table = _read_pgt_model(pgt_paths[0])
        else:
            table = _read_pgt_lists(pgt_paths)
        for i, n in enumerate(names):
            entry = table.get(strip_ext(n))
            if entry is None:
                raise InputError(
                    f"image {n!r} has no pose in the pseudo ground truth", pgt_paths[0]
                )
            w2cs[i], cams[i], where[i] = entry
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
