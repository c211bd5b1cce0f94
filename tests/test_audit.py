"""The privacy audit: the U-Net inverter, the disjoint view split, the storage check of
private scene files, and the whole protocol (and its command) on tiny trained scenes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from synthetic import make_scene
from test_train_features import GEOMETRY, _cfg

from gsffs.audit.config import AUDIT_PROFILES, DEFAULT_KINDS, INPUT_KINDS
from gsffs.audit.inputs import split_views
from gsffs.audit.inverter import UNetInverter, load_inverter, save_inverter, train_inverter
from gsffs.audit.protocol import run_audit
from gsffs.audit.storage import audit_nets_file, audit_private_file
from gsffs.checkpoint import load_checkpoint, save_checkpoint
from gsffs.cli import main
from gsffs.configs import apply_overrides
from gsffs.data import load_scene
from gsffs.data.synthetic_room import trajectory
from gsffs.errors import InputError
from gsffs.geometry import camera_center
from gsffs.model.query_nets import nets_path
from gsffs.model.scene_file import MapViews, SceneModel, export_private
from gsffs.train.trainer import Trainer

torch.set_num_threads(1)


def _tiny_run(root, seed: int):
    data = make_scene(root / f"data{seed}", n_views=8, seed=seed)
    run = root / f"run{seed}"
    Trainer(load_scene(data), _cfg(GEOMETRY + 6, seed=seed), run).train(progress=False)
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two tiny trained scenes with features (different Gaussians and colours)."""
    root = tmp_path_factory.mktemp("audit")
    return _tiny_run(root, 0), _tiny_run(root, 1)


def _tiny_cfg(**extra):
    return apply_overrides(AUDIT_PROFILES["tiny"], {"iterations": 6, "n_threads": 1, **extra})


# ---- the inverter ----------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(16, 16), (21, 35), (7, 9)])
def test_unet_maps_any_size_to_rgb(size):
    torch.manual_seed(0)
    net = UNetInverter(in_channels=5, width=4, depth=3)
    with torch.no_grad():
        y = net(torch.randn(2, 5, *size))
    assert y.shape == (2, 3, *size)
    assert float(y.min()) >= 0 and float(y.max()) <= 1
    with pytest.raises(InputError):
        net(torch.randn(1, 4, *size))  # wrong channel count


def test_unet_overfits_one_image_and_round_trips(tmp_path):
    torch.manual_seed(0)
    h, w = 16, 20
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    image = torch.stack([xx, yy, (xx * 6).floor() % 2])  # gradients and stripes
    # The map: a shuffled, scaled code of the image, as features would be.
    code = torch.cat([3 * image.flip(0), 0.1 * torch.randn(2, h, w)])
    net = UNetInverter(5, width=8, depth=2)
    hist = train_inverter(
        net, [code], [image], 150, batch_size=2, crop_size=16, lr=3e-3, flip=False,
        log_interval=10,
    )  # fmt: skip
    assert hist.losses[-1] < 0.4 * hist.losses[0], hist.losses
    save_inverter(tmp_path / "inv.safetensors", net, {"input_kind": "test"})
    again, meta = load_inverter(tmp_path / "inv.safetensors")
    assert meta["input_kind"] == "test"
    with torch.no_grad():
        assert torch.equal(net(code[None]), again(code[None]))  # weights and input stats kept


# ---- the split -------------------------------------------------------------------------------


def test_label_edges_mark_where_segments_meet_not_which_labels_they_have():
    from gsffs.audit.inputs import label_edges

    k = 4
    labels = torch.zeros(2, 5, 6, dtype=torch.long)  # two levels
    labels[0, :, 3:] = 2  # coarse: a vertical cut between columns 2 and 3
    labels[1, 2:, :] = 1  # fine: a horizontal cut between rows 1 and 2
    one_hot = torch.nn.functional.one_hot(labels, k).permute(0, 3, 1, 2).reshape(2 * k, 5, 6)
    edges = label_edges(one_hot.float(), k)
    assert edges.shape == (2, 5, 6)
    assert edges[0].nonzero()[:, 1].unique().tolist() == [2] and edges[0].sum() == 5
    assert edges[1].nonzero()[:, 0].unique().tolist() == [1] and edges[1].sum() == 6
    permuted = one_hot.reshape(2, k, 5, 6)[:, [3, 0, 1, 2]].reshape(2 * k, 5, 6)
    assert torch.equal(label_edges(permuted.float(), k), edges)


