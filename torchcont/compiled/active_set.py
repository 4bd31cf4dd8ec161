"""The active-set finishing method of the contact solve (:mod:`torchcont.solver.active_set`), one
sample per thread (numba): the contacts of the active set as equality rows on the exact geometry
(assembly.exact_planes, with the stiffness slots of assembly.stiffness_rows), the set updated by the
sign of the forces and by the penetrating candidates, in one call."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .assembly import WORKSPACE, evaluate, exact_planes, positions
from .contact import slot_rows
from .geometry import candidates
from .jit import JIT
from .layout import CONTACT_INT, CONTACT_REAL, CONVERGED, DIVERGED, MAX_ITERATIONS
from .lm import solve_one


@njit(**JIT)
def _exact_slots(Wl, Nl, hl, ll, yl, kl, cl, cp, ca, cr, ch, cq, golden, rho, h0):
    """The slot tuple of :func:`evaluate` for the m contact slots of :func:`slot_rows` on the exact
    geometry (assembly.exact_planes), every one engaged (frozen), followed by their stiffness slots
    (assembly.stiffness_rows: one per contact, one more per segment contact, one more on a finite
    cylinder with a rounded rim); y (h0 + m) extended by their unknowns (zero)."""
    m = hl.shape[0]
    n = Wl.shape[1]
    ms = 0
    for j in range(m):
        ms += (2 if cl[j] >= n else 1) + (1 if (math.isfinite(ch[kl[j]]) and cq[kl[j]] > 0) else 0)
    mt = m + ms
    W = np.zeros((mt, n))
    N = np.zeros((mt, 3))
    h = np.zeros(mt)
    lam = np.zeros(mt)
    y = np.zeros(h0 + mt)
    y[: h0 + m] = yl
    W[:m], N[:m], h[:m], lam[:m] = Wl, Nl, hl, ll
    gP, gA, gR, gH, gQ = np.zeros((mt, 3)), np.zeros((mt, 3)), np.ones(mt), np.ones(mt), np.zeros(mt)
    gc = np.empty(mt, dtype=np.int64)
    gref = np.empty(mt, dtype=np.int64)
    a = m
    for j in range(m):
        for i in range(3):
            gP[j, i], gA[j, i] = cp[kl[j], i], ca[kl[j], i]
        gR[j], gH[j], gQ[j] = cr[kl[j]], ch[kl[j]], cq[kl[j]]
        gc[j], gref[j] = cl[j], j
        for kind in (-1, -2, -4):
            if kind == -2 and cl[j] < n:
                continue
            if kind == -4 and not (math.isfinite(gH[j]) and gQ[j] > 0):
                continue
            gc[a], gref[a] = kind, j
            a += 1
    G = (gP, gA, gR, gH, gc, gref, np.full(1, golden), np.zeros((mt, 3)), np.zeros((mt, 3)), gQ)
    C = (W, N, h, lam, np.full(1, 1.0 / rho), np.ones(1, dtype=np.bool_), np.ones(mt, dtype=np.bool_), np.empty(mt), G)
    return C, y


@njit(**JIT)
def _finish_sample(
    q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cq, cm, lam, active, fprm, iprm_c, prm, iprm, marquardt,
    marquardt_free, prm_free, out, node_forces,
):  # fmt: skip
    """solver.active_set.finish for one sample, the same steps.

    q (n+1, 4), ytip (3) (in place); cylinders cp, ca (K, 3), cr, ch, cq (rounding), cm (K); lam (K, 2n) the start's
    forces per candidate (its active set is lam > 0), in units of F_ref, in; the answer's forces out.
    fprm, iprm_c: layout.CONTACT_REALS and layout.CONTACT_INTS; prm, iprm: the LM settings of the
    solves with slots, prm_free those without. out = (status, iterations, residual, outer,
    penetration): the start's iterations in, the method's out; node_forces (K, n+1, 3) out.
    """
    R = CONTACT_REAL
    tol_pen, tol_gap, band, tol = fprm[R.penetration_tol], fprm[R.gap_tol], fprm[R.band], fprm[R.tol]
    final_tol, seg_end, force_tol, rho = fprm[R.final_tol], fprm[R.segment_end], fprm[R.force_tol], fprm[R.finish_rho]
    join = fprm[R.finish_join]
    max_outer, golden = iprm_c[CONTACT_INT.finish_iterations], iprm_c[CONTACT_INT.golden_steps]
    max_failed = iprm_c[CONTACT_INT.finish_failures]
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
    f = lam.copy()
    for k in range(K):
        for c in range(2 * n):
            on[k, c] = f[k, c] > 0.0
    iters = out[1]
    status, residual = MAX_ITERATIONS, out[2]
    inner_ok = False  # the start's equilibrium is not one of these rows: solve at least once
    outer = 0
    failed = 0  # solves that neither converged nor stalled below final_tol
    finished = False
    o3 = np.empty(3)
    ws = np.empty(WORKSPACE)
    Fn = np.empty((n, 3))
    feq = np.zeros((K, 2 * n))
    neq = np.zeros((K, 2 * n, 3))
    teq = np.ones((K, 2 * n))
    for it in range(max_outer + 1):
        if not active:
            break
        positions(q, lr, d, pos)
        candidates(cp, ca, cr, ch, cq, cm, pos, f, band, golden, seg_end, phi, nrm, tt)
        pen = 0.0
        gap = -math.inf
        for k in range(K):
            for c in range(2 * n):
                pen = max(pen, -phi[k, c])
                if on[k, c] and f[k, c] > force_tol:
                    gap = max(gap, phi[k, c])
        if inner_ok and pen <= tol_pen and gap <= tol_gap:
            finished = True
            break
        if it == max_outer or failed >= max_failed:
            break  # (a sample whose solves keep failing goes on with Table 2's loop at once)
        # The active set: a contact leaves where its force pulls, a segment contact whose point
        # reached an end of its segment hands its force to that node, a candidate joins where it
        # penetrates (the primal-dual active-set rule f − c·φ > 0, with the inactive f = 0).
        for k in range(K):
            for c in range(2 * n):
                if on[k, c] and f[k, c] <= 0.0:
                    on[k, c] = False
                if on[k, c] and not math.isfinite(phi[k, c]):
                    on[k, c] = False
                    if c >= n:
                        e = c - n
                        node = e if tt[k, c] >= 0.5 else e - 1
                        if node >= 0 and math.isfinite(phi[k, node]):
                            on[k, node] = True
                            f[k, node] = max(f[k, node], 0.0) + f[k, c]
                    f[k, c] = 0.0
        m = 0
        for k in range(K):
            for c in range(2 * n):
                if not on[k, c] and math.isfinite(phi[k, c]) and phi[k, c] < -join:
                    on[k, c] = True
                    f[k, c] = 0.0
                if not on[k, c]:
                    f[k, c] = 0.0
                else:
                    m += 1
        Wl, Nl, hl, ll, kl, cl, tl, yl = slot_rows(on, f, pos, phi, nrm, tt, ytip, m)
        # To the LM tolerance (a stall below final_tol counts, as in Table 2). Every slot engaged
        # (frozen) and on the exact geometry at every evaluation (exact_planes): the row
        # (f − λ)/ρ + φ = 0 holds the candidate on the surface, its force at the candidate's
        # current closest point along the normal there; a proximal term with λ the last force
        C, yl = _exact_slots(Wl, Nl, hl, ll, yl, kl, cl, cp, ca, cr, ch, cq, golden, rho, h0)
        Ft = np.empty(yl.shape[0])
        mt = C[2].shape[0]
        Jz = np.empty((n, 3, 3))
        if it == 0:
            # A start that balances its forces at the exact contact points already (a previous
            # answer: node and tip rows within final_tol) costs no iteration; its contacts' rows
            # are the acceptance's (penetration and gap, tested at the top of the next iteration).
            evaluate(q, yl, D, gforces, target, w0, C, False, False, ws, Fn, Ft, Jz, Jz, Jz, np.empty((n, mt, 3)),
                     np.empty(mt))  # fmt: skip
            r0 = 0.0
            for e in range(n):
                for k in range(3):
                    r0 = max(r0, abs(Fn[e, k]))
            for k in range(h0):
                r0 = max(r0, abs(Ft[k]))
            o3[0], o3[1], o3[2] = CONVERGED, 0.0, r0
        if it > 0 or o3[2] > final_tol:
            solve_one(q, yl, D, gforces, target, w0, C, False, tol, True, marquardt if m else marquardt_free,
                      prm if m else prm_free, iprm, o3)  # fmt: skip
            exact_planes(q, C)  # the slots at the answer's shape (the last evaluation may have been a rejected trial)
        Wx, Nx = C[0], C[1]  # the contacts' points t and normals at the answer
        for j in range(m):
            e = cl[j] if cl[j] < n else cl[j] - n
            tl[j] = Wx[j, e]
        ytip[:] = yl[:h0]
        iters += o3[1]
        residual = o3[2]
        inner_ok = o3[0] == CONVERGED or o3[2] <= final_tol
        status = CONVERGED if inner_ok else int(o3[0])
        if not inner_ok:
            failed += 1
        outer += 1
        feq[:] = 0.0
        for j in range(m):
            fj = yl[h0 + j]
            f[kl[j], cl[j]] = fj
            feq[kl[j], cl[j]] = max(fj, 0.0)
            neq[kl[j], cl[j], 0], neq[kl[j], cl[j], 1], neq[kl[j], cl[j], 2] = Nx[j, 0], Nx[j, 1], Nx[j, 2]
            teq[kl[j], cl[j]] = tl[j]
            if fj < -force_tol:
                inner_ok = False  # a pulling contact is no answer: it leaves the set next
        if o3[0] == DIVERGED:
            status = DIVERGED
            break
    if finished:
        status = CONVERGED
    elif active and status == CONVERGED:
        status = MAX_ITERATIONS
    # the forces of the last solve on its planes, which the returned shape balances exactly; a
    # segment contact at t shares (1 − t, t) between its end nodes
    node_forces[:] = 0.0
    for k in range(K):
        for c in range(2 * n):
            lam[k, c] = feq[k, c]
            fc = feq[k, c]
            if fc == 0.0:
                continue
            lo = 0.0 if c < n else 1.0 - teq[k, c]
            e = c if c < n else c - n
            for i in range(3):
                node_forces[k, e, i] += lo * fc * neq[k, c, i]
                node_forces[k, e + 1, i] += (1.0 - lo) * fc * neq[k, c, i]
    out[0], out[1], out[2], out[3], out[4] = status, iters, residual, outer, pen


@njit(parallel=True, **JIT)
def finish_batch(
    q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cq, cm, lam, active, fprm, iprm_c, prm, iprm, marquardt,
    marquardt_free, prm_free, out, node_forces,
):  # fmt: skip
    for b in prange(q.shape[0]):
        _finish_sample(
            q[b], ytip[b], D[b], gforces[b], target[b], w0[b], cp[b], ca[b], cr[b], ch[b], cq[b], cm[b], lam[b],
            active[b],
            fprm, iprm_c, prm, iprm, marquardt, marquardt_free, prm_free, out[b], node_forces[b],
        )  # fmt: skip
