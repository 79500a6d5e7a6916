"""The paper's Figure 7: each muscle of the voxel model against the reference string-muscle model.

For every muscle group: the group is activated bilaterally at 50 % in the reference model (the
Buchaillard hex mesh with string muscles; if that equilibrium cannot be found, at the highest
level of a descending ladder that converges: "just below instability") and the tracked points
are recorded: the tongue tip, or for TRANS and VERT, which mainly change the width, two lateral
points. Inverse simulation on the voxel model, with only that group as the control (both
sides with one excitation, as in the reference), then brings the same material points (the
reference points' rest positions embedded in the voxel mesh) to the recorded positions. The
residual distance and the deformed mid-sagittal (tip) or coronal (lateral points) contours of
both models are the result.

Lateral points: in the coronal slab of +-5 mm about the mean x of the group's element
centroids, the left reference boundary node whose width coordinate y the group changes most,
and its mirror node on the right.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from sim.hexmesh import EmbeddedPoints, HexMesh
from sim.inverse import ForwardSolveError, InverseOptions, InverseResult
from sim.reference import GROUPS, ReferenceModel, load_reference
from sim.surface import boundary_shell

LATERAL_GROUPS = ("TRANS", "VERT")
"""Groups tracked by two lateral points instead of the tip."""

ACTIVATION_LADDER = (0.5, 0.4, 0.3, 0.2, 0.1)
"""Reference excitations tried in turn: 50 %, or the highest below instability."""

CORONAL_SLAB = 5e-3
"""Half-width (m) of the slab in which the lateral points are chosen."""

MIN_LOAD_STEP = 1.0 / 32.0
"""Smallest load step of the inverse's forward solves here: a muscle that moves the tip tens
of millimetres (SL) needs a fine ramp, which the planner's trial settings
(:func:`sim.inverse.tongue.trial_newton_options`, steps no smaller than 1/2) give up on and
would report as "unstable beyond". 1/32 is where the element-size study, too, calls a level
unstable."""


def lateral_nodes(ref: ReferenceModel, group: str, x: np.ndarray) -> tuple[int, int]:
    """The two lateral reference nodes tracked for ``group``: in the coronal slab of
    +-:data:`CORONAL_SLAB` about the mean x of the group's element centroids, the left
    (y < 0) boundary node whose y changes most between rest and the deformed positions ``x``
    (N, 3), and its mirror node on the right."""
    mesh = HexMesh(ref.nodes[: ref.tissue_node_count], ref.hexes)
    elements = np.concatenate([m.elements for m in ref.bundles_of(group)])
    xc = mesh.centroids()[elements, 0].mean()
    boundary = np.unique(mesh.boundary_quads())
    rest = mesh.nodes
    left = boundary[(np.abs(rest[boundary, 0] - xc) <= CORONAL_SLAB) & (rest[boundary, 1] < 0)]
    if left.size == 0:
        raise ValueError(f"no boundary nodes within {CORONAL_SLAB * 1e3} mm of x = {xc:.4f} m")
    i = int(left[np.argmax(np.abs(x[left, 1] - rest[left, 1]))])
    mirror = rest[i] * np.array([1.0, -1.0, 1.0])
    j = int(np.argmin(np.linalg.norm(rest - mirror, axis=1)))
    return i, j


def tracked_nodes(ref: ReferenceModel, group: str, x: np.ndarray) -> np.ndarray:
    """(P,) int: reference nodes tracked for ``group`` with the reference equilibrium ``x``
    (N, 3): the tip, or for TRANS and VERT the two lateral nodes."""
    if group in LATERAL_GROUPS:
        return np.array(lateral_nodes(ref, group, x))
    return np.array([ref.named_nodes["tip"]])


def node_points(hexes: np.ndarray, nodes: Sequence[int]) -> EmbeddedPoints:
    """Mesh nodes as embedded points (weight 1 on the node in one element holding it)."""
    element, weights = [], []
    for n in nodes:
        e = int(np.flatnonzero((hexes == n).any(axis=1))[0])
        element.append(e)
        weights.append((hexes[e] == n).astype(float))
    return EmbeddedPoints(np.array(element), np.array(weights))


def section_segments(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, normal: np.ndarray
) -> np.ndarray:
    """(S, 2, 3) float: the segments where the plane cuts the triangle surface, m."""
    return trimesh.intersections.mesh_plane(
        trimesh.Trimesh(vertices, faces, process=False), normal, origin
    )


def reference_surface(x: np.ndarray, hexes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of the reference hex mesh's outer shell at nodal positions ``x``."""
    shell = boundary_shell(HexMesh(x, hexes))
    return np.asarray(shell.vertices), np.asarray(shell.faces)


