"""Training a GSFF scene from posed images: the geometry phase (GoF style), then the joint
phase (feature field + encoders, gsffs.train.features), as algorithm 1 of the paper.

A run folder holds everything a run makes:

    RUN/config.json                 the resolved TrainConfig
    RUN/checkpoints/latest.safetensors   Gaussians + Adam state + RNG + iteration (atomic)
    RUN/previews/iter_XXXXXX.png    periodic renders of a fixed mapping view
    RUN/metrics.jsonl               one line per log interval
    RUN/sfm/                        SfM points made from the images when the scene has none
    RUN/model/gaussians.ply         the final Gaussians (standard 3DGS layout)
    RUN/model/scene.safetensors     the final model (Gaussians + 3D filter [+ feature field])

``--resume`` continues from ``latest.safetensors`` with the same trajectory: the image order
and every random draw come from one generator whose state is checkpointed.
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsffs.atomic import write_text_atomic
from gsffs.checkpoint import load_checkpoint, save_checkpoint
from gsffs.configs import to_dict
from gsffs.data import Scene
from gsffs.data.depth_points import points_from_depth
from gsffs.data.triangulate import ensure_points
from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.model.densify import DensifyStats, densify_and_prune, reset_opacity
from gsffs.model.feature_field import FeatureField
from gsffs.model.filter3d import compute_3d_filter
from gsffs.model.gaussians import GaussianModel
from gsffs.render import rasterize
from gsffs.threads import set_threads
from gsffs.train.config import TrainConfig
from gsffs.train.features import JointStep
from gsffs.train.losses import depth_normal_loss, photometric_loss, psnr

MAX_BAD_STEPS = 20  # consecutive non-finite losses before the run stops


class TrainingError(RuntimeError):
    """Training cannot go on (e.g. the loss stays NaN); the message says why."""


@dataclass
class View:
    """One training image at one resolution, cached in memory."""

    index: int
    image: torch.Tensor  # [H, W, 3] float32
    camera: PinholeCamera
    w2c: torch.Tensor  # [4, 4] float32
    center: torch.Tensor  # [3]
    depth: torch.Tensor | None  # [H, W] metres, NaN invalid
    mask: torch.Tensor | None  # [H, W] bool


def _resize(img: np.ndarray, factor: int, nearest: bool = False) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    size = (max(1, w // factor), max(1, h // factor))
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(img, size, interpolation=interp)


def load_views(scene: Scene, indices: list[int], factor: int = 1) -> list[View]:
    """The images of ``indices``, downscaled by an integer ``factor``, as tensors."""
    views = []
    for i in indices:
        img = scene.load_image(i)
        cam = scene.cameras[i]
        depth = scene.load_depth(i) if scene.has_depth else None
        mask = scene.load_mask(i) if scene.has_masks else None
        if factor > 1:
            img = _resize(img, factor)
            cam = cam.scaled(img.shape[1], img.shape[0])
            if depth is not None:
                depth = _resize(depth, factor, nearest=True)
            if mask is not None:
                mask = _resize(mask.astype(np.uint8), factor, nearest=True).astype(bool)
        w2c = torch.as_tensor(scene.w2c[i], dtype=torch.float32)
        center = -(w2c[:3, :3].T @ w2c[:3, 3])
        views.append(
            View(
                i,
                torch.from_numpy(np.ascontiguousarray(img)),
                cam,
                w2c,
                center,
                None if depth is None else torch.from_numpy(depth),
                None if mask is None else torch.from_numpy(mask),
            )
        )
    return views


def camera_extent(scene: Scene, indices: list[int]) -> float:
    """3DGS's scene extent: 1.1 x the largest distance of a camera center from their mean."""
    c = scene.centers[indices]
    return float(1.1 * np.linalg.norm(c - c.mean(0), axis=1).max()) or 1.0


