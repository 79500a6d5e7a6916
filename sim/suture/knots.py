"""Virtual knots (suture stage 2): the pairs of closest points on the two wound edges are
bound by stiff zero-length springs.

Pairing: every rim vertex of either side is paired with the closest rim vertex of the other
side (at the state where stage 1 ended); the union of these pairs, without repeats, are the
knots. Energy ``k/2 |q_a - q_b|^2`` per knot: a linear term with an exact constant tangent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from sim.suture.embedded import NodeCombination, differences, scatter, scatter_force


def closest_pairs(points_a: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """(K, 2) int: unique pairs (index in a, index in b) joining every point of either set to
    the closest point of the other."""
    _, ab = cKDTree(points_b).query(points_a)
    _, ba = cKDTree(points_a).query(points_b)
    pairs = np.concatenate(
        [np.stack([np.arange(len(points_a)), ab], 1), np.stack([ba, np.arange(len(points_b))], 1)]
    )
    return np.unique(pairs, axis=0)


@dataclass(frozen=True)
class Knots:
    """Stiff springs of stiffness ``stiffness`` N/m between ``a`` and ``b`` (node combinations
    of equal length). ``forces(x)``: ``x`` (N, 3) -> ``(f (N, 3), df/dx (3N, 3N) csr)``."""

    a: NodeCombination
    b: NodeCombination
    stiffness: float
    node_count: int

    def __post_init__(self):
        if not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise ValueError(f"knot stiffness must be > 0 N/m, got {self.stiffness!r}")
        if len(self.a) != len(self.b):
            raise ValueError("every knot needs one point on each side")

    def lengths(self, x: np.ndarray) -> np.ndarray:
        """(K,) current knot lengths, m."""
        return np.linalg.norm(self.a.values(x) - self.b.values(x), axis=1)

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        combo = differences(self.a, self.b)
        q = combo.values(x)
        j = np.broadcast_to(-self.stiffness * np.eye(3), (len(combo), 3, 3))
        return scatter(combo, -self.stiffness * q, j, self.node_count)

    def force(self, x: np.ndarray) -> np.ndarray:
        """The nodal force (N, 3) alone."""
        combo = differences(self.a, self.b)
        return scatter_force(combo, -self.stiffness * combo.values(x), self.node_count)
