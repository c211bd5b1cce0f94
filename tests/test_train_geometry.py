"""Geometry-phase training on a tiny synthetic scene: it learns, resumes exactly, stops on NaN."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import make_scene

from gsffs.configs import apply_overrides
from gsffs.data import load_scene
from gsffs.model.scene_file import SceneModel
from gsffs.train.config import TRAIN_PROFILES
from gsffs.train.nvs import evaluate_nvs
from gsffs.train.trainer import Trainer, TrainingError


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("synth"))


def _cfg(iterations: int, **extra):
    overrides = {
        "geometry.iterations": iterations,
        "total_iterations": iterations,
        "geometry.downscale_until": 10,
        "geometry.densify_from": 20,
        "geometry.densify_interval": 20,
        "geometry.densify_interval_late": 20,
        "geometry.densify_late_from": 40,
        "geometry.densify_until": 200,
        "geometry.opacity_reset_interval": 1000,
        "geometry.sh_degree_interval": 40,
        "geometry.render_mode": "ewa",
        "checkpoint_interval": 1000,
        "preview_interval": 0,
        "n_threads": 1,
        **extra,
    }
    return apply_overrides(TRAIN_PROFILES["cpu"], overrides)


def test_training_improves_novel_views_and_writes_outputs(synth_dir, tmp_path):
    scene = load_scene(synth_dir)
    run = tmp_path / "run"
    trainer = Trainer(scene, _cfg(150), run)
    trainer.init_model()
    model0 = load_like(trainer)
    before = evaluate_nvs(model0, scene, scene.split("query"))["mean_psnr"]
    trainer = Trainer(scene, _cfg(150), run)
    result = trainer.train(progress=False)
    assert result["iterations"] == 150
    model = SceneModel.load(run)
    after = evaluate_nvs(model, scene, scene.split("query"))
    assert after["mean_psnr"] > before + 5, (before, after["mean_psnr"])
    assert after["mean_psnr"] > 22
    for rel in ("config.json", "metrics.jsonl", "model/gaussians.ply", "model/scene.safetensors"):
        assert (run / rel).is_file(), rel
    assert not list(run.rglob("*.tmp"))


def load_like(trainer):
    return SceneModel(trainer.model, trainer.filter_3d, {}, trainer.run_dir)


def test_resume_continues_the_same_trajectory(synth_dir, tmp_path):
    scene = load_scene(synth_dir)
    straight = Trainer(scene, _cfg(60), tmp_path / "a")
    straight.train(progress=False)
    first = Trainer(scene, _cfg(60, checkpoint_interval=30), tmp_path / "b")
    first.train(until=30, progress=False)  # stops (and checkpoints) at 30
    resumed = Trainer(scene, _cfg(60), tmp_path / "b")
    resumed.train(resume=True, progress=False)
    assert resumed.iteration == 60
    assert len(resumed.model) == len(straight.model)
    for (name, a), (_, b) in zip(
        straight.model.named_parameters(), resumed.model.named_parameters(), strict=True
    ):
        assert torch.allclose(a, b, atol=1e-6), name


def test_persistent_nan_loss_stops_with_a_clear_message(synth_dir, tmp_path):
    scene = load_scene(synth_dir)
    trainer = Trainer(scene, _cfg(100), tmp_path / "nan")
    trainer.init_model()
    for view in trainer.views(1) + trainer.views(trainer.g.downscale):
        view.image[:] = float("nan")
    with pytest.raises(TrainingError, match="NaN/Inf for 20 consecutive steps"):
        while True:
            trainer.step()
    assert np.isfinite(trainer.model.means.detach().numpy()).all()  # skipped, never applied


def test_the_depth_prior_is_a_joint_loss_term_and_needs_registered_depth(synth_dir, tmp_path):
    """Paper: L = ... + 0.05 L_Depth in the joint phase; the geometry phase is photometric.
    Depth from another sensor (registered=False, 7-Scenes' raw depth) is never compared
    pixel by pixel."""
    import dataclasses

    from PIL import Image

    from gsffs.data.scene import DepthSpec
    from gsffs.render import rasterize

    scene = load_scene(synth_dir)
    paths = []
    for i, cam in enumerate(scene.cameras):
        paths.append(tmp_path / f"{i}_depth.png")
        Image.fromarray(np.full((cam.height, cam.width), 3000, np.uint16)).save(paths[-1])
    for registered in (True, False):
        with_depth = dataclasses.replace(scene, depth=DepthSpec(paths, registered=registered))
        trainer = Trainer(with_depth, _cfg(40), tmp_path / f"run_{registered}")
        trainer.init_model()
        assert trainer.depth_prior == registered
        view = trainer.views(1)[0]
        assert view.depth is not None
        splats = load_like(trainer).splats()
        colors = trainer.model.colors(torch.zeros(3)).detach()
        out = rasterize(*splats, colors, view.w2c, view.camera)
        last_geometry, first_joint = trainer.g.iterations - 1, trainer.g.iterations
        _, geometry_terms, _ = trainer._geometry_losses(out, view, 0, last_geometry)
        _, joint_terms, _ = trainer._geometry_losses(out, view, 0, first_joint)
        assert "depth" not in geometry_terms
        assert ("depth" in joint_terms) == registered
