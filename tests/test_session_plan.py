"""The in-process session API (what the viser UI calls): steps in order, undo, atomic replay,
busy plans, restart with recomputed values, stale jobs reported interrupted, the data-dir lock
and token checks."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.session import Conflict, InvalidInput, NotFound, SessionManager
from app.steps import registry
from app.steps.spec import StepSpec
from app.store import JobRecord, Store, StoreError

CASE = json.loads(
    (Path(__file__).resolve().parents[1] / "cases" / "example_lateral_border.json").read_text()
)
STEPS = CASE["steps"]


@pytest.fixture
def manager(tmp_path):
    store = Store(tmp_path)
    m = SessionManager(store)
    yield m
    m.close()
    store.close()


def new_session(manager):
    session_id, token = manager.create()
    return manager.get(session_id, token)


def test_steps_undo_and_redo(manager):
    s = new_session(manager)
    assert s.state()["next_step"] == "preop" and s.state()["step_reached"] is None
    for step in STEPS[:3]:
        job = s.run_step(step["step"], step["inputs"])
        assert job.status == "done"
    summaries = [x["summary"] for x in s.state()["steps"]]
    assert s.state()["step_reached"] == "resection_volume"
    area = s.value("delineation").area
    np.testing.assert_allclose(area * 1e6, summaries[1]["area_mm2"])
    state = s.undo()
    assert state["step_reached"] == "delineation" and state["next_step"] == "resection_volume"
    with pytest.raises(NotFound):
        s.value("resection_volume")
    deeper = s.run_step("resection_volume", {"apex_depth_mm": 15, "halfway_depth_mm": 7.5})
    assert deeper.status == "done"
    # a deeper apex with the same proportions gives a larger volume
    assert s.state()["steps"][2]["summary"]["volume_mm3"] > summaries[2]["volume_mm3"]
    s.undo()
    s.run_step("resection_volume", STEPS[2]["inputs"])
    assert [x["summary"] for x in s.state()["steps"]] == summaries
    with pytest.raises(Conflict) as err:  # a dialog confirmed after the plan changed
        s.undo(last="resection")
    assert err.value.code == "plan_changed" and "nothing was undone" in err.value.message
    assert s.state()["step_reached"] == "resection_volume"
    s.undo(last="resection_volume"), s.undo(), s.undo()
    assert s.plan()["steps"] == []
    with pytest.raises(Conflict) as err:
        s.undo()
    assert err.value.code == "nothing_to_undo"


def test_a_damaged_job_row_leaves_the_session_working(manager, caplog):
    """One job row whose inputs could not be read back made every state read raise: the
    worker thread died on its event (the request hung), and an undo answered 500 after it
    had undone the step. The job's inputs now read as {} and the session goes on."""
    s = new_session(manager)
    for step in STEPS[:2]:
        assert s.run_step(step["step"], step["inputs"]).status == "done"
    store = manager.store
    with store._lock:
        store._conn.execute("UPDATE jobs SET inputs='garbage' WHERE session_id=?", (s.id,))
    state = s.state()
    assert [j["status"] for j in s.jobs()] == ["done", "done"]
    assert "unreadable" in caplog.text
    job = s.run_step(STEPS[2]["step"], STEPS[2]["inputs"])  # its events read the state
    assert job.status == "done" and s.state()["step_reached"] == "resection_volume"
    assert s.undo()["step_reached"] == state["step_reached"] == "delineation"


def test_order_and_input_errors_change_nothing(manager):
    s = new_session(manager)
    with pytest.raises(Conflict) as err:
        s.run_step("delineation", STEPS[1]["inputs"])
    assert err.value.code == "step_out_of_order"
    with pytest.raises(InvalidInput, match="element_volume_mm3"):
        s.run_step("preop", {"element_volume_mm3": -3})
    with pytest.raises(NotFound):
        s.run_step("tattoo", {})
    s.run_step("preop", STEPS[0]["inputs"])
    with pytest.raises(InvalidInput):  # raised by sim.resection.delineate: off the surface
        s.run_step("delineation", {"points_mm": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]})
    assert [x["step"] for x in s.state()["steps"]] == ["preop"]
    assert s.state()["last_job"]["status"] == "failed"


