"""SfM points for scenes that come without any, from the mapping images and their known poses.

SIFT (OpenCV, RootSIFT descriptors) at a working resolution -> mutual ratio-test matching among
the k nearest views (camera center distance, optical axes within 60 degrees) -> epipolar check
with the known poses -> multi-view tracks (connected components, tracks seeing one image twice
are dropped) -> DLT + Gauss-Newton refinement with the poses fixed -> reprojection-error,
cheirality and triangulation-angle filtering. Cached as ``sfm_points.npz`` in a cache folder,
keyed by a hash of the inputs, written atomically. ``triangulate_scene`` also returns the
observations (which mapping keypoint sees which point) for structure-based localization; the
cache keeps points and colours only.

``two_view_check`` is the convention test: matches verified by a pose-free RANSAC fundamental
matrix, triangulated with the loaded poses; wrong conventions give large reprojection errors or
points behind the cameras.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from gsffs.atomic import atomic_open
from gsffs.data.scene import Scene
from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera, camera_center

CACHE_NAME = "sfm_points.npz"
_CACHE_VERSION = 1


@dataclass(frozen=True)
class SfmOptions:
    """Knobs of the point triangulation (all part of the cache key)."""

    max_size: int = 640  # long side of the images features are extracted from
    max_features: int = 4000
    neighbours: int = 5
    max_axis_angle_deg: float = 60.0
    ratio: float = 0.8
    epipolar_px: float = 2.0
    max_reproj_px: float = 2.0
    min_angle_deg: float = 1.5
    gn_iterations: int = 5


@dataclass
class Features:
    xy: np.ndarray  # [K, 2] pixels, COLMAP convention (pixel centers at +0.5)
    desc: np.ndarray  # [K, 128] float32 RootSIFT
    rgb: np.ndarray  # [K, 3] uint8 colour under each keypoint
    camera: PinholeCamera


def extract(scene: Scene, i: int, max_size: int, max_features: int) -> Features:
    """SIFT keypoints of image i at (at most) ``max_size`` long side."""
    img = scene.load_image(i)
    cam = scene.cameras[i]
    s = min(1.0, max_size / max(cam.width, cam.height))
    if s < 1.0:
        w, h = round(cam.width * s), round(cam.height * s)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        cam = cam.scaled(w, h)
    rgb8 = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    gray = cv2.cvtColor(rgb8, cv2.COLOR_RGB2GRAY)
    kps, desc = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return Features(
            np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros((0, 3), np.uint8), cam
        )
    xy = np.array([k.pt for k in kps], dtype=np.float64) + 0.5
    desc = desc / np.maximum(desc.sum(1, keepdims=True), 1e-8)
    desc = np.sqrt(desc).astype(np.float32)  # RootSIFT: Hellinger kernel, better matches
    ij = np.clip(xy - 0.5, 0, [cam.width - 1, cam.height - 1]).round().astype(int)
    return Features(xy, desc, rgb8[ij[:, 1], ij[:, 0]], cam)


def match(d1: np.ndarray, d2: np.ndarray, ratio: float) -> np.ndarray:
    """[M, 2] mutual nearest neighbours passing Lowe's ratio test."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), dtype=int)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(d1, d2, k=2)
    nn12 = np.array([m[0].trainIdx for m in fwd])
    ok = np.array([m[0].distance < ratio * m[1].distance for m in fwd])
    nn21 = np.array([m[0].trainIdx for m in bf.knnMatch(d2, d1, k=1)])
    idx1 = np.nonzero(ok & (nn21[nn12] == np.arange(len(d1))))[0]
    return np.stack([idx1, nn12[idx1]], 1)


def fundamental(cam1: PinholeCamera, w2c1: np.ndarray, cam2: PinholeCamera, w2c2: np.ndarray):
    """F with x2^T F x1 = 0 (pixel coordinates) from known poses."""
    rel = w2c2 @ np.linalg.inv(w2c1)
    r, t = rel[:3, :3], rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(cam2.K).T @ tx @ r @ np.linalg.inv(cam1.K)


