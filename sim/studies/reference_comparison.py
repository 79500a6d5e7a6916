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
    Raises :class:`ForwardSolveError` if the reference model has no equilibrium at any level
    of ``ladder``."""
    from sim.inverse.tongue import tongue_inverse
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
    rest = reference.mesh.nodes[nodes]
    ref_points = node_points(reference.mesh.hexes, nodes)
    target = ref_points.positions(reference.mesh.hexes, ref_result.x)
    inverse = tongue_inverse(
        voxel,
        target,
        points=voxel.voxel.embed(rest),
        muscles=(group,),
        gravity=gravity,
        start=voxel_start,
        options=options,
    )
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
        passive_points=ref_points.positions(reference.mesh.hexes, reference_start),
        reference_points=target,
        inverse=inverse,
        plane=plane,
        plane_origin=origin,
        reference_contour=section_segments(
            *reference_surface(ref_result.x, reference.mesh.hexes), origin, normal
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
) -> ReferenceComparison:
    """Run the comparison for ``groups`` on the voxel model of ``element_volume`` (m^3).
    ``progress(message)`` is called before each group if given."""
    from sim.muscles.model import reference_model, simulate_static, voxel_model

    options = options or InverseOptions()
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise ValueError(f"unknown muscle group(s) {unknown}; use {', '.join(GROUPS)}")
    reference = reference_model()
    voxel = voxel_model(element_volume)
    reference_start = simulate_static(reference, {}, gravity=gravity).x
    voxel_start = simulate_static(voxel, {}, gravity=gravity).x
    results, failed = [], {}
    for g in groups:
        if progress:
            progress(g)
        try:
            results.append(
                compare_group(
                    g,
                    reference,
                    voxel,
                    reference_start=reference_start,
                    voxel_start=voxel_start,
                    gravity=gravity,
                    options=options,
                )
            )
        except ForwardSolveError as exc:
            failed[g] = str(exc)
    return ReferenceComparison(tuple(results), failed, element_volume, gravity, options.tolerance)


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
