"""The privacy audit's configuration: one typed config, its named profiles (``AUDIT_PROFILES``).

``default``: sized so that the four inverters (RGB, features, labels, 2D segmentation) train
in about 25 minutes on the 2-core CPU for scenes at the CPU working resolution (measured:
0.29 s per iteration of a width-24, depth-3 U-Net on 8 crops of 64 px with one thread), and
the scene family of the no-argument mode uses the demo's quick plan.
``tiny``: a seconds-long smoke test (the test suite's).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gsffs.configs import Profiles

# What the attack inverts: RGB renders (the reference), feature renders, label renders, and
# the client's 2D segmentation (what a privacy-mode query sends).
INPUT_KINDS = ("rgb", "features", "labels", "segmentation")


@dataclass
class FamilyConfig:
    """The embedded scene family of ``gsffs privacy-audit`` without scene arguments: rooms
    generated with several seeds (same layout, different textures), each trained with a plan
    of the demo; the inverters train on ``train_seeds`` and are scored on ``eval_seed``."""

    plan: str = "quick"  # room size: "tiny", "quick" (gsffs demo --quick) or "full" (gsffs demo)
    train_seeds: list[int] = field(default_factory=lambda: [1, 2, 3])
    eval_seed: int = 0


@dataclass
class AuditConfig:
    profile: str = "default"
    inverter_width: int = 24  # channels at full resolution (doubling per level)
    inverter_depth: int = 3  # down/up-sampling levels of the U-Net
    iterations: int = 1200  # per inverter (one per input kind)
    batch_size: int = 8
    crop_size: int = 64  # px, square random crops (capped at the smallest image side)
    lr: float = 1e-3
    lambda_ssim: float = 0.2  # loss: (1 - l) L1 + l (1 - SSIM)
    flip: bool = True  # random horizontal flips of (map, image) crops
    seed: int = 0
    n_threads: int = 0  # torch and numba threads; 0 = leave as they are
    kinds: list[str] = field(default_factory=lambda: list(INPUT_KINDS))
    # Evenly subsample each scene's views (0 = all): bounds the maps held in memory (a
    # 240x135 view is about 11 MB of maps); the inverter sees iterations x batch crops anyway.
    max_views_per_scene: int = 100
    split_gap: float = 0.1  # single-scene split: drop views this close to the cut (of range)
    num_examples: int = 4  # triptych PNGs of held-out views
    log_interval: int = 20
    family: FamilyConfig = field(default_factory=FamilyConfig)


AUDIT_PROFILES: Profiles[AuditConfig] = Profiles("privacy-audit profile")
AUDIT_PROFILES.register("default", "four inverters in about 25 minutes on a 2-core CPU")(
    AuditConfig
)


@AUDIT_PROFILES.register("tiny", "a seconds-long smoke test (the test suite's)")
def _tiny() -> AuditConfig:
    return AuditConfig(
        profile="tiny",
        inverter_width=8,
        inverter_depth=2,
        iterations=30,
        batch_size=2,
        crop_size=32,
        log_interval=5,
        max_views_per_scene=8,
        num_examples=2,
        family=FamilyConfig(plan="tiny", train_seeds=[1], eval_seed=0),
    )
