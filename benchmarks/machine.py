"""What the machine was like while a benchmark ran, for its JSON.

The 2-core development machine is a shared virtual machine whose speed changes from day to
day: on 19 December 2026 the same code took about 2.7 times as long as on 18 December (the
test suite 155 → 419 s, a GGP solve 1.9 → 4.8 s, one tangent assembly on one thread 80 → 260
ms), with 5-20 % of the CPU time stolen by the host. A timing from one day can only be set
against another day's with this record beside it:

- ``cpu``: the processor's model name;
- ``probe_s``: the median of five single-threaded sorts of the same 2 million numbers, a
  fixed workload that does not change with this project's code (0.045 s on 19 December);
- ``steal_fraction``: the share of CPU time the host took from this machine while the
  benchmark ran (Linux's ``steal`` in ``/proc/stat``; None where it is not available).

    with Watch() as watch:
        ...  # the timed work
    out["machine_state"] = watch.record()
"""

from __future__ import annotations

import statistics
import time

import numpy as np


def cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def probe_seconds(repeats: int = 5) -> float:
    """Median seconds of one sort of a fixed array of 2 million random numbers."""
    values = np.random.default_rng(0).random(2_000_000)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        np.sort(values, kind="quicksort")
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _cpu_times() -> list[int] | None:
    """The aggregate CPU line of /proc/stat: user, nice, system, idle, iowait, irq, softirq,
    steal, ... in clock ticks."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    return [int(v) for v in fields[1:]]


class Watch:
    """Records the host's steal of CPU time between enter and exit; :meth:`record` then
    probes the speed (after the timed work, so the probe does not slow it)."""

    def __enter__(self) -> Watch:
        self._start = _cpu_times()
        self._end = None
        return self

    def __exit__(self, *exc) -> None:
        self._end = _cpu_times()

    def steal_fraction(self) -> float | None:
        if self._start is None or self._end is None:
            return None
        delta = [b - a for a, b in zip(self._start, self._end, strict=False)]
        busy = sum(delta[:8])  # up to steal: guest time is already counted in user
        return delta[7] / busy if busy > 0 else None

    def record(self) -> dict:
        return {
            "cpu": cpu_model(),
            "probe_s": probe_seconds(),
            "steal_fraction": self.steal_fraction(),
        }
