"""Warp element forces and tangents against the NumPy laws, finite differences and rigid motions."""

import numpy as np
import pytest

from sim.fem.assembly import (
    Evaluator,
    fibre_force_matrix,
    fibre_force_per_excitation,
    internal_forces,
)
from sim.fem.box import box_mesh
from sim.fem.material import (
    MooneyRivlin,
    blemker_stress,
    blemker_stress_derivative,
    mooney_rivlin_stress,
    mooney_rivlin_stress_derivative,
)
from sim.fem.model import FEModel, FibreEntries

LAW = MooneyRivlin(c10=1037.0, c01=210.0, c11=150.0, c20=486.0, c02=90.0, bulk_modulus=5e4)


def _model(with_fibres=True, seed=0):
    mesh = box_mesh((3, 2, 2), (0.03, 0.02, 0.02))
    rng = np.random.default_rng(seed)
    E = mesh.element_count
    fibres = None
    if with_fibres:
        m = 2 * E
        a0 = rng.standard_normal((m, 3))
        a0 /= np.linalg.norm(a0, axis=1)[:, None]
        fibres = FibreEntries(
            element=rng.integers(0, E, m),
            direction=a0,
            excitation=rng.uniform(size=m),
            sigma_max=np.full(m, 2e4),
        )
    scale = rng.uniform(1.0, 6.0, E)
    return FEModel.from_mesh(mesh, material=LAW, stiffness_scale=scale, fibres=fibres), rng


def _numpy_forces(model, x):
    """Reference Q1-P0 internal forces from the NumPy laws, element by element."""
    d = model.discretization
    hexes = model.mesh.hexes
    F = np.einsum("ena,eqnb->eqab", x[hexes], d.grads)  # (E, 8q, 3, 3)
    J = np.linalg.det(F)
    theta = (d.wdv * J).sum(axis=1) / d.rest_volume
    s = model.scale
    p = s * model.material.kappa * (theta - 1.0)
    g = np.linalg.inv(F).transpose(0, 1, 3, 2)
    P = s[:, None, None, None] * mooney_rivlin_stress(F, model.material)
    P = P + (p[:, None] * J)[..., None, None] * g
    _add_fibres(P, model, lambda e: (F[e],), blemker_stress)
    return _nodal(model, P)


def _add_fibres(P, model, point_args, law):
    """Add each fibre entry's ``law(*point_args(e), a0, u, σmax, params)`` (a NumPy Blemker
    stress or its derivative) to its element's Gauss-point values P[e] (8, 3, 3)."""
    fib = model.fibre_entries
    for k in range(len(fib)):
        e = fib.element[k]
        P[e] += law(
            *point_args(e),
            np.broadcast_to(fib.direction[k], (8, 3)),
            np.full(8, fib.excitation[k]),
            np.full(8, fib.sigma_max[k]),
            model.blemker,
        )


def _nodal(model, P):
    """Nodal forces (N, 3) Σ_q w P ∇N of Gauss-point stresses P (E, 8q, 3, 3)."""
    d = model.discretization
    fe = np.einsum("eq,eqij,eqnj->eni", d.wdv, P, d.grads)
    f = np.zeros((model.mesh.node_count, 3))
    np.add.at(f, model.mesh.hexes, fe)
    return f


def _deformed(model, rng, amp=0.1):
    X = model.mesh.nodes
    A = np.eye(3) + amp * rng.standard_normal((3, 3))
    return X @ A.T + 0.03 * amp * 0.2 * rng.standard_normal(X.shape)


def test_warp_forces_agree_with_numpy_laws():
    model, rng = _model()
    x = _deformed(model, rng)
    f_np = _numpy_forces(model, x)
    f_wp = internal_forces(model, x)
    np.testing.assert_allclose(f_wp, f_np, rtol=1e-9, atol=1e-9 * np.abs(f_np).max())