def test_replay_is_atomic_and_reuses_cached_values(manager):
    s = new_session(manager)
    s.run_step("preop", STEPS[0]["inputs"])
    preop = s.value("preop")
    job = s.replay(CASE, wait=True)
    assert job.status == "done"
    assert s.value("preop") is preop  # same name and inputs: the cached value is kept
    plan = s.plan()
    broken = {
        **CASE,
        "steps": [
            STEPS[0],
            {"step": "delineation", "inputs": {"points_mm": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]}},
        ],
    }
    with pytest.raises(InvalidInput):
        s.replay(broken, wait=True)
    assert s.plan() == plan and s.state()["step_reached"] == "resection"
    with pytest.raises(InvalidInput, match="expected step 'preop'"):
        s.replay({**CASE, "steps": STEPS[1:]})
    assert s.plan() == plan


def test_busy_while_a_heavy_step_runs(manager):
    gate = threading.Event()

    def slow(inputs, previous, progress):
        while not gate.wait(0.01):
            progress(0.5, "waiting")
        return inputs["x"]

    heavy = StepSpec(
        "slow",
        "Slow",
        True,
        {"type": "object", "properties": {"x": {"type": "number", "default": 1.0}}},
        slow,
        lambda v: {"x": v},
    )
    m = SessionManager(manager.store, steps=manager.steps[:1] + (heavy,))
    session_id, token = m.create()
    s = m.get(session_id, token)
    s.run_step("preop", STEPS[0]["inputs"])
    job = s.run_step("slow", {"x": 2.0})
    assert job.status in ("queued", "running") and s.state()["busy"]
    for call in (
        lambda: s.undo(),
        lambda: s.run_step("slow", {}),
        lambda: s.replay({**CASE, "steps": STEPS[:1]}),
    ):
        with pytest.raises(Conflict) as err:
            call()
        assert err.value.code == "busy"
    gate.set()
    assert job.wait(10) and job.status == "done"
    assert s.state()["steps"][-1] == {"step": "slow", "inputs": {"x": 2.0}, "summary": {"x": 2.0}}
    m.close()


def test_a_step_whose_earlier_values_are_in_memory_has_the_whole_progress_bar(tmp_path):
    """A step's own progress took the bar's second half even when nothing had to be
    restored first: a suture's first frame jumped it to 50 %. With the earlier values in
    memory the step's fraction is the job's; after a restart, restoring takes the first half."""

    def reporting(inputs, previous, progress):
        progress(0.2, "a fifth")
        return 1.0

    step = StepSpec(
        "report", "Report", True, {"type": "object", "properties": {}}, reporting, lambda v: {}
    )
    store = Store(tmp_path)
    m = SessionManager(store, steps=(registry()[0], step))
    try:
        session_id, token = m.create()
        s = m.get(session_id, token)
        s.run_step("preop", STEPS[0]["inputs"])
        seen = []
        s.subscribe(lambda e: e["type"] == "job" and seen.append(e["job"]["progress"]))
        job = s.run_step("report", {})
        assert job.wait(60) and job.status == "done"
        assert 0.2 in seen and not any(0.2 < p < 1.0 for p in seen), seen
        s.undo()
        m.close()
        m = SessionManager(store, steps=(registry()[0], step))  # a restart: nothing cached
        s = m.get(session_id, token)
        seen.clear()
        s.subscribe(lambda e: e["type"] == "job" and seen.append(e["job"]["progress"]))
        job = s.run_step("report", {})
        assert job.wait(120) and job.status == "done"
        np.testing.assert_allclose(0.5 + 0.5 * 0.2, [p for p in seen if 0.5 < p < 1.0][0])
    finally:
        m.close()
        store.close()


