"""The Ray Serve application: an HTTP front end and the localizer replicas behind it.

* :class:`SceneLocalizer` (the replicas, ``--replicas N`` or autoscaled): each holds every
  private scene of the server with a privacy-mode ``Localizer`` (one torch / numba thread,
  one Ray CPU, bound to its own core) and refines one query at a time; ``prefetch`` more
  wait at the replica so it never idles between two. Serve places the replicas on the
  cluster's nodes, restarts a dead one and routes each request to the less loaded of two.
* :class:`Ingress` (Serve's FastAPI ingress, no CPU reserved): authentication, size limit,
  schema checks, the client bundles, and the call to a replica with a deadline. A replica
  that dies under a request is retried on another (``attempts``: localization is a pure
  function of the request), after which, or past the deadline, or when too many requests
  wait, the answer is 503 with ``Retry-After``: a request is answered, never lost or left
  hanging.

Why no ``@serve.batch``: a query's refinement is a sequence of small renders and pose steps
on one core, and a batch of queries would still run one after the other; batching would
only make the first query of a batch wait for the last. The replica's prefetch queue is
what batching would buy here (no idle gap between queries).

Logs: Serve's own (``logging_config``: JSON lines under the Ray session's ``logs/serve``) and
one record per request from the front end (event, scene, status, times, attempts). Headers
are never logged, so neither is a token.
"""

# No "from __future__ import annotations": FastAPI reads the route signatures' types.
import asyncio
import logging
import os
import time

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from ray import serve

from gsffs.atomic import strict_json
from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.localize.config import LocalizeConfig
from gsffs.localize.query import QueryLabels
from gsffs.service.config import ServeConfig
from gsffs.service.scenes import SceneFacts
from gsffs.service.security import Tokens, is_scene_id
from gsffs.service.wire import WireError, pose_to_hloc

logger = logging.getLogger("ray.serve")

LOCALIZER = "SceneLocalizer"
INGRESS = "Ingress"


def _warm_up(localizer, private) -> None:
    """One query rendered at the first mapping view: loads the kernels, renders the retrieval
    database, and checks the scene localizes before the replica takes requests."""
    import torch

    views = private.views
    cam = views.cameras[0]
    w2c = torch.as_tensor(views.w2c[0], dtype=torch.float32)
    labels = {}
    for lv in private.levels:
        level_cam = cam.at_stride(private.coarse_stride) if lv == "coarse" else cam
        with torch.no_grad():
            out = private.render_labels(lv, w2c, level_cam, n_threads=localizer.n_threads)
        labels[lv] = out.render.argmax(-1).numpy().astype(np.int64)
    q = QueryLabels(labels, cam.width, cam.height, private.num_classes, cam, "warm-up")
    localizer.retrieve_labels(q, 1)
    localizer.localize_labels(q, cam, [views.w2c[0]], "warm-up")