def test_zero_force_at_rest_without_excitation():
    model, _ = _model()
    model = model.with_excitation(np.zeros(len(model.fibres)))
    f = internal_forces(model, model.mesh.nodes)
    np.testing.assert_allclose(f, 0.0, atol=1e-12)


def test_rigid_motion_gives_zero_force_and_objective_fibre_forces():
    model, rng = _model()
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = q * np.sign(np.linalg.det(q))
    t = np.array([0.1, -0.02, 0.05])
    X = model.mesh.nodes
    passive = model.with_excitation(np.zeros(len(model.fibres)))
    np.testing.assert_allclose(internal_forces(passive, X @ R.T + t), 0.0, atol=1e-12)
    # active fibres pre-stress the rest state; a rigid motion rotates their forces
    f0 = internal_forces(model, X)
    assert np.abs(f0).max() > 1e-3
    np.testing.assert_allclose(internal_forces(model, X @ R.T + t), f0 @ R.T, atol=1e-10)


@pytest.mark.parametrize("with_fibres", [False, True])
def test_tangent_matches_finite_differences_of_forces(with_fibres):
    model, rng = _model(with_fibres, seed=4)
    ev = Evaluator(model)
    x = _deformed(model, rng, amp=0.15)
    K = ev.tangent(x)
    eps = 1e-7
    for _ in range(3):
        d = rng.standard_normal(x.shape)
        fd = (ev.forces(x + eps * d)[0] - ev.forces(x - eps * d)[0]) / (2 * eps)
        np.testing.assert_allclose(
            K @ d.ravel(), fd.ravel(), rtol=1e-6, atol=1e-7 * np.abs(fd).max()
        )
    np.testing.assert_allclose((K - K.T).toarray(), 0.0, atol=1e-9 * abs(K).max())


def _numpy_tangent_column(model, x, v):
    """K v from the NumPy laws' exact directional derivatives (no differencing): the
    derivative of the Q1-P0 internal forces of :func:`_numpy_forces` along v (N, 3)."""
    d = model.discretization
    hexes = model.mesh.hexes
    F = np.einsum("ena,eqnb->eqab", x[hexes], d.grads)
    H = np.einsum("ena,eqnb->eqab", v[hexes], d.grads)  # dF along v
    J = np.linalg.det(F)
    g = np.linalg.inv(F).transpose(0, 1, 3, 2)
    gH = np.einsum("eqij,eqij->eq", g, H)
    theta = (d.wdv * J).sum(axis=1) / d.rest_volume
    dtheta = (d.wdv * J * gH).sum(axis=1) / d.rest_volume
    s = model.scale
    kappa = model.material.kappa
    p, dp = s * kappa * (theta - 1.0), s * kappa * dtheta
    dg = -np.einsum("eqim,eqnm,eqnk->eqik", g, H, g)  # d(F^-T) = -F^-T Hᵀ F^-T
    dP = s[:, None, None, None] * mooney_rivlin_stress_derivative(F, H, model.material)
    dP = dP + (dp[:, None] * J + p[:, None] * J * gH)[..., None, None] * g
    dP = dP + (p[:, None] * J)[..., None, None] * dg
    _add_fibres(dP, model, lambda e: (F[e], H[e]), blemker_stress_derivative)
    return _nodal(model, dP)


@pytest.mark.parametrize("amp", [0.05, 0.3])
def test_warp_tangent_agrees_with_the_numpy_derivatives_of_every_term(amp):
    """The kernel's closed-form 9x9 point tangents (Mooney-Rivlin with all five
    coefficients, fibres on several branches of their curves, the pressure's geometric
    term) against the NumPy laws' directional derivatives, column by column."""
    model, rng = _model(seed=8)
    ev = Evaluator(model)
    x = _deformed(model, rng, amp=amp)
    K = ev.tangent(x)
    n = model.mesh.node_count
    scale = abs(K).max()
    for dof in range(3 * n):
        v = np.zeros(3 * n)
        v[dof] = 1.0
        column = _numpy_tangent_column(model, x, v.reshape(n, 3)).ravel()
        np.testing.assert_allclose(K[:, dof].toarray().ravel(), column, atol=1e-10 * scale)


