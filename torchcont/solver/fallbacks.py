"""The fallbacks of :func:`torchcont.solve` and :func:`torchcont.equilibrium`, one named strategy each.

Each works in place on the result of the first attempt and replaces only the samples it solves;
the iterations of every attempt count. The free-solve strategies run the backend's LM loop on
sub-problems; the obstacle strategies re-solve through the entry point (``resolve``), with the
same backend.

* :func:`ray_continuation` (free inverse solves that stall): approach the target along its ray.
* :func:`load_ramp` (forward solves that stall): ramp the loads up.
* :func:`leave_saddles` (forward solves with conservative loads): push converged saddles downhill.
* :func:`cold_restart` (warm contact starts that fail): solve again from the default start.
* :func:`contact_retries` (contact solves that fail): resume the loop, then μI damping.
* :func:`contact_ray_continuation` (contact solves that still fail): the ray, warm-started in contact.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from torch import Tensor

from . import banded
from .backends import Backend
from .config import LMConfig
from .inputs import replace_rows
from .lm import LMResult
from .residuals import RodProblem, State
from .result import Solution
from .status import Status

# resolve(rows, targets (mm) or None, init, config, fallbacks): the entry point again for the samples
# ``rows`` (with their own obstacles, loads and rest curvature), ``targets`` replacing theirs.
Resolve = Callable[[Tensor, "Tensor | None", object, LMConfig, bool], Solution]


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


SADDLE_TOL = 1e-9  # smallest Hessian eigenvalue below −this × the largest: not a minimum
SADDLE_STEP = 0.05  # rad: largest element rotation of the push off a saddle
SADDLE_TRIES = 3
SADDLE_ITERATIONS = 300  # LM iterations of each descent from a saddle


def leave_saddles(problem: RodProblem, result: LMResult, config: LMConfig, backend: Backend) -> None:
    """Second-order check of converged energy-mode solves (in place): a saddle is left downhill.

    A gradient that vanishes is not yet a stable equilibrium: a straight rod under an axial
    compressive tip force is an equilibrium with zero gradient, and the straight start of the
    load ramp lands exactly on it. Where the Hessian of the energy (the symmetric Jacobian of the
    conservative forward problem) has an eigenvalue below −``SADDLE_TOL`` × its largest, the
    shape is pushed along that eigenvector (largest element rotation ``SADDLE_STEP``) and solved
    again (up to ``SADDLE_ITERATIONS`` LM iterations), up to ``SADDLE_TRIES`` times; a push is kept
    only where it converges to a lower energy. ``config.continuation = 0``
    turns it off (an equilibrium near ``init`` is then returned as it is, stable or not). Samples
    that stay on a saddle keep their converged status (they are equilibria).
    """
    # the way down from a saddle can be long (a column folding over): a patient stall test
    descent = dataclasses.replace(
        config,
        max_iterations=max(config.max_iterations, SADDLE_ITERATIONS),
        stall_iterations=max(config.stall_iterations, SADDLE_ITERATIONS),
    )
    for _ in range(SADDLE_TRIES):
        conv = (result.status == int(Status.CONVERGED)).nonzero().squeeze(1)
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
        res = backend.levenberg_marquardt(stage, state, config, active=ok, tol=None if last else 1e-3)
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


def contact_retries(sol: Solution, feasible: Tensor, config: LMConfig, resolve: Resolve) -> None:
    """The contact solves that fail are tried again (in place): first the loop goes on for another
    ``max_outer`` outer iterations from where it stopped (its shape and multipliers, ρ = warm_rho;
    ``ContactConfig.resume``), then with Table 1's μI damping instead of the Marquardt scaling
    (``ContactConfig.damping_retry``: each setting solves some that the other does not)."""
    retries = [dict(cold_restart=False)] if config.contact.resume else []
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
