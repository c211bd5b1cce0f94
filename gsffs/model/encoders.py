"""2D feature encoders and segmentation heads (paper appendix B.1).

* coarse encoder: backbone + 1x1 projection convs + ConvNeXt block -> D features at the
  backbone's stride, L2-normalised per pixel;
* fine encoder: shallow 3x3 convs + ConvNeXt block -> D features at full resolution;
* one segmentation head per level: K logits per pixel.

Backbones: ``ConvBackbone`` (the offline default, trained from scratch, stride 8) and
``Dinov2Backbone`` (DINOv2 ViT-S/14 through ``transformers``, stride 14, loaded from a local
directory or the hub; frozen by default).

Pixel alignment: every backbone pads the image (bottom/right, replicate) to a multiple of its
stride, and feature cell i then covers pixels [s*i, s*(i+1)) exactly, center s*(i+0.5) in the
COLMAP pixel convention. That is the align_corners=False convention of ``F.interpolate`` and
``F.grid_sample``, so ``upsample_features`` / ``sample_features`` below map coarse features to
image pixels with no half-cell shift.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from gsffs.errors import InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

NO_DINOV2_WEIGHTS = (
    "no DINOv2 weights: pass a local directory with config.json and model.safetensors, "
    "or use backbone='conv'"
)


def _groups(channels: int, preferred: int = 8) -> int:
    """Largest group count <= preferred that divides channels (GroupNorm needs a divisor)."""
    for g in range(min(preferred, channels), 0, -1):
        if channels % g == 0:
            return g
    return 1


def pad_to_multiple(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """Pad [B, C, H, W] bottom/right (replicate) so H and W are multiples of ``multiple``."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return x
    # Replicate, not zeros: a constant border would be a fake edge the encoder learns from.
    return F.pad(x, (0, pw, 0, ph), mode="replicate")


def upsample_features(
    features: torch.Tensor, stride: int, size: tuple[int, int], normalize: bool = True
) -> torch.Tensor:
    """Bilinearly upsample [B, C, h, w] features at ``stride`` to image size (H, W).

    Assumes the padding convention of this module (cell i covers pixels [s i, s (i+1))), so the
    map is upsampled to (h s, w s) and cropped, not stretched to (H, W). Bilinear blending
    shortens unit vectors; ``normalize`` re-normalises them.
    """
    h, w = features.shape[-2:]
    height, width = size
    if h * stride < height or w * stride < width:
        raise InputError(
            f"features {h}x{w} at stride {stride} do not cover an image of {height}x{width}"
        )
    up = F.interpolate(features, size=(h * stride, w * stride), mode="bilinear")
    up = up[..., :height, :width]
    return F.normalize(up, dim=1) if normalize else up


def sample_features(
    features: torch.Tensor, stride: int, pixels: torch.Tensor, normalize: bool = True
) -> torch.Tensor:
    """Bilinear lookup of [C, h, w] (or [1, C, h, w]) features at [M, 2] pixel positions (x, y)
    in the COLMAP convention (top-left pixel center (0.5, 0.5)) -> [M, C].

    Same values as ``upsample_features`` at pixel centers, without building the full map.
    """
    if features.dim() == 3:
        features = features[None]
    h, w = features.shape[-2:]
    # Pixel x lies at feature index x / s - 0.5, which grid_sample (align_corners=False)
    # reads from the normalised coordinate 2 x / (s w) - 1.
    gx = 2 * pixels[:, 0] / (stride * w) - 1
    gy = 2 * pixels[:, 1] / (stride * h) - 1
    grid = torch.stack([gx, gy], -1).to(features.dtype)[None, None]
    out = F.grid_sample(features, grid, mode="bilinear", padding_mode="border", align_corners=False)
    out = out[0, :, 0].T
    return F.normalize(out, dim=1) if normalize else out