def test_element_forces_assemble_to_the_forces_and_follow_their_own_scale():
    """Each element's nodal forces sum by node to the assembled forces, and changing one
    element's stiffness scale changes that element's forces only."""
    model, rng = _model(seed=3)
    x = _deformed(model, rng)
    per_element = Evaluator(model).element_forces(x)  # (E, 8, 3)
    assembled = np.zeros_like(x)
    np.add.at(assembled, model.mesh.hexes, per_element)
    np.testing.assert_allclose(assembled, internal_forces(model, x), rtol=1e-12, atol=1e-14)
    scale = model.scale.copy()
    scale[2] *= 3.0
    changed = Evaluator(model.with_stiffness_scale(scale)).element_forces(x)
    others = np.arange(model.mesh.element_count) != 2
    np.testing.assert_array_equal(changed[others], per_element[others])
    assert not np.allclose(changed[2], per_element[2])


def test_fibre_force_per_excitation_is_the_linear_response_to_excitation():
    model, rng = _model(seed=5)
    x = _deformed(model, rng)
    per_entry = fibre_force_per_excitation(model, x)
    G = fibre_force_matrix(model, per_entry)
    m = len(model.fibres)
    u0 = np.zeros(m)
    f0 = internal_forces(model.with_excitation(u0), x)
    for k in rng.choice(m, 4, replace=False):
        u = u0.copy()
        u[k] = 1.0
        df = -(internal_forces(model.with_excitation(u), x) - f0)
        np.testing.assert_allclose(
            G[:, k].toarray().ravel(), df.ravel(), atol=1e-12 + 1e-9 * np.abs(df).max()
        )
    # assembled: the applied force of all excitations is G u
    u = model.fibres.excitation
    np.testing.assert_allclose(G @ u, -(internal_forces(model, x) - f0).ravel(), atol=1e-10)


@pytest.mark.parametrize("stretch", [0.5, 0.7, 1.3, 1.5, 1.7])
def test_warp_fibre_law_agrees_with_numpy_on_every_branch(stretch):
    model, rng = _model(seed=6)
    fib = model.fibres
    along_x = np.tile([1.0, 0.0, 0.0], (len(fib), 1))
    model = model.with_fibres(FibreEntries(fib.element, along_x, fib.excitation, fib.sigma_max))
    F = np.diag([stretch, stretch**-0.5, stretch**-0.5])
    x = model.mesh.nodes @ F.T
    f_np = _numpy_forces(model, x)
    np.testing.assert_allclose(
        internal_forces(model, x), f_np, rtol=1e-9, atol=1e-9 * np.abs(f_np).max()
    )


def test_kernels_split_over_threads_give_the_same_forces_and_tangent(monkeypatch):
    """The CPU element kernels run as contiguous element ranges on several threads, each into
    its own output; the sums equal a single launch's to round-off."""
    from sim.fem import kernels

    model, rng = _model()
    x = _deformed(model, rng)
    ev = Evaluator(model, "cpu")
    monkeypatch.setenv("GLOSSPLAN_KERNEL_THREADS", "1")
    f1, theta1, j1 = ev.forces(x)
    k1 = ev.tangent_values(x)
    monkeypatch.setattr(kernels, "_MIN_CHUNK", 1)
    monkeypatch.setenv("GLOSSPLAN_KERNEL_THREADS", "3")
    assert len(kernels._element_ranges(model.mesh.element_count, "cpu")) == 3
    f3, theta3, j3 = ev.forces(x)
    k3 = ev.tangent_values(x)
    np.testing.assert_allclose(f3, f1, rtol=0, atol=1e-12 * np.abs(f1).max())
    np.testing.assert_allclose(k3, k1, rtol=0, atol=1e-12 * np.abs(k1).max())
    np.testing.assert_array_equal(theta3, theta1)
    np.testing.assert_array_equal(j3, j1)


