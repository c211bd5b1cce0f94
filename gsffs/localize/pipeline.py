"""Localizing query images in a trained scene: retrieval, then refinement (coarse, then fine).

Modes (paper sec. 3.3 and 4; docs/method.md §1):
* ``feature``: align the query's encoder features with rendered features;
* ``privacy``: align the query's label map (segmentation head argmax) with rendered one-hot
  labels of the private scene (a full model is converted in memory first);
* ``photometric``: align RGB ("Vanilla-GS", the paper's baseline).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import torch

from gsffs.data import Scene
from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.geometry.conventions import camera_center
from gsffs.localize.config import MODES, RENDER_MODES, RETRIEVALS, SEARCHES, LocalizeConfig
from gsffs.localize.objectives import (
    feature_agreement,
    feature_objective,
    label_agreement,
    label_objective,
    photometric_objective,
)
from gsffs.localize.query import QueryLabels, level_mask, query_labels
from gsffs.localize.refine import (
    OPTIMIZERS,
    Level,
    RefineResult,
    pick_best,
    refine_pose,
    scene_bounds,
)
from gsffs.localize.retrieval import gem_pool, label_descriptor, thumbnail_descriptor, top_k
from gsffs.localize.search import search, view_spacing_deg
from gsffs.model.encoders import FeatureEncoders
from gsffs.model.query_nets import QueryNets
from gsffs.model.scene_file import MapViews, PrivateScene, SceneModel, load_model
from gsffs.render import rasterize
from gsffs.threads import adapt_threads, set_threads, user_set_threads


class Localizer:
    """Holds a scene representation in one mode and localizes query images of ``scene``."""

    def __init__(
        self,
        model: SceneModel | PrivateScene,
        scene: Scene | None,
        mode: str,
        cfg: LocalizeConfig,
        n_threads: int | None = None,
        nets: QueryNets | None = None,
    ) -> None:
        """``scene`` holds the queries (and the mapping cameras, unless a private scene file
        holds them: then ``scene`` may be None and only label maps localize). ``nets``: the
        query-side nets of a private scene (its ``.nets.safetensors``), needed to localize
        query images with it; label maps a client computed need none. A full model brings
        its own."""
        if mode not in MODES:
            raise InputError(f"mode must be one of {MODES}, got {mode!r}")
        if cfg.optimizer not in OPTIMIZERS:
            raise InputError(f"optimizer must be one of {OPTIMIZERS}, got {cfg.optimizer!r}")
        if cfg.search not in SEARCHES:
            raise InputError(f"search must be one of {SEARCHES}, got {cfg.search!r}")
        if isinstance(model, PrivateScene) and mode != "privacy":
            raise InputError(
                f"a private scene holds geometry and labels only: --mode {mode} needs the "
                "full model",
                model.path,
            )
        if mode == "feature" and model.features is None:
            raise InputError("this model has no feature field: train the joint phase", model.path)
        views = getattr(model, "views", None)
        # scene indices of the mapping views, where they come from the scene
        self.mapping: list[int] | None = None
        if views is None:
            if scene is None:
                raise InputError(
                    "this private scene file holds no mapping views: give the scene's data "
                    "folder, or export it again with gsffs export-private (it stores them)",
                    getattr(model, "path", None),
                )
            views = MapViews.from_scene(scene)
            self.mapping = scene.split("mapping") or list(range(len(scene)))
        if isinstance(model, SceneModel):
            if nets is not None:
                raise InputError("a full model brings its own query nets: give no nets file")
            nets = model.query_nets() if model.features is not None else None
            if mode == "privacy":
                model = model.private(views)
        elif nets is not None:
            nets.check_matches(model)
        self.model, self.scene, self.mode, self.cfg = model, scene, mode, cfg
        self.views = views
        self.n_threads = n_threads
        self.distance = views.distance
        self.bounds = scene_bounds(camera_center(views.w2c))
        # cfg.search with "auto" resolved for this map
        self.search_policy = cfg.search
        if cfg.search == "auto":
            sparse = view_spacing_deg(views.w2c) > cfg.search_sparse_deg
            self.search_policy = "always" if sparse else "fallback"
        self.encoders = None if nets is None else nets.encoders
        # the coarse level's pixel size: the private map's own, or the full model's encoders'
        if isinstance(model, PrivateScene):
            self.coarse_stride = model.coarse_stride
        else:  # no feature field (photometric on geometry only): no coarse level either
            self.coarse_stride = 1 if nets is None else nets.coarse_stride
        # What does not depend on the query: the splats and each level's channels (features
        # in feature mode, one-hot labels in privacy mode; photometric colours depend on the
        # start and are evaluated per query).
        self.splats = model.splats()
        if cfg.render_mode not in RENDER_MODES:
            raise InputError(f"render_mode must be one of {RENDER_MODES}, got {cfg.render_mode!r}")
        self.render_mode = model.render_mode if cfg.render_mode == "auto" else cfg.render_mode
        self.channels = (
            {} if mode == "photometric" else {lv: model.level_channels(lv) for lv in model.levels}
        )
        self._db: np.ndarray | None = None

    def _scene(self) -> Scene:
        if self.scene is None:
            raise InputError("this localizer has no scene: it localizes label maps only")
        return self.scene

    # ---- retrieval ------------------------------------------------------------------------
    def _retrieval_kind(self) -> str:
        kind = self.cfg.retrieval
        if kind == "auto":
            if self.mode == "privacy":
                kind = "labels"
            else:
                kind = "encoder" if self.encoders is not None else "thumbnail"
        if self.mode == "privacy" and kind != "labels":
            raise InputError(
                f"privacy localization reads no image of the map, and retrieval {kind!r} "
                "describes the mapping images: use retrieval 'labels' (the default), a pairs "
                "file or initial poses"
            )
        if kind not in RETRIEVALS:
            raise InputError(f"retrieval must be one of {RETRIEVALS}, got {kind!r}")
        return kind

    def _descriptor(self, image: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """The retrieval descriptor of an image; ``mask`` (True = use) leaves pixels out of a
        label descriptor (the other kinds describe the whole image)."""
        kind = self._retrieval_kind()
        if kind == "thumbnail":
            return thumbnail_descriptor(image)
        encoders = self.require_encoders(f"retrieval {kind!r} of a query image")
        if kind == "labels":
            q = query_labels(encoders, image, levels=list(self.channels), mask=mask)
            return self._label_descriptor(q)
        with torch.no_grad():
            enc = encoders(torch.from_numpy(image).permute(2, 0, 1)[None])
        return gem_pool(enc["coarse"][0]).numpy()

    def require_encoders(self, what: str) -> FeatureEncoders:
        """The query-side encoders, or an error saying that ``what`` needs them."""
        if self.encoders is None:
            raise InputError(
                f"{what} needs the scene's query nets: give the private map's "
                "NAME.nets.safetensors (gsffs export-private writes it), or localize the label "
                "maps a client computed (gsffs query-labels)",
                getattr(self.model, "path", None),
            )
        return self.encoders

    def _retrieval_level(self) -> str:
        return "coarse" if "coarse" in self.channels else next(iter(self.channels))

    def _label_descriptor(self, q: QueryLabels) -> np.ndarray:
        return label_descriptor(q.labels[self._retrieval_level()], q.num_classes)

    def rendered_labels(self, j: int) -> np.ndarray:
        """The label map the scene renders at mapping view j's pose, at the retrieval level's
        resolution: argmax of the blended one-hot labels, -1 where alpha < min_alpha."""
        level = self._retrieval_level()
        cam = self.views.cameras[j]
        if level == "coarse":
            cam = cam.at_stride(self.coarse_stride)
        w2c = torch.as_tensor(self.views.w2c[j], dtype=torch.float32)
        with torch.no_grad():
            out = rasterize(
                *self.splats,
                self.channels[level],
                w2c,
                cam,
                n_threads=self.n_threads,
                mode=self.render_mode,
            )
        labels = out.render.argmax(-1)
        labels[out.alpha < self.cfg.min_alpha] = -1
        return labels.numpy()

    def _database(self) -> np.ndarray:
        if self._db is None:
            if self._retrieval_kind() == "labels":
                k = self.channels[self._retrieval_level()].shape[1]
                rows = [
                    label_descriptor(self.rendered_labels(j), k) for j in range(len(self.views))
                ]
            else:
                scene = self._scene()
                rows = [self._descriptor(scene.load_image(i)) for i in self.mapping]
            self._db = np.stack(rows)
        return self._db

    def retrieve(self, image: np.ndarray, k: int, mask: np.ndarray | None = None) -> list[int]:
        """The k mapping views (indices into ``self.views``) most similar to ``image``."""
        return self.nearest_views(self._descriptor(image, mask), k)

    def retrieve_labels(self, q: QueryLabels, k: int) -> list[int]:
        """Like :meth:`retrieve`, from the label maps a client sent (privacy mode)."""
        return self.nearest_views(self._label_descriptor(q), k)

    def nearest_views(self, desc: np.ndarray, k: int) -> list[int]:
        """The k mapping views whose retrieval descriptors are nearest ``desc`` (a descriptor
        of this localizer's kind, e.g. a client's own label descriptor)."""
        return [int(j) for j in top_k(desc[None], self._database(), k)[0]]

    # ---- refinement -----------------------------------------------------------------------
    def _rendering(self) -> dict:
        """How every objective renders and which pixels it drops, beside ``min_alpha``."""
        return dict(
            n_threads=self.n_threads,
            mode=self.render_mode,
            max_distortion=self.cfg.max_distortion,
        )

    def query_mask(self, i: int) -> np.ndarray | None:
        """Query i's mask [H, W] (True = use) where the scene provides masks, else None."""
        scene = self._scene()
        return scene.load_mask(i) if scene.has_masks else None

    def levels(self, i: int, image: np.ndarray, init_w2c: np.ndarray) -> list[Level]:
        cfg, cam = self.cfg, self._scene().cameras[i]
        img_t = torch.from_numpy(image)
        mask = self.query_mask(i)
        if self.mode == "photometric":
            center = torch.as_tensor(camera_center(init_w2c), dtype=torch.float32)
            obj = photometric_objective(
                self.splats,
                self.model.colors(center),
                img_t,
                cam,
                cfg.min_alpha,
                None if mask is None else torch.from_numpy(mask),
                **self._rendering(),
            )
            return [
                Level(
                    "rgb",
                    obj,
                    cfg.photometric_steps,
                    cfg.photometric_lr,
                    step_tolerance=cfg.fine_step_tolerance,
                )
            ]
        if self.mode == "privacy":
            encoders = self.require_encoders("privacy localization of a query image")
            q = query_labels(encoders, image, levels=list(self.channels), mask=mask)
            return self.label_levels(q, cam)
        with torch.no_grad():
            enc = self.encoders(img_t.permute(2, 0, 1)[None])
        stride = self.encoders.coarse_stride
        steps = _level_schedules(cfg)
        out = []
        for lv in ("coarse", "fine"):
            if lv not in self.channels:
                continue
            level_cam = cam.at_stride(stride) if lv == "coarse" else cam
            level_mask_t = None
            if mask is not None:
                level_mask_t = torch.from_numpy(
                    level_mask(mask, (level_cam.height, level_cam.width))
                )
            args = (self.splats, self.channels[lv], enc[lv][0], level_cam, cfg.min_alpha)
            obj = feature_objective(
                *args, level_mask_t, **self._rendering(), robust=cfg.robust_features
            )
            agree = feature_agreement(*args, level_mask_t, **self._rendering())
            n_steps, lr, tolerance = steps[lv]
            out.append(Level(lv, obj, n_steps, lr, agree, tolerance))
        return out

    def label_levels(self, q: QueryLabels, camera: PinholeCamera) -> list[Level]:
        """The privacy mode's levels from a query's label maps (all a client sends) and the
        intrinsics of its image (``camera``, at the working resolution)."""
        if self.mode != "privacy":
            raise InputError(f"label maps localize in privacy mode, not {self.mode!r}")
        if (q.width, q.height) != (camera.width, camera.height):
            raise InputError(
                f"the label maps were computed from a {q.width}x{q.height} image, the camera "
                f"is {camera.width}x{camera.height}"
            )
        cfg = self.cfg
        steps = _level_schedules(cfg)
        out = []
        for lv in ("coarse", "fine"):
            if lv not in self.channels:
                continue
            if lv not in q.labels:
                raise InputError(f"the query's label maps have no {lv!r} level")
            k = self.channels[lv].shape[1]
            if q.num_classes != k:
                raise InputError(f"the label maps have {q.num_classes} classes, the scene {k}")
            level_cam = camera.at_stride(self.coarse_stride) if lv == "coarse" else camera
            labels2d = torch.from_numpy(q.labels[lv])
            if tuple(labels2d.shape) != (level_cam.height, level_cam.width):
                raise InputError(
                    f"the {lv} label map is {tuple(labels2d.shape)}, expected "
                    f"{(level_cam.height, level_cam.width)} for this camera"
                )
            args = (self.splats, self.channels[lv], labels2d, level_cam, cfg.min_alpha)
            obj = label_objective(*args, smoothing=cfg.label_smoothing, **self._rendering())
            agree = label_agreement(*args, **self._rendering())
            n_steps, lr, tolerance = steps[lv]
            out.append(Level(lv, obj, n_steps, lr, agree, tolerance))
        return out

    def localize(self, i: int, starts: list[np.ndarray], on_step=None) -> tuple[RefineResult, dict]:
        """Refine each start for query image i; the best result and its timing record."""
        image = self._scene().load_image(i)
        t0 = time.perf_counter()
        # Only the photometric objective depends on the start (its SH colours); the others
        # encode the query once for every start.
        if self.mode == "photometric":
            results = [
                _refine_starts(self, self.levels(i, image, w2c), [w2c], on_step)[0]
                for w2c in starts
            ]
        else:
            results = _refine_starts(self, self.levels(i, image, starts[0]), starts, on_step)
        return self._record(self.scene.names[i], results, t0)

    def localize_labels(
        self,
        q: QueryLabels,
        camera: PinholeCamera | None = None,
        starts: list[np.ndarray] | None = None,
        name: str = "query",
        on_step=None,
    ) -> tuple[RefineResult, dict]:
        """Privacy localization from what a client sends: its label maps and intrinsics
        (``camera``, default: the one the label maps carry). ``starts``: initial poses
        (default: the retrieved mapping poses, ``cfg.top_k``, whose indices into
        ``self.views`` the record gives as ``retrieved_views``)."""
        t0 = time.perf_counter()
        camera = camera or q.camera
        if camera is None:
            raise InputError(f"query {name!r}: no intrinsics given and none in its label maps")
        retrieved = None
        if starts is None:
            retrieved = self.retrieve_labels(q, self.cfg.top_k)
            starts = [self.views.w2c[j] for j in retrieved]
        results = _refine_starts(self, self.label_levels(q, camera), starts, on_step)
        best, info = self._record(name, results, t0)
        if retrieved is not None:  # which mapping views seeded the refinement
            info["retrieved_views"] = retrieved
        return best, info

    def _record(
        self, name: str, results: list[RefineResult], t0: float
    ) -> tuple[RefineResult, dict]:
        best = pick_best(results)
        info = {
            "name": name,
            "status": best.status,
            "seconds": time.perf_counter() - t0,
            "starts": len(results),
            "initial_loss": best.initial_loss,
            "final_loss": best.final_loss,
            "levels": best.levels,
            "confidence": best.confidence,
            "probe": best.probe.as_dict() if best.probe is not None else None,
        }
        return best, info


