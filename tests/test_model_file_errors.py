"""Scene files someone shared are validated whole on load: every corruption in the table gives
one InputError naming the file and the problem, never a ValueError, KeyError or a RuntimeError
half-way into refinement. The untouched files still load and work.

The model is built, not trained (Gaussians from random points, a feature field with tiny
triplanes and k-means prototypes), and written with the same API training uses.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import gsffs.checkpoint
from gsffs.checkpoint import load_checkpoint, save_checkpoint
from gsffs.configs import apply_overrides, to_dict
from gsffs.errors import InputError
from gsffs.model.feature_field import FeatureField
from gsffs.model.gaussians import GaussianModel
from gsffs.model.query_nets import QueryNets, nets_path
from gsffs.model.scene_file import (
    PrivateScene,
    SceneModel,
    export_private,
    load_model,
)
from gsffs.train.config import TRAIN_PROFILES

N, K, D = 40, 5, 4  # Gaussians, classes, feature dim
FULL, PRIVATE, NETS = "full", "private", "nets"
LOADERS = {FULL: load_model, PRIVATE: load_model, NETS: QueryNets.load}


def _build(root: Path) -> dict[str, Path]:
    """A full scene file (as ``Trainer.save_model`` writes it) and its private scene."""
    cfg = apply_overrides(
        TRAIN_PROFILES["cpu"],
        {
            "image_downscale": 2.0,
            "features.dim": D,
            "features.num_classes": K,
            "features.coarse_resolution": 8,
            "features.fine_resolution": 16,
            "features.clustering": "kmeans",
        },
    )
    rng = np.random.default_rng(0)
    gaussians = GaussianModel.from_points(rng.uniform(-1, 1, (N, 3)), sh_degree=1)
    with torch.no_grad():
        gaussians.quats.add_(torch.from_numpy(rng.normal(0, 0.2, (N, 4))).float())
    field = FeatureField.create(
        cfg.features, gaussians.means, gaussians.scales, gaussians.unit_quats, seed=0
    )
    tensors = gaussians.tensors()
    tensors["filter_3d"] = torch.full((N,), 0.01)
    tensors.update(field.tensors())
    meta = {
        "kind": "gsffs.scene",
        "has_features": True,
        "iteration": 0,
        "sh_degree": gaussians.sh_degree,
        "extent": 2.0,
        "render_mode": "ewa",
        "config": to_dict(cfg),
        "data": "None",
        "features": field.meta(),
    }
    full = root / "scene.safetensors"
    save_checkpoint(full, tensors, meta)
    private = root / "private.safetensors"
    export_private(SceneModel.load(full), private)
    return {FULL: full, PRIVATE: private, NETS: nets_path(private)}


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    torch.set_num_threads(1)
    return _build(tmp_path_factory.mktemp("model_files"))


def _read(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    with safe_open(str(path), "pt") as f:
        meta = json.loads(f.metadata()["gsffs"])
    return load_file(str(path)), meta


def _write(path: Path, tensors: dict[str, torch.Tensor], meta: dict, **header: str) -> None:
    tensors = {k: v.contiguous() for k, v in tensors.items()}
    save_file(tensors, str(path), metadata={"gsffs": json.dumps(meta), **header})


# ---- the corruptions -------------------------------------------------------------------------
# Each edits the tensors and metadata of a fresh copy of the file in place (T), or turns the
# file's bytes into other bytes (B).


def _set(name: str, fn: Callable[[torch.Tensor], torch.Tensor]) -> Callable:
    def edit(t: dict, m: dict) -> None:
        t[name] = fn(t[name].clone())

    return edit


def _drop(name: str) -> Callable:
    def edit(t: dict, m: dict) -> None:
        del t[name]

    return edit


def _add(name: str, value: torch.Tensor) -> Callable:
    return lambda t, m: t.__setitem__(name, value)


def _meta(*keys: str, value) -> Callable:
    def edit(t: dict, m: dict) -> None:
        for k in keys[:-1]:
            m = m[k]
        m[keys[-1]] = value

    return edit


def _at(index, value) -> Callable[[torch.Tensor], torch.Tensor]:
    def fn(x: torch.Tensor) -> torch.Tensor:
        x[index] = value
        return x

    return fn


def _T(kind: str, edit: Callable, *words: str, id: str):  # noqa: A002
    return pytest.param(kind, edit, None, words, id=id)


def _B(kind: str, fn: Callable[[bytes], bytes], *words: str, id: str):  # noqa: A002
    return pytest.param(kind, None, fn, words, id=id)


def _header(**entries: str) -> Callable:
    """Replace entries of the safetensors header's metadata (beside the gsffs JSON)."""
    return lambda t, m: entries


