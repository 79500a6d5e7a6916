"""Sparse direct solves with MKL Pardiso (through pypardiso), one solver instance per solve.

Chosen by measurement on the 16 mm^3 tongue tangent (23,742 DOFs, 1.67 M non-zeros, 12.3 M
in the factor; 2 cores shared with other jobs, so times vary 2x): SciPy's SuperLU needs
6-8 s; Pardiso double-precision unsymmetric LU ~2.4 s, symmetric Bunch-Kaufman LDLᵀ
1.4-2.6 s, Cholesky 1.0-1.7 s; single-precision Cholesky 0.5-0.7 s with triangular solves
of 0.03 s (0.14-0.26 s in double), plus ~0.5 s once for the symbolic analysis. So a
symmetric matrix is factorised in single precision (Cholesky, LDLᵀ where a pivot is not
positive: tangents away from equilibrium can be indefinite) and each solve is refined
against the float64 matrix to a relative residual of 1e-10 (2-3 refinement steps at
~0.04 s each); a double-precision factorisation is the fallback. The analysis depends only
on the sparsity pattern, so a :class:`SparseFactor` keeps it and re-runs only the numeric
factorisation while the pattern stays the same (every Newton iteration and time step of one
mesh). All phases of one handle (analysis, factorisation, solves) run on the same number
of MKL threads, ``$GLOSSPLAN_SOLVER_THREADS`` (default: the cores this process may use;
capped by the calling thread's budget, :mod:`sim.fem.threads`, when solves run side by
side), fixed when the handle analyses its pattern, with MKL's dynamic thread adjustment off.
Pardiso plans its parallel factorisation in the analysis: analysed on one thread it
factorises on one (until December 2026 the analysis and the solves ran on one thread, so
every factorisation was sequential: 0.52 s on two cores at 16 mm^3, against 0.33 s now), and a
solve on fewer threads than the analysis corrupts the factor's memory (the next
factorisation segfaults in MKL 2026.2).

Each :class:`SparseFactor` owns its own Pardiso handles (never pypardiso's module-level
shared solver), and MKL's thread count is set per calling thread, so solves in different
threads do not interfere. Call :meth:`release` (or use it as a context manager) to free
Pardiso's memory early; it is also freed when the object is garbage-collected.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import hashlib
import os
import threading
from collections import OrderedDict
from functools import lru_cache

import numpy as np
import pypardiso
import scipy.sparse as sp

from sim.fem.threads import cores, share

SPD = 2
SYMMETRIC_INDEFINITE = -2
UNSYMMETRIC = 11


MKL_CBWR_BRANCH = 1
MKL_CBWR_AUTO = 2


@lru_cache(maxsize=1)
def _library_handle() -> pypardiso.PyPardisoSolver:
    # locating and loading MKL takes ~1 s (pypardiso searches the file system); do it once
    solver = pypardiso.PyPardisoSolver()
    _reproducible(solver.libmkl)
    return solver


def _reproducible(lib) -> None:
    """MKL's conditional numerical reproducibility (CNR, the AUTO branch), unless
    ``$MKL_CBWR`` chooses a mode: with the thread count fixed per handle, Pardiso's
    factorisations are then bitwise the same from run to run on one machine. Without it,
    the parallel factorisation's sums ran in varying order: the same HG solve differed
    by 3e-17 m between two runs, and the suture, whose contact onsets and line searches
    amplify such differences, took 37, 28 and 27 factorisations in three runs of one case
    (the first with a failed and retried time step); with it, 33 in each of three runs and
    the same surface to the last digit. Factorisation time is unchanged within the noise
    (medians of 7 at 16 mm^3: 0.36 / 0.26 s without, 0.27 / 0.32 s with)."""
    if os.environ.get("MKL_CBWR"):
        return
    lib.MKL_CBWR_Get.restype = ctypes.c_int
    lib.MKL_CBWR_Get.argtypes = [ctypes.c_int]
    if lib.MKL_CBWR_Get(MKL_CBWR_BRANCH) == MKL_CBWR_AUTO:
        return
    lib.MKL_CBWR_Set.restype = ctypes.c_int
    lib.MKL_CBWR_Set.argtypes = [ctypes.c_int]
    lib.MKL_CBWR_Set(MKL_CBWR_AUTO)  # fails (non-zero) once MKL has computed: then as it is


@lru_cache(maxsize=1)
def _static_threads() -> None:
    """Turn MKL's dynamic adjustment of thread counts off (once): a solve must run on the
    threads its analysis planned for."""
    lib = _library_handle().libmkl
    lib.MKL_Set_Dynamic.argtypes = [ctypes.c_int]
    lib.MKL_Set_Dynamic(0)


@contextlib.contextmanager
def _mkl_threads(count: int):
    """MKL's OpenMP thread count for calls from the current thread only, restored
    afterwards."""
    _static_threads()
    lib = _library_handle().libmkl
    setter = lib.MKL_Set_Num_Threads_Local
    setter.restype = ctypes.c_int
    setter.argtypes = [ctypes.c_int]
    previous = setter(count)
    try:
        yield
    finally:
        setter(previous)


def solver_threads() -> int:
    """MKL threads of a Pardiso handle: ``$GLOSSPLAN_SOLVER_THREADS`` (0 or unset: the cores
    this process may run on), capped by the calling thread's budget
    (:func:`sim.fem.threads.limited`)."""
    count = int(os.environ.get("GLOSSPLAN_SOLVER_THREADS", "0") or 0)
    return share(count if count > 0 else cores())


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


class NotPositiveDefiniteError(SingularMatrixError):
    """A Cholesky factorisation met a pivot that is not positive."""


def _single_precision_iparm(mtype: int) -> np.ndarray:
    """Pardiso settings for a single-precision factorisation (iparm[27] = 1)."""
    iparm = np.zeros(64, dtype=np.int32)
    iparm[0] = 1  # settings given here
    iparm[1] = 2  # METIS nested dissection
    iparm[9] = 8  # pivot perturbation 1e-8 (indefinite modes)
    iparm[20] = 1  # Bunch-Kaufman pivoting (indefinite modes)
    iparm[23] = 1  # two-level parallel factorisation: solves in 6 ms instead of 11 (16 mm^3)
    iparm[27] = 1  # single precision
    return iparm


def same_pattern(pattern: tuple[np.ndarray, np.ndarray] | None, A: sp.csr_matrix) -> bool:
    """Whether the CSR matrix A has the sparsity pattern ``pattern`` = (indptr, indices),
    entry for entry (the same arrays, or equal ones); False for None."""
    if pattern is None:
        return False
    indptr, indices = pattern
    if indptr is A.indptr and indices is A.indices:
        return True
    return (
        len(indices) == len(A.indices)
        and np.array_equal(indptr, A.indptr)
        and np.array_equal(indices, A.indices)
    )


def _pattern_key(mtype: int, single: bool, A: sp.csr_matrix, threads: int) -> tuple:
    """What a parked analysis must match: matrix type, precision, pattern and the thread
    count it was planned for (a handle taken on more threads than the caller's budget would
    oversubscribe the cores, and round differently)."""
    digest = hashlib.blake2b(A.indptr.tobytes(), digest_size=16)
    digest.update(A.indices.tobytes())
    return (mtype, single, A.shape[0], A.nnz, digest.digest(), threads)


class _AnalysisPool:
    """Idle Pardiso handles that keep their symbolic analysis (their factors freed), by
    matrix type, precision and sparsity pattern, so that a new factorisation of a known
    pattern (the next static solve or time stream on the same mesh) skips the analysis:
    0.4-0.9 s at 16 mm^3, against 0.35 s for the numeric factorisation. At most ``limit``
    handles are kept, the least recently parked going first: an analysis of the 16 mm^3
    tongue keeps about 40 MB (measured; Pardiso reports 29 MB of permanent symbolic memory),
    so the pool holds at most about 0.3 GB. :meth:`clear` frees them all."""

    def __init__(self, limit: int = 8) -> None:
        self.limit = limit
        self._idle: OrderedDict[tuple, list] = OrderedDict()
        self._lock = threading.Lock()

    def take(self, key: tuple):
        """An idle (solver, threads) analysed for ``key``, or None."""
        with self._lock:
            entries = self._idle.get(key)
            if not entries:
                return None
            entry = entries.pop()
            if not entries:
                del self._idle[key]
            return entry

    def park(self, key: tuple, solver, threads: int) -> None:
        """Keep an analysed solver whose factor memory has been freed."""
        evicted = []
        with self._lock:
            self._idle.setdefault(key, []).append((solver, threads))
            self._idle.move_to_end(key)
            while sum(len(v) for v in self._idle.values()) > self.limit:
                old_key, entries = next(iter(self._idle.items()))
                evicted.append(entries.pop(0))
                if not entries:
                    del self._idle[old_key]
        for solver, count in evicted:
            with _mkl_threads(count):
                solver.free_memory(everything=True)

    def clear(self) -> None:
        """Free every idle handle."""
        with self._lock:
            entries = [e for v in self._idle.values() for e in v]
            self._idle.clear()
        for solver, count in entries:
            with _mkl_threads(count):
                solver.free_memory(everything=True)


_analyses = _AnalysisPool()


class _Handle:
    """One Pardiso handle: one matrix type and precision, with the pattern it last analysed.
    A new pattern's analysis comes from :data:`_analyses` when one is parked there, and a
    released handle parks its analysis there.

    Single precision bypasses pypardiso's input check (which allows float64 only) and does
    the same checks itself: square CSR with sorted indices and no empty rows.
    """

    def __init__(self, mtype: int, single: bool) -> None:
        self.mtype = mtype
        self.single = single
        self.solver = self._fresh_solver()
        self.pattern: tuple[np.ndarray, np.ndarray] | None = None
        self.key: tuple | None = None
        self.matrix: sp.csr_matrix | None = None
        self.threads = 1  # set by each analysis; every later phase runs on as many

    def _fresh_solver(self):
        solver = _new_solver(self.mtype)
        if self.single:
            solver.iparm = _single_precision_iparm(self.mtype)
        return solver

    def factorize(self, A: sp.csr_matrix) -> bool:
        """Numeric factorisation of A (float64, sorted CSR), analysing first if the pattern is
        new; True if it did a symbolic analysis."""
        same = same_pattern(self.pattern, A)
        analysed = False
        if not same:
            self.release()
            self.key = _pattern_key(self.mtype, self.single, A, solver_threads())
            parked = _analyses.take(self.key)
            if parked is not None:
                self.solver, self.threads = parked
                self.pattern = (A.indptr.copy(), A.indices.copy())
        s = self.solver
        if self.single:
            if not np.diff(A.indptr).all():
                raise ValueError("matrix has empty rows (singular)")
            s.set_iparm(12, 0)
            A = sp.csr_matrix((A.data.astype(np.float32), A.indices, A.indptr), shape=A.shape)
            rhs = np.zeros((A.shape[0], 1), dtype=np.float32)
        else:
            s._check_A(A)
            rhs = np.zeros((A.shape[0], 1))
        self.matrix = None
        if self.pattern is None:
            self.threads = solver_threads()
            with _mkl_threads(self.threads):
                s.set_phase(11)
                s._call_pardiso(A, rhs)
            self.pattern = (A.indptr.copy(), A.indices.copy())
            analysed = True
        with _mkl_threads(self.threads):
            s.set_phase(22)
            s._call_pardiso(A, rhs)
        self.matrix = A
        return analysed

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve with the factor for b (n, k) float64; the result is float64."""
        s = self.solver
        rhs = np.asfortranarray(b, dtype=np.float32 if self.single else np.float64)
        with _mkl_threads(self.threads):  # as analysed (fewer corrupt the factor)
            s.set_phase(33)
            return s._call_pardiso(self.matrix, rhs).astype(np.float64)

    def release(self) -> None:
        """Free the factor and park the analysis in :data:`_analyses` (the handle gets a
        new, empty Pardiso solver)."""
        if self.pattern is not None and self.key is not None:
            with _mkl_threads(self.threads):
                self.solver.free_memory(everything=False)  # phase 0: the factor only
            _analyses.park(self.key, self.solver, self.threads)
            self.solver = self._fresh_solver()
        self.pattern = None
        self.key = None
        self.matrix = None