def _level_schedules(cfg: LocalizeConfig) -> dict[str, tuple[int, float, float]]:
    """Per feature / label level: (steps, learning rate, step tolerance)."""
    return {
        "coarse": (cfg.coarse_steps, cfg.coarse_lr, cfg.coarse_step_tolerance),
        "fine": (cfg.fine_steps, cfg.fine_lr, cfg.fine_step_tolerance),
    }


def _refine_starts(
    localizer: Localizer, levels: list[Level], starts: list[np.ndarray], on_step=None
) -> list[RefineResult]:
    """Refine every start through ``levels`` (``localizer.search_policy`` "off"); "always":
    search around the starts first and refine the best candidates (one result); "fallback":
    refine the starts, and only if the best of them is not "ok", search too and keep the
    better one (:func:`_better`)."""
    cfg, policy = localizer.cfg, localizer.search_policy

    def refine(w2c: np.ndarray, run: list[Level], probe: bool) -> RefineResult:
        return refine_pose(
            w2c,
            run,
            localizer.distance,
            localizer.bounds,
            cfg.patience,
            on_step,
            cfg.optimizer,
            probe,
            cfg.min_confidence if probe else 0.0,
        )

    if policy == "off" or not levels:
        return [refine(w2c, levels, cfg.probe) for w2c in starts]
    plain = None
    if policy == "fallback":
        results = [refine(w2c, levels, cfg.probe) for w2c in starts]
        plain = pick_best(results)
        if plain.status == "ok":
            return results
    searched = _searched(localizer, levels, starts, refine)
    if plain is None:
        return [searched]
    if _better(searched, plain):
        return [searched]
    plain.levels.insert(0, searched.levels[0])  # the search ran: its record and time
    return [plain]


