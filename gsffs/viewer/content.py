"""What the viewer shows, computed without a web server, so that it can be tested alone.

:class:`ViewerContent` loads the inputs once (the model, the scene, the pose files) and
answers what the page asks for: the splats as viser takes them (centers, covariances,
opacities, a colour per Gaussian for each colouring), the cameras as viser poses, the pose
sets with their errors, and renders by the project's rasterizer at any camera (the
browser's, a query's estimate).

Conventions: gsffs keeps world-to-camera poses with OpenCV axes (x right, y down, z
forward); viser places a camera by its camera-to-world rotation (``wxyz``) and its center
(``position``) in the same OpenCV axes, so only an inversion lies between the two
(:func:`viser_pose`, :func:`w2c_from_viser`).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsffs.data import Scene, load_scene
from gsffs.errors import InputError
from gsffs.geometry import (
    PinholeCamera,
    camera_center,
    invert_pose,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    read_poses,
)
from gsffs.geometry.so3 import quat_to_matrix
from gsffs.localize.evaluate import evaluate_poses, match_names
from gsffs.model.scene_file import PrivateScene, SceneModel, load_model
from gsffs.render import rasterize
from gsffs.train.inspect import label_colors, pca_rgb
from gsffs.train.nvs import depth_to_rgb
from gsffs.viewer.config import ViewerConfig

# One colour per pose file (matplotlib's tab10 without grey), then around again.
SET_COLOURS = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)
GT_COLOUR = (20, 20, 20)
MAPPING_COLOUR = (120, 120, 120)
ALPHA_MIN = 0.5  # pixels below this accumulated opacity count as background in the renders


@dataclass(frozen=True)
class ViserPose:
    """A camera as viser places it: camera-to-world rotation, center, vertical fov, aspect."""

    wxyz: np.ndarray  # [4] (w, x, y, z)
    position: np.ndarray  # [3]
    fov: float  # vertical, radians
    aspect: float  # width / height


def viser_pose(w2c: np.ndarray, camera: PinholeCamera) -> ViserPose:
    """A gsffs camera (world-to-camera, OpenCV axes) as viser draws it."""
    c2w = invert_pose(np.asarray(w2c, dtype=np.float64))
    fov = 2.0 * math.atan(camera.height / (2.0 * camera.fy))
    return ViserPose(
        matrix_to_quat_wxyz(c2w[:3, :3]), c2w[:3, 3].copy(), fov, camera.width / camera.height
    )


def w2c_from_viser(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """World-to-camera of a viser camera (its camera-to-world ``wxyz`` and ``position``)."""
    c2w = np.eye(4)
    c2w[:3, :3] = quat_wxyz_to_matrix(np.asarray(wxyz, dtype=np.float64))
    c2w[:3, 3] = np.asarray(position, dtype=np.float64)
    return invert_pose(c2w)


def camera_from_fov(fov: float, aspect: float, width: int) -> PinholeCamera:
    """Pinhole intrinsics of a ``width``-pixel view with vertical ``fov`` (radians), as the
    browser's camera has: square pixels, principal point at the center."""
    width = max(int(width), 2)
    height = max(int(round(width / aspect)), 2)
    f = height / (2.0 * math.tan(fov / 2.0))
    return PinholeCamera(f, f, width / 2.0, height / 2.0, width, height)


def capped(camera: PinholeCamera, max_width: int) -> PinholeCamera:
    """``camera`` scaled down to at most ``max_width`` pixels wide (renders cost per pixel)."""
    if camera.width <= max_width:
        return camera
    return camera.scaled(max_width, max(1, round(camera.height * max_width / camera.width)))


def colormap(values: np.ndarray, name: str = "viridis") -> np.ndarray:
    """[N] values in [0, 1] -> [N, 3] RGB in [0, 1]."""
    import matplotlib

    return matplotlib.colormaps[name](np.clip(values, 0, 1))[..., :3].astype(np.float32)


def _normalised(x: np.ndarray) -> np.ndarray:
    """To [0, 1] between the 2nd and 98th percentiles (a few huge Gaussians do not flatten
    the colour range)."""
    lo, hi = np.percentile(x, [2, 98])
    return (x - lo) / max(hi - lo, 1e-12)