class ConvNeXtBlock(nn.Module):
    """ConvNeXt block (Liu et al. 2022): depthwise 7x7, channels-last LayerNorm, 4x MLP with
    GELU, layer scale, residual."""

    def __init__(self, dim: int, layer_scale_init: float = 1e-6, expansion: int = 4):
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, kernel_size=7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.pwconv1 = nn.Linear(dim, expansion * dim)
        self.act = nn.GELU()
        self.pwconv2 = nn.Linear(expansion * dim, dim)
        self.gamma = nn.Parameter(torch.full((dim,), float(layer_scale_init)))
        self.chunk_rows = 4096  # pixels per MLP chunk

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        # Channels-last [B*H*W, C] rows for LayerNorm / Linear.
        y = self.dwconv(x).permute(0, 2, 3, 1).reshape(-1, c)
        if y.shape[0] > 2 * self.chunk_rows:
            # Full-resolution maps: the 4x hidden layer of all pixels at once is many MB per
            # op, which thrashes the cache and the allocator (measured 2x slower on CPU).
            y = torch.cat([self._mlp(part) for part in y.split(self.chunk_rows)])
        else:
            y = self._mlp(y)
        return x + (y * self.gamma).view(b, h, w, c).permute(0, 3, 1, 2)

    def _mlp(self, y: torch.Tensor) -> torch.Tensor:
        return self.pwconv2(self.act(self.pwconv1(self.norm(y))))


class _ChannelsFirstLayerNorm(nn.Module):
    """LayerNorm over the channel dimension of [B, C, H, W] (ConvNeXt's stem/downsample norm)."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        y = self.norm(x.permute(0, 2, 3, 1).reshape(-1, c))
        return y.view(b, h, w, c).permute(0, 3, 1, 2)


class ConvBackbone(nn.Module):
    """A small ConvNeXt-style net trained from scratch; stride 8, ``out_dim`` channels.

    Stem: 4x4 patchify conv (stride 4) + LN, ``depths[0]`` ConvNeXt blocks; 2x2 stride-2
    downsampling + LN, ``depths[1]`` blocks. Patchify convs (kernel == stride) keep the cells
    exactly aligned with pixel blocks (see the module docstring); the 7x7 depthwise convs at
    stride 4 and 8 give a receptive field of about 130 px, half the width of a 240 px image.

    Stride 8, not 14: at the CPU working size (135x240) a stride of 14 leaves a 10x18 grid,
    too coarse for a from-scratch net with no pretrained semantics to fall back on; 8 gives
    17x30 for the same cost budget, and the caller upsamples by ``.stride`` either way.
    """

    stride = 8

    def __init__(self, dims: tuple[int, int] = (32, 96), depths: tuple[int, int] = (1, 2)):
        super().__init__()
        d0, d1 = dims
        self.stem = nn.Sequential(nn.Conv2d(3, d0, 4, stride=4), _ChannelsFirstLayerNorm(d0))
        self.stage0 = nn.Sequential(*[ConvNeXtBlock(d0) for _ in range(depths[0])])
        self.down = nn.Sequential(_ChannelsFirstLayerNorm(d0), nn.Conv2d(d0, d1, 2, stride=2))
        self.stage1 = nn.Sequential(*[ConvNeXtBlock(d1) for _ in range(depths[1])])
        self.out_dim = d1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalised [B, 3, H, W] -> [B, out_dim, ceil(H/8), ceil(W/8)]."""
        x = pad_to_multiple(x, self.stride)
        return self.stage1(self.down(self.stage0(self.stem(x))))


def _import_dinov2() -> tuple[Any, Any]:
    try:
        from transformers import Dinov2Config, Dinov2Model
    except ImportError as exc:  # the optional dependency gsffs[dinov2]
        raise InputError(
            "backbone='dinov2' needs the transformers package (pip install 'gsffs[dinov2]'), "
            "or use backbone='conv'"
        ) from exc
    return Dinov2Config, Dinov2Model


