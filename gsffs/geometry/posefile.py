"""Pose files in the hloc format: one line per image, ``name qw qx qy qz tx ty tz``,
world-to-camera, COLMAP convention. Lines starting with '#' and blank lines are ignored."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from gsffs.atomic import write_text_atomic
from gsffs.errors import InputError
from gsffs.geometry.conventions import matrix_to_quat_wxyz, quaternion_rotation


def read_poses(path: str | Path) -> dict[str, np.ndarray]:
    """Read a pose file -> {image name: 4x4 world-to-camera}. Names may not contain spaces."""
    path = Path(path)
    if not path.is_file():
        raise InputError("pose file not found", path)
    poses: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise InputError(
                f"expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(parts)}: {raw!r}",
                path,
                lineno,
            )
        try:
            values = np.array([float(v) for v in parts[1:]])
        except ValueError:
            raise InputError(f"non-numeric pose value in {raw!r}", path, lineno) from None
        if not np.all(np.isfinite(values)):
            raise InputError(f"non-finite pose value in {raw!r}", path, lineno)
        if parts[0] in poses:
            raise InputError(f"image {parts[0]!r} appears twice", path, lineno)
        w2c = np.eye(4)
        w2c[:3, :3] = quaternion_rotation(values[:4], path, lineno)
        w2c[:3, 3] = values[4:]
        poses[parts[0]] = w2c
    return poses


def write_poses(path: str | Path, poses: Mapping[str, np.ndarray]) -> None:
    """Write {name: 4x4 world-to-camera} atomically (temp file + rename)."""
    path = Path(path)
    lines = []
    for name, w2c in poses.items():
        if any(c.isspace() for c in name):
            raise InputError(f"image name {name!r} contains whitespace", path)
        q = matrix_to_quat_wxyz(np.asarray(w2c)[:3, :3])
        t = np.asarray(w2c)[:3, 3]
        lines.append(name + " " + " ".join(f"{v:.12g}" for v in (*q, *t)))
    write_text_atomic(path, "\n".join(lines) + ("\n" if lines else ""))
