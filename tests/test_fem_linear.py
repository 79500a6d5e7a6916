"""Pardiso factorisations: accuracy in every mode, pattern reuse, and concurrent threads."""

import threading

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg  # noqa: F401 - sp.linalg.spsolve

from sim.fem.linear import NotPositiveDefiniteError, SingularMatrixError, SparseFactor


def _laplacian(n, shift):
    """A 3-D grid Laplacian plus ``shift`` I (indefinite for a shift below its spectrum)."""
    d = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    eye = sp.eye(n)
    L = (
        sp.kron(sp.kron(d, eye), eye)
        + sp.kron(sp.kron(eye, d), eye)
        + sp.kron(sp.kron(eye, eye), d)
    )
    return (L + shift * sp.eye(n**3)).tocsr()


@pytest.mark.parametrize("shift", [1e-3, -0.5])
def test_symmetric_solves_are_accurate_for_definite_and_indefinite_matrices(shift):
    A = _laplacian(8, shift)
    b = np.random.default_rng(0).standard_normal((A.shape[0], 2))
    with SparseFactor(symmetric=True) as f:
        f.factorize(A)
        x = f.solve(b)
    np.testing.assert_allclose(A @ x, b, atol=1e-8 * np.abs(b).max())


def test_unsymmetric_solve_and_pattern_reuse():
    A = _laplacian(6, 0.1) + sp.random(216, 216, density=0.01, random_state=1)
    A = A + sp.diags(np.full(216, 3.0))
    b = np.ones(216)
    f = SparseFactor(symmetric=False)
    f.factorize(A)
    np.testing.assert_allclose(A @ f.solve(b), b, atol=1e-10)
    f.factorize(2.0 * A)
    np.testing.assert_allclose(2.0 * A @ f.solve(b), b, atol=1e-10)
    assert f.analyses == 1 and f.factorizations == 2
    f.release()


@pytest.mark.parametrize("symmetric", [True, False])
def test_matrix_with_an_empty_row_is_reported_singular(symmetric):
    # e.g. a free node that no element touches
    A = sp.csr_matrix(np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(SingularMatrixError):
        SparseFactor(symmetric=symmetric).factorize(A)


def test_concurrent_solves_in_threads_do_not_interfere():
    mats = [_laplacian(9, s) for s in (0.01, 0.5, 2.0, -0.3)]
    results = [None] * len(mats)
    b = np.linspace(1.0, 2.0, mats[0].shape[0])

    def work(i):
        f = SparseFactor(symmetric=True)
        for _ in range(3):
            f.factorize(mats[i])
            results[i] = f.solve(b)
        f.release()

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(mats))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for A, x in zip(mats, results, strict=True):
        np.testing.assert_allclose(A @ x, b, atol=1e-8)


def test_definite_factorisation_is_a_test_of_definiteness():
    spd, indefinite = _laplacian(6, 1e-2), _laplacian(6, -2.0)  # 10 negative eigenvalues
    b = np.ones(spd.shape[0])
    with SparseFactor(symmetric=True) as f:
        f.factorize(spd, definite=True)
        np.testing.assert_allclose(spd @ f.solve(b), b, atol=1e-9)
        with pytest.raises(NotPositiveDefiniteError):
            f.factorize(indefinite, definite=True)
        assert not f.ready  # a failed test leaves no factorisation behind
        f.factorize(indefinite)  # without the test: Bunch-Kaufman LDLᵀ
        np.testing.assert_allclose(indefinite @ f.solve(b), b, atol=1e-8)
    assert f.failures >= 1


def test_a_new_factor_of_a_known_pattern_reuses_the_parked_analysis():
    A = _laplacian(7, 0.05)
    b = np.ones(A.shape[0])
    with SparseFactor(symmetric=True) as first:
        first.factorize(A, definite=True)
        x1 = first.solve(b)
    with SparseFactor(symmetric=True) as second:  # same pattern, other values
        second.factorize(3.0 * A, definite=True)
        x3 = second.solve(b)
        assert second.analyses == 0 and second.factorizations == 1
        second.factorize(_laplacian(5, 0.05), definite=True)  # a new pattern is analysed
        assert second.analyses == 1
    np.testing.assert_allclose(A @ x1, b, atol=1e-9)
    np.testing.assert_allclose(3.0 * A @ x3, b, atol=1e-9)


