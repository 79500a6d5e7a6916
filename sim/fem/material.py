"""Constitutive laws as small pure NumPy functions of the deformation gradient F.

These are the reference versions of the laws the Warp kernels in :mod:`sim.fem.kernels`
evaluate; tests check that both agree. Every function is batched: ``F`` is (..., 3, 3), the
result has the matching leading shape. Stresses are first Piola-Kirchhoff (PK1, Pa) unless the
name says Cauchy. Derivatives are directional: ``dP[H] = d/de P(F + e H)`` at e = 0.

Mooney-Rivlin (deviatoric part, on the invariants of C̄ = J^(-2/3) FᵀF)::

    W = C10 (Ī1-3) + C01 (Ī2-3) + C11 (Ī1-3)(Ī2-3) + C20 (Ī1-3)² + C02 (Ī2-3)²

Bulk part (per element, on the element volume ratio θ = v/V): U = κ/2 (θ-1)², p = κ(θ-1).

Blemker 2005 fibre (along-fibre Cauchy stress)::

    λ̄ = |F a0| J^(-1/3),  r = λ̄/λopt,  f = σmax (u fa(r) + fp(r)) / λopt
    σ = (λ̄ f / J)(a⊗a - I/3),  a = F a0 / |F a0|      (PK1: P = f dλ̄/dF)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MooneyRivlin:
    """Five-parameter Mooney-Rivlin law (Pa) with bulk modulus ``bulk_modulus`` (Pa).

    ``bulk_modulus=None`` means the default 100 x C10 (ArtiSynth's recommendation).
    """

    c10: float = 1037.0
    c01: float = 0.0
    c11: float = 0.0
    c20: float = 486.0
    c02: float = 0.0
    bulk_modulus: float | None = None

    def __post_init__(self) -> None:
        for name in ("c10", "c01", "c11", "c20", "c02"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"Mooney-Rivlin {name} must be finite, got {getattr(self, name)}")
        if not self.kappa > 0 or not np.isfinite(self.kappa):
            raise ValueError(f"bulk modulus must be positive and finite, got {self.kappa} Pa")

    @property
    def kappa(self) -> float:
        """Bulk modulus κ in Pa."""
        return 100.0 * self.c10 if self.bulk_modulus is None else float(self.bulk_modulus)

    @property
    def coefficients(self) -> tuple[float, float, float, float, float]:
        return (self.c10, self.c01, self.c11, self.c20, self.c02)


@dataclass(frozen=True)
class BlemkerParams:
    """Blemker 2005 fibre-law constants (ArtiSynth defaults)."""

    lambda_opt: float = 1.0
    lambda_max: float = 1.4
    p1: float = 0.05
    p2: float = 6.6

    def __post_init__(self) -> None:
        if not (self.lambda_opt > 0 and self.lambda_max > 0 and self.p2 > 0):
            raise ValueError(f"Blemker parameters must be positive, got {self}")


def _det(F):
    return np.linalg.det(F)


def _inv_t(F):
    return np.swapaxes(np.linalg.inv(F), -1, -2)


def _ddot(A, B):
    return np.einsum("...ij,...ij->...", A, B)


def _mm(A, B):
    return np.einsum("...ij,...jk->...ik", A, B)


def _tr(A):
    return np.swapaxes(A, -1, -2)


def _invariants(F):
    J = _det(F)
    C = _mm(_tr(F), F)
    I1 = np.trace(C, axis1=-2, axis2=-1)
    I2 = 0.5 * (I1**2 - _ddot(C, C))
    return J, C, I1, I2


def mooney_rivlin_energy(F: np.ndarray, law: MooneyRivlin) -> np.ndarray:
    """(...,) deviatoric strain energy density W(F), J/m^3 (no bulk term)."""
    J, _, I1, I2 = _invariants(F)
    a = J ** (-2.0 / 3.0) * I1 - 3.0
    b = J ** (-4.0 / 3.0) * I2 - 3.0
    c10, c01, c11, c20, c02 = law.coefficients
    return c10 * a + c01 * b + c11 * a * b + c20 * a**2 + c02 * b**2


def _mr_parts(F, law):
    J, C, I1, I2 = _invariants(F)
    g = _inv_t(F)
    j23, j43 = J ** (-2.0 / 3.0), J ** (-4.0 / 3.0)
    dI2 = 2.0 * (I1[..., None, None] * F - _mm(F, C))
    d1 = j23[..., None, None] * (2.0 * F - (2.0 / 3.0) * I1[..., None, None] * g)
    d2 = j43[..., None, None] * (dI2 - (4.0 / 3.0) * I2[..., None, None] * g)
    a, b = j23 * I1 - 3.0, j43 * I2 - 3.0
    c10, c01, c11, c20, c02 = law.coefficients
    w1 = c10 + c11 * b + 2.0 * c20 * a
    w2 = c01 + c11 * a + 2.0 * c02 * b
    return J, C, I1, I2, g, j23, j43, dI2, d1, d2, w1, w2


def mooney_rivlin_stress(F: np.ndarray, law: MooneyRivlin) -> np.ndarray:
    """(..., 3, 3) deviatoric PK1 stress dW/dF, Pa."""
    *_, d1, d2, w1, w2 = _mr_parts(F, law)
    return w1[..., None, None] * d1 + w2[..., None, None] * d2


def mooney_rivlin_stress_derivative(F: np.ndarray, H: np.ndarray, law: MooneyRivlin) -> np.ndarray:
    """(..., 3, 3) directional derivative dP[H] of :func:`mooney_rivlin_stress`."""
    J, C, I1, I2, g, j23, j43, dI2, d1, d2, w1, w2 = _mr_parts(F, law)
    c10, c01, c11, c20, c02 = law.coefficients
    e = lambda s: s[..., None, None]  # noqa: E731
    jh = _ddot(g, H)
    dg = -_mm(_mm(g, _tr(H)), g)
    FH = _ddot(F, H)
    d2I2 = 2.0 * (
        2.0 * e(FH) * F + e(I1) * H - _mm(H, C) - _mm(_mm(F, _tr(H)), F) - _mm(_mm(F, _tr(F)), H)
    )
    dd1 = -(2.0 / 3.0) * e(jh) * d1 + e(j23) * (
        2.0 * H - (4.0 / 3.0) * e(FH) * g - (2.0 / 3.0) * e(I1) * dg
    )
    dd2 = -(4.0 / 3.0) * e(jh) * d2 + e(j43) * (
        d2I2 - (4.0 / 3.0) * e(_ddot(dI2, H)) * g - (4.0 / 3.0) * e(I2) * dg
    )
    h1, h2 = _ddot(d1, H), _ddot(d2, H)
    dw1 = 2.0 * c20 * h1 + c11 * h2
    dw2 = c11 * h1 + 2.0 * c02 * h2
    return e(dw1) * d1 + e(w1) * dd1 + e(dw2) * d2 + e(w2) * dd2


def bulk_pressure(theta: np.ndarray, kappa: float) -> np.ndarray:
    """Pressure p = dU/dθ = κ(θ-1), Pa, for the element volume ratio θ."""
    return kappa * (np.asarray(theta) - 1.0)


def bulk_energy(theta: np.ndarray, kappa: float) -> np.ndarray:
    """Bulk energy density U(θ) = κ/2 (θ-1)², J/m^3."""
    return 0.5 * kappa * (np.asarray(theta) - 1.0) ** 2


def blemker_active(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Active force-length curve fa(r) and dfa/dr (both (...,))."""
    r = np.asarray(r, dtype=float)
    fa = np.select(
        [(r >= 0.4) & (r <= 0.6), (r > 0.6) & (r < 1.4), (r >= 1.4) & (r <= 1.6)],
        [9.0 * (r - 0.4) ** 2, 1.0 - 4.0 * (r - 1.0) ** 2, 9.0 * (r - 1.6) ** 2],
        0.0,
    )
    dfa = np.select(
        [(r >= 0.4) & (r <= 0.6), (r > 0.6) & (r < 1.4), (r >= 1.4) & (r <= 1.6)],
        [18.0 * (r - 0.4), -8.0 * (r - 1.0), 18.0 * (r - 1.6)],
        0.0,
    )
    return fa, dfa


def blemker_passive(r: np.ndarray, params: BlemkerParams) -> tuple[np.ndarray, np.ndarray]:
    """Passive curve fp(r) and dfp/dr: 0 for r <= 1, P1(exp(P2(r-1))-1) up to
    λmax/λopt, then its C¹ linear continuation."""
    r = np.asarray(r, dtype=float)
    rmax = params.lambda_max / params.lambda_opt
    p1, p2 = params.p1, params.p2
    emax = np.exp(p2 * (rmax - 1.0))
    rc = np.minimum(r, rmax)
    ex = np.exp(p2 * (rc - 1.0))
    fp = np.where(
        r <= 1.0,
        0.0,
        np.where(r <= rmax, p1 * (ex - 1.0), p1 * (emax - 1.0) + p1 * p2 * emax * (r - rmax)),
    )
    dfp = np.where(r <= 1.0, 0.0, np.where(r <= rmax, p1 * p2 * ex, p1 * p2 * emax))
    return fp, dfp


def _fibre_parts(F, a0, u, sigma_max, params):
    J = _det(F)
    g = _inv_t(F)
    fa0 = np.einsum("...ij,...j->...i", F, a0)
    lam = np.linalg.norm(fa0, axis=-1)
    a = fa0 / lam[..., None]
    j13 = J ** (-1.0 / 3.0)
    lb = j13 * lam
    r = lb / params.lambda_opt
    fa, dfa = blemker_active(r)
    fp, dfp = blemker_passive(r, params)
    f = sigma_max * (u * fa + fp) / params.lambda_opt
    df = sigma_max * (u * dfa + dfp) / params.lambda_opt**2
    aa0 = np.einsum("...i,...j->...ij", a, a0)
    dlb = j13[..., None, None] * aa0 - (lb / 3.0)[..., None, None] * g
    return J, g, lam, a, j13, lb, f, df, dlb


def blemker_stress(
    F: np.ndarray,
    a0: np.ndarray,
    u: np.ndarray,
    sigma_max: np.ndarray,
    params: BlemkerParams = BlemkerParams(),  # noqa: B008 (frozen value)
) -> np.ndarray:
    """(..., 3, 3) PK1 fibre stress f(λ̄) dλ̄/dF for unit rest direction ``a0`` (..., 3),
    excitation ``u`` (...,) and ``sigma_max`` (...,) Pa."""
    *_, f, _, dlb = _fibre_parts(F, a0, u, sigma_max, params)
    return np.asarray(f)[..., None, None] * dlb


def blemker_cauchy_stress(
    F: np.ndarray,
    a0: np.ndarray,
    u: np.ndarray,
    sigma_max: np.ndarray,
    params: BlemkerParams = BlemkerParams(),  # noqa: B008
) -> np.ndarray:
    """(..., 3, 3) Cauchy fibre stress (λ̄ f / J)(a⊗a - I/3), the form Blemker 2005 writes."""
    J, _, _, a, _, lb, f, _, _ = _fibre_parts(F, a0, u, sigma_max, params)
    aa = np.einsum("...i,...j->...ij", a, a)
    return (lb * f / J)[..., None, None] * (aa - np.eye(3) / 3.0)


def blemker_stress_derivative(
    F: np.ndarray,
    H: np.ndarray,
    a0: np.ndarray,
    u: np.ndarray,
    sigma_max: np.ndarray,
    params: BlemkerParams = BlemkerParams(),  # noqa: B008
) -> np.ndarray:
    """(..., 3, 3) directional derivative dP[H] of :func:`blemker_stress`."""
    J, g, lam, a, j13, lb, f, df, dlb = _fibre_parts(F, a0, u, sigma_max, params)
    e = lambda s: np.asarray(s)[..., None, None]  # noqa: E731
    jh = _ddot(g, H)
    dg = -_mm(_mm(g, _tr(H)), g)
    ha0 = np.einsum("...ij,...j->...i", H, a0)
    da = (ha0 - a * np.einsum("...i,...i->...", a, ha0)[..., None]) / lam[..., None]
    aa0 = np.einsum("...i,...j->...ij", a, a0)
    hl = _ddot(dlb, H)
    ddlb = (
        -(1.0 / 3.0) * e(jh * j13) * aa0
        + e(j13) * np.einsum("...i,...j->...ij", da, a0)
        - (1.0 / 3.0) * e(hl) * g
        - e(lb / 3.0) * dg
    )
    return e(df * hl) * dlb + e(f) * ddlb
