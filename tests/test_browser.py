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
from types import SimpleNamespace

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


def wait_for(condition, what, timeout: float = TIMEOUT, every: float = 0.2):
    """Poll ``condition()`` until it returns neither None nor False; fail naming ``what`` (a
    string, or a function that says what was seen by then)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value is not None and value is not False:
            return value
        time.sleep(every)
    pytest.fail(
        f"timed out after {timeout:.0f} s waiting for {what if isinstance(what, str) else what()}"
    )


class Page:
    """One chromium tab over the DevTools protocol (a websocket of JSON messages)."""

    def __init__(self, binary: str):
        import websocket

        self.port = free_port()
        # chromium's child processes can still write to the profile while it is removed
        self.profile = tempfile.TemporaryDirectory(
            prefix="glossplan-chromium-", ignore_cleanup_errors=True
        )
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
                # chromium 111+ refuses DevTools websockets from other origins without it
                "--remote-allow-origins=*",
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
        """Centre (x, y) of the first ``selector`` element whose control row reads ``text``,
        scrolled into view; None if there is none."""
        js = f"""(() => {{
            for (const el of document.querySelectorAll({json.dumps(selector)})) {{
                let row = el;
                for (let i = 0; i < 6 && !row.textContent.trim(); i++) row = row.parentElement;
                if (row.textContent.trim() !== {json.dumps(text)}) continue;
                el.scrollIntoView({{block: "center"}});
                const r = el.getBoundingClientRect();
                if (r.width > 0) return [r.x + r.width / 2, r.y + r.height / 2];
            }}
            return null;
        }})()"""
        return self.evaluate(js)

    def upload(self, path: str) -> None:
        """Choose ``path`` in the page's (hidden) file input, as the file dialog would. The
        server may have drawn a tab's model before the browser has rendered its controls,
        so wait for the input (the 'Load plan' button) to appear first."""

        def file_input():
            node = self.call(
                "Runtime.evaluate", expression="document.querySelector('input[type=file]')"
            )["result"]
            return node if "objectId" in node else None

        node = wait_for(file_input, "the page's file input (the 'Load plan' button)")
        self.call("DOM.setFileInputFiles", files=[path], objectId=node["objectId"])

    def text_contains(self, text: str) -> bool:
        return bool(self.evaluate(f"document.body.innerText.includes({json.dumps(text)})"))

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


def grey_mask(rgb: np.ndarray) -> np.ndarray:
    """Canvas pixels (left of the panel) in the fibrotic elements' shaded grey: neither the
    white background, the beige palate nor the pink tongue."""
    r, g, b = (rgb[:, : int(0.7 * WIDTH), k].astype(int) for k in range(3))
    return (np.abs(r - g) < 14) & (np.abs(g - b) < 14) & (np.abs(r - b) < 14) & (r > 50) & (r < 200)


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
def ui(tmp_path_factory):
    from app.session import SessionManager
    from app.store import Store
    from app.ui.app import start_ui

    store = Store(tmp_path_factory.mktemp("data"))
    manager = SessionManager(store)
    server = start_ui(manager, "127.0.0.1", free_port())
    yield server
    server.stop()
    manager.close()
    store.close()


@pytest.fixture
def page(chromium, ui):
    p = Page(chromium)
    p.call("Page.navigate", url=f"http://127.0.0.1:{ui.get_port()}/")
    yield p
    p.close()


def project(camera, points_mm: np.ndarray) -> np.ndarray:
    """(n, 2) viewport pixels of scene points (n, 3) mm for a viser camera (OpenCV frame: x
    right, y down, z forward; ``fov`` vertical)."""
    import viser.transforms as vtf

    rotation = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    local = (np.asarray(points_mm) - np.asarray(camera.position)) @ rotation
    focal = 0.5 * HEIGHT / np.tan(0.5 * camera.fov)
    return np.stack(
        [
            0.5 * WIDTH + focal * local[:, 0] / local[:, 2],
            0.5 * HEIGHT + focal * local[:, 1] / local[:, 2],
        ],
        axis=1,
    )


def changed_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of canvas pixels (left of the panel) whose colour changed visibly."""
    w = int(0.7 * WIDTH)
    return float((np.abs(a[:, :w].astype(int) - b[:, :w].astype(int)).sum(axis=2) > 30).mean())


def screenshot_when(page: Page, condition, what) -> np.ndarray:
    def probe():
        rgb = page.screenshot()[0]
        return rgb if condition(rgb) else None

    return wait_for(probe, what)


