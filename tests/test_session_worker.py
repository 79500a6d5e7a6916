"""The session worker: jobs run in order on one thread, report progress and frames, stop at
their next report when cancelled, fail cleanly, and a shared semaphore bounds how many
sessions compute at once; an idle worker's thread ends and restarts on demand."""

from __future__ import annotations

import threading
import time

from app.worker import Job, SessionWorker
from sim.resection.errors import SurfaceSplitError


class Recorder:
    def __init__(self):
        self.events, self.persisted, self.finished = [], [], []
        self.lock = threading.Lock()

    def emit(self, event):
        with self.lock:
            self.events.append(event)

    def persist(self, job):
        self.persisted.append(job.status)

    def done(self, job):
        self.finished.append((job.id, job.status))


def worker(rec: Recorder, slots=None, idle=5.0) -> SessionWorker:
    return SessionWorker(
        "t", rec.persist, rec.done, rec.emit, slots or threading.Semaphore(4), idle
    )


def job(name: str) -> Job:
    return Job(id=name, kind="step", step=name, inputs={})


def test_progress_frames_and_commit_in_order():
    rec = Recorder()
    w = worker(rec)
    committed = []

    def task(progress):
        for i in range(5):
            progress(i / 5, f"part {i}", frame={"i": i})
        j.finish_done(lambda: committed.append(True))

    j = job("a")
    w.submit(j, task)
    assert j.wait(10) and j.status == "done" and committed == [True]
    frames = [e["frame"]["i"] for e in rec.events if e["type"] == "frame"]
    assert frames == [0, 1, 2, 3, 4]
    progress = [e["job"]["progress"] for e in rec.events if e["type"] == "job"]
    assert progress == sorted(progress) and progress[-1] == 1.0
    assert rec.events[-1]["job"]["status"] == "done"
    w.close(5)


def test_cancel_running_and_queued_jobs():
    rec = Recorder()
    w = worker(rec)
    started = threading.Event()
    committed = []

    def endless(progress):
        started.set()
        while True:
            progress(0.5, "working")
            time.sleep(0.005)

    def never(progress):
        committed.append("never")

    a, b = job("a"), job("b")
    w.submit(a, endless)
    w.submit(b, never)
    assert started.wait(10)
    assert b.request_cancel() and a.request_cancel()
    assert a.wait(10) and b.wait(10)
    assert (a.status, b.status) == ("cancelled", "cancelled") and committed == []
    assert not a.request_cancel()  # finished jobs cannot be cancelled
    # a cancel that comes after the last report still prevents the commit
    c = job("c")
    w.submit(c, lambda progress: (c.request_cancel(), c.finish_done(lambda: committed.append(1))))
    assert c.wait(10) and c.status == "cancelled" and committed == []
    w.close(5)


def test_a_cancel_sets_the_stop_event_that_tasks_and_their_parts_see():
    """``progress.stop_event`` (and a session step part's) is the job's cancel event: a task
    that runs a long computation without reports (the suture's time steps) hands it on, and
    a cancel sets it; the task's next check then raises Cancelled."""
    from app.session import _SubProgress
    from app.worker import Cancelled

    rec = Recorder()
    w = worker(rec)
    seen = []

    def long_computation(progress):
        part = _SubProgress(progress, 0.0, 1.0, "suture")
        stop = part.stop_event
        seen.append(stop.is_set())
        j.request_cancel()
        assert stop.wait(5)  # a computation's own loop sees the cancel without reporting
        seen.append(stop.is_set())
        try:
            part.check()
        except Cancelled:
            seen.append("cancelled")
            raise

    j = job("s")
    w.submit(j, long_computation)
    assert j.wait(10) and j.status == "cancelled"
    assert seen == [False, True, "cancelled"]
    w.close(5)


def test_failures_are_reported_and_the_worker_goes_on():
    rec = Recorder()
    w = worker(rec)
    bad, domain, broken, good = job("bad"), job("domain"), job("broken"), job("good")

    def invalid(progress):
        raise ValueError("apex depth must be in [2, 40] mm")

    def split(progress):
        raise SurfaceSplitError("the volume would cut the tongue into 2 pieces")

    def crash(progress):
        raise RuntimeError("boom")

    w.submit(bad, invalid)
    w.submit(domain, split)
    w.submit(broken, crash)
    w.submit(good, lambda progress: good.finish_done(lambda: None))
    for j in (bad, domain, broken, good):
        assert j.wait(10)
    keys = ("status", "error_code", "error", "error_type")
    assert {k: bad.to_dict()[k] for k in keys} == {
        "status": "failed",
        "error_code": "invalid_input",
        "error": "apex depth must be in [2, 40] mm",
        "error_type": None,
    }
    assert {k: domain.to_dict()[k] for k in keys} == {
        "status": "failed",
        "error_code": SurfaceSplitError.code,
        "error": "the volume would cut the tongue into 2 pieces",
        "error_type": None,
    }
    assert {k: broken.to_dict()[k] for k in keys} == {
        "status": "failed",
        "error_code": "internal_error",
        "error": "boom",
        "error_type": "RuntimeError",
    }
    assert {k: good.to_dict()[k] for k in keys} == {
        "status": "done",
        "error_code": None,
        "error": None,
        "error_type": None,
    }
    assert [s for _, s in rec.finished] == ["failed", "failed", "failed", "done"]
    w.close(5)


