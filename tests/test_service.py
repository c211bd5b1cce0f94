"""The localization service on a real Ray Serve instance on localhost (no mocks): the client
(nets downloaded once, label maps computed locally, poses as in-process localization), the
``gsffs query`` command, the security answers, a replica killed under requests (retried, then
restarted by Serve), backpressure answered 503 and retried, the Ray fan-out of a query set,
and the inputs refused before Ray starts. (A whole server restart is one of the fault cases
of benchmarks/service.py: it costs two Serve start-ups, more than this module's budget.)

One module-scoped server (two replicas; Ray is given a third CPU for the fan-out test) on a tiny
trained scene.
"""

from __future__ import annotations

import base64
import io
import json
import secrets
import shutil
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import ray
import requests
from PIL import Image
from synthetic import make_scene, perturb_pose
from test_train_features import GEOMETRY, _cfg

from gsffs import cli
from gsffs.checkpoint import load_checkpoint
from gsffs.data import load_scene
from gsffs.geometry import read_poses
from gsffs.localize.pipeline import Localizer
from gsffs.localize.query import query_labels
from gsffs.localize.retrieval import label_descriptor
from gsffs.model.scene_file import MapViews, PrivateScene, SceneModel, export_private
from gsffs.service.server import localizer_replicas
from gsffs.train.trainer import Trainer

pytestmark = [
    pytest.mark.slow,
    # Ray Serve's own config models use a pydantic idiom pydantic deprecates (not ours)
    pytest.mark.filterwarnings("ignore:Using extra keyword arguments on `Field`"),
]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch / numba thread in this process, as in each replica (the same sums, so the
    same poses); restored after the module."""
    import numba
    import torch

    from gsffs.threads import set_threads

    saved = torch.get_num_threads(), numba.get_num_threads()
    set_threads(1)
    yield
    torch.set_num_threads(saved[0])
    numba.set_num_threads(saved[1])


def test_wire_round_trips_and_the_client_needs_no_ray():
    """Label maps (8- and 16-bit PNG) and hloc poses survive the wire; the client imports
    neither Ray nor the web framework."""
    import subprocess
    import sys

    from gsffs.localize.query import IGNORE_LABEL as QUERY_IGNORE_LABEL
    from gsffs.service.wire import (
        IGNORE_LABEL,
        WireError,
        decode_label_map,
        encode_label_map,
        pose_from_hloc,
        pose_to_hloc,
    )

    rng = np.random.default_rng(0)
    for k in (6, 300):
        m = rng.integers(0, k, (5, 7))
        np.testing.assert_array_equal(decode_label_map(encode_label_map(m, k), k, (5, 7), "f"), m)
        with pytest.raises(WireError, match="expected 6x5"):
            decode_label_map(encode_label_map(m, k), k, (5, 6), "f")
        m[1, 2:5] = IGNORE_LABEL  # pixels the client masked travel as such
        np.testing.assert_array_equal(decode_label_map(encode_label_map(m, k), k, (5, 7), "f"), m)
        with pytest.raises(WireError, match="marks a masked pixel"):
            decode_label_map(encode_label_map(m, k + 1), k, (5, 7), "f")  # k + 1 > k
    assert IGNORE_LABEL == QUERY_IGNORE_LABEL
    w2c = perturb_pose(np.eye(4), 30.0, 1.0, seed=1)
    np.testing.assert_allclose(pose_from_hloc(pose_to_hloc(w2c), "p"), w2c, atol=1e-12)
    code = (
        "import sys, gsffs.client; sys.exit(bool({'ray', 'fastapi', 'pydantic'} & {*sys.modules}))"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny trained scene, its private file (with the mapping views) served as two scene
    ids (``room``, ``annex``), and a token for each."""
    root = tmp_path_factory.mktemp("service")
    data = make_scene(root / "data", n_views=8)
    scene = load_scene(data)
    Trainer(scene, _cfg(GEOMETRY + 6), root / "run").train(progress=False)
    scenes = root / "scenes"
    scenes.mkdir()
    views = MapViews.from_scene(scene)
    export_private(SceneModel.load(root / "run"), scenes / "room.safetensors", views)
    shutil.copy(scenes / "room.safetensors", scenes / "annex.safetensors")
    shutil.copy(scenes / "room.nets.safetensors", scenes / "annex.nets.safetensors")
    tokens = {"room": secrets.token_urlsafe(24), "annex": secrets.token_urlsafe(24)}
    (root / "tokens.json").write_text(json.dumps(tokens))
    (root / "tokens.json").chmod(0o600)
    private = PrivateScene.load(scenes / "room.safetensors")
    return {"root": root, "data": data, "scene": scene, "private": private, "tokens": tokens}


