"""Batched Levenberg–Marquardt (Table 1 of the paper), one independent problem per sample.

For every sample b of the batch, with cost F_b = ½‖f_b‖² of its scaled residual:

1. d = −(JᵀJ + λS)⁻¹ ∇F (Table 1; S = diag(JᵀJ) by default, see :class:`LMConfig`), solved with
   the block-banded factorisation of :mod:`torchcont.banded`.
2. Armijo backtracking: the smallest m with F(x ⊕ β^m d) ≤ F(x) + α β^m ∇Fᵀd. Table 1 prints the
   loop condition with the inequality reversed and the update as d + β^m d; torchcont uses the
   standard reading, x ⊕ β^m d.
3. σ = actual/predicted reduction, with the Gauss–Newton model ∇Fᵀd + ½dᵀJᵀJd; λ ← λ·w when
   σ < 0.45, λ ← λ/w when σ > 0.75 (Table 1). A step without sufficient decrease after
   ``max_backtracks`` halvings is rejected and λ ← λ·w (Table 1 has no rejection branch).

All of λ, the step length, acceptance, iteration count and status are tensors of shape (B,).
Samples leave the active set when they converge or fail, so they stop costing work; a sample
whose linear solve fails or whose trial point is not finite has its step rejected and never
touches the others.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Optional

import torch
from torch import Tensor

from . import banded
from .residuals import RodProblem, State


class Status(enum.IntEnum):
    """Per-sample outcome of a solve."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    DIVERGED = 2
    INFEASIBLE = 3
    NOT_RUN = 4


