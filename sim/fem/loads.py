"""Loads on an FE model: gravity, fibre excitation and extra force terms with tangents.

An extra force term is anything with a ``forces(x)`` method (:class:`ForceTerm`); string
muscles, suture point forces and knot springs implement it elsewhere. The solvers add each
term's force to the external load and subtract its derivative from the tangent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp


@runtime_checkable
class ForceTerm(Protocol):
    """An extra nodal force with its tangent.

    ``forces(x)``: positions x (N, 3) m -> (f, dfdx) with f (N, 3) N the force the term
    applies to the nodes and dfdx = ∂f/∂x as a (3N, 3N) scipy sparse matrix (DOF 3n + i),
    or None when f does not depend on x. A spring pulling node n to a target with stiffness
    k has f = -k (x_n - target) and dfdx = -k I on node n's DOFs. Entries on fixed nodes are
    ignored.

    A term may also have ``force(x)``, the force alone: residual evaluations (line searches,
    convergence checks) need no tangent, and building one can cost more than the force
    (:func:`term_force` uses it when present).
    """

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.spmatrix | None]: ...


def add_rows(index: np.ndarray, values: np.ndarray, count: int) -> np.ndarray:
    """(count, 3): the rows of ``values`` (K, 3) summed by ``index`` (K,): nodal sums of
    force terms (``np.add.at`` by ``np.bincount``, which is many times faster)."""
    index = np.ravel(index)
    values = np.reshape(values, (-1, 3))
    return np.stack(
        [np.bincount(index, weights=values[:, d], minlength=count) for d in range(3)], axis=1
    )


def term_force(term: ForceTerm, x: np.ndarray) -> np.ndarray:
    """The force (N, 3) of ``term`` at ``x``: its ``force(x)`` if it has one, else the first
    item of ``forces(x)``."""
    force = getattr(term, "force", None)
    return force(x) if force is not None else term.forces(x)[0]


@dataclass(frozen=True)
class ConstantForces:
    """A fixed nodal force field ``f`` (N, 3) N (dead load)."""

    f: np.ndarray

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, None]:
        return np.asarray(self.f, dtype=float), None


@dataclass(frozen=True)
class DofSprings:
    """Linear springs on single DOFs: for each (dof, target, stiffness), the force on DOF
    ``dof`` (= 3 node + component) is -stiffness (x_dof - target). Useful for roller and
    symmetry conditions (penalty) and for pulling points to targets."""

    dofs: np.ndarray
    targets: np.ndarray
    stiffness: np.ndarray | float

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        n = 3 * len(x)
        dofs = np.asarray(self.dofs, dtype=np.int64)
        k = np.broadcast_to(np.asarray(self.stiffness, dtype=float), dofs.shape)
        f = np.zeros(n)
        np.add.at(f, dofs, -k * (x.reshape(-1)[dofs] - np.asarray(self.targets, dtype=float)))
        K = sp.csr_matrix((-k, (dofs, dofs)), shape=(n, n))
        return f.reshape(-1, 3), K


@dataclass(frozen=True)
class ScaledForce:
    """A force term multiplied by a constant ``factor`` (used for load continuation)."""

    term: ForceTerm
    factor: float

    def forces(self, x: np.ndarray) -> tuple[np.ndarray, sp.spmatrix | None]:
        f, K = self.term.forces(x)
        return self.factor * np.asarray(f), None if K is None else self.factor * K

    def force(self, x: np.ndarray) -> np.ndarray:
        return self.factor * np.asarray(term_force(self.term, x))


@dataclass(frozen=True)
class Loads:
    """What drives a solve besides the model: gravity (a multiple of ``model.gravity``),
    fibre excitation (M,) in [0, 1] overriding the model's (None: the model's), and extra
    force terms. Static solves ramp all of them together during load continuation."""

    gravity_scale: float = 1.0
    excitation: np.ndarray | None = None
    forces: tuple[ForceTerm, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not np.isfinite(self.gravity_scale):
            raise ValueError(f"gravity_scale must be finite, got {self.gravity_scale}")
        terms = tuple(self.forces) if isinstance(self.forces, Sequence) else (self.forces,)
        for t in terms:
            if not isinstance(t, ForceTerm):
                raise TypeError(f"extra force {t!r} has no forces(x) method")
        object.__setattr__(self, "forces", terms)
        if self.excitation is not None:
            u = np.asarray(self.excitation, dtype=float).reshape(-1)
            if not np.all(np.isfinite(u)) or (u.size and (u.min() < 0 or u.max() > 1)):
                raise ValueError("excitations must lie in [0, 1]")
            object.__setattr__(self, "excitation", u)


NO_GRAVITY = Loads(gravity_scale=0.0)
