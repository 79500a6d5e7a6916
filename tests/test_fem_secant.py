"""L-BFGS corrections of a held factorisation (sim.fem.secant): the secant equation, exactness
when the base is already the inverse, and skipped pairs without positive curvature."""

import numpy as np

from sim.fem.secant import SecantMemory


def _spd(n, seed):
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    return M @ M.T + n * np.eye(n), rng


def test_updated_inverse_satisfies_the_secant_equation_of_the_newest_pair():
    A, rng = _spd(20, 1)
    base = np.diag(1.0 / np.diag(A))  # a rough inverse, as a stale factorisation is
    mem = SecantMemory(size=5)
    for _ in range(7):  # more pairs than kept: the oldest drop out
        s = rng.standard_normal(20)
        assert mem.add(s, A @ s)
    assert len(mem) == 5
    np.testing.assert_allclose(mem.apply(A @ s, lambda q: base @ q), s, rtol=1e-10)


def test_exact_base_and_exact_pairs_give_the_exact_newton_step():
    A, rng = _spd(12, 2)
    inv = np.linalg.inv(A)
    mem = SecantMemory()
    for _ in range(4):
        s = rng.standard_normal(12)
        mem.add(s, A @ s)
    g = rng.standard_normal((4, 3))  # shape kept
    np.testing.assert_allclose(mem.apply(g, lambda q: inv @ q), (inv @ g.ravel()).reshape(4, 3))


def test_pairs_without_positive_curvature_are_skipped_and_size_zero_is_the_base():
    mem = SecantMemory(size=3)
    s = np.ones(6)
    assert not mem.add(s, -s)  # y.s < 0: an indefinite direction
    assert len(mem) == 0
    none = SecantMemory(size=0)
    assert not none.add(s, s)
    g = np.arange(6.0)
    np.testing.assert_allclose(none.apply(g, lambda q: 2.0 * q), 2.0 * g)
