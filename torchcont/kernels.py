"""Compiled CPU kernels of the solver: one Levenberg–Marquardt loop per sample (numba).

The torch solver (:mod:`torchcont.lm`) runs every LM iteration as a few hundred batched tensor
operations over the whole batch. On a CPU that has two costs the arithmetic does not explain:

* every operation pays a fixed dispatch cost (microseconds), which is most of an iteration at
  small batches (a single target, the stalled tail of a large batch, an RL env's retries);
* at large batches the element terms and the block step stream (B, n, 3, 3) tensors through
  memory once per operation, at a few ns per number.

This module runs the same algorithm with `numba <https://numba.pydata.org>`_, sample by sample:
the element terms of :class:`torchcont.rod.TangentTerms`, the node assembly of
:meth:`torchcont.residuals.RodProblem.evaluate` (with contact slots), the LM steps of
:mod:`torchcont.banded` (the complex-shift step of free kkt solves, the bordered normal equations
with Marquardt scaling of contact solves, Newton's step of the energy mode) and the LM loop of
:func:`torchcont.lm.levenberg_marquardt` (Table 1: Armijo search over 1, β, β², …, the σ ratio test,
λ = μ‖f‖^δ, the stall and divergence tests), with all of one sample's data in a few kilobytes
and the samples spread over the CPU's threads. Each sample converges on its own: there is no
active set and no tail.

It applies to the ``kkt`` formulation (free, with or without Marquardt scaling, and the whole
contact loop of :func:`torchcont.contact.solve_contact`: :func:`solve_contact` here runs each
sample's outer iterations, candidates, inner solves and multiplier updates in one compiled call)
and to the forward model without a tip moment (its energy mode, and its contact loop), on the
CPU, in float64 (float32 problems are computed in float64), n ≥ 2. It computes the same iterates
up to rounding (tests/test_kernels.py compares residuals, Jacobians, steps, whole solves and the
contact loop with the torch code). The contact geometry (signed distances, closest points on
segments) is compiled here as well, also for callers outside the loop. ``TORCHCONT_KERNELS=0``
in the environment, :data:`ENABLED` set to False or ``LMConfig(kernels=False)`` turns it off.
The first call compiles the kernels (about 35 s, and 20 s more for the contact loop, measured
2026-12-15; numba caches them on disk, so later processes load them in about a second).
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np
import torch

try:  # numba is a dependency; without it (or with TORCHCONT_KERNELS=0) torch runs everything
    import numba
    from numba import njit, prange

    from ._element_hessian import element_hessian
except ImportError:  # pragma: no cover - exercised only on installs without numba
    numba = None

ENABLED = numba is not None and os.environ.get("TORCHCONT_KERNELS", "1") != "0"

logger = logging.getLogger("torchcont")

# Status codes, as lm.Status (kept as ints: the kernels cannot import the enum).
_CONVERGED, _MAX_ITERATIONS, _DIVERGED, _STALLED, _NOT_RUN = 0, 1, 2, 4, 5  # INFEASIBLE 3, UNSTABLE 6: not set here


def applies(problem, state, config) -> bool:
    """True when :func:`levenberg_marquardt` here can replace the torch loop for this solve."""
    q = state.q
    no_moment = problem.tip_moment is None or not bool(problem.tip_moment.any())
    forward_contact = problem.formulation == "forward" and problem.n_contacts and no_moment
    return (
        ENABLED
        and (problem.formulation == "kkt" or problem.conservative or bool(forward_contact))
        and config.kernels
        and q.device.type == "cpu"
        and q.dtype in (torch.float64, torch.float32)
        and problem.n >= 2
        and q.shape[0] > 0
    )


if numba is not None:
    _jit = dict(
        cache=True,
        nogil=True,
    )

    @njit(inline="always", **_jit)
    def _element_gradient(a, b, lr, D, F, w0, g_a, g_b, qg, dvec, en):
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

    @njit(inline="always", **_jit)
    def _element_second(a, b, lr, D, F, w0, mc, Taa, Tab, Tbb, Da, Db):
        """The second-order part of one element's terms (rod.TangentTerms, same formulas): Taa, Tab,
        Tbb, Da, Db (3, 3). ``mc`` (6) is scratch for the moment and the factors 4·D_k/l_r. (A separate
        function under ``if hessian`` in the assembly loop: inlined behind an early return of a
        function that computed both orders, it slowed the first-order pass, which every
        line-search evaluation runs, from 1.3 to 6.1 µs at n = 20; measured 2026-12-15.)"""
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

    @njit(**_jit)
    def _evaluate(q, y, D, gforces, target, w0, C, energy, hessian, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope):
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
            _element_gradient(q[e], q[e + 1], lr, D, F, w0[e], g_a, g_b, qg, dv, en)  # the terms of rod.TangentTerms
            if hessian:
                _element_second(q[e], q[e + 1], lr, D, F, w0[e], mc, Taa, Tab, Tbb, Da, Db)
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

    @njit(inline="always", **_jit)
    def _cminor(A, i, j, k, l):
        """A[i, j]·A[k, l] − A[i, l]·A[k, j] for a complex 3×3 A stored as (2, 3, 3): real, imaginary."""
        pr = A[0, i, j] * A[0, k, l] - A[1, i, j] * A[1, k, l]
        pi = A[0, i, j] * A[1, k, l] + A[1, i, j] * A[0, k, l]
        qr = A[0, i, l] * A[0, k, j] - A[1, i, l] * A[1, k, j]
        qi = A[0, i, l] * A[1, k, j] + A[1, i, l] * A[0, k, j]
        return pr - qr, pi - qi

    @njit(inline="always", **_jit)
    def _cstore(out, a, b, cr, ci, ir, ii):
        """out[a, b] = (cr + i·ci)(ir + i·ii), out (2, 3, 3) real and imaginary parts."""
        out[0, a, b] = cr * ir - ci * ii
        out[1, a, b] = cr * ii + ci * ir

    @njit(**_jit)
    def _inv3(A, out):
        """Inverse of a complex 3×3 matrix by cofactors, real and imaginary parts (2, 3, 3) in A and
        out; False if singular or not finite."""
        c0r, c0i = _cminor(A, 1, 1, 2, 2)
        c1r, c1i = _cminor(A, 1, 2, 2, 0)
        c2r, c2i = _cminor(A, 1, 0, 2, 1)
        dr = A[0, 0, 0] * c0r - A[1, 0, 0] * c0i + A[0, 0, 1] * c1r - A[1, 0, 1] * c1i
        dr += A[0, 0, 2] * c2r - A[1, 0, 2] * c2i
        di = A[0, 0, 0] * c0i + A[1, 0, 0] * c0r + A[0, 0, 1] * c1i + A[1, 0, 1] * c1r
        di += A[0, 0, 2] * c2i + A[1, 0, 2] * c2r
        d2 = dr * dr + di * di
        if d2 == 0.0 or not (math.isfinite(d2) and math.isfinite(dr) and math.isfinite(di)):
            return False
        ir, ii = dr / d2, -di / d2  # 1/det
        _cstore(out, 0, 0, c0r, c0i, ir, ii)
        _cstore(out, 1, 0, c1r, c1i, ir, ii)
        _cstore(out, 2, 0, c2r, c2i, ir, ii)
        cr, ci = _cminor(A, 0, 2, 2, 1)
        _cstore(out, 0, 1, cr, ci, ir, ii)
        cr, ci = _cminor(A, 0, 0, 2, 2)
        _cstore(out, 1, 1, cr, ci, ir, ii)
        cr, ci = _cminor(A, 0, 1, 2, 0)
        _cstore(out, 2, 1, cr, ci, ir, ii)
        cr, ci = _cminor(A, 0, 1, 1, 2)
        _cstore(out, 0, 2, cr, ci, ir, ii)
        cr, ci = _cminor(A, 0, 2, 1, 0)
        _cstore(out, 1, 2, cr, ci, ir, ii)
        cr, ci = _cminor(A, 0, 0, 1, 1)
        _cstore(out, 2, 2, cr, ci, ir, ii)
        return True

    @njit(**_jit)
    def _complex_scratch(n):
        """Scratch of :func:`_complex_step`, real and imaginary parts first: YU (2, n, 3, 3),
        YR (2, n, 3, 4), A, inv, M (2, 3, 3), L (2, 3, 4)."""
        return (
            np.empty((2, n, 3, 3)), np.empty((2, n, 3, 4)), np.empty((2, 3, 3)),
            np.empty((2, 3, 4)), np.empty((2, 3, 3)), np.empty((2, 3, 3)),
        )  # fmt: skip

    @njit(**_jit)
    def _complex_step(Jd, Ju, Jt, Fn, Ft, lam, YU, YR, A, L, inv, M, dx, dy):
        """d = −Re[(J + i√λ I)⁻¹ F] (banded.symmetric_lm_step) for one sample; False if it failed.

        Block Thomas elimination over the n nodes with the tip multiplier's 3 columns as a border,
        in real arithmetic on (real, imaginary) pairs: J is real, so its products with the complex
        eliminated blocks cost two multiplications, not four. YU (2, n, 3, 3), YR (2, n, 3, 4),
        A, inv, M (2, 3, 3), L (2, 3, 4) scratch (see :func:`_complex_scratch`).
        """
        n = Fn.shape[0]
        sq = math.sqrt(lam)
        for k in range(n):
            for i in range(3):
                for j in range(3):
                    A[0, i, j] = Jd[k, i, j]
                    A[1, i, j] = sq if i == j else 0.0
                    L[0, i, j] = Jt[k, j, i]  # [Jy | F] with Jy = Jtᵀ
                    L[1, i, j] = 0.0
                L[0, i, 3] = Fn[k, i]
                L[1, i, 3] = 0.0
            if k:
                for i in range(3):  # A −= Ju_{k−1}ᵀ YU_{k−1}, L −= Ju_{k−1}ᵀ YR_{k−1}
                    for j in range(3):
                        tr, ti = 0.0, 0.0
                        for r in range(3):
                            u = Ju[k - 1, r, i]
                            tr += u * YU[0, k - 1, r, j]
                            ti += u * YU[1, k - 1, r, j]
                        A[0, i, j] -= tr
                        A[1, i, j] -= ti
                    for j in range(4):
                        tr, ti = 0.0, 0.0
                        for r in range(3):
                            u = Ju[k - 1, r, i]
                            tr += u * YR[0, k - 1, r, j]
                            ti += u * YR[1, k - 1, r, j]
                        L[0, i, j] -= tr
                        L[1, i, j] -= ti
            if not _inv3(A, inv):
                return False
            for i in range(3):
                for j in range(3):  # YU_k = A⁻¹ Ju_k
                    tr, ti = 0.0, 0.0
                    for r in range(3):
                        u = Ju[k, r, j]
                        tr += inv[0, i, r] * u
                        ti += inv[1, i, r] * u
                    YU[0, k, i, j] = tr
                    YU[1, k, i, j] = ti
                for j in range(4):  # YR_k = A⁻¹ L
                    tr, ti = 0.0, 0.0
                    for r in range(3):
                        a, b, c, d = inv[0, i, r], inv[1, i, r], L[0, r, j], L[1, r, j]
                        tr += a * c - b * d
                        ti += a * d + b * c
                    YR[0, k, i, j] = tr
                    YR[1, k, i, j] = ti
        for k in range(n - 2, -1, -1):  # back substitution: X_k = YR_k − YU_k X_{k+1}, in YR
            for i in range(3):
                for j in range(4):
                    tr, ti = 0.0, 0.0
                    for r in range(3):
                        a, b, c, d = YU[0, k, i, r], YU[1, k, i, r], YR[0, k + 1, r, j], YR[1, k + 1, r, j]
                        tr += a * c - b * d
                        ti += a * d + b * c
                    YR[0, k, i, j] -= tr
                    YR[1, k, i, j] -= ti
        # border: (isI − Σ Jt_k XJ_k) w = F_t − Σ Jt_k XF_k; the right-hand side in L[:, :, 3]
        for i in range(3):
            L[0, i, 3] = Ft[i]
            L[1, i, 3] = 0.0
            for j in range(3):
                M[0, i, j] = 0.0
                M[1, i, j] = sq if i == j else 0.0
        for k in range(n):
            for i in range(3):
                for r in range(3):
                    jt = Jt[k, i, r]
                    for j in range(3):
                        M[0, i, j] -= jt * YR[0, k, r, j]
                        M[1, i, j] -= jt * YR[1, k, r, j]
                    L[0, i, 3] -= jt * YR[0, k, r, 3]
                    L[1, i, 3] -= jt * YR[1, k, r, 3]
        if not _inv3(M, inv):
            return False
        for i in range(3):  # w = M⁻¹ rhs, in A[:, :, 0]
            tr, ti = 0.0, 0.0
            for j in range(3):
                a, b, c, d = inv[0, i, j], inv[1, i, j], L[0, j, 3], L[1, j, 3]
                tr += a * c - b * d
                ti += a * d + b * c
            A[0, i, 0] = tr
            A[1, i, 0] = ti
            dy[i] = -tr
        for k in range(n):
            for i in range(3):
                t = YR[0, k, i, 3]
                for j in range(3):
                    t -= YR[0, k, i, j] * A[0, j, 0] - YR[1, k, i, j] * A[1, j, 0]
                dx[k, i] = -t
        for k in range(n):
            for i in range(3):
                if not math.isfinite(dx[k, i]):
                    return False
        for i in range(3):
            if not math.isfinite(dy[i]):
                return False
        return True

    @njit(**_jit)
    def _slope_and_quad(Jd, Ju, Jt, Fn, Ft, dx, dy):
        """(∇Fᵀd, ½‖Jd‖²) with ∇F = JᵀF, for the symmetric kkt Jacobian."""
        n = Fn.shape[0]
        slope = 0.0
        quad = 0.0
        for k in range(n):
            for i in range(3):
                jd = 0.0  # (J d) row (k, i)
                for j in range(3):
                    jd += Jd[k, i, j] * dx[k, j] + Jt[k, j, i] * dy[j]
                    if k < n - 1:
                        jd += Ju[k, i, j] * dx[k + 1, j]
                    if k:
                        jd += Ju[k - 1, j, i] * dx[k - 1, j]
                quad += jd * jd
                slope += jd * Fn[k, i]  # J symmetric: (JᵀF)ᵀd = Fᵀ(Jd)
        for i in range(3):
            jd = 0.0
            for k in range(n):
                for j in range(3):
                    jd += Jt[k, i, j] * dx[k, j]
            quad += jd * jd
            slope += jd * Ft[i]
        return slope, 0.5 * quad

    @njit(**_jit)
    def _band_cholesky(A, nx, kd):
        """A[:nx, :nx] = LLᵀ in place, L in the lower band of half-width kd (entries outside it are
        neither read nor written). False if A is not positive definite (or not finite)."""
        for j in range(nx):
            t = A[j, j]
            for k in range(max(0, j - kd), j):
                t -= A[j, k] * A[j, k]
            if not (t > 0.0 and math.isfinite(t)):
                return False
            A[j, j] = math.sqrt(t)
            for i in range(j + 1, min(nx, j + kd + 1)):
                t = A[i, j]
                for k in range(max(0, i - kd), j):
                    t -= A[i, k] * A[j, k]
                A[i, j] = t / A[j, j]
        return True

    @njit(inline="always", **_jit)
    def _t_row(Jd, Ju, x, j, r, transposed):
        """Row 3j + r of T·x, or of Tᵀ·x, for the symmetric-pattern block-tridiagonal node block T of
        :func:`_bordered_step` (Jd_j on the diagonal, Ju_j above, Ju_jᵀ below) and x (n, 3)."""
        n = Jd.shape[0]
        t = 0.0
        for s_ in range(3):
            t += (Jd[j, s_, r] if transposed else Jd[j, r, s_]) * x[j, s_]
            if j:
                t += Ju[j - 1, s_, r] * x[j - 1, s_]
            if j < n - 1:
                t += Ju[j, r, s_] * x[j + 1, s_]
        return t

    @njit(**_jit)
    def _bordered_step(Jd, Ju, Jt, Jc, cslope, inv_rho, Fn, Ft, lam, marquardt, sc, dx, dy, gx, gy):
        """d = −(JᵀJ + λS)⁻¹JᵀF for one sample with m contacts (banded.lm_step, same algebra).

        J = [[T, Jy], [Jtx, Jty]]: T (3n, 3n) the node block, symmetric block tridiagonal (Jd on the
        diagonal, Ju above, Juᵀ below); Jy (3n, h) the global columns (tip multiplier Jtᵀ, contact
        forces −Jcᵀ); Jtx (g, 3n) the global rows (tip Jt, contacts cslope·Jc); Jty = diag(0, 1/ρ).
        With the auxiliary w = Jtx·dx + Jty·dy + F_t (the global rows after the step) the normal
        equations read

            (TᵀT + λS_x) dx + TᵀJy dy + Jtxᵀ w = −TᵀF_n
            JyᵀT dx + (JyᵀJy + λS_y) dy + Jtyᵀ w = −JyᵀF_n
            Jtx dx + Jty dy − w = −F_t.

        A = TᵀT + λS_x is block pentadiagonal, formed from the 3×3 blocks and factorised by a banded
        Cholesky A = LLᵀ (bandwidth 8); the border v = (dy, w) is closed by its Schur complement
        M = Z − YᵀY with Y = L⁻¹[TᵀJy | Jtxᵀ] (forward substitution only), solved with partial
        pivoting, and dx = L⁻ᵀ(y₀ − Y v) with y₀ = −L⁻¹TᵀF_n. A contact whose branch is not engaged
        (cslope = 0) has no Jtx row; its w = dy/ρ + F_t is eliminated on the spot, so the border
        holds h + h0 + (engaged contacts) unknowns. S = diag(JᵀJ) (floored at 1e-12 of its largest
        entry) if ``marquardt``, else I. Also returns the gradient JᵀF in gx (n, 3), gy (h).
        ``sc``: scratch arrays from :func:`_bordered_scratch`. False if it failed.
        """
        A, Y, Mb, bw, Sx, Sy, gxn, gyn, Jy, cols = sc
        n = Fn.shape[0]
        m = cslope.shape[0]
        nx, h = 3 * n, Ft.shape[0]
        h0 = h - m
        kd = 8
        for j in range(n):
            for r in range(3):
                for c in range(h0):
                    Jy[j, r, c] = Jt[j, c, r]
                for c in range(m):
                    Jy[j, r, h0 + c] = -Jc[j, c, r]  # ∂Fn/∂f: the force's generalized force
        nw = 0  # the w unknowns kept in the border: tip rows, engaged contact rows
        for c in range(h):
            if c < h0 or cslope[c - h0] != 0.0:
                cols[nw] = c
                nw += 1
        nb = h + nw
        for i in range(nx):  # the band of A (entries of block j − 3 inside it stay zero)
            for k in range(max(0, i - kd), i + 1):
                A[i, k] = 0.0
        for j in range(n):
            # (Tᵀx)_j = Ju_{j−1}ᵀ x_{j−1} + Jd_jᵀ x_j + Ju_j x_{j+1}: the blocks of T in column j
            for r in range(3):
                i = 3 * j + r
                gxn[i] = _t_row(Jd, Ju, Fn, j, r, True)
                for c in range(h):
                    Y[i, 1 + c] = _t_row(Jd, Ju, Jy[:, :, c], j, r, True)
                for k in range(nw):
                    c = cols[k]
                    Y[i, 1 + h + k] = Jt[j, c, r] if c < h0 else cslope[c - h0] * Jc[j, c - h0, r]
                for s_ in range(r + 1):  # A_jj = Jdᵀ Jd + Ju_{j−1}ᵀ Ju_{j−1} + Ju_j Ju_jᵀ
                    t = 0.0
                    for u in range(3):
                        t += Jd[j, u, r] * Jd[j, u, s_]
                        if j:
                            t += Ju[j - 1, u, r] * Ju[j - 1, u, s_]
                        if j < n - 1:
                            t += Ju[j, r, u] * Ju[j, s_, u]
                    A[i, 3 * j + s_] = t
                if j:
                    for s_ in range(3):  # A_{j,j−1} = Ju_{j−1}ᵀ Jd_{j−1} + Jd_jᵀ Ju_{j−1}ᵀ
                        t = 0.0
                        for u in range(3):
                            t += Ju[j - 1, u, r] * Jd[j - 1, u, s_] + Jd[j, u, r] * Ju[j - 1, s_, u]
                        A[i, 3 * j - 3 + s_] = t
                if j > 1:
                    for s_ in range(3):  # A_{j,j−2} = Ju_{j−1}ᵀ Ju_{j−2}ᵀ
                        t = 0.0
                        for u in range(3):
                            t += Ju[j - 1, u, r] * Ju[j - 2, s_, u]
                        A[i, 3 * j - 6 + s_] = t
        for c in range(h):  # JyᵀF_n and Nyy = JyᵀJy (in Mb for now)
            t = 0.0
            for j in range(n):
                for r in range(3):
                    t += Jy[j, r, c] * Fn[j, r]
            gyn[c] = t
            for c2 in range(c + 1):
                t = 0.0
                for j in range(n):
                    for r in range(3):
                        t += Jy[j, r, c] * Jy[j, r, c2]
                Mb[c, c2] = t
                Mb[c2, c] = t
        # gradient JᵀF and the Marquardt scale diag(JᵀJ)
        for j in range(n):
            for r in range(3):
                i = 3 * j + r
                t = gxn[i]
                u = A[i, i]
                for c in range(h):
                    v = Jt[j, c, r] if c < h0 else cslope[c - h0] * Jc[j, c - h0, r]
                    t += v * Ft[c]
                    u += v * v
                gx[j, r] = t
                Sx[i] = u
        for c in range(h):
            gy[c] = gyn[c] + (inv_rho * Ft[c] if c >= h0 else 0.0)
            Sy[c] = Mb[c, c] + (inv_rho * inv_rho if c >= h0 else 0.0)
        if marquardt:
            top = 0.0
            for i in range(nx):
                top = max(top, Sx[i])
            for c in range(h):
                top = max(top, Sy[c])
            floor = 1e-12 * max(top, 1e-300)
            for i in range(nx):
                Sx[i] = max(Sx[i], floor)
            for c in range(h):
                Sy[c] = max(Sy[c], floor)
        else:
            Sx[:nx] = 1.0
            Sy[:h] = 1.0
        for i in range(nx):
            A[i, i] += lam * Sx[i]
        if not _band_cholesky(A, nx, kd):
            return False
        for i in range(nx):  # Y = L⁻¹ [−TᵀF_n | TᵀJy | Jtxᵀ]
            Y[i, 0] = -gxn[i]
            for k in range(max(0, i - kd), i):
                lik = A[i, k]
                if lik != 0.0:
                    for c in range(nb + 1):
                        Y[i, c] -= lik * Y[k, c]
            inv = 1.0 / A[i, i]
            for c in range(nb + 1):
                Y[i, c] *= inv
        # border: M = Z − YᵀY, Z = [[Nyy + λS_y, Jtyᵀ], [Jty, −I]] over (dy, w)
        for a in range(h):
            Mb[a, a] += lam * Sy[a]
            bw[a] = -gyn[a]
            if a >= h0 and cslope[a - h0] == 0.0:  # w_a = dy_a/ρ + F_t eliminated
                Mb[a, a] += inv_rho * inv_rho
                bw[a] -= inv_rho * Ft[a]
        for k in range(nw):
            c = cols[k]
            for b in range(h):
                z = inv_rho if (b == c and c >= h0) else 0.0
                Mb[h + k, b] = z
                Mb[b, h + k] = z
            for k2 in range(nw):
                Mb[h + k, h + k2] = -1.0 if k == k2 else 0.0
            bw[h + k] = -Ft[c]
        for i in range(nx):  # M −= YᵀY and b −= Yᵀy₀ as rank-one updates, row i of Y at a time
            yi = Y[i]
            y0 = yi[0]
            for a in range(nb):
                ya = yi[1 + a]
                bw[a] -= ya * y0
                row = Mb[a]
                for b in range(a + 1):
                    row[b] -= ya * yi[1 + b]
        for a in range(nb):  # the upper triangle
            for b in range(a):
                Mb[b, a] = Mb[a, b]
        for k in range(nb):  # Gaussian elimination with partial pivoting, M v = bw
            p = k
            for i in range(k + 1, nb):
                if abs(Mb[i, k]) > abs(Mb[p, k]):
                    p = i
            if not (Mb[p, k] != 0.0 and math.isfinite(Mb[p, k])):
                return False
            if p != k:
                for c in range(nb):
                    Mb[k, c], Mb[p, c] = Mb[p, c], Mb[k, c]
                bw[k], bw[p] = bw[p], bw[k]
            for i in range(k + 1, nb):
                f = Mb[i, k] / Mb[k, k]
                if f != 0.0:
                    for c in range(k, nb):
                        Mb[i, c] -= f * Mb[k, c]
                    bw[i] -= f * bw[k]
        for k in range(nb - 1, -1, -1):
            t = bw[k]
            for c in range(k + 1, nb):
                t -= Mb[k, c] * bw[c]
            bw[k] = t / Mb[k, k]
        for i in range(nx):  # dx = L⁻ᵀ (y₀ − Y v), in gxn
            t = Y[i, 0]
            for c in range(nb):
                t -= Y[i, 1 + c] * bw[c]
            gxn[i] = t
        for i in range(nx - 1, -1, -1):
            t = gxn[i]
            for k in range(i + 1, min(nx, i + kd + 1)):
                t -= A[k, i] * gxn[k]
            t /= A[i, i]
            gxn[i] = t
            dx[i // 3, i % 3] = t
            if not math.isfinite(t):
                return False
        for c in range(h):
            dy[c] = bw[c]
            if not math.isfinite(bw[c]):
                return False
        return True

    @njit(**_jit)
    def _bordered_scratch(n, m, h0):
        """Scratch arrays of :func:`_bordered_step` for n elements, m contacts and h0 tip unknowns."""
        nx, h = 3 * n, h0 + m
        nb = 2 * h
        return (
            np.zeros((nx, nx)),
            np.empty((nx, nb + 1)),
            np.empty((nb, nb)),
            np.empty(nb),
            np.empty(nx),
            np.empty(h),
            np.empty(nx),
            np.empty(h),
            np.empty((n, 3, h)),
            np.empty(h, dtype=np.int64),
        )

    @njit(**_jit)
    def _bordered_quad(Jd, Ju, Jt, Jc, cslope, inv_rho, dx, dy):
        """½‖J d‖² for the J of :func:`_bordered_step`."""
        n = dx.shape[0]
        m = cslope.shape[0]
        h = dy.shape[0]
        h0 = h - m
        quad = 0.0
        for j in range(n):
            for r in range(3):
                t = _t_row(Jd, Ju, dx, j, r, False)
                for c in range(h0):
                    t += Jt[j, c, r] * dy[c]
                for c in range(m):
                    t -= Jc[j, c, r] * dy[h0 + c]
                quad += t * t
        for c in range(h):
            t = inv_rho * dy[c] if c >= h0 else 0.0
            for j in range(n):
                for r in range(3):
                    t += (Jt[j, c, r] if c < h0 else cslope[c - h0] * Jc[j, c - h0, r]) * dx[j, r]
            quad += t * t
        return 0.5 * quad

    @njit(**_jit)
    def _newton_step(Jd, Ju, Fn, lam, A, dx):
        """d = −(H + λI)⁻¹g for the forward model's energy mode (banded.newton_step): H the
        symmetric block-tridiagonal Hessian (Jd, Ju), by a banded Cholesky factorisation (bandwidth
        5). False where H + λI is not positive definite, as newton_step's ``failed``. A: (3n, 3n)
        scratch (lower band used)."""
        n = Fn.shape[0]
        nx = 3 * n
        kd = 5
        for i in range(nx):  # the band holds the last factorisation's fill-in
            for k in range(max(0, i - kd), i + 1):
                A[i, k] = 0.0
        for j in range(n):
            for r in range(3):
                for c in range(3):
                    A[3 * j + r, 3 * j + c] = Jd[j, r, c] + (lam if r == c else 0.0)
                    if j < n - 1:
                        A[3 * j + 3 + c, 3 * j + r] = Ju[j, r, c]  # lower block (j + 1, j) = Ju_jᵀ
        if not _band_cholesky(A, nx, kd):
            return False
        for i in range(nx):
            t = -Fn[i // 3, i % 3]
            for k in range(max(0, i - kd), i):
                t -= A[i, k] * dx[k // 3, k % 3]
            dx[i // 3, i % 3] = t / A[i, i]
        for i in range(nx - 1, -1, -1):
            t = dx[i // 3, i % 3]
            for k in range(i + 1, min(nx, i + kd + 1)):
                t -= A[k, i] * dx[k // 3, k % 3]
            dx[i // 3, i % 3] = t / A[i, i]
            if not math.isfinite(dx[i // 3, i % 3]):
                return False
        return True

    @njit(**_jit)
    def _hessian_quad(Jd, Ju, dx):
        """½ dᵀH d for the block-tridiagonal H of (Jd, Ju)."""
        n = dx.shape[0]
        quad = 0.0
        for j in range(n):
            for r in range(3):
                t = 0.0
                for c in range(3):
                    t += Jd[j, r, c] * dx[j, c]
                    if j < n - 1:
                        t += Ju[j, r, c] * dx[j + 1, c]
                    if j:
                        t += Ju[j - 1, c, r] * dx[j - 1, c]
                quad += dx[j, r] * t
        return 0.5 * quad

    @njit(**_jit)
    def _retract(q, y, dx, dy, t, qn, yn):
        """qn_j = q_j ⊗ Exp(t·dx_j) normalised (residuals.RodProblem.retract), yn = y + t·dy."""
        n = dx.shape[0]
        qn[0] = q[0]
        for j in range(n):
            v0, v1, v2 = t * dx[j, 0], t * dx[j, 1], t * dx[j, 2]
            th2 = v0 * v0 + v1 * v1 + v2 * v2
            if th2 < 1e-8:
                sc = 0.5 - th2 / 48.0
                ew = 1.0 - th2 / 8.0
            else:
                th = math.sqrt(th2)
                sc = math.sin(0.5 * th) / th
                ew = math.cos(0.5 * th)
            e1, e2, e3 = sc * v0, sc * v1, sc * v2
            p0, p1, p2, p3 = q[j + 1, 0], q[j + 1, 1], q[j + 1, 2], q[j + 1, 3]
            r0 = p0 * ew - p1 * e1 - p2 * e2 - p3 * e3
            r1 = p0 * e1 + p1 * ew + p2 * e3 - p3 * e2
            r2 = p0 * e2 - p1 * e3 + p2 * ew + p3 * e1
            r3 = p0 * e3 + p1 * e2 - p2 * e1 + p3 * ew
            nrm = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3)
            qn[j + 1, 0], qn[j + 1, 1], qn[j + 1, 2], qn[j + 1, 3] = r0 / nrm, r1 / nrm, r2 / nrm, r3 / nrm
        for i in range(y.shape[0]):
            yn[i] = y[i] + t * dy[i]

    @njit(**_jit)
    def _solve_one(q, y, D, gforces, target, w0, C, energy, tol, run, marquardt, prm, iprm, out):
        """The LM loop of lm.levenberg_marquardt for one sample, in place on q (n+1, 4), y (h0 + m).

        C: the sample's contact slots as :func:`_evaluate` takes them (m = 0: a free solve).
        Free solves without Marquardt scaling take the complex-shift step (J is symmetric), the
        others the bordered normal equations. With ``energy`` (forward model, conservative loads,
        no contacts) the merit is E_t and the step Newton's on its Hessian (lm.py, energy mode).
        prm = (α, β, μ⁽⁰⁾, w, σ_low, σ_high, δ, μ_min, μ_max, energy slack, energy progress); iprm = (max_iterations,
        max_backtracks, stall_iterations). out = (status, iterations, ‖f‖∞) as float64.
        """
        alpha, beta, mu, wf, s_low, s_high, power = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6]
        mu_min, mu_max, slack, progress = prm[7], prm[8], prm[9], prm[10]  # lm.ENERGY_SLACK, ENERGY_PROGRESS
        max_it, max_bt, stall_it = iprm[0], iprm[1], iprm[2]
        n = q.shape[0] - 1
        m = C[2].shape[0]
        h = y.shape[0]
        h0 = h - m  # 3 tip unknowns (kkt) or none (forward)
        inv_rho = C[4][0]
        symmetric = m == 0 and not marquardt and h0 == 3
        rows = 0 if energy else h  # global rows in ‖f‖ (none in the energy mode)
        ws = np.empty(208)
        Fn = np.empty((n, 3))
        Ft = np.empty(h)
        Fn2 = np.empty((n, 3))
        Ft2 = np.empty(h)
        Jd = np.empty((n, 3, 3))
        Ju = np.empty((n, 3, 3))
        Jt = np.empty((n, 3, 3))
        Jc = np.empty((n, m, 3))
        cslope = np.empty(m)
        dx = np.empty((n, 3))
        dy = np.empty(h)
        gx = np.empty((n, 3))
        gy = np.empty(h)
        qn = np.empty_like(q)
        yn = np.empty(h)
        YU, YR, A, L, inv, M = _complex_scratch(n)
        H = np.zeros((3 * n, 3 * n) if energy else (1, 1))  # the energy mode's banded factorisation
        sc = _bordered_scratch(n if not (symmetric or energy) else 1, m, h0)
        cost, res = _evaluate(q, y, D, gforces, target, w0, C, energy, False, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope)
        out[1] = 0.0
        out[2] = res
        if not run:  # not active: the residual at the start, as the torch loop reports it
            out[0] = _NOT_RUN
            return
        if not math.isfinite(cost):
            out[0] = _DIVERGED
            return
        if res <= tol:
            out[0] = _CONVERGED
            return
        best = res
        mark = cost  # the energy at the last progress (energy mode)
        since_best = 0
        have_jacobian = False  # the Jacobian at q is already in Jd, … (a full step's trial point)
        for it in range(max_it):
            if not have_jacobian:
                _evaluate(q, y, D, gforces, target, w0, C, energy, True, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope)
            have_jacobian = False
            fnorm = 0.0
            for e in range(n):
                for k in range(3):
                    fnorm += Fn[e, k] * Fn[e, k]
            for k in range(rows):
                fnorm += Ft[k] * Ft[k]
            fnorm = math.sqrt(fnorm)
            lam = mu * fnorm**power if power != 0.0 else mu
            slope = 0.0
            quad = 0.0
            if energy:
                failed = not _newton_step(Jd, Ju, Fn, lam, H, dx)
                if not failed:
                    for e in range(n):
                        for k in range(3):
                            slope += Fn[e, k] * dx[e, k]
                    quad = _hessian_quad(Jd, Ju, dx)
                dy[:] = 0.0
            elif symmetric:
                failed = not _complex_step(Jd, Ju, Jt, Fn, Ft, lam, YU, YR, A, L, inv, M, dx, dy)
                if failed:  # banded.symmetric_lm_step solves such samples by the normal equations
                    sc0 = _bordered_scratch(n, 0, 3)
                    failed = not _bordered_step(
                        Jd, Ju, Jt, Jc, cslope, 1.0, Fn, Ft, lam, marquardt, sc0, dx, dy, gx, gy
                    )  # marquardt is False here: the flag, not a literal, keeps one compilation
                if not failed:
                    slope, quad = _slope_and_quad(Jd, Ju, Jt, Fn, Ft, dx, dy)
            else:
                failed = not _bordered_step(Jd, Ju, Jt, Jc, cslope, inv_rho, Fn, Ft, lam, marquardt, sc, dx, dy, gx, gy)
                if not failed:
                    for e in range(n):
                        for k in range(3):
                            slope += gx[e, k] * dx[e, k]
                    for k in range(h):
                        slope += gy[k] * dy[k]
                    quad = _bordered_quad(Jd, Ju, Jt, Jc, cslope, inv_rho, dx, dy)
            ok = (not failed) and math.isfinite(slope) and slope < 0 and math.isfinite(quad)
            accepted = False
            t = 0.0
            c_new = cost
            r_new = res
            if ok:
                for k in range(max_bt + 1):
                    tt = beta**k if k else 1.0
                    _retract(q, y, dx, dy, tt, qn, yn)
                    if k == 0:  # the full step, usually accepted: its Jacobian serves the next iteration
                        ct, rt = _evaluate(
                            qn, yn, D, gforces, target, w0, C, energy, True, ws, Fn2, Ft2, Jd, Ju, Jt, Jc, cslope
                        )
                    else:
                        ct, rt = _evaluate(
                            qn, yn, D, gforces, target, w0, C, energy, False, ws, Fn2, Ft2, Jd, Ju, Jt, Jc, cslope
                        )
                    if math.isfinite(ct) and ct <= cost + alpha * tt * slope + (slack * abs(cost) if energy else 0.0):
                        accepted = True
                        t = tt
                        c_new = ct
                        r_new = rt
                        have_jacobian = k == 0
                        break
            pred = t * slope + t * t * quad
            sigma = 0.0
            if accepted and pred < 0:
                sigma = (c_new - cost) / min(pred, -1e-300)
            if sigma < s_low:
                mu *= wf
            if failed:
                mu *= wf**3
            if sigma > s_high:
                mu /= wf
            mu = max(mu, mu_min)
            if accepted:
                res = r_new
                cost = c_new
                q[:] = qn
                y[:] = yn
                if have_jacobian:
                    Fn[:] = Fn2
                    Ft[:] = Ft2
            out[1] = it + 1.0
            out[2] = res
            descended = energy and cost < mark - progress * max(abs(mark), 1.0)
            if res <= 0.5 * best or descended:
                if res <= 0.5 * best:
                    best = res
                mark = cost
                since_best = 0
            else:
                since_best += 1
            if res <= tol:
                out[0] = _CONVERGED
                return
            if mu >= mu_max:
                out[0] = _DIVERGED
                return
            if since_best >= stall_it:
                out[0] = _STALLED
                return
        out[0] = _MAX_ITERATIONS

    @njit(**_jit)
    def _solve_sample(q, y, D, gforces, target, w0, contact, tol, run, marquardt, energy, prm, iprm, out):
        """:func:`_solve_one` on the sample's own contact slots: the padded slots of the batch
        (zero normal; their force stays 0 and their row f/ρ = 0) are left out, so a sample pays
        for its own contacts, not the batch's largest count. ``contact`` = (W, normals, offsets,
        multipliers, 1/ρ, frozen mode, frozen branches) of the sample, padded."""
        W, N, off, lam, inv_rho, frz_mode, frz = contact
        M = off.shape[0]
        m = 0
        for c in range(M):
            if N[c, 0] != 0.0 or N[c, 1] != 0.0 or N[c, 2] != 0.0:
                m += 1
        idx = np.empty(m, dtype=np.int64)
        k = 0
        for c in range(M):
            if N[c, 0] != 0.0 or N[c, 1] != 0.0 or N[c, 2] != 0.0:
                idx[k] = c
                k += 1
        n = q.shape[0] - 1
        Wl = np.empty((m, n))
        Nl = np.empty((m, 3))
        hl = np.empty(m)
        ll = np.empty(m)
        fl = np.empty(m, dtype=np.bool_)
        h0 = y.shape[0] - M  # 3 (kkt) or 0 (forward)
        yl = np.empty(h0 + m)
        yl[:h0] = y[:h0]
        for k in range(m):
            c = idx[k]
            Wl[k] = W[c]
            Nl[k] = N[c]
            hl[k], ll[k], fl[k] = off[c], lam[c], frz[c]
            yl[h0 + k] = y[h0 + c]
        ir = np.full(1, inv_rho)
        fm = np.full(1, frz_mode)
        C = (Wl, Nl, hl, ll, ir, fm, fl, np.empty(m))
        _solve_one(q, yl, D, gforces, target, w0, C, energy, tol, run, marquardt, prm, iprm, out)
        y[:h0] = yl[:h0]
        for k in range(m):
            y[h0 + idx[k]] = yl[h0 + k]

    @njit(parallel=True, **_jit)
    def _solve_batch(q, y, D, gforces, target, w0, contacts, tol, active, marquardt, energy, prm, iprm, out):
        W, N, off, lam, inv_rho, frz_mode, frz = contacts
        for b in prange(q.shape[0]):
            contact = (W[b], N[b], off[b], lam[b], inv_rho[b], frz_mode, frz[b])
            _solve_sample(
                q[b], y[b], D[b], gforces[b], target[b], w0[b], contact, tol[b], active[b], marquardt, energy,
                prm, iprm, out[b],
            )  # fmt: skip

    @njit(parallel=True, **_jit)
    def _positive_definite_batch(Jd, Ju, out):
        """out[b]: the symmetric block-tridiagonal matrix (diagonal Jd[b], super-diagonal Ju[b],
        3×3 blocks) is positive definite (a block Cholesky whose pivots all stay > 0)."""
        for b in prange(Jd.shape[0]):
            n = Jd.shape[1]
            S = np.empty((3, 3))
            L = np.zeros((3, 3))
            X = np.empty((3, 3))
            ok = True
            for i in range(3):
                for j in range(3):
                    S[i, j] = 0.5 * (Jd[b, 0, i, j] + Jd[b, 0, j, i])
            for k in range(n):
                for j in range(3):  # L Lᵀ = S
                    v = S[j, j]
                    for m in range(j):
                        v -= L[j, m] * L[j, m]
                    if not v > 0.0:
                        ok = False
                        break
                    L[j, j] = math.sqrt(v)
                    for i in range(j + 1, 3):
                        w = S[i, j]
                        for m in range(j):
                            w -= L[i, m] * L[j, m]
                        L[i, j] = w / L[j, j]
                if not ok or k == n - 1:
                    break
                for c in range(3):  # X = L⁻¹ U_k (forward substitution, column by column)
                    for i in range(3):
                        w = Ju[b, k, i, c]
                        for m in range(i):
                            w -= L[i, m] * X[m, c]
                        X[i, c] = w / L[i, i]
                for i in range(3):  # S = D_{k+1} − XᵀX
                    for j in range(3):
                        v = 0.5 * (Jd[b, k + 1, i, j] + Jd[b, k + 1, j, i])
                        for m in range(3):
                            v -= X[m, i] * X[m, j]
                        S[i, j] = v
            out[b] = ok

    @njit(**_jit)
    def _ldl_negatives(A, k, d, Lm):
        """Negative pivots of the LDLᵀ factorisation (no pivoting) of the symmetric k×k matrix A,
        which by Sylvester's law are its negative eigenvalues; −1 where a pivot is ~0 (no count)."""
        scale = 0.0
        for i in range(k):
            scale = max(scale, abs(A[i, i]))
            for j in range(k):
                Lm[i, j] = 0.0
        scale = max(scale, 1e-300)
        neg = 0
        for j in range(k):
            v = A[j, j]
            for m in range(j):
                v -= Lm[j, m] * Lm[j, m] * d[m]
            if not abs(v) > 1e-13 * scale:
                return -1
            d[j] = v
            if v < 0.0:
                neg += 1
            Lm[j, j] = 1.0
            for i in range(j + 1, k):
                w = A[i, j]
                for m in range(j):
                    w -= Lm[i, m] * Lm[j, m] * d[m]
                Lm[i, j] = w / v
        return neg

    @njit(**_jit)
    def _sym_inv3(A, out):
        """Inverse of a symmetric 3×3 matrix by cofactors."""
        c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
        c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
        c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
        det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
        inv = 1.0 / det
        out[0, 0] = c00 * inv
        out[1, 0] = c01 * inv
        out[2, 0] = c02 * inv
        out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * inv
        out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * inv
        out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * inv
        out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * inv
        out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * inv
        out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * inv

    @njit(parallel=True, **_jit)
    def _restricted_pd_batch(Jd, Ju, C, E, out):
        """out[b]: the block-tridiagonal Hessian (Jd[b], Ju[b]) is positive definite on the tangent
        space of the border C[b] (n, 3, m) with diagonal E[b] (m,): the inertia count of
        torchcont.stability.inertia_test, by the same block LDLᵀ sweep (pivot inertias by a
        scalar LDLᵀ each; a ~singular pivot counts as a failure, which the dense test then reads)."""
        for b in prange(Jd.shape[0]):
            n = Jd.shape[1]
            m = C.shape[3]
            S = np.zeros((m, m))
            need = 0
            for c in range(m):
                S[c, c] = E[b, c]
                if E[b, c] <= 0.0:
                    need += 1
            A = np.empty((3, 3))
            Ainv = np.eye(3)
            W = np.zeros((3, m))
            Wp = np.zeros((3, m))
            G = np.empty((3, 3))
            AW = np.empty((3, m))
            d = np.empty(max(m, 3))
            Lm = np.empty((max(m, 3), max(m, 3)))
            neg = 0
            ok = True
            for k in range(n):
                for i in range(3):
                    for j in range(3):
                        A[i, j] = 0.5 * (Jd[b, k, i, j] + Jd[b, k, j, i])
                    for c in range(m):
                        W[i, c] = C[b, k, i, c]
                if k > 0:
                    for i in range(3):  # G = Uᵀ A_{k−1}⁻¹
                        for j in range(3):
                            v = 0.0
                            for l in range(3):
                                v += Ju[b, k - 1, l, i] * Ainv[l, j]
                            G[i, j] = v
                    for i in range(3):
                        for j in range(3):
                            v = 0.0
                            for l in range(3):
                                v += G[i, l] * Ju[b, k - 1, l, j]
                            A[i, j] -= v
                        for c in range(m):
                            v = 0.0
                            for l in range(3):
                                v += G[i, l] * Wp[l, c]
                            W[i, c] -= v
                    for i in range(3):
                        for j in range(i + 1, 3):
                            v = 0.5 * (A[i, j] + A[j, i])
                            A[i, j] = v
                            A[j, i] = v
                nk = _ldl_negatives(A, 3, d, Lm)
                if nk < 0:
                    ok = False
                    break
                neg += nk
                _sym_inv3(A, Ainv)
                for i in range(3):  # AW = A⁻¹ W
                    for c in range(m):
                        v = 0.0
                        for j in range(3):
                            v += Ainv[i, j] * W[j, c]
                        AW[i, c] = v
                for c in range(m):  # S −= Wᵀ A⁻¹ W
                    for e in range(m):
                        v = 0.0
                        for i in range(3):
                            v += W[i, c] * AW[i, e]
                        S[c, e] -= v
                Wp[:, :] = W
            if ok and m:
                for c in range(m):
                    for e in range(c + 1, m):
                        v = 0.5 * (S[c, e] + S[e, c])
                        S[c, e] = v
                        S[e, c] = v
                ns = _ldl_negatives(S, m, d, Lm)
                if ns < 0:
                    ok = False
                neg += ns
            out[b] = ok and neg == need

    @njit(parallel=True, **_jit)
    def _evaluate_batch(q, y, D, gforces, target, w0, contacts, hessian, Fn, Ft, Jd, Ju, Jt, Jc, cslope):
        W, N, off, lam, inv_rho, frz_mode, frz = contacts
        M = off.shape[1]
        for b in prange(q.shape[0]):
            ws = np.empty(208)
            C = (W[b], N[b], off[b], lam[b], np.full(1, inv_rho[b]), np.full(1, frz_mode), frz[b], np.empty(M))
            _evaluate(
                q[b], y[b], D[b], gforces[b], target[b], w0[b], C, False, hessian, ws,
                Fn[b], Ft[b], Jd[b], Ju[b], Jt[b], Jc[b], cslope[b],
            )  # fmt: skip

    @njit(parallel=True, **_jit)
    def _bordered_batch(Jd, Ju, Jt, Jc, cslope, inv_rho, Fn, Ft, lam, marquardt, dx, dy, gx, gy, failed):
        n, m = Jc.shape[1], Jc.shape[2]
        for b in prange(Fn.shape[0]):
            sc = _bordered_scratch(n, m, dy.shape[1] - m)
            ok = _bordered_step(
                Jd[b],
                Ju[b],
                Jt[b],
                Jc[b],
                cslope[b],
                inv_rho[b],
                Fn[b],
                Ft[b],
                lam[b],
                marquardt,
                sc,
                dx[b],
                dy[b],
                gx[b],
                gy[b],
            )
            failed[b] = not ok

    @njit(parallel=True, **_jit)
    def _step_batch(Jd, Ju, Jt, Fn, Ft, lam, dx, dy, failed):
        n = Fn.shape[1]
        for b in prange(Fn.shape[0]):
            YU, YR, A, L, inv, M = _complex_scratch(n)
            ok = _complex_step(Jd[b], Ju[b], Jt[b], Fn[b], Ft[b], lam[b], YU, YR, A, L, inv, M, dx[b], dy[b])
            if not ok:  # the normal equations, as banded.symmetric_lm_step
                g1, g2 = np.empty((n, 3)), np.empty(3)
                ok = _bordered_step(
                    Jd[b], Ju[b], Jt[b], np.zeros((n, 0, 3)), np.zeros(0), 1.0, Fn[b], Ft[b], lam[b], False,
                    _bordered_scratch(n, 0, 3), dx[b], dy[b], g1, g2,
                )  # fmt: skip
            failed[b] = not ok


