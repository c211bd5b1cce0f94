"""The service's settings: one typed dataclass, filled by ``gsffs serve`` and the tests."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

# A label-map request of a 640x480 query is ~20-60 KiB of PNG; 8 MiB leaves room for large
# images and many starts while refusing anything that is not a label map.
DEFAULT_MAX_REQUEST_BYTES = 8 * 1024 * 1024


@dataclass
class ServeConfig:
    """What ``gsffs serve`` deploys: scenes, tokens, the HTTP front end and the replicas."""

    scenes: Path  # a folder of private scene files; the scene id is the file stem
    tokens: Path  # JSON {scene id: bearer token}
    host: str = "127.0.0.1"  # 0.0.0.0 to serve other machines (put TLS in front of it)
    port: int = 8000
    address: str | None = None  # a Ray cluster to join ("auto", "ray://..."); None: local
    replicas: int = 1  # localizer replicas (the minimum, with autoscaling)
    max_replicas: int | None = None  # > replicas: Serve autoscales between the two
    replica_cpus: float = 1.0  # Ray CPUs reserved per localizer replica
    threads: int = 1  # torch / numba threads per replica: one replica per core scales best
    pin_cores: bool = True  # bind each replica to its own cores (deployments.pin_to_cores)
    profile: str = "cpu"  # localization profile (gsffs.localize.config.LOCALIZE_PROFILES)
    overrides: dict = field(default_factory=dict)  # LocalizeConfig fields, e.g. fine_steps
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES  # larger bodies: 413
    max_starts: int = 16  # initial poses per request
    request_timeout_s: float = 300.0  # a request not answered by then: 503 (never a hang)
    attempts: int = 3  # tries per request when a replica dies under it, then 503
    max_queued: int = 256  # requests waiting for a replica beyond this: 503 at once
    prefetch: int = 1  # requests queued at a replica behind the running one (no idle gap)
    app_name: str = "gsffs"
    num_cpus: int | None = None  # for a local Ray instance (None: all cores)
    # Niceness of the workers of a local Ray instance. Ray's default, 15, keeps its control
    # plane responsive but lets any other process on the machine take the replicas' cores
    # (measured: another user's job at niceness 0 left two replicas 0.8 of 2 cores); the
    # replicas are the service's work, so 0. A joined cluster keeps its own setting.
    worker_niceness: int = 0
    json_logs: bool = True  # Serve's logs (files under the Ray session) as JSON lines