@pytest.fixture(scope="module")
def server(trained):
    """Ray with 3 CPUs (the service's two replicas take two, the fan-out test's replica the
    third), the service on a free port; a dict holding the running service."""
    from ray import serve

    from gsffs.service.config import ServeConfig
    from gsffs.service.server import start

    ray.init(num_cpus=3, include_dashboard=False, log_to_driver=False)
    cfg = ServeConfig(
        scenes=trained["root"] / "scenes",
        tokens=trained["root"] / "tokens.json",
        port=_free_port(),
        replicas=2,
        max_request_bytes=256 * 1024,
        max_queued=2,  # small, so that a burst meets backpressure (503)
        max_starts=32,
        # A short refinement without the fallback search: at 8 + 8 steps few results pass the
        # probe, and the search would run on nearly every request (~8x the time; it has its
        # own tests in test_localize_pipeline).
        overrides={"coarse_steps": 8, "fine_steps": 8, "search": "off"},
    )
    holder = {"service": start(cfg), "cfg": cfg}
    yield holder
    try:
        holder["service"].stop()
    finally:
        serve.shutdown()
        ray.shutdown()


def _client(server, trained, tmp_path, scene="room", **retry):
    from gsffs.client import RetryPolicy, ServiceClient

    token = trained["tokens"][scene]
    return ServiceClient(
        server["service"].url, scene, token, tmp_path / "cache", RetryPolicy(**retry)
    )


def _in_process(trained, cfg):
    from gsffs.service.deployments import localize_config

    return Localizer(trained["private"], None, "privacy", localize_config(cfg), n_threads=1)


def same_pose(got: np.ndarray, want: np.ndarray) -> None:
    """Two refinements of one query agree to a degree and 2 % of the scene distance (~3)."""
    from gsffs.geometry import rotation_error_deg, translation_error

    assert rotation_error_deg(got, want) < 1.0, (got, want)
    assert translation_error(got, want) < 0.06, (got, want)


