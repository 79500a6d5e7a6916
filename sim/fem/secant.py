"""Limited-memory BFGS corrections on top of a held factorisation (quasi-Newton chord steps).

Between factorisations the Newton iterations of :mod:`sim.fem.static` and
:mod:`sim.fem.dynamics` reuse an earlier Newton matrix K₀. A plain chord step -K₀⁻¹ R
converges only linearly, at the rate at which K₀ misses the current tangent. The residual R
is the gradient of a potential energy (static) or of an incremental potential (dynamics),
so each accepted step s with its residual change y = R(x + s) - R(x) is a secant pair of
the true (symmetric) Hessian. The L-BFGS two-loop recursion (Nocedal & Wright, Numerical
Optimization, 2nd ed., Algorithm 7.4) applies the BFGS updates of the last few pairs to
K₀⁻¹, giving superlinear convergence at the cost of a few dot products per pair and the same
one triangular solve with K₀. Pairs with y·s <= 0 (no positive curvature along s, as in
an indefinite region) would make the update indefinite and are skipped.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from sim.fem.linear import inner


class SecantMemory:
    """The last ``size`` secant pairs (s, y) of one Newton matrix's iterations."""

    def __init__(self, size: int = 8) -> None:
        if size < 0:
            raise ValueError(f"memory size must be >= 0, got {size}")
        self._pairs: deque[tuple[np.ndarray, np.ndarray, float]] = deque(maxlen=size or None)
        self.size = size

    def __len__(self) -> int:
        return len(self._pairs)

    def reset(self) -> None:
        """Forget all pairs (the base matrix changed)."""
        self._pairs.clear()

    def add(self, s: np.ndarray, y: np.ndarray) -> bool:
        """Record the step s and the change y of the residual along it; False (and nothing
        stored) when y·s is not clearly positive."""
        if self.size == 0:
            return False
        s, y = np.ravel(s).copy(), np.ravel(y).copy()
        ys = inner(y, s)
        if not ys > 1e-12 * np.sqrt(inner(y, y) * inner(s, s)):
            return False
        self._pairs.append((s, y, 1.0 / ys))
        return True

    def apply(self, g: np.ndarray, base_solve: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """H g with H the BFGS-updated inverse of the base matrix (``base_solve`` applies the
        base inverse to a flat vector); the quasi-Newton step is -H R. Shape of g kept."""
        q = np.ravel(g).astype(float, copy=True)
        alphas = []
        for s, y, rho in reversed(self._pairs):
            a = rho * inner(s, q)
            alphas.append(a)
            q -= a * y
        r = np.ravel(base_solve(q)).astype(float, copy=True)
        for (s, y, rho), a in zip(self._pairs, reversed(alphas), strict=True):
            b = rho * inner(y, r)
            r += (a - b) * s
        return r.reshape(np.shape(g))
