"""Starting and stopping the service: what ``gsffs serve`` runs, and what the tests call.

:func:`start` checks everything it was given before Ray starts (every scene file validated,
full scenes refused, one token per scene), then starts a local Ray instance, or joins
``cfg.address``, deploys the application (:mod:`gsffs.service.deployments`) and returns once
every replica has loaded its scenes and localized a warm-up query. :func:`serve_forever`
adds the wait for Ctrl-C / SIGTERM and the clean stop. The driver logs JSON lines on stderr.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone

from gsffs.errors import InputError
from gsffs.service.config import ServeConfig
from gsffs.service.scenes import SceneFacts, load_scene_dir
from gsffs.service.security import Tokens


def log_event(event: str, **fields) -> None:
    """One structured log line (JSON) of the server's driver on stderr."""
    record = {
        "time": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "component": "gsffs.serve",
        "event": event,
        **fields,
    }
    print(json.dumps(record), file=sys.stderr, flush=True)


def check_config(cfg: ServeConfig) -> None:
    """Settings that would fail later, refused now with the option named."""
    from gsffs.configs import apply_overrides
    from gsffs.localize.config import LOCALIZE_PROFILES

    if not 1 <= cfg.port <= 65535:
        raise InputError(f"--port must be in 1..65535, got {cfg.port}")
    if cfg.replicas < 1 or cfg.threads < 1 or cfg.attempts < 1 or cfg.prefetch < 0:
        raise InputError("replicas, threads and attempts must be >= 1, prefetch >= 0")
    if cfg.max_replicas is not None and cfg.max_replicas < cfg.replicas:
        raise InputError(f"--max-replicas {cfg.max_replicas} is below --replicas {cfg.replicas}")
    if cfg.max_request_bytes < 1024:
        raise InputError("the request size limit must be at least 1024 bytes")
    apply_overrides(LOCALIZE_PROFILES[cfg.profile], cfg.overrides)


@dataclass
class RunningService:
    """A deployed service: its URL and scenes; :meth:`stop` undoes what :func:`start` did."""

    url: str
    cfg: ServeConfig
    facts: dict[str, SceneFacts]
    started_ray: bool
    started_serve: bool
    stopped: bool = field(default=False, repr=False)

    def stop(self) -> None:
        """Delete the application, then shut down Serve and Ray where :func:`start` started
        them (a cluster that was joined keeps running)."""
        if self.stopped:
            return
        import ray
        from ray import serve

        self.stopped = True
        try:
            if self.started_serve:
                serve.shutdown()
            else:
                serve.delete(self.cfg.app_name)
        finally:
            if self.started_ray:
                ray.shutdown()
        log_event("stopped", app=self.cfg.app_name)


def serve_running() -> bool:
    """Whether Serve runs on the connected Ray cluster (``serve.status()`` cannot tell: it
    answers an empty status either way, so this asks Serve's client, a private API)."""
    from ray.serve.context import _get_global_client

    return _get_global_client(raise_if_no_controller_running=False) is not None


def localizer_replicas() -> list[str]:
    """The Ray actor names of the running localizer replicas (for health checks, tests and
    the load benchmark's fault cases)."""
    import ray

    from gsffs.service.deployments import LOCALIZER

    return sorted(
        a["name"]
        for a in ray.util.list_named_actors(all_namespaces=True)
        if a["namespace"] == "serve" and f"#{LOCALIZER}#" in a["name"]
    )


def init_ray(cfg: ServeConfig, log_to_driver: bool = True) -> None:
    """A local Ray instance (``cfg.num_cpus``, workers at ``cfg.worker_niceness``), or the
    cluster at ``cfg.address``; the caller's SIGTERM handler is kept (``ray.init`` replaces
    it, and the CLI stops cleanly on SIGTERM). ``log_to_driver``: the workers' output here."""
    import signal
    import threading

    import ray

    main = threading.current_thread() is threading.main_thread()
    saved = signal.getsignal(signal.SIGTERM) if main else None
    if cfg.address:
        ray.init(address=cfg.address, log_to_driver=log_to_driver)
    else:
        ray.init(
            address="local",
            num_cpus=cfg.num_cpus,
            include_dashboard=False,
            log_to_driver=log_to_driver,
            _system_config={"worker_niceness": cfg.worker_niceness},
        )
    if main and saved is not None:
        signal.signal(signal.SIGTERM, saved)


def start(cfg: ServeConfig) -> RunningService:
    """Check the inputs, start (or join) Ray and Serve, deploy; returns when ready."""
    check_config(cfg)
    scenes = load_scene_dir(cfg.scenes)
    tokens = Tokens.load(cfg.tokens, list(scenes))
    if cfg.tokens.stat().st_mode & 0o077:
        log_event("warning", problem="the tokens file is readable by other users (chmod 600)")
    facts = {sid: s.facts for sid, s in scenes.items()}
    log_event(
        "scenes",
        scenes=[
            {"id": sid, "bytes": f.file_bytes, "gaussians": f.num_gaussians}
            for sid, f in facts.items()
        ],
    )

    import ray
    from ray import serve
    from ray.serve.schema import LoggingConfig

    from gsffs.service.deployments import build_app

    started_ray = not ray.is_initialized()
    if started_ray:
        init_ray(cfg)
    started_serve = not serve_running()
    logging_config = LoggingConfig(encoding="JSON" if cfg.json_logs else "TEXT")
    t0 = time.perf_counter()
    try:
        serve.start(
            http_options={"host": cfg.host, "port": cfg.port}, logging_config=logging_config
        )
        private = {sid: s.private for sid, s in scenes.items()}
        app = build_app(cfg, private, facts, tokens)
        serve.run(app, name=cfg.app_name, route_prefix="/", logging_config=logging_config)
    except BaseException:
        if started_serve:
            serve.shutdown()
        if started_ray:
            ray.shutdown()
        raise
    host = "127.0.0.1" if cfg.host in ("0.0.0.0", "::") else cfg.host
    url = f"http://{host}:{cfg.port}"
    log_event(
        "ready",
        url=url,
        replicas=cfg.replicas,
        max_replicas=cfg.max_replicas,
        seconds=round(time.perf_counter() - t0, 2),
        ray=ray.get_runtime_context().gcs_address,
    )
    return RunningService(url, cfg, facts, started_ray, started_serve)


def serve_forever(cfg: ServeConfig) -> None:
    """:func:`start`, then wait until Ctrl-C or SIGTERM, then stop cleanly."""
    service = start(cfg)
    try:
        while True:
            time.sleep(3600)
    finally:
        service.stop()
