"""Cosserat-rod baseline (the paper's model 3): Kirchhoff rod statics with gravity, by shooting.

Model: an inextensible, unshearable Kirchhoff rod (the Cosserat rod with v ≡ e3), no rest curvature.
State along the arc length s ∈ [0, L]: position p, orientation R (stored as a unit quaternion h),
internal force n and internal moment m (world frame; n(s), m(s) are what the part beyond s exerts on
the part before it, Rucker's convention):

    p' = R·e3,   h' = ½·h ⊗ (0, u),   u = D⁻¹·Rᵀ·m,   n' = −w·g,   m' = −p' × n,

with D = diag(EI, EI, GJ), weight w per length along the unit gravity g. Base clamped at the robot's
base pose; at the tip n(L) = F and m(L) = M are the external tip force and moment. The inverse
problem (:func:`solve`) asks p(L) = target with a free tip moment, m(L) = 0; its tip force n(L) is
the force that holds the tip at the target (``tip_force``, the same convention as
:func:`torchcont.solve`). The forward problem (:func:`equilibrium`) prescribes n(L) and m(L).

Integrator: classical RK4 in s with the quaternion renormalised after every step (non-dimensional
state: lengths in L, forces in F_ref = EI/L² + wL + |F|, moments in F_ref·L).

Shooting: multiple shooting with K segments (K = 1 is single shooting). The unknowns are the base
force and moment n(0), m(0) and, at every interior segment start, the full state (p, R, n, m) as a
12-vector offset (rotations as a body-frame rotation vector, R̄·Exp(δ)); the conditions are the
continuity of the state at every segment end and the two tip conditions: a square system of
12K − 6 equations. It is solved by a batched Levenberg–Marquardt iteration (Marquardt damping
λ·diag(JᵀJ), per-sample λ and status) whose normal equations are block tridiagonal (12×12 blocks,
:func:`torchcont.solver.banded.block_tridiagonal_solve`). Each segment's 12×12 sensitivity matrix comes
from central finite differences: the 24 perturbed starts of all segments of all samples are
integrated in one batch, so the sequential depth is only the steps of one segment (forward-mode
autodiff, ``torch.func.jvp``, gives the same matrix exactly but was measured ~15× slower on the CPU).

Why multiple shooting: the linearised rod under tension T grows like exp(s·√(T/EI)). For the paper
robot (w·L³/EI ≈ 3.4e5) √(wL/EI)·L ≈ 580: single shooting would need the base unknowns to ~e⁻⁵⁸⁰,
hopeless in any floating-point format. Segments no longer than ``growth``·√(EI/T) (growth 4:
amplification e⁴ ≈ 55 per segment) keep every segment's map well conditioned; the steps are no
longer than ``resolution``·√(EI/T) to resolve the boundary layers of width √(EI/T) at the base.
T is estimated from the initial guess.

Initial guess (``init="vc"``, default): the VC model's solution (:func:`torchcont.solve` or
:func:`torchcont.equilibrium`, ``n_vc`` = 80 elements), its tip force and global force and moment
balance: n(s) = F + w·g·(L − s) and m(s) = M + (p(L) − p(s)) × F + w·(∫_s^L (p(σ) − p(s)) dσ) × g
(trapezoidal rule on the VC nodes), with the VC shape interpolated at the segment starts.
Stiffness continuation: when √(T/EI)·L > ``direct_limit`` (60), the VC start is too far from the
rod's boundary layers; the solve starts on the same robot with EI and GJ multiplied by
k0 = (√(T/EI)·L/60)², from that robot's VC solution, and divides the stiffness by ≈3 per stage down
to the robot's own, each stage started from the previous stage's solution resampled on its
segments. Measured results are in docs/baselines.md: stiff and moderately soft robots converge,
the paper robot only partly (its system is ill-conditioned, ~1e10).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import torch
from torch import Tensor

from ..model import quaternion as quat
from ..model.robot import Robot
from ..solver.api import equilibrium as vc_equilibrium
from ..solver.api import solve as vc_solve
from ..solver.banded import block_tridiagonal_solve
from ..solver.inputs import as_tensor, check_batch, check_common
from ..solver.result import Solution
from ..solver.status import Status
from ._common import check_targets, make_solution, reachable, robot_tensors


@dataclasses.dataclass(frozen=True)
class CosseratConfig:
    """Settings of the Cosserat shooting solver.

    Attributes:
        steps: RK4 steps per segment (the sequential depth of one integration).
        segments: number of shooting segments K; ``None``: automatic, the smallest K with segments
            no longer than ``growth``·√(EI/T) and with K·steps ≥ ``min_steps`` and with a step no
            longer than ``resolution``·√(EI/T); 1 forces single shooting.
        growth: segment length in units of the boundary-layer length √(EI/T).
        resolution: largest step in units of √(EI/T).
        min_steps: fewest RK4 steps over the whole length (accuracy for stiff rods).
        max_iterations: LM iterations per sample.
        tol: threshold on the ∞-norm of the scaled residual; ``None``: 1e-7 (float64: positions to
            1e-7·L, moments to 1e-7·F_ref·L), 1e-4 (float32). The multiple-shooting system of the
            soft paper robot has a condition number ~1e10; its residual stalls at 1e-8…1e-7.
        mu: initial LM damping λ (multiplies diag(JᵀJ), or its largest entry without Marquardt).
        mu_min: smallest λ (λ/4 after an accepted step, λ·10 after a rejected one).
        marquardt: damp with λ·diag(JᵀJ) (default; invariant to the units of the unknowns,
            measured: the paper robot reaches residuals ~1e-8 instead of ~1e-4) or λ·max(diag)·I.
        stall_iterations: iterations without halving the residual before a sample is STALLED.
        fd_step: central-difference step of the segment Jacobians (solver units, float64).
        direct_limit: largest √(T/EI)·L solved without the stiffness continuation.
        stiffening_factor: stiffness ratio between continuation stages (None: no continuation).
        stage_tol: residual tolerance of the intermediate continuation stages.
        n_vc: number of elements of the VC solve used as the initial guess.
    """

    steps: int = 16
    segments: int | None = None
    growth: float = 4.0
    resolution: float = 0.25
    min_steps: int = 256
    max_iterations: int = 60
    tol: float | None = None
    mu: float = 1e-8
    mu_min: float = 1e-15
    marquardt: bool = True
    stall_iterations: int = 10
    fd_step: float = 6e-6
    n_vc: int = 80
    direct_limit: float = 60.0
    stiffening_factor: float | None = 3.0
    stage_tol: float = 1e-6

    def __post_init__(self) -> None:
        checks = (
            (self.steps >= 1, "steps must be ≥ 1"),
            (self.segments is None or self.segments >= 1, "segments must be None or ≥ 1"),
            (self.growth > 0, "growth must be > 0"),
            (self.resolution > 0, "resolution must be > 0"),
            (self.min_steps >= 1, "min_steps must be ≥ 1"),
            (self.max_iterations >= 0, "max_iterations must be ≥ 0"),
            (self.tol is None or self.tol > 0, "tol must be > 0"),
            (self.mu > 0, "mu must be > 0"),
            (self.stall_iterations >= 1, "stall_iterations must be ≥ 1"),
            (self.n_vc >= 1, "n_vc must be ≥ 1"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"CosseratConfig: {msg}, got {self}")


# ------------------------------------------------------------------------------------------------
# ODE and integrator (non-dimensional: s in L, p in L, n in F_ref, m in F_ref·L)
# ------------------------------------------------------------------------------------------------


def _rhs(y: Tensor, Dinv: Tensor, gw: Tensor) -> Tensor:
    """dy/ds of y = (p, h, n, m) (..., 13); Dinv (..., 3) = F_ref·L²/diag(D); gw (..., 3) = w·L·g/F_ref."""
    h, n, m = y[..., 3:7], y[..., 7:10], y[..., 10:13]
    R = quat.rotation_matrix(h)
    t = R[..., :, 2]  # p' = R e3
    u = Dinv * (R.mT @ m[..., None])[..., 0]  # u = D⁻¹ Rᵀ m
    dh = 0.5 * quat.multiply(h, torch.cat((torch.zeros_like(u[..., :1]), u), dim=-1))
    dm = -torch.linalg.cross(t, n)
    return torch.cat((t, dh, -gw.expand_as(n), dm), dim=-1)


def _integrate(y: Tensor, h: Tensor, steps: int, Dinv: Tensor, gw: Tensor) -> Tensor:
    """``steps`` RK4 steps of size h (..., 1) from y (..., 13); quaternion renormalised each step."""
    for _ in range(steps):
        k1 = _rhs(y, Dinv, gw)
        k2 = _rhs(y + 0.5 * h * k1, Dinv, gw)
        k3 = _rhs(y + 0.5 * h * k2, Dinv, gw)
        k4 = _rhs(y + h * k3, Dinv, gw)
        y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        q = y[..., 3:7]
        y = torch.cat((y[..., :3], q / q.norm(dim=-1, keepdim=True), y[..., 7:]), dim=-1)
    return y


def _start(bar: Tensor, x: Tensor) -> Tensor:
    """State (..., 13) at offset x (..., 12) = (dp, δ, dn, dm) from the reference ``bar`` (..., 13)."""
    h = quat.multiply(bar[..., 3:7], quat.exp_map(x[..., 3:6]))
    return torch.cat((bar[..., :3] + x[..., :3], h, bar[..., 7:10] + x[..., 6:9], bar[..., 10:13] + x[..., 9:12]), -1)


def _difference(y: Tensor, ref: Tensor) -> Tensor:
    """12-vector y ⊖ ref: (Δp, rotation vector of ref⁻¹·R_y (small-angle 2·vec), Δn, Δm)."""
    rel = quat.multiply(quat.conjugate(ref[..., 3:7]), y[..., 3:7])
    sign = torch.where(rel[..., :1] < 0, -torch.ones_like(rel[..., :1]), torch.ones_like(rel[..., :1]))
    rot = 2.0 * sign * rel[..., 1:]
    return torch.cat((y[..., :3] - ref[..., :3], rot, y[..., 7:] - ref[..., 7:]), dim=-1)


# ------------------------------------------------------------------------------------------------
# Multiple shooting
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Problem:
    """One batch of shooting problems (non-dimensional)."""

    K: int
    steps: int
    Dinv: Tensor  # (B, 1, 3)
    gw: Tensor  # (B, 1, 3)
    tip_ref: Tensor  # (B, 13): (target p, unused h, n_tip, m_tip)
    tip_rows: list  # the 6 rows of the last segment's difference that are conditions
    fd_step: float = 6e-6

    def index(self, idx: Tensor) -> _Problem:
        return dataclasses.replace(self, Dinv=self.Dinv[idx], gw=self.gw[idx], tip_ref=self.tip_ref[idx])

    def _unit(self, like: Tensor) -> Tensor:
        """(B, 1, …, 12) factors from solver units to the state's units of a 12-vector.

        Moments are measured in solver units of curvature (c·m̃, c = max(F_ref·L²/D) ≥ 1): a
        moment error changes the rotation c times more than a force or position error, and the
        soft paper robot has c ≈ 4e5; without this the LM damping, scaled by the largest
        diagonal entry, would be far too strong on every other unknown.
        """
        c = self.Dinv[:, 0].amax(-1).clamp_min(1.0)
        u = torch.ones(c.shape[0], 12, dtype=like.dtype, device=like.device)
        u[:, 9:] = 1.0 / c[:, None]
        return u.reshape(c.shape[0], *([1] * (like.dim() - 2)), 12)

    def unscale(self, x: Tensor) -> Tensor:
        """Offsets (B, …, 12) in solver units → state units."""
        return x * self._unit(x)

    def segment_ends(self, bar: Tensor, x: Tensor) -> Tensor:
        """(B, K, 12): every segment integrated from bar_k ⊕ x_k (x in solver units), minus the next reference."""
        hstep = torch.full_like(bar[..., :1], 1.0 / (self.K * self.steps))
        y = _integrate(_start(bar, self.unscale(x)), hstep, self.steps, self.Dinv, self.gw)
        nxt = torch.cat((bar[:, 1:], self.tip_ref[:, None]), dim=1)
        return _difference(y, nxt)

    def residual(self, bar: Tensor) -> Tensor:
        """(B, 12K − 6): continuity conditions and the tip conditions at the reference itself."""
        out = self.segment_ends(bar, torch.zeros_like(bar[..., :12]))
        return torch.cat((out[:, :-1].flatten(1), out[:, -1, self.tip_rows]), dim=1)

    def linearise(self, bar: Tensor) -> tuple[Tensor, Tensor]:
        """Segment differences (B, K, 12) and their Jacobians A_k = ∂out_k/∂x_k (B, K, 12, 12).

        Central finite differences, all 24 perturbed starts of every segment integrated in one
        batch (forward-mode autodiff through the RK4 loop is exact too but, measured, ~15× slower
        on the CPU: per-operation overhead of torch.func dominates these small tensors). Step
        ε = 6e-6 (float64; 5e-3 in float32) in solver units: truncation error O(ε²) ≈ 1e-10
        relative; the residual itself is exact, so this only affects the rate of convergence.
        """
        B, K = bar.shape[:2]
        eps = self.fd_step if bar.dtype == torch.float64 else 5e-3
        eye = torch.eye(12, dtype=bar.dtype, device=bar.device)
        x = torch.cat((torch.zeros_like(eye[:1]), eps * eye, -eps * eye))  # (25, 12), solver units
        xb = self.unscale(x[None, None].expand(B, K, 25, 12))
        barb = bar[:, :, None].expand(B, K, 25, 13)
        hstep = torch.full_like(barb[..., :1], 1.0 / (self.K * self.steps))
        y = _integrate(_start(barb, xb), hstep, self.steps, self.Dinv[:, None], self.gw[:, None])
        nxt = torch.cat((bar[:, 1:], self.tip_ref[:, None]), dim=1)[:, :, None].expand(B, K, 25, 13)
        out = _difference(y, nxt)  # (B, K, 25, 12)
        A = (out[:, :, 1:13] - out[:, :, 13:25]) / (2.0 * eps)  # (B, K, 12 in, 12 out)
        return out[:, :, 0], A.mT


def _lm(problem: _Problem, bar: Tensor, active: Tensor, config: CosseratConfig, tol: float):
    """Batched LM on the multiple-shooting system; bar (B, K, 13) is updated in place."""
    B, K = bar.shape[:2]
    dt, dev = bar.dtype, bar.device
    status = torch.full((B,), int(Status.NOT_RUN), dtype=torch.long, device=dev)
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    res = torch.full((B,), float("inf"), dtype=dt, device=dev)
    lam = torch.full((B,), config.mu, dtype=dt, device=dev)
    status[active] = int(Status.MAX_ITERATIONS)
    rows = problem.tip_rows
    S = torch.zeros(12, 12, dtype=dt, device=dev)
    S[rows, rows] = 1.0  # selection of the tip conditions
    eye = torch.eye(12, dtype=dt, device=dev)
    fixed = torch.zeros(12, dtype=torch.bool, device=dev)
    fixed[:6] = True  # p(0), R(0) are clamped
    active = active.clone()
    if active.any():
        idx = active.nonzero().squeeze(1)
        r = problem.index(idx).residual(bar[idx])
        good = torch.isfinite(r).all(1)
        res[idx] = torch.where(good, r.abs().amax(1), res[idx])
        status[idx[~good]] = int(Status.DIVERGED)
        active[idx[~good]] = False
        done = active & (res <= tol)
        status[done] = int(Status.CONVERGED)
        active &= ~done
    best = res.clone()
    since = torch.zeros(B, dtype=torch.long, device=dev)
    for _ in range(config.max_iterations):
        idx = active.nonzero().squeeze(1)
        if idx.numel() == 0:
            break
        sub, bs, ls = problem.index(idx), bar[idx], lam[idx].clone()
        out, A = sub.linearise(bs)
        out = out.clone()
        out[:, -1] = out[:, -1] @ S  # keep only the tip conditions of the last segment
        A = A.clone()
        A[:, -1] = S @ A[:, -1]
        # normal equations of J = [A_0 −E; A_1 −E; …; S·A_{K−1}], block tridiagonal, where
        # E = diag(unit) maps the next node's offset from solver units to state units
        unit = sub._unit(out[:, 0])  # (b, 12)
        D = A.mT @ A
        D[:, 1:] = D[:, 1:] + torch.diag_embed(unit * unit)[:, None]
        U = -A.mT * unit[:, None, None, :]
        g = (A.mT @ out[..., None])[..., 0]
        g[:, 1:] = g[:, 1:] - out[:, :-1] * unit[:, None, :]
        D[:, 0] = torch.where(fixed[:, None] | fixed[None, :], eye, D[:, 0])
        U[:, 0] = torch.where(fixed[:, None], torch.zeros_like(U[:, 0]), U[:, 0])
        g[:, 0] = torch.where(fixed, torch.zeros_like(g[:, 0]), g[:, 0])
        diag = torch.diagonal(D, dim1=-2, dim2=-1)
        if config.marquardt:  # λ·diag(JᵀJ), floored
            damp = torch.maximum(diag, 1e-12 * diag.amax((-1, -2), keepdim=True).clamp_min(1e-300))
        else:  # λ·max(diag(JᵀJ))·I
            damp = diag.amax((-1, -2), keepdim=True).clamp_min(1e-300).expand_as(diag)
        c0 = (out * out).sum((1, 2))
        # Damping loop on the same linearisation: rejected samples retry with λ·10 (cheap: one
        # block-tridiagonal solve and one integration per try), up to 8 tries per iteration.
        pending = torch.ones(idx.numel(), dtype=torch.bool, device=dev)
        new_bar, new_res = bs.clone(), res[idx].clone()
        for _try in range(8):
            pi = pending.nonzero().squeeze(1)
            if pi.numel() == 0:
                break
            Dl = D[pi] + torch.diag_embed(ls[pi, None, None] * damp[pi])
            d, failed = block_tridiagonal_solve(Dl, U[pi], -g[pi, ..., None])
            d = d[..., 0]
            ok = ~failed & torch.isfinite(d).all((1, 2))
            d = torch.where(ok[:, None, None], d, torch.zeros_like(d))
            trial = _start(bs[pi], sub.index(pi).unscale(d))
            rt = sub.index(pi).residual(trial)
            c1 = (rt * rt).sum(1)
            acc = ok & torch.isfinite(c1) & (c1 < c0[pi])
            new_bar[pi[acc]] = trial[acc]
            new_res[pi[acc]] = rt[acc].abs().amax(1)
            ls[pi] = torch.where(acc, (ls[pi] / 4.0).clamp_min(config.mu_min), ls[pi] * 10.0)
            pending[pi[acc]] = False
        bar[idx] = new_bar
        r_new = new_res
        res[idx] = r_new
        lam[idx] = ls
        iters[idx] += 1
        improved = r_new <= 0.5 * best[idx]
        best[idx] = torch.where(improved, r_new, best[idx])
        since[idx] = torch.where(improved, torch.zeros_like(since[idx]), since[idx] + 1)
        conv = r_new <= tol
        div = ~conv & (ls > 1e8)
        stall = ~conv & ~div & (since[idx] >= config.stall_iterations)
        status[idx[conv]] = int(Status.CONVERGED)
        status[idx[div]] = int(Status.DIVERGED)
        status[idx[stall]] = int(Status.STALLED)
        active[idx[conv | div | stall]] = False
    return status, iters, res


def _plan(robot: Robot, tension: float, config: CosseratConfig) -> int:
    """Number of segments K for an estimated largest tension (N)."""
    if config.segments is not None:
        return config.segments
    L = robot.length
    lb = math.sqrt(robot.EI / max(tension, 1e-300))  # boundary-layer length, mm
    K_cond = math.ceil(L / (config.growth * lb))
    K_res = math.ceil(L / (config.resolution * lb * config.steps))
    K_min = math.ceil(config.min_steps / config.steps)
    return max(1, K_cond, K_res, K_min)


def _guess(robot, P_tip, F, M, pos, quats, K, base, qb, g) -> tuple[Tensor, Tensor]:
    """States (B, K, 13) in physical units at s_k = k·L/K from a shape (B, N+1, 3/4) sampled uniformly.

    n(s) = F + w·g·(L − s); m(s) = M + (p(L) − p(s)) × F + w·(∫_s^L (p − p(s)) dσ) × g.
    """
    B, N1, _ = pos.shape
    L, w = robot.length, robot.weight_per_length
    Nn = N1 - 1
    sk = torch.arange(K, dtype=pos.dtype, device=pos.device) * (L / K)
    u = sk / L * Nn
    i0 = u.floor().long().clamp(max=Nn - 1)
    a = (u - i0)[None, :, None]
    p = pos[:, i0] * (1 - a) + pos[:, i0 + 1] * a
    q0, q1 = quats[:, i0], quats[:, i0 + 1]
    q1 = torch.where(((q0 * q1).sum(-1, keepdim=True) < 0), -q1, q1)
    h = q0 * (1 - a) + q1 * a
    h = h / h.norm(dim=-1, keepdim=True)
    p[:, 0], h[:, 0] = base, qb
    # ∫_s^L p dσ by the trapezoidal rule on the shape's nodes (exact at the nodes, linear between)
    ds = L / Nn
    seg = 0.5 * (pos[:, 1:] + pos[:, :-1]) * ds  # (B, N, 3)
    tail = torch.flip(torch.cumsum(torch.flip(seg, [1]), 1), [1])  # ∫ from node i to L
    tail = torch.cat((tail, torch.zeros_like(tail[:, :1])), 1)
    part = 0.5 * (pos[:, i0] + p) * (a * ds)  # ∫ from node i0 to s_k
    integ = tail[:, i0] - part - p * (L - sk)[None, :, None]
    n = F[:, None] + w * (L - sk)[None, :, None] * g
    m = M[:, None] + torch.linalg.cross(P_tip[:, None] - p, F[:, None].expand_as(p), dim=-1)
    m = m + w * torch.linalg.cross(integ, g.expand_as(integ), dim=-1)
    return torch.cat((p, h, n, m), dim=-1), n


@dataclasses.dataclass
class _Stage:
    """The solution of one stage in physical units and what is needed to sample it."""

    bar: Tensor  # (B, K, 13) states (p mm, h, n N, m N·mm) at the segment starts
    K: int
    D: Tensor  # (3,) stiffness of this stage, N·mm²
    status: Tensor
    iterations: Tensor
    residual: Tensor


def _scales(robot: Robot, D: Tensor, F_guess: Tensor, g: Tensor):
    L, w = robot.length, robot.weight_per_length
    F_ref = D[0] / L**2 + w * L + F_guess.norm(dim=-1)  # (B,) N
    Dinv = (F_ref[:, None] * L * L / D)[:, None, :]
    gw = (w * L / F_ref)[:, None, None] * g
    return F_ref, Dinv, gw


def _to_scaled(y: Tensor, F_ref: Tensor, L: float) -> Tensor:
    fr = F_ref.reshape(-1, *([1] * (y.dim() - 1)))
    return torch.cat((y[..., :3] / L, y[..., 3:7], y[..., 7:10] / fr, y[..., 10:] / (fr * L)), -1)


def _to_physical(y: Tensor, F_ref: Tensor, L: float) -> Tensor:
    fr = F_ref.reshape(-1, *([1] * (y.dim() - 1)))
    return torch.cat((y[..., :3] * L, y[..., 3:7], y[..., 7:10] * fr, y[..., 10:] * (fr * L)), -1)


def _sample(robot: Robot, stage: _Stage, s_points: Tensor, steps: int, g: Tensor) -> Tensor:
    """Physical states (B, S, 13) at arc lengths s_points (S,) float64 in units of L, each
    integrated from the start of its segment with ``steps`` RK4 steps."""
    B, K = stage.bar.shape[:2]
    dt, dev = stage.bar.dtype, stage.bar.device
    L = robot.length
    F_now = stage.bar[:, 0, 7:10]
    F_ref, Dinv, gw = _scales(robot, stage.D, F_now, g)
    k = (s_points * K).floor().long().clamp(max=K - 1)
    hs = ((s_points - k.to(torch.float64) / K) / steps).to(dtype=dt, device=dev)
    y0 = _to_scaled(stage.bar, F_ref, L)[:, k.to(dev)]
    y = _integrate(y0, hs[None, :, None].expand(B, -1, 1), steps, Dinv, gw)
    return _to_physical(y, F_ref, L)


def _solve_stage(robot, D, mode, P, F, M, bar_phys, config, active, tol, g, qb) -> _Stage:
    """One multiple-shooting solve at stiffness D from the physical guess bar_phys (B, K, 13)."""
    dt, dev = P.dtype, P.device
    B, K = bar_phys.shape[:2]
    L = robot.length
    F_ref, Dinv, gw = _scales(robot, D, bar_phys[:, 0, 7:10], g)
    bar = _to_scaled(bar_phys, F_ref, L)
    zeros6 = torch.zeros(B, 6, dtype=dt, device=dev)
    if mode == "position":
        tip_ref = torch.cat((P / L, qb.expand(B, 4), zeros6), -1)
        rows = [0, 1, 2, 9, 10, 11]
    else:
        tip_ref = torch.cat((zeros6[:, :3], qb.expand(B, 4), F / F_ref[:, None], M / (F_ref[:, None] * L)), -1)
        rows = list(range(6, 12))
    problem = _Problem(K, config.steps, Dinv, gw, tip_ref, rows, config.fd_step)
    status, iters, res = _lm(problem, bar, active, config, tol)
    return _Stage(_to_physical(bar, F_ref, L), K, D, status, iters, res)


def _stiffening(robot: Robot, tension: float, config: CosseratConfig) -> list[float]:
    """Factors k ≥ 1 of the stiffness continuation, ending at 1 (the robot itself).

    √(T/EI)·L above ``config.direct_limit`` starts at k0 = (√(T/EI)·L / limit)² and divides k
    geometrically by about ``config.stiffening_factor`` per stage."""
    lam = math.sqrt(max(tension, 0.0) / robot.EI) * robot.length
    if lam <= config.direct_limit or config.stiffening_factor is None:
        return [1.0]
    k0 = (lam / config.direct_limit) ** 2
    stages = math.ceil(math.log(k0) / math.log(config.stiffening_factor))
    return [k0 ** (1.0 - i / stages) for i in range(stages + 1)]


def _run(robot, mode, P, F, M, guess, config, active, t0, n_out) -> Solution:
    """Driver: stiffness continuation (if needed), multiple shooting per stage, output sampling.

    ``guess(robot_k)`` returns (positions (B, N+1, 3), quaternions (B, N+1, 4), tip force (B, 3))
    for the first stage's robot."""
    dt, dev = P.dtype, P.device
    B, L, w = P.shape[0], robot.length, robot.weight_per_length
    base, qb, g = robot_tensors(robot, dt, dev)
    D1 = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=dt, device=dev)
    tol = config.tol if config.tol is not None else (1e-7 if dt == torch.float64 else 1e-4)
    pos, quats, F_guess = guess(robot)
    factors = _stiffening(robot, float((F_guess.norm(dim=-1) + w * L).max()), config)
    stage = None
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    dropped = torch.zeros(B, dtype=torch.bool, device=dev)
    last_res = torch.full((B,), torch.finfo(dt).max, dtype=dt, device=dev)  # finite even if never evaluated
    for i, k in enumerate(factors):
        rk = dataclasses.replace(robot, bending_stiffness=robot.EI * k, torsional_stiffness=robot.GJ * k)
        last = i == len(factors) - 1
        if stage is None:
            if k != 1.0:
                pos, quats, F_guess = guess(rk)
            tension = float((F_guess.norm(dim=-1) + w * L).max())
            K = _plan(rk, tension, config)
            bar_phys, _ = _guess(rk, pos[:, -1], F_guess, M, pos, quats, K, base, qb, g)
        else:
            # |n(0)| bounds |n| along a hanging rod; plan with the samples that converged
            nb = stage.bar[:, 0, 7:10].norm(dim=-1)
            ok = active & (stage.status == int(Status.CONVERGED))
            ok = ok if ok.any() else active
            tension = float(torch.where(ok, nb, torch.zeros_like(nb)).max()) if ok.any() else 1.0
            K = _plan(rk, tension, config)
            s_k = torch.arange(K, dtype=torch.float64) / K
            bar_phys = _sample(robot, stage, s_k, config.steps, g)
            bar_phys[:, 0, :3], bar_phys[:, 0, 3:7] = base, qb
        stage = _solve_stage(
            rk, D1 * k, mode, P, F, M, bar_phys, config, active, tol if last else config.stage_tol, g, qb
        )
        iters += stage.iterations
        last_res = torch.where(torch.isfinite(stage.residual), stage.residual, last_res)
        if not last:  # a sample whose state blew up leaves the continuation (reported DIVERGED)
            blown = active & ~torch.isfinite(stage.bar).all((1, 2))
            dropped |= blown
            active = active & ~blown

    # Output: states at nodes s_i = i·L/n and element midpoints.
    n = n_out
    y = _sample(robot, stage, torch.arange(2 * n + 1, dtype=torch.float64) / (2 * n), config.steps, g)
    pos_n, q_n, nn, mm = y[:, 0::2, :3], y[:, 0::2, 3:7], y[..., 7:10], y[..., 10:13]
    R = quat.rotation_matrix(y[:, 1::2, 3:7])
    curv = (R.mT @ mm[:, 1::2, :, None])[..., 0] / D1  # u = D⁻¹ Rᵀ m at element midpoints, 1/mm
    status = stage.status.clone()
    finite = torch.isfinite(pos_n).all((1, 2)) & torch.isfinite(curv).all((1, 2))
    status = torch.where(finite | ~active, status, torch.full_like(status, int(Status.DIVERGED)))
    status[dropped] = int(Status.DIVERGED)
    # a blown-up sample reports the clamped base pose and zero loads instead of inf/NaN
    ok = finite & torch.isfinite(nn).all((1, 2))
    pos_n = torch.where(ok[:, None, None], pos_n, base.expand_as(pos_n))
    q_n = torch.where(ok[:, None, None], q_n, qb.expand_as(q_n))
    curv = torch.where(ok[:, None, None], curv, torch.zeros_like(curv))
    nn = torch.where(ok[:, None, None], nn, torch.zeros_like(nn))
    if mode == "position":
        tip_force = torch.where(active[:, None], nn[:, -1], torch.zeros_like(nn[:, -1]))
        tip_error = (pos_n[:, -1] - P).norm(dim=-1)
    else:
        tip_force = F.expand(B, 3).clone()
        tip_error = torch.zeros(B, dtype=dt, device=dev)
    out = make_solution(
        pos_n,
        q_n,
        curv,
        "cosserat",
        t0,
        tip_force=tip_force,
        status=status,
        iterations=iters,
        residual=torch.where(active | dropped, last_res, torch.zeros_like(last_res)),  # 0: not solved
        tip_error=tip_error,
    )
    out.segments = stage.K  # type: ignore[attr-defined]  # diagnostic: shooting segments of the last stage
    out.stages = len(factors)  # type: ignore[attr-defined]
    return out