def close_notifications(page: Page) -> None:
    """Close the notifications (top left, over the canvas) and wait until they are gone from the
    page, so that a screenshot taken next shows none of them, not even fading out."""

    def gone() -> bool:
        return not page.evaluate(
            "document.querySelectorAll('.mantine-Notification-closeButton')"
            ".forEach(b => b.click());"
            "document.querySelectorAll('.mantine-Notification-root').length"
        )

    wait_for(gone, "the notifications to close")
    time.sleep(0.3)  # a frame or two for the canvas beneath to be shown again


def stream_two_frames(view) -> dict:
    """Emit, as the session does while suturing, a running job and two frames (the first with
    the faces) of the resected surface whose force points (the border vertices Pv) move
    halfway to their targets on the closure plane; returns the last frame and the job."""
    from app.steps.suture import frame_event

    resection = view.session.value("resection")
    vm = resection.voxel_mesh
    points = np.asarray(resection.border)
    closure = resection.closure
    side = (points - closure.start) @ closure.plane_normal
    targets = points - side[:, None] * closure.plane_normal
    job = {
        "job_id": "streamtest0000ab",
        "kind": "step",
        "step": "suture",
        "status": "running",
        "progress": 0.5,
        "message": "pulling",
        "error": None,
        "created": 0.0,
        "updated": 0.0,
    }
    view._on_event({"type": "job", "job": job})
    frame = None
    for step, t in enumerate((0.0, 0.5)):
        moved = np.array(vm.surface_vertices, dtype=float)
        pulled = points + t * (targets - points)
        r = targets - pulled  # the suture's force law: 0.3 N far away, decaying within 1 mm
        d = np.linalg.norm(r, axis=1, keepdims=True)
        forces = 0.3 * -np.expm1(-d / 1e-3) * r / np.where(d > 0, d, 1.0)
        moved[np.argmin(np.linalg.norm(moved[:, None] - points[None], axis=2), axis=0)] = pulled
        frame = frame_event(
            SimpleNamespace(
                stage="pull",
                step=step,
                time=0.01 * step,
                progress=0.5,
                surface_vertices=moved,
                force_points=pulled,
                force_vectors=forces,
                targets=targets,
                knots=np.zeros((0, 2, 3)),
                max_target_distance=float(np.abs(side).max() * (1 - t)),
            ),
            vm.surface_faces if step == 0 else None,
        )
        view._on_event({"type": "frame", "job_id": job["job_id"], "frame": frame})
    return {**frame, "job": job}


