"""The feature side of a GSFF scene: two triplane levels, the 2D encoders and heads, and the
spectral prototypes (paper sec. 3-4). Training lives in gsffs.train; localization loads this.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from gsffs.model.encoders import FeatureEncoders, PrototypeHead
from gsffs.model.prototypes import Prototypes
from gsffs.model.triplane import SceneBox, TriplaneField


@dataclass
class FeatureConfig:
    """The joint phase (paper defaults; the cpu profile scales what it must)."""

    dim: int = 16
    num_classes: int = 34
    coarse_resolution: int = 256
    fine_resolution: int = 1024
    levels: list[str] = field(default_factory=lambda: ["coarse", "fine"])  # ablations: one only
    backbone: str = "conv"  # "conv" (offline default) or "dinov2"
    dinov2_source: str = "facebook/dinov2-small"  # a local folder or a hub name
    clustering: str = "spectral"  # or "kmeans" (ablation)
    scale_aware: bool = True  # False: "No SE" ablation (one lookup at the center)
    use_ce: bool = True  # False: "No SOpt" ablation
    use_mvr: bool = True  # False: "No MVR" ablation
    tau: float = 0.05
    num_pairs: int = 1024  # sampled pixel pairs per level
    ema: float = 0.9995
    mvr_fraction: float = 0.3  # share of the pairs replaced by cross-view ones
    mvr_max_rotation_deg: float = 5.0
    mvr_max_translation: float = 0.05  # fraction of the median camera-to-scene distance
    mvr_threshold_fine: float = 2.0  # px (paper)
    mvr_threshold_coarse: float = 4.0  # px (paper)
    min_alpha: float = 0.5  # pixels sampled where the render is this opaque
    lr_triplane: float = 7e-3
    lr_encoders: float = 1e-4
    lambda_nce: float = 0.5
    lambda_pro: float = 0.5
    lambda_ce: float = 0.5
    lambda_tv: float = 0.1
    # True: a joint step encodes only the Gaussians its views see and updates only the plane
    # texels it reads (gsffs/train/features.py, gsffs/train/sparse_adam.py); False: every
    # Gaussian, every texel, as before (the reference the tests and benchmarks compare with).
    sparse_step: bool = True


class FeatureField(torch.nn.Module):
    """Everything the joint phase learns beside the Gaussians: triplanes, encoders, prototypes."""

    def __init__(
        self,
        cfg: FeatureConfig,
        triplanes: dict[str, TriplaneField],
        encoders: FeatureEncoders,
        prototypes: dict[str, Prototypes],
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.triplanes = torch.nn.ModuleDict(triplanes)
        self.encoders = encoders
        self.prototypes = prototypes  # not parameters: updated by EMA

    @classmethod
    def create(
        cls, cfg: FeatureConfig, means: torch.Tensor, scales, quats, seed: int
    ) -> FeatureField:
        """New triplanes over the Gaussians' box, new encoders, prototypes by clustering."""
        g = torch.Generator().manual_seed(seed)
        box = SceneBox.from_points(means.detach())
        res = {"coarse": cfg.coarse_resolution, "fine": cfg.fine_resolution}
        triplanes = {lv: TriplaneField(box, res[lv], cfg.dim, generator=g) for lv in cfg.levels}
        enc_opts = {"backbone": cfg.backbone, "dim": cfg.dim, "num_classes": cfg.num_classes}
        if not cfg.use_ce:  # No SOpt: no head to train; queries are assigned to prototypes
            enc_opts["head"] = "prototypes"
        if cfg.backbone == "dinov2":
            enc_opts["dinov2_source"] = cfg.dinov2_source
        # The encoders' layers initialise from torch's global generator: seed it here (and
        # restore it after) so a run's result depends on its seed, not on what ran before.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            encoders = FeatureEncoders(**enc_opts)
        field_ = cls(cfg, triplanes, encoders, {})
        with torch.no_grad():
            for lv in cfg.levels:
                feats = field_.gaussian_features(lv, means, scales, quats)
                field_.prototypes[lv] = Prototypes.from_gaussians(
                    means.detach(), feats, cfg.num_classes, method=cfg.clustering, seed=seed
                )
        field_.sync_prototype_heads()
        return field_

    @torch.no_grad()
    def sync_prototype_heads(self) -> None:
        """Prototype heads (No SOpt) take the current prototypes; learned heads are left as
        they are. Called where the prototypes are read or saved, so that the query side
        assigns 2D features to the prototypes the Gaussians' labels come from."""
        for lv, protos in self.prototypes.items():
            head = getattr(self.encoders, f"{lv}_head")
            if isinstance(head, PrototypeHead):
                head.prototypes.copy_(protos.features)

    def gaussian_features(self, level: str, means, scales, quats) -> torch.Tensor:
        mode = "kernel" if self.cfg.scale_aware else "center"
        return self.triplanes[level](means, (scales, quats), mode=mode)

    # ---- checkpoints ----------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        self.sync_prototype_heads()
        out: dict[str, torch.Tensor] = {}
        for lv, tp in self.triplanes.items():
            out.update(tp.tensors(prefix=f"triplane_{lv}."))
        out.update({f"encoders.{k}": v for k, v in self.encoders.tensors().items()})
        for lv, pr in self.prototypes.items():
            out.update(pr.tensors(prefix=f"prototypes_{lv}."))
        return out

    def meta(self) -> dict:
        from gsffs.configs import to_dict

        return {
            "feature_config": to_dict(self.cfg),
            "encoders": self.encoders.config,
            "triplanes": {lv: tp.meta() for lv, tp in self.triplanes.items()},
        }

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], meta: dict) -> FeatureField:
        from gsffs.configs import from_dict

        cfg = from_dict(FeatureConfig, meta["feature_config"])
        stored = meta.get("triplanes", {})
        triplanes = {
            lv: TriplaneField.from_tensors(
                tensors, prefix=f"triplane_{lv}.", axes=stored.get(lv, {}).get("axes", "principal")
            )
            for lv in cfg.levels
        }
        enc_t = {k[len("encoders.") :]: v for k, v in tensors.items() if k.startswith("encoders.")}
        encoders = FeatureEncoders.from_tensors(meta["encoders"], enc_t)
        prototypes = {
            lv: Prototypes.from_tensors(tensors, prefix=f"prototypes_{lv}.") for lv in cfg.levels
        }
        return cls(cfg, triplanes, encoders, prototypes)