def _straight_shape(robot, B, N, dt, dev):
    base, qb, _ = robot_tensors(robot, dt, dev)
    s = torch.linspace(0.0, robot.length, N + 1, dtype=dt, device=dev)
    pos = base + s[:, None] * quat.tangent(qb)
    return pos.expand(B, N + 1, 3), qb.expand(B, N + 1, 4)


def _check_config(config):
    config = CosseratConfig() if config is None else config
    if not isinstance(config, CosseratConfig):
        raise TypeError(f"config must be a torchcont.baselines.cosserat.CosseratConfig, got {type(config).__name__}")
    return config


def solve(
    robot: Robot,
    targets: Any,
    n_elements: int = 20,
    config: CosseratConfig | None = None,
    init: Any = "vc",
) -> Solution:
    """Cosserat-rod inverse model: the equilibrium with p(L) = target and a free tip moment.

    Args:
        robot: robot parameters (EI, GJ, weight, base pose).
        targets: (B, 3) or (3,) tip targets, mm, world frame; float32/64, device follows the tensor.
        n_elements: n, the output is sampled at s_i = i·L/n (the integration grid is independent).
        config: :class:`CosseratConfig`.
        init: "vc" (default: the VC model's solution and tip force, :func:`torchcont.solve`),
            "straight" (the straight rod and zero tip force: only for stiff rods), or a
            :class:`~torchcont.Solution` (any model) whose shape and tip force are the guess.

    Returns:
        :class:`~torchcont.Solution`, formulation "cosserat": ``tip_force`` (B, 3) N is n(L), the
        external force on the tip; ``curvature`` (B, n, 3) is u = D⁻¹Rᵀm at element midpoints,
        1/mm. Targets farther than L are ``Status.INFEASIBLE``; samples that do not converge keep a
        status (MAX_ITERATIONS, DIVERGED) and never change their neighbours. The number of
        shooting segments used is in the attribute ``segments``.

    Raises:
        TypeError, ValueError: malformed input.

    Example:
        >>> import dataclasses, torchcont as tc
        >>> from torchcont.baselines import cosserat
        >>> paper = tc.Robot.paper()
        >>> stiff = dataclasses.replace(paper, bending_stiffness=paper.EI * 1e3, torsional_stiffness=paper.GJ * 1e3)
        >>> sol = cosserat.solve(stiff, [[300.0, 0.0, -900.0]])
        >>> bool(sol.converged.all()), float(sol.tip_error.max()) < 1e-6
        (True, True)
    """
    t0 = time.perf_counter()
    config = _check_config(config)
    P = check_targets(robot, targets, n_elements)
    dt, dev = P.dtype, P.device
    B, L = P.shape[0], robot.length
    base, qb, _ = robot_tensors(robot, dt, dev)
    feasible = reachable(robot, P, base)
    # unreachable targets get a harmless guess (they are not solved)
    Pg = torch.where(feasible[:, None], P, base + 0.5 * L * quat.tangent(qb))
    zeros3 = torch.zeros(B, 3, dtype=dt, device=dev)
    if isinstance(init, str) and init == "vc":

        def guess(rk: Robot):
            vc = vc_solve(rk, Pg, n_elements=config.n_vc)
            return vc.positions, vc.quaternions, torch.where(vc.converged[:, None], vc.tip_force, zeros3)

    elif isinstance(init, str) and init == "straight":
        pos, q = _straight_shape(robot, B, 16, dt, dev)
        guess = lambda rk: (pos, q, zeros3)  # noqa: E731
    elif isinstance(init, Solution):
        if len(init) not in (1, B):
            raise ValueError(f"init has batch size {len(init)}, expected {B}")
        shape = (
            init.positions.to(dt).expand(B, -1, 3),
            init.quaternions.to(dt).expand(B, -1, 4),
            init.tip_force.to(dt).expand(B, 3),
        )
        guess = lambda rk: shape  # noqa: E731
    else:
        raise ValueError(f"init must be 'vc', 'straight' or a Solution, got {init!r}")
    out = _run(robot, "position", P, zeros3, zeros3, guess, config, feasible, t0, int(n_elements))
    out.status[~feasible] = int(Status.INFEASIBLE)
    return out


