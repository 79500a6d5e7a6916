"""Inverse simulation of the muscle-driven tongue models (:mod:`sim.muscles.model`).

:class:`TongueTracking` puts a :class:`~sim.muscles.model.TongueModel` behind the
:class:`~sim.inverse.tracking.TrackedModel` interface. Controls are groups (``GGP``: both
bundles with one excitation) or bundles (``GGP_L``); no bundle may belong to two controls, so
bundle excitations are ``u = C a`` with a 0/1 matrix C (B, m).

Sensitivities at an equilibrium x: R(x, u) = f_int(x, u) - f_applied(x, u) = 0, so
dx/du_b = K^-1 g_b with g_b = d f_applied / d u_b - d f_int / d u_b, the force one unit of
excitation of bundle b adds, made of three parts, each exact:

- element muscles: the Blemker active stress is linear in u, so the fibre entries' nodal
  forces per unit excitation (:func:`sim.fem.assembly.fibre_force_matrix`), summed per bundle;
- string muscles: segment tensions are linear in u (``BoundStrings.unit_forces``);
- activation stiffening: the Mooney-Rivlin and bulk stresses are linear in each element's
  stiffness scale s_e = 1 + 9 clip(a_e, 0, 1), so the internal force changes by
  f_int(x; s + 9 m_b) - f_int(x; s) per unit u_b (m_b: the elements of bundle b whose summed
  excitation is below 1); no finite-difference error. An element's forces depend on its own
  scale alone, so two element-force evaluations (every such element at s and at s + 9) give
  each element's change, summed per bundle (not one evaluation of the mesh per bundle).

The tracked points are few (one tip, or two lateral points) and the controls many (21
bundles), so H = E K^-1 G C is formed by the adjoint: one solve with the tangent at the
solution for the 3P columns of E^T (K is symmetric; K^-T otherwise), then H = (K^-T E^T)^T G C.
At 16 mm^3 that is 3 right-hand sides instead of 21 per forward solve. A response computes
them only when the iteration first asks (:class:`~sim.inverse.tracking.Response`), so the
last response and rejected trials cost none, and the adjoint is solved to
:data:`SENSITIVITY_RTOL`.

The next forward solve starts from the last equilibrium. (Starting it from the linear
prediction x + (dx/da) (a_new - a) was tried and is worse: activation stiffening makes the
response far from linear at small excitations, and a poor prediction can leave Newton
failing where the last equilibrium converges.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sim.hexmesh import EmbeddedPoints
from sim.inverse.tracking import (
    ForwardSolveError,
    InverseError,
    InverseOptions,
    InverseResult,
    Response,
    solve_inverse,
)

SENSITIVITY_RTOL = 1e-6
"""Relative residual of the adjoint solve K^-T E^T: the Gauss-Newton model needs dy/da to a
few digits, not to the 1e-10 of a default tangent solve, and to 1e-6 the refinement with
Newton's last factorisation mostly gets there without factorising the tangent anew."""


def trial_newton_options():
    """Newton settings for the forward solves of an inverse simulation: they start from a
    nearby equilibrium, so a solve that needs more than one halving of the load step is
    given up early (the inverse step is then shortened) instead of ramping down to 1/256 of
    the load, which can take hundreds of Newton iterations on the way to a failure."""
    from sim.fem.static import NewtonOptions

    return NewtonOptions(max_iterations=20, min_load_step=0.5)


def control_matrix(bundle_names: Sequence[str], controls: Sequence[str]) -> np.ndarray:
    """(B, m) 0/1: which bundles each control drives. Raises :class:`InverseError` for an
    unknown name, a repeated name, or two controls that share a bundle."""
    from sim.muscles.model import bundle_group

    groups = {bundle_group(b) for b in bundle_names}
    C = np.zeros((len(bundle_names), len(controls)))
    for j, name in enumerate(controls):
        hit = [i for i, b in enumerate(bundle_names) if b == name or bundle_group(b) == name]
        if not hit:
            raise InverseError(
                f"unknown muscle {name!r}; use a group ({', '.join(sorted(groups))}) or a bundle "
                f"({', '.join(bundle_names)})"
            )
        C[hit, j] = 1.0
    if len(set(controls)) != len(controls):
        raise InverseError(f"a muscle is named twice in {list(controls)}")
    shared = np.flatnonzero(C.sum(axis=1) > 1)
    if shared.size:
        raise InverseError(
            f"bundle {bundle_names[shared[0]]} belongs to two of the controls {list(controls)}; "
            "name a group or its bundles, not both"
        )
    return C