def sampson_px(f: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Sampson distance (pixels) of correspondences to the epipolar geometry F."""
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    fx1, ftx2 = h1 @ f.T, h2 @ f
    num = np.einsum("ni,ni->n", h2, fx1) ** 2
    den = fx1[:, 0] ** 2 + fx1[:, 1] ** 2 + ftx2[:, 0] ** 2 + ftx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def _projections(cams: list[PinholeCamera], w2cs: np.ndarray) -> np.ndarray:
    """[N, 3, 4] pixel projection matrices K [R | t]."""
    return np.stack([c.K @ w[:3, :] for c, w in zip(cams, w2cs, strict=True)])


def triangulate_tracks(
    proj: np.ndarray,
    track: np.ndarray,
    img: np.ndarray,
    xy: np.ndarray,
    n_tracks: int,
    iterations: int = 5,
) -> np.ndarray:
    """[T, 3] points from observations (track id, image id, pixel): DLT, then Gauss-Newton.

    The DLT rows are scaled per observation so every view weighs alike; Gauss-Newton on the
    pixel reprojection error with the cameras fixed then removes the algebraic bias.
    """
    p = proj[img]  # [M, 3, 4]
    rows = np.concatenate(
        [xy[:, :1] * p[:, 2] - p[:, 0], xy[:, 1:2] * p[:, 2] - p[:, 1]], 0
    )  # [2M, 4]
    rows /= np.linalg.norm(rows, axis=1, keepdims=True) + 1e-12
    tr = np.concatenate([track, track])
    ata = np.zeros((n_tracks, 4, 4))
    np.add.at(ata, tr, rows[:, :, None] * rows[:, None, :])
    _, vecs = np.linalg.eigh(ata)
    hom = vecs[:, :, 0]
    w = np.where(np.abs(hom[:, 3]) < 1e-12, 1e-12, hom[:, 3])
    x = hom[:, :3] / w[:, None]
    for _ in range(iterations):
        xh = np.c_[x[track], np.ones(len(track))]
        q = np.einsum("mij,mj->mi", p, xh)  # [M, 3]
        z = np.where(np.abs(q[:, 2]) < 1e-9, 1e-9, q[:, 2])
        uv = q[:, :2] / z[:, None]
        res = uv - xy
        # d(uv)/dX = (P[:2,:3] - uv P[2,:3]) / z
        jac = (p[:, :2, :3] - uv[:, :, None] * p[:, 2:3, :3]) / z[:, None, None]
        jtj = np.zeros((n_tracks, 3, 3))
        jtr = np.zeros((n_tracks, 3))
        np.add.at(jtj, track, np.einsum("mki,mkj->mij", jac, jac))
        np.add.at(jtr, track, np.einsum("mki,mk->mi", jac, res))
        jtj += 1e-9 * np.eye(3) * (np.trace(jtj, axis1=1, axis2=2)[:, None, None] + 1e-12)
        x = x - np.linalg.solve(jtj, jtr[..., None])[..., 0]
    return x


def reprojection(proj: np.ndarray, x: np.ndarray, img: np.ndarray, xy: np.ndarray):
    """(pixel error, depth) of each observation of point x[m] in image img[m]."""
    q = np.einsum("mij,mj->mi", proj[img], np.c_[x, np.ones(len(x))])
    z = q[:, 2]
    uv = q[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
    return np.linalg.norm(uv - xy, axis=1), z


def neighbour_pairs(w2c: np.ndarray, k: int, max_axis_angle_deg: float) -> list[tuple[int, int]]:
    """Pairs (a < b) of each view with its k nearest views whose optical axes are close."""
    centers, axes = camera_center(w2c), w2c[:, 2, :3]
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=2)
    cos = axes @ axes.T
    dist[cos < np.cos(np.radians(max_axis_angle_deg))] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for a in range(len(w2c)):
        for b in np.argsort(dist[a])[:k]:
            if np.isfinite(dist[a, b]):
                pairs.add((min(a, int(b)), max(a, int(b))))
    return sorted(pairs)


@dataclass
class SfmObservations:
    """Which mapping keypoint sees which 3D point: one row per kept observation.

    ``keypoint_index`` indexes the ``Features`` that ``extract`` gives for that image with the
    same ``SfmOptions`` (max_size, max_features); ``xy`` is that keypoint's pixel there.
    """

    point_index: np.ndarray  # [M] int64, into SfmResult.points
    image_index: np.ndarray  # [M] int64, scene image index
    keypoint_index: np.ndarray  # [M] int64, into that image's keypoints
    xy: np.ndarray  # [M, 2] float64 pixels at the feature resolution


@dataclass
class SfmResult:
    points: np.ndarray  # [P, 3]
    colors: np.ndarray  # [P, 3] uint8
    stats: dict
    observations: SfmObservations | None = None  # not cached by ensure_points


def triangulate_scene(
    scene: Scene,
    indices: list[int] | None = None,
    options: SfmOptions | None = None,
    features: list[Features] | None = None,
) -> SfmResult:
    """Triangulate points from images ``indices`` (default: mapping) with the known poses.

    ``features``: the images' keypoints if the caller already extracted them (one per index,
    from ``extract`` with the same options), so they are not extracted twice.
    """
    o = options or SfmOptions()
    t0 = time.perf_counter()
    ids = list(scene.split("mapping") if indices is None else indices)
    if len(ids) < 2:
        raise InputError(
            f"need at least 2 mapping images to triangulate points, got {len(ids)}",
            scene.source.get("path"),
        )
    if features is not None and len(features) != len(ids):
        raise ValueError(f"got {len(features)} feature sets for {len(ids)} images")
    feats = (
        features
        if features is not None
        else [extract(scene, i, o.max_size, o.max_features) for i in ids]
    )
    cams = [f.camera for f in feats]
    w2c = scene.w2c[ids]
    proj = _projections(cams, w2c)
    offsets = np.cumsum([0] + [len(f.xy) for f in feats])
    pairs = neighbour_pairs(w2c, o.neighbours, o.max_axis_angle_deg)
    edges = []
    for a, b in pairs:
        m = match(feats[a].desc, feats[b].desc, o.ratio)
        if len(m) == 0:
            continue
        f = fundamental(cams[a], w2c[a], cams[b], w2c[b])
        keep = sampson_px(f, feats[a].xy[m[:, 0]], feats[b].xy[m[:, 1]]) < o.epipolar_px
        edges.append(np.stack([m[keep, 0] + offsets[a], m[keep, 1] + offsets[b]], 1))
    edges = np.concatenate(edges) if edges else np.zeros((0, 2), int)
    n_kp = int(offsets[-1])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_kp, n_kp))
    _, label = connected_components(graph, directed=False)
    kp_img = np.repeat(np.arange(len(ids)), np.diff(offsets))
    kp_xy = np.concatenate([f.xy for f in feats]) if n_kp else np.zeros((0, 2))
    kp_rgb = np.concatenate([f.rgb for f in feats]) if n_kp else np.zeros((0, 3), np.uint8)
    size = np.bincount(label)
    # A track must see >= 2 images, each once (two keypoints in one image = a bad merge).
    n_pairs_img = np.bincount(label * len(ids) + kp_img, minlength=len(size) * len(ids))
    consistent = n_pairs_img.reshape(len(size), len(ids)).max(1) <= 1
    good = (size >= 2) & consistent
    obs = np.nonzero(good[label])[0]
    _, track = np.unique(label[obs], return_inverse=True)
    img, xy = kp_img[obs], kp_xy[obs]
    for _ in range(2):  # triangulate, drop bad observations, triangulate the rest again
        n_t = int(track.max()) + 1 if len(track) else 0
        x = triangulate_tracks(proj, track, img, xy, n_t, o.gn_iterations)
        err, z = reprojection(proj, x[track], img, xy)
        ok = (err < o.max_reproj_px) & (z > 0)
        bad_track = np.bincount(track, weights=~ok, minlength=n_t) > 0
        ok &= np.bincount(track, weights=ok, minlength=n_t)[track] >= 2
        obs, track, img, xy = obs[ok], track[ok], img[ok], xy[ok]
        _, track = np.unique(track, return_inverse=True)
        if not bad_track.any():
            break
    n_t = int(track.max()) + 1 if len(track) else 0
    x = triangulate_tracks(proj, track, img, xy, n_t, o.gn_iterations)
    err, z = reprojection(proj, x[track], img, xy)
    # Triangulation angle: widest angle between a track's first ray and its others.
    centers = camera_center(w2c)
    rays = x[track] - centers[img]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    _, first = np.unique(track, return_index=True)  # track ids are 0..n_t-1, all present
    cosang = np.einsum("mi,mi->m", rays, rays[first[track]])
    min_cos = np.full(n_t, 1.0)
    np.minimum.at(min_cos, track, cosang)
    max_err = np.zeros(n_t)
    np.maximum.at(max_err, track, err)
    min_z = np.full(n_t, np.inf)
    np.minimum.at(min_z, track, z)
    keep = (
        (min_cos < np.cos(np.radians(o.min_angle_deg)))
        & (max_err < o.max_reproj_px)
        & (min_z > 0)
        & np.all(np.isfinite(x), axis=1)
    )
    keep_obs = keep[track]
    lengths = np.bincount(track[keep_obs], minlength=n_t)[keep]
    rgb = np.zeros((n_t, 3))
    np.add.at(rgb, track[keep_obs], kp_rgb[obs[keep_obs]].astype(np.float64))
    colors = (rgb[keep] / np.maximum(lengths[:, None], 1)).round().astype(np.uint8)
    errs = err[keep_obs]
    stats = {
        "num_points": int(keep.sum()),
        "mean_reprojection_error_px": float(errs.mean()) if len(errs) else float("nan"),
        "median_reprojection_error_px": float(np.median(errs)) if len(errs) else float("nan"),
        "mean_track_length": float(lengths.mean()) if len(lengths) else 0.0,
        "num_images": len(ids),
        "num_pairs": len(pairs),
        "resolution": sorted({f"{c.width}x{c.height}" for c in cams}),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    kept = obs[keep_obs]
    observations = SfmObservations(
        point_index=(np.cumsum(keep) - 1)[track[keep_obs]].astype(np.int64),
        image_index=np.asarray(ids, dtype=np.int64)[kp_img[kept]],
        keypoint_index=(kept - offsets[kp_img[kept]]).astype(np.int64),
        xy=kp_xy[kept],
    )
    return SfmResult(x[keep], colors, stats, observations)


def cache_key(scene: Scene, ids: list[int], o: SfmOptions) -> str:
    """The name of the cached SfM points of these images and options (changes with either)."""
    h = hashlib.sha256()
    facts = {
        "version": _CACHE_VERSION,
        "options": o.__dict__,
        "names": [scene.names[i] for i in ids],
        "cameras": [scene.cameras[i].to_dict() for i in ids],
        "distortion": [
            None if scene.distortion[i] is None else scene.distortion[i].tolist() for i in ids
        ],
        # Size and mtime identify the image files without reading them.
        "files": [
            [os.stat(scene.image_paths[i]).st_size, os.stat(scene.image_paths[i]).st_mtime_ns]
            for i in ids
        ],
    }
    h.update(json.dumps(facts, sort_keys=True).encode())
    h.update(np.ascontiguousarray(scene.w2c[ids]).tobytes())
    return h.hexdigest()


def ensure_points(scene: Scene, cache_dir: str | Path, options: SfmOptions | None = None) -> Scene:
    """The scene with SfM points: its own if it has some, else triangulated (cached)."""
    if scene.points is not None and len(scene.points) > 0:
        return scene
    o = options or SfmOptions()
    ids = scene.split("mapping")
    key = cache_key(scene, ids, o)
    path = Path(cache_dir) / CACHE_NAME
    if path.is_file():
        try:
            with np.load(path) as z:
                if str(z["key"]) == key:
                    stats = json.loads(str(z["stats"]))
                    return scene.with_points(
                        z["points"],
                        z["colors"],
                        points_from="triangulated",
                        sfm={**stats, "cache": "hit", "cache_path": str(path)},
                    )
        except (OSError, KeyError, ValueError):
            pass  # unreadable or stale cache: recompute and overwrite
    res = triangulate_scene(scene, ids, o)
    with atomic_open(path) as f:
        np.savez(f, key=key, points=res.points, colors=res.colors, stats=json.dumps(res.stats))
    return scene.with_points(
        res.points,
        res.colors,
        points_from="triangulated",
        sfm={**res.stats, "cache": "miss", "cache_path": str(path)},
    )


def two_view_check(
    scene: Scene, i: int, j: int, w2c: np.ndarray | None = None, max_size: int = 640
) -> dict:
    """Triangulate pose-free RANSAC-verified SIFT matches of views i, j with the loaded poses.

    ``w2c`` ([N, 4, 4]) replaces the scene's poses, to show a wrong convention fails.
    Returns n (matches), median_error_px, in_front (fraction with positive depth in both).
    """
    poses = scene.w2c if w2c is None else w2c
    fi, fj = (extract(scene, k, max_size, 4000) for k in (i, j))
    m = match(fi.desc, fj.desc, 0.8)
    x1, x2 = fi.xy[m[:, 0]], fj.xy[m[:, 1]]
    _, inl = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, 1.0, 0.999)
    inl = inl.ravel().astype(bool) if inl is not None else np.zeros(len(m), bool)
    x1, x2 = x1[inl], x2[inl]
    proj = _projections([fi.camera, fj.camera], poses[[i, j]])
    n = len(x1)
    track = np.r_[np.arange(n), np.arange(n)]
    img = np.r_[np.zeros(n, int), np.ones(n, int)]
    xy = np.r_[x1, x2]
    x = triangulate_tracks(proj, track, img, xy, n, iterations=0)  # pure DLT: no bias to poses
    err, z = reprojection(proj, x[track], img, xy)
    front = (z[:n] > 0) & (z[n:] > 0)
    return {
        "n": n,
        "median_error_px": float(np.median(err)) if n else float("inf"),
        "in_front": float(front.mean()) if n else 0.0,
    }
