"""The embedded scene family: generated rooms, the attacker's corpus and the held-out ones.

Corpus rooms are generated only (their images are what the attacker owns); each seed draws
its own layout, furniture, wall materials, colours and light as well as textures
(``RoomConfig.vary``). Held-out rooms are generated and trained as the demo's (the room
sizes of ``gsffs.data.synthetic_room.ROOMS`` with their training profiles ``room-<size>``),
resumed where a previous call left off; seed 0 is the demo's own room.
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


def room_scene(out_dir: str | Path, seed: int, size: str, progress: bool = False) -> Path:
    """Generate (if absent) the room of ``seed`` at ``size`` (a name of ``ROOMS``; varied
    unless seed 0, the demo's room); its scene folder."""
    scene_dir = Path(out_dir) / "scene"
    if not (scene_dir / "transforms.json").is_file():
        cfg = dataclasses.replace(ROOMS[size], seed=seed, vary=seed != 0)
        generate_room(scene_dir, cfg, progress=progress)
    return scene_dir


def train_room(
    out_dir: str | Path,
    seed: int,
    size: str,
    n_threads: int = 0,
    progress: bool = False,
) -> Path:
    """Generate (if absent) and train (or finish training) the room of ``seed`` at ``size``
    (trained with the profile ``room-<size>``); the run dir."""
    out_dir = Path(out_dir)
    scene_dir = room_scene(out_dir, seed, size, progress)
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
) -> tuple[list[Path], list[Path]]:
    """Generate the corpus rooms and train the held-out ones under ``out_dir``;
    (corpus scene folders, held-out run folders)."""
    if family.plan not in ROOMS:
        raise InputError(f"family.plan must be one of {list(ROOMS)}, got {family.plan!r}")
    shared = sorted(set(family.eval_seeds) & set(family.corpus_seeds))
    if shared:
        raise InputError(
            f"family seeds {shared} are both corpus and held-out: the held-out rooms must be "
            "other rooms"
        )
    if not family.corpus_seeds or not family.eval_seeds:
        raise InputError("family.corpus_seeds and family.eval_seeds must not be empty")
    out_dir = Path(out_dir)
    corpus = []
    for seed in family.corpus_seeds:
        if progress:
            print(f"[privacy-audit] corpus room seed {seed}: generating ({family.plan})")
        corpus.append(room_scene(out_dir / f"room_seed{seed}", seed, family.plan))
    runs = []
    for seed in family.eval_seeds:
        if progress:
            print(f"[privacy-audit] held-out room seed {seed}: generating and training")
        runs.append(
            train_room(out_dir / f"room_seed{seed}", seed, family.plan, n_threads, progress)
        )
    return corpus, runs
