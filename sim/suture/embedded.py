"""Force terms acting on combinations of FE nodes: the points (and point differences) carried
by a hex mesh through trilinear embedding weights.

A term acts on ``P`` vector quantities ``q_p = sum_m w[p, m] * x[n[p, m]]`` (an embedded point
has 8 nodes and weights summing to one; the difference of two embedded points has 16 nodes
and weights ``[w_a, -w_b]``). Given the generalised force ``f_p`` (P, 3) conjugate to ``q_p``
and its derivative ``j_p = d f_p / d q_p`` (P, 3, 3), the nodal force is ``F[n] = sum w f_p``
and its derivative ``dF/dx`` has the blocks ``dF/dx[n_a, n_b] = sum_p w_pa w_pb j_p``: the
``(f, dfdx)`` pair of the solver's force-term protocol (:class:`sim.fem.loads.ForceTerm`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from sim.fem.loads import add_rows
from sim.hexmesh import EmbeddedPoints


@dataclass(frozen=True)
class NodeCombination:
    """``P`` vector quantities ``q_p = sum_m weights[p, m] * x[nodes[p, m]]``.

    ``nodes``: (P, M) int; ``weights``: (P, M) float.
    """

    nodes: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return len(self.nodes)

    def values(self, x: np.ndarray) -> np.ndarray:
        """(P, 3) the quantities at nodal positions ``x`` (N, 3)."""
        return np.einsum("pm,pmd->pd", self.weights, x[self.nodes])

    def subset(self, rows: np.ndarray) -> NodeCombination:
        return NodeCombination(self.nodes[rows], self.weights[rows])


def embedded_points(points: EmbeddedPoints, hexes: np.ndarray) -> NodeCombination:
    """The embedded points as node combinations (M = 8)."""
    return NodeCombination(points.node_indices(hexes), points.weights)


def differences(a: NodeCombination, b: NodeCombination) -> NodeCombination:
    """``a - b`` row by row (M = M_a + M_b)."""
    if len(a) != len(b):
        raise ValueError(f"cannot subtract {len(b)} points from {len(a)} points")
    return NodeCombination(
        np.concatenate([a.nodes, b.nodes], axis=1),
        np.concatenate([a.weights, -b.weights], axis=1),
    )


def scatter_force(combo: NodeCombination, f: np.ndarray, node_count: int) -> np.ndarray:
    """Nodal force (N, 3) of generalised forces ``f`` (P, 3) acting on ``combo``."""
    if len(combo) == 0:
        return np.zeros((node_count, 3))
    w, n = combo.weights, combo.nodes
    return add_rows(n, w[:, :, None] * f[:, None, :], node_count)


def scatter(
    combo: NodeCombination, f: np.ndarray, j: np.ndarray, node_count: int
) -> tuple[np.ndarray, sp.csr_matrix]:
    """Nodal force (N, 3) and its derivative ``dF/dx`` (3N, 3N) csr of generalised forces
    ``f`` (P, 3) with derivative blocks ``j = df/dq`` (P, 3, 3) acting on ``combo``."""
    n3 = 3 * node_count
    force = scatter_force(combo, f, node_count)
    if len(combo) == 0:
        return force, sp.csr_matrix((n3, n3))
    w, n = combo.weights, combo.nodes
    ww = w[:, :, None] * w[:, None, :]  # (P, M, M)
    vals = ww[:, :, :, None, None] * j[:, None, None, :, :]  # (P, M, M, 3, 3)
    d = np.arange(3)
    rows = 3 * n[:, :, None, None, None] + d[None, None, None, :, None]
    cols = 3 * n[:, None, :, None, None] + d[None, None, None, None, :]
    rows = np.broadcast_to(rows, vals.shape).ravel()
    cols = np.broadcast_to(cols, vals.shape).ravel()
    stiffness = sp.coo_matrix((vals.ravel(), (rows, cols)), shape=(n3, n3)).tocsr()
    return force, stiffness
