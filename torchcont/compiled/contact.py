"""The contact loop of Table 2 (:func:`torchcont.solver.contact.solve_contact`), one sample per thread
(numba): outer iterations, candidates, inner LM solves and multiplier updates in one call."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .assembly import WORKSPACE, displacements, evaluate, no_geometry, positions
from .geometry import candidates
from .jit import JIT
from .layout import CONTACT_INT, CONTACT_REAL, CONVERGED, DIVERGED, MAX_ITERATIONS
from .lm import solve_one


@njit(inline="always", **JIT)
def _plane_gap(W, N, h, d, j):
    """c = n·(r_c − r_0) − h of contact slot j (residuals.RodProblem.contact_gap): W (m, n), N (m, 3),
    h (m), element displacements d (n, 3)."""
    r = 0.0
    for el in range(d.shape[0]):
        w = W[j, el]
        if w != 0.0:
            r += w * (N[j, 0] * d[el, 0] + N[j, 1] * d[el, 1] + N[j, 2] * d[el, 2])
    return r - h[j]


@njit(**JIT)
def slot_rows(on, val, pos, phi, nrm, tt, ytip, m):
    """The contact rows of one sample, a slot per candidate of ``on`` (K, 2n) bool, in (k, c) order:
    W (m, n), N (m, 3), h (m) the tangent planes n·r = h through the surface points (positions
    pos (n+1, 3), candidates phi, tt (K, 2n), nrm (K, 2n, 3)); λ (m) = val (K, 2n) at the slots;
    the slots' obstacle k, candidate c (m) and point t (m); y (h0 + m): ytip (h0), then λ."""
    K, n, h0 = on.shape[0], pos.shape[0] - 1, ytip.shape[0]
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
                continue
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
            ll[s] = val[k, c]
            yl[h0 + s] = val[k, c]
            kl[s], cl[s], tl[s] = k, c, t
            s += 1
    return Wl, Nl, hl, ll, kl, cl, tl, yl


