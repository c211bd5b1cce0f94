"""Spatial prototypes: spectral clustering of the Gaussian cloud and the prototype features.

Paper 3.2: Delaunay triangulation of the Gaussian centers -> sparse graph -> eigenvectors of
its Laplacian -> k-means into K clusters; prototype p_k = mean volumetric feature of cluster k,
updated by EMA (alpha = 0.9995) every iteration; l_ik = softmax_k(g_i . p_k).

Choices the paper leaves open (see also docs/method.md §3):
- graph: Delaunay edges (unique), weight exp(-d^2 / sigma^2), sigma = median edge length;
  symmetric normalised Laplacian; Ng-Jordan-Weiss (row-normalised) embedding of the K smallest
  eigenvectors, found by ``eigsh`` on 2I - L_sym with which='LA'.
- input that qhull cannot triangulate in 3D (flat/collinear scenes, < 5 points) falls back
  to a symmetric kNN graph; points qhull leaves out (exact duplicates) are linked to their
  nearest neighbours, so no node is isolated.
- disconnected graphs (edge weights that underflow across gaps > ~27 sigma): every zero
  eigenvalue would otherwise be spent on a component, tiny floater groups eating all K
  eigenvectors. We cluster components separately: the largest components (at most K, and
  those with >= 0.1% of the points and >= 5 points) share the K clusters in proportion to
  their size (at least one each); smaller components take the label of their nearest
  point in a clustered one.
- exact duplicate centers (3DGS clones) are clustered once and share the label: as separate
  nodes they would form zero-length cliques that look like clusters of their own.
- large graphs (> ``max_exact_nodes``): ARPACK needs minutes on 100k nodes because the
  smallest eigenvalues are tightly clustered. We solve on a coarse graph W_c = P^T W P (P
  aggregates every node to its nearest of ``max_exact_nodes`` seeded sample nodes), prolong
  the coarse eigenvectors, smooth them on the full graph with a few lazy-walk steps and do a
  Rayleigh-Ritz step on the full operator. Same graph, approximate eigenvectors.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import eigsh
from scipy.spatial import Delaunay, QhullError, cKDTree

from gsffs.errors import InputError

_DENSE_EIG_NODES = 1500  # below this, a dense eigh is faster and exact
_MIN_COMPONENT_FRAC = 1e-3  # components below max(this * N, _MIN_COMPONENT_SIZE) join others
_MIN_COMPONENT_SIZE = 5


# --- k-means ---------------------------------------------------------------------------------
def _sq_dists(x: np.ndarray, c: np.ndarray, xx: np.ndarray | None = None) -> np.ndarray:
    xx = (x * x).sum(1) if xx is None else xx
    d = xx[:, None] - 2.0 * x @ c.T + (c * c).sum(1)[None, :]
    return np.maximum(d, 0.0)


def kmeans(
    x: np.ndarray, k: int, seed: int = 0, n_init: int = 3, max_iter: int = 100, tol: float = 1e-6
) -> np.ndarray:
    """k-means++ seeding + Lloyd iterations on rows of x [N, F] -> labels [N] (int64).

    Deterministic for a seed; the best of ``n_init`` runs (lowest inertia) wins. A cluster
    that empties is re-seeded at the point farthest from its center.
    """
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if k <= 0:
        raise InputError(f"k must be >= 1, got {k}")
    if n <= k:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    xx = (x * x).sum(1)
    best_labels, best_inertia = None, np.inf
    for _ in range(n_init):
        # k-means++ seeding.
        centers = np.empty((k, x.shape[1]))
        centers[0] = x[rng.integers(n)]
        d2 = _sq_dists(x, centers[:1], xx)[:, 0]
        for c in range(1, k):
            total = d2.sum()
            idx = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
            centers[c] = x[idx]
            d2 = np.minimum(d2, _sq_dists(x, centers[c : c + 1], xx)[:, 0])
        prev = np.inf
        for _ in range(max_iter):
            dist = _sq_dists(x, centers, xx)
            labels = dist.argmin(1)
            dmin = dist[np.arange(n), labels]
            inertia = dmin.sum()
            counts = np.bincount(labels, minlength=k)
            sums = np.zeros_like(centers)
            np.add.at(sums, labels, x)
            empty = np.flatnonzero(counts == 0)
            centers = sums / np.maximum(counts, 1)[:, None]
            for e in empty:  # re-seed far away; mark that point taken
                far = int(dmin.argmax())
                centers[e] = x[far]
                dmin[far] = 0.0
            if len(empty) == 0 and prev - inertia <= tol * max(prev, 1e-300):
                break
            prev = inertia
        dist = _sq_dists(x, centers, xx)
        labels = dist.argmin(1)
        inertia = dist[np.arange(n), labels].sum()
        if inertia < best_inertia:
            best_labels, best_inertia = labels, inertia
    return best_labels.astype(np.int64)


# --- graph -----------------------------------------------------------------------------------
def _knn_edges(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    k = min(k + 1, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    i = np.repeat(np.arange(len(points)), k - 1)
    j = idx[:, 1:].reshape(-1)
    return i, j


def delaunay_edges(points: np.ndarray, knn_fallback: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (i < j) of the Delaunay graph of points [N, 3].

    Falls back to a kNN graph where qhull fails (flat or tiny input); points qhull leaves out
    (duplicates) get edges to their 3 nearest neighbours.
    """
    n = len(points)
    try:
        if n < 5:
            raise QhullError("too few points")
        simplices = Delaunay(points).simplices.astype(np.int64)
        pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
        i = np.concatenate([simplices[:, a] for a, _ in pairs])
        j = np.concatenate([simplices[:, b] for _, b in pairs])
        used = np.zeros(n, bool)
        used[simplices.reshape(-1)] = True
        lost = np.flatnonzero(~used)
        if len(lost):
            _, nb = cKDTree(points[used]).query(points[lost], k=min(3, int(used.sum())))
            nb = np.flatnonzero(used)[nb.reshape(len(lost), -1)]
            i = np.concatenate([i, np.repeat(lost, nb.shape[1])])
            j = np.concatenate([j, nb.reshape(-1)])
    except QhullError:
        i, j = _knn_edges(points, knn_fallback)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    keep = lo != hi
    key = np.unique(lo[keep] * n + hi[keep])
    return key // n, key % n


