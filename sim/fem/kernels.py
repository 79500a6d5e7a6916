"""Warp kernels of the hex8 total-Lagrangian element (2x2x2 Gauss), and one launcher each.

The point laws (``@wp.func``) mirror :mod:`sim.fem.material` line by line; the tangents
are its directional derivatives written out as 9x9 matrices (:func:`mr_tangent`,
:func:`fibre_tangent`). One thread per element; element force vectors are atomically added
to the nodal force array and element stiffness entries to the values of a CSR matrix whose
pattern :mod:`sim.fem.assembly` computed once (``base[e, a, b] + stride[e, a] * i + j`` is
the position of the entry for DOF i of local node a and DOF j of local node b; -1 skips the
block).

Element energy (Q1-P0, one pressure per element)::

    Π_e = s_e ∫ W_dev(F) dV + s_e V_e κ/2 (θ_e-1)² + Σ_fibres ∫ W_f(λ̄) dV,   θ_e = v_e/V_e

with s_e the element's stiffness scale. Forces are ∂Π/∂x (internal forces), the tangent
∂²Π/∂x². All arithmetic is float64.

Warp is initialised lazily (:func:`ensure_device`), not on import.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from sim.fem.threads import cores, share

f64 = wp.float64
_lock = threading.Lock()
_ready: set[str] = set()
wp.set_module_options({"max_unroll": 1, "enable_backward": False})
mat83d = wp.types.matrix(shape=(8, 3), dtype=f64)
mat2424d = wp.types.matrix(shape=(24, 24), dtype=f64)
mat99d = wp.types.matrix(shape=(9, 9), dtype=f64)


def default_device() -> str:
    """The Warp device used when none is given: ``$GLOSSPLAN_DEVICE`` or ``"cpu"``."""
    return os.environ.get("GLOSSPLAN_DEVICE", "cpu")


def ensure_device(device: str | None) -> str:
    """Initialise Warp and load (compile on first use) this module's kernels for ``device``."""
    device = device or default_device()
    if device in _ready:
        return device
    with _lock:
        if device not in _ready:
            wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # stdout stays clean
            wp.init()
            try:
                available = wp.is_device_available(wp.get_device(device))
            except RuntimeError as exc:  # e.g. "cuda" on a machine without CUDA
                raise ValueError(f"Warp device {device!r} is not available: {exc}") from None
            if not available:
                raise ValueError(f"Warp device {device!r} is not available")
            wp.load_module(device=device)
            _ready.add(device)
    return device


@wp.struct
class MaterialParams:
    c10: f64
    c01: f64
    c11: f64
    c20: f64
    c02: f64
    kappa: f64
    lambda_opt: f64
    lambda_max: f64
    p1: f64
    p2: f64


@wp.func
def mr_stress(F: wp.mat33d, g: wp.mat33d, j13: f64, m: MaterialParams):
    """Deviatoric Mooney-Rivlin PK1 stress dW/dF, given g = F^-T and j13 = J^(-1/3)."""
    C = wp.transpose(F) * F
    I1 = wp.trace(C)
    I2 = f64(0.5) * (I1 * I1 - wp.ddot(C, C))
    j23 = j13 * j13
    j43 = j23 * j23
    dI2 = f64(2.0) * (I1 * F - F * C)
    d1 = j23 * (f64(2.0) * F - (f64(2.0) / f64(3.0)) * I1 * g)
    d2 = j43 * (dI2 - (f64(4.0) / f64(3.0)) * I2 * g)
    a = j23 * I1 - f64(3.0)
    b = j43 * I2 - f64(3.0)
    w1 = m.c10 + m.c11 * b + f64(2.0) * m.c20 * a
    w2 = m.c01 + m.c11 * a + f64(2.0) * m.c02 * b
    return w1 * d1 + w2 * d2


@wp.struct
class MRPoint:
    """The F-dependent quantities of the Mooney-Rivlin law at one point, from which
    :func:`mr_tangent` forms its 9x9 tangent."""

    F: wp.mat33d
    g: wp.mat33d  # F^-T
    C: wp.mat33d
    B: wp.mat33d  # F Fᵀ
    I1: f64
    I2: f64
    j23: f64
    j43: f64
    dI2: wp.mat33d
    w1: f64  # ∂W/∂Ī1
    w2: f64  # ∂W/∂Ī2


