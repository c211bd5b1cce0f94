"""The web page: a viser server showing a :class:`ViewerContent` (splats, cameras, poses),
with a side panel to recolour the splats, toggle the pose files, inspect a query and render
the browser's view with the project's rasterizer.

:func:`start_viewer` returns at once with a :class:`ViewerHandle` (tests and the screenshot
use it that way); ``gsffs view`` then blocks in :meth:`ViewerHandle.serve_forever`.

Scene tree (what a connecting client is sent; K is the image's index in the scene):
``/splats`` (one Gaussian splat node), ``/mapping/cam_K`` (mapping frusta with thumbnails),
``/ground_truth/cam_K`` (the queries' true poses), per pose file S ``/poses/set_S/cam_K``
(estimated frusta) and ``/poses/set_S/lines`` (estimate to truth), and ``/errors/label_K``
(per query, the error of each pose file shown).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gsffs.errors import InputError
from gsffs.viewer.config import ViewerConfig
from gsffs.viewer.content import (
    GT_COLOUR,
    MAPPING_COLOUR,
    PoseSet,
    ViewerContent,
    camera_from_fov,
    viser_pose,
    w2c_from_viser,
)

FRUSTUM_PX = 2.0  # frustum and line thickness, screen pixels (any scene scale)
SCREENSHOT_SIZE = (1400, 1250)  # tall enough for the whole side panel


def _import_viser():
    try:
        import viser
    except ImportError:
        raise InputError(
            "the viewer needs viser, which is not installed: pip install 'gsffs[viewer]' "
            "(setup.sh installs it)"
        ) from None
    return viser


def check_port_free(host: str, port: int) -> None:
    """Refuse a port something already listens on (viser itself would quietly move to the
    next free one, and the printed URL would then name someone else's server)."""
    if not (isinstance(port, int) and 0 <= port <= 65535):
        raise InputError(f"--port: expected a port number 0..65535, got {port!r}")
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        # as the server will bind: a port in TIME_WAIT is free, one with a listener is not
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            raise InputError(
                f"port {port} on {host} is in use ({e.strerror}); pick another with --port"
            ) from None


@dataclass
class Sent:
    """What the server holds for every client (counted from viser's scene state)."""

    splats: int  # Gaussians in the splat node
    mapping_frusta: int
    ground_truth_frusta: int
    estimate_frusta: dict[str, int]  # per pose set
    labels: int
    nodes_by_type: dict[str, int] = field(default_factory=dict)


class ViewerHandle:
    """A running viewer: its URL, what it sent, its clients; ``stop()`` shuts it down."""

    def __init__(self, server, content: ViewerContent, cfg: ViewerConfig) -> None:
        self.server = server
        self.content = content
        self.cfg = cfg
        self.port: int = server.get_port()
        host = "localhost" if cfg.host in ("0.0.0.0", "::") else cfg.host
        self.url = f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"
        self.splat_handle = None
        self.mapping_handles: list = []
        self.gt_handles: dict[str, object] = {}
        self.set_frames: dict[str, object] = {}
        self.set_handles: dict[str, dict[str, object]] = {}
        self.label_handles: dict[str, object] = {}  # query name -> its error label
        self.gui: dict[str, object] = {}
        self.selected: tuple[str, str] | None = None  # (pose set, query name)
        self.renders_done = 0  # browser-camera renders finished (the panel's image updated)
        self.last_render: np.ndarray | None = None
        self.last_render_camera: tuple[np.ndarray, object] | None = None  # (w2c, camera)
        self._camera_seen = threading.Event()
        self._clients_seen = 0
        self._lock = threading.Lock()
        self._stopped = False
        self._syncing = False
        self.follow = LatestOnly(self.render_client)

    # ---- lifecycle ------------------------------------------------------------------------

    def stop(self) -> None:
        """Shut the server down (its threads and port); safe to call twice."""
        if not self._stopped:
            self._stopped = True
            self.server.stop()

    def serve_forever(self) -> None:
        """Block until Ctrl-C (KeyboardInterrupt propagates; the caller stops the server)."""
        while True:
            time.sleep(0.5)

    def __enter__(self) -> ViewerHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- clients --------------------------------------------------------------------------

    @property
    def clients_seen(self) -> int:
        """Browsers that connected since the start."""
        return self._clients_seen

    def wait_for_camera(self, timeout: float) -> bool:
        """Wait until a browser has reported its camera (its page runs and draws the scene)."""
        return self._camera_seen.wait(timeout)

    def sent(self) -> Sent:
        """What a connecting client is sent, read from viser's scene state (the server's
        registry of every node and its data, a private attribute of viser 1.x), not from
        this handle's own bookkeeping."""
        nodes = dict(self.server.scene._handle_from_node_name)  # viser's scene registry
        by_type: dict[str, int] = {}
        for handle in nodes.values():
            by_type[type(handle).__name__] = by_type.get(type(handle).__name__, 0) + 1

        def frusta(prefix: str) -> int:
            return sum(
                1
                for n, h in nodes.items()
                if n.startswith(prefix) and type(h).__name__ == "CameraFrustumHandle"
            )

        splat = nodes.get("/splats")
        estimates = {
            s.name: frusta(f"/poses/set_{k}/") for k, s in enumerate(self.content.pose_sets)
        }
        return Sent(
            splats=0 if splat is None else int(splat.buffer.shape[0]),
            mapping_frusta=frusta("/mapping/"),
            ground_truth_frusta=frusta("/ground_truth/"),
            estimate_frusta=estimates,
            labels=by_type.get("LabelHandle", 0),
            nodes_by_type=by_type,
        )

    # ---- actions the page triggers (public so that tests can trigger them too) -------------

    def select_query(self, set_name: str, image_name: str) -> None:
        """Show a query of a pose set in the panel: image, render at the estimate, difference."""
        pose_set = next((s for s in self.content.pose_sets if s.name == set_name), None)
        if pose_set is None:
            raise InputError(f"no pose file named {set_name!r} is shown")
        images, caption = self.content.query_comparison(pose_set, image_name)
        self._syncing = True  # the dropdowns follow the selection without selecting again
        try:
            self.gui["query_set"].value = set_name
            self.gui["query_name"].value = image_name
        finally:
            self._syncing = False
        strip = _strip([images["image"], images["render"], images["difference"]])
        with self.server.atomic():
            self.selected = (set_name, image_name)
            self.gui["query_strip"].image = (strip * 255 + 0.5).astype(np.uint8)
            self.gui["query_strip"].visible = True
            self.gui["query_caption"].content = caption

    def render_view(self, wxyz: np.ndarray, position: np.ndarray, fov: float, aspect: float):
        """Render the panel's chosen kind at a browser camera and show it in the panel."""
        kind = self.gui["render_kind"].value
        w2c = w2c_from_viser(wxyz, position)
        camera = camera_from_fov(fov, aspect, self.cfg.render_width)
        t0 = time.perf_counter()
        image = self.content.render(kind, w2c, camera)
        ms = 1000 * (time.perf_counter() - t0)
        info = f"{kind} by gsffs's rasterizer, {camera.width}x{camera.height} px, {ms:.0f} ms"
        with self.server.atomic():
            self.gui["render_image"].image = (image * 255 + 0.5).astype(np.uint8)
            self.gui["render_image"].visible = True
            self.gui["render_info"].content = info
        with self._lock:
            self.last_render = image
            self.last_render_camera = (w2c, camera)
            self.renders_done += 1

    def render_client(self, client) -> None:
        """Render at one browser's current camera (none before it reported one)."""
        cam = client.camera
        if cam.update_timestamp == 0.0:
            return
        self.render_view(cam.wxyz, cam.position, cam.fov, cam.aspect)


def start_viewer(cfg: ViewerConfig) -> ViewerHandle:
    """Load the inputs, start the viser server and fill its scene; returns at once.

    Bad input (a missing model, pose files without a scene or naming no query, a port in
    use) raises InputError before anything listens.
    """
    viser = _import_viser()
    # A browser's speculative connection that it closes unused is no error of ours; the
    # websockets server would log it with a traceback.
    logging.getLogger("websockets.server").setLevel(logging.CRITICAL)
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if cfg.progress else (lambda *a: 0)
    check_port_free(cfg.host, cfg.port)  # before the loading, which may take a while
    content = ViewerContent(cfg, say)
    for s in content.pose_sets:
        for note in s.notes:
            say(f"gsffs view: note: {s.path}: {note}")
    check_port_free(cfg.host, cfg.port)
    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print the URL
        server = viser.ViserServer(host=cfg.host, port=cfg.port, verbose=False)
    if cfg.port and server.get_port() != cfg.port:  # taken between the check and the bind
        server.stop()
        raise InputError(f"port {cfg.port} on {cfg.host} is in use; pick another with --port")
    handle = ViewerHandle(server, content, cfg)
    try:
        _fill(handle, say)
    except BaseException:
        handle.stop()
        raise
    return handle


def save_screenshot(
    handle: ViewerHandle,
    path: str | Path,
    width: int = SCREENSHOT_SIZE[0],
    height: int = SCREENSHOT_SIZE[1],
    show_query: bool = False,
    timeout: float = 60.0,
) -> bytes:
    """Open the viewer in headless Chromium, wait until the scene is drawn and still, and
    write the page as a PNG; returns its bytes. ``show_query``: first select the first
    query of the first pose file and render the browser's view, so that the side panel
    shows both."""
    from gsffs.atomic import write_bytes_atomic
    from gsffs.viewer.browser import BrowserError, Chromium, wait_until_drawn

    region = scene_region(width, height)
    with Chromium(width=width, height=height, timeout=timeout) as browser:
        browser.open(handle.url)
        if not handle.wait_for_camera(timeout):
            raise BrowserError(f"the page at {handle.url} did not connect in {timeout:.0f} s")
        wait_until_drawn(browser, region, timeout=timeout, final=False)
        if show_query:
            if handle.content.pose_sets:
                first = handle.content.pose_sets[0]
                handle.select_query(first.name, next(iter(first.estimates)))
            for client in handle.server.get_clients().values():
                handle.render_client(client)
        browser.dismiss_notifications()
        png = wait_until_drawn(browser, region, timeout=timeout)
    write_bytes_atomic(path, png)
    return png


def scene_region(width: int, height: int) -> tuple[slice, slice]:
    """The part of a ``width`` x ``height`` page where only the 3D view is: left of viser's
    side panel (about 340 px wide, on the right) and below the notifications (top-left)."""
    return slice(height // 5, height), slice(0, max(width - 360, width // 2))


# ---- building the page ----------------------------------------------------------------------


def _fill(h: ViewerHandle, say) -> None:
    server, content = h.server, h.content
    server.gui.configure_theme(show_share_button=False, control_width="medium")
    up = content.up_direction()
    server.scene.set_up_direction(up)
    centers, covariances, opacities = content.splat_geometry()
    colouring = content.colourings()[0]
    say(f"[view] sending {len(centers)} Gaussians ({colouring})")
    colours = content.splat_colours(colouring)
    with server.atomic():
        h.splat_handle = server.scene.add_gaussian_splats(
            "/splats", centers, covariances, colours, opacities
        )
    _initial_camera(server, content, centers, up)
    _splat_panel(h, centers, covariances, opacities, centers @ up)
    if content.scene is not None:
        _mapping_cameras(h, say)
    if content.pose_sets:
        _pose_sets(h)
        _query_panel(h)
    _render_panel(h)

    @server.on_client_connect
    def _(client) -> None:
        with h._lock:
            h._clients_seen += 1

        @client.camera.on_update
        def _(camera) -> None:
            h._camera_seen.set()
            if h.gui["render_follow"].value:
                h.follow(client)


def _initial_camera(server, content: ViewerContent, centers, up) -> None:
    """Look at the splats from above and aside, far enough to see all of them."""
    lo, hi = np.percentile(centers, [2, 98], axis=0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2 or 1.0
    side = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(side) < 1e-3:
        side = np.cross(up, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    if content.scene is not None and len(content.scene):
        # from the side the cameras are on (object captures), else any side
        toward = np.median(content.scene.centers, axis=0) - center
        toward -= (toward @ up) * up
        if np.linalg.norm(toward) > 0.1 * radius:
            side = toward / np.linalg.norm(toward)
    server.initial_camera.up = up
    server.initial_camera.look_at = center
    server.initial_camera.position = center + radius * (1.3 * up + 0.9 * side)


def _splat_panel(h: ViewerHandle, centers, covariances, opacities, heights) -> None:
    """Colouring, visibility and the "Hide above" slider (``heights``: along the up)."""
    gui, content = h.server.gui, h.content
    kind = "private scene (geometry + labels)" if content.is_private else "full model"
    gui.add_markdown(f"**gsffs** · {content.num_gaussians} Gaussians, {kind}")
    with gui.add_folder("Splats"):
        colour_by = gui.add_dropdown("Colour by", content.colourings())
        show = gui.add_checkbox("Show splats", True)
        # round numbers from the lowest to the highest Gaussian
        step = _nice_step((float(heights.max()) - float(heights.min())) / 200)
        low = round(math.floor(float(heights.min()) / step) * step, 6)
        top = round(math.ceil(float(heights.max()) / step) * step, 6)
        clip = gui.add_slider(
            "Hide above",
            low,
            top,
            step,
            top,
            hint="hide the Gaussians higher than this, along the scene's up (a ceiling)",
        )
    h.gui.update(colour_by=colour_by, show_splats=show, clip=clip)

    def resend() -> None:
        keep = heights <= clip.value + 1e-9
        colours = content.splat_colours(colour_by.value)[keep]
        h.splat_handle.set_gaussians(centers[keep], covariances[keep], colours, opacities[keep])

    colour_by.on_update(lambda _: resend())
    clip.on_update(lambda _: resend())

    @show.on_update
    def _(_) -> None:
        h.splat_handle.visible = show.value


def _nice_step(x: float) -> float:
    """The number of the form 1, 2 or 5 times a power of ten nearest above ``x``."""
    x = max(x, 1e-9)
    base = 10 ** math.floor(math.log10(x))
    return next(m * base for m in (1, 2, 5, 10) if m * base >= x)


def _frustum(server, name: str, w2c, camera, scale: float, colour, image=None):
    p = viser_pose(w2c, camera)
    return server.scene.add_camera_frustum(
        name,
        fov=p.fov,
        aspect=p.aspect,
        scale=scale,
        thickness=FRUSTUM_PX,
        thickness_units="screen",
        color=colour,
        image=image,
        wxyz=p.wxyz,
        position=p.position,
    )


def _mapping_cameras(h: ViewerHandle, say) -> None:
    server, content, scene = h.server, h.content, h.content.scene
    shown = content.mapping_shown()
    say(f"[view] sending {len(shown)} mapping cameras with thumbnails")
    scale = 0.08 * content.camera_distance
    frame = server.scene.add_frame("/mapping", show_axes=False)
    with server.atomic():
        for i in shown:
            h.mapping_handles.append(
                _frustum(
                    server,
                    f"/mapping/cam_{i}",
                    scene.w2c[i],
                    scene.cameras[i],
                    scale,
                    MAPPING_COLOUR,
                    content.thumbnail(i),
                )
            )
    with server.gui.add_folder("Cameras"):
        box = server.gui.add_checkbox(f"Mapping cameras ({len(shown)})", True)
    h.gui["show_mapping"] = box

    @box.on_update
    def _(_) -> None:
        frame.visible = box.value


def _pose_sets(h: ViewerHandle) -> None:
    server, content, scene = h.server, h.content, h.content.scene
    scale = 0.08 * content.camera_distance
    queries = [
        i for i in content.queries if any(scene.names[i] in s.estimates for s in content.pose_sets)
    ]
    gt_frame = server.scene.add_frame("/ground_truth", show_axes=False)
    with server.atomic():
        for i in queries:
            name = scene.names[i]
            hd = _frustum(
                server, f"/ground_truth/cam_{i}", scene.w2c[i], scene.cameras[i], scale, GT_COLOUR
            )
            hd.on_click(lambda _e, n=name: _select_current(h, n))
            h.gt_handles[name] = hd
    for k, s in enumerate(content.pose_sets):
        root = f"/poses/set_{k}"
        h.set_frames[s.name] = server.scene.add_frame(root, show_axes=False)
        handles: dict[str, object] = {}
        segments = []
        with server.atomic():
            for name, w2c in s.estimates.items():
                i = scene.index(name)
                hd = _frustum(server, f"{root}/cam_{i}", w2c, scene.cameras[i], scale, s.colour)
                hd.on_click(lambda _e, n=name, sn=s.name: _select(h, sn, n))
                handles[name] = hd
                est_c, gt_c = viser_pose(w2c, scene.cameras[i]).position, scene.centers[i]
                segments.append([est_c, gt_c])
            if segments:
                pts = np.asarray(segments, dtype=np.float32)
                server.scene.add_line_segments(
                    f"{root}/lines",
                    pts,
                    np.broadcast_to(np.asarray(s.colour, np.uint8), (len(pts), 2, 3)),
                    thickness=FRUSTUM_PX,
                    thickness_units="screen",
                )
        h.set_handles[s.name] = handles
    # One label per query, at its true pose, with the error of every pose file shown (one
    # label per estimate would pile up where the estimates agree).
    labels_frame = server.scene.add_frame("/errors", show_axes=False)
    with server.atomic():
        for i in queries:
            h.label_handles[scene.names[i]] = server.scene.add_label(
                f"/errors/label_{i}",
                _error_label(h, scene.names[i]),
                position=scene.centers[i],
                font_screen_scale=0.7,
                anchor="bottom-left",
            )
    with server.gui.add_folder("Pose files"):
        server.gui.add_html(_legend(content.pose_sets, content.metric))
        gt_box = h.gui["show_ground_truth"] = server.gui.add_checkbox("Ground truth", True)
        gt_box.on_update(lambda _: setattr(gt_frame, "visible", gt_box.value))
        for s in content.pose_sets:
            box = server.gui.add_checkbox(s.name, True, hint=str(s.path))
            box.on_update(lambda e, sn=s.name: _show_set(h, sn, e.target.value))
            h.gui[f"show_{s.name}"] = box
        labels = h.gui["show_labels"] = server.gui.add_checkbox("Error labels", True)
        labels.on_update(lambda _: setattr(labels_frame, "visible", labels.value))


def _error_label(h: ViewerHandle, name: str) -> str:
    """A query's label: its name, then the error of each pose file shown."""
    c = h.content
    lines = [Path(name).name]
    for s in c.pose_sets:
        box = h.gui.get(f"show_{s.name}")  # None while the page is built: all are shown
        if name in s.estimates and (box is None or box.value):
            lines.append(f"{s.name}: {s.error_text(name, c.metric, c.camera_distance)}")
    return "\n".join(lines)


def _show_set(h: ViewerHandle, set_name: str, visible: bool) -> None:
    """Toggle one pose file: its frusta and lines, and its lines in the error labels."""
    with h.server.atomic():
        h.set_frames[set_name].visible = visible
        for name, label in h.label_handles.items():
            label.text = _error_label(h, name)


def _strip(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Images of one height side by side, with white gaps."""
    h = images[0].shape[0]
    white = np.ones((h, gap, 3), np.float32)
    parts = []
    for k, img in enumerate(images):
        parts += [white] if k else []
        parts.append(np.asarray(img, np.float32)[..., :3])
    return np.concatenate(parts, 1)


def _legend(sets: list[PoseSet], metric: bool) -> str:
    """The pose files' colours and median errors, as a small HTML table."""
    t_head = "median t (cm)" if metric else "median t (%)"
    rows = []
    for s in sets:
        r = s.report
        t = r["median_t_err_cm"] if metric else 100 * r["median_t_rel"]
        swatch = (
            f'<span style="display:inline-block;width:10px;height:10px;'
            f'background:rgb{s.colour};margin-right:4px"></span>'
        )
        rows.append(
            f"<tr><td>{swatch}{s.name}</td><td>{r['num_found']}/{r['num_queries']}</td>"
            f"<td>{t:.2f}</td><td>{r['median_r_err_deg']:.2f}</td></tr>"
        )
    return (
        '<table style="font-size:0.8em;width:100%"><tr><th align="left">file</th>'
        f"<th>found</th><th>{t_head}</th><th>median R (deg)</th></tr>{''.join(rows)}</table>"
    )


def _select(h: ViewerHandle, set_name: str, name: str) -> None:
    try:
        h.select_query(set_name, name)
    except InputError as e:  # a query this set has no estimate for
        h.gui["query_caption"].content = str(e)


def _select_current(h: ViewerHandle, name: str) -> None:
    """A click on a ground-truth frustum: the query under the pose file chosen in the panel."""
    _select(h, h.gui["query_set"].value, name)


def _query_panel(h: ViewerHandle) -> None:
    gui, content, scene = h.server.gui, h.content, h.content.scene
    names = [scene.names[i] for i in content.queries if scene.names[i] in h.gt_handles]
    blank = np.zeros((8, 8, 3), np.uint8)
    with gui.add_folder("Selected query"):
        h.gui["query_set"] = gui.add_dropdown("Pose file", [s.name for s in content.pose_sets])
        h.gui["query_name"] = gui.add_dropdown("Query", names)
        h.gui["query_caption"] = gui.add_markdown("Click a query camera, or pick one above.")
        h.gui["query_strip"] = gui.add_image(
            blank, label="image | render at the estimate | difference", visible=False
        )

    def on_pick(_) -> None:
        if not h._syncing:
            _select(h, h.gui["query_set"].value, h.gui["query_name"].value)

    h.gui["query_set"].on_update(on_pick)
    h.gui["query_name"].on_update(on_pick)


def _render_panel(h: ViewerHandle) -> None:
    gui = h.server.gui
    with gui.add_folder("Render this view (gsffs)"):
        h.gui["render_kind"] = gui.add_dropdown("What", h.content.render_kinds())
        button = gui.add_button("Render view", hint="the project's rasterizer at this camera")
        h.gui["render_follow"] = gui.add_checkbox("Follow the camera", False)
        h.gui["render_info"] = gui.add_markdown(
            "Renders with gsffs's own rasterizer at the browser's camera, to compare with "
            "the splat view."
        )
        h.gui["render_image"] = gui.add_image(np.zeros((8, 8, 3), np.uint8), visible=False)

    @button.on_click
    def _(event) -> None:
        if event.client is not None:
            h.render_client(event.client)

    h.gui["render_kind"].on_update(lambda e: h.follow(e.client) if e.client is not None else None)


class LatestOnly:
    """Calls ``fn(client)`` so that calls for a client arriving while one runs collapse
    into a single later call: follow mode renders the last camera, not every step of it."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self._lock = threading.Lock()
        self._running: set[int] = set()
        self._again: set[int] = set()

    def __call__(self, client) -> None:
        key = client.client_id
        with self._lock:
            if key in self._running:
                self._again.add(key)
                return
            self._running.add(key)
        try:
            while True:
                self.fn(client)
                with self._lock:
                    if key not in self._again:
                        return
                    self._again.discard(key)
        finally:
            with self._lock:
                self._running.discard(key)
                self._again.discard(key)
