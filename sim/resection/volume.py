"""The cone-like resection volume of a selected area (paper Figures 4 and 5).

Frame: n = the selection's mean face normal, c = its area centroid; a border point's radial
part r(i) = (Pv(i) - c) minus its component along n. Depths are measured along -n from the
base point b = c - h n, h the depth of the area's deepest vertex below c (b = c for a flat
area; on a curved area, measuring from its deepest point keeps the halfway ring below the whole
area, so shallow settings do not fold the walls into the top).

* base ring: the border vertices Pv(i), lifted by ``lift`` along n so the walls cut cleanly
  through the surface just inside the border; the top is the selected patch itself, lifted the
  same way;
* apex Pc = b - apex_depth n, below the centre (moves only along n);
* halfway ring Phw(i) = b - halfway_depth n + halfway_scale r(i) + offset(i): a plane parallel
  to the area, scaled about the axis. With scale 1/2 and depth apex_depth/2 the Phw(i) split
  the edges Pv(i)-Pc; a scale near 1 with a shallow halfway plane gives a round bowl, a small
  scale a pointed wedge; an elongated border gives an elongated volume.

The closure line (red in Figure 4) is the area's longest axial direction: the principal axis of
the radial parts r(i), through c, spanning the border's extent along it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from sim.intersections import segments_pierce_triangles
from sim.resection.delineation import Selection
from sim.resection.errors import InvalidVolumeError, ParameterRangeError, SelectionMismatchError
from sim.resection.frozen import readonly

PARAMETER_RANGES: dict[str, tuple[float, float]] = {
    "apex_depth": (0.002, 0.040),
    "halfway_scale": (0.05, 1.5),
    "halfway_depth": (0.0005, 0.0395),
    "lift": (0.0001, 0.002),
    "halfway_offset": (0.0, 0.02),
}
"""Allowed closed ranges: depths, lift and offset length in m, the scale dimensionless. The
halfway depth must also stay at least 0.5 mm above the apex (:data:`MIN_HALFWAY_TO_APEX`)."""
MIN_HALFWAY_TO_APEX = 0.0005
_BRUTE_FORCE_PAIRS = 300_000  # below this many (edge, triangle) pairs, test all boxes


@dataclass(frozen=True, eq=False)
class ResectionParams:
    """Shape of the resection volume. ``apex_depth``, ``halfway_depth`` in m below the area's
    base point (its centre moved down to its deepest vertex) along the mean normal, ``lift`` in
    m above the surface; ``halfway_scale`` the factor on
    the halfway ring parallel to the area; ``halfway_offsets`` (k, 3) m, optional per-vertex
    displacements of Phw(i) (the UI's drags), k = the selection's border length."""

    apex_depth: float = 0.010
    halfway_scale: float = 0.5
    halfway_depth: float = 0.005
    lift: float = 0.0005
    halfway_offsets: np.ndarray | None = None

    def validated(self, border_count: int) -> ResectionParams:
        """This value after range checks (raises :class:`ParameterRangeError`)."""
        for name in ("apex_depth", "halfway_scale", "halfway_depth", "lift"):
            value = float(getattr(self, name))
            lo, hi = PARAMETER_RANGES[name]
            if not (np.isfinite(value) and lo <= value <= hi):
                raise ParameterRangeError(_range_message(name, value, lo, hi))
        if self.halfway_depth > self.apex_depth - MIN_HALFWAY_TO_APEX:
            raise ParameterRangeError(
                f"halfway depth {self.halfway_depth * 1e3:.3g} mm must be at least "
                f"{MIN_HALFWAY_TO_APEX * 1e3:g} mm less than the apex depth "
                f"{self.apex_depth * 1e3:.3g} mm"
            )
        if self.halfway_offsets is None:
            return self
        offsets = np.asarray(self.halfway_offsets, dtype=float)
        if offsets.shape != (border_count, 3) or not np.all(np.isfinite(offsets)):
            raise ParameterRangeError(
                f"halfway offsets must be finite, of shape ({border_count}, 3) (one per border "
                f"vertex), got shape {offsets.shape}"
            )
        longest = float(np.linalg.norm(offsets, axis=1).max(initial=0.0))
        hi = PARAMETER_RANGES["halfway_offset"][1]
        if longest > hi:
            raise ParameterRangeError(
                f"a halfway vertex is moved {longest * 1e3:.3g} mm; at most {hi * 1e3:g} mm allowed"
            )
        return replace(self, halfway_offsets=readonly(offsets))


def _range_message(name: str, value: float, lo: float, hi: float) -> str:
    if name == "halfway_scale":
        return f"halfway scale must be in [{lo:g}, {hi:g}], got {value:.4g}"
    label = name.replace("_", " ")
    return f"{label} must be in [{lo * 1e3:g}, {hi * 1e3:g}] mm, got {value * 1e3:.4g} mm"


@dataclass(frozen=True, eq=False)
class ClosureLine:
    """The line along which the resection is closed: ``start``/``end`` (3,) m, through the
    area centre; ``plane_normal`` (3,) the normal of the suture plane (spanned by the line
    and the area normal); ``width`` m, the area's extent across the line."""

    start: np.ndarray
    end: np.ndarray
    plane_normal: np.ndarray
    width: float

    @property
    def direction(self) -> np.ndarray:
        d = self.end - self.start
        return d / np.linalg.norm(d)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))


