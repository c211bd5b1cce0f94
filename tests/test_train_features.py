"""The joint phase on a tiny synthetic scene: it runs every loss, checkpoints and resumes the
feature field exactly, exports a private scene, and every ablation switch trains."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from synthetic import make_scene, small_joint_config

from gsffs.audit.storage import audit_private_file
from gsffs.data import load_scene
from gsffs.model.query_nets import QueryNets, nets_path
from gsffs.model.scene_file import PrivateScene, SceneModel, export_private, load_model
from gsffs.render import rasterize
from gsffs.train.trainer import Trainer

GEOMETRY = 40


def _cfg(total: int, **extra):
    return small_joint_config(GEOMETRY, total, 20, 30, **extra)


@pytest.fixture(scope="module")
def scene_and_geometry(tmp_path_factory):
    root = tmp_path_factory.mktemp("features")
    data = make_scene(root / "data", n_views=6)
    scene = load_scene(data)
    geo = root / "geometry"
    Trainer(scene, _cfg(GEOMETRY), geo).train(progress=False)
    return scene, geo


def _from_geometry(geo, dst):
    (dst / "checkpoints").mkdir(parents=True)
    shutil.copy(geo / "checkpoints" / "latest.safetensors", dst / "checkpoints")


def test_init_refuses_a_run_past_its_geometry_phase(scene_and_geometry, tmp_path):
    """--stage features --init RUN with a run that already trained features: continuing its
    checkpoint would silently ignore the new run's feature settings (num_classes, ...)."""
    from gsffs.errors import InputError

    scene, geo = scene_and_geometry
    Trainer(scene, _cfg(GEOMETRY + 2), tmp_path / "joint").start_from_geometry(geo)
    Trainer(scene, _cfg(GEOMETRY + 2), tmp_path / "joint").train(resume=True, progress=False)
    again = Trainer(scene, _cfg(GEOMETRY + 4, **{"features.num_classes": 5}), tmp_path / "b")
    with pytest.raises(InputError, match="in or past its joint phase"):
        again.start_from_geometry(tmp_path / "joint")
    assert not (tmp_path / "b" / "checkpoints" / "latest.safetensors").exists()


def test_joint_phase_trains_checkpoints_resumes_and_exports(scene_and_geometry, tmp_path):
    scene, geo = scene_and_geometry
    _from_geometry(geo, tmp_path / "a")
    straight = Trainer(scene, _cfg(GEOMETRY + 6), tmp_path / "a")
    straight.train(resume=True, progress=False)
    last = straight
    lines = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    assert lines, "metrics were logged"
    for term in (
        "nce_coarse",
        "pro_coarse",
        "ce_coarse",
        "nce_fine",
        "pro_fine",
        "ce_fine",
        "normal",
    ):
        assert term in lines[-1], term
    assert last.features is not None
    # Resume in the middle of the joint phase: the same parameters at the end, up to the joint
    # phase's float non-determinism (two uninterrupted runs already differ by ~1e-7 after 3
    # steps, which Adam amplifies; the geometry phase resumes bit-exactly, see
    # test_train_geometry). A lost optimiser state would differ by ~1e-2 (one Adam step).
    _from_geometry(geo, tmp_path / "b")
    Trainer(scene, _cfg(GEOMETRY + 3), tmp_path / "b").train(resume=True, progress=False)
    resumed = Trainer(scene, _cfg(GEOMETRY + 6), tmp_path / "b")
    resumed.train(resume=True, progress=False)
    for lv in ("coarse", "fine"):
        a = straight.features.triplanes[lv].planes
        b = resumed.features.triplanes[lv].planes
        assert torch.allclose(a, b, atol=1e-3), lv
        pa = straight.features.prototypes[lv].features
        pb = resumed.features.prototypes[lv].features
        assert torch.allclose(pa, pb, atol=1e-3), lv
    # The model file holds the feature field; the private export holds none of it.
    model = SceneModel.load(tmp_path / "a")
    assert model.features is not None and model.meta["has_features"]
    report = export_private(model, tmp_path / "private.safetensors")
    assert report["private_scene_bytes"] < report["full_scene_bytes"]
    private = PrivateScene.load(tmp_path / "private.safetensors")
    assert set(private.labels) == {"coarse", "fine"}
    # One loader for both kinds; both answer the same accessors.
    assert isinstance(load_model(tmp_path / "a"), SceneModel)
    assert isinstance(load_model(tmp_path / "private.safetensors"), PrivateScene)
    assert private.levels == model.levels == ["coarse", "fine"]
    for lv in model.levels:
        labels = model.features.prototypes[lv].hard_labels(model.level_channels(lv))
        assert torch.equal(private.labels[lv], labels.long())
        assert torch.equal(private.level_channels(lv).argmax(1), labels.long())
    # The splats fold the 3D filter in: rendering them equals rendering with the filter.
    w2c, cam = torch.as_tensor(scene.w2c[0], dtype=torch.float32), scene.cameras[0]
    g, colors = model.gaussians, model.colors(torch.zeros(3))
    with torch.no_grad():
        raw = (g.means, g.unit_quats, g.scales, g.opacities)
        direct = rasterize(*raw, colors, w2c, cam, filter_3d=model.filter_3d)
        folded = rasterize(*model.splats(), colors, w2c, cam)
    assert torch.equal(direct.render, folded.render)
    for a, b in zip(private.splats(), model.splats(), strict=True):
        assert torch.equal(a, b)
    # A private scene carries the working resolution of its model, so that localizing on it
    # runs where the model was trained (it used to fall back to native size).
    model.meta["config"]["image_downscale"] = 2.0
    export_private(model, tmp_path / "half.safetensors")
    assert PrivateScene.load(tmp_path / "half.safetensors").downscale == 2.0 == model.downscale
    assert audit_private_file(tmp_path / "half.safetensors")["ok"]


