"""Static equilibrium against closed forms, incompressibility, refinement and sensitivities."""

import numpy as np
import pytest

from sim.fem.assembly import fibre_force_matrix, fibre_force_per_excitation
from sim.fem.box import box_mesh, nodes_on_plane
from sim.fem.loads import ConstantForces, DofSprings, Loads
from sim.fem.material import MooneyRivlin
from sim.fem.model import FEModel, FibreEntries
from sim.fem.static import NewtonOptions, StaticSolveError, solve_static

STIFF = MooneyRivlin(c10=1037.0 * 20, c20=486.0 * 20)


def _face_forces(mesh, axis, value, traction):
    """Consistent nodal forces (N, 3) of a uniform traction vector on a box face."""
    quads = mesh.boundary_quads()
    on = np.all(np.abs(mesh.nodes[quads, axis] - value) < 1e-9, axis=1)
    f = np.zeros((mesh.node_count, 3))
    for q in quads[on]:
        p = mesh.nodes[q]
        area = np.linalg.norm(np.cross(p[1] - p[0], p[3] - p[0]))
        f[q] += traction * area / 4.0
    return f


def test_uniaxial_stretch_matches_mooney_rivlin_closed_form():
    L, W = 0.02, 0.01
    mesh = box_mesh((2, 2, 2), (L, W, W))
    law = MooneyRivlin(bulk_modulus=1e4 * 1037.0)
    lam = 1.4
    i1 = lam**2 + 2.0 / lam
    w1 = law.c10 + 2.0 * law.c20 * (i1 - 3.0)
    nominal = 2.0 * (lam**2 - 1.0 / lam) * w1 / lam  # P11 = sigma11 / lambda, Pa
    # symmetry planes x=0, y=0, z=0 as stiff DOF springs; traction on x=L
    dofs = np.concatenate([3 * nodes_on_plane(mesh, a, 0.0) + a for a in range(3)])
    springs = DofSprings(dofs, mesh.nodes.reshape(-1)[dofs], 1e7)
    traction = ConstantForces(_face_forces(mesh, 0, L, np.array([nominal, 0.0, 0.0])))
    model = FEModel.from_mesh(mesh, material=law)
    res = solve_static(model, Loads(gravity_scale=0.0, forces=(springs, traction)))
    end = nodes_on_plane(mesh, 0, L)
    side = nodes_on_plane(mesh, 1, W)
    np.testing.assert_allclose(res.x[end, 0] / L, lam, rtol=0.01)
    np.testing.assert_allclose(res.x[side, 1] / W, lam**-0.5, rtol=0.01)
    # homogeneous: every element stretched alike
    np.testing.assert_allclose(res.volume_ratio, 1.0, atol=1e-3)


def _cantilever(counts, law=STIFF, size=(0.04, 0.01, 0.01)):
    mesh = box_mesh(counts, size)
    return FEModel.from_mesh(mesh.with_fixed(nodes_on_plane(mesh, 0, 0.0)), material=law)


def _tip_deflection(model, res):
    end = nodes_on_plane(model.mesh, 0, model.mesh.nodes[:, 0].max())
    return float(np.mean(res.x[end, 2] - model.mesh.nodes[end, 2]))


def test_transposed_tangent_solve_is_the_adjoint_of_a_non_symmetric_tangent():
    """With a non-symmetric load tangent (a linear force f = -C (x - X): springs to the rest
    positions plus a skew coupling), ``solve(·, transpose=True)`` applies K^-T:
    a·K^-1 b = (K^-T a)·b."""
    import scipy.sparse as sp

    model = _cantilever((4, 1, 1))
    n = 3 * model.mesh.node_count
    rest = model.mesh.nodes.reshape(-1)
    R = sp.random(n, n, density=0.01, random_state=1, format="csr")
    C = 20.0 * (sp.identity(n, format="csr") + 0.5 * (R - R.T))  # springs plus a skew part

    class Coupled:
        def forces(self, x):
            return (-(C @ (x.reshape(-1) - rest))).reshape(-1, 3), -C

    res = solve_static(model, Loads(forces=(Coupled(),)))
    rng = np.random.default_rng(2)
    a, b = rng.standard_normal((2, n))
    forward = res.solve_tangent(b)
    adjoint = res.solve_tangent(a, transpose=True)
    assert res.tangent._symmetric is False
    np.testing.assert_allclose(a @ forward, adjoint @ b, rtol=1e-8)
    assert not np.allclose(adjoint, res.solve_tangent(a))  # K^-T differs from K^-1 here


