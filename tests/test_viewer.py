"""The viewer (``gsffs view``): what it computes, what it sends, and the page in a real browser.

A tiny synthetic scene (8 views, 2 queries) is trained with features in the module fixture
and exported as a private scene; two pose files perturb the queries' true poses (one holds
a query's exact truth). The browser tests start a real viser server on a free port and open
it in headless Chromium (SwiftShader WebGL): they skip, with the reason, only where Chromium
is absent outside CI; with CI set they fail instead.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
import torch
from synthetic import make_scene, one_line_error, perturb_pose, run_cli, small_joint_config

from gsffs import cli
from gsffs.data import load_scene
from gsffs.geometry import (
    camera_center,
    read_poses,
    rotation_error_deg,
    translation_error,
    write_poses,
)
from gsffs.model.scene_file import PrivateScene, SceneModel, export_private
from gsffs.model.sh import SH_C0
from gsffs.render import rasterize
from gsffs.train.nvs import render_image
from gsffs.train.trainer import Trainer
from gsffs.viewer import ViewerConfig, ViewerContent, start_viewer
from gsffs.viewer.browser import (
    Chromium,
    drawn_fraction,
    find_chromium,
    png_pixels,
    wait_until_drawn,
)
from gsffs.viewer.content import camera_from_fov, viser_pose, w2c_from_viser
from gsffs.viewer.server import SCREENSHOT_SIZE, scene_region

PAGE = (960, 720)  # browser window of the tests: small, SwiftShader renders on the CPU


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    data = make_scene(root / "data", n_views=8, n_gaussians=300)
    Trainer(load_scene(data), small_joint_config(30, 40, 15, 20), root / "run").train(
        progress=False
    )
    export_private(SceneModel.load(root / "run"), root / "private.safetensors")
    scene = load_scene(data)
    queries = [scene.names[i] for i in scene.split("query")]
    gt = {n: scene.w2c[scene.index(n)] for n in queries}
    write_poses(
        root / "poses_a.txt", {n: perturb_pose(gt[n], 3.0, 0.1, seed=k) for k, n in enumerate(gt)}
    )
    # b: the first query exactly at its truth, the second further off
    write_poses(
        root / "poses_b.txt",
        {queries[0]: gt[queries[0]], queries[1]: perturb_pose(gt[queries[1]], 8.0, 0.3, 7)},
    )
    return {
        "root": root,
        "data": data,
        "run": root / "run",
        "private": root / "private.safetensors",
        "poses": (root / "poses_a.txt", root / "poses_b.txt"),
        "scene": scene,
        "queries": queries,
    }


def _config(inputs, model="run", **kw) -> ViewerConfig:
    opts = {"data": inputs["data"], "poses": inputs["poses"], "port": 0, "progress": False}
    return ViewerConfig(model=inputs[model], **(opts | kw))


def _chromium() -> str:
    """The browser, or a skip outside CI (CI set: a failure, the test must run there)."""
    path = find_chromium()
    if path is None:
        reason = "Chromium is not installed (Debian: apt-get install chromium)"
        if os.environ.get("CI"):
            pytest.fail(f"CI is set but {reason}")
        pytest.skip(reason)
    return path


def _wait(condition, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


# ---- conventions and content (no server) ------------------------------------------------------


def test_viser_poses_are_the_scene_cameras(inputs) -> None:
    """viser places a camera by camera-to-world wxyz + center in OpenCV axes: the round trip
    gives back the scene's world-to-camera, the frustum looks at the scene (the synthetic
    cameras aim at the origin) and the fov is the camera's."""
    scene = inputs["scene"]
    for w2c, cam in zip(scene.w2c, scene.cameras, strict=True):
        p = viser_pose(w2c, cam)
        np.testing.assert_allclose(w2c_from_viser(p.wxyz, p.position), w2c, atol=1e-9)
        forward = w2c_from_viser(p.wxyz, p.position)[2, :3]  # camera z in the world
        assert forward @ (-p.position / np.linalg.norm(p.position)) > 0.999
        back = camera_from_fov(p.fov, p.aspect, cam.width)
        assert (back.width, back.height) == (cam.width, cam.height)
        assert back.fy == pytest.approx(cam.fy, rel=1e-9)


