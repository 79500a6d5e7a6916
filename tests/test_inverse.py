"""Inverse simulation on a small synthetic forward model with the tongue's structure: a 3-D
spring lattice (geometrically nonlinear) moved by string muscles whose forces are
length-independent and linear in excitation, at static equilibrium by Newton."""

from itertools import product

import numpy as np
import pytest

from sim.inverse import (
    ForwardSolveError,
    InverseError,
    InverseOptions,
    Response,
    solve_inverse,
)

H = 0.01  # lattice spacing, m


class SpringLattice:
    """3x3x3 nodes, bottom layer fixed, springs between all nodes up to a body diagonal apart;
    string muscles pull a node towards a fixed anchor (or two nodes together) with force
    ``u * max_force``. Tracked point: the front top middle node ("tip")."""

    MUSCLES = {
        "FWD": ("tip", np.array([-4 * H, H, 2.5 * H]), 1.0),
        "BACK": ("tip", np.array([6 * H, H, 2 * H]), 1.0),
        "DOWN": ("tip", np.array([0.0, H, -3 * H]), 1.0),
        "LEFT": ("tip", np.array([0.5 * H, -4 * H, 2 * H]), 0.8),
        "RIGHT": ("tip", np.array([0.5 * H, 6 * H, 2 * H]), 0.8),
        "UP": ("tip", np.array([0.0, H, 7 * H]), 0.6),
    }

    def __init__(self, controls=("FWD", "DOWN", "LEFT"), stiffness=150.0):
        self.controls = tuple(controls)
        self.nodes = (
            np.array([[i, j, k] for k in range(3) for j in range(3) for i in range(3)], float) * H
        )
        self.free = np.flatnonzero(self.nodes[:, 2] > 0)
        self.tip = int(np.flatnonzero(np.all(np.isclose(self.nodes, [0, H, 2 * H]), axis=1))[0])
        d = np.linalg.norm(self.nodes[:, None] - self.nodes[None], axis=2)
        i, j = np.nonzero(np.triu((d > 0) & (d < np.sqrt(3) * H * 1.01)))
        self.springs = np.stack([i, j], axis=1)
        self.rest = d[i, j]
        self.k = stiffness
        self.solves = 0

    def _muscle_terms(self, x):
        """Per control: (gradient of |x_a - anchor| w.r.t. the tip (3,), Hessian (3, 3))."""
        out = []
        for name in self.controls:
            _, anchor, force = self.MUSCLES[name]
            v = x[self.tip] - anchor
            length = np.linalg.norm(v)
            n = v / length
            out.append((force * n, force / length * (np.eye(3) - np.outer(n, n))))
        return out

    def _residual_tangent(self, x, a):
        n = len(x)
        R = np.zeros((n, 3))
        K = np.zeros((n, 3, n, 3))
        v = x[self.springs[:, 0]] - x[self.springs[:, 1]]
        length = np.linalg.norm(v, axis=1)
        nv = v / length[:, None]
        f = self.k * (length - self.rest)[:, None] * nv
        np.add.at(R, self.springs[:, 0], f)
        np.add.at(R, self.springs[:, 1], -f)
        nn = nv[:, :, None] * nv[:, None, :]
        blocks = self.k * (nn + (1 - self.rest / length)[:, None, None] * (np.eye(3) - nn))
        for (p, q), b in zip(self.springs, blocks, strict=True):
            K[p, :, p] += b
            K[q, :, q] += b
            K[p, :, q] -= b
            K[q, :, p] -= b
        for u, (g, hess) in zip(a, self._muscle_terms(x), strict=True):
            R[self.tip] += u * g
            K[self.tip, :, self.tip] += u * hess
        dof = (self.free[:, None] * 3 + np.arange(3)).ravel()
        return R.reshape(-1)[dof], K.reshape(3 * n, 3 * n)[np.ix_(dof, dof)], dof

    def energy(self, x, a):
        v = x[self.springs[:, 0]] - x[self.springs[:, 1]]
        stretch = np.linalg.norm(v, axis=1) - self.rest
        muscles = sum(
            u * self.MUSCLES[name][2] * np.linalg.norm(x[self.tip] - self.MUSCLES[name][1])
            for u, name in zip(a, self.controls, strict=True)
        )
        return 0.5 * self.k * stretch @ stretch + muscles

    def equilibrium(self, a, start=None):
        """Newton with a backtracking line search on the energy."""
        x = self.nodes.copy() if start is None else start.copy()
        for _ in range(50):
            R, K, dof = self._residual_tangent(x, a)
            if np.linalg.norm(R) < 1e-11:
                return x
            step = np.linalg.solve(K, -R)
            e0, slope, t = self.energy(x, a), R @ step, 1.0
            while True:
                trial = x.copy()
                trial.reshape(-1)[dof] += t * step
                if self.energy(trial, a) <= e0 + 1e-4 * t * slope or t < 1e-3:
                    break
                t *= 0.5
            x = trial
        raise ForwardSolveError("spring lattice: Newton did not converge")

    def respond(self, excitation, start=None):
        self.solves += 1
        a = np.asarray(excitation, float)
        x = self.equilibrium(a, start)
        _, K, dof = self._residual_tangent(x, a)
        G = np.zeros((len(dof), len(a)))
        tip_dof = [list(dof).index(3 * self.tip + c) for c in range(3)]
        for c, (g, _) in enumerate(self._muscle_terms(x)):
            G[tip_dof, c] = g
        dx = -np.linalg.solve(K, G)
        return Response(x[[self.tip]], dx[tip_dof][None], x)

    def tip_at(self, a):
        return self.respond(np.asarray(a, float)).positions