if numba is not None:

    @njit(**_jit)
    def _phi_on_segment(va, ab, A, R, H, t):
        """φ of a finite cylinder at the point va + t·ab (relative to its axis point)."""
        v0, v1, v2 = va[0] + t * ab[0], va[1] + t * ab[1], va[2] + t * ab[2]
        s_ = v0 * A[0] + v1 * A[1] + v2 * A[2]
        r0, r1, r2 = v0 - s_ * A[0], v1 - s_ * A[1], v2 - s_ * A[2]
        dr = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2) - R
        da = abs(s_) - H
        out = math.sqrt(max(dr, 0.0) ** 2 + max(da, 0.0) ** 2)
        return out + min(max(dr, da), 0.0)

    @njit(**_jit)
    def _closest_t(P, A, R, H, a, b, iterations, cutoff, use_cutoff, va, ab):
        """obstacles.closest_on_segments for one cylinder (axis point P, unit direction A, radius R,
        half length H) and one segment a → b (3,), same steps; va, ab: (3,) scratch."""
        for i in range(3):
            va[i] = a[i] - P[i]
            ab[i] = b[i] - a[i]
        sa = va[0] * A[0] + va[1] * A[1] + va[2] * A[2]
        sb = ab[0] * A[0] + ab[1] * A[1] + ab[2] * A[2]
        ra0, ra1, ra2 = va[0] - sa * A[0], va[1] - sa * A[1], va[2] - sa * A[2]
        rb0, rb1, rb2 = ab[0] - sb * A[0], ab[1] - sb * A[1], ab[2] - sb * A[2]
        den = rb0 * rb0 + rb1 * rb1 + rb2 * rb2
        t = -(ra0 * rb0 + ra1 * rb1 + ra2 * rb2) / max(den, 1e-30) if den > 1e-30 else 0.0
        t = min(max(t, 0.0), 1.0)
        if not math.isfinite(H):
            return t
        x0, x1_, x2_ = va[0] + t * ab[0], va[1] + t * ab[1], va[2] + t * ab[2]
        s_ax = x0 * A[0] + x1_ * A[1] + x2_ * A[2]
        q0, q1, q2 = x0 - s_ax * A[0], x1_ - s_ax * A[1], x2_ - s_ax * A[2]
        if not (abs(s_ax) > H or math.sqrt(q0 * q0 + q1 * q1 + q2 * q2) < R):
            return t  # radially outside and between the caps: the infinite cylinder's point
        if use_cutoff:
            nab = math.sqrt(ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2])
            bound = min(_phi_on_segment(va, ab, A, R, H, 0.0), _phi_on_segment(va, ab, A, R, H, 1.0)) - 0.5 * nab
            if not bound <= cutoff:
                return t
        g = (math.sqrt(5.0) - 1.0) / 2.0
        lo, hi = 0.0, 1.0
        x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
        f1, f2 = _phi_on_segment(va, ab, A, R, H, x1), _phi_on_segment(va, ab, A, R, H, x2)
        for _ in range(iterations):
            if f1 < f2:
                hi = x2
            else:
                lo = x1
            x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
            f1, f2 = _phi_on_segment(va, ab, A, R, H, x1), _phi_on_segment(va, ab, A, R, H, x2)
        tg = 0.5 * (lo + hi)
        best, tb = _phi_on_segment(va, ab, A, R, H, 0.0), 0.0
        p1 = _phi_on_segment(va, ab, A, R, H, 1.0)
        if p1 < best:
            best, tb = p1, 1.0
        if _phi_on_segment(va, ab, A, R, H, tg) < best:
            tb = tg
        return tb

    @njit(parallel=True, **_jit)
    def _closest_batch(point, direction, radius, half, a, b, iterations, cutoff, use_cutoff, t_out):
        """obstacles.closest_on_segments for every (sample, cylinder, segment), same steps."""
        B, K = radius.shape
        N = a.shape[1]
        for bk in prange(B * K):
            bb = bk // K
            k = bk % K
            va = np.empty(3)
            ab = np.empty(3)
            for j in range(N):
                t_out[bb, k, j] = _closest_t(
                    point[bb, k], direction[bb, k], radius[bb, k], half[bb, k], a[bb, j], b[bb, j], iterations,
                    cutoff, use_cutoff, va, ab,
                )  # fmt: skip

    @njit(**_jit)
    def _signed_distance_point(P, A, R, H, mask, x, nrm):
        """obstacles.signed_distance of one cylinder at one point x (3,): returns φ, writes ∇φ in nrm (3,)."""
        A0, A1, A2 = A[0], A[1], A[2]
        v0, v1, v2 = x[0] - P[0], x[1] - P[1], x[2] - P[2]
        s_ = v0 * A0 + v1 * A1 + v2 * A2
        r0, r1, r2 = v0 - s_ * A0, v1 - s_ * A1, v2 - s_ * A2
        rho = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        if rho < 1e-12:  # on the axis: any unit vector ⟂ the axis (obstacles._perpendicular)
            ux = abs(A0) < 0.9
            e0, e1, e2 = (1.0, 0.0, 0.0) if ux else (0.0, 1.0, 0.0)
            ea = e0 * A0 + e1 * A1 + e2 * A2
            e0, e1, e2 = e0 - ea * A0, e1 - ea * A1, e2 - ea * A2
            en = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            e0, e1, e2 = e0 / en, e1 / en, e2 / en
        else:
            inv = 1.0 / max(rho, 1e-300)
            e0, e1, e2 = r0 * inv, r1 * inv, r2 * inv
        dr = rho - R
        da = abs(s_) - H
        sg = 1.0 if s_ > 0 else (-1.0 if s_ < 0 else 1.0)  # e_a = sign(s)·a, a where s = 0
        a0, a1, a2 = sg * A0, sg * A1, sg * A2
        drp, dap = max(dr, 0.0), max(da, 0.0)
        if dr > 0 and da > 0:  # outside the corner region: distance to the rim circle
            phi = math.sqrt(drp * drp + dap * dap)
            io = 1.0 / max(phi, 1e-300)
            nrm[0] = (drp * e0 + dap * a0) * io
            nrm[1] = (drp * e1 + dap * a1) * io
            nrm[2] = (drp * e2 + dap * a2) * io
        else:
            phi = max(dr, da)
            if dr >= da:
                nrm[0], nrm[1], nrm[2] = e0, e1, e2
            else:
                nrm[0], nrm[1], nrm[2] = a0, a1, a2
        return phi if mask else math.inf

    @njit(parallel=True, **_jit)
    def _signed_distance_batch(point, direction, radius, half, mask, x, phi, normal):
        """obstacles.signed_distance for every (sample, cylinder, point), same formulas."""
        B, K = radius.shape
        N = x.shape[1]
        for bk in prange(B * K):
            bb = bk // K
            k = bk % K
            for j in range(N):
                phi[bb, k, j] = _signed_distance_point(
                    point[bb, k], direction[bb, k], radius[bb, k], half[bb, k], mask[bb, k], x[bb, j], normal[bb, k, j]
                )

    @njit(**_jit)
    def _displacements(q, lr, d):
        """rod.element_displacements of one sample: d_i = (l_r/3)(T(a, a) + T(a, b) + T(b, b)), Eq. 26."""
        l3 = lr / 3.0
        for e in range(q.shape[0] - 1):
            a0, a1, a2, a3 = q[e, 0], q[e, 1], q[e, 2], q[e, 3]
            b0, b1, b2, b3 = q[e + 1, 0], q[e + 1, 1], q[e + 1, 2], q[e + 1, 3]
            d[e, 0] = l3 * (
                2.0 * (a0 * a2 + a1 * a3) + a0 * b2 + a2 * b0 + a1 * b3 + a3 * b1 + 2.0 * (b0 * b2 + b1 * b3)
            )
            d[e, 1] = l3 * (
                2.0 * (a2 * a3 - a0 * a1) - a0 * b1 - a1 * b0 + a2 * b3 + a3 * b2 + 2.0 * (b2 * b3 - b0 * b1)
            )
            d[e, 2] = l3 * (
                a0 * a0 - a1 * a1 - a2 * a2 + a3 * a3 + a0 * b0 - a1 * b1 - a2 * b2 + a3 * b3
                + b0 * b0 - b1 * b1 - b2 * b2 + b3 * b3
            )  # fmt: skip

    @njit(parallel=True, **_jit)
    def _displacements_batch(q, lr, d):
        """rod.element_displacements for every sample."""
        for b in prange(q.shape[0]):
            _displacements(q[b], lr, d[b])


