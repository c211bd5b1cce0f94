"""A structure-based localization baseline, as hloc users run it (``localize_sfm``).

Mapping side (``build_structure_map``): RootSIFT keypoints of every mapping image at the
scene's working resolution, triangulated into 3D points with the known mapping poses
(``gsffs.data.triangulate``), keeping which keypoint observes which point.

Query side (``localize_structure``): RootSIFT at the same resolution, ratio-test matching to the
top-k retrieved mapping images (the thumbnail retrieval of the gsffs pipeline, any retriever
with ``Localizer.retrieve``'s signature, or an hloc pairs file), 2D-3D correspondences through
the matched mapping keypoints' points, then LO-RANSAC PnP with non-linear refinement
(``pycolmap.estimate_and_refine_absolute_pose``, pinhole camera). When that fails (too few
inliers) the query gets the pose of its top retrieved image and status "failed", as hloc does.

Conventions: gsffs and COLMAP agree (world-to-camera, OpenCV axes, pixel centers at +0.5), so
pycolmap's ``cam_from_world`` is taken as it is, through its 3x4 matrix (never through its
quaternion, which pycolmap stores x, y, z, w).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gsffs.data.scene import Scene
from gsffs.data.triangulate import Features, SfmOptions, extract, match, triangulate_scene
from gsffs.errors import InputError
from gsffs.localize.retrieval import thumbnail_descriptor, top_k

# image [H, W, 3] in [0, 1], k -> scene indices of the k most similar mapping images, best first
Retriever = Callable[[np.ndarray, int], list[int]]


@dataclass(frozen=True)
class StructureConfig:
    """Knobs of the baseline; pixel values are at the feature (working) resolution."""

    top_k: int = 10  # retrieved mapping images matched per query
    max_size: int | None = None  # long side features are extracted at; None = working res
    max_features: int = 4000
    ratio: float = 0.8  # Lowe's ratio test (mutual nearest neighbours)
    ransac_px: float = 4.0  # RANSAC inlier threshold (hloc: 12 px at ~1000-2000 px images)
    min_inliers: int = 10  # fewer PnP inliers than this: fall back to retrieval ("failed")
    seed: int = 0  # RANSAC seed, for reproducible runs


@dataclass
class StructureMap:
    """Mapping images' keypoints and the 3D point each keypoint observes (-1: none)."""

    mapping: list[int]  # scene indices
    features: dict[int, Features]
    point_of: dict[int, np.ndarray]  # scene index -> [K] int64 point id per keypoint, or -1
    points: np.ndarray  # [P, 3] world
    descriptors: np.ndarray  # [len(mapping), D] thumbnail retrieval database
    stats: dict  # triangulation stats, plus build seconds


@dataclass
class StructureResult:
    """One query: its pose (world-to-camera, OpenCV) and how it was found."""

    index: int
    name: str
    w2c: np.ndarray
    status: str  # "ok" | "failed" (then w2c is the top retrieved image's pose)
    num_matches: int  # 2D-3D correspondences fed to PnP
    num_inliers: int
    seconds: float
    retrieved: list[str]
    reason: str = ""
    inliers: dict = field(default_factory=dict, repr=False)  # "xy", "xyz" of the PnP inliers

    def record(self) -> dict:
        """JSON-able summary (what a pose file's sidecar .json holds per query)."""
        return {
            "name": self.name,
            "status": self.status,
            "reason": self.reason,
            "seconds": self.seconds,
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "retrieved": self.retrieved,
        }


def _max_size(scene: Scene, indices: list[int], cfg: StructureConfig) -> int:
    if cfg.max_size is not None:
        return int(cfg.max_size)
    return max(max(scene.cameras[i].width, scene.cameras[i].height) for i in indices)


def build_structure_map(scene: Scene, cfg: StructureConfig | None = None) -> StructureMap:
    """Features, triangulated points and retrieval descriptors of the scene's mapping images."""
    cfg = cfg or StructureConfig()
    t0 = time.perf_counter()
    mapping = scene.split("mapping")
    if len(mapping) < 2:
        raise InputError(
            f"the structure baseline needs a mapping split of >= 2 images, got {len(mapping)}",
            scene.source.get("path"),
        )
    size = _max_size(scene, mapping, cfg)
    feats = [extract(scene, i, size, cfg.max_features) for i in mapping]
    opts = SfmOptions(max_size=size, max_features=cfg.max_features, ratio=cfg.ratio)
    sfm = triangulate_scene(scene, mapping, opts, features=feats)
    obs = sfm.observations
    point_of = {}
    for i, f in zip(mapping, feats, strict=True):
        lookup = np.full(len(f.xy), -1, dtype=np.int64)
        mine = obs.image_index == i
        lookup[obs.keypoint_index[mine]] = obs.point_index[mine]
        point_of[i] = lookup
    db = np.stack([thumbnail_descriptor(scene.load_image(i)) for i in mapping])
    stats = {**sfm.stats, "num_observations": len(obs.point_index)}
    stats["build_seconds"] = time.perf_counter() - t0
    return StructureMap(
        mapping, dict(zip(mapping, feats, strict=True)), point_of, sfm.points, db, stats
    )


