"""Quasi-static equilibrium by Newton's method with line search and load continuation.

The solver first tries the full load (λ = 1). If Newton fails (no descent along the Newton
direction, an inverted element, or too many iterations), it restarts from the last converged
state with half the load increment, doubling the increment again after each success. When
the increment falls below ``min_load_step`` it raises :class:`StaticSolveError` (or returns
an unconverged result with ``raise_on_failure=False``).

Convergence: ‖R‖ <= rtol · max(‖R(x0; λ=1)‖, ‖f_gravity‖) + max(atol, r_eps), the 2-norm
over the free DOFs, in newtons; r_eps (:func:`roundoff_force`) is the round-off of the
residual itself, so a solve with no load, whose relative term is nil, ends at once instead of
chasing it. Where the tangent is indefinite (muscles far from their equilibrium), the
Newton matrix is shifted towards its diagonal until it is positive definite (see
:class:`NewtonShift`), so steps stay short instead of heading for a distant saddle.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from sim.fem.assembly import Evaluator
from sim.fem.equilibrium import EquilibriumSystem, force_norm
from sim.fem.linear import (
    NotPositiveDefiniteError,
    SingularMatrixError,
    SparseFactor,
    inner,
    same_pattern,
)
from sim.fem.loads import Loads
from sim.fem.model import FEModel
from sim.fem.secant import SecantMemory

DIRECTION_RTOL = 1e-4
"""Relative residual to which a Newton direction is solved (an inexact Newton method: the
iterations' own convergence test uses the true residual). The single-precision factor's
first solve mostly meets it without refinement: a 16 mm^3 GGP solve at 50 % took 9 Pardiso
solves instead of 18 at 1e-8, STY 69 instead of 138, with the same iterations,
factorisations and equilibria (all ten element-muscle groups: 124 factorisations either
way, tips equal to 1 µm)."""


KRYLOV_FORCING = 0.1
"""Largest relative residual of an inexact (conjugate-gradient) Newton direction. The forcing
term (:func:`krylov_forcing`) is min(0.1, ‖R‖/‖R₀‖), R₀ the load step's first residual:
proportional to ‖R‖ near the solution, which keeps Newton's quadratic convergence (Dembo,
Eisenstat & Steihaug, SIAM J. Numer. Anal. 19, 1982), while far from it a tenth suffices for
a direction; in the last iteration it is loosened to what the tolerance needs."""


def krylov_forcing(rn: float, rn_first: float, tol: float) -> float:
    """The relative residual to which an inexact Newton direction is solved at ‖R‖ = ``rn``:
    min(:data:`KRYLOV_FORCING`, ‖R‖/‖R₀‖), but never below 0.5 tol/‖R‖, where the linear
    model's residual is half the convergence tolerance ``tol``: solving more accurately than
    that only costs conjugate-gradient steps the iteration does not need (the safeguard
    against oversolving of Kelley, Iterative Methods for Linear and Nonlinear Equations,
    SIAM 1995, eq. 6.20)."""
    return min(KRYLOV_FORCING, max(rn / rn_first, 0.5 * tol / rn))


class StaticSolveError(RuntimeError):
    """Newton's method could not find equilibrium; ``load_factor`` is the largest load
    fraction reached, ``residual_norms`` the history."""

    code = "no_equilibrium"

    def __init__(self, message: str, load_factor: float, residual_norms: tuple[float, ...]):
        super().__init__(message)
        self.load_factor = load_factor
        self.residual_norms = residual_norms


class TangentSolver:
    """Solves with the tangent K = ∂R/∂x at a converged state (factorised on first use).

    For a parameter p that changes the applied force by g = ∂f/∂p ((3N,) or (N, 3)),
    dx/dp = ``solve(g)``; e.g. fibre excitations: g = column k of
    :func:`sim.fem.assembly.fibre_force_matrix`. Rows of fixed DOFs are zero. For a few
    outputs y = E x of many parameters, the adjoint is cheaper: dy/dp = (K^-T E^T)^T g with
    ``solve(E^T, transpose=True)`` (K^-T = K^-1 when K is symmetric). Thread-safe.
    ``nearby``: a factorisation of a matrix near K (Newton's last), used for the first solve
    by iterative refinement against K; if that converges slowly, K is factorised.
    """

    def __init__(
        self, system: EquilibriumSystem, x: np.ndarray, nearby: SparseFactor | None = None
    ) -> None:
        self._system = system
        self._x = x
        self._factors: dict[bool, SparseFactor] = {}  # by transposed (never for symmetric K)
        self._symmetric: bool | None = None
        self._nearby = nearby  # Newton's last factorisation, of a tangent near K(x)
        self._lock = threading.Lock()

    def solve(
        self, rhs: np.ndarray, transpose: bool = False, rtol: float | None = None
    ) -> np.ndarray:
        """K^-1 rhs (``transpose``: K^-T rhs) for rhs (3N,), (3N, k) or (N, 3), to relative
        residual ``rtol`` per column (default: the factorisation's ``refine_rtol``, 1e-10);
        the result has the shape of rhs."""
        rhs = np.asarray(rhs, dtype=float)
        n = self._system.disc.dof_count
        if rhs.size % n or not (rhs.shape[0] == n or rhs.shape == (n // 3, 3)):
            raise ValueError(f"right-hand side must be (3N,), (3N, k) or (N, 3); got {rhs.shape}")
        flat = rhs.reshape(n, -1)
        free = self._system.disc.free_dofs
        flat = np.where(free[:, None], flat, 0.0)
        with self._lock:
            out = None
            key = bool(transpose) and self._symmetric is not True
            if key not in self._factors:
                K, sym = self._system.tangent(self._x, 1.0)
                self._symmetric = bool(sym)
                key = bool(transpose) and not sym
                if key:
                    K = K.T.tocsr()
                if key not in self._factors:
                    if self._nearby is not None and not key:  # refine against K with Newton's
                        tol = self._nearby.refine_rtol if rtol is None else rtol
                        out = self._nearby.solve_nearby(K, flat, rtol=tol)
                        self._nearby.release()
                        self._nearby = None
                    if out is None:
                        factor = SparseFactor(symmetric=sym)
                        factor.factorize(K)
                        self._factors[key] = factor
            if out is None:
                out = self._factors[key].solve(flat, rtol=rtol)
        out[~free] = 0.0
        return out.reshape(rhs.shape)

    def release(self) -> None:
        """Free the factorisations held (solves after this factorise again)."""
        with self._lock:
            for f in (*self._factors.values(), self._nearby):
                if f is not None:
                    f.release()
            self._factors.clear()
            self._nearby = None


@dataclass(frozen=True)
class StaticResult:
    """A static equilibrium. ``x`` (N, 3) m; ``volume_ratio`` (E,) θ = v/V per element;
    ``iterations``: Newton iterations over all load steps; ``residual_norms``: ‖R‖ (N) after
    each iteration (the first entry is the initial residual); ``load_factors``: the λ of each
    converged load step; ``tangent``: solves with the tangent at ``x`` (sensitivities);
    ``factorizations`` (attempted, failed Cholesky tests included) and ``assemblies``: the
    tangent factorisations and assemblies used; ``krylov_iterations``: the conjugate-gradient
    steps of inexact Newton directions (:func:`newton`)."""

    x: np.ndarray
    converged: bool
    iterations: int
    residual_norms: tuple[float, ...]
    load_factors: tuple[float, ...]
    tolerance: float
    volume_ratio: np.ndarray
    tangent: TangentSolver = field(repr=False, compare=False)
    factorizations: int = 0
    assemblies: int = 0
    krylov_iterations: int = 0

    def solve_tangent(
        self, rhs: np.ndarray, transpose: bool = False, rtol: float | None = None
    ) -> np.ndarray:
        """K^-1 rhs (or K^-T rhs) with K the tangent at ``x``: see :class:`TangentSolver`."""
        return self.tangent.solve(rhs, transpose, rtol)


@dataclass(frozen=True)
class NewtonOptions:
    """Newton settings.

    ``rtol``/``atol``: residual tolerance (see module docstring); ``max_iterations`` per load
    step; ``min_load_step``: smallest load increment before giving up; ``line_search_steps``:
    most residual evaluations per line search; ``reuse_ratio``: the tangent factorisation is
    kept for the next iteration when the last full step reduced ‖R‖ by at least this factor
    (a fresh tangent is taken as soon as a reused one makes poor progress);
    ``secant_pairs``: L-BFGS pairs that correct a reused factorisation (0: chord steps);
    ``mixed``: iterate the element pressures alongside the positions (see :func:`newton`;
    False: the tangent's pressure is sκ(θ-1) at each iterate); ``local_shift``: shift an
    indefinite Newton matrix where the element stresses are (:class:`NewtonShift`; mixed
    Newton only), not along the whole diagonal; ``shift_first``: shift the first Newton
    matrix of each load step by the smallest local shift instead of testing the plain
    tangent first (:meth:`NewtonShift.start`; for solves with muscles active that start far
    from their equilibrium); ``krylov_iterations``: most conjugate-gradient steps of an
    inexact Newton direction preconditioned by the held factorisation before the Newton
    matrix is factorised instead (0: always factorise; see :func:`newton`).
    """

    rtol: float = 1e-6
    atol: float = 1e-12
    max_iterations: int = 25
    min_load_step: float = 1.0 / 256.0
    line_search_steps: int = 8
    reuse_ratio: float = 0.6
    secant_pairs: int = 8
    mixed: bool = True
    local_shift: bool = True
    shift_first: bool = False
    krylov_iterations: int = 12


def line_search(residual, x, dx, r0, norm, steps, eta=0.9):
    """Step length α along dx by an energy line search that needs only residuals: find a
    zero of s(α) = dx·R(x + α dx), the derivative of the potential energy along the line,
    to |s(α)| <= η |s(0)| by Illinois bracketing, starting at α = 1; α is halved towards
    the last admissible point where an element inverts. Returns (α, R, ‖R‖), or None when
    dx is not a descent direction."""
    s0 = inner(dx, r0)
    if not s0 < 0.0:
        return None
    lo, s_lo = 0.0, s0
    hi, s_hi = None, None
    alpha, best, side = 1.0, None, 0
    for _ in range(steps):
        r, valid = residual(x + alpha * dx)
        if not valid:
            hi, s_hi = alpha, None
            alpha = 0.5 * (lo + alpha)
            continue
        s = inner(dx, r)
        if best is None or abs(s) < best[3]:
            best = (alpha, r, norm(r), abs(s))
        if abs(s) <= eta * abs(s0):
            break
        if s < 0.0:
            lo, s_lo = alpha, s
            if side == -1 and s_hi is not None:
                s_hi *= 0.5
            side = -1
        else:
            hi, s_hi = alpha, s
            if side == 1:
                s_lo *= 0.5
            side = 1
        if hi is None:
            alpha = 2.0 * alpha  # still descending at the far end: extend the line
        elif s_hi is None:
            alpha = 0.5 * (lo + hi)
        else:
            alpha = lo + (hi - lo) * s_lo / (s_lo - s_hi)
    if best is None:
        return None
    return best[:3]


class LineMemo:
    """The last few (position, value) pairs of a line search's residual evaluations, so that
    the caller can take a value (θ, or the static residual) at the point it accepted,
    x + α dx, without evaluating it again: the line search forms that point by the same sum,
    so it is equal bit for bit."""

    def __init__(self, keep: int = 4) -> None:
        self.keep = keep
        self._items: list = []

    def add(self, y: np.ndarray, value) -> None:
        self._items = [*self._items[1 - self.keep :], (y, value)]

    def get(self, y: np.ndarray):
        """The value remembered for positions equal to ``y``, or None."""
        for p, value in reversed(self._items):
            if p is y or np.array_equal(p, y):
                return value
        return None


class NewtonShift:
    """The Levenberg-Marquardt shift of the Newton matrix, K + τ D.

    Far from equilibrium a muscle-loaded tangent is often indefinite: the active fibre
    stress (tens of kPa at 50 %) and the pressure that balances it are far above the
    passive shear stiffness (C10 = 1 kPa), so their geometric stiffness, and the
    descending limb of the active force-length curve (λopt = 1: every stretched active
    fibre), give modes with negative stiffness. The plain Newton step of an indefinite
    tangent may head for a saddle tens of centimetres away, and the line search then
    crawls. So a symmetric tangent is factorised by Cholesky first (a cheap test of
    definiteness: a failing one stops early). When that fails, the tangent is shifted, τ
    growing tenfold until Cholesky succeeds: a descent direction of a convex model of the
    energy. (With the diagonal shift, the plain Newton step by Bunch-Kaufman LDLᵀ is tried
    first and kept if no node moves further than ``max_step``. With the local shift that
    costs a factorisation and mostly gives steps the line search cuts to a few per cent: the
    first trial solve of the inverse bench's retraction, right and down maneuvers took 21,
    12 and 9 factorisations with it, 6, 6 and 8 without.) After each full step τ follows
    the gain ratio of the step, the Levenberg-Marquardt rule (:meth:`relax`), and it is
    dropped below its smallest value: near equilibrium (a stable minimum, so K is positive
    definite) the iterations are plain Newton again and converge quadratically.

    D is, first, the local stress shift ``local()`` when one is given
    (:meth:`sim.fem.equilibrium.EquilibriumSystem.stress_shift`: each element's Laplacian
    ∫∇N_a·∇N_b dV ⊗ I weighted by its pressure and active stress), from τ = ``TAU_LOCAL``:
    it stiffens only the elements whose stresses make the tangent indefinite, at the scale
    of their negative curvature, so τ ~ 1 suffices and the rest of the tongue keeps its
    true stiffness. If τ D_local cannot make the matrix definite by ``TAU_LOCAL_MAX``
    (negative stiffness where no element stress is, e.g. under concentrated point forces),
    the shift falls back to D = |diag K| from ``TAU_MIN`` for the rest of the solve. A
    definite matrix whose step the line search cut below a tenth is shifted more
    (:meth:`stiffen`).

    Measured at 16 mm^3 from rest with one group at 50 % (factorisations attempted, diagonal
    shift → local shift; same equilibria to 1 µm): GGP 20 → 11, GGA 19 → 16, GGM 18 → 12,
    HG 39 → 13, TRANS 18 → 8, VERT 18 → 16, IL 30 → 17, SL 33 → 16, MH 15 → 17,
    GH 20 → 15, STY 107 → 95; 230 → 141 over the ten element-muscle groups (148 without
    the LDLᵀ step: TRANS 13, VERT 14, MH 14, GH 16).
    """

    TAU_MIN = 1e-4
    TAU_MAX = 10.0
    TAU_LOCAL = 0.3
    TAU_LOCAL_MAX = 30.0

    def __init__(self, max_step: float, local=None) -> None:
        self.max_step = max_step
        self.local = local  # callable -> the local shift matrix (CSR), or None
        self.tau = 0.0
        self.good: float | None = None  # the last τ whose matrix was positive definite
        self._diagonal = None  # (a pattern, its diagonal's positions) for the diagonal shift

    @classmethod
    def for_mesh(cls, mesh, local=None) -> NewtonShift:
        """With ``max_step`` a tenth of the diagonal of the mesh's bounding box."""
        return cls(max_step=0.1 * float(np.linalg.norm(np.ptp(mesh.nodes, axis=0))), local=local)

    @property
    def floor(self) -> float:
        return self.TAU_LOCAL if self.local is not None else self.TAU_MIN

    @property
    def ceiling(self) -> float:
        return self.TAU_LOCAL_MAX if self.local is not None else self.TAU_MAX

    def matrix(self, K, D_local=None):
        """K + τ D on K's own sparsity pattern where D's is the same (the local shift is
        built on the mesh's pattern): a sum of value arrays, where SciPy's general sparse
        sum took 33 ms per Newton matrix at 16 mm^3."""
        if self.tau == 0.0:
            return K
        if D_local is not None:
            if not same_pattern((D_local.indptr, D_local.indices), K):
                return K + self.tau * D_local
            values = K.data + self.tau * D_local.data
        else:
            if self._diagonal is None or not same_pattern(self._diagonal[0], K):
                self._diagonal = ((K.indptr, K.indices), _diagonal_positions(K))  # kept
            diagonal = self._diagonal[1]
            if diagonal is None:
                return K + sp.diags(self.tau * np.abs(K.diagonal()), format="csr")
            values = K.data.copy()
            values[diagonal] += self.tau * np.abs(values[diagonal])
        out = sp.csr_matrix((values, K.indices, K.indptr), shape=K.shape, copy=False)
        out.has_sorted_indices = K.has_sorted_indices
        return out

    def inexact_direction(
        self, factor: SparseFactor, K, rhs: np.ndarray, rtol: float, iterations: int
    ) -> np.ndarray | None:
        """The direction for the current shift by conjugate gradients on the Newton matrix,
        preconditioned by the factorisation ``factor`` holds (of an earlier Newton matrix),
        to relative residual ``rtol`` (:meth:`sim.fem.linear.SparseFactor.solve_cg`); None
        where that fails (then factorise, :meth:`direction`). Where CG meets a direction of
        non-positive curvature, the matrix is not positive definite, so τ grows as after a
        failed Cholesky test, and :meth:`direction` skips that test (up to a whole
        factorisation where the negative pivot comes late; once in the 60 solves of
        ``benchmarks/newton_survey.py``: 362 → 361 factorisations)."""
        D_local = self.local() if self.local is not None and self.tau > 0.0 else None
        try:
            return factor.solve_cg(self.matrix(K, D_local), rhs, rtol, iterations)
        except NotPositiveDefiniteError:
            if self.tau > 0.0:
                self._grow()
            elif self.local is not None:  # (the diagonal shift keeps its LDLᵀ plain step)
                self.tau = self.floor
            return None

    def _grow(self) -> bool:
        """τ after its Newton matrix proved indefinite: back to the last definite shift
        where τ had relaxed below it, else ten times more; False (τ unchanged) at the
        ceiling."""
        if self.tau >= self.ceiling:
            return False
        if self.good is not None and self.tau < 0.99 * self.good:
            self.tau = self.good  # relaxed too far: back to the last definite shift
        else:
            self.tau = 10.0 * self.tau
        return True

    def direction(
        self,
        factor: SparseFactor,
        K,
        symmetric: bool,
        rhs: np.ndarray,
        rtol: float = DIRECTION_RTOL,
    ):
        """Factorise the Newton matrix of K (shifted if need be) and solve it for rhs (3N,)
        to relative residual ``rtol``."""
        if not symmetric:
            factor.factorize(K, symmetric=False)
            return factor.solve(rhs, rtol=rtol)
        if self.tau == 0.0:
            try:
                factor.factorize(K, symmetric=True, definite=True)
                return factor.solve(rhs, rtol=rtol)
            except NotPositiveDefiniteError:
                if self.local is None:  # the diagonal shift keeps a short plain step
                    factor.factorize(K, symmetric=True, definite=False)  # LDLᵀ
                    dx = factor.solve(rhs, rtol=rtol)
                    if np.abs(dx).max() <= self.max_step:
                        return dx
                self.tau = self.floor
        D_local = None
        while True:
            if self.local is not None and D_local is None:
                D_local = self.local()
            try:
                factor.factorize(self.matrix(K, D_local), symmetric=True, definite=True)
                self.good = self.tau
                return factor.solve(rhs, rtol=rtol)
            except NotPositiveDefiniteError:
                if not self._grow():
                    if self.local is None:
                        break
                    self._use_diagonal()  # the stresses do not explain the negative stiffness
                    D_local = None
        self.tau = 0.0  # no shift makes it definite: the plain tangent, factorised as it is
        factor.factorize(K, symmetric=True, definite=False)
        return factor.solve(rhs, rtol=rtol)

    def start(self) -> None:
        """Begin at the smallest shift instead of the plain tangent. With muscles active, the
        first tangent of a solve is indefinite: at 16 mm^3 with one group at 50 %, from rest
        and from the passive equilibrium, for all eleven groups (the stretched active fibres
        on the descending limb). Its failed Cholesky test costs a whole factorisation there
        (0.21 s of GGP's 2.5 s: the negative pivot comes late), while the smallest shift
        costs nothing where the tangent is definite: the passive solve from rest keeps its 7
        iterations and 3 factorisations. Factorisations over the ten element-muscle groups
        124 → 114 from rest and 129 → 119 from the passive equilibrium; STY 92 → 81 and
        88 → 74; the same iterations and equilibria (measured with the tenfold relaxation
        that :meth:`relax` replaced). Solves that start near their
        equilibrium (an inverse simulation's trials, maneuvers warm-started from a similar
        variant) gain nothing: the patient case's evaluation took 277 factorisations with it
        and 272 without, so it is an option (``NewtonOptions.shift_first``) that
        :func:`sim.muscles.model.simulate_static` turns on. Only the local shift starts
        shifted: with the diagonal one, a failed Cholesky test is followed by the plain
        LDLᵀ step, which this would skip."""
        if self.local is not None:
            self.tau = self.floor

    def stiffen(self) -> None:
        """After a shifted direction whose line search kept less than a tenth of it: the
        matrix was definite but the step went far along a soft mode, so shift ten times
        more; past the local shift's ceiling, shift along the diagonal instead (the soft
        mode lies where no element stress is)."""
        if self.tau < self.ceiling:
            self.tau = min(10.0 * self.tau, self.ceiling)
        elif self.local is not None:
            self._use_diagonal()

    def _use_diagonal(self) -> None:
        """Shift along |diag K| from ``TAU_MIN`` for the rest of the solve."""
        self.local = None
        self.tau, self.good = self.TAU_MIN, None

    def relax(self, gain: float) -> None:
        """After a full step whose gain ratio was ``gain`` (:func:`gain_ratio`): τ times
        max(1/3, 1 - (2ρ - 1)³), Nielsen's Levenberg-Marquardt rule: a third where the
        shifted model was right or too cautious (ρ >= 1), unchanged at ρ = 1/2, up to 1.5
        times where the step overshot the energy's minimum along it; dropped to 0 below a
        tenth of the local shift's floor (the floor itself for the diagonal shift).

        It replaced a tenfold relaxation held above twice the last τ that failed (a fading
        memory against repeated failed factorisations). Over the 60 solves of
        ``benchmarks/newton_survey.py`` at 16 mm^3 (ten groups at 0.4, 0.5 and 0.6, from
        rest and from the passive equilibrium): 725 → 598 factorisations (373 → 306 from
        rest, 352 → 292 from the passive state; ``benchmarks/results/newton_survey_*``),
        756 → 701 iterations; STY at 50 % from rest 81 → 85; GGP at 50 % 9 either way."""
        new = self.tau * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
        last = self.floor * (0.1 if self.local is not None else 1.0)
        self.tau = new if new > 1.01 * last else 0.0


def gain_ratio(alpha: float, s0: float, s_alpha: float) -> float:
    """ρ of a step α dx of a shifted Newton direction dx = -(K + τD)⁻¹ R: the energy it
    actually released over what the shifted quadratic model predicted. With s(α) = dx·R(x +
    α dx) the energy's slope along the line, the trapezoid rule gives the actual change
    α (s(0) + s(α)) / 2, and the model's is s(0) (α - α²/2) (its curvature dxᵀ(K + τD)dx is
    -s(0)). ρ > 1: the model was too cautious (the energy still falls at α); ρ < 1/2: the
    step overshot. A step of α >= 2 counts as ρ = ∞ (the model foresaw no decrease)."""
    predicted = s0 * (alpha - 0.5 * alpha * alpha)
    if not predicted < 0.0:
        return float("inf")
    return 0.5 * alpha * (s0 + s_alpha) / predicted


def _diagonal_positions(K: sp.csr_matrix) -> np.ndarray | None:
    """The positions of K's diagonal entries in K.data, or None when a row has no stored
    diagonal entry or stores it twice."""
    rows = np.repeat(np.arange(K.shape[0]), np.diff(K.indptr))
    positions = np.flatnonzero(K.indices == rows)
    if len(positions) != K.shape[0]:
        return None
    return positions


def newton(system, x, lam, tol, factor, opts, norms):
    """Newton iterations on ``system`` at load factor λ from x; returns (x, converged,
    iterations). ``norms`` receives ‖R‖ per iteration. ``factor`` (a :class:`SparseFactor`)
    holds the factorisation of some earlier Newton matrix, if any. The Newton matrix is the
    tangent, shifted while it is indefinite (:class:`NewtonShift`). An iteration reuses the held
    factorisation while the last full step with it reduced ‖R‖ by ``reuse_ratio``
    (``factor.reusable``), else factorises the Newton matrix at x. A reused (symmetric)
    factorisation is corrected by L-BFGS from the secant pairs of the steps taken since it
    was made (:mod:`sim.fem.secant`): quasi-Newton instead of chord steps.

    Mixed (u, p) Newton: the element pressures p are iterated alongside x. Condensing the
    pressure equation θ_e - 1 - p_e/(sκ) = 0 element by element gives the displacement
    formulation's residual on the right-hand side, so the direction differs only in the
    geometric volumetric stiffness p ∂²v/∂x², taken at the iterated pressure, which after a
    step is the linearised sκ(θ(x) + dθ·dx - 1) instead of sκ(θ(x+dx) - 1). The latter
    carries the second-order volume error of a step, several kPa after the first step from
    rest at κ = 100 C10: it made the second tangent indefinite, so its step was short. The
    linearised pressure is kept only after a full step (the linear model was trusted); after
    a cut step it is reset to sκ(θ - 1) (without that, a floppy cantilever's tiny steps kept
    the rest pressure and never got anywhere). At 16 mm^3 under gravity this takes 7
    iterations and 3 factorisations instead of 11 and 6; with one muscle group at 50 % it
    takes as many or fewer factorisations for 9 of 11 groups (HG 37 instead of 92, MH 15
    instead of 39), one more for TRANS and 5 % more for STY. The iterated pressure
    converges to sκ(θ - 1) with x, so the equilibrium is the same.

    Inexact Newton directions: after a full step, an iteration that would factorise first
    seeks its direction by conjugate gradients on the new (shifted) Newton matrix,
    preconditioned by the held factorisation of an earlier one, to the forcing term
    :func:`krylov_forcing` (at most ``opts.krylov_iterations`` steps; a step costs one
    single-precision triangular solve, 6 ms at 16 mm^3, against 0.19 s for a
    factorisation). Where CG meets non-positive curvature (the new matrix is indefinite: the
    shift must grow) or would not converge in time, the matrix is factorised as before. Not
    for the first plain (unshifted) Newton matrix after one shifted by the smallest local
    shift (``NewtonShift.floor``) or more: such a factorisation preconditions it poorly. At
    16 mm^3 over the 60 solves of ``benchmarks/newton_survey.py``: 598 → 380
    factorisations, 171 → 151 s (→ 362 and 137 s with CG allowed after a factorisation
    shifted by less than the floor; before, only after an unshifted one); GGP at 50 % from
    rest 9 → 5 factorisations, 2.4 → 1.9 s.
    The safeguard against oversolving in :func:`krylov_forcing` saved 3 of 116
    factorisations over the ten groups at 50 % from rest and from the passive state (the last
    iteration of HG and IL from rest, one from the passive state; the same equilibria).
    (GMRES to 1e-3 with the same preconditioner had been tried before: about 12 iterations,
    then 11 ms each, and failures on half of the iterations. CG to a loose forcing term,
    with the faster solves of the two-level factorisation, pays.)
    """

    thetas = LineMemo()

    def residual(y):
        r, valid, th = system.residual(y, lam)
        thetas.add(y, th)
        return r, valid

    r, valid, theta = system.residual(x, lam)
    if not valid:
        return x, False, 0
    skappa = system.model.scale * system.model.material.kappa
    pressure = skappa * (theta - 1.0)
    rn = system.norm(r)
    norms.append(rn)
    local = opts.local_shift and opts.mixed  # the shift weighs the iterated pressures
    shift = NewtonShift.for_mesh(
        system.model.mesh, local=(lambda: system.stress_shift(pressure, lam)) if local else None
    )
    if opts.shift_first:
        shift.start()
    memory = SecantMemory(opts.secant_pairs)
    rn_first, full_step = rn, False
    held_tau = None  # the shift of the held factorisation (None: an earlier load step's)
    for it in range(1, opts.max_iterations + 1):
        if rn <= tol:
            return x, True, it - 1
        fresh = not factor.reusable
        if fresh:
            memory.reset()
            K, sym = system.tangent(x, lam, pressure=pressure if opts.mixed else None)
            dx = None
            if (
                opts.krylov_iterations > 0
                and full_step
                and sym
                and factor.ready
                and factor.symmetric
                and (shift.tau > 0.0 or (held_tau is not None and held_tau < shift.floor))
            ):
                forcing = krylov_forcing(rn, rn_first, tol)
                dx = shift.inexact_direction(
                    factor, K, -r.reshape(-1), forcing, opts.krylov_iterations
                )
            if dx is None:
                try:
                    dx = shift.direction(factor, K, sym, -r.reshape(-1))
                except SingularMatrixError:
                    return x, False, it
                held_tau = shift.tau
        elif factor.symmetric:
            dx = memory.apply(-r.reshape(-1), lambda q: factor.solve(q, rtol=DIRECTION_RTOL))
        else:
            dx = factor.solve(-r.reshape(-1), rtol=DIRECTION_RTOL)
        dx = dx.reshape(-1, 3)
        step = line_search(residual, x, dx, r, system.norm, opts.line_search_steps)
        if step is None:
            if fresh:
                return x, False, it
            factor.reusable = False
            continue
        alpha, r_new, rn_new = step
        full_step = alpha >= 1.0
        if opts.mixed and alpha == 1.0:  # the linear model was trusted: its pressure too
            theta, rate = system.ev.volume_rate(x, dx)
            pressure = skappa * (theta + rate - 1.0)
        elif opts.mixed:  # a cut step: the nonlinearity matters, take the actual pressure
            theta = thetas.get(x + alpha * dx)  # the line search's, at the point it kept
            if theta is None:
                theta = system.ev.volume_rate(x + alpha * dx, np.zeros_like(dx))[0]
            pressure = skappa * (theta - 1.0)
        # chord steps while they pay; true Newton directions (quadratic convergence) past half
        # the budget
        factor.reusable = (
            alpha == 1.0 and rn_new <= opts.reuse_ratio * rn and it < opts.max_iterations // 2
        )
        if alpha >= 1.0 and shift.tau > 0.0:  # a full (or extended) step: trust it more
            shift.relax(gain_ratio(alpha, inner(dx, r), inner(dx, r_new)))
            factor.reusable = False  # the next Newton matrix has another shift
        elif fresh and alpha < 0.1 and shift.tau > 0.0:  # the shifted model was far off
            shift.stiffen()
        memory.add(alpha * dx, r_new - r)
        x, r, rn = x + alpha * dx, r_new, rn_new
        norms.append(rn)
    return x, rn <= tol, opts.max_iterations


def roundoff_force(model: FEModel, free_dofs: int) -> float:
    """N: a bound on the round-off of ‖R‖, 16 ε σ A √n with σ the largest element's bulk
    modulus (its stiffness scale included), A the mean element's face area and n the free
    DOFs. The residual of a stress-free mesh at rest is about 4 ε σ A √n (1.4e-12 N at
    141 mm^3 with elements 24 times stiffer, above the 1e-12 N of ``atol``). At the default
    bulk modulus it is far below the relative tolerance of a loaded solve. With a bulk
    modulus 10^4 times the default and elements 24 times stiffer (``simulate
    --bulk-modulus`` takes up to 10^10 Pa, 10^5 times) it exceeds it, and the solve stops at
    round-off that it could not get below anyway."""
    volume = float(model.discretization.node_volume.sum()) / max(model.mesh.element_count, 1)
    stress = float(np.max(model.scale)) * model.material.kappa
    return 16.0 * np.finfo(float).eps * stress * volume ** (2.0 / 3.0) * np.sqrt(free_dofs)


def solve_static(
    model: FEModel,
    loads: Loads | None = None,
    x0: np.ndarray | None = None,
    *,
    options: NewtonOptions | None = None,
    device: str | None = None,
    raise_on_failure: bool = True,
    keep_factor: bool = False,
) -> StaticResult:
    """Static equilibrium of ``model`` under ``loads`` (default: gravity only).

    ``x0`` (N, 3) m: initial positions (default: rest); fixed nodes keep their ``x0``
    positions. ``device``: Warp device (default ``$GLOSSPLAN_DEVICE`` or ``"cpu"``).
    ``keep_factor``: hand Newton's last factorisation to the result's tangent solver, whose
    first solve then refines against the tangent at ``x`` with it instead of factorising
    anew (when the result is used for sensitivities; it holds the factor's memory until
    ``result.tangent.release()`` or garbage collection).
    Raises :class:`StaticSolveError` when no equilibrium is found (unless
    ``raise_on_failure=False``: then the result has ``converged=False`` and the last
    converged load step's state).
    """
    loads = loads or Loads()
    opts = options or NewtonOptions()
    system = EquilibriumSystem(Evaluator(model, device), loads)
    x = np.array(model.mesh.nodes if x0 is None else x0, dtype=float)
    if x.shape != model.mesh.nodes.shape:
        raise ValueError(f"x0 must be {model.mesh.nodes.shape}, got {x.shape}")
    r_full, valid, _ = system.residual(x, 1.0)
    if not valid:
        raise StaticSolveError("the initial positions have inverted elements", 0.0, ())
    scale = max(system.norm(r_full), force_norm(system.gravity[system.free.all(1)]))
    tol = opts.rtol * scale + max(opts.atol, roundoff_force(model, int(system.free.sum())))
    norms: list[float] = []
    steps: list[float] = []
    factor = SparseFactor(symmetric=True)
    done, step, total = 0.0, 1.0, 0
    try:
        while done < 1.0:
            lam = min(1.0, done + step)
            x_new, ok, its = newton(
                system, x, lam, tol * lam if lam < 1 else tol, factor, opts, norms
            )
            total += its
            if ok:
                x, done = x_new, lam
                steps.append(lam)
                step = min(2.0 * step, 1.0)
                continue
            step *= 0.5
            if step < opts.min_load_step:
                message = (
                    f"Newton's method did not converge: reached {done:.1%} of the load "
                    f"(last residual {norms[-1] if norms else float('nan'):.3g} N, "
                    f"tolerance {tol:.3g} N) after {total} iterations"
                )
                if raise_on_failure:
                    raise StaticSolveError(message, done, tuple(norms))
                break
    finally:
        attempts = factor.factorizations + factor.failures
        krylov = factor.cg_iterations
        kept = keep_factor and done >= 1.0 and factor.ready
        if not kept:
            factor.release()
    _, _, theta = system.residual(x, 1.0)
    return StaticResult(
        x=x,
        converged=done >= 1.0,
        iterations=total,
        residual_norms=tuple(norms),
        load_factors=tuple(steps),
        tolerance=tol,
        volume_ratio=theta,
        tangent=TangentSolver(system, x, nearby=factor if kept else None),
        factorizations=attempts,
        assemblies=system.assemblies,
        krylov_iterations=krylov,
    )
