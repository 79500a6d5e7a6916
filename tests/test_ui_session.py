"""The planner UI's session code on real data (the patient case at 141 mm^3), without a browser:
a headless viser client (a websocket speaking viser's protocol) connects, so the tab is a real
:class:`app.ui.app.TabView` on a real viser client, and the test presses the panel's buttons
and sets its controls by the messages a browser sends. It asserts what is drawn: the streamed
suture (forces as arrows pointing at their targets, the targets as dots), the post-op surface
and its grey fibrotic elements (one per flagged element), pre-op and post-op side by side or
toggled, the maneuvers' progress, chart and table, the downloads, and readable notifications
for refused actions and failed jobs."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import threading
import time
import zipfile
from pathlib import Path

import msgspec
import numpy as np
import pytest
import viser
from test_ui_outcome import table_rows
from viser import _messages

from app.evaluate import load_case, with_element_volume
from app.session import SessionManager
from app.store import StepRecord, Store
from app.ui import scene as draw
from app.ui.app import FORCE_ARROW_MM, plan_code, readable_error, start_ui, suture_status
from app.ui.panel import suture_force_slider, volume_summary
from sim.suture.stream import SutureParams

CASE = with_element_volume(
    load_case(Path(__file__).resolve().parents[1] / "cases" / "patient_t1_right.json"), 141.0
)
UP_TO_RESECTION = {**CASE, "steps": CASE["steps"][:4]}
MANEUVERS = {
    "maneuvers": [{"name": "left", "tip_displacement_mm": [0.0, -8.0, 0.0]}],
    "fibrosis_variants": [{"extent_mm": 7.0, "factor": 6.0}],
}
TIMEOUT = 240.0


def wait_for(condition, what: str, timeout: float = TIMEOUT):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


class HeadlessClient:
    """A viser client without a browser: it opens viser's websocket, reports a camera (viser
    counts a client as connected from then on) and sends GUI updates as the browser's panel
    does; what the server sends is read and dropped."""

    def __init__(self, port: int):
        import websocket

        self.ws = websocket.create_connection(
            f"ws://127.0.0.1:{port}/", subprotocols=[f"viser-v{viser.__version__}"], timeout=30
        )
        threading.Thread(target=self._drain, daemon=True).start()
        self.send(
            _messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(0.0, -200.0, 100.0),
                fov=0.9,
                near=0.01,
                far=1000.0,
                image_height=800,
                image_width=1280,
                look_at=(80.0, 0.0, 80.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    def send(self, message) -> None:
        self.ws.send_binary(msgspec.msgpack.encode(message.as_serializable_dict()))

    def click(self, button) -> None:
        assert not button.disabled, f"'{button.label}' is disabled: {button.hint}"
        self.send(_messages.GuiUpdateMessage(button._impl.uuid, {"value": True}))

    def set(self, control, value) -> None:
        self.send(_messages.GuiUpdateMessage(control._impl.uuid, {"value": value}))

    def _drain(self) -> None:
        try:
            while True:
                self.ws.recv()
        except Exception:  # noqa: BLE001 -- the connection closed
            return

    def close(self) -> None:
        self.ws.close()


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    """The planner UI on a fresh data folder: (manager, server)."""
    store = Store(tmp_path_factory.mktemp("data"))
    manager = SessionManager(store)
    server = start_ui(manager, "127.0.0.1", 0)
    try:
        yield manager, server
    finally:
        server.stop()
        manager.close()
        store.close()


@pytest.fixture(scope="module")
def tab(ui):
    """A tab whose session holds the patient case up to the resection (141 mm^3); every
    notification, file download and session event of the tab is recorded."""
    _, server = ui
    client = HeadlessClient(server.get_port())
    try:
        view = wait_for(lambda: next(iter(server.tabs.values()), None), "the tab", 30)
        notes, files, events = [], {}, []
        add_notification = view.client.add_notification

        def notification(title, body, **kwargs):
            notes.append((title, body))
            return add_notification(title, body, **kwargs)

        view.client.add_notification = notification
        view.client.send_file_download = lambda name, data, **kw: files.__setitem__(name, data)
        view.session.subscribe(events.append)
        wait_for(lambda: "preop" in view.drawn, "the pre-op model")
        case = json.dumps(UP_TO_RESECTION).encode()
        view.act("load the plan", lambda: view._ask_load("case.json", case))
        wait_for(lambda: "resection" in view.drawn, "the loaded plan")
        assert view.painter.idle(30)
        yield view, client, notes, files, events
    finally:
        client.close()


@contextlib.contextmanager
def new_tab(server):
    """A new tab of the planner (a headless client) with its pre-op model drawn: (view,
    client, notes), its notifications recorded in notes as (title, body)."""
    before = set(server.tabs.values())
    client = HeadlessClient(server.get_port())
    try:
        view = wait_for(lambda: next(iter(set(server.tabs.values()) - before), None), "a tab")
        notes = []
        view.client.add_notification = lambda title, body, **kw: notes.append((title, body))
        wait_for(lambda: "preop" in view.drawn, "the pre-op model")
        idle(view)
        yield view, client, notes
    finally:
        client.close()


def idle(view) -> None:
    assert view.painter.idle(30)


def test_loaded_plan_shows_its_element_size(tab):
    view, _, _, _, _ = tab
    assert view.panel.element_volume.value == "141"
    # and is seen from its side: the case's delineation is on the right (mean y 16 mm); the
    # default front-left view showed it through the tongue
    assert view.panel.look_from.value == "front-right"
    assert view.session.value("preop").voxel.element_volume == pytest.approx(141e-9)


def test_redrawing_steps_whose_values_must_be_recomputed_says_so(tab, monkeypatch):
    """A plan reopened after a restart recomputes its steps before they show (minutes at
    16 mm^3); the panel said "Pre-operative model · done" over an empty scene meanwhile."""
    view = tab[0]
    idle(view)
    seen = []
    session = view.session
    real = session.values
    monkeypatch.setattr(type(session), "cached_step_count", property(lambda s: 0))
    monkeypatch.setattr(
        session,
        "values",
        lambda *a, **k: (seen.append(view.panel.progress_label.content), real(*a, **k))[1],
    )
    last = list(view.drawn)[-1]
    view.act("redraw", lambda: (view.drawn.pop(last), view.sync_plan()))
    idle(view)
    assert last in view.drawn
    assert seen and seen[0].startswith("**restoring the plan** · recomputing")
    n = len(session.state()["steps"])
    assert f"recomputing {n} step(s)" in seen[0]
    assert not view.panel.progress_label.content.startswith("**restoring")  # done: the plan


def test_suture_streams_forces_towards_targets(tab):
    """While the suture runs, each frame's point forces are arrows from where they act along
    the force, pointing at their targets (drawn as dots); the force law makes an arrow's
    length proportional to 1 - exp(-d / l) at distance d from its target."""
    view, client, notes, _, events = tab
    p = view.panel
    lo, hi, _, default = suture_force_slider()
    assert (p.suture_force_n.min, p.suture_force_n.max, p.suture_force_n.value) == (lo, hi, default)
    assert default == SutureParams().force_magnitude and not p.suture_force_n.disabled
    force_n = 0.4  # not the default: the surgeon's choice reaches the simulation
    client.set(p.suture_force_n, force_n)
    wait_for(lambda: p.suture_force_n.value == force_n, "the force on the server", 10)
    client.click(p.suture)
    forces = wait_for(
        lambda: view.scene.get_handle_by_name("/postop/suture/forces"), "the first force arrows"
    )
    arrows = np.asarray(forces.points, dtype=float)  # (P, 2, 3) mm: the arrows of one frame
    targets = np.asarray(view.scene.get_handle_by_name("/postop/suture/targets").points, float)
    resection = view.session.value("resection")
    assert arrows.shape == (2 * len(resection.border), 2, 3)
    assert targets.shape == (len(arrows), 3)
    to_target = targets - arrows[:, 0]
    vector = arrows[:, 1] - arrows[:, 0]
    d = np.linalg.norm(to_target, axis=1)
    length = np.linalg.norm(vector, axis=1)
    far = d > 0.05  # mm: a direction is defined
    cosine = np.sum(vector[far] * to_target[far], axis=1) / (length[far] * d[far])
    np.testing.assert_allclose(cosine, 1.0, atol=1e-3)
    assert length.max() <= FORCE_ARROW_MM * (1 + 1e-3)
    decay_mm = 1.0  # the suture step's default decay length
    law = -np.expm1(-d / decay_mm)
    np.testing.assert_allclose(length[far] / law[far], (length / law)[far].mean(), rtol=1e-2)

    wait_for(lambda: "suture" in view.drawn, "the sutured tongue")
    idle(view)
    assert view.scene.get_handle_by_name("/postop/suture") is None  # the stream is gone
    sutured = view.scene.get_handle_by_name("/postop/sutured/tongue")
    result = view.session.value("suture")
    np.testing.assert_allclose(sutured.vertices, draw.to_mm(result.vertices), atol=1e-3)
    frames = [e["frame"] for e in events if e["type"] == "frame"]
    pulls = [f for f in frames if f["stage"] == "pull"]
    for f in pulls:
        n = len(f["force_points_mm"])
        assert np.shape(f["forces_n"]) == np.shape(f["targets_mm"]) == (n, 3)
    assert all(len(f["forces_n"]) == 0 and len(f["knots_mm"]) > 0 for f in frames[len(pulls) :])
    # the recorded force is the slider's, and the streamed forces have that magnitude far
    # from their targets: |f| = F (1 - exp(-d / l))
    assert view.session.state()["steps"][-1]["inputs"]["force_n"] == force_n
    for f in pulls[:: max(1, len(pulls) // 5)]:
        d = np.linalg.norm(np.subtract(f["targets_mm"], f["force_points_mm"]), axis=1)
        np.testing.assert_allclose(
            np.linalg.norm(f["forces_n"], axis=1),
            force_n * -np.expm1(-d / decay_mm),
            rtol=1e-3,
            atol=force_n / decay_mm * 2e-3,  # positions rounded to 1 um
        )
    assert p.suture_force_n.disabled and "undo" in p.suture_force_n.hint
    assert not notes, notes


def test_recorded_suture_force_shows_on_the_slider(tab):
    """Drawing a recorded suture (as a loaded plan's is drawn) sets the pull-force slider to
    its force, widening the range for a force below the slider's lowest."""
    view, _, notes, _, _ = tab
    p = view.panel
    result = view.session.value("suture")
    inputs = view.session.state()["steps"][-1]["inputs"]
    lo = p.suture_force_n.min
    view.painter.post("t", lambda: view.draw_suture(result, {**inputs, "force_n": lo / 2}))
    idle(view)
    assert p.suture_force_n.value == lo / 2 and p.suture_force_n.min == lo / 2
    view.painter.post("t", lambda: view.draw_suture(result, inputs))
    idle(view)
    assert p.suture_force_n.value == inputs["force_n"]
    assert not notes, notes


def test_postop_model_with_grey_fibrosis_and_views(tab):
    view, client, notes, _, _ = tab
    p = view.panel
    assert not p.fibrosis_extent_mm.disabled and not p.fibrosis_stiffness.disabled
    client.set(p.fibrosis_extent_mm, 14.0)
    client.set(p.fibrosis_stiffness, "24")
    wait_for(lambda: p.fibrosis_stiffness.value == "24", "the stiffness on the server", 10)
    client.click(p.build_postop)
    wait_for(lambda: "postop" in view.drawn, "the post-op model")
    idle(view)
    inputs = view.session.state()["steps"][-1]["inputs"]
    assert inputs["fibrosis_extent_mm"] == 14.0 and inputs["fibrosis_factor"] == 24.0
    assert p.fibrosis_extent_mm.disabled and p.fibrosis_stiffness.disabled  # recorded

    model = view.session.value("postop")
    vm = model.voxel
    tongue = view.scene.get_handle_by_name("/postop/model/tongue")
    np.testing.assert_allclose(tongue.vertices, draw.to_mm(vm.surface_vertices), atol=1e-3)
    np.testing.assert_array_equal(tongue.faces, vm.surface_faces)
    grey = view.scene.get_handle_by_name("/postop/model/fibrosis")
    flagged = np.asarray(model.fibrosis, dtype=bool)
    assert 0 < flagged.sum() < vm.mesh.element_count
    assert len(grey.batched_positions) == flagged.sum()
    np.testing.assert_allclose(
        grey.batched_positions, draw.to_mm(vm.mesh.centroids()[flagged]), atol=1e-3
    )
    colours = np.asarray(grey.batched_colors).reshape(-1, 3)
    np.testing.assert_array_equal(colours, np.broadcast_to(draw.FIBROSIS, colours.shape))
    cube = np.ptp(np.asarray(grey.vertices), axis=0)  # mm: one element's edge
    np.testing.assert_allclose(cube, vm.spacing * 1e3, rtol=1e-6)
    # the grey elements lie within the extent of the sutured wound
    assert np.all(np.asarray(model.scar_distance)[flagged] <= 14e-3)
    assert "fibrotic" in p.outcome_info.content

    # the latest stage shows; pre-op and post-op side by side (set when the resection came)
    visible = {
        name: view.scene.get_handle_by_name(name).visible
        for name in ("/postop/resected", "/postop/sutured", "/postop/model")
    }
    assert visible == {"/postop/resected": False, "/postop/sutured": False, "/postop/model": True}
    pre, post = view.scene.get_handle_by_name("/preop"), view.scene.get_handle_by_name("/postop")
    assert p.view_mode.value == "side by side"
    assert pre.visible and post.visible
    # the offset keeps the two tongues apart, to the right in each view
    bounds = draw.to_mm(vm.surface_vertices)
    preop_bounds = draw.to_mm(view.session.value("preop").surface.vertices)
    for side in ("front-right", "front", "above", "front-left"):
        client.set(p.look_from, side)
        right = np.cross(-draw.VIEWS[side], [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)

        def across(right=right):  # the copy stands across this view
            return np.allclose(np.cross(post.position, right), 0.0, atol=1e-9)

        wait_for(across, f"the copy placed for the view from the {side}", 10)
        idle(view)
        beside = np.asarray(post.position)
        assert ((bounds + beside) @ right).min() > (preop_bounds @ right).max(), side
    client.set(p.view_mode, "post-op")
    wait_for(lambda: not pre.visible, "pre-op hidden", 10)
    idle(view)
    assert post.visible
    np.testing.assert_allclose(post.position, 0.0)
    client.set(p.view_mode, "pre-op")
    wait_for(lambda: not post.visible, "post-op hidden", 10)
    idle(view)
    assert pre.visible
    client.set(p.view_mode, "side by side")
    wait_for(lambda: post.visible and pre.visible, "both shown", 10)
    assert not notes, notes


def test_maneuvers_progress_chart_and_table(tab):
    view, client, notes, _, events = tab
    p = view.panel
    view.maneuver_inputs = MANEUVERS
    n_events = len(events)
    client.click(p.run_maneuvers)
    wait_for(lambda: p.progress.visible, "the progress bar", 30)
    view.maneuver_inputs = {}  # (the run took its inputs; drawing them remembers them)
    wait_for(lambda: "maneuvers" in view.drawn, "the maneuvers' results")
    # "Run maneuvers" after an undo runs the drawn maneuvers again, not the paper's defaults
    # (a loaded plan's own maneuvers were replaced by them, unasked)
    assert view.maneuver_inputs["maneuvers"] == MANEUVERS["maneuvers"]
    assert view.maneuver_inputs["fibrosis_variants"] == MANEUVERS["fibrosis_variants"]
    idle(view)
    assert not p.progress.visible
    jobs = [
        e["job"]
        for e in events[n_events:]
        if e["type"] == "job" and e["job"]["step"] == "maneuvers"
    ]
    running = [j["progress"] for j in jobs if j["status"] == "running"]
    assert len(running) >= 3 and running == sorted(running)
    assert jobs[-1]["status"] == "done"

    distances = view.session.state()["steps"][-1]["summary"]["travelled_distance_mm"]
    # the variants given, then the post-op model's own fibrosis (14 mm x 24 here)
    shown_variants = ["preop", "postop", "7mm_x6", "14mm_x24"]
    assert list(distances) == ["left"] and list(distances["left"]) == shown_variants
    assert p.chart.visible
    image = np.asarray(p.chart.image)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 400
    assert image.reshape(-1, 3).std(axis=0).min() > 10  # bars, not a blank image
    tables = [table_rows(t) for t in p.table.content.split("<table")[1:]]
    assert len(tables) == 2  # the travelled distance, then the deviation off the direction
    assert "Coarse mesh (141 mm³ elements)" in p.table.content  # not for millimetres
    assert all(t[0] == ["variant", "left"] for t in tables)
    assert [r[0] for r in tables[0][1:]] == shown_variants
    shown, off = ([float(r[1]) for r in t[1:]] for t in tables)
    np.testing.assert_allclose(shown, list(distances["left"].values()), atol=0.051)
    displacement = view.session.state()["steps"][-1]["summary"]["straight_line_mm"]["left"]
    # the deviation is the displacement's part off the direction (Pythagoras, to the rounding)
    np.testing.assert_allclose(np.hypot(shown, off), list(displacement.values()), atol=0.1)
    assert p.run_maneuvers.disabled  # done: undo to run them again
    assert not notes, notes


def test_run_maneuvers_adds_the_planned_fibrosis_to_the_papers_variants(tab, monkeypatch):
    """The fibrosis the surgeon built the post-op model with (20 mm x 24) never entered the
    outcome: "Run maneuvers" ran the paper's six variants only. It runs it after them now,
    unless it is one of them or has no scar."""
    from app.steps.maneuvers import PAPER_VARIANTS, check

    view = tab[0]
    postop = {"fibrosis_extent_mm": 20.0, "fibrosis_factor": 24.0, "element_volume_mm3": 141.0}
    monkeypatch.setattr(view, "maneuver_inputs", {})
    monkeypatch.setattr(view, "state", lambda: {"steps": [{"step": "postop", "inputs": postop}]})
    inputs = view.planned_maneuver_inputs()
    assert inputs["fibrosis_variants"] == [*PAPER_VARIANTS, {"extent_mm": 20.0, "factor": 24.0}]
    check(view.specs["maneuvers"].normalize(inputs))  # the step takes them (7 variants)
    for extent, factor in ((14, 12), (0.0, 24.0), (20.0, 1.0)):
        postop.update(fibrosis_extent_mm=extent, fibrosis_factor=factor)
        assert view.planned_maneuver_inputs() == {}
    monkeypatch.setattr(view, "maneuver_inputs", MANEUVERS)
    postop.update(fibrosis_extent_mm=20.0, fibrosis_factor=24.0)
    given = MANEUVERS["fibrosis_variants"]  # variants given: as given, the planned one after
    planned = {"extent_mm": 20.0, "factor": 24.0}
    assert view.planned_maneuver_inputs() == {**MANEUVERS, "fibrosis_variants": [*given, planned]}
    postop.update(fibrosis_extent_mm=7.0, fibrosis_factor=6.0)  # one of them: as given
    assert view.planned_maneuver_inputs() == MANEUVERS


def test_save_and_downloads(tab):
    view, client, notes, files, _ = tab
    p = view.panel
    for button in (p.save_plan, p.download_meshes, p.download_report):
        client.click(button)
    wait_for(lambda: len(files) == 3, "three downloads", 60)
    idle(view)
    plan = json.loads(files["glossplan-plan.json"])
    assert plan == json.loads(json.dumps(view.session.plan()))
    assert [s["step"] for s in plan["steps"]][-3:] == ["suture", "postop", "maneuvers"]
    assert plan["steps"][-3]["inputs"]["force_n"] == 0.4  # the slider's, replayed on load
    meshes = zipfile.ZipFile(io.BytesIO(files["glossplan-meshes.zip"]))
    names = set(meshes.namelist())
    assert {"suture_surface_mm.stl", "postop_surface_mm.stl", "postop_fe_mesh_mm.vtu"} <= names
    assert len(meshes.read("postop_fibrosis_mm.stl")) > 84  # the grey elements' surface
    report = zipfile.ZipFile(io.BytesIO(files["glossplan-results.zip"]))
    names = {"session.json", "session.csv", "results.json", "results.csv", "report.html"}
    assert names <= set(report.namelist())
    # results.csv as glossplan evaluate writes it: a row per maneuver and variant
    rows = list(csv.DictReader(io.StringIO(report.read("results.csv").decode())))
    got = {(r["maneuver"], r["variant"]): float(r["travelled_distance_mm"]) for r in rows}
    results = json.loads(report.read("results.json"))
    summary = view.session.state()["steps"][-1]["summary"]
    assert results["maneuvers"] == summary["travelled_distance_mm"]
    for m, row in results["maneuvers"].items():
        for v, d in row.items():
            np.testing.assert_allclose(got[m, v], d, atol=1e-4)
    assert not notes, notes


def test_refused_and_failed_steps_are_readable_notifications(tab, monkeypatch):
    """A refused action names what to do; a failed post-op job says what failed, in words,
    and leaves the plan and the scene as they were."""
    view, client, notes, _, _ = tab
    steps = [s["step"] for s in view.session.state()["steps"]]
    # the callback of a disabled button still reaches the session: it refuses
    view.act("run the maneuvers", lambda: view.session.run_step("maneuvers", MANEUVERS))
    wait_for(lambda: notes, "the refusal", 30)
    title, body = notes.pop()
    assert title == "Cannot run the maneuvers" and body
    assert "Traceback" not in body

    # undo the maneuvers and the post-op model (each asks first: they took time to compute;
    # kept once, then undone); a post-op build that fails unexpectedly
    client.click(view.panel.undo_step)
    wait_for(lambda: view.dialog is not None, "the undo's question", 30)
    _, _, keep = view.dialog
    client.click(keep)
    idle(view)
    assert [s["step"] for s in view.session.state()["steps"]] == steps  # kept
    for clicks in (2, 1):  # a double click on "Undo it" undid two steps: it undoes one
        asked = view.dialog
        client.click(view.panel.undo_step)
        wait_for(lambda asked=asked: view.dialog is not asked, "the undo's question", 30)
        _, confirm, _ = view.dialog
        for _ in range(clicks):
            client.click(confirm)
        n = len(steps) - 1
        wait_for(lambda n=n: len(view.session.state()["steps"]) == n, "the undo", 30)
        idle(view)
        assert len(view.session.state()["steps"]) == n
        steps = steps[:-1]
    wait_for(lambda: "postop" not in view.drawn, "the post-op model taken back", 30)
    idle(view)
    assert view.scene.get_handle_by_name("/postop/model") is None
    assert view.scene.get_handle_by_name("/postop/sutured").visible
    assert view.panel.chart.visible is False and view.panel.table.content == ""
    # the progress line follows the plan, not the last job ("maneuvers · done")
    assert view.panel.progress_label.content == ("**Suture** · done · next: post-operative model")

    import sim.postop

    def fails(*args, **kwargs):
        raise RuntimeError("the sutured surface could not be\nre-voxelised")

    monkeypatch.setattr(sim.postop, "build_postop", fails)
    client.click(view.panel.build_postop)
    wait_for(lambda: notes, "the failure's notification", 60)
    idle(view)
    title, body = notes.pop()
    assert title == "Post-operative model failed"
    assert body.startswith("the sutured surface could not be re-voxelised")
    assert "Traceback" not in body and "RuntimeError(" not in body
    assert [s["step"] for s in view.session.state()["steps"]] == steps
    assert "postop" not in view.drawn and not view.panel.progress.visible
    assert not view.panel.build_postop.disabled  # it can be tried again
    # the post-op model's words went with it (they stayed up); the suture's are back
    words = view.panel.outcome_info.content
    assert "fibrotic" not in words and "Sutured with" in words and "Resected" in words


def test_loading_over_a_plan_asks_and_opens_the_file_as_a_new_plan(tab):
    """Load plan replaced a finished plan unasked. And a plan whose delineation differs but
    whose later inputs are the same kept the old plan's resection and words drawn (only steps
    whose own inputs changed were redrawn). Files that are no plan are refused in words."""
    view, client, notes, _, _ = tab
    idle(view)
    notes.clear()
    for content, words in ((b"", "not a glossplan plan file"), (b"[1]", 'no "format"')):
        view.act("load the plan", lambda c=content: view._ask_load("x.png", c))
        wait_for(lambda: notes, "the refusal", 30)
        title, body = notes.pop()
        assert title == "Cannot load the plan" and words in body and "char 0" not in body
    # a plan the planner would refuse is refused before the question, not after it
    bad = json.loads(json.dumps(UP_TO_RESECTION))
    bad["steps"][1]["inputs"]["points_mm"] = [[0.0, 0.0]]
    asked = view.dialog
    view.act("load the plan", lambda: view._ask_load("bad.json", json.dumps(bad).encode()))
    wait_for(lambda: notes, "the refusal", 30)
    title, body = notes.pop()
    assert title == "Cannot load the plan" and "points_mm" in body, body
    assert view.dialog is asked  # nothing asked
    steps = view.session.state()["steps"]
    assert [s["step"] for s in steps][-1] == "suture"
    other = json.loads(json.dumps(UP_TO_RESECTION))
    points = other["steps"][1]["inputs"]["points_mm"]
    other["steps"][1]["inputs"]["points_mm"] = points[::-1]  # the same area, other inputs
    content = json.dumps(other).encode()
    for answer in (2, 1):  # keep the plan shown, then load
        asked = view.dialog
        view.act("load the plan", lambda: view._ask_load("other.json", content))
        wait_for(lambda asked=asked: view.dialog is not asked, "the load's question", 30)
        if answer == 2:
            client.click(view.dialog[2])
            idle(view)
            assert view.session.state()["steps"] == steps  # kept
    old = view.scene.get_handle_by_name("/postop/resected/tongue")
    before_id, before_code = view.session_id, view.plan_code
    client.click(view.dialog[1])
    wait_for(lambda: "suture" not in view.drawn, "the loaded plan", 120)
    wait_for(lambda: "resection" in view.drawn, "the loaded plan's resection", 120)
    idle(view)
    # the loaded plan is a new plan with its own code; the plan shown before is unchanged
    # under its code (the load replaced it in its session, and its code opened the loaded one)
    assert view.session_id != before_id and view.plan_code != before_code
    kept = view.manager.get(before_id, before_code.split(".", 1)[1])
    assert kept.state()["steps"] == steps
    title, body = notes.pop()
    assert title == "Loaded other.json as a new plan" and "Come back to a plan" in body, body
    # the code of the plan before stays in the panel (only a notification that closed after
    # 5 s, cut short on screen, had it)
    listed = view.panel.plan_code.content.split("showed before it, the latest first: ")[1]
    assert listed.replace("`", "").replace(" ", "").rstrip(".") == before_code
    # and the progress line is the plan's own (it kept "loading the plan · done")
    assert view.panel.progress_label.content.startswith("**Resection** · done"), (
        view.panel.progress_label.content
    )
    done = view.session.state()["steps"]
    assert done[1]["inputs"]["points_mm"] == points[::-1]
    assert view.drawn["delineation"] == done[1]["inputs"]
    new = view.scene.get_handle_by_name("/postop/resected/tongue")
    assert new is not None and new is not old  # drawn anew from the loaded plan's value
    removed = done[-1]["summary"]["removed_volume_mm3"]
    assert view.panel.outcome_info.content.startswith(f"Resected {removed:.0f} mm³")
    assert "Sutured" not in view.panel.outcome_info.content and not notes


def test_a_busy_session_and_a_failed_load_read_as_words(tab):
    """A second click while a step ran said "the session is busy with job 'URpN-91M4Jk_vhYl'
    (step suture)"; a plan file that failed to load said "Replay failed"."""
    from app.session import Conflict

    view, _, notes, _, _ = tab
    idle(view)
    notes.clear()

    def busy():
        raise Conflict("the session is busy with job 'URpN-91M4Jk_vhYl' (step suture)", "busy")

    view.act("suture", busy)
    wait_for(lambda: notes, "the refusal", 30)
    title, body = notes.pop()
    assert title == "Cannot suture yet" and "still working" in body and "URpN" not in body
    # Load plan while a step runs: refused at once, not after its question was answered
    asked, state = view.dialog, view.state
    view.state = lambda: {**state(), "busy": True}
    try:
        plan = json.dumps(UP_TO_RESECTION).encode()
        view.act("load the plan", lambda: view._ask_load("plan.json", plan))
        wait_for(lambda: notes, "the refusal", 30)
    finally:
        del view.state  # the method again
    title, body = notes.pop()
    assert title == "Cannot load the plan yet" and "still working" in body
    assert view.dialog is asked
    failed = {
        "job_id": "replay00000000ab",
        "kind": "replay",
        "step": None,
        "status": "failed",
        "progress": 0.0,
        "message": "",
        "error": "3 delineation point(s) lie more than 2 mm from the surface.",
        "error_code": "invalid_input",
    }
    view.act("show the job", lambda: view._show_job(failed))
    wait_for(lambda: notes, "the failure", 30)
    title, body = notes.pop()
    assert title == "Cannot load the plan"
    assert body == (
        "3 delineation point(s) lie more than 2 mm from the surface. The plan shown before "
        "was kept."
    )
    assert "loading the plan" in view.panel.progress_label.content
    # while a plan loads, the panel says that what it shows is still the plan before, and the
    # loaded plan's suture frames are not paired with the old plan's resection line
    loading = {**failed, "status": "running", "progress": 0.5, "error": None}
    loading.update(message="suture: pulling, step 1", error_code=None)
    view.act("show the job", lambda: view._show_job(loading))
    idle(view)
    assert view._loading
    assert view.panel.progress_label.content.endswith(
        "(until it is done, the plan shown is the one before)"
    )
    view.act("show the job", lambda: view._show_job({**loading, "status": "cancelled"}))
    idle(view)
    assert not view._loading
    wait_for(lambda: notes, "the cancel", 30)
    assert notes.pop()[1] == "The plan shown before was kept."
    # a running step's own name is said once ("suture · suture: pulling, step 2")
    running = {**failed, "job_id": "suture00000000ab", "kind": "step", "step": "suture"}
    running.update(status="running", error=None)
    running.update(progress=0.3, message="suture: pulling, step 2", error_code=None)
    view.act("show the job", lambda: view._show_job(running))
    idle(view)
    assert view.panel.progress_label.content == "**suture** · pulling, step 2"
    view.act("show the job", lambda: view._show_job({**running, "status": "done"}))
    idle(view)
    assert not view.panel.progress.visible


def test_a_bad_resection_volume_is_named_beside_its_sliders(ui, tab):
    """A volume error ("halfway depth ... must be at least 0.5 mm less than the apex depth")
    was shown under the delineation, often scrolled out of view of the volume's sliders."""
    _, server = ui
    before = set(server.tabs.values())
    client = HeadlessClient(server.get_port())
    try:
        view = wait_for(lambda: next(iter(set(server.tabs.values()) - before), None), "a tab")
        wait_for(lambda: "preop" in view.drawn, "the new tab's pre-op model")
        idle(view)
        points = np.asarray(CASE["steps"][1]["inputs"]["points_mm"]) * 1e-3
        p = view.panel
        client.set(p.halfway_depth_mm, 39.5)
        wait_for(lambda: p.halfway_depth_mm.value == 39.5, "the slider")

        def draft():
            view.points = list(points)
            view.refresh_draft()

        view.act("draw the draft", draft)
        wait_for(lambda: p.volume_info.content, "the volume's message")
        idle(view)
        assert p.volume_info.content.startswith("⚠ ") and "halfway depth" in p.volume_info.content
        assert (
            "⚠" not in p.delineation_info.content and "selected area" in p.delineation_info.content
        )
        assert p.resect.disabled and "halfway depth" in p.resect.hint
        client.set(p.halfway_depth_mm, 5.0)
        wait_for(lambda: "⚠" not in p.volume_info.content, "the message gone with the fault")
        idle(view)
        # in its place, what the volume removes, before the surgeon resects
        shown = view.volume
        assert p.volume_info.content == volume_summary(shown)
        mm3 = float(p.volume_info.content.split("Resection volume ")[1].split(" mm³")[0])
        np.testing.assert_allclose(mm3 * 1e-9, shown.mesh().volume, atol=0.6e-9)
        assert 100 < mm3 < 10_000 and "closure line" in p.volume_info.content
    finally:
        client.close()


def test_a_new_tab_comes_back_to_a_plan_by_its_code(ui, tab):
    """A reload (a new tab, a new session) or a restart left the plan unreachable from the UI.
    The panel shows each plan's code; pasted into another tab, that tab shows the plan, with
    every step drawn, and runs its next steps there. A wrong code changes nothing."""
    view, _, _, _, _ = tab
    _, server = ui
    assert view.plan_code.startswith(view.session_id + ".")
    # a reload or a restart under the open tab starts a new plan: the panel's first line says
    # where the saved ones are
    assert "A plan saved earlier opens by its code (Come back to a plan)" in (
        view.panel.status.content
    )
    shown = view.panel.plan_code.content.split(": ", 1)[1].split(". It is saved")[0]
    assert shown.replace("`", "").replace(" ", "") == view.plan_code  # in wrapping pieces
    with new_tab(server) as (other, client, notes):
        own = other.session_id
        foreign_id, foreign_token = view.manager.create()  # saved by another version
        view.manager.store.replace_plan(
            foreign_id, [StepRecord("preop", {}, {}), StepRecord("scan", {}, {})], "job"
        )
        for bad, words in (
            (view.plan_code[:-3], "no saved plan"),
            ("nonsense", "a dot"),
            (f"{other.session_id}.{'x' * 24}", "no saved plan"),  # its own id, a wrong key
            (plan_code(foreign_id, foreign_token), "saved by another version of glossplan"),
        ):
            client.set(other.panel.resume_code, bad)
            wait_for(lambda bad=bad: other.panel.resume_code.value == bad, "the typed code")
            client.click(other.panel.resume)
            wait_for(lambda: len(notes) > 0, "the refusal")
            title, body = notes.pop()
            assert title == "Cannot open the plan" and words in body, body
            assert other.session_id == own and list(other.drawn) == ["preop"]
        pasted = shown.replace("`", "")  # as copied from the panel: pieces between spaces
        client.set(other.panel.resume_code, pasted)
        wait_for(lambda: other.panel.resume_code.value == pasted, "the pasted code")
        client.click(other.panel.resume)
        wait_for(lambda: "resection" in other.drawn, "the plan drawn in the new tab")
        idle(other)
        assert other.session_id == view.session_id and other.plan_code == view.plan_code
        assert list(other.drawn) == list(view.drawn)
        assert other.panel.element_volume.value == "141"
        assert view.session_id in other.panel.status.content and not notes


def test_readable_error_of_failed_jobs():
    bad = {"error": "fibrosis_factor: 0.5 is less than 1", "error_code": "invalid_input"}
    assert readable_error(bad) == "fibrosis_factor: 0.5 is less than 1"
    stuck = {
        "error": "no equilibrium:\nit's stuck",
        "error_code": "internal_error",
        "error_type": "StaticSolveError",
    }
    assert readable_error(stuck) == (
        "no equilibrium: it's stuck (StaticSolveError; details in the server log)"
    )
    assert "server log" in readable_error({"error": None, "error_code": "internal_error"})


def test_suture_status_reads_the_knots_while_settling():
    """While settling, the line kept stage 1's 'farthest point 3.12 mm from its target' frozen
    for every step; it gives the widest knot now, which is what moves."""
    pull = {
        "stage": "pull",
        "step": 1,
        "max_target_distance_mm": 3.12,
        "forces_n": [[0.0, 0.3, 0.0], [0.0, -0.1, 0.0]],
        "knots_mm": [],
    }
    assert suture_status(pull) == (
        "Suturing · pulling · step 1 · farthest point 3.12 mm from its target · largest force "
        "0.300 N"
    )
    assert "at rest" in suture_status({**pull, "step": 0})
    settle = {**pull, "stage": "settle", "step": 3, "forces_n": []}
    settle["knots_mm"] = [[[0.0, 0.0, 0.0], [0.0, 0.4, 0.0]], [[1.0, 0.0, 0.0], [1.0, 0.0, 1.5]]]
    assert suture_status(settle) == "Suturing · settling · step 4 · widest knot 1.50 mm"


def test_messages_name_controls_the_panel_has(tab):
    """Messages named "Fibrosis extent (mm)" and "Element size (mm³)", which the panel calls
    "Extent (mm)" (under Fibrosis) and "FE element (mm³)"."""
    from app.ui.app import CONTROL_LABELS

    view = tab[0]
    labels = {getattr(h, "label", None) for h in vars(view.panel).values()}
    for key, said in CONTROL_LABELS.items():
        if key != "halfway_offsets_mm":  # dragged in the scene, not a panel control
            assert said.split(", under ")[0] in labels, said


def test_a_frame_that_comes_after_its_jobs_end_is_not_drawn(tab):
    """The painter keeps one task per key, in the place of the key's first post: a job's
    last event ("cancelled") took the place of its earlier "running" one, ran before the
    frame posted after that, and the frame drew the cancelled suture back."""
    view, _, _, _, events = tab
    idle(view)
    frame = next(e for e in events if e["type"] == "frame")
    job = next(
        e["job"] for e in events if e["type"] == "job" and e["job"]["job_id"] == frame["job_id"]
    )
    gate = threading.Event()
    view.painter.post("hold", lambda: gate.wait(10))
    view._on_event({"type": "job", "job": {**job, "status": "running"}})
    view._on_event(frame)
    notes, recorder = [], view.client.add_notification
    view.client.add_notification = lambda title, body, **kw: notes.append((title, body))
    try:
        view._on_event({"type": "job", "job": {**job, "status": "cancelled", "message": "x"}})
        gate.set()
        idle(view)
    finally:
        view.client.add_notification = recorder
    assert view.scene.get_handle_by_name("/postop/suture") is None
    assert view._streaming is None
    # the notice said "suture cancelled" and the job's "cancelled" again
    assert notes == [("Suture cancelled", "The plan is as it was before it.")]


def test_a_cancelled_load_leaves_the_plan_and_draft_points_ask_first(ui):
    """A plan file loading as a new plan (over a plan with recorded steps) keeps the tab
    busy and cancellable, and a cancelled load leaves the tab on its plan; over a plan with
    only the pre-op model, clicked points that are not recorded yet are dropped only once
    the surgeon says so (they were dropped unasked)."""
    _, server = ui
    with new_tab(server) as (view, client, notes):
        view.points = [np.zeros(3)]  # a clicked point, not recorded
        content = json.dumps(UP_TO_RESECTION).encode()
        asked = view.dialog
        view.act("load the plan", lambda: view._ask_load("plan.json", content))
        wait_for(lambda: view.dialog is not asked, "the question about the points", 30)
        client.click(view.dialog[2])  # keep the points
        idle(view)
        assert len(view.points) == 1 and view.done() == ["preop"]
        # a file of a pre-op model alone drops no point: loaded without a question
        model_only = {**UP_TO_RESECTION, "steps": UP_TO_RESECTION["steps"][:1]}
        wait_for(lambda: view.dialog is None, "the answer to close the question", 30)
        view.act("load the plan", lambda: view._ask_load("m.json", json.dumps(model_only).encode()))
        idle(view)
        wait_for(lambda: not view.state()["busy"], "the model-only load", 60)
        idle(view)
        assert view.dialog is None and len(view.points) == 1 and view.done() == ["preop"]
        asked = view.dialog
        view.act("load the plan", lambda: view._ask_load("plan.json", content))
        wait_for(lambda: view.dialog is not asked, "the question again", 30)
        own = view.session_id
        client.click(view.dialog[1])  # load it, into this plan: only its model is lost
        wait_for(lambda: "resection" in view.drawn, "the loaded plan", 120)
        idle(view)
        assert view.session_id == own  # the points shown are the loaded plan's
        assert not any(np.allclose(p, 0.0) for p in view.points)
        steps = view.session.state()["steps"]
        other = json.loads(content)
        other["steps"][1]["inputs"]["points_mm"] = other["steps"][1]["inputs"]["points_mm"][::-1]
        asked = view.dialog
        view.act("load the plan", lambda: view._ask_load("other.json", json.dumps(other).encode()))
        wait_for(lambda: view.dialog is not asked, "the load's question", 30)
        client.click(view.dialog[1])
        wait_for(lambda: view._pending_load is not None, "the load to start", 30)
        assert view.state()["busy"] and view.state()["active_job"]["kind"] == "replay"
        # the load's last event must not be lost to a job event of the plan shown (both were
        # posted to the painter under one key, the later in the earlier's place: the tab
        # stayed busy for good)
        pending, gate = view._pending_load, threading.Event()
        view.painter.post("hold", lambda: gate.wait(30))
        try:
            view._cancel()  # what the Cancel button runs
            wait_for(
                lambda: pending.session.job(pending.job_id)["status"] == "cancelled",
                "the load cancelled",
                60,
            )
            time.sleep(0.3)  # (its event is posted as the job ends)
            view._on_event({"type": "job", "job": view.session.jobs()[-1]})
        finally:
            gate.set()
        wait_for(lambda: view._pending_load is None, "the load to end", 120)
        idle(view)
        assert view.session_id == own and view.session.state()["steps"] == steps
        assert not view.state()["busy"] and "resection" in view.drawn
        assert view.panel.progress_label.content.startswith("**Resection** · done")
        title, body = notes.pop()
        assert "cancelled" in title and body == "The plan shown before was kept.", (title, body)
        # a tab closed while a load runs stops it and lets its session go (its code was never
        # shown, so nobody could reach it; subscribed, it stayed in memory for good)
        asked = view.dialog
        view.act("load the plan", lambda: view._ask_load("other.json", json.dumps(other).encode()))
        wait_for(lambda: view.dialog is not asked, "the load's question again", 30)
        client.click(view.dialog[1])
        wait_for(lambda: view._pending_load is not None, "the second load to start", 30)
        pending = view._pending_load
        client.close()
        wait_for(lambda: pending.session.job(pending.job_id)["status"] == "cancelled", "stop", 60)
        assert pending.session._subscribers == []  # noqa: SLF001


def test_a_loaded_element_size_the_dropdown_does_not_offer_is_shown(ui):
    """A plan file's element size that the dropdown does not offer (1 mm^3 in an audit) was
    built but the box kept reading the size before (141)."""
    _, server = ui
    with new_tab(server) as (view, client, notes):
        case = {**CASE, "steps": [{"step": "preop", "inputs": {"element_volume_mm3": 100.0}}]}
        view.act("load the plan", lambda: view._ask_load("p.json", json.dumps(case).encode()))
        wait_for(lambda: view.drawn.get("preop", {}).get("element_volume_mm3") == 100.0, "it")
        idle(view)
        assert view.panel.element_volume.value == "100"
        assert list(view.panel.element_volume.options) == ["16", "39", "100", "141"]
        assert view.done() == ["preop"] and not notes  # shown, not rebuilt at another size
        assert view.session.value("preop").voxel.element_volume == pytest.approx(100e-9)


def test_a_resection_that_tunnels_out_of_the_tongue_says_so(ui):
    """An audit's volume (apex 40 mm, halfway scale 1.5 and depth 39.5 mm) left the tongue on
    its other side: Resect removed 8,198 mm³ as a tunnel and nothing said so."""
    _, server = ui
    with new_tab(server) as (view, client, notes):
        case = json.loads(json.dumps(UP_TO_RESECTION))
        case["steps"][2]["inputs"].update(
            apex_depth_mm=40.0, halfway_scale=1.5, halfway_depth_mm=39.5
        )
        view.act("load the plan", lambda: view._ask_load("p.json", json.dumps(case).encode()))
        wait_for(lambda: "resection" in view.drawn, "the resection", 120)
        idle(view)
        warned = [body for title, body in notes if title == "Check the resection"]
        assert len(warned) == 1 and "opens the surface in 2 places" in warned[0], notes
        assert "past the midline" in warned[0]
        assert "**Check:** the resection volume leaves the tongue again" in (
            view.panel.outcome_info.content
        )
        summary = view.session.state()["steps"][-1]["summary"]
        assert len(summary["warnings"]) == 2