def test_split_of_a_loop_is_disjoint_and_leaves_a_gap():
    centers = camera_center(np.stack(trajectory(48)))
    indices = list(range(48))
    train, evalv, info = split_views(centers, indices, gap=0.2)
    assert train and evalv
    assert not set(train) & set(evalv)
    assert set(train) | set(evalv) <= set(indices)
    assert info["num_dropped_views"] == 48 - len(train) - len(evalv) > 0
    # Every eval camera lies farther from every train camera than neighbouring loop cameras.
    step = np.linalg.norm(centers[1] - centers[0])
    gaps = np.linalg.norm(centers[train][:, None] - centers[evalv][None], axis=-1)
    assert gaps.min() > 1.5 * step
    # Two cameras still split (by rank) into one each.
    a, b, _ = split_views(centers[:2], [0, 1], gap=0.9)
    assert sorted(a + b) == [0, 1] and len(a) == len(b) == 1
    with pytest.raises(InputError):
        split_views(centers, [3])


# ---- the storage check -----------------------------------------------------------------------


def test_storage_audit_flags_what_a_private_file_must_not_hold(runs, tmp_path):
    model = SceneModel.load(runs[0])
    path = tmp_path / "private.safetensors"
    views = MapViews.from_scene(load_scene(model.meta["data"]))
    export_private(model, path, views)
    clean = audit_private_file(path)
    assert clean["ok"], clean["problems"]
    assert clean["bytes_per_gaussian"] == 52  # 3 + 3 + 4 + 1 floats and 2 int32 labels
    # every byte of the file is in a class: geometry, labels, views, the header; no nets
    classes = clean["byte_classes"]
    assert set(classes) == {"geometry", "labels", "views", "metadata"}
    assert sum(c["bytes"] for c in classes.values()) == path.stat().st_size
    assert classes["views"]["bytes"] == len(views) * (16 + 6) * 8
    assert classes["geometry"]["bytes"] == 44 * model.splats().means.shape[0]
    tensors, meta = load_checkpoint(path)
    full, _ = load_checkpoint(model.path)

    def tampered(name, extra_tensors, meta_=meta):
        p = tmp_path / f"{name}.safetensors"
        save_checkpoint(p, {**tensors, **extra_tensors}, meta_)
        return audit_private_file(p)

    colours = tampered("colours", {"sh_dc": full["gaussians.sh_dc"]})
    assert not colours["ok"] and colours["forbidden_tensors"] == ["sh_dc"]
    assert colours["byte_classes"]["other"]["bytes"] == full["gaussians.sh_dc"].numel() * 4
    # the query-side nets belong to the clients' file, not the map
    nets_tensors, _ = load_checkpoint(nets_path(path))
    with_nets = tampered("with_nets", nets_tensors)
    assert not with_nets["ok"] and with_nets["forbidden_tensors"] == sorted(nets_tensors)
    assert any("query-side nets" in msg for msg in with_nets["problems"])
    assert audit_nets_file(nets_path(path))["ok"]
    nets_with_colours = tmp_path / "nets_colours.safetensors"
    nets_meta = load_checkpoint(nets_path(path))[1]
    colour_tensors = {**nets_tensors, "sh_dc": full["gaussians.sh_dc"]}
    save_checkpoint(nets_with_colours, colour_tensors, nets_meta)
    bad_nets = audit_nets_file(nets_with_colours)
    assert not bad_nets["ok"] and any("sh_dc" in msg for msg in bad_nets["problems"])
    soft = tampered("soft", {"labels.fine": torch.rand(meta["num_gaussians"], 6)})
    assert not soft["ok"]
    wrong_kind = tampered("kind", {}, {**meta, "kind": "gsffs.scene"})
    assert not wrong_kind["ok"]
    assert "source_model" not in meta  # no file path of the full model leaks
    leaky = tampered("leaky", {}, {**meta, "source_model": str(model.path)})
    assert not leaky["ok"] and any("metadata" in msg for msg in leaky["problems"])
    # image-like data under a view name: the schema's shapes refuse it
    photo = tampered("photo", {"views.w2c": torch.rand(len(views), 60, 80)})
    assert not photo["ok"] and any("views.w2c" in msg for msg in photo["problems"])


