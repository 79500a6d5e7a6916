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

from sim.fem.loads import add_rows
from sim.suture.embedded import NodeCombination


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals of triangles (right-hand rule)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def face_samples(
    vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Samples on the faces ``face_ids``, each point once: (face of each sample (K,),
    barycentric coordinates in that face (K, 3)).

    The faces' vertices; points along every edge longer than ``spacing`` (``ceil(L /
    spacing) - 1`` of them, evenly spaced); and the interior points of a triangle lattice
    with ``ceil(longest edge / spacing)`` divisions on each face."""
    if not spacing > 0:
        raise ValueError(f"sample spacing must be > 0 m, got {spacing!r}")
    face_ids = np.asarray(face_ids, dtype=np.int64)
    tri = faces[face_ids]
    out_f, out_b = [], []
    # vertices: each once, on the first listed face that has it
    corner = tri.ravel()
    _, first = np.unique(corner, return_index=True)
    out_f.append(face_ids[first // 3])
    out_b.append(np.eye(3)[first % 3])
    # edges: each once, on the first face that has it
    pairs = np.array([[0, 1], [1, 2], [2, 0]])
    ends = tri[:, pairs].reshape(-1, 2)
    _, first = np.unique(np.sort(ends, axis=1), axis=0, return_index=True)
    lengths = np.linalg.norm(vertices[ends[first, 0]] - vertices[ends[first, 1]], axis=1)
    count = np.ceil(lengths / spacing).astype(int) - 1
    for n in np.unique(count[count > 0]):
        rows = first[count == n]
        t = np.arange(1, n + 1) / (n + 1)
        local = pairs[rows % 3]  # (r, 2) corner indices within the face
        bary = np.zeros((len(rows), n, 3))
        r = np.arange(len(rows))[:, None]
        bary[r, :, local[:, :1]] = 1.0 - t
        bary[r, :, local[:, 1:]] = t
        out_f.append(np.repeat(face_ids[rows // 3], n))
        out_b.append(bary.reshape(-1, 3))
    # interiors
    edges = np.linalg.norm(vertices[tri] - vertices[np.roll(tri, 1, axis=1)], axis=2)
    levels = np.ceil(edges.max(axis=1) / spacing).astype(int)
    for level in np.unique(levels[levels >= 3]):
        ij = [(i, j) for i in range(1, level) for j in range(1, level - i)]
        bary = np.array([[level - i - j, i, j] for i, j in ij], dtype=float) / level
        fs = face_ids[levels == level]
        out_f.append(np.repeat(fs, len(bary)))
        out_b.append(np.tile(bary, (len(fs), 1)))
    return np.concatenate(out_f), np.concatenate(out_b)


def sample_combinations(
    surface: NodeCombination, faces: np.ndarray, sample_face: np.ndarray, bary: np.ndarray
) -> NodeCombination:
    """Samples as node combinations: barycentric mixes of their face's vertex combinations,
    with repeated nodes merged (padded with zero weights on the first node)."""
    corners = faces[sample_face]  # (K, 3)
    nodes = surface.nodes[corners].reshape(len(corners), -1)
    weights = (surface.weights[corners] * bary[:, :, None]).reshape(len(corners), -1)
    order = np.argsort(nodes, axis=1, kind="stable")
    nodes = np.take_along_axis(nodes, order, axis=1)
    weights = np.take_along_axis(weights, order, axis=1)
    new = np.ones(nodes.shape, dtype=bool)
    new[:, 1:] = nodes[:, 1:] != nodes[:, :-1]
    slot = np.cumsum(new, axis=1) - 1
    width = int(slot.max()) + 1
    merged_nodes = np.repeat(nodes[:, :1], width, axis=1)
    merged_weights = np.zeros((len(nodes), width))
    rows = np.broadcast_to(np.arange(len(nodes))[:, None], nodes.shape)
    merged_nodes[rows[new], slot[new]] = nodes[new]
    np.add.at(merged_weights, (rows, slot), weights)
    return NodeCombination(merged_nodes, merged_weights)


@dataclass(frozen=True)
class WallContact:
    """Penalty contact between the samples of two walls (see the module docstring).

    ``surface``: every surface vertex as a node combination; ``faces`` (F, 3): the surface
    triangles; ``samples``: the contact samples as node combinations, ``sample_face`` (K,)
    their faces and ``sample_side`` (K,) their wall (+1 or -1). ``stiffness`` N/m per
    sample, ``thickness``, ``softness`` and ``reach`` m. ``forces(x)``: nodal positions
    ``x`` (N, 3) -> ``(f (N, 3), df/dx (3N, 3N) csr)`` (lagged weights and normals);
    ``force(x)``: ``f`` alone, for residual evaluations.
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
        # a large wound's widened sampling has ~10^6 pairs: each gather and sort counts
        dp, n_b = p[a] - p[b], n[b]
        d2 = np.einsum("kd,kd->k", dp, dp)
        w = (1.0 - d2 / self.reach**2) ** 2 * np.maximum(0.0, -np.einsum("kd,kd->k", n[a], n_b))
        ok = w > 0
        a, b, w, dp, n_b = a[ok], b[ok], w[ok], dp[ok], n_b[ok]
        present = np.zeros(len(p), dtype=bool)  # np.unique(a, return_inverse=True), no sort
        present[a] = True
        samples = np.flatnonzero(present)
        row = (np.cumsum(present) - 1)[a]
        W = np.bincount(row, weights=w, minlength=len(samples))
        signed = np.einsum("kd,kd->k", dp, n_b)
        phi = np.bincount(row, weights=w * signed, minlength=len(samples)) / W
        return samples, phi, np.minimum(1.0, W), (row, b, w / W[row])

    def touching(self, x: np.ndarray) -> bool:
        """Whether any sample is within ``thickness`` of the other wall at ``x`` (the walls
        touch: the penalty is past its smoothed onset)."""
        _, phi, _, _ = self.gaps(x)
        return bool(np.any(phi <= self.thickness))

    def _active(self, x: np.ndarray):
        """The samples in contact at ``x`` and what their force needs, or None: (P, index in
        the active samples of each neighbour pair (Q,), neighbour b (Q,), normalised weight
        (Q,), normals n of every sample (K, 3), mean facing normal (P, 3), sample nodes and
        weights (P, M), k = stiffness * chi (P,), u = (thickness - phi) / softness (P,))."""
        samples, phi, chi, (row, b, wn) = self.gaps(x)
        u = (self.thickness - phi) / self.softness
        active = u > -8.0
        if not active.any():
            return None
        n = self._normals(x)
        keep = active[row]
        row, b, wn = row[keep], b[keep], wn[keep]
        index = np.full(len(samples), -1, dtype=np.int64)
        index[active] = np.arange(active.sum())
        row = index[row]
        samples, chi, u = samples[active], chi[active], u[active]
        # gradient of phi_a: + mean normal on a's nodes, - w n_b on each b's nodes
        mean_n = add_rows(row, wn[:, None] * n[b], len(samples))
        na, wa = self.samples.nodes[samples], self.samples.weights[samples]  # (P, M)
        return row, b, wn, n, mean_n, na, wa, self.stiffness * chi, u

    def force(self, x: np.ndarray) -> np.ndarray:
        """The nodal force (N, 3) alone: ``forces(x)[0]`` without building the tangent."""
        terms = self._active(x)
        if terms is None:
            return np.zeros((self.node_count, 3))
        row, b, wn, n, mean_n, na, wa, k, u = terms
        kp = k * self.softness * np.logaddexp(0.0, u)  # k times the softplus
        nb, wb = self.samples.nodes[b], self.samples.weights[b]
        on_a = wa[:, :, None] * (kp[:, None] * mean_n)[:, None, :]
        on_b = -(wb * wn[:, None])[:, :, None] * (kp[row][:, None] * n[b])[:, None, :]
        return add_rows(
            np.concatenate([na.ravel(), nb.ravel()]),
            np.concatenate([on_a.reshape(-1, 3), on_b.reshape(-1, 3)]),
            self.node_count,
        )

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        n3 = 3 * self.node_count
        terms = self._active(x)
        if terms is None:
            return np.zeros((self.node_count, 3)), sp.csr_matrix((n3, n3))
        row, b, wn, n, mean_n, na, wa, k, u = terms
        P = len(k)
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
        push = self.softness * np.logaddexp(0.0, u)  # softplus
        slope = 0.5 * (1.0 + np.tanh(0.5 * u))  # its derivative, the logistic function
        f = G.T @ (k * push)
        dfdx = -(G.T @ sp.diags(k * slope) @ G)
        return f.reshape(-1, 3), dfdx.tocsr()
