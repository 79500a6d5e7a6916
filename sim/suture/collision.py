"""Surface-only self-collision of the two wound walls (the FE mesh itself never collides).

The colliding points are samples on the wound faces of the embedded surface, a barycentric
lattice on every face fine enough that neighbouring samples are at most ``spacing`` apart
(the cut faces of a resection are large triangles, so their vertices alone would let the
walls pass through each other). A sample is a fixed barycentric combination of its face's
three vertices, which are themselves embedded in the FE mesh, so it stays on the deformed
surface. Faces are split into the two walls by the side of the suture plane they start on.

At every evaluation each sample of one wall is paired with the nearest sample of the other;
with the other face's outward unit normal ``n`` (lagged: taken at the current state and held
fixed for the tangent) the signed gap is ``phi = (q_a - q_b) . n``. A pair is in contact when
``phi < thickness``, the two faces face each other (``n_a . n_b < 0``) and the samples are
closer than ``reach``; the penalty energy ``k/2 (thickness - phi)^2`` pushes them apart along
``n``, equally and oppositely. Both directions (wall +1 against wall -1 and back) count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from sim.suture.embedded import NodeCombination, differences, scatter


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals of triangles (right-hand rule)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def _barycentric_lattice(level: int) -> np.ndarray:
    """(k, 3) barycentric coordinates of a triangle lattice with ``level`` divisions."""
    ij = [(i, j) for i in range(level + 1) for j in range(level + 1 - i)]
    b = np.array([[level - i - j, i, j] for i, j in ij], dtype=float) / level
    return b


def face_samples(
    vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Samples on the faces ``face_ids``: (face of each sample (K,), barycentric (K, 3)).

    Each face gets a lattice with ``ceil(longest edge / spacing)`` divisions (shared edges and
    vertices are sampled by both faces; harmless for a penalty)."""
    if not spacing > 0:
        raise ValueError(f"sample spacing must be > 0 m, got {spacing!r}")
    tri = vertices[faces[face_ids]]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    levels = np.maximum(1, np.ceil(edges / spacing).astype(int))
    out_f, out_b = [], []
    for level in np.unique(levels):
        fs = face_ids[levels == level]
        b = _barycentric_lattice(int(level))
        out_f.append(np.repeat(fs, len(b)))
        out_b.append(np.tile(b, (len(fs), 1)))
    return np.concatenate(out_f), np.concatenate(out_b)


def sample_combinations(
    surface: NodeCombination, faces: np.ndarray, sample_face: np.ndarray, bary: np.ndarray
) -> NodeCombination:
    """Samples as node combinations: barycentric mixes of their face's vertex combinations."""
    corners = faces[sample_face]  # (K, 3)
    nodes = surface.nodes[corners].reshape(len(corners), -1)
    weights = (surface.weights[corners] * bary[:, :, None]).reshape(len(corners), -1)
    return NodeCombination(nodes, weights)


@dataclass(frozen=True)
class WallContact:
    """Penalty contact between the samples of two walls.

    ``surface``: every surface vertex as a node combination; ``faces`` (F, 3): the surface
    triangles; ``samples``: the contact samples as node combinations, ``sample_face`` (K,)
    their faces and ``sample_side`` (K,) their wall (+1 or -1). ``stiffness`` N/m per pair,
    ``thickness`` and ``reach`` m. ``forces(x)``: nodal positions ``x`` (N, 3) ->
    ``(f (N, 3), df/dx (3N, 3N) csr)`` (lagged normals).
    """

    surface: NodeCombination
    faces: np.ndarray
    samples: NodeCombination
    sample_face: np.ndarray
    sample_side: np.ndarray
    stiffness: float
    thickness: float
    reach: float
    node_count: int

    def __post_init__(self):
        if not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise ValueError(f"contact stiffness must be > 0 N/m, got {self.stiffness!r}")
        if not (self.thickness >= 0 and self.reach > self.thickness):
            raise ValueError("contact needs 0 <= thickness < reach (m)")

    def pairs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Active pairs at nodal positions ``x``: (sample a (P,), sample b (P,), unit normal
        (P, 3) along which a is pushed, gap phi (P,) m)."""
        p = self.samples.values(x)
        used = np.unique(self.sample_face)
        verts = self.surface.subset(np.unique(self.faces[used])).values(x)
        lookup = np.full(len(self.surface), -1, dtype=np.int64)
        lookup[np.unique(self.faces[used])] = np.arange(len(verts))
        normals = np.zeros((len(self.faces), 3))
        normals[used] = face_normals(verts, lookup[self.faces[used]])
        n_sample = normals[self.sample_face]
        plus = np.flatnonzero(self.sample_side > 0)
        minus = np.flatnonzero(self.sample_side < 0)
        out = []
        for mine, other in ((plus, minus), (minus, plus)):
            if len(mine) == 0 or len(other) == 0:
                continue
            dist, j = cKDTree(p[other]).query(p[mine], distance_upper_bound=self.reach)
            ok = np.isfinite(dist)
            a, b = mine[ok], other[j[ok]]
            n = n_sample[b]
            phi = np.einsum("kd,kd->k", p[a] - p[b], n)
            facing = np.einsum("kd,kd->k", n_sample[a], n) < 0.0
            active = facing & (phi < self.thickness)
            out.append((a[active], b[active], n[active], phi[active]))
        if not out:
            z = np.zeros(0, dtype=np.int64)
            return z, z, np.zeros((0, 3)), np.zeros(0)
        return tuple(np.concatenate(parts) for parts in zip(*out, strict=True))

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        a, b, n, phi = self.pairs(x)
        combo = differences(self.samples.subset(a), self.samples.subset(b))
        f = (self.stiffness * (self.thickness - phi))[:, None] * n
        k = self.stiffness * n[:, :, None] * n[:, None, :]
        return scatter(combo, f, -k, self.node_count)
