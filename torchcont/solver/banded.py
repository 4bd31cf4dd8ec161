"""Structured linear algebra for the LM step: block-banded Jacobians with a small dense border.

Every residual in torchcont has the same shape of Jacobian. Free nodes i = 0..n−1 carry p unknowns
x_i; a few global unknowns y (h of them: the tip multiplier) touch every node. Node residuals
F_i (m rows) depend on x_{i−1}, x_i, x_{i+1} and y; a few global rows F_t (g of them: the tip
position) depend on every x_i and on y:

    J = [ tridiag(Jl, Jd, Ju)   Jy  ]      (n·m + g) × (n·p + h)
        [ Jt_0 … Jt_{n−1}       Jty ]

The LM step (Table 1) solves (JᵀJ + λS)·d = −JᵀF. JᵀJ restricted to x is block pentadiagonal;
the dense rank-g part JtᵀJt is kept out of it with an auxiliary z = Jt·d + F_t, which gives the
bordered system

    [ N + λS   Jtᵀ ] [d]   [ −Jnᵀ F_n ]
    [ Jt       −I  ] [z] = [ −F_t     ].

Pairing neighbouring nodes makes N block tridiagonal with 2p×2p blocks; it is factorised by
block Thomas elimination (n/2 sequential steps, each batched over B), and the border of size
h + g is closed with its Schur complement. Cost per sample and step: O(n·p³); memory O(n·p²).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor


@dataclasses.dataclass
class BandedJacobian:
    """Blocks of J. Shapes: Jl, Jd, Ju (B, n, m, p); Jy (B, n, m, h); Jt (B, n, g, p); Jty (B, g, h).

    Jl[:, 0] and Ju[:, -1] must be zero (no neighbour there).
    """

    Jl: Tensor
    Jd: Tensor
    Ju: Tensor
    Jy: Tensor
    Jt: Tensor
    Jty: Tensor

    def index(self, idx: Tensor) -> BandedJacobian:
        return BandedJacobian(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))


_DENSE_INDEX: dict = {}


def _dense_index(n: int, m: int, p: int, h: int, g: int, device) -> dict:
    """Row/column index tensors that scatter every block of J into its dense matrix at once."""
    key = (n, m, p, h, g, str(device))
    if key not in _DENSE_INDEX:
        with torch.inference_mode(False):  # cached index tensors are ordinary tensors
            node = torch.arange(n, device=device)
            r = (node[:, None, None] * m + torch.arange(m, device=device)[None, :, None]).expand(n, m, p)
            c = node[:, None, None] * p + torch.arange(p, device=device)[None, None, :]
            idx = {
                "Jd": (r, c.expand(n, m, p)),
                "Jl": (r[1:], (c - p).expand(n, m, p)[1:]),
                "Ju": (r[:-1], (c + p).expand(n, m, p)[:-1]),
                "Jy": (r[..., :1].expand(n, m, h), (n * p + torch.arange(h, device=device)).expand(n, m, h)),
                "Jt": (
                    (n * m + torch.arange(g, device=device))[None, :, None].expand(n, g, p),
                    (node[:, None, None] * p + torch.arange(p, device=device)[None, None, :]).expand(n, g, p),
                ),
            }
            _DENSE_INDEX[key] = idx
    return _DENSE_INDEX[key]


def to_dense(J: BandedJacobian) -> Tensor:
    """The full Jacobian (B, n·m + g, n·p + h), rows and columns ordered node by node then border.

    One scatter per block type. Used by the dense step of small batches, tests and benchmarks.
    """
    B, n, m, p = J.Jd.shape
    h, g = J.Jy.shape[-1], J.Jt.shape[-2]
    A = J.Jd.new_zeros(B, n * m + g, n * p + h)
    idx = _dense_index(n, m, p, h, g, J.Jd.device)
    A[:, idx["Jd"][0], idx["Jd"][1]] = J.Jd
    if n > 1:
        A[:, idx["Jl"][0], idx["Jl"][1]] = J.Jl[:, 1:]
        A[:, idx["Ju"][0], idx["Ju"][1]] = J.Ju[:, :-1]
    if h:
        A[:, idx["Jy"][0], idx["Jy"][1]] = J.Jy
    if g:
        A[:, idx["Jt"][0], idx["Jt"][1]] = J.Jt
        A[:, n * m :, n * p :] = J.Jty
    return A


# torch 2.13's batched CPU LU (MKL getrf inside torch's own batch loop) fails with "Intel oneMKL
# ERROR: Parameter 6 was incorrect on entry to DLASWP" and can hang, for batches of ≥ 2 systems of
# order ≳ 160 with 2 or more threads (measured on this project's 2-core machine; 150 works, single
# systems and one thread work). Such solves run on one thread.
_LU_THREADED_MAX = 128


def solve_ex(A: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.linalg.solve_ex(A, b)``, on one thread where the threaded batched LU is unsafe."""
    if A.device.type != "cpu" or A.shape[-1] <= _LU_THREADED_MAX or A[..., 0, 0].numel() < 2:
        return torch.linalg.solve_ex(A, b)
    threads = torch.get_num_threads()
    if threads == 1:
        return torch.linalg.solve_ex(A, b)
    torch.set_num_threads(1)
    try:
        return torch.linalg.solve_ex(A, b)
    finally:
        torch.set_num_threads(threads)


