"""Forward simulation of every muscle on the reference (740 hexes) and 141 mm^3 voxel models."""

import numpy as np
import pytest

from sim.fem.assembly import Evaluator
from sim.fem.equilibrium import EquilibriumSystem
from sim.fem.linear import SparseFactor
from sim.fem.loads import Loads
from sim.fem.material import blemker_stress
from sim.fem.static import NewtonOptions, solve_static
from sim.muscles.model import (
    ExcitationError,
    MuscleSolveError,
    fe_model,
    reference_model,
    simulate_static,
    voxel_model,
)

MM3 = 1e-9
MM = 1e-3


@pytest.fixture(scope="module", params=["reference", "voxel"])
def model(request):
    return reference_model() if request.param == "reference" else voxel_model(141 * MM3)


def tip_shift(model, excitations, gravity=False):
    res = simulate_static(model, excitations, gravity=gravity)
    assert res.converged
    return (res.tip - model.tip_position(model.mesh.nodes)) / MM


# Expected tip motion (mm, model frame: +x back, +z up) of each group at 20 % without gravity,
# robust in both models. GGP/GGM protrude, GGA pulls the tip down, STY and HG retract, SL
# retracts and curls the tip up, IL retracts and pulls it down, TRANS elongates (protrudes),
# VERT flattens (tip down). GH and MH barely move the tip (the paper leaves them out).
EXPECTED = {
    "GGP": lambda d: d[0] < -1.0,
    "GGM": lambda d: d[0] < -1.0,
    "GGA": lambda d: d[2] < -1.0,
    "STY": lambda d: d[0] > 1.0,
    "HG": lambda d: d[0] > 1.0,
    "SL": lambda d: d[0] > 1.0 and d[2] > 1.0,
    "IL": lambda d: d[0] > 1.0 and d[2] < -1.0,
    "TRANS": lambda d: d[0] < -0.5,
    "VERT": lambda d: d[2] < -0.5,
}


@pytest.mark.parametrize("group", sorted(EXPECTED))
def test_each_muscle_moves_the_tip_as_expected(model, group):
    d = tip_shift(model, {group: 0.2})
    assert EXPECTED[group](d), f"{model.kind} {group}: tip moved {d.round(2)} mm"
    assert abs(d[1]) < 0.25 * np.linalg.norm(d)  # bilateral: hardly any sideways motion


def test_styloglossus_elevates_the_reference_tip():
    d = tip_shift(reference_model(), {"STY": 0.5})
    assert d[0] > 10 and d[2] > 1, d


@pytest.mark.parametrize("group", ["HG", "GGP", "TRANS", "STY"])
def test_left_and_right_are_mirror_images(model, group):
    left = tip_shift(model, {f"{group}_L": 0.3})
    right = tip_shift(model, {f"{group}_R": 0.3})
    mirrored = right * [1, -1, 1]
    scale = np.linalg.norm(left)
    assert scale > 0.5
    # the reference mesh is symmetric to 4 µm, the voxel mesh exactly (its surface is made
    # symmetric), so the two solves agree to the solver's tolerance (about 1e-5 of the
    # motion; it was 6 % for the voxel model's STY before)
    np.testing.assert_allclose(left, mirrored, atol=1e-4 * scale)
    if abs(left[1]) > 0.2 * scale:
        assert np.sign(left[1]) == -np.sign(right[1])


def test_zero_excitation_is_the_passive_solution(model):
    passive = solve_static(fe_model(model, np.zeros(len(model.bundle_names)), True))
    for exc in ({}, {"GGP": 0.0, "STY_L": 0.0}):
        res = simulate_static(model, exc)
        np.testing.assert_allclose(res.x, passive.x, atol=1e-12)
    # neither the strings nor the element fibres (active-only Blemker law, P1 = 0) carry a
    # passive stress, so at rest both models are the plain tissue model under gravity
    from sim.fem.model import FEModel

    plain = solve_static(FEModel.from_mesh(model.mesh))
    np.testing.assert_allclose(passive.x, plain.x, atol=1e-10)
    if model.kind == "voxel":
        # Blemker's passive fibre stress (P1 = 0.05) would stiffen the tissue: less sag
        fibres = fe_model(model, np.zeros(len(model.bundle_names)), True).fibres
        stiff = solve_static(FEModel.from_mesh(model.mesh, fibres=fibres))  # default P1

        def sag(x):
            return float(np.max(model.mesh.nodes[:, 2] - x[:, 2]))

        assert model.fibre_law.p1 == 0.0
        assert sag(stiff.x) < 0.95 * sag(passive.x)