def test_volume_rate_is_the_derivative_of_the_volume_ratios():
    model, rng = _model(seed=6)
    ev = Evaluator(model)
    x = _deformed(model, rng, amp=0.15)
    d = rng.standard_normal(x.shape) * 1e-3
    theta, rate = ev.volume_rate(x, d)
    np.testing.assert_allclose(theta, ev.forces(x)[1], rtol=1e-13)
    eps = 1e-6
    fd = (ev.forces(x + eps * d)[1] - ev.forces(x - eps * d)[1]) / (2 * eps)
    np.testing.assert_allclose(rate, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


def test_tangent_with_given_pressures_changes_only_the_geometric_volume_term():
    """K(x; p) - K(x) = Σ_e (p_e - sκ(θ_e - 1)) ∂²v_e/∂x², with ∂²v_e/∂x² from finite
    differences of the volume gradient (the pressure force per unit pressure)."""
    model, rng = _model(with_fibres=False, seed=7)
    ev = Evaluator(model)
    x = _deformed(model, rng, amp=0.15)
    theta = ev.forces(x)[1]
    p_disp = model.scale * model.material.kappa * (theta - 1.0)
    p = p_disp + rng.uniform(-500.0, 500.0, theta.shape)
    K_p = ev.disc.matrix(ev.tangent_values(x, pressure=p))
    K = ev.tangent(x)
    w = p - p_disp
    d = rng.standard_normal(x.shape)
    eps = 1e-7

    def pressure_force(y):
        """Σ_e w_e ∂v_e/∂y from the NumPy element gradients, v_e = Σ_q w_q det F_q."""
        dd = model.discretization
        F = np.einsum("ena,eqnb->eqab", y[model.mesh.hexes], dd.grads)
        J = np.linalg.det(F)
        g = np.linalg.inv(F).transpose(0, 1, 3, 2)
        fe = np.einsum("eq,eq,eqij,eqnj->eni", dd.wdv, J, g, dd.grads) * w[:, None, None]
        f = np.zeros_like(y)
        np.add.at(f, model.mesh.hexes, fe)
        return f

    fd = (pressure_force(x + eps * d) - pressure_force(x - eps * d)) / (2 * eps)
    np.testing.assert_allclose(
        (K_p - K) @ d.ravel(), fd.ravel(), rtol=1e-6, atol=1e-7 * np.abs(fd).max()
    )
    with pytest.raises(ValueError, match="one value per element"):
        ev.tangent_values(x, pressure=p[:-1])


def test_laplacian_matrix_is_the_dirichlet_energy_of_affine_fields():
    """Σ_e w_e ∫|∇u|² dV for an affine field u = G X (trilinear hexes reproduce it exactly):
    uᵀ L u = Σ_e w_e V_e |G|²; translations cost nothing; fixed DOFs are decoupled."""
    model, rng = _model(with_fibres=False, seed=3)
    disc = model.discretization
    w = rng.uniform(1.0, 5.0, model.mesh.element_count)
    L = disc.laplacian_matrix(w)
    np.testing.assert_allclose((L - L.T).toarray(), 0.0, atol=1e-12 * abs(L).max())
    G = rng.standard_normal((3, 3))
    u = (model.mesh.nodes @ G.T).reshape(-1)
    np.testing.assert_allclose(
        u @ (L @ u), np.sum(w * disc.rest_volume) * np.sum(G * G), rtol=1e-10
    )
    t = np.tile(rng.standard_normal(3), model.mesh.node_count)
    np.testing.assert_allclose(L @ t, 0.0, atol=1e-10 * abs(L).max())
    eig = np.linalg.eigvalsh(L.toarray())
    assert eig.min() > -1e-9 * eig.max()  # positive semi-definite
    with pytest.raises(ValueError, match="weights"):
        disc.laplacian_matrix(w[:-1])
