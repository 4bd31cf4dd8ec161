"""The node assembly of :meth:`torchcont.solver.residuals.RodProblem.evaluate` for one sample, with
contact slots, and the backbone sums of Eqs. 26–27 (numba)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .elements import element_gradient, element_second
from .jit import JIT


@njit(**JIT)
def evaluate(q, y, D, gforces, target, w0, C, energy, hessian, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope):
    """Residual (Fn (n, 3), Ft (h0 + m)) of one sample and, with ``hessian``, its Jacobian
    blocks, as residuals.RodProblem.evaluate: Jd, Ju (n, 3, 3) (Jl = Ju shifted and
    transposed), Jt (n, 3, 3) = ∂r_n/∂δ_j (the tip rows; Jy's tip columns are Jtᵀ) and, for the
    m contacts, Jc (n, m, 3) = ∂(n_c·r_c)/∂δ_j and the branch slopes cslope (m) (the contact
    rows are cslope·Jc, their force columns −Jcᵀ, Jty = diag(0, 1/ρ)).

    C = (W (m, n), normals (m, 3), offsets h (m), multipliers λ (m), 1/ρ (1,), frozen mode (1,),
    frozen branches (m,), scratch (m,)): the contact slots (RodProblem.contact_*), m ≥ 0.
    y = (μ (3), f (m)) for kkt (h0 = 3 tip unknowns and rows), y = f (m) for the forward model
    with contacts (h0 = 0). Returns (½‖F‖², ‖F‖∞), or with ``energy`` (the forward model with
    conservative loads, y = 0, its tip rows ignored) (E_t, ‖Fn‖∞): the total potential of Eq. 11
    and the loads (RodProblem.residual_and_energy).
    """
    Wc, Nc, hc, lamc, inv_rho, frz_mode, frz, rc = C
    m = hc.shape[0]
    h0 = y.shape[0] - m  # 3 (kkt: the tip multiplier) or 0 (forward: no tip unknowns, no tip rows)
    n = Fn.shape[0]
    lr = 1.0 / n
    g_a = ws[0:3]
    g_b = ws[3:6]
    qg = ws[6:8]
    dv = ws[8:11]
    F = ws[11:14]
    Taa = ws[14:23].reshape(3, 3)
    Tab = ws[23:32].reshape(3, 3)
    Tbb = ws[32:41].reshape(3, 3)
    Da = ws[41:50].reshape(3, 3)
    Db = ws[50:59].reshape(3, 3)
    qgn = ws[59:60]
    en = ws[60:61]
    mc = ws[64:70]
    total = 0.0
    for k in range(h0):
        Ft[k] = -target[k]
    for c in range(m):
        rc[c] = 0.0
        if hessian:
            for j in range(n):
                for k in range(3):
                    Jc[j, c, k] = 0.0
    for e in range(n):  # element e: a = q_e, b = q_{e+1}; node rows j = e − 1 (as a), e (as b)
        for k in range(3):
            F[k] = gforces[e, k] + (y[k] if h0 else 0.0)
        for c in range(m):  # Eqs. 34–36: a contact force f·n at r_c works through every element before it
            wf = Wc[c, e] * y[h0 + c]
            if wf != 0.0:
                for k in range(3):
                    F[k] -= wf * Nc[c, k]
        element_gradient(q[e], q[e + 1], lr, D, F, w0[e], g_a, g_b, qg, dv, en)  # the terms of rod.TangentTerms
        if hessian:
            element_second(q[e], q[e + 1], lr, D, F, w0[e], mc, Taa, Tab, Tbb, Da, Db)
        total += en[0] + F[0] * dv[0] + F[1] * dv[1] + F[2] * dv[2]
        for k in range(3):
            if h0:
                Ft[k] += dv[k]
            Fn[e, k] = g_b[k]
            if e:
                Fn[e - 1, k] += g_a[k]
        for c in range(m):
            w = Wc[c, e]
            if w == 0.0:
                continue
            rc[c] += w * (Nc[c, 0] * dv[0] + Nc[c, 1] * dv[1] + Nc[c, 2] * dv[2])
            if hessian:
                for j in range(3):
                    Jc[e, c, j] += w * (Nc[c, 0] * Db[0, j] + Nc[c, 1] * Db[1, j] + Nc[c, 2] * Db[2, j])
                    if e:
                        Jc[e - 1, c, j] += w * (Nc[c, 0] * Da[0, j] + Nc[c, 1] * Da[1, j] + Nc[c, 2] * Da[2, j])
        if hessian:
            for i in range(3):
                for j in range(3):
                    Jd[e, i, j] = Tbb[i, j]
                    Jt[e, i, j] = Db[i, j]
                    if e:
                        Jd[e - 1, i, j] += Taa[i, j]
                        Jt[e - 1, i, j] += Da[i, j]
                        Ju[e - 1, i, j] = Tab[i, j]
            if e:
                qgn[0] += qg[0]  # node e − 1 now has both of its elements
                for i in range(3):
                    Jd[e - 1, i, i] -= 0.25 * qgn[0]
            qgn[0] = qg[1]
    if hessian:
        for i in range(3):
            Jd[n - 1, i, i] -= 0.25 * qgn[0]
            for j in range(3):
                Ju[n - 1, i, j] = 0.0
    for c in range(m):  # (f − max(0, λ − ρc))/ρ, c = n·r_c − h (residuals.RodProblem._contact_rows)
        s = lamc[c] - (rc[c] - hc[c]) / inv_rho[0]
        engaged = frz[c] if frz_mode[0] else s > 0.0
        Ft[h0 + c] = (y[h0 + c] - (s if engaged else 0.0)) * inv_rho[0]
        cslope[c] = 1.0 if engaged else 0.0
    cost = 0.0
    res = 0.0
    for e in range(n):
        for k in range(3):
            v = Fn[e, k]
            cost += v * v
            res = max(res, abs(v))
    if energy:
        if not (math.isfinite(total) and math.isfinite(res)):
            return math.inf, math.inf
        return total, res
    for k in range(h0 + m):
        cost += Ft[k] * Ft[k]
        res = max(res, abs(Ft[k]))
    if not (math.isfinite(cost) and math.isfinite(res)):
        return math.inf, math.inf
    return 0.5 * cost, res


@njit(**JIT)
def displacements(q, lr, d):
    """rod.element_displacements of one sample: d_i = (l_r/3)(T(a, a) + T(a, b) + T(b, b)), Eq. 26."""
    l3 = lr / 3.0
    for e in range(q.shape[0] - 1):
        a0, a1, a2, a3 = q[e, 0], q[e, 1], q[e, 2], q[e, 3]
        b0, b1, b2, b3 = q[e + 1, 0], q[e + 1, 1], q[e + 1, 2], q[e + 1, 3]
        d[e, 0] = l3 * (2.0 * (a0 * a2 + a1 * a3) + a0 * b2 + a2 * b0 + a1 * b3 + a3 * b1 + 2.0 * (b0 * b2 + b1 * b3))
        d[e, 1] = l3 * (2.0 * (a2 * a3 - a0 * a1) - a0 * b1 - a1 * b0 + a2 * b3 + a3 * b2 + 2.0 * (b2 * b3 - b0 * b1))
        d[e, 2] = l3 * (
            a0 * a0 - a1 * a1 - a2 * a2 + a3 * a3 + a0 * b0 - a1 * b1 - a2 * b2 + a3 * b3
            + b0 * b0 - b1 * b1 - b2 * b2 + b3 * b3
        )  # fmt: skip


@njit(**JIT)
def positions(q, lr, d, pos):
    """rod.positions of one sample relative to its base: d (n, 3) and r_0..r_n (n+1, 3)."""
    displacements(q, lr, d)
    pos[0, :] = 0.0
    for e in range(d.shape[0]):
        for k in range(3):
            pos[e + 1, k] = pos[e, k] + d[e, k]


@njit(parallel=True, **JIT)
def positions_batch(q, lr, pos):
    """rod.positions of every sample relative to its base: q (B, n+1, 4) → pos (B, n+1, 3)."""
    for b in prange(q.shape[0]):
        d = np.empty((q.shape[1] - 1, 3))
        positions(q[b], lr, d, pos[b])


@njit(parallel=True, **JIT)
def evaluate_batch(q, y, D, gforces, target, w0, contacts, hessian, Fn, Ft, Jd, Ju, Jt, Jc, cslope):
    W, N, off, lam, inv_rho, frz_mode, frz = contacts
    M = off.shape[1]
    for b in prange(q.shape[0]):
        ws = np.empty(208)
        C = (W[b], N[b], off[b], lam[b], np.full(1, inv_rho[b]), np.full(1, frz_mode), frz[b], np.empty(M))
        evaluate(
            q[b], y[b], D[b], gforces[b], target[b], w0[b], C, False, hessian, ws,
            Fn[b], Ft[b], Jd[b], Ju[b], Jt[b], Jc[b], cslope[b],
        )  # fmt: skip
