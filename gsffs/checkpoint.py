"""Model files: safetensors tensors + one JSON metadata dict, written atomically.

Every model file of gsffs (scenes, private scenes, checkpoints, the audit's inverter) goes
through here. safetensors holds plain tensors only, so loading a file someone shared cannot
run code (no pickle anywhere).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from gsffs.atomic import write_bytes_atomic
from gsffs.errors import InputError


def save_checkpoint(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """Atomic safetensors checkpoint with a JSON-serialisable metadata dict."""
    from safetensors.torch import save

    blob = save(tensors, metadata={"gsffs": json.dumps(meta)})
    write_bytes_atomic(path, blob)


def read_checkpoint_meta(path: str | Path) -> dict:
    """The JSON metadata of a safetensors checkpoint, reading only its header."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        with open(path, "rb") as f:
            header_len = int.from_bytes(f.read(8), "little")
            if header_len <= 0 or header_len > 100_000_000:
                raise ValueError(f"header length {header_len}")
            header = json.loads(f.read(header_len))
        return json.loads(header.get("__metadata__", {}).get("gsffs", "{}"))
    except (ValueError, json.JSONDecodeError, AttributeError) as exc:
        raise InputError(f"not a valid safetensors file ({exc})", path) from None


def load_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """Read a safetensors checkpoint -> (tensors, metadata). Never unpickles anything."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    data = path.read_bytes()
    try:
        tensors = load(data)
        header_len = int.from_bytes(data[:8], "little")
        header = json.loads(data[8 : 8 + header_len])
    except (SafetensorError, ValueError, json.JSONDecodeError) as exc:
        raise InputError(f"not a valid safetensors file ({exc})", path) from None
    meta = json.loads(header.get("__metadata__", {}).get("gsffs", "{}"))
    return tensors, meta
