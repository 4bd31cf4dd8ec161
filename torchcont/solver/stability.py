"""Second-order test of converged equilibria: is the answer a stable one (issue #23)?

An equilibrium is stable when the Hessian of the Lagrangian L = E_t + μ·(r_n − P) − Σ f_c φ_c,
restricted to the tangent space of the active constraints, is positive definite: the tip
constraint r_n = P for inverse solves, the contacts that carry force, nothing for a free forward
solve. The unknowns are the node rotations δ (3 per free node). H is the symmetric
block-tridiagonal δ-block of the solver's Jacobian (its element forces include the tip multiplier
and the contact forces f·n as dead loads) plus the geometric stiffness of the contacts,
f·∇²(−φ_c): the normal turns with the contact point (on the mantle with curvature 1/ρ about the
axis, on a rounded rim n_r/ρ about the axis and 1/(φ + d/2) in the meridian plane, on a cap not
at all) and a segment contact's point slides along its segment. Those terms are the active-set
finish's stiffness slots, rank-one κ·z zᵀ each, on the exact geometry of the answer
(RodProblem.on_shape, compiled/assembly.exact_planes). The constraints form a border C
(B, n, 3, m): the tip's ∂r_n/∂δ and per active contact ∂φ_c/∂δ = n·∂r_c/∂δ; each stiffness slot
is a column √|κ|·z with the diagonal entry E = −sign κ, whose Schur complement is κ·z zᵀ. By
Haynsworth's inertia formula the bordered matrix

    K = [ H   C ]      with  E = diag(0 for a constraint, ±1 for a stiffness column)
        [ Cᵀ  E ]

has In(K) = In(H) + In(E − CᵀH⁻¹C), and the restricted Hessian of H + Σ κ z zᵀ is positive
definite exactly when K has as many negative eigenvalues as there are columns with E ≤ 0 (the
constraints and the stiffening columns). A block LDLᵀ of H (one forward sweep, O(n) 3×3 blocks;
Sylvester: In(H) is the sum of the pivots' inertias) gives both In(H) and CᵀH⁻¹C =
Σ W_kᵀ A_k⁻¹ W_k. The compiled kernels assemble and sweep each sample in one call
(:func:`torchcont.compiled.bridge.stability`); :func:`lowest_mode` gives the smallest eigenvalue
and its eigenvector of the restricted Hessian densely, for the few samples that fail (the push
off a saddle).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from ..compiled import bridge
from ..model import rod
from ..model.obstacles import Cylinders
from . import active_set
from .residuals import RodProblem, State

# A restricted eigenvalue below −SADDLE_TOL × the largest is a saddle (as the forward model's test).
SADDLE_TOL = 1e-9
RANK_TOL = 1e-9  # singular values of the constraint columns below this × the largest: dependent


@dataclasses.dataclass
class Border:
    """The constraints of a stability test: C (B, n, 3, m) and E (B, m) (0: a constraint row; ≠ 0:
    a stiffness column c, which adds −c cᵀ/E to H; an unused slot is a zero column with E = −1,
    decoupled: it counts as one constraint)."""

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


def test(
    problem: RodProblem,
    q: Tensor,
    y_tip: Tensor,
    forces: Tensor | None,
    cyl: Cylinders | None,
    force_tol: float,
    compiled: bool = True,
    blocks: bool = True,
) -> tuple[Tensor, tuple[Tensor, Tensor, Border] | None]:
    """The stability test of converged answers: (stable (B,) bool, (Jd, Ju, Border) or None).

    Args:
        problem: the free problem (kkt or forward) of the B answers, non-dimensional.
        q: (B, n+1, 4) the answers' quaternions; y_tip: (B, n_tip) their tip multiplier (kkt).
        forces: (B, K, 2n) their forces per contact candidate (units of F_ref; nodes 1..n, then
            segment points), or None without obstacles. A contact is active where > ``force_tol``.
        cyl: the inflated obstacles (units of L, relative to the base), or None.
        compiled: the kernels' assembly and sweep (CPU, n ≥ 2; :func:`bridge.stability`), else
            torch's (:func:`with_contacts`, :func:`border`, :func:`inertia_test`).
        blocks: also return the test's Hessian blocks and border (for :func:`lowest_mode`).
    """
    if q.shape[0] == 0:
        ok = torch.zeros(0, dtype=torch.bool, device=q.device)
        n = problem.n
        return ok, (q.new_zeros(0, n, 3, 3), q.new_zeros(0, n, 3, 3), Border(q.new_zeros(0, n, 3, 0), q.new_zeros(0, 0))
                    ) if blocks else None  # fmt: skip
    if compiled:
        ok, out = bridge.stability(problem, State(q, y_tip), cyl, forces, force_tol, blocks)
        if out is None:
            return ok, None
        Jd, Ju, C, E = (x.to(q.dtype) for x in out)
        return ok, (Jd, Ju, Border(C, E))
    slots, state = with_contacts(problem, q, y_tip, forces, cyl, force_tol)
    Jd, Ju, b = border(slots, state)
    return inertia_test(Jd, Ju, b), (Jd, Ju, b) if blocks else None


def stable(problem: RodProblem, state: State, compiled: bool = True) -> Tensor:
    """(B,) bool: the answers ``state`` of a problem without obstacles are stable equilibria
    (:func:`test`)."""
    return test(problem, state.q, state.y[:, : problem.n_tip], None, None, 0.0, compiled, False)[0]


def with_contacts(
    problem: RodProblem, q: Tensor, y_tip: Tensor, forces: Tensor | None, cyl: Cylinders | None, force_tol: float
) -> tuple[RodProblem, State]:
    """The problem of converged answers with their active contacts as slots on the exact geometry
    and their stiffness slots, as the active-set finish has them (:func:`active_set.exact_slots`;
    arguments as :func:`test`), and the State(q, (μ, f, 0)) that goes with it. Without an active
    contact: (problem, State(q, y_tip))."""
    if cyl is None or forces is None:
        return problem, State(q, y_tip)
    B, n, K = q.shape[0], problem.n, cyl.count
    on = ((forces > force_tol) & cyl.mask.expand(B, K)[..., None]).flatten(1)  # (B, K·2n)
    if not bool(on.any()):
        return problem, State(q, y_tip)
    M = int(on.sum(1).max())
    order = torch.argsort((~on).to(torch.int8), dim=1, stable=True)[:, :M]
    sel = on.gather(1, order)
    lam = torch.where(sel, forces.flatten(1).gather(1, order), 0.0)
    sub = dataclasses.replace(
        problem,
        contact_weights=q.new_zeros(B, M, n),  # (the exact geometry puts every slot on its plane)
        contact_normals=q.new_zeros(B, M, 3),
        contact_offsets=q.new_zeros(B, M),
        contact_multipliers=lam,
        contact_rho=q.new_ones(B),  # ρ = 1: a stiffness slot's slope is its κ
    )
    slots = active_set.exact_slots(sub, cyl, order, sel, n)
    y = torch.cat((y_tip, lam, lam.new_zeros(B, slots.n_contacts - M)), dim=1)
    return slots, State(q, y)


def border(problem: RodProblem, state: State) -> tuple[Tensor, Tensor, Border]:
    """(Jd, Ju, Border) of answers in torch: the Hessian blocks and the border of :func:`test`
    for ``problem`` with the slots of :func:`with_contacts`: the tip rows and the active contacts'
    rows ∂φ/∂δ (E = 0), and per stiffness slot with κ ≠ 0 the column √|κ|·z with E = −sign κ
    (its Schur complement adds κ·z zᵀ, f·∇²(−φ) of that contact, to H); other slots unused."""
    B = state.q.shape[0]
    h0, M = problem.n_tip, problem.n_contacts
    J = problem.evaluate(state)[2]
    Jt = J.Jt[:, :, :h0].mT  # (B, n, 3, h0)
    if not M:
        return J.Jd, J.Ju, Border(Jt, J.Jd.new_zeros(B, h0))
    at, geometry = problem.on_shape(state.q)
    tt = rod.TangentTerms(state.q, problem.element_length, problem.stiffness, at.element_forces(state),
                          problem.rest_curvature, True)  # fmt: skip
    Jc, slope = at._stiffness_slots(state, tt, geometry, at._contact_jacobian(tt), torch.ones_like(state.y[:, h0:]))
    cand = problem.contact_geometry[..., 8]
    real = cand >= 0
    stiff = (cand < 0) & (cand != -3) & (slope != 0)
    scale = torch.where(real, 1.0, torch.where(stiff, slope.abs().sqrt(), 0.0))
    E = torch.where(real, 0.0, torch.where(stiff, -torch.sign(slope), -1.0))
    C = torch.cat((Jt, Jc.mT * scale[:, None, None, :]), dim=-1)
    return J.Jd, J.Ju, Border(C, torch.cat((J.Jd.new_zeros(B, h0), E), dim=1))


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
    curv = b.E != 0
    if bool(curv.any()):  # the stiffness columns: H − Σ c cᵀ/E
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
        if not k:
            Z = torch.eye(N, dtype=Jd.dtype, device=Jd.device).expand(rows.numel(), N, N)
            parts = [(torch.arange(rows.numel(), device=Jd.device), Z)]
        else:
            A = C[rows].gather(2, order[rows, None, :k].expand(-1, N, -1))
            U, S, _ = torch.linalg.svd(A, full_matrices=True)
            # the null space of the constraints' own rank (a node contact and a segment contact at
            # its end are one constraint twice)
            rank = (S > RANK_TOL * S[:, :1]).sum(1)
            parts = []
            for r in rank.unique().tolist():
                sel = (rank == r).nonzero().squeeze(1)
                parts.append((sel, U[sel, :, r:]))
        for sel, Z in parts:
            ev, evec = torch.linalg.eigh(Z.mT @ Hk[sel] @ Z)
            lo[rows[sel]] = ev[:, 0] / ev.abs().amax(1).clamp_min(1e-300)
            vec[rows[sel]] = (Z @ evec[:, :, :1])[..., 0]
    return lo, vec.reshape(B, n, 3)