def _searched(localizer: Localizer, levels: list[Level], starts, refine) -> RefineResult:
    """The search (localize.search) around ``starts``, then the kept candidates race through
    the first level and the winner goes on alone."""
    cfg = localizer.cfg
    t0 = time.perf_counter()
    # Candidates are ranked by a level's agreement where it has one: the objective is a mean
    # over the pixels the render covers, which a pose that sees a sliver of the scene can
    # make small; the agreement counts an uncovered pixel as unexplained.
    by = next((lv for lv in levels if lv.name == cfg.search_level), levels[-1])
    rank = by.objective if by.agreement is None else lambda w2c: -by.agreement(w2c)
    kept, found = search(
        rank,
        starts,
        localizer.distance,
        localizer.views.w2c,
        cfg.search_angles,
        cfg.search_keep,
        cfg.search_rounds,
    )
    searched = {
        "level": f"search ({by.name})",
        "steps": found["evaluated"],
        "ms_per_step": 1000 * (time.perf_counter() - t0) / found["evaluated"],
        "first_loss": found["start_score"],  # at the (first) start
        "best_loss": found["best_score"],
        "status": "ok",
    }
    if len(levels) == 1:
        best = pick_best([refine(w2c, levels, cfg.probe) for w2c in kept])
        best.levels.insert(0, searched)
        return best
    # the race needs no confidence: only the winner's last level reports one
    race = [dataclasses.replace(levels[0], agreement=None)]
    lead = pick_best([refine(w2c, race, False) for w2c in kept])
    rest = refine(lead.w2c, levels[1:], cfg.probe)
    return RefineResult(
        rest.w2c,
        rest.status,
        found["start_score"],
        rest.final_loss,
        [searched, *lead.levels, *rest.levels],
        rest.probe,
        rest.confidence,
    )


