"""Drawing simulation values into a viser scene.

Every function takes a scene (a client's ``client.scene``: each browser tab has its own) and
values in SI units, converts lengths to millimetres (the scene's unit) and adds or replaces the
node of the given hierarchical name. Names used by the planner::

    /preop/tongue  /preop/fe_mesh  /preop/attachments/{jaw,hyoid}  /preop/muscles/<bundle>
    /palate
    /plan/delineation/{points,chain}  /plan/selection  /plan/volume  /plan/closure_line
    /postop/resected/{tongue,wound,fe_mesh}  /postop/sutured/tongue
    /postop/suture/{tongue,forces,targets,knots}   (the streamed suture)
    /postop/model/{tongue,fibrosis,fe_mesh}        (fibrosis: one grey cube per element)

Nothing here holds state; the session wiring in :mod:`app.ui.app` keeps the handles.
"""

from __future__ import annotations

import numpy as np
import trimesh
import viser

from app.ui.muscle_glyphs import GROUP_COLOURS, MuscleGlyphs, group_of, z_to_direction_wxyz
from sim.spatial import ray_locations

MM_PER_M = 1e3
"""Scene units (mm) per metre."""

TONGUE = (222, 135, 130)
PALATE = (235, 225, 200)
JAW = (30, 90, 220)
HYOID = (20, 160, 90)
SELECTION = (255, 200, 40)
DELINEATION = (20, 20, 20)
VOLUME = (90, 150, 255)
CLOSURE_LINE = (230, 20, 20)
FORCE = (230, 60, 20)
TARGET = (20, 20, 200)
FIBROSIS = (128, 128, 128)
FE_MESH = (90, 60, 60)
WOUND = (150, 40, 60)
KNOT = (20, 120, 20)


def to_mm(points_m: np.ndarray) -> np.ndarray:
    """Positions in m (..., 3) as float32 scene coordinates in mm."""
    return (np.asarray(points_m, dtype=float) * MM_PER_M).astype(np.float32)


def to_m(points_mm) -> np.ndarray:
    """Scene coordinates in mm back to metres (float64)."""
    return np.asarray(points_mm, dtype=float) / MM_PER_M


def draw_surface(
    scene: viser.SceneApi,
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    color: tuple[int, int, int] = TONGUE,
    opacity: float | None = None,
    visible: bool = True,
) -> viser.MeshHandle:
    """A triangle surface: ``vertices`` (V, 3) m, ``faces`` (F, 3) int."""
    return scene.add_mesh_simple(
        name,
        to_mm(vertices),
        np.asarray(faces, dtype=np.uint32),
        color=color,
        opacity=opacity,
        side="double" if opacity is not None else "front",
        visible=visible,
    )


