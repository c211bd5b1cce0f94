"""What every reader shares: validation, working resolution, split files, Scene assembly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from gsffs.data.scene import DepthSpec, Scene
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera, check_rotation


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
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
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
    pose_where: list[str] | None = None,
    depth: DepthSpec | None = None,
    mask_paths: list[Path] | None = None,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    notes: list[str] | None = None,
) -> Scene:
    """Validate everything cheaply (files, header sizes, rotations) and assemble the Scene.

    ``pose_where[i]`` says where pose i came from (file and line) for error messages.
    """
    n = len(names)
    if n == 0:
        raise InputError("the scene has no images", source.get("path"))
    if len(set(names)) != n:
        dup = next(x for x in names if names.count(x) > 1)
        raise InputError(f"image {dup!r} appears twice", source.get("path"))
    w2c = np.asarray(w2c, dtype=np.float64).reshape(n, 4, 4)
    for i in range(n):
        where = pose_where[i] if pose_where else f"pose of image {names[i]!r}"
        if not np.all(np.isfinite(w2c[i])):
            raise InputError(f"{where}: pose has non-finite values")
        check_rotation(w2c[i, :3, :3], where)
        if not np.allclose(w2c[i, 3], [0, 0, 0, 1]):
            raise InputError(f"{where}: last row of the pose is not (0, 0, 0, 1)")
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