_ENC_W = "encoders.fine.convs.0.weight"  # [16, 3, 3, 3]


def _views(w2c=None, intrinsics=None, distance: object = 2.0) -> Callable:
    """Add mapping views (3 cameras), optionally wrong in one part."""

    def edit(t: dict, m: dict) -> None:
        t["views.w2c"] = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1) if w2c is None else w2c
        k = torch.tensor([[50.0, 50.0, 12.0, 8.0, 24.0, 16.0]], dtype=torch.float64).repeat(3, 1)
        t["views.intrinsics"] = k if intrinsics is None else intrinsics
        if distance is not None:
            m["median_camera_distance"] = distance

    return edit


# fmt: off
# (a table: one corruption per row)
CASES = [
    # -- private scene: tensor shapes, dtypes, presence
    _T(PRIVATE, _set("geometry.means", lambda x: x[:, :2]), "'geometry.means'", "[N, 3]",
       id="p-shape-means"),
    _T(PRIVATE, _set("geometry.scales", lambda x: x[:, :2]), "'geometry.scales'",
       f"shape [{N}, 2], expected [N, 3] with N = {N} (metadata num_gaussians)",
       id="p-shape-scales"),
    _T(PRIVATE, _set("geometry.quats", lambda x: x[:, :3]), "'geometry.quats'", "[N, 4]",
       id="p-shape-quats"),
    _T(PRIVATE, _set("geometry.opacities", lambda x: x[:, None]), "'geometry.opacities'", "[N]",
       id="p-shape-opacities"),
    _T(PRIVATE, _set("labels.fine", lambda x: x[:-1]), "'labels.fine'", f"[{N - 1}]",
       id="p-shape-labels"),
    _T(PRIVATE, _set("labels.coarse", lambda x: x.float()), "'labels.coarse'",
       "dtype float32, expected an integer type", id="p-dtype-labels"),
    _T(PRIVATE, _set("geometry.means", lambda x: x.to(torch.int32)), "'geometry.means'",
       "dtype int32", "floating-point", id="p-dtype-means"),
    _T(PRIVATE, _drop("geometry.opacities"), "missing tensor 'geometry.opacities'",
       id="p-missing-opacities"),
    _T(PRIVATE, _drop("labels.fine"), "missing tensor 'labels.fine'", id="p-missing-labels"),
    _T(NETS, _drop(_ENC_W), f"missing tensor '{_ENC_W}'", id="n-missing-encoder-weight"),
    _T(PRIVATE, _add("geometry.sh", torch.zeros(N, 3)), "must not hold", "'geometry.sh'",
       id="p-extra-sh"),
    _T(PRIVATE, _add("features.x", torch.zeros(N, D)), "must not hold", "'features.x'",
       id="p-extra-features"),
    _T(NETS, _add("encoders.colours", torch.zeros(N, 3)), "'encoders.colours'",
       id="n-extra-encoder-name"),
    _T(NETS, _add("sh_dc", torch.zeros(N, 3)), "beyond the nets", "'sh_dc'", id="n-extra-colours"),
    _T(NETS, _set(_ENC_W, lambda x: torch.zeros(16, 3, 5, 5)), f"'{_ENC_W}'",
       "shape [16, 3, 5, 5], expected [16, 3, 3, 3]", id="n-encoder-shape"),
    # -- private scene: the query-side nets are the clients' file, never the map's
    _T(PRIVATE, _add(_ENC_W, torch.zeros(16, 3, 3, 3)), "holds the query-side nets",
       id="p-holds-encoder-weights"),
    _T(PRIVATE, _meta("encoders", value={}), "holds the query-side nets",
       id="p-holds-encoder-config"),
    _T(PRIVATE, _views(distance=None), "mapping views need all of", id="p-views-partial"),
    _T(PRIVATE, _views(intrinsics=torch.ones(3, 4, dtype=torch.float64)), "'views.intrinsics'",
       "[M, 6]", id="p-views-intrinsics-shape"),
    _T(PRIVATE, _views(intrinsics=torch.ones(2, 6, dtype=torch.float64)), "'views.intrinsics'",
       "M = 3", id="p-views-count-mismatch"),
    _T(PRIVATE, _views(w2c=torch.diag(torch.tensor([2.0, 2, 2, 1], dtype=torch.float64))
       .repeat(3, 1, 1)), "'views.w2c'", "no rotation", id="p-views-not-rigid"),
    _T(PRIVATE, _views(w2c=torch.eye(4, dtype=torch.float64).repeat(3, 1, 1) * 1.0
       + torch.nn.functional.pad(torch.ones(3, 1, 4, dtype=torch.float64), (0, 0, 3, 0))),
       "'views.w2c'", "last row", id="p-views-last-row"),
    _T(PRIVATE, _views(w2c=torch.rand(3, 60, 80, dtype=torch.float64)), "'views.w2c'",
       "[M, 4, 4]", id="p-views-image-shaped"),
    _T(PRIVATE, _views(distance=-1.0), "'median_camera_distance'", id="p-views-distance"),
    # -- private scene: values
    _T(PRIVATE, _set("geometry.means", _at((3, 1), float("nan"))), "'geometry.means'", "NaN or Inf",
       id="p-nan-means"),
    _T(PRIVATE, _set("geometry.quats", _at(7, 0.0)), "'geometry.quats'", "all-zero",
       id="p-zero-quat"),
    _T(PRIVATE, _set("geometry.scales", _at((2, 0), -0.1)), "'geometry.scales'", "> 0",
       id="p-negative-scale"),
    _T(PRIVATE, _set("geometry.opacities", _at(4, 1.5)), "'geometry.opacities'", "[0, 1]",
       id="p-opacity-above-1"),
    _T(PRIVATE, _set("labels.fine", _at(3, 57)), f"'labels.fine' holds 57 >= num_classes {K}",
       id="p-label-too-big"),
    _T(PRIVATE, _set("labels.coarse", _at(0, -1)), "'labels.coarse' holds -1 < 0",
       id="p-label-negative"),
    # -- private scene: metadata
    _T(PRIVATE, _meta("levels", value=2), "metadata 'levels' must be a list of strings, got int",
       id="p-meta-levels-int"),
    _T(PRIVATE, _meta("levels", value=["coarse", "middle"]), "metadata 'levels'", "'middle'",
       id="p-meta-levels-unknown"),
    _T(PRIVATE, _meta("num_classes", value=str(K)),
       "metadata 'num_classes' must be an integer, got str", id="p-meta-num-classes-str"),
    _T(PRIVATE, _meta("num_gaussians", value=N + 1), f"N = {N + 1} (metadata num_gaussians)",
       id="p-meta-num-gaussians-mismatch"),
    _T(PRIVATE, _meta("num_gaussians", value=float(N)),
       "metadata 'num_gaussians' must be an integer, got float", id="p-meta-num-gaussians-float"),
    _T(PRIVATE, _meta("coarse_stride", value=0), "metadata 'coarse_stride'",
       id="p-meta-coarse-stride"),
    _T(NETS, _meta("encoders", value="conv"), "metadata 'encoders' must be an object, got str",
       id="n-meta-encoders-not-dict"),
    _T(NETS, _meta("encoders", "num_classes", value=K + 1), "num_classes",
       id="n-meta-encoders-classes-mismatch"),
    _T(NETS, _meta("encoders", "fine_width", value="16"),
       "metadata 'encoders.fine_width' must be an integer, got str", id="n-meta-encoder-type"),
    _T(NETS, _meta("encoders", "backbone", value="resnet"), "'resnet'",
       id="n-meta-encoder-backbone"),
    _T(NETS, _meta("coarse_stride", value=3), "coarse stride", id="n-meta-stride-mismatch"),
    _T(NETS, _meta("kind", value="gsffs.private_scene"), "not a gsffs query nets file",
       id="n-wrong-kind"),
    _T(PRIVATE, _meta("downscale", value=[2]), "metadata 'downscale' must be a number, got list",
       id="p-meta-downscale-list"),
    _T(PRIVATE, _meta("source_model", value="/home/someone/run"), "metadata", "'source_model'",
       id="p-meta-extra-key"),
    _T(PRIVATE, _meta("kind", value="gsffs.other"), "kind", "'gsffs.other'", id="p-unknown-kind"),
    # -- full scene: tensors
    _T(FULL, _set("gaussians.means", lambda x: x[:, :2]), "'gaussians.means'", "[N, 3]",
       id="f-shape-means"),
    _T(FULL, _set("gaussians.log_scales", lambda x: x[1:]), "'gaussians.log_scales'",
       f"N = {N} (rows of 'gaussians.means')", id="f-shape-log-scales"),
    _T(FULL, _set("gaussians.quats", lambda x: x[:, :3]), "'gaussians.quats'", "[N, 4]",
       id="f-shape-quats"),
    _T(FULL, _set("gaussians.opacity_logits", lambda x: x[:, None]), "'gaussians.opacity_logits'",
       id="f-shape-opacities"),
    _T(FULL, _set("gaussians.sh_rest", lambda x: torch.zeros(N, 5, 3)), "'gaussians.sh_rest'",
       id="f-shape-sh-rest"),
    _T(FULL, _set("gaussians.quats", lambda x: x.long()), "'gaussians.quats'", "dtype int64",
       id="f-dtype-quats"),
    _T(FULL, _drop("gaussians.sh_dc"), "missing tensor 'gaussians.sh_dc'", id="f-missing-sh-dc"),
    _T(FULL, _drop("triplane_coarse.box_half_size"),
       "missing tensor 'triplane_coarse.box_half_size'", id="f-missing-box"),
    _T(FULL, _add("gaussians.extra", torch.zeros(N)), "unexpected", "'gaussians.extra'",
       id="f-extra-tensor"),
    _T(FULL, _set("gaussians.means", _at((0, 0), float("inf"))), "'gaussians.means'", "NaN or Inf",
       id="f-inf-means"),
    _T(FULL, _set("gaussians.quats", _at(5, 0.0)), "'gaussians.quats'", "all-zero",
       id="f-zero-quat"),
    _T(FULL, _set("filter_3d", _at(1, -1.0)), "'filter_3d'", ">= 0", id="f-negative-filter"),
    _T(FULL, _set("triplane_fine.planes", lambda x: x[:, :, :8, :8]), "'triplane_fine.planes'",
       "R_fine = 16", id="f-shape-planes"),
    _T(FULL, _set("prototypes_coarse.labels", _at(2, K)), "'prototypes_coarse.labels'",
       f"holds {K} >= num_classes {K}", id="f-proto-label"),
    _T(FULL, _set("prototypes_fine.features", lambda x: x[:, :2]), "'prototypes_fine.features'",
       f"D = {D}", id="f-shape-prototypes"),
    _T(FULL, _set(_ENC_W, lambda x: torch.zeros(16, 3, 5, 5)), f"'{_ENC_W}'",
       "expected [16, 3, 3, 3]", id="f-encoder-shape"),
    # -- full scene: metadata
    _T(FULL, _meta("config", value="cpu"), "metadata 'config' must be an object, got str",
       id="f-meta-config-not-dict"),
    _T(FULL, _meta("config", "image_downscale", value="2"),
       "metadata 'config.image_downscale' must be a number, got str", id="f-meta-downscale"),
    _T(FULL, _meta("render_mode", value="xyz"), "metadata 'render_mode'", "'xyz'",
       id="f-meta-render-mode"),
    _T(FULL, _meta("features", value=[1]), "metadata 'features' must be an object, got list",
       id="f-meta-features-not-dict"),
    _T(FULL, _meta("features", "feature_config", "levels", value=1),
       "metadata 'features.feature_config.levels' must be a list of strings, got int",
       id="f-meta-levels-int"),
    _T(FULL, _meta("features", "feature_config", "dim", value="4"),
       "metadata 'features.feature_config.dim' must be an integer, got str", id="f-meta-dim-str"),
    _T(FULL, _meta("features", "encoders", "colour", value=1), "'colour'",
       id="f-meta-encoder-unknown-key"),
    _T(FULL, _meta("sh_degree", value=3), "'gaussians.sh_rest'", "metadata sh_degree",
       id="f-meta-sh-degree"),
    _T(FULL, _meta("kind", value=7), "kind", id="f-kind-int"),
    # -- either kind: not a (readable, current) safetensors file
    _B(FULL, lambda raw: raw[: len(raw) // 2], "truncated", id="truncated"),
    _B(PRIVATE, lambda raw: raw[:100], "not a valid safetensors", "header length",
       id="truncated-header"),
    _B(FULL, lambda raw: b"these are my notes, not a model\n" * 10, "not a valid safetensors",
       id="text-file"),
    _B(FULL, lambda raw: b"", "not a valid safetensors", id="empty-file"),
    _T(PRIVATE, _header(gsffs_format="99"), "newer gsffs (file format 99",
       id="newer-format-version"),
    _T(FULL, _header(gsffs_format="two"), "format version 'two'", id="format-version-text"),
    _T(FULL, _header(gsffs="[1, 2]"), "metadata must be a JSON object, got list",
       id="meta-not-object"),
    _T(PRIVATE, _header(gsffs="{oops"), "metadata is not valid JSON", id="meta-not-json"),
]
# fmt: on


def _corrupt(files: dict[str, Path], tmp_path: Path, kind, edit, to_bytes) -> Path:
    out = tmp_path / f"corrupt_{kind}.safetensors"
    if to_bytes is not None:
        out.write_bytes(to_bytes(files[kind].read_bytes()))
        return out
    tensors, meta = _read(files[kind])
    header = edit(tensors, meta) or {}
    _write(out, tensors, meta, **header)
    return out


@pytest.mark.parametrize(("kind", "edit", "to_bytes", "words"), CASES)
def test_a_corrupt_file_gives_one_input_error(files, tmp_path, kind, edit, to_bytes, words):
    path = _corrupt(files, tmp_path, kind, edit, to_bytes)
    with pytest.raises(InputError) as info:
        LOADERS[kind](path)
    msg = str(info.value)
    assert info.value.path == path and msg.startswith(f"{path}: ")
    for word in words:
        assert word in msg, msg


def test_the_kind_specific_loaders_validate_too(files, tmp_path):
    path = _corrupt(files, tmp_path, PRIVATE, _meta("levels", value=2), None)
    with pytest.raises(InputError, match="'levels' must be a list of strings"):
        PrivateScene.load(path)
    path = _corrupt(files, tmp_path, FULL, _drop("gaussians.sh_dc"), None)
    with pytest.raises(InputError, match="missing tensor 'gaussians.sh_dc'"):
        SceneModel.load(path)


def test_an_unreadable_file_is_an_input_error(files, monkeypatch):
    def refuse(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    # the tests may run as root, whom chmod does not stop: refuse the read instead
    monkeypatch.setattr(gsffs.checkpoint, "open", refuse, raising=False)
    with pytest.raises(InputError, match="cannot read") as info:
        load_model(files[FULL])
    assert info.value.path == files[FULL]


def test_the_untouched_files_load_and_work(files):
    full = load_model(files[FULL])
    assert isinstance(full, SceneModel) and full.levels == ["coarse", "fine"]
    assert full.downscale == 2.0
    for part, shape in zip(full.splats(), [(N, 3), (N, 4), (N, 3), (N,)], strict=True):
        assert part.shape == shape and torch.isfinite(part).all()
    assert full.level_channels("fine").shape == (N, D)
    private = load_model(files[PRIVATE])
    assert isinstance(private, PrivateScene) and private.levels == ["coarse", "fine"]
    assert private.num_classes == K and private.downscale == 2.0
    assert [tuple(p.shape) for p in private.splats()] == [(N, 3), (N, 4), (N, 3), (N,)]
    assert private.level_channels("coarse").shape == (N, K)
    # the in-memory private view goes through the same check and agrees with the file
    mem = full.private()
    for a, b in zip(mem.splats(), private.splats(), strict=True):
        assert torch.equal(a, b)
    nets = QueryNets.load(files[NETS])
    nets.check_matches(private)
    assert nets.levels == ["coarse", "fine"] and nets.num_classes == K and nets.downscale == 2.0
    with torch.no_grad():
        out = nets.encoders(torch.rand(1, 3, 16, 24))
    assert out["fine_logits"].shape == (1, K, 16, 24)


def test_a_file_written_by_save_checkpoint_records_its_format(files):
    with safe_open(str(files[PRIVATE]), "pt") as f:
        assert f.metadata()["gsffs_format"] == "1"
    _, meta = load_checkpoint(files[PRIVATE])
    assert "gsffs_format" not in meta  # the version lives beside the metadata, not in it


def test_the_stored_kernel_axes_are_the_ones_loaded(files, tmp_path):
    """A triplane's kernel orientation ("principal" or "sqrtm") is part of the model: the
    loader builds the field with the stored one, and refuses an unknown one."""
    tensors, meta = _read(files[FULL])
    assert SceneModel.load(files[FULL]).features.triplanes["fine"].axes == "principal"
    meta["features"]["triplanes"]["fine"]["axes"] = "sqrtm"
    path = tmp_path / "sqrtm.safetensors"
    _write(path, tensors, meta)
    field = SceneModel.load(path).features
    assert field.triplanes["fine"].axes == "sqrtm" and field.triplanes["coarse"].axes == "principal"
    meta["features"]["triplanes"]["fine"]["axes"] = "diagonal"
    _write(path, tensors, meta)
    with pytest.raises(InputError, match="'diagonal'"):
        SceneModel.load(path)
