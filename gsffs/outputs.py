"""Output locations checked before the work starts, so that nothing a user made is lost.

A command names its outputs and its inputs up front; :func:`check_output_file` and
:func:`check_output_folder` refuse, with one :class:`InputError` naming the path, an output
that would

* write over one of the command's own inputs (``export-private --out`` onto the model it
  reads, ``localize --out`` onto its ``--init-poses``);
* overwrite an existing model file (``.safetensors``) without ``force``;
* be a folder where a file is written, or a file where a folder is;
* lie where nothing can be written (a read-only folder, below a file): tried with a real
  temp file, since permission bits say nothing for root or on read-only mounts.

The writes themselves go through ``gsffs.atomic`` (temp file + rename).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from gsffs.errors import InputError

# Files that hold what training or an audit made (models, checkpoints, inverters).
MODEL_SUFFIXES = (".safetensors",)


def _same_file(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _writable_at(path: Path) -> None:
    """InputError unless ``path`` (a file or folder to create) can be created."""
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"cannot create {path}: {parent} is a file, not a folder", path)
    try:
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=".gsffs-write-test-")
    except OSError as e:
        raise InputError(f"cannot write in folder {parent}: {e.strerror}", path) from None
    os.close(fd)
    os.unlink(tmp)


def check_output_file(
    path: str | Path,
    inputs: Iterable[str | Path | None] = (),
    force: bool = False,
    what: str = "output file",
) -> Path:
    """``path`` as a file this command may write; see the module docstring for the rules."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"the {what} is a folder: give a file path", path)
    for inp in inputs:
        if inp is not None and _same_file(path, Path(inp)):
            raise InputError(
                f"the {what} is one of this command's inputs ({inp}): writing it would destroy "
                "it; choose another path",
                path,
            )
    if path.exists() and path.suffix in MODEL_SUFFIXES and not force:
        raise InputError(f"the {what} exists and holds a model: pass --force to overwrite it", path)
    if path.exists():
        if not os.access(path, os.W_OK):
            raise InputError(f"the {what} exists and is read-only", path)
        _writable_at(path)  # the rename replaces it: its folder must take a temp file
    else:
        _writable_at(path)
    return path


def check_output_folder(
    path: str | Path, inputs: Iterable[str | Path | None] = (), what: str = "output folder"
) -> Path:
    """``path`` as a folder this command may create and write files in."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"the {what} exists and is a file, not a folder", path)
    for inp in inputs:
        if inp is not None and Path(inp).is_file() and _same_file(path, Path(inp)):
            raise InputError(f"the {what} is one of this command's inputs ({inp})", path)
    if path.is_dir():
        _writable_at(path / "x")
    else:
        _writable_at(path)
    return path
