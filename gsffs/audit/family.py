"""The embedded scene family: generated rooms with several seeds, trained as the demo's.

The room's layout and camera loop are fixed; the seed changes every texture (floor, bricks,
posters, checkers), so an inverter trained on some seeds and scored on another has to
generalise appearance, as the paper's train-on-six-scenes, test-on-chess protocol asks.
Training is the demo's (the room sizes of ``gsffs.data.synthetic_room.ROOMS`` with their
training profiles ``room-<size>``), resumed where a previous call left off.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from gsffs.audit.config import FamilyConfig
from gsffs.checkpoint import read_checkpoint_meta
from gsffs.configs import apply_overrides
from gsffs.data import load_scene
from gsffs.data.synthetic_room import ROOMS, generate_room
from gsffs.errors import InputError
from gsffs.train.config import TRAIN_PROFILES
from gsffs.train.trainer import Trainer


def train_room(
    out_dir: str | Path,
    seed: int,
    size: str,
    n_threads: int = 0,
    progress: bool = False,
) -> Path:
    """Generate (if absent) and train (or finish training) the room of ``seed`` at ``size``
    (a name of ``ROOMS``, trained with the profile ``room-<size>``); the run dir."""
    out_dir = Path(out_dir)
    scene_dir = out_dir / "scene"
    if not (scene_dir / "transforms.json").is_file():
        generate_room(scene_dir, dataclasses.replace(ROOMS[size], seed=seed), progress=progress)
    cfg = apply_overrides(TRAIN_PROFILES[f"room-{size}"], {"seed": seed, "n_threads": n_threads})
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
    if family.plan not in ROOMS:
        raise InputError(f"family.plan must be one of {list(ROOMS)}, got {family.plan!r}")
    if family.eval_seed in family.train_seeds:
        raise InputError(
            f"family.eval_seed {family.eval_seed} is also a training seed: the held-out room "
            "must be a different one"
        )
    if not family.train_seeds:
        raise InputError("family.train_seeds is empty")
    out_dir = Path(out_dir)
    runs = {}
    for seed in [*family.train_seeds, family.eval_seed]:
        if progress:
            print(f"[privacy-audit] room seed {seed}: generating and training ({family.plan})")
        room_dir = out_dir / f"room_seed{seed}"
        runs[seed] = train_room(room_dir, seed, family.plan, n_threads, progress)
    return [runs[s] for s in family.train_seeds], runs[family.eval_seed]