_REFACTOR_SCRIPT = """
import numpy as np, scipy.sparse as sp
from sim.fem.linear import SparseFactor
n = 12
d = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n)); eye = sp.eye(n)
L = (sp.kron(sp.kron(d, eye), eye) + sp.kron(sp.kron(eye, d), eye)
     + sp.kron(sp.kron(eye, eye), d) + 1e-2 * sp.eye(n**3)).tocsr()
b = np.ones(n**3)
f = SparseFactor(symmetric=True)
for k in (1.0, 2.0, 3.0):
    f.factorize(k * L)
    x = f.solve(b)
    print(float(np.abs(k * L @ x - b).max()))
"""


def test_refactorising_after_solves_on_several_threads_is_safe():
    """Pardiso plans its threads in the analysis; a solve on fewer threads than that
    corrupted the factor, and the next factorisation segfaulted (MKL 2026.2). Every phase
    now runs on the analysis's threads; a child process, so a crash fails the test."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, GLOSSPLAN_SOLVER_THREADS="2")
    run = subprocess.run(
        [sys.executable, "-c", _REFACTOR_SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    residuals = [float(v) for v in run.stdout.split()]
    assert len(residuals) == 3
    np.testing.assert_array_less(residuals, 1e-8)


@pytest.mark.parametrize(
    ("spread", "converges"), [(0.1, True), (0.6, False)], ids=["rate 0.1", "rate 0.6"]
)
def test_refinement_against_a_nearby_matrix_converges_at_its_rate_or_gives_up(spread, converges):
    """Refinement of A x = b with the factor of M: the error shrinks by I - M^-1 A each step,
    here a spectral radius ``spread``. At 0.1 it reaches 1e-6 in 6 steps and equals A^-1 b;
    at 0.6 it would need 27, more than the 8 allowed, so it gives up after its second
    step instead of spending all 8."""
    n = 10
    M = _laplacian(n, 1.0)
    rng = np.random.default_rng(5)
    D = sp.diags(1.0 + spread * rng.uniform(-1.0, 1.0, n**3))
    A = (D @ M).tocsr()  # M^-1 A = M^-1 D M: similar to D, eigenvalues 1 ± spread
    b = rng.standard_normal((n**3, 2))
    with SparseFactor(symmetric=True) as factor:
        factor.factorize(M)
        calls = []
        solve = factor._active.solve
        factor._active.solve = lambda r: calls.append(1) or solve(r)
        x = factor.solve_nearby(A, b, rtol=1e-6)
    if converges:
        assert x is not None and len(calls) <= 7
        np.testing.assert_allclose(A @ x, b, atol=1e-6 * np.linalg.norm(b, axis=0).max())
    else:
        assert x is None and len(calls) <= 3


def test_factorisations_are_bitwise_reproducible():
    """MKL runs in its conditional-numerical-reproducibility mode (unless $MKL_CBWR says
    otherwise), so the same matrix factorised and solved again on the same threads gives
    the same bits: the planner's results do not depend on thread timing."""
    import os

    from sim.fem.linear import MKL_CBWR_AUTO, MKL_CBWR_BRANCH, _library_handle

    lib = _library_handle().libmkl
    if not os.environ.get("MKL_CBWR"):
        assert lib.MKL_CBWR_Get(MKL_CBWR_BRANCH) == MKL_CBWR_AUTO
    A = _laplacian(18, -0.3)  # indefinite: Bunch-Kaufman LDLᵀ, single precision, refined
    b = np.random.default_rng(6).standard_normal(A.shape[0])
    solutions = []
    for _ in range(3):
        with SparseFactor(symmetric=True) as factor:
            factor.factorize(A)
            solutions.append(factor.solve(b))
    np.testing.assert_allclose(A @ solutions[0], b, atol=1e-8 * np.linalg.norm(b))
    for x in solutions[1:]:
        np.testing.assert_array_equal(x, solutions[0])