def test_content_of_a_full_model(inputs) -> None:
    content = ViewerContent(_config(inputs))
    model, scene = content.model, inputs["scene"]
    n = len(model.gaussians)
    assert content.colourings() == ["RGB", "coarse label", "fine label", "opacity", "scale"]
    centers, cov, opac = content.splat_geometry()
    assert centers.shape == (n, 3) and cov.shape == (n, 3, 3) and opac.shape == (n, 1)
    # covariance = R diag(s^2) R^T: symmetric, eigenvalues the squared (filtered) scales
    np.testing.assert_allclose(cov, cov.transpose(0, 2, 1), atol=1e-9)
    eig = np.sort(np.linalg.eigvalsh(cov.astype(np.float64)), 1)
    want = np.sort(content.splats.scales.numpy().astype(np.float64) ** 2, 1)
    np.testing.assert_allclose(eig, want, rtol=1e-3, atol=1e-9)
    # RGB is the SH degree-0 colour; labels are those the exported private scene stores
    rgb = content.splat_colours("RGB")
    dc = model.gaussians.sh_dc.detach().numpy()
    np.testing.assert_allclose(rgb, np.clip(SH_C0 * dc + 0.5, 0, 1), atol=1e-6)
    private = PrivateScene.load(inputs["private"])
    for lv in ("coarse", "fine"):
        labels = content.gaussian_labels(lv).numpy()
        np.testing.assert_array_equal(labels, private.labels[lv].numpy())
        colours = content.splat_colours(f"{lv} label")
        distinct = {tuple(c) for c in colours.round(6)}
        assert len(distinct) == len(set(labels.tolist()))  # one colour per label
    for kind in ("opacity", "scale"):
        c = content.splat_colours(kind)
        assert c.shape == (n, 3) and 0 <= c.min() and c.max() <= 1 and c.std() > 0.01
    # the render panel's RGB at a scene camera is the project's render of that view
    i = scene.split("mapping")[0]
    np.testing.assert_allclose(
        content.render("RGB", scene.w2c[i], scene.cameras[i]),
        render_image(model, scene, i).render.clamp(0, 1).numpy(),
        atol=1e-6,
    )
    assert content.render_kinds() == [
        "RGB",
        "depth",
        "coarse features (PCA)",
        "fine features (PCA)",
        "coarse labels",
        "fine labels",
    ]
    for kind in content.render_kinds():
        img = content.render(kind, scene.w2c[i], scene.cameras[i])
        assert img.shape == (scene.cameras[i].height, scene.cameras[i].width, 3)
        assert img.dtype == np.float32 and 0 <= img.min() and img.max() <= 1
        assert img.std() > 0.02, kind  # not blank


def test_pose_sets_errors_and_query_comparison(inputs) -> None:
    content = ViewerContent(_config(inputs))
    scene, (qa, qb) = inputs["scene"], inputs["queries"]
    a, b = content.pose_sets
    assert (a.name, b.name) == ("a", "b") and a.colour != b.colour
    est = read_poses(inputs["poses"][0])
    for name in (qa, qb):
        gt = scene.w2c[scene.index(name)]
        assert a.t_err[name] == pytest.approx(float(translation_error(est[name], gt)))
        assert a.r_err[name] == pytest.approx(float(rotation_error_deg(est[name], gt)))
    assert b.t_err[qa] == pytest.approx(0, abs=1e-9) and b.r_err[qb] > 5
    assert "deg" in a.error_text(qa, content.metric, content.camera_distance)
    # full model: the difference is |image - render at the estimate|
    images, caption = content.query_comparison(b, qa)
    i = scene.index(qa)
    render = render_image(content.model, scene, i).render.clamp(0, 1).numpy()
    np.testing.assert_allclose(images["render"], render, atol=1e-6)
    np.testing.assert_allclose(images["image"], scene.load_image(i), atol=1e-6)
    assert qa in caption and "b" in caption


def test_private_scene_shows_labels_only(inputs) -> None:
    content = ViewerContent(_config(inputs, model="private"))
    assert content.colourings() == ["coarse label", "fine label", "opacity", "scale"]
    assert content.render_kinds() == ["depth", "coarse labels", "fine labels"]
    with pytest.raises(Exception, match="no colour"):
        content.splat_colours("RGB")
    a, b = content.pose_sets
    qa, qb = inputs["queries"]
    # label render at the estimate vs at the truth: none differ at the exact truth ...
    images, caption = content.query_comparison(b, qa)
    assert images["difference"].max() == 0 and "0.0 %" in caption
    # ... some do 8 degrees off
    images, _ = content.query_comparison(b, qb)
    assert images["difference"].mean() > 0.01
    assert images["render"].std() > 0.02


# ---- bad input, through the CLI -------------------------------------------------------------


