"""Prototypes: spectral clustering of the Gaussian cloud vs k-means, determinism, prototype
means, EMA, relabelling, soft/hard assignment, checkpoints and the 100k clustering budget."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from gsffs.errors import InputError
from gsffs.model.prototypes import (
    Prototypes,
    cluster_points,
    delaunay_affinity,
    delaunay_edges,
    kmeans,
)


def adjusted_rand_index(a: np.ndarray, b: np.ndarray) -> float:
    """ARI from the contingency table (Hubert & Arabie)."""
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    table = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(table, (ai, bi), 1)

    def comb2(x):
        return (x * (x - 1) / 2).sum()

    n = len(a)
    sum_ij, sum_a, sum_b = comb2(table), comb2(table.sum(1)), comb2(table.sum(0))
    expected = sum_a * sum_b / comb2(np.array([n]))
    return float((sum_ij - expected) / (0.5 * (sum_a + sum_b) - expected))


def _shells(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two concentric thin spherical shells (radius 1 and 2): k-means on positions splits them
    by a plane, the graph sees two weakly linked surfaces."""
    rng = np.random.default_rng(seed)
    truth = (rng.random(n) < 0.5).astype(np.int64)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radius = np.where(truth == 1, 2.0, 1.0) + rng.normal(scale=0.02, size=n)
    return d * radius[:, None], truth


def test_spectral_separates_concentric_shells_where_kmeans_fails():
    pts, truth = _shells(3000)
    spectral = cluster_points(pts, 2, method="spectral", seed=0)
    km = cluster_points(pts, 2, method="kmeans", seed=0)
    ari_spectral = adjusted_rand_index(spectral, truth)
    ari_km = adjusted_rand_index(km, truth)
    assert ari_spectral > 0.99, ari_spectral
    assert ari_km < 0.2, ari_km


def test_multilevel_solver_also_separates_shells():
    pts, truth = _shells(12000, seed=1)
    labels = cluster_points(pts, 2, seed=0, max_exact_nodes=2000)
    assert adjusted_rand_index(labels, truth) > 0.99


def test_labels_cover_k_and_are_deterministic():
    rng = np.random.default_rng(0)
    centers = rng.normal(scale=10, size=(6, 3))
    pts = (centers[:, None] + rng.normal(size=(6, 400, 3))).reshape(-1, 3)
    a = cluster_points(pts, 10, seed=3)
    b = cluster_points(pts, 10, seed=3)
    assert np.array_equal(a, b)
    assert set(a.tolist()) == set(range(10))
    # Multilevel path is deterministic too.
    c = cluster_points(pts, 10, seed=3, max_exact_nodes=800)
    d = cluster_points(pts, 10, seed=3, max_exact_nodes=800)
    assert np.array_equal(c, d) and set(c.tolist()) == set(range(10))
    km = kmeans(pts, 6, seed=1)
    assert np.array_equal(km, kmeans(pts, 6, seed=1))
    assert adjusted_rand_index(km, np.repeat(np.arange(6), 400)) > 0.99


def test_disconnected_components_and_degenerate_input():
    rng = np.random.default_rng(2)
    # Two blobs 1e4 apart (edge weights underflow -> two components) + a 3-point floater.
    a = rng.normal(size=(500, 3))
    b = rng.normal(size=(1000, 3)) + 1e4
    floater = rng.normal(size=(3, 3)) * 0.01 - 1e4
    pts = np.concatenate([a, b, floater])
    labels = cluster_points(pts, 6, seed=0)
    assert set(labels.tolist()) == set(range(6))
    assert not set(labels[:500]) & set(labels[500:1500])  # no cluster straddles components
    assert len(set(labels[:500])) == 2 and len(set(labels[500:1500])) == 4  # by size
    # Floater joins the cluster of its nearest clustered point (blob a is nearest).
    assert set(labels[1500:]) <= set(labels[:500])
    # Flat input (qhull fails in 3D) -> kNN fallback; duplicates do not break it.
    flat = np.concatenate([rng.random((400, 2)) * [10, 1], np.zeros((400, 1))], 1)
    flat[200:220] = flat[0]
    lab_flat = cluster_points(flat, 2, seed=0)
    assert set(lab_flat.tolist()) == {0, 1}
    # The strip is cut across its length somewhere near the middle: some x threshold agrees.
    best = max(
        adjusted_rand_index(lab_flat, (flat[:, 0] > t).astype(int)) for t in np.linspace(3, 7, 41)
    )
    assert best > 0.9 and np.bincount(lab_flat).min() > 100
    assert lab_flat[200:220].tolist() == [lab_flat[0]] * 20  # duplicates share the label
    i, j = delaunay_edges(np.concatenate([a, a[:10]]))  # exact duplicates: still linked
    assert np.all(i < j) and set(np.r_[i, j].tolist()) == set(range(510))
    w = delaunay_affinity(a)
    assert abs(w - w.T).max() == 0 and w.diagonal().max() == 0
    # Fewer points than clusters: one each.
    assert cluster_points(a[:3], 5).tolist() == [0, 1, 2]
    with pytest.raises(InputError):
        cluster_points(np.zeros((0, 3)), 2)
    with pytest.raises(InputError):
        cluster_points(np.full((10, 3), np.nan), 2)
    with pytest.raises(ValueError):
        cluster_points(a, 2, method="bogus")


