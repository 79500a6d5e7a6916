"""Delineation: from a chain of clicked surface points to the selected area of the surface.

Paper ("Interactively defining a resection volume", Figure 3): the chain c(i) is joined to an
upper centroid VUC and a lower centroid VLC by two polygonal cones, which together form a
closed structure; every surface face enclosed by it is selected. Here the structure is

* a band VA(i) = c(i) + b n0, VB(i) = c(i) - b n0 around the chain (n0: normal of the chain's
  best-fit plane, turned to the side the surface faces; b: band half-height),
* the upper cone VUC-VA(i)-VA(i+1) and the lower cone VLC-VB(i+1)-VB(i), VUC/VLC = chain
  centroid +/- H n0,

and "enclosed" means the face centroid's generalised winding number is over 1/2. A point within
the band (|height| < b) inside the chain's outline is enclosed whatever the outline's shape, and
taller convex or concave bulges up to H are enclosed for outlines star-shaped about the
centroid. Of the enclosed faces the edge-connected patch that the chain points touch is kept,
its holes are filled and vertices where the patch touches itself are absorbed, so the selection
is a disc bounded by one loop of border vertices Pv(i).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from sim.resection.errors import (
    DegenerateChainError,
    EmptySelectionError,
    PointOffSurfaceError,
    SelectionMismatchError,
    SelectionTooLargeError,
    SelfIntersectingChainError,
    TooFewPointsError,
)
from sim.resection.frozen import readonly
from sim.resection.winding import winding_numbers
from sim.spatial import build_tree, closest_point

SNAP_TOLERANCE = 0.002
"""Largest distance (m) of a delineation point from the surface."""
MIN_SEGMENT = 1e-4
"""Shortest chain segment (m); closer consecutive points count as coincident."""
MIN_ROUNDNESS = 0.01
"""Smallest isoperimetric ratio 4 pi A / P^2 of the chain's outline (1 = circle, 0 = line)."""
MIN_FLATNESS = 0.02
"""Smallest ratio of the chain outline's minor to major principal extent (0 = collinear)."""
MIN_BAND = 0.002
"""Smallest band half-height b (m) of the enclosing structure."""
MAX_AREA_FRACTION = 0.5
"""Largest selected fraction of the surface area."""


@dataclass(frozen=True, eq=False)
class SurfaceIndex:
    """Per-surface structures built once (:func:`surface_index`) and reused by every click.

    ``twin_face`` (F, 3): the face across edge j (vertices j, j+1) of face f; ``vertex_faces``
    (V, d): faces around each vertex, padded with -1.
    """

    surface: trimesh.Trimesh
    face_centroids: np.ndarray
    face_normals: np.ndarray
    face_areas: np.ndarray
    centroid_tree: cKDTree
    adjacency: np.ndarray
    twin_face: np.ndarray
    vertex_faces: np.ndarray
    vertex_normals: np.ndarray

    @property
    def area(self) -> float:
        return float(self.face_areas.sum())