def test_bad_excitations_raise_before_solving(model):
    with pytest.raises(ExcitationError, match="unknown muscle"):
        simulate_static(model, {"TONGUE": 0.1})
    with pytest.raises(ExcitationError, match=r"\[0, 1\]"):
        simulate_static(model, {"GGP": 2})


def newton_ratios(model, excitations, steps=3):
    """Plain Newton from a perturbed equilibrium with the full tangent (fibres, string
    muscles, stiffening): residual norms of successive iterations. The perturbation is small
    because the passive Blemker curve has a kink at r = 1 (fp' jumps from 0 to P1 P2), which
    every fibre sits on at rest: larger perturbations move many fibres across it and Newton
    is then only linear until they settle."""
    u = model.excitation_vector(excitations)
    res = simulate_static(model, excitations, gravity=True)
    fe = fe_model(model, u, True)
    terms = (model.strings.with_excitation(u),) if u[model.strings.strings.bundle].any() else ()
    system = EquilibriumSystem(Evaluator(fe), Loads(forces=terms))
    rng = np.random.default_rng(4)
    x = res.x + np.where(system.free, rng.normal(scale=5e-6, size=res.x.shape), 0.0)
    norms = []
    factor = SparseFactor(symmetric=True)
    for _ in range(steps):
        r, valid, _ = system.residual(x)
        assert valid
        norms.append(system.norm(r))
        K, sym = system.tangent(x)
        factor.factorize(K, symmetric=sym)
        x = x - factor.solve(r.reshape(-1)).reshape(-1, 3)
    norms.append(system.norm(system.residual(x)[0]))
    factor.release()
    return np.array(norms)


@pytest.mark.parametrize("excitations", [{"HG": 0.3, "SL": 0.2}, {"STY": 0.2, "GGP_L": 0.4}])
def test_newton_converges_quadratically_with_muscles(model, excitations):
    r = newton_ratios(model, excitations)
    # r_{k+1} = C r_k^2: the contraction rate r_{k+1}/r_k itself shrinks by the factor
    # r_k/r_{k-1} each iteration (a linear rate would stay constant)
    # (the first step from a random perturbation is pre-asymptotic: it removes the linear
    # part almost exactly)
    assert r[1] < 1e-2 * r[0] and r[2] < 1e-2 * r[1], r
    assert r[3] / r[2] < 0.1 * (r[2] / r[1]) or r[3] < 1e-10, r


def test_element_muscle_forces_match_a_numpy_blemker_law():
    model = voxel_model(141 * MM3)
    u = model.excitation_vector({"GGP": 0.5, "TRANS": 0.3})
    fe = fe_model(model, u, False)
    disc = model.discretization
    rng = np.random.default_rng(5)
    x = model.mesh.nodes + rng.normal(scale=2e-4, size=model.mesh.nodes.shape)
    per_entry = Evaluator(fe).fibre_force_per_excitation(x)
    fib = fe.fibre_entries
    for k in rng.choice(len(fib), size=12, replace=False):
        e = fib.element[k]
        xe = x[model.mesh.hexes[e]]  # (8, 3)
        F = np.einsum("ni,qnj->qij", xe, disc.grads[e])  # (8q, 3, 3)
        a0 = np.broadcast_to(fib.direction[k], (8, 3))
        smax = np.full(8, fib.sigma_max[k])
        # active part per unit excitation: stress at u = 1 minus stress at u = 0
        P = blemker_stress(F, a0, np.ones(8), smax) - blemker_stress(F, a0, np.zeros(8), smax)
        f_internal = np.einsum("q,qij,qnj->ni", disc.wdv[e], P, disc.grads[e])
        # the solver reports the force the fibre exerts on the nodes: minus dPi/dx
        scale = np.abs(f_internal).max()
        np.testing.assert_allclose(per_entry[k], -f_internal, atol=1e-9 * scale + 1e-15)


