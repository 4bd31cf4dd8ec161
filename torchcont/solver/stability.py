"""Second-order test of converged equilibria: is the answer a stable one (issue #23)?

An equilibrium is stable when the Hessian of the Lagrangian, restricted to the tangent space of
the active constraints, is positive definite: the tip constraint r_n = P for inverse solves, the
contacts that carry force, nothing for a free forward solve. The unknowns are the node rotations
δ (3 per free node), so the Hessian H is the symmetric block-tridiagonal δ-block of the solver's
Jacobian (its element forces include the tip multiplier and the contact forces, so it is the
Hessian of the Lagrangian already), and the constraints form a border C (B, n, 3, m): the tip's
∂r_n/∂δ and, per active contact, ∂(n·r_c)/∂δ on its tangent plane. The cylinder's own curvature
adds −(f/R)·vvᵀ per contact (v = ∂(t·r_c)/∂δ, t the surface direction across the axis): it
enters as a border column with the entry R/f on the diagonal, so that its Schur complement is
that rank-one term. By Haynsworth's inertia formula the bordered matrix

    K = [ H   C ]      with  E = diag(0 for a constraint, R/f for a curvature column)
        [ Cᵀ  E ]

has In(K) = In(H) + In(E − CᵀH⁻¹C), and the restricted Hessian of H − Σ(f/R)vvᵀ is positive
definite exactly when K has as many negative eigenvalues as there are constraint columns. A
block LDLᵀ of H (one forward sweep, O(n) 3×3 blocks; Sylvester: In(H) is the sum of the pivots'
inertias) gives both In(H) and CᵀH⁻¹C = Σ W_kᵀ A_k⁻¹ W_k. The compiled kernels run the same sweep
per sample (:func:`torchcont.compiled.bridge.restricted_positive_definite`); :func:`lowest_mode` gives the
smallest eigenvalue and its eigenvector of the restricted Hessian densely, for the few samples
that fail (the push off a saddle).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from ..compiled import bridge
from ..model import rod
from .contact import _candidates, _weights
from .residuals import RodProblem, State

# A restricted eigenvalue below −SADDLE_TOL × the largest is a saddle (as the forward model's test).
SADDLE_TOL = 1e-9


@dataclasses.dataclass
class Border:
    """The constraints of a stability test: C (B, n, 3, m) and E (B, m) (0: a constraint row,
    > 0: a curvature column R/f, < 0: an unused slot, decoupled: it counts as one constraint)."""

    C: Tensor
    E: Tensor

    @property
    def required(self) -> Tensor:
        """(B,) long: negative eigenvalues K must have (the constraint and unused columns)."""
        return (self.E <= 0).sum(1)


def _pivot_signs(A: Tensor) -> tuple[Tensor, Tensor]:
    """(negatives (...,) long, singular (...,) bool) of symmetric 3×3 matrices A (..., 3, 3): the
    signs of the scalar LDLᵀ pivots a₁₁, a₂₂ − a₁₂²/a₁₁, det A/(a₁₁·d₂) (Sylvester), in closed form,
    as the compiled sweep counts them; a pivot below 1e-13 × the largest diagonal entry is no count."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - d * c)
    p2 = d - b * b / a
    pivots = torch.stack((a, p2, det / (a * p2)), -1)
    scale = torch.stack((a, d, f), -1).abs().amax(-1).clamp_min(1e-300)
    singular = ~(pivots.abs() > 1e-13 * scale[..., None]).all(-1)
    return (pivots < 0).sum(-1), singular


