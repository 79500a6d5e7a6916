"""NumPy reference laws: stresses are energy gradients, tangents are stress derivatives."""

import numpy as np
import pytest

from sim.fem.material import (
    BlemkerParams,
    MooneyRivlin,
    blemker_active,
    blemker_cauchy_stress,
    blemker_passive,
    blemker_stress,
    blemker_stress_derivative,
    mooney_rivlin_energy,
    mooney_rivlin_stress,
    mooney_rivlin_stress_derivative,
)

LAW = MooneyRivlin(c10=1037.0, c01=210.0, c11=150.0, c20=486.0, c02=90.0)


def _deformations(n, amp, seed=0):
    rng = np.random.default_rng(seed)
    return np.eye(3) + amp * rng.standard_normal((n, 3, 3)), rng


def _random_rotation(rng):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_mooney_rivlin_stress_is_energy_gradient():
    F, _ = _deformations(6, 0.3)
    eps = 1e-6
    fd = np.zeros_like(F)
    for i in range(3):
        for j in range(3):
            d = np.zeros((3, 3))
            d[i, j] = eps
            fd[:, i, j] = (mooney_rivlin_energy(F + d, LAW) - mooney_rivlin_energy(F - d, LAW)) / (
                2 * eps
            )
    np.testing.assert_allclose(mooney_rivlin_stress(F, LAW), fd, rtol=1e-6, atol=1e-5)


def test_mooney_rivlin_derivative_matches_finite_differences():
    F, rng = _deformations(6, 0.3, seed=1)
    H = rng.standard_normal(F.shape)
    eps = 1e-6
    fd = (mooney_rivlin_stress(F + eps * H, LAW) - mooney_rivlin_stress(F - eps * H, LAW)) / (
        2 * eps
    )
    np.testing.assert_allclose(mooney_rivlin_stress_derivative(F, H, LAW), fd, rtol=1e-6, atol=1e-4)


def test_mooney_rivlin_is_stress_free_at_rest_volumetrically_blind_and_objective():
    np.testing.assert_allclose(mooney_rivlin_stress(np.eye(3)[None], LAW), 0.0, atol=1e-12)
    F, rng = _deformations(4, 0.2, seed=2)
    # deviatoric: a pure dilation adds no energy
    np.testing.assert_allclose(
        mooney_rivlin_energy(1.3 * F, LAW), mooney_rivlin_energy(F, LAW), rtol=1e-10
    )
    R = _random_rotation(rng)
    np.testing.assert_allclose(
        mooney_rivlin_stress(R @ F, LAW), R @ mooney_rivlin_stress(F, LAW), rtol=1e-10, atol=1e-9
    )


def test_default_bulk_modulus_is_100_c10():
    assert MooneyRivlin().kappa == pytest.approx(100 * 1037.0)
    assert MooneyRivlin(bulk_modulus=5e5).kappa == 5e5
    with pytest.raises(ValueError, match="bulk modulus"):
        MooneyRivlin(bulk_modulus=-1.0)


def test_blemker_curves():
    r = np.array([0.3, 0.4, 0.5, 0.6, 1.0, 1.4, 1.5, 1.6, 1.7])
    fa, _ = blemker_active(r)
    np.testing.assert_allclose(fa, [0, 0, 0.09, 0.36, 1.0, 0.36, 0.09, 0, 0], atol=1e-12)
    p = BlemkerParams()
    rmax = p.lambda_max / p.lambda_opt
    fp, dfp = blemker_passive(np.array([0.9, 1.0, 1.2, rmax - 1e-9, rmax + 1e-9, 2.0]), p)
    np.testing.assert_allclose(fp[:2], 0.0)
    np.testing.assert_allclose(fp[2], p.p1 * (np.exp(p.p2 * 0.2) - 1.0))
    # C1 continuation at lambda_max / lambda_opt
    np.testing.assert_allclose(fp[3], fp[4], rtol=1e-7)
    np.testing.assert_allclose(dfp[3], dfp[4], rtol=1e-7)
    np.testing.assert_allclose(fp[5], fp[4] + dfp[4] * (2.0 - rmax), rtol=1e-7)


def test_blemker_stress_is_the_design_cauchy_stress_and_its_derivative_matches_fd():
    F, rng = _deformations(8, 0.15, seed=3)
    a0 = rng.standard_normal((8, 3))
    a0 /= np.linalg.norm(a0, axis=1)[:, None]
    u = rng.uniform(size=8)
    smax = np.full(8, 3e5)
    P = blemker_stress(F, a0, u, smax)
    J = np.linalg.det(F)
    sigma = blemker_cauchy_stress(F, a0, u, smax)
    np.testing.assert_allclose(
        J[:, None, None] * sigma @ np.linalg.inv(F).transpose(0, 2, 1), P, rtol=1e-10, atol=1e-6
    )
    # explicit Blemker formula for one entry
    lam = np.linalg.norm(F[0] @ a0[0])
    lb = lam * J[0] ** (-1.0 / 3.0)
    fa, _ = blemker_active(lb)
    fp, _ = blemker_passive(lb, BlemkerParams())
    a = F[0] @ a0[0] / lam
    expected = lb * 3e5 * (u[0] * fa + fp) / J[0] * (np.outer(a, a) - np.eye(3) / 3)
    np.testing.assert_allclose(sigma[0], expected, rtol=1e-10, atol=1e-6)
    H = rng.standard_normal(F.shape)
    eps = 1e-7
    fd = (blemker_stress(F + eps * H, a0, u, smax) - blemker_stress(F - eps * H, a0, u, smax)) / (
        2 * eps
    )
    np.testing.assert_allclose(
        blemker_stress_derivative(F, H, a0, u, smax), fd, rtol=1e-5, atol=1e-2
    )
