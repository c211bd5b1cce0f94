"""Training losses, every term the trainer and the joint phase add up.

Photometric terms follow 3DGS / GoF: 0.8 L1 + 0.2 (1 - SSIM); the depth prior is an L1 on
the rendered depth; the GoF regularisers are depth distortion and depth-normal consistency.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _gaussian_kernel_1d(size: int, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _blur(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of [1, C, H, W] with zero padding (= the 2D window, 5x cheaper)."""
    c, k = x.shape[1], g.numel()
    x = F.conv2d(x, g.view(1, 1, k, 1).expand(c, 1, k, 1), padding=(k // 2, 0), groups=c)
    return F.conv2d(x, g.view(1, 1, 1, k).expand(c, 1, 1, k), padding=(0, k // 2), groups=c)


def ssim_map(
    img1: torch.Tensor, img2: torch.Tensor, window: int = 11, sigma: float = 1.5
) -> torch.Tensor:
    """Per-pixel SSIM [C, H, W] of two [H, W, C] images in [0, 1] (window 11 / 1.5, as 3DGS)."""
    a = img1.permute(2, 0, 1)[None]
    b = img2.permute(2, 0, 1)[None]
    g = _gaussian_kernel_1d(window, sigma, a.dtype)
    # One blur call for all five statistics: stack them along the channel axis.
    stats = _blur(torch.cat([a, b, a * a, b * b, a * b], 1), g)
    mu1, mu2, e11, e22, e12 = stats.chunk(5, dim=1)
    s11, s22, s12 = e11 - mu1**2, e22 - mu2**2, e12 - mu1 * mu2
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


def depth_loss(
    depth: torch.Tensor, target: torch.Tensor, alpha: torch.Tensor
) -> torch.Tensor | None:
    """Depth prior: mean |rendered - measured| depth [H, W] where the measurement is valid
    (finite) and the render opaque (alpha > 0.5); None when no pixel qualifies."""
    valid = torch.isfinite(target) & (alpha.detach() > 0.5)
    if not valid.any():
        return None
    return (depth[valid] - target[valid]).abs().mean()


def psnr(render: torch.Tensor, target: torch.Tensor) -> float:
    mse = torch.mean((render.detach().clamp(0, 1) - target) ** 2)
    return float(-10 * torch.log10(mse.clamp(min=1e-12)))


# ---------------------------------------------------------------------------------------------
# Feature losses (paper sec. 3-4, appendix A.1-A.2). Features are [N, D] rows of N sampled
# pixel-aligned pairs (F3D rendered, F2D encoded), L2-normalised by their producers.
# ---------------------------------------------------------------------------------------------


def info_nce(f3d: torch.Tensor, f2d: torch.Tensor, tau: float = 0.05) -> torch.Tensor:
    """Symmetric InfoNCE of appendix A.1 over N pairs (the other pairs are the negatives).

    -1/N sum_u log softmax_j(f3d_u . f2d_j / tau)[u] - 1/N sum_u log softmax_j(f2d_u . f3d_j
    / tau)[u]: the sum of the two directions, not their mean, as the paper writes it.
    """
    logits = f3d @ f2d.T / tau  # [u, j] = f3d_u . f2d_j / tau; its transpose is the 2D->3D side
    pos = logits.diagonal()
    loss_3d = (torch.logsumexp(logits, dim=1) - pos).mean()
    loss_2d = (torch.logsumexp(logits, dim=0) - pos).mean()
    return loss_3d + loss_2d


def sinkhorn(scores: torch.Tensor, eps: float = 1.0, iterations: int = 10) -> torch.Tensor:
    """Sinkhorn-Knopp: the entropic transport plan Q [N, K] of exp(scores / eps) with uniform
    marginals, rows summing to 1/N and columns to 1/K (docs/method.md §3).

    Log-domain (logsumexp) scaling, so scores / eps of any size cannot overflow. Each iteration
    normalises columns then rows, so on return the row sums are exact and the column sums are
    within the tolerance the iteration count reaches (on the sharp scores of tau = 0.05, 10
    iterations leave column sums within ~5 % of 1/K, 3 iterations up to 4x off; the argmax
    labels are balanced well before that). ``Q * N`` is each row's assignment
    distribution. Differentiable as written; callers that want no gradient use no_grad.
    """
    n, k = scores.shape
    log_q = scores / eps
    log_q = log_q - torch.logsumexp(log_q.reshape(-1), 0)
    log_n, log_k = math.log(n), math.log(k)
    for _ in range(iterations):
        log_q = log_q - (torch.logsumexp(log_q, dim=0, keepdim=True) + log_k)
        log_q = log_q - (torch.logsumexp(log_q, dim=1, keepdim=True) + log_n)
    return log_q.exp()


def joint_prototype_log_similarity(
    f2d: torch.Tensor, f3d: torch.Tensor, prototypes: torch.Tensor, tau: float = 0.05
) -> torch.Tensor:
    """log S [N, K] of appendix A.2 (the paper's S is [K, N]; rows here are pairs):
    (f2d_n . p_k + f3d_n . p_k) / tau - log C_n, C_n = sum_k exp(f2d_n . p_k / tau) *
    sum_k exp(f3d_n . p_k / tau); i.e. the sum of the two log-softmaxes over prototypes."""
    a2 = f2d @ prototypes.T / tau
    a3 = f3d @ prototypes.T / tau
    return torch.log_softmax(a2, dim=1) + torch.log_softmax(a3, dim=1)


def prototype_assignments(
    f2d: torch.Tensor,
    f3d: torch.Tensor,
    prototypes: torch.Tensor,
    tau: float = 0.05,
    eps: float = 1.0,
    iterations: int = 10,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One prototype per pixel pair by balanced optimal transport (appendix A.2).

    Q = Sinkhorn on the joint log-similarity log S, Gamma = argmax_k Q; no gradient flows
    through either. eps = 1 on log S (already divided by tau = 0.05) is SwAV's epsilon 0.05 on
    raw dot products. Returns (Q [N, K] with marginals 1/N, 1/K; labels [N] int64).
    """
    with torch.no_grad():
        log_s = joint_prototype_log_similarity(f2d, f3d, prototypes, tau)
        q = sinkhorn(log_s, eps=eps, iterations=iterations)
        return q, q.argmax(dim=1)


def prototypical_loss(
    f3d: torch.Tensor,
    f2d: torch.Tensor,
    prototypes: torch.Tensor,
    assign: torch.Tensor,
    tau: float = 0.05,
) -> torch.Tensor:
    """L_PRO of appendix A.1: -1/N sum_n [log softmax_k(f3d_n . p_k / tau)[a_n] +
    log softmax_k(f2d_n . p_k / tau)[a_n]]. Gradients reach the features and, where they
    require grad, the prototypes (the paper updates prototypes by EMA: pass them detached)."""
    idx = assign.long()[:, None]
    lp3 = torch.log_softmax(f3d @ prototypes.T / tau, dim=1).gather(1, idx)
    lp2 = torch.log_softmax(f2d @ prototypes.T / tau, dim=1).gather(1, idx)
    return -(lp3 + lp2).mean()


def segmentation_ce(
    logits2d: torch.Tensor,
    scores3d: torch.Tensor,
    assign: torch.Tensor,
    min_prob: float = 1e-6,
) -> torch.Tensor:
    """L_CE of sec. 4, mean over the N pixels: -1/N sum_n [log S2D_n[a_n] + log S3D_n[a_n]].

    ``logits2d`` [N, K]: raw 2D-head logits (log-softmax here). ``scores3d`` [N, K]: rendered
    pseudo-logits, i.e. alpha-blended per-Gaussian soft assignments l_ik, which sum to the
    pixel's opacity (< 1), not 1. They are renormalised to sum 1 per pixel, so the loss is
    about the label distribution and not about coverage (that is the photometric / depth
    losses' job), and clamped at ``min_prob`` before the log: a pixel with no rendered mass, or
    a class with vanishing score, then gives a bounded loss with zero gradient rather than inf.
    """
    idx = assign.long()[:, None]
    lp2 = torch.log_softmax(logits2d, dim=1).gather(1, idx)
    total = scores3d.sum(dim=1, keepdim=True).clamp(min=min_prob)
    p3 = (scores3d.gather(1, idx) / total).clamp(min=min_prob)
    return -(lp2 + p3.log()).mean()


# ---- GoF geometry regularisers -------------------------------------------------------------


def distortion_loss(distortion: torch.Tensor) -> torch.Tensor:
    """GoF's depth-distortion term: the mean of the per-pixel distortion map the renderer
    gives (gsffs.render, GoF mode)."""
    return distortion.mean()


def depth_to_normal(
    depth: torch.Tensor, fx: float, fy: float, cx: float, cy: float
) -> torch.Tensor:
    """Normals [H, W, 3] (camera frame, facing the camera) of the surface a depth map [H, W]
    describes: cross product of central differences of the back-projected points.
    Border pixels copy their neighbours'."""
    h, w = depth.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype) + 0.5,
        torch.arange(w, dtype=depth.dtype) + 0.5,
        indexing="ij",
    )
    pts = torch.stack([(xs - cx) / fx * depth, (ys - cy) / fy * depth, depth], -1)
    dx = pts[1:-1, 2:] - pts[1:-1, :-2]
    dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
    n = -torch.nn.functional.normalize(torch.cross(dx, dy, dim=-1), dim=-1)
    return torch.nn.functional.pad(n.permute(2, 0, 1), (1, 1, 1, 1), mode="replicate").permute(
        1, 2, 0
    )


def depth_normal_loss(
    normals: torch.Tensor, median_depth: torch.Tensor, camera, alpha: torch.Tensor
) -> torch.Tensor:
    """GoF's depth-normal consistency: mean of 1 - <n_rendered, n_from_depth> where opaque."""
    n_render = torch.nn.functional.normalize(normals, dim=-1)
    n_depth = depth_to_normal(median_depth, camera.fx, camera.fy, camera.cx, camera.cy)
    valid = (alpha.detach() > 0.5) & (median_depth.detach() > 0)
    if not valid.any():
        return normals.sum() * 0.0
    return (1 - (n_render * n_depth).sum(-1))[valid].mean()
