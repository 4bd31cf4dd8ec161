"""The contact solve's finishing method: a primal-dual active set on the exact geometry (issue #24).

Table 2's loop (:mod:`torchcont.solver.contact`) closes each contact by an outer multiplier
iteration with a growing penalty ρ, which costs outer iterations even from a start that is already
in contact. The finish takes a start with a contact set and forces — a previous contact Solution
passed as ``init=``, a network's proposal, or the state after Table 2's first outer iterations on a
cold start (globalisation) — and iterates:

* every contact of the active set is an equality row (f − λ)/ρ + φ = 0 with φ the signed distance
  of its candidate (a node, or the point of its segment closest to the cylinder) and λ the last
  force (a proximal term), its force f a free unknown of the LM solve next to the tip multiplier
  (solved to the LM tolerance; a stall below ``stall_tol`` counts, as in Table 2's inner solves),
  acting at the candidate's current point along the normal there: point, normal and plane are
  recomputed at every evaluation (RodProblem.on_shape), with the geometric stiffness of the
  turning normal and of the sliding point as stiffness slots (RodProblem._stiffness_slots);
* after each solve the set changes by the primal-dual active-set rule: a contact whose force pulls
  leaves it, a candidate (node or segment point) that penetrates by more than ``FINISH_JOIN`` ×
  ``penetration_tol`` joins it, a segment contact whose point reached an end of its segment hands
  its force to that node; the planes follow the contact points; a sample whose solve fails
  (``FINISH_FAILURES``) leaves the finish;
* it is done under Table 2's acceptance: the solve converged, nothing penetrates by more than
  ``penetration_tol``, no contact with force farther than ``gap_tol`` from the surface, no force
  that pulls by more than ``force_tol``. The forces reported are those of the last solve at the
  returned shape's exact contact points, which it balances exactly; a start that balances its
  forces already (a previous answer) is returned without an iteration.

A sample that the finish does not bring home within ``ContactConfig.finish_iterations`` solves
goes on with Table 2's loop (a warm start: from the start it was given; a cold start: from where
the loop's first ``finish_after`` outer iterations stopped, for the ones left), so the method keeps
the loop's convergence. :func:`solve_contact` is the entry point with the loop's signature, for either backend.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from torch import Tensor

from ..model import rod
from ..model.obstacles import Cylinders
from .config import ContactConfig, LMConfig
from .contact import ContactResult, _running_candidates, effective_force_tol, inner_configs, slot_rows
from .lm import LMResult, levenberg_marquardt
from .residuals import RodProblem, State
from .status import Status

FINISH_JOIN = 0.1  # a candidate joins the set when it penetrates by more than this × penetration_tol
# A sample whose solve fails (neither converged nor stalled below stall_tol) this often leaves the
# finish for Table 2's loop at once: such solves repeat their stall with the next set (docs/model.md).
FINISH_FAILURES = 1
# A cold start's sample that Table 2's first outer iterations leave unconverged with more contacts
# (candidate slots with λ > 0) than this skips the finish for the loop's remaining ones: the finish
# rarely converges them and they took half of its time (docs/model.md).
FINISH_MAX_CONTACTS = 6
# ... only where the loop then has at least this many outer iterations left for them (the budget the
# limit was measured with: the defaults' max_outer 10 − finish_after 4); with fewer the finish takes them
FINISH_SKIP_LEFT = 6

SolveContact = Callable[..., ContactResult]


def finish_configs(config: LMConfig, contact: ContactConfig) -> tuple[LMConfig, LMConfig]:
    """The LMConfigs of the finish's solves with contact slots and without (a free solve): those of
    Table 2's inner solves, with the warm start's μ⁽⁰⁾ (the finish starts near the answer)."""
    inner, free, _ = inner_configs(config, contact, True)
    return inner.for_warm_start(), free


def exact_slots(sub: RodProblem, cyl: Cylinders, order: Tensor, sel: Tensor, n: int) -> RodProblem:
    """``sub`` (its m slots from :func:`slot_rows`) with every slot on the exact geometry at each
    evaluation (RodProblem.contact_geometry) and engaged, followed by 2m stiffness slots (one of
    each kind −1, −2 per slot; RodProblem._stiffness_slots) and, where a finite cylinder has a
    rounded rim, m more (kind −4). cyl: the samples' obstacles; order, sel: the slots' candidates
    into K·2n and whether they are used. Columns of contact_geometry: point, direction, radius,
    half length, candidate, reference, rounding."""
    Bi, m = order.shape
    k, c = order // (2 * n), order % (2 * n)
    pick = lambda x: x.gather(1, k.reshape(Bi, m, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:]))  # noqa: E731
    geo = torch.cat((pick(cyl.point), pick(cyl.direction), pick(cyl.radius)[..., None],
                     pick(cyl.half_length)[..., None]), dim=2)  # fmt: skip
    ref = torch.arange(m, device=order.device).expand(Bi, m).to(geo.dtype)
    cand = torch.where(sel, c.to(geo.dtype), torch.full_like(ref, -3.0))
    rq = pick(cyl.rounding)[..., None]
    rows = [torch.cat((geo, cand[..., None], ref[..., None], rq), dim=2)]
    rim = torch.isfinite(pick(cyl.half_length)) & (rq[..., 0] > 0)
    kinds = (-1.0, -2.0, -4.0) if bool((rim & sel).any()) else (-1.0, -2.0)
    for kind in kinds:
        use = sel & rim if kind == -4.0 else sel
        rows.append(torch.cat((geo, torch.where(use, kind, -3.0).to(geo.dtype)[..., None], ref[..., None], rq), dim=2))
    G = torch.cat(rows, dim=1)
    extra = len(kinds) * m
    pad = lambda x, v: torch.cat((x, torch.full((Bi, extra, *x.shape[2:]), v, dtype=x.dtype, device=x.device)), 1)  # noqa: E731
    return dataclasses.replace(
        sub,
        contact_weights=pad(sub.contact_weights, 0.0),
        contact_normals=pad(sub.contact_normals, 0.0),
        contact_offsets=pad(sub.contact_offsets, 0.0),
        contact_multipliers=pad(sub.contact_multipliers, 0.0),
        contact_frozen=torch.ones(Bi, m + extra, dtype=torch.bool, device=order.device),
        contact_geometry=G,
    )


def finish(
    problem: RodProblem,
    start: LMResult,
    cyl: Cylinders,
    config: LMConfig,
    contact: ContactConfig,
    active: Tensor,
    length: float,
    forces: Tensor,
) -> ContactResult:
    """The active-set iterations for every ``active`` sample from ``start`` (batched torch).

    Args:
        problem: the free ``kkt`` problem, B samples, non-dimensional.
        start: the state to start from (its shape and tip multiplier) and the iterations so far.
        cyl: obstacles relative to the base, in units of L, inflated by the robot's radius.
        config, contact: LM and contact settings (``contact.finish_iterations``, ``finish_rho``).
        active: (B,) bool, samples to solve.
        length: robot length L, mm (converts the tolerances).
        forces: (B, K, 2n) the start's force per candidate (nodes 1..n, then segments), units of
            F_ref: the initial active set is forces > 0.

    Returns:
        A :class:`ContactResult`; ``multipliers`` holds the answer's forces per candidate.
    """
    q, y = start.state.q.clone(), start.state.y.clone()
    B, n1, _ = q.shape
    n = n1 - 1
    K = cyl.count
    h0 = problem.n_tip
    dev, dt = q.device, q.dtype
    f = forces.clamp_min(0).to(dt).clone()
    on = f > 0
    status = torch.full((B,), int(Status.MAX_ITERATIONS), dtype=torch.long, device=dev)
    iters, residual = start.iterations.clone(), start.residual.clone()
    inner_ok = torch.zeros(B, dtype=torch.bool, device=dev)  # the start is no solve of these rows
    running = active.clone()
    finished = torch.zeros_like(running)
    outer = torch.zeros(B, dtype=torch.long, device=dev)
    failed = torch.zeros(B, dtype=torch.long, device=dev)
    pen = torch.zeros(B, dtype=dt, device=dev)
    tol_pen, tol_gap, band = contact.penetration_tol / length, contact.gap_tol / length, contact.band / length
    join = FINISH_JOIN * tol_pen
    tol = config.tolerance(dt)
    final_tol = max(tol, contact.stall_tol) if dt == torch.float64 else tol
    force_tol = effective_force_tol(contact, dt)
    inner, free = finish_configs(config, contact)
    rho = torch.full((B,), contact.finish_rho, dtype=dt, device=dev)
    zero3 = torch.zeros(3, dtype=dt, device=dev)
    feq = torch.zeros_like(f)
    neq = q.new_zeros(B, K, 2 * n, 3)
    teq = torch.ones_like(f)
    cand = torch.arange(2 * n, device=dev)
    seg = cand >= n
    node_of = torch.where(seg, cand - n, cand)  # a segment's end nodes as candidates: e − 1 and e
    for it in range(contact.finish_iterations + 1):
        pos = rod.positions(q, 1.0 / n, zero3)
        phi, normal, e_idx, t = _running_candidates(cyl, pos, running, band)
        pen = torch.where(running, (-phi).clamp_min(0).flatten(1).amax(1), pen)
        carrying = on & (f > force_tol)
        gap = torch.where(carrying, phi, torch.full_like(phi, -float("inf"))).flatten(1).amax(1)
        done = running & inner_ok & (pen <= tol_pen) & (gap <= tol_gap)
        finished |= done
        running &= ~done & (failed < FINISH_FAILURES)
        if it == contact.finish_iterations or not bool(running.any()):
            break
        r3 = running[:, None, None]
        # the active set (primal-dual rule): pulling contacts leave; a segment contact at an end of
        # its segment hands its force to that node; penetrating candidates join
        on = on & ~(r3 & (f <= 0))
        lost = r3 & on & ~torch.isfinite(phi)
        node = torch.where(t >= 0.5, node_of, node_of - 1)  # (B, K, 2n) the end node's candidate
        hand = lost & seg & (node >= 0)
        node_c = node.clamp_min(0)
        hand = hand & torch.isfinite(phi.gather(2, node_c))
        if bool(hand.any()):
            gift = torch.zeros_like(f).scatter_add_(2, node_c, torch.where(hand, f, torch.zeros_like(f)))
            got = gift > 0
            f = torch.where(got, f.clamp_min(0) + gift, f)
            on = on | got
        on = on & ~lost
        on = on | (r3 & ~on & torch.isfinite(phi) & (phi < -join))
        f = torch.where(on, f, torch.where(r3, torch.zeros_like(f), f))

        counts = on.flatten(1).sum(1)
        for with_slots in (False, True):
            idx = (running & ((counts > 0) == with_slots)).nonzero().squeeze(1)
            if not idx.numel():
                continue
            sub = problem.index(idx)
            if with_slots:
                on_r = on[idx].flatten(1)
                m = int(counts[idx].max())
                sub, f0, order, sel, nr, tc = slot_rows(sub, idx, on_r, m, phi, normal, e_idx, t, f, pos, rho)
                sub = exact_slots(sub, cyl.index(idx), order, sel, n)
                y0 = torch.cat((y[idx, :h0], f0, f0.new_zeros(idx.numel(), sub.n_contacts - m)), dim=1)
            else:
                y0 = y[idx, :h0]
            cfg = inner if with_slots else free
            if it == 0:
                # A start that balances its forces at the exact contact points already (a previous
                # answer: node and tip rows within final_tol) costs no iteration; its contacts'
                # rows are the acceptance's (penetration and gap, tested at the next iteration).
                Fn0, Ft0, _ = sub.evaluate(State(q[idx], y0), jacobian=False)
                r0 = torch.cat((Fn0.flatten(1), Ft0[:, :h0]), 1).abs().amax(1)  # (h0 = 0: forward)
                res = levenberg_marquardt(sub, State(q[idx], y0), cfg, active=r0 > final_tol)
                res.status = torch.where(r0 > final_tol, res.status, int(Status.CONVERGED))
                res.residual = torch.where(r0 > final_tol, res.residual, r0)
            else:
                res = levenberg_marquardt(sub, State(q[idx], y0), cfg)
            if with_slots:  # the contacts' normals and points t at the answer's shape
                at, _ = sub.on_shape(res.state.q)
                nr = at.contact_normals[:, :m]
                ec = e_idx.repeat(K)[order]
                tc = at.contact_weights[:, :m].gather(2, ec[..., None]).squeeze(2)
            q[idx] = res.state.q
            y[idx, :h0] = res.state.y[:, :h0]
            iters[idx] += res.iterations
            residual[idx] = res.residual
            ok = (res.status == int(Status.CONVERGED)) | (res.residual <= final_tol)
            status[idx] = torch.where(ok, torch.full_like(res.status, int(Status.CONVERGED)), res.status)
            failed[idx] += (~ok).long()
            outer[idx] += 1
            f_new = torch.zeros(idx.numel(), K * 2 * n, dtype=dt, device=dev)
            fe = torch.zeros_like(f_new)
            ne = q.new_zeros(idx.numel(), K * 2 * n, 3)
            te = torch.ones_like(f_new)
            if with_slots:
                fy = torch.where(sel, res.state.y[:, h0 : h0 + m], torch.zeros_like(f0))
                f_new.scatter_(1, order, fy)
                fe.scatter_(1, order, fy.clamp_min(0.0))
                nz = torch.where(sel[..., None], nr, torch.zeros_like(nr))
                ne.scatter_(1, order[..., None].expand(-1, -1, 3), nz)
                te.scatter_(1, order, torch.where(sel, tc, torch.ones_like(tc)))
                ok = ok & ((-fy).amax(1) <= force_tol)  # a pulling contact is no answer: it leaves next
            inner_ok[idx] = ok
            f[idx] = f_new.reshape(-1, K, 2 * n)
            feq[idx], teq[idx] = fe.reshape(-1, K, 2 * n), te.reshape(-1, K, 2 * n)
            neq[idx] = ne.reshape(-1, K, 2 * n, 3)
            diverged = res.status == int(Status.DIVERGED)
            status[idx[diverged]] = int(Status.DIVERGED)
            running[idx[diverged]] = False

    status = torch.where(finished, torch.full_like(status, int(Status.CONVERGED)), status)
    status = torch.where(active & ~finished & (status == int(Status.CONVERGED)), int(Status.MAX_ITERATIONS), status)
    status = torch.where(active, status, start.status)
    # forces on nodes: a segment contact at t shares (1 − t, t) between its end nodes
    force = feq[..., None] * neq
    share_lo = torch.where(~seg, torch.zeros_like(teq), 1.0 - teq)
    node_forces = q.new_zeros(B, K, n1, 3)
    e_lo = torch.cat((torch.arange(n, device=dev), torch.arange(n, device=dev))).expand(B, K, 2 * n)
    node_forces.scatter_add_(2, e_lo[..., None].expand(-1, -1, -1, 3), share_lo[..., None] * force)
    node_forces.scatter_add_(2, (e_lo + 1)[..., None].expand(-1, -1, -1, 3), (1.0 - share_lo)[..., None] * force)
    node_contacts = (node_forces.norm(dim=-1) > 0).permute(0, 2, 1)
    result = LMResult(State(q, y), status, iters, residual)
    return ContactResult(result, node_forces.sum(1), node_contacts, pen, outer, feq)


def _take(dst: ContactResult, rows: Tensor, src: ContactResult) -> None:
    """Rows ``rows`` (B,) bool of ``src`` into ``dst``, in place (same batch)."""
    r = dst.result
    r.state.q[rows], r.state.y[rows] = src.result.state.q[rows], src.result.state.y[rows]
    for name in ("status", "iterations", "residual"):
        getattr(r, name)[rows] = getattr(src.result, name)[rows]
    for name in ("node_forces", "node_contacts", "penetration", "outer", "multipliers"):
        getattr(dst, name)[rows] = getattr(src, name)[rows]


def _copy(result: LMResult) -> LMResult:
    return LMResult(State(result.state.q.clone(), result.state.y.clone()), result.status.clone(),
                    result.iterations.clone(), result.residual.clone())  # fmt: skip


def _forward(problem, start, cyl, config, contact, active, length, multipliers, table2, finish) -> ContactResult:
    """A forward contact solve: Table 2's loop, and the finish from where it stopped for a sample it
    leaves unconverged (the loop's planes chase a sliding contact point until its outer iterations
    run out; on the exact geometry the finish converges most of them)."""
    out = table2(problem, start, cyl, config, contact, active, length, multipliers)
    todo = active & (out.result.status != int(Status.CONVERGED)) & torch.isfinite(out.result.residual)
    if bool(todo.any()):
        _finish_from(out, todo, problem, cyl, config, contact, length, finish)
    return out


def _finish_from(out: ContactResult, todo: Tensor, problem, cyl, config, contact, length, finish) -> Tensor:
    """The finish on rows ``todo`` from the loop's result ``out``, in place: the rows it converges
    (returned, (B,) bool) replace the loop's, and its iterations count for all of ``todo``."""
    fin = finish(problem, _copy(out.result), cyl, config, contact, todo, length, out.multipliers)
    fin.outer += out.outer
    ok = todo & (fin.result.status == int(Status.CONVERGED))
    out.result.iterations[todo] = fin.result.iterations[todo]
    out.outer[todo] = fin.outer[todo]
    _take(out, ok, fin)
    return ok