@pytest.fixture
def busy_port():
    """A port something listens on (closed after the test)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_bad_input_gives_one_line_errors(inputs, capsys, tmp_path, busy_port) -> None:
    run, data = inputs["run"], inputs["data"]
    unknown = tmp_path / "unknown.txt"
    write_poses(unknown, {"nowhere/img_0001.png": np.eye(4)})
    cases = [
        (["--model", tmp_path / "no_model"], ("no_model", "model not found")),
        (["--model", run, "--poses", inputs["poses"][0]], ("poses_a.txt", "--poses needs --data")),
        (["--model", run, "--data", data, "--poses", unknown], ("unknown.txt", "none of its")),
        (["--model", run, "--data", data, "--poses", tmp_path / "absent.txt"], ("absent.txt",)),
        (["--model", run, "--data", tmp_path / "no_scene"], ("no_scene", "not found")),
        (["--model", run, "--port", busy_port], (str(busy_port), "in use", "--port")),
        (["--model", run, "--port", 70000], ("70000",)),
        (["--model", run, "--screenshot", tmp_path / "shot.jpg"], ("shot.jpg", ".png")),
        (["--model", run, "--screenshot", tmp_path], ("is a folder",)),
    ]
    for args, words in cases:
        rc, err = run_cli(capsys, "view", *args)
        one_line_error(rc, err, *words)


# ---- a real server, a real browser ---------------------------------------------------------


def _render_on_white(content: ViewerContent, w2c: np.ndarray, camera) -> np.ndarray:
    """The project's RGB render over a white background (viser's page), uint8."""
    center = torch.as_tensor(camera_center(w2c), dtype=torch.float32)
    with torch.no_grad():
        out = rasterize(
            *content.splats,
            content.model.colors(center),
            torch.as_tensor(w2c, dtype=torch.float32),
            camera,
            mode=content.model.render_mode,
        )
    rgb = out.render.clamp(0, 1).numpy() + (1 - out.alpha.numpy())[..., None]
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def _port_closed(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
    except OSError:
        return True
    return False


@pytest.mark.slow
def test_the_page_in_a_real_browser(inputs) -> None:
    """The server sent every splat and frustum, a browser connected and drew the page
    (pixels, not file existence), the splats it draws are our rasterizer's image at its
    camera, the colouring switches, and the render button renders at the page's camera."""
    chromium = _chromium()
    threads_before = set(threading.enumerate())
    cfg = _config(inputs)
    scene, model = inputs["scene"], SceneModel.load(inputs["run"])
    region = scene_region(*PAGE)
    with start_viewer(cfg) as viewer, Chromium(chromium, *PAGE) as browser:
        port = viewer.port
        sent = viewer.sent()
        assert sent.splats == len(model.gaussians)
        assert sent.mapping_frusta == len(scene.split("mapping"))
        assert sent.ground_truth_frusta == 2
        assert sent.estimate_frusta == {"a": 2, "b": 2}
        assert sent.labels == 2
        browser.open(viewer.url)
        assert viewer.wait_for_camera(30), "the page never reported its camera"
        assert viewer.clients_seen == 1
        browser.dismiss_notifications()
        shown = png_pixels(wait_until_drawn(browser, region, timeout=60))
        drawn = drawn_fraction(shown, region)
        assert drawn > 0.05, drawn
        assert len(np.unique(shown[region].reshape(-1, 3) // 32, axis=0)) > 20  # colours

        # viser's WebGL splats are our rasterizer's image at the page's camera: the
        # conventions agree (1 degree off doubles the difference, see below)
        for key in ("show_mapping", "show_ground_truth", "show_a", "show_b", "show_labels"):
            viewer.gui[key].value = False
        splats_only = png_pixels(wait_until_drawn(browser, region, timeout=60))
        drawn = drawn_fraction(splats_only, region)
        camera = next(iter(viewer.server.get_clients().values())).camera
        w2c = w2c_from_viser(camera.wxyz, camera.position)
        page_camera = camera_from_fov(camera.fov, camera.aspect, PAGE[0])

        def difference(w2c: np.ndarray) -> float:
            ours = _render_on_white(viewer.content, w2c, page_camera)
            return float(np.abs(ours[region].astype(int) - splats_only[region].astype(int)).mean())

        here, off = difference(w2c), difference(perturb_pose(w2c, 2.0, 0.0, seed=1))
        assert here < 3.0 and here < 0.5 * off, (here, off)

        # the splats are what is drawn: hide them and most of it goes
        viewer.gui["show_splats"].value = False
        hidden = png_pixels(wait_until_drawn(browser, region, min_fraction=0, timeout=60))
        assert drawn_fraction(hidden, region) < 0.5 * drawn
        viewer.gui["show_splats"].value = True
        viewer.gui["colour_by"].value = "fine label"
        labels = viewer.content.splat_colours("fine label")
        sent_rgb = viewer.splat_handle.rgbs.astype(int)  # uint8, truncated by viser
        assert np.abs(sent_rgb - labels * 255).max() <= 1
        relabelled = png_pixels(wait_until_drawn(browser, region, timeout=60))
        assert np.abs(relabelled.astype(int) - splats_only.astype(int)).mean() > 1.0

        # the render panel's button, clicked in the page, renders at the page's camera
        viewer.gui["colour_by"].value = "RGB"
        assert browser.click_button("Render view")
        assert _wait(lambda: viewer.renders_done >= 1), "the render button did nothing"
        client = next(iter(viewer.server.get_clients().values()))
        w2c, cam = viewer.last_render_camera
        np.testing.assert_allclose(
            w2c, w2c_from_viser(client.camera.wxyz, client.camera.position), atol=1e-9
        )
        assert cam.width == cfg.render_width
        assert cam.width / cam.height == pytest.approx(PAGE[0] / PAGE[1], rel=0.02)
        assert viewer.last_render.std() > 0.02
        np.testing.assert_allclose(viewer.last_render, viewer.content.render("RGB", w2c, cam))

        # a query click shows image | render at the estimate | difference
        viewer.select_query("a", inputs["queries"][1])
        strip = viewer.gui["query_strip"].image
        h, w = scene.cameras[0].height, scene.cameras[0].width
        assert strip.shape == (h, 3 * w + 4, 3)
    assert _port_closed(port)
    # viser's threads end with the server (a few may take a moment)
    assert _wait(lambda: not (set(threading.enumerate()) - threads_before), 10), [
        t.name for t in set(threading.enumerate()) - threads_before
    ]


@pytest.mark.slow
def test_cli_screenshot_of_a_private_scene(inputs, tmp_path) -> None:
    """``gsffs view --screenshot``: the labels of a private scene, drawn in the browser."""
    _chromium()
    out = tmp_path / "view.png"
    argv = ["view", "--model", inputs["private"], "--data", inputs["data"], "--poses"]
    rc = cli.main([str(a) for a in [*argv, *inputs["poses"], "--port", 0, "--screenshot", out]])
    assert rc == 0
    pixels = png_pixels(out.read_bytes())
    width, height = SCREENSHOT_SIZE
    assert pixels.shape[:2] == (height, width)
    assert drawn_fraction(pixels, scene_region(width, height)) > 0.03


@pytest.mark.slow
def test_cli_serves_until_ctrl_c(inputs, tmp_path) -> None:
    """``gsffs view`` prints the URL, serves the page until SIGINT, then exits 130 and
    frees the port."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "gsffs.cli", "view", "--model", str(inputs["run"])]
    # Output to files: a pipe nobody reads while the server runs can fill and block it.
    out_path, err_path = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        # Ctrl-C's default action in the child even where this process ignores SIGINT (an
        # ignored signal stays ignored across exec, and Python then installs no handler)
        proc = subprocess.Popen(
            [*argv, "--port", "0"],
            stdout=out,
            stderr=err,
            env=env,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.default_int_handler),
        )
    try:
        deadline = time.monotonic() + 120
        while "serving http://" not in out_path.read_text() and proc.poll() is None:
            assert time.monotonic() < deadline, err_path.read_text()
            time.sleep(0.1)
        line = next(ln for ln in out_path.read_text().splitlines() if "serving http://" in ln)
        url = line.split("serving ")[1].split()[0]
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        proc.send_signal(2)  # SIGINT, as Ctrl-C
        assert proc.wait(timeout=60) == 130, err_path.read_text()
        assert "interrupted" in err_path.read_text()
        assert _port_closed(int(url.rstrip("/").rsplit(":", 1)[1]))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_camera_from_fov_is_the_browser_view() -> None:
    """A vertical fov and an aspect give square pixels, the principal point at the center."""
    cam = camera_from_fov(np.radians(60), 4 / 3, 320)
    assert (cam.width, cam.height) == (320, 240)
    assert cam.fx == cam.fy == pytest.approx(120 / np.tan(np.radians(30)))
    assert (cam.cx, cam.cy) == (160, 120)


def test_follow_mode_renders_the_last_camera_once() -> None:
    """Camera updates arriving while a render runs collapse into one more render."""
    from gsffs.viewer.server import LatestOnly

    calls: list[int] = []
    started = threading.Event()

    def slow_render(client) -> None:
        calls.append(client.client_id)
        started.set()
        time.sleep(0.3)

    class Client:
        client_id = 7

    follow = LatestOnly(slow_render)
    first = threading.Thread(target=follow, args=(Client(),))
    first.start()
    assert started.wait(5)
    for _ in range(5):  # the page moved on while the first render ran
        follow(Client())
    first.join(5)
    assert calls == [7, 7]
    follow(Client())  # idle again: renders at once
    assert calls == [7, 7, 7]
