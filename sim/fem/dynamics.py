"""Dynamics by implicit (backward) Euler with Newton iterations per step, as a stream.

Each step of length dt solves, for the new positions x1 (v1 = (x1 - x0)/dt),

    G(x1) = M (v1 - v0)/dt + C v1 + R(x1; t1) = 0,      C = α M + β K(x0)

with M the lumped (row-sum) mass matrix, R the static residual of
:mod:`sim.fem.equilibrium` (internal minus external forces, loads evaluated at t1) and
Rayleigh damping C = α M + β K(x0), K(x0) the tangent stiffness at the start of the step.
The stiffness-damping force β K(x0) v1 is evaluated matrix-free as a directional derivative,
β (R(x0 + h v1) - R(x0)) / h with h |v1|max = 1e-7 element edges (truncation error ~1e-7 relative,
round-off far below), so it costs one force
evaluation and no assembly; being taken at the current start state, it stays objective under
large rotations (a stale K would damp rigid rotation and slow settling badly). C is fixed
within a step and symmetric, so G is the gradient of an incremental potential and the
energy line search of :mod:`sim.fem.static` applies.

The Newton matrix M (1/dt² + α/dt) + (1 + β/dt) K(x0) of some step's start x0 is
factorised and reused across iterations and steps (a chord method) for as long as the
iterations converge quickly; a stalled iteration refactorises it at the current step's
start (and, if that is not enough, uses the exact Jacobian at the current iterate), at least
every ``refresh_steps`` steps (a due refresh waits for the next step that needs an
iteration). Between factorisations the steps are quasi-Newton: L-BFGS corrections of the
held matrix from the accepted steps' secant pairs (:mod:`sim.fem.secant`; G is the
gradient of an incremental potential, so its Jacobian is symmetric). A Newton matrix that is
not positive definite is shifted until it is (``DynamicsOptions.shift_indefinite``), so the
steps head downhill on that potential. Each step's iterations start from the
constant-velocity predictor x0 + dt v0 when its residual is below that of x0 itself; with
constant loads its start residual R(x0) is the last step's final one, which that step's line
search already evaluated. The Newton matrix only steers the iterations: the physics is the
same whichever matrix is used.

:func:`simulate` is a generator: the consumer may stop iterating at any time, or set a
``threading.Event`` passed as ``stop``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from sim.fem.assembly import Evaluator
from sim.fem.equilibrium import EquilibriumSystem, force_norm
from sim.fem.linear import NotPositiveDefiniteError, SingularMatrixError, SparseFactor
from sim.fem.loads import Loads
from sim.fem.model import FEModel
from sim.fem.secant import SecantMemory
from sim.fem.static import LineMemo, line_search

BLOCKED_STEP = 0.01
"""A Newton step whose line search keeps less than this fraction of it is blocked (by an
element about to invert); ``DynamicsOptions.blocked_steps`` of them in a row end the step."""


class DynamicSolveError(RuntimeError):
    """A time step's Newton iterations did not converge."""

    code = "time_step_failed"


@dataclass(frozen=True)
class DynamicState:
    """The state after a step: time ``t`` s, positions ``x`` (N, 3) m, velocities ``v``
    (N, 3) m/s, the step's Newton ``iterations`` and final ‖G‖ ``residual_norm`` N."""

    t: float
    x: np.ndarray
    v: np.ndarray
    iterations: int
    residual_norm: float


