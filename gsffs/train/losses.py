"""Training losses. Photometric terms here follow 3DGS / GoF: 0.8 L1 + 0.2 (1 - SSIM)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _gaussian_window(size: int, sigma: float, channels: int, dtype: torch.dtype) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).expand(channels, 1, size, size).contiguous()


def ssim_map(
    img1: torch.Tensor, img2: torch.Tensor, window: int = 11, sigma: float = 1.5
) -> torch.Tensor:
    """Per-pixel SSIM [C, H, W] of two [H, W, C] images in [0, 1] (window 11 / 1.5, as 3DGS)."""
    a = img1.permute(2, 0, 1)[None]
    b = img2.permute(2, 0, 1)[None]
    c = a.shape[1]
    w = _gaussian_window(window, sigma, c, a.dtype)
    pad = window // 2
    mu1, mu2 = F.conv2d(a, w, padding=pad, groups=c), F.conv2d(b, w, padding=pad, groups=c)
    s11 = F.conv2d(a * a, w, padding=pad, groups=c) - mu1**2
    s22 = F.conv2d(b * b, w, padding=pad, groups=c) - mu2**2
    s12 = F.conv2d(a * b, w, padding=pad, groups=c) - mu1 * mu2
    c1, c2 = 0.01**2, 0.03**2
    num = (2 * mu1 * mu2 + c1) * (2 * s12 + c2)
    den = (mu1**2 + mu2**2 + c1) * (s11 + s22 + c2)
    return (num / den)[0]


def ssim(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two [H, W, C] images."""
    return ssim_map(img1, img2).mean()


def photometric_loss(
    render: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
    lambda_dssim: float = 0.2,
) -> torch.Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM) on [H, W, 3]; masked pixels (mask False) are ignored."""
    if mask is not None:
        m = mask[..., None].to(render.dtype)
        # Masked pixels get the target's value so they add nothing to either term.
        render = render * m + target.detach() * (1 - m)
        l1 = (render - target).abs().sum() / (m.sum() * render.shape[-1]).clamp(min=1)
    else:
        l1 = (render - target).abs().mean()
    return (1 - lambda_dssim) * l1 + lambda_dssim * (1 - ssim(render, target))


def psnr(render: torch.Tensor, target: torch.Tensor) -> float:
    mse = torch.mean((render.detach().clamp(0, 1) - target) ** 2)
    return float(-10 * torch.log10(mse.clamp(min=1e-12)))