def test_restart_recomputes_identical_values_and_reports_stale_jobs(tmp_path, caplog):
    store = Store(tmp_path)
    m = SessionManager(store)
    session_id, token = m.create()
    s = m.get(session_id, token)
    s.replay({**CASE, "steps": STEPS[:3]}, wait=True)
    files = {
        (a, f): s.export(st, a, f)[0]
        for st, a, f in (
            ("preop", "fe_mesh", "vtu"),
            ("delineation", "selected_area", "ply"),
            ("resection_volume", "volume", "stl"),
        )
    }
    # a job that was running when the process died
    now = time.time()
    store.add_job(
        JobRecord("R" * 16, session_id, "step", "resection", {}, "running", "", None, now, now)
    )
    with pytest.raises(StoreError, match="in use"):
        Store(tmp_path)
    m.close()
    store.close()

    store = Store(tmp_path)
    assert store.recovered_jobs == 1
    m = SessionManager(store)
    s = m.get(session_id, token)
    state = s.state()
    assert state["step_reached"] == "resection_volume" and not state["busy"]
    assert state["last_job"]["status"] == "interrupted"
    assert s.job("R" * 16)["status"] == "interrupted"
    for (a, f), data in files.items():
        step = {"fe_mesh": "preop", "selected_area": "delineation", "volume": "resection_volume"}
        assert s.export(step[a], a, f)[0] == data
    # the recomputed values reproduce the saved summaries (no "differs" warning)
    assert s.cached_step_count == 3
    assert not [r for r in caplog.records if "differs" in r.getMessage()]
    with pytest.raises(NotFound):
        m.get(session_id, token[:-1] + ("A" if token[-1] != "A" else "B"))
    with pytest.raises(NotFound):
        m.get("../../etc/passwd", token)
    m.close()
    store.close()


def test_events_reach_subscribers(manager):
    s = new_session(manager)
    seen = []
    unsubscribe = s.subscribe(seen.append)
    s.run_step("preop", STEPS[0]["inputs"])
    s.undo()
    unsubscribe()
    s.run_step("preop", STEPS[0]["inputs"])
    kinds = [e["type"] for e in seen]
    assert kinds[-2:] == ["plan", "plan"]  # after the step, after the undo
    statuses = [e["job"]["status"] for e in seen if e["type"] == "job"]
    assert statuses[0] == "running" and statuses[-1] == "done"
    assert seen[-1]["state"]["steps"] == []


def test_least_recently_used_sessions_drop_their_values(tmp_path):
    store = Store(tmp_path)
    m = SessionManager(store, max_cached_sessions=2)
    sessions = [new_session(m) for _ in range(3)]
    for s in sessions:
        s.run_step("preop", STEPS[0]["inputs"])
    assert [s.cached_step_count for s in sessions] == [0, 1, 1]
    stl = sessions[1].export("preop", "surface", "stl")[0]
    assert sessions[0].export("preop", "surface", "stl")[0] == stl  # recomputed on demand
    assert [s.cached_step_count for s in sessions] == [1, 1, 0]
    m.close()
    store.close()


def test_recomputed_value_that_disagrees_with_its_summary_is_reported(tmp_path, caplog):
    import sqlite3

    store = Store(tmp_path)
    m = SessionManager(store)
    session_id, token = m.create()
    m.get(session_id, token).run_step("preop", STEPS[0]["inputs"])
    m.close()
    store.close()
    with sqlite3.connect(tmp_path / "glossplan.sqlite3") as db:
        summary = json.loads(db.execute("SELECT summary FROM steps").fetchone()[0])
        summary["element_count"] += 1
        db.execute("UPDATE steps SET summary=?", (json.dumps(summary),))
    store = Store(tmp_path)
    m = SessionManager(store)
    m.get(session_id, token).value("preop")
    assert [r for r in caplog.records if "differs from its saved summary" in r.getMessage()]
    m.close()
    store.close()


def test_a_newer_summary_with_more_quantities_still_agrees_with_a_saved_one():
    from app.session import _summaries_agree

    saved = {"max_gap_mm": 0.128, "knots": [1, 2]}
    assert _summaries_agree({**saved, "warnings": ["new"], "displacement_mm": 3.0}, saved)
    assert not _summaries_agree({"max_gap_mm": 0.128}, saved)  # a saved quantity is gone
    assert not _summaries_agree({"max_gap_mm": 0.2, "knots": [1, 2]}, saved)
    assert _summaries_agree({"max_gap_mm": 0.128 * (1 + 1e-9), "knots": [1, 2]}, saved)


def test_a_suture_recorded_before_the_relief_of_gravity_replays_as_it_was_computed():
    from app.steps import suture as suture_step

    new = suture_step.STEP.normalize({})
    assert new["unload_gravity"] is True and suture_step.params_of(new).unload_gravity
    old = {k: v for k, v in new.items() if k != "unload_gravity"}  # as saved before
    assert not suture_step.params_of(old).unload_gravity


