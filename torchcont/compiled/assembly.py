"""The node assembly of :meth:`torchcont.solver.residuals.RodProblem.evaluate` for one sample, with
contact slots, and the backbone sums of Eqs. 26–27 (numba)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .elements import element_gradient, element_second
from .geometry import closest_t, signed_distance_point
from .jit import JIT

WORKSPACE = 208  # floats of the scratch ``ws`` that evaluate slices its small per-element vectors from


@njit(**JIT)
def no_geometry():
    """The ninth entry of an :func:`evaluate` slot tuple C for slots on fixed planes (none exact)."""
    return (np.empty((0, 3)), np.empty((0, 3)), np.empty(0), np.empty(0), np.empty(0, dtype=np.int64),
            np.empty(0, dtype=np.int64), np.zeros(1, dtype=np.int64), np.empty((0, 3)), np.empty((0, 3)),
            np.empty(0))  # fmt: skip


@njit(**JIT)
def exact_planes(q, C):
    """Put every contact slot of C on the exact geometry of the shape q (n+1, 4), in place: its
    candidate's point (a node, or the point of a segment closest to the cylinder, t recomputed),
    the outward normal there and the tangent plane through its surface point, so that the row's c
    is the signed distance φ itself and its Jacobian n·∂r_c/∂δ (t fixed: the envelope theorem).

    C[8] = (axis points (m, 3), axes (m, 3), radii (m), half lengths (m) of each slot's inflated
    cylinder, candidate (m) as in geometry.candidates, reference (m), golden steps (1,), and
    per stiffness slot its direction V (m, 3) and (cu, num, den) (m, 3), roundings (m)); no-op
    when empty. A slot with a candidate < 0 is a stiffness slot of the contact slot ``reference``
    (:func:`stiffness_rows`), no force, no plane: −1 the turn of the normal about the axis, −4 its
    turn in the meridian plane (on a rounded rim), −2 the sliding of a segment's closest point.
    Its rank-one term is κ z zᵀ with κ = f·num/den and z = ∂(cu·V·r_c + own·n·d_e)/∂δ (own: −2
    only, on the segment's element); num = 0 where it has none (a cap, or inside).

    The Hessian of φ is κ1 e_φ e_φᵀ + κ2 w wᵀ: on the mantle κ1 = 1/ρ (ρ the distance from the
    axis), κ2 = 0; on the rim, the torus of tube radius Q about the core's rim circle at distance
    o = φ + Q, κ1 = n_r/ρ, κ2 = 1/o (w = n_a e_r − n_r e_a the meridian tangent); on a cap none.
    The slide of the closest point (t with n·d_e = 0) adds f/(p·d_e) z zᵀ, p = ∇²φ d_e.
    """
    Wc, Nc, hc = C[0], C[1], C[2]
    gP, gA, gR, gH, gc, gref, gi, gV, gS, gQ = C[8]
    m = hc.shape[0]
    if m == 0 or gc.shape[0] != m:
        return
    n = q.shape[0] - 1
    d = np.empty((n, 3))
    pos = np.empty((n + 1, 3))
    positions(q, 1.0 / n, d, pos)
    va = np.empty(3)
    ab = np.empty(3)
    x = np.empty(3)
    for s in range(m):
        c = gc[s]
        if c < 0:
            Wc[s, :] = 0.0
            Nc[s, :] = 0.0
            hc[s] = 0.0
            continue
        e = c if c < n else c - n
        t = 1.0
        if c >= n:
            t = closest_t(gP[s], gA[s], gR[s], gH[s], gQ[s], pos[e], pos[e + 1], gi[0], 0.0, False, va, ab)
        for i in range(3):
            x[i] = pos[e, i] + t * (pos[e + 1, i] - pos[e, i])
        phi = signed_distance_point(gP[s], gA[s], gR[s], gH[s], gQ[s], True, x, Nc[s])
        for el in range(n):
            Wc[s, el] = 1.0 if el < e else (t if el == e else 0.0)
        hc[s] = Nc[s, 0] * x[0] + Nc[s, 1] * x[1] + Nc[s, 2] * x[2] - phi
        A, N = gA[s], Nc[s]
        r0, r1, r2 = x[0] - gP[s, 0], x[1] - gP[s, 1], x[2] - gP[s, 2]
        ax = r0 * A[0] + r1 * A[1] + r2 * A[2]
        r0, r1, r2 = r0 - ax * A[0], r1 - ax * A[1], r2 - ax * A[2]
        rx = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        Q = gQ[s]
        qr, qa = rx - (gR[s] - Q), abs(ax) - (gH[s] - Q)
        rim = Q > 0.0 and qr > 0.0 and qa > 0.0 and rx > 0.0
        interior = c >= n and 0.0 < t < 1.0
        de0, de1, de2 = d[e, 0], d[e, 1], d[e, 2]
        o = nr = f0 = f1 = f2 = w0 = w1 = w2 = p0 = p1 = p2 = pd = 0.0
        v0 = v1 = v2 = rho = vd = 0.0
        lateral = False
        if rim:
            o = math.sqrt(qr * qr + qa * qa)
            nr, na = qr / o, qa / o
            er0, er1, er2 = r0 / rx, r1 / rx, r2 / rx
            sg = 1.0 if ax >= 0 else -1.0
            f0 = A[1] * er2 - A[2] * er1  # e_φ = a × e_r
            f1 = A[2] * er0 - A[0] * er2
            f2 = A[0] * er1 - A[1] * er0
            w0, w1, w2 = na * er0 - nr * sg * A[0], na * er1 - nr * sg * A[1], na * er2 - nr * sg * A[2]
            fd = f0 * de0 + f1 * de1 + f2 * de2
            wd = w0 * de0 + w1 * de1 + w2 * de2
            k1, k2 = nr / rx, 1.0 / o
            p0, p1, p2 = k1 * fd * f0 + k2 * wd * w0, k1 * fd * f1 + k2 * wd * w1, k1 * fd * f2 + k2 * wd * w2
            pd = p0 * de0 + p1 * de1 + p2 * de2
        else:
            v0 = A[1] * N[2] - A[2] * N[1]
            v1 = A[2] * N[0] - A[0] * N[2]
            v2 = A[0] * N[1] - A[1] * N[0]
            lateral = abs(ax) < gH[s] and abs(N[0] * A[0] + N[1] * A[1] + N[2] * A[2]) < 1e-9
            rho = phi + gR[s]
            vd = v0 * de0 + v1 * de1 + v2 * de2
        for a in range(m):  # this contact's stiffness slots
            if gc[a] >= 0 or gref[a] != s:
                continue
            gS[a, 0], gS[a, 1], gS[a, 2] = 1.0, 0.0, 1.0
            if rim:
                if gc[a] == -1:
                    gV[a, 0], gV[a, 1], gV[a, 2] = f0, f1, f2
                    gS[a, 1], gS[a, 2] = -nr, rx
                elif gc[a] == -4:
                    gV[a, 0], gV[a, 1], gV[a, 2] = w0, w1, w2
                    gS[a, 1], gS[a, 2] = -1.0, o
                elif interior and pd != 0.0:
                    gV[a, 0], gV[a, 1], gV[a, 2] = p0, p1, p2
                    gS[a, 1], gS[a, 2] = 1.0, pd
            elif lateral:
                gV[a, 0], gV[a, 1], gV[a, 2] = v0, v1, v2
                if gc[a] == -1:
                    gS[a, 1], gS[a, 2] = -1.0, rho
                elif gc[a] == -2 and interior and vd != 0.0:
                    gS[a, 0], gS[a, 1], gS[a, 2] = vd / rho, rho, vd * vd


@njit(**JIT)
def stiffness_rows(y, C, h0, Ft, cslope, Jc, hessian):
    """The geometric stiffness of the exact contact rows (:func:`exact_planes`), as stiffness slots.

    (The Hessians of φ behind these: :func:`exact_planes`.) A force f·n(r_c) at a point r_c on the
    mantle turns with the point: ∂n/∂r = v vᵀ/ρ, so the
    node rows gain −(f/ρ)·u uᵀ, u = ∂(v·r_c)/∂δ; a segment's closest point also slides (t with
    n·d_e = 0), which adds f ρ/(v·d_e)²·z zᵀ, z = ∂(n·d_e)/∂δ + (v·d_e/ρ)·u (the derivative of
    that condition). Each rank-one κ·z zᵀ is a slot with no force in the residual, row value 0,
    Jacobian row (κ/ρ_p)·z and column −zᵀ (ρ_p the rows' proximal ρ): the step's elimination of
    its unknown ζ = −κ z·dx puts κ·z zᵀ into the node block, which the bordered step cannot hold
    itself (it couples every node up to the contact). Jc of these slots (the z) comes in here
    from :func:`evaluate`; their cslope and rows go out.
    """
    gc, gref, gS = C[8][4], C[8][5], C[8][8]
    inv_rho = C[4][0]
    m = gc.shape[0]
    for a in range(m):
        if gc[a] >= 0:
            continue
        f = y[h0 + gref[a]]
        kappa = f * gS[a, 1] / gS[a, 2] if gS[a, 1] != 0.0 else 0.0
        Ft[h0 + a] = 0.0
        cslope[a] = kappa * inv_rho
        if hessian and kappa == 0.0:
            Jc[:, a, :] = 0.0  # no row, no column: its unknown stays out of the step


@njit(**JIT)
def evaluate(q, y, D, gforces, target, w0, C, energy, hessian, ws, Fn, Ft, Jd, Ju, Jt, Jc, cslope):
    """Residual (Fn (n, 3), Ft (h0 + m)) of one sample and, with ``hessian``, its Jacobian
    blocks, as residuals.RodProblem.evaluate: Jd, Ju (n, 3, 3) (Jl = Ju shifted and
    transposed), Jt (n, 3, 3) = ∂r_n/∂δ_j (the tip rows; Jy's tip columns are Jtᵀ) and, for the
    m contacts, Jc (n, m, 3) = ∂(n_c·r_c)/∂δ_j and the branch slopes cslope (m) (the contact
    rows are cslope·Jc, their force columns −Jcᵀ, Jty = diag(0, 1/ρ)).

    C = (W (m, n), normals (m, 3), offsets h (m), multipliers λ (m), 1/ρ (1,), frozen mode (1,),
    frozen branches (m,), scratch (m,), geometry): the contact slots (RodProblem.contact_*), m ≥ 0;
    a non-empty geometry (:func:`exact_planes`) puts them on the exact geometry of q first.
    y = (μ (3), f (m)) for kkt (h0 = 3 tip unknowns and rows), y = f (m) for the forward model
    with contacts (h0 = 0). Returns (½‖F‖², ‖F‖∞), or with ``energy`` (the forward model with
    conservative loads, y = 0, its tip rows ignored) (E_t, ‖Fn‖∞): the total potential of Eq. 11
    and the loads (RodProblem.residual_and_energy).
    """
    exact_planes(q, C)
    Wc, Nc, hc, lamc, inv_rho, frz_mode, frz, rc, G = C
    gc, gref, gV, gS = G[4], G[5], G[7], G[8]  # (the stiffness slots' z: exact_planes)
    exact = gc.shape[0] > 0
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
    zv = ws[70:73]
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
        if hessian and exact:
            for c in range(m):  # the stiffness slots' z = cu·∂(v·r_c)/∂δ + cw·∂(n·d_e)/∂δ of their contact
                if gc[c] >= 0:
                    continue
                s_ = gref[c]
                w = Wc[s_, e]
                cs = gc[s_]
                own = 1.0 if (gc[c] == -2 and (cs if cs < n else cs - n) == e) else 0.0
                cu = gS[c, 0]
                if w == 0.0 and own == 0.0:
                    continue
                for k in range(3):
                    zv[k] = cu * w * gV[c, k] + own * Nc[s_, k]
                for j in range(3):
                    Jc[e, c, j] += zv[0] * Db[0, j] + zv[1] * Db[1, j] + zv[2] * Db[2, j]
                    if e:
                        Jc[e - 1, c, j] += zv[0] * Da[0, j] + zv[1] * Da[1, j] + zv[2] * Da[2, j]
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
    if exact:
        stiffness_rows(y, C, h0, Ft, cslope, Jc, hessian)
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
        ws = np.empty(WORKSPACE)
        C = (W[b], N[b], off[b], lam[b], np.full(1, inv_rho[b]), np.full(1, frz_mode), frz[b], np.empty(M),
             no_geometry())  # fmt: skip
        evaluate(
            q[b], y[b], D[b], gforces[b], target[b], w0[b], C, False, hessian, ws,
            Fn[b], Ft[b], Jd[b], Ju[b], Jt[b], Jc[b], cslope[b],
        )  # fmt: skip