@wp.func
def mr_point(F: wp.mat33d, m: MaterialParams):
    """The :class:`MRPoint` of F."""
    st = MRPoint()
    J = wp.determinant(F)
    st.F = F
    st.g = wp.transpose(wp.inverse(F))
    st.C = wp.transpose(F) * F
    st.B = F * wp.transpose(F)
    st.I1 = wp.trace(st.C)
    st.I2 = f64(0.5) * (st.I1 * st.I1 - wp.ddot(st.C, st.C))
    st.j23 = wp.pow(J, f64(-2.0) / f64(3.0))
    st.j43 = st.j23 * st.j23
    st.dI2 = f64(2.0) * (st.I1 * F - F * st.C)
    a = st.j23 * st.I1 - f64(3.0)
    b = st.j43 * st.I2 - f64(3.0)
    st.w1 = m.c10 + m.c11 * b + f64(2.0) * m.c20 * a
    st.w2 = m.c01 + m.c11 * a + f64(2.0) * m.c02 * b
    return st


@wp.func
def blemker_active(r: f64):
    """Active force-length curve fa(r); returns (fa, dfa/dr)."""
    fa = f64(0.0)
    dfa = f64(0.0)
    if r >= f64(0.4) and r <= f64(0.6):
        fa = f64(9.0) * (r - f64(0.4)) * (r - f64(0.4))
        dfa = f64(18.0) * (r - f64(0.4))
    elif r > f64(0.6) and r < f64(1.4):
        fa = f64(1.0) - f64(4.0) * (r - f64(1.0)) * (r - f64(1.0))
        dfa = f64(-8.0) * (r - f64(1.0))
    elif r >= f64(1.4) and r <= f64(1.6):
        fa = f64(9.0) * (r - f64(1.6)) * (r - f64(1.6))
        dfa = f64(18.0) * (r - f64(1.6))
    return wp.vec2d(fa, dfa)


@wp.func
def blemker_passive(r: f64, m: MaterialParams):
    """Passive curve fp(r) with its C¹ linear continuation past λmax/λopt; (fp, dfp/dr)."""
    rmax = m.lambda_max / m.lambda_opt
    fp = f64(0.0)
    dfp = f64(0.0)
    if r > f64(1.0) and r <= rmax:
        ex = wp.exp(m.p2 * (r - f64(1.0)))
        fp = m.p1 * (ex - f64(1.0))
        dfp = m.p1 * m.p2 * ex
    elif r > rmax:
        emax = wp.exp(m.p2 * (rmax - f64(1.0)))
        fp = m.p1 * (emax - f64(1.0)) + m.p1 * m.p2 * emax * (r - rmax)
        dfp = m.p1 * m.p2 * emax
    return wp.vec2d(fp, dfp)


@wp.func
def fibre_force(lb: f64, u: f64, smax: f64, m: MaterialParams):
    """Blemker fibre at stretch λ̄ = lb: returns (f, df/dλ̄) with
    f = σmax (u fa(r) + fp(r)) / λopt, r = λ̄/λopt."""
    r = lb / m.lambda_opt
    act = blemker_active(r)
    pas = blemker_passive(r, m)
    f = smax * (u * act[0] + pas[0]) / m.lambda_opt
    df = smax * (u * act[1] + pas[1]) / (m.lambda_opt * m.lambda_opt)
    return wp.vec2d(f, df)


@wp.func
def stretch_gradient(F: wp.mat33d, g: wp.mat33d, j13: f64, a0: wp.vec3d):
    """dλ̄/dF = J^(-1/3) a⊗a0 - (λ̄/3) F^-T for λ̄ = |F a0| J^(-1/3), given g = F^-T and
    j13 = J^(-1/3)."""
    fa0 = F * a0
    lam = wp.length(fa0)
    return j13 * wp.outer(fa0 / lam, a0) - (j13 * lam / f64(3.0)) * g


@wp.func
def block33(A: mat99d, i: int, j: int):
    """The 3x3 block [3i+k, 3j+l] (k, l < 3) of a 9x9 tangent."""
    r = 3 * i
    c = 3 * j
    return wp.mat33d(
        A[r, c],
        A[r, c + 1],
        A[r, c + 2],
        A[r + 1, c],
        A[r + 1, c + 1],
        A[r + 1, c + 2],
        A[r + 2, c],
        A[r + 2, c + 1],
        A[r + 2, c + 2],
    )


