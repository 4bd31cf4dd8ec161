"""The LM steps of :mod:`torchcont.solver.banded` for one sample (numba): the complex-shift step of free
kkt solves, the bordered normal equations (contacts, Marquardt scaling), Newton's step of the
energy mode, and the positive-definiteness test of the saddle check."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .jit import JIT


@njit(inline="always", **JIT)
def _cminor(A, i, j, k, l):
    """A[i, j]·A[k, l] − A[i, l]·A[k, j] for a complex 3×3 A stored as (2, 3, 3): real, imaginary."""
    pr = A[0, i, j] * A[0, k, l] - A[1, i, j] * A[1, k, l]
    pi = A[0, i, j] * A[1, k, l] + A[1, i, j] * A[0, k, l]
    qr = A[0, i, l] * A[0, k, j] - A[1, i, l] * A[1, k, j]
    qi = A[0, i, l] * A[1, k, j] + A[1, i, l] * A[0, k, j]
    return pr - qr, pi - qi


@njit(inline="always", **JIT)
def _cstore(out, a, b, cr, ci, ir, ii):
    """out[a, b] = (cr + i·ci)(ir + i·ii), out (2, 3, 3) real and imaginary parts."""
    out[0, a, b] = cr * ir - ci * ii
    out[1, a, b] = cr * ii + ci * ir


@njit(**JIT)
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


@njit(**JIT)
def complex_scratch(n):
    """Scratch of :func:`complex_step`, real and imaginary parts first: YU (2, n, 3, 3),
    YR (2, n, 3, 4), A, inv, M (2, 3, 3), L (2, 3, 4)."""
    return (
        np.empty((2, n, 3, 3)), np.empty((2, n, 3, 4)), np.empty((2, 3, 3)),
        np.empty((2, 3, 4)), np.empty((2, 3, 3)), np.empty((2, 3, 3)),
    )  # fmt: skip


@njit(**JIT)
def complex_step(Jd, Ju, Jt, Fn, Ft, lam, YU, YR, A, L, inv, M, dx, dy):
    """d = −Re[(J + i√λ I)⁻¹ F] (banded.symmetric_lm_step) for one sample; False if it failed.

    Block Thomas elimination over the n nodes with the tip multiplier's 3 columns as a border,
    in real arithmetic on (real, imaginary) pairs: J is real, so its products with the complex
    eliminated blocks cost two multiplications, not four. YU (2, n, 3, 3), YR (2, n, 3, 4),
    A, inv, M (2, 3, 3), L (2, 3, 4) scratch (see :func:`complex_scratch`).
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


@njit(**JIT)
def slope_and_quad(Jd, Ju, Jt, Fn, Ft, dx, dy):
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


@njit(**JIT)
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


@njit(inline="always", **JIT)
def _t_row(Jd, Ju, x, j, r, transposed):
    """Row 3j + r of T·x, or of Tᵀ·x, for the symmetric-pattern block-tridiagonal node block T of
    :func:`bordered_step` (Jd_j on the diagonal, Ju_j above, Ju_jᵀ below) and x (n, 3)."""
    n = Jd.shape[0]
    t = 0.0
    for s_ in range(3):
        t += (Jd[j, s_, r] if transposed else Jd[j, r, s_]) * x[j, s_]
        if j:
            t += Ju[j - 1, s_, r] * x[j - 1, s_]
        if j < n - 1:
            t += Ju[j, r, s_] * x[j + 1, s_]
    return t


@njit(**JIT)
def bordered_step(Jd, Ju, Jt, Jc, cslope, inv_rho, Fn, Ft, lam, marquardt, sc, dx, dy, gx, gy):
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
    ``sc``: scratch arrays from :func:`bordered_scratch`. False if it failed.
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


@njit(**JIT)
def bordered_scratch(n, m, h0):
    """Scratch arrays of :func:`bordered_step` for n elements, m contacts and h0 tip unknowns."""
    nx, h = 3 * n, h0 + m
    nb = 2 * h
    return (
        np.empty((nx, nx)),  # (bordered_step zeroes the band it uses)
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


@njit(**JIT)
def bordered_quad(Jd, Ju, Jt, Jc, cslope, inv_rho, dx, dy):
    """½‖J d‖² for the J of :func:`bordered_step`."""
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


@njit(**JIT)
def newton_step(Jd, Ju, Fn, lam, A, dx):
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


@njit(**JIT)
def hessian_quad(Jd, Ju, dx):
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


@njit(parallel=True, **JIT)
def positive_definite_batch(Jd, Ju, out):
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


@njit(**JIT)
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


@njit(**JIT)
def _sym_inv3(A, out):
    """Inverse of a 3×3 matrix by cofactors (unguarded: a singular A gives inf/NaN)."""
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


@njit(**JIT)
def restricted_pd(Jd, Ju, C, E):
    """The block-tridiagonal Hessian (diagonal Jd (n, 3, 3), super-diagonal Ju) of one sample is
    positive definite on the tangent space of the border C (n, 3, m) with diagonal E (m,): the
    inertia count of torchcont.solver.stability.inertia_test, by the same block LDLᵀ sweep (pivot
    inertias by a scalar LDLᵀ each; a ~singular pivot counts as a failure, which the dense test
    then reads). m = 0: H itself is positive definite."""
    n = Jd.shape[0]
    m = C.shape[2]
    S = np.zeros((m, m))
    need = 0
    for c in range(m):
        S[c, c] = E[c]
        if E[c] <= 0.0:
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
    for k in range(n):
        for i in range(3):
            for j in range(3):
                A[i, j] = 0.5 * (Jd[k, i, j] + Jd[k, j, i])
            for c in range(m):
                W[i, c] = C[k, i, c]
        if k > 0:
            for i in range(3):  # G = Uᵀ A_{k−1}⁻¹
                for j in range(3):
                    v = 0.0
                    for l in range(3):
                        v += Ju[k - 1, l, i] * Ainv[l, j]
                    G[i, j] = v
            for i in range(3):
                for j in range(3):
                    v = 0.0
                    for l in range(3):
                        v += G[i, l] * Ju[k - 1, l, j]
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
            return False
        neg += nk
        if neg > need:  # more negative pivots than constraints: the Schur part cannot undo them
            return False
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
    if m:
        for c in range(m):
            for e in range(c + 1, m):
                v = 0.5 * (S[c, e] + S[e, c])
                S[c, e] = v
                S[e, c] = v
        ns = _ldl_negatives(S, m, d, Lm)
        if ns < 0:
            return False
        neg += ns
    return neg == need


@njit(parallel=True, **JIT)
def restricted_pd_batch(Jd, Ju, C, E, out):
    """out[b] = :func:`restricted_pd` of sample b (Jd, Ju (B, n, 3, 3), C (B, n, 3, m), E (B, m))."""
    for b in prange(Jd.shape[0]):
        out[b] = restricted_pd(Jd[b], Ju[b], C[b], E[b])