# ---- the protocol ----------------------------------------------------------------------------


def test_protocol_on_one_scene_writes_report_examples_and_weights(runs, tmp_path):
    out = tmp_path / "audit"
    report = run_audit([], runs[0], out, _tiny_cfg(), progress=False)
    on_disk = json.loads((out / "audit.json").read_text())
    top = {"gate", "label_vs_feature_db", "comparison", "protocol", "summary", "results"}
    assert set(on_disk) >= top | {"config", "storage", "examples"}
    assert set(on_disk["results"]) == {"run0"} and set(on_disk["summary"]) == set(DEFAULT_KINDS)
    base = on_disk["baseline_mean_colour"]["run0"]["psnr"]
    for kind, r in on_disk["results"]["run0"].items():
        assert np.isfinite(r["psnr"]) and 0 < r["psnr"] < 60, kind
        assert r["above_constant_db"] == pytest.approx(r["psnr"] - base)
        assert -1 <= r["ssim"] <= 1 and r["lpips"] is None
        assert len(r["per_image"]) == on_disk["protocol"]["eval_scenes"][0]["num_views"]
        load_inverter(r["weights"])
    # The bounds the leak targets are read against: the features' lead over the constant
    # image, and the constant image's own SSIM.
    comparison = on_disk["comparison"]
    assert comparison["widest_gap_db"] == pytest.approx(
        on_disk["summary"]["features"]["above_constant_db"]
    )
    constant_ssim = on_disk["baseline_mean_colour"]["run0"]["ssim"]
    assert comparison["constant_ssim"] == pytest.approx(constant_ssim)
    # RGB learns from the images themselves, once; the other kinds per target (its nets)
    assert Path(on_disk["results"]["run0"]["rgb"]["weights"]).name == "rgb.safetensors"
    assert Path(on_disk["results"]["run0"]["labels"]["weights"]).name == "run0_labels.safetensors"
    gate = on_disk["gate"]
    assert gate["thresholds_db"] == {"rgb": 6.0, "features": 3.0}
    assert gate["passed"] == (
        gate["rgb_above_constant_db"] >= 6 and gate["feature_above_constant_db"] >= 3
    )
    assert on_disk["label_vs_feature_db"] == pytest.approx(
        on_disk["summary"]["features"]["psnr"] - on_disk["summary"]["labels"]["psnr"]
    )
    split = on_disk["protocol"]["splits"]["run0"]
    assert not set(split["train_views"]) & set(split["eval_views"])
    assert on_disk["protocol"]["corpus_images"] == split["num_train_views"]
    assert on_disk["storage_ok"] and report["comparison"]["target_gap_db"] == 4.0
    r0 = on_disk["results"]["run0"]
    assert r0["labels"]["channels"] // 2 == 6 and r0["features"]["channels"] == 32
    md = (out / "audit.md").read_text()
    assert "PSNR" in md and "LPIPS" in md and "## Storage" in md and "Gate" in md
    assert "Left to right: original, from features, from labels." in md
    assert len(on_disk["examples"]) == 2
    for png in on_disk["examples"]:
        with Image.open(png) as im:
            assert im.size == (3 * 64, 48)  # original | from features | from labels