def _better(a: RefineResult, b: RefineResult) -> bool:
    """Whether ``a`` is the better estimate: "ok" beats any other status; between equals,
    the higher confidence (coverage counted), else the lower final loss. Not the loss
    first: a mean over the covered pixels can be lower at a pose that sees less."""
    if (a.status == "ok") != (b.status == "ok"):
        return a.status == "ok"
    if a.confidence is not None and b.confidence is not None:
        return a.confidence > b.confidence
    return a.final_loss < b.final_loss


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
            image, mask = scene.load_image(i), localizer.query_mask(i)
            starts[i] = [localizer.views.w2c[j] for j in localizer.retrieve(image, k, mask)]
    return starts


# ---- many queries, optionally in worker processes -------------------------------------------


def _print_progress(k: int, n: int, info: dict, t0: float) -> None:
    import sys

    # Per level: each level has its own objective, so a coarse loss and a fine one are not
    # comparable.
    losses = ", ".join(
        f"{lv['level']} {lv['first_loss']:.4g} -> {lv['best_loss']:.4g}" for lv in info["levels"]
    )
    print(
        f"[localize] {k}/{n} {info['name']}: {info['status']}, {info['seconds']:.1f} s, loss "
        f"{losses} (elapsed {time.perf_counter() - t0:.0f} s)",
        file=sys.stderr,
        flush=True,
    )


