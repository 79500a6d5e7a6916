"""Suture point forces: each embedded point is pulled towards its target with a force that
decays exponentially as the point nears the target, so nothing overshoots.

For a point at ``q`` with target ``t``, ``r = t - q``, ``d = |r|``::

    f = F (1 - exp(-d / l)) r / d

``F`` (N) is the adjustable magnitude, reached far from the target; within the decay length
``l`` (m) the force falls off and vanishes at the target (near it the term is a spring of
stiffness ``F / l``). The derivative ``df/dq = -(g I + g' d rhat rhat^T)`` with
``g(d) = F (1 - exp(-d/l)) / d`` is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from sim.suture.embedded import NodeCombination, scatter, scatter_force


def _g_and_dg(d: np.ndarray, magnitude: float, decay: float) -> tuple[np.ndarray, np.ndarray]:
    """g(d) = F (1 - e^(-d/l)) / d and d * g'(d), stable as d -> 0."""
    u = d / decay
    small = u < 1e-4
    us = np.where(small, 1.0, u)
    one_minus = -np.expm1(-us)
    g = np.where(small, (1.0 - 0.5 * u + u * u / 6.0), one_minus / us) * magnitude / decay
    # d g'(d) = F/l * (e^(-u) - (1 - e^(-u)) / u)
    dg = np.where(small, -0.5 * u + u * u / 3.0, np.exp(-us) - one_minus / us) * magnitude / decay
    return g, dg


@dataclass(frozen=True)
class PointForces:
    """Point forces at embedded points ``points`` (P quantities) towards ``targets`` (P, 3) m
    with magnitude ``magnitude`` N and decay length ``decay`` m. ``node_count`` is the FE mesh's.

    ``forces(x)``: nodal positions ``x`` (N, 3) -> ``(f (N, 3) N, df/dx (3N, 3N) csr N/m)``
    (the solver's :class:`sim.fem.loads.ForceTerm`).
    """

    points: NodeCombination
    targets: np.ndarray
    magnitude: float
    decay: float
    node_count: int

    def __post_init__(self):
        if not (np.isfinite(self.magnitude) and self.magnitude >= 0):
            raise ValueError(f"suture force magnitude must be >= 0 N, got {self.magnitude!r}")
        if not (np.isfinite(self.decay) and self.decay > 0):
            raise ValueError(f"suture force decay length must be > 0 m, got {self.decay!r}")
        if self.targets.shape != (len(self.points), 3):
            raise ValueError(
                f"need one target per point: {len(self.points)} points, targets "
                f"{self.targets.shape}"
            )

    def point_forces(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((P, 3) point positions, (P, 3) force vectors in N) at nodal positions ``x``."""
        q = self.points.values(x)
        r = self.targets - q
        d = np.linalg.norm(r, axis=1)
        g, _ = _g_and_dg(d, self.magnitude, self.decay)
        return q, g[:, None] * r

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        q = self.points.values(x)
        r = self.targets - q
        d = np.linalg.norm(r, axis=1)
        g, dg = _g_and_dg(d, self.magnitude, self.decay)
        rhat = r / np.where(d > 0, d, 1.0)[:, None]
        k = g[:, None, None] * np.eye(3) + dg[:, None, None] * rhat[:, :, None] * rhat[:, None, :]
        return scatter(self.points, g[:, None] * r, -k, self.node_count)

    def force(self, x: np.ndarray) -> np.ndarray:
        """The nodal force (N, 3) alone."""
        q, f = self.point_forces(x)
        return scatter_force(self.points, f, self.node_count)

    def distances(self, x: np.ndarray) -> np.ndarray:
        """(P,) distance of each point from its target, m."""
        return np.linalg.norm(self.targets - self.points.values(x), axis=1)