def surface_index(surface: trimesh.Trimesh) -> SurfaceIndex:
    """Build the :class:`SurfaceIndex` of a closed, consistently wound triangle surface."""
    faces = np.asarray(surface.faces, dtype=np.int64)
    half = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    nv = len(surface.vertices)
    key = half[:, 0] * nv + half[:, 1]
    twin_key = half[:, 1] * nv + half[:, 0]
    order = np.argsort(key)
    pos = np.searchsorted(key[order], twin_key)
    pos = np.minimum(pos, len(key) - 1)
    found = key[order][pos] == twin_key
    twin = np.where(found, order[pos] // 3, -1).reshape(-1, 3)
    build_tree(surface)  # for snapping, now
    centroids = np.asarray(surface.triangles_center, dtype=float)
    return SurfaceIndex(
        surface=surface,
        face_centroids=readonly(centroids),
        face_normals=readonly(surface.face_normals, float),
        face_areas=readonly(surface.area_faces, float),
        centroid_tree=cKDTree(centroids),
        adjacency=readonly(surface.face_adjacency, np.int64),
        twin_face=readonly(twin),
        vertex_faces=readonly(surface.vertex_faces, np.int64),
        vertex_normals=readonly(surface.vertex_normals, float),
    )


@dataclass(frozen=True, eq=False)
class Selection:
    """The selected area of a surface, and what a UI draws of the delineation.

    ``chain`` (n, 3): the points snapped to the surface, in the order given; ``chain_faces``
    (n,) the faces they lie on; ``snap_distance`` (n,) m. ``chain_normal`` (3,) n0.
    ``upper_centroid``/``lower_centroid`` (3,): VUC and VLC; ``enclosure_vertices`` (2n+2, 3)
    and ``enclosure_faces`` (4n, 3): the closed two-cone structure (VA(i), VB(i), VUC, VLC).
    ``faces`` (m,) sorted indices of the selected faces; ``border`` (k,) the ordered border
    loop of surface vertex indices Pv(i), running the way the selected faces wind (counter-
    clockwise seen from outside); ``border_points`` (k, 3) their positions. ``normal`` (3,) the
    area-weighted mean face normal, ``centre`` (3,) the area centroid, ``area`` m^2.
    ``surface_faces``/``surface_area``: the source surface's face count and area.
    """

    chain: np.ndarray
    chain_faces: np.ndarray
    snap_distance: np.ndarray
    chain_normal: np.ndarray
    upper_centroid: np.ndarray
    lower_centroid: np.ndarray
    enclosure_vertices: np.ndarray
    enclosure_faces: np.ndarray
    faces: np.ndarray
    border: np.ndarray
    border_points: np.ndarray
    normal: np.ndarray
    centre: np.ndarray
    area: float
    surface_faces: int
    surface_area: float

    @property
    def area_fraction(self) -> float:
        return self.area / self.surface_area


def snap_to_surface(
    surface: trimesh.Trimesh, points: np.ndarray, tolerance: float = SNAP_TOLERANCE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points of ``points`` (n, 3): (positions (n, 3), distances (n,), faces
    (n,)). Raises :class:`PointOffSurfaceError` if any lies over ``tolerance`` m away."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise DegenerateChainError(
            f"delineation points must be finite (n, 3) coordinates, got shape {points.shape}"
        )
    closest, distance, face = closest_point(surface, points)
    far = np.flatnonzero(distance > tolerance)
    if far.size:
        listing = ", ".join(f"{i + 1} ({distance[i] * 1e3:.2f} mm)" for i in far[:5])
        raise PointOffSurfaceError(
            f"{far.size} delineation point(s) lie more than {tolerance * 1e3:g} mm from the "
            f"surface: point{'s' if far.size > 1 else ''} {listing} (counting from 1 in the "
            "order clicked)"
        )
    return closest, distance, face


def _smooth_normals(index: SurfaceIndex, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertex normals interpolated (barycentric) at surface ``points`` on ``faces``."""
    tri = np.asarray(index.surface.faces, dtype=np.int64)[faces]
    corners = np.asarray(index.surface.vertices, dtype=float)[tri]
    bary = trimesh.triangles.points_to_barycentric(corners, points)
    normals = np.einsum("pk,pki->pi", bary, index.vertex_normals[tri])
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def chain_normal(chain: np.ndarray, surface_normals: np.ndarray) -> np.ndarray:
    """Unit normal n0 of the chain's best-fit plane (n, 3 points), turned to the side the
    surface normals at the points (n, 3) face. Raises :class:`DegenerateChainError` when they
    do not face one side of that plane (the chain goes around the body)."""
    rel = chain - chain.mean(axis=0)
    spread, axes = np.linalg.eigh(rel.T @ rel)
    if spread[1] <= MIN_FLATNESS**2 * spread[2]:
        raise DegenerateChainError(
            "the delineation points coincide or lie (nearly) on one line: they enclose no area"
        )
    normal = axes[:, 0]
    facing = float((surface_normals @ normal).mean())
    if abs(facing) < 0.1:
        raise DegenerateChainError(
            "the surface at the delineation points does not face one side of the chain "
            "(does the chain go around the tongue?); delineate an area seen from one side"
        )
    return normal if facing > 0 else -normal


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[np.argmin(np.abs(normal))]
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def _segments_cross(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(K,) bool: closed 2-D segments p-q and r-s (arrays (K, 2)) share a point."""

    def orient(a, b, c):
        return np.sign(
            (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        )

    def on_segment(a, b, c):  # c collinear with a-b: within its box?
        return np.all((np.minimum(a, b) <= c) & (c <= np.maximum(a, b)), axis=1)

    o1, o2, o3, o4 = orient(p, q, r), orient(p, q, s), orient(r, s, p), orient(r, s, q)
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)
    touch = (
        ((o1 == 0) & on_segment(p, q, r))
        | ((o2 == 0) & on_segment(p, q, s))
        | ((o3 == 0) & on_segment(r, s, p))
        | ((o4 == 0) & on_segment(r, s, q))
    )
    return proper | touch


def chain_outline(chain: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(n, 2) coordinates of the chain in the plane orthogonal to ``normal``, about its mean.

    Raises :class:`DegenerateChainError` for coincident consecutive points or a (nearly)
    collinear chain and :class:`SelfIntersectingChainError` if two segments cross."""
    n = len(chain)
    seg = np.linalg.norm(np.roll(chain, -1, axis=0) - chain, axis=1)
    short = np.flatnonzero(seg < MIN_SEGMENT)
    if short.size:
        i = int(short[0])
        raise DegenerateChainError(
            f"delineation points {i + 1} and {(i + 1) % n + 1} (counting from 1) coincide "
            f"({seg[i] * 1e3:.3f} mm apart; at least {MIN_SEGMENT * 1e3:g} mm needed)"
        )
    u, v = _plane_basis(normal)
    rel = chain - chain.mean(axis=0)
    q = np.stack([rel @ u, rel @ v], axis=1)
    q1 = np.roll(q, -1, axis=0)
    i, j = np.triu_indices(n, k=2)
    keep = (j - i) % n != n - 1  # drop the first/last segment pair: they share point 0
    i, j = i[keep], j[keep]
    crossing = _segments_cross(q[i], q1[i], q[j], q1[j])
    if crossing.any():
        a, b = int(i[crossing][0]), int(j[crossing][0])
        raise SelfIntersectingChainError(
            f"the delineation chain crosses itself: the segment from point {a + 1} to "
            f"{(a + 1) % n + 1} meets the one from {b + 1} to {(b + 1) % n + 1} (counting from "
            "1); click the points in order around the area"
        )
    area = 0.5 * float(np.sum(q[:, 0] * q1[:, 1] - q1[:, 0] * q[:, 1]))
    perimeter = float(np.linalg.norm(q1 - q, axis=1).sum())
    roundness = 4.0 * np.pi * abs(area) / perimeter**2 if perimeter > 0 else 0.0
    if roundness < MIN_ROUNDNESS:
        raise DegenerateChainError(
            "the delineation chain encloses (nearly) no area "
            f"(roundness 4*pi*A/P^2 = {roundness:.2g}, at least {MIN_ROUNDNESS:g} needed)"
        )
    return q


def enclosure(chain: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closed two-cone structure around a chain (n, 3) running counter-clockwise about the
    unit ``normal``: (vertices (2n+2, 3) = VA(0..n-1), VB(0..n-1), VUC, VLC; outward faces
    (4n, 3)). Band half-height b = max(:data:`MIN_BAND`, R/2) and cone height
    H = max(1.5 R, 2 b), R the chain's largest distance from its centroid across ``normal``."""
    n = len(chain)
    rel = chain - chain.mean(axis=0)
    radius = float(np.linalg.norm(rel - np.outer(rel @ normal, normal), axis=1).max())
    band = max(MIN_BAND, 0.5 * radius)
    height = max(1.5 * radius, 2.0 * band)
    centroid = chain.mean(axis=0)
    vertices = np.concatenate(
        [
            chain + band * normal,
            chain - band * normal,
            [centroid + height * normal, centroid - height * normal],
        ]
    )
    i = np.arange(n)
    k = (i + 1) % n
    top, bottom = np.full(n, 2 * n), np.full(n, 2 * n + 1)
    faces = np.concatenate(
        [
            np.stack([top, i, k], axis=1),
            np.stack([k, i, n + i], axis=1),
            np.stack([k, n + i, n + k], axis=1),
            np.stack([bottom, n + k, n + i], axis=1),
        ]
    )
    return vertices, faces


def _components(nodes: np.ndarray, pairs: np.ndarray, count: int) -> np.ndarray:
    """Component label of each of ``count`` nodes, edges ``pairs`` (local indices)."""
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(count, count))
    return connected_components(graph, directed=False)[1]


def _local_pairs(index: SurfaceIndex, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Adjacent face pairs with both faces in ``mask``, renumbered to the masked faces."""
    members = np.flatnonzero(mask)
    local = np.full(len(mask), -1, dtype=np.int64)
    local[members] = np.arange(len(members))
    adj = index.adjacency
    both = mask[adj[:, 0]] & mask[adj[:, 1]]
    return members, local[adj[both]]


def _patch_touching_chain(index: SurfaceIndex, enclosed: np.ndarray, chain: np.ndarray):
    mask = np.zeros(len(index.face_areas), dtype=bool)
    mask[enclosed] = True
    members, pairs = _local_pairs(index, mask)
    labels = _components(members, pairs, len(members))
    k = min(6, len(members))
    _, near = cKDTree(index.face_centroids[members]).query(chain, k=k)
    votes = np.bincount(labels[np.asarray(near).reshape(-1)], minlength=labels.max() + 1)
    area = np.bincount(labels, weights=index.face_areas[members])
    best = np.lexsort((-area, -votes))[0]
    keep = np.zeros(len(mask), dtype=bool)
    keep[members[labels == best]] = True
    return keep


def _fill_holes(index: SurfaceIndex, mask: np.ndarray) -> np.ndarray:
    """Add every unselected region other than the largest (the outside) to the selection."""
    members, pairs = _local_pairs(index, ~mask)
    if len(members) == 0:
        return mask
    labels = _components(members, pairs, len(members))
    area = np.bincount(labels, weights=index.face_areas[members])
    out = mask.copy()
    out[members[labels != np.argmax(area)]] = True
    return out


def _boundary_half_edges(index: SurfaceIndex, mask: np.ndarray) -> np.ndarray:
    """(B, 2) directed border edges (start, end) of the selected faces, in face winding."""
    faces = np.flatnonzero(mask)
    twin = index.twin_face[faces]
    open_edge = (twin < 0) | ~mask[np.maximum(twin, 0)]
    tri = np.asarray(index.surface.faces, dtype=np.int64)[faces]
    f, j = open_edge.nonzero()
    return np.stack([tri[f, j], tri[f, (j + 1) % 3]], axis=1)


def _border_loop(index: SurfaceIndex, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask, ordered border loop) after absorbing vertices where the patch touches itself."""
    for _ in range(16):
        mask = _fill_holes(index, mask)
        edges = _boundary_half_edges(index, mask)
        starts, counts = np.unique(edges[:, 0], return_counts=True)
        pinched = starts[counts > 1]
        if pinched.size == 0:
            break
        ring = index.vertex_faces[pinched].reshape(-1)
        mask = mask.copy()
        mask[ring[ring >= 0]] = True
    else:
        raise DegenerateChainError("the selected area's border could not be made a simple loop")
    if len(edges) == 0:
        raise SelectionTooLargeError("the selection covers the whole surface")
    following = dict(zip(edges[:, 0].tolist(), edges[:, 1].tolist(), strict=True))
    loop = [int(edges[0, 0])]
    while True:
        nxt = following[loop[-1]]
        if nxt == loop[0]:
            break
        loop.append(nxt)
        if len(loop) > len(edges):
            break
    if len(loop) != len(edges):
        raise DegenerateChainError(
            "the selected area has more than one border loop (it is not a disc); "
            "delineate a smaller or simpler area"
        )
    return mask, np.array(loop, dtype=np.int64)


def delineate(
    surface: trimesh.Trimesh, points: np.ndarray, index: SurfaceIndex | None = None
) -> Selection:
    """Select the surface area enclosed by the chain of ``points`` (n, 3), m.

    The chain is closed (its last point joins the first) and may run either way round. Pass
    the surface's :func:`surface_index` to avoid rebuilding it on every click.

    Raises :class:`TooFewPointsError` (n < 3), :class:`PointOffSurfaceError` (a point more than
    :data:`SNAP_TOLERANCE` from the surface), :class:`DegenerateChainError` (coincident or
    collinear points, a chain around the body), :class:`SelfIntersectingChainError`,
    :class:`EmptySelectionError` (no face enclosed) and :class:`SelectionTooLargeError` (more
    than :data:`MAX_AREA_FRACTION` of the surface area).
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or len(points) < 3:
        raise TooFewPointsError(
            f"a delineation needs at least 3 points, got {0 if points.ndim != 2 else len(points)}"
        )
    if index is None:
        index = surface_index(surface)
    elif index.surface is not surface:
        raise SelectionMismatchError("the surface index was built for a different surface")
    chain, distance, chain_faces = snap_to_surface(surface, points)
    n0 = chain_normal(chain, _smooth_normals(index, chain, chain_faces))
    outline = chain_outline(chain, n0)
    q1 = np.roll(outline, -1, axis=0)
    signed = np.sum(outline[:, 0] * q1[:, 1] - q1[:, 0] * outline[:, 1])
    ccw = chain if signed > 0 else chain[::-1]
    enc_vertices, enc_faces = enclosure(ccw, n0)
    centroid = ccw.mean(axis=0)
    reach = float(np.linalg.norm(enc_vertices - centroid, axis=1).max())
    candidates = np.asarray(index.centroid_tree.query_ball_point(centroid, reach * 1.001), int)
    rel = index.face_centroids[candidates] - centroid
    height = rel @ n0
    across = np.linalg.norm(rel - height[:, None] * n0, axis=1)
    radius = float(np.linalg.norm(outline, axis=1).max())
    candidates = candidates[(across <= radius * 1.001) & (np.abs(height) <= reach)]
    if candidates.size:
        w = winding_numbers(index.face_centroids[candidates], enc_vertices, enc_faces)
        candidates = candidates[w > 0.5]
    if candidates.size == 0:
        raise EmptySelectionError(
            "the delineation encloses no surface face; click the points further apart"
        )
    mask = _patch_touching_chain(index, candidates, chain)
    mask, border = _border_loop(index, mask)
    faces = np.flatnonzero(mask)
    areas = index.face_areas[faces]
    area = float(areas.sum())
    if area > MAX_AREA_FRACTION * index.area:
        raise SelectionTooLargeError(
            f"the selection covers {100 * area / index.area:.0f} % of the surface area "
            f"({area * 1e6:.0f} mm^2); at most {100 * MAX_AREA_FRACTION:.0f} % is allowed"
        )
    normal = (areas[:, None] * index.face_normals[faces]).sum(axis=0)
    normal /= np.linalg.norm(normal)
    centre = (areas[:, None] * index.face_centroids[faces]).sum(axis=0) / area
    n = len(chain)
    return Selection(
        chain=readonly(chain),
        chain_faces=readonly(chain_faces),
        snap_distance=readonly(distance),
        chain_normal=readonly(n0),
        upper_centroid=readonly(enc_vertices[2 * n]),
        lower_centroid=readonly(enc_vertices[2 * n + 1]),
        enclosure_vertices=readonly(enc_vertices),
        enclosure_faces=readonly(enc_faces),
        faces=readonly(faces),
        border=readonly(border),
        border_points=readonly(np.asarray(surface.vertices, float)[border]),
        normal=readonly(normal),
        centre=readonly(centre),
        area=area,
        surface_faces=len(surface.faces),
        surface_area=index.area,
    )