@wp.func
def mr_tangent(st: MRPoint, m: MaterialParams, s: f64, pJ: f64):
    """The material tangent of s P_mr + pJ F^-T (the scaled Mooney-Rivlin stress and the
    pressure's volumetric stress) as a symmetric 9x9 matrix, entry [3i+k, 3j+l] =
    ∂P_ik/∂F_jl, in closed form (the formulas of
    :func:`sim.fem.material.mooney_rivlin_stress_derivative` for H = e_j ⊗ e_l):

        ∂²Ī1 = J^(-2/3) [2 δij δkl - 4/3 (F⊗g + g⊗F) + 4/9 I1 g⊗g + 2/3 I1 g_il g_jk]
        ∂²Ī2 = J^(-4/3) [∂²I2 - 4/3 (g⊗∂I2 + ∂I2⊗g) + 16/9 I2 g⊗g + 4/3 I2 g_il g_jk]
        ∂²I2 = 2 (2 F⊗F + I1 δij δkl - δij C_lk - F_il F_jk - B_ij δkl)
        ∂(pJ g) = pJ (g⊗g - g_il g_jk)

    plus the outer products of ∂Ī1, ∂Ī2 weighted by W's second derivatives. The outer
    products all lie in the span of F, g = F^-T and ∂I2, so they are one 3x3 form S there.
    (The point's matrices are copied out of the struct once: Warp loads a whole struct
    member for each element read, which took 60 % of this function's time.)"""
    F = st.F
    g = st.g
    D = st.dI2
    C = st.C
    B = st.B
    w1 = s * st.w1
    w2 = s * st.w2
    a1 = w1 * st.j23
    a2 = w2 * st.j43
    third = f64(1.0) / f64(3.0)
    c1 = wp.vec3d(f64(2.0) * st.j23, f64(-2.0) * third * st.I1 * st.j23, f64(0.0))  # ∂Ī1
    c2 = wp.vec3d(f64(0.0), f64(-4.0) * third * st.I2 * st.j43, st.j43)  # ∂Ī2 in (F, g, ∂I2)
    S = s * (
        f64(2.0) * m.c20 * wp.outer(c1, c1)
        + m.c11 * (wp.outer(c1, c2) + wp.outer(c2, c1))
        + f64(2.0) * m.c02 * wp.outer(c2, c2)
    )
    S[0, 0] = S[0, 0] + f64(4.0) * a2
    S[0, 1] = S[0, 1] - f64(4.0) * third * a1
    S[1, 0] = S[1, 0] - f64(4.0) * third * a1
    S[1, 1] = S[1, 1] + f64(4.0) / f64(9.0) * st.I1 * a1 + f64(16.0) / f64(9.0) * st.I2 * a2 + pJ
    S[1, 2] = S[1, 2] - f64(4.0) * third * a2
    S[2, 1] = S[2, 1] - f64(4.0) * third * a2
    alpha = f64(2.0) * a1 + f64(2.0) * st.I1 * a2  # δij δkl
    beta = f64(2.0) * third * st.I1 * a1 + f64(4.0) * third * st.I2 * a2 - pJ  # g_il g_jk
    gamma = f64(-2.0) * a2  # δij C_lk, F_il F_jk and B_ij δkl
    # the 3x3 block (i, j) of entries [3i+k, 3j+l], with X = (F, g, ∂I2) and Z_m = Σ_n S_mn X_n:
    # Σ_m Z_m[i] ⊗ X_m[j] + β g[j] ⊗ g[i] + γ F[j] ⊗ F[i] + γ B_ij I + δij (γ Cᵀ + α I)
    # (rows X[i] of the matrices); blocks j < i are the transposes
    Z0 = S[0, 0] * F + S[0, 1] * g + S[0, 2] * D
    Z1 = S[1, 0] * F + S[1, 1] * g + S[1, 2] * D
    Z2 = S[2, 0] * F + S[2, 1] * g + S[2, 2] * D
    eye = wp.identity(n=3, dtype=f64)
    diagonal = gamma * wp.transpose(C) + alpha * eye
    A = mat99d()
    for i in range(3):
        for j in range(i, 3):
            M = (
                wp.outer(Z0[i], F[j])
                + wp.outer(Z1[i], g[j])
                + wp.outer(Z2[i], D[j])
                + beta * wp.outer(g[j], g[i])
                + gamma * wp.outer(F[j], F[i])
                + (gamma * B[i, j]) * eye
            )
            if i == j:
                M = M + diagonal
            for k in range(3):  # the block and its mirror image (A is symmetric)
                for l in range(3):
                    A[3 * i + k, 3 * j + l] = M[k, l]
                    A[3 * j + l, 3 * i + k] = M[k, l]
    return A