class Dinov2Backbone(nn.Module):
    """DINOv2 ViT (S/14 in the paper) via ``transformers.Dinov2Model``; stride = patch size.

    ``source``: a local directory (config.json + model.safetensors, loaded offline, safetensors
    only so that a shared file cannot run code) or a hub name (the local cache first, then the
    hub). ``hf_config``: a ``Dinov2Config`` dict to build a randomly initialised model instead
    (how ``FeatureEncoders.from_tensors`` rebuilds one before loading saved weights).
    Frozen by default: no gradients, always in eval mode, run under ``torch.no_grad``.
    """

    def __init__(
        self,
        source: str | Path | None = "facebook/dinov2-small",
        finetune: bool = False,
        hf_config: dict | None = None,
    ):
        super().__init__()
        config_cls, model_cls = _import_dinov2()
        if hf_config is not None:
            self.model = model_cls(config_cls.from_dict(dict(hf_config)))
        else:
            self.model = self._load(model_cls, source)
        self.stride = int(self.model.config.patch_size)
        self.out_dim = int(self.model.config.hidden_size)
        self.finetune = bool(finetune)
        self.model.requires_grad_(self.finetune)
        if not self.finetune:
            self.model.eval()

    @staticmethod
    def _load(model_cls: Any, source: str | Path | None) -> nn.Module:
        if source is None:
            raise InputError(NO_DINOV2_WEIGHTS)
        path = Path(source)
        if path.is_dir():
            if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
                raise InputError(NO_DINOV2_WEIGHTS, path)
            try:
                return model_cls.from_pretrained(
                    str(path), local_files_only=True, use_safetensors=True
                )
            except (OSError, ValueError) as exc:
                raise InputError(f"{NO_DINOV2_WEIGHTS} ({exc})", path) from exc
        errors = []
        # The local hub cache first, so an offline machine does not wait on network timeouts.
        for offline in (True, False):
            try:
                return model_cls.from_pretrained(
                    str(source), local_files_only=offline, use_safetensors=True
                )
            except (OSError, ValueError) as exc:
                errors.append(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        raise InputError(f"{NO_DINOV2_WEIGHTS} (tried {source!r}: {errors[-1]})")

    def hf_config(self) -> dict:
        """The model's ``Dinov2Config`` as a JSON-able dict (to rebuild it without the source)."""
        cfg = self.model.config.to_dict()
        return {k: v for k, v in cfg.items() if _jsonable(v)}

    def train(self, mode: bool = True) -> Dinov2Backbone:
        super().train(mode)
        if not self.finetune:
            self.model.eval()  # a frozen backbone never switches to training behaviour
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalised [B, 3, H, W] -> patch tokens [B, hidden, ceil(H/14), ceil(W/14)]."""
        # Padding, not resizing: keeps each patch on an exact 14x14 pixel block.
        x = pad_to_multiple(x, self.stride)
        b, _, hp, wp = x.shape
        h, w = hp // self.stride, wp // self.stride
        with torch.set_grad_enabled(self.finetune and torch.is_grad_enabled()):
            tokens = self.model(pixel_values=x).last_hidden_state
        # Drop the CLS (and any register) tokens: the patch tokens are the last h * w.
        tokens = tokens[:, -h * w :, :]
        return tokens.reshape(b, h, w, -1).permute(0, 3, 1, 2).contiguous()


def _jsonable(value: Any) -> bool:
    import json

    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True


class CoarseEncoder(nn.Module):
    """Backbone + 1x1 projection convs (reduce the dimension, keep the resolution) + ConvNeXt
    block -> [B, dim, h, w] at the backbone's stride, L2-normalised per pixel."""

    def __init__(self, backbone: nn.Module, dim: int = 16, proj_dim: int = 64):
        super().__init__()
        self.backbone = backbone
        self.stride = int(backbone.stride)
        self.proj = nn.Sequential(
            nn.Conv2d(backbone.out_dim, proj_dim, 1), nn.GELU(), nn.Conv2d(proj_dim, dim, 1)
        )
        self.block = ConvNeXtBlock(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.block(self.proj(self.backbone(x))), dim=1)


class FineEncoder(nn.Module):
    """Shallow full-resolution encoder: three 3x3 convs (GroupNorm + GELU) + ConvNeXt block ->
    [B, dim, H, W], L2-normalised per pixel."""

    stride = 1

    def __init__(self, dim: int = 16, width: int = 16):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c_out in (width, width, dim):
            layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(_groups(c_out), c_out)]
            layers.append(nn.GELU())
            c_in = c_out
        self.convs = nn.Sequential(*layers)
        self.block = ConvNeXtBlock(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.block(self.convs(x)), dim=1)


