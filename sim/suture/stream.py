"""Virtual suturing as a stream of frames (paper, "Virtual suturing", Figure 6).

Stage 1 (``"pull"``): point forces at the border ring Pv(i) and the halfway ring Phw(i),
embedded in the FE mesh of the resected tongue, pull both walls towards their targets on the
virtual plane (:mod:`sim.suture.targets`, :mod:`sim.suture.forces`) while the wound walls
collide as surfaces (:mod:`sim.suture.collision`); implicit Euler steps
(:func:`sim.fem.dynamics.simulate`) until every point is within ``params.target_tolerance``
of its target, the walls touch (a contact sample within ``params.contact_thickness`` of the
other wall) or ``params.pull_steps`` steps have run. Once the walls touch, the contact holds
them apart where they meet and the forces only press them together, and the knots of stage 2
close the rest: for the ~2 cm lateral-border resection at 16 mm^3 the first step brings the
farthest point from 5.6 to 1.8 mm and leaves the walls touching; three more steps took it
only to 1.5 mm, at 7-13 Newton iterations each on the contact's onset (25 s, then a step
that did not converge), for the same sutured surface (gap 0.10 against 0.13 mm, no
self-intersection, the same volume). The voxels that hold the wound walls are partly empty,
so their stiffness is scaled down (``params.wound_element_scale``).

Stage 2 (``"settle"``): the closest pairs of rim points of the two edges are tied by virtual
knots (:mod:`sim.suture.knots`, tightened over the first half of the stage), the point forces
are released and the tissue settles for ``params.settle_seconds`` under gravity and the
knots alone. The wall contact is not evaluated in this stage: the knots hold the edges
together and the walls are removed when the hole is closed, and the contact term costs most
of a step's time.

Then (``params.unload_gravity``, on by default) the settled tissue is relieved of gravity: a
static solve with the knots alone and no gravity, from the settled state, gives the shape
that the post-op model takes as stress-free. The post-op model is built from the sutured
shape as if it carried no load, and then sags under gravity again, so the settled shape
itself (the paper's method, ``unload_gravity=False``) would count gravity twice. Measured by
a null surgery (the pre-op tongue's own gravity-settled shape re-meshed as a post-op model,
no tissue removed; ``benchmarks/null_surgery.py``): at 16 mm^3 that alone changes the travel
of the six maneuvers by +2 % (forward) to -29 % (up) (20 December 2026). With the unloading,
the ~2 cm patient case's post-op model without fibrosis moves within 8 % of the pre-op model
in every maneuver (it lost 10-24 % before, 17 December, as straight-line displacements).

Then the remaining hole is closed (:mod:`sim.suture.close`), the muscle field is carried along
(:mod:`sim.suture.field`) and the FE mesh is discarded.

The rest state, with the forces about to act, and then each step yield a
:class:`SutureFrame` (surface vertices, the point forces and targets for display,
progress); the last item is the :class:`SutureResult`. Setting ``stop_event``, or
simply no longer iterating, cancels the suture: the generator then ends without a result.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from sim.fem.dynamics import DynamicSolveError, DynamicsOptions, simulate_adaptive
from sim.fem.loads import Loads, ScaledForce
from sim.fem.model import FEModel
from sim.fem.static import StaticSolveError, solve_static
from sim.muscle_field import MuscleField
from sim.suture.close import close_wound
from sim.suture.collision import WallContact, face_samples, sample_combinations
from sim.suture.embedded import embedded_points
from sim.suture.field import deformed_field
from sim.suture.forces import PointForces
from sim.suture.knots import Knots, closest_pairs
from sim.suture.rim import max_gap, rim_loops, split_loop
from sim.suture.targets import WoundError, ring_targets, suture_plane
from sim.voxel import VoxelMesh


@dataclass(frozen=True)
class SutureParams:
    """Suture settings (SI units).

    ``force_magnitude`` N per point force (the paper's adjustable force); ``decay_length`` m:
    the forces fall off exponentially within this distance of their targets.
    ``contact_stiffness`` N/m per colliding sample pair, ``contact_thickness`` m (gap the
    walls keep), ``contact_softness`` m (width of the smoothed onset), ``contact_spacing`` m
    between wall samples. ``knot_stiffness`` N/m per knot.
    ``time_step`` s; ``pull_steps`` the most stage-1 steps; ``target_tolerance`` m;
    ``settle_seconds`` of stage 2 with ``settle_time_step`` s; ``gravity`` on or off;
    ``bulk_modulus`` Pa of the suture FE model (None: the solver's default);
    ``unload_gravity``: after settling, relieve the tissue of gravity (module docstring)
    before the surface is closed, so that the post-op model does not count gravity twice
    (False: the paper's method).
    ``wound_element_scale``: stiffness multiplier of the elements that hold the wound walls.
    Those voxels are partly empty (their centroid is in tissue, the rest of the cell lies in
    the resected gap), so closing the gap compresses them; at full stiffness their
    per-element incompressibility would lock the closure.
    """

    force_magnitude: float = 0.3
    decay_length: float = 1.0e-3
    contact_stiffness: float = 50.0
    contact_thickness: float = 5.0e-5
    contact_softness: float = 5.0e-5
    contact_spacing: float = 1.5e-3
    knot_stiffness: float = 2000.0
    time_step: float = 0.01
    pull_steps: int = 10
    target_tolerance: float = 2.0e-4
    settle_seconds: float = 1.0
    settle_time_step: float = 0.1
    gravity: bool = True
    bulk_modulus: float | None = None
    wound_element_scale: float = 0.05
    unload_gravity: bool = True

    def __post_init__(self):
        positive = (
            "force_magnitude",
            "decay_length",
            "contact_stiffness",
            "contact_spacing",
            "contact_softness",
            "knot_stiffness",
            "time_step",
            "target_tolerance",
            "settle_time_step",
            "wound_element_scale",
        )
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"suture parameter {name} must be > 0, got {value!r}")
        if not (self.pull_steps >= 1 and self.settle_seconds >= 0 and self.contact_thickness >= 0):
            raise ValueError("suture needs pull_steps >= 1, settle_seconds >= 0, thickness >= 0")
        if self.bulk_modulus is not None and not self.bulk_modulus > 0:
            raise ValueError(f"bulk modulus must be > 0 Pa, got {self.bulk_modulus!r}")


@dataclass(frozen=True)
class Wound:
    """What the suture needs from a resection (all SI; arrays in the rest state).

    ``voxel``: FE mesh of the resected surface, with that surface (``voxel.surface_vertices``,
    ``voxel.surface_faces``) embedded; ``wound_faces`` (F,) bool: the cut faces;
    ``border`` (k, 3) Pv(i), ``halfway`` (k, 3) Phw(i) as closed rings; ``closure`` (2, 3) the
    closure line's ends; ``normal`` (3,) outward normal of the resected area; ``field``: the
    muscle field without the resected samples; ``volume`` m^3 enclosed by the resected surface.
    """

    voxel: VoxelMesh
    wound_faces: np.ndarray
    border: np.ndarray
    halfway: np.ndarray
    closure: np.ndarray
    normal: np.ndarray
    field: MuscleField
    volume: float


def wound_of(resection) -> Wound:
    """The :class:`Wound` of a :class:`sim.resection.Resection` (or a Wound as it is)."""
    if isinstance(resection, Wound):
        return resection
    faces = np.asarray(resection.voxel_mesh.surface_faces)
    mask = np.zeros(len(faces), dtype=bool)
    mask[np.asarray(resection.wound_faces, dtype=np.int64)] = True
    field = resection.field
    if field is None:
        raise WoundError("the resection carries no muscle field; resect with the field")
    c = resection.closure
    return Wound(
        voxel=resection.voxel_mesh,
        wound_faces=mask,
        border=np.asarray(resection.border, dtype=float),
        halfway=np.asarray(resection.halfway, dtype=float),
        closure=np.stack([np.asarray(c.start, float), np.asarray(c.end, float)]),
        normal=np.asarray(resection.volume.normal, dtype=float),
        field=field,
        volume=float(resection.surface.volume),
    )


@dataclass(frozen=True)
class SutureFrame:
    """One step: ``stage`` ``"pull"`` or ``"settle"``, ``step`` index within the stage
    (pull step 0 is the rest state, before the forces act; settle step 0 the first step),
    ``time`` s within the stage, ``progress`` in [0, 1] over the whole suture;
    ``surface_vertices`` (V, 3) m of the embedded surface (faces: the wound's voxel surface);
    ``force_points``/``force_vectors`` (P, 3) m / N and ``targets`` (P, 3) m (empty in stage 2);
    ``knots`` (K, 2, 3) m the knot end points (empty in stage 1); ``max_target_distance`` m."""

    stage: str
    step: int
    time: float
    progress: float
    surface_vertices: np.ndarray
    force_points: np.ndarray
    force_vectors: np.ndarray
    targets: np.ndarray
    knots: np.ndarray
    max_target_distance: float


@dataclass(frozen=True)
class SutureResult:
    """The sutured tongue: ``vertices`` (V, 3) m and ``faces`` (F, 3) of the closed,
    watertight surface; ``field`` the deformed muscle field; ``scar_points`` (K, 3) m: the
    sutured wound walls and seam (where fibrosis is measured from); ``max_gap_m`` the largest
    gap across the suture line before closing; ``self_intersections`` of the closed surface;
    ``seconds`` wall time; ``volume`` m^3 of the closed surface; ``wound_volume`` m^3 of the
    resected surface it came from; ``knot_count``; ``pull_steps``/``settle_steps`` run;
    ``max_target_distance`` m when stage 1 ended; ``stalls``: messages of time steps that did
    not converge (each ended its stage early at the last converged state)."""

    vertices: np.ndarray
    faces: np.ndarray
    field: MuscleField
    scar_points: np.ndarray
    max_gap_m: float
    self_intersections: int
    seconds: float
    volume: float
    wound_volume: float
    knot_count: int
    pull_steps: int
    settle_steps: int
    max_target_distance: float
    stalls: tuple[str, ...] = ()


MAX_CONTACT_SAMPLES = 4000
"""The most wall samples of the contact: a wound larger than that at ``contact_spacing`` is
sampled more coarsely (:func:`contact_sampling`). A 2 cm lateral-border wound has about 500;
a 7 cm³ resection 40 mm deep had 35,832, and one pull step took 190 s of contact sums."""


def contact_sampling(
    vertices: np.ndarray,
    faces: np.ndarray,
    wound_ids: np.ndarray,
    spacing: float,
    samples: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """(spacing m, sample faces, barycentric coordinates) of the wound's contact samples
    (:func:`sim.suture.collision.face_samples`) at ``spacing``, or, where that gives more
    than :data:`MAX_CONTACT_SAMPLES`, at a spacing widened until it gives no more (a
    sample's contact stiffness then grows with its share of the wall's area). ``samples``:
    the samples at ``spacing``, if the caller has them already."""
    sample_face, bary = samples or face_samples(vertices, faces, wound_ids, spacing)
    for _ in range(8):
        if len(sample_face) <= MAX_CONTACT_SAMPLES:
            break
        wider = spacing * max(1.05, float(np.sqrt(len(sample_face) / MAX_CONTACT_SAMPLES)))
        face, b = face_samples(vertices, faces, wound_ids, wider)
        if len(face) > 0.95 * len(sample_face):
            break  # the faces' own vertices dominate: a wider lattice removes no samples
        spacing, sample_face, bary = wider, face, b
    return spacing, sample_face, bary


def _away_from_crease(points: np.ndarray, side: np.ndarray, distance: float) -> np.ndarray:
    """(K,) bool: samples farther than ``distance`` from every sample of the other wall at
    rest. Where the walls already meet (the bottom crease and the ends of the wound) they are
    held together by the FE mesh itself; samples there would pair across the crease."""
    keep = np.ones(len(points), dtype=bool)
    for s in (1, -1):
        mine, other = np.flatnonzero(side == s), np.flatnonzero(side == -s)
        if len(mine) and len(other):
            d, _ = cKDTree(points[other]).query(points[mine])
            keep[mine] = d > distance
    return keep


PULL_STALLED = "pulling stopped early"
"""How a stall of stage 1 begins (:attr:`SutureResult.stalls`): harmless by design, the knots
close what the pull left open."""

SETTLE_STALLED = "settling stopped early"
"""How a stall of the settling begins: the knots, which tighten over its first half, may not
have reached their force, and the tongue did not settle."""

UNLOAD_FAILED = "not relieved of gravity"
"""How a stall of the relief of gravity begins (:attr:`SutureResult.stalls`): the sutured
shape is then the settled one, and the post-op model counts gravity twice."""


def unloaded(model: FEModel, terms: tuple, x: np.ndarray, device=None) -> np.ndarray:
    """The equilibrium (N, 3) m of ``model`` under the force ``terms`` alone (e.g. the knots),
    without gravity, from the settled positions ``x``: the sutured tongue relieved of its
    weight. Raises :class:`sim.fem.static.StaticSolveError` when there is none."""
    weightless = replace(model, gravity=(0.0, 0.0, 0.0))
    return solve_static(weightless, Loads(forces=tuple(terms)), x0=x, device=device).x


def _converged(states, stalls: list[str], stage: str):
    """The states of a simulation until a time step fails to converge; the failure's message,
    after ``stage`` (:data:`PULL_STALLED` or :data:`SETTLE_STALLED`), goes to ``stalls`` and
    the stage ends at the last converged state (the suture goes on from there: a stage that
    cannot progress further is done)."""
    try:
        yield from states
    except DynamicSolveError as err:
        stalls.append(f"{stage}: {err}")


def _stopped(stop_event: threading.Event | None) -> bool:
    return stop_event is not None and stop_event.is_set()


def suture(
    resection,
    params: SutureParams | None = None,
    stop_event: threading.Event | None = None,
    device: str | None = None,
) -> Iterator[SutureFrame | SutureResult]:
    """Suture a resection: a generator of :class:`SutureFrame` ending in a
    :class:`SutureResult` (see the module docstring).

    ``resection``: a :class:`sim.resection.Resection` (resected with the muscle field) or a
    :class:`Wound`; ``params``: :class:`SutureParams`; ``stop_event``: set it to cancel (the
    generator then ends without a result); ``device``: Warp device for the FE model.
    Raises :class:`sim.suture.targets.WoundError` for a wound that cannot be sutured.
    """
    params = params or SutureParams()
    start = time.perf_counter()
    wound = wound_of(resection)
    voxel = wound.voxel
    mesh = voxel.mesh
    hexes, n_nodes = mesh.hexes, mesh.node_count
    rest_vertices = np.asarray(voxel.surface_vertices, dtype=float)
    faces = np.asarray(voxel.surface_faces, dtype=np.int64)
    plane = suture_plane(wound.closure, wound.normal)

    rings = [ring_targets(wound.border, plane), ring_targets(wound.halfway, plane)]
    ring_points = np.concatenate([wound.border, wound.halfway])
    targets = np.concatenate([r.targets for r in rings])
    points = embedded_points(voxel.embed(ring_points), hexes)
    pull = PointForces(points, targets, params.force_magnitude, params.decay_length, n_nodes)

    surface = embedded_points(voxel.surface_embedding, hexes)
    wound_ids = np.flatnonzero(wound.wound_faces)
    if len(wound_ids) == 0:
        raise WoundError("the resection has no wound faces to suture")
    fine_face, fine_bary = face_samples(rest_vertices, faces, wound_ids, params.contact_spacing)
    spacing, sample_face, bary = contact_sampling(
        rest_vertices, faces, wound_ids, params.contact_spacing, (fine_face, fine_bary)
    )
    centroids = rest_vertices[faces[wound_ids]].mean(axis=1)
    face_side = np.zeros(len(faces), dtype=np.int64)
    face_side[wound_ids] = np.where(plane.coordinates(centroids)[:, 2] >= 0, 1, -1)
    sample_side = face_side[sample_face]
    sample_points = np.einsum("kj,kjd->kd", bary, rest_vertices[faces[sample_face]])
    scale = np.ones(mesh.element_count)  # the wound's elements, found at the fine spacing
    fine_points = np.einsum("kj,kjd->kd", fine_bary, rest_vertices[faces[fine_face]])
    scale[np.unique(voxel.embed(fine_points).element)] = params.wound_element_scale
    keep = _away_from_crease(sample_points, sample_side, 2.0 * params.contact_spacing)
    sample_face, bary, sample_side = sample_face[keep], bary[keep], sample_side[keep]
    contact = WallContact(
        surface,
        faces,
        sample_combinations(surface, faces, sample_face, bary),
        sample_face,
        sample_side,
        params.contact_stiffness * (spacing / params.contact_spacing) ** 2,  # per wall area
        params.contact_thickness,
        params.contact_softness,
        2.5 * spacing,
        node_count=n_nodes,
    )
    loops = rim_loops(faces, wound.wound_faces)
    edge_a, edge_b = split_loop(loops[0], rest_vertices, plane)

    model = FEModel.from_mesh(
        mesh,
        gravity=(0.0, 0.0, -9.81) if params.gravity else (0.0, 0.0, 0.0),
        stiffness_scale=scale,
    )
    if params.bulk_modulus is not None:
        model = model.with_bulk_modulus(params.bulk_modulus)
    x = np.array(mesh.nodes, dtype=float)
    v = np.zeros_like(x)
    settle_steps = int(np.ceil(params.settle_seconds / params.settle_time_step - 1e-9))
    total = params.pull_steps + settle_steps
    no_knots = np.zeros((0, 2, 3))
    distance = float(pull.distances(x).max())
    pulled = 0
    stalls: list[str] = []
    q, fvec = pull.point_forces(x)
    yield SutureFrame(
        "pull", 0, 0.0, 0.0, surface.values(x), q, fvec, targets, no_knots, distance
    )  # the rest state, with the forces about to act
    if distance > params.target_tolerance:
        states = simulate_adaptive(
            model,
            Loads(forces=(pull, contact)),
            duration=params.pull_steps * params.time_step,
            stop=stop_event,
            options=DynamicsOptions(dt=params.time_step, rtol=1e-2, max_iterations=15),
            device=device,
            halvings=0,  # a stalled pull ends stage 1 and the knots close the rest (retries cost)
        )
        try:
            for state in _converged(states, stalls, PULL_STALLED):
                x, v = state.x, state.v
                pulled += 1
                q, fvec = pull.point_forces(x)
                distance = float(pull.distances(x).max())
                yield SutureFrame(
                    "pull",
                    pulled,
                    state.t,
                    min(state.t / params.time_step, params.pull_steps) / total,
                    surface.values(x),
                    q,
                    fvec,
                    targets,
                    no_knots,
                    distance,
                )
                if distance <= params.target_tolerance or contact.touching(x):
                    break
        finally:
            states.close()
    if _stopped(stop_event):
        return
    rim = surface.values(x)
    pairs = closest_pairs(rim[edge_a], rim[edge_b])
    knots = Knots(
        surface.subset(edge_a[pairs[:, 0]]),
        surface.subset(edge_b[pairs[:, 1]]),
        params.knot_stiffness,
        n_nodes,
    )
    empty = np.zeros((0, 3))
    settled = 0
    if settle_steps:
        duration = settle_steps * params.settle_time_step

        def tied(t: float) -> Loads:
            # the knots tighten over the first half of the settling (a sudden stiff spring
            # across a millimetre gap would tear the first time step), then hold
            return Loads(forces=(ScaledForce(knots, min(1.0, 2.0 * t / duration)),))

        states = simulate_adaptive(
            model,
            tied,
            duration=duration,
            x0=x,
            v0=v,
            stop=stop_event,
            options=DynamicsOptions(dt=params.settle_time_step, rtol=1e-2, max_iterations=15),
            device=device,
        )
        try:
            for state in _converged(states, stalls, SETTLE_STALLED):
                x, v = state.x, state.v
                settled += 1
                ends = np.stack([knots.a.values(x), knots.b.values(x)], axis=1)
                yield SutureFrame(
                    "settle",
                    settled - 1,
                    state.t,
                    # of the steps left once stage 1 ended (it may end before pull_steps)
                    (pulled + min(state.t, duration) / params.settle_time_step)
                    / (pulled + settle_steps),
                    surface.values(x),
                    empty,
                    empty,
                    empty,
                    ends,
                    distance,
                )
        finally:
            states.close()
    if _stopped(stop_event):
        return
    if params.unload_gravity and params.gravity:
        try:
            x = unloaded(model, (knots,), x, device)
        except StaticSolveError as exc:  # keep the settled shape, and say so
            stalls.append(
                f"{UNLOAD_FAILED}: the sutured tongue could not be relieved of gravity: {exc}"
            )
        if _stopped(stop_event):
            return

    deformed = surface.values(x)
    gap = max_gap(deformed, edge_a, edge_b)
    closed = close_wound(deformed, faces, wound.wound_faces, edge_a, edge_b, tuple(loops[1:]))
    scar = np.concatenate([contact.samples.values(x), deformed[np.concatenate([edge_a, edge_b])]])
    yield SutureResult(
        vertices=closed.vertices,
        faces=closed.faces,
        field=deformed_field(wound.field, voxel, x),
        scar_points=scar,
        max_gap_m=gap,
        self_intersections=closed.self_intersections,
        seconds=time.perf_counter() - start,
        volume=float(closed.trimesh.volume),
        wound_volume=wound.volume,
        knot_count=len(pairs),
        pull_steps=pulled,
        settle_steps=settled,
        max_target_distance=distance,
        stalls=tuple(stalls),
    )