@njit(**JIT)
def _contact_sample(
    q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cq, cm, lam, rho, warm, active, fprm, iprm_c, prm, iprm,
    iprm_frozen, marquardt, marquardt_free, prm_free, out, node_forces,
):  # fmt: skip
    """contact.solve_contact for one sample: Table 2's outer loop, its inner LM solves
    (:func:`solve_one` on the sample's own slots) and the multiplier updates, same steps.

    q (n+1, 4), ytip (h0) the tip unknowns (both in place); cylinders cp, ca (K, 3), cr, ch, cq (rounding), cm
    (K) (relative to the base, units of L, inflated); lam (K, 2n) the multipliers (in place);
    fprm, iprm_c: the settings of layout.CONTACT_REALS and layout.CONTACT_INTS;
    prm, iprm, iprm_frozen: the LM parameters of the inner solves and of the frozen re-solve (see
    :func:`solve_one`); ``marquardt``, ``marquardt_free``, ``prm_free``: the damping of inner
    solves with contact slots, of those without (free solves) and the latter's prm.
    out = (status, iterations, residual, outer, penetration): the start's status, iterations
    and residual in, the loop's out. node_forces (K, n+1, 3) out.

    Per sample where the torch loop decides per batch: an inner solve without slots is a free
    solve (the forward model's one in its energy mode), and only a solve with slots that stalls
    gets the frozen re-solve.
    """
    R = CONTACT_REAL
    growth, rho_max, tol_pen, tol_gap = fprm[R.rho_growth], fprm[R.rho_max], fprm[R.penetration_tol], fprm[R.gap_tol]
    band, tol, final_tol, lam0 = fprm[R.band], fprm[R.tol], fprm[R.final_tol], fprm[R.multiplier]
    seg_end, progress, force_tol = fprm[R.segment_end], fprm[R.rho_progress], fprm[R.force_tol]
    warm_rho = fprm[R.warm_rho]
    max_outer, golden = iprm_c[CONTACT_INT.max_outer], iprm_c[CONTACT_INT.golden_steps]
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
    inner_ok = status == CONVERGED
    viol_prev = math.inf
    outer = 0
    finished = False
    o3 = np.empty(3)
    o4 = np.empty(3)
    ws = np.empty(WORKSPACE)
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
        positions(q, lr, d, pos)
        candidates(cp, ca, cr, ch, cq, cm, pos, lam, band, golden, seg_end, phi, nrm, tt)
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
        for k in range(K):
            for c in range(2 * n):
                if not on[k, c]:
                    lam[k, c] = 0.0
                elif it == 0 and not warm:
                    lam[k, c] = lam0
        Wl, Nl, hl, ll, kl, cl, tl, yl = slot_rows(on, lam, pos, phi, nrm, tt, ytip, m)
        ir = np.full(1, 1.0 / rho)
        fl = np.zeros(m, dtype=np.bool_)
        C = (Wl, Nl, hl, ll, ir, np.zeros(1, dtype=np.bool_), fl, np.empty(m), no_geometry())
        # No slots: a free solve, with the free solve's damping (the forward model's in its energy
        # mode, on the conservative free problem). (Runtime flags, not literals: one compilation.)
        energy = m == 0 and h0 == 0
        y_in = np.zeros(3) if energy else yl
        mq = marquardt if m else marquardt_free
        solve_one(q, y_in, D, gforces, target, w0, C, energy, tol, active, mq, prm if m else prm_free, iprm, o3)
        if m and o3[0] != CONVERGED and o3[0] != DIVERGED:
            # a stall on the kink of max(0, λ − ρc): re-solve with each branch frozen where it stalled
            displacements(q, lr, d)
            for j in range(m):
                fl[j] = ll[j] - _plane_gap(Wl, Nl, hl, d, j) * rho > 0.0
            Cf = (Wl, Nl, hl, ll, ir, np.ones(1, dtype=np.bool_), fl, np.empty(m), no_geometry())
            q2 = q.copy()
            y2 = yl.copy()
            solve_one(q2, y2, D, gforces, target, w0, Cf, energy, tol, active, marquardt, prm, iprm_frozen, o4)
            Fn = np.empty((n, 3))
            Ft = np.empty(h0 + m)
            Jz = np.empty((n, 3, 3))
            _, true_res = evaluate(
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
        ok = o3[0] == CONVERGED or o3[2] <= final_tol  # a stall below stall_tol counts as converged
        status = CONVERGED if ok else int(o3[0])
        inner_ok = o3[2] <= final_tol
        outer += 1
        if m:  # λ ← max(0, λ − ρc) from the geometry of the inner solution (seed note 4)
            displacements(q, lr, d)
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
        status = CONVERGED
    elif active and status == CONVERGED:
        status = MAX_ITERATIONS
    # forces on nodes: a segment contact at t shares (1 − t, t) between its end nodes. Those of
    # the last inner solve on its planes (the normals of the contact points one outer iteration
    # earlier); a sample that no inner solve touched keeps its multipliers on the current normals.
    if not current:
        positions(q, lr, d, pos)
        candidates(cp, ca, cr, ch, cq, cm, pos, lam, band, golden, seg_end, phi, nrm, tt)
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


@njit(parallel=True, **JIT)
def contact_batch(
    q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cq, cm, lam, rho, warm, active, fprm, iprm_c, prm, iprm,
    iprm_frozen, marquardt, marquardt_free, prm_free, out, node_forces,
):  # fmt: skip
    for b in prange(q.shape[0]):
        _contact_sample(
            q[b], ytip[b], D[b], gforces[b], target[b], w0[b], cp[b], ca[b], cr[b], ch[b], cq[b], cm[b], lam[b], rho[b],
            warm, active[b], fprm, iprm_c, prm, iprm, iprm_frozen, marquardt, marquardt_free, prm_free, out[b],
            node_forces[b],
        )  # fmt: skip