if numba is not None:

    @njit(**_jit)
    def _positions(q, lr, d, pos):
        """rod.positions of one sample relative to its base: d (n, 3) and r_0..r_n (n+1, 3)."""
        _displacements(q, lr, d)
        pos[0, :] = 0.0
        for e in range(d.shape[0]):
            for k in range(3):
                pos[e + 1, k] = pos[e, k] + d[e, k]

    @njit(**_jit)
    def _candidates(cp, ca, cr, ch, cm, pos, lam, cutoff, iterations, seg_end, phi, nrm, tt):
        """contact._candidates of one sample: φ (K, 2n), ∇φ (K, 2n, 3), t (K, 2n) of nodes 1..n
        (c < n, t = 1) and of each segment's closest interior point (c = n + e; φ = +inf where that
        point is within ``seg_end`` of an end).

        A segment that carries no force (λ = 0 in ``lam`` (K, 2n)) and provably stays farther than
        ``cutoff`` (the band) from the cylinder gets that bound as its φ instead, min(φ(a), φ(b)) −
        |b − a|/2 (φ is 1-Lipschitz), with a zero normal: the loop decides the same from it (no slot,
        no penetration, no gap to close) and skips the segment's closest-point search."""
        K = cr.shape[0]
        n = pos.shape[0] - 1
        va = np.empty(3)
        ab = np.empty(3)
        x = np.empty(3)
        n0 = np.empty(3)
        for k in range(K):
            if not cm[k]:  # no cylinder in this slot: φ = +inf (never a slot, no force)
                phi[k, :] = math.inf
                nrm[k, :, :] = 0.0
                tt[k, :] = 1.0
                continue
            for c in range(n):
                phi[k, c] = _signed_distance_point(cp[k], ca[k], cr[k], ch[k], cm[k], pos[c + 1], nrm[k, c])
                tt[k, c] = 1.0
            phi_a = _signed_distance_point(cp[k], ca[k], cr[k], ch[k], cm[k], pos[0], n0)  # the base
            for e in range(n):
                if e:
                    phi_a = phi[k, e - 1]
                if lam[k, n + e] == 0.0:
                    l0, l1, l2 = pos[e + 1, 0] - pos[e, 0], pos[e + 1, 1] - pos[e, 1], pos[e + 1, 2] - pos[e, 2]
                    bound = min(phi_a, phi[k, e]) - 0.5 * math.sqrt(l0 * l0 + l1 * l1 + l2 * l2)
                    if bound > cutoff:
                        phi[k, n + e] = bound
                        nrm[k, n + e, :] = 0.0
                        tt[k, n + e] = 0.5
                        continue
                t = _closest_t(cp[k], ca[k], cr[k], ch[k], pos[e], pos[e + 1], iterations, cutoff, True, va, ab)
                for i in range(3):
                    x[i] = pos[e, i] + t * (pos[e + 1, i] - pos[e, i])
                p = _signed_distance_point(cp[k], ca[k], cr[k], ch[k], cm[k], x, nrm[k, n + e])
                phi[k, n + e] = p if (t > seg_end and t < 1.0 - seg_end) else math.inf
                tt[k, n + e] = t

    @njit(inline="always", **_jit)
    def _plane_gap(W, N, h, d, j):
        """c = n·(r_c − r_0) − h of contact slot j (residuals.RodProblem.contact_gap): W (m, n), N (m, 3),
        h (m), element displacements d (n, 3)."""
        r = 0.0
        for el in range(d.shape[0]):
            w = W[j, el]
            if w != 0.0:
                r += w * (N[j, 0] * d[el, 0] + N[j, 1] * d[el, 1] + N[j, 2] * d[el, 2])
        return r - h[j]

    @njit(**_jit)
    def _contact_sample(
        q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cm, lam, rho, warm, active, fprm, iprm_c, prm, iprm,
        iprm_frozen, marquardt, marquardt_free, prm_free, out, node_forces,
    ):  # fmt: skip
        """contact.solve_contact for one sample: Table 2's outer loop, its inner LM solves
        (:func:`_solve_one` on the sample's own slots) and the multiplier updates, same steps.

        q (n+1, 4), ytip (h0) the tip unknowns (both in place); cylinders cp, ca (K, 3), cr, ch, cm
        (K) (relative to the base, units of L, inflated); lam (K, 2n) the multipliers (in place);
        fprm = (ρ growth, ρ max, penetration tol, gap tol, band, tol, final tol, λ⁽⁰⁾,
        inner_tol_factor, inexact floor, segment end, ρ progress, force tol, warm ρ);
        iprm_c = (max_outer, golden-section steps);
        prm, iprm, iprm_frozen: the LM parameters of the inner solves and of the frozen re-solve (see
        :func:`_solve_one`); ``marquardt``, ``marquardt_free``, ``prm_free``: the damping of inner
        solves with contact slots, of those without (free solves) and the latter's prm.
        out = (status, iterations, residual, outer, penetration): the start's status, iterations
        and residual in, the loop's out. node_forces (K, n+1, 3) out.

        Per sample where the torch loop decides per batch: an inner solve without slots is a free
        solve (the forward model's one in its energy mode), and only a solve with slots that stalls
        gets the frozen re-solve.
        """
        growth, rho_max, tol_pen, tol_gap, band = fprm[0], fprm[1], fprm[2], fprm[3], fprm[4]
        tol, final_tol, lam0, factor, floor, seg_end = fprm[5], fprm[6], fprm[7], fprm[8], fprm[9], fprm[10]
        progress, force_tol, warm_rho = fprm[11], fprm[12], fprm[13]
        max_outer, golden = iprm_c[0], iprm_c[1]
        n = q.shape[0] - 1
        K = cr.shape[0]
        h0 = ytip.shape[0]
        lr = 1.0 / n
        d = np.empty((n, 3))
        pos = np.empty((n + 1, 3))
        phi = np.empty((K, 2 * n))
        nrm = np.empty((K, 2 * n, 3))
        tt = np.empty((K, 2 * n))
        on = np.empty((K, 2 * n), dtype=np.bool_)
        for k in range(K):
            for c in range(2 * n):
                on[k, c] = lam[k, c] > 0.0
        status, iters, residual = int(out[0]), out[1], out[2]
        inner_ok = status == _CONVERGED
        viol_prev = math.inf
        outer = 0
        finished = False
        o3 = np.empty(3)
        o4 = np.empty(3)
        ws = np.empty(208)
        current = False  # phi, nrm, tt are those of the current q
        # the last inner solve's forces (force unknowns where the contact pushes), plane normals and
        # points t, per candidate: the returned shape balances exactly these
        feq = np.zeros((K, 2 * n))
        neq = np.zeros((K, 2 * n, 3))
        teq = np.ones((K, 2 * n))
        solved = False
        consistent = True
        for it in range(max_outer + 1):
            if not active:
                break
            _positions(q, lr, d, pos)
            _candidates(cp, ca, cr, ch, cm, pos, lam, band, golden, seg_end, phi, nrm, tt)
            current = True
            pen = 0.0
            gap = -math.inf
            viol = 0.0
            m = 0
            for k in range(K):
                for c in range(2 * n):
                    p = phi[k, c]
                    pen = max(pen, -p)
                    carrying = on[k, c] and lam[k, c] > 0.0
                    if carrying:
                        gap = max(gap, p)
                    viol = max(viol, abs(p) if carrying else max(-p, 0.0))
                    on[k, c] = math.isfinite(p) and (p < band or carrying)  # Ω, Table 2
                    if on[k, c]:
                        m += 1
            if inner_ok and consistent and pen <= tol_pen and gap <= tol_gap:
                finished = True
                break
            if it == max_outer:
                break
            if viol > progress * viol_prev:
                rho = min(rho * growth, rho_max)
            viol_prev = viol
            Wl = np.zeros((m, n))
            Nl = np.empty((m, 3))
            hl = np.empty(m)
            ll = np.empty(m)
            kl = np.empty(m, dtype=np.int64)
            cl = np.empty(m, dtype=np.int64)
            tl = np.empty(m)
            yl = np.empty(h0 + m)
            yl[:h0] = ytip
            s = 0
            for k in range(K):
                for c in range(2 * n):
                    if not on[k, c]:
                        lam[k, c] = 0.0
                        continue
                    if it == 0 and not warm:
                        lam[k, c] = lam0
                    e = c if c < n else c - n
                    t = tt[k, c]
                    xc0, xc1, xc2 = 0.0, 0.0, 0.0
                    for el in range(e + 1):
                        w = t if el == e else 1.0
                        Wl[s, el] = w
                        xc0 += w * (pos[el + 1, 0] - pos[el, 0])
                        xc1 += w * (pos[el + 1, 1] - pos[el, 1])
                        xc2 += w * (pos[el + 1, 2] - pos[el, 2])
                    Nl[s, 0], Nl[s, 1], Nl[s, 2] = nrm[k, c, 0], nrm[k, c, 1], nrm[k, c, 2]
                    hl[s] = Nl[s, 0] * xc0 + Nl[s, 1] * xc1 + Nl[s, 2] * xc2 - phi[k, c]  # tangent plane
                    ll[s] = lam[k, c]
                    yl[h0 + s] = lam[k, c]
                    kl[s], cl[s], tl[s] = k, c, t
                    s += 1
            loose = factor * viol if (factor > 0.0 and math.isfinite(viol)) else 0.0
            tol_k = loose if (loose > tol and viol > floor) else tol  # contact._inner_tolerance
            ir = np.full(1, 1.0 / rho)
            fl = np.zeros(m, dtype=np.bool_)
            C = (Wl, Nl, hl, ll, ir, np.zeros(1, dtype=np.bool_), fl, np.empty(m))
            # No slots: a free solve, with the free solve's damping (the forward model's in its energy
            # mode, on the conservative free problem). (Runtime flags, not literals: one compilation.)
            energy = m == 0 and h0 == 0
            y_in = np.zeros(3) if energy else yl
            mq = marquardt if m else marquardt_free
            _solve_one(q, y_in, D, gforces, target, w0, C, energy, tol_k, active, mq, prm if m else prm_free, iprm, o3)
            if m and o3[0] != _CONVERGED and o3[0] != _DIVERGED:
                # a stall on the kink of max(0, λ − ρc): re-solve with each branch frozen where it stalled
                _displacements(q, lr, d)
                for j in range(m):
                    fl[j] = ll[j] - _plane_gap(Wl, Nl, hl, d, j) * rho > 0.0
                Cf = (Wl, Nl, hl, ll, ir, np.ones(1, dtype=np.bool_), fl, np.empty(m))
                q2 = q.copy()
                y2 = yl.copy()
                _solve_one(q2, y2, D, gforces, target, w0, Cf, energy, tol_k, active, marquardt, prm, iprm_frozen, o4)
                Fn = np.empty((n, 3))
                Ft = np.empty(h0 + m)
                Jz = np.empty((n, 3, 3))
                _, true_res = _evaluate(
                    q2, y2, D, gforces, target, w0, C, energy, False, ws, Fn, Ft, Jz, Jz, Jz, np.empty((n, m, 3)),
                    np.empty(m),
                )  # fmt: skip
                if true_res < o3[2]:
                    q[:] = q2
                    yl[:] = y2
                    o3[0], o3[2] = o4[0], true_res
                o3[1] += o4[1]
            current = False
            ytip[:] = yl[:h0]
            iters += o3[1]
            residual = o3[2]
            ok = o3[0] == _CONVERGED or o3[2] <= final_tol  # a stall below stall_tol counts as converged
            status = _CONVERGED if ok else int(o3[0])
            inner_ok = o3[2] <= final_tol and tol_k <= tol
            outer += 1
            if m:  # λ ← max(0, λ − ρc) from the geometry of the inner solution (seed note 4)
                _displacements(q, lr, d)
                for j in range(m):
                    lam[kl[j], cl[j]] = max(ll[j] - _plane_gap(Wl, Nl, hl, d, j) * rho, 0.0)
            # The equilibrium holds the force unknowns f, which the rows tie to max(0, λ − ρc) only
            # to ρ × the residual: a pulling f, or an f where the contact is free, is no answer
            # (contact.solve_contact: λ ← f⁺, ρ back to at most warm_rho, no growth on the way).
            solved = True
            consistent = True
            feq[:] = 0.0
            stray = 0.0
            for j in range(m):
                fj = yl[h0 + j]
                pushes = lam[kl[j], cl[j]] > 0.0
                stray = max(stray, max(-fj, 0.0) if pushes else abs(fj))
                feq[kl[j], cl[j]] = max(fj, 0.0) if pushes else 0.0
                neq[kl[j], cl[j], 0], neq[kl[j], cl[j], 1], neq[kl[j], cl[j], 2] = Nl[j, 0], Nl[j, 1], Nl[j, 2]
                teq[kl[j], cl[j]] = tl[j]
            if stray > force_tol:
                consistent = False
                for j in range(m):
                    lam[kl[j], cl[j]] = max(yl[h0 + j], 0.0)
                rho = min(rho, warm_rho)
                viol_prev = math.inf
        if finished:
            status = _CONVERGED
        elif active and status == _CONVERGED:
            status = _MAX_ITERATIONS
        # forces on nodes: a segment contact at t shares (1 − t, t) between its end nodes. Those of
        # the last inner solve on its planes (the normals of the contact points one outer iteration
        # earlier); a sample that no inner solve touched keeps its multipliers on the current normals.
        if not current:
            _positions(q, lr, d, pos)
            _candidates(cp, ca, cr, ch, cm, pos, lam, band, golden, seg_end, phi, nrm, tt)
        node_forces[:] = 0.0
        pen = 0.0
        for k in range(K):
            for c in range(2 * n):
                pen = max(pen, -phi[k, c])
                f = feq[k, c] if solved else lam[k, c]
                if f == 0.0:
                    continue
                tc = teq[k, c] if solved else tt[k, c]
                lo = 0.0 if c < n else 1.0 - tc
                e = c if c < n else c - n
                for i in range(3):
                    ni = neq[k, c, i] if solved else nrm[k, c, i]
                    node_forces[k, e, i] += lo * f * ni
                    node_forces[k, e + 1, i] += (1.0 - lo) * f * ni
        out[0], out[1], out[2], out[3], out[4] = status, iters, residual, outer, pen

    @njit(parallel=True, **_jit)
    def _contact_batch(
        q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cm, lam, rho, warm, active, fprm, iprm_c, prm, iprm,
        iprm_frozen, marquardt, marquardt_free, prm_free, out, node_forces,
    ):  # fmt: skip
        for b in prange(q.shape[0]):
            _contact_sample(
                q[b], ytip[b], D[b], gforces[b], target[b], w0[b], cp[b], ca[b], cr[b], ch[b], cm[b], lam[b], rho[b],
                warm, active[b], fprm, iprm_c, prm, iprm, iprm_frozen, marquardt, marquardt_free, prm_free, out[b],
                node_forces[b],
            )  # fmt: skip


