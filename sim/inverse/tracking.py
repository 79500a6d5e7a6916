"""Quasi-static inverse simulation: excitations in [0, 1] that bring tracked points to targets.

The tracking controller of ArtiSynth (Stavness et al. 2012) solves one bounded quadratic
program per time step. For a static target the same program is iterated to convergence, a
bounded Gauss-Newton method with Levenberg-Marquardt step control on the true nonlinear
residual:

    minimise   phi(a) = 1/2 sum_p |y_p(a) - y*_p|^2 / l^2  +  1/2 w |a|^2     over a in [0, 1]^m

where y(a) are the tracked points at quasi-static equilibrium under excitations a, l is a
length scale (1 mm: the tracking error is measured in millimetres) and w the L2 regularisation
weight, which picks the least-effort solution when the muscles are redundant. Each iteration
linearises y about the current equilibrium, y(a + d) ~ y(a) + H d, with H = dy/da from the
static tangent already factored (dx/da = -K^-1 dR/da), and solves

    minimise   1/2 |(y + H (a' - a) - y*) / l|^2 + 1/2 w |a'|^2 + 1/2 mu |a' - a|^2
    over a' in [0, 1]^m

with :func:`scipy.optimize.lsq_linear` (the mu term is ArtiSynth's damping term, here the
Levenberg-Marquardt parameter). The candidate is solved forward; it is accepted if phi fell,
and mu shrinks or grows with the ratio of actual to predicted decrease. Iterations stop when
every tracked point is within the tolerance (reached), when the linearised program predicts no
further decrease or accepted steps stop improving (stagnation: the target is out of reach and
the result is the closest reachable configuration), when the forward model has no
equilibrium even a small step further (the edge of its stable range), or at the iteration
limit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy.optimize import lsq_linear


class InverseError(ValueError):
    """Bad input to the inverse solver (shapes, bounds, options)."""


class ForwardSolveError(RuntimeError):
    """A forward model could not find the equilibrium for the excitations it was given."""

    code = "no_equilibrium"


class Response:
    """A forward model's quasi-static equilibrium seen through its tracked points.

    ``positions``: (P, 3) float, m. ``sensitivities``: (P, 3, m) float, m per unit excitation,
    d positions / d excitation at this equilibrium; a model may give instead a function of
    no arguments that computes them, called on first access (the iteration needs them only
    for the trials it accepts and goes on from, so a final or rejected trial costs no
    sensitivity solve). ``state``: opaque, handed back to the model as the start of the next
    solve (a warm start), or None.
    """

    __slots__ = ("positions", "state", "_sensitivities")

    def __init__(self, positions: np.ndarray, sensitivities, state: Any = None) -> None:
        self.positions = positions
        self.state = state
        self._sensitivities = sensitivities

    @property
    def sensitivities(self) -> np.ndarray:
        if callable(self._sensitivities):
            self._sensitivities = np.asarray(self._sensitivities(), dtype=float)
        return self._sensitivities


class TrackedModel(Protocol):
    """A quasi-static forward model with ``controls`` (names of its m excitations) and
    ``respond(excitation (m,) in [0, 1], start) -> Response``, which raises
    :class:`ForwardSolveError` when it finds no equilibrium."""

    controls: tuple[str, ...]

    def respond(self, excitation: np.ndarray, start: Any = None) -> Response: ...


@dataclass(frozen=True)
class InverseOptions:
    """``tolerance``: m, a target counts as reached when every tracked point is this close.
    ``regularization``: w, per unit excitation squared, relative to a tracking error of
    ``length_scale`` (m). ``max_iterations``: forward solves after the first.
    ``min_relative_decrease``: an accepted step that lowers phi by less than this fraction
    counts as stagnant; two in a row stop the iteration. ``min_failed_step``: when the
    forward model finds no equilibrium for a trial that changes no excitation by more than
    this, the current excitations are at the edge of the model's stable range and the
    iteration stops there (status ``"unstable beyond"``)."""

    tolerance: float = 1e-4
    regularization: float = 1e-3
    length_scale: float = 1e-3
    max_iterations: int = 30
    min_relative_decrease: float = 1e-3
    initial_damping: float = 1e-3
    min_failed_step: float = 0.02

    def __post_init__(self) -> None:
        for name in ("tolerance", "length_scale", "initial_damping", "min_failed_step"):
            if not getattr(self, name) > 0:
                raise InverseError(f"inverse option {name} must be positive")
        if not self.regularization >= 0:
            raise InverseError("inverse option regularization must be >= 0")
        if self.max_iterations < 1:
            raise InverseError("inverse option max_iterations must be at least 1")


@dataclass(frozen=True)
class InverseResult:
    """The outcome of an inverse simulation (m, SI).

    ``excitations``: control name -> value in [0, 1]. ``positions``: (P, 3) tracked points at
    the final equilibrium; ``target``: (P, 3). ``residual``: the largest distance of a tracked
    point from its target, m. ``reachable``: ``residual <= tolerance``. ``status``:
    ``"reached"``, ``"unreachable"`` (stagnated: the closest reachable configuration found),
    ``"unstable beyond"`` (the forward model has no equilibrium just past the result, which is
    the closest stable configuration found) or ``"iteration limit"``. ``iterations``: forward
    solves after the first; ``seconds``: wall time. ``state``: the forward model's final
    state (for display), not serialised.
    """

    excitations: dict[str, float]
    positions: np.ndarray
    target: np.ndarray
    residual: float
    reachable: bool
    status: str
    iterations: int
    seconds: float
    state: Any = None

    @property
    def distances(self) -> np.ndarray:
        """(P,) float: distance of each tracked point from its target, m."""
        return np.linalg.norm(self.positions - self.target, axis=1)

    def to_json(self) -> dict:
        """Millimetres at the edge: a JSON-ready summary."""
        return {
            "excitations": {k: float(v) for k, v in self.excitations.items()},
            "tracked_positions_mm": (self.positions * 1e3).tolist(),
            "target_mm": (self.target * 1e3).tolist(),
            "residual_mm": self.residual * 1e3,
            "reachable": self.reachable,
            "status": self.status,
            "iterations": self.iterations,
            "seconds": self.seconds,
        }


def _objective(positions: np.ndarray, target: np.ndarray, a: np.ndarray, o: InverseOptions):
    r = (positions - target) / o.length_scale
    return 0.5 * float(np.sum(r * r)) + 0.5 * o.regularization * float(a @ a)


def _bounded_step(
    response: Response, target: np.ndarray, a: np.ndarray, mu: float, o: InverseOptions
) -> tuple[np.ndarray, float]:
    """The minimiser a' in [0, 1]^m of the linearised program and the decrease of phi that the
    linearisation predicts (without the damping term)."""
    m = a.size
    H = response.sensitivities.reshape(-1, m) / o.length_scale
    r0 = (target - response.positions).ravel() / o.length_scale
    eye = np.eye(m)
    A = np.vstack([H, np.sqrt(o.regularization) * eye, np.sqrt(mu) * eye])
    b = np.concatenate([r0 + H @ a, np.zeros(m), np.sqrt(mu) * a])
    new = np.clip(lsq_linear(A, b, bounds=(0.0, 1.0), method="bvls").x, 0.0, 1.0)
    lin = r0 - H @ (new - a)
    predicted_phi = 0.5 * float(lin @ lin) + 0.5 * o.regularization * float(new @ new)
    current_phi = 0.5 * float(r0 @ r0) + 0.5 * o.regularization * float(a @ a)
    return new, current_phi - predicted_phi


def solve_inverse(
    model: TrackedModel,
    target: np.ndarray,
    *,
    initial: np.ndarray | None = None,
    options: InverseOptions | None = None,
) -> InverseResult:
    """Excitations of ``model.controls`` in [0, 1] that bring the tracked points to ``target``
    ((P, 3) m) at equilibrium; see the module docstring for the method.

    ``initial``: (m,) starting excitations (default zero). Raises :class:`InverseError` for a
    target of the wrong shape or non-finite values; :class:`ForwardSolveError` only if the
    forward model fails at the starting excitations.
    """
    o = options or InverseOptions()
    start_time = time.perf_counter()
    m = len(model.controls)
    if m == 0:
        raise InverseError("choose at least one muscle to control")
    target = np.atleast_2d(np.asarray(target, dtype=float))
    if target.ndim != 2 or target.shape[1] != 3 or not np.all(np.isfinite(target)):
        raise InverseError(f"target must be a finite (P, 3) array in m, got shape {target.shape}")
    a = np.zeros(m) if initial is None else np.asarray(initial, dtype=float).copy()
    if a.shape != (m,) or not np.all(np.isfinite(a)):
        raise InverseError(f"initial excitations must be {m} finite values")
    a = np.clip(a, 0.0, 1.0)

    response = model.respond(a, None)
    if response.positions.shape != target.shape:
        raise InverseError(
            f"target has {len(target)} points but the model tracks {len(response.positions)}"
        )
    phi = _objective(response.positions, target, a, o)
    H0 = response.sensitivities.reshape(-1, m) / o.length_scale
    mu = o.initial_damping * max(float(np.max(np.sum(H0 * H0, axis=0))), 1.0)
    iterations = 0
    stagnant = 0
    status = "iteration limit"
    while True:
        residual = float(np.max(np.linalg.norm(response.positions - target, axis=1)))
        if residual <= o.tolerance:
            status = "reached"
            break
        if iterations >= o.max_iterations:
            break
        candidate, predicted = _bounded_step(response, target, a, mu, o)
        if predicted <= 1e-9 * max(phi, 1e-12) or np.max(np.abs(candidate - a)) < 1e-7:
            status = "unreachable"
            break
        iterations += 1
        try:
            trial = model.respond(candidate, response.state)
        except ForwardSolveError:
            if np.max(np.abs(candidate - a)) <= o.min_failed_step:
                status = "unstable beyond"
                break
            mu *= 10.0
            continue
        trial_phi = _objective(trial.positions, target, candidate, o)
        actual = phi - trial_phi
        if actual <= 0.0:
            mu *= 4.0
            continue
        ratio = actual / predicted
        mu *= 1.0 / 3.0 if ratio > 0.75 else (1.0 if ratio > 0.25 else 2.0)
        stagnant = stagnant + 1 if actual < o.min_relative_decrease * phi else 0
        a, response, phi = candidate, trial, trial_phi
        if stagnant >= 2:
            residual = float(np.max(np.linalg.norm(response.positions - target, axis=1)))
            status = "reached" if residual <= o.tolerance else "unreachable"
            break

    residual = float(np.max(np.linalg.norm(response.positions - target, axis=1)))
    return InverseResult(
        excitations={name: float(v) for name, v in zip(model.controls, a, strict=True)},
        positions=response.positions.copy(),
        target=target.copy(),
        residual=residual,
        reachable=residual <= o.tolerance,
        status=status,
        iterations=iterations,
        seconds=time.perf_counter() - start_time,
        state=response.state,
    )
