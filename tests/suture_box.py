"""A synthetic wound for the suture tests: a box with a cone-like wedge cut from its top face
(manifold3d), with the border ring Pv, halfway ring Phw, apex Pc and closure line of the cut.

Box: x in [0, 40] mm, y in [-15, 15] mm, z in [0, 20] mm. Cut: the convex hull of an
ellipse ring above the top face (semi-axes ``a`` along x, ``b`` along y), a halfway ring
scaled by ``halfway_scale`` at half depth, and an apex ``depth`` below the top face.
"""

from __future__ import annotations

from dataclasses import dataclass

import manifold3d
import numpy as np

MM = 1e-3
TOP = 20 * MM


@dataclass(frozen=True)
class BoxWound:
    vertices: np.ndarray
    faces: np.ndarray
    wound_faces: np.ndarray
    border: np.ndarray
    halfway: np.ndarray
    apex: np.ndarray
    closure: np.ndarray
    normal: np.ndarray
    box_volume: float
    cut_volume: float


def _ellipse(centre, a, b, z, n):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + a * np.cos(t), centre[1] + b * np.sin(t), np.full(n, z)], 1)


def box_wound(
    a: float = 10 * MM,
    b: float = 3 * MM,
    depth: float = 7 * MM,
    halfway_scale: float = 0.6,
    ring_points: int = 24,
    edge: float = 1.5 * MM,
) -> BoxWound:
    centre = np.array([20 * MM, 0.0])
    lift = 1 * MM
    ring = _ellipse(centre, a, b, TOP + lift, ring_points)
    half_z = TOP - depth / 2
    halfway = _ellipse(centre, a * halfway_scale, b * halfway_scale, half_z, ring_points)
    apex = np.array([centre[0], centre[1], TOP - depth])
    box = manifold3d.Manifold.cube([40 * MM, 30 * MM, 20 * MM]).translate([0, -15 * MM, 0])
    box = box.refine_to_length(edge).as_original()
    cut = manifold3d.Manifold.hull_points(np.concatenate([ring, halfway, apex[None]]))
    cut = cut.refine_to_length(edge / 2).as_original()
    result = box - cut
    mesh = result.to_mesh64() if hasattr(result, "to_mesh64") else result.to_mesh()
    vertices = np.asarray(mesh.vert_properties)[:, :3].astype(float)
    faces = np.asarray(mesh.tri_verts).astype(np.int64)
    wound = np.zeros(len(faces), dtype=bool)
    run_index = np.asarray(mesh.run_index)
    for k, oid in enumerate(np.asarray(mesh.run_original_id)):
        if oid == cut.original_id():
            wound[run_index[k] // 3 : run_index[k + 1] // 3] = True
    # the border ring where the cut meets the top face (linear between ring and halfway)
    f = lift / (lift + depth / 2)
    scale = 1.0 - f * (1.0 - halfway_scale)
    border = _ellipse(centre, a * scale, b * scale, TOP, ring_points)
    closure = np.array([[centre[0] - a * scale, 0, TOP], [centre[0] + a * scale, 0, TOP]])
    return BoxWound(
        vertices,
        faces,
        wound,
        border,
        halfway,
        apex,
        closure,
        np.array([0.0, 0.0, 1.0]),
        box.volume(),
        box.volume() - result.volume(),
    )
