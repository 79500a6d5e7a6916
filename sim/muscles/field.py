"""Reference fibres -> a dense, mesh-independent :class:`~sim.muscle_field.MuscleField`.

Samples lie on a regular lattice (spacing ``spacing``) covering the tongue: every lattice point
inside a reference hex or inside the smooth tongue surface. A lattice point gets one sample per
bundle *present* there:

- a point inside one or more reference hexes takes the bundles whose element lists contain
  those hexes (bundles overlap in the reference model, so samples may share a position);
- a point inside the surface but in no hex (the thin skin between the hex boundary and the
  smooth surface, and the small voids left by deleted elements) takes the bundles of the hex
  whose centroid is nearest.

The direction of a sample of bundle ``b`` at ``p`` is the inverse-distance-weighted average of
the directions of ``b``'s fibre segments (modified Shepard: the ``neighbours`` segments whose
midpoints are nearest, weight ``1 / d^power`` with ``d`` the distance from ``p`` to the
segment). Fibre directions have no sign, so the average is taken of the orientation tensors
``d d^T`` and the sample direction is the principal eigenvector (signed to agree with the
nearest segment).

The lattice is mirror symmetric about y = 0, so the field of the (nearly) symmetric reference
model is symmetric too. Units: metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from sim.hexmesh import trilinear_gradients, trilinear_weights
from sim.muscle_field import MuscleField
from sim.reference import ReferenceModel
from sim.voxel import inside_cell_centres

DEFAULT_SPACING = 1.5e-3
"""Default lattice spacing of the field samples, m (finer than the 16 mm^3 element edge)."""


def locate_in_hexes(
    points: np.ndarray, nodes: np.ndarray, hexes: np.ndarray, tol: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Which trilinear hexes contain which points.

    Inverts the trilinear map of every (point, candidate hex) pair by Newton's method;
    candidates are the hexes whose bounding box holds the point. Returns ``(point_index,
    hex_index)``, two (k,) int arrays listing every containment (a point on a shared face is
    listed for each of its hexes; a point in no hex is not listed). ``tol`` widens [0, 1] in
    local coordinates.
    """
    points = np.atleast_2d(np.asarray(points, dtype=float))
    corners = nodes[hexes]  # (E, 8, 3)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(hi - lo, axis=1).max()) / 2.0
    near = cKDTree(points).query_ball_point(centre, r=radius * (1.0 + 1e-9))
    counts = np.fromiter((len(n) for n in near), dtype=np.int64, count=len(near))
    if counts.sum() == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    elem = np.repeat(np.arange(len(hexes)), counts)
    pidx = np.concatenate([np.asarray(n, dtype=np.int64) for n in near if n])
    p = points[pidx]
    pad = tol * (hi - lo)[elem]
    inbox = np.all((p >= lo[elem] - pad) & (p <= hi[elem] + pad), axis=1)
    elem, pidx, p = elem[inbox], pidx[inbox], p[inbox]
    X = corners[elem]  # (k, 8, 3)
    xi = np.full((len(p), 3), 0.5)
    active = np.arange(len(p))
    for it in range(12):
        xa, Xa = xi[active], X[active]
        r = np.einsum("kn,knd->kd", trilinear_weights(xa), Xa) - p[active]
        J = np.einsum("knd,knr->kdr", Xa, trilinear_gradients(xa))
        step = np.linalg.solve(J, r[..., None])[..., 0]
        xi[active] = np.clip(xa - step, -0.5, 1.5)
        # pairs far outside the hex or converged need no more iterations
        far = np.any((xi[active] < -0.25) | (xi[active] > 1.25), axis=1) & (it >= 4)
        active = active[(np.abs(step).max(axis=1) > 1e-13) & ~far]
        if active.size == 0:
            break
    resid = np.linalg.norm(np.einsum("kn,knd->kd", trilinear_weights(xi), X) - p, axis=1)
    size = np.linalg.norm(hi - lo, axis=1)[elem]
    inside = np.all((xi >= -tol) & (xi <= 1.0 + tol), axis=1) & (resid <= 1e-9 * size + 1e-12)
    return pidx[inside], elem[inside]


