"""What every reader shares: validation, working resolution, split files, Scene assembly.

Bad input is refused by a few shared checks, so every reader says the same thing the same way,
naming the file (and line) in an InputError: ``read_text`` (missing / not a regular file / not
UTF-8), ``pixels`` and ``make_camera`` (sizes and focal lengths), ``geometry.quaternion_rotation``
and ``check_pose`` (poses). What is dropped or odd but usable is reported by ``warn``: a line on
stderr, as gsffs's progress lines (``[data] warning: ...``), kept in ``Scene.notes`` too.
"""

from __future__ import annotations

import codecs
import math
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
from PIL import Image

from gsffs.data.scene import DepthSpec, Scene
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera

# Largest image side accepted: beyond any camera, far below what a negative number written as
# unsigned becomes (-640 -> 18446744073709550976), which is what it catches.
MAX_PIXELS = 1 << 20


class Where(NamedTuple):
    """Where a value came from, for messages: file, line (None if none), what it is ('' = the
    file's one thing, e.g. a 7-Scenes pose.txt)."""

    path: Path | str | None
    line: int | None = None
    what: str = ""


def _lead(what: str) -> str:
    return f"{what}: " if what else ""


def warn(problem: str, path: Path | str | None = None, notes: list[str] | None = None) -> None:
    """Report something dropped or odd but usable: a line on stderr, and in ``notes``."""
    text = f"{path}: {problem}" if path is not None else problem
    print(f"[data] warning: {text}", file=sys.stderr, flush=True)
    if notes is not None:
        notes.append(f"warning: {text}")