def test_the_plan_file_of_such_a_suture_says_how_it_was_computed(tmp_path):
    """Its plan file left unload_gravity out, so loading it again filled in today's default
    (true) and the suture was recomputed by another method than the one saved."""
    from app.steps import suture as suture_step
    from app.store import StepRecord

    store = Store(tmp_path)
    m = SessionManager(store)
    try:
        session_id, token = m.create()
        new = suture_step.STEP.normalize({})
        old = {k: v for k, v in new.items() if k != "unload_gravity"}  # as saved before
        records = [
            StepRecord("preop", {"element_volume_mm3": 141.0}, {}),
            StepRecord("suture", old, {}),
        ]
        store.replace_plan(session_id, records, "old-job")
        m.close()
        m = SessionManager(store)  # the session as a later start of the planner reads it
        plan = m.get(session_id, token).plan()
        assert plan["steps"][1]["inputs"] == {**old, "unload_gravity": False}
        assert plan["steps"][0]["inputs"] == {"element_volume_mm3": 141.0}
        assert store.steps(session_id)[1].inputs == old  # the saved record itself is kept
    finally:
        m.close()
        store.close()


def _maneuver_result():
    """A small maneuvers result (left and right, two variants) with crooked tips."""
    from sim.maneuvers import ActivationPattern, ManeuverResult, TipTravel

    rest = np.array([0.05, 0.0, 0.09])
    patterns, travel = [], []
    for name, sign in (("left", -1.0), ("right", 1.0)):
        target = rest + [0.0, sign * 8e-3, 0.0]
        p = ActivationPattern(name, {"GGP_L": 0.1}, rest, target, target, 0.0, "reached", 3, 1.0)
        patterns.append(p)
        for variant, tip in (("preop", target), ("postop", rest + [2e-3, sign * 6e-3, -1e-3])):
            travel.append(TipTravel.of(p, variant, rest, tip, 4))
    return ManeuverResult(tuple(patterns), tuple(travel), ("preop", "postop"), {})


def test_a_maneuvers_summary_saved_with_the_straight_line_measure_reads_as_now(tmp_path):
    """Before 20 December 2026 the saved maneuvers summary's travelled_distance_mm was the
    straight-line distance, and reach_along_direction_mm the travel along the direction. A
    session saved then reads with today's keys and meanings: it says what recomputing it
    says, and the store keeps what was saved."""
    from app.session import _summaries_agree
    from app.steps import maneuvers as maneuvers_step
    from app.store import StepRecord
    from sim.maneuvers import asymmetry

    result = _maneuver_result()
    now = maneuvers_step.summarize(result)
    old = {
        "warnings": [],
        "travelled_distance_mm": result.straight_lines_mm(),
        "reach_along_direction_mm": result.distances_mm(),
        "asymmetry": asymmetry(result.straight_lines_mm()),
        "inverse": now["inverse"],
    }
    assert not _summaries_agree(now, old)  # read as it was saved, it disagrees
    upgraded = maneuvers_step.summary_as_now(old)
    assert _summaries_agree(now, upgraded) and _summaries_agree(upgraded, now)
    np.testing.assert_allclose(upgraded["travelled_distance_mm"]["right"]["postop"], 6.0)
    np.testing.assert_allclose(upgraded["straight_line_mm"]["right"]["postop"], np.sqrt(41.0))
    assert maneuvers_step.summary_as_now(now) is now  # a current summary is as it is
    # saved before 17 December: the straight line alone, under the travelled distance's name
    older = {k: v for k, v in old.items() if k != "reach_along_direction_mm"}
    upgraded_older = maneuvers_step.summary_as_now(older)
    assert upgraded_older == {
        "warnings": [],
        "straight_line_mm": result.straight_lines_mm(),
        "inverse": now["inverse"],
    }
    assert _summaries_agree(now, upgraded_older)

    store = Store(tmp_path)
    m = SessionManager(store)
    try:
        session_id, token = m.create()
        records = [
            StepRecord("preop", {"element_volume_mm3": 141.0}, {}),
            StepRecord("maneuvers", {}, old),
        ]
        store.replace_plan(session_id, records, "old-job")
        m.close()
        m = SessionManager(store)  # the session as a later start of the planner reads it
        shown = m.get(session_id, token).state()["steps"][-1]["summary"]
        assert shown == upgraded
        assert store.steps(session_id)[1].summary == old  # the saved record itself is kept
    finally:
        m.close()
        store.close()