# Below this many samples the dense solve (one LAPACK call) beats n/2 sequential block steps:
# their fixed per-operation cost dominates small batches (a stalled tail, a single target).
DENSE_BELOW = 8


def _dense_lm_step(J: BandedJacobian, Fn: Tensor, Ft: Tensor, lam: Tensor, marquardt: bool):
    """:func:`lm_step` for small batches: the same normal equations, formed and solved densely."""
    B, n, m, p = J.Jd.shape
    A = to_dense(J)
    F = torch.cat((Fn.flatten(1), Ft), dim=1)
    N = A.mT @ A
    grad = (A.mT @ F[..., None])[..., 0]
    if marquardt:
        S = torch.diagonal(N, dim1=-2, dim2=-1)
        S = torch.maximum(S, 1e-12 * S.amax(1, keepdim=True).clamp_min(1e-300))
    else:
        S = torch.ones_like(grad)
    d, info = solve_ex(N + torch.diag_embed(lam[:, None] * S), -grad[..., None])
    d = d[..., 0]
    failed = (info != 0) | ~torch.isfinite(d).all(-1)
    d = torch.where(failed[:, None], torch.zeros_like(d), d)
    dx, dy = d[:, : n * p].reshape(B, n, p), d[:, n * p :]
    return dx, dy, grad[:, : n * p].reshape(B, n, p), grad[:, n * p :], failed


def _shift_prev(x: Tensor) -> Tensor:
    """out[:, i] = x[:, i−1], zero at i = 0."""
    return torch.cat((torch.zeros_like(x[:, :1]), x[:, :-1]), dim=1)


def _shift_next(x: Tensor) -> Tensor:
    """out[:, i] = x[:, i+1], zero at the last node."""
    return torch.cat((x[:, 1:], torch.zeros_like(x[:, :1])), dim=1)