def element_displacements(q: torch.Tensor, element_length) -> torch.Tensor | None:
    """rod.element_displacements compiled (CPU, float64, scalar element length, no gradient), or None."""
    if not (
        ENABLED
        and q.device.type == "cpu"
        and q.dtype == torch.float64
        and isinstance(element_length, float | int)
        and not (torch.is_grad_enabled() and q.requires_grad)
        and q.dim() == 3
        and q.shape[1] >= 2
    ):
        return None
    d = np.empty((q.shape[0], q.shape[1] - 1, 3))
    _run(_displacements_batch, _array(q, *q.shape), float(element_length), d)
    return torch.from_numpy(d)


def _geometry_applies(cyl, *points: torch.Tensor) -> bool:
    """The geometry kernels take CPU float64 tensors that need no gradient (autograd cannot see
    through them: a caller that differentiates φ gets the torch version)."""
    tensors = (*points, cyl.point, cyl.direction, cyl.radius, cyl.half_length)
    return (
        ENABLED
        and all(t.device.type == "cpu" and t.dtype == torch.float64 for t in tensors)
        and not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))
    )


def signed_distance(cyl, x) -> tuple[torch.Tensor, torch.Tensor] | None:
    """obstacles.signed_distance in a compiled loop (CPU, float64), or None where it does not apply."""
    if not _geometry_applies(cyl, x):
        return None
    B, K, N = cyl.radius.shape[0], cyl.count, x.shape[1]
    phi, normal = np.empty((B, K, N)), np.empty((B, K, N, 3))
    args = (
        _array(cyl.point, B, K, 3), _array(cyl.direction, B, K, 3), _array(cyl.radius, B, K),
        _array(cyl.half_length, B, K), np.ascontiguousarray(cyl.mask.expand(B, K).numpy()), _array(x, B, N, 3),
    )  # fmt: skip
    _run(_signed_distance_batch, *args, phi, normal)
    return torch.from_numpy(phi), torch.from_numpy(normal)