def _inverse3(A: Tensor) -> Tensor:
    """Inverses of symmetric 3×3 matrices A (..., 3, 3) by cofactors (LAPACK per 3×3 block is
    several times slower); non-finite where A is singular."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    adj = torch.stack((c00, c01, c02, c01, c11, c12, c02, c12, c22), -1).unflatten(-1, (3, 3))
    return adj / det[..., None, None]


def inertia_test(Jd: Tensor, Ju: Tensor, border: Border) -> Tensor:
    """(B,) bool: H (diagonal blocks Jd, super-diagonal Ju, (B, n, 3, 3)) restricted to the
    tangent space of the border is positive definite (module docstring). Torch, batched."""
    B, n = Jd.shape[:2]
    C, E = border.C, border.E
    m = C.shape[-1]
    S = torch.diag_embed(E)
    pivots = []
    A_inv = W_prev = None
    eye = torch.eye(3, dtype=Jd.dtype, device=Jd.device)
    for k in range(n):
        A = 0.5 * (Jd[:, k] + Jd[:, k].mT)
        W = C[:, k]
        if k:
            U = Ju[:, k - 1]
            G = U.mT @ A_inv  # Uᵀ A_{k−1}⁻¹
            A = A - G @ U
            A = 0.5 * (A + A.mT)
            W = W - G @ W_prev
        pivots.append(A)
        A_inv = _inverse3(A)
        A_inv = torch.where(torch.isfinite(A_inv).all(-1).all(-1)[:, None, None], A_inv, eye)  # singular: no count
        if m:
            S = S - W.mT @ (A_inv @ W)
        W_prev = W
    neg, singular = _pivot_signs(torch.stack(pivots, 1))  # (B, n)
    bad = singular.any(1)
    neg = neg.sum(1)
    if m:
        S = 0.5 * (S + S.mT)
        S = torch.where(torch.isfinite(S).all(-1).all(-1)[:, None, None], S, torch.zeros_like(S))
        neg = neg + (torch.linalg.eigvalsh(S) < 0).sum(-1)
    return ~bad & (neg == border.required)


def border(
    problem: RodProblem,
    state: State,
    tangents: Tensor | None = None,
    radius: Tensor | None = None,
    compiled: bool = True,
):
    """(Jd, Ju, Border) of a converged state: its Hessian blocks and its active constraints.

    ``compiled``: the kernels' assembly (CPU, n ≥ 2), else torch's. ``problem`` carries its
    active contacts as slots (planes; a zero normal is an unused slot),
    with their forces f in ``state.y`` after μ. ``tangents`` (B, M, 3) (the surface direction across
    the cylinder's axis at each contact; zero where the surface is flat) and ``radius`` (B, M)
    (the inflated radius, units of L) give the curvature columns. Without slots: the tip rows
    (kkt) or none.
    """
    B, n = state.q.shape[0], problem.n
    h0, M = problem.n_tip, problem.n_contacts
    dev, dt = state.q.device, state.q.dtype
    if compiled:
        _, _, Jd, Ju, Jt, Jc, _ = bridge.blocks(problem, state)
        Jd, Ju, Jt, Jc = (x.to(dt) for x in (Jd, Ju, Jt, Jc))
    else:
        frozen = None if not M else torch.ones(B, M, dtype=torch.bool, device=dev)
        J = dataclasses.replace(problem, contact_frozen=frozen).evaluate(state)[2]
        Jd, Ju = J.Jd, J.Ju
        Jt, Jc = J.Jt[:, :, :h0], J.Jt[:, :, h0:]
    cols = [Jt.mT] if h0 else []
    E = [Jd.new_zeros(B, h0)] if h0 else []
    if M:
        f = state.y[:, h0:]
        on = problem.contact_normals.abs().sum(-1) > 0
        cols.append(torch.where(on[:, None, None, :], Jc.mT, torch.zeros_like(Jc.mT)))
        E.append(torch.where(on, torch.zeros_like(f), -torch.ones_like(f)))
        tang = torch.zeros_like(problem.contact_normals) if tangents is None else tangents
        curved = on & (tang.abs().sum(-1) > 0) & (f > 0)
        if bool(curved.any()):
            tprob = dataclasses.replace(problem, contact_normals=torch.where(curved[..., None], tang, 0.0 * tang))
            tt = rod.TangentTerms(state.q, problem.element_length, problem.stiffness, tprob.element_forces(state),
                                  problem.rest_curvature, True)  # fmt: skip
            V = tprob._contact_jacobian(tt)  # (B, n, M, 3)
            cols.append(torch.where(curved[:, None, None, :], V.mT, torch.zeros_like(V.mT)))
            ratio = radius / f.clamp_min(1e-300)
            E.append(torch.where(curved, ratio, -torch.ones_like(f)))
    one = len(cols) == 1  # a free solve: the tip rows alone (no copy)
    C = cols[0] if one else torch.cat(cols, -1) if cols else Jd.new_zeros(B, n, 3, 0)
    Eb = E[0] if one else torch.cat(E, -1) if E else Jd.new_zeros(B, 0)
    return Jd, Ju, Border(C.to(dt), Eb.to(dt))


def stable(problem: RodProblem, state: State, tangents=None, radius=None, compiled: bool = True) -> Tensor:
    """(B,) bool: the states are stable equilibria of ``problem`` (module docstring; arguments as
    :func:`border`); ``compiled``: the kernels' evaluation and sweep (CPU), else torch's."""
    if state.q.shape[0] == 0:
        return torch.zeros(0, dtype=torch.bool, device=state.q.device)
    return positive_definite(*border(problem, state, tangents, radius, compiled), compiled)


def positive_definite(Jd: Tensor, Ju: Tensor, b: Border, compiled: bool = True) -> Tensor:
    """(B,) bool: the restricted Hessian of :func:`border`'s blocks is positive definite, by the
    compiled sweep (CPU) or torch's :func:`inertia_test`."""
    if compiled:
        return bridge.restricted_positive_definite(Jd, Ju, b.C, b.E)
    return inertia_test(Jd, Ju, b)


def lowest_mode(Jd: Tensor, Ju: Tensor, b: Border) -> tuple[Tensor, Tensor]:
    """Smallest eigenvalue (B,) of the restricted Hessian, relative to its largest, and its
    eigenvector (B, n, 3) in δ: dense, for the samples that fail the test (batched over the samples
    with the same number of active constraints)."""
    B, n = Jd.shape[:2]
    N = 3 * n
    if B == 0:
        return Jd.new_zeros(0), Jd.new_zeros(0, n, 3)
    H = Jd.new_zeros(B, n, 3, n, 3)
    for k in range(n):
        H[:, k, :, k, :] = Jd[:, k]
        if k + 1 < n:
            H[:, k, :, k + 1, :] = Ju[:, k]
            H[:, k + 1, :, k, :] = Ju[:, k].mT
    H = H.reshape(B, N, N)
    H = 0.5 * (H + H.mT)
    C = b.C.reshape(B, N, -1)
    curv = b.E > 0
    if bool(curv.any()):  # the curvature columns: H − Σ vvᵀ/E
        Vc = torch.where(curv[:, None, :], C, torch.zeros_like(C))
        H = H - Vc @ torch.diag_embed(torch.where(curv, 1.0 / b.E, torch.zeros_like(b.E))) @ Vc.mT
    active = (b.E == 0) & (C.abs().sum(1) > 0)  # (B, m): the constraint columns
    count = active.sum(1)
    order = torch.argsort((~active).to(torch.int8), dim=1, stable=True)
    lo = Jd.new_empty(B)
    vec = Jd.new_zeros(B, N)
    for k in count.unique().tolist():
        rows = (count == k).nonzero().squeeze(1)
        Hk = H[rows]
        if k:
            A = C[rows].gather(2, order[rows, None, :k].expand(-1, N, -1))
            U, _, _ = torch.linalg.svd(A, full_matrices=True)
            Z = U[:, :, k:]  # (constraints of a converged answer are independent: rank k)
        else:
            Z = torch.eye(N, dtype=Jd.dtype, device=Jd.device).expand(rows.numel(), N, N)
        ev, evec = torch.linalg.eigh(Z.mT @ Hk @ Z)
        lo[rows] = ev[:, 0] / ev.abs().amax(1).clamp_min(1e-300)
        vec[rows] = (Z @ evec[:, :, :1])[..., 0]
    return lo, vec.reshape(B, n, 3)


def with_contacts(
    problem: RodProblem, q: Tensor, y_tip: Tensor, multipliers: Tensor | None, cyl, force_tol: float
) -> tuple[RodProblem, State, Tensor | None, Tensor | None]:
    """The problem of a converged answer with its active contacts as slots, for :func:`stable`.

    Args:
        problem: the free problem (kkt or forward) of the B samples.
        q: (B, n+1, 4) the answer's quaternions; y_tip: (B, n_tip) its tip multiplier (kkt).
        multipliers: (B, K, 2n) its contact multipliers (units of F_ref; nodes 1..n, then segment
            points), or None without obstacles. A contact is active where λ > ``force_tol``.
        cyl: the inflated obstacles (units of L, relative to the base), or None.

    Returns:
        (problem with M slots, State(q, (μ, f)), tangents (B, M, 3), radii (B, M)); the last two
        None without active contacts.
    """
    if cyl is None or multipliers is None or not bool((multipliers > force_tol).any()):
        return problem, State(q, y_tip), None, None
    B, n = q.shape[0], problem.n
    pos = rod.positions(q, 1.0 / n, q.new_zeros(3))
    phi, normal, e_idx, t = _candidates(cyl, pos)
    K = cyl.count
    on = (multipliers > force_tol).flatten(1)  # (B, K·2n)
    M = int(on.sum(1).max())
    order = torch.argsort((~on).to(torch.int8), dim=1, stable=True)[:, :M]
    sel = on.gather(1, order)
    nr = normal.flatten(1, 2).gather(1, order[..., None].expand(-1, -1, 3))
    tc = t.flatten(1).gather(1, order)
    W = _weights(e_idx.repeat(K)[order], tc, n)
    xc = torch.einsum("bce,bek->bck", W, pos[:, 1:] - pos[:, :-1])
    ph = phi.flatten(1).gather(1, order)
    lam = multipliers.flatten(1).gather(1, order)
    zero = torch.zeros_like(lam)
    order3 = order[..., None].expand(-1, -1, 3)
    axis = cyl.direction[:, :, None, :].expand(B, K, 2 * n, 3).flatten(1, 2).gather(1, order3)
    across = torch.linalg.cross(axis, nr)
    size = across.norm(dim=-1, keepdim=True)
    tang = torch.where(sel[..., None] & (size > 0.5), across / size.clamp_min(1e-300), torch.zeros_like(across))
    radius = cyl.radius[:, :, None].expand(B, K, 2 * n).flatten(1).gather(1, order)
    slots = dataclasses.replace(
        problem,
        contact_weights=torch.where(sel[..., None], W, torch.zeros_like(W)),
        contact_normals=torch.where(sel[..., None], nr, torch.zeros_like(nr)),
        contact_offsets=torch.where(sel, (nr * xc).sum(-1) - torch.nan_to_num(ph, posinf=0.0), zero),
        contact_multipliers=torch.where(sel, lam, zero),
        contact_rho=torch.ones(B, dtype=q.dtype, device=q.device),
    )
    y = torch.cat((y_tip, torch.where(sel, lam, zero)), dim=1)
    return slots, State(q, y), tang, radius