def test_attacker_maps_are_in_the_target_scene_spaces(runs):
    """What the inverters learn from (the target's nets on an attacker's image) has the
    channels of what they invert (the target's renders), and the client's segmentation is
    the same map whichever way it is made."""
    from gsffs.audit.inputs import image_maps, view_maps

    model = SceneModel.load(runs[0])
    private, nets = model.private(), model.query_nets()
    scene = load_scene(model.meta["data"], downscale=model.downscale)
    other = load_scene(SceneModel.load(runs[1]).meta["data"], downscale=model.downscale)
    image = torch.from_numpy(other.load_image(0))
    _, rendered = view_maps(model, private, nets, scene, 0, list(INPUT_KINDS))
    owned = image_maps(nets, image, list(INPUT_KINDS), private.levels)
    for kind in INPUT_KINDS:
        assert owned[kind].shape == rendered[kind].shape, kind
    assert torch.equal(owned["rgb"], image.permute(2, 0, 1))
    norms = owned["features"].reshape(2, -1, *image.shape[:2]).norm(dim=1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-4)  # unit per pixel and level
    same = image_maps(nets, torch.from_numpy(scene.load_image(0)), ["segmentation"])
    _, again = view_maps(model, private, nets, scene, 0, ["segmentation"])
    assert torch.equal(same["segmentation"], again["segmentation"])


def test_command_held_out_scene_and_train_equals_eval(runs, tmp_path, capsys):
    common = ["--profile", "tiny", "--set", "iterations=4", "--set", "n_threads=1", "--quiet"]
    out = tmp_path / "held_out"
    args = ["privacy-audit", "--train-scenes", str(runs[1]), "--eval-scene", str(runs[0])]
    assert main([*args, "--out", str(out), *common, "--set", "kinds=features,labels"]) == 0
    report = json.loads((out / "audit.json").read_text())
    assert report["protocol"]["mode"] == "held-out scenes" and report["protocol"]["splits"] == {}
    assert [s["name"] for s in report["protocol"]["corpus"]] == ["run1"]
    assert set(report["results"]["run0"]) == {"features", "labels"}
    assert report["gate"]["passed"] is None  # no RGB inverter: the gate cannot be judged
    assert set(report["storage"]) == {"run0"}
    # The eval run among the training runs: its views are split, the other run's images join.
    out2 = tmp_path / "mixed"
    args = ["privacy-audit", "--train-scenes", str(runs[1]), str(runs[0])]
    assert main([*args, "--eval-scene", str(runs[0]), "--out", str(out2), *common]) == 0
    mixed = json.loads((out2 / "audit.json").read_text())
    assert set(mixed["protocol"]["splits"]) == {"run0"}
    assert [s["name"] for s in mixed["protocol"]["corpus"]] == ["run1", "run0"]
    out_text = capsys.readouterr().out
    assert "PSNR" in out_text and "attack gate:" in out_text
    # --train-scenes alone has no held-out scene.
    assert main(["privacy-audit", "--train-scenes", str(runs[1]), "--out", str(out2)]) == 2
    # Several held-out scenes, a corpus scene folder: each scene scored with its own nets.
    out3 = tmp_path / "two"
    corpus = SceneModel.load(runs[1]).meta["data"]
    args = ["privacy-audit", "--corpus", corpus, "--eval-scene", str(runs[0]), str(runs[1])]
    assert main([*args, "--out", str(out3), *common, "--set", "kinds=rgb,features"]) == 0
    two = json.loads((out3 / "audit.json").read_text())
    assert set(two["results"]) == {"run0", "run1"} and two["gate"]["passed"] is not None
    assert two["summary"]["features"]["psnr"] == pytest.approx(
        np.mean([two["results"][t]["features"]["psnr"] for t in ("run0", "run1")])
    )


