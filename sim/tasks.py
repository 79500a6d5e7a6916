"""Independent solves side by side on the machine's cores.

One static solve uses its cores poorly: on the 2-core development machine a solve on two
threads ran only 1.4 times as fast as on one (the triangular solves are bound by memory, and
the kernels' and Pardiso's threads wait on each other). Two solves at once, one thread each,
did four GGP and MH solves at 16 mm^3 in 8.1-10.3 s instead of 11.4-14.0 s. So a batch of
solves that do not need each other's results (the maneuvers of one variant, the two fibrosis
extents' chains, the inverse solves of different maneuvers; the muscle groups of the
element-size and reference-comparison studies) runs as :class:`Task` values through
:func:`run_tasks`.

Each task runs in its own thread with an equal share of the cores
(:func:`sim.fem.threads.limited`), so its Pardiso factorisations and kernel launches are
planned for that many threads and its results are the same from run to run, whatever order
the tasks finish in. The task functions must not share mutable state (the FE solves don't:
see :mod:`sim.fem.assembly`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Hashable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

from sim.fem.threads import cores, limited


@dataclass(frozen=True)
class Task:
    """``key``: a name for the result; ``run(results)``: the computation, given the results
    of the tasks in ``after`` (key -> result); ``after``: keys of tasks that must finish
    first."""

    key: Hashable
    run: Callable[[Mapping[Hashable, Any]], Any]
    after: tuple[Hashable, ...] = ()


def solve_workers() -> int:
    """How many solves run at once: ``$GLOSSPLAN_PARALLEL_SOLVES`` (0 or unset: one per core;
    1: one at a time, each on every core)."""
    value = os.environ.get("GLOSSPLAN_PARALLEL_SOLVES", "").strip()
    try:
        count = int(value) if value else 0
    except ValueError:
        raise ValueError(
            f"$GLOSSPLAN_PARALLEL_SOLVES must be a whole number, got {value!r}"
        ) from None
    if count < 0:
        raise ValueError(f"$GLOSSPLAN_PARALLEL_SOLVES must be >= 0, got {count}")
    return count or cores()


def run_tasks(
    tasks: Sequence[Task],
    done: Callable[[Task, Any], None] | None = None,
    workers: int | None = None,
) -> dict[Hashable, Any]:
    """Run every task once the tasks it comes ``after`` have finished; key -> result.

    ``tasks`` must list each task after the ones it needs (ValueError otherwise, before
    anything runs). Up to ``workers`` (default :func:`solve_workers`) run at once, each in a
    thread limited to ``cores() // workers`` threads (at least one). As workers free up, the
    ready task with the longest chain of tasks waiting on it starts first (list scheduling
    by critical path: a task others wait for must not be left to the end), ties in the order
    given. With one worker they run in the order given in the calling thread, on all its
    threads. ``done(task, result)`` is called in the calling thread as each task finishes
    (for progress). If ``done`` or a task raises, no further task starts, the running ones
    finish, and the exception propagates."""
    keys: set[Hashable] = set()
    for t in tasks:
        if t.key in keys:
            raise ValueError(f"two tasks share the key {t.key!r}")
        missing = [k for k in t.after if k not in keys]
        if missing:
            raise ValueError(f"task {t.key!r} comes after {missing!r}, not listed before it")
        keys.add(t.key)
    count = solve_workers() if workers is None else workers
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"workers must be a positive integer, got {count!r}")
    count = min(count, max(len(tasks), 1))
    results: dict[Hashable, Any] = {}
    if count == 1:
        for t in tasks:
            results[t.key] = t.run({k: results[k] for k in t.after})
            if done is not None:
                done(t, results[t.key])
        return results

    budget = max(1, cores() // count)

    def run(t: Task, needs: dict) -> Any:
        with limited(budget):
            return t.run(needs)

    order = {t.key: i for i, t in enumerate(tasks)}
    chain = dict.fromkeys(order, 0)  # the longest chain of tasks that wait on each task
    for t in reversed(tasks):  # (every task that waits on t comes after it)
        for k in t.after:
            chain[k] = max(chain[k], chain[t.key] + 1)
    waiting = sorted(tasks, key=lambda t: (-chain[t.key], order[t.key]))
    running: dict[Future, Task] = {}
    with ThreadPoolExecutor(max_workers=count, thread_name_prefix="glossplan-solve") as pool:
        while waiting or running:
            for t in [t for t in waiting if all(k in results for k in t.after)]:
                if len(running) >= count:
                    break
                waiting.remove(t)
                running[pool.submit(run, t, {k: results[k] for k in t.after})] = t
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in sorted(finished, key=lambda f: order[running[f].key]):
                t = running.pop(future)
                results[t.key] = future.result()  # a task's exception: the pool waits, then
                if done is not None:  # it propagates
                    done(t, results[t.key])
    return results


def serialized(callback: Callable | None) -> Callable | None:
    """``callback`` (e.g. a progress printer) made safe to call from tasks in several threads:
    the calls run one at a time. None stays None."""
    if callback is None:
        return None
    lock = threading.Lock()

    def call(*args, **kwargs):
        with lock:
            return callback(*args, **kwargs)

    return call