@dataclass(frozen=True, eq=False)
class ResectionVolume:
    """A closed, outward-oriented, watertight volume mesh and its construction points.

    ``vertices`` (V, 3), ``faces`` (F, 3): the mesh. ``border`` (k, 3) Pv(i) on the surface
    (un-lifted), ``border_surface_vertices`` (k,) their surface vertex indices, ``halfway``
    (k, 3) Phw(i), ``apex`` (3,) Pc; ``ring_vertices``/``halfway_vertices`` (k,) and
    ``apex_vertex``: where the lifted ring, Phw(i) and Pc sit in ``vertices`` (UI drag handles).
    ``centre``/``normal`` (3,): the frame; ``base`` (3,): the point the depths are measured
    from. ``volume``: enclosed volume, m^3.
    """

    vertices: np.ndarray
    faces: np.ndarray
    border: np.ndarray
    border_surface_vertices: np.ndarray
    halfway: np.ndarray
    apex: np.ndarray
    ring_vertices: np.ndarray
    halfway_vertices: np.ndarray
    apex_vertex: int
    centre: np.ndarray
    base: np.ndarray
    normal: np.ndarray
    closure: ClosureLine
    params: ResectionParams
    volume: float
    surface_faces: int

    def mesh(self) -> trimesh.Trimesh:
        """The volume as a new trimesh (for drawing and booleans)."""
        return trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)


def closure_line(border: np.ndarray, centre: np.ndarray, normal: np.ndarray) -> ClosureLine:
    """Principal axis of the border points (k, 3) across ``normal``, through ``centre``."""
    rel = border - centre
    radial = rel - np.outer(rel @ normal, normal)
    _, vecs = np.linalg.eigh(radial.T @ radial)
    axis = vecs[:, 2]
    t = radial @ axis
    side = np.cross(normal, axis)
    w = radial @ side
    return ClosureLine(
        start=readonly(centre + t.min() * axis),
        end=readonly(centre + t.max() * axis),
        plane_normal=readonly(side / np.linalg.norm(side)),
        width=float(w.max() - w.min()),
    )


