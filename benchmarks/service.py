"""The localization service under load and faults, on localhost (bounded: it stops by itself).

Builds a tiny trained scene (the tests' generator and schedule: ``tests/synthetic.py``) and its
private scene, or takes ``--private FILE --data DIR``; computes the label maps of every image
once (what clients send; their cost is the client's, not the server's), then, on a local Ray
instance with 2 CPUs and the service of ``gsffs.service.server.start``:

* load: ``--clients`` concurrent clients (threads, each an HTTP session) send ``--requests``
  requests against 1 and 2 localizer replicas (one torch / numba thread each), alternating
  ``--rounds`` times so that the machine's noise falls on both; queries/s, p50 / p95 / p99
  latency, failed (an error answer after the client's retries) and lost (no answer by the
  deadline) requests;
* overhead: one client, one replica, the same label maps localized in this process (one
  thread): latency through the service minus the in-process localization, per query;
* faults: a replica killed mid-run (requests retried by the front end, or 503 and retried by
  the client: none may be lost), the server stopped and started again (the clients retry
  through the downtime; the scenes and their client nets come back the same), malformed,
  oversized and unauthorized requests (each must get its status);
* fan-out: the query set through ``gsffs.service.fanout.localize_queries_ray`` (2 replicas)
  beside ``localize_queries`` in this process, with the poses compared.

    python benchmarks/service.py [--requests 24] [--clients 4] [--rounds 3]
        [--upload-private FILE --upload-data DIR] [--json benchmarks/results/service.json]

* upload: the bytes of a localize request per query against the JPEG of its image, on the
  benchmark's scene and, with ``--upload-private`` / ``--upload-data``, on a real one.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import secrets
import statistics
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor, wait
from pathlib import Path

import numpy as np
from common import write_report

ROOT = Path(__file__).resolve().parents[1]


def _synthetic():
    """The tests' scene generator (tests/synthetic.py), loaded from its file."""
    spec = importlib.util.spec_from_file_location("synthetic", ROOT / "tests" / "synthetic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def build_scene(root: Path) -> tuple[Path, Path]:
    """A tiny trained scene (8 views, 64 x 48; the service tests' training) -> (private
    scene file with its mapping views, data folder)."""
    from gsffs.data import load_scene
    from gsffs.model.scene_file import MapViews, SceneModel, export_private
    from gsffs.train.trainer import Trainer

    syn = _synthetic()
    data = syn.make_scene(root / "data", n_views=8)
    scene = load_scene(data)
    Trainer(scene, syn.small_joint_config(40, 46, 20, 30), root / "run").train(progress=False)
    (root / "scenes").mkdir()
    private = root / "scenes" / "room.safetensors"
    export_private(SceneModel.load(root / "run"), private, MapViews.from_scene(scene))
    return private, data


# Who uses the cores (Linux /proc): the machine is shared, so a phase's throughput is read
# beside how much CPU the replicas got and how busy the whole machine was.
GROUPS = {
    "replicas": ("ServeReplica:gsffs:SceneLocalizer",),
    "service": ("ServeReplica:gsffs:Ingress", "ProxyActor", "ServeController", "raylet",
                "gcs_server"),
}  # fmt: skip


def cpu_snapshot() -> dict:
    """CPU seconds so far: per group of processes (by command line), this process, and the
    whole machine's busy time."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {g: 0.0 for g in GROUPS}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        secs = (int(stat[11]) + int(stat[12])) / tick
        for g, keys in GROUPS.items():
            if any(k in cmd for k in keys):
                out[g] += secs
                break
    me = os.times()
    out["benchmark"] = me.user + me.system
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    out["machine"] = (sum(fields[:8]) - fields[3] - fields[4]) / tick
    return out


def cores_used(before: dict, after: dict, wall: float) -> dict:
    """Cores each group kept busy on average over ``wall`` seconds; ``others``: the rest of
    the machine (other users' work)."""
    used = {k: (after[k] - before[k]) / wall for k in before}
    used["others"] = max(0.0, used["machine"] - sum(used[g] for g in (*GROUPS, "benchmark")))
    return {k: round(v, 2) for k, v in used.items()}


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run_load(client, bodies: list[bytes], n: int, clients: int, deadline_s: float, during=None):
    """``n`` POSTs of ``bodies`` (round robin) by ``clients`` threads through ``client``'s
    retrying ``request``; ``during(done_count)`` runs in a side thread (a fault). Per request:
    status, latency, the server's timing; requests with no answer by ``deadline_s`` are lost."""
    path = f"/scenes/{client.scene}/localize"
    headers = {"Content-Type": "application/json"}
    results: list[dict | None] = [None] * n
    done = [0]
    lock = threading.Lock()

    def one(k: int) -> None:
        t0 = time.perf_counter()
        try:
            r = client.request("POST", path, data=bodies[k % len(bodies)], headers=headers)
            status, d = r.status_code, (r.json() if r.status_code == 200 else {})
        except Exception as exc:  # noqa: BLE001 (a connection that never came back)
            status, d = f"error: {type(exc).__name__}", {}
        results[k] = {
            "status": status,
            "latency_s": time.perf_counter() - t0,
            "refine_s": d.get("timing", {}).get("refine_s"),
            "attempts": d.get("timing", {}).get("attempts"),
            "replica": d.get("replica"),
        }
        with lock:
            done[0] += 1

    side = None
    if during is not None:
        side = threading.Thread(target=during, args=(done,), daemon=True)
    cpu0 = cpu_snapshot()
    t0 = time.perf_counter()
    pool = ThreadPoolExecutor(clients)
    futures = [pool.submit(one, k) for k in range(n)]
    if side is not None:
        side.start()
    wait(futures, timeout=deadline_s)
    wall = time.perf_counter() - t0
    cores = cores_used(cpu0, cpu_snapshot(), wall)
    pool.shutdown(wait=False, cancel_futures=True)
    if side is not None:  # the fault has run its course before the next phase
        side.join(timeout=deadline_s)
    answered = [r for r in results if r is not None]
    ok = [r for r in answered if r["status"] == 200]
    lat = [r["latency_s"] for r in ok]
    return {
        "requests": n,
        "clients": clients,
        "wall_s": wall,
        "qps": len(ok) / wall,
        "ok": len(ok),
        "failed": len(answered) - len(ok),
        "lost": n - len(answered),
        "statuses": sorted({str(r["status"]) for r in answered}),
        "retried_by_server": sum(1 for r in ok if (r["attempts"] or 1) > 1),
        "p50_s": percentile(lat, 50),
        "p95_s": percentile(lat, 95),
        "p99_s": percentile(lat, 99),
        "replicas_seen": len({r["replica"] for r in ok}),
        "refine_median_s": statistics.median([r["refine_s"] for r in ok]) if ok else None,
        "cores": cores,
    }


def paired_overhead(client, local, labels, bodies: list[bytes], reps: int) -> dict:
    """Each query localized in this process (one thread, bound to one core as a replica is:
    deployments.pin_to_cores) and through the service (one client, one replica), one right
    after the other (which first alternates), so that both see the same machine load: per
    pair, the latency through the service minus the in-process time; and what the service
    adds around the replica's own refinement."""
    path = f"/scenes/{client.scene}/localize"
    headers = {"Content-Type": "application/json"}
    pairs = []
    from gsffs.service.deployments import bind_process

    everywhere = os.sched_getaffinity(0)
    core = {min(everywhere)}

    def in_process(q) -> tuple[float, float]:
        bind_process(core)  # the whole process, as a replica (its other threads idle)
        try:
            t0 = time.perf_counter()
            _, info = local.localize_labels(q)
            return time.perf_counter() - t0, info["seconds"]
        finally:
            bind_process(everywhere)

    def service(body: bytes) -> tuple[float, int, dict]:
        t0 = time.perf_counter()
        r = client.request("POST", path, data=body, headers=headers)
        return time.perf_counter() - t0, r.status_code, r.json().get("timing", {})

    for rep in range(reps):
        for k, (q, body) in enumerate(zip(labels, bodies, strict=True)):
            if (rep + k) % 2:
                t_svc, status, timing = service(body)
                t_in, refine = in_process(q)
            else:
                t_in, refine = in_process(q)
                t_svc, status, timing = service(body)
            pairs.append(
                {
                    "status": status,
                    "in_process_s": t_in,
                    "in_process_refine_s": refine,
                    "service_s": t_svc,
                    "replica_refine_s": timing.get("refine_s", float("nan")),
                    "server_s": timing.get("server_s", float("nan")),
                }
            )
    med = lambda key: statistics.median(p[key] for p in pairs)  # noqa: E731
    refine = med("in_process_refine_s")
    paired = statistics.median(p["service_s"] - p["in_process_s"] for p in pairs)
    added = statistics.median(p["service_s"] - p["replica_refine_s"] for p in pairs)
    return {
        "pairs": len(pairs),
        "ok": sum(p["status"] == 200 for p in pairs),
        "median_in_process_s": med("in_process_s"),
        "median_in_process_refine_s": refine,
        "median_service_s": med("service_s"),
        "median_replica_refine_s": med("replica_refine_s"),
        "median_server_s": med("server_s"),
        "median_paired_overhead_s": paired,
        "paired_fraction_of_refine": paired / refine,
        "median_added_s": added,
        "added_fraction_of_refine": added / refine,
        "median_outside_front_end_s": statistics.median(
            p["service_s"] - p["server_s"] for p in pairs
        ),
    }


def wait_replicas(n: int, timeout: float = 120.0) -> float:
    """Wait until ``n`` localizer replicas run; the ``time.monotonic()`` they did."""
    from ray import serve

    from gsffs.service.server import localizer_replicas

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        app = serve.status().applications.get("gsffs")
        if app is not None:
            dep = app.deployments.get("SceneLocalizer")
            if dep is not None and dep.replica_states.get("RUNNING", 0) == n:
                if len(localizer_replicas()) == n:
                    return time.monotonic()
        time.sleep(0.25)
    raise RuntimeError(f"{n} replicas not running within {timeout} s")


def bad_requests(url: str, token: str, other: str, body: dict, limit: int) -> list[dict]:
    """Malformed, oversized and unauthorized requests, each with the status it must get."""
    import requests

    post = f"{url}/scenes/room/localize"
    auth = {"Authorization": f"Bearer {token}"}
    cases = [
        ("no token", 401, {"json": body}),
        ("unknown token", 401, {"json": body, "headers": {"Authorization": "Bearer " + "x" * 32}}),
        (
            "another scene's token",
            403,
            {"json": body, "headers": {"Authorization": f"Bearer {other}"}},
        ),
        ("scene id with a path", 404, {"url": f"{url}/scenes/..%2Fscenes%2Froom/localize"}),
        ("oversized (Content-Length)", 413, {"data": b"x" * (limit + 1)}),
        ("oversized (chunked)", 413, {"data": (b"x" * 65536 for _ in range(limit // 65536 + 2))}),
        ("not JSON", 422, {"data": b"{nope"}),
        ("missing camera", 422, {"json": {k: v for k, v in body.items() if k != "camera"}}),
        ("camera.fx a string", 422, {"json": {**body, "camera": {**body["camera"], "fx": "1"}}}),
        ("an image sent", 422, {"json": {**body, "image": "iVBORw0KGgo="}}),
        ("wrong class count", 422, {"json": {**body, "num_classes": 999}}),
        ("bad label PNG", 422, {"json": {**body, "labels": {**body["labels"], "fine": "AAAA"}}}),
        ("image/jpeg body", 415, {"data": b"\xff\xd8\xff", "content_type": "image/jpeg"}),
    ]
    out = []
    for what, want, kw in cases:
        headers = {**auth, **kw.get("headers", {})}
        if what == "no token":
            headers = {}
        if "data" in kw:
            headers["Content-Type"] = kw.get("content_type", "application/json")
        r = requests.post(
            kw.get("url", post),
            json=kw.get("json"),
            data=kw.get("data"),
            headers=headers,
            timeout=60,
        )
        field = None
        try:
            field = r.json().get("field")
        except ValueError:
            pass
        out.append({"case": what, "want": want, "got": r.status_code, "field": field})
    return out


def upload_sizes(nets, scene, indices: list[int]) -> dict:
    """Bytes a client uploads per query (the localize request: label maps as PNG, intrinsics)
    against the image it keeps: its file on disk, and a JPEG (quality 90) at its native size
    and at the working resolution the labels are computed at. Medians over ``indices``."""
    import io

    from PIL import Image

    from gsffs.localize.query import query_labels
    from gsffs.service.wire import localize_request

    rows = []
    for i in indices:
        image = scene.load_image(i)
        q = query_labels(nets.encoders, image, scene.cameras[i], scene.names[i])
        body = json.dumps(localize_request(q.labels, q.num_classes, q.camera, q.name)).encode()

        def jpeg(img: Image.Image) -> int:
            buf = io.BytesIO()
            img.convert("RGB").save(buf, format="JPEG", quality=90)
            return buf.tell()

        with Image.open(scene.image_paths[i]) as native:
            native_jpeg = jpeg(native)
            native_size = native.size
        working = Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8))
        rows.append(
            {
                "request": len(body),
                "image_file": scene.image_paths[i].stat().st_size,
                "jpeg_native": native_jpeg,
                "jpeg_working": jpeg(working),
            }
        )
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {
        "queries": len(rows),
        "native_size": list(native_size),
        "working_size": [scene.cameras[indices[0]].width, scene.cameras[indices[0]].height],
        "num_classes": nets.num_classes,
        "median_bytes": med,
        "request_vs_jpeg_native": med["request"] / med["jpeg_native"],
        "request_vs_jpeg_working": med["request"] / med["jpeg_working"],
    }


def main() -> None:
    """Parse the options and run the benchmark in a temporary folder (removed at the end)."""
    import shutil

    tmp = Path(tempfile.mkdtemp(prefix="gsffs_service_bench_"))
    try:
        run(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run(tmp: Path) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--private", default=None, help="a private scene (default: build a tiny one)")
    ap.add_argument("--data", default=None, help="its data folder (the query images)")
    ap.add_argument("--requests", type=int, default=24, help="requests per load phase")
    ap.add_argument("--clients", type=int, default=4, help="concurrent clients")
    ap.add_argument("--rounds", type=int, default=3, help="1- / 2-replica alternations")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--upload-private",
        default=None,
        help="also measure the upload per query on this private scene (e.g. a trained fox's)",
    )
    ap.add_argument("--upload-data", default=None, help="its data folder (its query split)")
    args = ap.parse_args()

    import ray

    from gsffs.client import RetryPolicy, ServiceClient
    from gsffs.data import load_scene
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.pipeline import Localizer, initial_poses, localize_queries
    from gsffs.localize.query import query_labels
    from gsffs.model.query_nets import QueryNets, nets_path
    from gsffs.model.scene_file import PrivateScene
    from gsffs.service.config import ServeConfig
    from gsffs.service.fanout import localize_queries_ray
    from gsffs.service.server import init_ray, localizer_replicas, start
    from gsffs.service.wire import localize_request
    from gsffs.threads import set_threads

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    set_threads(1)
    if args.private:
        scenes = tmp / "scenes"
        scenes.mkdir()
        (scenes / "room.safetensors").symlink_to(Path(args.private).resolve())
        (scenes / "room.nets.safetensors").symlink_to(nets_path(args.private).resolve())
        private_path, data = scenes / "room.safetensors", Path(args.data)
    else:
        private_path, data = build_scene(tmp)
    # a second scene id (the same file) for the "another scene's token" case
    (private_path.parent / "annex.safetensors").symlink_to(private_path.resolve())
    (private_path.parent / "annex.nets.safetensors").symlink_to(nets_path(private_path).resolve())
    tokens = {"room": secrets.token_urlsafe(24), "annex": secrets.token_urlsafe(24)}
    (tmp / "tokens.json").write_text(json.dumps(tokens))
    (tmp / "tokens.json").chmod(0o600)
    private = PrivateScene.load(private_path)
    nets = QueryNets.load(nets_path(private_path))  # what each client holds
    scene = load_scene(data, downscale=private.downscale)
    cfg_loc = LOCALIZE_PROFILES["cpu"]

    # what clients send: the label maps of every image (queries and mapping views alike)
    labels = [
        query_labels(nets.encoders, scene.load_image(i), scene.cameras[i], scene.names[i])
        for i in range(len(scene))
    ]
    bodies = [
        json.dumps(localize_request(q.labels, q.num_classes, q.camera, q.name)).encode()
        for q in labels
    ]

    # in-process, one thread: the reference time per query
    local = Localizer(private, None, "privacy", cfg_loc, n_threads=1)
    local.localize_labels(labels[0])  # warm-up (kernels, retrieval database)

    cfg = ServeConfig(
        scenes=private_path.parent,
        tokens=tmp / "tokens.json",
        port=args.port,
        replicas=1,
        num_cpus=2,
    )
    init_ray(cfg)  # as gsffs serve starts it (workers at niceness 0)
    t0 = time.perf_counter()
    service = start(cfg)
    startup_s = time.perf_counter() - t0
    client = ServiceClient(service.url, "room", tokens["room"], tmp / "cache", RetryPolicy())
    nets_before = client.nets().etag

    def deploy(replicas: int) -> None:
        """The same application with another replica count (Serve updates it in place)."""
        cfg.replicas = replicas
        start(cfg)
        wait_replicas(replicas)

    # overhead: one client, one replica, paired with in-process localization
    overhead = paired_overhead(client, local, labels, bodies, reps=4)
    # load: 1 and 2 replicas alternating
    load = {1: [], 2: []}
    for _ in range(args.rounds):
        for replicas in (1, 2):
            if cfg.replicas != replicas:
                deploy(replicas)
            load[replicas].append(run_load(client, bodies, args.requests, args.clients, 600))

    # faults (2 replicas): a replica killed a third of the way in
    if cfg.replicas != 2:
        deploy(2)
    killed = {}

    def kill_one(done):
        while done[0] < args.requests // 3:
            time.sleep(0.02)
        name = localizer_replicas()[0]
        ray.kill(ray.get_actor(name, namespace="serve"), no_restart=True)
        killed["at_done"] = done[0]
        killed["t"] = time.monotonic()

    kill_run = run_load(client, bodies, args.requests, args.clients, 600, kill_one)
    kill_run["cores"] = None  # processes ended and began during the phase: no accounting
    kill_run["replica_back_s"] = wait_replicas(2) - killed["t"]
    # the server stopped and started again while clients send
    restart = {}

    def restart_server(done):
        while done[0] < args.requests // 3:
            time.sleep(0.02)
        t0 = time.perf_counter()
        nonlocal_service[0].stop()
        cfg.replicas = 2
        nonlocal_service[0] = start(cfg)
        restart["downtime_s"] = time.perf_counter() - t0

    nonlocal_service = [service]
    patient = ServiceClient(
        service.url, "room", tokens["room"], tmp / "cache",
        RetryPolicy(attempts=60, backoff_s=0.5, max_backoff_s=2.0),
    )  # fmt: skip
    restart_run = run_load(patient, bodies, args.requests, args.clients, 600, restart_server)
    restart_run.update(restart, cores=None)
    service = nonlocal_service[0]
    after = ServiceClient(service.url, "room", tokens["room"], tmp / "cache")
    restart_run["scenes_back"] = [s["id"] for s in after.scenes()] == ["room"]
    restart_run["nets_unchanged"] = after.nets().etag == nets_before and after.downloads == 0
    body0 = json.loads(bodies[0])
    bad = bad_requests(service.url, tokens["room"], tokens["annex"], body0, cfg.max_request_bytes)
    service.stop()  # Serve too (this service started it)

    # fan-out of the query set (every image) through the deployment, beside in-process
    loc = Localizer(private, scene, "privacy", cfg_loc, n_threads=1, nets=nets)
    idx = list(range(len(scene)))
    starts = initial_poses(loc, idx)
    t0 = time.perf_counter()
    want, _ = localize_queries(loc, idx, starts, progress=False)
    fan_local_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    got, _ = localize_queries_ray(loc, idx, starts, replicas=2, progress=False)
    fan_ray_s = time.perf_counter() - t0
    fan_same = all(np.allclose(got[n], want[n], atol=1e-9) for n in want)
    ray.shutdown()

    uploads = {"benchmark scene": upload_sizes(nets, scene, list(range(len(scene))))}
    if args.upload_private:
        real = QueryNets.load(nets_path(args.upload_private))
        real_scene = load_scene(args.upload_data, downscale=real.downscale)
        uploads[Path(args.upload_data).name] = upload_sizes(
            real, real_scene, real_scene.split("query") or list(range(len(real_scene)))
        )

    qps1 = statistics.median(r["qps"] for r in load[1])
    qps2 = statistics.median(r["qps"] for r in load[2])
    runs = [*load[1], *load[2], kill_run, restart_run]
    report = {
        "command": " ".join(["python benchmarks/service.py", *sys.argv[1:]]),
        "scene": "tiny synthetic (8 views, 64x48, tests' training)"
        if not args.private
        else str(args.private),
        "profile": "cpu",
        "machine": {"cpus": os.cpu_count(), "load_start": load_start, "load_end": os.getloadavg()},
        "startup_s": startup_s,
        "overhead": overhead,
        "load": {"1": load[1], "2": load[2]},
        "speedup_2_vs_1": qps2 / qps1,
        "replica_cores": {
            k: statistics.median(x["cores"]["replicas"] for x in load[int(k)]) for k in ("1", "2")
        },
        "qps_per_replica_core": {
            k: statistics.median(x["qps"] / max(x["cores"]["replicas"], 1e-6) for x in load[int(k)])
            for k in ("1", "2")
        },
        "replica_killed": {**kill_run, **killed},
        "server_restarted": restart_run,
        "bad_requests": bad,
        "fanout": {
            "queries": len(idx),
            "in_process_s": fan_local_s,
            "ray_2_replicas_s": fan_ray_s,
            "same_poses": fan_same,
        },  # fmt: skip
        "upload": uploads,
        "lost_total": sum(r["lost"] for r in runs),
        "failed_total": sum(r["failed"] for r in runs) + overhead["pairs"] - overhead["ok"],
        "bad_mismatches": sum(b["want"] != b["got"] for b in bad),
        "seconds": time.perf_counter() - t_start,
    }
    write_report(args.json, report, markdown(report, args))


def markdown(r: dict, args) -> str:
    ms = lambda s: f"{1e3 * s:.0f}"  # noqa: E731
    lines = [
        "# The localization service under load and faults (localhost, 2 cores)",
        "",
        f"Command: `{r['command']}` ({args.requests} requests per phase, {args.clients} "
        f"concurrent clients, {args.rounds} rounds of 1 / 2 replicas alternating). Scene: "
        f"{r['scene']}; profile `cpu`; one torch / numba thread per replica, each bound to its "
        "own core; Ray given 2 CPUs, its workers at niceness 0 (as `gsffs serve` starts it). "
        f"Load average at start {r['machine']['load_start'][0]:.1f}, at end "
        f"{r['machine']['load_end'][0]:.1f} (the machine is shared). Whole run "
        f"{r['seconds']:.0f} s; service start-up {r['startup_s']:.1f} s.",
        "",
        "| phase | replicas | ok | failed | lost | q/s | p50 ms | p95 ms | p99 ms "
        "| retried by server | cores: replicas / service / others |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def row(name, replicas, x):
        c = x["cores"]
        cores = (
            "n/a" if c is None else f"{c['replicas']:.2f} / {c['service']:.2f} / {c['others']:.2f}"
        )
        return (
            f"| {name} | {replicas} | {x['ok']} | {x['failed']} | {x['lost']} | {x['qps']:.2f} | "
            f"{ms(x['p50_s'])} | {ms(x['p95_s'])} | {ms(x['p99_s'])} | {x['retried_by_server']} "
            f"| {cores} |"
        )

    for k in ("1", "2"):
        for j, x in enumerate(r["load"][k], 1):
            lines.append(row(f"load round {j}", k, x))
    lines.append(row("replica killed at 1/3", 2, r["replica_killed"]))
    lines.append(row("server restarted at 1/3", 2, r["server_restarted"]))
    o, f = r["overhead"], r["fanout"]
    lines += [
        "",
        f"* Throughput 2 vs 1 replica (median of rounds): **{r['speedup_2_vs_1']:.2f}x** "
        f"(target >= 1.7x); the replicas kept {r['replica_cores']['1']:.2f} and "
        f"{r['replica_cores']['2']:.2f} cores busy (medians), queries per replica-core-second "
        f"{r['qps_per_replica_core']['1']:.2f} and {r['qps_per_replica_core']['2']:.2f}: "
        "'others' is what other users' work took of the 2 cores meanwhile.",
        f"* Service overhead per query: what the service adds around the replica's "
        f"refinement (HTTP, proxy, front end, label PNG decoding, checks, the call to the "
        f"replica and back): median {1e3 * o['median_added_s']:.1f} ms = "
        f"**{100 * o['added_fraction_of_refine']:.1f} %** of the in-process refinement "
        f"({ms(o['median_in_process_refine_s'])} ms; target <= 10 %); of it, "
        f"{1e3 * o['median_outside_front_end_s']:.1f} ms outside the front end (client, HTTP, "
        f"proxy). Paired with in-process localization of the same label maps ({o['pairs']} "
        f"pairs, one right after the other): median latency through the service minus "
        f"in-process {1e3 * o['median_paired_overhead_s']:.1f} ms "
        f"({100 * o['paired_fraction_of_refine']:.1f} %; medians: service "
        f"{ms(o['median_service_s'])} ms, in process {ms(o['median_in_process_s'])} ms, the "
        f"replica's refinement {ms(o['median_replica_refine_s'])} ms).",
        f"* Lost requests in all phases: **{r['lost_total']}**; failed: {r['failed_total']} "
        "(target 0). The killed replica was back after "
        f"{r['replica_killed']['replica_back_s']:.1f} s; the server restart took "
        f"{r['server_restarted'].get('downtime_s', float('nan')):.1f} s, scenes back: "
        f"{r['server_restarted']['scenes_back']}, client nets unchanged (no download): "
        f"{r['server_restarted']['nets_unchanged']}.",
        f"* Bad requests answered as expected: {len(r['bad_requests']) - r['bad_mismatches']} / "
        f"{len(r['bad_requests'])} ("
        + ", ".join(f"{b['case']} {b['got']}" for b in r["bad_requests"])
        + ").",
        f"* Fan-out of {f['queries']} queries: in process {f['in_process_s']:.1f} s, "
        f"`localize_queries_ray` on 2 replicas {f['ray_2_replicas_s']:.1f} s (with the "
        f"deployment's start-up and teardown); same poses: {f['same_poses']}.",
        "",
        "Upload per query (medians): the localize request (label maps as PNG, intrinsics) "
        "against the image the client keeps.",
        "",
        "| scene | native / working size | classes | request | image file | JPEG q90 native "
        "| JPEG q90 working | request / JPEG native |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    kib = lambda b: f"{b / 1024:.1f} KiB"  # noqa: E731
    for name, u in r["upload"].items():
        m = u["median_bytes"]
        lines.append(
            f"| {name} ({u['queries']} queries) | {u['native_size'][0]}x{u['native_size'][1]} / "
            f"{u['working_size'][0]}x{u['working_size'][1]} | {u['num_classes']} | "
            f"{kib(m['request'])} | {kib(m['image_file'])} | {kib(m['jpeg_native'])} | "
            f"{kib(m['jpeg_working'])} | {u['request_vs_jpeg_native']:.3f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