@wp.func
def fibre_tangent(
    F: wp.mat33d, g: wp.mat33d, j13: f64, a0: wp.vec3d, u: f64, smax: f64, m: MaterialParams
):
    """The material tangent of the fibre stress f(λ̄) ∂λ̄/∂F (rest direction a0,
    excitation u, σmax), 9x9 as in :func:`mr_tangent`, in closed form (the formula of
    :func:`sim.fem.material.blemker_stress_derivative`): with a = F a0/|F a0|,
    n = a⊗a0 and ∂λ̄ = J^(-1/3) n - λ̄/3 g,

        f' ∂λ̄⊗∂λ̄ + f [-J^(-1/3)/3 (g⊗n + n⊗g) + λ̄/9 g⊗g + λ̄/3 g_il g_jk
                       + J^(-1/3)/|F a0| (δij - a_i a_j) a0_k a0_l]"""
    fa0 = F * a0
    lam = wp.length(fa0)
    a = fa0 / lam
    lb = j13 * lam
    ff = fibre_force(lb, u, smax, m)
    f = ff[0]
    A = mat99d()
    if f == f64(0.0) and ff[1] == f64(0.0):
        return A  # a slack, unexcited fibre: every term is zero
    third = f64(1.0) / f64(3.0)
    # the outer products in the span of n and g
    dl = wp.vec2d(j13, -lb * third)  # ∂λ̄
    snn = ff[1] * dl[0] * dl[0]
    sng = ff[1] * dl[0] * dl[1] - f * j13 * third
    sgg = ff[1] * dl[1] * dl[1] + f * lb / f64(9.0)
    beta = f * lb * third
    proj = f * j13 / lam
    # block (i, j), as in mr_tangent: (snn a_i a_j + proj (δij - a_i a_j)) a0 ⊗ a0
    # + sng (a_j g[i] ⊗ a0 + a_i a0 ⊗ g[j]) + sgg g[i] ⊗ g[j] + β g[j] ⊗ g[i]
    aa = wp.outer(a0, a0)
    for i in range(3):
        for j in range(i, 3):
            pij = -a[i] * a[j]
            if i == j:
                pij += f64(1.0)
            M = (
                (snn * a[i] * a[j] + proj * pij) * aa
                + (sng * a[j]) * wp.outer(g[i], a0)
                + (sng * a[i]) * wp.outer(a0, g[j])
                + sgg * wp.outer(g[i], g[j])
                + beta * wp.outer(g[j], g[i])
            )
            for k in range(3):  # the block and its mirror image (A is symmetric)
                for l in range(3):
                    A[3 * i + k, 3 * j + l] = M[k, l]
                    A[3 * j + l, 3 * i + k] = M[k, l]
    return A


@wp.struct
class HexArrays:
    """Mesh data on a device: hexes (E, 8), reference shape gradients ∇N (E, 8q, 8n),
    Gauss weights x det(dX/dr) (E, 8q), rest volumes (E,), CSR scatter base (E, 8, 8) and
    row stride (E, 8)."""

    nodes: wp.array2d(dtype=wp.int32)
    grads: wp.array3d(dtype=wp.vec3d)
    wdv: wp.array2d(dtype=f64)
    vol0: wp.array(dtype=f64)
    base: wp.array3d(dtype=wp.int32)
    stride: wp.array2d(dtype=wp.int32)