def resection_volume(
    surface: trimesh.Trimesh, selection: Selection, params: ResectionParams | None = None
) -> ResectionVolume:
    """The cone-like resection volume of ``selection`` on ``surface`` (see the module text).

    Raises :class:`ParameterRangeError` for parameters out of range,
    :class:`SelectionMismatchError` if the selection was made on another surface, and
    :class:`InvalidVolumeError` if the shape folds onto itself (e.g. after extreme drags).
    """
    if selection.surface_faces != len(surface.faces):
        raise SelectionMismatchError("the selection was made on a different surface")
    k = len(selection.border)
    params = (params or ResectionParams()).validated(k)
    n = np.asarray(selection.normal, dtype=float)
    c = np.asarray(selection.centre, dtype=float)
    pv = np.asarray(selection.border_points, dtype=float)
    rel = pv - c
    radial = rel - np.outer(rel @ n, n)
    patch = np.asarray(surface.faces, dtype=np.int64)[selection.faces]
    used, local = np.unique(patch, return_inverse=True)
    area_points = np.asarray(surface.vertices, dtype=float)[used]
    base = c + min(0.0, float(((area_points - c) @ n).min())) * n
    apex = base - params.apex_depth * n
    halfway = base - params.halfway_depth * n + params.halfway_scale * radial
    if params.halfway_offsets is not None:
        halfway = halfway + params.halfway_offsets
    cap = area_points + params.lift * n
    ring = np.searchsorted(used, selection.border)
    m = len(used)
    hw = m + np.arange(k)
    tip = m + k
    i = np.arange(k)
    j = (i + 1) % k
    faces = np.concatenate(
        [
            local.reshape(-1, 3),
            np.stack([ring[j], ring[i], hw[i]], axis=1),
            np.stack([ring[j], hw[i], hw[j]], axis=1),
            np.stack([hw[j], hw[i], np.full(k, tip)], axis=1),
        ]
    )
    vertices = np.concatenate([cap, halfway, apex[None]])
    volume = _checked_volume(vertices, faces, len(selection.faces))
    return ResectionVolume(
        vertices=readonly(vertices),
        faces=readonly(faces),
        border=readonly(pv),
        border_surface_vertices=readonly(selection.border),
        halfway=readonly(halfway),
        apex=readonly(apex),
        ring_vertices=readonly(ring),
        halfway_vertices=readonly(hw),
        apex_vertex=int(tip),
        centre=readonly(c),
        base=readonly(base),
        normal=readonly(n),
        closure=closure_line(pv, c, n),
        params=params,
        volume=volume,
        surface_faces=len(surface.faces),
    )


def _unique_edges(faces: np.ndarray) -> np.ndarray:
    return np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)


def _barycentric_grid(corners: int, m: int) -> np.ndarray:
    """(G, corners) barycentric coordinates of a grid with ``m`` divisions per edge."""
    if corners == 2:
        t = np.arange(m + 1) / m
        return np.stack([1.0 - t, t], axis=1)
    i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
    keep = i + j <= m
    a, b = i[keep] / m, j[keep] / m
    return np.stack([1.0 - a - b, a, b], axis=1)


