"""Dynamics by implicit (backward) Euler with Newton iterations per step, as a stream.

Each step of length dt solves, for the new positions x1 (v1 = (x1 - x0)/dt),

    G(x1) = M (v1 - v0)/dt + C v1 + R(x1; t1) = 0,      C = α M + β K_d

with M the lumped (row-sum) mass matrix, R the static residual of
:mod:`sim.fem.equilibrium` (internal minus external forces, loads evaluated at t1) and
Rayleigh damping C = α M + β K_d. K_d is the most recently assembled tangent stiffness as
of the start of the step (a lagged tangent: it is updated only between steps, so each step
solves one fixed system, and at least every ``refresh_steps`` steps). The Newton matrix
M (1/dt² + α/dt) + K + (β/dt) K_d is factorised once and reused across iterations and steps
for as long as the iterations converge quickly; a stalled iteration triggers a fresh tangent
and factorisation. With a constant symmetric C, G is the gradient of an incremental
potential, so the energy line search of :mod:`sim.fem.static` applies.

:func:`simulate` is a generator: the consumer may stop iterating at any time, or set a
``threading.Event`` passed as ``stop``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from sim.fem.assembly import Evaluator
from sim.fem.equilibrium import EquilibriumSystem
from sim.fem.linear import SingularMatrixError, SparseFactor
from sim.fem.loads import Loads
from sim.fem.model import FEModel
from sim.fem.static import line_search


class DynamicSolveError(RuntimeError):
    """A time step's Newton iterations did not converge."""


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
    """``dt`` s; per-step tolerance ‖G‖ <= rtol · max(‖G(predictor)‖, ‖f_gravity‖) + atol;
    ``max_iterations`` per step; ``reuse_ratio``: keep the factorisation while each
    iteration reduces ‖G‖ at least this much; ``refresh_steps``: refresh the tangent at
    least this often (None: only when needed)."""

    dt: float = 0.01
    rtol: float = 1e-5
    atol: float = 1e-12
    max_iterations: int = 20
    reuse_ratio: float = 0.25
    refresh_steps: int | None = 25
    line_search_steps: int = 6

    def __post_init__(self) -> None:
        if not self.dt > 0 or not np.isfinite(self.dt):
            raise ValueError(f"time step must be positive, got {self.dt} s")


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
    :class:`DynamicSolveError` when a step does not converge.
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
    f_ref = float(np.linalg.norm(np.where(free, model.gravity_forces(), 0.0)))
    factor = SparseFactor(symmetric=True)
    tangents: dict[str, sp.csr_matrix] = {}  # "damping": K_d of this step, "latest": newest K
    age = None
    t = float(t0)
    end = None if duration is None else t0 + float(duration)
    try:
        while end is None or t < end - 1e-9 * dt:
            if stop is not None and stop.is_set():
                return
            t1 = t + dt
            system = EquilibriumSystem(ev, loads_at(t1))
            x_start, v_start = x, v

            def refresh(y, system=system):
                K, sym = system.tangent(y, 1.0)
                tangents["latest"] = K
                K_d = tangents.get("damping", K)
                factor.factorize(mass_diag + K + (beta / dt) * K_d, symmetric=sym)

            if age is None or (opts.refresh_steps and age >= opts.refresh_steps):
                tangents.pop("damping", None)
                refresh(x)
                age = 0
            # K_d changes only between steps, so that each step's equations are fixed
            tangents["damping"] = tangents["latest"]
            K_d = tangents["damping"]

            def residual(y, system=system, x_start=x_start, v_start=v_start, K_d=K_d):
                r, valid, _ = system.residual(y, 1.0)
                v1 = np.where(free, (y - x_start) / dt, 0.0)
                g = r + mass * ((v1 - v_start) / dt + alpha * v1)
                if beta:
                    g = g + beta * (K_d @ v1.reshape(-1)).reshape(-1, 3)
                return np.where(free, g, 0.0), valid

            y = x + dt * v
            r, valid = residual(y)
            if not valid:
                y = x.copy()
                r, valid = residual(y)
            rn = float(np.linalg.norm(r))
            tol = opts.rtol * max(rn, f_ref) + opts.atol
            fresh, its = False, 0
            while rn > tol:
                if its >= opts.max_iterations:
                    raise DynamicSolveError(
                        f"time step to t={t1:.4g} s did not converge in {its} Newton "
                        f"iterations (residual {rn:.3g} N, tolerance {tol:.3g} N)"
                    )
                its += 1
                if not factor.reusable:
                    try:
                        refresh(y)
                    except SingularMatrixError as exc:
                        raise DynamicSolveError(f"step to t={t1:.4g} s: {exc}") from exc
                    age, fresh = 0, True
                    r, _ = residual(y)
                    rn = float(np.linalg.norm(r))
                dx = -factor.solve(r.reshape(-1)).reshape(-1, 3)
                step = line_search(
                    residual, y, dx, r, lambda g: float(np.linalg.norm(g)), opts.line_search_steps
                )
                if step is None:
                    if fresh:
                        raise DynamicSolveError(
                            f"time step to t={t1:.4g} s: Newton made no progress "
                            f"(residual {rn:.3g} N)"
                        )
                    factor.reusable = False
                    continue
                a, r, rn_new = step
                factor.reusable = rn_new <= opts.reuse_ratio * rn
                fresh = False
                y, rn = y + a * dx, rn_new
            factor.reusable = True
            age += 1
            v = np.where(free, (y - x_start) / dt, 0.0)
            x, t = y, t1
            yield DynamicState(t=t, x=x, v=v, iterations=its, residual_norm=rn)
    finally:
        factor.release()
