"""The paper's Figure 8: tip displacement of each muscle group at three element sizes.

Each of the 11 groups is activated bilaterally in the voxel model at 16, 39 and 141 mm^3. The
excitation is 50 %, or, if an equilibrium cannot be found at every size, the highest level of a
descending ladder at which all sizes converge ("just below where the model becomes unstable").
The result is the tongue-tip displacement along x and z from the undeformed rest shape (gravity
on, as in the paper, so the gravity sag is included) and, separately, the part due to the
muscle (minus the gravity-only equilibrium of the same mesh).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.reference import GROUPS

ELEMENT_VOLUMES_MM3 = (16.0, 39.0, 141.0)
ACTIVATION_LADDER = (0.5, 0.4, 0.3, 0.2, 0.1)
"""Excitations tried in turn: 50 %, or the highest below instability."""

MM3 = 1e-9


@dataclass(frozen=True)
class ElementSizeRow:
    """One group at one element size. Displacements in m, ``excitation`` in [0, 1]."""

    group: str
    element_volume_mm3: float
    excitation: float
    tip_displacement: np.ndarray  # (3,) from the undeformed rest shape, gravity included
    muscle_displacement: np.ndarray  # (3,) minus the gravity-only equilibrium
    iterations: int


@dataclass(frozen=True)
class ElementSizeStudy:
    rows: tuple[ElementSizeRow, ...]
    gravity: bool
    failed: tuple[str, ...]  # groups with no converged level at every size

    def row(self, group: str, element_volume_mm3: float) -> ElementSizeRow:
        for r in self.rows:
            if r.group == group and r.element_volume_mm3 == element_volume_mm3:
                return r
        raise KeyError(f"no result for {group} at {element_volume_mm3} mm^3")

    def max_difference_mm(self, a_mm3: float, b_mm3: float) -> float:
        """Largest |x| or |z| tip-displacement difference between two sizes, mm."""
        diffs = [
            np.abs(
                self.row(g, a_mm3).tip_displacement[[0, 2]]
                - self.row(g, b_mm3).tip_displacement[[0, 2]]
            ).max()
            for g in {r.group for r in self.rows}
        ]
        return float(max(diffs)) * 1e3 if diffs else float("nan")

    def to_json(self) -> dict:
        sizes = sorted({r.element_volume_mm3 for r in self.rows})
        out = {
            "gravity": self.gravity,
            "failed_groups": list(self.failed),
            "rows": [
                {
                    "group": r.group,
                    "element_volume_mm3": r.element_volume_mm3,
                    "excitation": r.excitation,
                    "tip_dx_mm": float(r.tip_displacement[0] * 1e3),
                    "tip_dz_mm": float(r.tip_displacement[2] * 1e3),
                    "muscle_dx_mm": float(r.muscle_displacement[0] * 1e3),
                    "muscle_dz_mm": float(r.muscle_displacement[2] * 1e3),
                    "newton_iterations": r.iterations,
                }
                for r in self.rows
            ],
        }
        if 16.0 in sizes and 39.0 in sizes:
            out["max_difference_16_39_mm"] = self.max_difference_mm(16.0, 39.0)
        if 16.0 in sizes and 141.0 in sizes:
            out["max_difference_16_141_mm"] = self.max_difference_mm(16.0, 141.0)
        return out


def element_size_study(
    groups: Sequence[str] = GROUPS,
    element_volumes_mm3: Sequence[float] = ELEMENT_VOLUMES_MM3,
    ladder: Sequence[float] = ACTIVATION_LADDER,
    gravity: bool = True,
    progress=None,
    workers: int | None = None,
) -> ElementSizeStudy:
    """Run the study (module docstring). ``progress(message)`` is called per solve if given
    (from the thread that runs it). A level counts as unstable when Newton's load
    continuation needs steps under 1/32. The groups run side by side (``workers``:
    :func:`sim.tasks.run_tasks`); the rows come in the order of ``groups``."""
    from sim.fem.static import NewtonOptions
    from sim.muscles.model import MuscleSolveError, simulate_static, voxel_model
    from sim.tasks import Task, run_tasks, serialized

    options = NewtonOptions(min_load_step=1.0 / 32.0, shift_first=True)  # muscles on

    models = {ev: voxel_model(ev * MM3) for ev in element_volumes_mm3}
    rest, passive = {}, {}
    for ev, m in models.items():
        rest[ev] = m.tip_position(m.mesh.nodes)
        passive[ev] = simulate_static(m, {}, gravity=gravity)
    report = serialized(progress)

    def highest_stable(g: str):
        """(level, {element volume: result}) at the highest level that converges at every
        size, or None."""
        for level in ladder:
            try:
                results = {}
                # coarsest (cheapest) mesh first: an unstable level shows there soonest
                for ev in sorted(models, reverse=True):
                    if report:
                        report(f"{g} at {level:.0%}, {ev:g} mm^3")
                    results[ev] = simulate_static(
                        models[ev],
                        {g: level},
                        gravity=gravity,
                        start=passive[ev].x,
                        options=options,
                    )
            except MuscleSolveError:
                continue
            return level, results
        return None

    tasks = [Task(g, lambda needs, g=g: highest_stable(g)) for g in groups]
    found = run_tasks(tasks, None, workers)
    rows, failed = [], []
    for g in groups:
        if found[g] is None:
            failed.append(g)
            continue
        level, results = found[g]
        for ev in element_volumes_mm3:
            res = results[ev]
            rows.append(
                ElementSizeRow(
                    group=g,
                    element_volume_mm3=float(ev),
                    excitation=float(level),
                    tip_displacement=res.tip - rest[ev],
                    muscle_displacement=res.tip - passive[ev].tip,
                    iterations=res.iterations,
                )
            )
    return ElementSizeStudy(tuple(rows), bool(gravity), tuple(failed))


def write_csv(study: ElementSizeStudy, path: Path) -> None:
    rows = study.to_json()["rows"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["group"])
        w.writeheader()
        w.writerows(rows)


def write_png(study: ElementSizeStudy, path: Path) -> None:
    """Figure 8 layout: tip x (upper) and z (lower) displacement per group, one bar per size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [g for g in GROUPS if any(r.group == g for r in study.rows)]
    sizes = sorted({r.element_volume_mm3 for r in study.rows})
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    width = 0.8 / max(len(sizes), 1)
    xs = np.arange(len(groups))
    for k, ev in enumerate(sizes):
        d = np.array([study.row(g, ev).tip_displacement for g in groups]) * 1e3
        # the paper plots forward protrusion (-x in the model frame) as positive
        axes[0].bar(xs + (k - (len(sizes) - 1) / 2) * width, -d[:, 0], width, label=f"{ev:g} mm³")
        axes[1].bar(xs + (k - (len(sizes) - 1) / 2) * width, d[:, 2], width, label=f"{ev:g} mm³")
    axes[0].set_ylabel("tip forward (+) / back (−), mm")
    axes[1].set_ylabel("tip up (+) / down (−), mm")
    for ax in axes:
        ax.axhline(0, color="k", lw=0.6)
        ax.grid(axis="y", alpha=0.3)
    labels = [f"{g}\n{study.row(g, sizes[0]).excitation:.0%}" for g in groups]
    axes[1].set_xticks(xs, labels)
    axes[0].legend(title="element volume")
    axes[0].set_title(
        "Tongue-tip displacement per muscle group (bilateral), voxel model"
        + (", gravity on" if study.gravity else "")
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