@dataclass(frozen=True)
class DynamicsOptions:
    """``dt`` s; per-step tolerance ‖G‖ <= max(rtol ‖G(x0)‖, ftol ‖f_gravity‖) + atol, G(x0)
    the residual of no motion (each step removes all but ``rtol`` of its force imbalance at
    rest; the imbalance left is
    carried into the next step's equations, so errors do not accumulate);
    ``max_iterations`` per step; ``reuse_ratio``: keep the factorisation while each
    iteration reduces ‖G‖ at least this much; ``refresh_steps``: refresh the tangent at
    least this often (None: only when needed); ``secant_pairs``: L-BFGS pairs kept between
    factorisations (0: plain chord steps); ``predictor``: start each step from x0 + dt v0
    when that is better than x0; ``blocked_steps``: a step fails as soon as this many
    Newton steps in a row were cut below :data:`BLOCKED_STEP` of their length (an element
    about to invert blocks the direction, and the iterations would crawl to
    ``max_iterations``: in the first pull step of a 3 cm suture, 9 iterations of 4-11 µm
    each, about 1 s apiece; that suture took 69 → 64 factorisations with the same result,
    and sutures of 1.5, 2 and 2.5 cm were unchanged to the last digit);
    ``shift_indefinite``: a Newton matrix that is not positive definite is shifted until it
    is (:func:`_factorize_shifted`), so each step heads downhill on the incremental
    potential; without the shift it was factorised by LDLᵀ as it was, and the first steps of
    a suture's settling (knots tightening across the wound, M/dt² small at dt = 0.1 s) took
    Newton steps of 9-300 mm that the line search cut to a few per cent, or that were no
    descent at all. Pardiso factorisations (failed Cholesky tests
    included) for sutures of 1.5 / 2 / 2.5 / 3 cm at 16 mm^3: 18 / 55 / 35 / 86 without,
    24 / 36 / 44 / 73 with (the 3 cm suture stalled twice without, once with; its gap
    0.22 / 0.12 mm), 194 / 177 in all.

    ftol = 1e-6 is the static solver's tolerance (rtol 1e-6 of the gravity force): at
    16 mm^3 a step's force imbalance of 1e-6 ‖f_gravity‖ (12 nN) moves the tongue by about
    0.002 µm. (It was 1e-7, which cost an iteration a step while the tongue crept at µm/s
    towards rest.) A predictor x0 + dt v0 + dt²/2 a0 (a0 from the last step's change of
    velocity) was tried: 124 instead of 144 iterations in 1 s of sag at 16 mm^3, but more
    iterations a step on a floppy cantilever, so it was left out.

    rtol = 1e-2 (was 1e-3) keeps the iteration error an order of magnitude below the time
    discretisation's own: at 16 mm^3, with GGP 0.5 and HG 0.2 ramped in over 0.1 s, the
    trajectory differs from an rtol = 1e-3 run by at most 0.048 mm (during the onset; equal
    states at the end), while dt = 0.005 s differs from dt = 0.01 s by 0.42 mm; 1 s of sag
    under gravity differs by 1.3 µm (5 mm displacement) and takes 94 instead of 130
    iterations. (Below about 1e-4 a step's iterations stall at the round-off of the
    finite-difference damping force.)"""

    dt: float = 0.01
    rtol: float = 1e-2
    ftol: float = 1e-6
    atol: float = 1e-12
    max_iterations: int = 20
    reuse_ratio: float = 0.5
    refresh_steps: int | None = 25
    line_search_steps: int = 6
    secant_pairs: int = 8
    predictor: bool = True
    blocked_steps: int = 4
    shift_indefinite: bool = True

    def __post_init__(self) -> None:
        if not self.dt > 0 or not np.isfinite(self.dt):
            raise ValueError(f"time step must be positive, got {self.dt} s")
        if self.blocked_steps < 1:
            raise ValueError(f"blocked_steps must be at least 1, got {self.blocked_steps}")