def closest_on_segments(cyl, a, b, iterations: int, cutoff) -> torch.Tensor | None:
    """obstacles.closest_on_segments in a compiled loop (CPU, float64), or None where it does not
    apply (the caller then runs the torch version)."""
    if not _geometry_applies(cyl, a, b):
        return None
    B, K, N = cyl.radius.shape[0], cyl.count, a.shape[1]
    t = np.empty((B, K, N))
    args = (
        _array(cyl.point, B, K, 3), _array(cyl.direction, B, K, 3), _array(cyl.radius, B, K),
        _array(cyl.half_length, B, K), _array(a, B, N, 3), _array(b, B, N, 3),
    )  # fmt: skip
    _run(_closest_batch, *args, int(iterations), 0.0 if cutoff is None else float(cutoff), cutoff is not None, t)
    return torch.from_numpy(t)


def _array(x: torch.Tensor, *shape: int) -> np.ndarray:
    """A contiguous float64 numpy copy of x, broadcast to ``shape``."""
    return np.array(x.detach().to(torch.float64).expand(*shape).numpy(), dtype=np.float64, order="C")


def _inputs(problem, state):
    """The problem's arrays as float64 numpy copies (the kernels write q and y in place), the
    contact slots (B, M, ...) (M = 0 without contacts) and the frozen-branch flag."""
    B, n = state.q.shape[0], problem.n
    M = problem.n_contacts
    w0 = problem.rest_curvature
    if problem.formulation == "kkt":  # y = (μ, f)
        y, forces, target = _array(state.y[:, : 3 + M], B, 3 + M), problem.gravity_forces, _array(problem.target, B, 3)
    else:  # forward: the tip force is a dead load, Φ = weight − f (RodProblem.element_forces); y = f
        y = _array(state.y[:, :M], B, M) if M else np.zeros((B, 3))  # (the energy mode ignores y)
        target = np.zeros((B, 3))
        forces = problem.gravity_forces - problem.tip_force[:, None, :]
    base = (
        _array(state.q, B, n + 1, 4),
        y,
        _array(problem.stiffness, B, 3),
        _array(forces, B, n, 3),
        target,
        np.zeros((B, n, 3)) if w0 is None else _array(w0, B, n, 3),
    )
    if M:
        frozen = problem.contact_frozen
        contacts = (
            _array(problem.contact_weights, B, M, n),
            _array(problem.contact_normals, B, M, 3),
            _array(problem.contact_offsets, B, M),
            _array(problem.contact_multipliers, B, M),
            _array(1.0 / problem.contact_rho, B),
            frozen is not None,
            np.zeros((B, M), dtype=np.bool_) if frozen is None else frozen.numpy().copy(),
        )
    else:
        contacts = (
            np.zeros((B, 0, n)),
            np.zeros((B, 0, 3)),
            np.zeros((B, 0)),
            np.zeros((B, 0)),
            np.ones(B),
            False,
            np.zeros((B, 0), dtype=np.bool_),
        )
    return base + (contacts,)