def equilibrium(
    robot: Robot,
    tip_force: Any = None,
    tip_moment: Any = None,
    n_elements: int = 20,
    config: CosseratConfig | None = None,
    init: Any = "vc",
) -> Solution:
    """Cosserat-rod forward model: the equilibrium under gravity and given tip loads.

    Args:
        robot: robot parameters.
        tip_force: (B, 3) or (3,) external force on the tip, N, world frame (default 0).
        tip_moment: (B, 3) or (3,) external moment on the tip, N·mm, world frame (default 0).
        n_elements: n, output sampling s_i = i·L/n.
        config: :class:`CosseratConfig`.
        init: "vc" (default: :func:`torchcont.equilibrium`'s shape), "straight" or a Solution.

    Returns:
        :class:`~torchcont.Solution` (formulation "cosserat", ``tip_force`` the given force,
        ``tip_error`` zeros).

    Raises:
        TypeError, ValueError: malformed input.

    Example:
        >>> import torchcont as tc
        >>> from torchcont.baselines import cosserat
        >>> robot = tc.Robot(weight_per_length=0.0, base_quaternion=(1, 0, 0, 0))
        >>> sol = cosserat.equilibrium(robot, tip_moment=[0.0, robot.EI * 1e-3, 0.0], init="straight")
        >>> round(float(sol.curvature[0, 0, 1]), 9)  # κ = M/EI
        0.001
    """
    t0 = time.perf_counter()
    config = _check_config(config)
    check_common(robot, n_elements, (), None)
    given = [x for x in (tip_force, tip_moment) if isinstance(x, Tensor)]
    dt = given[0].dtype if given else torch.float64
    dev = given[0].device if given else torch.device("cpu")
    F = M = None
    if tip_force is not None:
        F = check_batch(as_tensor(tip_force, "tip_force", dt, dev), "tip_force", (3,), None)
    if tip_moment is not None:
        M = check_batch(as_tensor(tip_moment, "tip_moment", dt, dev), "tip_moment", (3,), None)
    sizes = {t.shape[0] for t in (F, M) if t is not None} - {1}
    if len(sizes) > 1:
        raise ValueError(f"tip_force and tip_moment have incompatible batch sizes {sorted(sizes)}")
    B = sizes.pop() if sizes else 1
    F = (F if F is not None else torch.zeros(1, 3, dtype=dt, device=dev)).expand(B, 3).clone()
    M = (M if M is not None else torch.zeros(1, 3, dtype=dt, device=dev)).expand(B, 3).clone()
    if isinstance(init, str) and init == "vc":

        def guess(rk: Robot):
            vc = vc_equilibrium(rk, tip_force=F, tip_moment=M, n_elements=config.n_vc)
            return vc.positions, vc.quaternions, F

    elif isinstance(init, str) and init == "straight":
        pos, q = _straight_shape(robot, B, 16, dt, dev)
        guess = lambda rk: (pos, q, F)  # noqa: E731
    elif isinstance(init, Solution):
        if len(init) not in (1, B):
            raise ValueError(f"init has batch size {len(init)}, expected {B}")
        shape = (init.positions.to(dt).expand(B, -1, 3), init.quaternions.to(dt).expand(B, -1, 4), F)
        guess = lambda rk: shape  # noqa: E731
    else:
        raise ValueError(f"init must be 'vc', 'straight' or a Solution, got {init!r}")
    active = torch.ones(B, dtype=torch.bool, device=dev)
    return _run(robot, "loads", torch.zeros_like(F), F, M, guess, config, active, t0, int(n_elements))
