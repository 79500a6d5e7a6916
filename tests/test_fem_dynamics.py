"""Implicit Euler dynamics: a damped run settles to the static equilibrium; streaming control."""

import threading

import numpy as np

from sim.fem.box import box_mesh, nodes_on_plane
from sim.fem.dynamics import DynamicsOptions, simulate
from sim.fem.loads import Loads
from sim.fem.model import FEModel
from sim.fem.static import NewtonOptions, solve_static


def _cantilever():
    mesh = box_mesh((8, 2, 2), (0.04, 0.01, 0.01))
    return FEModel.from_mesh(mesh.with_fixed(nodes_on_plane(mesh, 0, 0.0)))


def test_damped_dynamics_settles_to_the_static_solution():
    model = _cantilever()
    static = solve_static(model, options=NewtonOptions(rtol=1e-9))
    sag = np.abs(static.x - model.mesh.nodes).max()
    assert sag > 5e-3  # a large, nonlinear deflection
    states = list(simulate(model, duration=1.0))
    assert len(states) == 100
    np.testing.assert_allclose(states[-1].t, 1.0)
    np.testing.assert_allclose(states[-1].x, static.x, atol=1e-3 * sag)
    np.testing.assert_allclose(states[-1].v, 0.0, atol=1e-2 * sag / 1.0)  # m/s
    # fixed nodes never move
    fixed = model.mesh.fixed
    np.testing.assert_array_equal(states[-1].x[fixed], model.mesh.nodes[fixed])
    # the tip falls monotonically in this overdamped system
    tip = nodes_on_plane(model.mesh, 0, 0.04)
    z = np.array([s.x[tip, 2].mean() for s in states])
    assert np.all(np.diff(z[:30]) < 0)


def test_stream_stops_and_evaluates_time_dependent_loads():
    model = _cantilever()
    seen = []

    def loads(t):
        seen.append(t)
        return Loads(gravity_scale=min(1.0, t / 0.05))

    stop = threading.Event()
    states = []
    for state in simulate(model, loads, stop=stop, options=DynamicsOptions(dt=0.01)):
        states.append(state)
        if len(states) == 3:
            stop.set()
    assert len(states) == 3
    np.testing.assert_allclose(seen, [0.01, 0.02, 0.03])
    np.testing.assert_allclose([s.t for s in states], [0.01, 0.02, 0.03])
    # a consumer that simply stops iterating also ends the run
    stream = simulate(model, duration=None)
    first = next(stream)
    stream.close()
    assert first.t == 0.01


def test_adaptive_stepping_halves_a_failing_step_and_still_settles():
    """A step the plain stream cannot converge (too few Newton iterations for a large time
    step on a sudden load) is retried at half the step; the run still reaches the end time
    and the static solution."""
    import pytest

    from sim.fem.dynamics import DynamicSolveError, simulate_adaptive

    model = _cantilever()
    static = solve_static(model, options=NewtonOptions(rtol=1e-9))
    sag = np.abs(static.x - model.mesh.nodes).max()
    opts = DynamicsOptions(dt=0.25, max_iterations=4, rtol=1e-4)
    with pytest.raises(DynamicSolveError):
        list(simulate(model, duration=2.0, options=opts))
    states = list(simulate_adaptive(model, duration=2.0, options=opts, halvings=6))
    np.testing.assert_allclose(states[-1].t, 2.0)
    steps = np.diff([0.0] + [s.t for s in states])
    assert steps.min() < opts.dt  # it did halve
    assert np.all(steps <= opts.dt + 1e-12)
    np.testing.assert_allclose(states[-1].x, static.x, atol=2e-3 * sag)