@pytest.mark.parametrize(
    "switch",
    [
        {"features.levels": "coarse"},
        {"features.levels": "fine"},
        {"features.clustering": "kmeans"},
        {"features.use_ce": False},
        {"features.use_mvr": False},
        {"features.scale_aware": False},
    ],
    ids=["coarse-only", "fine-only", "kmeans", "no-ce", "no-mvr", "no-se"],
)
def test_every_ablation_switch_trains(scene_and_geometry, tmp_path, switch):
    scene, geo = scene_and_geometry
    _from_geometry(geo, tmp_path)
    trainer = Trainer(scene, _cfg(GEOMETRY + 2, **switch), tmp_path)
    trainer.train(resume=True, progress=False)
    last = json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[-1])
    levels = switch.get("features.levels", "coarse,fine").split(",")
    assert set(trainer.features.triplanes) == set(levels)
    assert all(f"nce_{lv}" in last for lv in levels)
    assert (f"ce_{levels[0]}" in last) == switch.get("features.use_ce", True)


def test_no_sopt_assigns_query_features_to_the_prototypes(scene_and_geometry, tmp_path):
    """The No SOpt ablation (features.use_ce false) trains no segmentation head: the query
    side labels each pixel with its nearest prototype (the argmax of the soft assignment),
    the same prototypes the Gaussians' labels come from, in the full and the private file."""
    from gsffs.localize.query import query_labels
    from gsffs.model.encoders import PrototypeHead

    scene, geo = scene_and_geometry
    _from_geometry(geo, tmp_path / "run")
    Trainer(scene, _cfg(GEOMETRY + 4, **{"features.use_ce": False}), tmp_path / "run").train(
        resume=True, progress=False
    )
    model = load_model(tmp_path / "run")
    export_private(model, tmp_path / "private.safetensors")
    private = PrivateScene.load(tmp_path / "private.safetensors")
    image = scene.load_image(0)
    assert private.num_classes == model.features.cfg.num_classes
    for nets in (model.encoders, QueryNets.load(nets_path(private.path)).encoders):
        assert isinstance(nets.fine_head, PrototypeHead)
        q = query_labels(nets, image)
        with torch.no_grad():
            enc = nets(torch.from_numpy(image).permute(2, 0, 1)[None])
        for lv in ("coarse", "fine"):
            protos = model.features.prototypes[lv].features
            nearest = torch.einsum("dhw,kd->khw", enc[lv][0], protos).argmax(0)
            assert (torch.from_numpy(q.labels[lv]) == nearest).all(), lv
            assert len(set(q.labels[lv].ravel().tolist())) > 1  # not one class everywhere
    report = audit_private_file(tmp_path / "private.safetensors")
    assert report["ok"], report["problems"]
