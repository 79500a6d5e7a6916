"""Time-varying excitations and the dynamics they drive.

An :class:`ExcitationSchedule` is a table: a ``time`` column (s, strictly increasing) and one
column per group or bundle name, linearly interpolated in between and held constant outside.
:func:`simulate_schedule` runs implicit-Euler dynamics (:mod:`sim.fem.dynamics`) of a tongue
model under it. Because activation stiffening (1 + 9 a) is a property of the FE model, the FE
model is rebuilt (and the dynamics stream restarted from the current positions and
velocities) whenever the excitations change from one step to the next; constant stretches
run on one stream.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.muscles.model import (
    ExcitationError,
    TongueModel,
    excitation_vector,
    fe_model,
    string_terms,
)


@dataclass(frozen=True)
class ExcitationSchedule:
    """``times`` (T,) s strictly increasing; ``names`` (k,) muscle names; ``values`` (T, k)
    in [0, 1]."""

    times: np.ndarray
    names: tuple[str, ...]
    values: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=float)
        v = np.asarray(self.values, dtype=float)
        if t.ndim != 1 or len(t) == 0:
            raise ExcitationError("an excitation schedule needs at least one time")
        if v.shape != (len(t), len(self.names)):
            raise ExcitationError(
                f"excitation values must be ({len(t)}, {len(self.names)}), got {v.shape}"
            )
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ExcitationError("the time column must be finite and strictly increasing")
        if len(set(self.names)) != len(self.names):
            raise ExcitationError(f"a muscle appears twice in the schedule: {self.names}")

    def at(self, t: float) -> dict[str, float]:
        """Excitations at time ``t`` s (linear interpolation, constant outside)."""
        return {
            n: float(np.interp(t, self.times, self.values[:, k])) for k, n in enumerate(self.names)
        }

    def validate(self, bundle_names: tuple[str, ...]) -> None:
        """Raise :class:`ExcitationError` for unknown names or values outside [0, 1]."""
        for row, t in zip(self.values, self.times, strict=True):
            try:
                excitation_vector(bundle_names, dict(zip(self.names, row, strict=True)))
            except ExcitationError as exc:
                raise ExcitationError(f"at time {t:g} s: {exc}") from None


def read_schedule(path: str | Path) -> ExcitationSchedule:
    """Read a CSV with a ``time`` column (s) and one column per group or bundle."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # (a BOM is no column name)
            rows = list(csv.reader(fh))
    except UnicodeDecodeError:
        raise ExcitationError(f"{path}: not a text (UTF-8) CSV file") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise ExcitationError(f"{path}: empty excitation file")
    header = [c.strip() for c in rows[0]]
    if "" in header:  # e.g. a spreadsheet's trailing comma: every row then ends empty
        raise ExcitationError(
            f"{path}: column {header.index('') + 1} of the header has no name (a trailing "
            "comma?); name every column"
        )
    if "time" not in header:
        raise ExcitationError(f"{path}: no 'time' column (columns: {header})")
    if len(header) < 2:
        raise ExcitationError(f"{path}: no muscle columns besides 'time'")
    body = rows[1:]
    if not body:
        raise ExcitationError(f"{path}: no data rows")
    data = []
    for i, r in enumerate(body, start=2):
        if len(r) != len(header):
            raise ExcitationError(f"{path} line {i}: {len(r)} fields, expected {len(header)}")
        try:
            data.append([float(c) for c in r])
        except ValueError:
            raise ExcitationError(f"{path} line {i}: a field is not a number: {r}") from None
    data = np.array(data)
    ti = header.index("time")
    names = tuple(h for k, h in enumerate(header) if k != ti)
    values = np.delete(data, ti, axis=1)
    try:
        return ExcitationSchedule(data[:, ti], names, values)
    except ExcitationError as exc:
        raise ExcitationError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class ScheduleState:
    """After a step: time ``t`` s, positions ``x`` (N, 3) m, velocities ``v``, the bundle
    ``excitation`` (B,) and the tip position ``tip`` (3,) m."""

    t: float
    x: np.ndarray
    v: np.ndarray
    excitation: np.ndarray
    tip: np.ndarray
    iterations: int


def simulate_schedule(
    model: TongueModel,
    schedule: ExcitationSchedule,
    duration: float,
    gravity: bool = True,
    x0: np.ndarray | None = None,
    options=None,
    device: str | None = None,
    material=None,
) -> Iterator[ScheduleState]:
    """Stream of states of ``model`` driven by ``schedule`` for ``duration`` s from rest (or
    ``x0``), one per time step (``options``: :class:`sim.fem.dynamics.DynamicsOptions`).
    Raises :class:`ExcitationError` before the first step for a bad schedule."""
    from sim.fem.dynamics import DynamicsOptions, simulate
    from sim.fem.loads import Loads

    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration}")
    schedule.validate(model.bundle_names)
    opts = options or DynamicsOptions()
    x = np.array(model.mesh.nodes if x0 is None else x0, dtype=float)
    v = np.zeros_like(x)
    t = 0.0
    steps = int(np.ceil(duration / opts.dt - 1e-9))
    stream, current = None, None
    for k in range(1, steps + 1):
        t1 = k * opts.dt
        u = excitation_vector(model.bundle_names, schedule.at(t1))
        if stream is None or not np.array_equal(u, current):
            fe = fe_model(model, u, gravity, material)
            stream = simulate(
                fe,
                Loads(forces=string_terms(model, u)),
                x0=x,
                v0=v,
                t0=t,
                options=opts,
                device=device,
            )
            current = u
        state = next(stream)
        x, v, t = state.x, state.v, state.t
        yield ScheduleState(t, x, v, u, model.tip_position(x), state.iterations)