def solve_contact(
    problem: RodProblem,
    start: LMResult,
    cyl: Cylinders,
    config: LMConfig,
    contact: ContactConfig,
    active: Tensor,
    length: float,
    multipliers: Tensor | None = None,
    *,
    table2: SolveContact,
    finish: SolveContact,
) -> ContactResult:
    """The contact solve of ``contact.method`` with one backend's ``table2`` loop and ``finish``.

    Same arguments and result as :func:`torchcont.solver.contact.solve_contact`. ``"table2"``
    runs the loop. The forward model (no tip rows) runs the loop with either method, and the finish
    for the samples the loop leaves unconverged (:func:`_forward`). ``"active_set"``: from a
    previous contact solution (``multipliers`` given) the finish starts at once from its contact
    set, and a sample it does not converge runs Table 2's warm start from the same start (with
    ``contact.finish_first`` False the other way round: the loop, then the polish). From a
    free solution Table 2's loop runs its first ``contact.finish_after`` outer iterations
    (globalisation: the soft first solves pull the backbone most of the way out of the
    obstacles), the finish takes the samples it has not finished (with at most
    ``FINISH_MAX_CONTACTS`` contacts) and polishes those in contact, and a sample the finish does
    not converge, or does not take, goes on with the loop's remaining outer iterations from where
    the loop stopped. The iterations of all of them count.
    """
    if problem.n_tip == 0:
        return _forward(problem, start, cyl, config, contact, active, length, multipliers, table2, finish)
    if contact.method == "table2":
        return table2(problem, start, cyl, config, contact, active, length, multipliers)
    spent = start.iterations
    if multipliers is None:
        glob = dataclasses.replace(contact, max_outer=min(contact.finish_after, contact.max_outer))
        out = table2(problem, _copy(start), cyl, config, glob, active, length)
        # the finish takes what the loop has not finished, and polishes what it has in contact: its
        # answer holds each contact exactly on its plane with the forces it reports per candidate,
        # a start from which the next solve (init= this Solution) costs at most one iteration
        contacts = (out.multipliers > 0).flatten(1).sum(1)
        unfinished = active & (out.result.status != int(Status.CONVERGED))
        left = contact.max_outer - glob.max_outer  # the loop's outer iterations after the finish
        many = (contacts > FINISH_MAX_CONTACTS) & (left >= FINISH_SKIP_LEFT)
        todo = (unfinished & ~many) | (active & ~unfinished & (contacts > 0))
        ok = torch.zeros_like(todo)
        if bool(todo.any()):
            ok = _finish_from(out, todo, problem, cyl, config, contact, length, finish)
        # a failed polish keeps the loop's converged answer; the others go on with the loop (those
        # with many contacts without the finish, which rarely converges them)
        failed = unfinished & ~ok
        if left > 0 and bool(failed.any()):
            # the loop's outer iterations left, from where it stopped (its shape and multipliers,
            # a warm start): a restart from the free solution costs the first ones again
            rest = dataclasses.replace(contact, max_outer=contact.max_outer - glob.max_outer)
            again = table2(problem, _copy(out.result), cyl, config, rest, failed, length, out.multipliers)
            again.outer += out.outer
            _take(out, failed, again)
        return out
    if not contact.finish_first:
        # a start the finish has just failed from (the resume retry): Table 2's warm start, then the
        # polish of what it converges in contact (a failed polish keeps the loop's answer)
        out = table2(problem, _copy(start), cyl, config, contact, active, length, multipliers)
        touching = (out.multipliers > 0).flatten(1).any(1)
        todo = active & (out.result.status == int(Status.CONVERGED)) & touching
        if bool(todo.any()):
            _finish_from(out, todo, problem, cyl, config, contact, length, finish)
        return out
    out = finish(problem, _copy(start), cyl, config, contact, active, length, multipliers)
    failed = active & (out.result.status != int(Status.CONVERGED))
    if bool(failed.any()):  # Table 2's warm start, as without the finish
        again = table2(problem, _copy(start), cyl, config, contact, failed, length, multipliers)
        again.result.iterations += out.result.iterations - spent
        again.outer += out.outer
        _take(out, failed, again)
    return out