class SegmentationHead(nn.Module):
    """Conv 3x3 + GroupNorm + ReLU + conv 1x1 -> [B, K, H, W] logits (one head per level)."""

    def __init__(self, in_dim: int = 16, num_classes: int = 34, hidden: int = 32):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_dim, hidden, 3, padding=1),
            nn.GroupNorm(_groups(hidden), hidden),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, num_classes, 1),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


class PrototypeHead(nn.Module):
    """The "No SOpt" ablation's head (paper sec. 5.4: no segmentation loss in training; at
    inference the features are assigned to the prototypes): logits = F2D . p_k, the cosine to
    each of the K unit prototypes, whose argmax is the class of the soft assignment
    softmax_k(F2D . p_k / tau) at any tau. The prototypes are a buffer the feature field
    keeps equal to its own (``FeatureField.sync_prototype_heads``), saved with the nets."""

    def __init__(self, in_dim: int = 16, num_classes: int = 34):
        super().__init__()
        self.register_buffer("prototypes", torch.zeros(num_classes, in_dim))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bdhw,kd->bkhw", features, self.prototypes)


HEADS = ("learned", "prototypes")


@dataclass
class EncoderConfig:
    """JSON-able description of a ``FeatureEncoders`` (what ``from_tensors`` rebuilds from)."""

    backbone: str = "conv"  # "conv" | "dinov2"
    dim: int = 16
    num_classes: int = 34
    proj_dim: int = 64
    conv_dims: tuple[int, int] = (32, 96)
    conv_depths: tuple[int, int] = (1, 2)
    fine_width: int = 16
    head_hidden: int = 32
    # "learned": SegmentationHead (trained by the CE loss); "prototypes": PrototypeHead (the
    # No SOpt ablation, features.use_ce false)
    head: str = "learned"
    dinov2_source: str | None = "facebook/dinov2-small"
    finetune_backbone: bool = False
    # Filled from the loaded model, so a saved model rebuilds without the original weights.
    dinov2_config: dict | None = field(default=None)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["conv_dims"], d["conv_depths"] = list(self.conv_dims), list(self.conv_depths)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> EncoderConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise InputError(f"unknown encoder config keys {sorted(unknown)}")
        d = dict(d)
        for key in ("conv_dims", "conv_depths"):
            if key in d:
                d[key] = tuple(int(v) for v in d[key])
        cfg = cls(**d)
        if cfg.backbone not in ("conv", "dinov2"):
            raise InputError(f"backbone must be 'conv' or 'dinov2', not {cfg.backbone!r}")
        if cfg.head not in HEADS:
            raise InputError(f"head must be one of {HEADS}, not {cfg.head!r}")
        return cfg


