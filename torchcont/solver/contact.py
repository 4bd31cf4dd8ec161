"""Cylinder contact: the augmented-Lagrangian interference loop of Table 2, batched (Sect. 2.4).

Table 2 solves the free problem, collects the "interference nodes" Ω (nodes inside an obstacle),
then alternates LM solves of Eq. 48 with multiplier updates until Ω is empty. torchcont keeps that
loop and its parameters (ρ = 2, λ⁽⁰⁾ = 0, K = 10 outer iterations, :class:`ContactConfig`) and
corrects it where the text is not a working method (seed notes 4–6):

* Ω holds nodes **and segments** (seed note 6): the interior point of each backbone segment
  closest to the obstacle is a candidate too, so a chord cannot cut a corner of the cylinder. A
  contact at the point r_e + t·d_e of segment e shares its force with nodes e and e+1 as
  (1 − t, t), which is where ``Solution.contact_forces`` puts it.
* Each candidate in Ω (those within ``band`` of an obstacle, or carrying force) is a force
  f ≥ 0 along the outward normal n, an unknown of the inner LM solve next to the tip multiplier,
  with the row

      (f − max(0, λ − ρc))/ρ = 0,   c = n·r_c − h          (Eq. 48's ρc − λ⁽ᵏ⁾ = 0, completed)

  where n·r = h is the obstacle's tangent plane at the contact point: f = λ − ρc where the
  contact pushes (the augmented-Lagrangian force), f = 0 where it does not — complementarity
  inside the solve, no pulling, no force across a gap. The multiplier update is λ ← max(0, λ − ρc),
  the standard one (seed note 4; Eq. 47's |ρc − λ| is not). The plane is a supporting half-space
  of the convex cylinder, so the row's Jacobian is exact and a point on its outer side is never
  inside; the plane follows the contact point from one outer iteration to the next.
* ρ grows by ``rho_growth`` for the samples whose constraint violation fell by less than 4× in an
  outer iteration (the usual safeguard; with Table 2's fixed ρ = 2 the loop needs far more than K
  iterations to reach 0.001 mm for the soft paper robot).
* The inner solves use Marquardt's scaling; one that stalls on a kink of the max is re-solved with
  the branches frozen, and one that stalls below ``stall_tol`` counts as converged.
* A previous contact solution (its multipliers) can start the loop in contact (``multipliers``).

A sample is done when its inner solve converged, nothing penetrates by more than
``penetration_tol``, every contact that carries force is within ``gap_tol`` of the surface, and no
force unknown pulls or pushes where the contact is free (``force_tol``). The forces reported are
those of the last inner solve on its planes: the returned shape balances them exactly.
Each sample leaves the loop when it is done; the others go on.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from ..model import rod
from ..model.obstacles import Cylinders, closest_on_segments, signed_distance
from .config import ContactConfig, LMConfig
from .lm import LMResult, levenberg_marquardt, merit
from .residuals import RodProblem, State
from .status import Status

FORCE_TOL_FLOAT32 = 1e-3  # F_ref: in float32 the rows pin the forces only to ρ × 2e-5
SEGMENT_END = 1e-3  # a segment's closest point within this of an end is that node's contact


@dataclasses.dataclass
class ContactResult:
    """Outcome of :func:`solve_contact` (non-dimensional, like :class:`LMResult`).

    Attributes:
        result: the final LM state, status (B,), total LM iterations (B,), residual (B,).
        node_forces: (B, n+1, 3) contact force per node, units of F_ref.
        node_contacts: (B, n+1, K) bool: node j carries force from obstacle k.
        penetration: (B,) largest penetration of any node or segment, units of L (≥ 0).
        outer: (B,) outer iterations used.
        multipliers: (B, K, 2n) final λ per candidate (nodes 1..n, then segments), units of F_ref.
    """

    result: LMResult
    node_forces: Tensor
    node_contacts: Tensor
    penetration: Tensor
    outer: Tensor
    multipliers: Tensor


def effective_force_tol(contact: ContactConfig, dtype: torch.dtype) -> float:
    """``contact.force_tol``, at least ``FORCE_TOL_FLOAT32`` below float64 (float32 rows pin the forces
    only to ρ × 2e-5; docs/model.md, History)."""
    return contact.force_tol if dtype == torch.float64 else max(contact.force_tol, FORCE_TOL_FLOAT32)


def _candidates(cyl: Cylinders, pos: Tensor, cutoff: float | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every contact candidate: nodes 1..n and the interior closest point of each segment.

    Args:
        cyl: obstacles (non-dimensional, relative to the base, inflated).
        pos: (B, n+1, 3) node positions relative to the base.
        cutoff: segments provably farther than this from a cylinder get an approximate closest
            point (φ there is > cutoff as well; see :func:`closest_on_segments`).

    Returns:
        phi (B, K, 2n) signed distance (+inf for segments whose closest point is an end node),
        normal (B, K, 2n, 3), element e (2n,) long, t (B, K, 2n): candidate c < n is node c+1
        (e = c, t = 1); c ≥ n is segment e = c − n at parameter t.
    """
    n = pos.shape[1] - 1
    phi_n, nrm_n = signed_distance(cyl, pos[:, 1:])
    t, phi_s, nrm_s = segment_points(cyl, pos, cutoff)
    interior = (t > SEGMENT_END) & (t < 1 - SEGMENT_END)
    phi_s = torch.where(interior, phi_s, torch.full_like(phi_s, float("inf")))
    phi = torch.cat((phi_n, phi_s), dim=2)
    normal = torch.cat((nrm_n, nrm_s), dim=2)
    e = torch.cat((torch.arange(n, device=pos.device), torch.arange(n, device=pos.device)))
    tt = torch.cat((torch.ones_like(t), t), dim=2)
    return phi, normal, e, tt