def quad_edges(quads: np.ndarray) -> np.ndarray:
    """(K, 2) int: the distinct edges of quads (Q, 4)."""
    e = np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]], quads[:, [3, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def draw_fe_mesh(
    scene: viser.SceneApi,
    name: str,
    nodes: np.ndarray,
    boundary_quads: np.ndarray,
    *,
    visible: bool = True,
) -> viser.LineSegmentsHandle:
    """The outer edges of a hex mesh: ``nodes`` (N, 3) m, ``boundary_quads`` (Q, 4) int (as
    :meth:`sim.hexmesh.HexMesh.boundary_quads` gives them)."""
    edges = quad_edges(np.asarray(boundary_quads))
    return scene.add_line_segments(
        name,
        to_mm(nodes)[edges],
        FE_MESH,
        thickness=1.0,
        thickness_units="screen",
        visible=visible,
    )


def draw_points(
    scene: viser.SceneApi,
    name: str,
    points: np.ndarray,
    color: tuple[int, int, int],
    *,
    size_mm: float = 1.5,
    visible: bool = True,
) -> viser.PointCloudHandle:
    """Flat round dots of ``size_mm`` at ``points`` (P, 3) m."""
    pts = to_mm(np.reshape(points, (-1, 3)))
    return scene.add_point_cloud(
        name,
        pts,
        np.asarray(color, dtype=np.uint8),
        point_size=size_mm,
        point_shape="circle",
        point_shading="flat",
        precision="float32",
        visible=visible,
    )


def draw_attachments(
    scene: viser.SceneApi, root: str, jaw: np.ndarray, hyoid: np.ndarray, *, visible: bool = True
) -> tuple[viser.PointCloudHandle, viser.PointCloudHandle]:
    """Fixed jaw (blue) and hyoid (green) attachment nodes, (a, 3) and (b, 3) m."""
    return (
        draw_points(scene, f"{root}/jaw", jaw, JAW, size_mm=0.9, visible=visible),
        draw_points(scene, f"{root}/hyoid", hyoid, HYOID, size_mm=0.9, visible=visible),
    )


def glyph_cylinder(length_m: float) -> trimesh.Trimesh:
    """A cylinder along z of the glyph length (in mm), centred at the origin."""
    length = length_m * MM_PER_M
    return trimesh.creation.cylinder(radius=0.12 * length, height=length, sections=8)


def draw_muscles(
    scene: viser.SceneApi, root: str, glyphs: MuscleGlyphs, *, visible: bool = True
) -> dict[str, viser.BatchedMeshHandle]:
    """One batched node of cylinders per bundle, ``{root}/{bundle}``, coloured by group."""
    cyl = glyph_cylinder(glyphs.length)
    handles = {}
    for name in glyphs.bundle_names:
        centres, directions = glyphs.of_bundle(name)
        if len(centres) == 0:
            continue
        handles[name] = scene.add_batched_meshes_simple(
            f"{root}/{name}",
            cyl.vertices,
            cyl.faces,
            batched_wxyzs=z_to_direction_wxyz(directions),
            batched_positions=to_mm(centres),
            batched_colors=np.asarray(GROUP_COLOURS[group_of(name)], dtype=np.uint8),
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
            visible=visible,
        )
    return handles


def closed_chain_segments(points: np.ndarray) -> np.ndarray:
    """(n, 2, 3): the segments of the closed polygon through ``points`` (n, 3)."""
    p = np.asarray(points, dtype=float)
    return np.stack([p, np.roll(p, -1, axis=0)], axis=1)


def draw_delineation(scene: viser.SceneApi, root: str, points: np.ndarray) -> None:
    """The clicked points (n, 3) m and the closed chain through them; removes both when empty."""
    points = np.reshape(points, (-1, 3))
    if len(points) == 0:
        scene.remove_by_name(f"{root}/points")
        scene.remove_by_name(f"{root}/chain")
        return
    draw_points(scene, f"{root}/points", points, DELINEATION, size_mm=1.4)
    if len(points) >= 2:
        scene.add_line_segments(
            f"{root}/chain",
            to_mm(closed_chain_segments(points)),
            DELINEATION,
            thickness=3.0,
            thickness_units="screen",
        )
    else:
        scene.remove_by_name(f"{root}/chain")


def lifted_patch(
    vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray, lift_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """The faces where ``face_mask`` (F,) is true as their own small mesh, moved ``lift_m``
    along the vertex normals so it shows above the surface it lies on. Returns (vertices m,
    faces)."""
    faces = np.asarray(faces)[np.asarray(face_mask, dtype=bool)]
    used, inverse = np.unique(faces, return_inverse=True)
    normals = trimesh.Trimesh(vertices, np.asarray(faces), process=False).vertex_normals
    return vertices[used] + lift_m * normals[used], inverse.reshape(-1, 3)


def draw_selection(
    scene: viser.SceneApi,
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    face_mask: np.ndarray,
    *,
    color: tuple[int, int, int] = SELECTION,
) -> viser.MeshHandle | None:
    """Highlight the faces of a surface where ``face_mask`` (F,) is true (removes the
    highlight when none is)."""
    if not np.any(face_mask):
        scene.remove_by_name(name)
        return None
    v, f = lifted_patch(np.asarray(vertices, float), faces, face_mask, 0.15e-3)
    return scene.add_mesh_simple(name, to_mm(v), f.astype(np.uint32), color=color)


def draw_resection_volume(
    scene: viser.SceneApi,
    root: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    closure_line: np.ndarray,
) -> viser.MeshHandle:
    """The resection volume under ``{root}/volume`` and its closure line (2, 3) m in red under
    ``{root}/closure_line``. The volume is opaque: the renderer draws opaque meshes first and
    blends the translucent tongue over them, so it shows through the tongue; translucent
    itself (opacity 0.45), it was drawn after the tongue, whose surface had already hidden
    it (only the part outside the tongue showed, at any tongue opacity)."""
    handle = draw_surface(scene, f"{root}/volume", vertices, faces, color=VOLUME)
    scene.add_line_segments(
        f"{root}/closure_line",
        to_mm(np.reshape(closure_line, (1, 2, 3))),
        CLOSURE_LINE,
        thickness=4.0,
        thickness_units="screen",
    )
    return handle


def draw_forces(
    scene: viser.SceneApi,
    root: str,
    points: np.ndarray,
    forces: np.ndarray,
    targets: np.ndarray,
    *,
    mm_per_newton: float,
) -> None:
    """Suturing point forces as arrows from ``points`` (P, 3) m along ``forces`` (P, 3) N,
    drawn ``mm_per_newton`` long per newton, and their ``targets`` (P, 3) m as dots."""
    start = to_mm(points)
    end = start + (np.asarray(forces, dtype=float) * mm_per_newton).astype(np.float32)
    scene.add_arrows(
        f"{root}/forces",
        np.stack([start, end], axis=1),
        FORCE,
        shaft_radius=0.15,
        head_radius=0.4,
        head_length=0.8,
    )
    draw_points(scene, f"{root}/targets", targets, TARGET, size_mm=1.2)


def draw_fibrosis(
    scene: viser.SceneApi, name: str, centres: np.ndarray, edge_m: float
) -> viser.BatchedMeshHandle | None:
    """Fibrotic elements as grey cubes of edge ``edge_m`` at ``centres`` (k, 3) m."""
    centres = np.reshape(centres, (-1, 3))
    if len(centres) == 0:
        scene.remove_by_name(name)
        return None
    box = trimesh.creation.box(extents=np.full(3, edge_m * MM_PER_M))
    return scene.add_batched_meshes_simple(
        name,
        box.vertices,
        box.faces,
        batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(centres), 1)),
        batched_positions=to_mm(centres),
        batched_colors=np.asarray(FIBROSIS, dtype=np.uint8),
        lod="off",
        cast_shadow=False,
        receive_shadow=False,
    )


def ray_hit(surface: trimesh.Trimesh, origin_mm, direction) -> tuple[np.ndarray, int] | None:
    """The first point (3,) m where a scene ray (origin in mm) meets ``surface`` (m), and the
    face it hits; ``None`` if the ray misses."""
    origin = to_m(origin_mm).reshape(1, 3)
    d = np.asarray(direction, dtype=float).reshape(1, 3)
    locations, _, tri = ray_locations(surface, origin, d)
    if len(locations) == 0:
        return None
    k = int(np.argmin(np.linalg.norm(locations - origin, axis=1)))
    return locations[k], int(tri[k])


VIEW_DIRECTION = np.array([-0.55, -0.75, 0.37]) / np.linalg.norm([-0.55, -0.75, 0.37])
"""From the scene centre towards the default camera: front-left and above."""

VIEWS = {
    "front-left": VIEW_DIRECTION,
    "front-right": VIEW_DIRECTION * [1.0, -1.0, 1.0],  # the mirror view: the right side
    "front": np.array([-1.0, 0.0, 0.3]) / np.linalg.norm([-1.0, 0.0, 0.3]),
    "above": np.array([-0.35, 0.0, 1.0]) / np.linalg.norm([-0.35, 0.0, 1.0]),
}
"""Directions from the scene centre towards the camera that the panel offers ("Look from"):
a tumour on the right lateral border is seen from the front-right."""


PANEL_SHIFT = 0.2
"""The control panel floats over the right of the canvas: views are moved right by this
fraction of the camera distance, so what they frame sits in the free part on the left."""


def view_of(
    bounds_m: np.ndarray,
    beside_mm: np.ndarray | None = None,
    direction: np.ndarray = VIEW_DIRECTION,
) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, look-at point) in mm that frame a box (2, 3) m, and its copy moved
    by ``beside_mm`` (3,) if given, from ``direction`` (unit, from the box towards the
    camera; default :data:`VIEW_DIRECTION`: the tongue tip (small x) faces the viewer, the
    left side (y < 0) is visible)."""
    lo, hi = to_mm(bounds_m).astype(float)
    centre = 0.5 * (lo + hi)
    size = float(np.linalg.norm(hi - lo))
    distance = 0.85 * size
    if beside_mm is not None:
        centre = centre + 0.5 * np.asarray(beside_mm, dtype=float)
        distance = 0.68 * (size + float(np.linalg.norm(beside_mm)))
    look_at = centre + PANEL_SHIFT * distance * _view_right(direction)
    return look_at + distance * np.asarray(direction), look_at


def _view_right(direction: np.ndarray = VIEW_DIRECTION) -> np.ndarray:
    right = np.cross(-np.asarray(direction), [0.0, 0.0, 1.0])
    return right / np.linalg.norm(right)


def beside_offset(bounds_m: np.ndarray, direction: np.ndarray = VIEW_DIRECTION) -> np.ndarray:
    """(3,) mm: where to move a second copy of a box (2, 3) m so that it stands to the right
    of the first in the view from ``direction``, a little apart (horizontal, across the
    view)."""
    right = _view_right(direction)
    extent = float(np.abs(to_mm(bounds_m[1] - bounds_m[0])) @ np.abs(right))  # box width
    return 1.15 * extent * right


def configure_lighting(scene: viser.SceneApi) -> None:
    """Direct lights without an environment map or shadows: an image-based environment costs
    seconds per first frame on software WebGL, and shadows add nothing to a single organ. A
    hemisphere light (warm sky, dark ground) and an ambient fill keep the shaded sides
    readable."""
    scene.configure_environment_map(None)
    scene.configure_default_lights(True, cast_shadow=False)
    scene.add_light_hemisphere(
        "/lights/hemisphere", sky_color=(255, 250, 240), ground_color=(90, 80, 80), intensity=1.2
    )
    scene.add_light_ambient("/lights/ambient", intensity=0.6)