def test_unstable_excitation_raises_a_named_error():
    model = voxel_model(141 * MM3)
    with pytest.raises(MuscleSolveError, match="no equilibrium"):
        from sim.fem.static import NewtonOptions

        simulate_static(
            model, {"HG": 0.5}, options=NewtonOptions(max_iterations=1, min_load_step=0.5)
        )


def test_indefinite_tangent_far_from_equilibrium_still_converges_to_the_same_state():
    """HG at 50 % makes the tangent at rest indefinite (the active stress far exceeds the
    passive shear stiffness). The shifted Newton iterations reach the equilibrium at full load
    in one go, superlinearly at the end, and the state does not depend on the path: the same
    equilibrium comes from a start at the passive solution."""
    model = voxel_model(141 * MM3)
    u = model.excitation_vector({"HG": 0.5})
    fe = fe_model(model, u, gravity=True)
    system = EquilibriumSystem(Evaluator(fe), Loads())
    with SparseFactor(symmetric=True) as f, pytest.raises(Exception, match="positive definite"):
        f.factorize(system.tangent(fe.mesh.nodes)[0], definite=True)
    res = simulate_static(model, {"HG": 0.5})
    assert res.static.load_factors == (1.0,)
    assert res.static.residual_norms[-1] <= res.static.tolerance
    # with a fresh tangent every iteration (no quasi-Newton reuse of a factorisation), the
    # last Newton steps converge quadratically: the tangent holds the muscle terms exactly
    newton = simulate_static(model, {"HG": 0.5}, options=NewtonOptions(reuse_ratio=0.0))
    norms = np.array(newton.static.residual_norms)
    assert newton.static.load_factors == (1.0,)
    assert norms[-1] <= newton.static.tolerance
    assert np.min(norms[-2:] / norms[-3:-1]) < 1e-2, norms
    np.testing.assert_allclose(newton.x, res.x, atol=1e-3 * MM)
    passive = simulate_static(model, {})
    other = simulate_static(model, {"HG": 0.5}, start=passive.x)
    np.testing.assert_allclose(other.x, res.x, atol=1e-3 * MM)  # Newton tolerance: ~0.4 um


@pytest.mark.parametrize("group", ["GGP", "STY"])
def test_shifting_the_first_tangent_skips_only_the_failed_cholesky_test(model, group):
    """With a muscle active the tangent at rest is indefinite, so a solve that tests the
    plain tangent first fails one Cholesky factorisation and then shifts by the smallest
    shift (NewtonShift.start). Starting there (simulate_static's default with muscles) follows
    the same iterates: the same equilibrium, iterations and residuals, one factorisation
    fewer."""
    plain = simulate_static(model, {group: 0.5}, options=NewtonOptions(shift_first=False))
    first = simulate_static(model, {group: 0.5})
    assert first.static.factorizations == plain.static.factorizations - 1
    assert first.iterations == plain.iterations
    np.testing.assert_allclose(first.static.residual_norms, plain.static.residual_norms, rtol=1e-6)
    np.testing.assert_allclose(first.x, plain.x, rtol=0, atol=1e-9)


@pytest.mark.parametrize("group", ["GGP", "HG"])
def test_inexact_newton_directions_reach_the_same_equilibrium_with_fewer_factorisations(group):
    """Conjugate-gradient directions preconditioned by the held factorisation (the
    default, NewtonOptions.krylov_iterations) replace some factorisations and find the same
    equilibrium as factorised Newton directions, within the Newton tolerance."""
    model = voxel_model(141 * MM3)
    exact = simulate_static(
        model, {group: 0.5}, options=NewtonOptions(shift_first=True, krylov_iterations=0)
    )
    inexact = simulate_static(model, {group: 0.5})
    assert exact.static.krylov_iterations == 0
    assert inexact.static.krylov_iterations > 0
    assert inexact.static.factorizations < exact.static.factorizations
    assert inexact.static.residual_norms[-1] <= inexact.static.tolerance
    np.testing.assert_allclose(inexact.x, exact.x, rtol=0, atol=1e-3 * MM)