@pytest.mark.parametrize(
    "names, words",
    [
        (["preop", "tongue_scan"], "its step 2 is 'tongue_scan', a step this version does not"),
        (["preop", "resection"], "its step 2 is 'resection', where this version's step 2"),
        ([*(s.name for s in registry()), "report"], "it has 8 steps, where this version's plan"),
        (["preop*"], "its step 1 ('preop') has inputs this version does not take"),
    ],
)
def test_a_plan_saved_by_another_version_is_kept_and_read_only(tmp_path, names, words):
    """A data directory shared with another version of glossplan may hold a plan whose steps
    this version does not have, or has in another order. It is read as saved (state, plan,
    results), and nothing that would compute or replace it runs: each says why, with the
    code plan_from_other_version, and the saved steps stay as they were."""
    from app.store import StepRecord

    store = Store(tmp_path)
    m = SessionManager(store)
    try:
        session_id, token = m.create()
        # inputs this version takes (the case's, or the defaults), except for "name*"
        known = {st["step"]: st["inputs"] for st in STEPS}
        records = [
            StepRecord(
                n.rstrip("*"),
                {"element_size_mm": 5} if n.endswith("*") else known.get(n, {}),
                {"v": i},
            )
            for i, n in enumerate(names)
        ]
        names = [n.rstrip("*") for n in names]
        store.replace_plan(session_id, records, "other-version-job")
        m.close()
        m = SessionManager(store)  # as this version, started later, reads it
        s = m.get(session_id, token)
        assert words in s.plan_problem and "another version of glossplan" in s.plan_problem
        state = s.state()
        assert [st["step"] for st in state["steps"]] == names and not state["busy"]
        assert [st["step"] for st in s.plan()["steps"]] == names
        assert [st["summary"] for st in s.results()["steps"]] == [
            {"v": i} for i in range(len(names))
        ]
        refusals = [
            lambda: s.run_step("delineation", {}),
            lambda: s.undo(),
            lambda: s.replay(CASE),
            lambda: s.values(),
            lambda: s.value("preop"),
            lambda: s.exports(),
            lambda: s.export("preop", "surface", "stl"),
        ]
        for refused in refusals:
            with pytest.raises(Conflict) as err:
                refused()
            assert err.value.code == "plan_from_other_version" and words in str(err.value)
        assert store.steps(session_id) == records  # nothing saved was lost or changed
        assert s.jobs() == []  # and no job was started
    finally:
        m.close()
        store.close()


def test_a_plan_of_this_version_has_no_plan_problem(manager):
    s = new_session(manager)
    assert s.plan_problem is None
    s.run_step("preop", STEPS[0]["inputs"])
    assert s.plan_problem is None and s.exports()


def test_waiting_inside_an_event_callback_is_refused_not_deadlocked(manager):
    s = new_session(manager)
    errors = []

    def callback(event):
        if event["type"] == "plan" and event["state"]["step_reached"] == "preop":
            try:
                s.run_step("delineation", STEPS[1]["inputs"])  # light: would wait
            except Conflict as exc:
                errors.append(exc.code)

    s.subscribe(callback)
    s.run_step("preop", STEPS[0]["inputs"])
    deadline = time.monotonic() + 10
    while not errors and time.monotonic() < deadline:
        time.sleep(0.01)
    assert errors == ["would_deadlock"]
    state = s.state()
    assert state["step_reached"] == "preop" and not state["busy"]
    assert state["last_job"]["step"] == "preop"  # the refused call left no job behind


def test_dragged_halfway_vertices_are_recorded_and_replayed(manager):
    s = new_session(manager)
    for step in STEPS[:3]:
        s.run_step(step["step"], step["inputs"])
    base = s.state()["steps"][2]["summary"]["volume_mm3"]
    k = len(s.value("delineation").border)
    normal = np.asarray(s.value("delineation").normal)
    for offsets, grows in ((np.zeros((k, 3)), None), (np.tile(-1.0 * normal, (k, 1)), True)):
        s.undo()
        s.run_step(
            "resection_volume", {**STEPS[2]["inputs"], "halfway_offsets_mm": offsets.tolist()}
        )
        volume = s.state()["steps"][2]["summary"]["volume_mm3"]
        if grows is None:
            np.testing.assert_allclose(volume, base, rtol=1e-12)
        else:  # the halfway ring pushed 1 mm deeper: a larger volume
            assert volume > base
    plan = s.plan()
    assert plan["steps"][2]["inputs"]["halfway_offsets_mm"] == np.tile(-normal, (k, 1)).tolist()
    other = new_session(manager)
    other.replay(plan, wait=True)
    assert other.state()["steps"] == s.state()["steps"]