@dataclasses.dataclass(frozen=True)
class LMConfig:
    """Levenberg–Marquardt parameters. Defaults of α, β, μ, w and the σ thresholds are Table 1's.

    Attributes:
        alpha: Armijo constant α.
        beta: backtracking factor β.
        mu: initial damping λ⁽⁰⁾ (the paper's μ).
        w: damping factor w.
        sigma_low, sigma_high: ratio thresholds; λ·w below, λ/w above.
        tol: convergence threshold on the ∞-norm of the scaled residual (non-dimensional:
            forces in F_ref = EI/L² + wL, lengths in L). ``None``: 1e-11 in float64 (tip error
            ~1e-8 mm on a 1 m robot), 2e-5 in float32.
        max_iterations: LM iterations per sample.
        max_backtracks: Armijo halvings before a step is rejected.
        mu_min, mu_max: bounds of λ; reaching mu_max means the sample diverged.
        marquardt: scale the damping with diag(JᵀJ) (invariant to the units of each unknown).
            False reproduces Table 1's μI literally.
    """

    alpha: float = 0.4
    beta: float = 0.55
    mu: float = 0.1
    w: float = 2.0
    sigma_low: float = 0.45
    sigma_high: float = 0.75
    tol: Optional[float] = None
    max_iterations: int = 100
    max_backtracks: int = 20
    mu_min: float = 1e-12
    mu_max: float = 1e12
    marquardt: bool = True

    def __post_init__(self) -> None:
        checks = (
            (0 < self.alpha < 1, "alpha must be in (0, 1)"),
            (0 < self.beta < 1, "beta must be in (0, 1)"),
            (self.mu > 0, "mu must be > 0"),
            (self.w > 1, "w must be > 1"),
            (0 <= self.sigma_low <= self.sigma_high, "need 0 ≤ sigma_low ≤ sigma_high"),
            (self.tol is None or self.tol > 0, "tol must be > 0"),
            (self.max_iterations >= 0, "max_iterations must be ≥ 0"),
            (self.max_backtracks >= 0, "max_backtracks must be ≥ 0"),
            (0 < self.mu_min < self.mu_max, "need 0 < mu_min < mu_max"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"LMConfig: {msg}")

    def tolerance(self, dtype: torch.dtype) -> float:
        if self.tol is not None:
            return self.tol
        return 1e-11 if dtype == torch.float64 else 2e-5


@dataclasses.dataclass
class LMResult:
    """Raw solver output, still non-dimensional. Fields keep the batch dimension."""

    state: State
    status: Tensor  # (B,) int64, Status values
    iterations: Tensor  # (B,) int64
    residual: Tensor  # (B,) ∞-norm of the scaled residual


def _cost(problem: RodProblem, state: State) -> tuple[Tensor, Tensor]:
    Fn, Ft, _ = problem.evaluate(state, jacobian=False)
    flat = torch.cat((Fn.flatten(1), Ft), dim=1)
    return 0.5 * (flat * flat).sum(1), flat.abs().amax(1)


def levenberg_marquardt(
    problem: RodProblem, state: State, config: LMConfig, active: Optional[Tensor] = None
) -> LMResult:
    """Solve every sample of ``problem`` from ``state``.

    Args:
        problem: batch of B problems.
        state: initial state (B samples).
        config: LM parameters.
        active: (B,) bool, samples to solve (others get Status.NOT_RUN); default all.
    """
    q, y = state.q.clone(), state.y.clone()
    B = q.shape[0]
    dev, dt = q.device, q.dtype
    tol = config.tolerance(dt)
    status = torch.full((B,), int(Status.NOT_RUN), dtype=torch.long, device=dev)
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    lam = torch.full((B,), config.mu, dtype=dt, device=dev)
    cost, res = _cost(problem, State(q, y))
    if active is None:
        active = torch.ones(B, dtype=torch.bool, device=dev)
    active = active.clone()
    status[active] = int(Status.MAX_ITERATIONS)
    bad0 = active & ~torch.isfinite(cost)
    status[bad0] = int(Status.DIVERGED)
    active &= ~bad0
    done = active & (res <= tol)
    status[done] = int(Status.CONVERGED)
    active &= ~done

    for _ in range(config.max_iterations):
        idx = active.nonzero().squeeze(1)
        if idx.numel() == 0:
            break
        sub = problem.index(idx)
        st = State(q[idx], y[idx])
        c0, lam_s = cost[idx], lam[idx]
        Fn, Ft, J = sub.evaluate(st, jacobian=True)
        dx, dy, gx, gy, failed = banded.lm_step(J, Fn, Ft, lam_s, config.marquardt)
        slope = (gx * dx).sum((1, 2)) + (gy * dy).sum(1)  # ∇Fᵀd (< 0 for a descent direction)
        Jdn, Jdt = banded.apply(J, dx, dy)
        quad = 0.5 * ((Jdn * Jdn).sum((1, 2)) + (Jdt * Jdt).sum(1))  # ½‖Jd‖²
        ok = ~failed & torch.isfinite(slope) & (slope < 0) & torch.isfinite(quad)
        zero_dx = torch.zeros_like(dx)
        dx = torch.where(ok[:, None, None], dx, zero_dx)
        dy = torch.where(ok[:, None], dy, torch.zeros_like(dy))
        slope = torch.where(ok, slope, torch.zeros_like(slope))
        # Armijo backtracking, per sample, only on the samples still searching.
        t = torch.ones_like(c0)
        accepted = torch.zeros_like(ok)
        c_new = c0.clone()
        r_new = res[idx].clone()
        searching = ok.clone()
        for _m in range(config.max_backtracks + 1):
            sidx = searching.nonzero().squeeze(1)
            if sidx.numel() == 0:
                break
            sp = sub.index(sidx)
            trial = sp.retract(st.index(sidx), dx[sidx], dy[sidx], t[sidx])
            ct, rt = _cost(sp, trial)
            good = torch.isfinite(ct) & (ct <= c0[sidx] + config.alpha * t[sidx] * slope[sidx])
            gi = sidx[good]
            accepted[gi] = True
            c_new[gi], r_new[gi] = ct[good], rt[good]
            searching[gi] = False
            t[sidx[~good]] *= config.beta
        t = torch.where(accepted, t, torch.zeros_like(t))
        new = sub.retract(st, dx, dy, t)
        pred = t * slope + t * t * quad  # Gauss–Newton model of the change of F
        sigma = torch.where(accepted & (pred < 0), (c_new - c0) / pred.clamp(max=-1e-300), torch.zeros_like(c0))
        lam_s = torch.where(sigma < config.sigma_low, lam_s * config.w, lam_s)
        lam_s = torch.where(sigma > config.sigma_high, lam_s / config.w, lam_s)
        lam_s = lam_s.clamp(min=config.mu_min)
        # Write back.
        q[idx] = torch.where(accepted[:, None, None], new.q, st.q)
        y[idx] = torch.where(accepted[:, None], new.y, st.y)
        cost[idx] = torch.where(accepted, c_new, c0)
        res[idx] = torch.where(accepted, r_new, res[idx])
        lam[idx] = lam_s
        iters[idx] += 1
        conv = accepted & (r_new <= tol)
        div = (lam_s >= config.mu_max) & ~conv
        status[idx[conv]] = int(Status.CONVERGED)
        status[idx[div]] = int(Status.DIVERGED)
        active[idx[conv | div]] = False

    return LMResult(State(q, y), status, iters, res)
