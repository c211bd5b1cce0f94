"""What ``gsffs view`` is asked to show, and how: one typed config (the CLI fills it)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ViewerConfig:
    """Inputs and settings of the viewer.

    ``model``: a run folder, its ``model/scene.safetensors`` or a private scene file.
    ``data``: the scene folder; without it there are no cameras to show, and pose files
    (which are drawn against the ground truth) are refused. ``poses``: hloc pose files of
    estimated query poses, each drawn in its own colour. ``port`` 0 picks a free port (tests).
    """

    model: str | Path
    data: str | Path | None = None
    poses: tuple[str | Path, ...] = ()
    format: str = "auto"
    split: str = "query"  # the pose files' images are matched against this split
    downscale: float | None = None  # working resolution; default: the model's
    host: str = "127.0.0.1"  # local only by default: the page lets anyone render the scene
    port: int = 8080
    # Renders by the project's rasterizer (browser camera, selected query) are at most this
    # wide: CPU rendering time grows with the pixel count.
    render_width: int = 320
    thumbnail_width: int = 96  # the images shown on the mapping frusta
    max_mapping_cameras: int = 300  # beyond this, every k-th mapping camera is drawn
    n_threads: int = 1  # numba threads of the renders (the page renders on demand)
    progress: bool = True  # print what is loaded and sent, on stderr