def _lattice(lo: np.ndarray, hi: np.ndarray, h: float) -> tuple[np.ndarray, tuple, np.ndarray]:
    """A cell-centre lattice of spacing ``h`` covering [lo, hi], mirror symmetric about y = 0:
    (origin, shape, (P, 3) centres in C order of the grid)."""
    ymax = max(abs(lo[1]), abs(hi[1]))
    ny_half = int(np.ceil(ymax / h)) + 1
    origin = np.array([lo[0] - h, -h * ny_half, lo[2] - h])
    top = np.array([hi[0] + h, h * ny_half, hi[2] + h])
    shape = tuple(int(n) for n in np.ceil((top - origin) / h))
    shape = (shape[0], 2 * ny_half, shape[2])
    ijk = np.indices(shape).reshape(3, -1).T
    return origin, shape, origin + (ijk + 0.5) * h


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p (..., 3) to segments [a, b] (..., 3)."""
    ab = b - a
    t = np.einsum("...d,...d->...", p - a, ab) / np.maximum(
        np.einsum("...d,...d->...", ab, ab), 1e-300
    )
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def idw_directions(
    points: np.ndarray,
    seg_a: np.ndarray,
    seg_b: np.ndarray,
    neighbours: int = 8,
    power: float = 2.0,
) -> np.ndarray:
    """(P, 3) unit directions at ``points`` (P, 3): inverse-distance-weighted orientation
    average of the segments ``seg_a[i] -> seg_b[i]`` ((s, 3) each), as described in the
    module docstring."""
    points = np.atleast_2d(points)
    d = seg_b - seg_a
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    k = min(neighbours, len(d))
    mid = 0.5 * (seg_a + seg_b)
    _, nn = cKDTree(mid).query(points, k=k)
    nn = nn.reshape(len(points), k)
    dist = _point_segment_distance(points[:, None, :], seg_a[nn], seg_b[nn])
    w = 1.0 / np.maximum(dist, 1e-7) ** power  # (P, k)
    dn = d[nn]  # (P, k, 3)
    T = np.einsum("pk,pki,pkj->pij", w, dn, dn) / w.sum(axis=1)[:, None, None]
    _, vecs = np.linalg.eigh(T)
    principal = vecs[:, :, -1]
    nearest = dn[np.arange(len(points)), np.argmin(dist, axis=1)]
    sign = np.where(np.einsum("pd,pd->p", principal, nearest) < 0, -1.0, 1.0)
    return principal * sign[:, None]


def reference_muscle_field(
    ref: ReferenceModel,
    surface_vertices: np.ndarray,
    surface_faces: np.ndarray,
    spacing: float = DEFAULT_SPACING,
    neighbours: int = 8,
    power: float = 2.0,
) -> MuscleField:
    """The muscle field of the reference model's fibres (see the module docstring).

    ``surface_vertices`` (V, 3) m / ``surface_faces`` (F, 3): the closed tongue surface the
    field must cover (the smooth pre-op surface); ``spacing``: lattice spacing, m. Every one
    of the reference bundles gets samples; ``bundle_names`` follows the reference order.
    """
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"field spacing must be positive, got {spacing!r} m")
    nodes = ref.nodes[: ref.tissue_node_count]
    hexes = ref.hexes
    verts = np.asarray(surface_vertices, dtype=float)
    lo = np.minimum(nodes.min(axis=0), verts.min(axis=0))
    hi = np.maximum(nodes.max(axis=0), verts.max(axis=0))
    origin, shape, centres = _lattice(lo, hi, spacing)
    in_surface = inside_cell_centres(verts, np.asarray(surface_faces), origin, spacing, shape)
    pidx, hidx = locate_in_hexes(centres, nodes, hexes)
    in_hex = np.zeros(len(centres), dtype=bool)
    in_hex[pidx] = True
    # points in the surface but in no hex: nearest hex by centroid
    skin = np.flatnonzero(in_surface.ravel() & ~in_hex)
    _, near = cKDTree(nodes[hexes].mean(axis=1)).query(centres[skin])
    pidx = np.concatenate([pidx, skin])
    hidx = np.concatenate([hidx, np.asarray(near, dtype=np.int64)])

    names = tuple(m.name for m in ref.muscles)
    member = np.zeros((len(hexes), len(names)), dtype=bool)
    for b, m in enumerate(ref.muscles):
        member[m.elements, b] = True
    # (point, bundle) pairs, each once
    pts_b = np.zeros((len(centres), len(names)), dtype=bool)
    np.logical_or.at(pts_b, pidx, member[hidx])
    out_points, out_dirs, out_bundle = [], [], []
    for b, m in enumerate(ref.muscles):
        where = np.flatnonzero(pts_b[:, b])
        if where.size == 0:
            continue
        seg = m.segments
        dirs = idw_directions(
            centres[where], ref.nodes[seg[:, 0]], ref.nodes[seg[:, 1]], neighbours, power
        )
        out_points.append(centres[where])
        out_dirs.append(dirs)
        out_bundle.append(np.full(where.size, b, dtype=np.int64))
    return MuscleField(
        points=np.concatenate(out_points),
        directions=np.concatenate(out_dirs),
        bundle=np.concatenate(out_bundle),
        bundle_names=names,
    )
