"""Residual and tangent of the static equilibrium equations at a load factor λ.

    R(x; λ) = f_int(x; λu) - λ (s_g f_gravity + Σ_k f_k(x))      (N, 3), zero on fixed nodes
    K(x; λ) = ∂R/∂x = K_int(x; λu) - λ Σ_k ∂f_k/∂x               (3N, 3N), identity rows and
                                                                  columns on fixed DOFs

u: fibre excitations, s_g: ``Loads.gravity_scale``. Fixed nodes keep their given positions.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sim.fem.assembly import Evaluator
from sim.fem.linear import inner, is_symmetric
from sim.fem.loads import Loads, term_force


def force_norm(r: np.ndarray) -> float:
    """2-norm of a force array (N, 3) or (3N,), N."""
    return float(np.sqrt(inner(r, r)))


class EquilibriumSystem:
    """The static equations of one model under one set of loads, on one Warp device."""

    def __init__(self, evaluator: Evaluator, loads: Loads) -> None:
        self.ev = evaluator
        self.model = evaluator.model
        self.disc = evaluator.disc
        self.loads = loads
        self.free = self.disc.free_dofs.reshape(-1, 3)
        self.gravity = loads.gravity_scale * self.model.gravity_forces()
        self._free_diag = sp.diags(self.disc.free_dofs.astype(float))
        self.evaluations = 0
        self.assemblies = 0

    def external(self, x: np.ndarray, lam: float) -> tuple[np.ndarray, sp.spmatrix | None]:
        """λ-scaled external force (N, 3) and its derivative (3N, 3N) or None."""
        f = lam * self.gravity
        K = None
        for term in self.loads.forces:
            fk, Kk = term.forces(x)
            f = f + lam * np.asarray(fk, dtype=float).reshape(-1, 3)
            if Kk is not None:
                K = lam * Kk if K is None else K + lam * Kk
        return f, K

    def external_force(self, x: np.ndarray, lam: float) -> np.ndarray:
        """λ-scaled external force (N, 3) alone (no tangents built)."""
        f = lam * self.gravity
        for term in self.loads.forces:
            f = f + lam * np.asarray(term_force(term, x), dtype=float).reshape(-1, 3)
        return f

    def residual(self, x: np.ndarray, lam: float = 1.0) -> tuple[np.ndarray, bool, np.ndarray]:
        """(R (N, 3), valid, θ (E,)): valid is False when an element is inverted."""
        f_int, theta, jmin = self.ev.forces(x, self.loads.excitation, lam)
        self.evaluations += 1
        f_ext = self.external_force(x, lam)
        r = np.where(self.free, f_int - f_ext, 0.0)
        return r, bool(np.all(jmin > 0)), theta

    def tangent(
        self, x: np.ndarray, lam: float = 1.0, pressure: np.ndarray | None = None
    ) -> tuple[sp.csr_matrix, bool]:
        """(K with Dirichlet rows/columns, symmetric?); ``pressure``: see
        :meth:`sim.fem.assembly.Evaluator.tangent_values`."""
        vals = self.ev.tangent_values(x, self.loads.excitation, lam, pressure)
        self.assemblies += 1
        K = self.disc.matrix(self.disc.apply_dirichlet(vals))
        _, dK = self.external(x, lam) if self.loads.forces else (None, None)
        if dK is None:
            return K, True
        dK = self._free_diag @ sp.csr_matrix(dK) @ self._free_diag
        return (K - dK).tocsr(), is_symmetric(dK)

    def stress_shift(self, pressure: np.ndarray, lam: float = 1.0) -> sp.csr_matrix:
        """The Newton matrix's local shift (:class:`sim.fem.static.NewtonShift`): the
        element Laplacian (:meth:`sim.fem.assembly.Discretization.laplacian_matrix`) weighted
        by each element's stress scale |p_e| + λ Σ u σmax (its pressure plus the largest
        active stress of its fibres), Pa. Where the tangent loses definiteness (the
        geometric stiffness of these stresses and the descending limb of the active
        force-length curve), its negative curvature is of this size."""
        weights = np.abs(np.asarray(pressure, dtype=float))
        fib = self.model.fibre_entries
        if len(fib):
            u = fib.excitation if self.loads.excitation is None else self.loads.excitation
            weights = weights + lam * np.bincount(
                fib.element, weights=np.asarray(u) * fib.sigma_max, minlength=len(weights)
            )
        return self.disc.laplacian_matrix(weights)

    def norm(self, r: np.ndarray) -> float:
        return force_norm(r)