def _retrieved(
    scene: Scene,
    smap: StructureMap,
    i: int,
    image: np.ndarray,
    k: int,
    pairs: dict[str, list[str]] | None,
    retrieve: Retriever | None,
) -> list[int]:
    name = scene.names[i]
    if pairs is not None:
        if name not in pairs:
            raise InputError(f"the pairs file has no database image for query {name!r}")
        out = [scene.index(n) for n in pairs[name][:k]]
    elif retrieve is not None:
        out = list(retrieve(image, k))
    else:
        out = [
            smap.mapping[j]
            for j in top_k(thumbnail_descriptor(image)[None], smap.descriptors, k)[0]
        ]
    unknown = [scene.names[j] for j in out if j not in smap.features]
    if unknown:
        raise InputError(f"query {name!r}: retrieved images {unknown[:3]} are not mapping images")
    if not out:
        raise InputError(f"query {name!r}: retrieval returned no mapping image")
    return out


def correspondences(
    query: Features, smap: StructureMap, db: list[int], ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """(query keypoint index [M], point index [M]): matches to ``db`` images that have a point.

    A query keypoint may reach several points (through different images), as in hloc; the same
    (keypoint, point) pair reached through two images counts once.
    """
    pairs = []
    for j in db:
        m = match(query.desc, smap.features[j].desc, ratio)
        if len(m) == 0:
            continue
        pid = smap.point_of[j][m[:, 1]]
        has = pid >= 0
        pairs.append(np.stack([m[has, 0], pid[has]], 1))
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    uniq = np.unique(np.concatenate(pairs).astype(np.int64), axis=0)
    return uniq[:, 0], uniq[:, 1]


def absolute_pose(
    xy: np.ndarray, xyz: np.ndarray, camera, cfg: StructureConfig
) -> tuple[np.ndarray | None, np.ndarray]:
    """(world-to-camera 4x4 or None, inlier mask) by LO-RANSAC PnP + refinement (pycolmap).

    ``camera`` is a gsffs ``PinholeCamera`` of the image ``xy`` (pixels, centers at +0.5) lie in.
    """
    import pycolmap

    if len(xy) < 4:  # below the minimal P3P sample plus one to verify
        return None, np.zeros(len(xy), bool)
    cam = pycolmap.Camera(
        model="PINHOLE",
        width=camera.width,
        height=camera.height,
        params=[camera.fx, camera.fy, camera.cx, camera.cy],
    )
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = cfg.ransac_px
    est.ransac.random_seed = cfg.seed
    ret = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(xy, np.float64), np.ascontiguousarray(xyz, np.float64), cam, est
    )
    if ret is None:
        return None, np.zeros(len(xy), bool)
    w2c = np.eye(4)
    w2c[:3, :] = ret["cam_from_world"].matrix()  # COLMAP cam_from_world = gsffs w2c
    return w2c, np.asarray(ret["inlier_mask"], bool)


def localize_one(
    scene: Scene,
    smap: StructureMap,
    i: int,
    cfg: StructureConfig,
    pairs: dict[str, list[str]] | None = None,
    retrieve: Retriever | None = None,
) -> StructureResult:
    """Localize query image i of ``scene`` against the structure map."""
    t0 = time.perf_counter()
    image = scene.load_image(i)
    db = _retrieved(scene, smap, i, image, cfg.top_k, pairs, retrieve)
    size = _max_size(scene, [i], cfg)
    query = extract(scene, i, size, cfg.max_features)
    kp, pid = correspondences(query, smap, db, cfg.ratio)
    xy, xyz = query.xy[kp], smap.points[pid]
    w2c, inl = absolute_pose(xy, xyz, query.camera, cfg)
    n_inl = int(inl.sum())
    status, reason = "ok", ""
    if w2c is None or n_inl < cfg.min_inliers or not np.all(np.isfinite(w2c)):
        # hloc's fallback: the pose of the best retrieved image.
        status = "failed"
        reason = (
            f"PnP found no pose from {len(kp)} matches"
            if w2c is None
            else f"too few PnP inliers ({n_inl} < {cfg.min_inliers})"
        )
        w2c = scene.w2c[db[0]].copy()
    return StructureResult(
        index=i,
        name=scene.names[i],
        w2c=w2c,
        status=status,
        num_matches=len(kp),
        num_inliers=n_inl,
        seconds=time.perf_counter() - t0,
        retrieved=[scene.names[j] for j in db],
        reason=reason,
        inliers={"xy": xy[inl], "xyz": xyz[inl], "camera": query.camera},
    )


def localize_structure(
    scene: Scene,
    query_indices: list[int],
    config: StructureConfig | None = None,
    pairs: dict[str, list[str]] | None = None,
    retrieve: Retriever | None = None,
    structure_map: StructureMap | None = None,
    progress: bool = False,
) -> list[StructureResult]:
    """Localize the queries by SIFT matching to retrieved mapping images and PnP.

    ``pairs``: an hloc pairs file read with ``retrieval.read_pairs`` (first ``top_k`` used);
    else ``retrieve`` (e.g. ``Localizer.retrieve``, the encoder retrieval of a trained model);
    else the model-free thumbnail retrieval. ``structure_map``: reuse a built map.
    """
    cfg = config or StructureConfig()
    smap = structure_map or build_structure_map(scene, cfg)
    out = []
    for k, i in enumerate(query_indices, 1):
        res = localize_one(scene, smap, i, cfg, pairs, retrieve)
        out.append(res)
        if progress:
            print(
                f"[structure] {k}/{len(query_indices)} {res.name}: {res.status}, "
                f"{res.num_inliers}/{res.num_matches} inliers, {res.seconds:.2f} s",
                file=sys.stderr,
                flush=True,
            )
    return out