def segment_points(
    cyl: Cylinders, pos: Tensor, cutoff: float | None = None, closest=closest_on_segments
) -> tuple[Tensor, Tensor, Tensor]:
    """Each segment's point of least φ, its ends included: t (B, K, n) ∈ [0, 1] (see
    :func:`closest_on_segments`, ``cutoff`` as there), φ (B, K, n) and the outward normal
    (B, K, n, 3) there, for the node positions pos (B, n+1, 3) relative to the base; ``closest``:
    the backend's :func:`closest_on_segments`."""
    B, n1, _ = pos.shape
    a, b = pos[:, :-1], pos[:, 1:]
    t = closest(cyl, a, b, cutoff=cutoff)  # (B, K, n)
    x = a[:, None] + t[..., None] * (b - a)[:, None]  # (B, K, n, 3)
    # φ of each cylinder at its own segment points: the (B·K) cylinders as a batch of one each
    K = cyl.count
    own = Cylinders._derived(
        cyl.point.reshape(B * K, 1, 3),
        cyl.direction.reshape(B * K, 1, 3),
        cyl.radius.reshape(B * K, 1),
        cyl.half_length.reshape(B * K, 1),
        cyl.mask.reshape(B * K, 1),
        cyl.rounding.reshape(B * K, 1),
    )
    phi, normal = signed_distance(own, x.reshape(B * K, n1 - 1, 3))
    return t, phi.reshape(B, K, n1 - 1), normal.reshape(B, K, n1 - 1, 3)