def _nearby_definite(n=8, spread=0.5, seed=7):
    """M (SPD) and A = M + spread · diag(u), u in [0, 1]: the eigenvalues of M^-1 A lie in
    [1, 1 + spread / λmin(M)] (λmin(M) >= 1 here), so preconditioned CG converges at the
    rate (√κ - 1) / (√κ + 1) <= 0.1 for spread 0.5."""
    M = _laplacian(n, 1.0)
    u = np.random.default_rng(seed).uniform(0.0, 1.0, n**3)
    return M, (M + spread * sp.diags(u)).tocsr()


def test_cg_preconditioned_by_a_nearby_factor_converges_at_its_rate():
    M, A = _nearby_definite()
    b = np.random.default_rng(8).standard_normal(A.shape[0])
    with SparseFactor(symmetric=True) as factor:
        factor.factorize(M)
        x = factor.solve_cg(A, b, rtol=1e-6, iterations=20)
        steps = factor.cg_iterations
    assert x is not None
    # CG's bound 2 ((√κ-1)/(√κ+1))^k on the A-norm error, κ <= 1.5: 1e-6 within ~7 steps
    assert steps <= 9, steps
    np.testing.assert_allclose(A @ x, b, atol=1e-6 * np.linalg.norm(b))
    np.testing.assert_allclose(x, sp.linalg.spsolve(A.tocsc(), b), atol=1e-5 * np.abs(x).max())


def test_cg_proves_indefinite_matrices_and_gives_up_on_predicted_shortfalls():
    M, A = _nearby_definite()
    b = np.random.default_rng(9).standard_normal(A.shape[0])
    with SparseFactor(symmetric=True) as factor:
        factor.factorize(M)
        # M - 6 I is indefinite, and the preconditioned direction M^-1 b leans on M's
        # smallest eigenvalues (1.2 to 3): its curvature is negative at the first step
        with pytest.raises(NotPositiveDefiniteError, match="non-positive curvature"):
            factor.solve_cg((M - 6.0 * sp.eye(M.shape[0])).tocsr(), b, 1e-6, 20)
        assert factor.cg_iterations == 0
        # at about 0.1 per step, 1e-14 cannot be reached in 5 steps: it stops at the third
        assert factor.solve_cg(A, b, rtol=1e-14, iterations=5) is None
        assert factor.cg_iterations == 3
        # nothing to solve: zero, without a step (whose curvature would be 0)
        np.testing.assert_array_equal(factor.solve_cg(A, np.zeros_like(b), 1e-6, 5), 0.0)
        with pytest.raises(ValueError, match="rtol"):
            factor.solve_cg(A, b, rtol=0.0, iterations=5)


def test_an_indefinite_newton_matrix_found_by_cg_grows_the_shift_as_a_failed_cholesky_would():
    """NewtonShift.inexact_direction: CG's proof of indefiniteness moves τ as a failed
    Cholesky test does in NewtonShift.direction, so that test is skipped: ten times more,
    or back to the last shift that was definite where τ had relaxed below it."""
    from sim.fem.static import NewtonShift

    M, _ = _nearby_definite()
    K = (M - 6.0 * sp.eye(M.shape[0])).tocsr()
    b = np.random.default_rng(10).standard_normal(M.shape[0])
    with SparseFactor(symmetric=True) as factor:
        factor.factorize(M)
        shift = NewtonShift(max_step=1.0)  # the diagonal shift, τ |diag K|
        shift.tau = 1e-3
        assert shift.inexact_direction(factor, K, b, 1e-6, 12) is None
        np.testing.assert_allclose(shift.tau, 1e-2)
        shift.good = 1.0
        assert shift.inexact_direction(factor, K, b, 1e-6, 12) is None
        assert shift.tau == 1.0
        assert factor.factorizations == 1  # no Cholesky test was spent
