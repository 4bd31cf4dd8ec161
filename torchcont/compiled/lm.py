"""The Levenberg–Marquardt loop of :func:`torchcont.solver.lm.levenberg_marquardt`, one sample per
thread (numba): Table 1's Armijo search over 1, β, β², …, the σ ratio test, λ = μ‖f‖^δ, the stall
and divergence tests."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .assembly import WORKSPACE, evaluate, no_geometry
from .jit import JIT
from .layout import CONVERGED, DIVERGED, LM_INT, LM_REAL, MAX_ITERATIONS, NOT_RUN, STALLED
from .steps import (
    bordered_quad,
    bordered_scratch,
    bordered_step,
    complex_scratch,
    complex_step,
    hessian_quad,
    newton_step,
    restricted_pd,
    slope_and_quad,
)


@njit(**JIT)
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


@njit(**JIT)
def _stable(q, y, D, gforces, target, w0, C, energy, have_jacobian, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope):
    """The converged free answer q is a stable equilibrium (issue #23): its Hessian (Jd, Ju; with
    the tip multiplier in its forces) is positive definite on the tangent space of the tip
    constraint (kkt: border C = Jtᵀ, three constraint columns), or on the whole space (energy
    mode). ``have_jacobian``: Jd, … already hold the Jacobian at q (the last full step's), so the
    test costs one O(n) sweep; else it is evaluated here."""
    if not have_jacobian:
        evaluate(q, y, D, gforces, target, w0, C, energy, True, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope)
    n = Jd.shape[0]
    h0 = 0 if energy else Jt.shape[1]
    Cb = np.empty((n, 3, h0))
    for k in range(n):
        for i in range(3):
            for c in range(h0):
                Cb[k, i, c] = Jt[k, c, i]
    return restricted_pd(Jd, Ju, Cb, np.zeros(h0))


@njit(**JIT)
def solve_one(q, y, D, gforces, target, w0, C, energy, tol, run, marquardt, prm, iprm, out):
    """The LM loop of lm.levenberg_marquardt for one sample, in place on q (n+1, 4), y (h0 + m).

    C: the sample's contact slots as :func:`evaluate` takes them (m = 0: a free solve).
    Free solves without Marquardt scaling take the complex-shift step (J is symmetric), the
    others the bordered normal equations. With ``energy`` (forward model, conservative loads,
    no contacts) the merit is E_t and the step Newton's on its Hessian (lm.py, energy mode).
    prm, iprm: the settings of layout.LM_REALS and layout.LM_INTS. out = (status, iterations,
    ‖f‖∞) as float64; a fourth entry asks for the stability test of a converged free answer
    (m = 0): 1.0 where it is stable (:func:`_stable`), else 0.0 (failed, inconclusive or not
    converged: the caller tests those).
    """
    alpha, beta, mu, wf = prm[LM_REAL.alpha], prm[LM_REAL.beta], prm[LM_REAL.mu], prm[LM_REAL.w]
    s_low, s_high, power = prm[LM_REAL.sigma_low], prm[LM_REAL.sigma_high], prm[LM_REAL.damping_power]
    mu_min, mu_max, slack = prm[LM_REAL.mu_min], prm[LM_REAL.mu_max], prm[LM_REAL.energy_slack]
    progress = prm[LM_REAL.energy_progress]
    max_it, max_bt = iprm[LM_INT.max_iterations], iprm[LM_INT.max_backtracks]
    stall_it = iprm[LM_INT.stall_iterations]
    n = q.shape[0] - 1
    m = C[2].shape[0]
    h = y.shape[0]
    h0 = h - m  # 3 tip unknowns (kkt) or none (forward)
    inv_rho = C[4][0]
    symmetric = m == 0 and not marquardt and h0 == 3
    rows = 0 if energy else h  # global rows in ‖f‖ (none in the energy mode)
    ws = np.empty(WORKSPACE)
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
    YU, YR, A, L, inv, M = complex_scratch(n)
    H = np.zeros((3 * n, 3 * n) if energy else (1, 1))  # the energy mode's banded factorisation
    sc = bordered_scratch(n if not (symmetric or energy) else 1, m, h0)
    cost, res = evaluate(q, y, D, gforces, target, w0, C, energy, False, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope)
    out[1] = 0.0
    out[2] = res
    test = out.shape[0] > 3 and m == 0
    if out.shape[0] > 3:
        out[3] = 0.0
    if not run:  # not active: the residual at the start, as the torch loop reports it
        out[0] = NOT_RUN
        return
    if not math.isfinite(cost):
        out[0] = DIVERGED
        return
    if res <= tol:
        out[0] = CONVERGED
        if test and _stable(q, y, D, gforces, target, w0, C, energy, False, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope):
            out[3] = 1.0
        return
    best = res
    mark = cost  # the energy at the last progress (energy mode)
    since_best = 0
    have_jacobian = False  # the Jacobian at q is already in Jd, … (a full step's trial point)
    for it in range(max_it):
        if not have_jacobian:
            evaluate(q, y, D, gforces, target, w0, C, energy, True, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope)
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
            failed = not newton_step(Jd, Ju, Fn, lam, H, dx)
            if not failed:
                for e in range(n):
                    for k in range(3):
                        slope += Fn[e, k] * dx[e, k]
                quad = hessian_quad(Jd, Ju, dx)
            dy[:] = 0.0
        elif symmetric:
            failed = not complex_step(Jd, Ju, Jt, Fn, Ft, lam, YU, YR, A, L, inv, M, dx, dy)
            if failed:  # banded.symmetric_lm_step solves such samples by the normal equations
                sc0 = bordered_scratch(n, 0, 3)
                failed = not bordered_step(
                    Jd, Ju, Jt, Jc, cslope, 1.0, Fn, Ft, lam, marquardt, sc0, dx, dy, gx, gy
                )  # marquardt is False here: the flag, not a literal, keeps one compilation
            if not failed:
                slope, quad = slope_and_quad(Jd, Ju, Jt, Fn, Ft, dx, dy)
        else:
            failed = not bordered_step(Jd, Ju, Jt, Jc, cslope, inv_rho, Fn, Ft, lam, marquardt, sc, dx, dy, gx, gy)
            if not failed:
                for e in range(n):
                    for k in range(3):
                        slope += gx[e, k] * dx[e, k]
                for k in range(h):
                    slope += gy[k] * dy[k]
                quad = bordered_quad(Jd, Ju, Jt, Jc, cslope, inv_rho, dx, dy)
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
                    ct, rt = evaluate(
                        qn, yn, D, gforces, target, w0, C, energy, True, ws, Fn2, Ft2, Jd, Ju, Jt, Jc, cslope
                    )
                else:
                    ct, rt = evaluate(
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
        descended = energy and cost < mark - progress * max(abs(mark), 1.0)  # energy mode: E_t fell
        if res <= 0.5 * best or descended:
            if res <= 0.5 * best:
                best = res
            mark = cost
            since_best = 0
        else:
            since_best += 1
        if res <= tol:
            out[0] = CONVERGED
            if test and _stable(q, y, D, gforces, target, w0, C, energy, have_jacobian, ws, Fn, Ft, Jd, Ju, Jt,
                                Jc, cslope):  # fmt: skip
                out[3] = 1.0
            return
        if mu >= mu_max:
            out[0] = DIVERGED
            return
        if since_best >= stall_it:
            out[0] = STALLED
            return
    out[0] = MAX_ITERATIONS


@njit(**JIT)
def _solve_sample(q, y, D, gforces, target, w0, contact, tol, run, marquardt, energy, prm, iprm, out):
    """:func:`solve_one` on the sample's own contact slots: the padded slots of the batch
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
    C = (Wl, Nl, hl, ll, ir, fm, fl, np.empty(m), no_geometry())
    solve_one(q, yl, D, gforces, target, w0, C, energy, tol, run, marquardt, prm, iprm, out)
    y[:h0] = yl[:h0]
    for k in range(m):
        y[h0 + idx[k]] = yl[h0 + k]


@njit(parallel=True, **JIT)
def solve_batch(q, y, D, gforces, target, w0, contacts, tol, active, marquardt, energy, prm, iprm, out):
    W, N, off, lam, inv_rho, frz_mode, frz = contacts
    for b in prange(q.shape[0]):
        contact = (W[b], N[b], off[b], lam[b], inv_rho[b], frz_mode, frz[b])
        _solve_sample(
            q[b], y[b], D[b], gforces[b], target[b], w0[b], contact, tol[b], active[b], marquardt, energy,
            prm, iprm, out[b],
        )  # fmt: skip