class SparseFactor:
    """A factorisation of a square sparse matrix that can be refreshed with new values.

    ``symmetric=True``: the matrix must be symmetric. Pardiso factorises the upper triangle
    in single precision, by Cholesky and, when a pivot is not positive, by Bunch-Kaufman
    LDLᵀ (then the next factorisation skips Cholesky once); :meth:`solve` refines the
    single-precision solution against the float64 matrix until the residual is below
    ``refine_rtol`` relative (a few cheap steps), and if refinement stalls the matrix is
    refactorised in double precision. ``symmetric=False``: double-precision LU.
    """

    def __init__(self, symmetric: bool = True, refine_rtol: float = 1e-10) -> None:
        self.symmetric = symmetric
        self.refine_rtol = refine_rtol
        self._handles: dict[tuple[int, bool], _Handle] = {}
        self._active: _Handle | None = None
        self._spd_first = True
        self._full: sp.csr_matrix | None = None
        self._triu: tuple | None = None  # the upper triangle's selection for one pattern
        self.factorizations = 0
        self.failures = 0
        self.analyses = 0
        self.cg_iterations = 0
        self.reusable = False
        """Solver bookkeeping: whether the current factorisation may be reused as is."""

    @property
    def ready(self) -> bool:
        """Whether a factorisation is held (so :meth:`solve` works)."""
        return self._active is not None

    def _handle(self, mtype: int, single: bool) -> _Handle:
        key = (mtype, single)
        if key not in self._handles:
            self._handles[key] = _Handle(mtype, single)
        return self._handles[key]

    def factorize(
        self, A: sp.spmatrix, symmetric: bool | None = None, definite: bool | None = None
    ) -> None:
        """Factorise A (square, CSR-convertible); reuses the symbolic analysis if A has the
        same sparsity pattern as the previous matrix of the same mode. ``symmetric``
        switches the mode (None: keep it). ``definite`` (symmetric only): True: Cholesky or
        nothing, raising :class:`NotPositiveDefiniteError` when A is not positive definite
        (a cheap test of definiteness); False: known to be indefinite, LDLᵀ straight away;
        None: Cholesky first when the last matrix was definite. Raises
        :class:`SingularMatrixError`."""
        if symmetric is not None and symmetric != self.symmetric:
            self.release()
            self.symmetric = symmetric
        A = sp.csr_matrix(A, dtype=np.float64)
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"matrix must be square, got {A.shape}")
        A.sum_duplicates()
        A.sort_indices()
        self._full, self._active, self.reusable = None, None, False
        if self.symmetric:
            upper = self._upper(A)
            spd = definite or (definite is None and self._spd_first)
            first = [(SPD, True)] if spd else []
            rest = [(SYMMETRIC_INDEFINITE, True), (SYMMETRIC_INDEFINITE, False)]
            modes = first if definite else [*first, *rest]
        else:
            upper, modes = A, [(UNSYMMETRIC, False)]
        error = None
        for mtype, single in modes:
            handle = self._handle(mtype, single)
            try:
                self.analyses += handle.factorize(upper)
            except (pypardiso.pardiso_wrapper.PyPardisoError, ValueError) as exc:
                error = exc
                self.failures += 1
                continue
            if self.symmetric:  # after a Cholesky failure, skip Cholesky once
                self._spd_first = mtype == SPD or not first
            self._full, self._active, self.reusable = A, handle, True
            self.factorizations += 1
            return
        self._spd_first = True
        if definite:
            raise NotPositiveDefiniteError(f"the matrix is not positive definite: {error}")
        raise SingularMatrixError(f"Pardiso could not factorise the matrix: {error}") from error

    def _upper(self, A: sp.csr_matrix) -> sp.csr_matrix:
        """The upper triangle of A (sorted CSR), with the entries' selection kept while the
        pattern stays the same (every Newton matrix of one mesh): ``sp.triu`` took 46 ms
        per factorisation at 16 mm^3, the kept selection 5-9 ms."""
        cached = self._triu
        if not same_pattern(None if cached is None else cached[:2], A):
            rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
            keep = A.indices >= rows
            counts = np.bincount(rows[keep], minlength=A.shape[0])
            indptr = np.concatenate([[0], np.cumsum(counts)]).astype(A.indptr.dtype)
            cached = (A.indptr.copy(), A.indices.copy(), keep, indptr, A.indices[keep])
            self._triu = cached
        _, _, keep, indptr, indices = cached
        upper = sp.csr_matrix((A.data[keep], indices, indptr), shape=A.shape)
        upper.has_sorted_indices = True  # a row's kept entries keep A's (sorted) order
        return upper

    def solve(self, b: np.ndarray, rtol: float | None = None) -> np.ndarray:
        """A^-1 b for b (n,) or (n, k), using the current factorisation; a single-precision
        factor is refined to relative residual ``rtol`` (default ``refine_rtol``; Newton
        directions need far less than sensitivities)."""
        if self._active is None or self._full is None:
            raise RuntimeError("no factorisation: call factorize() first")
        rtol = self.refine_rtol if rtol is None else rtol
        b = np.asarray(b, dtype=np.float64)
        rhs = b.reshape(b.shape[0], -1)
        x = self._active.solve(rhs)
        if self._active.single:
            scale = _column_norms(rhs)
            for _ in range(6):
                r = rhs - self._full @ x
                if np.all(_column_norms(r) <= rtol * scale):
                    break
                x = x + self._active.solve(r)
            else:
                if np.any(_column_norms(r) > 1e-6 * scale):
                    self._refactorize_double()
                    x = self._active.solve(rhs)
        if not np.all(np.isfinite(x)):
            raise SingularMatrixError("the sparse solve produced non-finite values")
        return x.reshape(b.shape)

    def solve_nearby(
        self, A: sp.spmatrix, b: np.ndarray, rtol: float, iterations: int = 8
    ) -> np.ndarray | None:
        """A^-1 b for a matrix A near the factorised one (e.g. the tangent one Newton step
        after the last factorisation) by iterative refinement against A preconditioned by the
        factorisation, to relative residual ``rtol`` per column within ``iterations`` steps;
        None as soon as the mean rate so far (the residual falls unevenly: a factor 100, then
        2, then 100) would not get there within the steps left, or if a step diverges (then
        factorise A: each step costs about a tenth of a factorisation)."""
        if self._active is None:
            raise RuntimeError("no factorisation: call factorize() first")
        b = np.asarray(b, dtype=np.float64)
        rhs = b.reshape(b.shape[0], -1)
        scale = np.maximum(_column_norms(rhs), np.finfo(float).tiny)
        x = self._active.solve(rhs)
        first = last = None
        for step in range(iterations + 1):
            r = rhs - A @ x
            worst = float(np.max(_column_norms(r) / scale))
            if worst <= rtol:
                return x.reshape(b.shape) if np.all(np.isfinite(x)) else None
            if step == iterations or not np.isfinite(worst):
                return None
            if first is None:
                first = worst
            elif not worst < last:
                return None  # diverging
            elif _falls_short(worst, first, step, iterations - step, rtol):
                return None  # too slow: factorising A is cheaper
            last = worst
            x = x + self._active.solve(r)
        return None

    def solve_cg(
        self, A: sp.spmatrix, b: np.ndarray, rtol: float, iterations: int
    ) -> np.ndarray | None:
        """A^-1 b (b (n,)) for a symmetric positive definite A near the factorised matrix, by
        conjugate gradients preconditioned by the factorisation (its raw solves, unrefined),
        to relative residual ``rtol`` within ``iterations`` steps; None as soon as the mean
        rate of the residual so far would not reach ``rtol`` in the steps left (then
        factorise A). Raises :class:`NotPositiveDefiniteError` where A shows a direction p
        of non-positive curvature pᵀAp (a proof that A is not positive definite). Adds the
        steps taken to :attr:`cg_iterations`.

        Written out rather than taken from ``scipy.sparse.linalg.cg``, which can neither stop
        at non-positive curvature nor on a predicted shortfall, and whose dot products go
        through BLAS threads that only wait on busy shared cores (see :func:`inner`)."""
        if self._active is None:
            raise RuntimeError("no factorisation: call factorize() first")
        b = np.asarray(b, dtype=np.float64).ravel()
        if not rtol > 0.0:
            raise ValueError(f"rtol must be > 0, got {rtol!r}")
        size = float(np.sqrt(inner(b, b)))
        target = rtol * size
        x = np.zeros_like(b)
        if size == 0.0:
            return x
        r = b.copy()
        z = self._active.solve(r[:, None])[:, 0]
        p = z.copy()
        rz = inner(r, z)
        for step in range(1, iterations + 1):
            q = A @ p
            curvature = inner(p, q)
            if not curvature > 0.0:
                raise NotPositiveDefiniteError(
                    f"conjugate gradients met non-positive curvature {curvature:.3g}"
                )
            a = rz / curvature
            x += a * p
            r -= a * q
            self.cg_iterations += 1
            norm = float(np.sqrt(inner(r, r)))
            if norm <= target:
                return x if np.all(np.isfinite(x)) else None
            if step >= 3 and _falls_short(norm, size, step, iterations - step, target):
                return None  # (CG's residual falls unevenly: judged from the third step)
            z = self._active.solve(r[:, None])[:, 0]
            rz, rz_old = inner(r, z), rz
            p = z + (rz / rz_old) * p
        return None

    def _refactorize_double(self) -> None:
        mtype = UNSYMMETRIC if not self.symmetric else SYMMETRIC_INDEFINITE
        handle = self._handle(mtype, False)
        upper = self._upper(self._full) if self.symmetric else self._full
        try:
            self.analyses += handle.factorize(upper)
        except pypardiso.pardiso_wrapper.PyPardisoError as exc:
            raise SingularMatrixError(f"Pardiso could not factorise the matrix: {exc}") from exc
        self._active = handle
        self.factorizations += 1

    def release(self) -> None:
        """Free Pardiso's memory; the factor cannot be used afterwards."""
        for handle in self._handles.values():
            handle.release()
        self._handles.clear()
        self._full, self._active, self.reusable = None, None, False

    def __enter__(self) -> SparseFactor:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def inner(a: np.ndarray, b: np.ndarray) -> float:
    """Σ a·b over all entries, without BLAS (whose threads only wait on busy shared cores:
    a 24k-entry dot took 20 ms there)."""
    return float(np.einsum("i,i->", np.ravel(a), np.ravel(b)))


def _falls_short(now: float, start: float, done: int, left: int, target: float) -> bool:
    """Whether an iteration whose residual fell from ``start`` to ``now`` in ``done`` steps
    would, at that mean rate, still be above ``target`` after ``left`` more."""
    rate = (now / start) ** (1.0 / done)
    return not now * rate**left <= target


def _column_norms(a: np.ndarray) -> np.ndarray:
    """2-norms of the columns of a (n, k), without BLAS threads."""
    return np.sqrt(np.einsum("ij,ij->j", a, a))


def is_symmetric(A: sp.spmatrix, rtol: float = 1e-10) -> bool:
    """Whether a sparse matrix is symmetric to relative tolerance ``rtol``."""
    A = sp.csr_matrix(A)
    if A.nnz == 0:
        return True
    d = abs(A - A.T)
    return d.nnz == 0 or d.max() <= rtol * abs(A).max()