def _run(kernel, *args) -> None:
    """Run a parallel kernel on torch's number of threads. Numba's OpenMP layer shares the
    OpenMP runtime with torch, and starting it resets the runtime's thread count (measured:
    torch at 1 thread ran on 2 afterwards), so torch's setting is put back."""
    threads = torch.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        kernel(*args)
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


def _announce_compilation(kernel, what: str, seconds: int) -> None:
    """Say so when the first call of ``kernel`` in this process has to compile it (no disk cache)."""
    if kernel.signatures:
        return
    try:
        cached = os.path.exists(kernel._cache._cache_file._index_path)
    except AttributeError:  # another numba version: say nothing
        return
    if not cached:
        logger.warning(f"torchcont: compiling the CPU {what} (numba; once, about {seconds} s, then cached)")


def levenberg_marquardt(problem, state, config, active=None, tol=None):
    """:func:`torchcont.lm.levenberg_marquardt` for a free kkt problem (see :func:`applies`)."""
    from . import lm
    from .residuals import State

    B, dt = state.q.shape[0], state.q.dtype
    arrays = _inputs(problem, state)
    q, y = arrays[:2]
    tol = config.tolerance(dt) if tol is None else tol
    tol_b = tol.detach().double().numpy().copy() if isinstance(tol, torch.Tensor) else np.full(B, float(tol))
    act = np.ones(B, dtype=np.bool_) if active is None else active.numpy().copy()
    prm, iprm = _lm_parameters(config)
    out = np.empty((B, 3))
    _announce_compilation(_solve_batch, "solver kernels", 35)
    energy = problem.formulation != "kkt" and not problem.n_contacts  # conservative: applies() checked
    _run(_solve_batch, *arrays, tol_b, act, bool(config.marquardt), energy, prm, iprm, out)
    yq = state.y.clone()
    if not energy:
        yq[:, : y.shape[1]] = torch.from_numpy(y).to(dt)
    status, iterations = torch.from_numpy(out[:, 0]).long(), torch.from_numpy(out[:, 1]).long()
    return lm.LMResult(State(torch.from_numpy(q).to(dt), yq), status, iterations, torch.from_numpy(out[:, 2]).to(dt))


