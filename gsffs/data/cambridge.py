"""Cambridge Landmarks in its original form: ``dataset_train.txt`` / ``dataset_test.txt``.

Each file has 3 header lines, then ``seq/frameXXXXX.png X Y Z W P Q R``: the camera center
(X, Y, Z) and the world-to-camera rotation as a quaternion (W, P, Q, R) = (w, x, y, z).
train -> mapping, test -> query.

The files carry no intrinsics. They come from ``focal=`` (pixels, for the images as stored) or
from ``reconstruction.nvm`` beside them (VisualSfM: per-image focal, principal point at the
image center; its one radial coefficient is ignored, so the images are taken as pinhole).
Without either this is an error. The hloc form of Cambridge (a COLMAP model with real
intrinsics plus ``list_db.txt`` / ``list_query.txt``) is read by the COLMAP reader instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gsffs.data.common import (
    Where,
    build_scene,
    check_pose,
    finite,
    image_size,
    make_camera,
    read_text,
    strip_ext,
)
from gsffs.data.scene import Scene
from gsffs.errors import InputError
from gsffs.geometry.conventions import quaternion_rotation

SPLIT_FILES = {"mapping": "dataset_train.txt", "query": "dataset_test.txt"}
_HEADER_LINES = 3


def is_cambridge(path: Path) -> bool:
    return path.is_dir() and any((path / f).is_file() for f in SPLIT_FILES.values())


def _read_dataset_txt(path: Path) -> list[tuple[str, np.ndarray, Where]]:
    """[(name, 4x4 world-to-camera, where)] from one dataset_*.txt."""
    out = []
    lines = read_text(path, "Cambridge list file").splitlines()
    for lineno, raw in enumerate(lines[_HEADER_LINES:], start=_HEADER_LINES + 1):
        parts = raw.split()
        if not parts:
            continue
        if len(parts) != 8:
            raise InputError(
                f"expected 'name X Y Z W P Q R' (8 fields), got {len(parts)}", path, lineno
            )
        try:
            v = np.array([float(x) for x in parts[1:]])
        except ValueError:
            raise InputError(f"non-numeric value in {raw!r}", path, lineno) from None
        rot = quaternion_rotation(v[3:], path, lineno)
        w2c = np.eye(4)
        w2c[:3, :3] = rot
        w2c[:3, 3] = -rot @ v[:3]  # t = -R c
        out.append((parts[0], check_pose(w2c, path, lineno), Where(path, lineno)))
    return out


def read_nvm_focals(path: Path) -> dict[str, tuple[float, int]]:
    """{image name without extension: (focal, line)} from an NVM_V3 file's camera block."""
    tokens_lines = [ln.split() for ln in read_text(path, "NVM file").splitlines()]
    k = 0
    while k < len(tokens_lines) and (not tokens_lines[k] or tokens_lines[k][0].startswith("NVM")):
        k += 1
    try:
        n = int(tokens_lines[k][0])
    except (IndexError, ValueError):
        raise InputError("expected the number of cameras", path, k + 1) from None
    out = {}
    for j in range(k + 1, k + 1 + n):
        parts = tokens_lines[j] if j < len(tokens_lines) else []
        if len(parts) < 2:
            raise InputError("malformed NVM camera line", path, j + 1)
        out[strip_ext(parts[0])] = (finite(parts[1], "focal", path, j + 1, positive=True), j + 1)
    return out


def read_cambridge(
    path: str | Path, *, downscale: float = 1.0, focal: float | None = None
) -> Scene:
    """Read a Cambridge Landmarks scene folder (original dataset_*.txt form)."""
    path = Path(path)
    if not is_cambridge(path):
        raise InputError("no dataset_train.txt / dataset_test.txt here", path)
    if focal is not None:
        focal = finite(focal, "focal", None, None, "focal= option", positive=True)
    entries, splits = [], {}
    for key, fname in SPLIT_FILES.items():
        if (path / fname).exists():  # a folder of that name is refused by read_text
            rows = _read_dataset_txt(path / fname)
            splits[key] = list(range(len(entries), len(entries) + len(rows)))
            entries.extend(rows)
    nvm = path / "reconstruction.nvm"
    if focal is None and not nvm.is_file():
        raise InputError(
            "Cambridge dataset_*.txt files carry no intrinsics: give focal=... (pixels), put "
            "reconstruction.nvm beside them, or use the hloc COLMAP model with list files",
            path,
        )
    focals = read_nvm_focals(nvm) if focal is None else {}
    names, paths, cams = [], [], []
    for name, _, where in entries:
        img = path / name
        w, h = image_size(img)
        if focal is not None:
            f, at = focal, where
        elif strip_ext(name) in focals:
            f, line = focals[strip_ext(name)]
            at = Where(nvm, line)
        else:
            raise InputError(f"image {name!r} has no camera in reconstruction.nvm", nvm)
        names.append(name)
        paths.append(img)
        cams.append(make_camera(f, f, w / 2, h / 2, w, h, at.path, at.line, f"image {name!r}"))
    return build_scene(
        names=names,
        image_paths=paths,
        native_cameras=cams,
        w2c=np.stack([e[1] for e in entries]),
        pose_where=[e[2] for e in entries],
        splits=splits,
        source={
            "format": "cambridge",
            "path": str(path),
            "metric": True,
            "intrinsics_from": "focal option" if focal is not None else str(nvm),
        },
        downscale=downscale,
        notes=["principal point at the image center; no distortion (not in the files)"],
    )