def localize_label_queries(
    localizer: Localizer,
    queries: list[QueryLabels],
    starts: dict[str, list[np.ndarray]] | None = None,
    progress: bool = True,
    on_result: Callable[[str, np.ndarray, dict], None] | None = None,
) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Privacy localization of label maps (each with its ``name`` and ``camera``), as a
    privacy server runs it; ``starts``: initial poses per name (default: label retrieval).
    Returns ({name: w2c}, records in query order); ``on_result(name, w2c, record)`` as each
    query finishes."""
    poses: dict[str, np.ndarray] = {}
    records = []
    t0 = time.perf_counter()
    adapt = localizer.n_threads is None and not user_set_threads()
    for k, q in enumerate(queries, 1):
        if adapt:
            adapt_threads()
        best, info = localizer.localize_labels(
            q, starts=None if starts is None else starts[q.name], name=q.name
        )
        poses[q.name] = best.w2c
        records.append(info)
        if on_result is not None:
            on_result(q.name, best.w2c, info)
        if progress:
            _print_progress(k, len(queries), info, t0)
    return poses, records


_WORKER: dict = {}


def _worker_init(
    model_path: str,
    nets_file: str | None,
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
    nets = None if nets_file is None else QueryNets.load(nets_file)
    _WORKER["localizer"] = Localizer(
        load_model(model_path), scene, mode, cfg, n_threads=threads, nets=nets
    )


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
    on_result: Callable[[int, np.ndarray, dict], None] | None = None,
) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Localize every query; returns ({name: w2c}, per-query records in query order).

    ``on_result(i, w2c, record)`` is called as each query finishes (the CLI writes its
    outputs there, so that an interrupted run keeps what it finished).
    """
    import sys

    scene = localizer.scene
    poses: dict[str, np.ndarray] = {}
    records: dict[int, dict] = {}
    t0 = time.perf_counter()

    def report(k: int, info: dict) -> None:
        if progress:
            _print_progress(k, len(queries), info, t0)

    if workers <= 1:
        adapt = localizer.n_threads is None and not user_set_threads()
        for k, i in enumerate(queries, 1):
            if adapt:  # no thread count given: as many as there are free cores
                adapt_threads()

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
            if on_result is not None:
                on_result(i, best.w2c, info)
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
                args.get("nets"),
                args["data"],
                args["format"],
                args["downscale"],
                localizer.mode,
                localizer.cfg,
                threads,
            ),
        ) as pool:
            futures = [pool.submit(_worker_run, i, starts[i]) for i in queries]
            try:
                for k, fut in enumerate(as_completed(futures), 1):
                    i, w2c, info = fut.result()
                    poses[scene.names[i]], records[i] = w2c, info
                    if on_result is not None:
                        on_result(i, w2c, info)
                    report(k, info)
            except KeyboardInterrupt:  # the queries running finish, no new one starts
                pool.shutdown(cancel_futures=True)
                raise
    ordered = {scene.names[i]: poses[scene.names[i]] for i in queries}
    return ordered, [records[i] for i in queries]
