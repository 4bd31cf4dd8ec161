"""The element terms of :class:`torchcont.model.rod.TangentTerms` in scalars, for one element (numba)."""

from __future__ import annotations

from numba import njit

from ._element_hessian import element_hessian
from .jit import JIT


@njit(inline="always", **JIT)
def element_gradient(a, b, lr, D, F, w0, g_a, g_b, qg, dvec, en):
    """The first-order part of one element's terms in scalars: g_a, g_b, qg, dvec, energy en.

    u = vec(ā ⊗ b) (Eq. 5), T_k(x, y) = xᵀS_k y (Eq. 41), S_F = Σ_k F_k S_k, and the chart
    gradient ½Q(x)ᵀ∂Π/∂x, whose columns Q(x) = right_basis(x) are the rows of G_kᵀx.
    """
    a0, a1, a2, a3 = a[0], a[1], a[2], a[3]
    b0, b1, b2, b3 = b[0], b[1], b[2], b[3]
    F0, F1, F2 = F[0], F[1], F[2]
    l3 = lr / 3.0
    u1 = a0 * b1 - a1 * b0 - a2 * b3 + a3 * b2
    u2 = a0 * b2 + a1 * b3 - a2 * b0 - a3 * b1
    u3 = a0 * b3 - a1 * b2 + a2 * b1 - a3 * b0
    e1, e2, e3 = 2.0 * u1 / lr - w0[0], 2.0 * u2 / lr - w0[1], 2.0 * u3 / lr - w0[2]  # ω − ω0
    m1, m2, m3 = 2.0 * D[0] * e1, 2.0 * D[1] * e2, 2.0 * D[2] * e3  # 2·moment
    en[0] = 0.25 * lr * (m1 * e1 + m2 * e2 + m3 * e3)  # ½ l (ω − ω0)ᵀD(ω − ω0), Eq. 11
    taa0 = 2.0 * (a0 * a2 + a1 * a3)
    taa1 = 2.0 * (a2 * a3 - a0 * a1)
    taa2 = a0 * a0 - a1 * a1 - a2 * a2 + a3 * a3
    tbb0 = 2.0 * (b0 * b2 + b1 * b3)
    tbb1 = 2.0 * (b2 * b3 - b0 * b1)
    tbb2 = b0 * b0 - b1 * b1 - b2 * b2 + b3 * b3
    tab0 = a0 * b2 + a2 * b0 + a1 * b3 + a3 * b1
    tab1 = -a0 * b1 - a1 * b0 + a2 * b3 + a3 * b2
    tab2 = a0 * b0 - a1 * b1 - a2 * b2 + a3 * b3
    dvec[0] = l3 * (taa0 + tab0 + tbb0)
    dvec[1] = l3 * (taa1 + tab1 + tbb1)
    dvec[2] = l3 * (taa2 + tab2 + tbb2)
    mu = m1 * u1 + m2 * u2 + m3 * u3
    qg[0] = mu + l3 * (F0 * (2.0 * taa0 + tab0) + F1 * (2.0 * taa1 + tab1) + F2 * (2.0 * taa2 + tab2))
    qg[1] = mu + l3 * (F0 * (tab0 + 2.0 * tbb0) + F1 * (tab1 + 2.0 * tbb1) + F2 * (tab2 + 2.0 * tbb2))
    # ∂Π/∂a = Σ 2m_k G_k b + (l/3) S_F (2a + b),  ∂Π/∂b = Σ 2m_k G_kᵀa + (l/3) S_F (a + 2b)
    x0, x1, x2, x3 = l3 * (2.0 * a0 + b0), l3 * (2.0 * a1 + b1), l3 * (2.0 * a2 + b2), l3 * (2.0 * a3 + b3)
    ga0 = m1 * b1 + m2 * b2 + m3 * b3 + F0 * x2 - F1 * x1 + F2 * x0
    ga1 = -m1 * b0 + m2 * b3 - m3 * b2 + F0 * x3 - F1 * x0 - F2 * x1
    ga2 = -m1 * b3 - m2 * b0 + m3 * b1 + F0 * x0 + F1 * x3 - F2 * x2
    ga3 = m1 * b2 - m2 * b1 - m3 * b0 + F0 * x1 + F1 * x2 + F2 * x3
    x0, x1, x2, x3 = l3 * (a0 + 2.0 * b0), l3 * (a1 + 2.0 * b1), l3 * (a2 + 2.0 * b2), l3 * (a3 + 2.0 * b3)
    gb0 = -m1 * a1 - m2 * a2 - m3 * a3 + F0 * x2 - F1 * x1 + F2 * x0
    gb1 = m1 * a0 - m2 * a3 + m3 * a2 + F0 * x3 - F1 * x0 - F2 * x1
    gb2 = m1 * a3 + m2 * a0 - m3 * a1 + F0 * x0 + F1 * x3 - F2 * x2
    gb3 = -m1 * a2 + m2 * a1 + m3 * a0 + F0 * x1 + F1 * x2 + F2 * x3
    g_a[0] = 0.5 * (-a1 * ga0 + a0 * ga1 + a3 * ga2 - a2 * ga3)
    g_a[1] = 0.5 * (-a2 * ga0 - a3 * ga1 + a0 * ga2 + a1 * ga3)
    g_a[2] = 0.5 * (-a3 * ga0 + a2 * ga1 - a1 * ga2 + a0 * ga3)
    g_b[0] = 0.5 * (-b1 * gb0 + b0 * gb1 + b3 * gb2 - b2 * gb3)
    g_b[1] = 0.5 * (-b2 * gb0 - b3 * gb1 + b0 * gb2 + b1 * gb3)
    g_b[2] = 0.5 * (-b3 * gb0 + b2 * gb1 - b1 * gb2 + b0 * gb3)


@njit(inline="always", **JIT)
def element_second(a, b, lr, D, F, w0, mc, Taa, Tab, Tbb, Da, Db):
    """The second-order part of one element's terms (rod.TangentTerms, same formulas): Taa, Tab,
    Tbb, Da, Db (3, 3). ``mc`` (6) is scratch for the moment and the factors 4·D_k/l_r. (A separate
    function under ``if hessian`` in the assembly: inlined into one function with the first-order
    part, it slowed the first-order pass that every line-search evaluation runs ~5×.)"""
    m = mc[0:3]
    c = mc[3:6]
    a0, a1, a2, a3 = a[0], a[1], a[2], a[3]
    b0, b1, b2, b3 = b[0], b[1], b[2], b[3]
    m[0] = D[0] * (2.0 * (a0 * b1 - a1 * b0 - a2 * b3 + a3 * b2) / lr - w0[0])
    m[1] = D[1] * (2.0 * (a0 * b2 + a1 * b3 - a2 * b0 - a3 * b1) / lr - w0[1])
    m[2] = D[2] * (2.0 * (a0 * b3 - a1 * b2 + a2 * b1 - a3 * b0) / lr - w0[2])
    for k in range(3):
        c[k] = 4.0 * D[k] / lr
    element_hessian(a, b, lr, F, m, c, Taa, Tab, Tbb, Da, Db)
