"""The embedded scene family: demo rooms with several seeds, each trained with a demo plan.

The room's layout and camera loop are fixed; the seed changes every texture (floor, bricks,
posters, checkers), so an inverter trained on some seeds and scored on another has to
generalise appearance, as the paper's train-on-six-scenes, test-on-chess protocol asks.
Training is the demo's (``gsffs.demo``: its plans, ``scaled_profile`` and the ``Trainer``),
resumed where a previous call left off.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from gsffs.audit.config import FamilyConfig
from gsffs.checkpoint import read_checkpoint_meta
from gsffs.configs import apply_overrides
from gsffs.data import load_scene
from gsffs.data.synthetic_room import RoomConfig, generate_room
from gsffs.demo import FULL, QUICK, DemoPlan
from gsffs.errors import InputError
from gsffs.train.config import scaled_profile
from gsffs.train.trainer import Trainer

# Smaller than the demo's quick plan: a smoke test of the whole audit in about a minute.
TINY = DemoPlan(
    RoomConfig(width=48, height=36, n_views=16),
    60,
    80,
    {
        **QUICK.train,
        "geometry.downscale_until": 20,
        "geometry.densify_from": 20,
        "geometry.densify_interval": 20,
        "geometry.densify_interval_late": 20,
        "geometry.densify_until": 50,
        "geometry.sh_degree_interval": 20,
        "geometry.densify.max_gaussians": 3000,
        "features.coarse_resolution": 16,
        "features.fine_resolution": 32,
        "features.num_classes": 8,
        "features.num_pairs": 128,
        "checkpoint_interval": 1000,
    },
    {},
)
FAMILY_PLANS: dict[str, DemoPlan] = {"tiny": TINY, "quick": QUICK, "full": FULL}


def train_room(
    out_dir: str | Path,
    seed: int,
    plan: DemoPlan,
    n_threads: int = 0,
    progress: bool = False,
) -> Path:
    """Generate (if absent) and train (or finish training) the room of ``seed``; the run dir."""
    out_dir = Path(out_dir)
    scene_dir = out_dir / "scene"
    if not (scene_dir / "transforms.json").is_file():
        generate_room(scene_dir, dataclasses.replace(plan.room, seed=seed), progress=progress)
    cfg = scaled_profile(plan.geometry_iterations, plan.total_iterations)
    cfg = apply_overrides(cfg, {**plan.train, "seed": seed, "n_threads": n_threads})
    run_dir = out_dir / "run"
    model_file = run_dir / "model" / "scene.safetensors"
    if model_file.is_file():
        if int(read_checkpoint_meta(model_file).get("iteration", -1)) >= cfg.total_iterations:
            return run_dir  # trained by an earlier call
    Trainer(load_scene(scene_dir), cfg, run_dir).train(resume=True, progress=progress)
    return run_dir


def build_family(
    out_dir: str | Path, family: FamilyConfig, n_threads: int = 0, progress: bool = False
) -> tuple[list[Path], Path]:
    """Train every room of the family under ``out_dir``; (train runs, eval run)."""
    if family.plan not in FAMILY_PLANS:
        raise InputError(f"family.plan must be one of {sorted(FAMILY_PLANS)}, got {family.plan!r}")
    if family.eval_seed in family.train_seeds:
        raise InputError(
            f"family.eval_seed {family.eval_seed} is also a training seed: the held-out room "
            "must be a different one"
        )
    if not family.train_seeds:
        raise InputError("family.train_seeds is empty")
    plan = FAMILY_PLANS[family.plan]
    out_dir = Path(out_dir)
    runs = {}
    for seed in [*family.train_seeds, family.eval_seed]:
        if progress:
            print(f"[privacy-audit] room seed {seed}: generating and training ({family.plan})")
        runs[seed] = train_room(out_dir / f"room_seed{seed}", seed, plan, n_threads, progress)
    return [runs[s] for s in family.train_seeds], runs[family.eval_seed]