@wp.struct
class ModelArrays:
    """Per-element stiffness scale (E,) and fibre entries sorted by element: entries
    start[e]..start[e+1]-1 belong to element e; unit rest direction, excitation, σmax."""

    scale: wp.array(dtype=f64)
    start: wp.array(dtype=wp.int32)
    direction: wp.array(dtype=wp.vec3d)
    excitation: wp.array(dtype=f64)
    sigma_max: wp.array(dtype=f64)
    u_scale: f64


@wp.func
def gauss_F(x: wp.array(dtype=wp.vec3d), h: HexArrays, e: int, q: int):
    """Deformation gradient F = Σ_a x_a ⊗ ∇N_a at Gauss point q of element e."""
    F = wp.mat33d()
    for a in range(8):
        F += wp.outer(x[h.nodes[e, a]], h.grads[e, q, a])
    return F


@wp.func
def element_volume_ratio(x: wp.array(dtype=wp.vec3d), h: HexArrays, e: int):
    """Returns (θ_e = v_e/V_e, min over Gauss points of det F)."""
    v = f64(0.0)
    jmin = f64(1.0e30)
    for q in range(8):
        J = wp.determinant(gauss_F(x, h, e, q))
        v += h.wdv[e, q] * J
        jmin = wp.min(jmin, J)
    return wp.vec2d(v / h.vol0[e], jmin)


@wp.func
def gauss_stress(F: wp.mat33d, p: f64, e: int, m: MaterialParams, d: ModelArrays):
    """Total PK1 stress at a Gauss point: s P_mr + p J F^-T + Σ fibre stresses (F^-T,
    det F and J^(-1/3) computed once for all terms)."""
    J = wp.determinant(F)
    g = wp.transpose(wp.inverse(F))
    j13 = wp.pow(J, f64(-1.0) / f64(3.0))
    P = d.scale[e] * mr_stress(F, g, j13, m) + (p * J) * g
    for k in range(d.start[e], d.start[e + 1]):
        a0 = d.direction[k]
        lb = j13 * wp.length(F * a0)
        ff = fibre_force(lb, d.u_scale * d.excitation[k], d.sigma_max[k], m)
        P += ff[0] * stretch_gradient(F, g, j13, a0)
    return P


@wp.func
def element_nodal_forces(
    x: wp.array(dtype=wp.vec3d), h: HexArrays, m: MaterialParams, d: ModelArrays, e: int, theta: f64
):
    """Element e's internal forces on its 8 nodes, at volume ratio θ (its pressure sκ(θ-1))."""
    p = d.scale[e] * m.kappa * (theta - f64(1.0))
    fe = mat83d()
    for q in range(8):
        F = gauss_F(x, h, e, q)
        P = h.wdv[e, q] * gauss_stress(F, p, e, m, d)
        for a in range(8):
            fe[a] = fe[a] + P * h.grads[e, q, a]
    return fe


@wp.kernel(enable_backward=False)
def forces_kernel(
    x: wp.array(dtype=wp.vec3d),
    h: HexArrays,
    m: MaterialParams,
    d: ModelArrays,
    offset: int,
    f_out: wp.array(dtype=wp.vec3d),
    theta_out: wp.array(dtype=f64),
    jmin_out: wp.array(dtype=f64),
):
    e = wp.tid() + offset
    tj = element_volume_ratio(x, h, e)
    theta_out[e] = tj[0]
    jmin_out[e] = tj[1]
    if tj[1] <= f64(0.0):
        return
    fe = element_nodal_forces(x, h, m, d, e, tj[0])
    for a in range(8):
        wp.atomic_add(f_out, h.nodes[e, a], fe[a])


@wp.kernel(enable_backward=False)
def element_forces_kernel(
    x: wp.array(dtype=wp.vec3d),
    h: HexArrays,
    m: MaterialParams,
    d: ModelArrays,
    offset: int,
    f_out: wp.array2d(dtype=wp.vec3d),
):
    """Each element's own nodal forces (E, 8), as :func:`forces_kernel` computes them before
    assembly (zero for an inverted element)."""
    e = wp.tid() + offset
    tj = element_volume_ratio(x, h, e)
    if tj[1] <= f64(0.0):
        return
    fe = element_nodal_forces(x, h, m, d, e, tj[0])
    for a in range(8):
        f_out[e, a] = fe[a]


