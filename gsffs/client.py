"""The client of the localization service (``gsffs serve``): the image never leaves the device.

:class:`ServiceClient` downloads a scene's query-side nets once (the *client bundle*, cached on
disk under ``~/.cache/gsffs`` or ``cache_dir`` and revalidated with its ETag, so a new session
costs one 304), computes each query's label maps locally (``gsffs.localize.query``), sends
them with the intrinsics (:mod:`gsffs.service.wire`) and reads back the pose. A 503 (no
replica free, or one died under the request), a refused connection and a 404 of Serve's
proxy rather than of gsffs (a server starting or restarting) are retried with exponential
backoff, honouring ``Retry-After``; any other error answer is a :class:`ServiceError`
naming the status and the field.

Needs ``requests`` and torch, not Ray: nothing here imports it.

:func:`localize_images` localizes the images of a :class:`~gsffs.data.Scene` (a scene folder,
or image files with given intrinsics: :func:`images_scene`) and writes an hloc pose file,
atomically after every finished query, so that a stopped run keeps what it finished.
"""

from __future__ import annotations

import os
import random
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from gsffs.errors import InputError
from gsffs.geometry.camera import PinholeCamera
from gsffs.localize.query import QueryLabels, query_labels
from gsffs.model.encoders import FeatureEncoders
from gsffs.service.security import is_scene_id
from gsffs.service.wire import (
    BUNDLE_KIND,
    WIRE_VERSION,
    LocalizeAnswer,
    bundle_digest,
    localize_request,
    parse_answer,
)

RETRYABLE = (502, 503, 504)


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/gsffs``, else ``~/.cache/gsffs``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gsffs"


class ServiceError(RuntimeError):
    """An error answer of the server (after retries, for a 503): status, problem, field."""

    def __init__(self, status: int, problem: str, field: str | None = None, url: str = ""):
        where = f" ({field})" if field else ""
        super().__init__(f"{url}: the server answered {status}{where}: {problem}")
        self.status, self.problem, self.field = status, problem, field


@dataclass
class RetryPolicy:
    """How long to keep trying: ``attempts`` tries, waits doubling from ``backoff_s`` (with
    jitter) up to ``max_backoff_s``; ``timeout_s`` per HTTP request, above the server's own
    deadline, so the server answers first (a 503) and nothing hangs."""

    attempts: int = 8
    backoff_s: float = 0.5
    max_backoff_s: float = 8.0
    timeout_s: float = 330.0

    def wait(self, attempt: int, retry_after: str | None = None) -> float:
        """Seconds to wait before try ``attempt + 1``."""
        wait = min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1))
        if retry_after is not None:
            try:
                wait = max(wait, min(float(retry_after), self.max_backoff_s))
            except ValueError:
                pass
        return wait * random.uniform(0.8, 1.2)


@dataclass
class ClientNets:
    """A scene's query-side nets and conventions, as the client bundle holds them."""

    scene: str
    encoders: FeatureEncoders
    levels: list[str]
    num_classes: int
    coarse_stride: int
    downscale: float  # working resolution = native size / downscale
    etag: str  # wire.bundle_digest: the server's ETag, sent with each request (409: changed)
    path: Path  # the cached file

    def labels(
        self,
        image: np.ndarray,
        camera: PinholeCamera | None = None,
        name: str | None = None,
        mask: np.ndarray | None = None,
    ) -> QueryLabels:
        """The label maps of ``image`` ([H, W, 3] float in [0, 1], working resolution);
        ``mask`` [H, W] (True = use) marks the pixels to leave out (sky, passers-by)."""
        return query_labels(self.encoders, image, camera, name, self.levels, mask)


def _known_wire_version(version: int) -> str | None:
    if version > WIRE_VERSION:
        return f"is {version}: a newer gsffs server's format (this client reads {WIRE_VERSION})"
    return None


def load_bundle(path: str | Path, scene: str | None = None) -> ClientNets:
    """A client bundle file, validated whole (metadata, encoder config, every tensor's
    shape and dtype) before the nets are built."""
    from gsffs.checkpoint import load_checkpoint
    from gsffs.model.query_nets import QueryNets
    from gsffs.model.validate import MetaSpec

    path = Path(path)
    tensors, meta = load_checkpoint(path)
    if meta.get("kind") != BUNDLE_KIND:
        raise InputError(f"not a gsffs client bundle (kind={meta.get('kind')!r})", path)
    if scene is not None and meta.get("scene") != scene:
        raise InputError(f"is the bundle of scene {meta.get('scene')!r}, not {scene!r}", path)
    bundle_meta = (MetaSpec("wire", "int", rule=_known_wire_version), MetaSpec("scene", "str"))
    nets = QueryNets.from_tensors(tensors, meta, path, BUNDLE_KIND, bundle_meta)
    encoders = nets.encoders
    etag = bundle_digest(tensors, meta)
    return ClientNets(
        meta["scene"],
        encoders,
        list(meta["levels"]),
        int(meta["num_classes"]),
        int(meta["coarse_stride"]),
        float(meta["downscale"]),
        etag,
        path,
    )