def _running_candidates(
    cyl: Cylinders, pos: Tensor, running: Tensor, cutoff: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_candidates` of the ``running`` (B,) samples only; the other rows hold φ = +inf,
    zero normals and t = 1 (the loop masks them out)."""
    B, n1, _ = pos.shape
    if bool(running.all()):
        return _candidates(cyl, pos, cutoff)
    rows = running.nonzero().squeeze(1)
    K, n = cyl.count, n1 - 1
    phi = pos.new_full((B, K, 2 * n), float("inf"))
    normal = pos.new_zeros(B, K, 2 * n, 3)
    t = pos.new_ones(B, K, 2 * n)
    e = torch.cat((torch.arange(n, device=pos.device), torch.arange(n, device=pos.device)))
    if rows.numel():
        phi[rows], normal[rows], e, t[rows] = _candidates(cyl.index(rows), pos[rows], cutoff)
    return phi, normal, e, t


def _weights(e: Tensor, t: Tensor, n: int) -> Tensor:
    """W (…, n): 1 for elements before e, t on e, 0 after: r_c − r_0 = Σ W·d."""
    el = torch.arange(n, device=t.device)
    before = (el < e[..., None]).to(t.dtype)
    return torch.where(el == e[..., None], t[..., None], before)


def slot_rows(
    sub: RodProblem, idx: Tensor, on: Tensor, m: int, phi: Tensor, normal: Tensor, e_idx: Tensor, t: Tensor,
    lam: Tensor, pos: Tensor, rho: Tensor,
) -> tuple[RodProblem, Tensor, Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """The contact rows of the samples ``idx``: one slot per candidate of ``on``, slots first.

    sub: the problem of the samples idx; on (Bi, K·2n) bool the slotted candidates of the rows
    idx; m ≥ 1 the most slots of a row; phi, t (B, K, 2n), normal (B, K, 2n, 3) of the candidates
    (units of L); e_idx (2n,) their elements; lam (B, K, 2n) their multipliers (or forces), in
    units of F_ref; pos (B, n+1, 3) node positions; rho (B,). Returns ``sub`` with the rows on the
    tangent planes n·r = h through the surface points (unused slots zero), the force unknowns
    y (Bi, m) that start them, the slots' order (Bi, m) into K·2n, sel (Bi, m) bool the used
    slots, their normals (Bi, m, 3) and points t (Bi, m).
    """
    K, n = phi.shape[1], pos.shape[1] - 1
    order = torch.argsort((~on).to(torch.int8), dim=1, stable=True)[:, :m]  # slots first
    sel = on.gather(1, order)
    flat = lambda x: x[idx].flatten(1, 2)  # noqa: E731  (Bi, K·2n, …)
    ph = flat(phi).gather(1, order)
    nr = flat(normal).gather(1, order[..., None].expand(-1, -1, 3))
    tc = flat(t).gather(1, order)
    ec = e_idx.repeat(K)[order]
    lc = flat(lam).gather(1, order)
    W = _weights(ec, tc, n)
    xc = torch.einsum("bce,bek->bck", W, pos[idx, 1:] - pos[idx, :-1])
    offset = (nr * xc).sum(-1) - ph  # tangent plane n·r = h through the surface point
    zero = torch.zeros_like(ph)
    sub = dataclasses.replace(
        sub,
        contact_weights=torch.where(sel[..., None], W, torch.zeros_like(W)),
        contact_normals=torch.where(sel[..., None], nr, torch.zeros_like(nr)),
        contact_offsets=torch.where(sel, offset, zero),
        contact_multipliers=torch.where(sel, lc, zero),
        contact_rho=rho[idx],
    )
    return sub, torch.where(sel, lc, zero), order, sel, nr, tc


def inner_configs(config: LMConfig, contact: ContactConfig, warm: bool) -> tuple[LMConfig, LMConfig, LMConfig]:
    """The LMConfigs of the loop's inner solves: with contact slots, without (a free solve: the free
    solve's damping, and from a previous contact solution, ``warm``, the warm start's μ⁽⁰⁾), and of
    the re-solve with frozen branches after a stall."""
    inner = dataclasses.replace(
        config,
        max_iterations=min(config.max_iterations, contact.inner_max_iterations),
        marquardt=config.marquardt or contact.marquardt,
        stall_iterations=max(config.stall_iterations, contact.stall_iterations),
    )
    free = dataclasses.replace(inner, marquardt=config.marquardt)
    if warm:
        free = free.for_warm_start()
    frozen = dataclasses.replace(inner, stall_iterations=min(inner.stall_iterations, contact.frozen_stall_iterations))
    return inner, free, frozen


def solve_contact(
    problem: RodProblem,
    start: LMResult,
    cyl: Cylinders,
    config: LMConfig,
    contact: ContactConfig,
    active: Tensor,
    length: float,
    multipliers: Tensor | None = None,
) -> ContactResult:
    """The contact loop of Table 2 for every ``active`` sample, from the free solution ``start``.

    Args:
        problem: the free problem (``kkt`` or ``forward``), B samples, non-dimensional.
        start: its LM result (Table 2, line 1); updated in place and returned.
        cyl: obstacles relative to the base, in units of L, inflated by the robot's radius.
        config: LM parameters of the inner solves.
        contact: loop parameters.
        active: (B,) bool, samples to solve (the others are left as they are).
        length: robot length L, mm (converts the tolerances).
        multipliers: (B, K, 2n) λ of a previous contact solve (units of F_ref), or None. Given,
            the loop is a warm start: ``start`` is that solve's state (not a free solution), the
            contacts that carried force keep it, and ρ starts at ``contact.warm_rho``.
    """
    q, y = start.state.q.clone(), start.state.y.clone()
    B, n1, _ = q.shape
    n = n1 - 1
    K = cyl.count
    h0 = problem.n_tip
    dev, dt = q.device, q.dtype
    status, iters, residual = start.status.clone(), start.iterations.clone(), start.residual.clone()
    lam = torch.zeros(B, K, 2 * n, dtype=dt, device=dev)
    rho = torch.full((B,), contact.rho, dtype=dt, device=dev)
    if multipliers is not None:
        lam = multipliers.clamp_min(0).to(dt).clone()
        rho = torch.full((B,), contact.warm_rho, dtype=dt, device=dev)
    on = lam > 0
    viol_prev = torch.full((B,), float("inf"), dtype=dt, device=dev)
    outer = torch.zeros(B, dtype=torch.long, device=dev)
    inner_ok = status == int(Status.CONVERGED)
    running = active.clone()
    finished = torch.zeros(B, dtype=torch.bool, device=dev)
    tol_pen, tol_gap = contact.penetration_tol / length, contact.gap_tol / length
    tol = config.tolerance(dt)
    final_tol = max(tol, contact.stall_tol) if dt == torch.float64 else tol
    force_tol = effective_force_tol(contact, dt)
    zero3 = torch.zeros(3, dtype=dt, device=dev)
    inner_config, config_free, frozen_config = inner_configs(config, contact, multipliers is not None)
    band = contact.band / length
    # The forces of the last inner solve, per candidate: the force unknown f where the contact
    # pushes (0 elsewhere), the normal of its plane and its point t on the segment. The returned
    # shape is in equilibrium with exactly these.
    f_eq = torch.zeros_like(lam)
    n_eq = q.new_zeros(B, K, 2 * n, 3)
    t_eq = torch.ones_like(lam)
    solved = torch.zeros(B, dtype=torch.bool, device=dev)
    consistent = torch.ones(B, dtype=torch.bool, device=dev)
    for k in range(contact.max_outer + 1):
        pos = rod.positions(q, 1.0 / n, zero3)
        phi, normal, e_idx, t = _running_candidates(cyl, pos, running, band)
        pen = (-phi).clamp_min(0).flatten(1).amax(1)
        carrying = on & (lam > 0)
        gap = torch.where(carrying, phi, torch.full_like(phi, -float("inf"))).flatten(1).amax(1)
        done = running & inner_ok & consistent & (pen <= tol_pen) & (gap <= tol_gap)
        finished |= done
        running &= ~done
        if k == contact.max_outer or not bool(running.any()):
            break
        # Ω (Table 2, "update Ω"): every candidate near an obstacle or still carrying force gets a
        # slot; inside the solve the semismooth row decides whether it pushes.
        slots = torch.isfinite(phi) & ((phi < band) | carrying)
        on = torch.where(running[:, None, None], slots, on)
        viol = torch.where(carrying, phi.abs(), (-phi).clamp_min(0)).flatten(1).amax(1)
        grow = running & (viol > contact.rho_progress * viol_prev)
        rho = torch.where(grow, (rho * contact.rho_growth).clamp(max=contact.rho_max), rho)
        viol_prev = torch.where(running, viol, viol_prev)
        lam = torch.where(on, lam, torch.zeros_like(lam))
        if k == 0 and multipliers is None:
            lam = torch.where(on & running[:, None, None], torch.full_like(lam, contact.multiplier), lam)

        idx = running.nonzero().squeeze(1)
        on_r = on[idx].flatten(1)  # (Bi, K·2n)
        m = int(on_r.sum(1).max())
        sub = problem.index(idx)
        if m:
            sub, f0, order, sel, nr, tc = slot_rows(sub, idx, on_r, m, phi, normal, e_idx, t, lam, pos, rho)
            y0 = torch.cat((y[idx, :h0], f0), dim=1)
        else:
            y0 = y[idx, :h0]
        res = levenberg_marquardt(sub, State(q[idx], y0), inner_config if m else config_free)
        if m:
            # A stall on the kink of max(0, λ − ρc): re-solve with each contact's branch frozen
            # where it stalled (a smooth problem); the next outer iteration checks the branches.
            stuck = (res.status != int(Status.CONVERGED)) & (res.status != int(Status.DIVERGED)) & sel.any(1)
            if bool(stuck.any()):
                si = stuck.nonzero().squeeze(1)
                s2 = sub.index(si)
                d = rod.element_displacements(res.state.q[si], 1.0 / n)
                s2 = dataclasses.replace(s2, contact_frozen=s2.contact_engaged(d))
                r2 = levenberg_marquardt(s2, res.state.index(si), frozen_config)
                _, true_res = merit(sub.index(si), r2.state)  # the residual with free branches
                r2.residual = true_res
                better = true_res < res.residual[si]
                bi = si[better]
                res.state.q[bi], res.state.y[bi] = r2.state.q[better], r2.state.y[better]
                res.status[bi], res.residual[bi] = r2.status[better], r2.residual[better]
                res.iterations[si] += r2.iterations
        q[idx] = res.state.q
        y[idx, :h0] = res.state.y[:, :h0]
        iters[idx] += res.iterations
        residual[idx] = res.residual
        # The contact rows are semismooth: a contact that grazes its plane with no force sits on
        # the kink of max(0, λ − ρc), where LM can stall a little above the tolerance. Such a
        # solve counts as converged below ``contact.stall_tol``.
        ok = (res.status == int(Status.CONVERGED)) | (res.residual <= final_tol)
        status[idx] = torch.where(ok, torch.full_like(res.status, int(Status.CONVERGED)), res.status)
        inner_ok[idx] = res.residual <= final_tol
        outer[idx] += 1
        f_dense = torch.zeros(idx.numel(), K * 2 * n, dtype=dt, device=dev)
        if m:
            # λ ← max(0, λ − ρc) (seed note 4), from the geometry of the inner solution: exact zeros
            # where a gap opened (the force unknown itself is only known to ρ·tol there)
            d = rod.element_displacements(res.state.q, 1.0 / n)
            c = sub.contact_gap(d)
            f_new = torch.clamp(sub.contact_multipliers - c * sub.contact_rho[:, None], min=0.0)
            f_dense.scatter_(1, order, torch.where(sel, f_new, torch.zeros_like(f0)))
        lam[idx] = f_dense.reshape(-1, K, 2 * n)
        solved[idx] = True
        consistent[idx] = True
        f_eq[idx], n_eq[idx], t_eq[idx] = 0.0, 0.0, 1.0
        if m:
            # The equilibrium of the inner solve holds the force unknowns f, which its rows tie to
            # max(0, λ − ρc) only to ρ × the residual. A pulling f, or an f where the contact is
            # free, is not an answer (force_tol): λ ← f⁺ and ρ back to at most warm_rho, where the
            # rows pin f again, and no ρ growth on the way (also after a stalled solve: at large ρ
            # those stall with such forces; docs/model.md).
            fy = torch.where(sel, res.state.y[:, h0:], torch.zeros_like(f0))
            pushes = f_new > 0
            stray = torch.where(pushes, (-fy).clamp_min(0.0), fy.abs()).amax(1)
            cons = stray <= force_tol
            consistent[idx] = cons
            fix = ~cons
            if bool(fix.any()):
                fi = idx[fix]
                f_fix = torch.zeros(fi.numel(), K * 2 * n, dtype=dt, device=dev)
                f_fix.scatter_(1, order[fix], torch.where(sel[fix], fy[fix].clamp_min(0.0), torch.zeros_like(fy[fix])))
                lam[fi] = f_fix.reshape(-1, K, 2 * n)
                rho[fi] = rho[fi].clamp(max=contact.warm_rho)
                viol_prev[fi] = float("inf")
            fe = torch.zeros(idx.numel(), K * 2 * n, dtype=dt, device=dev)
            fe.scatter_(1, order, torch.where(pushes, fy.clamp_min(0.0), torch.zeros_like(fy)))
            ne = q.new_zeros(idx.numel(), K * 2 * n, 3)
            ne.scatter_(1, order[..., None].expand(-1, -1, 3), torch.where(sel[..., None], nr, torch.zeros_like(nr)))
            te = torch.ones(idx.numel(), K * 2 * n, dtype=dt, device=dev)
            te.scatter_(1, order, torch.where(sel, tc, torch.ones_like(tc)))
            f_eq[idx] = fe.reshape(-1, K, 2 * n)
            n_eq[idx], t_eq[idx] = ne.reshape(-1, K, 2 * n, 3), te.reshape(-1, K, 2 * n)

    status = torch.where(finished, torch.full_like(status, int(Status.CONVERGED)), status)
    unfinished = active & ~finished & (status == int(Status.CONVERGED))
    status[unfinished] = int(Status.MAX_ITERATIONS)
    # forces on nodes: a segment contact at t shares (1 − t, t) between its end nodes
    pos = rod.positions(q, 1.0 / n, zero3)
    phi, normal, e_idx, t = _candidates(cyl, pos, cutoff=band)
    # The forces of the last inner solve on its planes, which the returned shape balances exactly
    # (their normals are those of the contact points one outer iteration earlier). A sample that
    # no inner solve touched (a warm start that was done already) keeps its multipliers on the
    # current normals.
    force = torch.where(solved[:, None, None, None], f_eq[..., None] * n_eq, lam[..., None] * normal)
    t = torch.where(solved[:, None, None], t_eq, t)
    share_lo = torch.where(torch.arange(2 * n, device=dev) < n, torch.zeros_like(t), 1.0 - t)
    node_forces = q.new_zeros(B, K, n1, 3)
    e_lo = e_idx.expand(B, K, 2 * n)
    node_forces.scatter_add_(2, e_lo[..., None].expand(-1, -1, -1, 3), share_lo[..., None] * force)
    node_forces.scatter_add_(2, (e_lo + 1)[..., None].expand(-1, -1, -1, 3), (1.0 - share_lo)[..., None] * force)
    node_contacts = (node_forces.norm(dim=-1) > 0).permute(0, 2, 1)
    penetration = (-phi).clamp_min(0).flatten(1).amax(1)
    result = LMResult(State(q, y), status, iters, residual)
    return ContactResult(result, node_forces.sum(1), node_contacts, penetration, outer, lam)