@dataclass(frozen=True)
class TrackingState:
    """An equilibrium ``x`` (N, 3) m at controls ``a`` (m,): the next forward solve's start."""

    a: np.ndarray
    x: np.ndarray


@dataclass(frozen=True)
class TongueTracking:
    """A tongue model seen through tracked points ``points`` (embedded in ``model.mesh``),
    driven by ``controls`` (groups or bundles; see the module docstring).

    ``start``: positions (N, 3) to start the first forward solve from (e.g. the passive
    equilibrium; default: rest). ``gravity``: as in :func:`sim.muscles.model.simulate_static`.
    ``newton``: :class:`sim.fem.static.NewtonOptions` of the forward solves (default
    :func:`trial_newton_options`).
    """

    model: object
    points: EmbeddedPoints
    controls: tuple[str, ...]
    gravity: bool = True
    start: np.ndarray | None = None
    newton: object = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "controls", tuple(self.controls))
        C = control_matrix(self.model.bundle_names, self.controls)
        C.setflags(write=False)
        object.__setattr__(self, "_C", C)
        if self.newton is None:
            object.__setattr__(self, "newton", trial_newton_options())

    @property
    def control_matrix(self) -> np.ndarray:
        return self._C

    def bundle_excitation(self, a: np.ndarray) -> np.ndarray:
        """(B,) bundle excitations for controls ``a`` (m,)."""
        return np.clip(self._C @ np.asarray(a, dtype=float), 0.0, 1.0)

    def tracked(self, x: np.ndarray) -> np.ndarray:
        """(P, 3) tracked point positions for nodal positions ``x`` (N, 3)."""
        return self.points.positions(self.model.mesh.hexes, x)

    def solve(self, a: np.ndarray, start: np.ndarray | None):
        """The forward equilibrium (a :class:`~sim.muscles.model.MuscleResult`) at controls
        ``a``; raises :class:`ForwardSolveError` when there is none."""
        from sim.muscles.model import MuscleSolveError, simulate_static

        u = self.bundle_excitation(a)
        excitations = dict(zip(self.model.bundle_names, u.tolist(), strict=True))
        try:
            return simulate_static(
                self.model,
                excitations,
                gravity=self.gravity,
                start=start,
                options=self.newton,
                keep_factor=True,  # the sensitivities refine with Newton's last factorisation
            )
        except MuscleSolveError as exc:
            raise ForwardSolveError(str(exc)) from exc

    def force_per_excitation(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(3N, B) float, N: g_b, the net nodal force one unit of excitation of each bundle
        adds at positions ``x`` and bundle excitations ``u`` (module docstring)."""
        from sim.fem.assembly import Evaluator, element_force_matrix, fibre_force_matrix
        from sim.muscles.model import fe_model

        model = self.model
        B = len(model.bundle_names)
        n = 3 * model.mesh.node_count
        fe = fe_model(model, u, self.gravity)
        G = np.zeros((n, B))
        fibres = model.fibres
        if len(fibres):
            per_entry = Evaluator(fe).fibre_force_per_excitation(x)
            entries = fibre_force_matrix(fe, per_entry)  # (3N, M)
            to_bundle = np.zeros((len(fibres), B))
            to_bundle[np.arange(len(fibres)), fibres.bundle] = 1.0
            G += np.asarray(entries @ to_bundle)
        strings = model.strings
        if len(strings.strings.segments):
            G += strings.unit_forces(x).reshape(B, n).T
        if model.activation_stiffening:
            from sim.muscles.model import STIFFENING_FACTOR

            summed = model.members.astype(float) @ u
            below = summed < 1.0
            stiffening = model.members & below[:, None]  # (E, B): where u_b raises s_e
            if stiffening.any():
                # an element's forces depend on its own scale alone, so one evaluation with
                # every such element 9 stiffer gives each element's change, then summed per
                # bundle (instead of one evaluation of the whole mesh per bundle)
                stiffer = fe.with_stiffness_scale(fe.scale + STIFFENING_FACTOR * below)
                change = Evaluator(stiffer).element_forces(x) - Evaluator(fe).element_forces(x)
                every = np.arange(model.mesh.element_count)
                G -= np.asarray(element_force_matrix(model.mesh, every, change) @ stiffening)
        return G

    def respond(self, excitation: np.ndarray, start: TrackingState | None = None) -> Response:
        a = np.clip(np.asarray(excitation, dtype=float), 0.0, 1.0)
        result = self.solve(a, self.start if start is None else start.x)
        x = result.x

        def sensitivities() -> np.ndarray:  # on first use only (see Response)
            try:
                G = self.force_per_excitation(x, self.bundle_excitation(a)) @ self._C  # (3N, m)
                E = self._tracking_rows()  # (3P, 3N): y = E x
                adjoint = result.static.solve_tangent(  # (3N, 3P)
                    E.T.toarray(), transpose=True, rtol=SENSITIVITY_RTOL
                )
            finally:
                result.static.tangent.release()
            return (adjoint.T @ G).reshape(len(self.points), 3, len(self.controls))

        return Response(self.tracked(x), sensitivities, TrackingState(a, x))

    def _tracking_rows(self):
        """(3P, 3N) sparse E with the tracked points' coordinates y = E x (DOF 3n + d)."""
        import scipy.sparse as sp

        weights = self.points.weights  # (P, 8)
        nodes = self.points.node_indices(self.model.mesh.hexes)  # (P, 8)
        p, k = weights.shape
        d = np.arange(3)
        rows = np.broadcast_to((3 * np.arange(p))[:, None, None] + d, (p, k, 3))
        cols = 3 * nodes[:, :, None] + d
        vals = np.broadcast_to(weights[:, :, None], (p, k, 3))
        n = 3 * self.model.mesh.node_count
        return sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * p, n))


