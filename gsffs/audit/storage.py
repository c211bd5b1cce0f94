"""Storage audit: what a private scene file holds, and what it costs beside the full scene.

The check reuses the private scene's own rule (``gsffs.model.scene_file.allowed_private_tensor``
with the levels its metadata names), then adds what that rule leaves open: the file's kind,
encoder tensors that the stored encoder config does not define (an ``encoders.*`` name can
hide anything), per-Gaussian shapes and label ranges.
"""

from __future__ import annotations

from pathlib import Path

import torch

from gsffs.checkpoint import load_checkpoint
from gsffs.errors import InputError
from gsffs.model.encoders import FeatureEncoders
from gsffs.model.scene_file import (
    GEOMETRY_KEYS,
    PRIVATE_KIND,
    PRIVATE_META_KEYS,
    allowed_private_tensor,
)


def _nbytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


def _header_bytes(path: Path) -> int:
    with open(path, "rb") as f:
        return 8 + int.from_bytes(f.read(8), "little")


def audit_private_file(path: str | Path) -> dict:
    """Inventory of a private scene file and the problems found (``ok`` when there are none)."""
    path = Path(path)
    tensors, meta = load_checkpoint(path)
    problems: list[str] = []
    if meta.get("kind") != PRIVATE_KIND:
        problems.append(f"kind is {meta.get('kind')!r}, not {PRIVATE_KIND!r}")
    extra_meta = sorted(set(meta) - set(PRIVATE_META_KEYS))
    if extra_meta:
        problems.append(f"metadata a private scene must not hold: {extra_meta}")
    levels = [str(lv) for lv in meta.get("levels", [])]
    if not levels:
        problems.append("the metadata names no levels")
    inventory = [
        {
            "name": k,
            "dtype": str(t.dtype).replace("torch.", ""),
            "shape": list(t.shape),
            "bytes": _nbytes(t),
            "allowed": allowed_private_tensor(k, levels),
        }
        for k, t in sorted(tensors.items())
    ]
    forbidden = [row["name"] for row in inventory if not row["allowed"]]
    if forbidden:
        problems.append(f"tensors a private scene must not hold: {forbidden}")
    missing = [k for k in (*GEOMETRY_KEYS, *(f"labels.{lv}" for lv in levels)) if k not in tensors]
    if missing:
        problems.append(f"missing tensors: {missing}")

    n = int(meta.get("num_gaussians", -1))
    for k in GEOMETRY_KEYS:
        if k in tensors and tensors[k].shape[0] != n:
            problems.append(f"{k} has {tensors[k].shape[0]} rows, the metadata says {n} Gaussians")
    k_classes = int(meta.get("num_classes", 0))
    for lv in levels:
        lab = tensors.get(f"labels.{lv}")
        if lab is None:
            continue
        if lab.dim() != 1 or lab.shape[0] != n or lab.is_floating_point():
            problems.append(
                f"labels.{lv} must be [N] integers, is {list(lab.shape)} {lab.dtype} "
                "(more than one label per Gaussian carries appearance)"
            )
        elif lab.numel() and (int(lab.min()) < 0 or int(lab.max()) >= k_classes):
            problems.append(f"labels.{lv} out of range [0, {k_classes})")

    # An encoders.* name passes allowed_private_tensor; only the encoders' state dict may use it.
    enc = {k[len("encoders.") :]: v for k, v in tensors.items() if k.startswith("encoders.")}
    try:
        FeatureEncoders.from_tensors(meta.get("encoders", {}), enc)
    except InputError as exc:
        problems.append(f"encoder tensors do not match the stored encoder config: {exc}")

    size = path.stat().st_size
    geo_labels = sum(r["bytes"] for r in inventory if not r["name"].startswith("encoders."))
    return {
        "path": str(path),
        "ok": not problems,
        "problems": problems,
        "forbidden_tensors": forbidden,
        "levels": levels,
        "num_gaussians": n,
        "file_bytes": size,
        "header_bytes": _header_bytes(path),
        "metadata_keys": sorted(meta),
        "geometry_and_labels_bytes": geo_labels,
        "encoder_bytes": sum(r["bytes"] for r in inventory if r["name"].startswith("encoders.")),
        "bytes_per_gaussian": geo_labels / max(n, 1),
        "tensors": inventory,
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
        "private_to_full_size_ratio": private["file_bytes"] / max(full_size, 1),
    }