class FeatureEncoders(nn.Module):
    """Coarse + fine encoders and their segmentation heads.

    ``forward(image [B, 3, H, W] in [0, 1])`` -> dict(coarse [B, D, h, w] at ``coarse_stride``,
    fine [B, D, H, W], coarse_logits [B, K, h, w], fine_logits [B, K, H, W]).
    """

    def __init__(
        self,
        config: EncoderConfig | dict | None = None,
        *,
        _weights_from_tensors: bool = False,
        **overrides: Any,
    ):
        super().__init__()
        if config is None:
            config = EncoderConfig()
        elif isinstance(config, dict):
            config = EncoderConfig.from_dict(config)
        if overrides:
            config = EncoderConfig.from_dict({**config.to_dict(), **overrides})
        if config.backbone == "dinov2":
            # Weights come from the source unless from_tensors is about to load saved ones.
            hf_config = config.dinov2_config if _weights_from_tensors else None
            backbone: nn.Module = Dinov2Backbone(
                config.dinov2_source, config.finetune_backbone, hf_config=hf_config
            )
            config.dinov2_config = backbone.hf_config()
        else:
            backbone = ConvBackbone(config.conv_dims, config.conv_depths)
        self._config = config
        self.coarse = CoarseEncoder(backbone, config.dim, config.proj_dim)
        self.fine = FineEncoder(config.dim, config.fine_width)
        if config.head == "prototypes":
            self.coarse_head: nn.Module = PrototypeHead(config.dim, config.num_classes)
            self.fine_head: nn.Module = PrototypeHead(config.dim, config.num_classes)
        else:
            self.coarse_head = SegmentationHead(config.dim, config.num_classes, config.head_hidden)
            self.fine_head = SegmentationHead(config.dim, config.num_classes, config.head_hidden)
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        # Not persistent: constants, not model state.
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    @property
    def coarse_stride(self) -> int:
        return self.coarse.stride

    @property
    def config(self) -> dict:
        """JSON-able config dict (backbone kind, dims, K, ...)."""
        return self._config.to_dict()

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        if image.dim() != 4 or image.shape[1] != 3:
            raise InputError(f"image must be [B, 3, H, W], got {list(image.shape)}")
        x = (image - self.mean) / self.std
        coarse = self.coarse(x)
        fine = self.fine(x)
        return {
            "coarse": coarse,
            "fine": fine,
            "coarse_logits": self.coarse_head(coarse),
            "fine_logits": self.fine_head(fine),
        }

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters that take gradients (a frozen DINOv2 backbone is left out)."""
        return [p for p in self.parameters() if p.requires_grad]

    def tensors(self) -> dict[str, torch.Tensor]:
        """The state dict as independent contiguous tensors, ready for ``safetensors``.

        A DINOv2 backbone's weights are included even when frozen (ViT-S: ~22M parameters),
        so a saved model is self-contained and never needs the original weights again."""
        return {k: v.detach().contiguous().clone() for k, v in self.state_dict().items()}

    @classmethod
    def from_tensors(cls, config: dict, tensors: dict[str, torch.Tensor]) -> FeatureEncoders:
        """Rebuild from ``config`` (``.config``) and ``tensors()``; no weights are read from disk
        or the hub (a DINOv2 backbone is built from the stored ``dinov2_config``)."""
        cfg = EncoderConfig.from_dict(config)
        if cfg.backbone == "dinov2" and cfg.dinov2_config is None:
            raise InputError("encoder config for backbone='dinov2' lacks dinov2_config")
        model = cls(cfg, _weights_from_tensors=True)
        missing, unexpected = model.load_state_dict(tensors, strict=False)
        if missing or unexpected:
            raise InputError(
                f"encoder tensors do not match the config: missing {sorted(missing)[:5]}, "
                f"unexpected {sorted(unexpected)[:5]}"
            )
        return model


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of scalar parameters (optionally only those with requires_grad)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "CoarseEncoder",
    "ConvBackbone",
    "ConvNeXtBlock",
    "Dinov2Backbone",
    "EncoderConfig",
    "FeatureEncoders",
    "FineEncoder",
    "SegmentationHead",
    "count_parameters",
    "pad_to_multiple",
    "sample_features",
    "upsample_features",
]