def test_attack_without_the_target_nets_maps_through_another_scene(runs, tmp_path, monkeypatch):
    """attacker_nets=other: the inverters of each held-out scene learn from the attacker's
    images mapped by the next held-out scene's nets, never by the target's own."""
    import gsffs.audit.protocol as protocol

    used = []
    real = protocol.image_maps

    def spy(nets, image, kinds, levels):
        used.append(nets.path.name)  # the exported nets file of one held-out scene
        return real(nets, image, kinds, levels)

    monkeypatch.setattr(protocol, "image_maps", spy)
    corpus = [SceneModel.load(runs[1]).meta["data"]]
    cfg = _tiny_cfg(kinds=["labels"], attacker_nets="other", num_examples=0)
    with pytest.raises(InputError, match="two or more held-out runs"):
        run_audit([], [runs[0]], tmp_path / "one", cfg, progress=False, corpus=corpus)
    report = run_audit([], list(runs), tmp_path / "two", cfg, progress=False, corpus=corpus)
    half = len(used) // 2
    assert set(used[:half]) == {"run1.nets.safetensors"}
    assert set(used[half:]) == {"run0.nets.safetensors"}
    assert "ANOTHER" in report["protocol"]["attack"]
    assert set(report["results"]) == {"run0", "run1"}
    assert "labels_without_nets" not in report["results"]["run0"]  # it is that row already
    # The default audit (the attacker holds the target's nets) reports the map-alone row as
    # well, from the label inverters it trained anyway: the numbers of attacker_nets=other.
    monkeypatch.setattr(protocol, "image_maps", real)
    cfg = _tiny_cfg(kinds=["features", "labels"], num_examples=0)
    both = run_audit([], list(runs), tmp_path / "both", cfg, progress=False, corpus=corpus)
    for name in ("run0", "run1"):
        alone = both["results"][name]["labels_without_nets"]
        assert alone["psnr"] == pytest.approx(report["results"][name]["labels"]["psnr"], abs=1e-3)
        assert alone["decoded_through"] == {"run0": "run1", "run1": "run0"}[name]
    gap = both["summary"]["features"]["psnr"] - both["summary"]["labels_without_nets"]["psnr"]
    assert both["label_without_nets_vs_feature_db"] == pytest.approx(gap)
    assert both["comparison"]["map_alone"]["label_psnr_below_feature_db"] == pytest.approx(gap)
    assert "The map alone" in (tmp_path / "both" / "audit.md").read_text()


def test_command_without_scenes_builds_and_audits_the_room_family(tmp_path):
    out = tmp_path / "family"
    common = ["--profile", "tiny", "--set", "n_threads=1", "--quiet", "--out", str(out)]
    kinds = ["--set", "iterations=3", "--set", "kinds=labels", "--set", "num_examples=1"]
    assert main(["privacy-audit", *common, *kinds]) == 0
    report = json.loads((out / "audit.json").read_text())
    assert report["protocol"]["mode"] == "held-out scenes"
    assert [e["name"] for e in report["protocol"]["eval_scenes"]] == ["room_seed0_run"]
    assert [s["name"] for s in report["protocol"]["corpus"]] == [
        "room_seed1_scene",
        "room_seed2_scene",
    ]
    # The attacker learns at the scale it is scored at: corpus rooms load at the held-out
    # room's working width (at native / 8 they were thumbnails the inverter could not carry over).
    held_out = load_scene(out / "scenes" / "room_seed0" / "scene")
    assert {s["width"] for s in report["protocol"]["corpus"]} == {held_out.cameras[0].width}
    # corpus rooms are generated, not trained
    assert not (out / "scenes" / "room_seed1" / "run").exists()
    model = out / "scenes" / "room_seed0" / "run" / "model" / "scene.safetensors"
    stamp = model.stat().st_mtime_ns
    # A second call reuses the trained rooms (the family resumes, it does not retrain).
    assert main(["privacy-audit", *common, *kinds]) == 0
    assert model.stat().st_mtime_ns == stamp