@dataclass
class PoseSet:
    """One pose file's estimates beside the ground truth, with the error of each query."""

    name: str
    path: Path
    colour: tuple[int, int, int]
    estimates: dict[str, np.ndarray]  # scene image name -> 4x4 world-to-camera
    t_err: dict[str, float]  # scene units
    r_err: dict[str, float]  # degrees
    report: dict  # gsffs.localize.evaluate.evaluate_poses on the split
    notes: list[str]

    def error_text(self, name: str, metric: bool, distance: float) -> str:
        """The error of one query as a label says it: cm on metric scenes, else % of the
        median camera distance (as ``gsffs evaluate`` reports it)."""
        t, r = self.t_err[name], self.r_err[name]
        t_txt = f"{t * 100:.1f} cm" if metric else f"{100 * t / distance:.1f} %"
        return f"{t_txt}, {r:.2f} deg"


def _set_names(paths: list[Path]) -> list[str]:
    """Display names of the pose files: their stems less a ``poses_`` prefix (the demo's
    ``poses_feature.txt`` is "feature"), with the folder where names repeat."""
    names = [p.stem[len("poses_") :] if p.stem.startswith("poses_") else p.stem for p in paths]
    names = [n or p.stem for n, p in zip(names, paths, strict=True)]
    out = [
        f"{p.parent.name}/{n}" if names.count(n) > 1 else n
        for n, p in zip(names, paths, strict=True)
    ]
    # still repeated (same folder name): number them
    return [f"{n} ({k + 1})" if out.count(n) > 1 else n for k, n in enumerate(out)]


