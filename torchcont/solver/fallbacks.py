"""The fallbacks of :func:`torchcont.solve` and :func:`torchcont.equilibrium`, one named strategy each.

Each works in place on the result of the first attempt and replaces only the samples it solves;
the iterations of every attempt count. The free-solve strategies run the backend's LM loop on
sub-problems; the obstacle strategies re-solve through the entry point (``resolve``), with the
same backend.

* :func:`ray_continuation` (free inverse solves that stall): approach the target along its ray.
* :func:`patient_restart` (free inverse solves that still stall): the first solve again, with a patient stall test.
* :func:`load_ramp` (forward solves that stall): ramp the loads up.
* :func:`leave_saddles` (forward solves with conservative loads): push converged saddles downhill.
* :func:`cold_restart` (warm contact starts that fail): solve again from the default start.
* :func:`contact_retries` (contact solves that fail, unless the descent follows): resume the loop, then μI damping.
* :func:`contact_ray_continuation` (contact solves that still fail): the ray, warm-started in contact.
* :func:`contact_descent` (inverse contact solves that still fail, ``ContactConfig.descent``): the
  energy descent in contact with the tip held, finished by the contact loop.
* :func:`stabilise_inverse` (every converged inverse answer): the stability test of
  :mod:`.stability`; an unstable answer is solved again from other starts (with obstacles also
  the inverse energy descent in contact with ``ContactConfig.descent``), or is UNSTABLE.
* :func:`stabilise_forward` (every converged forward contact answer): the same test; a saddle is
  replaced by the lowest-energy stable answer of its re-solves (pushes, load continuation, the
  finer mesh, the energy descent in contact), or is UNSTABLE.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from torch import Tensor

from ..compiled import bridge
from ..model import initial, rod
from . import banded, descent, stability
from .backends import Backend
from .config import LMConfig
from .contact import effective_force_tol
from .inputs import replace_rows, robot_tensors
from .lm import LMResult
from .residuals import RodProblem, State
from .result import Solution
from .status import Status

# resolve(rows, targets (mm) or None, init, config, fallbacks[, n_elements]): the entry point again
# for the samples ``rows`` (with their own obstacles, loads and rest curvature), ``targets``
# replacing theirs, optionally on another number of elements; never with the stability step.
Resolve = Callable[..., Solution]  # (rows, targets, init, config, fallbacks[, n_elements])


def ray_continuation(problem: RodProblem, result: LMResult, qb: Tensor, config: LMConfig, backend: Backend) -> None:
    """Re-solve the samples that stalled or ran out of iterations, in place.

    A cold start can end in a local minimum of the least-squares merit ½‖f‖² where the backbone
    folds onto itself (typical of a heavy, soft robot and a target with slack, |P| ≪ L). The
    fallback approaches the target along its own ray: the first stage puts the tip at 0.97·L in the
    target's direction (a taut, easy shape), the following ``config.continuation − 1`` stages shrink
    the distance linearly to the target's, each warm-started from the previous one (a quasi-static
    path, like paying out slack). Intermediate stages stop at a loose tolerance.
    """
    idx = _to_redo(result)
    if idx.numel() == 0:
        return
    sub = problem.index(idx)
    target = sub.target
    dist = target.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    direction = target / dist
    start = dist.clamp_min(0.97)
    K = config.continuation
    fracs = [1.0] if K == 1 else [k / (K - 1) for k in range(K)]
    stages = [dataclasses.replace(sub, target=direction * (start + (dist - start) * f)) for f in fracs]
    state = State(qb.expand(idx.numel(), problem.n + 1, 4).clone(), target.new_zeros(idx.numel(), 3))
    _run_stages(result, idx, stages, state, config, backend)


PATIENT_STALL = 16  # LM iterations without halving ‖f‖∞ before a restarted sample is STALLED


def patient_restart(problem: RodProblem, result: LMResult, start: State, config: LMConfig, backend: Backend) -> None:
    """Re-solve the samples that still stalled after :func:`ray_continuation` from their first start, in place.

    Near a symmetry of the problem (a light robot's target straight above its base: the shape turned
    about the base tangent keeps base, tip and energy) the KKT Jacobian is nearly singular and LM
    approaches the answer steadily but without halving ‖f‖∞ within ``config.stall_iterations``; a
    stall test of ``PATIENT_STALL`` iterations lets it arrive (docs/model.md, "Targets behind the base").
    """
    idx = (result.status == int(Status.STALLED)).nonzero().squeeze(1)
    if idx.numel() == 0 or config.stall_iterations >= PATIENT_STALL:
        return
    patient = dataclasses.replace(config, stall_iterations=PATIENT_STALL)
    _run_stages(result, idx, [problem.index(idx)], start.index(idx), patient, backend)


SADDLE_TOL = 1e-9  # smallest Hessian eigenvalue below −this × the largest: not a minimum
SADDLE_STEP = 0.05  # rad: largest element rotation of the push off a saddle
SADDLE_TRIES = 3
SADDLE_ITERATIONS = 300  # LM iterations of each descent from a saddle


def leave_saddles(
    problem: RodProblem, result: LMResult, config: LMConfig, backend: Backend, tries: int = SADDLE_TRIES
) -> None:
    """Second-order check of converged energy-mode solves (in place): a saddle is left downhill.

    A gradient that vanishes is not yet a stable equilibrium: a straight rod under an axial
    compressive tip force is an equilibrium with zero gradient, and the straight start of the
    load ramp lands exactly on it. Where the Hessian of the energy (the symmetric Jacobian of the
    conservative forward problem) has an eigenvalue below −``SADDLE_TOL`` × its largest, the
    shape is pushed along that eigenvector (largest element rotation ``SADDLE_STEP``) and solved
    again (up to ``SADDLE_ITERATIONS`` LM iterations), up to ``SADDLE_TRIES`` times; a push is kept
    only where it converges to a lower energy. ``tries`` = 0 (``config.continuation = 0``) turns
    the pushes off. Samples that stay on a saddle are Status.UNSTABLE (issue #23).
    """
    # the way down from a saddle can be long (a column folding over): a patient stall test
    descent = dataclasses.replace(
        config,
        max_iterations=max(config.max_iterations, SADDLE_ITERATIONS),
        stall_iterations=max(config.stall_iterations, SADDLE_ITERATIONS),
    )
    for attempt in range(tries + 1):
        conv = (result.status == int(Status.CONVERGED)).nonzero().squeeze(1)
        if attempt == 0 and result.stable is not None:  # shown stable by the loop itself
            conv = conv[~result.stable[conv]]
        if not conv.numel():
            return
        # a block Cholesky (O(n)) clears the minima; the dense eigensolver sees only the rest
        sub, state = problem.index(conv), result.state.index(conv)
        suspect = ~backend.positive_definite(sub, state)
        if not bool(suspect.any()):
            return
        conv = conv[suspect]
        sub, state = problem.index(conv), result.state.index(conv)
        H = banded.to_dense(sub.evaluate(state)[2])
        evals, evecs = torch.linalg.eigh(0.5 * (H + H.mT))
        saddle = evals[:, 0] < -SADDLE_TOL * evals.abs().amax(1)
        if not bool(saddle.any()):
            return
        si = saddle.nonzero().squeeze(1)
        if attempt == tries:  # still on a saddle after every push: an equilibrium, not a stable one
            result.status[conv[si]] = int(Status.UNSTABLE)
            return
        v = evecs[si, :, 0].reshape(-1, sub.n, 3)
        v = v * (SADDLE_STEP / v.norm(dim=-1).amax(1).clamp_min(1e-300))[:, None, None]
        s_sub = sub.index(si)
        s_state = state.index(si)
        e0 = s_sub.energy(s_state)
        pushed = s_sub.retract(s_state, v, torch.zeros_like(s_state.y), torch.ones_like(e0))
        res = backend.levenberg_marquardt(s_sub, pushed, descent)
        better = (res.status == int(Status.CONVERGED)) & (s_sub.energy(res.state) < e0)
        keep = conv[si[better]]
        result.state.q[keep] = res.state.q[better]
        result.residual[keep] = res.residual[better]
        result.iterations[conv[si]] += res.iterations
        if not bool(better.any()):
            result.status[conv[si]] = int(Status.UNSTABLE)
            return


def load_ramp(problem: RodProblem, result: LMResult, qb: Tensor, config: LMConfig, backend: Backend) -> None:
    """Fallback of :func:`equilibrium`: re-solve stalled samples with the loads ramped up.

    Tip force, tip moment and rest curvature are scaled by k/K, k = 1..K (``config.continuation``),
    each stage warm-started from the previous one; gravity stays on throughout.
    """
    idx = _to_redo(result)
    if idx.numel() == 0:
        return
    sub = problem.index(idx)
    state = State(qb.expand(idx.numel(), problem.n + 1, 4).clone(), result.state.y[idx])
    K = config.continuation

    def stage(k: int) -> RodProblem:
        s = k / K
        scale = lambda t: None if t is None else t * s  # noqa: E731
        return dataclasses.replace(
            sub,
            tip_force=scale(sub.tip_force),
            tip_moment=scale(sub.tip_moment),
            rest_curvature=scale(sub.rest_curvature),
        )

    _run_stages(result, idx, [stage(k) for k in range(1, K + 1)], state, config, backend)


def _to_redo(result: LMResult) -> Tensor:
    redo = (result.status == int(Status.STALLED)) | (result.status == int(Status.MAX_ITERATIONS))
    return redo.nonzero().squeeze(1)


def _run_stages(
    result: LMResult, idx: Tensor, stages: list[RodProblem], state: State, config: LMConfig, backend: Backend
) -> None:
    """Solve ``stages`` in order (loose tolerance but the last), write back the samples that converge."""
    iters = torch.zeros_like(idx)
    ok = torch.ones_like(idx, dtype=torch.bool)
    for k, stage in enumerate(stages):
        last = k == len(stages) - 1
        test = last and result.stable is not None
        res = backend.levenberg_marquardt(stage, state, config, active=ok, tol=None if last else 1e-3, stability=test)
        iters += res.iterations
        state = res.state
        ok = res.status != int(Status.DIVERGED)  # a failed intermediate stage may still recover
    better = res.status == int(Status.CONVERGED)
    keep = idx[better]
    result.state.q[keep] = res.state.q[better]
    result.state.y[keep] = res.state.y[better]
    result.status[keep] = int(Status.CONVERGED)
    result.residual[keep] = res.residual[better]
    result.iterations[idx] += iters
    if result.stable is not None:
        result.stable[keep] = False if res.stable is None else res.stable[better]


# Intermediate stages of the contact ray continuation stop at these tolerances (scaled residual;
# penetration and gap in mm); the last stage uses the caller's.
CONTACT_STAGE_TOL = 1e-6
CONTACT_STAGE_MM = 0.1
CONTACT_STAGE_BUDGET = dict(max_outer=6, inner_max_iterations=20)


def cold_restart(sol: Solution, feasible: Tensor, config: LMConfig, resolve: Resolve) -> None:
    """A warm contact start (``init=`` a contact Solution) that fails is solved again from the default
    start (free solve, then Table 2's loop), unless ``config.contact.cold_restart`` is False."""
    redo = (feasible & ~sol.converged).nonzero().squeeze(1)
    if redo.numel() and config.contact.cold_restart:
        replace_rows(sol, redo, resolve(redo, None, None, config, True))


def contact_retries(sol: Solution, feasible: Tensor, config: LMConfig, resolve: Resolve,
                    descent_follows: bool = False) -> None:  # fmt: skip
    """The contact solves that fail are tried again (in place): first the loop goes on for another
    ``max_outer`` outer iterations from where it stopped (its shape and multipliers, ρ = warm_rho;
    ``ContactConfig.resume``), then with Table 1's μI damping instead of the Marquardt scaling
    (``ContactConfig.damping_retry``: each setting solves some that the other does not). The resume
    runs Table 2's loop first with either method (``finish_first=False``): an ``"active_set"``
    answer that failed is one its finish has just failed from or skipped (docs/model.md).
    ``descent_follows`` (:func:`contact_descent` runs after the ray continuation): neither retry
    runs; the ray continuation and the descent convert the same samples at less CPU time
    (docs/model.md, "Where a cold default solve's time goes")."""
    if descent_follows:
        return
    retries = [dict(cold_restart=False, finish_first=False)] if config.contact.resume else []
    if config.contact.marquardt and config.contact.damping_retry:
        retries.append(dict(marquardt=False))
    for change in retries:
        redo = (feasible & ~sol.converged).nonzero().squeeze(1)
        if not redo.numel():
            break
        resume = "cold_restart" in change  # a warm start from the failed attempt itself
        cfg = dataclasses.replace(config, contact=dataclasses.replace(config.contact, **change))
        again = resolve(redo, None, sol.index(redo) if resume else None, cfg, False)
        ok = again.converged
        replace_rows(sol, redo[ok], again.index(ok))
        sol.iterations[redo[~ok]] += again.iterations[~ok]


def contact_ray_continuation(
    sol: Solution, feasible: Tensor, targets: Tensor, base: Tensor, length: float, config: LMConfig, resolve: Resolve
) -> None:
    """Re-solve the obstacle samples that still fail along their target's ray (in place).

    The contact loop starts from the free solution, which for some targets passes deep through an
    obstacle with the target right behind it (the backbone has to wrap around the cylinder); there
    the loop can stall far from any solution. Like :func:`ray_continuation` of free solves, the
    fallback first puts the tip at 0.97·L along the target's direction (a taut shape, usually clear
    of the obstacles or barely touching them), then pays out slack in ``config.continuation − 1``
    stages to the target itself, each stage warm-started in contact from the previous one (a
    quasi-static path). Intermediate stages stop at loose tolerances; the last one is the caller's.
    Rows that converge replace the failed ones; the iterations of every stage count.

    Args:
        targets: (B, 3) the targets, mm; base: (3,) the robot's base, mm; length: L, mm.
    """
    redo = (feasible & ~sol.converged).nonzero().squeeze(1)
    if not redo.numel() or not config.continuation:
        return
    rel = targets[redo] - base
    dist = rel.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    start = dist.clamp_min(0.97 * length)
    K = config.continuation
    fracs = [1.0] if K == 1 else [k / (K - 1) for k in range(K)]
    prev, spent = None, torch.zeros_like(sol.iterations[redo])
    for i, f in enumerate(fracs):
        last = i == len(fracs) - 1
        mm = {} if last else dict(penetration_tol=CONTACT_STAGE_MM, gap_tol=CONTACT_STAGE_MM, **CONTACT_STAGE_BUDGET)
        cfg = dataclasses.replace(
            config,
            continuation=0,
            tol=config.tol if last else max(CONTACT_STAGE_TOL, config.tolerance(targets.dtype)),
            contact=dataclasses.replace(config.contact, cold_restart=i == 0, **mm),
        )
        prev = resolve(redo, base + rel / dist * (start + (dist - start) * f), prev, cfg, False)
        spent += prev.iterations
    ok = prev.converged
    earlier = spent - prev.iterations  # the stages before the last
    replace_rows(sol, redo[ok], prev.index(ok))
    sol.iterations[redo[ok]] += earlier[ok]
    sol.iterations[redo[~ok]] += spent[~ok]


# ------------------------------------------------------------------------------------------------
# Stability (issue #23): CONVERGED is a stable equilibrium
# ------------------------------------------------------------------------------------------------

PUSH_STEPS = (0.05, 0.3)  # rad: largest element rotation of the pushes off a saddle
RAMP_STAGES = 2  # × config.continuation: stages of the forward contact load continuation
FINE_MESH_OUTER = 3  # × max_outer for the contact loop started from the finer mesh's answer


def energy(robot, sol: Solution, rest_curvature: Tensor | None = None) -> Tensor:
    """(B,) elastic energy plus the weight's potential of the shapes of ``sol``, N·mm (no tip load)."""
    q = sol.quaternions
    n = q.shape[1] - 1
    _, _, g, D = robot_tensors(robot, q.dtype, q.device)
    W = rod.element_forces(n, robot.weight_per_length, robot.length, g, q.new_zeros(1, 3))
    lr = robot.length / n
    return rod.elastic_energy(q, lr, D, rest_curvature) + rod.potential(q, lr, W)


def stability_of(problem: RodProblem, sol: Solution, F_ref: Tensor, cyl, config: LMConfig, idx: Tensor,
                 backend: Backend, blocks: bool = True):  # fmt: skip
    """(B',) stability of rows ``idx`` of ``sol`` (``problem``: the free problem of all rows; ``cyl``
    the inflated obstacles or None), and the (Jd, Ju, Border) of the test (None without
    ``blocks``). The kernels test every row in one call wherever they cover the problem (the CPU):
    also the torch loop's answers, which it would otherwise test at several times the cost in its
    own dtype (float32: verdicts within rounding of singular differed between the backends). In
    torch, rows without a contact that carries force skip the contact geometry."""
    ftol = effective_force_tol(config.contact, sol.positions.dtype)
    q = sol.quaternions
    if backend.name == "compiled" or bridge.covers(q.device, q.dtype, problem.formulation, problem.n, None):
        return _stability_rows(problem, sol, F_ref, cyl, ftol, idx, True, blocks)
    touching = None
    if cyl is not None:
        touching = (sol.contact_multipliers[idx] / F_ref[idx, None, None] > ftol).flatten(1).any(1)
    if touching is None or bool(touching.all()) or not bool(touching.any()):
        return _stability_rows(problem, sol, F_ref, cyl if touching is not None and touching.any() else None,
                               ftol, idx, False, blocks)  # fmt: skip
    parts = (touching.nonzero().squeeze(1), (~touching).nonzero().squeeze(1))
    groups = zip(parts, (cyl, None), strict=True)
    done = [_stability_rows(problem, sol, F_ref, c, ftol, idx[p], False, blocks) for p, c in groups]
    ok = done[0][0].new_empty(idx.numel())
    for p, (ok_p, _) in zip(parts, done, strict=True):
        ok[p] = ok_p
    if not blocks:
        return ok, None
    m = max(b.C.shape[-1] for _, (_, _, b) in done)
    _, (Jd0, Ju0, b0) = done[0]
    Jd, Ju = Jd0.new_empty((idx.numel(),) + Jd0.shape[1:]), Ju0.new_empty((idx.numel(),) + Ju0.shape[1:])
    C = b0.C.new_zeros((idx.numel(),) + b0.C.shape[1:-1] + (m,))
    E = b0.E.new_full((idx.numel(), m), -1.0)  # padding: unused slots
    for p, (_, (Jd_p, Ju_p, b_p)) in zip(parts, done, strict=True):
        Jd[p], Ju[p] = Jd_p, Ju_p
        C[p, ..., : b_p.C.shape[-1]], E[p, : b_p.E.shape[-1]] = b_p.C, b_p.E
    return ok, (Jd, Ju, stability.Border(C, E))


def _stability_rows(problem: RodProblem, sol: Solution, F_ref: Tensor, cyl, ftol: float, idx: Tensor,
                    compiled: bool, blocks: bool):  # fmt: skip
    if problem.formulation == "kkt":
        y_tip = -sol.tip_force[idx] / F_ref[idx, None]
    else:
        y_tip = sol.tip_force.new_zeros(idx.numel(), 0)
    lam = sol.contact_multipliers[idx] / F_ref[idx, None, None] if cyl is not None else None
    rows = None if cyl is None else cyl.index(idx)
    return stability.test(problem.index(idx), sol.quaternions[idx], y_tip, lam, rows, ftol, compiled, blocks)


def _failing(problem, sol, F_ref, cyl, config, backend, known: Tensor | None = None):
    """Rows of the CONVERGED samples that fail the O(n) test, and the test's (Jd, Ju, Border) of
    them; ``known`` (B,) bool: rows the LM loop already showed stable (not tested again)."""
    conv = sol.converged.nonzero().squeeze(1)
    if known is not None:
        conv = conv[~known[conv]]
    if not conv.numel():
        return conv, None
    ok, _ = stability_of(problem, sol, F_ref, cyl, config, conv, backend, blocks=False)
    bad = conv[~ok]
    return bad, stability_of(problem, sol, F_ref, cyl, config, bad, backend)[1]  # the blocks of the few


def _dense_saddles(blocks) -> tuple[Tensor, Tensor]:
    """(saddle (B',) bool, eigenvector (B', n, 3)): the dense restricted Hessian has an eigenvalue
    below −SADDLE_TOL × its largest (the O(n) count is inconclusive at a ~singular pivot)."""
    low, vec = stability.lowest_mode(*blocks)
    return low < -stability.SADDLE_TOL, vec


def _saddles(problem, sol, F_ref, cyl, config, backend) -> Tensor:
    """Rows of the CONVERGED samples that are saddles (the O(n) test, confirmed densely)."""
    bad, blocks = _failing(problem, sol, F_ref, cyl, config, backend)
    if not bad.numel():
        return bad
    return bad[_dense_saddles(blocks)[0]]


def _forward_energy(robot, sol: Solution, tip_force: Tensor, rest: Tensor | None) -> Tensor:
    """(B,) total potential of forward answers, N·mm: elastic + weight − f·(r_tip − r_base) (the
    tip force f (B, 3), N, is a dead load); the merit that chooses among their re-solves."""
    lift = ((sol.positions[:, -1] - sol.positions[:, 0]) * tip_force).sum(-1)
    return energy(robot, sol, rest) - lift


class _Lowest:
    """The stable converged re-solve of lowest energy for each of B failing rows (issue #23): the
    candidates of :func:`stabilise_forward` and :func:`stabilise_inverse` are offered in turn."""

    def __init__(self, sol: Solution, bad: Tensor, stable: Callable, energy_of: Callable) -> None:
        """``stable(rows, again, conv)``: (conv.numel(),) bool of the converged rows ``conv`` of
        ``again`` (local rows ``rows``); ``energy_of(rows, again)``: (rows.numel(),) their merit."""
        B = bad.numel()
        self.bad, self.stable, self.energy_of = bad, stable, energy_of
        self.best = sol.index(bad)
        self.best_e = torch.full((B,), float("inf"), dtype=sol.positions.dtype, device=bad.device)
        self.found = torch.zeros(B, dtype=torch.bool, device=bad.device)
        self.spent = torch.zeros_like(sol.iterations[bad])

    def offer(self, rows: Tensor, again: Solution, used: Tensor | None = None) -> None:
        """Keep the answers of ``again`` (local rows ``rows``) that are stable and lower; ``used``:
        the iterations they cost (default ``again.iterations``)."""
        self.spent[rows] += again.iterations if used is None else used
        conv = again.converged.nonzero().squeeze(1)
        if not conv.numel():
            return
        good = torch.zeros_like(rows, dtype=torch.bool)
        good[conv] = self.stable(rows, again, conv)
        e = self.energy_of(rows, again)
        better = good & (e < self.best_e[rows])
        if bool(better.any()):
            replace_rows(self.best, rows[better], again.index(better))
            self.best_e[rows[better]] = e[better]
            self.found[rows[better]] = True

    def left(self) -> Tensor:
        """Local rows still without a stable candidate."""
        return (~self.found).nonzero().squeeze(1)

    def commit(self, sol: Solution) -> None:
        """Write the candidates found into ``sol`` (in place); every row's iterations count all re-solves."""
        total = sol.iterations[self.bad] + self.spent
        fi = self.found.nonzero().squeeze(1)
        if fi.numel():
            replace_rows(sol, self.bad[fi], self.best.index(fi))
        sol.iterations[self.bad] = total


def stabilise_forward(robot, sol: Solution, problem, F_ref, cyl, rest, tip_force: Tensor, config: LMConfig,
                      backend: Backend, resolve: Resolve) -> None:  # fmt: skip
    """Every CONVERGED forward contact answer must be a stable equilibrium (in place).

    The contact loop solves the equilibrium equations by least squares, so nothing in it selects
    a minimum of the total potential: an answer may be a saddle (the restricted Hessian test of
    :mod:`.stability`, the contacts that carry force as constraints). For each saddle the energy
    chooses: candidates are the answer from the default start (which a warm start, ``init=`` a
    contact Solution, did not try), the pushes along its most negative restricted eigenvector,
    both ways, by ``PUSH_STEPS`` (warm: contact multipliers kept), and a load continuation in
    contact (the tip force and the rest curvature ramped up in ``RAMP_STAGES ×
    config.continuation`` stages from the unloaded robot, each stage warm-started from the
    previous one: a quasi-static path that follows a stable branch), and the answer on a mesh
    twice as fine brought back to n (:func:`_from_finer_mesh`), and for the saddles still without a
    stable candidate the energy descent in contact (:func:`.descent.penalty_descent`, finished by
    the contact loop) from the saddle, then from the straight rod, with the shifted step, then the
    step on |H| (:data:`DESCENT_TRIES`); the stable converged candidate
    of lowest total potential (elastic + weight − f·r_tip) replaces the saddle. Where none is found
    (or ``config.continuation`` is 0) the sample is Status.UNSTABLE.

    Args:
        tip_force: (B, 3) the tip forces, N; rest: (B, n, 3) rest curvature, 1/mm, or None.
        resolve: the forward entry point again for rows ``rows``: ``resolve(rows, scale, init,
            config, fallback[, n_elements])``, the loads scaled by ``scale`` (None: as given).
    """
    bad, blocks = _failing(problem, sol, F_ref, cyl, config, backend)
    if not bad.numel():
        return
    saddle, vec = _dense_saddles(blocks)  # the O(n) count is inconclusive at a ~singular pivot
    bad, vec = bad[saddle], vec[saddle]
    if not bad.numel():
        return
    B = bad.numel()
    found = torch.zeros(B, dtype=torch.bool, device=bad.device)
    if config.continuation:
        sub = problem.index(bad)
        rest_b = None if rest is None else rest[bad]

        def stable(rows, again, conv):
            return stability_of(sub.index(rows), again, F_ref[bad[rows]], cyl.index(bad[rows]), config, conv,
                                backend, blocks=False)[0]  # fmt: skip

        def merit(rows, again):
            return _forward_energy(robot, again, tip_force[bad[rows]], None if rest_b is None else rest_b[rows])

        lowest = _Lowest(sol, bad, stable, merit)
        everyone = torch.arange(B, device=bad.device)
        lowest.offer(everyone, resolve(bad, None, None, config, False))  # the default start (free, then in contact)
        unit = vec / vec.norm(dim=-1).amax(1).clamp_min(1e-300)[:, None, None]
        st = State(sol.quaternions[bad], sol.quaternions.new_zeros(B, 0))
        ones = torch.ones(B, dtype=unit.dtype, device=unit.device)
        for step in PUSH_STEPS:
            for sign in (1.0, -1.0):
                pushed = sub.retract(st, sign * step * unit, st.y, ones).q
                lowest.offer(everyone, resolve(bad, None, dataclasses.replace(sol.index(bad), quaternions=pushed),
                                               config, False))  # fmt: skip
        K = RAMP_STAGES * config.continuation
        prev, used = None, torch.zeros_like(lowest.spent)
        for k in range(1, K + 1):  # the loads ramped up in contact, each stage from the previous answer
            prev = resolve(bad, k / K, prev, config, False)
            used += prev.iterations
        prev.iterations[:] = used
        lowest.offer(everyone, prev)
        again, used = _from_finer_mesh(bad, problem.n, config, resolve, True)
        again.iterations[:] = used
        lowest.offer(everyone, again)
        for start, shifted in DESCENT_TRIES:  # energy descent in contact, for the rows still without one
            left = lowest.left()
            if left.numel():
                again = _descent(robot, sol, bad[left], problem, F_ref, cyl, config, resolve, start, backend, shifted)
                lowest.offer(left, again)
        lowest.commit(sol)
        found = lowest.found
    sol.status[bad[~found]] = int(Status.UNSTABLE)


def _descent(robot, sol: Solution, rows: Tensor, problem, F_ref: Tensor, cyl, config: LMConfig, resolve: Resolve,
             start: str, backend: Backend, shifted: bool = False) -> Solution:  # fmt: skip
    """The forward contact answers of rows ``rows`` by :func:`descent.penalty_descent` from their
    (saddle) answer (``start`` "answer") or the straight rod ("straight"), with the ``shifted`` step
    or not, finished by the contact loop warm from the descent's shape and penalty forces."""
    q = sol.quaternions
    q0 = q[rows] if start == "answer" else initial.straight(robot, rows.numel(), problem.n, q.dtype, q.device)

    def run(sub: Tensor) -> descent.Descent:
        return backend.penalty_descent(problem.index(rows[sub]), q0[sub], cyl.index(rows[sub]), shifted=shifted)

    def init(sub: Tensor, found: descent.Descent) -> Solution:
        lam = found.forces * F_ref[rows[sub], None, None]
        return dataclasses.replace(sol.index(rows[sub]), quaternions=found.quaternions, contact_multipliers=lam)

    return _finished(sol, rows, _finite(q0), run, init, config, resolve)


def _finite(*xs: Tensor) -> Tensor:
    """(B,) bool: every entry of each x (B, ...) of the row is finite."""
    ok = torch.ones(xs[0].shape[0], dtype=torch.bool, device=xs[0].device)
    for x in xs:
        ok &= torch.isfinite(x.flatten(1)).all(1)
    return ok


def _finished(sol: Solution, rows: Tensor, ok: Tensor, run: Callable, init: Callable, config: LMConfig,
              resolve: Resolve) -> Solution:  # fmt: skip
    """The rows' answers after a descent ``run(sub)`` (local rows ``sub``) finished by the contact
    loop warm from ``init(sub, found)``. A row whose start (``ok`` False) or descent is not finite is
    neither descended nor re-solved: it keeps its own answer and status, at no iterations (audit8 F3:
    its NaN start made the re-solve raise)."""
    again = sol.index(rows)
    again.iterations = torch.zeros_like(again.iterations)
    sub = ok.nonzero().squeeze(1)
    if not sub.numel():
        return again
    found = run(sub)
    good = _finite(found.quaternions, found.forces, *(() if found.tip_multiplier is None else (found.tip_multiplier,)))
    sub = sub[good]
    if sub.numel():
        found = dataclasses.replace(found, **{f.name: getattr(found, f.name)[good] for f in dataclasses.fields(found)
                                              if getattr(found, f.name) is not None})  # fmt: skip
        warm = dataclasses.replace(config, contact=dataclasses.replace(config.contact, cold_restart=False))
        replace_rows(again, sub, resolve(rows[sub], None, init(sub, found), warm, False))
        _polish(again, rows, sub, warm, resolve)
    return again


def _polish(again: Solution, rows: Tensor, sub: Tensor, config: LMConfig, resolve: Resolve) -> None:
    """Converge the finished descent answers ``sub`` of ``again`` (rows ``rows``) to the LM tolerance, in
    place (audit9 F3). The contact finish takes a start whose residual at its exact contacts is
    below ``stall_tol`` as converged at no iteration; the descent's answer often is one (its tip
    within ``TIP_TOL``), so its tip error stayed up to ~1e-4 mm. Those rows are solved once more
    from their answer and contacts with ``stall_tol`` 0; an answer that does not converge to the
    tolerance keeps the one it had."""
    tol = config.tolerance(again.residual.dtype)
    loose = sub[again.converged[sub] & (again.residual[sub] > tol)]
    if not loose.numel():
        return
    tight = dataclasses.replace(config, contact=dataclasses.replace(config.contact, stall_tol=0.0))
    done = resolve(rows[loose], None, again.index(loose), tight, False)
    ok = done.converged & (done.residual <= tol)
    replace_rows(again, loose[ok], done.index(ok))
    again.iterations[loose[~ok]] += done.iterations[~ok]


def stabilise_inverse(robot, sol: Solution, problem, F_ref, cyl, has_obstacles: bool, rest, config: LMConfig,
                      backend: Backend, resolve: Resolve, known: Tensor | None = None,
                      catenary_tried: bool = False) -> None:  # fmt: skip
    """Every CONVERGED inverse answer must be a stable equilibrium (in place).

    The restricted Hessian test of :mod:`.stability` runs on every converged sample (the tip
    constraint and the contacts that carry force). A sample that fails is solved again from other
    starts, and the stable converged answer of lowest energy replaces it: for a robot with weight,
    from the hanging-chain start (a heavy robot's straight start often ends on a folded
    equilibrium); then pushed along the eigenvector of its most negative restricted eigenvalue,
    both ways, by ``PUSH_STEPS`` (largest element rotation), warm (tip force and contacts kept),
    for the samples still without one; with obstacles and ``config.contact.descent``, then the
    energy descent in contact with the tip held (:func:`_inverse_descent`, from the answer, then
    from the straight rod: the pushes return to the saddle, the descent goes downhill off it);
    then from the answer on a mesh twice as fine (:func:`_from_finer_mesh`). Where none is found
    (or ``config.continuation`` is 0: no re-solves) the sample is Status.UNSTABLE, never
    CONVERGED. ``known`` (B,) bool: the rows that the LM loop already showed stable on its last
    Jacobian (:attr:`LMResult.stable`).
    ``catenary_tried``: the solve started from the hanging chain already (the default start of a
    heavy robot), so the re-solve from it, which would repeat that solve and its fallbacks to the
    same answer, is skipped.
    """
    bad, blocks = _failing(problem, sol, F_ref, cyl, config, backend, known)
    if not bad.numel():
        return
    B = bad.numel()
    found = torch.zeros(B, dtype=torch.bool, device=bad.device)
    if config.continuation:
        sub = problem.index(bad)
        cyl_b = None if cyl is None else cyl.index(bad)
        rest_b = None if rest is None else rest[bad]

        def stable(rows, again, conv):
            c_rows = None if cyl_b is None else cyl_b.index(rows)
            return stability_of(sub.index(rows), again, F_ref[bad[rows]], c_rows, config, conv, backend,
                                blocks=False)[0]  # fmt: skip

        def merit(rows, again):
            return energy(robot, again, None if rest_b is None else rest_b[rows])

        lowest = _Lowest(sol, bad, stable, merit)
        everyone = torch.arange(B, device=bad.device)
        if robot.weight_per_length > 0 and rest is None and not catenary_tried:
            lowest.offer(everyone, resolve(bad, None, "catenary", config, True))
        # the O(n) count is exact but at a ~singular pivot: the dense test decides, and gives the push
        left = lowest.left()
        saddle, vec = _dense_saddles(_rows_of(blocks, left))
        keep = left[~saddle]  # not a saddle after all (a ~zero eigenvalue): stays CONVERGED
        lowest.found[keep] = True
        lowest.best_e[keep] = -float("inf")  # nothing replaces it
        unit = torch.zeros_like(sol.quaternions[bad, 1:, :3])
        unit[left] = vec / vec.norm(dim=-1).amax(1).clamp_min(1e-300)[:, None, None]
        st = State(sol.quaternions[bad], sub.target.new_zeros(B, 3))
        ones = torch.ones(B, dtype=unit.dtype, device=unit.device)
        for step in PUSH_STEPS:
            for sign in (1.0, -1.0):
                left = lowest.left()
                if not left.numel():
                    break
                pushed = sub.index(left).retract(st.index(left), sign * step * unit[left], st.y[left], ones[left]).q
                start = dataclasses.replace(sol.index(bad[left]), quaternions=pushed)  # tip force, contacts kept
                lowest.offer(left, resolve(bad[left], None, start, config, False))  # without the contact fallbacks
        if has_obstacles and config.contact.descent:  # the energy descent in contact, the tip held
            for start, shifted in DESCENT_TRIES:
                left = lowest.left()
                if left.numel():
                    lowest.offer(left, _inverse_descent(robot, sol, bad[left], problem, F_ref, cyl, config, resolve,
                                                        start, backend, shifted))  # fmt: skip
        left = lowest.left()
        if left.numel():
            again, used = _from_finer_mesh(bad[left], problem.n, config, resolve, has_obstacles)
            lowest.offer(left, again, used)
        lowest.commit(sol)
        found = lowest.found
    else:
        found = ~_dense_saddles(blocks)[0]
    sol.status[bad[~found]] = int(Status.UNSTABLE)


# The descents' (start, shifted step) in turn, for the rows still failing (inverse and forward): the
# shifted step (no eigendecomposition away from stationary points) from both starts first, then the
# step on |H| (docs/model.md, "The failing tail of cold solves": 3-5x cheaper, and each converts rows
# the other does not)
DESCENT_TRIES = (("answer", True), ("straight", True), ("answer", False), ("straight", False))


def _inverse_descent(robot, sol: Solution, rows: Tensor, problem, F_ref: Tensor, cyl, config: LMConfig,
                     resolve: Resolve, start: str, backend: Backend, shifted: bool = False) -> Solution:  # fmt: skip
    """The inverse contact answers of rows ``rows`` by :func:`descent.inverse_descent` (the tip held
    at the target) from their answer (``start`` "answer": its shape and tip force) or the straight
    rod ("straight", no tip force), with the ``shifted`` step or not, finished by the contact loop
    warm from the descent's shape, tip multiplier and penalty forces."""
    q, B = sol.quaternions, rows.numel()
    if start == "answer":
        q0, mu = q[rows], -sol.tip_force[rows] / F_ref[rows, None]
    else:
        q0, mu = initial.straight(robot, B, problem.n, q.dtype, q.device), q.new_zeros(B, 3)

    def run(sub: Tensor) -> descent.Descent:
        return backend.inverse_descent(problem.index(rows[sub]), q0[sub], cyl.index(rows[sub]), mu[sub],
                                       shifted=shifted)  # fmt: skip

    def init(sub: Tensor, found: descent.Descent) -> Solution:
        r = rows[sub]
        return dataclasses.replace(sol.index(r), quaternions=found.quaternions,
                                   tip_force=-found.tip_multiplier * F_ref[r, None],
                                   contact_multipliers=found.forces * F_ref[r, None, None])  # fmt: skip

    return _finished(sol, rows, _finite(q0, mu), run, init, config, resolve)


def descent_runs(config: LMConfig, formulation: str) -> bool:
    """Whether :func:`contact_descent` runs on the inverse contact solves that still fail."""
    return formulation == "kkt" and bool(config.continuation) and config.contact.descent


def contact_descent(robot, sol: Solution, feasible: Tensor, problem, F_ref: Tensor, cyl, rest, config: LMConfig,
                    backend: Backend, resolve: Resolve) -> None:  # fmt: skip
    """The inverse contact solves that still fail (STALLED, MAX_ITERATIONS) after every other fallback,
    by the energy descent in contact with the tip held (:func:`_inverse_descent`) from their last
    shape, then from the straight rod (in place): the penalty with a growing κ rolls a backbone that
    lies deep in a cylinder round it, which the contact loop's exact normals cannot. A stable
    converged answer replaces the failure; the iterations of every attempt count. The caller runs it
    where :func:`descent_runs` (docs/model.md, "The failing tail": its cost).

    Args:
        rest: (B, n, 3) rest curvature, 1/mm, or None.
    """
    redo = (feasible & ~sol.converged).nonzero().squeeze(1)
    if not redo.numel():
        return
    sub, cyl_r = problem.index(redo), cyl.index(redo)

    def stable(rows, again, conv):
        return stability_of(sub.index(rows), again, F_ref[redo[rows]], cyl_r.index(rows), config, conv, backend,
                            blocks=False)[0]  # fmt: skip

    def merit(rows, again):
        return energy(robot, again, None if rest is None else rest[redo[rows]])

    lowest = _Lowest(sol, redo, stable, merit)
    for start, shifted in DESCENT_TRIES:
        left = lowest.left()
        if left.numel():
            rows = redo[left]
            lowest.offer(left, _inverse_descent(robot, sol, rows, problem, F_ref, cyl, config, resolve, start, backend,
                                                shifted))  # fmt: skip
    lowest.commit(sol)


def _rows_of(blocks, rows: Tensor):
    """(Jd, Ju, Border) of the test, rows ``rows``."""
    Jd, Ju, b = blocks
    return Jd[rows], Ju[rows], stability.Border(b.C[rows], b.E[rows])


def _from_finer_mesh(
    rows: Tensor, n: int, config: LMConfig, resolve: Resolve, obstacles: bool
) -> tuple[Solution, Tensor]:
    """Solve ``rows`` on 2n elements, then on n from that answer (every other node; the fine node
    and segment multipliers gathered on the coarse candidates), in contact with ``obstacles``:
    (Solution, iterations). A wrap around a cylinder that the contact loop on n elements misses
    from the free answer is often found this way (issue #23's case 1 at n = 20), and so is the
    stable loop of a hanging robot with slack (the paper robot at (0, 0, −950) mm, n = 20)."""
    fine = resolve(rows, None, None, config, False, 2 * n)
    lam = fine.contact_multipliers  # (B, K, 4n): fine nodes 1..2n, then fine segments 0..2n−1
    nodes, segs = lam[..., : 2 * n], lam[..., 2 * n :]
    coarse = torch.cat((nodes[..., 1::2], nodes[..., 0::2] + segs[..., 0::2] + segs[..., 1::2]), -1)
    init = dataclasses.replace(
        fine, quaternions=fine.quaternions[:, ::2], positions=fine.positions[:, ::2], contact_multipliers=coarse
    )
    if obstacles:
        outer = FINE_MESH_OUTER * config.contact.max_outer
        loop = dataclasses.replace(config.contact, max_outer=outer, cold_restart=False)
        config = dataclasses.replace(config, contact=loop)
    sol = resolve(rows, None, init, config, False)
    return sol, fine.iterations + sol.iterations