def pin_to_cores(threads: int) -> list[int] | None:
    """Bind this replica's process (every thread of it) to ``threads`` cores chosen by its
    rank among the deployment's replicas on this node, so that replicas do not share cores
    and the scheduler does not move them: a one-thread refinement ran 1.4-2x faster pinned
    than free on this 2-core machine (0.26-0.33 s against 0.47-0.56 s per query). Returns the
    cores, or None where it cannot (no rank, one core, not Linux)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    try:
        rank = serve.get_replica_context().rank
    except Exception:  # noqa: BLE001 (outside Serve)
        return None
    local = int(getattr(rank, "local_rank", rank))
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        return None
    chosen = {cores[(local * threads + k) % len(cores)] for k in range(threads)}
    bind_process(chosen)
    return sorted(chosen)


def bind_process(cores: set[int]) -> None:
    """Every thread of this process (and those it starts later) on ``cores`` (Linux)."""
    for task in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(task), cores)
        except OSError:  # a thread that ended meanwhile
            pass


class SceneLocalizer:
    """A localizer replica: every scene of the server, privacy mode, one query at a time."""

    def __init__(self, scenes: dict, cfg: LocalizeConfig, threads: int, pin: bool = True) -> None:
        """``scenes``: {id: PrivateScene with its mapping views}; ``cfg``: the refinement;
        ``pin``: bind the replica to its own cores (:func:`pin_to_cores`)."""
        from gsffs.localize.pipeline import Localizer
        from gsffs.threads import set_threads

        self.cores = pin_to_cores(threads) if pin else None
        set_threads(threads)
        self.localizers = {
            sid: Localizer(private, None, "privacy", cfg, n_threads=threads)
            for sid, private in scenes.items()
        }
        for sid, private in scenes.items():
            _warm_up(self.localizers[sid], private)
        self._lock = asyncio.Lock()
        try:
            self.replica = serve.get_replica_context().replica_id.unique_id
        except Exception:  # noqa: BLE001 (outside Serve, e.g. a direct test)
            self.replica = f"pid{os.getpid()}"

    async def localize(self, scene_id: str, query: dict) -> dict:
        """Localize one checked query (``schema.check_request``'s dict) in scene ``scene_id``:
        ``{"w2c", "info", "replica", "replica_s"}``, or ``{"error"}`` for bad input."""
        async with self._lock:  # one refinement at a time: the replica has one core
            return await asyncio.to_thread(self._localize, scene_id, query)

    def _localize(self, scene_id: str, query: dict) -> dict:
        t0 = time.perf_counter()
        loc = self.localizers.get(scene_id)
        if loc is None:
            return {"error": f"no scene {scene_id!r} on this replica"}
        cam = query["camera"]
        # writable copies: arrays that came through Ray's object store are read-only views
        labels = {lv: np.array(m) for lv, m in query["labels"].items()}
        q = QueryLabels(labels, cam.width, cam.height, query["num_classes"], cam, query["name"])
        try:
            starts, retrieved = query.get("starts"), None
            if starts is None and query.get("descriptor") is not None:
                # the client's own descriptor instead of the one of its coarse map
                retrieved = loc.nearest_views(np.asarray(query["descriptor"]), loc.cfg.top_k)
                starts = [loc.views.w2c[j] for j in retrieved]
            best, info = loc.localize_labels(q, cam, starts, query["name"])
        except InputError as exc:
            return {"error": exc.problem}
        if retrieved is not None:
            info["retrieved_views"] = retrieved
        return {
            "w2c": best.w2c,
            "info": info,
            "replica": self.replica,
            "replica_s": time.perf_counter() - t0,
        }

    def whoami(self) -> dict:
        """This replica's id, process and cores: what ``GET /health`` asks of a replica."""
        return {"replica": self.replica, "pid": os.getpid(), "cores": self.cores}


app = FastAPI(title="gsffs localization service", docs_url=None, redoc_url=None)


def _error(
    status: int, problem: str, field: str | None = None, headers: dict | None = None
) -> JSONResponse:
    return JSONResponse({"error": problem, "field": field}, status_code=status, headers=headers)


def _unavailable(problem: str, retry_after: float = 1.0) -> JSONResponse:
    """503 with Retry-After: the client may try again (gsffs.client does, with backoff)."""
    return _error(503, problem, headers={"Retry-After": str(max(1, round(retry_after)))})


async def _read_body(request: Request, limit: int) -> bytes | None:
    """The body, or None as soon as it is known to exceed ``limit`` bytes."""
    length = request.headers.get("content-length")
    if length is not None:
        try:
            if int(length) > limit:
                return None
        except ValueError:
            return None
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            return None
        chunks.append(chunk)
    return b"".join(chunks)


async def _wait(response):
    return await response


async def call_localizer(
    handle, scene_id: str, query: dict, attempts: int, timeout_s: float
) -> tuple[dict | None, int, tuple[str, float] | None]:
    """Ask a localizer replica (``handle``), retrying on another when one dies under the
    request, within ``timeout_s``: (answer, attempts, None), or (None, attempts, (why,
    retry-after seconds)) when no replica could answer: the caller's 503."""
    from ray.exceptions import RayActorError
    from ray.serve.exceptions import (
        BackPressureError,
        DeploymentUnavailableError,
        ReplicaUnavailableError,
    )

    deadline = time.monotonic() + timeout_s
    attempt = 0
    while attempt < attempts:
        attempt += 1
        left = deadline - time.monotonic()
        if left <= 0:
            break
        response = handle.localize.remote(scene_id, query)
        try:
            return await asyncio.wait_for(_wait(response), left), attempt, None
        except asyncio.TimeoutError:
            response.cancel()
            return None, attempt, (f"not answered within {timeout_s:g} s", 5.0)
        except BackPressureError:
            return None, attempt, ("too many requests are waiting", 2.0)
        except (RayActorError, ReplicaUnavailableError, DeploymentUnavailableError) as exc:
            logger.warning(
                f"gsffs replica lost under a request (attempt {attempt}): {type(exc).__name__}",
                extra={"gsffs": {"event": "retry", "scene": scene_id, "attempt": attempt}},
            )
            await asyncio.sleep(min(0.2 * attempt, max(0.0, deadline - time.monotonic())))
    return None, attempt, (f"no replica could answer ({attempt} attempts): retry later", 2.0)


def replica_query(
    q: QueryLabels,
    camera: PinholeCamera,
    starts: list[np.ndarray] | None = None,
    descriptor: np.ndarray | None = None,
) -> dict:
    """What :meth:`SceneLocalizer.localize` takes: a query's label maps, its intrinsics (at
    the working resolution) and, optionally, its starts or retrieval descriptor."""
    return {
        "name": q.name or "query",
        "camera": camera,
        "num_classes": q.num_classes,
        "labels": q.labels,
        "starts": starts,
        "descriptor": descriptor,
    }


# Everything the routes use is defined above: serve.ingress copies the FastAPI app (and so
# the route functions, with the module globals they see) when the class is decorated.
@serve.ingress(app)
class Ingress:
    """The HTTP front end (see the module docstring and :mod:`gsffs.service.wire`)."""

    def __init__(
        self, localizer, facts: dict[str, SceneFacts], tokens: Tokens, cfg: ServeConfig
    ) -> None:
        self.localizer = localizer
        self.facts, self.tokens, self.cfg = facts, tokens, cfg

    def _log(self, event: str, status: int, **fields) -> None:
        record = {"event": event, "status": status, **fields}
        text = " ".join(f"{k}={v}" for k, v in record.items())
        logger.info(f"gsffs {text}", extra={"gsffs": record})

    def _scene(self, scene_id: str, authorization: str | None) -> SceneFacts | JSONResponse:
        """The scene a request names, if its token opens it; else the error answer."""
        opened = self.tokens.scenes_of(authorization)
        if not isinstance(opened, set):
            return _error(opened.status, opened.problem, headers={"WWW-Authenticate": "Bearer"})
        # an id is a key of the scenes loaded at start, never a path
        if not is_scene_id(scene_id) or scene_id not in self.facts:
            return _error(404, "no such scene")
        if scene_id not in opened:
            return _error(403, "this token does not open this scene")
        return self.facts[scene_id]

    @app.get("/health")
    async def health(self) -> JSONResponse:
        """200 when a localizer replica answers within 5 s, else 503."""
        try:
            await asyncio.wait_for(self._whoami(), 5.0)
        except Exception:  # noqa: BLE001 (any failure means: not ready)
            self._log("health", 503)
            return _unavailable("no localizer replica answers")
        return JSONResponse({"status": "ok", "scenes": len(self.facts)})

    async def _whoami(self) -> dict:
        return await self.localizer.whoami.remote()

    @app.get("/scenes")
    async def scenes(self, request: Request) -> JSONResponse:
        """The scenes the request's token opens: ids and sizes."""
        opened = self.tokens.scenes_of(request.headers.get("authorization"))
        if not isinstance(opened, set):
            return _error(opened.status, opened.problem, headers={"WWW-Authenticate": "Bearer"})
        return JSONResponse({"scenes": [self.facts[s].info() for s in sorted(opened)]})

    @app.get("/scenes/{scene_id}/client")
    async def client(self, scene_id: str, request: Request) -> Response:
        """The client bundle (safetensors), with an ETag: a cached copy is revalidated (304)."""
        facts = self._scene(scene_id, request.headers.get("authorization"))
        if isinstance(facts, JSONResponse):
            self._log("client", facts.status_code)
            return facts
        etag = f'"{facts.etag}"'
        headers = {"ETag": etag, "Cache-Control": "no-cache"}
        if request.headers.get("if-none-match") == etag:
            self._log("client", 304, scene=scene_id)
            return Response(status_code=304, headers=headers)
        self._log("client", 200, scene=scene_id, bytes=len(facts.bundle))
        return Response(facts.bundle, media_type="application/octet-stream", headers=headers)

    @app.post("/scenes/{scene_id}/localize")
    async def localize(self, scene_id: str, request: Request) -> JSONResponse:
        t0 = time.perf_counter()
        answer, fields = await self._localize(scene_id, request)
        fields["server_s"] = round(time.perf_counter() - t0, 6)
        self._log("localize", answer.status_code, scene=scene_id, **fields)
        return answer

    async def _localize(self, scene_id: str, request: Request) -> tuple[JSONResponse, dict]:
        from gsffs.service.schema import check_request, parse_request

        t0 = time.perf_counter()
        facts = self._scene(scene_id, request.headers.get("authorization"))
        if isinstance(facts, JSONResponse):
            return facts, {}
        kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if kind != "application/json":
            why = "images are refused; " if kind.startswith(("image/", "multipart/")) else ""
            return _error(415, f"{why}send the label maps as application/json"), {}
        body = await _read_body(request, self.cfg.max_request_bytes)
        if body is None:
            limit = self.cfg.max_request_bytes
            return _error(413, f"the request is larger than {limit} bytes"), {}
        try:
            req = parse_request(body)
            if req.nets is not None and req.nets != facts.etag:
                return _error(
                    409,
                    "the scene's client nets changed: download them again and recompute the "
                    "label maps",
                    "nets",
                ), {}
            query = check_request(req, facts, self.cfg.max_starts)
        except WireError as exc:
            return _error(422, exc.problem, exc.field), {"field": exc.field}
        decode_s = time.perf_counter() - t0
        out, attempts, failure = await call_localizer(
            self.localizer, scene_id, query, self.cfg.attempts, self.cfg.request_timeout_s
        )
        fields = {"attempts": attempts, "decode_s": round(decode_s, 6)}
        if failure is not None:
            return _unavailable(*failure), fields
        if "error" in out:
            return _error(422, out["error"]), fields
        info = out["info"]
        fields.update(refine_s=round(info["seconds"], 6), replica=out["replica"])
        return JSONResponse(
            strict_json(
                {
                    "scene": scene_id,
                    "name": req.name,
                    "pose": pose_to_hloc(out["w2c"]),
                    "status": info["status"],
                    "loss": info["final_loss"],
                    "initial_loss": info["initial_loss"],
                    "confidence": info.get("confidence"),
                    "probe": info.get("probe"),
                    "starts": info["starts"],
                    "retrieved_views": info.get("retrieved_views"),
                    "levels": info["levels"],
                    "timing": {
                        "refine_s": info["seconds"],
                        "replica_s": out["replica_s"],
                        "server_s": time.perf_counter() - t0,
                        "attempts": attempts,
                    },
                    "replica": out["replica"],
                }
            )
        ), fields


def build_app(
    cfg: ServeConfig, scenes: dict, facts: dict[str, SceneFacts], tokens: Tokens
) -> serve.Application:
    """The Serve application: ``Ingress`` bound to the ``SceneLocalizer`` replicas.

    ``scenes``: {id: PrivateScene} (what the replicas localize in; shipped to them through
    Ray, so no node needs the scene folder); ``facts``: what the front end checks against.
    """
    localizers = localizer_deployment(cfg).bind(
        scenes, localize_config(cfg), cfg.threads, cfg.pin_cores
    )
    return ingress_deployment().bind(localizers, facts, tokens, cfg)


def localize_config(cfg: ServeConfig) -> LocalizeConfig:
    """The refinement schedule: ``cfg.profile`` with ``cfg.overrides``."""
    from gsffs.configs import apply_overrides
    from gsffs.localize.config import LOCALIZE_PROFILES

    return apply_overrides(LOCALIZE_PROFILES[cfg.profile], cfg.overrides)


def localizer_deployment(cfg: ServeConfig, name: str = LOCALIZER) -> serve.Deployment:
    """The localizer replicas as ``cfg`` sizes them (fixed count, or autoscaled)."""
    threads = str(cfg.threads)
    options: dict = {
        "name": name,
        "max_ongoing_requests": 1 + cfg.prefetch,
        "max_queued_requests": cfg.max_queued,
        "ray_actor_options": {
            "num_cpus": cfg.replica_cpus,
            # thread pools are sized when torch / numba load: set before the replica starts
            "runtime_env": {
                "env_vars": {
                    "OMP_NUM_THREADS": threads,
                    "MKL_NUM_THREADS": threads,
                    "NUMBA_NUM_THREADS": threads,
                }
            },
        },
        "graceful_shutdown_timeout_s": 5,
    }
    if cfg.max_replicas is not None and cfg.max_replicas > cfg.replicas:
        options["autoscaling_config"] = {
            "min_replicas": cfg.replicas,
            "max_replicas": cfg.max_replicas,
            "target_ongoing_requests": 1,
        }
    else:
        options["num_replicas"] = cfg.replicas
    return serve.deployment(SceneLocalizer, **options)


def ingress_deployment() -> serve.Deployment:
    """The HTTP front end: async, no CPU reserved (it waits on the replicas)."""
    return serve.deployment(
        Ingress,
        name=INGRESS,
        num_replicas=1,
        max_ongoing_requests=1000,
        ray_actor_options={"num_cpus": 0},
    )