@wp.kernel(enable_backward=False)
def tangent_kernel(
    x: wp.array(dtype=wp.vec3d),
    h: HexArrays,
    m: MaterialParams,
    d: ModelArrays,
    pressure: wp.array(dtype=f64),
    offset: int,
    k_out: wp.array(dtype=f64),
):
    e = wp.tid() + offset
    tj = element_volume_ratio(x, h, e)
    if tj[1] <= f64(0.0):
        return
    s = d.scale[e]
    p = s * m.kappa * (tj[0] - f64(1.0))
    if pressure.shape[0] > 0:
        p = pressure[e]  # a mixed (u, p) Newton's iterated pressure
    # volumetric part: (sκ/V) dv⊗dv + p d²v with dv/dx_a = Σ_q w J F^-T ∇N_a; the second
    # (geometric) term is part of the point tangent, as the derivative of the stress pJ F^-T
    bv = mat83d()
    Ke = mat2424d()
    for q in range(8):
        F = gauss_F(x, h, e, q)
        w = h.wdv[e, q]
        st = mr_point(F, m)
        J = wp.determinant(F)
        # the point's whole material tangent: s A_mr + A_p + Σ_fibres A_f (dP[e_j ⊗ g] is
        # linear in the 9x9 tangent, so all terms join before the 24 directions)
        A = mr_tangent(st, m, s, p * J)
        if d.start[e + 1] > d.start[e]:
            j13 = wp.pow(J, f64(-1.0) / f64(3.0))
            for k in range(d.start[e], d.start[e + 1]):
                uk = d.u_scale * d.excitation[k]
                A = A + fibre_tangent(F, st.g, j13, d.direction[k], uk, d.sigma_max[k], m)
        A = w * A
        wJ = w * J
        g = st.g
        G = mat83d()  # ∇N_a at this point, read once (each read of a struct's array
        for a in range(8):  # copies the array's descriptor)
            G[a] = h.grads[e, q, a]
            bv[a] = bv[a] + wJ * (g * G[a])
        # Ke[3a+i, 3b+j] += Σ_kl ∇N_a[k] A[3i+k, 3j+l] ∇N_b[l] = ∇N_a · (A_ij ∇N_b) (A is
        # symmetric), with the nine 3x3 blocks A_ij taken out of A once per point:
        # fixed-size products, which the compiler lays out flat, instead of A's entries read
        # at computed indices for each of the 24 directions (the kernel 25 % faster on one
        # CPU thread, the same values bit for bit)
        A00 = block33(A, 0, 0)
        A01 = block33(A, 0, 1)
        A02 = block33(A, 0, 2)
        A10 = block33(A, 1, 0)
        A11 = block33(A, 1, 1)
        A12 = block33(A, 1, 2)
        A20 = block33(A, 2, 0)
        A21 = block33(A, 2, 1)
        A22 = block33(A, 2, 2)
        for b in range(8):
            gb = G[b]
            v00 = A00 * gb
            v01 = A01 * gb
            v02 = A02 * gb
            v10 = A10 * gb
            v11 = A11 * gb
            v12 = A12 * gb
            v20 = A20 * gb
            v21 = A21 * gb
            v22 = A22 * gb
            c = 3 * b
            for a in range(b + 1):  # blocks a <= b; the tangent is symmetric
                ga = G[a]
                r = 3 * a
                Ke[r, c] += wp.dot(ga, v00)
                Ke[r, c + 1] += wp.dot(ga, v01)
                Ke[r, c + 2] += wp.dot(ga, v02)
                Ke[r + 1, c] += wp.dot(ga, v10)
                Ke[r + 1, c + 1] += wp.dot(ga, v11)
                Ke[r + 1, c + 2] += wp.dot(ga, v12)
                Ke[r + 2, c] += wp.dot(ga, v20)
                Ke[r + 2, c + 1] += wp.dot(ga, v21)
                Ke[r + 2, c + 2] += wp.dot(ga, v22)
    kv = s * m.kappa / h.vol0[e]
    for b in range(8):
        for a in range(b + 1):
            pos = h.base[e, a, b]
            pos_t = h.base[e, b, a]
            st_ = h.stride[e, a]
            st_t = h.stride[e, b]
            for i in range(3):
                for j in range(3):
                    val = Ke[3 * a + i, 3 * b + j] + kv * bv[a, i] * bv[b, j]
                    if pos >= 0:
                        wp.atomic_add(k_out, pos + st_ * i + j, val)
                    if a != b and pos_t >= 0:
                        wp.atomic_add(k_out, pos_t + st_t * j + i, val)