def delaunay_affinity(points: np.ndarray) -> sp.csr_matrix:
    """Symmetric sparse W with W_ij = exp(-d_ij^2 / sigma^2) on Delaunay edges, sigma = median
    edge length; exactly-zero (underflowed) weights are dropped."""
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    i, j = delaunay_edges(points)
    if len(i) == 0:
        return sp.csr_matrix((n, n))
    d2 = ((points[i] - points[j]) ** 2).sum(1)
    sigma2 = float(np.median(np.sqrt(d2))) ** 2
    if sigma2 <= 0:  # most edges between coincident points: any positive scale works
        sigma2 = float(d2.max()) or 1.0
    w = np.exp(-d2 / sigma2)
    keep = w > 0
    i, j, w = i[keep], j[keep], w[keep]
    w_all = np.concatenate([w, w])
    return sp.csr_matrix((w_all, (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))


# --- spectral embedding ----------------------------------------------------------------------
def _normalized_adjacency(w: sp.csr_matrix) -> tuple[sp.csr_matrix, np.ndarray]:
    deg = np.asarray(w.sum(1)).ravel()
    dis = 1.0 / np.sqrt(np.maximum(deg, 1e-300))
    return (sp.diags(dis) @ w @ sp.diags(dis)).tocsr(), deg


def _top_eigvecs(a: sp.csr_matrix, k: int, seed: int, tol: float) -> np.ndarray:
    """Eigenvectors of the k largest eigenvalues of 2I - L_sym = I + A (A = D^-1/2 W D^-1/2)."""
    n = a.shape[0]
    m = sp.identity(n, format="csr") + a
    if n <= max(_DENSE_EIG_NODES, k + 2):
        vals, vecs = np.linalg.eigh(m.toarray())
        return vecs[:, np.argsort(vals)[::-1][:k]]
    v0 = np.random.default_rng(seed).random(n)  # ARPACK's own start vector is not seeded
    vals, vecs = eigsh(m, k=k, which="LA", tol=tol, v0=v0)
    return vecs[:, np.argsort(vals)[::-1]]


def spectral_embedding(
    w: sp.csr_matrix,
    k: int,
    points: np.ndarray,
    seed: int = 0,
    tol: float = 1e-4,
    max_exact_nodes: int = 5000,
    n_smooth: int = 10,
    n_extra: int = 8,
) -> np.ndarray:
    """The k smallest eigenvectors of L_sym of a connected graph W -> [n, k] (not normalised).

    Above ``max_exact_nodes`` nodes: coarse-graph solve + prolongation + smoothing +
    Rayleigh-Ritz (module docstring).
    """
    n = w.shape[0]
    a, deg = _normalized_adjacency(w)
    if n <= max_exact_nodes:
        return _top_eigvecs(a, k, seed, tol)
    rng = np.random.default_rng(seed)
    m = max(max_exact_nodes, 4 * (k + n_extra))
    seeds = np.sort(rng.choice(n, size=m, replace=False))
    _, agg = cKDTree(points[seeds]).query(points)
    p = sp.csr_matrix((np.ones(n), (np.arange(n), agg)), shape=(n, m))
    w_c = (p.T @ w @ p).tocsr()
    a_c, deg_c = _normalized_adjacency(w_c)
    kk = min(k + n_extra, m - 2)
    y_c = _top_eigvecs(a_c, kk, seed, tol)
    # Coarse y = D_c^1/2 f; prolong the function f, then back to the fine D^1/2-scaled space.
    f = p @ (y_c / np.sqrt(np.maximum(deg_c, 1e-300))[:, None])
    y = f * np.sqrt(deg)[:, None]
    for _ in range(n_smooth):  # lazy walk (I + A)/2 damps the high frequencies prolongation adds
        y = 0.5 * (y + a @ y)
    q = _orthonormal_columns(y)
    vals, vecs = np.linalg.eigh(q.T @ (a @ q))  # Rayleigh-Ritz on the full operator
    return (q @ vecs)[:, np.argsort(vals)[::-1][:k]]


def _orthonormal_columns(y: np.ndarray) -> np.ndarray:
    """Orthonormal basis of span(y) via the Gram matrix (a Householder QR of [100k, 42] costs
    ~1.5 s here; this ~0.1 s). Twice, for accuracy; near-dependent directions are dropped."""
    for _ in range(2):
        vals, vecs = np.linalg.eigh(y.T @ y)
        keep = vals > vals.max() * 1e-12
        y = y @ (vecs[:, keep] / np.sqrt(vals[keep]))
    return y


def _allocate(sizes: np.ndarray, k: int) -> np.ndarray:
    """Split k clusters over components in proportion to size, >= 1 each, <= size each."""
    alloc = np.ones(len(sizes), dtype=np.int64)
    for _ in range(k - len(sizes)):
        room = alloc < sizes
        if not room.any():
            break
        score = np.where(room, sizes / alloc, -1.0)  # D'Hondt: largest size per cluster first
        alloc[int(score.argmax())] += 1
    return alloc


def cluster_points(
    points: np.ndarray | torch.Tensor,
    k: int,
    method: str = "spectral",
    seed: int = 0,
    tol: float = 1e-4,
    max_exact_nodes: int = 5000,
) -> np.ndarray:
    """Cluster Gaussian centers [N, 3] into k groups -> labels [N] (int64 in [0, k)).

    ``method`` "spectral" (paper: Delaunay graph + normalised Laplacian + NJW + k-means) or
    "kmeans" (ablation: k-means on the positions). Deterministic for a seed.
    """
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"need a non-empty [N, 3] point array, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise InputError("points contain NaN or Inf")
    if k < 1:
        raise InputError(f"number of clusters must be >= 1, got {k}")
    n = len(points)
    if n <= k:
        return np.arange(n, dtype=np.int64)
    if method == "kmeans":
        return kmeans(points, k, seed=seed)
    if method != "spectral":
        raise ValueError(f"method must be 'spectral' or 'kmeans', got {method!r}")
    uniq, inverse = np.unique(points, axis=0, return_inverse=True)
    if len(uniq) < n:
        if len(uniq) <= k:
            return inverse.reshape(-1).astype(np.int64)
        labels_u = cluster_points(uniq, k, method, seed, tol, max_exact_nodes)
        return labels_u[inverse.reshape(-1)]

    w = delaunay_affinity(points)
    n_comp, comp = connected_components(w, directed=False)
    sizes = np.bincount(comp, minlength=n_comp)
    order = np.argsort(-sizes, kind="stable")
    major = [
        c for c in order[:k] if sizes[c] >= max(_MIN_COMPONENT_FRAC * n, _MIN_COMPONENT_SIZE)
    ] or [order[0]]
    alloc = _allocate(sizes[major], k)
    labels = np.full(n, -1, dtype=np.int64)
    next_label = 0
    for c, kc in zip(major, alloc, strict=True):
        idx = np.flatnonzero(comp == c)
        if kc == 1:
            labels[idx] = next_label
        else:
            sub = w[idx][:, idx].tocsr()
            emb = spectral_embedding(
                sub, int(kc), points[idx], seed=seed, tol=tol, max_exact_nodes=max_exact_nodes
            )
            emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)  # NJW
            labels[idx] = next_label + kmeans(emb, int(kc), seed=seed)
        next_label += int(kc)
    rest = labels < 0
    if rest.any():
        done = np.flatnonzero(~rest)
        _, nb = cKDTree(points[done]).query(points[rest])
        labels[rest] = labels[done[nb]]
    return labels


