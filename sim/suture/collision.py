"""Surface-only self-collision of the two wound walls (the FE mesh itself never collides).

The colliding points are samples on the wound faces of the embedded surface, a barycentric
lattice on every face fine enough that neighbouring samples are at most ``spacing`` apart
(the cut faces of a resection are large triangles, so their vertices alone would let the
walls pass through each other). A sample is a fixed barycentric combination of its face's
three vertices, which are themselves embedded in the FE mesh, so it stays on the deformed
surface. Faces are split into the two walls by the side of the suture plane they start on.

Gap of sample ``a`` to the other wall: a kernel-weighted mean over the other wall's samples
``b`` within ``reach`` of the signed distances to their tangent planes::

    phi_a = sum_b w_ab (q_a - q_b) . n_b / W_a,    W_a = sum_b w_ab,
    w_ab = (1 - |q_a - q_b|^2 / reach^2)^2 * max(0, -n_a . n_b)

(``n`` outward unit face normals; the last factor keeps only faces that face each other).
Penalty: the force on ``phi_a`` is ``k chi_a s(thickness - phi_a)`` with the softplus ``s(u) =
w log(1 + exp(u / w))`` of width ``w = softness`` (a smoothed ``max(0, u)``: the contact
stiffens gradually from ``w`` before touching, so a Newton iteration sees it coming) and
``chi_a = min(1, W_a)``, so the force fades as the other wall leaves the reach. Weights,
normals and ``chi`` are lagged (taken at the current state, held fixed in the tangent);
everything is continuous in the positions, which a Newton line search needs (nearest-pair
contact jumps whenever the nearest sample changes). Forces are equal and opposite: a is pushed
along the mean normal of the other wall, the b's back along theirs. Both walls are evaluated
against each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from sim.suture.embedded import NodeCombination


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
    """Penalty contact between the samples of two walls (see the module docstring).

    ``surface``: every surface vertex as a node combination; ``faces`` (F, 3): the surface
    triangles; ``samples``: the contact samples as node combinations, ``sample_face`` (K,)
    their faces and ``sample_side`` (K,) their wall (+1 or -1). ``stiffness`` N/m per
    sample, ``thickness``, ``softness`` and ``reach`` m. ``forces(x)``: nodal positions
    ``x`` (N, 3) -> ``(f (N, 3), df/dx (3N, 3N) csr)`` (lagged weights and normals).
    """

    surface: NodeCombination
    faces: np.ndarray
    samples: NodeCombination
    sample_face: np.ndarray
    sample_side: np.ndarray
    stiffness: float
    thickness: float
    softness: float
    reach: float
    node_count: int

    def __post_init__(self):
        if not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise ValueError(f"contact stiffness must be > 0 N/m, got {self.stiffness!r}")
        if not (self.thickness >= 0 and self.softness > 0 and self.reach > self.thickness):
            raise ValueError("contact needs 0 <= thickness < reach and softness > 0 (m)")

    def _normals(self, x: np.ndarray) -> np.ndarray:
        used = np.unique(self.sample_face)
        corners = np.unique(self.faces[used])
        lookup = np.full(len(self.surface), -1, dtype=np.int64)
        lookup[corners] = np.arange(len(corners))
        verts = self.surface.subset(corners).values(x)
        normals = np.zeros((len(self.faces), 3))
        normals[used] = face_normals(verts, lookup[self.faces[used]])
        return normals[self.sample_face]

    def gaps(self, x: np.ndarray):
        """At nodal positions ``x``: (sample a (P,), gap phi (P,) m, chi (P,), and the
        neighbour lists as (row in a (Q,), sample b (Q,), normalised weight (Q,))) for the
        samples with at least one facing neighbour."""
        p = self.samples.values(x)
        n = self._normals(x)
        rows_a, rows_b = [], []
        for s in (1, -1):
            mine = np.flatnonzero(self.sample_side == s)
            other = np.flatnonzero(self.sample_side == -s)
            if len(mine) == 0 or len(other) == 0:
                continue
            near = cKDTree(p[mine]).sparse_distance_matrix(
                cKDTree(p[other]), self.reach, output_type="ndarray"
            )
            rows_a.append(mine[near["i"]])
            rows_b.append(other[near["j"]])
        if not rows_a or sum(len(r) for r in rows_a) == 0:
            z = np.zeros(0, dtype=np.int64)
            return z, np.zeros(0), np.zeros(0), (z, z, np.zeros(0))
        a, b = np.concatenate(rows_a), np.concatenate(rows_b)
        d2 = np.einsum("kd,kd->k", p[a] - p[b], p[a] - p[b])
        w = (1.0 - d2 / self.reach**2) ** 2 * np.maximum(0.0, -np.einsum("kd,kd->k", n[a], n[b]))
        ok = w > 0
        a, b, w = a[ok], b[ok], w[ok]
        samples, row = np.unique(a, return_inverse=True)
        W = np.bincount(row, weights=w, minlength=len(samples))
        signed = np.einsum("kd,kd->k", p[a] - p[b], n[b])
        phi = np.bincount(row, weights=w * signed, minlength=len(samples)) / W
        return samples, phi, np.minimum(1.0, W), (row, b, w / W[row])

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        n3 = 3 * self.node_count
        samples, phi, chi, (row, b, wn) = self.gaps(x)
        u = (self.thickness - phi) / self.softness
        active = u > -8.0
        force = np.zeros((self.node_count, 3))
        if not active.any():
            return force, sp.csr_matrix((n3, n3))
        n = self._normals(x)
        keep = active[row]
        row, b, wn = row[keep], b[keep], wn[keep]
        index = np.full(len(samples), -1, dtype=np.int64)
        index[active] = np.arange(active.sum())
        row = index[row]
        samples, chi, u = samples[active], chi[active], u[active]
        P = len(samples)
        # gradient of phi_a: + mean normal on a's nodes, - w n_b on each b's nodes
        mean_n = np.zeros((P, 3))
        np.add.at(mean_n, row, wn[:, None] * n[b])
        na, wa = self.samples.nodes[samples], self.samples.weights[samples]  # (P, M)
        nb, wb = self.samples.nodes[b], self.samples.weights[b]  # (Q, M)
        d = np.arange(3)
        r_a = np.broadcast_to(np.arange(P)[:, None, None], na.shape + (3,))
        c_a = 3 * na[:, :, None] + d
        v_a = wa[:, :, None] * mean_n[:, None, :]
        r_b = np.broadcast_to(row[:, None, None], nb.shape + (3,))
        c_b = 3 * nb[:, :, None] + d
        v_b = -(wb * wn[:, None])[:, :, None] * n[b][:, None, :]
        G = sp.csr_matrix(
            (
                np.concatenate([v_a.ravel(), v_b.ravel()]),
                (
                    np.concatenate([r_a.ravel(), r_b.ravel()]),
                    np.concatenate([c_a.ravel(), c_b.ravel()]),
                ),
            ),
            shape=(P, n3),
        )
        k = self.stiffness * chi
        push = self.softness * np.logaddexp(0.0, u)  # softplus
        slope = 0.5 * (1.0 + np.tanh(0.5 * u))  # its derivative, the logistic function
        f = G.T @ (k * push)
        dfdx = -(G.T @ sp.diags(k * slope) @ G)
        return f.reshape(-1, 3), dfdx.tocsr()
