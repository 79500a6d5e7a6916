"""Idle sessions leave memory and come back on their next authenticated request with the same
plan, state and values; busy and subscribed sessions stay; one session never has two objects."""

from __future__ import annotations

import gc
import json
import threading
import weakref
from pathlib import Path

import numpy as np
import pytest

from app.session import NotFound, SessionManager
from app.steps import preop
from app.steps.spec import StepSpec
from app.store import Store

CASE = json.loads(
    (Path(__file__).resolve().parents[1] / "cases" / "example_lateral_border.json").read_text()
)
STEPS = CASE["steps"]


class Clock:
    """A clock that only moves when told to."""

    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path)
    yield s
    s.close()


def manager_of(store, clock, **options) -> SessionManager:
    # idle_timeout: the worker thread ends soon after its last job, so that nothing but the
    # test holds an evicted session
    return SessionManager(store, idle_timeout=0.05, clock=clock, session_idle_s=60.0, **options)


def released(thread: threading.Thread | None) -> None:
    """Once the caller dropped its session: the session's worker thread (None: ended already)
    ends (idle timeout) and the garbage is collected."""
    if thread is not None:
        thread.join(10)
        assert not thread.is_alive()
    gc.collect()


def test_idle_session_is_evicted_and_reloaded_with_the_same_plan(store):
    clock = Clock()
    m = manager_of(store, clock)
    session_id, token = m.create()
    s = m.get(session_id, token)
    for step in STEPS[:2]:
        assert s.run_step(step["step"], step["inputs"]).status == "done"
    state, plan, jobs = s.state(), s.plan(), s.jobs()
    area = s.value("delineation").area
    clock.now += 59.0
    assert m.evict_idle() == [] and m.loaded_session_ids == [session_id]
    clock.now += 2.0
    m.evict_idle()  # (the janitor thread may have done it already: it sweeps every 15 s)
    assert m.loaded_session_ids == []
    assert s.cached_step_count == 0  # its meshes are released at once
    gone, thread = weakref.ref(s), s._worker._thread
    del s
    released(thread)
    assert gone() is None  # nothing holds it: it is out of memory

    # the next authenticated request loads it again from the store
    with pytest.raises(NotFound):
        m.get(session_id, "x" * 43)
    assert m.loaded_session_ids == []
    s = m.get(session_id, token)
    assert m.loaded_session_ids == [session_id]
    assert s.state() == state and s.plan() == plan and s.jobs() == jobs
    np.testing.assert_allclose(s.value("delineation").area, area)
    assert s.run_step(STEPS[2]["step"], STEPS[2]["inputs"]).status == "done"
    assert s.state()["step_reached"] == "resection_volume"
    m.close()


def test_an_evicted_session_still_held_is_the_same_object(store):
    clock = Clock()
    m = manager_of(store, clock)
    session_id, token = m.create()
    s = m.get(session_id, token)
    s.run_step("preop", STEPS[0]["inputs"])
    clock.now += 61.0
    m.evict_idle()
    assert m.loaded_session_ids == []
    # a request that got the session before the eviction goes on with it...
    s.run_step("delineation", STEPS[1]["inputs"])
    # ...and the next request gets that same object, not a second one with its own worker
    again = m.get(session_id, token)
    assert again is s and m.loaded_session_ids == [session_id]
    assert [r["step"] for r in again.state()["steps"]] == ["preop", "delineation"]
    m.close()


def _gated_step():
    gate = threading.Event()

    def slow(inputs, previous, progress):
        while not gate.wait(0.01):
            progress(0.5, "waiting")
        return inputs["x"]

    spec = StepSpec(
        "slow",
        "Slow",
        True,
        {"type": "object", "properties": {"x": {"type": "number", "default": 1.0}}},
        slow,
        lambda v: {"x": v},
    )
    return spec, gate


def test_busy_sessions_are_never_evicted(store):
    clock = Clock()
    spec, gate = _gated_step()

    m = manager_of(store, clock, steps=(preop.STEP, spec), max_live_sessions=1)
    busy_id, busy_token = m.create()
    busy = m.get(busy_id, busy_token)
    busy.run_step("preop", STEPS[0]["inputs"])
    job = busy.run_step("slow", {"x": 2.0})
    assert not job.finished
    clock.now += 1e6
    assert m.evict_idle() == []
    # over the cap of one loaded session: the idle newcomer may go, the busy one stays
    other_id, other_token = m.create()
    m.get(other_id, other_token)
    assert busy_id in m.loaded_session_ids
    clock.now += 1e6
    m.evict_idle()
    assert m.loaded_session_ids == [busy_id]
    gate.set()
    assert job.wait(10) and job.status == "done"
    assert m.get(busy_id, busy_token) is busy
    last = busy.state()["steps"][-1]
    assert last == {"step": "slow", "inputs": {"x": 2.0}, "summary": {"x": 2.0}}
    clock.now += 1e6
    m.evict_idle()
    assert m.loaded_session_ids == []  # idle now
    m.close()


def test_subscribed_sessions_stay_and_the_least_recently_used_go_beyond_the_cap(store):
    clock = Clock()
    m = manager_of(store, clock, max_live_sessions=2)
    ids = []
    for _ in range(3):
        session_id, token = m.create()
        clock.now += 1.0
        m.get(session_id, token)
        ids.append((session_id, token))
    # the third get went over the cap: the least recently used (the first) left memory
    assert m.loaded_session_ids == [ids[1][0], ids[2][0]]
    watched = m.get(*ids[1])
    unsubscribe = watched.subscribe(lambda event: None)
    clock.now += 1e6
    m.evict_idle()
    assert m.loaded_session_ids == [ids[1][0]]
    unsubscribe()
    m.evict_idle()
    assert m.loaded_session_ids == []
    m.close()


def test_bad_eviction_settings_are_refused(store):
    with pytest.raises(ValueError, match="session_idle_s"):
        SessionManager(store, session_idle_s=0)
    with pytest.raises(ValueError, match="max_live_sessions"):
        SessionManager(store, max_live_sessions=0)


def test_the_janitor_evicts_without_being_asked(store):
    clock = Clock()
    m = SessionManager(store, idle_timeout=0.05, clock=clock, session_idle_s=0.04)
    session_id, token = m.create()
    m.get(session_id, token)
    clock.now += 1.0
    evicted = threading.Event()
    for _ in range(500):  # the janitor sweeps every 0.01 s
        if not m.loaded_session_ids:
            evicted.set()
            break
        evicted.wait(0.01)
    assert evicted.is_set()
    m.close()