# --- prototypes ------------------------------------------------------------------------------
class Prototypes:
    """K prototype features [K, D] and one cluster label per Gaussian [N].

    Prototypes are L2-normalised (``normalize=True``): the paper compares them by dot products
    with tau = 0.05 against L2-normalised encoder features, so they live on the same sphere.
    """

    def __init__(self, features: torch.Tensor, labels: torch.Tensor, normalize: bool = True):
        if features.ndim != 2:
            raise InputError(f"prototypes must be [K, D], got {tuple(features.shape)}")
        labels = torch.as_tensor(labels, dtype=torch.int64)
        if labels.ndim != 1 or (
            len(labels) and (labels.min() < 0 or labels.max() >= len(features))
        ):
            raise InputError(f"labels must be a [N] vector in [0, {len(features)})")
        self.normalize = normalize
        self.features = self._norm(features.detach().float())
        self.labels = labels.to(self.features.device)

    @property
    def k(self) -> int:
        return self.features.shape[0]

    def _norm(self, p: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.normalize(p, dim=-1) if self.normalize else p

    @staticmethod
    def _cluster_means(
        features: torch.Tensor, labels: torch.Tensor, k: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        f = features.detach().float()
        lab = labels.to(f.device)
        sums = torch.zeros(k, f.shape[1], dtype=f.dtype, device=f.device).index_add_(0, lab, f)
        counts = torch.bincount(lab, minlength=k)
        return sums / counts.clamp(min=1)[:, None].to(f.dtype), counts

    @classmethod
    def from_clusters(
        cls,
        features: torch.Tensor,
        labels: torch.Tensor | np.ndarray,
        k: int,
        normalize: bool = True,
        seed: int = 0,
    ) -> Prototypes:
        """p_k = mean feature of cluster k. An empty cluster gets a random (seeded) unit
        vector, so that all K prototypes stay distinct and usable in the losses."""
        labels = torch.as_tensor(np.asarray(labels), dtype=torch.int64)
        if features.ndim != 2 or len(features) != len(labels):
            raise InputError(
                f"features [N, D] and labels [N] disagree: {tuple(features.shape)} vs "
                f"{tuple(labels.shape)}"
            )
        means, counts = cls._cluster_means(features, labels, k)
        empty = counts == 0
        if empty.any():
            g = torch.Generator().manual_seed(seed)
            rand = torch.randn(int(empty.sum()), means.shape[1], generator=g)
            means[empty] = torch.nn.functional.normalize(rand, dim=-1).to(means)
        return cls(means, labels, normalize=normalize)

    @classmethod
    def from_gaussians(
        cls,
        means: torch.Tensor | np.ndarray,
        features: torch.Tensor,
        k: int,
        method: str = "spectral",
        seed: int = 0,
        normalize: bool = True,
    ) -> Prototypes:
        """Cluster the centers, then prototypes from the features (algorithm 1, line 2)."""
        labels = cluster_points(means, k, method=method, seed=seed)
        return cls.from_clusters(features, labels, k, normalize=normalize, seed=seed)

    @torch.no_grad()
    def ema_update(
        self, features: torch.Tensor, alpha: float = 0.9995, labels: torch.Tensor | None = None
    ) -> None:
        """p_k <- alpha p_k + (1 - alpha) mean_{i in k} g_i, then renormalised (if normalize).

        Uses the stored (spatial) labels unless ``labels`` is given; an empty cluster keeps its
        prototype unchanged.
        """
        labels = self.labels if labels is None else torch.as_tensor(labels, dtype=torch.int64)
        if len(features) != len(labels):
            raise InputError(f"{len(features)} features for {len(labels)} labels")
        means, counts = self._cluster_means(features, labels, self.k)
        means = means.to(self.features)
        upd = alpha * self.features + (1.0 - alpha) * means
        self.features = torch.where(
            (counts > 0)[:, None].to(upd.device), self._norm(upd), self.features
        )

    def relabel(
        self,
        new_means: torch.Tensor | np.ndarray,
        old_means: torch.Tensor | np.ndarray,
        old_labels: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor:
        """After densification/pruning: each new Gaussian takes the label of its nearest old
        Gaussian (KD-tree). Updates and returns ``self.labels``."""
        old_labels = self.labels if old_labels is None else old_labels
        old_labels = torch.as_tensor(np.asarray(torch.as_tensor(old_labels).cpu()))
        old = _np(old_means)
        if len(old) != len(old_labels) or len(old) == 0:
            raise InputError(f"{len(old)} old means for {len(old_labels)} old labels")
        _, nb = cKDTree(old).query(_np(new_means))
        self.labels = old_labels[torch.from_numpy(nb)].to(torch.int64).to(self.features.device)
        return self.labels

    def recluster(
        self,
        means: torch.Tensor | np.ndarray,
        features: torch.Tensor | None = None,
        method: str = "spectral",
        seed: int = 0,
    ) -> torch.Tensor:
        """Rerun the clustering on new centers; rebuild the prototypes if features are given
        (else keep them: cluster ids of a new clustering do not match the old ones, so the
        caller should pass features). Returns the new labels."""
        labels = torch.from_numpy(cluster_points(means, self.k, method=method, seed=seed))
        if features is not None:
            fresh = Prototypes.from_clusters(features, labels, self.k, self.normalize, seed)
            self.features = fresh.features
        self.labels = labels.to(self.features.device)
        return self.labels

    def soft_assign(self, features: torch.Tensor, temperature: float | None = None) -> torch.Tensor:
        """l_ik = softmax_k(g_i . p_k / T) [N, K]; the paper's formula has no temperature
        (T = None means 1). Differentiable in the features, not in the prototypes."""
        logits = features @ self.features.to(features).T
        if temperature is not None:
            logits = logits / temperature
        return torch.softmax(logits, dim=-1)

    def hard_labels(self, features: torch.Tensor) -> torch.Tensor:
        """k* = argmax_k g_i . p_k [N] (what the privacy-preserving model stores)."""
        return (features.detach() @ self.features.to(features).T).argmax(-1)

    def tensors(self, prefix: str = "prototypes.") -> dict[str, torch.Tensor]:
        return {
            f"{prefix}features": self.features.detach().contiguous(),
            f"{prefix}labels": self.labels.detach().contiguous(),
        }

    @classmethod
    def from_tensors(
        cls, tensors: dict[str, torch.Tensor], prefix: str = "prototypes.", normalize: bool = True
    ) -> Prototypes:
        try:
            features, labels = tensors[f"{prefix}features"], tensors[f"{prefix}labels"]
        except KeyError as exc:
            raise InputError(f"checkpoint lacks prototype tensor {exc}") from None
        protos = cls(features, labels, normalize)
        protos.features = features.detach().float().clone()  # bit-exact, no renormalisation
        return protos


def _np(x: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)