@dataclass(frozen=True)
class GroupComparison:
    """One muscle group of the comparison (m, SI).

    ``reference_excitation``: the level used in the reference model. ``reference_points``
    (P, 3): tracked points at the reference equilibrium; ``rest_points`` (P, 3): their rest
    positions; ``passive_points`` (P, 3): their positions in the reference model's passive
    (gravity-only) equilibrium. ``inverse``: the voxel-model inverse simulation. ``plane``:
    ``"sagittal"`` or ``"coronal"``; ``plane_origin`` (3,). ``reference_contour``,
    ``voxel_contour``, ``rest_contour``: (S, 2, 3) section segments of the deformed surfaces
    (and of the reference rest surface).
    """

    group: str
    reference_excitation: float
    rest_points: np.ndarray
    passive_points: np.ndarray
    reference_points: np.ndarray
    inverse: InverseResult
    plane: str
    plane_origin: np.ndarray
    reference_contour: np.ndarray
    voxel_contour: np.ndarray
    rest_contour: np.ndarray

    @property
    def residual(self) -> float:
        return self.inverse.residual

    @property
    def reference_displacement(self) -> float:
        """Largest displacement of a tracked point that the muscle causes in the reference
        model (from its passive equilibrium), m."""
        return float(np.max(np.linalg.norm(self.reference_points - self.passive_points, axis=1)))


@dataclass(frozen=True)
class ReferenceComparison:
    """The whole comparison: one :class:`GroupComparison` per group that could be compared,
    and the groups that could not (group -> reason)."""

    results: tuple[GroupComparison, ...]
    failed: dict[str, str]
    element_volume: float
    gravity: bool
    tolerance: float

    def to_json(self) -> dict:
        return {
            "element_volume_mm3": self.element_volume * 1e9,
            "gravity": self.gravity,
            "groups": [
                {
                    "group": r.group,
                    "tracked": "lateral points" if r.plane == "coronal" else "tip",
                    "reference_excitation": r.reference_excitation,
                    "reference_displacement_mm": r.reference_displacement * 1e3,
                    "residual_mm": r.residual * 1e3,
                    "within_1mm": r.residual <= 1e-3,
                    **{k: v for k, v in r.inverse.to_json().items() if k != "residual_mm"},
                }
                for r in self.results
            ],
            "failed": dict(self.failed),
            "max_residual_mm": max((r.residual * 1e3 for r in self.results), default=None),
            "all_within_1mm": bool(self.results)
            and not self.failed
            and all(r.residual <= 1e-3 for r in self.results),
        }


@dataclass(frozen=True)
class ReferenceResponse:
    """The reference model's response to one group (m): ``excitation`` the level used,
    ``nodes`` (P,) the tracked reference nodes, ``rest``/``passive``/``reached`` (P, 3) their
    rest positions, passive equilibrium and equilibrium with the group excited, ``x`` (N, 3)
    that equilibrium."""

    group: str
    excitation: float
    nodes: np.ndarray
    rest: np.ndarray
    passive: np.ndarray
    reached: np.ndarray
    x: np.ndarray

    @property
    def displacement(self) -> np.ndarray:
        """(P, 3) m: what the muscle moves the tracked points from the passive equilibrium."""
        return self.reached - self.passive


def reference_response(
    group: str,
    reference,
    *,
    reference_start: np.ndarray,
    gravity: bool = True,
    ladder: Sequence[float] = ACTIVATION_LADDER,
) -> ReferenceResponse:
    """The group at 50 % (or the highest level of ``ladder`` with an equilibrium) in the
    reference model, started from its passive equilibrium ``reference_start``. Raises
    :class:`ForwardSolveError` if there is none at any level."""
    from sim.muscles.model import MuscleSolveError, simulate_static

    solved = None
    for level in ladder:
        try:
            solved = (
                level,
                simulate_static(reference, {group: level}, gravity=gravity, start=reference_start),
            )
            break
        except MuscleSolveError:
            continue
    if solved is None:
        raise ForwardSolveError(
            f"reference model: no equilibrium for {group} at any of {list(ladder)}"
        )
    level, ref_result = solved
    nodes = tracked_nodes(load_reference(), group, ref_result.x)
    points = node_points(reference.mesh.hexes, nodes)
    return ReferenceResponse(
        group=group,
        excitation=float(level),
        nodes=nodes,
        rest=reference.mesh.nodes[nodes],
        passive=points.positions(reference.mesh.hexes, reference_start),
        reached=points.positions(reference.mesh.hexes, ref_result.x),
        x=ref_result.x,
    )


