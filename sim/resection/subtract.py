"""The resection itself: boolean subtraction of the resection volume from the tongue surface
(manifold3d), a new voxel FE mesh of what remains, and the muscle field without the samples
inside the resected volume (paper, "Virtual suturing", first paragraph)."""

from __future__ import annotations

from dataclasses import dataclass

import manifold3d
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from sim.muscle_field import MuscleField
from sim.resection.errors import (
    BooleanError,
    RevoxelizationError,
    SurfaceSplitError,
    VolumeMissesSurfaceError,
)
from sim.resection.frozen import readonly
from sim.resection.volume import ClosureLine, ResectionVolume
from sim.resection.winding import inside
from sim.voxel import Attachments, VoxelMesh, VoxelMeshError, voxelize

MIDLINE_CROSSING = 1e-3
"""m: how far the resected piece may reach past the midline (y = 0) before
:func:`midline_crossing` counts it (the built-in tongue's surface is mirror-symmetric about
y = 0)."""
MIDLINE_CENTRE = 3e-3
"""m: a resection delineated this close to the midline is a midline resection, which has no
other half to reach into (as a delineation within 3 mm of it has no resected side,
:data:`app.evaluate.MIDLINE_MM`)."""
MIN_REMOVED_VOLUME = 1e-9
"""Smallest overlap (m^3, 1 mm^3) of volume and tongue that counts as a resection."""
VOLUME_TOLERANCE = 0.01
"""Allowed relative mismatch of vol(result) and vol(tongue) - vol(tongue and volume)."""


@dataclass(frozen=True, eq=False)
class Resection:
    """The tongue after the resection.

    ``surface``: the new closed surface (treat as read-only); ``removed``: the resected piece
    (tongue intersected with the volume) as a closed mesh; ``removed_volume``/``original_volume``
    m^3. ``voxel_mesh``: the new FE mesh; ``field``: the muscle field without the samples inside
    the volume (None if none was given), ``field_removed`` how many samples went.
    ``wound_wall_vertices`` (W,): new-surface vertices on the wound (the cut faces);
    ``wound_rim`` (R,): the ordered loop of new-surface vertices where the wound meets the
    untouched surface; ``border_rim`` (k,): for each Pv(i) the nearest rim vertex (the edge
    points suturing pulls). ``halfway_surface_vertices`` (k,) and ``apex_surface_vertex``: the
    new-surface vertex at each Phw(i) and at Pc, -1 where that point lies outside the tongue
    (so is not on the wound). ``volume`` carries Pv(i), Phw(i), Pc and the closure line.
    """

    surface: trimesh.Trimesh
    removed: trimesh.Trimesh
    removed_volume: float
    original_volume: float
    voxel_mesh: VoxelMesh
    field: MuscleField | None
    field_removed: int
    wound_faces: np.ndarray
    wound_wall_vertices: np.ndarray
    wound_rim: np.ndarray
    border_rim: np.ndarray
    halfway_surface_vertices: np.ndarray
    apex_surface_vertex: int
    volume: ResectionVolume

    @property
    def border(self) -> np.ndarray:
        """(k, 3) Pv(i), m."""
        return self.volume.border

    @property
    def halfway(self) -> np.ndarray:
        """(k, 3) Phw(i), m."""
        return self.volume.halfway

    @property
    def apex(self) -> np.ndarray:
        """(3,) Pc, m."""
        return self.volume.apex

    @property
    def closure(self) -> ClosureLine:
        return self.volume.closure


def _manifold(vertices: np.ndarray, faces: np.ndarray, what: str) -> manifold3d.Manifold:
    mesh = manifold3d.Mesh64(
        vert_properties=np.array(vertices, dtype=np.float64, order="C"),  # writable copies:
        tri_verts=np.array(faces, dtype=np.uint64, order="C"),  # nanobind refuses read-only
    )
    solid = manifold3d.Manifold(mesh)
    if solid.status() != manifold3d.Error.NoError or solid.is_empty():
        raise BooleanError(
            f"manifold3d rejects the {what} ({solid.status().name}): it must be a closed, "
            "consistently oriented 2-manifold"
        )
    return solid.as_original()


