"""The sparse joint step (features.sparse_step): kernel frames shared by the levels, encoding
only the visible Gaussians, the subset TV term, the catch-up Adam of the planes, and
checkpoints with its state.

What is claimed and checked: visible-only encoding gives bit-identical losses and gradients
to encoding every Gaussian through the same kernels; the kernel-frame path gives the old
per-level path's features and gradients to float32 rounding (bit-identical in center mode);
the planes' optimiser follows dense ``torch.optim.Adam(fused=True)`` to float32 rounding for
gradients that are zero outside its updated texels; a resumed run takes the same next step.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from synthetic import make_scene, small_joint_config

from gsffs.data import load_scene
from gsffs.model.triplane import SampleOrder, SceneBox, TriplaneField, dilate_texels
from gsffs.train.sparse_adam import SparsePlaneAdam
from gsffs.train.trainer import Trainer

GEOMETRY = 30


def _cfg(total: int, **extra):
    return small_joint_config(GEOMETRY, total, 10, 20, **extra)


@pytest.fixture(scope="module")
def scene_and_geometry(tmp_path_factory):
    root = tmp_path_factory.mktemp("sparse")
    scene = load_scene(make_scene(root / "data", n_views=6))
    geo = root / "geometry"
    Trainer(scene, _cfg(GEOMETRY), geo).train(progress=False)
    return scene, geo


def _joint_trainer(scene, geo, run, **extra) -> Trainer:
    """A trainer at the start of the joint phase; a third of the Gaussians moved far off every
    view, so that a step sees only part of the scene (they stay inside the triplane box)."""
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(geo / "checkpoints" / "latest.safetensors", run / "checkpoints")
    tr = Trainer(scene, _cfg(GEOMETRY + 4, **extra), run)
    tr.load_checkpoint()
    with torch.no_grad():
        tr.model.means[::3] += torch.tensor([0.0, 0.0, -40.0])
    tr.update_filter()
    tr.init_features()
    return tr


def _capture_gradients(tr: Trainer) -> dict[str, torch.Tensor]:
    """Record every gradient the next steps hand to the optimisers (the last step wins)."""
    got: dict[str, torch.Tensor] = {}
    dense_step = tr.optimizer.step

    def step(*args, **kwargs):
        for grp in tr.optimizer.param_groups:
            for k, p in enumerate(grp["params"]):
                if p.grad is not None:
                    got[f"{grp['name']}.{k}"] = p.grad.clone()
        if tr.plane_optimizer is not None:
            for name in tr.plane_optimizer.planes:  # the sinks, [3, R, R, D] -> [3, D, R, R]
                got[f"{name}.0"] = torch.from_numpy(tr.plane_optimizer.sink(name).copy()).permute(
                    0, 3, 1, 2
                )
        return dense_step(*args, **kwargs)

    tr.optimizer.step = step
    return got


def test_visible_only_encoding_gives_the_same_loss_and_gradients(scene_and_geometry, tmp_path):
    scene, geo = scene_and_geometry
    # No TV here: its subset form depends on which texels are updated (tested below).
    seen = _joint_trainer(scene, geo, tmp_path / "seen", **{"features.lambda_tv": 0.0})
    every = _joint_trainer(scene, geo, tmp_path / "every", **{"features.lambda_tv": 0.0})
    dense = _joint_trainer(
        scene, geo, tmp_path / "dense", **{"features.lambda_tv": 0.0, "features.sparse_step": False}
    )
    n = len(every.model)
    every.joint.visible_gaussians = lambda *args: torch.ones(n, dtype=torch.bool)
    visible_share = []
    real_visible = seen.joint.visible_gaussians

    def record(*args):
        vis = real_visible(*args)
        visible_share.append(float(vis.float().mean()))
        return vis

    seen.joint.visible_gaussians = record
    grads = [_capture_gradients(t) for t in (seen, every, dense)]
    for _ in range(2):
        terms = [t.step() for t in (seen, every, dense)]
        assert terms[0] == terms[1]  # bit-identical losses
        for k, v in terms[0].items():
            assert v == pytest.approx(terms[2][k], rel=1e-4, abs=1e-6), k
        assert grads[0].keys() == grads[1].keys() == grads[2].keys()
        for k in grads[0]:
            assert torch.equal(grads[0][k], grads[1][k]), k  # bit-identical gradients
            # The dense step rounds differently: an L1 pixel that meets its target exactly in
            # one run and an ulp off in the other flips the sign of its gradient, so the paths
            # are compared by norm, not entry by entry.
            diff = float((grads[0][k] - grads[2][k]).norm())
            assert diff <= 5e-3 * float(grads[2][k].norm()) + 1e-9, (k, diff)
    assert all(0.3 < s < 0.9 for s in visible_share), visible_share
    for lv in ("coarse", "fine"):
        a, b = seen.features.prototypes[lv].features, every.features.prototypes[lv].features
        assert torch.equal(a, b)  # the EMA saw every Gaussian's feature in both
    seen.plane_optimizer.flush()
    every.plane_optimizer.flush()
    for lv in ("coarse", "fine"):
        a, b = seen.features.triplanes[lv].planes, every.features.triplanes[lv].planes
        assert torch.allclose(a, b, rtol=0, atol=1e-6), lv


def _random_gaussians(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) * 2.4 - 1.2  # some outside the box: border texels
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.6 - 2.5)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    return means, scales, quats


@pytest.mark.parametrize("mode", ["kernel", "center"])
def test_shared_kernel_frames_give_the_per_level_features(mode):
    box = SceneBox(torch.tensor([0.1, 0.2, -0.3]), torch.tensor([1.0, 1.5, 0.8]))
    gen = torch.Generator().manual_seed(0)
    coarse = TriplaneField(box, 16, 16, generator=gen)
    fine = TriplaneField(box, 64, 16, generator=gen)
    assert coarse.same_frames_as(fine)
    means, scales, quats = (t.requires_grad_() for t in _random_gaussians(2000, seed=1))
    frames, offsets, weights = coarse.kernel_frames(means, (scales, quats), mode)
    own = fine.kernel_frames(means, (scales, quats), mode)[0]
    assert torch.equal(frames, own)  # one computation serves both levels
    order = SampleOrder.of(frames, [16, 64])
    proj = torch.randn(2000, 16, generator=gen)
    for field in (coarse, fine):
        new = field.sample_frames(frames, offsets, weights, order)
        (new * proj).sum().backward(retain_graph=True)
        got = [new.detach(), field.planes.grad.clone(), means.grad.clone()]
        field.zero_grad()
        means.grad = None
        old = field(means, (scales, quats), mode=mode)  # the per-level uv path
        (old * proj).sum().backward(retain_graph=True)
        ref = [old.detach(), field.planes.grad.clone(), means.grad.clone()]
        field.zero_grad()
        means.grad = None
        if mode == "center":
            assert all(torch.equal(a, b) for a, b in zip(got, ref, strict=True))
            continue
        # Same positions bit for bit; the fast-math sums may round differently, and where a
        # tap lies on a texel edge, rounding picks the side, i.e. one of the two one-sided
        # derivatives (a few Gaussians of thousands).
        assert float((got[0] - ref[0]).abs().max()) <= 2e-6
        for a, b in zip(got[1:], ref[1:], strict=True):
            close = ((a - b).abs() <= 1e-4 * float(b.abs().max())).flatten(1).all(1)
            assert float(close.float().mean()) >= 0.995


def test_touched_texels_hold_every_plane_gradient_and_tv_subset_is_exact_there():
    box = SceneBox(torch.zeros(3), torch.ones(3))
    field = TriplaneField(box, 32, 8, generator=torch.Generator().manual_seed(0))
    means, scales, quats = _random_gaussians(300, seed=2)
    means = means * 0.4  # a part of the planes only
    frames, offsets, weights = field.kernel_frames(means, (scales, quats), "kernel")
    order = SampleOrder.of(frames, [32])
    touched = field.touched_texels(frames, offsets)
    assert 0.05 < touched.mean() < 0.9
    sink = np.zeros((3, 32, 32, 8), dtype=np.float32)
    field.sample_frames(frames, offsets, weights, order, grad_sink=sink).square().sum().backward()
    assert field.planes.grad is None  # it went to the sink
    assert not np.abs(sink)[touched == 0].any()
    # TV on the updated texels (touched + 4-neighbours): the full TV gradient there, nothing
    # elsewhere; on every texel, the full TV term itself.
    updated = dilate_texels(touched)
    texels = np.flatnonzero(updated)
    tv_sink = np.zeros_like(sink)
    field.total_variation_subset(updated, texels, tv_sink).backward()
    field.total_variation().backward()
    full = field.planes.grad.permute(0, 2, 3, 1).numpy()
    tol = 1e-5 * float(np.abs(full).max())  # sums of a few terms: rounding only
    assert np.allclose(tv_sink[updated == 1], full[updated == 1], rtol=0, atol=tol)
    assert not tv_sink[updated == 0].any()
    everything = np.ones_like(updated)
    all_texels = np.flatnonzero(everything)
    value = field.total_variation_subset(everything, all_texels, np.zeros_like(sink))
    assert float(value.detach()) == pytest.approx(float(field.total_variation().detach()), rel=1e-6)


def test_plane_adam_replays_skipped_steps_like_dense_adam():
    gen = torch.Generator().manual_seed(0)
    r, d = 16, 4
    start = (torch.randn(3, d, r, r, generator=gen) * 0.1).contiguous(
        memory_format=torch.channels_last
    )
    dense = torch.nn.Parameter(start.clone())
    sparse = torch.nn.Parameter(start.clone())
    reference = torch.optim.Adam([dense], lr=7e-3, eps=1e-15, fused=True)
    opt = SparsePlaneAdam({"p": sparse}, lr=7e-3)
    n_texels = 3 * r * r
    never = np.zeros(n_texels, dtype=bool)
    never[:50] = True  # never updated: they keep their start values through every step
    for step in range(60):
        # Dense then rare updates, then none: gaps of every length, replays of every length.
        upd = torch.rand(n_texels, generator=gen) < (0.5 if step < 30 else 0.05)
        upd[:50] = False
        if step > 50:
            upd[:] = False
        grad = torch.randn(3, r, r, d, generator=gen) * upd.reshape(3, r, r, 1)
        before = dense.detach().permute(0, 2, 3, 1).reshape(n_texels, d).clone()
        dense.grad = grad.permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
        reference.step()
        texels = np.flatnonzero(upd.numpy())
        read = np.flatnonzero(upd.numpy() | ~never)
        opt.prepare("p", read, texels)
        rows = sparse.detach().permute(0, 2, 3, 1).reshape(n_texels, d)
        # What a step reads is up to date: the dense optimiser's values before this step.
        assert torch.allclose(rows[read], before[read], rtol=0, atol=5e-7), step
        opt.sink("p")[...] += grad.numpy()
        opt.step()
        after = dense.detach().permute(0, 2, 3, 1).reshape(n_texels, d)
        assert torch.allclose(rows[texels], after[texels], rtol=0, atol=5e-7), step
    assert not opt.sink("p").any()  # each step cleared the gradients it used
    opt.flush()
    state = reference.state[dense]
    assert torch.allclose(sparse, dense, rtol=0, atol=5e-7)
    m_scale = float(state["exp_avg"].abs().max())
    assert torch.allclose(opt.exp_avg["p"], state["exp_avg"], rtol=1e-4, atol=1e-6 * m_scale)
    assert torch.allclose(opt.exp_avg_sq["p"], state["exp_avg_sq"], rtol=1e-4, atol=0)
    assert opt.steps["p"] == int(state["step"]) == 60
    never_rows = sparse.detach().permute(0, 2, 3, 1).reshape(n_texels, d)[:50]
    assert torch.equal(never_rows, start.permute(0, 2, 3, 1).reshape(n_texels, d)[:50])


def test_resume_with_the_plane_optimiser_takes_the_same_next_step(scene_and_geometry, tmp_path):
    scene, geo = scene_and_geometry
    straight = _joint_trainer(scene, geo, tmp_path / "a")
    for _ in range(2):
        straight.step()
    straight.save_checkpoint()  # flushes the planes' pending steps into the state
    resumed = Trainer(scene, _cfg(GEOMETRY + 4), tmp_path / "a")
    resumed.load_checkpoint()
    assert resumed.plane_optimizer is not None
    for name in straight.plane_optimizer.planes:
        a, b = straight.plane_optimizer.state(name), resumed.plane_optimizer.state(name)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and a[2] == b[2] == 2
    terms = [t.step() for t in (straight, resumed)]
    assert terms[0]["loss"] == pytest.approx(terms[1]["loss"], rel=1e-5)
    for t in (straight, resumed):
        t.plane_optimizer.flush()
    for lv in ("coarse", "fine"):
        a = straight.features.triplanes[lv].planes
        b = resumed.features.triplanes[lv].planes
        assert torch.allclose(a, b, rtol=0, atol=1e-5), lv
    assert torch.allclose(straight.model.means, resumed.model.means, rtol=0, atol=1e-6)
    # A dense-optimiser run reads the same checkpoint (the state's keys are the same).
    dense = Trainer(scene, _cfg(GEOMETRY + 4, **{"features.sparse_step": False}), tmp_path / "a")
    dense.load_checkpoint()
    planes = dense.features.triplanes["fine"].planes
    assert int(dense.optimizer.state[planes]["step"]) == 2