def compare_group(
    group: str,
    reference,
    voxel,
    *,
    reference_start: np.ndarray,
    voxel_start: np.ndarray,
    gravity: bool = True,
    ladder: Sequence[float] = ACTIVATION_LADDER,
    options: InverseOptions | None = None,
) -> GroupComparison:
    """Compare one group (module docstring). ``reference``/``voxel``: the two
    :class:`~sim.muscles.model.TongueModel` values; ``*_start``: their passive equilibria.
    The inverse simulation starts at the reference excitation (a start near the answer when
    the element stress is calibrated; the bounded least squares moves it as far as needed).
    Raises :class:`ForwardSolveError` if the reference model has no equilibrium at any level
    of ``ladder``."""
    from sim.fem.static import NewtonOptions
    from sim.inverse.tongue import tongue_inverse

    resp = reference_response(
        group, reference, reference_start=reference_start, gravity=gravity, ladder=ladder
    )
    level, rest, target = resp.excitation, resp.rest, resp.reached

    def inverse_from(initial):
        return tongue_inverse(
            voxel,
            target,
            points=voxel.voxel.embed(rest),
            muscles=(group,),
            gravity=gravity,
            start=voxel_start,
            initial=initial,
            options=options,
            newton=NewtonOptions(min_load_step=MIN_LOAD_STEP),
        )

    try:
        inverse = inverse_from({group: level})
    except ForwardSolveError:  # no equilibrium reached in one go from the passive state
        inverse = inverse_from(None)
    if group in LATERAL_GROUPS:
        plane, origin, normal = (
            "coronal",
            np.array([target[:, 0].mean(), 0, 0]),
            np.array([1.0, 0, 0]),
        )
    else:
        plane, origin, normal = "sagittal", np.zeros(3), np.array([0, 1.0, 0])
    vm = voxel.voxel
    voxel_surface = vm.surface_embedding.positions(vm.mesh.hexes, inverse.state.x)
    return GroupComparison(
        group=group,
        reference_excitation=float(level),
        rest_points=rest,
        passive_points=resp.passive,
        reference_points=target,
        inverse=inverse,
        plane=plane,
        plane_origin=origin,
        reference_contour=section_segments(
            *reference_surface(resp.x, reference.mesh.hexes), origin, normal
        ),
        voxel_contour=section_segments(voxel_surface, vm.surface_faces, origin, normal),
        rest_contour=section_segments(
            *reference_surface(reference.mesh.nodes, reference.mesh.hexes), origin, normal
        ),
    )


def reference_comparison(
    groups: Sequence[str] = GROUPS,
    element_volume: float = 16e-9,
    *,
    gravity: bool = True,
    options: InverseOptions | None = None,
    progress=None,
    workers: int | None = None,
) -> ReferenceComparison:
    """Run the comparison for ``groups`` on the voxel model of ``element_volume`` (m^3).
    ``progress(message)`` is called before each group if given (from the thread that runs
    it). The groups run side by side (``workers``: :func:`sim.tasks.run_tasks`); the results
    come in the order of ``groups``."""
    from sim.muscles.model import reference_model, simulate_static, voxel_model
    from sim.tasks import Task, run_tasks, serialized

    options = options or InverseOptions()
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise ValueError(f"unknown muscle group(s) {unknown}; use {', '.join(GROUPS)}")
    reference = reference_model()
    voxel = voxel_model(element_volume)
    reference_start = simulate_static(reference, {}, gravity=gravity).x
    voxel_start = simulate_static(voxel, {}, gravity=gravity).x
    report = serialized(progress)

    def compare(g: str):
        """(the group's comparison, None) or (None, why it failed)."""
        if report:
            report(g)
        try:
            return compare_group(
                g,
                reference,
                voxel,
                reference_start=reference_start,
                voxel_start=voxel_start,
                gravity=gravity,
                options=options,
            ), None
        except ForwardSolveError as exc:
            return None, str(exc)

    found = run_tasks([Task(g, lambda needs, g=g: compare(g)) for g in groups], None, workers)
    results = [found[g][0] for g in groups if found[g][0] is not None]
    failed = {g: found[g][1] for g in groups if found[g][0] is None}
    return ReferenceComparison(tuple(results), failed, element_volume, gravity, options.tolerance)


