"""Batched Levenberg–Marquardt (Table 1 of the paper), one independent problem per sample.

For every sample b of the batch, with cost F_b = ½‖f_b‖² of its scaled residual f_b:

1. d = −(JᵀJ + λS)⁻¹ ∇F (Table 1), solved with the block-banded factorisation of
   :mod:`torchcont.solver.banded`. The damping is λ = μ·‖f‖^δ with Table 1's μ (δ = 1 by default, the
   Fan–Yuan choice that makes LM converge quadratically near a solution without waiting for μ to
   shrink; δ = 0 is Table 1 as printed), and S = diag(JᵀJ) (Marquardt's scaling; S = I as
   printed with ``marquardt=False``).
2. Armijo backtracking: the smallest m with F(x ⊕ β^m d) ≤ F(x) + α β^m ∇Fᵀd. Table 1 prints the
   loop condition with the inequality reversed and the update as d + β^m d; torchcont uses the
   standard reading x ⊕ β^m d (⊕: the retraction q ⊗ Exp(δ), or + for ``paper``). The full step is
   tried for every sample, then the shorter lengths of the samples that need them in three batched
   rounds (β..β³, β⁴..β⁸, β⁹..β^max_backtracks).
3. σ = actual/predicted reduction with the Gauss–Newton model ∇Fᵀd + ½dᵀJᵀJd; μ ← μ·w when
   σ < 0.45, μ ← μ/w when σ > 0.75 (Table 1). A step without sufficient decrease for any m ≤
   ``max_backtracks`` is rejected and μ ← μ·w (Table 1 has no rejection branch).

The forward model with conservative loads (no tip moment) applies the same steps to the total
potential F = E_t itself, with its Hessian H in place of JᵀJ: d = −(H + λI)⁻¹∇E_t, and a
sample whose H + λI is not positive definite has its step rejected (μ·w). Minimising the energy,
rather than the norm of its gradient, keeps the solver away from unstable equilibria (for the
heavy paper robot, a straight start otherwise converges to shapes with compressed elements).

Damping, step length, acceptance, iteration count and status are tensors of shape (B,). Samples
leave the active set when they converge, stall (no 2× reduction of ‖f‖∞ in ``stall_iterations``
iterations: a local minimum of the merit function) or diverge, so they stop costing work; a sample
whose linear solve fails or whose trial point is not finite has its step rejected and never
touches the others.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from . import banded
from .config import LMConfig
from .residuals import RodProblem, State
from .status import Status


@dataclasses.dataclass
class LMResult:
    """Raw solver output, still non-dimensional. Fields keep the batch dimension."""

    state: State
    status: Tensor  # (B,) int64, Status values
    iterations: Tensor  # (B,) int64
    residual: Tensor  # (B,) ∞-norm of the scaled residual
    # (B,) bool: True where the loop itself found the CONVERGED free answer stable (the compiled
    # loop, asked with ``stability=True``); False: not shown (the caller tests it); None: not asked.
    stable: Tensor | None = None


# Below this many samples an LM iteration tries the full step and β..β³ in one evaluation (the
# time of an evaluation is then its fixed per-operation cost, not its rows).
FUSED_SEARCH_BELOW = 32

# Relative slack of the energy mode's Armijo test (see levenberg_marquardt): about 5 ulps of E_t,
# so that steps whose decrease is below the merit's rounding pass (docs/model.md, History).
ENERGY_SLACK = 1e-15

# The energy mode's stall test counts an iteration as progress when E_t fell by more than this
# × max(|E_t|, 1) since the last progress, as well as when ‖f‖∞ halved: on the way down from a
# saddle or a straight start the gradient may grow for many iterations while E_t falls (issue #23:
# the paper robot under a (0.14, 0, 0.2) N tip force was STALLED after 8 iterations at n = 40 and
# 80, 44 and 68 mm from its stable minimum, which it reaches in 12–13 iterations when let on).
ENERGY_PROGRESS = 1e-8


def merit(problem: RodProblem, state: State) -> tuple[Tensor, Tensor]:
    """(merit (B,), ‖f‖∞ (B,)): the merit is ½‖f‖², or the energy for a conservative problem."""
    if problem.conservative:
        Fn, Ft, merit = problem.residual_and_energy(state)
    else:
        Fn, Ft, _ = problem.evaluate(state, jacobian=False)
    flat = torch.cat((Fn.flatten(1), Ft), dim=1)
    if not problem.conservative:
        merit = 0.5 * (flat * flat).sum(1)
    return merit, flat.abs().amax(1)


def levenberg_marquardt(
    problem: RodProblem,
    state: State,
    config: LMConfig,
    active: Tensor | None = None,
    tol: float | None = None,
    stability: bool = False,
) -> LMResult:
    """Solve every sample of ``problem`` from ``state``.

    Args:
        problem: batch of B problems.
        state: initial state (B samples).
        config: LM parameters.
        active: (B,) bool, samples to solve (the others get Status.NOT_RUN); default all.
        tol: overrides ``config.tolerance`` (used for intermediate continuation stages); a float
            or a per-sample tensor (B,).
        stability: accepted for the compiled loop's signature, which then tests converged answers
            on its last Jacobian (:attr:`LMResult.stable`); this loop leaves ``stable`` None.
    """
    q, y = state.q.clone(), state.y.clone()
    B = q.shape[0]
    dev, dt = q.device, q.dtype
    tol = config.tolerance(dt) if tol is None else tol
    status = torch.full((B,), int(Status.NOT_RUN), dtype=torch.long, device=dev)
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    mu = torch.full((B,), config.mu, dtype=dt, device=dev)
    cost, res = merit(problem, State(q, y))
    best = res.clone()
    mark = cost.clone()  # the energy at the last progress (energy mode)
    since_best = torch.zeros(B, dtype=torch.long, device=dev)
    active = torch.ones(B, dtype=torch.bool, device=dev) if active is None else active.clone()
    status[active] = int(Status.MAX_ITERATIONS)
    bad0 = active & ~torch.isfinite(cost)
    status[bad0] = int(Status.DIVERGED)
    active &= ~bad0
    done = active & (res <= tol)
    status[done] = int(Status.CONVERGED)
    active &= ~done
    energy = problem.conservative
    symmetric = problem.symmetric_jacobian and not config.marquardt
    ladder = config.beta ** torch.arange(1, config.max_backtracks + 1, dtype=dt, device=dev)  # β^m, m ≥ 1
    full = ladder.new_ones(1)
    fused_rounds = (torch.cat((full, ladder[:3])), ladder[3:8], ladder[8:])
    plain_rounds = (full, ladder[:3], ladder[3:8], ladder[8:])

    # The samples still running are gathered once per change of the active set into working copies
    # (problem rows, state, merit, damping, stall counters); they are written back when a sample
    # leaves the set and at the end. Between changes an iteration does no gathers or scatters.
    idx = None
    for _ in range(config.max_iterations):
        if idx is None:
            idx = active.nonzero().squeeze(1)
            if idx.numel() == 0:
                idx = None
                break
            Bi = idx.numel()
            sub = problem.index(idx)
            st = State(q[idx], y[idx])
            c0, r0, mu_s, best_s, sb, it_s = cost[idx], res[idx], mu[idx], best[idx], since_best[idx], iters[idx]
            mark_s = mark[idx]
            tol_s = tol[idx] if isinstance(tol, Tensor) else tol
            rounds = fused_rounds if Bi < FUSED_SEARCH_BELOW else plain_rounds
            everyone = {}  # per round length count M: the problem rows repeated M times for all samples
        Fn, Ft, J = sub.evaluate(st, jacobian=True)
        fnorm = torch.sqrt((Fn * Fn).sum((1, 2)) + (Ft * Ft).sum(1))
        lam = mu_s * fnorm**config.damping_power if config.damping_power else mu_s
        if energy:
            # Forward model with conservative loads: minimise E_t itself, d = −(H + λI)⁻¹∇E_t.
            dx, failed = banded.newton_step(J, Fn, lam)
            dy = Fn.new_zeros(Fn.shape[0], 0)
            slope = (Fn * dx).sum((1, 2))
            Hd, _ = banded.apply(J, dx, dy)
            quad = 0.5 * (dx * Hd).sum((1, 2))  # ½dᵀHd
        else:
            if symmetric:
                dx, dy, gx, gy, failed = banded.symmetric_lm_step(J, Fn, Ft, lam)
            else:
                dx, dy, gx, gy, failed = banded.lm_step(J, Fn, Ft, lam, config.marquardt)
            slope = (gx * dx).sum((1, 2)) + (gy * dy).sum(1)  # ∇Fᵀd, < 0 for a descent direction
            Jdn, Jdt = banded.apply(J, dx, dy)
            quad = 0.5 * ((Jdn * Jdn).sum((1, 2)) + (Jdt * Jdt).sum(1))  # ½‖Jd‖²
        ok = ~failed & torch.isfinite(slope) & (slope < 0) & torch.isfinite(quad)
        dx = torch.where(ok[:, None, None], dx, torch.zeros_like(dx))
        dy = torch.where(ok[:, None], dy, torch.zeros_like(dy))
        slope = torch.where(ok, slope, torch.zeros_like(slope))

        # Armijo: the full step first, then shorter ones (β..β³, β⁴..β⁸, β⁹..) for the samples that
        # need them, one batched evaluation per round. A small batch, where an evaluation costs its
        # fixed overhead rather than its rows, tries 1 and β..β³ in one round.
        accepted = torch.zeros_like(ok)
        t = torch.zeros_like(c0)
        c_new, r_new = c0.clone(), r0.clone()
        new_q, new_y = st.q.clone(), st.y.clone()
        for lengths in rounds:
            retry = (ok & ~accepted).nonzero().squeeze(1)
            M = lengths.numel()
            if retry.numel() == 0 or M == 0:
                break
            if retry.numel() == Bi:  # every sample: the repeated problem rows are cached
                if M not in everyone:
                    rows = retry.repeat_interleave(M)
                    everyone[M] = (rows, sub if M == 1 else sub.index(rows))
                rep, sp = everyone[M]
                sr = st if M == 1 else st.index(rep)
            else:
                rep = retry.repeat_interleave(M)
                sp, sr = sub.index(rep), st.index(rep)
            tt = lengths.repeat(retry.numel())
            tr = sp.retract(sr, dx[rep], dy[rep], tt)
            ct, rt = merit(sp, tr)
            # In the energy mode the merit E_t does not go to zero: near convergence its decrease
            # (∝ ‖∇E‖²) falls below its rounding, and the test then only compares rounding errors.
            # A slack of ENERGY_SLACK·|E_t| (a few ulps) lets such steps through, as in Hager and
            # Zhang's approximate Armijo condition; least-squares merits get none.
            slack = ENERGY_SLACK * c0[rep].abs() if energy else 0.0
            good = (torch.isfinite(ct) & (ct <= c0[rep] + config.alpha * tt * slope[rep] + slack)).reshape(-1, M)
            first = good.float().argmax(1)
            hit = good.any(1)
            pick = (torch.arange(retry.numel(), device=dev) * M + first)[hit]
            ri = retry[hit]
            accepted[ri] = True
            t[ri] = tt[pick]
            c_new[ri], r_new[ri] = ct[pick], rt[pick]
            new_q[ri], new_y[ri] = tr.q[pick], tr.y[pick]

        pred = t * slope + t * t * quad  # quadratic model of the change of the merit
        sigma = torch.where(accepted & (pred < 0), (c_new - c0) / pred.clamp(max=-1e-300), torch.zeros_like(c0))
        mu_s = torch.where(sigma < config.sigma_low, mu_s * config.w, mu_s)
        # A failed factorisation (H + λI not positive definite in the energy mode) needs a much
        # larger shift than one factor w: with the σ rule above (σ = 0) μ grows by w⁴ in all,
        # as in a modified-Cholesky shift search.
        mu_s = torch.where(failed, mu_s * config.w**3, mu_s)
        mu_s = torch.where(sigma > config.sigma_high, mu_s / config.w, mu_s).clamp(min=config.mu_min)

        # Accepted steps (new_q holds the old state where a step was not accepted).
        r0 = torch.where(accepted, r_new, r0)
        st = State(new_q, new_y)
        c0 = torch.where(accepted, c_new, c0)
        it_s = it_s + 1
        improved = r0 <= 0.5 * best_s
        best_s = torch.where(improved, r0, best_s)
        if energy:
            descended = c0 < mark_s - ENERGY_PROGRESS * mark_s.abs().clamp_min(1.0)
            improved = improved | descended
            mark_s = torch.where(improved, c0, mark_s)
        sb = torch.where(improved, torch.zeros_like(sb), sb + 1)
        conv = r0 <= tol_s
        div = (mu_s >= config.mu_max) & ~conv
        stall = (sb >= config.stall_iterations) & ~conv & ~div
        leave = conv | div | stall
        if bool(leave.any()):
            status[idx[conv]] = int(Status.CONVERGED)
            status[idx[div]] = int(Status.DIVERGED)
            status[idx[stall]] = int(Status.STALLED)
            active[idx[leave]] = False
            q[idx], y[idx], cost[idx], res[idx], mu[idx] = st.q, st.y, c0, r0, mu_s
            best[idx], since_best[idx], iters[idx], mark[idx] = best_s, sb, it_s, mark_s
            idx = None
    if idx is not None:  # ran out of iterations with samples still running
        q[idx], y[idx], cost[idx], res[idx], mu[idx] = st.q, st.y, c0, r0, mu_s
        best[idx], since_best[idx], iters[idx], mark[idx] = best_s, sb, it_s, mark_s

    return LMResult(State(q, y), status, iters, res)
