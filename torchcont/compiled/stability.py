"""The stability test of converged answers (:mod:`torchcont.solver.stability`), one sample per thread
(numba): the Hessian blocks and the border of the active constraints on the exact contact geometry,
and the inertia count, in one call.

The contact rows and their geometric stiffness are those of the active-set finish: its slots
(active_set._exact_slots) put on the exact geometry of the answer by the assembly
(assembly.exact_planes, assembly.stiffness_rows), so that each contact's row is ∂φ/∂δ and each
stiffness slot a rank-one κ·z zᵀ of f·∇²(−φ) (the turn of the normal about the axis and, on a
rounded rim, in the meridian plane; the slide of a segment's closest point; nothing on a cap).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .active_set import _exact_slots
from .assembly import WORKSPACE, evaluate
from .jit import JIT
from .steps import restricted_pd


@njit(**JIT)
def border_sample(q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cq, cm, lam, force_tol, golden, Jd, Ju, Cb, Eb):
    """The stability test of one sample: returns the verdict and fills Jd, Ju (n, 3, 3) and, when
    Cb (n, 3, mb) has columns, the border Cb and its diagonal Eb (mb) (unused columns: zero, −1).

    q (n+1, 4); ytip (h0) the tip multiplier (kkt, h0 = 3) or empty (forward; gforces then holds
    the tip force as a dead load); cylinders cp, ca (K, 3), cr, ch, cq, cm (K) (inflated, units of
    L, relative to the base); lam (K, 2n) the answer's forces per candidate (units of F_ref): a
    contact is active where λ > ``force_tol``. The border: the tip rows (E = 0), the active
    contacts' rows ∂φ/∂δ (E = 0), and per stiffness slot with κ ≠ 0 the column √|κ|·z with
    E = −sign κ, whose Schur complement adds κ·z zᵀ to H (solver.stability.Border).
    """
    n = q.shape[0] - 1
    K = cr.shape[0]
    h0 = ytip.shape[0]
    m = 0
    for k in range(K):
        if cm[k]:
            for c in range(2 * n):
                if lam[k, c] > force_tol:
                    m += 1
    Wl = np.zeros((m, n))
    Nl = np.zeros((m, 3))
    hl = np.zeros(m)
    ll = np.empty(m)
    kl = np.empty(m, dtype=np.int64)
    cl = np.empty(m, dtype=np.int64)
    yl = np.empty(h0 + m)
    yl[:h0] = ytip
    s = 0
    for k in range(K):
        if cm[k]:
            for c in range(2 * n):
                if lam[k, c] > force_tol:
                    ll[s], yl[h0 + s], kl[s], cl[s] = lam[k, c], lam[k, c], k, c
                    s += 1
    C, y = _exact_slots(Wl, Nl, hl, ll, yl, kl, cl, cp, ca, cr, ch, cq, golden, 1.0, h0)  # ρ = 1: slope = κ
    mt = C[2].shape[0]
    ws = np.empty(WORKSPACE)
    Fn = np.empty((n, 3))
    Ft = np.empty(h0 + mt)
    Jt = np.zeros((n, 3, 3))
    Jc = np.zeros((n, mt, 3))
    slope = np.empty(mt)
    evaluate(q, y, D, gforces, target, w0, C, False, True, ws, Fn, Ft, Jd, Ju, Jt, Jc, slope)
    mb = h0 + m
    for a in range(m, mt):
        if slope[a] != 0.0:
            mb += 1
    Cl = np.zeros((n, 3, mb))
    El = np.zeros(mb)
    for j in range(n):
        for i in range(3):
            for r in range(h0):
                Cl[j, i, r] = Jt[j, r, i]
            for c in range(m):
                Cl[j, i, h0 + c] = Jc[j, c, i]
    col = h0 + m
    for a in range(m, mt):
        kappa = slope[a]
        if kappa == 0.0:
            continue
        w = math.sqrt(abs(kappa))
        El[col] = -1.0 if kappa > 0.0 else 1.0
        for j in range(n):
            for i in range(3):
                Cl[j, i, col] = w * Jc[j, a, i]
        col += 1
    ok = restricted_pd(Jd, Ju, Cl, El)
    if Cb.shape[2]:
        Cb[:, :, :] = 0.0
        Eb[:] = -1.0
        Cb[:, :, :mb] = Cl
        Eb[:mb] = El
    return ok


@njit(parallel=True, **JIT)
def stability_batch(q, ytip, D, gforces, target, w0, cp, ca, cr, ch, cq, cm, lam, force_tol, golden, blocks, Jd, Ju,
                    Cb, Eb, out):  # fmt: skip
    """out[b] = :func:`border_sample` of sample b; with ``blocks`` its Jd, Ju (B, n, 3, 3) and
    border Cb (B, n, 3, mb), Eb (B, mb) are kept (mb ≥ every sample's columns), else scratch."""
    B, n = q.shape[0], q.shape[1] - 1
    for b in prange(B):
        if blocks:
            out[b] = border_sample(q[b], ytip[b], D[b], gforces[b], target[b], w0[b], cp[b], ca[b], cr[b], ch[b],
                                   cq[b], cm[b], lam[b], force_tol, golden, Jd[b], Ju[b], Cb[b], Eb[b])  # fmt: skip
        else:
            out[b] = border_sample(q[b], ytip[b], D[b], gforces[b], target[b], w0[b], cp[b], ca[b], cr[b], ch[b],
                                   cq[b], cm[b], lam[b], force_tol, golden, np.empty((n, 3, 3)), np.empty((n, 3, 3)),
                                   np.empty((n, 3, 0)), np.empty(0))  # fmt: skip