def simulate(
    model: FEModel,
    loads: Loads | Callable[[float], Loads] | None = None,
    *,
    duration: float | None = None,
    x0: np.ndarray | None = None,
    v0: np.ndarray | None = None,
    t0: float = 0.0,
    stop: threading.Event | None = None,
    options: DynamicsOptions | None = None,
    device: str | None = None,
) -> Iterator[DynamicState]:
    """Stream of states of ``model`` from (x0, v0) at t0 (defaults: rest, zero velocity, 0).

    ``loads``: a :class:`Loads` or a callable t -> Loads (default gravity only), evaluated at
    the end of each step. ``duration`` s: stop after this much simulated time (None: run
    until ``stop`` is set or the consumer stops iterating). Yields one
    :class:`DynamicState` per step (not the initial state). Raises
    :class:`DynamicSolveError` when a step does not converge. ``stop`` is checked before each
    step and each of its Newton iterations: once set, the stream ends without the
    unfinished step.
    """
    opts = options or DynamicsOptions()
    if callable(loads):
        loads_at = loads
    else:
        constant = loads or Loads()

        def loads_at(t: float) -> Loads:
            return constant

    ev = Evaluator(model, device)
    disc = ev.disc
    n = model.mesh.node_count
    x = np.array(model.mesh.nodes if x0 is None else x0, dtype=float)
    v = np.zeros((n, 3)) if v0 is None else np.array(v0, dtype=float)
    if x.shape != (n, 3) or v.shape != (n, 3):
        raise ValueError(f"x0 and v0 must be ({n}, 3), got {x.shape} and {v.shape}")
    free = disc.free_dofs.reshape(-1, 3)
    v = np.where(free, v, 0.0)
    dt, alpha, beta = opts.dt, model.rayleigh_alpha, model.rayleigh_beta
    mass = model.node_mass[:, None]
    mass_diag = sp.diags(np.repeat(model.node_mass, 3) * (1.0 / dt**2 + alpha / dt))
    f_ref = force_norm(np.where(free, model.gravity_forces(), 0.0))
    factor = SparseFactor(symmetric=True)
    memory = SecantMemory(opts.secant_pairs)
    edge = float(np.cbrt(np.mean(disc.rest_volume)))
    age = None
    carried = None  # (loads, x, R(x)) of the last step's end state, reused at the next start
    t = float(t0)
    end = None if duration is None else t0 + float(duration)
    try:
        while end is None or t < end - 1e-9 * dt:
            if stop is not None and stop.is_set():
                return
            t1 = t + dt
            loads = loads_at(t1)
            system = EquilibriumSystem(ev, loads)
            x_start, v_start = x, v
            evaluated = LineMemo()  # R(y) of this step's last residual evaluations

            start_tangent: list = []  # K(x0) once assembled in this step

            def refresh(y, system=system, x_start=x_start, start_tangent=start_tangent):
                # first at the step start: M(..) + (1 + β/dt) K(x0), whose only mismatch
                # with the Jacobian M(..) + K(y) + (β/dt) K(x0) is K(y) - K(x0); if that is
                # not enough, the exact Jacobian at y
                memory.reset()
                if not start_tangent:
                    start_tangent.append(system.tangent(x_start, 1.0))
                    K0, sym = start_tangent[0]
                    A, at = mass_diag + (1.0 + beta / dt) * K0, x_start
                else:
                    K0, sym0 = start_tangent[0]
                    K, sym = system.tangent(y, 1.0)
                    A, sym, at = mass_diag + K + (beta / dt) * K0, sym and sym0, y
                if not (sym and opts.shift_indefinite):
                    factor.factorize(A, symmetric=sym)
                    return
                _factorize_shifted(factor, A, lambda: _stress_shift(system, at))

            # a due refresh waits until the step needs an iteration (a settled step needs none)
            due = age is None or bool(opts.refresh_steps and age >= opts.refresh_steps)
            if carried is not None and carried[0] is loads and carried[1] is x_start:
                r_start = carried[2]  # same loads: the last step's final R(x) holds
            else:
                r_start = system.residual(x_start, 1.0)[0]

            def residual(
                y,
                system=system,
                x_start=x_start,
                v_start=v_start,
                r_start=r_start,
                t1=t1,
                evaluated=evaluated,
            ):
                r, valid, _ = system.residual(y, 1.0)
                evaluated.add(y, r)
                v1 = np.where(free, (y - x_start) / dt, 0.0)
                g = r + mass * ((v1 - v_start) / dt + alpha * v1)
                speed = float(np.abs(v1).max())
                if beta and speed > 0.0:
                    h = 1e-7 * edge / speed
                    r_h, valid_h, _ = system.residual(x_start + h * v1, 1.0)
                    if not valid_h:
                        raise DynamicSolveError(
                            f"time step to t={t1:.4g} s: an element inverts at the step start"
                        )
                    g = g + (beta / h) * (r_h - r_start)
                return np.where(free, g, 0.0), valid

            # G at x1 = x0 (no motion) needs no force evaluation beyond R(x0): it sets the
            # step's force scale; the iterations start from the constant-velocity
            # predictor x0 + dt v0 when that is better
            y, r = x_start, np.where(free, r_start - mass * v_start / dt, 0.0)
            rn = force_norm(r)
            tol = max(opts.rtol * rn, opts.ftol * f_ref) + opts.atol
            if opts.predictor and rn > tol and np.any(v_start):
                y_p = x_start + dt * v_start
                r_p, valid_p = residual(y_p)
                rn_p = force_norm(r_p)
                if valid_p and rn_p < rn:
                    y, r, rn = y_p, r_p, rn_p
            fresh, its, blocked = False, 0, 0
            while rn > tol:
                if stop is not None and stop.is_set():
                    return  # mid-step: a hard step (a suture's contact) takes tens of seconds
                if its >= opts.max_iterations:
                    raise DynamicSolveError(
                        f"time step to t={t1:.4g} s did not converge in {its} Newton "
                        f"iterations (residual {rn:.3g} N, tolerance {tol:.3g} N)"
                    )
                its += 1
                if due or not factor.reusable:
                    due = False
                    try:
                        refresh(y)
                    except SingularMatrixError as exc:
                        raise DynamicSolveError(f"step to t={t1:.4g} s: {exc}") from exc
                    age, fresh = 0, True
                if factor.symmetric:  # quasi-Newton on the held matrix (inexact anyway)
                    dx = -memory.apply(r.reshape(-1), lambda q: factor.solve(q, rtol=1e-4))
                else:
                    dx = -factor.solve(r.reshape(-1), rtol=1e-4)
                dx = dx.reshape(-1, 3)
                step = line_search(residual, y, dx, r, force_norm, opts.line_search_steps)
                if step is None:
                    if fresh:
                        raise DynamicSolveError(
                            f"time step to t={t1:.4g} s: Newton made no progress "
                            f"(residual {rn:.3g} N)"
                        )
                    factor.reusable = False
                    continue
                a, r_new, rn_new = step
                blocked = blocked + 1 if a < BLOCKED_STEP else 0
                if blocked >= opts.blocked_steps:
                    raise DynamicSolveError(
                        f"time step to t={t1:.4g} s is stuck: {blocked} Newton steps in a row "
                        f"were cut below {BLOCKED_STEP:.0%} of their length, as an element was "
                        f"about to invert (residual {rn_new:.3g} N, tolerance {tol:.3g} N)"
                    )
                memory.add(a * dx, r_new - r)
                r = r_new
                factor.reusable = rn_new <= opts.reuse_ratio * rn
                fresh = False
                y, rn = y + a * dx, rn_new
            factor.reusable = True
            if age is not None:
                age += 1
            v = np.where(free, (y - x_start) / dt, 0.0)
            # the line search evaluated R at y (bit for bit the same sum): keep it for the
            # next step's start if that step has the same loads
            end_r = r_start if y is x_start else evaluated.get(y)  # no iteration: the start
            carried = None if end_r is None else (loads, y, end_r)
            x, t = y, t1
            yield DynamicState(t=t, x=x, v=v, iterations=its, residual_norm=rn)
    finally:
        factor.release()


