"""Voxel hex FE meshes from any watertight surface.

A regular grid of cubic cells of edge ``h = element_volume ** (1/3)``; a cell becomes an element
iff its centroid is inside the surface. The inside test is a z-ray parity count per grid column:
each triangle is rasterised onto the columns its xy-projection covers, the crossing heights
are binned into the column's cells, and a cumulative sum gives the parity at every cell centre
at once (no per-cell ray casts). The grid's y origin is a multiple of ``h`` so the node planes
are mirror-symmetric about the mid-sagittal plane y = 0.

Nodes are shared on the grid and numbered in lexicographic grid order; element node order is
the one drawn in :mod:`sim.hexmesh`.

Fixed nodes (transfer rule): a voxel node is fixed to the jaw (hyoid) if it lies within one grid
spacing ``h`` of a jaw (hyoid) attachment node of the reference model; an attachment node with no
voxel node that close fixes its nearest voxel node instead, so every attachment is represented.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from sim.hexmesh import HEX_CORNERS, EmbeddedPoints, HexMesh, trilinear_weights

MAX_ELEMENTS = 2_000_000


class VoxelMeshError(ValueError):
    """The voxel mesh cannot be built with these inputs."""


@dataclass(frozen=True)
class Attachments:
    """Reference attachment points (m) whose nearby voxel nodes get fixed, and the tip."""

    jaw: np.ndarray  # (a, 3)
    hyoid: np.ndarray  # (b, 3)
    tip: np.ndarray  # (3,)


@dataclass(frozen=True)
class VoxelMesh:
    """A voxel hex mesh of a surface, with the surface embedded in it.

    ``cells``: (E, 3) int grid index of each element; ``origin``: (3,) position of grid node
    (0, 0, 0); ``spacing``: cell edge h in m. ``surface_embedding`` carries the surface
    vertices, ``tip`` the tongue-tip point (the surface vertex nearest the reference tip,
    index ``tip_vertex``). ``jaw_nodes``/``hyoid_nodes`` index ``mesh.nodes``; ``mesh.fixed``
    is their union.
    """

    mesh: HexMesh
    spacing: float
    origin: np.ndarray
    cells: np.ndarray
    surface_vertices: np.ndarray
    surface_faces: np.ndarray
    surface_embedding: EmbeddedPoints
    tip_vertex: int
    tip: EmbeddedPoints
    jaw_nodes: np.ndarray
    hyoid_nodes: np.ndarray

    @property
    def element_volume(self) -> float:
        return self.spacing**3

    @property
    def volume(self) -> float:
        """Total element volume, m^3."""
        return self.element_volume * len(self.cells)

    def embed(self, points: np.ndarray) -> EmbeddedPoints:
        """Embed arbitrary points (P, 3) in this mesh (see :func:`embed_in_grid`)."""
        return embed_in_grid(points, self.cells, self.origin, self.spacing)


def inside_cell_centres(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, h: float, shape: tuple
) -> np.ndarray:
    """(nx, ny, nz) bool: which cell centres of the grid lie inside the closed surface."""
    nx, ny, nz = shape
    tri = vertices[faces]  # (F, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    # column index range covered by each triangle's xy bounding box (column centres at i+0.5)
    lo = np.ceil((tri[:, :, :2].min(axis=1) - origin[:2]) / h - 0.5).astype(np.int64)
    hi = np.floor((tri[:, :, :2].max(axis=1) - origin[:2]) / h - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, np.array([nx - 1, ny - 1]))
    span = np.maximum(hi - lo + 1, 0)
    count = span[:, 0] * span[:, 1]
    f = np.repeat(np.arange(len(faces)), count)
    if f.size == 0:
        return np.zeros(shape, dtype=bool)
    k = np.arange(f.size) - np.repeat(np.cumsum(count) - count, count)
    ci = lo[f, 0] + k % span[f, 0]
    cj = lo[f, 1] + k // span[f, 0]
    px = origin[0] + (ci + 0.5) * h
    py = origin[1] + (cj + 0.5) * h
    ax, ay, bx, by, cx, cy = a[f, 0], a[f, 1], b[f, 0], b[f, 1], c[f, 0], c[f, 1]
    d = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
    w1 = ((bx - px) * (cy - py) - (cx - px) * (by - py)) / np.where(d == 0, 1, d)
    w2 = ((cx - px) * (ay - py) - (ax - px) * (cy - py)) / np.where(d == 0, 1, d)
    w3 = 1.0 - w1 - w2
    hit = (d != 0) & (w1 >= 0) & (w2 >= 0) & (w3 >= 0)
    z = w1 * a[f, 2] + w2 * b[f, 2] + w3 * c[f, 2]
    ci, cj, z = ci[hit], cj[hit], z[hit]
    # first cell whose centre lies above the crossing
    kz = np.clip(np.ceil((z - origin[2]) / h - 0.5).astype(np.int64), 0, nz)
    crossings = np.zeros((nx, ny, nz + 1), dtype=np.int32)
    np.add.at(crossings, (ci, cj, kz), 1)
    return (np.cumsum(crossings, axis=2)[:, :, :nz] % 2) == 1


def grid_nodes(cells: np.ndarray, origin: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Shared nodes of the cells: ((N, 3) positions, (E, 8) hexes)."""
    corners = cells[:, None, :] + HEX_CORNERS.astype(np.int64)[None, :, :]  # (E, 8, 3)
    dims = corners.reshape(-1, 3).max(axis=0) + 1
    keys = np.ravel_multi_index(corners.reshape(-1, 3).T, dims)
    unique, inverse = np.unique(keys, return_inverse=True)
    ijk = np.stack(np.unravel_index(unique, dims), axis=1)
    return origin + ijk * h, inverse.reshape(-1, 8)