def _lm_parameters(config):
    """prm, iprm of :func:`_solve_one` for an LMConfig."""
    from . import lm

    prm = np.array(
        [
            config.alpha,
            config.beta,
            config.mu,
            config.w,
            config.sigma_low,
            config.sigma_high,
            config.damping_power,
            config.mu_min,
            config.mu_max,
            lm.ENERGY_SLACK,
            lm.ENERGY_PROGRESS,
        ],
        dtype=np.float64,
    )
    iprm = np.array([config.max_iterations, config.max_backtracks, config.stall_iterations], dtype=np.int64)
    return prm, iprm


def contact_applies(problem, state, cyl, config) -> bool:
    """True when :func:`solve_contact` here can run the whole contact loop for this solve."""
    tensors = (cyl.point, cyl.direction, cyl.radius, cyl.half_length)
    return (
        applies(problem, state, config)
        and problem.n_contacts == 0
        and all(t.device.type == "cpu" for t in tensors)
        and not (torch.is_grad_enabled() and any(t.requires_grad for t in (*tensors, state.q, state.y)))
    )


def solve_contact(problem, start, cyl, config, inner, free, frozen, contact, active, length, multipliers):
    """The loop of :func:`torchcont.contact.solve_contact` compiled, one sample per thread (see
    :func:`_contact_sample`; ``inner``, ``free`` and ``frozen`` are the LMConfigs of its inner
    solves with contact slots, of those without and of the frozen re-solve). Returns (LMResult,
    node forces (B, K, n+1, 3), penetration (B,), outer iterations (B,), multipliers (B, K, 2n))
    in the problem's dtype."""
    from . import lm
    from .contact import INEXACT_ABOVE, SEGMENT_END, effective_force_tol
    from .residuals import State

    q0 = start.state.q
    B, n, dt = q0.shape[0], problem.n, q0.dtype
    K = cyl.count
    arrays = _inputs(problem, start.state)
    q, _, D, forces, target, w0 = arrays[:6]
    h0 = problem.n_tip
    ytip = _array(start.state.y[:, :h0], B, h0)
    geometry = (
        _array(cyl.point, B, K, 3),
        _array(cyl.direction, B, K, 3),
        _array(cyl.radius, B, K),
        _array(cyl.half_length, B, K),
        np.ascontiguousarray(cyl.mask.expand(B, K).numpy()),
    )
    warm = multipliers is not None
    lam = _array(multipliers.clamp_min(0), B, K, 2 * n) if warm else np.zeros((B, K, 2 * n))
    rho = np.full(B, contact.warm_rho if warm else contact.rho)
    tol = config.tolerance(dt)
    final_tol = max(tol, contact.stall_tol) if dt == torch.float64 else tol
    fprm = np.array(
        [
            contact.rho_growth,
            contact.rho_max,
            contact.penetration_tol / length,
            contact.gap_tol / length,
            contact.band / length,
            tol,
            final_tol,
            contact.multiplier,
            contact.inner_tol_factor,
            INEXACT_ABOVE * contact.penetration_tol / length,
            SEGMENT_END,
            contact.rho_progress,
            effective_force_tol(contact, dt),
            contact.warm_rho,
        ]
    )
    iprm_c = np.array([contact.max_outer, 30], dtype=np.int64)  # 30: closest_on_segments' golden-section steps
    prm, iprm = _lm_parameters(inner)
    prm_free, _ = _lm_parameters(free)
    _, iprm_frozen = _lm_parameters(frozen)
    out = np.empty((B, 5))
    out[:, 0] = start.status.numpy()
    out[:, 1] = start.iterations.numpy()
    out[:, 2] = start.residual.detach().double().numpy()
    node_forces = np.empty((B, K, n + 1, 3))
    _announce_compilation(_contact_batch, "contact loop", 20)
    _run(
        _contact_batch, q, ytip, D, forces, target, w0, *geometry, lam, rho, warm,
        active.numpy().copy(), fprm, iprm_c, prm, iprm, iprm_frozen, bool(inner.marquardt), bool(free.marquardt),
        prm_free, out, node_forces,
    )  # fmt: skip
    y = start.state.y.clone()
    y[:, :h0] = torch.from_numpy(ytip).to(dt)
    status, iterations = torch.from_numpy(out[:, 0]).long(), torch.from_numpy(out[:, 1]).long()
    result = lm.LMResult(State(torch.from_numpy(q).to(dt), y), status, iterations, torch.from_numpy(out[:, 2]).to(dt))
    to = lambda x: torch.from_numpy(x).to(dt)  # noqa: E731
    return result, to(node_forces), to(out[:, 4]), torch.from_numpy(out[:, 3]).long(), to(lam)