class ViewerContent:
    """The loaded inputs of the viewer and everything derived from them.

    Renders run one at a time (``render_lock``): the page's callbacks come from several
    threads and the numba kernels are not to be entered by two of them at once.
    """

    def __init__(self, cfg: ViewerConfig, say=lambda *a: None) -> None:
        self.cfg = cfg
        self.render_lock = threading.Lock()
        if cfg.poses and cfg.data is None:
            raise InputError(
                "--poses needs --data: pose files are drawn against the scene's ground truth",
                cfg.poses[0],
            )
        say(f"[view] loading the model {cfg.model}")
        self.model: SceneModel | PrivateScene = load_model(cfg.model)
        # The labels of a full model are those its private scene would hold (the hard
        # argmax over the prototypes), so both kinds of file colour the same Gaussians alike.
        if isinstance(self.model, PrivateScene):
            self.labels_model: PrivateScene | None = self.model
        elif self.model.features is not None:
            self.labels_model = self.model.private()
        else:
            self.labels_model = None
        self.splats = self.model.splats()
        self.scene: Scene | None = None
        self.mapping: list[int] = []
        self.queries: list[int] = []
        self.pose_sets: list[PoseSet] = []
        # What frusta are sized by and relative errors divide by: the scene's median camera
        # distance, or without a scene half the splats' extent.
        lo, hi = np.percentile(self.splats.means.numpy(), [2, 98], axis=0)
        self.camera_distance: float = float(np.linalg.norm(hi - lo)) / 2 or 1.0
        if cfg.data is not None:
            downscale = self.model.downscale if cfg.downscale is None else cfg.downscale
            say(f"[view] loading the scene {cfg.data}")
            self.scene = load_scene(cfg.data, format=cfg.format, downscale=downscale)
            self.queries = self.scene.split(cfg.split)
            query_set = set(self.queries)
            self.mapping = self.scene.split("mapping") or [
                i for i in range(len(self.scene)) if i not in query_set
            ]
            self.camera_distance = float(self.scene.scale_facts()["median_camera_distance"])
            self.pose_sets = self._read_pose_sets([Path(p) for p in cfg.poses])
        self._feature_cache: dict[str, torch.Tensor] = {}

    # ---- facts -----------------------------------------------------------------------

    @property
    def is_private(self) -> bool:
        return isinstance(self.model, PrivateScene)

    @property
    def num_gaussians(self) -> int:
        return int(self.splats.means.shape[0])

    @property
    def levels(self) -> list[str]:
        return [] if self.labels_model is None else self.labels_model.levels

    @property
    def metric(self) -> bool:
        return self.scene is not None and bool(self.scene.source.get("metric", False))

    def up_direction(self) -> np.ndarray:
        """The world's up: the mean of the cameras' up axes (-y in OpenCV), else +z."""
        if self.scene is None or len(self.scene) == 0:
            return np.array([0.0, 0.0, 1.0])
        up = -self.scene.w2c[:, 1, :3].mean(0)  # row 1 of R_w2c: the camera's y in the world
        norm = float(np.linalg.norm(up))
        return up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])

    def mapping_shown(self) -> list[int]:
        """The mapping cameras drawn: all of them, or every k-th beyond the config's cap."""
        step = max(1, math.ceil(len(self.mapping) / max(self.cfg.max_mapping_cameras, 1)))
        return self.mapping[::step]

    # ---- pose files ----------------------------------------------------------------------

    def _read_pose_sets(self, paths: list[Path]) -> list[PoseSet]:
        scene = self.scene
        assert scene is not None
        if paths and not self.queries:
            raise InputError(f"the scene has no images in split {self.cfg.split!r}", self.cfg.data)
        gt = {scene.names[i]: scene.w2c[i] for i in self.queries}
        sets = []
        for k, (path, name) in enumerate(zip(paths, _set_names(paths), strict=True)):
            est, notes = match_names(read_poses(path), list(gt), path)
            est = {n: est[n] for n in gt if n in est}  # query order
            report = evaluate_poses(est, gt, self.metric, self.camera_distance)
            found = [q for q in report["per_query"] if q["found"]]
            t = {q["name"]: q["t_err"] for q in found}
            r = {q["name"]: q["r_err"] for q in found}
            colour = SET_COLOURS[k % len(SET_COLOURS)]
            sets.append(PoseSet(name, path, colour, est, t, r, report, notes))
        return sets

    # ---- splats ------------------------------------------------------------------------

    def splat_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centers [N, 3], world covariances R S^2 R^T [N, 3, 3] and opacities [N, 1] (3D
        filter applied): what ``viser``'s splat renderer takes."""
        s = self.splats
        m = quat_to_matrix(s.quats) * s.scales[:, None, :]  # R diag(s)
        cov = m @ m.transpose(1, 2)
        return s.means.numpy(), cov.numpy(), s.opacities[:, None].numpy()

    def colourings(self) -> list[str]:
        """The colourings this model supports: RGB only with appearance (a full model),
        labels only with a feature field or a private scene."""
        kinds = [] if self.is_private else ["RGB"]
        kinds += [f"{lv} label" for lv in self.levels]
        return [*kinds, "opacity", "scale"]

    def gaussian_labels(self, level: str) -> torch.Tensor:
        """The label [N] of every Gaussian at one level (as its private scene stores it)."""
        if self.labels_model is None or level not in self.labels_model.levels:
            raise InputError(f"this model has no {level} labels", self.cfg.model)
        return self.labels_model.labels[level]

    def splat_colours(self, kind: str) -> np.ndarray:
        """RGB [N, 3] in [0, 1] of every Gaussian under one colouring."""
        if kind == "RGB":
            if self.is_private:
                raise InputError("a private scene holds no colour", self.cfg.model)
            g = self.model.gaussians
            with torch.no_grad():  # the view-independent (degree-0) SH colour
                return g.colors(torch.zeros(3), degree=0).clamp(0, 1).numpy()
        if kind.endswith(" label"):
            labels = self.gaussian_labels(kind.split()[0])
            return label_colors(labels, self.labels_model.num_classes).astype(np.float32)
        if kind == "opacity":
            return colormap(self.splats.opacities.numpy())
        if kind == "scale":
            log_size = torch.log(self.splats.scales.max(1).values).numpy()
            return colormap(_normalised(log_size), "plasma")
        raise InputError(f"unknown colouring {kind!r} (this model has {self.colourings()})")

    # ---- renders by the project's rasterizer ------------------------------------------------

    def render_kinds(self) -> list[str]:
        """What the render panel offers for this model."""
        kinds = [] if self.is_private else ["RGB"]
        kinds.append("depth")
        if not self.is_private and self.model.features is not None:
            kinds += [f"{lv} features (PCA)" for lv in self.model.levels]
        kinds += [f"{lv} labels" for lv in self.levels]
        return kinds

    def _rasterize(self, channels: torch.Tensor, w2c: np.ndarray, camera: PinholeCamera):
        mode = self.model.render_mode  # as trained; a private scene records it too
        viewmat = torch.as_tensor(w2c, dtype=torch.float32)
        with self.render_lock, torch.no_grad():
            return rasterize(
                *self.splats, channels, viewmat, camera, n_threads=self.cfg.n_threads, mode=mode
            )

    def render(self, kind: str, w2c: np.ndarray, camera: PinholeCamera) -> np.ndarray:
        """One of :meth:`render_kinds` at a world-to-camera pose: [H, W, 3] float in [0, 1]."""
        if kind not in self.render_kinds():
            raise InputError(f"cannot render {kind!r} (this model renders {self.render_kinds()})")
        n = self.num_gaussians
        if kind == "RGB":
            center = torch.as_tensor(camera_center(w2c), dtype=torch.float32)
            with torch.no_grad():
                colours = self.model.colors(center)
            return self._rasterize(colours, w2c, camera).render.clamp(0, 1).numpy()
        if kind == "depth":
            out = self._rasterize(torch.zeros(n, 1), w2c, camera)
            return depth_to_rgb(out.depth.numpy(), out.alpha.numpy())
        level = kind.split()[0]
        if kind.endswith("(PCA)"):
            if level not in self._feature_cache:
                self._feature_cache[level] = self.model.level_channels(level)
            out = self._rasterize(self._feature_cache[level], w2c, camera)
            rgb = pca_rgb([out.render])[0]
        else:
            out = self._rasterize(self.labels_model.level_channels(level), w2c, camera)
            rgb = label_colors(out.render.argmax(-1), self.labels_model.num_classes)
        rgb = np.asarray(rgb, dtype=np.float32)
        rgb[out.alpha.numpy() < ALPHA_MIN] = 0
        return rgb

    def query_comparison(self, pose_set: PoseSet, name: str) -> tuple[dict[str, np.ndarray], str]:
        """For one query of a pose set: its image, the render at the estimated pose and
        their difference, with a caption.

        A full model renders RGB and the difference is |image - render|. A private scene
        has no colour: it renders the fine labels (or the coarse ones) at the estimate, and
        the difference marks the pixels whose label differs from the render at the ground
        truth pose, i.e. what the pose error moved.
        """
        scene = self.scene
        assert scene is not None
        if name not in pose_set.estimates:
            raise InputError(f"{pose_set.name} holds no estimate for {name!r}", pose_set.path)
        i = scene.index(name)
        camera = capped(scene.cameras[i], self.cfg.render_width)
        image = _resized(scene.load_image(i), camera)
        est = pose_set.estimates[name]
        err = pose_set.error_text(name, self.metric, self.camera_distance)
        if "RGB" in self.render_kinds():
            render = self.render("RGB", est, camera)
            diff = np.abs(image - render).mean(-1)
            caption = (
                f"**{name}** ({pose_set.name}): {err}. Render at the estimated pose; "
                f"difference |image - render| (mean {diff.mean():.3f})."
            )
            return {
                "image": image,
                "render": render,
                "difference": colormap(2 * diff, "magma"),
            }, caption
        if not self.levels:
            raise InputError("this model renders neither RGB nor labels", self.cfg.model)
        level = "fine" if "fine" in self.levels else self.levels[0]
        channels = self.labels_model.level_channels(level)
        at_est = self._rasterize(channels, est, camera)
        at_gt = self._rasterize(channels, scene.w2c[i], camera)
        k = self.labels_model.num_classes
        la, lg = at_est.render.argmax(-1), at_gt.render.argmax(-1)
        seen = (at_est.alpha >= ALPHA_MIN) | (at_gt.alpha >= ALPHA_MIN)
        differ = ((la != lg) & seen).numpy()
        render = label_colors(la, k).astype(np.float32)
        render[at_est.alpha.numpy() < ALPHA_MIN] = 0
        share = float(differ.sum() / max(int(seen.sum()), 1))
        caption = (
            f"**{name}** ({pose_set.name}): {err}. Private scene: {level} labels at the "
            f"estimated pose; white where they differ from the labels at the ground-truth "
            f"pose ({100 * share:.1f} % of the pixels)."
        )
        diff_rgb = np.repeat(differ[..., None].astype(np.float32), 3, -1)
        return {"image": image, "render": render, "difference": diff_rgb}, caption

    def thumbnail(self, i: int) -> np.ndarray:
        """Image i of the scene, ``thumbnail_width`` wide, uint8 (what a frustum shows)."""
        assert self.scene is not None
        cam = capped(self.scene.cameras[i], self.cfg.thumbnail_width)
        return (_resized(self.scene.load_image(i), cam) * 255 + 0.5).astype(np.uint8)


def _resized(image: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    import cv2

    if image.shape[1] == camera.width and image.shape[0] == camera.height:
        return image
    return cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
