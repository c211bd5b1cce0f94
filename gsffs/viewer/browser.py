"""Headless Chromium driven over the DevTools protocol: open a page, run JavaScript in it,
take screenshots. ``gsffs view --screenshot`` and the viewer's browser test use it.

No browser automation package: the standard library starts Chromium and reads the port it
listens on, and ``websockets`` (a dependency of viser) carries the protocol's JSON messages.
WebGL runs on SwiftShader, Chromium's CPU renderer, so no GPU or display is needed.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from gsffs.errors import InputError

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",  # runs as root in CI
    "--disable-gpu",
    "--use-angle=swiftshader",  # WebGL on the CPU
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--mute-audio",
)


def find_chromium() -> str | None:
    """The Chromium executable: $GSFFS_CHROMIUM, else the first on PATH; None if none."""
    env = os.environ.get("GSFFS_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class BrowserError(RuntimeError):
    """Chromium did not start, or the page did not do what was waited for."""


class Chromium:
    """One headless Chromium with a fresh profile and one page; a context manager.

    ``with Chromium() as browser: browser.open(url); png = browser.screenshot()``. Its
    processes run in their own process group, which ``close`` ends whole.
    """

    def __init__(
        self,
        executable: str | None = None,
        width: int = 1280,
        height: int = 800,
        timeout: float = 30.0,
    ) -> None:
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise InputError(
                f"no Chromium found (looked for {', '.join(CHROMIUM_NAMES)} on PATH and "
                "$GSFFS_CHROMIUM): install it (Debian: apt-get install chromium)"
            )
        self.width, self.height, self.timeout = width, height, timeout
        self._proc: subprocess.Popen | None = None
        self._ws = None
        self._next_id = 0
        self._profile: str | None = None

    # ---- lifecycle ----------------------------------------------------------------------

    def __enter__(self) -> Chromium:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        from websockets.sync.client import connect

        self._profile = tempfile.mkdtemp(prefix="gsffs_chromium_")
        log = open(Path(self._profile) / "chromium.log", "wb")  # noqa: SIM115 (kept open)
        self._log = log
        self._proc = subprocess.Popen(
            [
                self.executable,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={self._profile}",
                "--remote-debugging-port=0",  # it picks a free port and writes it down
                f"--window-size={self.width},{self.height}",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            start_new_session=True,
        )
        try:
            port = self._devtools_port()
            ws_url = self._page_target(port)
            self._ws = connect(ws_url, max_size=None, open_timeout=self.timeout)
            self.call("Page.enable")
            self.call("Runtime.enable")
            # the page exactly width x height (the window also holds headless chrome's frame)
            self.call(
                "Emulation.setDeviceMetricsOverride",
                width=self.width,
                height=self.height,
                deviceScaleFactor=1,
                mobile=False,
            )
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """End the browser (its whole process group) and delete its profile."""
        if self._ws is not None:
            try:
                self._send("Browser.close")
            except Exception:  # already gone
                pass
            try:
                self._ws.close()
            except Exception:
                pass
            self._ws = None
        if self._proc is not None:
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
            try:  # the renderer and GPU processes too
                os.killpg(self._proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
            self._proc = None
        if getattr(self, "_log", None) is not None:
            self._log.close()
            self._log = None
        if self._profile is not None:
            shutil.rmtree(self._profile, ignore_errors=True)
            self._profile = None

    def log_tail(self, chars: int = 2000) -> str:
        """The end of Chromium's own output (for error messages)."""
        if self._profile is None:
            return ""
        try:
            return (Path(self._profile) / "chromium.log").read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def _devtools_port(self) -> int:
        marker = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise BrowserError(
                    f"Chromium exited with status {self._proc.returncode}: {self.log_tail()}"
                )
            try:
                first = marker.read_text().splitlines()[0]
                return int(first)
            except (OSError, IndexError, ValueError):
                time.sleep(0.05)
        raise BrowserError(f"Chromium did not open its DevTools port in {self.timeout:.0f} s")

    def _page_target(self, port: int) -> str:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                targets = json.loads(r.read())
            pages = [t for t in targets if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
            time.sleep(0.1)
        raise BrowserError("Chromium opened no page")

    # ---- the protocol ---------------------------------------------------------------------

    def _send(self, method: str, **params) -> int:
        self._next_id += 1
        self._ws.send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        return self._next_id

    def call(self, method: str, **params) -> dict:
        """One DevTools command; returns its result (events in between are dropped)."""
        msg_id = self._send(method, **params)
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"no answer to {method} in {self.timeout:.0f} s")
            msg = json.loads(self._ws.recv(timeout=left))
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise BrowserError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def open(self, url: str) -> None:
        """Navigate the page to ``url`` (returns once navigation started)."""
        result = self.call("Page.navigate", url=url)
        if result.get("errorText"):
            raise BrowserError(f"cannot open {url}: {result['errorText']}")

    def evaluate(self, expression: str):
        """Run JavaScript in the page; returns its (JSON-able) value."""
        result = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in result:
            raise BrowserError(f"JavaScript failed: {result['exceptionDetails'].get('text')}")
        return result.get("result", {}).get("value")

    def screenshot(self, scale: float = 1.0) -> bytes:
        """The page as PNG bytes, at the window size times ``scale`` (a small one is much
        quicker: encoding a full-size PNG takes most of the time)."""
        params: dict = {"format": "png"}
        if scale != 1.0:
            params["clip"] = {"x": 0, "y": 0, "width": self.width, "height": self.height}
            params["clip"]["scale"] = scale
        return base64.b64decode(self.call("Page.captureScreenshot", **params)["data"])

    def click_button(self, text: str) -> bool:
        """Click the first button whose text is ``text``; False if there is none."""
        js = (
            "(() => { const b = [...document.querySelectorAll('button')]"
            f".find(e => e.textContent.trim() === {json.dumps(text)});"
            " if (!b) return false; b.click(); return true; })()"
        )
        return bool(self.evaluate(js))

    def dismiss_notifications(self) -> None:
        """Close the page's pop-up notifications (viser warns about software WebGL)."""
        self.evaluate(
            "document.querySelectorAll('.mantine-Notification-closeButton, "
            "[class*=Notification] button').forEach(b => b.click())"
        )


