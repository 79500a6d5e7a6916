"""Surface-only self-collision of the two wound walls (the FE mesh itself never collides).

The colliding points are surface vertices near the wound, embedded in the FE mesh and split
into the two sides of the suture plane. At every evaluation each vertex of one side is paired
with the nearest vertex of the other side; with the other vertex's outward normal ``n``
(lagged: taken at the current state and held fixed for the tangent) the signed gap is
``phi = (q_a - q_b) . n``. A pair is in contact when ``phi < thickness`` and the two normals
face each other (``n_a . n_b < 0``) and the pair is closer than ``reach``; the penalty energy
``k/2 (thickness - phi)^2`` pushes the vertices apart along ``n``, equally and oppositely.
Both directions (side +1 against side -1 and back) are evaluated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from sim.suture.embedded import NodeCombination, differences, scatter


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of a triangle mesh."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


@dataclass(frozen=True)
class WallContact:
    """Penalty contact between the embedded surface vertices ``vertices_a`` and
    ``vertices_b`` (indices into the surface) of the two walls.

    ``surface``: all surface vertices as node combinations; ``faces`` (F, 3) the surface
    triangles (for the normals); ``stiffness`` N/m; ``thickness`` and ``reach`` m.
    Call with nodal positions ``x`` (N, 3) to get ``(f (N, 3), K (3N, 3N) csr)``, ``K = -df/dx``.
    """

    surface: NodeCombination
    faces: np.ndarray
    vertices_a: np.ndarray
    vertices_b: np.ndarray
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
        """Active pairs at nodal positions ``x``: (vertex a (K,), vertex b (K,), normal (K, 3)
        along which a is pushed, gap phi (K,) m)."""
        p = self.surface.values(x)
        normals = vertex_normals(p, self.faces)
        out = []
        for mine, other in ((self.vertices_a, self.vertices_b), (self.vertices_b, self.vertices_a)):
            if len(mine) == 0 or len(other) == 0:
                continue
            dist, j = cKDTree(p[other]).query(p[mine], distance_upper_bound=self.reach)
            ok = np.isfinite(dist)
            a, b = mine[ok], other[j[ok]]
            n = normals[b]
            phi = np.einsum("kd,kd->k", p[a] - p[b], n)
            facing = np.einsum("kd,kd->k", normals[a], n) < 0.0
            active = facing & (phi < self.thickness)
            out.append((a[active], b[active], n[active], phi[active]))
        if not out:
            z = np.zeros(0, dtype=np.int64)
            return z, z, np.zeros((0, 3)), np.zeros(0)
        return tuple(np.concatenate(parts) for parts in zip(*out, strict=True))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        a, b, n, phi = self.pairs(x)
        combo = differences(self.surface.subset(a), self.surface.subset(b))
        f = (self.stiffness * (self.thickness - phi))[:, None] * n
        k = self.stiffness * n[:, :, None] * n[:, None, :]
        return scatter(combo, f, k, self.node_count)
