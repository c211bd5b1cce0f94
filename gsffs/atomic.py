"""Atomic file writes: a temp file in the destination folder, then a rename, so a killed
process never leaves a half-written file where a reader would find it.

Every file gsffs writes goes through :func:`atomic_open`: text, JSON, poses, model files,
PNG images (:func:`write_png_atomic`) and figures (:func:`save_figure_atomic`)."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """Open a temp file beside ``path`` for writing; rename it onto ``path`` on success."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes only ('w' or 'wb'), not {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    # mkstemp makes the file private (0600); give it the permissions a plain open() would.
    os.chmod(tmp, 0o666 & ~_umask())
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_json_atomic(path: str | Path, data: object) -> None:
    """Strict JSON: NaN and +-Inf (e.g. the error of a query without an estimate) become null."""
    write_text_atomic(path, json.dumps(strict_json(data), indent=2, allow_nan=False) + "\n")


def strict_json(x: object) -> object:
    """``x`` as strict JSON values: numpy scalars and arrays to Python, NaN and +-Inf to None
    (JSON has no non-finite numbers), dict keys to strings."""
    import numpy as np

    if isinstance(x, np.ndarray):
        x = x.tolist()
    elif isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): strict_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [strict_json(v) for v in x]
    return x


def png_bytes(img) -> bytes:
    """An image encoded as PNG: float in [0, 1] ([H, W] or [H, W, 3]) to 8 bits; integer
    arrays as they are (uint8, or uint16 for a depth map in millimetres)."""
    import io

    import numpy as np
    from PIL import Image

    arr = np.asarray(img)
    if arr.dtype.kind == "f":
        arr = (np.clip(arr, 0, 1) * 255 + 0.5).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def write_png_atomic(path: str | Path, img) -> None:
    """Write ``img`` (see :func:`png_bytes`) as a PNG file, atomically."""
    write_bytes_atomic(path, png_bytes(img))


# Figure formats matplotlib's Agg backend writes, by file suffix.
FIGURE_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg")


def save_figure_atomic(fig, path: str | Path, dpi: int = 100) -> None:
    """Save a matplotlib figure in the format its suffix names (png, pdf, svg, jpg)."""
    fmt = Path(path).suffix.lower().lstrip(".")
    if fmt not in FIGURE_FORMATS:
        from gsffs.errors import InputError

        raise InputError(f"cannot write a figure as {fmt!r}: use one of {FIGURE_FORMATS}", path)
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="jpeg" if fmt == "jpg" else fmt, dpi=dpi)