@wp.kernel(enable_backward=False)
def volume_rate_kernel(
    x: wp.array(dtype=wp.vec3d),
    dx: wp.array(dtype=wp.vec3d),
    h: HexArrays,
    theta_out: wp.array(dtype=f64),
    rate_out: wp.array(dtype=f64),
):
    """θ_e = v_e/V_e at x and its derivative along dx, (1/V_e) Σ_q w J F^-T : ∇dx."""
    e = wp.tid()
    v = f64(0.0)
    dv = f64(0.0)
    for q in range(8):
        F = gauss_F(x, h, e, q)
        dF = gauss_F(dx, h, e, q)
        J = wp.determinant(F)
        v += h.wdv[e, q] * J
        if J > f64(0.0):
            dv += h.wdv[e, q] * J * wp.trace(wp.inverse(F) * dF)
    theta_out[e] = v / h.vol0[e]
    rate_out[e] = dv / h.vol0[e]


@wp.kernel(enable_backward=False)
def fibre_unit_forces_kernel(
    x: wp.array(dtype=wp.vec3d),
    h: HexArrays,
    m: MaterialParams,
    element: wp.array(dtype=wp.int32),
    direction: wp.array(dtype=wp.vec3d),
    sigma_max: wp.array(dtype=f64),
    out: wp.array2d(dtype=wp.vec3d),
):
    k = wp.tid()
    e = element[k]
    for q in range(8):
        F = gauss_F(x, h, e, q)
        J = wp.determinant(F)
        if J > f64(0.0):
            j13 = wp.pow(J, f64(-1.0) / f64(3.0))
            g = wp.transpose(wp.inverse(F))
            lb = j13 * wp.length(F * direction[k])
            fa = blemker_active(lb / m.lambda_opt)[0] * sigma_max[k] / m.lambda_opt
            P = (h.wdv[e, q] * fa) * stretch_gradient(F, g, j13, direction[k])
            for a in range(8):
                out[k, a] = out[k, a] - P * h.grads[e, q, a]


def material_params(law, blemker) -> MaterialParams:
    """The :class:`MaterialParams` struct for a MooneyRivlin law and BlemkerParams."""
    m = MaterialParams()
    m.c10, m.c01, m.c11, m.c20, m.c02 = (f64(c) for c in law.coefficients)
    m.kappa = f64(law.kappa)
    m.lambda_opt = f64(blemker.lambda_opt)
    m.lambda_max = f64(blemker.lambda_max)
    m.p1 = f64(blemker.p1)
    m.p2 = f64(blemker.p2)
    return m


def kernel_threads() -> int:
    """CPU threads for the element kernels: ``$GLOSSPLAN_KERNEL_THREADS``, default the cores
    this process may run on. Warp runs a CPU launch on the calling thread (and releases the
    GIL), so the elements are split into this many contiguous ranges launched from as many
    threads, each into its own output array; the outputs are summed. Capped by the calling
    thread's budget (:func:`sim.fem.threads.limited`)."""
    value = os.environ.get("GLOSSPLAN_KERNEL_THREADS")
    return share(max(1, int(value)) if value else cores())


_pool: ThreadPoolExecutor | None = None
_MIN_CHUNK = 256  # elements: below this a second thread costs more than it saves


