"""Localizing query images in a trained scene: retrieval, then refinement (coarse, then fine).

Modes (paper sec. 3.3 and 4; docs/method.md §1):
* ``feature``: align the query's encoder features with rendered features;
* ``privacy``: align the query's label map (segmentation head argmax) with rendered one-hot
  labels of the private scene (a full model is converted in memory first);
* ``photometric``: align RGB ("Vanilla-GS", the paper's baseline).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsffs.data import Scene
from gsffs.errors import InputError
from gsffs.localize.objectives import feature_objective, label_objective, photometric_objective
from gsffs.localize.private_scene import PrivateScene
from gsffs.localize.refine import (
    OPTIMIZERS,
    Level,
    RefineResult,
    pick_best,
    refine_pose,
    scene_bounds,
)
from gsffs.localize.retrieval import gem_pool, thumbnail_descriptor, top_k
from gsffs.model.scene_file import SceneModel
from gsffs.threads import set_threads

MODES = ("feature", "privacy", "photometric")


@dataclass
class LocalizeConfig:
    """Refinement schedule (paper, appendix B.3: lr coarse/fine and steps per dataset)."""

    coarse_steps: int = 75
    fine_steps: int = 150
    coarse_lr: float = 0.2
    fine_lr: float = 0.1
    photometric_steps: int = 150
    photometric_lr: float = 0.2
    min_alpha: float = 0.5
    patience: int = 40
    top_k: int = 1  # retrieved starts; the lowest final loss wins
    optimizer: str = "adam"  # "adam" (the paper) | "lbfgs" (steps = iterations; see refine)
    # Privacy: the rendered labels are mixed with the uniform distribution by this much before
    # the CE (objectives.label_objective; 0 = the paper's plain CE). On fox, first 6 queries
    # from retrieval, L-BFGS: median 0.79 % -> 0.45 % of the scene distance, 0.400 -> 0.168
    # deg (benchmarks/results/refinement_privacy.md).
    label_smoothing: float = 0.5
    retrieval: str = "auto"  # "encoder" (GeM of coarse features) | "thumbnail" | "auto"


LOCALIZE_PROFILES = {
    "7scenes": LocalizeConfig(),
    "cambridge": LocalizeConfig(150, 300, 0.5, 0.2),
    "indoor6": LocalizeConfig(150, 300, 0.3, 0.2),
    # L-BFGS: 2.6x fewer renders than Adam for about the same errors on fox (see refine).
    "cpu": LocalizeConfig(
        20, 30, 1.0, 1.0, photometric_steps=40, photometric_lr=1.0, optimizer="lbfgs"
    ),
}


class Localizer:
    """Holds a scene representation in one mode and localizes query images of ``scene``."""

    def __init__(
        self,
        model: SceneModel | PrivateScene,
        scene: Scene,
        mode: str,
        cfg: LocalizeConfig,
        n_threads: int | None = None,
    ) -> None:
        if mode not in MODES:
            raise InputError(f"mode must be one of {MODES}, got {mode!r}")
        if cfg.optimizer not in OPTIMIZERS:
            raise InputError(f"optimizer must be one of {OPTIMIZERS}, got {cfg.optimizer!r}")
        if isinstance(model, PrivateScene) and mode != "privacy":
            raise InputError(
                f"a private scene holds geometry and labels only: --mode {mode} needs the "
                "full model",
                model.path,
            )
        if isinstance(model, SceneModel) and mode == "feature" and model.features is None:
            raise InputError("this model has no feature field: train the joint phase", model.path)
        if isinstance(model, SceneModel) and mode == "privacy":
            model = PrivateScene.from_model(model)
        self.model, self.scene, self.mode, self.cfg = model, scene, mode, cfg
        self.n_threads = n_threads
        self.mapping = scene.split("mapping") or list(range(len(scene)))
        self.distance = scene.scale_facts()["median_camera_distance"]
        self.bounds = scene_bounds(scene.centers[self.mapping])
        self.encoders = None
        if isinstance(model, PrivateScene):
            self.encoders = model.encoders
        elif model.features is not None:
            self.encoders = model.features.encoders
        self._per_gaussian = self._precompute()
        self._db: np.ndarray | None = None

    @torch.no_grad()
    def _precompute(self) -> dict:
        """What does not depend on the query: geometry, per-level features or one-hot labels."""
        m = self.model
        if isinstance(m, PrivateScene):
            geo = (m.means, m.quats, m.scales, m.opacities)
            return {
                "geometry": geo,
                "filter": None,
                "labels": {lv: m.one_hot(lv) for lv in m.labels},
            }
        g = m.gaussians
        geo = (g.means.detach(), g.unit_quats.detach(), g.scales.detach(), g.opacities.detach())
        out = {"geometry": geo, "filter": m.filter_3d}
        if self.mode == "feature":
            f = m.features
            out["features"] = {
                lv: f.gaussian_features(lv, g.means, g.scales, g.unit_quats).detach()
                for lv in f.cfg.levels
            }
        return out

    # ---- retrieval ------------------------------------------------------------------------
    def _descriptor(self, image: np.ndarray) -> np.ndarray:
        kind = self.cfg.retrieval
        if kind == "auto":
            kind = "encoder" if self.encoders is not None else "thumbnail"
        if kind == "thumbnail":
            return thumbnail_descriptor(image)
        if self.encoders is None:
            raise InputError("retrieval 'encoder' needs a model with encoders")
        with torch.no_grad():
            enc = self.encoders(torch.from_numpy(image).permute(2, 0, 1)[None])
        return gem_pool(enc["coarse"][0]).numpy()

    def retrieve(self, image: np.ndarray, k: int) -> list[int]:
        """Indices (into the scene) of the k most similar mapping images."""
        if self._db is None:
            self._db = np.stack([self._descriptor(self.scene.load_image(i)) for i in self.mapping])
        idx = top_k(self._descriptor(image)[None], self._db, k)[0]
        return [self.mapping[j] for j in idx]

    # ---- refinement -----------------------------------------------------------------------
    def levels(self, i: int, image: np.ndarray, init_w2c: np.ndarray) -> list[Level]:
        cfg, pre, cam = self.cfg, self._per_gaussian, self.scene.cameras[i]
        img_t = torch.from_numpy(image)
        if self.mode == "photometric":
            center = torch.as_tensor(-init_w2c[:3, :3].T @ init_w2c[:3, 3], dtype=torch.float32)
            obj = photometric_objective(
                self.model, img_t, cam, center, cfg.min_alpha, n_threads=self.n_threads
            )
            return [Level("rgb", obj, cfg.photometric_steps, cfg.photometric_lr)]
        with torch.no_grad():
            enc = self.encoders(img_t.permute(2, 0, 1)[None])
        stride = self.encoders.coarse_stride
        steps = {"coarse": (cfg.coarse_steps, cfg.coarse_lr), "fine": (cfg.fine_steps, cfg.fine_lr)}
        available = pre["features"] if self.mode == "feature" else pre["labels"]
        out = []
        for lv in ("coarse", "fine"):
            if lv not in available:
                continue
            level_cam = cam.at_stride(stride) if lv == "coarse" else cam
            if self.mode == "feature":
                obj = feature_objective(
                    pre["geometry"],
                    available[lv],
                    enc[lv][0],
                    level_cam,
                    pre["filter"],
                    cfg.min_alpha,
                    n_threads=self.n_threads,
                )
            else:
                labels2d = enc[f"{lv}_logits"][0].argmax(0)
                obj = label_objective(
                    pre["geometry"],
                    available[lv],
                    labels2d,
                    level_cam,
                    cfg.min_alpha,
                    n_threads=self.n_threads,
                    smoothing=cfg.label_smoothing,
                )
            out.append(Level(lv, obj, *steps[lv]))
        return out

    def localize(self, i: int, starts: list[np.ndarray], on_step=None) -> tuple[RefineResult, dict]:
        """Refine each start for query image i; the best result and its timing record."""
        image = self.scene.load_image(i)
        t0 = time.perf_counter()
        # Only the photometric objective depends on the start (its SH colours); the others
        # encode the query once for every start.
        shared = None if self.mode == "photometric" else self.levels(i, image, starts[0])
        results = [
            refine_pose(
                w2c,
                self.levels(i, image, w2c) if shared is None else shared,
                self.distance,
                self.bounds,
                self.cfg.patience,
                on_step,
                self.cfg.optimizer,
            )
            for w2c in starts
        ]
        best = pick_best(results)
        info = {
            "name": self.scene.names[i],
            "status": best.status,
            "seconds": time.perf_counter() - t0,
            "starts": len(starts),
            "initial_loss": best.initial_loss,
            "final_loss": best.final_loss,
            "levels": best.levels,
        }
        return best, info


def initial_poses(
    localizer: Localizer,
    queries: list[int],
    pairs: dict[str, list[str]] | None = None,
    init_poses: dict[str, np.ndarray] | None = None,
) -> dict[int, list[np.ndarray]]:
    """Starting poses per query: an external pose file, an external pairs file, or retrieval."""
    scene, k = localizer.scene, localizer.cfg.top_k
    starts: dict[int, list[np.ndarray]] = {}
    for i in queries:
        name = scene.names[i]
        if init_poses is not None:
            if name not in init_poses:
                raise InputError(f"the initial-pose file has no pose for query {name!r}")
            starts[i] = [init_poses[name]]
        elif pairs is not None:
            if name not in pairs:
                raise InputError(f"the pairs file has no database image for query {name!r}")
            starts[i] = [scene.w2c[scene.index(n)] for n in pairs[name][:k]]
        else:
            starts[i] = [scene.w2c[j] for j in localizer.retrieve(scene.load_image(i), k)]
    return starts


def resolve_model(path: str | Path) -> SceneModel | PrivateScene:
    """A run folder or scene file -> SceneModel; a private scene file -> PrivateScene."""
    from gsffs.checkpoint import read_checkpoint_meta
    from gsffs.model.scene_file import load_scene_model, resolve_model_path

    file = resolve_model_path(path)
    if read_checkpoint_meta(file).get("kind") == "gsffs.private_scene":
        return PrivateScene.load(file)
    return load_scene_model(file)


# ---- many queries, optionally in worker processes -------------------------------------------

_WORKER: dict = {}


def _worker_init(
    model_path: str,
    data: str,
    fmt: str,
    downscale: float,
    mode: str,
    cfg: LocalizeConfig,
    threads: int,
) -> None:

    from gsffs.data import load_scene

    set_threads(threads)
    scene = load_scene(data, format=fmt, downscale=downscale)
    _WORKER["localizer"] = Localizer(resolve_model(model_path), scene, mode, cfg, n_threads=threads)


def _worker_run(i: int, starts: list[np.ndarray]) -> tuple[int, np.ndarray, dict]:
    best, info = _WORKER["localizer"].localize(i, starts)
    return i, best.w2c, info


def localize_queries(
    localizer: Localizer,
    queries: list[int],
    starts: dict[int, list[np.ndarray]],
    workers: int = 1,
    worker_args: dict | None = None,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Localize every query; returns ({name: w2c}, per-query records in query order)."""
    import sys

    scene = localizer.scene
    poses: dict[str, np.ndarray] = {}
    records: dict[int, dict] = {}
    t0 = time.perf_counter()

    def report(k: int, info: dict) -> None:
        if progress:
            print(
                f"[localize] {k}/{len(queries)} {info['name']}: {info['status']}, "
                f"{info['seconds']:.1f} s, loss {info['initial_loss']:.4g} -> "
                f"{info['final_loss']:.4g} (elapsed {time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )

    if workers <= 1:
        for k, i in enumerate(queries, 1):

            def on_step(level: str, step: int, loss: float, _i=i, _k=k) -> None:
                if progress and step % 10 == 0:
                    print(
                        f"\r[localize] {_k}/{len(queries)} {scene.names[_i]} {level} step {step} "
                        f"loss {loss:.4g}   ",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )

            best, info = localizer.localize(i, starts[i], on_step)
            if progress:
                print("\r", end="", file=sys.stderr)
            poses[scene.names[i]], records[i] = best.w2c, info
            report(k, info)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        threads = max(1, (torch.get_num_threads() or 1) // workers)
        args = worker_args or {}
        with ProcessPoolExecutor(
            workers,
            mp_context=mp.get_context("spawn"),
            initializer=_worker_init,
            initargs=(
                args["model"],
                args["data"],
                args["format"],
                args["downscale"],
                localizer.mode,
                localizer.cfg,
                threads,
            ),
        ) as pool:
            futures = [pool.submit(_worker_run, i, starts[i]) for i in queries]
            for k, fut in enumerate(as_completed(futures), 1):
                i, w2c, info = fut.result()
                poses[scene.names[i]], records[i] = w2c, info
                report(k, info)
    ordered = {scene.names[i]: poses[scene.names[i]] for i in queries}
    return ordered, [records[i] for i in queries]