def test_volume_is_kept_as_bulk_modulus_grows_without_locking():
    base = _cantilever((8, 2, 2), law=MooneyRivlin(c10=1037.0 * 5, c20=486.0 * 5))
    soft = solve_static(base)
    hard_model = base.with_bulk_modulus(1000 * base.material.kappa)
    hard = solve_static(hard_model)
    change_soft = np.abs(soft.volume_ratio - 1).max()
    change_hard = np.abs(hard.volume_ratio - 1).max()
    assert change_soft > 1e-3
    assert change_hard < 0.01
    np.testing.assert_array_less(change_hard, 0.01 * change_soft)
    vol = hard_model.mesh.element_volumes(hard.x) / hard_model.mesh.element_volumes()
    np.testing.assert_allclose(vol, 1.0, atol=0.01)
    # no volumetric locking: the nearly incompressible beam still bends
    assert abs(_tip_deflection(hard_model, hard)) > 0.5 * abs(_tip_deflection(base, soft))


def test_cantilever_under_gravity_converges_under_refinement():
    tips = []
    for n in (1, 2, 4):
        model = _cantilever((4 * n, n, n))
        res = solve_static(model, options=NewtonOptions(rtol=1e-9))
        assert res.converged
        tips.append(_tip_deflection(model, res))
    tips = np.array(tips)
    assert np.all(tips < 0)  # sags under gravity (-z)
    d1, d2 = abs(tips[1] - tips[0]), abs(tips[2] - tips[1])
    assert d2 < 0.5 * d1, (tips, d1, d2)


def test_an_unloaded_solve_ends_at_rest_and_the_round_off_floor_spares_loaded_ones():
    """With no load the relative tolerance is nil; the residual of the stress-free mesh is
    round-off, which Newton cannot reduce. The floor roundoff_force bounds it, so the solve
    ends at once, at rest, for any stiffness; under gravity the floor stays under a tenth of
    the relative tolerance, so loaded solves converge as before."""
    from sim.fem.static import roundoff_force

    model = _cantilever((8, 2, 2), size=(0.04, 0.01, 0.01))
    free = int(model.discretization.free_dofs.sum())
    for stiffer in (1.0, 24.0, 1e4):
        m = model.with_stiffness_scale(np.full(model.mesh.element_count, stiffer))
        res = solve_static(m.with_gravity((0.0, 0.0, 0.0)))
        assert res.converged and res.iterations == 0
        np.testing.assert_array_equal(res.x, m.mesh.nodes)
        loaded = solve_static(m)
        assert loaded.iterations > 0 and loaded.residual_norms[-1] <= loaded.tolerance
        if stiffer <= 24.0:  # the tongue's range: fibrosis up to 24 times
            assert roundoff_force(m, free) < 0.1 * (loaded.tolerance - 1e-12)


def test_unreachable_equilibrium_raises():
    model = _cantilever((4, 1, 1), law=MooneyRivlin())
    with pytest.raises(StaticSolveError, match="did not converge"):
        solve_static(
            model.with_gravity((0.0, 0.0, -9.81e4)),
            options=NewtonOptions(max_iterations=5, min_load_step=0.2),
        )


