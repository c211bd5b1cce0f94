"""Feature losses (appendix A) against direct loop computations of the paper's formulas."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from gsffs.train.losses import (
    info_nce,
    joint_prototype_log_similarity,
    prototype_assignments,
    prototypical_loss,
    segmentation_ce,
    sinkhorn,
)

TAU = 0.05


def _feats(n: int, d: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(n, d, generator=g, dtype=dtype), dim=1)


def _dot(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(sum(float(x) * float(y) for x, y in zip(a, b, strict=True)))


def test_info_nce_matches_the_appendix_formula():
    n, d = 7, 5
    f3d, f2d = _feats(n, d, 0), _feats(n, d, 1)
    loss = 0.0
    for u in range(n):
        num = math.exp(_dot(f3d[u], f2d[u]) / TAU)
        den = sum(math.exp(_dot(f3d[u], f2d[j]) / TAU) for j in range(n))
        loss -= math.log(num / den) / n
    for u in range(n):
        num = math.exp(_dot(f2d[u], f3d[u]) / TAU)
        den = sum(math.exp(_dot(f2d[u], f3d[j]) / TAU) for j in range(n))
        loss -= math.log(num / den) / n
    assert abs(float(info_nce(f3d, f2d, TAU)) - loss) < 1e-6
    # Identical, well-separated features give a small loss; stability at a tiny temperature.
    assert float(info_nce(f3d, f3d, 0.01)) < float(info_nce(f3d, f2d, 0.01))
    assert torch.isfinite(info_nce(f3d.float(), f2d.float(), 1e-3))


def test_joint_similarity_matches_the_appendix_definition():
    n, k, d = 6, 4, 5
    f2d, f3d, protos = _feats(n, d, 2), _feats(n, d, 3), _feats(k, d, 4)
    log_s = joint_prototype_log_similarity(f2d, f3d, protos, TAU)
    for nn_ in range(n):
        c = sum(math.exp(_dot(f2d[nn_], protos[j]) / TAU) for j in range(k)) * sum(
            math.exp(_dot(f3d[nn_], protos[j]) / TAU) for j in range(k)
        )
        for kk in range(k):
            s = math.exp((_dot(f2d[nn_], protos[kk]) + _dot(f3d[nn_], protos[kk])) / TAU) / c
            assert abs(float(log_s[nn_, kk]) - math.log(s)) < 1e-6


def test_prototypical_loss_matches_the_appendix_formula():
    n, k, d = 8, 5, 6
    f3d, f2d, protos = _feats(n, d, 5), _feats(n, d, 6), _feats(k, d, 7)
    assign = torch.tensor([0, 1, 2, 3, 4, 0, 2, 4])
    loss = 0.0
    for i in range(n):
        a = int(assign[i])
        for f in (f3d, f2d):
            num = math.exp(_dot(f[i], protos[a]) / TAU)
            den = sum(math.exp(_dot(f[i], protos[j]) / TAU) for j in range(k))
            loss -= math.log(num / den) / n
    assert abs(float(prototypical_loss(f3d, f2d, protos, assign, TAU)) - loss) < 1e-6


def test_segmentation_ce_matches_direct_computation_and_is_bounded():
    n, k = 6, 4
    g = torch.Generator().manual_seed(8)
    logits = torch.randn(n, k, generator=g, dtype=torch.float64)
    # Rendered scores: soft assignments blended with opacity < 1 (rows sum to the opacity).
    opacity = torch.rand(n, 1, generator=g, dtype=torch.float64) * 0.5 + 0.4
    scores = torch.softmax(torch.randn(n, k, generator=g, dtype=torch.float64), 1) * opacity
    assign = torch.tensor([0, 1, 2, 3, 1, 2])
    loss = 0.0
    for i in range(n):
        a = int(assign[i])
        lse = math.log(sum(math.exp(float(logits[i, j])) for j in range(k)))
        p3 = float(scores[i, a]) / sum(float(scores[i, j]) for j in range(k))
        loss -= (float(logits[i, a]) - lse + math.log(p3)) / n
    assert abs(float(segmentation_ce(logits, scores, assign)) - loss) < 1e-6
    # A pixel with no rendered mass gives a finite loss and finite gradients.
    scores0 = scores.clone().requires_grad_(True)
    with torch.no_grad():
        scores0[0] = 0
    value = segmentation_ce(logits, scores0, assign)
    value.backward()
    assert torch.isfinite(value) and torch.isfinite(scores0.grad).all()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sinkhorn_marginals(dtype):
    n, k = 200, 17
    g = torch.Generator().manual_seed(9)
    scores = (torch.randn(n, k, generator=g) * 10).to(dtype)  # sharp, like logits / tau
    q = sinkhorn(scores, eps=1.0, iterations=100)
    assert (q >= 0).all() and torch.isfinite(q).all()
    # Rows are normalised last: exact. Columns: converged after 100 iterations.
    assert torch.allclose(q.sum(1), torch.full((n,), 1 / n, dtype=dtype), rtol=1e-5)
    assert torch.allclose(q.sum(0), torch.full((k,), 1 / k, dtype=dtype), rtol=1e-3)
    # Huge scores do not overflow (log-domain scaling).
    assert torch.isfinite(sinkhorn(scores * 1e4, iterations=3)).all()


def test_prototype_assignments_are_balanced_where_argmax_collapses():
    n, k, d = 340, 34, 16
    protos = _feats(k, d, 10, torch.float32)
    g = torch.Generator().manual_seed(11)
    # Every feature is a small perturbation of prototype 0: plain argmax picks it for all.
    f2d = F.normalize(protos[0] + 0.1 * torch.randn(n, d, generator=g), dim=1)
    f3d = F.normalize(protos[0] + 0.1 * torch.randn(n, d, generator=g), dim=1)
    plain = (f2d @ protos.T + f3d @ protos.T).argmax(1)
    assert torch.bincount(plain, minlength=k).max() >= 0.95 * n

    q, labels = prototype_assignments(f2d, f3d, protos, TAU, iterations=10)
    assert not q.requires_grad and labels.dtype == torch.int64 and labels.shape == (n,)
    # Tolerances at the default 10 iterations: rows exact (1e-5), columns within 5 % of 1/K.
    assert torch.allclose(q.sum(1) * n, torch.ones(n), atol=1e-5)
    assert ((q.sum(0) * k - 1).abs() < 0.05).all()
    counts = torch.bincount(labels, minlength=k)
    assert (counts > 0).all(), counts  # every prototype is used
    assert counts.max() <= 2 * n / k, counts  # none takes more than twice its share


def test_gradients_reach_features_and_prototypes_not_assignments():
    n, k, d = 32, 6, 8
    f3d = _feats(n, d, 12, torch.float32).requires_grad_(True)
    f2d = _feats(n, d, 13, torch.float32).requires_grad_(True)
    protos = _feats(k, d, 14, torch.float32).requires_grad_(True)
    q, assign = prototype_assignments(f2d, f3d, protos, TAU)
    assert q.grad_fn is None and assign.grad_fn is None
    loss = prototypical_loss(f3d, f2d, protos, assign, TAU) + info_nce(f3d, f2d, TAU)
    loss.backward()
    for t in (f3d, f2d, protos):
        assert t.grad is not None and t.grad.abs().sum() > 0
    # Detached prototypes (the paper's EMA update) take no gradient; features still do.
    f3d.grad = None
    prototypical_loss(f3d, f2d, protos.detach(), assign, TAU).backward()
    assert f3d.grad.abs().sum() > 0
    # CE: gradients to the 2D logits and to the rendered scores.
    logits = torch.randn(n, k, requires_grad=True)
    scores = torch.rand(n, k, requires_grad=True)
    segmentation_ce(logits, scores, assign).backward()
    assert logits.grad.abs().sum() > 0 and scores.grad.abs().sum() > 0