def apply(J: BandedJacobian, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """J·(x, y). x (B, n, p), y (B, h) → node part (B, n, m), tip part (B, g)."""
    xn = (J.Jl @ _shift_prev(x)[..., None] + J.Jd @ x[..., None] + J.Ju @ _shift_next(x)[..., None])[..., 0]
    xn = xn + (J.Jy @ y[:, None, :, None])[..., 0]
    xt = torch.einsum("bngp,bnp->bg", J.Jt, x) + (J.Jty @ y[..., None])[..., 0]
    return xn, xt


def apply_transpose(J: BandedJacobian, rn: Tensor, rt: Tensor) -> tuple[Tensor, Tensor]:
    """Jᵀ·(rn, rt). rn (B, n, m), rt (B, g) → x part (B, n, p), y part (B, h)."""
    gx = (
        (_shift_prev(J.Ju).mT @ _shift_prev(rn)[..., None])
        + (J.Jd.mT @ rn[..., None])
        + (_shift_next(J.Jl).mT @ _shift_next(rn)[..., None])
    )[..., 0]
    gx = gx + torch.einsum("bngp,bg->bnp", J.Jt, rt)
    gy = torch.einsum("bnmh,bnm->bh", J.Jy, rn) + (J.Jty.mT @ rt[..., None])[..., 0]
    return gx, gy


def _inverse(A: Tensor, require_pd: bool = False) -> tuple[Tensor, Tensor]:
    """Batched inverse of small symmetric blocks, with a per-sample failure flag (B,).

    With ``require_pd`` a block that is not positive definite counts as a failure.
    """
    if A.shape[-1] <= 6 and not require_pd:  # LAPACK's small inverse is fastest up to 6×6 (measured)
        inv, info = torch.linalg.inv_ex(A)
    else:
        L, info = torch.linalg.cholesky_ex(A)
        inv = torch.cholesky_inverse(L)
    return inv, info != 0


def block_tridiagonal_solve(D: Tensor, U: Tensor, rhs: Tensor, require_pd: bool = False) -> tuple[Tensor, Tensor]:
    """Solve the symmetric block-tridiagonal system with diagonal D_k and super-diagonal U_k.

    Args:
        D: (B, P, s, s) symmetric positive definite diagonal blocks.
        U: (B, P, s, s) super-diagonal blocks (U[:, -1] unused).
        rhs: (B, P, s, r).
        require_pd: flag samples whose matrix is not positive definite (block Cholesky).

    Returns:
        x (B, P, s, r) and ``failed`` (B,) bool where a pivot block was not invertible (or not
        positive definite).
    """
    B, P, s, _ = D.shape
    failed = torch.zeros(B, dtype=torch.bool, device=D.device)
    eye = torch.eye(s, dtype=D.dtype, device=D.device)
    UR = torch.cat((U, rhs), dim=-1)  # [U_k | b_k], updated in place below
    YZ = [None] * P  # YZ_k = Â_k⁻¹ [U_k | b̂_k]
    for k in range(P):
        A = D[:, k]
        W = UR[:, k]
        if k > 0:
            M = U[:, k - 1].mT @ YZ[k - 1]  # [U_{k−1}ᵀ Y_{k−1} | U_{k−1}ᵀ z_{k−1}]
            A = A - M[..., :s]
            W = W.clone()
            W[..., s:] -= M[..., s:]
        inv, bad = _inverse(A, require_pd)
        if bad.any():  # keep the batch finite; the sample is reported and its step rejected
            failed |= bad
            inv = torch.where(bad[:, None, None], eye, inv)
        YZ[k] = inv @ (W if k < P - 1 else W[..., s:])
    x = [None] * P
    x[-1] = YZ[-1]
    for k in range(P - 2, -1, -1):
        x[k] = YZ[k][..., s:] - YZ[k][..., :s] @ x[k + 1]
    return torch.stack(x, dim=1), failed


def normal_equations(J: BandedJacobian, Fn: Tensor, Ft: Tensor):
    """Blocks of N = Jnᵀ Jn (pentadiagonal in x), its border, and the node part of the gradient.

    Column block j of Jn has non-zero rows only in node rows j−1, j, j+1; stacking them as
    K_j = [Ju_{j−1}; Jd_j; Jl_{j+1}] (3m × p) gives every block with three batched products:
    N_{j,j} = K_jᵀK_j, N_{j,j+1} = K_j[m:]ᵀK_{j+1}[:2m], N_{j,j+2} = K_j[2m:]ᵀK_{j+2}[:m].

    Returns (N0, N1, N2, Nxy, Nyy, gx, gy) with N0 (B, n, p, p) = N_{j,j}, N1 = N_{j,j+1},
    N2 = N_{j,j+2}, Nxy (B, n, p, h), Nyy (B, h, h), gx (B, n, p) = Jnᵀ F_n (x part), gy (B, h).
    """
    B, n, m, p = J.Jd.shape
    h = J.Jy.shape[-1]
    # K_j = [Ju_{j−1}; Jd_j; Jl_{j+1}] and the matching rows of [F | Jy], in one buffer.
    KR = J.Jd.new_zeros(B, n, 3 * m, p + 1 + h)
    KR[:, 1:, :m, :p] = J.Ju[:, :-1]
    KR[:, :, m : 2 * m, :p] = J.Jd
    KR[:, :-1, 2 * m :, :p] = J.Jl[:, 1:]
    R = torch.cat((Fn[..., None], J.Jy), dim=-1)  # (B, n, m, 1+h)
    KR[:, 1:, :m, p:] = R[:, :-1]
    KR[:, :, m : 2 * m, p:] = R
    KR[:, :-1, 2 * m :, p:] = R[:, 1:]
    K = KR[..., :p]
    out = K.mT @ KR  # (B, n, p, p+1+h)
    N0, gx, Nxy = out[..., :p], out[..., p], out[..., p + 1 :]
    N1 = torch.zeros_like(N0)
    N2 = torch.zeros_like(N0)
    N1[:, :-1] = K[:, :-1, m:].mT @ K[:, 1:, : 2 * m]
    N2[:, :-2] = K[:, :-2, 2 * m :].mT @ K[:, 2:, :m]
    Jy = J.Jy.flatten(1, 2)  # (B, n·m, h)
    Nyy = Jy.mT @ Jy
    gy = (Jy.mT @ Fn.flatten(1)[..., None])[..., 0]
    return N0, N1, N2, Nxy, Nyy, gx, gy


def lm_step(
    J: BandedJacobian, Fn: Tensor, Ft: Tensor, lam: Tensor, marquardt: bool = False
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The LM direction d = −(JᵀJ + λS)⁻¹ JᵀF for every sample of the batch.

    Args:
        J: structured Jacobian (see :class:`BandedJacobian`).
        Fn: node residuals (B, n, m); Ft: global residuals (B, g).
        lam: damping λ per sample (B,).
        marquardt: S = diag(JᵀJ) (scale invariant) if True, else S = I as printed in Table 1.

    Returns:
        dx (B, n, p), dy (B, h), gx (B, n, p), gy (B, h) (the gradient JᵀF), failed (B,) bool.
    """
    B, n, m, p = J.Jd.shape
    h, g = J.Jy.shape[-1], J.Jt.shape[-2]
    if B < DENSE_BELOW and n > 2:
        return _dense_lm_step(J, Fn, Ft, lam, marquardt)
    N0, N1, N2, Nxy, Nyy, gxn, gyn = normal_equations(J, Fn, Ft)
    gx = gxn + torch.einsum("bngp,bg->bnp", J.Jt, Ft)  # full gradient JᵀF
    gy = gyn + (J.Jty.mT @ Ft[..., None])[..., 0]
    if marquardt:
        Sx = torch.diagonal(N0, dim1=-2, dim2=-1) + (J.Jt * J.Jt).sum(-2)
        Sy = torch.diagonal(Nyy, dim1=-2, dim2=-1) + (J.Jty * J.Jty).sum(-2)
        floor = 1e-12 * torch.cat((Sx.flatten(1), Sy), dim=1).amax(1).clamp_min(1e-300)
        Sx = torch.maximum(Sx, floor[:, None, None])
        Sy = torch.maximum(Sy, floor[:, None])
    else:
        Sx = torch.ones(B, n, p, dtype=Fn.dtype, device=Fn.device)
        Sy = torch.ones(B, h, dtype=Fn.dtype, device=Fn.device)
    N0 = N0 + torch.diag_embed(lam[:, None, None] * Sx)
    # Pair nodes (2k, 2k+1): pentadiagonal 3×3 → tridiagonal 2p×2p.
    if n % 2:
        pad = lambda t, fill=0.0: torch.cat((t, torch.full_like(t[:, :1], fill)), dim=1)  # noqa: E731
        N0 = torch.cat((N0, torch.eye(p, dtype=N0.dtype, device=N0.device).expand(B, 1, p, p)), dim=1)
        N1, N2 = pad(N1), pad(N2)
        Nxy_p, Jt_p, gx_p = pad(Nxy), pad(J.Jt), pad(gxn)
    else:
        Nxy_p, Jt_p, gx_p = Nxy, J.Jt, gxn
    ne = N0.shape[1]
    P = ne // 2
    N0 = N0.reshape(B, P, 2, p, p)
    N1 = N1.reshape(B, P, 2, p, p)
    N2 = N2.reshape(B, P, 2, p, p)
    Dk = N0.new_empty(B, P, 2 * p, 2 * p)
    Dk[..., :p, :p] = N0[:, :, 0]
    Dk[..., :p, p:] = N1[:, :, 0]
    Dk[..., p:, :p] = N1[:, :, 0].mT
    Dk[..., p:, p:] = N0[:, :, 1]
    Uk = N0.new_zeros(B, P, 2 * p, 2 * p)
    Uk[..., :p, :p] = N2[:, :, 0]
    Uk[..., p:, :p] = N1[:, :, 1]
    Uk[..., p:, p:] = N2[:, :, 1]
    # Right-hand sides: the gradient and the border columns E = [Nxy, Jtᵀ].
    E = torch.cat((Nxy_p, Jt_p.mT), dim=-1)  # (B, ne, p, h+g)
    rhs = torch.cat((-gx_p[..., None], E), dim=-1).reshape(B, P, 2 * p, 1 + h + g)
    X, failed = block_tridiagonal_solve(Dk, Uk, rhs)
    X = X.reshape(B, ne, p, 1 + h + g)[:, :n]
    X0, XE = X[..., 0], X[..., 1:]
    if h + g == 0:
        return X0, gy, gx, gy, failed
    Er = E[:, :n]
    Z = torch.zeros(B, h + g, h + g, dtype=Fn.dtype, device=Fn.device)
    Z[:, :h, :h] = Nyy + torch.diag_embed(lam[:, None] * Sy)
    Z[:, h:, :h] = J.Jty
    Z[:, :h, h:] = J.Jty.mT
    Z[:, h:, h:] = -torch.eye(g, dtype=Fn.dtype, device=Fn.device)
    M = Z - torch.einsum("bnpi,bnpj->bij", Er, XE)
    bw = torch.cat((-gyn, -Ft), dim=-1) - torch.einsum("bnpi,bnp->bi", Er, X0)
    w, info = solve_ex(M, bw[..., None])
    w = w[..., 0]
    bad = (info != 0) | ~torch.isfinite(w).all(-1)
    w = torch.where(bad[:, None], torch.zeros_like(w), w)
    dx = X0 - (XE @ w[:, None, :, None])[..., 0]
    return dx, w[:, :h], gx, gy, failed | bad


# From this many samples the complex-shift step beats the normal equations; below, its n
# sequential steps (instead of n/2) cost more than the normal equations save (measured, 1 thread:
# 0.85–0.94× at B = 8, 0.96–1.13× at 16, 1.03–1.15× at 32, 1.44–1.50× at 256; n = 20, 40, 80).
SYMMETRIC_FROM = 32


def symmetric_lm_step(
    J: BandedJacobian, Fn: Tensor, Ft: Tensor, lam: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """:func:`lm_step` (S = I) for a symmetric J, without the normal equations.

    For symmetric J, (JᵀJ + λI)⁻¹JᵀF = (J² + λI)⁻¹JF = Re[(J + i√λ·I)⁻¹F], because
    J/(J² + s²) = ½[(J + is)⁻¹ + (J − is)⁻¹] and the two terms are complex conjugates. So the LM
    direction is one complex solve with J itself: block tridiagonal with p×p blocks (n sequential
    steps of block Thomas elimination) and a border of h unknowns, instead of forming JᵀJ
    (pentadiagonal, 2p×2p blocks after pairing) and a border of h + g. J + isI is invertible for
    every s > 0 and so is every pivot block (its imaginary part sI is positive definite, a property
    its Schur complements keep), so no pivoting is needed. The kkt Jacobian without contacts is
    symmetric: the Hessian of the Lagrangian bordered by the tip constraint (Jy = Jtᵀ, Jl_{j+1} =
    Ju_jᵀ, Jd_j symmetric, Jty = 0).

    Args and returns as :func:`lm_step`. Samples whose solve is not finite are solved again by
    :func:`lm_step` (normal equations), and so are batches smaller than ``SYMMETRIC_FROM``.
    """
    B, n, p, _ = J.Jd.shape
    h = J.Jy.shape[-1]
    if B < SYMMETRIC_FROM or n < 2:
        return lm_step(J, Fn, Ft, lam, False)
    cdt = torch.complex128 if Fn.dtype == torch.float64 else torch.complex64
    s = torch.sqrt(lam).to(cdt)
    shift = (1j * s)[:, None, None, None] * torch.eye(p, dtype=cdt, device=Fn.device)
    A = J.Jd.to(cdt) + shift  # (B, n, p, p)
    U = J.Ju.to(cdt)  # super-diagonal blocks; the sub-diagonal ones are their transposes
    R = torch.cat((J.Jy, Fn[..., None]), dim=-1).to(cdt)  # right-hand sides [Jy | F] (B, n, p, h+1)
    YU: list = [None] * n  # Â_k⁻¹ U_k
    YR: list = [None] * n  # Â_k⁻¹ R̂_k
    for k in range(n):
        Ak, Rk = A[:, k], R[:, k]
        if k:
            L = U[:, k - 1].mT
            Ak = Ak - L @ YU[k - 1]
            Rk = Rk - L @ YR[k - 1]
        inv = torch.linalg.inv_ex(Ak)[0]
        if k < n - 1:
            YU[k] = inv @ U[:, k]
        YR[k] = inv @ Rk
    X = [None] * n
    X[-1] = YR[-1]
    for k in range(n - 2, -1, -1):
        X[k] = YR[k] - YU[k] @ X[k + 1]
    X = torch.stack(X, dim=1)  # A_band⁻¹ [Jy | F] (B, n, p, h+1)
    XJ, XF = X[..., :h], X[..., h]
    if h:
        # border: (Jty + isI − Jt A⁻¹Jy) w = F_t − Jt A⁻¹F
        Jt = J.Jt.to(cdt)
        M = (
            J.Jty.to(cdt)
            + (1j * s)[:, None, None] * torch.eye(h, dtype=cdt, device=Fn.device)
            - torch.einsum("bngp,bnph->bgh", Jt, XJ)
        )
        rhs = Ft.to(cdt) - torch.einsum("bngp,bnp->bg", Jt, XF)
        w = torch.linalg.solve_ex(M, rhs[..., None])[0][..., 0]
        z = XF - (XJ @ w[:, None, :, None])[..., 0]
    else:
        w, z = XF.new_zeros(B, 0), XF
    dx, dy = -z.real.contiguous(), -w.real.contiguous()
    gx, gy = apply_transpose(J, Fn, Ft)
    failed = ~(torch.isfinite(dx).flatten(1).all(1) & torch.isfinite(dy).all(1))
    if bool(failed.any()):
        bad = failed.nonzero().squeeze(1)
        fx, fy, _, _, ff = lm_step(J.index(bad), Fn[bad], Ft[bad], lam[bad], False)
        dx[bad], dy[bad] = fx, fy
        failed = torch.zeros_like(failed)
        failed[bad] = ff
    return dx, dy, gx, gy, failed


def newton_step(J: BandedJacobian, Fn: Tensor, lam: Tensor) -> tuple[Tensor, Tensor]:
    """d = −(H + λI)⁻¹ g for a symmetric block-tridiagonal Hessian H = J (no border).

    Used by the energy-minimising forward model: ``failed`` (B,) marks samples where H + λI is not
    positive definite, so that the caller raises λ (the step would not be a descent direction of
    a convex model).

    Args:
        J: Jacobian of the gradient g = Fn (B, n, p), i.e. the Hessian; Jy, Jt must be empty.
        Fn: gradient (B, n, p).
        lam: (B,) damping.
    """
    B, n, p, _ = J.Jd.shape
    if B < DENSE_BELOW and n > 2:
        H = to_dense(J)
        H = H + torch.diag_embed(lam[:, None].expand(B, n * p))
        L, info = torch.linalg.cholesky_ex(H)
        failed = info != 0
        L = torch.where(failed[:, None, None], torch.eye(n * p, dtype=H.dtype, device=H.device), L)
        x = torch.cholesky_solve(-Fn.reshape(B, n * p, 1), L)[..., 0]
        x = torch.where(failed[:, None], torch.zeros_like(x), x)
        return x.reshape(B, n, p), failed
    Dg = J.Jd + torch.diag_embed(lam[:, None, None].expand(B, n, p))
    Up = J.Ju
    if n % 2:
        Dg = torch.cat((Dg, torch.eye(p, dtype=Dg.dtype, device=Dg.device).expand(B, 1, p, p)), dim=1)
        Up = torch.cat((Up, torch.zeros_like(Up[:, :1])), dim=1)
        g = torch.cat((Fn, torch.zeros_like(Fn[:, :1])), dim=1)
    else:
        g = Fn
    P = Dg.shape[1] // 2
    Dg = Dg.reshape(B, P, 2, p, p)
    Up = Up.reshape(B, P, 2, p, p)
    Dk = torch.cat((torch.cat((Dg[:, :, 0], Up[:, :, 0]), -1), torch.cat((Up[:, :, 0].mT, Dg[:, :, 1]), -1)), -2)
    z = torch.zeros_like(Up[:, :, 0])
    Uk = torch.cat((torch.cat((z, z), -1), torch.cat((Up[:, :, 1], z), -1)), -2)
    x, failed = block_tridiagonal_solve(Dk, Uk, -g.reshape(B, P, 2 * p, 1), require_pd=True)
    return x.reshape(B, 2 * P, p)[:, :n], failed