def evaluate(problem, state, jacobian: bool = True):
    """Residual and Jacobian blocks of a kkt problem from the kernels (tests compare them with
    :meth:`torchcont.residuals.RodProblem.evaluate`): (Fn, Ft, Jd, Ju, Jt, Jc, slope) as torch
    tensors (see :func:`_evaluate`; the padded contact slots included)."""
    arrays = _inputs(problem, state)
    B, n, M = state.q.shape[0], problem.n, problem.n_contacts
    Fn, Ft = np.empty((B, n, 3)), np.empty((B, (3 if problem.formulation == "kkt" else 0) + M))
    Jd, Ju, Jt = (np.zeros((B, n, 3, 3)) for _ in range(3))
    Jc, slope = np.zeros((B, n, M, 3)), np.zeros((B, M))
    _run(_evaluate_batch, *arrays, jacobian, Fn, Ft, Jd, Ju, Jt, Jc, slope)
    return tuple(torch.from_numpy(x) for x in (Fn, Ft, Jd, Ju, Jt, Jc, slope))


def positive_definite(Jd, Ju) -> torch.Tensor:
    """(B,) bool: the symmetric block-tridiagonal matrices with 3×3 diagonal blocks Jd (B, n, 3, 3)
    and super-diagonal blocks Ju (B, n, 3, 3) (the last unused) are positive definite."""
    out = np.empty(Jd.shape[0], dtype=np.bool_)
    _run(_positive_definite_batch, _array(Jd, *Jd.shape), _array(Ju, *Ju.shape), out)
    return torch.from_numpy(out)


def restricted_positive_definite(Jd, Ju, C, E) -> torch.Tensor:
    """(B,) bool: :func:`torchcont.stability.inertia_test` compiled (blocks Jd, Ju (B, n, 3, 3),
    border C (B, n, 3, m), its diagonal E (B, m))."""
    out = np.empty(Jd.shape[0], dtype=np.bool_)
    arrays = [_array(x, *x.shape) for x in (Jd, Ju, C, E)]
    _run(_restricted_pd_batch, *arrays, out)
    return torch.from_numpy(out)


def symmetric_step(Jd, Ju, Jt, Fn, Ft, lam):
    """The LM step of the kernels for blocks as :func:`evaluate` returns them: (dx, dy, failed)."""
    B, n = Fn.shape[:2]
    dx, dy = np.empty((B, n, 3)), np.empty((B, 3))
    failed = np.empty(B, dtype=np.bool_)
    arrays = (_array(x, *x.shape) for x in (Jd, Ju, Jt, Fn, Ft, lam))
    _run(_step_batch, *arrays, dx, dy, failed)
    return torch.from_numpy(dx), torch.from_numpy(dy), torch.from_numpy(failed)


def bordered_step(Jd, Ju, Jt, Jc, slope, inv_rho, Fn, Ft, lam, marquardt: bool):
    """The bordered LM step of the kernels (contacts, Marquardt scaling): (dx, dy, gx, gy, failed)."""
    B, n = Fn.shape[:2]
    h = Ft.shape[1]
    dx, dy, gx, gy = np.empty((B, n, 3)), np.empty((B, h)), np.empty((B, n, 3)), np.empty((B, h))
    failed = np.empty(B, dtype=np.bool_)
    arrays = [_array(x, *x.shape) for x in (Jd, Ju, Jt, Jc, slope, inv_rho, Fn, Ft, lam)]
    _run(_bordered_batch, *arrays, marquardt, dx, dy, gx, gy, failed)
    return tuple(torch.from_numpy(x) for x in (dx, dy, gx, gy, failed))
