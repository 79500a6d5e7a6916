"""The session's last plan steps (suture, postop, maneuvers) on the patient case at 141 mm^3:
the suture streams its frames and can be cancelled without changing the plan; the sutured
surface is closed and watertight; the post-op volume is the pre-op volume minus the resection;
fibrosis is flagged in the exported FE mesh; the maneuvers step gives the same report as
``glossplan evaluate``; bad inputs are refused, naming the field."""

from __future__ import annotations

import threading
from pathlib import Path

import meshio
import numpy as np
import pytest
import trimesh

from app.evaluate import load_case, session_report, with_element_volume
from app.session import SessionManager
from app.steps import maneuvers as maneuvers_step
from app.steps import postop as postop_step
from app.steps import suture as suture_step
from app.store import Store

CASE = with_element_volume(
    load_case(Path(__file__).resolve().parents[1] / "cases" / "patient_t1_right.json"), 141.0
)
STEPS = {s["step"]: s.get("inputs", {}) for s in CASE["steps"]}
UP_TO_RESECTION = {**CASE, "steps": CASE["steps"][:4]}


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """A session taken to the post-op model: the first suture is cancelled at its first
    frame, the second runs; every event is recorded."""
    store = Store(tmp_path_factory.mktemp("store"))
    manager = SessionManager(store)
    session_id, token = manager.create()
    s = manager.get(session_id, token)
    s.replay(UP_TO_RESECTION, wait=True)
    events: list[dict] = []
    lock = threading.Lock()
    cancel_at_first_frame = {"on": True}

    def record(event):
        with lock:
            events.append(event)
        if event["type"] == "frame" and cancel_at_first_frame["on"]:
            cancel_at_first_frame["on"] = False
            s.cancel(event["job_id"])

    s.subscribe(record)
    cancelled = s.run_step("suture", STEPS["suture"], wait=False)
    cancelled.wait()
    state_after_cancel = s.state()
    n_cancel_events = len(events)
    done = s.run_step("suture", STEPS["suture"], wait=True)
    s.run_step("postop", STEPS["postop"], wait=True)
    yield s, cancelled, state_after_cancel, events[n_cancel_events:], done
    manager.close()
    store.close()


def test_cancelled_suture_leaves_the_plan_unchanged(planned):
    _, cancelled, state, _, _ = planned
    assert cancelled.status == "cancelled"
    assert [st["step"] for st in state["steps"]] == [
        "preop",
        "delineation",
        "resection_volume",
        "resection",
    ]
    assert state["next_step"] == "suture" and not state["busy"]


def test_suture_streams_frames(planned):
    s, _, _, events, done = planned
    frames = [e["frame"] for e in events if e["type"] == "frame" and e["job_id"] == done.id]
    assert len(frames) >= 2
    faces = np.asarray(frames[0]["surface_faces"])
    assert all("surface_faces" not in f for f in frames[1:])
    n_vertices = faces.max() + 1
    for f in frames:
        assert np.asarray(f["surface_vertices_mm"]).shape == (n_vertices, 3)
    stages = [f["stage"] for f in frames]
    assert stages[0] == "pull" and set(stages) <= {"pull", "settle"}
    assert stages == sorted(stages)  # every pull frame before every settle frame
    progress = [f["progress"] for f in frames]
    assert progress == sorted(progress) and progress[0] == 0 and progress[-1] <= 1
    # the walls come together: the points end nearer their targets than they started
    pulls = [f for f in frames if f["stage"] == "pull"]
    assert pulls[-1]["max_target_distance_mm"] < pulls[0]["max_target_distance_mm"]


def test_sutured_and_postop_models(planned):
    s, _, _, _, _ = planned
    summary = {st["step"]: st["summary"] for st in s.state()["steps"]}
    sut, post = summary["suture"], summary["postop"]
    assert sut["max_gap_mm"] < 0.5 and sut["self_intersections"] == 0 and sut["watertight"]
    expected = summary["preop"]["surface_volume_mm3"] - summary["resection"]["removed_volume_mm3"]
    np.testing.assert_allclose(post["surface_volume_mm3"], expected, rtol=0.05)
    assert post["watertight"] and post["fibrosis_element_count"] > 0
    assert post["fibrosis_extent_mm"] == 7.0 and post["fibrosis_factor"] == 6.0
    value = s.value("postop")
    np.testing.assert_allclose(post["fibrosis_volume_mm3"], value.fibrosis_count * 141.0, rtol=1e-9)
    # fibrosis: exactly the elements within the extent of the sutured wound
    np.testing.assert_array_equal(value.fibrosis, value.scar_distance <= 7e-3)