def default_controls(model) -> tuple[str, ...]:
    """Every bundle of ``model`` (the reference layout has 21: 10 paired groups and SL)."""
    return tuple(model.bundle_names)


def tongue_inverse(
    model,
    target: np.ndarray,
    *,
    points: EmbeddedPoints | None = None,
    muscles: Sequence[str] | None = None,
    gravity: bool = True,
    start: np.ndarray | None = None,
    initial: Mapping[str, float] | None = None,
    options: InverseOptions | None = None,
    newton=None,
) -> InverseResult:
    """Excitations of ``muscles`` (groups or bundles; default every bundle) that bring the
    tracked ``points`` (default: the model's tongue tip) to ``target`` (P, 3) m.

    ``start``: positions to begin the first forward solve from (e.g. the passive
    equilibrium). ``initial``: starting control values by name (default zero). ``newton``:
    :class:`sim.fem.static.NewtonOptions` of the forward solves (default
    :func:`trial_newton_options`; a muscle that moves the tip tens of millimetres needs a
    finer load ramp). The result's ``state`` is the final :class:`TrackingState`
    (``state.x``: the equilibrium).
    """
    tracking = TongueTracking(
        model,
        model.tip if points is None else points,
        tuple(muscles) if muscles is not None else default_controls(model),
        gravity,
        start,
        newton,
    )
    a0 = None
    if initial is not None:
        unknown = set(initial) - set(tracking.controls)
        if unknown:
            raise InverseError(f"initial values for muscles that are not controlled: {unknown}")
        a0 = np.array([float(initial.get(c, 0.0)) for c in tracking.controls])
    return solve_inverse(tracking, target, initial=a0, options=options)


def forward_tracked(
    model,
    excitations: Mapping[str, float],
    *,
    points: EmbeddedPoints | None = None,
    gravity: bool = True,
    start: np.ndarray | None = None,
) -> np.ndarray:
    """(P, 3) m: the tracked points (default: the tip) at the forward equilibrium under
    ``excitations`` (a target that inverse simulation can reach)."""
    from sim.muscles.model import simulate_static

    pts = model.tip if points is None else points
    x = simulate_static(model, excitations, gravity=gravity, start=start).x
    return pts.positions(model.mesh.hexes, x)
