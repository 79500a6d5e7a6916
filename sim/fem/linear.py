"""Sparse direct solves with MKL Pardiso (through pypardiso), one solver instance per solve.

Chosen by measurement on the 16 mm^3 tongue tangent (23,742 DOFs, 1.67 M non-zeros, 2 shared
cores): Pardiso symmetric-indefinite (upper triangle) analyses the pattern in ~0.6 s and
factorises in ~1.6 s, versus ~2.4 s for the unsymmetric Pardiso factorisation and 6-8 s
for SciPy's SuperLU. The symbolic analysis depends only on the sparsity pattern, so a
:class:`SparseFactor` keeps it and re-runs only the numeric factorisation while the pattern
stays the same (every Newton iteration and time step of one mesh).

Each :class:`SparseFactor` owns its own Pardiso handle (never pypardiso's module-level
shared solver), so solves in different threads do not interfere. Call :meth:`release` (or
use it as a context manager) to free Pardiso's memory early; it is also freed when the
object is garbage-collected.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import os
from functools import lru_cache

import numpy as np
import pypardiso
import scipy.sparse as sp

SYMMETRIC_INDEFINITE = -2
UNSYMMETRIC = 11


@lru_cache(maxsize=1)
def _library_handle() -> pypardiso.PyPardisoSolver:
    # locating and loading MKL takes ~1 s (pypardiso searches the file system); do it once
    return pypardiso.PyPardisoSolver()


@contextlib.contextmanager
def _mkl_threads(count: int):
    """MKL's OpenMP thread count for calls from the current thread only (0: MKL's global
    setting), restored afterwards."""
    lib = _library_handle().libmkl
    setter = lib.MKL_Set_Num_Threads_Local
    setter.restype = ctypes.c_int
    setter.argtypes = [ctypes.c_int]
    previous = setter(count)
    try:
        yield
    finally:
        setter(previous)


def factor_threads() -> int:
    """Threads for numeric factorisation: ``$GLOSSPLAN_SOLVER_THREADS`` (0 or unset: MKL's
    default)."""
    return int(os.environ.get("GLOSSPLAN_SOLVER_THREADS", "0"))


def _new_solver(mtype: int) -> pypardiso.PyPardisoSolver:
    """A pypardiso solver with its own Pardiso handle (pt), sharing the loaded library."""
    s = copy.copy(_library_handle())
    s.pt = np.zeros_like(s.pt)
    s.iparm = np.zeros_like(s.iparm)
    s.perm = np.zeros_like(s.perm)
    s.factorized_A = sp.csr_matrix((0, 0))
    s.set_matrix_type(mtype)
    return s


class SingularMatrixError(ArithmeticError):
    """The matrix could not be factorised (singular or numerically indefinite)."""


class SparseFactor:
    """A factorisation of a square sparse matrix that can be refreshed with new values.

    ``symmetric=True`` uses Pardiso's real symmetric-indefinite mode on the upper triangle
    (the matrix must be symmetric); otherwise the unsymmetric mode.
    """

    def __init__(self, symmetric: bool = True) -> None:
        self.symmetric = symmetric
        self._solver = _new_solver(SYMMETRIC_INDEFINITE if symmetric else UNSYMMETRIC)
        self._pattern: tuple[np.ndarray, np.ndarray] | None = None
        self._matrix: sp.csr_matrix | None = None
        self.factorizations = 0
        self.analyses = 0
        self.reusable = False
        """Solver bookkeeping: whether the current factorisation may be reused as is."""

    def _prepare(self, A: sp.spmatrix) -> sp.csr_matrix:
        A = sp.csr_matrix(A)
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"matrix must be square, got {A.shape}")
        if self.symmetric:
            A = sp.triu(A, format="csr")
        A.sum_duplicates()
        A.sort_indices()
        if A.dtype != np.float64:
            A = A.astype(np.float64)
        return A

    def factorize(self, A: sp.spmatrix, symmetric: bool | None = None) -> None:
        """Factorise A (square, CSR-convertible); reuses the symbolic analysis if A has the
        same sparsity pattern as the previous matrix. ``symmetric`` switches the mode (None:
        keep it)."""
        if symmetric is not None and symmetric != self.symmetric:
            self.release()
            self.symmetric = symmetric
            self._solver = _new_solver(SYMMETRIC_INDEFINITE if symmetric else UNSYMMETRIC)
        A = self._prepare(A)
        s = self._solver
        same = self._pattern is not None and (
            np.array_equal(self._pattern[0], A.indptr)
            and np.array_equal(self._pattern[1], A.indices)
        )
        s._check_A(A)
        rhs = np.zeros((A.shape[0], 1))
        try:
            if not same:
                with _mkl_threads(1):
                    s.set_phase(11)
                    s._call_pardiso(A, rhs)
                self._pattern = (A.indptr.copy(), A.indices.copy())
                self.analyses += 1
            with _mkl_threads(factor_threads()):
                s.set_phase(22)
                s._call_pardiso(A, rhs)
        except pypardiso.pardiso_wrapper.PyPardisoError as exc:
            self._matrix = None
            raise SingularMatrixError(f"Pardiso could not factorise the matrix: {exc}") from exc
        self._matrix = A
        self.factorizations += 1
        self.reusable = True

    def solve(self, b: np.ndarray) -> np.ndarray:
        """A^-1 b for b (n,) or (n, k), using the current factorisation."""
        if self._matrix is None:
            raise RuntimeError("no factorisation: call factorize() first")
        b = np.asarray(b, dtype=np.float64)
        s = self._solver
        with _mkl_threads(1):  # triangular solves are memory-bound: threads only add waiting
            s.set_phase(33)
            x = s._call_pardiso(self._matrix, np.asfortranarray(b.reshape(b.shape[0], -1)))
        if not np.all(np.isfinite(x)):
            raise SingularMatrixError("the sparse solve produced non-finite values")
        return x.reshape(b.shape)

    def release(self) -> None:
        """Free Pardiso's memory; the factor cannot be used afterwards."""
        if self._matrix is not None or self._pattern is not None:
            self._solver.free_memory(everything=True)
        self._matrix = None
        self._pattern = None
        self.reusable = False

    def __enter__(self) -> SparseFactor:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def is_symmetric(A: sp.spmatrix, rtol: float = 1e-10) -> bool:
    """Whether a sparse matrix is symmetric to relative tolerance ``rtol``."""
    A = sp.csr_matrix(A)
    if A.nnz == 0:
        return True
    d = abs(A - A.T)
    return d.nnz == 0 or d.max() <= rtol * abs(A).max()