def _element_ranges(count: int, device: str) -> list[tuple[int, int]]:
    """Contiguous (offset, size) element ranges, one per kernel thread (one on a GPU)."""
    parts = 1 if not device.startswith("cpu") else min(kernel_threads(), count // _MIN_CHUNK)
    parts = max(parts, 1)
    bounds = np.linspace(0, count, parts + 1).astype(int)
    return [(int(a), int(b - a)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _run_ranges(launch, ranges: list[tuple[int, int]]) -> list:
    """``launch(offset, size)`` for each range, on the worker pool when there are several."""
    global _pool
    if len(ranges) == 1:
        return [launch(*ranges[0])]
    with _lock:
        if _pool is None or _pool._max_workers < len(ranges):  # noqa: SLF001
            _pool = ThreadPoolExecutor(max_workers=len(ranges), thread_name_prefix="fe-kernel")
        pool = _pool
    return list(pool.map(lambda r: launch(*r), ranges))


def launch_forces(x: wp.array, h: HexArrays, m: MaterialParams, d: ModelArrays, device: str):
    """Internal forces (N, 3), volume ratios θ (E,) and min det F (E,) as NumPy arrays."""
    n_el = h.nodes.shape[0]
    theta = wp.zeros(n_el, dtype=f64, device=device)
    jmin = wp.zeros(n_el, dtype=f64, device=device)

    def launch(offset: int, size: int) -> np.ndarray:
        f = wp.zeros(x.shape[0], dtype=wp.vec3d, device=device)
        wp.launch(
            forces_kernel,
            dim=size,
            inputs=[x, h, m, d, offset],
            outputs=[f, theta, jmin],  # θ and det F: each element written by one range
            device=device,
        )
        return f.numpy()

    parts = _run_ranges(launch, _element_ranges(n_el, device))
    return sum(parts[1:], parts[0]), theta.numpy(), jmin.numpy()


def launch_element_forces(
    x: wp.array, h: HexArrays, m: MaterialParams, d: ModelArrays, device: str
) -> np.ndarray:
    """(E, 8, 3): each element's nodal forces before assembly (:func:`launch_forces` sums
    them by node)."""
    n_el = h.nodes.shape[0]
    f = wp.zeros((n_el, 8), dtype=wp.vec3d, device=device)

    def launch(offset: int, size: int) -> None:
        wp.launch(
            element_forces_kernel, dim=size, inputs=[x, h, m, d, offset], outputs=[f], device=device
        )  # each range writes its own elements' rows

    _run_ranges(launch, _element_ranges(n_el, device))
    return f.numpy()


def launch_tangent(
    x: wp.array,
    h: HexArrays,
    m: MaterialParams,
    d: ModelArrays,
    nnz: int,
    device: str,
    pressure: np.ndarray | None = None,
) -> np.ndarray:
    """(nnz,) CSR values of the tangent stiffness on the pattern that ``h.base`` encodes.
    ``pressure`` (E,) Pa: the element pressures of the geometric stiffness term p ∂²v/∂x²
    (default: the displacement formulation's sκ(θ-1))."""
    p = np.zeros(0) if pressure is None else np.asarray(pressure, dtype=float)
    if p.size and p.shape != (h.nodes.shape[0],):
        raise ValueError(f"pressure must have one value per element, got {p.shape}")
    p_arr = wp.array(p, dtype=f64, device=device)

    def launch(offset: int, size: int) -> np.ndarray:
        k = wp.zeros(nnz, dtype=f64, device=device)
        wp.launch(
            tangent_kernel, dim=size, inputs=[x, h, m, d, p_arr, offset], outputs=[k], device=device
        )
        return k.numpy()

    parts = _run_ranges(launch, _element_ranges(h.nodes.shape[0], device))
    out = parts[0]
    for p in parts[1:]:
        out += p
    return out


def launch_volume_rate(x: wp.array, dx: wp.array, h: HexArrays, device: str):
    """(θ (E,), dθ/dx · dx (E,)) as NumPy arrays."""
    n_el = h.nodes.shape[0]
    theta = wp.zeros(n_el, dtype=f64, device=device)
    rate = wp.zeros(n_el, dtype=f64, device=device)
    wp.launch(volume_rate_kernel, dim=n_el, inputs=[x, dx, h], outputs=[theta, rate], device=device)
    return theta.numpy(), rate.numpy()


def launch_fibre_unit_forces(
    x: wp.array,
    h: HexArrays,
    m: MaterialParams,
    element: wp.array,
    direction: wp.array,
    sigma_max: wp.array,
    device: str,
) -> np.ndarray:
    """(M, 8, 3): nodal force each fibre entry's active stress exerts per unit excitation."""
    count = element.shape[0]
    out = wp.zeros((count, 8), dtype=wp.vec3d, device=device)
    if count:
        wp.launch(
            fibre_unit_forces_kernel,
            dim=count,
            inputs=[x, h, m, element, direction, sigma_max],
            outputs=[out],
            device=device,
        )
    return out.numpy().reshape(count, 8, 3)
