"""Training configuration: one typed config, two named profiles.

``paper``: the paper's numbers (docs/method.md §2): 50k iterations, photometric only until 15k,
densification until 15k (every 600 until 7.5k, 400 after), images downscaled x4 until 7.5k,
GoF regularisers from 15k to the end; learning rates as GoF.
``cpu``: the geometry schedule in proportion (one fifth), sized so that fox's geometry phase
at 1/8 resolution trains in under 20 minutes on a 2-core CPU, and a shorter joint phase with
smaller triplanes so that it fits 40 minutes (see ``profile``).

Iteration counts are absolute; ``profile(name)`` builds them from one scale factor so the
proportions stay the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gsffs.model.densify import DensifyConfig
from gsffs.model.feature_field import FeatureConfig


@dataclass
class GeometryConfig:
    """The photometric (GoF) phase and what continues through the joint phase."""

    iterations: int = 15_000  # end of the geometry phase (= start of the joint phase)
    sh_degree: int = 3
    sh_degree_interval: int = 1000  # raise the active SH degree every this many iterations
    densify_from: int = 500
    densify_until: int = 15_000
    densify_interval: int = 600
    densify_interval_late: int = 400
    densify_late_from: int = 7_500
    opacity_reset_interval: int = 3_000
    downscale: int = 4  # train on images downscaled by this factor ...
    downscale_until: int = 7_500  # ... until this iteration
    regularize_from: int = 15_000  # GoF depth-distortion and depth-normal losses from here
    render_mode: str = "gof"  # "gof" (ray-Gaussian) or "ewa" (plain 3DGS)
    lambda_dssim: float = 0.2
    lambda_distortion: float = 100.0
    lambda_normal: float = 0.05
    lambda_depth: float = 0.05  # depth prior where the scene has depth
    appearance_embedding: bool = False  # per-image affine colour (illumination change)
    # Learning rates (GoF = 3DGS); means' rate is multiplied by the scene extent.
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity: float = 5e-2
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20
    lr_appearance: float = 1e-3
    densify: DensifyConfig = field(default_factory=DensifyConfig)


@dataclass
class TrainConfig:
    profile: str = "paper"
    total_iterations: int = 50_000
    image_downscale: float = 1.0  # working resolution: native size / this
    seed: int = 0
    checkpoint_interval: int = 1_000
    preview_interval: int = 1_000
    log_interval: int = 10
    n_threads: int = 0  # 0 = all cores
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)


def _scaled(cfg: TrainConfig, factor: float) -> TrainConfig:
    """Every iteration count of ``cfg`` multiplied by ``factor`` (at least 1)."""

    def s(v: int) -> int:
        return max(1, int(round(v * factor)))

    g = cfg.geometry
    g.iterations, g.densify_from, g.densify_until = (
        s(g.iterations),
        s(g.densify_from),
        s(g.densify_until),
    )
    g.densify_interval, g.densify_interval_late = s(g.densify_interval), s(g.densify_interval_late)
    g.densify_late_from, g.opacity_reset_interval = (
        s(g.densify_late_from),
        s(g.opacity_reset_interval),
    )
    g.downscale_until, g.regularize_from = s(g.downscale_until), s(g.regularize_from)
    g.sh_degree_interval = s(g.sh_degree_interval)
    cfg.total_iterations = s(cfg.total_iterations)
    cfg.checkpoint_interval, cfg.preview_interval = (
        s(cfg.checkpoint_interval),
        s(cfg.preview_interval),
    )
    return cfg


PROFILES = ("paper", "cpu")


def scaled_profile(geometry_iterations: int, total_iterations: int) -> TrainConfig:
    """The paper's schedule in proportion for a geometry phase of ``geometry_iterations``
    (densification, downscaling, opacity resets, SH steps, GoF regularisers all scale with it)
    and a run of ``total_iterations``; what the cpu profile does for one size."""
    cfg = _scaled(
        TrainConfig(profile="cpu"), geometry_iterations / TrainConfig().geometry.iterations
    )
    cfg.geometry.iterations = geometry_iterations
    cfg.geometry.regularize_from = int(geometry_iterations * 2 / 3)
    cfg.total_iterations = total_iterations
    cfg.geometry.densify.max_gaussians = 150_000
    cfg.features.lr_encoders = 3e-3  # see profile("cpu")
    return cfg


def profile(name: str) -> TrainConfig:
    """The named profile's config (see the module docstring)."""
    if name == "paper":
        return TrainConfig()
    if name == "cpu":
        # The geometry phase is one fifth of the paper's. The GoF regularisers start two thirds
        # into it instead of at its end, so that a geometry-only run is GoF-regularised too
        # (the paper switches them on together with the feature losses, at 15k of 50k).
        # The joint phase is 1k iterations, not 7k in proportion: a joint step costs ~10
        # geometry steps on a CPU (~2 s on fox at 135x240 with 70k Gaussians, 2 threads: two
        # triplane encodings of every Gaussian with backward, four renders, two encoder passes)
        # and the phase must fit 40 minutes. The triplanes are 128 / 512 instead of 256 / 1024:
        # at 1/8 resolution a 1024^2 plane is finer than any Gaussian's footprint, and Adam and
        # the TV term over 53M plane cells alone cost ~0.8 s per step here (13M cells: ~0.2 s).
        # The encoders' learning rate is 3e-3, not the paper's 1e-4: the paper fine-tunes on
        # top of DINOv2 over 35k joint iterations; here the offline conv backbone (and, with
        # either backbone, the projection, ConvNeXt and segmentation heads) learn from scratch
        # in 1k. On fox after 250 joint iterations the coarse / fine label agreement on the
        # query views was 13 % / 18 % at 1e-4, 42 % / 42 % at 1e-3 and 47 % / 42 % at 3e-3
        # (cosine .64 / .68 -> .79 / .79), with a lower, steady loss at 3e-3
        # (benchmarks/results/features_lr_sweep.json); after the full 1000: 70.9 % / 57.0 %
        # (features.md; 31.8 % / 40.7 % at 1e-4).
        cfg = scaled_profile(3_000, 4_000)
        cfg.features.coarse_resolution, cfg.features.fine_resolution = 128, 512
        return cfg
    from gsffs.errors import InputError

    raise InputError(f"unknown profile {name!r}; choose one of {PROFILES}")
