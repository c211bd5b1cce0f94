"""Storage audit: what a private scene file holds, class by class, and what it costs beside
the full scene.

Every byte of a private file belongs to a class of ``gsffs.model.scene_file.BYTE_CLASSES``
(geometry, labels, mapping views) or to the safetensors header (the metadata,
``PRIVATE_META_KEYS`` only). The check is the loader's own schema (``validate_private``: each
tensor's presence, dtype, shape and values, no tensor or metadata key beyond the schema), so
the audit passes exactly the files ``PrivateScene.load`` accepts; anything else fails, named.
The map's query-side nets (``NAME.nets.safetensors``, the clients' part) are checked apart,
against their own schema (``gsffs.model.query_nets.validate_query_nets``: encoder weights and
the conventions, nothing else).
"""

from __future__ import annotations

from pathlib import Path

import torch

from gsffs.checkpoint import load_checkpoint
from gsffs.errors import InputError
from gsffs.model.query_nets import nets_path, validate_query_nets
from gsffs.model.scene_file import (
    BYTE_CLASSES,
    PRIVATE_KIND,
    byte_class,
    bytes_by_class,
    validate_private,
)


def _nbytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


def _header_bytes(path: Path) -> int:
    with open(path, "rb") as f:
        return 8 + int.from_bytes(f.read(8), "little")


def audit_private_file(path: str | Path) -> dict:
    """Inventory of a private scene file by byte class, and the problems found (``ok`` when
    there are none)."""
    path = Path(path)
    tensors, meta = load_checkpoint(path)
    problems: list[str] = []
    levels = [str(lv) for lv in meta.get("levels", []) if isinstance(lv, str)]
    if meta.get("kind") != PRIVATE_KIND:
        problems.append(f"kind is {meta.get('kind')!r}, not {PRIVATE_KIND!r}")
    else:
        try:
            validate_private(tensors, meta, path)
        except InputError as exc:
            problems.append(str(exc))
    inventory = [
        {
            "name": k,
            "class": byte_class(k, levels) or "other",
            "dtype": str(t.dtype).replace("torch.", ""),
            "shape": list(t.shape),
            "bytes": _nbytes(t),
        }
        for k, t in sorted(tensors.items())
    ]
    forbidden = [row["name"] for row in inventory if row["class"] == "other"]
    if forbidden and not problems:  # the schema refuses them too; said here in any case
        problems.append(f"tensors a private scene must not hold: {forbidden}")
    by_class = bytes_by_class(tensors, levels)
    size = path.stat().st_size
    header = _header_bytes(path)
    classes = {
        cls: {
            "what": BYTE_CLASSES.get(cls, "not allowed in a private scene"),
            "bytes": by_class.get(cls, 0),
            "tensors": sum(row["class"] == cls for row in inventory),
        }
        for cls in by_class
    }
    classes["metadata"] = {
        "what": "the safetensors header: tensor names, shapes and the metadata keys "
        + ", ".join(sorted(meta)),
        "bytes": header,
        "tensors": 0,
    }
    unaccounted = size - sum(c["bytes"] for c in classes.values())
    if unaccounted:
        problems.append(f"{unaccounted} bytes of the file belong to no tensor nor the header")
    n = int(meta.get("num_gaussians", -1)) if isinstance(meta.get("num_gaussians"), int) else -1
    per_gaussian = by_class["geometry"] + by_class["labels"]
    return {
        "path": str(path),
        "ok": not problems,
        "problems": problems,
        "forbidden_tensors": forbidden,
        "levels": levels,
        "num_gaussians": n,
        "file_bytes": size,
        "header_bytes": header,
        "metadata_keys": sorted(meta),
        "byte_classes": classes,
        "geometry_and_labels_bytes": per_gaussian,
        "view_bytes": by_class["views"],
        "bytes_per_gaussian": per_gaussian / max(n, 1),
        "tensors": inventory,
    }


def audit_nets_file(path: str | Path) -> dict:
    """A private map's query-side nets file: its size and whether it holds the nets and
    nothing else (``ok`` when its schema holds)."""
    path = Path(path)
    if not path.is_file():
        return {"path": str(path), "ok": False, "problems": ["not found"], "file_bytes": 0}
    tensors, meta = load_checkpoint(path)
    problems = []
    try:
        validate_query_nets(tensors, meta, path)
    except InputError as exc:
        problems.append(str(exc))
    return {
        "path": str(path),
        "ok": not problems,
        "problems": problems,
        "file_bytes": path.stat().st_size,
        "tensor_bytes": sum(_nbytes(t) for t in tensors.values()),
        "metadata_keys": sorted(meta),
    }


def storage_audit(model_file: str | Path, private_file: str | Path) -> dict:
    """Full vs private scene: file sizes, bytes per Gaussian, and the private file's audit."""
    model_file, private_file = Path(model_file), Path(private_file)
    if not model_file.is_file():
        raise InputError("scene file not found", model_file)
    full_tensors, full_meta = load_checkpoint(model_file)
    n_full = (
        int(full_tensors["gaussians.means"].shape[0]) if "gaussians.means" in full_tensors else 0
    )
    groups: dict[str, int] = {}
    for k, t in full_tensors.items():
        group = k.split(".")[0]  # gaussians, filter_3d, triplane_<lv>, prototypes_<lv>, encoders
        groups[group] = groups.get(group, 0) + _nbytes(t)
    per_gaussian = groups.get("gaussians", 0) + groups.get("filter_3d", 0)
    private = audit_private_file(private_file)
    nets = audit_nets_file(nets_path(private_file))
    full_size = model_file.stat().st_size
    return {
        "full_scene": {
            "path": str(model_file),
            "file_bytes": full_size,
            "num_gaussians": n_full,
            "bytes_per_gaussian_file": full_size / max(n_full, 1),
            # Gaussian arrays only (geometry, SH, 3D filter): what grows with the scene.
            "bytes_per_gaussian_arrays": per_gaussian / max(n_full, 1),
            "bytes_by_group": dict(sorted(groups.items())),
            "has_features": bool(full_meta.get("has_features", False)),
        },
        "private_scene": private,
        "query_nets": nets,
        "private_to_full_size_ratio": private["file_bytes"] / max(full_size, 1),
    }