def embed_in_grid(
    points: np.ndarray, cells: np.ndarray, origin: np.ndarray, h: float
) -> EmbeddedPoints:
    """Embed points in the grid cells: a point inside an element gets that element's trilinear
    weights; a point outside every element gets the nearest element (by centroid) and its
    extrapolated trilinear weights. Because the elements are axis-aligned cubes the map is
    affine, so the weights reproduce the point exactly in both cases."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    dims = cells.max(axis=0) + 1
    lookup = np.full(int(np.prod(dims)), -1, dtype=np.int64)
    lookup[np.ravel_multi_index(cells.T, dims)] = np.arange(len(cells))
    ijk = np.floor((points - origin) / h).astype(np.int64)
    valid = np.all((ijk >= 0) & (ijk < dims), axis=1)
    element = np.full(len(points), -1, dtype=np.int64)
    element[valid] = lookup[np.ravel_multi_index(ijk[valid].T, dims)]
    missing = element < 0
    if missing.any():
        centres = origin + (cells + 0.5) * h
        _, element[missing] = cKDTree(centres).query(points[missing])
    local = (points - origin) / h - cells[element]
    return EmbeddedPoints(element=element, weights=trilinear_weights(local))


def _attached_nodes(nodes: np.ndarray, targets: np.ndarray, h: float) -> np.ndarray:
    tree = cKDTree(nodes)
    near = tree.query_ball_point(targets, r=h * (1.0 + 1e-9))
    hits = {j for row in near for j in row}
    _, nearest = tree.query(targets)
    hits.update(int(j) for j in np.atleast_1d(nearest))
    return np.array(sorted(hits), dtype=np.int64)


def voxelize(
    vertices: np.ndarray,
    faces: np.ndarray,
    element_volume: float,
    attachments: Attachments,
) -> VoxelMesh:
    """Voxel hex mesh of a closed, outward-oriented surface.

    ``vertices`` (V, 3) m, ``faces`` (F, 3) int; ``element_volume`` in m^3. Raises
    :class:`VoxelMeshError` for a non-positive element volume, a mesh over
    :data:`MAX_ELEMENTS` elements, a surface that is not closed (its inside is undefined:
    the parity test would fill columns through a hole) or one that encloses no element.
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if not np.isfinite(element_volume) or element_volume <= 0:
        raise VoxelMeshError(f"element volume must be positive, got {element_volume!r} m^3")
    if not trimesh.Trimesh(vertices, faces, process=False).is_watertight:
        raise VoxelMeshError(
            "the surface is not closed (an edge is not shared by exactly two triangles), so "
            "it has no inside to fill with elements"
        )
    h = float(element_volume) ** (1.0 / 3.0)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    ymax = max(abs(lo[1]), abs(hi[1]))
    origin = np.array([lo[0] - h, -h * (np.ceil(ymax / h) + 1), lo[2] - h])
    top = np.array([hi[0] + h, h * (np.ceil(ymax / h) + 1), hi[2] + h])
    shape = tuple(int(n) for n in np.ceil((top - origin) / h))
    estimate = float(np.prod(hi - lo)) / element_volume
    if estimate > 4 * MAX_ELEMENTS:
        raise VoxelMeshError(
            f"an element volume of {element_volume * 1e9:.4g} mm^3 would give far more than "
            f"{MAX_ELEMENTS:,} elements; choose a larger element volume"
        )
    inside = inside_cell_centres(vertices, faces, origin, h, shape)
    cells = np.argwhere(inside)
    if len(cells) > MAX_ELEMENTS:
        raise VoxelMeshError(
            f"an element volume of {element_volume * 1e9:.4g} mm^3 gives {len(cells):,} "
            f"elements, over the limit of {MAX_ELEMENTS:,}; choose a larger element volume"
        )
    if len(cells) == 0:
        raise VoxelMeshError(
            f"no cell centre of a {h * 1e3:.3g} mm grid lies inside the surface; choose a "
            "smaller element volume"
        )
    nodes, hexes = grid_nodes(cells, origin, h)
    embedding = embed_in_grid(vertices, cells, origin, h)
    tip_vertex = int(np.argmin(np.linalg.norm(vertices - attachments.tip, axis=1)))
    tip = EmbeddedPoints(embedding.element[[tip_vertex]], embedding.weights[[tip_vertex]])
    jaw = _attached_nodes(nodes, attachments.jaw, h)
    hyoid = _attached_nodes(nodes, attachments.hyoid, h)
    mesh = HexMesh(nodes, hexes, np.union1d(jaw, hyoid))
    return VoxelMesh(
        mesh=mesh,
        spacing=h,
        origin=origin,
        cells=cells,
        surface_vertices=vertices,
        surface_faces=faces,
        surface_embedding=embedding,
        tip_vertex=tip_vertex,
        tip=tip,
        jaw_nodes=jaw,
        hyoid_nodes=hyoid,
    )
