"""The adjoint solve of implicit gradients (torchcont.solver.implicit) for free problems (numba).

The Jacobian of a free kkt or forward problem at its answer is symmetric (Jl = Ju shifted and
transposed, Jy = Jtᵀ, Jty = 0), so Jᵀλ = g is J λ = g: block Thomas elimination over the n
nodes (3×3 blocks) with the tip multiplier's 3 columns as a border closed by its Schur
complement, O(n) per sample, as the LM step of :func:`.steps.complex_step` without its shift.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .jit import JIT
from .steps import _sym_inv3 as _cofactor_inverse

RESIDUAL_TOL = 1e-9  # ‖Jλ − g‖ ≤ tol·(‖g‖ + ‖J‖·‖λ‖), else the sample falls back to a pivoted dense solve


@njit(**JIT)
def _inv3(A, out):
    """out = A⁻¹ (3×3) by cofactors; False if singular or not finite."""
    det = (
        A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
        + A[0, 1] * (A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2])
        + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])
    )
    if det == 0.0 or not math.isfinite(det):
        return False
    _cofactor_inverse(A, out)
    return True


@njit(**JIT)
def symmetric_solve(Jd, Ju, Jt, gx, gy, border, YU, YR, A, L, inv, x, y):
    """x (n, 3), y (3) with J (x, y) = (gx, gy) for the symmetric bordered J of one sample
    (``border`` False: no tip rows and columns, y untouched); False if a pivot block is singular,
    the answer is not finite or its residual is above :data:`RESIDUAL_TOL`.

    Scratch: YU (n, 3, 3), YR (n, 3, 4), A, inv (3, 3), L (3, 4).
    """
    n = gx.shape[0]
    c = 4 if border else 1  # right-hand sides: [Jy | g] or [g]
    for k in range(n):
        for i in range(3):
            for j in range(3):
                A[i, j] = Jd[k, i, j]
            if border:
                for j in range(3):
                    L[i, j] = Jt[k, j, i]
            L[i, c - 1] = gx[k, i]
        if k:
            for i in range(3):  # A −= Ju_{k−1}ᵀ YU_{k−1}, L −= Ju_{k−1}ᵀ YR_{k−1}
                for j in range(3):
                    t = 0.0
                    for r in range(3):
                        t += Ju[k - 1, r, i] * YU[k - 1, r, j]
                    A[i, j] -= t
                for j in range(c):
                    t = 0.0
                    for r in range(3):
                        t += Ju[k - 1, r, i] * YR[k - 1, r, j]
                    L[i, j] -= t
        if not _inv3(A, inv):
            return False
        for i in range(3):
            for j in range(3):
                t = 0.0
                for r in range(3):
                    t += inv[i, r] * Ju[k, r, j]
                YU[k, i, j] = t
            for j in range(c):
                t = 0.0
                for r in range(3):
                    t += inv[i, r] * L[r, j]
                YR[k, i, j] = t
    for k in range(n - 2, -1, -1):  # back substitution: X_k = YR_k − YU_k X_{k+1}
        for i in range(3):
            for j in range(c):
                t = 0.0
                for r in range(3):
                    t += YU[k, i, r] * YR[k + 1, r, j]
                YR[k, i, j] -= t
    if border:  # (Σ Jt_k X_k^y) y = Σ Jt_k X_k^g − gy; x = X^g − X^y y
        for i in range(3):
            L[i, 3] = -gy[i]
            for j in range(3):
                A[i, j] = 0.0
        for k in range(n):
            for i in range(3):
                for r in range(3):
                    jt = Jt[k, i, r]
                    for j in range(3):
                        A[i, j] += jt * YR[k, r, j]
                    L[i, 3] += jt * YR[k, r, 3]
        if not _inv3(A, inv):
            return False
        for i in range(3):
            t = 0.0
            for j in range(3):
                t += inv[i, j] * L[j, 3]
            y[i] = t
        for k in range(n):
            for i in range(3):
                t = YR[k, i, 3]
                for j in range(3):
                    t -= YR[k, i, j] * y[j]
                x[k, i] = t
    else:
        for k in range(n):
            for i in range(3):
                x[k, i] = YR[k, i, 0]
    # residual check (a pivot-free elimination can lose accuracy where a pivoted one would not)
    rn, gn, jn, xn = 0.0, 0.0, 0.0, 0.0
    for k in range(n):
        for i in range(3):
            t = -gx[k, i]
            for j in range(3):
                t += Jd[k, i, j] * x[k, j]
                jn = max(jn, abs(Jd[k, i, j]), abs(Ju[k, i, j]))
                if k + 1 < n:
                    t += Ju[k, i, j] * x[k + 1, j]
                if k:
                    t += Ju[k - 1, j, i] * x[k - 1, j]
                if border:
                    t += Jt[k, j, i] * y[j]
                    jn = max(jn, abs(Jt[k, j, i]))
            rn = max(rn, abs(t))
            gn = max(gn, abs(gx[k, i]))
            xn = max(xn, abs(x[k, i]))
    if border:
        for i in range(3):
            t = -gy[i]
            for k in range(n):
                for j in range(3):
                    t += Jt[k, i, j] * x[k, j]
            rn = max(rn, abs(t))
            gn = max(gn, abs(gy[i]))
            xn = max(xn, abs(y[i]))
    if not (math.isfinite(rn) and math.isfinite(xn)):
        return False
    return rn <= RESIDUAL_TOL * (gn + 3.0 * (n + 1) * jn * xn)


@njit(parallel=True, **JIT)
def symmetric_solve_batch(Jd, Ju, Jt, gx, gy, border, x, y, ok):
    """:func:`symmetric_solve` of every sample: Jd, Ju, Jt (B, n, 3, 3), gx (B, n, 3), gy (B, 3)
    → x (B, n, 3), y (B, 3), ok (B,) bool."""
    n = Jd.shape[1]
    for b in prange(Jd.shape[0]):
        YU, YR = np.empty((n, 3, 3)), np.empty((n, 3, 4))
        A, inv, L = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 4))
        ok[b] = symmetric_solve(Jd[b], Ju[b], Jt[b], gx[b], gy[b], border, YU, YR, A, L, inv, x[b], y[b])