CALIBRATION_FACTOR_BOUNDS = (0.05, 50.0)
"""Smallest and largest factor on a group's equal-work stress."""

CALIBRATION_TOLERANCE = 0.03
"""Relative error of the along-reference displacement component at which a group is matched."""

CALIBRATION_MAX_SOLVES = 6
"""Forward solves per group and sweep."""

MAX_LOG_STEP = np.log(8.0)
"""Largest change of log(factor) in one secant step."""


@dataclass(frozen=True)
class GroupCalibration:
    """One group's response calibration (m, SI; :mod:`sim.muscles.calibration`, step 2).

    ``factor``: k_g on the equal-work stress. ``excitation``: the reference level both models
    were excited at. ``reference_displacement``/``voxel_displacement`` (P, 3): the tracked
    points' displacements from each model's passive equilibrium at that level (the voxel one
    with ``factor``). ``status``: ``"matched"``, ``"saturated"`` (more stress moves the points
    no further along the reference displacement: the closest found), ``"unstable above"`` (no
    equilibrium with more stress), ``"opposite direction"`` (the voxel muscle has no component
    along the reference displacement; equal-work factor kept), ``"solve limit"`` or
    ``"string muscle"`` (not an element muscle in the voxel model). ``solves``: forward solves.
    """

    group: str
    factor: float
    excitation: float
    reference_displacement: np.ndarray
    voxel_displacement: np.ndarray
    status: str
    solves: int

    @property
    def ratio(self) -> float:
        """Voxel displacement component along the reference displacement, over its length."""
        return _along_ratio(self.voxel_displacement, self.reference_displacement)

    @property
    def mismatch(self) -> float:
        """Largest distance between the two models' displacements of a tracked point, m."""
        d = self.voxel_displacement - self.reference_displacement
        return float(np.max(np.linalg.norm(d, axis=1)))

    def to_json(self) -> dict:
        """Millimetres at the edge; the voxel values are null for a string muscle."""
        solved = bool(np.all(np.isfinite(self.voxel_displacement)))
        return {
            "factor": self.factor,
            "status": self.status,
            "reference_excitation": self.excitation,
            "tracked": "lateral points" if self.group in LATERAL_GROUPS else "tip",
            "reference_displacement_mm": (self.reference_displacement * 1e3).round(3).tolist(),
            "voxel_displacement_mm": (self.voxel_displacement * 1e3).round(3).tolist()
            if solved
            else None,
            "along_ratio": round(self.ratio, 4) if solved else None,
            "displacement_mismatch_mm": round(self.mismatch * 1e3, 3) if solved else None,
            "solves": self.solves,
        }


def _along_ratio(d: np.ndarray, d_ref: np.ndarray) -> float:
    r = np.ravel(d_ref)
    return float(np.ravel(d) @ r) / max(float(r @ r), 1e-300)