SHIFTS = (0.3, 3.0, 30.0)
"""The shifts τ tried, in turn, on a time step's Newton matrix that is not positive definite
(see :func:`_factorize_shifted`)."""


def _stress_shift(system: EquilibriumSystem, x: np.ndarray):
    """The local stress shift at x (:meth:`EquilibriumSystem.stress_shift`), with each
    element's pressure sκ(θ-1)."""
    model = system.model
    theta = system.residual(x, 1.0)[2]
    return system.stress_shift(model.scale * model.material.kappa * (theta - 1.0))


def _factorize_shifted(factor: SparseFactor, A, shift) -> None:
    """Factorise a time step's symmetric Newton matrix A by Cholesky; if A is not positive
    definite, A + τ D (D = ``shift()``, the element Laplacian weighted by each element's
    stress, as the static solver's :class:`sim.fem.static.NewtonShift` shifts) for τ in
    :data:`SHIFTS` until one is; if none is, A itself by LDLᵀ."""
    try:
        factor.factorize(A, symmetric=True, definite=True)
        return
    except NotPositiveDefiniteError:
        pass
    D = shift()
    for tau in SHIFTS:
        try:
            factor.factorize(A + tau * D, symmetric=True, definite=True)
            return
        except NotPositiveDefiniteError:
            continue
    factor.factorize(A, symmetric=True, definite=False)


def simulate_adaptive(
    model: FEModel,
    loads: Loads | Callable[[float], Loads] | None = None,
    *,
    duration: float,
    x0: np.ndarray | None = None,
    v0: np.ndarray | None = None,
    t0: float = 0.0,
    stop: threading.Event | None = None,
    options: DynamicsOptions | None = None,
    device: str | None = None,
    halvings: int = 4,
    regrow_after: int = 4,
) -> Iterator[DynamicState]:
    """:func:`simulate` with time-step control: a step that does not converge is retried from
    the last converged state with half the time step (at most ``halvings`` times), and after
    ``regrow_after`` converged steps the step doubles back towards ``options.dt``. Raises
    :class:`DynamicSolveError` when a step fails at the smallest time step too. Yields every
    converged state, so a stage may yield more states than ``duration / dt``."""
    opts = options or DynamicsOptions()
    x = None if x0 is None else np.asarray(x0, dtype=float)
    v = None if v0 is None else np.asarray(v0, dtype=float)
    t, end, level = float(t0), float(t0) + float(duration), 0
    while t < end - 1e-9 * opts.dt:
        if stop is not None and stop.is_set():
            return
        dt = opts.dt / 2**level
        whole = int(np.floor((end - t) / dt + 1e-9))  # full steps left at this step size
        if whole == 0:
            dt = end - t  # a last, shorter step lands exactly on the end time
            chunk = dt
        else:
            chunk = (whole if level == 0 else min(whole, regrow_after)) * dt
        states = simulate(
            model,
            loads,
            duration=chunk,
            x0=x,
            v0=v,
            t0=t,
            stop=stop,
            options=replace(opts, dt=dt),
            device=device,
        )
        try:
            for state in states:
                x, v, t = state.x, state.v, state.t
                yield state
        except DynamicSolveError:
            if level >= halvings:
                raise
            level += 1
            continue
        finally:
            states.close()
        level = max(level - 1, 0)