def test_exports(planned, tmp_path):
    s, _, _, _, _ = planned
    data, _ = s.export("suture", "surface", "stl")
    path = tmp_path / "sutured.stl"
    path.write_bytes(data)
    sutured = trimesh.load(path, force="mesh")
    assert sutured.is_watertight
    summary = {st["step"]: st["summary"] for st in s.state()["steps"]}
    np.testing.assert_allclose(sutured.volume, summary["suture"]["volume_mm3"], rtol=1e-3)
    data, _ = s.export("postop", "fe_mesh", "vtu")
    path = tmp_path / "postop.vtu"
    path.write_bytes(data)
    mesh = meshio.read(path)
    assert int(mesh.cell_data["fibrosis"][0].sum()) == summary["postop"]["fibrosis_element_count"]
    assert len(mesh.cells[0].data) == summary["postop"]["element_count"]
    data, _ = s.export("postop", "fibrosis", "stl")
    assert len(data) > 84


def test_maneuvers_step_and_session_report(planned):
    s, _, _, _, _ = planned
    inputs = {
        "maneuvers": [m for m in STEPS["maneuvers"]["maneuvers"] if m["name"] in ("left", "down")],
        "fibrosis_variants": [{"extent_mm": 14, "factor": 24}],
    }
    s.run_step("maneuvers", inputs, wait=True)
    try:
        summary = s.state()["steps"][-1]["summary"]
        d = summary["travelled_distance_mm"]
        assert set(d) == {"left", "down"}
        for row in d.values():
            assert list(row) == ["preop", "postop", "14mm_x24"]
            assert all(v > 0 for v in row.values())
            assert row["postop"] >= row["14mm_x24"]
        for name, shift in summary["straight_line_mm"].items():
            # the travel is the displacement's projection: never longer, and the pre-op tip
            # goes straight
            assert all(d[name][v] <= shift[v] + 1e-9 for v in shift), (name, shift)
            np.testing.assert_allclose(shift["preop"], d[name]["preop"], rtol=0.01)
        results, html = session_report(s)
        assert results["maneuvers"] == d
        assert results["asymmetry"] == summary["asymmetry"]
        assert html.count("data:image/png;base64,") == 2
        assert results["stages"]["suture"] > 0
    finally:
        s.undo()


def test_bad_inputs_name_the_field():
    with pytest.raises(ValueError, match="pull_steps"):
        suture_step.STEP.normalize({"pull_steps": 0})
    with pytest.raises(ValueError, match="fibrosis_factor"):
        postop_step.STEP.normalize({"fibrosis_factor": 0.5})
    with pytest.raises(ValueError, match="unexpected|Additional"):
        postop_step.STEP.normalize({"fibrosis": 7})
    with pytest.raises(ValueError, match="tip_displacement_mm"):
        maneuvers_step.STEP.normalize({"maneuvers": [{"name": "up"}]})
    defaults = maneuvers_step.STEP.normalize({})
    assert [m["name"] for m in defaults["maneuvers"]] == [
        "forward",
        "up",
        "down",
        "left",
        "right",
        "retraction",
    ]
    assert len(defaults["fibrosis_variants"]) == 6


def test_a_cancel_stops_the_suture_stream_itself(planned):
    """The suture step hands the session's cancel to the stream (``progress.stop_event``),
    which stops before its next time step or Newton iteration (tests/test_fem_dynamics.py)
    rather than at its next frame; the step then raises the session's Cancelled. A progress
    that never raises shows that the stream itself stopped."""
    from app.worker import Cancelled

    s = planned[0]

    class Reporter:
        def __init__(self):
            self.stop_event = threading.Event()
            self.frames = 0

        def check(self):
            if self.stop_event.is_set():
                raise Cancelled

        def __call__(self, fraction, message="", frame=None):
            if frame is not None:
                self.frames += 1
                self.stop_event.set()  # as a cancel during the first frame would

    reporter = Reporter()
    inputs = suture_step.STEP.normalize(STEPS["suture"])
    with pytest.raises(Cancelled):
        suture_step.compute(inputs, {"resection": s.value("resection")}, reporter)
    assert reporter.frames == 1