def test_a_step_whose_newton_steps_stay_blocked_fails_early(monkeypatch):
    """Newton steps that the line search cuts below 1 % of their length (an element about
    to invert blocks the direction) end the time step after ``blocked_steps`` of them in a
    row, instead of crawling to ``max_iterations``; steps cut less do not count."""
    import pytest

    import sim.fem.dynamics as dyn

    def cut_to(fraction, calls):
        def search(residual, x, dx, r0, norm, steps, eta=0.9):
            calls.append(fraction)
            r, _ = residual(x + fraction * dx)
            return fraction, r, norm(r)

        return search

    model = _cantilever()
    opts = DynamicsOptions(dt=0.01, max_iterations=12)
    calls = []
    monkeypatch.setattr(dyn, "line_search", cut_to(0.005, calls))
    with pytest.raises(dyn.DynamicSolveError, match="stuck"):
        list(simulate(model, duration=0.01, options=opts))
    assert len(calls) == opts.blocked_steps == 4
    calls = []
    monkeypatch.setattr(dyn, "line_search", cut_to(0.02, calls))
    with pytest.raises(dyn.DynamicSolveError, match="did not converge in 12"):
        list(simulate(model, duration=0.01, options=opts))
    assert len(calls) == 12
    with pytest.raises(ValueError, match="blocked_steps"):
        DynamicsOptions(blocked_steps=0)


def test_an_indefinite_newton_matrix_is_shifted_and_the_motion_is_the_same(monkeypatch):
    """A column pushed along its axis at about ten times its Euler load buckles; with the
    large time step (M/dt² small) some time steps' Newton matrices are not positive definite.
    With ``shift_indefinite`` each of them is shifted until Cholesky succeeds, so every
    factorisation the steps use is a Cholesky one; the matrix only steers the iterations,
    so the motion matches the unshifted run (whose indefinite matrices are factorised by
    LDLᵀ) to the steps' tolerance."""
    from sim.fem import linear
    from sim.fem.loads import ConstantForces

    mesh = box_mesh((10, 1, 1), (0.05, 0.005, 0.005))
    mesh = mesh.with_fixed(nodes_on_plane(mesh, 0, 0.0))
    model = FEModel.from_mesh(mesh)
    end = nodes_on_plane(mesh, 0, 0.05)
    push = np.zeros((mesh.node_count, 3))
    push[end] = np.array([-3e-3, 0.0, 6e-5]) / len(end)  # N, with a small imperfection
    loads = Loads(gravity_scale=0.0, forces=(ConstantForces(push),))
    calls = []
    factorize = linear.SparseFactor.factorize

    def recorded(self, A, symmetric=None, definite=None):
        try:
            factorize(self, A, symmetric, definite)
        except linear.NotPositiveDefiniteError:
            calls.append((definite, False))
            raise
        calls.append((definite, True))

    monkeypatch.setattr(linear.SparseFactor, "factorize", recorded)
    runs = {}
    for shift in (True, False):
        calls.clear()
        opts = DynamicsOptions(dt=0.1, shift_indefinite=shift)
        runs[shift] = list(simulate(model, loads, duration=2.0, options=opts))
        if shift:
            assert (True, False) in calls  # some Newton matrices were indefinite
            assert all(definite for definite, ok in calls if ok)  # only Cholesky ones used
    travel = np.abs(runs[False][-1].x - mesh.nodes).max()
    assert travel > 0.03  # it buckled: the tip moved by centimetres
    for a, b in zip(runs[True], runs[False], strict=True):
        np.testing.assert_allclose(a.x, b.x, atol=1e-2 * travel)


def test_stop_ends_the_stream_within_a_step():
    """A stop set while a step iterates ends the stream at its next Newton iteration,
    without yielding the unfinished step (a hard suture step can take tens of seconds)."""
    from sim.fem.dynamics import simulate_adaptive

    model = _cantilever()
    tip = nodes_on_plane(model.mesh, 0, 0.04)
    stop = threading.Event()
    step_time, stopped_in = [], []

    class TipLoad:
        """A downward tip force that sets ``stop`` at its third evaluation in the third step."""

        def __init__(self):
            self.calls = 0

        def forces(self, x):
            if abs(step_time[-1] - 0.03) < 1e-9:
                self.calls += 1
                if self.calls == 3:
                    stop.set()
                    stopped_in.append(step_time[-1])
            f = np.zeros_like(x)
            f[tip, 2] = -0.05
            return f, None

    for run in (simulate, simulate_adaptive):
        stop.clear()
        step_time.clear()
        stopped_in.clear()
        term = TipLoad()

        def loads(t, term=term):
            step_time.append(t)
            return Loads(forces=(term,))

        states = list(run(model, loads, duration=0.1, stop=stop, options=DynamicsOptions(dt=0.01)))
        assert stopped_in == [0.03]
        np.testing.assert_allclose([s.t for s in states], [0.01, 0.02])  # not the third