def calibrate_group(
    response: ReferenceResponse,
    voxel,
    equal_work: np.ndarray,
    factors: dict[str, float],
    *,
    voxel_passive: np.ndarray,
    gravity: bool = True,
    tolerance: float = CALIBRATION_TOLERANCE,
    max_solves: int = CALIBRATION_MAX_SOLVES,
) -> GroupCalibration:
    """The factor of ``response.group`` that makes the voxel model's displacement at the
    reference excitation have the reference's component along the reference displacement
    (relative error ``tolerance``), the other groups keeping ``factors``. Secant steps on
    log(factor) from ``factors[group]`` (default 1), the first one assuming displacement
    proportional to stress; ``voxel_passive``: the voxel model's passive equilibrium, the start
    of every solve and the origin of its displacements."""
    from sim.muscles.calibration import scaled_sigma_max
    from sim.muscles.model import (
        STRING_BUNDLES_VOXEL,
        MuscleSolveError,
        bundle_group,
        simulate_static,
    )

    g, level = response.group, response.excitation
    d_ref = response.displacement
    bundles = [b for b in voxel.bundle_names if bundle_group(b) == g]
    hexes = voxel.mesh.hexes
    points = voxel.voxel.embed(response.rest)
    y0 = points.positions(hexes, voxel_passive)
    k0 = float(factors.get(g, 1.0))
    lo, hi = np.log(CALIBRATION_FACTOR_BOUNDS[0]), np.log(CALIBRATION_FACTOR_BOUNDS[1])
    solves = 0

    def evaluate(s: float):
        nonlocal solves
        solves += 1
        sig = scaled_sigma_max(equal_work, voxel.bundle_names, {**factors, g: float(np.exp(s))})
        model = voxel.with_sigma_max(sig)
        try:
            x = simulate_static(model, {g: level}, gravity=gravity, start=voxel_passive).x
        except MuscleSolveError:
            return None
        return points.positions(hexes, x) - y0

    def result(s, d, status):
        return GroupCalibration(g, float(np.exp(s)), level, d_ref, d, status, solves)

    s0 = float(np.log(k0))
    if all(b in STRING_BUNDLES_VOXEL for b in bundles):  # no element stress to calibrate
        return result(s0, np.full_like(d_ref, np.nan), "string muscle")
    d0 = evaluate(s0)
    if d0 is None:
        raise ForwardSolveError(f"voxel model: no equilibrium for {g} at {level} (factor {k0})")
    r0 = _along_ratio(d0, d_ref)
    if r0 <= 0:
        return result(s0, d0, "opposite direction")
    best = (abs(np.log(r0)), s0, d0)
    good = (s0, np.log(r0))
    s1 = float(np.clip(s0 - np.clip(np.log(r0), -MAX_LOG_STEP, MAX_LOG_STEP), lo, hi))
    status = "solve limit"
    while abs(good[1]) > np.log1p(tolerance):
        if solves >= max_solves or s1 == good[0]:
            status = "saturated" if s1 == good[0] else status
            break
        d1 = evaluate(s1)
        if d1 is None:  # no equilibrium this strong: halve the step back towards the last good
            s1 = 0.5 * (s1 + good[0])
            status = "unstable above"
            continue
        r1 = _along_ratio(d1, d_ref)
        if r1 <= 0:
            s1 = 0.5 * (s1 + good[0])
            continue
        g1 = float(np.log(r1))
        if abs(g1) < best[0]:
            best = (abs(g1), s1, d1)
        slope = (g1 - good[1]) / (s1 - good[0])
        if slope < 0.05:  # more stress hardly moves the points further along the reference
            status = "saturated"
            break
        step = float(np.clip(-g1 / slope, -MAX_LOG_STEP, MAX_LOG_STEP))
        good = (s1, g1)
        s1 = float(np.clip(s1 + step, lo, hi))
    else:
        status = "matched"
    return result(best[1], best[2], status)


def calibrate_muscles(
    element_volume: float = 16e-9,
    groups: Sequence[str] = GROUPS,
    *,
    sweeps: int = 2,
    initial_factors: dict[str, float] | None = None,
    gravity: bool = True,
    progress=None,
):
    """The response calibration (:mod:`sim.muscles.calibration`, step 2) on the built-in
    voxel model of ``element_volume`` m^3: ``sweeps`` Gauss-Seidel sweeps of
    :func:`calibrate_group` over ``groups``, from ``initial_factors`` (default 1: equal work).
    Returns the :class:`~sim.muscles.calibration.MuscleCalibration` and the last
    :class:`GroupCalibration` of each group. ``progress(message)`` before each group."""
    from sim.muscles.calibration import MuscleCalibration, scaled_sigma_max
    from sim.muscles.model import (
        equal_work_sigma_max,
        reference_model,
        simulate_static,
        voxel_model,
    )

    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise ValueError(f"unknown muscle group(s) {unknown}; use {', '.join(GROUPS)}")
    if sweeps < 1:
        raise ValueError(f"sweeps must be at least 1, got {sweeps}")
    reference = reference_model()
    reference_start = simulate_static(reference, {}, gravity=gravity).x
    responses = {
        g: reference_response(g, reference, reference_start=reference_start, gravity=gravity)
        for g in groups
    }
    equal_work = equal_work_sigma_max()
    base = voxel_model(element_volume)
    names = base.bundle_names
    factors = {g: float(k) for g, k in (initial_factors or {}).items() if g in GROUPS}
    results: dict[str, GroupCalibration] = {}
    passive = None
    for sweep in range(sweeps):
        model = base.with_sigma_max(scaled_sigma_max(equal_work, names, factors))
        passive = simulate_static(model, {}, gravity=gravity, start=passive).x
        for g in groups:
            if progress:
                progress(f"sweep {sweep + 1}/{sweeps}: {g}")
            results[g] = calibrate_group(
                responses[g], model, equal_work, factors, voxel_passive=passive, gravity=gravity
            )
            factors[g] = results[g].factor
            model = base.with_sigma_max(scaled_sigma_max(equal_work, names, factors))
    method = (
        f"equal work x one factor per group, matched to the reference model's response at "
        f"the reference excitation ({sweeps} Gauss-Seidel sweep(s) of secant steps on "
        f"log(factor), relative tolerance {CALIBRATION_TOLERANCE:g}, gravity "
        f"{'on' if gravity else 'off'}): sim.studies.reference_comparison.calibrate_muscles"
    )
    calibration = MuscleCalibration(
        bundle_names=names,
        sigma_max=scaled_sigma_max(equal_work, names, factors),
        equal_work=equal_work,
        factors=dict(factors),
        element_volume=float(element_volume),
        method=method,
        groups={g: r.to_json() for g, r in results.items()},
    )
    return calibration, results