def test_client_downloads_nets_once_and_localizes_as_in_process(server, trained, tmp_path):
    scene = trained["scene"]
    client = _client(server, trained, tmp_path)
    nets = client.nets()
    assert client.downloads == 1
    again = _client(server, trained, tmp_path)
    assert again.nets().etag == nets.etag and again.downloads == 0  # cached: a 304
    # the bundle holds the query-side nets only, never appearance
    tensors, meta = load_checkpoint(nets.path)
    assert tensors and all(k.startswith("encoders.") for k in tensors)
    assert meta["kind"] == "gsffs.client_bundle" and "conventions" in meta
    assert [s["id"] for s in client.scenes()] == ["room"]  # what this token opens

    local = _in_process(trained, server["cfg"])

    def as_in_process(answer, q, start=None) -> None:
        if start is None:
            # the server's retrieval: the mapping view the in-process retrieval ranks first,
            # or second in a near tie (a boundary pixel of a rendered label map may round
            # either way)
            seeds = answer.record["retrieved_views"]
            assert len(seeds) == 1 and seeds[0] in local.retrieve_labels(q, 2)
            start = local.views.w2c[seeds[0]]
        best, info = local.localize_labels(q, q.camera, [start])
        # the same objective at the same start: the same labels arrived and render the same
        first = [lv["first_loss"] for lv in answer.record["levels"]][:1]
        assert first == pytest.approx([lv["first_loss"] for lv in info["levels"]][:1], 1e-6)
        if answer.record["retrieved_views"] is None:
            # From a start near the truth: the same pose to the refinement's precision.
            # (Not bit for bit: in the full suite a replica's refinement has drifted from the
            # in-process one by up to 0.7 deg from the same first loss, cause not found.)
            same_pose(answer.w2c, best.w2c)

    for i in scene.split("query"):
        image, cam, name = scene.load_image(i), scene.cameras[i], scene.names[i]
        answer = client.localize_image(image, cam, name)
        q = query_labels(nets.encoders, image, cam, name)
        assert answer.name == name
        as_in_process(answer, q)
        t = answer.record["timing"]
        assert 0 < t["refine_s"] <= t["replica_s"] <= t["server_s"] and t["attempts"] == 1
        # an initial pose instead of retrieval: refined from there
        start = perturb_pose(scene.w2c[i], 3.0, 0.05, seed=i)
        from_start = client.localize_image(image, cam, name, [start])
        assert from_start.record["starts"] == 1
        as_in_process(from_start, q, start)
        # the client's own retrieval descriptor: retrieved and refined as in-process
        desc = label_descriptor(q.labels["coarse"], q.num_classes)
        as_in_process(client.localize_labels(nets.labels(image, cam, name), descriptor=desc), q)


def test_query_command_writes_an_hloc_pose_file(server, trained, tmp_path, capsys):
    scene, url = trained["scene"], server["service"].url
    queries = [scene.names[i] for i in scene.split("query")]
    common = ["--server", url, "--scene", "room", "--token", trained["tokens"]["room"]]
    common += ["--cache", str(tmp_path / "cache"), "--quiet"]
    rc = cli.main(
        ["query", *common, "--out", str(tmp_path / "a.txt"), "--data", str(trained["data"])]
    )
    assert rc == 0, capsys.readouterr().err
    from_data = read_poses(tmp_path / "a.txt")
    assert list(from_data) == queries
    # the same images as files, with their intrinsics given: the same poses
    c = scene.cameras[0]
    images = [str(scene.image_paths[scene.index(n)]) for n in queries]
    camera = f"{c.fx},{c.fy},{c.cx},{c.cy}"
    rc = cli.main(["query", *common, "--out", str(tmp_path / "b.txt"), "--camera", camera, *images])
    assert rc == 0, capsys.readouterr().err
    from_files = read_poses(tmp_path / "b.txt")
    for n in queries:
        np.testing.assert_allclose(from_files[n], from_data[n], atol=1e-6)
    # a wrong token: one line, exit 2, no pose file written
    bad = [*common[:-3], "--token", "x" * 20, "--quiet", "--out", str(tmp_path / "c.txt")]
    rc = cli.main(["query", *bad, "--data", str(trained["data"])])
    err = capsys.readouterr().err
    assert rc == 2 and "401" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "c.txt").exists()