class AppearanceEmbedding(torch.nn.Module):
    """Per-training-image affine colour transform (training only): rgb' = A rgb + b."""

    def __init__(self, n_images: int) -> None:
        super().__init__()
        self.matrix = torch.nn.Parameter(torch.eye(3).repeat(n_images, 1, 1))
        self.bias = torch.nn.Parameter(torch.zeros(n_images, 3))

    def forward(self, rgb: torch.Tensor, image_slot: int) -> torch.Tensor:
        return rgb @ self.matrix[image_slot].T + self.bias[image_slot]


class Trainer:
    """Trains a scene on its mapping images: geometry phase, then joint phase."""

    def __init__(self, scene: Scene, cfg: TrainConfig, run_dir: str | Path) -> None:
        self.scene = scene
        self.cfg = cfg
        self.g = cfg.geometry
        self.run_dir = Path(run_dir)
        self.indices = scene.split("mapping") or list(range(len(scene)))
        if not self.indices:
            raise InputError(
                "the scene has no mapping images to train on", scene.source.get("path")
            )
        if self.g.render_mode not in ("ewa", "gof"):
            raise InputError(
                f"geometry.render_mode must be 'ewa' or 'gof', got {self.g.render_mode!r}"
            )
        if cfg.n_threads > 0:
            set_threads(cfg.n_threads)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.extent = camera_extent(scene, self.indices)
        self.iteration = 0
        self.bad_steps = 0
        # Wall seconds per part of a step (render / encoders / mvr / losses / backward / update),
        # summed over the steps of this process; benchmarks read it for the time split.
        self.section_seconds: dict[str, float] = defaultdict(float)
        self._views: dict[int, list[View]] = {}
        self._order: list[int] = []
        self.features: FeatureField | None = None
        self.joint: JointStep | None = None

    # ---- setup ----------------------------------------------------------------------------
    def init_model(self) -> None:
        scene = self.scene
        if (scene.points is None or len(scene.points) == 0) and scene.depth is not None:
            if scene.depth.registered:  # RGB-D: back-projected depth beats sparse SfM
                pts, cols = points_from_depth(scene, self.indices, seed=self.cfg.seed)
                scene = scene.with_points(pts, cols, points_from="depth")
        if scene.points is None or len(scene.points) == 0:
            scene = ensure_points(scene, self.run_dir / "sfm")
        self.scene = scene
        if scene.points is None or len(scene.points) == 0:
            raise InputError(
                "the scene has no SfM points and none could be triangulated from its images",
                scene.source.get("path"),
            )
        points, colors = scene.points, scene.colors
        cap = self.g.densify.max_gaussians
        if len(points) > cap:  # the cap holds from the start, not only for densification
            keep = torch.randperm(len(points), generator=self.generator)[:cap].sort().values.numpy()
            points, colors = points[keep], colors[keep]
        self.model = GaussianModel.from_points(points, colors, self.g.sh_degree)
        n_slots = len(self.indices) if self.g.appearance_embedding else 0
        self.appearance = AppearanceEmbedding(n_slots) if n_slots else None
        self.optimizer = self._make_optimizer()
        self.stats = DensifyStats(len(self.model))
        self.update_filter()

    def _make_optimizer(self) -> torch.optim.Adam:
        g = self.g
        lrs = {
            "means": g.lr_means * self.extent,
            "log_scales": g.lr_scales,
            "quats": g.lr_quats,
            "opacity_logits": g.lr_opacity,
            "sh_dc": g.lr_sh_dc,
            "sh_rest": g.lr_sh_rest,
        }
        groups = [
            {"params": [getattr(self.model, name)], "lr": lr, "name": name}
            for name, lr in lrs.items()
        ]
        if self.appearance is not None:
            groups.append(
                {
                    "params": list(self.appearance.parameters()),
                    "lr": g.lr_appearance,
                    "name": "appearance",
                }
            )
        groups += self._feature_groups()
        # fused: one kernel for all parameters, far less per-tensor overhead on the CPU.
        return torch.optim.Adam(groups, eps=1e-15, fused=True)

    def _feature_groups(self) -> list[dict]:
        if self.features is None:
            return []
        f = self.cfg.features
        groups = [
            {"params": [tp.planes], "lr": f.lr_triplane, "name": f"triplane_{lv}"}
            for lv, tp in self.features.triplanes.items()
        ]
        groups.append(
            {
                "params": self.features.encoders.trainable_parameters(),
                "lr": f.lr_encoders,
                "name": "encoders",
            }
        )
        return groups

    def init_features(self) -> None:
        """Start the joint phase: triplanes, encoders, prototypes by spectral clustering."""
        m = self.model
        self.features = FeatureField.create(
            self.cfg.features,
            m.means.detach(),
            m.scales.detach(),
            m.unit_quats.detach(),
            self.cfg.seed,
        )
        self._attach_joint()
        for group in self._feature_groups():
            self.optimizer.add_param_group(group)

    def _attach_joint(self) -> None:
        dist = self.scene.scale_facts()["median_camera_distance"]
        self.joint = JointStep(self.cfg.features, self.features, self.generator, dist)

    @property
    def in_joint_phase(self) -> bool:
        return self.iteration >= self.g.iterations

    def update_filter(self) -> None:
        views = self.views(1)
        self.filter_3d = compute_3d_filter(
            self.model.means, [v.w2c.numpy() for v in views], [v.camera for v in views]
        )

    def views(self, factor: int) -> list[View]:
        if factor not in self._views:
            self._views[factor] = load_views(self.scene, self.indices, factor)
        return self._views[factor]

    # ---- schedule -------------------------------------------------------------------------
    def _means_lr(self, it: int) -> float:
        """Log-linear decay of the position learning rate over the whole run (3DGS)."""
        t = min(it / max(self.cfg.total_iterations, 1), 1.0)
        lr0, lr1 = self.g.lr_means * self.extent, self.g.lr_means_final * self.extent
        return math.exp((1 - t) * math.log(lr0) + t * math.log(lr1))

    def _next_slot(self) -> int:
        if not self._order:
            self._order = torch.randperm(len(self.indices), generator=self.generator).tolist()
        return self._order.pop()

    def _densify_interval(self, it: int) -> int:
        return (
            self.g.densify_interval
            if it < self.g.densify_late_from
            else self.g.densify_interval_late
        )

    # ---- one step -------------------------------------------------------------------------
    @contextmanager
    def _timed(self, section: str):
        t0 = time.perf_counter()
        yield
        self.section_seconds[section] += time.perf_counter() - t0

    def _rasterize(self, colors: torch.Tensor, view: View):
        m = self.model
        return rasterize(
            m.means,
            m.unit_quats,
            m.scales,
            m.opacities,
            colors,
            view.w2c,
            view.camera,
            filter_3d=self.filter_3d,
            n_threads=self.cfg.n_threads or None,
            mode=self.g.render_mode,
        )

    def render_view(self, view: View, sh_degree: int | None = None):
        return self._rasterize(self.model.colors(view.center, sh_degree), view)

    def step(self) -> dict[str, float]:
        it = self.iteration
        g = self.g
        if self.in_joint_phase and self.features is None:
            self.init_features()
        factor = g.downscale if it < g.downscale_until else 1
        slot = self._next_slot()
        view = self.views(factor)[slot]
        sh_degree = min(it // g.sh_degree_interval, g.sh_degree)
        for group in self.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = self._means_lr(it)

        n_threads = self.cfg.n_threads or None
        with self._timed("render"):
            colors = self.model.colors(view.center, sh_degree)
            if self.joint is not None:
                per_g = self.joint.per_gaussian(self.model)
                rendered = self.joint.render(
                    self.model,
                    colors,
                    per_g,
                    view.w2c,
                    view.camera,
                    self.filter_3d,
                    n_threads,
                    g.render_mode,
                )
                out = rendered.full
            else:
                out = self._rasterize(colors, view)
        with self._timed("losses"):  # photometric, depth prior, GoF terms
            rgb = out.render[..., :3]
            if self.appearance is not None:
                rgb = self.appearance(rgb, slot)
            loss = photometric_loss(rgb, view.image, view.mask, g.lambda_dssim)
            terms = {"rgb": float(loss.detach())}
            if view.depth is not None and g.lambda_depth > 0:
                valid = torch.isfinite(view.depth) & (out.alpha.detach() > 0.5)
                if valid.any():
                    d_loss = (out.depth[valid] - view.depth[valid]).abs().mean()
                    loss = loss + g.lambda_depth * d_loss
                    terms["depth"] = float(d_loss.detach())
            if "distortion" in out.extras and it >= g.regularize_from:
                dist = out.extras["distortion"].mean()
                normal = depth_normal_loss(
                    out.extras["normals"], out.median_depth, view.camera, out.alpha
                )
                loss = loss + g.lambda_distortion * dist + g.lambda_normal * normal
                terms["distortion"], terms["normal"] = float(dist.detach()), float(normal.detach())
        if self.joint is not None:
            f = self.cfg.features
            with self._timed("encoders"):
                encoded = self.joint.encode(view.image)
            maps = self.joint.level_maps(rendered, encoded)
            pixels = self.joint.sample(rendered, f.num_pairs)
            if len(pixels) > 1:
                mvr = None
                if f.use_mvr:
                    with self._timed("mvr"):  # render + encode at the nearby pose, matching
                        mvr = self.joint.cross_view(
                            self.model,
                            colors,
                            per_g,
                            view.w2c,
                            view.camera,
                            rendered,
                            pixels,
                            self.filter_3d,
                            n_threads,
                        )
                with self._timed("losses"):
                    feature_terms = self.joint.terms(maps, pixels, mvr)
                    loss = loss + self.joint.weighted(feature_terms)
                terms.update({k: float(v.detach()) for k, v in feature_terms.items()})

        if not torch.isfinite(loss):
            self.optimizer.zero_grad(set_to_none=True)
            self.bad_steps += 1
            if self.bad_steps >= MAX_BAD_STEPS:
                raise TrainingError(
                    f"the loss was NaN/Inf for {self.bad_steps} consecutive steps (last at "
                    f"iteration {it}); the last good checkpoint is in "
                    f"{self.run_dir / 'checkpoints'}"
                )
            self.iteration += 1
            return {"skipped": 1.0, **terms}
        self.bad_steps = 0
        with self._timed("backward"):
            loss.backward()

        with self._timed("update"):  # Adam, prototypes, densification, 3D filter
            with torch.no_grad():
                if it < g.densify_until:
                    grad = out.means2d_grad()
                    if grad is not None:
                        self.stats.update(grad, out.radii, out.width, out.height)
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            if self.joint is not None:
                self.joint.update_prototypes(per_g)

            it1 = it + 1
            if g.densify_from <= it1 < g.densify_until and it1 % self._densify_interval(it1) == 0:
                prune_large = it1 > g.opacity_reset_interval
                old_means = self.model.means.detach().clone()
                # Right after an opacity reset every opacity is low: give them one interval to
                # recover before pruning by opacity (3DGS's 100 iterations at the paper's scale).
                last_reset = (it1 - 1) // g.opacity_reset_interval * g.opacity_reset_interval
                recovered = last_reset == 0 or it1 - last_reset > self._densify_interval(it1)
                densify_and_prune(
                    self.model,
                    self.optimizer,
                    self.stats,
                    g.densify,
                    self.extent,
                    prune_large,
                    self.generator,
                    prune_transparent=recovered,
                )
                if self.features is not None:  # densified in the joint phase: carry labels over
                    for protos in self.features.prototypes.values():
                        protos.relabel(self.model.means.detach(), old_means)
                self.update_filter()
            elif it1 % 100 == 0 and it1 >= g.densify_until:
                self.update_filter()  # GoF keeps the filter current after densification ends
            if it1 < g.densify_until and it1 % g.opacity_reset_interval == 0:
                reset_opacity(self.model, self.optimizer, g.densify.opacity_reset_value)
        self.iteration = it1
        terms["loss"] = float(loss.detach())
        terms["psnr"] = psnr(rgb, view.image)
        return terms

    # ---- checkpoints ----------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoints" / "latest.safetensors"

    def save_checkpoint(self) -> None:
        tensors = self.model.tensors()
        tensors["filter_3d"] = self.filter_3d.contiguous()
        names = {id(p): grp["name"] for grp in self.optimizer.param_groups for p in grp["params"]}
        steps = {}
        for grp in self.optimizer.param_groups:
            for k, p in enumerate(grp["params"]):
                state = self.optimizer.state.get(p)
                if not state:
                    continue
                key = f"{names[id(p)]}.{k}"
                tensors[f"adam.{key}.exp_avg"] = state["exp_avg"].contiguous()
                tensors[f"adam.{key}.exp_avg_sq"] = state["exp_avg_sq"].contiguous()
                steps[key] = float(state["step"])
        if self.appearance is not None:
            tensors["appearance.matrix"] = self.appearance.matrix.detach().contiguous()
            tensors["appearance.bias"] = self.appearance.bias.detach().contiguous()
        for name in ("grad_sum", "abs_grad_sum", "count", "max_radius"):
            tensors[f"densify.{name}"] = getattr(self.stats, name).contiguous()
        tensors["rng.generator"] = self.generator.get_state()
        tensors["rng.torch"] = torch.get_rng_state()
        meta = {
            "iteration": self.iteration,
            "order": self._order,
            "adam_steps": steps,
            "config": to_dict(self.cfg),
            "extent": self.extent,
        }
        if self.features is not None:
            tensors.update(self.features.tensors())
            meta["features"] = self.features.meta()
        save_checkpoint(self.checkpoint_path, tensors, meta)

    def load_checkpoint(self) -> None:
        tensors, meta = load_checkpoint(self.checkpoint_path)
        self.model = GaussianModel.from_tensors(tensors)
        self.filter_3d = tensors["filter_3d"]
        self.appearance = None
        if "appearance.matrix" in tensors:
            self.appearance = AppearanceEmbedding(tensors["appearance.matrix"].shape[0])
            with torch.no_grad():
                self.appearance.matrix.copy_(tensors["appearance.matrix"])
                self.appearance.bias.copy_(tensors["appearance.bias"])
        self.features, self.joint = None, None
        if "features" in meta:
            self.features = FeatureField.from_tensors(tensors, meta["features"])
            self._attach_joint()
        self.optimizer = self._make_optimizer()
        for grp in self.optimizer.param_groups:
            for k, p in enumerate(grp["params"]):
                key = f"{grp['name']}.{k}"
                if f"adam.{key}.exp_avg" in tensors:
                    # empty_like keeps the parameter's memory layout (the triplanes are
                    # channels-last); fused Adam needs moments laid out like the parameter.
                    self.optimizer.state[p] = {
                        "step": torch.tensor(meta["adam_steps"][key]),
                        "exp_avg": torch.empty_like(p).copy_(tensors[f"adam.{key}.exp_avg"]),
                        "exp_avg_sq": torch.empty_like(p).copy_(tensors[f"adam.{key}.exp_avg_sq"]),
                    }
        self.stats = DensifyStats(len(self.model))
        for name in ("grad_sum", "abs_grad_sum", "count", "max_radius"):
            setattr(self.stats, name, tensors[f"densify.{name}"].clone())
        self.generator.set_state(tensors["rng.generator"])
        torch.set_rng_state(tensors["rng.torch"])
        self.iteration = int(meta["iteration"])
        self._order = list(meta["order"])

    # ---- outputs --------------------------------------------------------------------------
    def save_preview(self) -> Path:
        from PIL import Image

        view = self.views(1)[0]
        with torch.no_grad():
            rgb = self.render_view(view).render.clamp(0, 1)
        both = torch.cat([view.image, rgb], 1).numpy()
        path = self.run_dir / "previews" / f"iter_{self.iteration:06d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray((both * 255 + 0.5).astype(np.uint8)).save(path)
        return path

    def save_model(self) -> None:
        model_dir = self.run_dir / "model"
        self.model.save_ply(model_dir / "gaussians.ply")
        tensors = self.model.tensors()
        tensors["filter_3d"] = self.filter_3d.contiguous()
        meta = {
            "kind": "gsffs.scene",
            "has_features": self.features is not None,
            "iteration": self.iteration,
            "sh_degree": self.model.sh_degree,
            "extent": self.extent,
            "render_mode": self.g.render_mode,
            "config": to_dict(self.cfg),
            "data": str(self.scene.source.get("path")),
        }
        if self.features is not None:
            tensors.update(self.features.tensors())
            meta["features"] = self.features.meta()
        save_checkpoint(model_dir / "scene.safetensors", tensors, meta)

    def start_from_geometry(self, geometry_run: str | Path | None = None) -> None:
        """Prepare a joint-phase run: copy ``geometry_run``'s checkpoint in (when given) and
        check that the geometry phase is complete; ``train(resume=True)`` then continues."""
        import shutil

        if geometry_run is not None:
            src = Path(geometry_run) / "checkpoints" / "latest.safetensors"
            if not src.is_file():
                raise InputError(
                    "no checkpoint in the geometry run (checkpoints/latest.safetensors)",
                    geometry_run,
                )
            self.checkpoint_path.parent.mkdir(parents=True, exist_ok=True)
            if src.resolve() != self.checkpoint_path.resolve():
                tmp = self.checkpoint_path.with_name(self.checkpoint_path.name + ".copying")
                shutil.copyfile(src, tmp)  # then rename: a killed copy is never read
                tmp.replace(self.checkpoint_path)
        if not self.checkpoint_path.is_file():
            raise InputError("the joint phase needs a geometry run: give --init RUN", self.run_dir)
        done = int(load_checkpoint(self.checkpoint_path)[1]["iteration"])
        if done < self.g.iterations:
            raise InputError(
                f"the geometry phase ends at iteration {self.g.iterations} but this run stopped "
                f"at {done}: finish it with --stage geometry --resume first",
                self.checkpoint_path,
            )

    # ---- the loop -------------------------------------------------------------------------
    def train(self, until: int | None = None, resume: bool = False, progress: bool = True) -> dict:
        """Train to iteration ``until`` (default: the end of both phases, total_iterations)."""
        from tqdm import tqdm

        until = self.cfg.total_iterations if until is None else until
        self.run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.run_dir / "config.json", json.dumps(to_dict(self.cfg), indent=2))
        if resume and self.checkpoint_path.is_file():
            self.load_checkpoint()
        else:
            self.init_model()
        start = self.iteration
        t0 = time.perf_counter()
        metrics_path = self.run_dir / "metrics.jsonl"
        bar = tqdm(total=until, initial=start, disable=not progress, desc="train", unit="it")
        last: dict[str, float] = {}
        try:
            while self.iteration < until:
                terms = self.step()
                last = terms
                it = self.iteration
                if it % self.cfg.log_interval == 0 or it == until:
                    record = {"iteration": it, "gaussians": len(self.model), **terms}
                    record["elapsed_s"] = time.perf_counter() - t0
                    with open(metrics_path, "a") as f:
                        f.write(json.dumps(record) + "\n")
                    bar.set_description(
                        "joint" if self.in_joint_phase else "geometry", refresh=False
                    )
                    bar.set_postfix(
                        {k: f"{v:.3g}" for k, v in terms.items()} | {"n": len(self.model)},
                        refresh=False,
                    )
                bar.update(1)
                if it % self.cfg.checkpoint_interval == 0 and it < until:
                    self.save_checkpoint()
                if self.cfg.preview_interval and it % self.cfg.preview_interval == 0:
                    self.save_preview()
        finally:
            bar.close()
        self.save_checkpoint()
        self.save_model()
        return {
            "iterations": self.iteration,
            "gaussians": len(self.model),
            "seconds": time.perf_counter() - t0,
            "section_seconds": dict(self.section_seconds),
            "last": last,
        }