def _gated_manager(tmp_path):
    """A manager whose pre-op step waits for ``gate`` before it computes, keeping the values
    of one session only (so a second session's step drops the first one's)."""
    from dataclasses import replace

    from app.steps import registry

    gate = threading.Event()
    gate.set()
    specs = list(registry())
    real = specs[0].compute

    def gated(inputs, previous, progress):
        gate.wait(60)
        progress.check()  # a cancel asked for while waiting takes effect here
        return real(inputs, previous, progress)

    specs[0] = replace(specs[0], compute=gated)
    store = Store(tmp_path)
    return store, SessionManager(store, steps=specs, max_cached_sessions=1), gate


def _export_while_restoring(s, gate, meanwhile):
    """Export the pre-op surface of ``s`` (whose values were dropped) and, once its restore
    job runs, call ``meanwhile(job_id)`` and open the gate; returns what the export raised."""
    started, raised = threading.Event(), []
    restores = []

    def on_event(event):
        job = event.get("job") if event["type"] == "job" else None
        if job and job["kind"] == "restore" and job["status"] == "running":
            restores.append(job["job_id"])
            started.set()

    unsubscribe = s.subscribe(on_event)
    gate.clear()

    def export():
        try:
            s.export("preop", "surface", "stl")
        except Exception as exc:  # noqa: BLE001 -- the test looks at it
            raised.append(exc)

    t = threading.Thread(target=export)
    t.start()
    assert started.wait(60)
    meanwhile(restores[0])
    gate.set()
    t.join(120)
    unsubscribe()
    return raised


def test_an_export_whose_restore_was_cancelled_says_so(tmp_path):
    store, m, gate = _gated_manager(tmp_path)
    s, other = new_session(m), new_session(m)
    s.run_step("preop", STEPS[0]["inputs"])
    other.run_step("preop", STEPS[0]["inputs"])  # drops the values of s
    assert s.cached_step_count == 0
    raised = _export_while_restoring(s, gate, s.cancel)
    assert len(raised) == 1 and isinstance(raised[0], Conflict), raised
    assert raised[0].code == "cancelled" and "retry" in raised[0].message
    assert s.state()["step_reached"] == "preop"  # the plan is as it was
    assert s.export("preop", "surface", "stl")[0]  # and a retry gets the file
    m.close()
    store.close()


def test_an_export_of_a_step_undone_while_it_was_restored_is_refused(tmp_path):
    store, m, gate = _gated_manager(tmp_path)
    s, other = new_session(m), new_session(m)
    s.run_step("preop", STEPS[0]["inputs"])
    other.run_step("preop", STEPS[0]["inputs"])
    raised = _export_while_restoring(s, gate, lambda job_id: s.undo())
    assert len(raised) == 1 and isinstance(raised[0], Conflict), raised
    assert raised[0].code == "plan_changed"
    assert s.state()["step_reached"] is None
    m.close()
    store.close()


def test_light_steps_do_not_wait_for_other_sessions_long_jobs(tmp_path):
    store = Store(tmp_path)
    m = SessionManager(store, max_parallel=1)
    s = new_session(m)
    m._slots.acquire()  # another session's long job holds the only computation slot
    try:
        done = []
        t = threading.Thread(
            target=lambda: done.extend(s.run_step(x["step"], x["inputs"]) for x in STEPS[:3])
        )
        t.start()
        t.join(60)
        assert [j.status for j in done] == ["done"] * 3  # the light steps did not wait
        heavy = s.run_step("resection", STEPS[3]["inputs"], wait=False)
        time.sleep(0.3)
        assert heavy.status == "queued"  # a heavy one waits for the slot
    finally:
        m._slots.release()
    heavy.wait()
    assert heavy.status == "done"
    m.close()
    store.close()
