"""Sparse direct solves with MKL Pardiso (through pypardiso), one solver instance per solve.

Chosen by measurement on the 16 mm^3 tongue tangent (23,742 DOFs, 1.67 M non-zeros, 12.3 M
in the factor; 2 cores shared with other jobs, so times vary 2x): SciPy's SuperLU needs
6-8 s; Pardiso unsymmetric LU ~2.4 s; Pardiso symmetric (upper triangle) Bunch-Kaufman
LDLᵀ 1.4-2.6 s and Cholesky 1.0-1.7 s, plus ~0.5 s for the symbolic analysis. So a
symmetric matrix is factorised by Cholesky, falling back to LDLᵀ when a pivot is not
positive (tangents away from equilibrium can be indefinite). The analysis depends only on
the sparsity pattern, so a :class:`SparseFactor` keeps it and re-runs only the numeric
factorisation while the pattern stays the same (every Newton iteration and time step of
one mesh). Triangular solves (~0.1 s) run on one MKL thread (threads only added waiting on
the shared cores: 3x slower end to end on the 141 mm^3 dynamics); factorisations use
``$GLOSSPLAN_SOLVER_THREADS`` threads (default: MKL's choice).

Each :class:`SparseFactor` owns its own Pardiso handles (never pypardiso's module-level
shared solver), and MKL's thread count is set per calling thread, so solves in different
threads do not interfere. Call :meth:`release` (or use it as a context manager) to free
Pardiso's memory early; it is also freed when the object is garbage-collected.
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

SPD = 2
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


class _Handle:
    """One Pardiso handle of one matrix type, with the pattern it last analysed."""

    def __init__(self, mtype: int) -> None:
        self.mtype = mtype
        self.solver = _new_solver(mtype)
        self.pattern: tuple[np.ndarray, np.ndarray] | None = None

    def factorize(self, A: sp.csr_matrix) -> bool:
        """Numeric factorisation (analysing first if the pattern is new); True if it did a
        symbolic analysis."""
        s = self.solver
        same = self.pattern is not None and (
            np.array_equal(self.pattern[0], A.indptr) and np.array_equal(self.pattern[1], A.indices)
        )
        s._check_A(A)
        rhs = np.zeros((A.shape[0], 1))
        if not same:
            self.pattern = None
            with _mkl_threads(1):
                s.set_phase(11)
                s._call_pardiso(A, rhs)
            self.pattern = (A.indptr.copy(), A.indices.copy())
        with _mkl_threads(factor_threads()):
            s.set_phase(22)
            s._call_pardiso(A, rhs)
        return not same

    def solve(self, A: sp.csr_matrix, b: np.ndarray) -> np.ndarray:
        s = self.solver
        with _mkl_threads(1):  # triangular solves are memory-bound: threads only add waiting
            s.set_phase(33)
            return s._call_pardiso(A, np.asfortranarray(b))

    def release(self) -> None:
        if self.pattern is not None:
            self.solver.free_memory(everything=True)
        self.pattern = None


class SparseFactor:
    """A factorisation of a square sparse matrix that can be refreshed with new values.

    ``symmetric=True``: the matrix must be symmetric; Pardiso's Cholesky mode (real SPD) is
    tried first and, when a pivot is not positive, the symmetric-indefinite (Bunch-Kaufman)
    mode, both on the upper triangle; the mode that worked last is tried first next time.
    ``symmetric=False``: the unsymmetric LU mode.
    """

    def __init__(self, symmetric: bool = True) -> None:
        self.symmetric = symmetric
        self._handles: dict[int, _Handle] = {}
        self._active: _Handle | None = None
        self._spd_first = True
        self._matrix: sp.csr_matrix | None = None
        self.factorizations = 0
        self.analyses = 0
        self.reusable = False
        """Solver bookkeeping: whether the current factorisation may be reused as is."""

    def _handle(self, mtype: int) -> _Handle:
        if mtype not in self._handles:
            self._handles[mtype] = _Handle(mtype)
        return self._handles[mtype]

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
        same sparsity pattern as the previous matrix of the same mode. ``symmetric``
        switches the mode (None: keep it). Raises :class:`SingularMatrixError`."""
        if symmetric is not None and symmetric != self.symmetric:
            self.release()
            self.symmetric = symmetric
        A = self._prepare(A)
        self._matrix, self._active, self.reusable = None, None, False
        if self.symmetric:
            order = [SPD, SYMMETRIC_INDEFINITE] if self._spd_first else [SYMMETRIC_INDEFINITE]
        else:
            order = [UNSYMMETRIC]
        error = None
        for mtype in order:
            handle = self._handle(mtype)
            try:
                self.analyses += handle.factorize(A)
            except pypardiso.pardiso_wrapper.PyPardisoError as exc:
                error = exc
                continue
            self._spd_first = mtype == SPD or not self.symmetric
            self._matrix, self._active, self.reusable = A, handle, True
            self.factorizations += 1
            return
        self._spd_first = True
        raise SingularMatrixError(f"Pardiso could not factorise the matrix: {error}") from error

    def solve(self, b: np.ndarray) -> np.ndarray:
        """A^-1 b for b (n,) or (n, k), using the current factorisation."""
        if self._matrix is None or self._active is None:
            raise RuntimeError("no factorisation: call factorize() first")
        b = np.asarray(b, dtype=np.float64)
        x = self._active.solve(self._matrix, b.reshape(b.shape[0], -1))
        if not np.all(np.isfinite(x)):
            raise SingularMatrixError("the sparse solve produced non-finite values")
        return x.reshape(b.shape)

    def release(self) -> None:
        """Free Pardiso's memory; the factor cannot be used afterwards."""
        for handle in self._handles.values():
            handle.release()
        self._handles.clear()
        self._matrix, self._active, self.reusable = None, None, False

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