def _png(array: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def test_security_and_validation_answers(server, trained, tmp_path):
    from gsffs.service.wire import localize_request

    url, tokens, scene = server["service"].url, trained["tokens"], trained["scene"]
    room = {"Authorization": f"Bearer {tokens['room']}"}
    annex = {"Authorization": f"Bearer {tokens['annex']}"}
    assert requests.get(f"{url}/health").json()["status"] == "ok"

    r = requests.get(f"{url}/scenes")
    assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer"
    assert [s["id"] for s in requests.get(f"{url}/scenes", headers=room).json()["scenes"]] == [
        "room"
    ]
    assert requests.get(f"{url}/scenes/room/client", headers=annex).status_code == 403
    bogus = {"Authorization": "Bearer " + "y" * 30}
    assert requests.get(f"{url}/scenes/room/client", headers=bogus).status_code == 401
    assert (
        requests.get(f"{url}/scenes/room/client", headers={"Authorization": "Basic x"}).status_code
        == 401
    )
    for path in ("..%2F..%2Fetc%2Fpasswd", "room.safetensors", "%2Fetc%2Fpasswd", "nope"):
        r = requests.get(f"{url}/scenes/{path}/client", headers=room)
        assert r.status_code == 404, (path, r.status_code)

    i = scene.split("query")[0]
    nets = _client(server, trained, tmp_path).nets()
    q = nets.labels(scene.load_image(i), scene.cameras[i], "q")
    body = localize_request(q.labels, q.num_classes, q.camera, "q")
    post = f"{url}/scenes/room/localize"
    assert requests.post(post, json=body).status_code == 401
    assert requests.post(post, json=body, headers=annex).status_code == 403
    assert requests.post(post, json=body, headers=room).status_code == 200

    def answer(payload, **kw) -> tuple[int, str | None, str]:
        r = requests.post(post, headers={**room, **kw.pop("headers", {})}, **kw, json=payload)
        d = r.json()
        return r.status_code, d.get("field"), d.get("error", "")

    big = {**body, "name": "n", "labels": {"fine": "A" * (300 * 1024)}}
    assert answer(big)[0] == 413
    chunks = (b"x" * 65536 for _ in range(8))  # no Content-Length: counted while read
    r = requests.post(post, data=chunks, headers={**room, "Content-Type": "application/json"})
    assert r.status_code == 413
    r = requests.post(post, data=b"{not json", headers={**room, "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] is None
    jpeg = requests.post(post, data=b"\xff\xd8", headers={**room, "Content-Type": "image/jpeg"})
    assert jpeg.status_code == 415 and "images are refused" in jpeg.json()["error"]

    status, field, error = answer({**body, "image": _png(np.zeros((4, 4, 3), np.uint8))})
    assert (status, field) == (422, "image") and "images are refused" in error
    assert answer({k: v for k, v in body.items() if k != "camera"})[:2] == (422, "camera")
    assert answer({**body, "camera": {**body["camera"], "fx": "60"}})[:2] == (422, "camera.fx")
    assert answer({**body, "camera": {**body["camera"], "fx": -1.0}})[:2] == (422, "camera.fx")
    assert answer({**body, "num_classes": 99})[:2] == (422, "num_classes")
    h, w = q.labels["fine"].shape
    rgb = _png(np.zeros((h, w, 3), np.uint8))
    status, field, error = answer({**body, "labels": {**body["labels"], "fine": rgb}})
    assert (status, field) == (422, "labels.fine") and "images are refused" in error
    small = _png(np.zeros((h // 2, w), np.uint8))
    assert answer({**body, "labels": {**body["labels"], "fine": small}})[:2] == (422, "labels.fine")
    high = _png(np.full((h, w), 200, np.uint8))
    assert answer({**body, "labels": {**body["labels"], "fine": high}})[:2] == (422, "labels.fine")
    assert answer({**body, "labels": {"fine": body["labels"]["fine"]}})[:2] == (
        422,
        "labels.coarse",
    )
    assert answer({**body, "initial_poses": [[0, 0, 0, 0, 0, 0, 0]]})[:2] == (
        422,
        "initial_poses.0",
    )
    assert answer({**body, "descriptor": [0.1] * 3})[:2] == (422, "descriptor")
    assert answer({**body, "nets": "0" * 64})[:2] == (409, "nets")

    # no token reached a log: Serve's (JSON) logs and the front end's records
    from ray._private.worker import global_worker

    logs = Path(global_worker.node.get_logs_dir_path())
    text = "".join(p.read_text(errors="replace") for p in logs.rglob("*") if p.is_file())
    assert '"event": "localize"' in text or "gsffs event=localize" in text
    for token in tokens.values():
        assert token not in text


def _wait_for_replicas(n: int, timeout: float = 60.0) -> None:
    from ray import serve

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        dep = serve.status().applications["gsffs"].deployments["SceneLocalizer"]
        if dep.replica_states.get("RUNNING", 0) == n and len(localizer_replicas()) == n:
            return
        time.sleep(0.5)
    raise AssertionError(f"{n} localizer replicas not back within {timeout} s")


def test_replica_killed_under_requests_is_retried_and_restarted(server, trained, tmp_path):
    """Four slow requests (16 starts each, ~8 s) on two replicas, which hold two each; one
    replica is killed 2 s later, when its two have arrived: every request is answered 200
    (the front end retries on the other replica), and Serve starts a new replica."""
    scene = trained["scene"]
    client = _client(server, trained, tmp_path)
    nets = client.nets()
    i = scene.split("query")[0]
    q = nets.labels(scene.load_image(i), scene.cameras[i], "q")
    starts = [perturb_pose(scene.w2c[i], 4.0, 0.05, seed=s) for s in range(16)]
    names = localizer_replicas()
    assert len(names) == 2
    with ThreadPoolExecutor(4) as pool:
        futures = [pool.submit(client.localize_labels, q, None, starts) for _ in range(4)]
        time.sleep(2.0)
        ray.kill(ray.get_actor(names[0], namespace="serve"), no_restart=True)
        answers = [f.result(timeout=120) for f in futures]
    assert all(a.status for a in answers)
    assert max(a.record["timing"]["attempts"] for a in answers) >= 2  # one was retried
    _wait_for_replicas(2)
    assert names[0] not in localizer_replicas()
    assert requests.get(f"{server['service'].url}/health").status_code == 200


def test_backpressure_answers_503_and_the_client_retries(server, trained, tmp_path):
    """More requests (9) than the replicas hold and the queue takes (2 x 2 + 2): the excess is
    answered 503 with Retry-After at once; through the client every one ends answered."""
    from gsffs.service.wire import localize_request

    scene, url = trained["scene"], server["service"].url
    client = _client(server, trained, tmp_path, backoff_s=0.2, max_backoff_s=1.0, attempts=40)
    i = scene.split("query")[0]
    q = client.nets().labels(scene.load_image(i), scene.cameras[i], "q")
    starts = [perturb_pose(scene.w2c[i], 4.0, 0.05, seed=s) for s in range(4)]
    body = localize_request(q.labels, q.num_classes, q.camera, "q", starts)
    headers = {"Authorization": f"Bearer {trained['tokens']['room']}"}

    def raw(_):
        return requests.post(f"{url}/scenes/room/localize", json=body, headers=headers, timeout=120)

    with ThreadPoolExecutor(9) as pool:
        answers = list(pool.map(raw, range(9)))
    codes = [r.status_code for r in answers]
    assert set(codes) <= {200, 503} and codes.count(503) >= 1 and codes.count(200) >= 4, codes
    assert all(r.headers["Retry-After"] for r in answers if r.status_code == 503)
    with ThreadPoolExecutor(9) as pool:
        answers = list(pool.map(lambda _: client.localize_labels(q, None, starts), range(9)))
    assert len(answers) == 9 and all(a.status for a in answers)


def test_fanout_localizes_a_query_set_as_in_process(server, trained, tmp_path, monkeypatch):
    """``gsffs localize --engine ray``: the same poses as ``--engine processes`` (one replica
    beside the server's two, on the CPU the server leaves free), and its records in order."""
    from gsffs.geometry import read_poses, write_poses

    monkeypatch.setenv("NUMBA_NUM_THREADS", "1")  # a set count: the CLI keeps 1 thread
    private = trained["root"] / "scenes" / "room.safetensors"
    scene = trained["scene"]
    # starts near the truth, where the refinement contracts (see as_in_process)
    starts = {
        scene.names[i]: perturb_pose(scene.w2c[i], 3.0, 0.05, i) for i in scene.split("query")
    }
    write_poses(tmp_path / "starts.txt", starts)
    common = ["localize", "--model", str(private), "--data", str(trained["data"])]
    common += ["--mode", "privacy", "--set", "coarse_steps=5", "--set", "fine_steps=5"]
    common += ["--set", "search=off"]  # as the server's (fixture server)
    common += ["--init-poses", str(tmp_path / "starts.txt"), "--quiet"]
    assert cli.main([*common, "--engine", "ray", "--out", str(tmp_path / "ray.txt")]) == 0
    assert cli.main([*common, "--out", str(tmp_path / "here.txt")]) == 0
    got, want = read_poses(tmp_path / "ray.txt"), read_poses(tmp_path / "here.txt")
    assert (
        list(got)
        == list(want)
        == [trained["scene"].names[i] for i in trained["scene"].split("query")]
    )
    for name in want:
        same_pose(got[name], want[name])
    report = json.loads((tmp_path / "ray.json").read_text())
    assert report["engine"] == "ray" and [r["name"] for r in report["queries"]] == list(want)
    # the engine refuses what it cannot do, before Ray is touched
    rc = cli.main([*common[:5], "--engine", "ray", "--out", str(tmp_path / "f.txt")])
    assert rc == 2 and not (tmp_path / "f.txt").exists()


def test_bad_server_inputs_are_refused_before_ray_starts(trained, tmp_path, capsys):
    """A full scene, a scene without a token, a short token, a bad scene id: one line, exit 2."""
    root = trained["root"]
    tokens = tmp_path / "tokens.json"

    def serve(scenes: Path, token_map: dict) -> tuple[int, str]:
        tokens.write_text(json.dumps(token_map))
        rc = cli.main(["serve", "--scenes", str(scenes), "--tokens", str(tokens)])
        return rc, capsys.readouterr().err

    full = tmp_path / "full"
    full.mkdir()
    shutil.copy(root / "run" / "model" / "scene.safetensors", full / "room.safetensors")
    rc, err = serve(full, {"room": "z" * 20})
    assert rc == 2 and "full scene" in err and "room.safetensors" in err
    rc, err = serve(root / "scenes", {"room": "z" * 20})
    assert rc == 2 and "no token for scenes ['annex']" in err
    rc, err = serve(root / "scenes", {"room": "tiny7", "annex": "z" * 20})
    assert rc == 2 and "shorter than 16" in err and "tiny7" not in err  # never echoed
    odd = tmp_path / "odd"
    odd.mkdir()
    shutil.copy(root / "scenes" / "room.safetensors", odd / "-room.safetensors")
    rc, err = serve(odd, {})
    assert rc == 2 and "not a scene id" in err and len(err.strip().splitlines()) == 1
    # a map without its nets file: the server has nothing to hand its clients
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(root / "scenes" / "room.safetensors", lone / "room.safetensors")
    rc, err = serve(lone, {"room": "z" * 20})
    assert rc == 2 and "query nets file not found" in err and "room.nets.safetensors" in err


def test_the_replicas_hold_the_map_and_the_clients_the_nets(trained):
    """What a server loads: each map (geometry and labels, no encoder tensor) as a scene, its
    nets file beside it as that scene's client bundle, never as a scene of its own."""
    from gsffs.service.scenes import load_scene_dir

    served = load_scene_dir(trained["root"] / "scenes")
    assert sorted(served) == ["annex", "room"]
    room = served["room"]
    assert not hasattr(room.private, "encoders")
    tensors, _ = load_checkpoint(room.path)
    assert not [k for k in tensors if k.startswith("encoders.")]
    assert room.facts.bundle and room.facts.coarse_stride == room.private.coarse_stride