def read_bytes(path: Path | str, what: str = "file") -> bytes:
    """The bytes of a regular file; InputError naming it if missing, a folder or unreadable."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} not found", path)
    if not path.is_file():
        kind = "a folder" if path.is_dir() else "not a regular file"
        raise InputError(f"{what} is {kind}, expected a regular file", path)
    try:
        return path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror}", path) from None


def read_text(path: Path | str, what: str = "file", *, allow_bom: bool = True) -> str:
    """The text of a UTF-8 file (one helper for every text file a reader opens).

    InputError naming the file (and the line of the first bad byte) if it is not UTF-8, plus
    ``read_bytes``'s. A leading byte-order mark is dropped, or refused where ``allow_bom`` is
    False (COLMAP's own reader cannot skip it).
    """
    data = read_bytes(path, what)
    if data.startswith(codecs.BOM_UTF8):
        if not allow_bom:
            raise InputError(
                f"{what} starts with a UTF-8 byte-order mark, which COLMAP cannot read; "
                "save it without one",
                path,
                1,
            )
        data = data[len(codecs.BOM_UTF8) :]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise InputError(
            f"{what} is not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}); "
            "re-save it as UTF-8",
            path,
            line,
        ) from None


def pixels(
    value: object, name: str, path: Path | str | None, line: int | None = None, what: str = ""
) -> int:
    """An image width or height: a whole number of pixels, > 0 and plausible."""
    v = value
    if isinstance(v, str):
        try:
            v = int(v.strip())
        except ValueError:
            v = value
    elif isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise InputError(
            f"{_lead(what)}{name} must be a whole number of pixels, got {value!r}", path, line
        )
    if v <= 0:
        raise InputError(f"{_lead(what)}{name} must be > 0, got {v}", path, line)
    if v > MAX_PIXELS:
        raise InputError(
            f"{_lead(what)}{name} is {v}, not a plausible image size (a negative number "
            "written as unsigned?)",
            path,
            line,
        )
    return int(v)


def finite(
    value: object,
    name: str,
    path: Path | str | None,
    line: int | None = None,
    what: str = "",
    *,
    positive: bool = False,
) -> float:
    """A finite number (and > 0 where ``positive``), else InputError naming it."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"{_lead(what)}{name} is not a number: {value!r}", path, line) from None
    if isinstance(value, bool):
        raise InputError(f"{_lead(what)}{name} is not a number: {value!r}", path, line)
    if not math.isfinite(v):
        raise InputError(f"{_lead(what)}{name} is non-finite (NaN or inf): {value!r}", path, line)
    if positive and v <= 0:
        raise InputError(f"{_lead(what)}{name} must be > 0, got {v:g}", path, line)
    return v


def make_camera(
    fx: object,
    fy: object,
    cx: object,
    cy: object,
    width: object,
    height: object,
    path: Path | str | None,
    line: int | None = None,
    what: str = "",
) -> PinholeCamera:
    """PinholeCamera from intrinsics as read, each checked (sizes whole and > 0, focal lengths
    > 0, everything finite) so a bad one is refused where it was read."""
    w = pixels(width, "width", path, line, what)
    h = pixels(height, "height", path, line, what)
    return PinholeCamera(
        finite(fx, "focal length fx", path, line, what, positive=True),
        finite(fy, "focal length fy", path, line, what, positive=True),
        finite(cx, "principal point cx", path, line, what),
        finite(cy, "principal point cy", path, line, what),
        w,
        h,
    )


def check_pose(
    m: object, path: Path | str | None, line: int | None = None, what: str = "", tol: float = 1e-4
) -> np.ndarray:
    """The 4x4 pose (3x4 gets its last row) if finite, rigid (rotation to ``tol``) and with
    last row (0, 0, 0, 1); InputError naming the file / line otherwise. Every reader calls it
    on poses as read, and build_scene again on what it is given."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise InputError(f"{_lead(what)}pose must be 4x4, got shape {m.shape}", path, line)
    if not np.all(np.isfinite(m)):
        raise InputError(f"{_lead(what)}non-finite value (NaN or inf) in the pose", path, line)
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise InputError(
            f"{_lead(what)}last row of the pose is not (0, 0, 0, 1): {m[3].tolist()}", path, line
        )
    r = m[:3, :3]
    ortho = np.abs(r.T @ r - np.eye(3)).max()
    det = np.linalg.det(r)
    if ortho > tol or abs(det - 1) > tol:
        raise InputError(
            f"{_lead(what)}not a rotation (|R^T R - I| = {ortho:.2e}, det = {det:.6f}; "
            f"tolerance {tol:g})",
            path,
            line,
        )
    return m


def working_size(width: int, height: int, downscale: float) -> tuple[int, int]:
    """Image size after dividing by ``downscale`` (>= 1 keeps it sensible), rounded."""
    if not downscale > 0:
        raise InputError(f"downscale must be > 0, got {downscale}")
    return max(1, round(width / downscale)), max(1, round(height / downscale))


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    if not path.is_file():
        raise InputError("image file not found", path)
    try:
        with Image.open(path) as im:
            return im.size
    except OSError as e:
        raise InputError(f"not a readable image: {e}", path) from None


def strip_ext(name: str) -> str:
    """'seq1/frame00001.png' -> 'seq1/frame00001' (the key split files may use)."""
    p = Path(name)
    return str(p.with_suffix("")) if p.suffix else name


def read_split_file(path: Path, names: list[str]) -> list[int]:
    """Indices of the images a split file lists, one name or stem per line.

    An entry may be the image name, the name without extension, or (when unique) the bare
    file stem; anything else is an error naming the line.
    """
    exact = {n: i for i, n in enumerate(names)}
    no_ext = {strip_ext(n): i for i, n in enumerate(names)}
    stems: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        stems.setdefault(Path(n).stem, []).append(i)
    out: list[int] = []
    seen: set[int] = set()
    for lineno, raw in enumerate(read_text(path, "split file").splitlines(), start=1):
        entry = raw.strip()
        if not entry or entry.startswith("#"):
            continue
        entry = entry.split()[0]  # list files may carry intrinsics after the name
        idx = exact.get(entry, no_ext.get(entry, no_ext.get(strip_ext(entry))))
        if idx is None:
            cands = stems.get(Path(entry).stem, [])
            idx = cands[0] if len(cands) == 1 else None
        if idx is None:
            raise InputError(
                f"split names an image that is not in the scene: {entry!r}", path, lineno
            )
        if idx not in seen:
            seen.add(idx)
            out.append(idx)
    return out


def splits_from_files(
    files: dict[str, Path | None], names: list[str], notes: list[str]
) -> dict[str, list[int]]:
    """Read the named split files that exist; with none, everything is 'mapping' (noted)."""
    splits = {k: read_split_file(p, names) for k, p in files.items() if p is not None}
    for k, idx in splits.items():
        if not idx:
            warn("split file lists no images", files[k], notes)
    if not splits:
        notes.append("no split given: all images are in 'mapping'")
        return {"mapping": list(range(len(names)))}
    splits.setdefault("mapping", [])
    splits.setdefault("query", [])
    both = set(splits["mapping"]) & set(splits["query"])
    if both:
        raise InputError(
            f"{len(both)} image(s) are in both mapping and query, e.g. {names[min(both)]!r}",
            files.get("query") or files.get("mapping"),
        )
    return splits


def first_existing(*paths: Path) -> Path | None:
    """The first path that exists, or None."""
    return next((p for p in paths if p.exists()), None)


def build_scene(
    *,
    names: list[str],
    image_paths: list[Path],
    native_cameras: list[PinholeCamera],
    w2c: np.ndarray,
    splits: dict[str, list[int]],
    source: dict,
    downscale: float = 1.0,
    distortion: list[np.ndarray | None] | None = None,
    pose_where: list[Where] | None = None,
    depth: DepthSpec | None = None,
    mask_paths: list[Path] | None = None,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    notes: list[str] | None = None,
) -> Scene:
    """Validate everything cheaply (files, header sizes, rotations) and assemble the Scene.

    ``pose_where[i]`` says where pose i came from (file and line) for error messages.
    Readers check poses and cameras as they read them; this checks them again, with the same
    functions, so no reader can hand over a bad one.
    """
    n = len(names)
    if n == 0:
        raise InputError("the scene has no images", source.get("path"))
    if len(set(names)) != n:
        dup = next(x for x in names if names.count(x) > 1)
        raise InputError(f"image {dup!r} appears twice", source.get("path"))
    w2c = np.asarray(w2c, dtype=np.float64).reshape(n, 4, 4)
    for i in range(n):
        where = pose_where[i] if pose_where else Where(source.get("path"), None, "")
        what = where.what or f"pose of image {names[i]!r}"
        check_pose(w2c[i], where.path, where.line, what)
        c = native_cameras[i]
        make_camera(
            c.fx,
            c.fy,
            c.cx,
            c.cy,
            c.width,
            c.height,
            where.path,
            where.line,
            f"camera of image {names[i]!r}",
        )
    cameras = []
    for i in range(n):
        w, h = image_size(image_paths[i])
        cam = native_cameras[i]
        if (w, h) != (cam.width, cam.height):
            raise InputError(
                f"image {names[i]!r} is {w}x{h} but its intrinsics are for "
                f"{cam.width}x{cam.height}",
                image_paths[i],
            )
        cameras.append(cam.scaled(*working_size(w, h, downscale)))
    if depth is not None:
        for i, p in enumerate(depth.paths):
            if not p.is_file():
                raise InputError(f"depth map of image {names[i]!r} not found", p)
    if mask_paths is not None:
        for i, p in enumerate(mask_paths):
            if not p.is_file():
                raise InputError(f"mask of image {names[i]!r} not found", p)
    for k, idx in splits.items():
        if any(not 0 <= j < n for j in idx):
            raise InputError(f"split {k!r} has an index out of range", source.get("path"))
    return Scene(
        names=list(names),
        image_paths=list(image_paths),
        cameras=cameras,
        w2c=w2c,
        splits=splits,
        source={**source, "downscale": downscale},
        native_cameras=list(native_cameras),
        distortion=list(distortion) if distortion is not None else [None] * n,
        depth=depth,
        mask_paths=mask_paths,
        points=points,
        colors=colors,
        notes=list(notes or []),
    )
