"""The privacy audit's configuration: one typed config, its named profiles (``AUDIT_PROFILES``).

``default``: the full audit within an hour on the 2-core CPU: the attacker's corpus of eight
generated rooms of varied layout, furniture, materials and light (images only), two held-out
rooms trained with the demo's plan, and the inverters (one for RGB, three per held-out
scene); see ``benchmarks/results/privacy_audit_rooms`` for the measured times.
``tiny``: a seconds-long smoke test (the test suite's).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gsffs.configs import Profiles

# What the attack inverts: RGB renders (the reference), feature renders, label renders, and
# the client's 2D segmentation (what a privacy-mode query sends); by default. On request also
# the label renders' segment boundaries alone, which tell how much of what labels leak is the
# partition of the image rather than which label each segment has.
DEFAULT_KINDS = ("rgb", "features", "labels", "segmentation")
INPUT_KINDS = (*DEFAULT_KINDS, "label_edges")
# The attack counts only if it works (dB above the constant image, held-out scenes).
GATE_DB = {"rgb": 6.0, "features": 3.0}


@dataclass
class FamilyConfig:
    """The embedded scene family of ``gsffs privacy-audit`` without scene arguments.

    The attacker's corpus: the images of rooms generated with ``corpus_seeds``, each of
    varied layout, furniture, materials and light (``RoomConfig.vary``); nothing of them is
    trained. The held-out rooms (``eval_seeds``; seed 0 is the demo's room, others are
    varied too) are generated and trained with the demo's plan and attacked.
    """

    plan: str = "full"  # room size: "tiny", "quick" (gsffs demo --quick) or "full" (gsffs demo)
    corpus_seeds: list[int] = field(default_factory=lambda: list(range(1, 9)))
    eval_seeds: list[int] = field(default_factory=lambda: [0, 9])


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
    kinds: list[str] = field(default_factory=lambda: list(DEFAULT_KINDS))
    # Corpus scenes load at native size / this; 0 = auto: at the held-out scenes' image width
    # (protocol.corpus_downscale), the scale the inverters are scored at.
    corpus_downscale: float = 0.0
    # Evenly subsample each scene's views (0 = all): bounds the maps held in memory (a
    # 240x135 view is about 11 MB of maps); the inverter sees iterations x batch crops anyway.
    max_views_per_scene: int = 100
    split_gap: float = 0.1  # single-scene split: drop views this close to the cut (of range)
    num_examples: int = 4  # triptych PNGs of held-out views
    # The label levels the audited private scenes keep (export_private's levels; empty: all
    # of the model's): label renders and the client's segmentation carry these levels only.
    private_levels: list[str] = field(default_factory=list)
    # Whose query-side nets map the attacker's images: "target", the held-out scene's own
    # (every client holds them; the private map does not); "other", the next held-out
    # scene's (needs two or more): an attacker who holds the map but not its nets, with a
    # trained scene of its own, as in the paper's protocol ("target" scores that case for
    # the labels as well: the labels_without_nets row).
    attacker_nets: str = "target"
    log_interval: int = 20
    family: FamilyConfig = field(default_factory=FamilyConfig)


AUDIT_PROFILES: Profiles[AuditConfig] = Profiles("privacy-audit profile")
AUDIT_PROFILES.register("default", "eight corpus rooms, two held-out rooms, within an hour")(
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
        family=FamilyConfig(plan="tiny", corpus_seeds=[1, 2], eval_seeds=[0]),
    )