def test_sensitivity_to_excitation_matches_finite_differences():
    model = _cantilever((4, 1, 1))
    E = model.mesh.element_count
    fib = FibreEntries(
        element=np.arange(E),
        direction=np.tile([1.0, 0.0, 0.0], (E, 1)),
        excitation=np.full(E, 0.3),
        sigma_max=np.full(E, 3e3),
    )
    # the top layer of fibres bends the beam up
    model = model.with_fibres(fib)
    res = solve_static(model, options=NewtonOptions(rtol=1e-10))
    G = fibre_force_matrix(model, fibre_force_per_excitation(model, res.x))
    dx = res.solve_tangent(G.toarray())  # (3N, M)
    # refined from Newton's last factorisation instead of a new one: the same solve
    kept = solve_static(model, options=NewtonOptions(rtol=1e-10), keep_factor=True)
    assert kept.tangent._nearby is not None
    np.testing.assert_allclose(
        kept.solve_tangent(G.toarray()), dx, rtol=1e-7, atol=1e-9 * np.abs(dx).max()
    )
    assert not kept.tangent._factors  # refinement was enough: nothing factorised anew
    kept.tangent.release()
    # the adjoint gives the same sensitivities of a few outputs y = E x: (K^-T E^T)^T G
    rows = np.random.default_rng(0).standard_normal((2, dx.shape[0]))
    adjoint = res.solve_tangent(rows.T, transpose=True)
    np.testing.assert_allclose(
        adjoint.T @ G.toarray(), rows @ dx, rtol=1e-7, atol=1e-9 * np.abs(rows @ dx).max()
    )
    h = 1e-4
    for k in (0, 3):
        u = fib.excitation.copy()
        u[k] += h
        xp = solve_static(model.with_excitation(u), x0=res.x, options=NewtonOptions(rtol=1e-11)).x
        u[k] -= 2 * h
        xm = solve_static(model.with_excitation(u), x0=res.x, options=NewtonOptions(rtol=1e-11)).x
        fd = (xp - xm).ravel() / (2 * h)
        np.testing.assert_allclose(dx[:, k], fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_bad_model_inputs_are_rejected():
    mesh = box_mesh((2, 1, 1), (0.02, 0.01, 0.01))
    with pytest.raises(ValueError, match="unit vectors"):
        FibreEntries([0], [[1.0, 1.0, 0.0]], [0.5], [1e5])
    with pytest.raises(ValueError, match="one value per element"):
        FEModel.from_mesh(mesh, stiffness_scale=np.ones(3))
    with pytest.raises(ValueError, match="out of range"):
        FEModel.from_mesh(mesh, fibres=FibreEntries([5], [[1.0, 0.0, 0.0]], [0.5], [1e5]))


def test_mixed_pressure_newton_reaches_the_displacement_formulations_equilibrium():
    """Iterating the element pressures (the default) changes the path, not the equilibrium:
    a nearly incompressible cantilever under gravity ends where the displacement
    formulation's Newton ends."""
    model = _cantilever((8, 2, 2)).with_gravity((0.0, 0.0, -9.81 * 5))
    mixed = solve_static(model, options=NewtonOptions(rtol=1e-9))
    plain = solve_static(model, options=NewtonOptions(rtol=1e-9, mixed=False))
    assert mixed.converged and plain.converged
    sag = np.abs(mixed.x - model.mesh.nodes).max()
    assert sag > 5e-3  # a large deflection, where the pressure's path matters
    np.testing.assert_allclose(mixed.x, plain.x, atol=1e-7 * sag)
    np.testing.assert_allclose(mixed.volume_ratio, plain.volume_ratio, atol=1e-9)
    np.testing.assert_allclose(mixed.volume_ratio, 1.0, atol=0.02)


def _contracting_cantilever(sigma_max=5e4):
    """A cantilever whose every element holds a fully excited fibre tilted from its axis:
    the active stress (50 C10) makes the tangent at rest indefinite."""
    mesh = box_mesh((8, 2, 2), (0.04, 0.01, 0.01))
    mesh = mesh.with_fixed(nodes_on_plane(mesh, 0, 0.0))
    e = mesh.element_count
    d = np.tile([1.0, 0.0, 0.3], (e, 1)) / np.hypot(1.0, 0.3)
    fibres = FibreEntries(
        element=np.arange(e), direction=d, excitation=np.ones(e), sigma_max=np.full(e, sigma_max)
    )
    law = MooneyRivlin(c10=1037.0, c20=486.0)
    return FEModel.from_mesh(mesh, material=law, fibres=fibres).with_gravity((0.0, 0.0, -9.81))


def test_local_stress_shift_reaches_the_diagonal_shifts_equilibrium():
    """The Newton matrix's shift only steers the iterations: shifting where the element
    stresses are (default) and along the whole diagonal end at the same equilibrium, from
    a rest state whose tangent is indefinite."""
    from sim.fem.assembly import Evaluator
    from sim.fem.equilibrium import EquilibriumSystem

    model = _contracting_cantilever()
    K, _ = EquilibriumSystem(Evaluator(model), Loads()).tangent(model.mesh.nodes)
    free = model.discretization.free_dofs
    assert np.linalg.eigvalsh(K.toarray()[np.ix_(free, free)]).min() < 0.0
    local = solve_static(model, options=NewtonOptions(rtol=1e-9))
    diagonal = solve_static(model, options=NewtonOptions(rtol=1e-9, local_shift=False))
    assert local.converged and diagonal.converged
    travel = np.abs(local.x - model.mesh.nodes).max()
    assert travel > 0.01  # the tip moves more than a centimetre
    np.testing.assert_allclose(local.x, diagonal.x, atol=1e-7 * travel)


def test_shift_falls_back_to_the_diagonal_where_no_stress_explains_the_indefiniteness():
    """A local shift that cannot make the matrix definite (here: zero) gives way to the
    diagonal shift, and the direction is still one of descent."""
    import scipy.sparse as sp

    from sim.fem.linear import SparseFactor
    from sim.fem.static import DIRECTION_RTOL, NewtonShift

    rng = np.random.default_rng(1)
    Q, _ = np.linalg.qr(rng.standard_normal((30, 30)))
    K = sp.csr_matrix(Q @ np.diag(np.linspace(-1.0, 10.0, 30)) @ Q.T)
    zero = sp.csr_matrix(K.shape)
    shift = NewtonShift(max_step=0.0, local=lambda: zero)
    rhs = rng.standard_normal(30)
    with SparseFactor() as factor:
        dx = shift.direction(factor, K, True, rhs)
    assert shift.local is None and shift.tau > 0.0
    assert dx @ rhs > 0.0  # descent for the energy whose gradient is -rhs
    # the direction solves the shifted system to the Newton directions' tolerance
    residual = (K + shift.tau * sp.diags(np.abs(K.diagonal()))) @ dx - rhs
    assert np.linalg.norm(residual) <= DIRECTION_RTOL * np.linalg.norm(rhs)


def test_shifted_newton_matrix_equals_the_sparse_sum_on_any_pattern():
    """K + τ D formed on K's own pattern (value arrays summed) equals SciPy's sparse sum,
    for the local shift on the same pattern, for one on another pattern, and for the
    diagonal shift (with a stored zero on K's diagonal, and with a row lacking one)."""
    import scipy.sparse as sp

    from sim.fem.static import NewtonShift

    rng = np.random.default_rng(2)
    A = sp.random(40, 40, density=0.2, random_state=3, format="csr")
    K = (A + A.T + sp.eye(40)).tocsr()
    diagonal = K.indices == np.repeat(np.arange(40), np.diff(K.indptr))
    K.data[diagonal] *= rng.choice([0.0, -2.0, 3.0], 40)
    same = sp.csr_matrix((rng.random(K.nnz), K.indices.copy(), K.indptr.copy()), shape=K.shape)
    other = sp.random(40, 40, density=0.1, random_state=4, format="csr")
    shift = NewtonShift(max_step=1.0)
    shift.tau = 0.7
    for D in (same, other):
        expected = (K + 0.7 * D).toarray()
        np.testing.assert_allclose(shift.matrix(K, D).toarray(), expected, rtol=1e-15)
    expected = K + sp.diags(0.7 * np.abs(K.diagonal()))
    np.testing.assert_allclose(shift.matrix(K).toarray(), expected.toarray(), rtol=1e-15)
    np.testing.assert_allclose(shift.matrix(K).toarray(), expected.toarray(), rtol=1e-15)  # kept
    no_diagonal = sp.csr_matrix(np.triu(np.ones((5, 5)), 1) + np.eye(5, k=-1))
    np.testing.assert_allclose(
        shift.matrix(no_diagonal).toarray(), no_diagonal.toarray(), rtol=1e-15
    )  # |diag| = 0: no shift, and the missing diagonal is no error
    shift.tau = 0.0
    assert shift.matrix(K) is K


def test_gain_ratio_is_exact_on_a_quadratic_energy_and_drives_the_shift():
    """Along a line the energy of a quadratic model is E(α) = s0 α + c α²/2, its slope
    s(α) = s0 + c α, so the trapezoid rule is exact: ρ = E(α) / (s0 (α - α²/2)), and ρ = 1
    exactly when the curvature is the shifted model's own (c = -s0). The shift then follows
    Nielsen's rule: a third at ρ >= 1, unchanged at 1/2, 1.512 times at 0.1, and 0 once
    below a tenth of the local floor."""
    from sim.fem.static import NewtonShift, gain_ratio

    rng = np.random.default_rng(3)
    for _ in range(20):
        s0, c, alpha = -rng.uniform(0.1, 10), rng.uniform(-5, 20), rng.uniform(0.05, 1.9)
        energy = s0 * alpha + 0.5 * c * alpha**2
        np.testing.assert_allclose(
            gain_ratio(alpha, s0, s0 + c * alpha), energy / (s0 * (alpha - 0.5 * alpha**2))
        )
        np.testing.assert_allclose(gain_ratio(alpha, s0, s0 - s0 * alpha), 1.0)
    assert gain_ratio(2.0, -1.0, 0.5) == float("inf")
    shift = NewtonShift(max_step=1.0, local=lambda: None)
    for gain, factor in ((1.0, 1 / 3), (5.0, 1 / 3), (0.5, 1.0), (0.1, 1.512)):
        shift.tau = 3.0
        shift.relax(gain)
        np.testing.assert_allclose(shift.tau, 3.0 * factor)
    shift.tau = 0.08  # a third of it is below a tenth of the floor (0.03)
    shift.relax(1.0)
    assert shift.tau == 0.0


def test_newton_from_a_factorisation_held_over_from_an_earlier_load_step():
    """A load step starts with the factorisation the last one left (its shift unknown to
    this step). A chord step with it, then the first fresh plain Newton matrix, which
    inexact Newton may not precondition with a factorisation of unknown shift: it is
    factorised, and the step converges to the solver's own equilibrium."""
    from sim.fem.assembly import Evaluator
    from sim.fem.equilibrium import EquilibriumSystem
    from sim.fem.linear import SparseFactor
    from sim.fem.static import newton

    model = _cantilever((8, 2, 2)).with_gravity((0.0, 0.0, -0.1))  # nearly linear: full steps
    reference = solve_static(model, options=NewtonOptions(rtol=1e-10))
    system = EquilibriumSystem(Evaluator(model), Loads())
    x0 = model.mesh.nodes.copy()
    with SparseFactor(symmetric=True) as factor:
        factor.factorize(system.tangent(x0, 0.5)[0])  # "the last load step's" at λ = 1/2
        factor.reusable = True
        norms = []
        x, ok, _ = newton(
            system, x0, 1.0, reference.tolerance, factor, NewtonOptions(reuse_ratio=0.0), norms
        )
        assert factor.factorizations >= 2  # the held one and at least one fresh
    assert ok
    np.testing.assert_allclose(x, reference.x, rtol=0, atol=1e-9)


def test_krylov_forcing_caps_and_never_oversolves():
    """The forcing term of an inexact Newton direction: min(0.1, ‖R‖/‖R₀‖) away from the
    solution; near it, never so small that the linear model's residual (forcing × ‖R‖) would
    fall below half the convergence tolerance (solving further buys nothing)."""
    from sim.fem.static import KRYLOV_FORCING, krylov_forcing

    tol = 1e-6
    np.testing.assert_allclose(krylov_forcing(5.0, 10.0, tol), KRYLOV_FORCING)  # far: capped
    np.testing.assert_allclose(krylov_forcing(1e-2, 10.0, tol), 1e-3)  # ‖R‖/‖R₀‖
    np.testing.assert_allclose(krylov_forcing(1e-5, 10.0, tol), 0.05)  # 0.5 tol/‖R‖
    for rn in np.geomspace(1e-6, 10.0, 50):
        eta = krylov_forcing(rn, 10.0, tol)
        assert 0.0 < eta <= KRYLOV_FORCING
        assert eta * rn >= 0.5 * tol * (1 - 1e-12) or eta == KRYLOV_FORCING
        assert eta >= min(KRYLOV_FORCING, rn / 10.0)  # only ever looser than before
