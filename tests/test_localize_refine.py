"""Pose refinement through the rasterizer on a small trained scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import SHORT_GEOMETRY, make_scene, perturb_pose

from gsffs.configs import apply_overrides
from gsffs.data import load_scene
from gsffs.geometry import camera_center, rotation_error_deg, translation_error
from gsffs.localize.objectives import photometric_objective
from gsffs.localize.refine import FLAT_RISE, Level, refine_pose, scene_bounds
from gsffs.model.scene_file import SceneModel
from gsffs.train.config import TRAIN_PROFILES
from gsffs.train.trainer import Trainer


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("refine")
    data = make_scene(root / "data", n_views=12)
    cfg = apply_overrides(
        TRAIN_PROFILES["cpu"],
        {
            **SHORT_GEOMETRY,
            "geometry.iterations": 200,
            "total_iterations": 200,
        },
    )
    scene = load_scene(data)
    Trainer(scene, cfg, root / "run").train(progress=False)
    return scene, SceneModel.load(root / "run")


# (optimizer, steps, lr): Adam as in the paper; L-BFGS (the cpu profile's) in fewer iterations
OPTIMIZERS = [("adam", 150, 0.5), ("lbfgs", 40, 1.0)]


@pytest.mark.parametrize("optimizer, steps, lr", OPTIMIZERS)
def test_photometric_refinement_reduces_pose_error(trained, optimizer, steps, lr):
    scene, model = trained
    dist = scene.scale_facts()["median_camera_distance"]
    bounds = scene_bounds(scene.centers[scene.split("mapping")])
    for k, i in enumerate(scene.split("query")):
        gt = scene.w2c[i]
        init = perturb_pose(gt, deg=3.0, shift=0.05 * dist, seed=k)
        image = torch.from_numpy(scene.load_image(i))
        center = torch.as_tensor(-init[:3, :3].T @ init[:3, 3], dtype=torch.float32)
        obj = photometric_objective(model.splats(), model.colors(center), image, scene.cameras[i])
        res = refine_pose(init, [Level("rgb", obj, steps, lr)], dist, bounds, optimizer=optimizer)
        r0, r1 = rotation_error_deg(init, gt), rotation_error_deg(res.w2c, gt)
        t0, t1 = translation_error(init, gt), translation_error(res.w2c, gt)
        assert r1 < r0 / 3 and t1 < t0 / 3, (k, r0, r1, t0, t1, res.status)
        assert res.final_loss < res.initial_loss
        assert res.levels[0]["ms_per_step"] > 0


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_non_finite_loss_is_reported_and_the_start_kept(trained, optimizer):
    scene, _ = trained
    i = scene.split("query")[0]

    def broken(w2c: torch.Tensor) -> torch.Tensor:
        return w2c.sum() * float("nan")

    res = refine_pose(scene.w2c[i], [Level("x", broken, 10, 0.1)], 1.0, optimizer=optimizer)
    assert res.status.startswith("diverged")
    assert np.allclose(res.w2c, scene.w2c[i], atol=1e-6)


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_leaving_the_scene_stops_the_level(trained, optimizer):
    scene, _ = trained
    i = scene.split("query")[0]

    def push_away(w2c: torch.Tensor) -> torch.Tensor:
        return -w2c[:3, 3].norm()  # rewards moving the camera away without bound

    tiny = (scene.centers.min(0) - 0.01, scene.centers.max(0) + 0.01)
    res = refine_pose(
        scene.w2c[i], [Level("x", push_away, 500, 5.0)], 1.0, tiny, optimizer=optimizer
    )
    assert res.status == "diverged: camera left the scene bounds"
    assert res.levels[0]["steps"] < 500
    # The pose returned is the best one seen inside the bounds.
    center = -res.w2c[:3, :3].T @ res.w2c[:3, 3]
    assert np.all(center >= tiny[0]) and np.all(center <= tiny[1])


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_a_start_outside_the_bounds_is_still_refined(trained, optimizer):
    """The bounds stop a run that wanders off, not one that starts outside them."""
    scene, model = trained
    dist = scene.scale_facts()["median_camera_distance"]
    i = scene.split("query")[0]
    gt = scene.w2c[i]
    init = perturb_pose(gt, deg=3.0, shift=0.05 * dist, seed=0)
    center = camera_center(init)
    beside = (center + 0.1 * dist, center + 0.2 * dist)  # a box that misses the start
    image = torch.from_numpy(scene.load_image(i))
    colors = model.colors(torch.as_tensor(center).float())
    obj = photometric_objective(model.splats(), colors, image, scene.cameras[i])
    steps, lr = {"adam": (150, 0.5), "lbfgs": (40, 1.0)}[optimizer]
    res = refine_pose(init, [Level("rgb", obj, steps, lr)], dist, beside, optimizer=optimizer)
    assert res.levels[0]["steps"] > 5, res.levels
    assert translation_error(res.w2c, gt) < translation_error(init, gt) / 3, res.status


def test_unknown_optimizer_is_refused():
    with pytest.raises(ValueError, match="optimizer must be one of"):
        refine_pose(np.eye(4), [], 1.0, optimizer="sgd")


# ---- is the estimate a minimum? (refine.probe_minimum) -------------------------------------

TARGET = perturb_pose(np.eye(4), deg=10.0, shift=0.3, seed=3)


def bowl(translation_weight: float = 100.0):
    """1 + a quadratic in the pose's distance to TARGET (weights make 1-unit probes rise by
    a few per cent); ``translation_weight`` 0: the translation is not determined."""
    target = torch.as_tensor(TARGET, dtype=torch.float32)

    def objective(w2c: torch.Tensor) -> torch.Tensor:
        rotation = ((w2c[:3, :3] - target[:3, :3]) ** 2).sum()
        translation = ((w2c[:3, 3] - target[:3, 3]) ** 2).sum()
        return 1.0 + 100.0 * rotation + translation_weight * translation

    return objective


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_a_refinement_that_reaches_the_minimum_is_ok(optimizer):
    init = perturb_pose(TARGET, deg=3.0, shift=0.05, seed=1)
    steps, lr = {"adam": (300, 0.5), "lbfgs": (40, 1.0)}[optimizer]
    res = refine_pose(init, [Level("x", bowl(), steps, lr)], 1.0, optimizer=optimizer)
    assert res.status == "ok", (res.status, res.probe)
    assert res.probe is not None and res.probe.minimum and res.probe.sharpness > FLAT_RISE
    assert res.probe.evaluations == 13 and len(res.probe.rises) == 6
    assert rotation_error_deg(res.w2c, TARGET) < 0.1


def test_an_objective_that_does_not_determine_the_pose_is_not_converged():
    """Rotation only: any translation is as good, the estimate is not a determined pose."""
    init = perturb_pose(TARGET, deg=3.0, shift=0.05, seed=1)
    res = refine_pose(
        init, [Level("x", bowl(translation_weight=0.0), 40, 1.0)], 1.0, optimizer="lbfgs"
    )
    assert rotation_error_deg(res.w2c, TARGET) < 0.1  # what is determined converged
    assert res.status == "not_converged: flat", res.probe
    # the three translation axes are the flat ones, the rotation axes rise
    assert max(res.probe.rises[:3]) < FLAT_RISE < min(res.probe.rises[3:])


def test_a_pose_on_a_slope_is_not_a_minimum():
    """A level stopped early (here: after one step) leaves the pose on the slope."""
    init = perturb_pose(TARGET, deg=10.0, shift=0.3, seed=2)
    res = refine_pose(init, [Level("x", bowl(), 1, 0.01)], 1.0, optimizer="adam")
    assert res.status == "not_converged: not a minimum", res.probe
    assert not res.probe.minimum


def test_the_probe_can_be_turned_off_and_keeps_the_levels_status():
    init = perturb_pose(TARGET, deg=10.0, shift=0.3, seed=2)
    res = refine_pose(init, [Level("x", bowl(), 1, 0.01)], 1.0, optimizer="adam", probe=False)
    assert res.status == "ok" and res.probe is None


def test_confidence_is_the_last_levels_agreement_at_the_estimate():
    seen = []

    def agreement(w2c: torch.Tensor) -> float:
        seen.append(w2c.clone())
        return 0.75

    init = perturb_pose(TARGET, deg=3.0, shift=0.05, seed=1)
    levels = [Level("a", bowl(), 20, 1.0), Level("b", bowl(), 20, 1.0, agreement=agreement)]
    res = refine_pose(init, levels, 1.0, optimizer="lbfgs")
    assert res.confidence == 0.75 and len(seen) == 1
    assert np.allclose(seen[0].numpy(), res.w2c, atol=1e-6)


def _steep_bowl():
    """A bowl that is not quadratic, so that L-BFGS needs more than a few iterations."""
    quadratic = bowl()

    def objective(w2c: torch.Tensor) -> torch.Tensor:
        return torch.sqrt(quadratic(w2c) - 0.99)

    return objective


def test_lbfgs_stops_a_level_once_its_steps_are_below_the_tolerance():
    """The convergence test ends the level early, as "ok", at the same minimum."""
    init = perturb_pose(TARGET, deg=10.0, shift=0.05, seed=1)
    objective = _steep_bowl()
    full = refine_pose(init, [Level("x", objective, 60, 1.0)], 1.0, optimizer="lbfgs")
    level = Level("x", objective, 60, 1.0, step_tolerance=0.1)
    early = refine_pose(init, [level], 1.0, optimizer="lbfgs")
    assert full.status == early.status == "ok", (full.status, early.status)
    assert early.levels[0]["steps"] < full.levels[0]["steps"]
    assert rotation_error_deg(early.w2c, TARGET) < 0.05
    assert rotation_error_deg(full.w2c, TARGET) < 0.05


def test_the_probe_overrules_a_convergence_test_that_fired_off_the_minimum():
    """A tolerance far too loose stops the level on the slope; the probe sees it and the
    level goes on without the test, to the minimum."""
    init = perturb_pose(TARGET, deg=10.0, shift=0.05, seed=1)
    level = Level("x", _steep_bowl(), 60, 1.0, step_tolerance=100.0)
    unprobed = refine_pose(init, [level], 1.0, optimizer="lbfgs", probe=False)
    assert rotation_error_deg(unprobed.w2c, TARGET) > 0.3  # stopped early, off the minimum
    res = refine_pose(init, [level], 1.0, optimizer="lbfgs")
    assert res.levels[0].get("resumed") and res.levels[0]["steps"] <= 60
    assert res.status == "ok", (res.status, res.probe)
    assert rotation_error_deg(res.w2c, TARGET) < 0.05


def test_flatness_is_the_curvature_not_the_lower_probe():
    """An estimate a hair to one side of a sharp minimum (one probe level with it within
    float noise, the other far above) is a determined minimum; flat means both probes
    barely rise."""
    from gsffs.localize.refine import MIN_TOLERANCE, Probe, probe_minimum

    sharp = [0.05] * 5
    beside = Probe(1.0, sharp + [-0.5 * MIN_TOLERANCE], 13, sharp + [0.02])
    assert beside.minimum and beside.status() == "ok"
    flat = Probe(1.0, sharp + [0.1 * FLAT_RISE], 13, sharp + [0.2 * FLAT_RISE])
    assert flat.status() == "not_converged: flat"
    # probe_minimum's curvature: the mean rise of both probes, at least the lower one's
    target = torch.as_tensor(TARGET, dtype=torch.float32)
    probe = probe_minimum(bowl(), target, torch.ones(6) * 0.01)
    assert all(c >= r - 1e-9 for c, r in zip(probe.curvatures, probe.rises, strict=True))
    assert probe.sharpness == min(probe.curvatures) > FLAT_RISE