def _near_pairs(big: np.ndarray, small: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of large primitives ``big`` (B, c, 3) (segments or triangles) and
    small ones ``small`` (S, d, 3) that may touch: every pair sharing a point is included,
    pairs with disjoint bounding boxes are not. Broad phase: each large
    primitive is covered by grid points no farther than ``step`` from any of its points, and
    the small primitives within ``step`` + their half-size of those points come from k-d
    trees."""
    slo, shi = small.min(axis=1), small.max(axis=1)
    reach = 0.5 * float(np.linalg.norm(shi - slo, axis=1).max())
    step = max(4.0 * reach, 1e-12)
    longest = np.max(np.linalg.norm(big - np.roll(big, 1, axis=1), axis=2), axis=1)
    divisions = np.maximum(1, np.ceil(longest / step)).astype(np.int64)
    samples, owner = [], []
    for m in np.unique(divisions):
        which = np.flatnonzero(divisions == m)
        grid = _barycentric_grid(big.shape[1], int(m))
        samples.append(np.einsum("gc,bci->bgi", grid, big[which]).reshape(-1, 3))
        owner.append(np.repeat(which, len(grid)))
    owner = np.concatenate(owner)
    near = cKDTree(np.concatenate(samples)).sparse_distance_matrix(
        cKDTree(0.5 * (slo + shi)), step + reach, output_type="ndarray"
    )
    i, j = owner[near["i"]], near["j"].astype(np.int64)
    key = np.unique(i * len(small) + j)
    i, j = key // len(small), key % len(small)
    blo, bhi = big.min(axis=1), big.max(axis=1)
    keep = np.all((blo[i] <= shi[j]) & (bhi[i] >= slo[j]), axis=1)
    return i[keep], j[keep]


def _overlapping_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs of primitives ``a`` (A, c, 3) and ``b`` (B, d, 3) whose bounding boxes
    overlap (brute force, for small sets)."""
    alo, ahi, blo, bhi = a.min(axis=1), a.max(axis=1), b.min(axis=1), b.max(axis=1)
    overlap = np.ones((len(a), len(b)), dtype=bool)
    for k in range(3):
        overlap &= alo[:, k, None] <= bhi[None, :, k]
        overlap &= ahi[:, k, None] >= blo[None, :, k]
    return np.nonzero(overlap)


def _crossings(vertices: np.ndarray, edges: np.ndarray, faces: np.ndarray, search: str) -> int:
    """How many (edge, triangle) pairs, sharing no vertex, cross each other. ``search``: which
    set holds the small primitives searched for with a k-d tree ('edges', 'faces'), or 'all'
    for a brute-force box test (also used whenever the sets are small)."""
    seg, tri = vertices[edges], vertices[faces]
    if len(edges) * len(faces) <= _BRUTE_FORCE_PAIRS:
        search = "all"
    if search == "edges":
        f, e = _near_pairs(tri, seg)
    elif search == "faces":
        e, f = _near_pairs(seg, tri)
    else:
        e, f = _overlapping_pairs(seg, tri)
    shared = (faces[f] == edges[e, :1]).any(axis=1) | (faces[f] == edges[e, 1:]).any(axis=1)
    e, f = e[~shared], f[~shared]
    t = tri[f]
    return int(segments_pierce_triangles(seg[e, 0], seg[e, 1], t[:, 0], t[:, 1], t[:, 2]).sum())


def _checked_volume(vertices: np.ndarray, faces: np.ndarray, walls_from: int) -> float:
    """Enclosed volume of the mesh; raises :class:`InvalidVolumeError` if it is not positive or
    a wall (faces from ``walls_from`` on) crosses the mesh. The top, a translated copy of a
    surface patch, cannot cross itself."""
    tri = vertices[faces]
    volume = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
    if volume <= 0:
        raise InvalidVolumeError(
            f"the resection volume is inside out or flat (signed volume {volume * 1e9:.3g} mm^3)"
        )
    walls, top = faces[walls_from:], faces[:walls_from]
    wall_edges = _unique_edges(walls)
    crossings = (
        _crossings(vertices, _unique_edges(top), walls, search="edges")
        + _crossings(vertices, wall_edges, top, search="faces")
        + _crossings(vertices, wall_edges, walls, search="all")
    )
    if crossings:
        raise InvalidVolumeError(
            f"the resection volume folds onto itself ({crossings} crossing edges); move the "
            "halfway vertices or the apex back, make the halfway scale smaller, or the "
            "halfway plane deeper"
        )
    return volume


def dragged_apex(volume: ResectionVolume, point: np.ndarray) -> ResectionParams:
    """Parameters with the apex moved to the projection of ``point`` (3,) onto the axis (the
    apex moves only along the normal). The result is range-checked by :func:`resection_volume`."""
    depth = float((volume.base - np.asarray(point, dtype=float)) @ volume.normal)
    return replace(volume.params, apex_depth=depth)


def dragged_halfway(volume: ResectionVolume, i: int, point: np.ndarray) -> ResectionParams:
    """Parameters with halfway vertex Phw(``i``) moved to ``point`` (3,) (freely: along and
    across the normal, paper Figure 5)."""
    k = len(volume.halfway)
    if not 0 <= i < k:
        raise ParameterRangeError(f"halfway vertex index {i} out of range 0..{k - 1}")
    base = volume.params.halfway_offsets
    offsets = np.zeros((k, 3)) if base is None else np.array(base, dtype=float)
    offsets[i] += np.asarray(point, dtype=float) - volume.halfway[i]
    return replace(volume.params, halfway_offsets=offsets)