def test_planner_in_a_real_browser(ui, page, chromium, tmp_path):
    from PIL import Image

    from app.evaluate import with_element_volume
    from sim.resection import lateral_border_chain
    from sim.tongue import preop_surface

    view = wait_for(lambda: next(iter(ui.tabs.values()), None), "the tab's session view")
    wait_for(lambda: "preop" in view.drawn or None, "the pre-op model to be drawn")
    rgb = screenshot_when(page, lambda s: tongue_mask(s).mean() > 0.03, "the tongue on screen")
    canvas = rgb[:, : int(0.7 * WIDTH)]
    assert tongue_mask(canvas).mean() > 0.05, "the tongue covers too little of the canvas"
    assert canvas.reshape(-1, 3).std(axis=0).min() > 10, "the canvas is blank"
    close_notifications(page)

    # delineate: click a 20 x 10 mm ellipse on the left lateral border, point by point
    chain = lateral_border_chain(preop_surface(), side="left")
    before = page.screenshot()[0]
    for k, (u, v) in enumerate(project(view.client.camera, chain * 1e3)):
        page.click(u, v)
        # as a person would, wait to see the point: viser's client sends at most one click
        # per node every 50 ms and drops the earlier of two clicks that come closer
        wait_for(lambda k=k: len(view.points) > k or None, f"click {k + 1} on the server")
    assert len(view.points) == len(chain)
    # each click lands on the surface, within a pixel's worth of the aimed-at point
    np.testing.assert_allclose(np.asarray(view.points), chain, atol=0.5e-3)
    wait_for(lambda: view.volume is not None or None, "the selection and volume preview")
    after = screenshot_when(
        page, lambda s: changed_fraction(before, s) > 0.002, "the selection and volume on screen"
    )

    # drag the apex 3 mm and the first halfway vertex 2 mm deeper (the handles' callbacks
    # on the server; dragging a gizmo with synthetic mouse events is not reliable)
    vol = view.volume
    view.painter.post(
        "test-drag-apex", lambda: view._apply_drag("apex", vol.apex - 3e-3 * vol.normal, "end")
    )
    assert view.painter.idle(TIMEOUT)
    np.testing.assert_allclose(view.volume.params.apex_depth, vol.params.apex_depth + 3e-3)
    np.testing.assert_allclose(view.panel.apex_depth_mm.value, vol.params.apex_depth / 1e-3 + 3)
    down = view.volume.halfway[0] - 2e-3 * vol.normal
    view.painter.post("test-drag-halfway", lambda: view._apply_drag("halfway", down, "end"))
    assert view.painter.idle(TIMEOUT)
    assert view.volume is not None, view.draft_error
    np.testing.assert_allclose(view.volume.halfway[0], down, atol=1e-12)
    # the volume shows through the translucent tongue at its apex, 13 mm deep: translucent
    # itself, it was hidden by the tongue's surface drawn before it (only the pink showed)
    u, v = project(view.client.camera, view.volume.apex[None] * 1e3)[0].round().astype(int)

    def bluish(s):
        patch = s[v - 2 : v + 3, u - 2 : u + 3].reshape(-1, 3).astype(int)
        return float(np.median(patch[:, 2] - patch[:, 0])) > 15

    screenshot_when(page, bluish, "the resection volume's apex seen through the tongue")

    # resect through the page's button: the draft is recorded by the session, the job runs
    page.click(*wait_for(lambda: page.centre_of("1. Resect", "button"), "the Resect button"))
    wait_for(lambda: "resection" in view.drawn or None, "the resection", timeout=60.0)
    state = view.session.state()
    assert [st["step"] for st in state["steps"]] == [
        "preop",
        "delineation",
        "resection_volume",
        "resection",
    ]
    np.testing.assert_allclose(state["steps"][1]["inputs"]["points_mm"], chain * 1e3, atol=0.5)
    np.testing.assert_array_equal(view.session.value("delineation").faces, view.selection.faces)
    recorded = state["steps"][2]["inputs"]
    np.testing.assert_allclose(recorded["apex_depth_mm"], vol.params.apex_depth / 1e-3 + 3)
    np.testing.assert_allclose(recorded["halfway_offsets_mm"][0], -2.0 * vol.normal, atol=1e-9)
    resected = screenshot_when(
        page, lambda s: changed_fraction(after, s) > 0.01, "the resected tongue beside"
    )
    if path := os.environ.get("GLOSSPLAN_SCREENSHOT"):
        close_notifications(page)
        time.sleep(1.0)
        with open(path, "wb") as fh:
            fh.write(page.screenshot()[1])

    # suturing streams frames: fed here as the session emits them (the surface of the
    # resected tongue with its border vertices pulled towards the closure plane)
    streamed = stream_two_frames(view)
    frames = screenshot_when(
        page, lambda s: changed_fraction(resected, s) > 0.001, "the streamed suturing frame"
    )
    handle = view.scene.get_handle_by_name("/postop/suture/tongue")
    np.testing.assert_allclose(handle.vertices, streamed["surface_vertices_mm"], atol=1e-3)
    assert len(view.scene.get_handle_by_name("/postop/suture/forces").points) == len(
        streamed["force_points_mm"]
    )
    view._on_event({"type": "job", "job": {**streamed["job"], "status": "cancelled"}})
    screenshot_when(
        page, lambda s: changed_fraction(frames, s) > 0.001, "the frames gone after the cancel"
    )
    assert view.scene.get_handle_by_name("/postop/suture") is None

    # a second tab is a session of its own; it loads the first tab's plan from a file
    other = Page(chromium)
    try:
        other.call("Page.navigate", url=f"http://127.0.0.1:{ui.get_port()}/")
        second = wait_for(
            lambda: next((t for t in ui.tabs.values() if t is not view), None), "a second tab"
        )
        wait_for(lambda: "preop" in second.drawn or None, "the second tab's pre-op model")
        assert second.session_id != view.session_id
        assert second.points == [] and list(second.drawn) == ["preop"]
        assert len(view.session.state()["steps"]) == 4

        bad = tmp_path / "bad.json"
        bad.write_text(
            json.dumps(
                {"format": "glossplan-case", "version": 1, "steps": [{"step": "delineation"}]}
            )
        )
        other.upload(str(bad))
        wait_for(
            lambda: other.text_contains("Cannot load the plan") or None,
            "the notification about the bad case file",
        )
        assert other.text_contains("expected step 'preop', got 'delineation'")
        assert not other.text_contains("Traceback")
        assert list(second.drawn) == ["preop"]

        good = tmp_path / "plan.json"
        good.write_text(json.dumps(view.session.plan()))
        other.upload(str(good))
        wait_for(lambda: "resection" in second.drawn or None, "the loaded plan", timeout=60.0)
        np.testing.assert_allclose(
            second.session.state()["steps"][1]["inputs"]["points_mm"],
            view.session.state()["steps"][1]["inputs"]["points_mm"],
        )
        assert second.session_id != view.session_id

        # on to the post-op model: the same plan at 141 mm^3 with a short suture and the
        # post-op model (7 mm of fibrosis, x 6) loaded; its fibrotic elements show grey
        close_notifications(other)
        seen_before = grey_mask(other.screenshot()[0]).mean()
        case = with_element_volume(view.session.plan(), 141.0)
        case["steps"] += [
            {"step": "suture", "inputs": {"pull_steps": 3, "settle_seconds": 0.3}},
            {"step": "postop", "inputs": {"fibrosis_extent_mm": 7.0, "fibrosis_factor": 6.0}},
        ]
        postop = tmp_path / "postop.json"
        postop.write_text(json.dumps(case))
        other.upload(str(postop))
        # over a plan beyond the pre-op model, the load asks first
        answer = wait_for(lambda: other.centre_of("Load it", "button"), "the dialog's Load it")
        assert other.text_contains("Load postop.json?")
        other.click(*answer)
        wait_for(lambda: "postop" in second.drawn or None, "the post-op model", timeout=180.0)
        assert second.painter.idle(TIMEOUT)
        model = second.session.value("postop")
        grey = second.scene.get_handle_by_name("/postop/model/fibrosis")
        assert len(grey.batched_positions) == model.fibrosis_count > 0
        assert second.scene.get_handle_by_name("/postop/model/tongue").visible
        assert second.panel.element_volume.value == "141"
        close_notifications(other)
        seen = []  # the grey fractions, for the message if they never rise
        shown = screenshot_when(
            other,
            lambda s: seen.append(grey_mask(s).mean()) or seen[-1] > seen_before + 0.0005,
            lambda: (
                f"the grey fibrotic elements on screen (grey fraction {seen_before:.5f} "
                f"before, lately {', '.join(f'{g:.5f}' for g in seen[-3:])})"
            ),
        )
        if path := os.environ.get("GLOSSPLAN_POSTOP_SCREENSHOT"):
            Image.fromarray(shown).save(path)
    finally:
        other.close()
    page.call("Page.bringToFront")  # a background tab may not repaint (one CI run timed out)

    # undo the resection from the page (a heavy step: the planner asks first, in a dialog):
    # the post-op tongue goes, the plan is one step shorter
    page.click(*wait_for(lambda: page.centre_of("Undo last step", "button"), "the Undo button"))
    page.click(*wait_for(lambda: page.centre_of("Undo it", "button"), "the dialog's Undo it"))
    wait_for(lambda: "resection" not in view.drawn or None, "the undo")
    assert [st["step"] for st in view.session.state()["steps"]] == [
        "preop",
        "delineation",
        "resection_volume",
    ]
    screenshot_when(page, lambda s: changed_fraction(resected, s) > 0.01, "the undo on screen")
    # once more: the recorded volume becomes the draft again, with its handles and sliders
    page.click(*wait_for(lambda: page.centre_of("Undo last step", "button"), "the Undo button"))
    wait_for(lambda: "resection_volume" not in view.drawn or None, "the second undo")
    wait_for(lambda: view.volume is not None or None, "the volume draft")
    assert view.painter.idle(TIMEOUT)  # the handles are placed after the volume is computed
    assert not view.panel.apex_depth_mm.disabled
    np.testing.assert_allclose(view.panel.apex_depth_mm.value, vol.params.apex_depth / 1e-3 + 3)
    assert view.scene.get_handle_by_name("/plan/handles/apex") is not None

    # muscle directions: one cylinder per element muscle, coloured per group, toggled per group
    before = page.screenshot()[0]
    page.click(
        *wait_for(
            lambda: page.centre_of("Muscle directions", "input[type=checkbox]"),
            "the muscle checkbox",
        )
    )
    wait_for(lambda: view.muscles or None, "the muscle glyphs")
    screenshot_when(page, lambda s: changed_fraction(before, s) > 0.02, "the muscles on screen")
    from sim.muscles.elements import element_muscles
    from sim.muscles.model import builtin_field

    voxel = view.session.value("preop").voxel
    entries = element_muscles(voxel, builtin_field())
    assert sum(len(h.batched_positions) for h in view.muscles.values()) == len(entries)
    view.panel.muscle_groups["TRANS"].value = False
    wait_for(lambda: not view.muscles["TRANS_L"].visible or None, "TRANS hidden")
    assert not view.muscles["TRANS_R"].visible and view.muscles["GGP_L"].visible