def test_prototypes_are_normalised_cluster_means_and_ema_is_exact():
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(300, 8, generator=gen)
    labels = torch.randint(0, 5, (300,), generator=gen)
    labels[labels == 3] = 4  # cluster 3 empty
    protos = Prototypes.from_clusters(feats, labels, 5)
    for k in (0, 1, 2, 4):
        mean = feats[labels == k].mean(0)
        assert torch.allclose(protos.features[k], mean / mean.norm(), atol=1e-6)
    assert torch.allclose(protos.features.norm(dim=1), torch.ones(5), atol=1e-6)
    raw = Prototypes.from_clusters(feats, labels, 5, normalize=False)
    assert torch.allclose(raw.features[1], feats[labels == 1].mean(0), atol=1e-6)

    before = protos.features.clone()
    new = torch.randn(300, 8, generator=gen)
    alpha = 0.9
    protos.ema_update(new, alpha=alpha)
    for k in (0, 1, 2, 4):
        upd = alpha * before[k] + (1 - alpha) * new[labels == k].mean(0)
        assert torch.allclose(protos.features[k], upd / upd.norm(), atol=1e-6)
    assert torch.equal(protos.features[3], before[3])  # empty cluster kept
    raw_before = raw.features.clone()
    raw.ema_update(new, alpha=0.9995)
    upd = 0.9995 * raw_before[2] + 0.0005 * new[labels == 2].mean(0)
    assert torch.allclose(raw.features[2], upd, atol=1e-7)


def test_soft_and_hard_assignment():
    p = torch.eye(3, 4)
    protos = Prototypes(p, torch.zeros(2, dtype=torch.int64))
    g = torch.tensor([[2.0, 0.5, 0.0, 1.0], [0.0, 0.0, -1.0, 0.0]], requires_grad=True)
    soft = protos.soft_assign(g)
    logits = g.detach() @ p.T
    assert torch.allclose(soft, torch.softmax(logits, -1))
    assert torch.allclose(protos.soft_assign(g, temperature=0.05), torch.softmax(logits / 0.05, -1))
    soft.sum().backward()
    assert g.grad is not None
    assert protos.hard_labels(g).tolist() == [0, 0]
    assert protos.hard_labels(torch.tensor([[0.0, 0, 3, 0]])).tolist() == [2]


def test_relabel_assigns_nearest_old_label_and_recluster():
    rng = np.random.default_rng(0)
    old = rng.random((200, 3))
    old_labels = torch.from_numpy(rng.integers(0, 4, 200))
    protos = Prototypes(torch.randn(4, 6), old_labels)
    new = np.concatenate([old[:50] + 1e-4, rng.random((30, 3))])
    got = protos.relabel(torch.from_numpy(new), old)
    nearest = np.argmin(((new[:, None] - old[None]) ** 2).sum(-1), 1)
    assert torch.equal(got, old_labels[torch.from_numpy(nearest)])
    assert torch.equal(got[:50], old_labels[:50]) and torch.equal(protos.labels, got)

    pts, _ = _shells(1500)
    feats = torch.randn(1500, 6)
    labels = protos.recluster(pts, feats)
    assert labels.shape == (1500,) and set(labels.tolist()) == set(range(4))
    ref = Prototypes.from_clusters(feats, labels, 4)
    assert torch.allclose(protos.features, ref.features)


def test_from_gaussians_and_checkpoint_round_trip(tmp_path):
    from gsffs.checkpoint import load_checkpoint, save_checkpoint

    pts, _ = _shells(1000)
    feats = torch.randn(1000, 16)
    protos = Prototypes.from_gaussians(torch.from_numpy(pts), feats, 5, seed=1)
    assert protos.k == 5 and len(protos.labels) == 1000
    km = Prototypes.from_gaussians(pts, feats, 5, method="kmeans")
    assert set(km.labels.tolist()) == set(range(5))
    path = tmp_path / "p.safetensors"
    save_checkpoint(path, protos.tensors("prototypes.fine."), {})
    tensors, _ = load_checkpoint(path)
    back = Prototypes.from_tensors(tensors, "prototypes.fine.")
    assert torch.equal(back.features, protos.features) and torch.equal(back.labels, protos.labels)
    with pytest.raises(InputError):
        Prototypes.from_tensors({}, "prototypes.")
    with pytest.raises(InputError):
        Prototypes(torch.randn(3, 4), torch.tensor([0, 5]))


@pytest.mark.slow
def test_100k_points_cluster():
    pts = np.random.default_rng(0).random((100_000, 3))
    t0 = time.perf_counter()
    labels = cluster_points(pts, 34, seed=0)
    elapsed = time.perf_counter() - t0
    sizes = np.bincount(labels, minlength=34)
    print(f"\nspectral clustering 100k points into K=34: {elapsed:.1f} s, sizes {sizes.min()}..")
    assert len(labels) == 100_000 and (sizes > 0).all()
    # Spatially coherent: most Delaunay neighbours share a label.
    i, j = delaunay_edges(pts[:20000])
    assert np.mean(labels[i] == labels[j]) > 0.8