def _mesh_of(solid: manifold3d.Manifold) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, original id of each face) of a manifold3d result."""
    out = solid.to_mesh64()
    vertices = np.asarray(out.vert_properties, dtype=float)[:, :3]
    faces = np.asarray(out.tri_verts, dtype=np.int64)
    starts = np.asarray(out.run_index, dtype=np.int64) // 3
    ids = np.asarray(out.run_original_id, dtype=np.int64)
    face_id = np.repeat(ids, np.diff(starts)) if len(ids) else np.zeros(0, np.int64)
    return vertices, faces, face_id


def _rim_loop(faces: np.ndarray, wound: np.ndarray) -> np.ndarray:
    """Ordered loop of the border vertices of the ``wound`` faces (mask), the longest loop if
    there are several."""
    tri = faces[wound]
    half = tri[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    nv = int(faces.max()) + 1
    key = half[:, 0] * nv + half[:, 1]
    border = half[~np.isin(key, half[:, 1] * nv + half[:, 0])]
    following = dict(zip(border[:, 0].tolist(), border[:, 1].tolist(), strict=False))
    unvisited = set(following)
    best: list[int] = []
    while unvisited:
        loop = [unvisited.pop()]
        while (nxt := following[loop[-1]]) != loop[0] and nxt in unvisited:
            unvisited.discard(nxt)
            loop.append(nxt)
        if len(loop) > len(best):
            best = loop
    return np.array(best, dtype=np.int64)


def _vertices_at(vertices: np.ndarray, points: np.ndarray, tolerance: float) -> np.ndarray:
    """Index of the vertex at each point (P, 3), -1 where none lies within ``tolerance``."""
    distance, nearest = cKDTree(vertices).query(points)
    return np.where(distance <= tolerance, nearest, -1).astype(np.int64)


def resect(
    surface: trimesh.Trimesh,
    volume: ResectionVolume,
    element_volume: float,
    attachments: Attachments,
    field: MuscleField | None = None,
) -> Resection:
    """Subtract ``volume`` from the closed ``surface``, re-voxelise the result with cubic
    elements of ``element_volume`` m^3 (jaw and hyoid nodes fixed by ``attachments``, see
    :func:`sim.voxel.voxelize`) and drop the ``field`` samples inside ``volume``.

    Raises :class:`BooleanError` (an input is not a closed manifold, or the result is not
    watertight or fails the volume balance), :class:`VolumeMissesSurfaceError` (overlap under
    :data:`MIN_REMOVED_VOLUME`), :class:`SurfaceSplitError` (the rest falls apart) and
    :class:`RevoxelizationError`.
    """
    tongue = _manifold(surface.vertices, surface.faces, "tongue surface")
    cutter = _manifold(volume.vertices, volume.faces, "resection volume")
    overlap = tongue ^ cutter
    removed_volume = float(overlap.volume())
    if removed_volume < MIN_REMOVED_VOLUME:
        raise VolumeMissesSurfaceError(
            f"the resection volume overlaps the tongue by only {removed_volume * 1e9:.3g} mm^3 "
            f"(at least {MIN_REMOVED_VOLUME * 1e9:g} mm^3 needed); it misses the tongue"
        )
    rest = tongue - cutter
    pieces = rest.decompose()
    if len(pieces) != 1:
        sizes = ", ".join(f"{p.volume() * 1e9:.3g}" for p in pieces)
        raise SurfaceSplitError(
            f"the resection would cut the tongue into {len(pieces)} pieces (volumes {sizes} "
            "mm^3); make the volume shallower or narrower"
        )
    original_volume = float(tongue.volume())
    expected = original_volume - removed_volume
    if abs(rest.volume() - expected) > VOLUME_TOLERANCE * expected:
        raise BooleanError(
            f"the boolean result's volume {rest.volume() * 1e9:.6g} mm^3 differs from the "
            f"expected {expected * 1e9:.6g} mm^3 by more than {100 * VOLUME_TOLERANCE:g} %"
        )
    vertices, faces, face_origin = _mesh_of(rest)
    result = trimesh.Trimesh(vertices, faces, process=False)
    if not (result.is_watertight and result.is_winding_consistent):
        raise BooleanError("the boolean result is not a watertight, consistently wound surface")
    wound = face_origin == cutter.original_id()
    wall = np.unique(faces[wound])
    untouched = np.unique(faces[~wound])
    rim_loop = _rim_loop(faces, wound) if wound.any() else np.zeros(0, np.int64)
    rim_loop = rim_loop[np.isin(rim_loop, untouched)]
    if len(rim_loop):
        _, nearest = cKDTree(vertices[rim_loop]).query(volume.border)
        border_rim = rim_loop[nearest]
    else:
        border_rim = np.zeros(0, np.int64)
    snap = 1e-9 * max(1.0, float(np.abs(vertices).max()))
    wall_points = vertices[wall]
    construction = _vertices_at(wall_points, np.vstack([volume.halfway, volume.apex]), snap)
    construction = np.where(construction >= 0, wall[np.maximum(construction, 0)], -1)
    try:
        voxel_mesh = voxelize(vertices, faces, element_volume, attachments)
    except VoxelMeshError as err:
        raise RevoxelizationError(f"cannot voxelise the resected surface: {err}") from err
    kept_field, dropped = None, 0
    if field is not None:
        gone = inside(field.points, volume.vertices, volume.faces)
        kept_field, dropped = field.select(~gone), int(gone.sum())
    rv, rf, _ = _mesh_of(overlap)
    return Resection(
        surface=result,
        removed=trimesh.Trimesh(rv, rf, process=False),
        removed_volume=removed_volume,
        original_volume=original_volume,
        voxel_mesh=voxel_mesh,
        field=kept_field,
        field_removed=dropped,
        wound_faces=readonly(np.flatnonzero(wound)),
        wound_wall_vertices=readonly(wall),
        wound_rim=readonly(rim_loop),
        border_rim=readonly(border_rim),
        halfway_surface_vertices=readonly(construction[:-1]),
        apex_surface_vertex=int(construction[-1]),
        volume=volume,
    )


def wound_openings(r: Resection) -> int:
    """How many separate openings the wound has in the tongue's surface: its rim loops
    (:func:`sim.suture.rim.rim_loops`, the loops the suture closes). One for a resection that
    enters the tongue where it was delineated; two or more where the volume leaves the
    tongue again (a tunnel, e.g. out of the other side), which no surgeon means and the
    suture closes at both ends."""
    from sim.suture.rim import rim_loops  # (the suture's own loops: the same count)

    wound = np.zeros(len(r.surface.faces), dtype=bool)
    wound[np.asarray(r.wound_faces, dtype=np.int64)] = True
    return len(rim_loops(r.surface.faces, wound)) if wound.any() else 0


def midline_crossing(r: Resection) -> float:
    """m: how far the resected piece reaches past the midline (y = 0) into the other half of
    the tongue than the delineated one (the side of the mean of the rim vertices nearest the
    delineation, ``border_rim``; else of the piece's centre of mass); 0 where it stays on its
    side, within :data:`MIDLINE_CROSSING` of the midline, or for a midline resection (that
    mean within :data:`MIDLINE_CENTRE` of y = 0: drawn across the midline on purpose)."""
    v = np.asarray(r.removed.vertices)
    if not len(v):
        return 0.0
    rim = np.asarray(r.surface.vertices)[np.asarray(r.border_rim, dtype=np.int64)]
    centre = float(rim[:, 1].mean() if len(rim) else r.removed.center_mass[1])
    if abs(centre) <= MIDLINE_CENTRE:
        return 0.0
    right = centre > 0.0  # y > 0: the patient's right
    reach = max(0.0, float(-v[:, 1].min() if right else v[:, 1].max()))
    return reach if reach > MIDLINE_CROSSING else 0.0
