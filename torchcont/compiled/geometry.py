"""Cylinder geometry for one sample (numba): signed distances, closest points on segments and the
contact candidates of :func:`torchcont.solver.contact.solve_contact`."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..model.obstacles import NEWTON_H, NEWTON_STEPS
from .jit import JIT


@njit(**JIT)
def _phi_on_segment(va, ab, A, R, H, t):
    """φ of a finite cylinder with a sharp rim (radius R, half length H; the core of a rounded
    one) at the point va + t·ab (relative to its axis point)."""
    v0, v1, v2 = va[0] + t * ab[0], va[1] + t * ab[1], va[2] + t * ab[2]
    s_ = v0 * A[0] + v1 * A[1] + v2 * A[2]
    r0, r1, r2 = v0 - s_ * A[0], v1 - s_ * A[1], v2 - s_ * A[2]
    dr = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2) - R
    da = abs(s_) - H
    out = math.sqrt(max(dr, 0.0) ** 2 + max(da, 0.0) ** 2)
    return out + min(max(dr, da), 0.0)


@njit(**JIT)
def closest_t(P, A, R, H, Q, a, b, iterations, cutoff, use_cutoff, va, ab):
    """obstacles.closest_on_segments for one cylinder (axis point P, unit direction A, radius R,
    half length H, rounding Q) and one segment a → b (3,), same steps; va, ab: (3,) scratch."""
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
    if not (abs(s_ax) > H - Q or math.sqrt(q0 * q0 + q1 * q1 + q2 * q2) < R):
        return t  # radially outside and along the straight mantle: the infinite cylinder's point
    R, H = R - Q, H - Q  # φ = φ of the core cylinder − Q: the same minimiser
    if use_cutoff:
        nab = math.sqrt(ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2])
        bound = min(_phi_on_segment(va, ab, A, R, H, 0.0), _phi_on_segment(va, ab, A, R, H, 1.0)) - Q - 0.5 * nab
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
    if not (0.0 < tb < 1.0):
        return tb
    # Newton steps on the slope ∇φ·ab after the golden section (obstacles.closest_on_segments)
    g_best, f_best = abs(_slope_on_segment(va, ab, A, R, H, tb)), _phi_on_segment(va, ab, A, R, H, tb)
    for _ in range(NEWTON_STEPS):
        g0 = _slope_on_segment(va, ab, A, R, H, tb)
        d2 = _slope_on_segment(va, ab, A, R, H, tb + NEWTON_H) - _slope_on_segment(va, ab, A, R, H, tb - NEWTON_H)
        d2 = d2 / (2 * NEWTON_H)
        if not d2 > 0:
            break
        tn = tb - g0 / d2
        if not (0.0 < tn < 1.0):
            break
        g_new, f_new = abs(_slope_on_segment(va, ab, A, R, H, tn)), _phi_on_segment(va, ab, A, R, H, tn)
        if not (g_new < g_best and f_new <= f_best):  # (a kink: no step)
            break
        tb, g_best, f_best = tn, g_new, f_new
    return tb


@njit(parallel=True, **JIT)
def closest_batch(P, A, R, H, Q, a, b, iterations, cutoff, use_cutoff, out):
    """:func:`closest_t` of every sample's segments a[s] → b[s] (B, N, 3) and cylinders (B, K, ...)
    into out (B, K, N): obstacles.closest_on_segments as one kernel."""
    B, K, N = out.shape
    for bk in prange(B * K):
        s, k = bk // K, bk % K
        va, ab = np.empty(3), np.empty(3)
        for j in range(N):
            out[s, k, j] = closest_t(P[s, k], A[s, k], R[s, k], H[s, k], Q[s, k], a[s, j], b[s, j], iterations,
                                     cutoff, use_cutoff, va, ab)  # fmt: skip


@njit(**JIT)
def _slope_on_segment(va, ab, A, R, H, t):
    """∇φ·ab of a finite cylinder with a sharp rim (the core) at va + t·ab; φ of the rounded one
    differs by a constant."""
    v0, v1, v2 = va[0] + t * ab[0], va[1] + t * ab[1], va[2] + t * ab[2]
    s_ = v0 * A[0] + v1 * A[1] + v2 * A[2]
    r0, r1, r2 = v0 - s_ * A[0], v1 - s_ * A[1], v2 - s_ * A[2]
    rho = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    inv = 1.0 / max(rho, 1e-300)
    gr = (r0 * ab[0] + r1 * ab[1] + r2 * ab[2]) * inv  # e_r·ab
    ga = (ab[0] * A[0] + ab[1] * A[1] + ab[2] * A[2]) * (1.0 if s_ >= 0 else -1.0)  # e_a·ab
    qr, qa = rho - R, abs(s_) - H
    if qr > 0 and qa > 0:
        out = math.sqrt(qr * qr + qa * qa)
        return (qr * gr + qa * ga) / out
    return gr if qr >= qa else ga


@njit(**JIT)
def signed_distance_point(P, A, R, H, Q, mask, x, nrm):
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
    qr, qa = dr + Q, da + Q
    drp, dap = max(qr, 0.0), max(qa, 0.0)
    if qr > 0 and qa > 0:  # beyond the core's rim: distance to its rim circle, less the rounding Q
        out = math.sqrt(drp * drp + dap * dap)
        phi = out - Q
        io = 1.0 / max(out, 1e-300)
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


@njit(**JIT)
def candidates(cp, ca, cr, ch, cq, cm, pos, lam, cutoff, iterations, seg_end, phi, nrm, tt):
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
            phi[k, c] = signed_distance_point(cp[k], ca[k], cr[k], ch[k], cq[k], cm[k], pos[c + 1], nrm[k, c])
            tt[k, c] = 1.0
        phi_a = signed_distance_point(cp[k], ca[k], cr[k], ch[k], cq[k], cm[k], pos[0], n0)  # the base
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
            t = closest_t(cp[k], ca[k], cr[k], ch[k], cq[k], pos[e], pos[e + 1], iterations, cutoff, True, va, ab)
            for i in range(3):
                x[i] = pos[e, i] + t * (pos[e + 1, i] - pos[e, i])
            p = signed_distance_point(cp[k], ca[k], cr[k], ch[k], cq[k], cm[k], x, nrm[k, n + e])
            phi[k, n + e] = p if (t > seg_end and t < 1.0 - seg_end) else math.inf
            tt[k, n + e] = t