def test_a_failure_to_record_or_announce_a_job_ends_it_and_the_worker_goes_on():
    """A subscriber that raised on a job's last event (it read an unreadable stored plan)
    killed the worker thread: the request waiting for the job hung, and every later job of
    the session stayed queued. Now the job ends (done stays done: its result was committed;
    one that could not be saved as running fails), and the next jobs run."""
    rec = Recorder()
    emit, persist = rec.emit, rec.persist

    def fragile_emit(event):
        if (
            event["type"] == "job"
            and event["job"]["job_id"] == "a"
            and event["job"]["status"] == "done"
        ):
            raise ValueError("unreadable job row")
        emit(event)

    def fragile_persist(j):
        if j.id == "b" and j.status == "running":
            raise OSError("disk full")
        persist(j)

    w = SessionWorker("t", fragile_persist, rec.done, fragile_emit, threading.Semaphore(4), 5.0)
    a, b, c = job("a"), job("b"), job("c")
    ran = []
    w.submit(a, lambda progress: a.finish_done(lambda: ran.append("a")))
    w.submit(b, lambda progress: ran.append("b"))
    w.submit(c, lambda progress: c.finish_done(lambda: ran.append("c")))
    for j in (a, b, c):
        assert j.wait(10), j.id
    assert (a.status, b.status, c.status) == ("done", "failed", "done")
    assert b.error_code == "internal_error" and "server log" in b.error
    assert ran == ["a", "c"]  # b's task never ran: its start could not be recorded
    # b's end was still announced and booked (a UI waited for it until a reload)
    final = [
        e["job"]["status"] for e in rec.events if e["type"] == "job" and e["job"]["job_id"] == "b"
    ]
    assert final == ["failed"] and ("b", "failed") in rec.finished
    w.close(5)


def test_slots_bound_concurrency_across_sessions():
    slots = threading.Semaphore(2)
    running, peak, lock = [0], [0], threading.Lock()

    def task_for(j):
        def task(progress):
            with lock:
                running[0] += 1
                peak[0] = max(peak[0], running[0])
            time.sleep(0.02)
            with lock:
                running[0] -= 1
            j.finish_done(lambda: None)

        return task

    workers = [worker(Recorder(), slots) for _ in range(6)]
    jobs = []
    for i, w in enumerate(workers):
        for k in range(3):
            j = job(f"{i}-{k}")
            jobs.append(j)
            w.submit(j, task_for(j))
    for j in jobs:
        assert j.wait(20) and j.status == "done"
    assert peak[0] == 2
    for w in workers:
        w.close(5)


def test_idle_thread_ends_and_restarts():
    rec = Recorder()
    w = worker(rec, idle=0.05)
    first = job("first")
    w.submit(first, lambda p: first.finish_done(lambda: None))
    assert first.wait(10)
    deadline = time.monotonic() + 5
    while w.thread_alive:
        assert time.monotonic() < deadline, "idle worker thread did not end"
        time.sleep(0.01)
    second = job("second")
    w.submit(second, lambda p: second.finish_done(lambda: None))
    assert second.wait(10) and second.status == "done"
    w.close(5)


def test_domain_failures_keep_their_own_code_whatever_their_class():
    """A solver that finds no equilibrium or a hole that cannot be closed is a result of the
    plan, not a bug: its code reaches the client; other failures are invalid input or
    internal."""
    from app.worker import INTERNAL_ERROR, INVALID_INPUT, error_code_of
    from sim.fem.dynamics import DynamicSolveError
    from sim.fem.static import StaticSolveError
    from sim.muscles.model import MuscleSolveError
    from sim.suture.close import CloseError
    from sim.suture.targets import WoundError

    assert error_code_of(StaticSolveError("no", 0.5, ())) == ("no_equilibrium", None)
    assert error_code_of(MuscleSolveError("no")) == ("no_equilibrium", None)
    assert error_code_of(DynamicSolveError("no")) == ("time_step_failed", None)
    assert error_code_of(CloseError("no")) == ("hole_not_closed", None)
    assert error_code_of(WoundError("no")) == ("unsuturable_wound", None)
    assert error_code_of(ValueError("bad")) == (INVALID_INPUT, None)
    assert error_code_of(KeyError("x")) == (INTERNAL_ERROR, "KeyError")
