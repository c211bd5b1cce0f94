"""Model files: safetensors tensors + one JSON metadata dict, written atomically.

Every model file of gsffs (scenes, private scenes, checkpoints, the audit's inverter) goes
through here. safetensors holds plain tensors only, so loading a file someone shared cannot
run code (no pickle anywhere). Beside the metadata the header records the file format version
(``gsffs_format``; files from before it was recorded are version 1), so that a file from a
newer gsffs is refused with that reason instead of failing somewhere in its contents.

Reading checks the container only (a readable safetensors file whose metadata is a JSON
object); what a scene file must hold is checked by ``gsffs.model.scene_file``.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from gsffs.atomic import write_bytes_atomic
from gsffs.errors import InputError

FORMAT_VERSION = 1
_FORMAT_KEY = "gsffs_format"
_MAX_HEADER = 100_000_000


def save_checkpoint(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """Atomic safetensors checkpoint with a JSON-serialisable metadata dict."""
    from safetensors.torch import save

    header = {"gsffs": json.dumps(meta), _FORMAT_KEY: str(FORMAT_VERSION)}
    write_bytes_atomic(path, save(tensors, metadata=header))


def _not_safetensors(why: str, path: Path) -> InputError:
    return InputError(f"not a valid safetensors file ({why})", path)


def _header_length(prefix: bytes, size: int, path: Path) -> int:
    if len(prefix) < 8:
        raise _not_safetensors(f"{size} bytes, too short for a header", path)
    n = int.from_bytes(prefix[:8], "little")
    if n <= 0 or n > min(_MAX_HEADER, size - 8):
        raise _not_safetensors(f"header length {n} does not fit a file of {size} bytes", path)
    return n


def _parse_header(raw: bytes, path: Path) -> tuple[dict, dict]:
    """(the gsffs metadata, the whole header) of a safetensors header, after the format
    version check."""
    try:
        header = json.loads(raw)
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
        raise _not_safetensors(f"the header is not JSON: {exc}", path) from None
    extra = header.get("__metadata__", {}) if isinstance(header, dict) else None
    if not isinstance(extra, dict):
        raise _not_safetensors("the header is not a JSON object of tensors", path)
    version = extra.get(_FORMAT_KEY, "1")
    if not (isinstance(version, str) and version.isdigit()):
        raise InputError(f"format version {version!r} is not a number", path)
    if int(version) > FORMAT_VERSION:
        raise InputError(
            f"written by a newer gsffs (file format {version}; this gsffs reads up to "
            f"{FORMAT_VERSION}): update gsffs to read it",
            path,
        )
    try:
        meta = json.loads(extra.get("gsffs", "{}"))
    except (TypeError, ValueError) as exc:
        raise InputError(f"the gsffs metadata is not valid JSON ({exc})", path) from None
    if not isinstance(meta, dict):
        got = "null" if meta is None else type(meta).__name__
        raise InputError(f"the gsffs metadata must be a JSON object, got {got}", path)
    return meta, header


def _data_end(header: dict) -> int:
    """Where the header says the last tensor ends (0 where it cannot tell)."""
    ends = [0]
    for name, entry in header.items():
        offsets = entry.get("data_offsets") if isinstance(entry, dict) else None
        if name != "__metadata__" and isinstance(offsets, list) and len(offsets) == 2:
            ends.append(offsets[1] if isinstance(offsets[1], int) else 0)
    return max(ends)


def _read(path: Path, header_only: bool) -> tuple[bytes, bytes]:
    """(the header's JSON bytes, the whole file; empty when ``header_only``)."""
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            if header_only:
                return f.read(_header_length(f.read(8), size, path)), b""
            data = f.read()
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc})", path) from None
    n = _header_length(data[:8], len(data), path)
    return data[8 : 8 + n], data


def read_checkpoint_meta(path: str | Path) -> dict:
    """The JSON metadata of a safetensors checkpoint, reading only its header."""
    path = Path(path)
    header, _ = _read(path, header_only=True)
    return _parse_header(header, path)[0]


def load_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """Read a safetensors checkpoint -> (tensors, metadata). Never unpickles anything."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(path)
    raw, data = _read(path, header_only=False)
    meta, header = _parse_header(raw, path)  # first: a newer format says so, not "corrupt"
    held, promised = len(data) - 8 - len(raw), _data_end(header)
    if held < promised:
        raise InputError(
            f"truncated: the header describes {promised} bytes of tensors, the file holds {held}",
            path,
        )
    try:
        tensors = load(data)
    except (SafetensorError, ValueError, TypeError) as exc:
        raise _not_safetensors(str(exc), path) from None
    return tensors, meta