def test_synthetic_sensitivities_match_finite_differences():
    model = SpringLattice(("FWD", "DOWN", "LEFT", "UP"))
    a = np.array([0.3, 0.5, 0.2, 0.4])
    S = model.respond(a).sensitivities[0]
    eps = 1e-6
    fd = np.stack(
        [(model.tip_at(a + eps * e) - model.tip_at(a - eps * e))[0] / (2 * eps) for e in np.eye(4)],
        axis=1,
    )
    np.testing.assert_allclose(S, fd, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("truth", [(0.3, 0.6, 0.2), (0.0, 0.9, 0.45), (1.0, 0.1, 0.7)])
def test_recovers_excitations_of_a_forward_solution(truth):
    model = SpringLattice(("FWD", "DOWN", "LEFT"))
    target = model.tip_at(truth)
    assert np.linalg.norm(target - model.nodes[model.tip]) > 3e-3  # a real displacement
    result = solve_inverse(model, target)
    assert result.reachable and result.status == "reached"
    assert result.residual <= 1e-4  # the default tolerance, well inside 0.5 mm
    np.testing.assert_allclose(list(result.excitations.values()), truth, atol=0.02)
    np.testing.assert_allclose(
        model.tip_at(list(result.excitations.values())), result.positions, atol=1e-12
    )
    assert result.iterations <= 15


def test_redundant_muscles_reach_the_target_with_little_effort():
    model = SpringLattice(tuple(SpringLattice.MUSCLES))
    truth = np.array([0.4, 0.3, 0.5, 0.2, 0.6, 0.3])  # antagonists co-contract
    target = model.tip_at(truth)
    result = solve_inverse(model, target)
    assert result.reachable
    a = np.array(list(result.excitations.values()))
    assert a @ a < truth @ truth  # regularisation removes the co-contraction


def test_bounds_are_always_respected():
    model = SpringLattice(tuple(SpringLattice.MUSCLES))
    rng = np.random.default_rng(3)
    rest = model.nodes[model.tip]
    for _ in range(6):
        target = rest + rng.normal(scale=0.012, size=3)
        result = solve_inverse(model, target[None], options=InverseOptions(max_iterations=12))
        a = np.array(list(result.excitations.values()))
        assert np.all(a >= 0.0) and np.all(a <= 1.0)
        np.testing.assert_allclose(model.tip_at(a), result.positions, atol=1e-12)


def test_unreachable_target_is_flagged_and_closest_configuration_returned():
    model = SpringLattice(("FWD", "DOWN"))
    target = model.nodes[model.tip] + np.array([-0.05, 0.0, -0.05])  # 7 cm away
    options = InverseOptions(max_iterations=40)
    result = solve_inverse(model, target[None], options=options)
    assert not result.reachable and result.status == "unreachable"
    assert result.iterations < options.max_iterations
    a = np.array(list(result.excitations.values()))
    np.testing.assert_allclose(a, [1.0, 1.0], atol=1e-9)  # both muscles saturate
    # no excitation on a grid of [0, 1]^2 gets closer
    grid = np.linspace(0, 1, 6)
    best = min(np.linalg.norm(model.tip_at(g) - target) for g in product(grid, grid))
    assert result.residual <= best + 1e-9


def test_partly_reachable_target_stops_at_the_bound_with_the_residual():
    model = SpringLattice(("FWD", "DOWN", "LEFT"))
    reach = model.tip_at([1.0, 0.5, 0.3])
    target = reach + (reach - model.nodes[model.tip]) * np.array([1.5, 0.0, 0.0])
    result = solve_inverse(model, target)
    assert not result.reachable
    assert result.excitations["FWD"] == pytest.approx(1.0)
    assert result.residual > 1e-3
    assert result.iterations < InverseOptions().max_iterations


def test_failed_forward_solves_are_rejected_steps_not_crashes():
    class Fragile(SpringLattice):
        def respond(self, excitation, start=None):
            if excitation[0] > 0.7:
                raise ForwardSolveError("unstable above 70 %")
            return super().respond(excitation, start)

    model = Fragile(("FWD", "DOWN", "LEFT"))
    target = SpringLattice(("FWD", "DOWN", "LEFT")).tip_at([0.9, 0.2, 0.2])
    result = solve_inverse(model, target, options=InverseOptions(max_iterations=20))
    assert result.excitations["FWD"] <= 0.7
    assert not result.reachable
    assert result.iterations <= 20


def test_sensitivities_are_computed_only_for_responses_the_iteration_goes_on_from():
    """A model may hand back its sensitivities as a function: the iteration calls it for the
    start and for each accepted trial it steps from, never for the final response, and the
    result is the same as with sensitivities computed up front."""

    class Lazy(SpringLattice):
        def respond(self, excitation, start=None):
            eager = super().respond(excitation, start)
            response = Response(eager.positions, lambda: self.count(eager), eager.state)
            self.responses.append(response)
            return response

        def count(self, eager):
            self.computed += 1
            return eager.sensitivities

    truth = (0.3, 0.6, 0.2)
    lazy = Lazy(("FWD", "DOWN", "LEFT"))
    lazy.responses, lazy.computed = [], 0
    target = SpringLattice(("FWD", "DOWN", "LEFT")).tip_at(truth)
    result = solve_inverse(lazy, target)
    eager = solve_inverse(SpringLattice(("FWD", "DOWN", "LEFT")), target)
    assert result.status == "reached" and result.iterations >= 2
    assert lazy.computed < len(lazy.responses)  # the final one at least was never asked
    assert callable(lazy.responses[-1]._sensitivities)
    np.testing.assert_allclose(
        list(result.excitations.values()), list(eager.excitations.values()), rtol=0, atol=0
    )


def test_bad_input_is_rejected():
    model = SpringLattice(("FWD",))
    with pytest.raises(InverseError, match="finite"):
        solve_inverse(model, np.array([[np.nan, 0, 0]]))
    with pytest.raises(InverseError, match="points"):
        solve_inverse(model, np.zeros((2, 3)))
    with pytest.raises(InverseError, match="initial"):
        solve_inverse(model, np.zeros((1, 3)), initial=np.zeros(3))
    with pytest.raises(InverseError, match="tolerance"):
        InverseOptions(tolerance=0.0)