def write_outputs(study: ReferenceComparison, out: Path) -> list[Path]:
    """``reference_comparison.csv``, ``reference_comparison.json`` and one
    ``contours_<GROUP>.png`` per group in folder ``out``; returns the paths written."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "reference_comparison.csv", out / "reference_comparison.json"]
    write_csv(study.results, paths[0], study.tolerance)
    paths[1].write_text(json.dumps(study.to_json(), indent=2), encoding="utf-8")
    for r in study.results:
        paths.append(out / f"contours_{r.group}.png")
        plot_group(r, paths[-1])
    return paths


def write_csv(results: Sequence[GroupComparison], path: Path, tolerance: float) -> None:
    """One row per group: residual distance and everything needed to read it (mm)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "group",
                "tracked",
                "reference_excitation",
                "reference_displacement_mm",
                "residual_mm",
                "within_1mm",
                "reachable",
                "status",
                "voxel_excitations",
                "iterations",
                "seconds",
            ]
        )
        for r in results:
            w.writerow(
                [
                    r.group,
                    "lateral points" if r.plane == "coronal" else "tip",
                    f"{r.reference_excitation:.2f}",
                    f"{r.reference_displacement * 1e3:.3f}",
                    f"{r.residual * 1e3:.3f}",
                    r.residual <= 1e-3,
                    r.inverse.residual <= tolerance,
                    r.inverse.status,
                    " ".join(f"{k}={v:.4f}" for k, v in r.inverse.excitations.items()),
                    r.inverse.iterations,
                    f"{r.inverse.seconds:.2f}",
                ]
            )


def plot_group(r: GroupComparison, path: Path) -> None:
    """The deformed contours of both models in the group's plane, overlaid (PNG, mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    axes = (0, 2) if r.plane == "sagittal" else (1, 2)
    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    for segs, style in (
        (r.rest_contour, dict(colors="0.75", linewidths=0.8, label="rest (reference)")),
        (
            r.reference_contour,
            dict(
                colors="tab:blue",
                linewidths=1.4,
                linestyles="dotted",
                label="reference, string muscles",
            ),
        ),
        (r.voxel_contour, dict(colors="tab:red", linewidths=1.2, label="voxel model, inverse")),
    ):
        if len(segs):
            ax.add_collection(LineCollection(segs[:, :, axes] * 1e3, **style))
    ax.plot(
        *(r.reference_points[:, axes].T * 1e3),
        "o",
        mfc="none",
        mec="tab:blue",
        label="reference points (target)",
    )
    ax.plot(
        *(r.inverse.positions[:, axes].T * 1e3), "x", color="tab:red", label="voxel points reached"
    )
    ax.autoscale()
    ax.set_aspect("equal")
    names = ("x (mm, posterior +)", "y (mm, right +)", "z (mm, up +)")
    ax.set_xlabel(names[axes[0]])
    ax.set_ylabel(names[axes[1]])
    ex = ", ".join(f"{k} {v:.2f}" for k, v in r.inverse.excitations.items())
    ax.set_title(
        f"{r.group}: reference at {r.reference_excitation:.0%}, {r.plane} plane\n"
        f"residual {r.residual * 1e3:.2f} mm ({ex})",
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
