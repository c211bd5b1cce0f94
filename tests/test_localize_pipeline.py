"""GSFFs-PR Feature and Privacy on a small scene trained in the test (geometry + joint phase):
feature and privacy refinement both bring a perturbed pose at least 3x closer to the truth, and
the private scene localizes as the in-memory private view of the full model."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from synthetic import PIPELINE_SCENE, PIPELINE_TRAINING, make_scene, perturb_pose, perturbed_trials

from gsffs.configs import apply_overrides
from gsffs.data import load_scene
from gsffs.errors import InputError
from gsffs.geometry.conventions import camera_center
from gsffs.localize.config import LOCALIZE_PROFILES
from gsffs.localize.pipeline import Localizer, localize_queries
from gsffs.model.query_nets import QueryNets, nets_path
from gsffs.model.scene_file import MapViews, PrivateScene, SceneModel, export_private
from gsffs.train.config import TRAIN_PROFILES
from gsffs.train.trainer import Trainer

# The scene (synthetic.PIPELINE_SCENE) has depth structure: a back wall and clumps in front
# (layout "layers"). On the former box of confetti (2 x 1.4 x 0.6, whose visible surface is
# nearly a plane 3 units away) a rotation and a sideways shift of the camera give almost the
# same image: privacy refinement aligned the projected Gaussian centers to 0.3-0.4 px and still
# ended 1.3-1.9 deg off (medians over the six trials), a ratio of 2.7-3.8x over four training
# seeds. With the layers the same four seeds gave privacy 9.5-11.7x in rotation and feature
# 28-39x (benchmarks/results/synthetic_refinement.md).


# A short refinement for the tests of what flows where (files, label maps, levels): 4 + 4
# steps rarely pass the probe, and the fallback search would then run on every query.
SHORT = dataclasses.replace(LOCALIZE_PROFILES["cpu"], coarse_steps=4, fine_steps=4, search="off")


@pytest.fixture(scope="module", autouse=True)
def one_numba_thread():
    """One numba and one torch thread for this module, so its training run and refinements
    are the same on any core count and under any load (the parallel kernels split work by
    thread count, torch's reductions round by it, and a job without a thread count follows
    the free cores: gsffs.threads.adapt_threads)."""
    import numba
    import torch

    saved = numba.get_num_threads(), torch.get_num_threads()
    numba.set_num_threads(1)
    torch.set_num_threads(1)
    yield
    numba.set_num_threads(saved[0])
    torch.set_num_threads(saved[1])


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_numba_thread):
    root = tmp_path_factory.mktemp("pipeline")
    data = make_scene(root / "data", **PIPELINE_SCENE)
    cfg = apply_overrides(TRAIN_PROFILES["cpu"], PIPELINE_TRAINING)
    scene = load_scene(data)
    Trainer(scene, cfg, root / "run").train(progress=False)
    model = SceneModel.load(root / "run")
    export_private(model, root / "private.safetensors", MapViews.from_scene(scene))
    return scene, model, PrivateScene.load(root / "private.safetensors")


def _nets(private: PrivateScene) -> QueryNets:
    """The query-side nets export_private wrote beside the private map (the client's part)."""
    return QueryNets.load(nets_path(private.path))


def _errors(localizer: Localizer, scene):
    """Median rotation / translation error before and after refinement, over two random
    perturbations (5 deg, 8 % of the scene distance) of each query (six trials: the median of
    three moved by +-20 % between trainings that differ only in a learning rate)."""
    trials = perturbed_trials(localizer, scene)
    for t in trials:
        assert t["info"]["seconds"] > 0 and t["info"]["levels"], t["info"]
    before = [(t["r_before"], t["t_before"]) for t in trials]
    after = [(t["r_after"], t["t_after"]) for t in trials]
    return np.median(before, 0), np.median(after, 0)


def test_feature_refinement_reduces_the_pose_error_3x(trained):
    scene, model, _ = trained
    localizer = Localizer(model, scene, "feature", LOCALIZE_PROFILES["cpu"], n_threads=1)
    (r0, t0), (r1, t1) = _errors(localizer, scene)
    assert r1 < r0 / 3 and t1 < t0 / 3, (r0, r1, t0, t1)


def test_privacy_refinement_reduces_the_pose_error_3x(trained):
    """From the private file, cpu profile (L-BFGS, label smoothing 0.5): at least 3x closer in
    rotation and translation (four training seeds of this fixture: 9.5-11.7x / 11-14x)."""
    scene, _, private = trained
    localizer = Localizer(
        private, scene, "privacy", LOCALIZE_PROFILES["cpu"], n_threads=1, nets=_nets(private)
    )
    (r0, t0), (r1, t1) = _errors(localizer, scene)
    assert r1 < r0 / 3 and t1 < t0 / 3, (r0, r1, t0, t1)


def _near(trial: dict, scene, deg: float, frac: float) -> bool:
    dist = scene.scale_facts()["median_camera_distance"]
    return trial["r_after"] < deg and trial["t_after"] < frac * dist


@pytest.mark.parametrize("mode, at_least", [("feature", 5), ("privacy", 4)])
def test_the_search_converges_from_30_degrees(trained, mode, at_least):
    """Starts 30 deg / 10 % off: refinement alone ends within 2 deg / 2 % in 0-1 of the six
    trials; with the search (cfg.search) 6 (feature) and 5 (privacy) of six did. A trial
    that ends farther off says so."""
    scene, model, private = trained
    cfg = dataclasses.replace(LOCALIZE_PROFILES["cpu"], search="always")
    rep, nets = (model, None) if mode == "feature" else (private, _nets(private))
    localizer = Localizer(rep, scene, mode, cfg, n_threads=1, nets=nets)
    trials = perturbed_trials(localizer, scene, deg=30.0, shift=0.1)
    near = [_near(t, scene, 2.0, 0.02) for t in trials]
    assert sum(near) >= at_least, [(t["r_after"], t["info"]["status"]) for t in trials]
    for t in trials:
        assert _near(t, scene, 5.0, 0.05) or t["info"]["status"] != "ok", t["info"]
        assert t["info"]["levels"][0]["level"] == "search (fine)"
        assert 0.0 <= t["info"]["confidence"] <= 1.0


def test_the_search_runs_first_where_the_mapping_views_are_sparse(trained):
    """The cpu profile's search "auto": the fallback on this scene (views 5 deg apart);
    before every refinement on a map of every fourth view (26 deg apart), where a retrieved
    start may lie outside the refinement's basin."""
    scene, _, private = trained
    cfg = LOCALIZE_PROFILES["cpu"]
    assert cfg.search == "auto"
    assert Localizer(private, scene, "privacy", cfg, n_threads=1).search_policy == "fallback"
    views = private.views
    sparse = MapViews(views.w2c[::4], views.cameras[::4], views.distance)
    loc = Localizer(dataclasses.replace(private, views=sparse), None, "privacy", cfg, 1)
    assert loc.search_policy == "always"
    assert Localizer(private, scene, "privacy", SHORT, 1).search_policy == "off"


@pytest.mark.parametrize("mode", ["feature", "privacy"])
def test_a_refinement_that_did_not_converge_says_so(trained, mode):
    """Without the search, from 30 deg off every trial ends far from the truth and from 5 deg
    off most converge: a trial that ended farther than 5 deg / 5 % may not report "ok" (the
    probe or the confidence catches it), one that converged does, with a higher confidence
    than any that did not."""
    scene, model, private = trained
    cfg = dataclasses.replace(LOCALIZE_PROFILES["cpu"], search="off")
    rep, nets = (model, None) if mode == "feature" else (private, _nets(private))
    localizer = Localizer(rep, scene, mode, cfg, 1, nets=nets)
    trials = perturbed_trials(localizer, scene, deg=30.0, shift=0.1)
    trials += perturbed_trials(localizer, scene)  # 5 deg / 8 %
    far = [t for t in trials if not _near(t, scene, 5.0, 0.05)]
    near = [t for t in trials if _near(t, scene, 2.0, 0.02)]
    assert len(far) >= 4 and len(near) >= 4, "start farther off to test this"
    assert all(t["info"]["status"] != "ok" for t in far), [t["info"]["status"] for t in far]
    assert all(t["info"]["status"] == "ok" for t in near), [t["info"] for t in near]
    lowest = min(t["info"]["confidence"] for t in near)
    assert lowest > max(t["info"]["confidence"] for t in far)


def test_private_file_and_in_memory_private_view_agree(trained):
    """Localizing from the exported file = from the full model in privacy mode (the export
    loses nothing the privacy pipeline needs)."""
    scene, model, private = trained
    i = scene.split("query")[0]
    init = perturb_pose(scene.w2c[i], 3.0, 0.03 * scene.scale_facts()["median_camera_distance"], 7)
    cfg = LOCALIZE_PROFILES["cpu"]
    a, _ = Localizer(private, scene, "privacy", cfg, n_threads=1, nets=_nets(private)).localize(
        i, [init]
    )
    b, _ = Localizer(model, scene, "privacy", cfg, n_threads=1).localize(i, [init])
    assert np.allclose(a.w2c, b.w2c, atol=1e-5)


def test_a_private_map_localizes_images_only_with_its_own_nets(trained, tmp_path):
    """The map holds no nets: a query image needs the client's nets file, and nets of another
    labelling (other classes, another stride) are refused by name before any refinement."""
    scene, model, private = trained
    i = scene.split("query")[0]
    no_nets = Localizer(private, scene, "privacy", SHORT, n_threads=1)
    with pytest.raises(InputError, match="needs the scene's query nets"):
        no_nets.localize(i, [scene.w2c[i]])
    with pytest.raises(InputError, match="needs the scene's query nets"):
        no_nets.retrieve(scene.load_image(i), 1)
    wrong = model.query_nets()
    wrong.num_classes += 1
    with pytest.raises(InputError, match="not the map"):
        Localizer(private, scene, "privacy", SHORT, nets=wrong)
    with pytest.raises(InputError, match="brings its own"):
        Localizer(model, scene, "privacy", SHORT, nets=_nets(private))


def test_bad_modes_and_settings_are_refused(trained):
    scene, model, private = trained
    cfg = LOCALIZE_PROFILES["cpu"]
    with pytest.raises(InputError, match="geometry and labels only"):
        Localizer(private, scene, "feature", cfg)
    with pytest.raises(InputError, match="optimizer must be one of"):
        Localizer(model, scene, "feature", dataclasses.replace(cfg, optimizer="sgd"))


def test_progress_line_reports_each_levels_own_loss(trained, capsys):
    """A coarse and a fine loss are different objectives: the progress line gives first ->
    best per level instead of comparing the coarse start with the fine end."""
    scene, _, private = trained
    i = scene.split("query")[0]
    init = perturb_pose(scene.w2c[i], 3.0, 0.03 * scene.scale_facts()["median_camera_distance"], 3)
    loc = Localizer(
        private, scene, "privacy", LOCALIZE_PROFILES["cpu"], n_threads=1, nets=_nets(private)
    )
    _, records = localize_queries(loc, [i], {i: [init]}, progress=True)
    err = capsys.readouterr().err.splitlines()
    line = [ln for ln in err if ln.startswith("[localize] 1/1") and "elapsed" in ln]
    for level in records[0]["levels"]:
        assert f"{level['level']} {level['first_loss']:.4g} -> {level['best_loss']:.4g}" in line[-1]
    assert [lv["level"] for lv in records[0]["levels"]] == ["coarse", "fine"]


def test_privacy_localization_reads_no_image_of_the_map(trained, tmp_path):
    """The mapping images deleted, privacy localization (label retrieval + refinement) still
    runs and gives the same poses: nothing of the map's appearance is read."""
    import shutil

    from gsffs.localize.pipeline import initial_poses

    scene, _, private = trained
    data = Path(scene.source["path"])
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    cfg = SHORT
    results = []
    for delete in (False, True):
        scene_copy = load_scene(copy)
        if delete:
            for i in scene_copy.split("mapping"):
                Path(scene_copy.image_paths[i]).unlink()
        loc = Localizer(private, scene_copy, "privacy", cfg, n_threads=1, nets=_nets(private))
        queries = scene_copy.split("query")
        starts = initial_poses(loc, queries)
        results.append([loc.localize(i, starts[i])[0].w2c for i in queries])
    for a, b in zip(*results, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(InputError, match="reads no image of the map"):
        Localizer(
            private, scene, "privacy", dataclasses.replace(cfg, retrieval="encoder")
        ).retrieve(scene.load_image(0), 1)


def test_label_maps_are_what_the_client_sends(trained, tmp_path):
    """A query's label maps, written and read back, localize as the image does; retrieval
    by rendered label maps picks a mapping view near the query."""
    from gsffs.localize.query import load_query_labels, query_labels, save_query_labels

    scene, _, private = trained
    cfg = SHORT
    loc = Localizer(private, scene, "privacy", cfg, n_threads=1, nets=_nets(private))
    centers = scene.centers
    for i in scene.split("query"):
        q = query_labels(_nets(private).encoders, scene.load_image(i))
        save_query_labels(tmp_path / "q.safetensors", q)
        back = load_query_labels(tmp_path / "q.safetensors")
        assert back.labels.keys() == q.labels.keys()
        for lv in q.labels:
            np.testing.assert_array_equal(back.labels[lv], q.labels[lv])
        start = loc.views.w2c[loc.retrieve_labels(back, 1)[0]]
        from_labels, _ = loc.localize_labels(back, scene.cameras[i], [start])
        from_image, _ = loc.localize(i, [start])
        np.testing.assert_allclose(from_labels.w2c, from_image.w2c, atol=1e-9)
        # the retrieved view is at most one ring step farther than the nearest mapping camera
        # (views 5 deg apart; the label histograms of neighbouring views differ by about 1 %
        # in cosine, and which of the near ones wins moves with float rounding in training)
        dist = np.linalg.norm(camera_center(loc.views.w2c) - centers[i], axis=1)
        assert dist[loc.retrieve_labels(back, 1)[0]] <= 2.05 * dist.min(), dist
    with pytest.raises(InputError, match="computed from a"):
        loc.label_levels(q, scene.cameras[0].at_stride(2))


def test_the_private_file_alone_localizes_label_maps(trained, tmp_path):
    """What a privacy server holds: the private file (with its mapping views) and nothing of
    the scene. Label files that carry their query's name and intrinsics localize to the same
    poses as privacy localization of the query images in the full scene."""
    from gsffs.localize.pipeline import initial_poses
    from gsffs.localize.query import load_query_labels, query_labels, save_query_labels

    scene, model, private = trained
    assert private.views is not None and len(private.views) == len(scene.split("mapping"))
    cfg = SHORT
    server = Localizer(private, None, "privacy", cfg, n_threads=1)
    full = Localizer(model, scene, "privacy", cfg, n_threads=1)
    queries = scene.split("query")
    starts = initial_poses(full, queries)
    for i in queries:
        path = tmp_path / f"{i}.labels.safetensors"
        image = scene.load_image(i)
        save_query_labels(
            path, query_labels(_nets(private).encoders, image, scene.cameras[i], "q/a.png")
        )
        q = load_query_labels(path)
        assert q.name == "q/a.png" and q.camera == scene.cameras[i]
        best, info = server.localize_labels(q)
        np.testing.assert_array_equal(best.w2c, full.localize(i, starts[i])[0].w2c)
        assert info["name"] == "query" and info["status"]
    with pytest.raises(InputError, match="has no scene"):
        server.localize(queries[0], starts[queries[0]])
    with pytest.raises(InputError, match="no intrinsics"):
        server.localize_labels(dataclasses.replace(q, camera=None))
    # a private file without the views needs the scene's data folder
    export_private(model, tmp_path / "no_views.safetensors")
    bare = PrivateScene.load(tmp_path / "no_views.safetensors")
    assert bare.views is None
    with pytest.raises(InputError, match="holds no mapping views"):
        Localizer(bare, None, "privacy", cfg)


def test_a_private_scene_of_one_level_holds_and_localizes_with_that_level(trained, tmp_path):
    """export_private(levels=["coarse"]): the file keeps the coarse labels only (the fine ones,
    the more detailed map, are not in it), a client sends the coarse map only, and privacy
    localization refines at that level alone."""
    from gsffs.checkpoint import load_checkpoint
    from gsffs.localize.query import query_labels

    scene, model, _ = trained
    path = tmp_path / "coarse.safetensors"
    export_private(model, path, MapViews.from_scene(scene), levels=["coarse"])
    tensors, meta = load_checkpoint(path)
    assert meta["levels"] == ["coarse"]
    assert [k for k in tensors if k.startswith("labels.")] == ["labels.coarse"]
    coarse = PrivateScene.load(path)
    cfg = SHORT
    server = Localizer(coarse, None, "privacy", cfg, n_threads=1)
    i = scene.split("query")[0]
    q = query_labels(
        _nets(coarse).encoders, scene.load_image(i), scene.cameras[i], "q.png", coarse.levels
    )
    assert set(q.labels) == {"coarse"}
    assert _nets(coarse).levels == ["coarse"]  # what gsffs query-labels and the service send
    best, _ = server.localize_labels(q)
    assert [lv["level"] for lv in best.levels if not lv["level"].startswith("search")] == ["coarse"]
    assert np.isfinite(best.w2c).all() and best.levels[-1]["steps"] > 0
    with pytest.raises(InputError, match="private levels must be among"):
        export_private(model, tmp_path / "x.safetensors", levels=["middle"])


def test_a_scene_s_masks_leave_their_pixels_out_of_every_level(trained, tmp_path):
    """Where the scene provides masks (sky, passers-by), each level's objective counts only
    the pixels the query's mask keeps (the coarse level on its area-averaged grid), and in
    privacy mode the client's label maps mark the others as ignored."""
    import torch
    from PIL import Image

    from gsffs.localize.objectives import feature_objective
    from gsffs.localize.query import IGNORE_LABEL, level_mask, query_labels

    scene, model, private = trained
    mask_paths = []
    for i, cam in enumerate(scene.cameras):
        m = np.ones((cam.height, cam.width), np.uint8) * 255
        m[:, 2 * cam.width // 3 :] = 0  # the right third: "a passer-by"
        mask_paths.append(tmp_path / f"{i}.png")
        Image.fromarray(m).save(mask_paths[-1])
    masked = dataclasses.replace(scene, mask_paths=mask_paths)
    cfg = LOCALIZE_PROFILES["cpu"]
    i = scene.split("query")[0]
    image, w2c = scene.load_image(i), torch.as_tensor(scene.w2c[i], dtype=torch.float32)
    keep = masked.load_mask(i)
    loc = Localizer(model, masked, "feature", cfg, n_threads=1)
    plain = Localizer(model, scene, "feature", cfg, n_threads=1)
    with torch.no_grad():
        enc = model.encoders(torch.from_numpy(image).permute(2, 0, 1)[None])
    for level, unmasked in zip(
        loc.levels(i, image, scene.w2c[i]), plain.levels(i, image, scene.w2c[i]), strict=True
    ):
        cam = scene.cameras[i]
        if level.name == "coarse":
            cam = cam.at_stride(model.encoders.coarse_stride)
        grid = torch.from_numpy(level_mask(keep, (cam.height, cam.width)))
        assert 0 < int(grid.sum()) < grid.numel()
        want = feature_objective(
            model.splats(), model.level_channels(level.name), enc[level.name][0], cam,
            cfg.min_alpha, grid, n_threads=1, mode=model.render_mode,
        )(w2c)  # fmt: skip
        assert torch.allclose(level.objective(w2c), want, atol=1e-6), level.name
        assert abs(float(level.objective(w2c) - unmasked.objective(w2c))) > 1e-6
    priv = Localizer(private, masked, "privacy", cfg, n_threads=1, nets=_nets(private))
    assert [lv.name for lv in priv.levels(i, image, scene.w2c[i])] == private.levels
    q = query_labels(_nets(private).encoders, image, levels=private.levels, mask=keep)
    for m in q.labels.values():
        np.testing.assert_array_equal(m < 0, ~level_mask(keep, m.shape))
        assert (m[m < 0] == IGNORE_LABEL).all()


def test_refinement_renders_in_the_scene_s_own_mode(trained):
    """A scene is refined with the rasterizer mode it was trained with (the private file
    records it), unless the config names another."""
    import torch

    from gsffs.localize.objectives import feature_objective

    scene, model, private = trained
    assert private.render_mode == model.render_mode
    cfg = LOCALIZE_PROFILES["cpu"]
    assert Localizer(model, scene, "feature", cfg).render_mode == model.render_mode
    assert Localizer(private, scene, "privacy", cfg).render_mode == model.render_mode
    other = "gof" if model.render_mode == "ewa" else "ewa"
    loc = Localizer(model, scene, "feature", dataclasses.replace(cfg, render_mode=other))
    i = scene.split("query")[0]
    image, w2c = scene.load_image(i), torch.as_tensor(scene.w2c[i], dtype=torch.float32)
    fine = loc.levels(i, image, scene.w2c[i])[-1]
    with torch.no_grad():
        f2d = model.encoders(torch.from_numpy(image).permute(2, 0, 1)[None])["fine"][0]
    args = (model.splats(), model.level_channels("fine"), f2d, scene.cameras[i])
    assert torch.allclose(fine.objective(w2c), feature_objective(*args, mode=other)(w2c))
    assert not torch.allclose(
        fine.objective(w2c), feature_objective(*args, mode=model.render_mode)(w2c)
    )
    with pytest.raises(InputError, match="render_mode must be one of"):
        Localizer(model, scene, "feature", dataclasses.replace(cfg, render_mode="splat"))
