"""The inversion model of the privacy attack: a small U-Net from a rendered map to RGB.

As in Pittaluga et al. 2019 / SegLoc (paper, appendix "Privacy attack"): an image decoder that
learns, from (rendered map, real image) pairs, to reconstruct the image a map was rendered
for. The input is whatever a map holds at each pixel: rendered RGB (the upper bound), rendered
features (D channels per level), rendered label one-hots (K channels per level) or the
one-hot of a 2D segmentation map. Sized to train on a CPU: ``width`` channels at full
resolution, doubling per level down to ``depth`` levels.

Weights are saved as safetensors with a JSON header (``save_inverter`` / ``load_inverter``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from gsffs.checkpoint import load_checkpoint, save_checkpoint
from gsffs.errors import InputError
from gsffs.train.losses import ssim

KIND = "gsffs.inverter"


def _groups(channels: int, preferred: int = 8) -> int:
    for g in range(min(preferred, channels), 0, -1):
        if channels % g == 0:
            return g
    return 1


class ConvBlock(nn.Module):
    """Two 3x3 convs, each followed by GroupNorm and GELU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, padding=1),
            nn.GroupNorm(_groups(c_out), c_out),
            nn.GELU(),
            nn.Conv2d(c_out, c_out, 3, padding=1),
            nn.GroupNorm(_groups(c_out), c_out),
            nn.GELU(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class UNetInverter(nn.Module):
    """U-Net [B, C, H, W] (any H, W) -> RGB [B, 3, H, W] in [0, 1].

    ``depth`` down/up-sampling levels (stride-2 convs down, bilinear up, skip connections);
    channels ``width * 2**level``, capped at ``8 * width``. Inputs are standardised per channel
    with statistics of the training maps (``set_input_stats``), stored with the weights, since
    unit features (~0.25 per channel) and one-hots (0 / 1) live on different scales.
    """

    def __init__(self, in_channels: int, width: int = 16, depth: int = 3) -> None:
        super().__init__()
        if in_channels < 1 or width < 1 or depth < 0:
            raise InputError(
                f"inverter: need in_channels >= 1, width >= 1, depth >= 0, got "
                f"{in_channels}, {width}, {depth}"
            )
        self.in_channels, self.width, self.depth = in_channels, width, depth
        chans = [min(width * 2**i, 8 * width) for i in range(depth + 1)]
        self.stem = ConvBlock(in_channels, chans[0])
        self.down = nn.ModuleList(nn.Conv2d(chans[i], chans[i], 2, stride=2) for i in range(depth))
        self.enc = nn.ModuleList(ConvBlock(chans[i], chans[i + 1]) for i in range(depth))
        self.reduce = nn.ModuleList(
            nn.Conv2d(chans[i + 1], chans[i], 1) for i in reversed(range(depth))
        )
        self.dec = nn.ModuleList(ConvBlock(2 * chans[i], chans[i]) for i in reversed(range(depth)))
        self.head = nn.Conv2d(chans[0], 3, 1)
        self.register_buffer("input_mean", torch.zeros(in_channels))
        self.register_buffer("input_std", torch.ones(in_channels))

    @torch.no_grad()
    def set_input_stats(self, maps: list[torch.Tensor]) -> None:
        """Per-channel mean / std over [C, H, W] training maps."""
        # Running sums in float64, map by map: concatenating every map would copy them all.
        total = torch.zeros(self.in_channels, dtype=torch.float64)
        total_sq = torch.zeros_like(total)
        count = 0
        for m in maps:
            flat = m.reshape(m.shape[0], -1).double()
            total += flat.sum(1)
            total_sq += (flat * flat).sum(1)
            count += flat.shape[1]
        mean = total / max(count, 1)
        var = (total_sq / max(count, 1) - mean * mean).clamp(min=0)
        self.input_mean.copy_(mean.float())
        # The floor keeps a channel that never fires (an unused label) from exploding.
        self.input_std.copy_(var.sqrt().float().clamp(min=1e-2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise InputError(f"inverter expects [B, {self.in_channels}, H, W], got {list(x.shape)}")
        h, w = x.shape[-2:]
        x = (x - self.input_mean.view(1, -1, 1, 1)) / self.input_std.view(1, -1, 1, 1)
        m = 2**self.depth
        # Replicate-pad to a multiple of 2**depth so every level halves exactly; crop at the end.
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        y = self.stem(x)
        skips = [y]
        for down, enc in zip(self.down, self.enc, strict=True):
            y = enc(down(y))
            skips.append(y)
        skips.pop()  # the bottleneck is y itself
        for reduce, dec in zip(self.reduce, self.dec, strict=True):
            skip = skips.pop()
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = dec(torch.cat([reduce(y), skip], 1))
        return torch.sigmoid(self.head(y))[..., :h, :w]


@dataclass
class TrainHistory:
    """What ``train_inverter`` reports: losses at every log step and the wall time."""

    iterations: list[int] = field(default_factory=list)
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def final_loss(self) -> float:
        return self.losses[-1] if self.losses else math.nan


def reconstruction_loss(
    pred: torch.Tensor, target: torch.Tensor, lambda_ssim: float = 0.2
) -> torch.Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM) over a batch [B, 3, H, W] (the 3DGS photometric
    loss; a perceptual loss would need pretrained weights this offline setting lacks)."""
    l1 = (pred - target).abs().mean()
    if lambda_ssim <= 0:
        return l1
    pairs = zip(pred, target, strict=True)
    s = torch.stack([ssim(p.permute(1, 2, 0), t.permute(1, 2, 0)) for p, t in pairs])
    return (1 - lambda_ssim) * l1 + lambda_ssim * (1 - s.mean())


def _random_batch(
    inputs: list[torch.Tensor],
    targets: list[torch.Tensor],
    batch: int,
    crop: int,
    flip: bool,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    xs, ys = [], []
    for _ in range(batch):
        k = int(torch.randint(len(inputs), (1,), generator=generator))
        x, y = inputs[k], targets[k]
        h, w = x.shape[-2:]
        ch, cw = min(crop, h), min(crop, w)
        top = int(torch.randint(h - ch + 1, (1,), generator=generator))
        left = int(torch.randint(w - cw + 1, (1,), generator=generator))
        x, y = x[:, top : top + ch, left : left + cw], y[:, top : top + ch, left : left + cw]
        if flip and bool(torch.rand(1, generator=generator) < 0.5):
            x, y = x.flip(-1), y.flip(-1)
        xs.append(x.float())
        ys.append(y.float())
    return torch.stack(xs), torch.stack(ys)


def crop_size_for(sizes: list[tuple[int, int]], crop: int) -> int:
    """The crop that fits every image (min side), so crops of a batch share one size."""
    smallest = min(min(h, w) for h, w in sizes)
    return max(1, min(crop, smallest))


def train_inverter(
    model: UNetInverter,
    inputs: list[torch.Tensor],
    targets: list[torch.Tensor],
    iterations: int,
    batch_size: int = 8,
    crop_size: int = 64,
    lr: float = 1e-3,
    lambda_ssim: float = 0.2,
    flip: bool = True,
    seed: int = 0,
    log_interval: int = 10,
    progress: bool = False,
    desc: str = "inverter",
    on_log: Callable[[int, float], None] | None = None,
) -> TrainHistory:
    """Fit ``model`` to (map [C, H, W], image [3, H, W]) pairs with random crops; Adam with a
    cosine learning-rate decay. Returns the loss history (mean over each log interval)."""
    from tqdm import tqdm

    if not inputs or len(inputs) != len(targets):
        raise InputError(f"need matching inputs and targets, got {len(inputs)} / {len(targets)}")
    for x, y in zip(inputs, targets, strict=True):
        if x.shape[-2:] != y.shape[-2:] or y.shape[0] != 3:
            raise InputError(f"map {list(x.shape)} does not match image {list(y.shape)}")
    generator = torch.Generator().manual_seed(seed)
    crop = crop_size_for([tuple(x.shape[-2:]) for x in inputs], crop_size)
    model.set_input_stats(inputs)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(iterations, 1), eta_min=lr * 0.05)
    history = TrainHistory()
    t0 = time.perf_counter()
    running, count = 0.0, 0
    bar = tqdm(range(1, iterations + 1), disable=not progress, desc=desc, unit="it", leave=False)
    for it in bar:
        x, y = _random_batch(inputs, targets, batch_size, crop, flip, generator)
        loss = reconstruction_loss(model(x), y, lambda_ssim)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        running, count = running + loss.item(), count + 1
        if it % log_interval == 0 or it == iterations:
            history.iterations.append(it)
            history.losses.append(running / count)
            bar.set_postfix(loss=f"{running / count:.4f}")
            if on_log is not None:
                on_log(it, running / count)
            running, count = 0.0, 0
    model.eval()
    history.seconds = time.perf_counter() - t0
    return history


@torch.no_grad()
def reconstruct(model: UNetInverter, x: torch.Tensor) -> torch.Tensor:
    """One map [C, H, W] -> the reconstructed image [H, W, 3] in [0, 1]."""
    model.eval()
    return model(x[None])[0].permute(1, 2, 0).clamp(0, 1)


def save_inverter(path: str | Path, model: UNetInverter, meta: dict | None = None) -> None:
    """Weights (and the input statistics) as safetensors; the architecture in the header."""
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    header = {
        "kind": KIND,
        "in_channels": model.in_channels,
        "width": model.width,
        "depth": model.depth,
        **(meta or {}),
    }
    save_checkpoint(path, tensors, header)


def load_inverter(path: str | Path) -> tuple[UNetInverter, dict]:
    """Rebuild an inverter written by ``save_inverter`` (no code is run from the file)."""
    tensors, meta = load_checkpoint(path)
    if meta.get("kind") != KIND:
        raise InputError(f"not an inverter file (kind={meta.get('kind')!r})", path)
    model = UNetInverter(int(meta["in_channels"]), int(meta["width"]), int(meta["depth"]))
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise InputError(
            f"inverter tensors do not match: missing {sorted(missing)[:5]}, "
            f"unexpected {sorted(unexpected)[:5]}",
            path,
        )
    model.eval()
    return model, meta
