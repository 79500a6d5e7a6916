"""Closing the remaining hole after suturing (done by hand in MeshLab in the paper).

The wound walls, now pressed together inside the tongue, are removed; what remains is the
outer surface with a slit-shaped hole whose boundary is the rim: two near-coincident edges that
share their ends. The hole is zipped by a strip of triangles between the two edges, advancing
along whichever edge gives the shorter new diagonal. Where the two edges cross each other
(they zig-zag within the remaining gap) the strip would fold, so the seam is relaxed: the
seam vertices and their neighbours within one edge are moved towards the mean of their
neighbours (Laplacian smoothing, a few sweeps); if triangles still cross, the band grows ring
by ring until none does. The result is checked: watertight, consistently wound, positive volume.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from sim.intersections import count_self_intersections


class CloseError(RuntimeError):
    """The hole could not be closed into a valid surface."""

    code = "hole_not_closed"


@dataclass(frozen=True)
class ClosedSurface:
    """The sutured, closed surface: ``vertices`` (V, 3) m, ``faces`` (F, 3) int, and the seam
    (``seam``: (k,) int vertex indices of the former rim), ``self_intersections`` count."""

    vertices: np.ndarray
    faces: np.ndarray
    seam: np.ndarray
    self_intersections: int

    @property
    def trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def zipper(edge_a: np.ndarray, edge_b: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(T, 3) int triangles filling the hole between two vertex chains that share their first
    and last vertices (orientation not yet consistent)."""
    if edge_a[0] != edge_b[0] or edge_a[-1] != edge_b[-1]:
        raise CloseError("the two edges of the hole must share their end vertices")
    a, b = edge_a[1:-1], edge_b[1:-1]
    if len(a) == 0 and len(b) == 0:
        raise CloseError("the hole has only two vertices")
    if len(a) == 0 or len(b) == 0:
        chain = b if len(a) == 0 else a
        apex = edge_a[0]
        full = np.concatenate([chain, [edge_a[-1]]])
        return np.stack([np.full(len(full) - 1, apex), full[:-1], full[1:]], axis=1)
    tris = [(edge_a[0], a[0], b[0])]
    i = j = 0
    while i < len(a) - 1 or j < len(b) - 1:
        if i == len(a) - 1:
            advance_a = False
        elif j == len(b) - 1:
            advance_a = True
        else:
            da = np.linalg.norm(positions[a[i + 1]] - positions[b[j]])
            db = np.linalg.norm(positions[a[i]] - positions[b[j + 1]])
            advance_a = da <= db
        if advance_a:
            tris.append((a[i], a[i + 1], b[j]))
            i += 1
        else:
            tris.append((a[i], b[j + 1], b[j]))
            j += 1
    tris.append((a[-1], edge_a[-1], b[-1]))
    return np.array(tris, dtype=np.int64)


def close_wound(
    vertices: np.ndarray,
    faces: np.ndarray,
    wound_faces: np.ndarray,
    edge_a: np.ndarray,
    edge_b: np.ndarray,
    other_loops: tuple[np.ndarray, ...] = (),
    max_rings: int = 4,
) -> ClosedSurface:
    """Remove the wound faces and zip the rim ``edge_a``/``edge_b`` (vertex chains sharing
    their ends, indices into ``vertices``) closed; further small rim loops ``other_loops`` are
    filled by a zipper between their halves; a folded seam is relaxed over at most
    ``max_rings`` rings of neighbours (see the module docstring). Raises
    :class:`CloseError` if the result is not a watertight, consistently oriented surface."""
    vertices = np.asarray(vertices, dtype=float)
    keep = np.asarray(faces)[~np.asarray(wound_faces, dtype=bool)]
    patches = [zipper(edge_a, edge_b, vertices)]
    for loop in other_loops:
        half = len(loop) // 2
        other = np.concatenate([loop[:1], loop[half:][::-1]])
        patches.append(zipper(loop[: half + 1], other, vertices))
    all_faces = np.concatenate([keep, *patches])
    used = np.unique(all_faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    mesh = trimesh.Trimesh(vertices[used], remap[all_faces], process=False)
    trimesh.repair.fix_winding(mesh)
    if mesh.volume < 0:
        mesh.invert()
    hint = (
        ": the wound could not be closed into one surface; make the resection volume smaller "
        "(a shallower apex, or halfway vertices nearer the delineated area)"
    )
    if not mesh.is_watertight:
        raise CloseError("the closed surface is not watertight" + hint)
    if not mesh.is_winding_consistent:
        raise CloseError("the closed surface is not consistently oriented" + hint)
    seam = remap[np.unique(np.concatenate([edge_a, edge_b]))]
    v = np.array(mesh.vertices)
    f = np.asarray(mesh.faces)
    neighbours = mesh.vertex_neighbors
    v = relax(v, neighbours, band(neighbours, seam, 1), sweeps=5)
    crossings = count_self_intersections(v, f)
    for rings in range(2, max_rings + 1):
        if crossings == 0:
            break
        v = relax(v, neighbours, band(neighbours, seam, rings), sweeps=5 * rings)
        crossings = count_self_intersections(v, f)
    return ClosedSurface(v, f, seam, crossings)


def band(neighbours, seam: np.ndarray, rings: int) -> np.ndarray:
    """(k,) int: the seam vertices and every vertex within ``rings`` edges of them."""
    out = set(int(i) for i in seam)
    front = set(out)
    for _ in range(rings):
        front = {j for i in front for j in neighbours[i]} - out
        out |= front
    return np.array(sorted(out), dtype=np.int64)


def relax(vertices: np.ndarray, neighbours, moving: np.ndarray, sweeps: int) -> np.ndarray:
    """Laplacian smoothing of the ``moving`` vertices (the others stay): each sweep moves
    every moving vertex halfway to the mean of its neighbours."""
    v = vertices.copy()
    counts = np.array([len(neighbours[i]) for i in moving])
    flat = np.concatenate([np.asarray(neighbours[i], dtype=np.int64) for i in moving])
    owner = np.repeat(np.arange(len(moving)), counts)
    for _ in range(sweeps):
        mean = np.zeros((len(moving), 3))
        np.add.at(mean, owner, v[flat])
        v[moving] = 0.5 * v[moving] + 0.5 * mean / counts[:, None]
    return v
