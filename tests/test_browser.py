"""The planner UI in a real browser: headless Debian chromium driven over the DevTools protocol.

Needs the ``chromium`` binary (CI installs Debian's package). Set ``GLOSSPLAN_SKIP_BROWSER=1``
to skip; without chromium and without that variable the test fails and says what to install.
Set ``GLOSSPLAN_SCREENSHOT=path.png`` to keep the screenshot of the loaded planner.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request

import numpy as np
import pytest

if os.environ.get("GLOSSPLAN_SKIP_BROWSER") == "1":
    pytest.skip("GLOSSPLAN_SKIP_BROWSER=1", allow_module_level=True)

WIDTH, HEIGHT = 1280, 800
TIMEOUT = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(condition, what: str, timeout: float = TIMEOUT, every: float = 0.2):
    """Poll ``condition()`` until it returns neither None nor False; fail naming ``what``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value is not None and value is not False:
            return value
        time.sleep(every)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


class Page:
    """One chromium tab over the DevTools protocol (a websocket of JSON messages)."""

    def __init__(self, binary: str):
        import websocket

        self.port = free_port()
        self.profile = tempfile.TemporaryDirectory(prefix="glossplan-chromium-")
        self.proc = subprocess.Popen(
            [
                binary,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                f"--user-data-dir={self.profile.name}",
                f"--remote-debugging-port={self.port}",
                f"--window-size={WIDTH},{HEIGHT}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        pages = wait_for(self._pages, "chromium's DevTools endpoint")
        self.ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=TIMEOUT)
        self._id = 0
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=WIDTH,
            height=HEIGHT,
            deviceScaleFactor=1,
            mobile=False,
        )

    def _pages(self):
        if self.proc.poll() is not None:
            pytest.fail(f"chromium exited with status {self.proc.returncode}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json", timeout=1) as r:
                tabs = json.load(r)
        except OSError:
            return None
        return [t for t in tabs if t.get("type") == "page"] or None

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == self._id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result["result"].get("value")

    def screenshot(self) -> tuple[np.ndarray, bytes]:
        """(H, W, 3) uint8 RGB and the PNG bytes of the viewport."""
        from PIL import Image

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")), png

    def click(self, x: float, y: float) -> None:
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call(
                "Input.dispatchMouseEvent",
                type=kind,
                x=float(x),
                y=float(y),
                button="none" if kind == "mouseMoved" else "left",
                buttons=0 if kind == "mouseReleased" or kind == "mouseMoved" else 1,
                clickCount=0 if kind == "mouseMoved" else 1,
            )

    def centre_of(self, text: str, selector: str):
        """Centre (x, y) of the first visible ``selector`` element whose control row reads
        ``text``, or None."""
        js = f"""(() => {{
            for (const el of document.querySelectorAll({json.dumps(selector)})) {{
                let row = el;
                for (let i = 0; i < 6 && !row.textContent.trim(); i++) row = row.parentElement;
                const r = el.getBoundingClientRect();
                if (row.textContent.trim() === {json.dumps(text)} && r.width > 0)
                    return [r.x + r.width / 2, r.y + r.height / 2];
            }}
            return null;
        }})()"""
        return self.evaluate(js)

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self.profile.cleanup()


def tongue_mask(rgb: np.ndarray) -> np.ndarray:
    """Pixels in the tongue's pink-red (shaded), as opposed to the white background, the beige
    palate and the grey panel."""
    r, g, b = (rgb[..., k].astype(int) for k in range(3))
    return (r > 60) & (r - g > 35) & (r - b > 35)


@pytest.fixture(scope="module")
def chromium() -> str:
    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    if binary is None:
        pytest.fail(
            "the real-browser UI test needs Debian's chromium: `apt-get install -y chromium` "
            "(or set GLOSSPLAN_SKIP_BROWSER=1 to skip it)"
        )
    return binary


@pytest.fixture(scope="module")
def ui():
    from app.ui.app import start_ui

    server = start_ui(None, "127.0.0.1", free_port())
    yield server
    server.stop()


@pytest.fixture
def page(chromium, ui):
    p = Page(chromium)
    p.call("Page.navigate", url=f"http://127.0.0.1:{ui.get_port()}/")
    yield p
    p.close()


def test_planner_renders_the_tongue_and_reacts(ui, page):
    view = wait_for(lambda: next(iter(ui.tabs.values()), None), "the tab's session view")
    rgb = wait_for(
        lambda: (lambda s: s if tongue_mask(s).mean() > 0.03 else None)(page.screenshot()[0]),
        "the tongue to be rendered",
    )
    canvas = rgb[:, : int(0.7 * WIDTH)]
    assert tongue_mask(canvas).mean() > 0.05, "the tongue covers too little of the canvas"
    assert canvas.reshape(-1, 3).std(axis=0).min() > 10, "the canvas is blank"
    if path := os.environ.get("GLOSSPLAN_SCREENSHOT"):
        with open(path, "wb") as fh:
            fh.write(page.screenshot()[1])

    # hide the tongue surface through its checkbox: the server sees it, the canvas changes
    box = wait_for(
        lambda: page.centre_of("Tongue surface", "input[type=checkbox]"),
        "the 'Tongue surface' checkbox",
    )
    page.click(*box)
    wait_for(lambda: not view.panel.show_tongue.value, "the checkbox to reach the server")
    hidden = wait_for(
        lambda: (lambda s: s if tongue_mask(s).mean() < 0.01 else None)(page.screenshot()[0]),
        "the tongue to disappear from the canvas",
    )
    assert tongue_mask(hidden[:, : int(0.7 * WIDTH)]).mean() < 0.01
