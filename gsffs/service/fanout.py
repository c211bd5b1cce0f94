"""A query set localized through the service's replicas: the Ray engine of ``gsffs localize``.

:func:`localize_queries_ray` has the shape of ``gsffs.localize.pipeline.localize_queries``
(same arguments for the queries and starts, same ``on_result``, same return value) and the
same division of work as a client and the server: here, in the caller's process, the query
images are read and their label maps computed; the pose refinement runs in the
:class:`~gsffs.service.deployments.SceneLocalizer` replicas, on this machine's cores or a Ray
cluster's nodes (``address``), with the retries of the HTTP front end when a replica dies.
Privacy mode only: what the replicas hold is the private scene.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gsffs.errors import InputError


def localize_queries_ray(
    localizer,
    queries: list[int],
    starts: dict[int, list[np.ndarray]],
    replicas: int = 2,
    address: str | None = None,
    threads: int = 1,
    progress: bool = True,
    on_result: Callable[[int, np.ndarray, dict], None] | None = None,
    replica_cpus: float = 1.0,
    attempts: int = 3,
    timeout_s: float = 600.0,
) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Localize every query of ``localizer.scene`` on ``replicas`` Serve replicas (``threads``
    each); returns ({name: w2c}, per-query records in query order), as ``localize_queries``.

    ``address``: a Ray cluster to join (default: the running Ray instance, else a new local
    one, shut down at the end). ``on_result(i, w2c, record)`` is called in this thread as
    each query finishes. A query no replica could answer after ``attempts`` raises.
    """
    import ray
    from ray import serve

    from gsffs.service.config import ServeConfig
    from gsffs.service.deployments import call_localizer, localizer_deployment, replica_query
    from gsffs.service.server import init_ray

    if localizer.mode != "privacy":
        raise InputError(
            f"the Ray engine localizes in privacy mode (the replicas hold the private scene), "
            f"not {localizer.mode!r}"
        )
    if localizer.scene is None:
        raise InputError("the Ray engine reads the query images: the localizer needs a scene")
    scene = localizer.scene
    private = localizer.model
    if private.views is None:  # a private file without views, localized with its data folder
        private = dataclasses.replace(private, views=localizer.views)
    app_name = f"gsffs-fanout-{os.getpid()}"
    cfg = ServeConfig(
        scenes=Path("."),
        tokens=Path("."),
        address=address,
        replicas=replicas,
        threads=threads,
        replica_cpus=replica_cpus,
        app_name=app_name,
    )
    started_ray = not ray.is_initialized()
    if started_ray:
        init_ray(cfg, log_to_driver=False)
    try:
        started_serve = _start_serve_without_http()
        handle = serve.run(
            localizer_deployment(cfg).bind({"scene": private}, localizer.cfg, threads, True),
            name=app_name,
            route_prefix=None,
        )
        poses: dict[str, np.ndarray] = {}
        records: dict[int, dict] = {}
        t0 = time.perf_counter()

        async def one(i: int) -> tuple[int, dict]:
            cam = scene.cameras[i]
            q = _labels(localizer, i)
            query = replica_query(q, cam, starts[i])
            out, tries, failure = await call_localizer(handle, "scene", query, attempts, timeout_s)
            if failure is not None:
                raise RuntimeError(f"query {scene.names[i]!r}: {failure[0]}")
            if "error" in out:
                raise InputError(f"query {scene.names[i]!r}: {out['error']}")
            return i, out

        async def run_all() -> None:
            tasks = []
            for i in queries:  # labels are computed here, one query after the other
                tasks.append(asyncio.ensure_future(one(i)))
                await asyncio.sleep(0)
            try:
                for k, fut in enumerate(asyncio.as_completed(tasks), 1):
                    i, out = await fut
                    w2c, info = np.array(out["w2c"]), out["info"]  # writable, off the store
                    poses[scene.names[i]], records[i] = w2c, info
                    if on_result is not None:
                        on_result(i, w2c, info)
                    if progress:
                        print(
                            f"[localize] {k}/{len(queries)} {info['name']}: {info['status']}, "
                            f"{info['seconds']:.1f} s on replica {out['replica']} (elapsed "
                            f"{time.perf_counter() - t0:.0f} s)",
                            file=sys.stderr,
                            flush=True,
                        )
            finally:
                for t in tasks:
                    t.cancel()

        asyncio.run(run_all())
    finally:
        try:
            serve.delete(app_name)
            if started_serve:
                serve.shutdown()
        finally:
            if started_ray:
                ray.shutdown()
    return {scene.names[i]: poses[scene.names[i]] for i in queries}, [records[i] for i in queries]


def _labels(localizer, i: int):
    from gsffs.localize.query import query_labels

    scene = localizer.scene
    image, cam, mask = scene.load_image(i), scene.cameras[i], localizer.query_mask(i)
    levels = list(localizer.channels)
    return query_labels(
        localizer.require_encoders("privacy localization of query images"),
        image,
        cam,
        scene.names[i],
        levels,
        mask,
    )


def _start_serve_without_http() -> bool:
    """Start Serve without an HTTP proxy (handles only) unless it runs; whether it started."""
    from ray import serve

    from gsffs.service.server import serve_running

    if serve_running():
        return False
    serve.start(proxy_location="Disabled")
    return True
