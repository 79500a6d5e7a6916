"""Independent solves side by side (:mod:`sim.tasks`) and the per-thread budget of solver
and kernel threads (:mod:`sim.fem.threads`): dependencies are honoured, tasks really run at
once, errors stop the batch, bad batches are refused before anything runs, and a thread's
budget caps both thread counts and keeps Pardiso's parked analyses apart by thread count."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import scipy.sparse as sp

from sim.fem import linear, threads
from sim.fem.kernels import kernel_threads
from sim.fem.linear import SparseFactor, solver_threads
from sim.tasks import Task, run_tasks, serialized, solve_workers


def _diamond(log):
    """a -> (b, c) -> d, each result built from its inputs."""

    def step(name, value):
        def run(needs):
            log.append(name)
            return value + sum(needs.values())

        return run

    return [
        Task("a", step("a", 1)),
        Task("b", step("b", 10), after=("a",)),
        Task("c", step("c", 100), after=("a",)),
        Task("d", step("d", 1000), after=("b", "c")),
    ]


@pytest.mark.parametrize("workers", [1, 2, 4])
def test_results_follow_the_dependencies_whatever_the_workers(workers):
    log, seen = [], []
    out = run_tasks(_diamond(log), done=lambda t, r: seen.append(t.key), workers=workers)
    assert out == {"a": 1, "b": 11, "c": 101, "d": 1000 + 11 + 101}
    assert log[0] == "a" and log[-1] == "d" and sorted(log) == ["a", "b", "c", "d"]
    assert sorted(seen) == ["a", "b", "c", "d"] and seen[-1] == "d"


def test_two_workers_run_two_tasks_at_once():
    # each task waits for the other at a barrier: one at a time would time out
    barrier = threading.Barrier(2, timeout=10)
    names = []

    def meet(needs):
        barrier.wait()
        names.append(threading.current_thread().name)
        return True

    out = run_tasks([Task(1, meet), Task(2, meet)], workers=2)
    assert out == {1: True, 2: True}
    assert all(n.startswith("glossplan-solve") for n in names) and len(set(names)) == 2


def test_each_worker_gets_its_share_of_the_cores():
    def counts(needs):
        return solver_threads(), kernel_threads()

    share = max(1, threads.cores() // 2)
    out = run_tasks([Task(i, counts) for i in range(2)], workers=2)
    assert out == {0: (share, share), 1: (share, share)}
    # one worker: the calling thread on all its threads
    alone = run_tasks([Task(0, counts)], workers=1)[0]
    assert alone == (solver_threads(), kernel_threads())


def test_a_failing_task_stops_the_batch_and_its_error_propagates():
    ran = []

    def fail(needs):
        raise RuntimeError("no equilibrium")

    tasks = [
        Task("bad", fail),
        Task("after", lambda needs: ran.append("after"), after=("bad",)),
    ]
    for workers in (1, 2):
        with pytest.raises(RuntimeError, match="no equilibrium"):
            run_tasks(tasks, workers=workers)
    assert ran == []


def test_a_raising_progress_callback_stops_further_tasks():
    ran = []

    class Stop(Exception):
        pass

    def stop(task, result):
        raise Stop

    tasks = [
        Task(i, lambda needs, i=i: ran.append(i), after=(i - 1,) if i else ()) for i in range(4)
    ]
    for workers in (1, 2):
        ran.clear()
        with pytest.raises(Stop):
            run_tasks(tasks, done=stop, workers=workers)
        assert ran == [0]


def test_bad_batches_are_refused_before_anything_runs(monkeypatch):
    ran = []
    task = Task("x", lambda needs: ran.append("x"))
    with pytest.raises(ValueError, match="share the key 'x'"):
        run_tasks([task, task])
    with pytest.raises(ValueError, match=r"comes after \['y'\], not listed before it"):
        run_tasks([task, Task("z", lambda needs: None, after=("y",))])
    with pytest.raises(ValueError, match="not listed before it"):  # listed, but later
        run_tasks([Task("z", lambda needs: None, after=("x",)), task])
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        run_tasks([task], workers=0)
    assert ran == []
    assert run_tasks([]) == {}
    monkeypatch.setenv("GLOSSPLAN_PARALLEL_SOLVES", "two")
    with pytest.raises(ValueError, match="must be a whole number, got 'two'"):
        solve_workers()
    monkeypatch.setenv("GLOSSPLAN_PARALLEL_SOLVES", "-1")
    with pytest.raises(ValueError, match="must be >= 0"):
        solve_workers()
    monkeypatch.setenv("GLOSSPLAN_PARALLEL_SOLVES", "0")
    assert solve_workers() == threads.cores()
    monkeypatch.setenv("GLOSSPLAN_PARALLEL_SOLVES", "3")
    assert solve_workers() == 3


def test_a_budget_caps_both_thread_counts_for_the_calling_thread_only(monkeypatch):
    monkeypatch.setenv("GLOSSPLAN_SOLVER_THREADS", "3")
    monkeypatch.setenv("GLOSSPLAN_KERNEL_THREADS", "3")
    assert (solver_threads(), kernel_threads()) == (3, 3)
    other = []
    with threads.limited(1):
        assert (solver_threads(), kernel_threads()) == (1, 1)
        with threads.limited(2):
            assert (solver_threads(), kernel_threads()) == (2, 2)
        assert solver_threads() == 1
        worker = threading.Thread(target=lambda: other.append(solver_threads()))
        worker.start()
        worker.join()
    assert other == [3]  # another thread has no budget
    assert (solver_threads(), kernel_threads()) == (3, 3)
    with threads.limited(8):  # a budget never raises a count
        assert solver_threads() == 3
    for bad in (0, -1, 1.5, None):
        with pytest.raises(ValueError, match="positive integer"):
            with threads.limited(bad):
                pass
    assert solver_threads() == 3


def _laplacian(n):
    """An SPD 3-D grid Laplacian (n^3 unknowns) plus a small diagonal."""
    d = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    eye = sp.identity(n)
    lap = sp.kron(sp.kron(d, eye), eye) + sp.kron(sp.kron(eye, d), eye)
    lap = lap + sp.kron(sp.kron(eye, eye), d)
    return (lap + 0.1 * sp.identity(n**3)).tocsr()


def test_parked_analyses_are_kept_apart_by_thread_count(monkeypatch):
    monkeypatch.setenv("GLOSSPLAN_SOLVER_THREADS", "2")
    linear._analyses.clear()  # noqa: SLF001 - start with no parked analysis
    A = _laplacian(7)
    b = np.arange(A.shape[0], dtype=float)
    with SparseFactor() as f:
        f.factorize(A)
        x2 = f.solve(b)
    assert f.analyses == 1
    with SparseFactor() as again:  # the parked analysis for two threads serves it
        again.factorize(A)
    assert again.analyses == 0
    with threads.limited(1), SparseFactor() as one:  # planned anew for one thread
        one.factorize(A)
        x1 = one.solve(b)
        assert one._active.threads == 1  # noqa: SLF001 - the plan's thread count
    assert one.analyses == 1
    np.testing.assert_allclose(x1, x2, rtol=0, atol=1e-9 * np.linalg.norm(x2))
    np.testing.assert_allclose(A @ x1, b, rtol=0, atol=1e-9 * np.linalg.norm(b))


def test_a_serialized_callback_runs_one_call_at_a_time():
    inside, seen = [], []

    def report(message):
        inside.append(message)
        seen.append(len(inside))  # how many calls were inside at once
        threading.Event().wait(0.005)
        inside.remove(message)

    call = serialized(report)
    workers = [threading.Thread(target=call, args=(i,)) for i in range(8)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert seen == [1] * 8
    assert serialized(None) is None


def test_a_task_that_others_wait_for_starts_first():
    # A, B, C are independent; D heads a chain D -> E -> F listed after them. Started in
    # list order, two workers would leave the chain to the end; by critical path D starts
    # in the first pair.
    started, lock = [], threading.Lock()

    def note(key):
        def run(needs):
            with lock:
                started.append(key)
            return key

        return run

    tasks = [Task(k, note(k)) for k in "ABC"] + [
        Task("D", note("D")),
        Task("E", note("E"), after=("D",)),
        Task("F", note("F"), after=("E",)),
    ]
    out = run_tasks(tasks, workers=2)
    assert out == {k: k for k in "ABCDEF"}
    assert set(started[:2]) == {"A", "D"}, started
    assert started.index("E") > started.index("D") and started.index("F") > started.index("E")
    started.clear()
    run_tasks(tasks, workers=1)  # one worker: the order given
    assert started == list("ABCDEF")
