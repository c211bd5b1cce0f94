"""Scene data layer: one Scene type, readers for COLMAP, NeRF, 7-Scenes and Cambridge."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from gsffs.data.cambridge import is_cambridge, read_cambridge
from gsffs.data.colmap import find_model_dir, read_colmap
from gsffs.data.nerf import read_nerf
from gsffs.data.scene import DepthSpec, Scene
from gsffs.data.sevenscenes import is_sevenscenes, read_sevenscenes
from gsffs.errors import InputError

READERS: dict[str, Callable[..., Scene]] = {
    "nerf": read_nerf,
    "7scenes": read_sevenscenes,
    "colmap": read_colmap,
    "cambridge": read_cambridge,
}

# What auto-detection looks for, in order (the error message lists it).
_LOOKED_FOR = [
    "nerf: transforms.json (or transforms_train.json), or a *.json file given directly",
    "7scenes: seq-XX/frame-XXXXXX.pose.txt",
    "colmap: cameras.{txt,bin} + images.{txt,bin} in PATH, PATH/sparse/0 or PATH/sparse",
    "cambridge: dataset_train.txt / dataset_test.txt",
]


def detect_format(path: str | Path) -> str:
    """Which reader fits ``path``; InputError listing what was looked for if none does."""
    path = Path(path)
    if not path.exists():
        raise InputError("path not found", path)
    if path.is_file():
        if path.suffix == ".json":
            return "nerf"
    elif (path / "transforms.json").is_file() or (path / "transforms_train.json").is_file():
        return "nerf"
    elif is_sevenscenes(path):
        return "7scenes"
    elif find_model_dir(path) is not None:
        return "colmap"
    elif is_cambridge(path):
        return "cambridge"
    raise InputError("no known scene format here; looked for:\n  " + "\n  ".join(_LOOKED_FOR), path)


def load_scene(path: str | Path, format: str = "auto", **opts: object) -> Scene:  # noqa: A002
    """Read a scene with the reader for ``format`` ('auto' detects it).

    Common option: ``downscale`` (working resolution = native / downscale). Reader options:
    colmap ``images``, ``mapping_list``, ``query_list``; 7scenes ``pgt``; cambridge ``focal``.
    """
    fmt = detect_format(path) if format == "auto" else format
    if fmt not in READERS:
        raise InputError(f"unknown format {fmt!r} (known: auto, {', '.join(READERS)})")
    try:
        return READERS[fmt](path, **opts)
    except TypeError as e:
        if "unexpected keyword argument" in str(e):
            raise InputError(f"reader {fmt!r}: {e}") from None
        raise


__all__ = ["READERS", "DepthSpec", "InputError", "Scene", "detect_format", "load_scene"]