def png_pixels(png: bytes) -> np.ndarray:
    """PNG bytes -> [H, W, 3] uint8."""
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("RGB"))


def drawn_fraction(pixels: np.ndarray, region: tuple[slice, slice] | None = None) -> float:
    """Share of the pixels in ``region`` that differ from the page's background colour (the
    most common one) by more than 24 grey levels in some channel: how much is drawn."""
    img = pixels if region is None else pixels[region]
    flat = img.reshape(-1, 3)
    values, counts = np.unique(flat[:: max(1, len(flat) // 20000)], axis=0, return_counts=True)
    background = values[counts.argmax()].astype(np.int16)
    return float((np.abs(flat.astype(np.int16) - background).max(1) > 24).mean())


def wait_until_drawn(
    browser: Chromium,
    region: tuple[slice, slice] | None = None,
    min_fraction: float = 0.05,
    timeout: float = 30.0,
    interval: float = 0.3,
    tol: float = 0.5,
    poll_scale: float = 0.25,
    final: bool = True,
) -> bytes | None:
    """Wait until at least ``min_fraction`` of ``region`` (page pixels) is drawn and two
    screenshots in a row differ by less than ``tol`` grey levels on average (viser fades
    the splats in and sorts them over several frames); returns a full-size PNG taken then
    (None if not ``final``). The polling screenshots are ``poll_scale`` times smaller.
    BrowserError on timeout."""

    def scaled(sl: slice) -> slice:
        return slice(int(sl.start * poll_scale), int(sl.stop * poll_scale))

    small = None if region is None else (scaled(region[0]), scaled(region[1]))
    deadline = time.monotonic() + timeout
    last = None
    while True:
        now = png_pixels(browser.screenshot(poll_scale))
        drawn = drawn_fraction(now, small)
        if drawn >= min_fraction and last is not None and last.shape == now.shape:
            if np.abs(now.astype(np.int16) - last.astype(np.int16)).mean() < tol:
                return browser.screenshot() if final else None
        if time.monotonic() > deadline:
            raise BrowserError(
                f"the page was not drawn and still within {timeout:.0f} s "
                f"({100 * drawn:.1f} % of the scene area drawn)"
            )
        last = now
        time.sleep(interval)
