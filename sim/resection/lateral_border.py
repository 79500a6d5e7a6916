"""A delineation chain for a T1 tumour on the lateral border of the built-in tongue: the
patient case and the tests use it where a surgeon would click.

The lateral border is the ridge of lateral-most surface points of the oral tongue. The chain is
an ellipse centred on that ridge ``distance_from_tip`` behind the tip (the tip is the surface's
most anterior point, +x posterior), its long axis along the ridge, drawn in the tangent plane
there and snapped onto the surface.
"""

from __future__ import annotations

import numpy as np
import trimesh

from sim.resection.delineation import snap_to_surface
from sim.spatial import closest_point

_SIDES = {"right": 1.0, "left": -1.0}  # right side: y > 0 (the _R bundles)


def _lateral_most(vertices: np.ndarray, side: float, x: float, half_width: float) -> np.ndarray:
    near = vertices[np.abs(vertices[:, 0] - x) <= half_width]
    if len(near) == 0:
        raise ValueError(f"the surface has no vertex near x = {x * 1e3:.1f} mm")
    return near[np.argmax(side * near[:, 1])]


def lateral_border_chain(
    surface: trimesh.Trimesh,
    side: str = "right",
    length: float = 0.02,
    width: float | None = None,
    distance_from_tip: float = 0.022,
    points: int = 12,
) -> np.ndarray:
    """(points, 3) surface points (m) around a ``length`` x ``width`` (m; default width =
    length / 2) area on the ``side`` ('right': y > 0, or 'left') lateral border, centred
    ``distance_from_tip`` (m) behind the tongue tip. Counter-clockwise seen from outside."""
    if side not in _SIDES:
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    width = 0.5 * length if width is None else width
    if not (0 < width <= length <= 0.06) or points < 3:
        raise ValueError(
            f"need 0 < width <= length <= 60 mm and at least 3 points, got length "
            f"{length * 1e3:.3g} mm, width {width * 1e3:.3g} mm, {points} points"
        )
    s = _SIDES[side]
    v = np.asarray(surface.vertices, dtype=float)
    x_tip = float(v[:, 0].min())
    x_c = x_tip + distance_from_tip
    depth = float(v[:, 0].max()) - x_tip
    if not (0.5 * length <= distance_from_tip <= depth - 0.5 * length):
        raise ValueError(
            f"a {length * 1e3:.3g} mm long area centred {distance_from_tip * 1e3:.3g} mm behind "
            f"the tip would reach past the tip or the back of a tongue "
            f"{depth * 1e3:.3g} mm long: distance_from_tip must lie between "
            f"{0.5 * length * 1e3:.3g} and {(depth - 0.5 * length) * 1e3:.3g} mm"
            if depth >= length
            else f"the tongue is only {depth * 1e3:.3g} mm long: no room for a "
            f"{length * 1e3:.3g} mm long area"
        )
    band = max(0.0015, 0.1 * length)
    centre = _lateral_most(v, s, x_c, band)
    ahead = _lateral_most(v, s, x_c - 0.25 * length, band)
    behind = _lateral_most(v, s, x_c + 0.25 * length, band)
    _, _, face = closest_point(surface, centre[None])
    normal = np.asarray(surface.face_normals[face[0]], dtype=float)
    normal = normal + surface.vertex_normals[np.argmin(np.linalg.norm(v - centre, axis=1))]
    normal /= np.linalg.norm(normal)
    along = behind - ahead
    along -= (along @ normal) * normal
    along /= np.linalg.norm(along)
    across = np.cross(normal, along)
    theta = np.linspace(0.0, 2.0 * np.pi, points, endpoint=False)
    ellipse = (
        centre
        + 0.5 * length * np.cos(theta)[:, None] * along
        + 0.5 * width * np.sin(theta)[:, None] * across
    )
    snapped, _, _ = snap_to_surface(surface, ellipse, tolerance=np.inf)
    return snapped
