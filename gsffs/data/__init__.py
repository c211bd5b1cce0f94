"""Scene data layer: one Scene type, and the readers that make one, in one table.

Adding a reader is one row of ``READERS``: its name (``--format``), how to recognise a folder
(or file) of its layout, the function that reads it, and what it looks for (the error text of
a failed auto-detection lists every row's). Auto-detection tries the rows in order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from gsffs.data.cambridge import is_cambridge, read_cambridge
from gsffs.data.colmap import find_model_dir, read_colmap
from gsffs.data.nerf import is_nerf, read_nerf
from gsffs.data.scene import DepthSpec, Scene
from gsffs.data.sevenscenes import is_sevenscenes, read_sevenscenes
from gsffs.errors import InputError


@dataclass(frozen=True)
class Reader:
    name: str
    detect: Callable[[Path], bool]
    read: Callable[..., Scene]
    looks_for: str


READERS: tuple[Reader, ...] = (
    Reader(
        "nerf",
        is_nerf,
        read_nerf,
        "transforms.json (or transforms_train.json), or a *.json file given directly",
    ),
    Reader("7scenes", is_sevenscenes, read_sevenscenes, "seq-XX/frame-XXXXXX.pose.txt"),
    # before cambridge: the hloc distribution of Cambridge Landmarks is a COLMAP model
    Reader(
        "colmap",
        lambda path: path.is_dir() and find_model_dir(path) is not None,
        read_colmap,
        "cameras.{txt,bin} + images.{txt,bin} in PATH, PATH/sparse/0 or PATH/sparse",
    ),
    Reader("cambridge", is_cambridge, read_cambridge, "dataset_train.txt / dataset_test.txt"),
)
FORMATS = tuple(r.name for r in READERS)


def detect_format(path: str | Path) -> str:
    """Which reader fits ``path``; InputError listing what was looked for if none does."""
    path = Path(path)
    if not path.exists():
        raise InputError("path not found", path)
    for reader in READERS:
        if reader.detect(path):
            return reader.name
    looked_for = "\n  ".join(f"{r.name}: {r.looks_for}" for r in READERS)
    raise InputError("no known scene format here; looked for:\n  " + looked_for, path)


def load_scene(path: str | Path, format: str = "auto", **opts: object) -> Scene:  # noqa: A002
    """Read a scene with the reader for ``format`` ('auto' detects it).

    Common option: ``downscale`` (working resolution = native / downscale). Reader options:
    colmap ``images``, ``mapping_list``, ``query_list``; 7scenes ``pgt``; cambridge ``focal``.
    """
    fmt = detect_format(path) if format == "auto" else format
    readers = {r.name: r.read for r in READERS}
    if fmt not in readers:
        raise InputError(f"unknown format {fmt!r} (known: auto, {', '.join(FORMATS)})")
    try:
        return readers[fmt](path, **opts)
    except TypeError as e:
        if "unexpected keyword argument" in str(e):
            raise InputError(f"reader {fmt!r}: {e}") from None
        raise


__all__ = [
    "FORMATS",
    "READERS",
    "DepthSpec",
    "InputError",
    "Reader",
    "Scene",
    "detect_format",
    "load_scene",
]
