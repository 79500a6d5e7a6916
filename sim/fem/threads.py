"""How many CPU threads one solve may use.

A solve runs its element kernels (:func:`sim.fem.kernels.kernel_threads`) and its Pardiso
phases (:func:`sim.fem.linear.solver_threads`) on every core this process may use, unless
the environment says otherwise. Independent solves that run side by side in threads
(:func:`sim.tasks.run_tasks`) each take a share instead: :func:`limited` caps the count for
the calling thread only, so two solves on two cores use one thread each rather than four
threads fighting over two cores.
"""

from __future__ import annotations

import contextlib
import os
import threading

_local = threading.local()


def cores() -> int:
    """The cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def share(count: int) -> int:
    """``count`` threads, capped by the calling thread's :func:`limited` budget if any."""
    budget = getattr(_local, "budget", None)
    return max(1, count if budget is None else min(count, budget))


@contextlib.contextmanager
def limited(count: int):
    """Within this block, solves started by the calling thread use at most ``count``
    threads (>= 1); the previous budget comes back afterwards."""
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"a thread budget must be a positive integer, got {count!r}")
    previous = getattr(_local, "budget", None)
    _local.budget = count
    try:
        yield
    finally:
        _local.budget = previous