def _not_deployed(r) -> bool:
    """A 404 that is not the server's own (a JSON error): Serve's HTTP proxy, up while the
    application is still being deployed (a server starting or restarting). Retried."""
    if r.status_code != 404:
        return False
    return not r.headers.get("content-type", "").startswith("application/json")


class ServiceClient:
    """One scene of one server, with its bearer token (thread-safe: one HTTP session per
    thread)."""

    def __init__(
        self,
        url: str,
        scene: str,
        token: str,
        cache_dir: str | Path | None = None,
        retry: RetryPolicy | None = None,
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise InputError(f"the server URL must be http(s)://host[:port], got {url!r}")
        if not is_scene_id(scene):
            raise InputError(f"{scene!r} is not a scene id (a name: letters, digits, _ . -)")
        if not token:
            raise InputError("no token given (--token, or the GSFFS_TOKEN variable)")
        self.url = url.rstrip("/")
        self.scene, self._token = scene, token
        self.retry = retry or RetryPolicy()
        host = re.sub(r"[^A-Za-z0-9.-]", "_", parts.netloc)
        self.cache = Path(cache_dir or default_cache_dir()) / host
        self._local = threading.local()
        self._nets: ClientNets | None = None
        self._nets_lock = threading.Lock()
        self.downloads = 0  # bundles downloaded (not revalidated) by this client

    def __repr__(self) -> str:  # never the token
        return f"ServiceClient({self.url!r}, scene={self.scene!r})"

    def _session(self):
        import requests

        s = getattr(self._local, "session", None)
        if s is None:
            s = self._local.session = requests.Session()
            s.headers["Authorization"] = f"Bearer {self._token}"
        return s

    def request(self, method: str, path: str, **kwargs):
        """One HTTP request, retried on 502 / 503 / 504, refused or dropped connections and
        the proxy's 404 of an application not deployed yet; the last answer (any status) is
        returned, a connection that never came back raises."""
        import requests

        last_error: Exception | None = None
        for attempt in range(1, self.retry.attempts + 1):
            try:
                r = self._session().request(
                    method, self.url + path, timeout=self.retry.timeout_s, **kwargs
                )
            except (requests.ConnectionError, requests.Timeout) as exc:
                last_error, retry_after = exc, None
            else:
                retryable = r.status_code in RETRYABLE or _not_deployed(r)
                if not retryable or attempt == self.retry.attempts:
                    return r
                retry_after = r.headers.get("Retry-After")
            if attempt < self.retry.attempts:
                time.sleep(self.retry.wait(attempt, retry_after))
        raise ServiceError(
            503, f"no answer after {self.retry.attempts} tries ({last_error})", url=self.url
        )

    def _check(self, r, ok: tuple[int, ...] = (200,)):
        if r.status_code in ok:
            return r
        try:
            d = r.json()
            problem, field = str(d.get("error", d)), d.get("field")
        except ValueError:
            problem, field = r.text[:200] or r.reason, None
        raise ServiceError(r.status_code, problem, field, self.url)

    def health(self) -> dict:
        return self._check(self.request("GET", "/health")).json()

    def scenes(self) -> list[dict]:
        """The scenes this client's token opens (ids and sizes)."""
        return self._check(self.request("GET", "/scenes")).json()["scenes"]

    def nets(self, refresh: bool = False) -> ClientNets:
        """The scene's client nets: the cached bundle if the server's ETag still matches
        (one 304), else downloaded (and cached, atomically)."""
        with self._nets_lock:
            if self._nets is None or refresh:
                self._nets = self._fetch_nets()
            return self._nets

    def _fetch_nets(self) -> ClientNets:
        from gsffs.atomic import write_bytes_atomic

        path = self.cache / f"{self.scene}.client.safetensors"
        cached = None
        if path.is_file():
            try:
                cached = load_bundle(path, self.scene)
            except InputError:  # a damaged cache is downloaded again
                cached = None
        headers = {"If-None-Match": f'"{cached.etag}"'} if cached is not None else {}
        r = self._check(
            self.request("GET", f"/scenes/{self.scene}/client", headers=headers), (200, 304)
        )
        if r.status_code == 304 and cached is not None:
            return cached
        write_bytes_atomic(path, r.content)
        self.downloads += 1
        nets = load_bundle(path, self.scene)
        etag = r.headers.get("ETag", "").strip('"')
        if etag and nets.etag != etag:
            path.unlink(missing_ok=True)
            raise ServiceError(200, "the client bundle arrived damaged (digest)", url=self.url)
        return nets

    def localize_labels(
        self,
        q: QueryLabels,
        camera: PinholeCamera | None = None,
        initial_poses: list[np.ndarray] | None = None,
        descriptor: np.ndarray | None = None,
    ) -> LocalizeAnswer:
        """Send a query's label maps and intrinsics; the pose the server refined."""
        camera = camera or q.camera
        if camera is None:
            raise InputError("no intrinsics: give a camera or label maps that carry one")
        nets = self._nets.etag if self._nets is not None else None
        body = localize_request(
            q.labels, q.num_classes, camera, q.name, initial_poses, descriptor, nets
        )
        r = self.request("POST", f"/scenes/{self.scene}/localize", json=body)
        return parse_answer(self._check(r).json())

    def localize_image(
        self,
        image: np.ndarray,
        camera: PinholeCamera,
        name: str | None = None,
        initial_poses: list[np.ndarray] | None = None,
        mask: np.ndarray | None = None,
    ) -> LocalizeAnswer:
        """Label maps of ``image`` (working resolution, [H, W, 3] in [0, 1]) computed here,
        sent, the pose answered; ``mask`` [H, W] (True = use) leaves pixels out. If the
        scene's nets changed on the server (409), they are downloaded again and the labels
        recomputed, once."""
        for again in (False, True):
            q = self.nets(refresh=again).labels(image, camera, name, mask)
            try:
                return self.localize_labels(q, camera, initial_poses)
            except ServiceError as exc:
                if exc.status != 409 or again:
                    raise
        raise AssertionError("unreachable")


# ---- many images -> a pose file -------------------------------------------------------------


def images_scene(
    paths: list[str | Path], camera: tuple[float, float, float, float], downscale: float
):
    """A Scene of image files with the pinhole intrinsics ``camera`` = (fx, fy, cx, cy) at
    each file's own size, read at the working resolution (native / ``downscale``); names are
    the file names, poses unknown (identity)."""
    from gsffs.data.common import build_scene, image_size

    files = [Path(p) for p in paths]
    if not files:
        raise InputError("no images given")
    names = [p.name for p in files]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise InputError(f"two images are called {dup!r}: pose files name images by file name")
    fx, fy, cx, cy = camera
    cams = [PinholeCamera(fx, fy, cx, cy, *image_size(p)) for p in files]
    return build_scene(
        names=names,
        image_paths=files,
        native_cameras=cams,
        w2c=np.tile(np.eye(4), (len(files), 1, 1)),
        splits={"query": list(range(len(files)))},
        source={"path": str(files[0].parent), "format": "images"},
        downscale=downscale,
    )


def localize_images(
    client: ServiceClient,
    scene,
    indices: list[int],
    out: str | Path,
    init_poses: dict[str, np.ndarray] | None = None,
    jobs: int = 1,
    progress: bool = True,
    on_result: Callable[[str, LocalizeAnswer], None] | None = None,
) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Localize ``scene``'s images ``indices`` through the server, ``jobs`` at a time; the
    pose file ``out`` (hloc) is rewritten atomically after each finished query, in query
    order. Returns ({name: w2c}, the server's records in query order)."""
    from concurrent.futures import ThreadPoolExecutor, as_completed

    from gsffs.geometry.posefile import write_poses

    client.nets()  # once, before the threads
    names = [scene.names[i] for i in indices]
    if init_poses is not None:
        missing = [n for n in names if n not in init_poses]
        if missing:
            raise InputError(f"the initial-pose file has no pose for {missing[:3]}")
    poses: dict[str, np.ndarray] = {}
    records: dict[str, dict] = {}
    lock = threading.Lock()
    t0 = time.perf_counter()

    def one(i: int) -> tuple[str, LocalizeAnswer]:
        name = scene.names[i]
        starts = [init_poses[name]] if init_poses is not None else None
        mask = scene.load_mask(i) if scene.has_masks else None
        image, camera = scene.load_image(i), scene.cameras[i]
        return name, client.localize_image(image, camera, name, starts, mask)

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        futures = [pool.submit(one, i) for i in indices]
        try:
            for k, fut in enumerate(as_completed(futures), 1):
                name, answer = fut.result()
                with lock:
                    poses[name], records[name] = answer.w2c, answer.record
                    write_poses(out, {n: poses[n] for n in names if n in poses})
                if on_result is not None:
                    on_result(name, answer)
                if progress:
                    t = answer.record.get("timing", {})
                    print(
                        f"[query] {k}/{len(indices)} {name}: {answer.status}, server "
                        f"{t.get('server_s', float('nan')):.2f} s (elapsed "
                        f"{time.perf_counter() - t0:.0f} s)",
                        file=sys.stderr,
                        flush=True,
                    )
        except BaseException:
            for f in futures:
                f.cancel()
            raise
    return {n: poses[n] for n in names}, [records[n] for n in names]
