"""The one scene type every reader returns.

Conventions (docs/method.md §4): poses are world-to-camera 4x4 float64 with OpenCV axes, as
COLMAP; intrinsics are pinhole at the *working* resolution with COLMAP's pixel-center
convention; images with a real lens distortion are undistorted to that pinhole on load.
Images, depths and masks are read lazily; readers only check that files exist and that their
header sizes agree with the intrinsics.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from gsffs.errors import InputError
from gsffs.geometry import PinholeCamera, camera_center

# Percentiles for the robust bounding box: ignore the 1% stragglers on each side.
_BOX_PERCENTILES = (1.0, 99.0)


@dataclass(frozen=True)
class DepthSpec:
    """How depth files encode metres: value * scale, with some raw values meaning 'invalid'."""

    paths: list[Path]
    scale: float = 0.001
    invalid: tuple[int, ...] = (0, 65535)
    # True when depth pixel (x, y) belongs to colour pixel (x, y) (nerfstudio depth maps, the
    # embedded room); False for raw sensor depth such as 7-Scenes' (another camera).
    registered: bool = True


@dataclass(eq=False)  # arrays inside: compare fields explicitly, not with ==
class Scene:
    """A posed image collection at a working resolution.

    ``cameras[i]`` is the pinhole camera of ``load_image(i)`` (working resolution);
    ``native_cameras[i]`` the same camera at the file's resolution; ``distortion[i]`` the
    OpenCV coefficients (k1, k2, p1, p2) removed on load, or None.
    """

    names: list[str]
    image_paths: list[Path]
    cameras: list[PinholeCamera]
    w2c: np.ndarray  # [N, 4, 4] float64, world-to-camera, OpenCV axes
    splits: dict[str, list[int]]
    source: dict
    native_cameras: list[PinholeCamera]
    distortion: list[np.ndarray | None]
    depth: DepthSpec | None = None
    mask_paths: list[Path] | None = None
    points: np.ndarray | None = None  # [P, 3] float64, world
    colors: np.ndarray | None = None  # [P, 3] uint8
    notes: list[str] = field(default_factory=list)
    _undistort_maps: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = len(self.names)
        self.w2c = np.asarray(self.w2c, dtype=np.float64).reshape(n, 4, 4)
        lists = [self.image_paths, self.cameras, self.native_cameras, self.distortion]
        if any(len(x) != n for x in lists):
            raise ValueError("Scene: per-image lists differ in length")
        if self.points is not None:
            self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
            if self.colors is None:
                self.colors = np.full((len(self.points), 3), 128, dtype=np.uint8)
            self.colors = np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def centers(self) -> np.ndarray:
        """[N, 3] camera centers in world coordinates."""
        return camera_center(self.w2c)

    @property
    def has_depth(self) -> bool:
        return self.depth is not None

    @property
    def has_masks(self) -> bool:
        return self.mask_paths is not None

    def index(self, name: str) -> int:
        """Index of the image called ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"no image named {name!r} in the scene") from None

    def split(self, name: str) -> list[int]:
        """Indices of a named split ('mapping', 'query', ...); [] if the split is absent."""
        return list(self.splits.get(name, []))

    def with_points(self, points: np.ndarray, colors: np.ndarray, **source: object) -> Scene:
        """A copy with SfM points (and extra ``source`` facts, e.g. how they were made)."""
        return dataclasses.replace(
            self,
            points=points,
            colors=colors,
            source={**self.source, **source},
            notes=list(self.notes),
            _undistort_maps=self._undistort_maps,
        )

    # ---- lazy loading -------------------------------------------------------------------

    def load_image(self, i: int) -> np.ndarray:
        """Image i as float32 [H, W, 3] in [0, 1] at the working resolution, undistorted."""
        cam, native = self.cameras[i], self.native_cameras[i]
        path = self.image_paths[i]
        try:
            with Image.open(path) as im:
                if (cam.width, cam.height) != im.size and im.format == "JPEG":
                    # DCT-domain downscaling (1/2, 1/4, 1/8): decodes fox 4x faster.
                    im.draft("RGB", (cam.width, cam.height))
                rgb = np.asarray(im.convert("RGB"))
        except OSError as e:
            raise InputError(f"cannot decode image: {e}", path) from None
        if rgb.shape[1] != cam.width or rgb.shape[0] != cam.height:
            rgb = cv2.resize(rgb, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        dist = self.distortion[i]
        if dist is not None:
            # Resize first, then undistort with the scaled K: the coefficients act on
            # normalised coordinates, so this equals undistorting at full size and resizing.
            rgb = self._undistort(rgb, cam, dist, native)
        return rgb.astype(np.float32) / 255.0

    def _undistort(
        self, img: np.ndarray, cam: PinholeCamera, dist: np.ndarray, native: PinholeCamera
    ) -> np.ndarray:
        key = (cam, tuple(float(d) for d in dist))
        maps = self._undistort_maps.get(key)
        if maps is None:
            # OpenCV puts pixel centers at integers, COLMAP at +0.5: shift the principal point.
            k = cam.K.copy()
            k[0, 2] -= 0.5
            k[1, 2] -= 0.5
            maps = cv2.initUndistortRectifyMap(
                k, np.asarray(dist, np.float64), None, k, (cam.width, cam.height), cv2.CV_32FC1
            )
            self._undistort_maps[key] = maps
        return cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def load_depth(self, i: int) -> np.ndarray:
        """Depth of image i in metres, float32 [H, W] at the working resolution, NaN = invalid.

        Resized with nearest neighbour so no value mixes valid and invalid samples.
        """
        if self.depth is None:
            raise InputError("this scene has no depth maps", self.source.get("path"))
        path = self.depth.paths[i]
        try:
            with Image.open(path) as im:
                raw = np.asarray(im)
        except OSError as e:
            raise InputError(f"cannot decode depth map: {e}", path) from None
        if raw.ndim != 2:
            raise InputError(f"depth map must be single-channel, got shape {raw.shape}", path)
        invalid = np.isin(raw, self.depth.invalid)
        depth = raw.astype(np.float32) * np.float32(self.depth.scale)
        depth[invalid] = np.nan
        cam = self.cameras[i]
        if depth.shape != (cam.height, cam.width):
            depth = cv2.resize(depth, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        return depth

    def load_mask(self, i: int) -> np.ndarray:
        """Mask of image i as bool [H, W] at the working resolution (True = use the pixel)."""
        if self.mask_paths is None:
            raise InputError("this scene has no masks", self.source.get("path"))
        path = self.mask_paths[i]
        try:
            with Image.open(path) as im:
                m = np.asarray(im.convert("L")) > 127
        except OSError as e:
            raise InputError(f"cannot decode mask: {e}", path) from None
        cam = self.cameras[i]
        if m.shape != (cam.height, cam.width):
            m = cv2.resize(
                m.astype(np.uint8), (cam.width, cam.height), interpolation=cv2.INTER_NEAREST
            ).astype(bool)
        return m

    # ---- facts --------------------------------------------------------------------------

    def scale_facts(self) -> dict:
        """Robust size of the scene in its own units.

        bbox: 1st/99th percentiles of the SfM points, or of the camera centers when there are
        no points. center: median of the points, or else the point nearest to all optical axes
        (object-centric captures), or else the median camera center. median_camera_distance:
        median distance of the camera centers to that center; translation errors on non-metric
        scenes are reported relative to it.
        """
        centers = self.centers
        if self.points is not None and len(self.points) > 0:
            lo, hi = np.percentile(self.points, _BOX_PERCENTILES, axis=0)
            center, center_from = np.median(self.points, axis=0), "points (median)"
            box_from = "points"
        else:
            lo, hi = np.percentile(centers, _BOX_PERCENTILES, axis=0)
            box_from = "camera centers"
            center = _axes_convergence(self.w2c)
            center_from = "optical axes convergence"
            if center is None:
                center, center_from = np.median(centers, axis=0), "camera centers (median)"
        dists = np.linalg.norm(centers - center, axis=1)
        return {
            "bbox_min": lo.tolist(),
            "bbox_max": hi.tolist(),
            "bbox_extent": (hi - lo).tolist(),
            "bbox_from": box_from,
            "center": center.tolist(),
            "center_from": center_from,
            "median_camera_distance": float(np.median(dists)),
        }

    def summary(self) -> dict:
        """JSON-able description: format, counts per split, resolutions, intrinsics, extras."""
        sizes: dict[str, int] = {}
        intr: dict[tuple, int] = {}
        for cam in self.cameras:
            key = f"{cam.width}x{cam.height}"
            sizes[key] = sizes.get(key, 0) + 1
            k = tuple(round(v, 3) for v in (cam.fx, cam.fy, cam.cx, cam.cy)) + (
                cam.width,
                cam.height,
            )
            intr[k] = intr.get(k, 0) + 1
        intrinsics = [
            {
                "fx": k[0],
                "fy": k[1],
                "cx": k[2],
                "cy": k[3],
                "width": k[4],
                "height": k[5],
                "images": c,
            }
            for k, c in sorted(intr.items(), key=lambda kv: -kv[1])
        ]
        native = sorted({f"{c.width}x{c.height}" for c in self.native_cameras})
        return {
            "format": self.source.get("format"),
            "path": str(self.source.get("path")),
            "num_images": len(self),
            "splits": {k: len(v) for k, v in self.splits.items()},
            "resolutions": sizes,
            "native_resolutions": native,
            "intrinsics": intrinsics[:5],
            "num_distinct_intrinsics": len(intrinsics),
            "undistorted_on_load": sum(d is not None for d in self.distortion),
            "has_depth": self.has_depth,
            "has_masks": self.has_masks,
            "num_points": 0 if self.points is None else int(len(self.points)),
            "scale": self.scale_facts(),
            "source": _jsonable(self.source),
            "notes": list(self.notes),
        }


def _axes_convergence(w2c: np.ndarray) -> np.ndarray | None:
    """Least-squares point nearest to all optical axes, if well defined and in front of most
    cameras (true for object-centric captures, false for forward-moving sequences)."""
    centers = camera_center(w2c)
    dirs = w2c[:, 2, :3]  # third row of R = optical axis in world coordinates
    if len(centers) < 3:
        return None
    proj = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
    a, b = proj.sum(0), np.einsum("nij,nj->i", proj, centers)
    eig = np.linalg.eigvalsh(a)
    if eig[0] < 0.05 * eig[-1]:
        return None
    p = np.linalg.solve(a, b)
    in_front = np.einsum("ni,ni->n", p - centers, dirs) > 0
    return p if in_front.mean() > 0.8 else None


def _jsonable(x: object) -> object:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x
