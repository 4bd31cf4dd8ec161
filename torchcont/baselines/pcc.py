"""Piecewise constant curvature (PCC) baseline: the paper's model 2.

The backbone is cut into the robot's ``n_sections`` sections of length ℓ = L/m. Section j is one
circular arc: constant body-frame curvature u_j = (κ_x, κ_y, 0) in the frame at its base, no torsion,
inextensible. The arc transform is the exponential of the constant twist (v, u) = (e3, u):

    R(σ) = R_j·Exp(σ·û_j),   p(σ) = p_j + R_j·(σ²·B(θ²)·(κ_y, −κ_x, 0) + σ·A(θ²)·e3),   θ = σ|u_j|,

with A(t) = sin√t/√t and B(t) = (1 − cos√t)/t. A, B (and C(t) = (√t − sin√t)/t^{3/2}, for the
weight integral) are evaluated as functions of t = θ² by their Taylor series for t < 1/4, so that
values and gradients are exact and finite at κ = 0 (straight sections).

Inverse kinematics rule (documented choice; the paper gives none): the minimum-energy PCC shape,

    min_κ  E(κ) = Σ_j ½·EI·ℓ·|κ_j|²  [+ gravity's potential −w·Σ_j g·∫_j p ds, optional]
    s.t.   p(L) = P_target,

solved as the KKT system ∇E + Jᵀμ = 0, p(L) − P = 0 (2m unknowns + 3 multipliers per sample) by a
batched Levenberg–Marquardt iteration on the KKT residual with autograd Jacobians (torch.func:
forward-over-reverse, vmapped over the batch). The multiplier is the tip force that holds the tip at
the target: ``tip_force = −μ``, the same convention as :func:`torchcont.solve`. With the tip moment
free, the minimum-energy PCC shape is a Ritz discretisation of the elastica with a tip force (its
curvature falls to ~0 at the tip), not a single arc: a target on a constant-curvature arc is in
general *not* reached with equal section curvatures, because that arc has a higher bending energy.
The usual PCC ignores gravity; ``PCCConfig(gravity=True)`` adds the exact potential of the weight
of the arcs (closed-form integral of p over each arc).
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
from ..solver.api import solve as vc_solve
from ..solver.inputs import as_tensor, check_batch, check_common
from ..solver.result import Solution
from ..solver.status import Status
from ._common import check_targets, default_tol, make_solution, reachable, robot_tensors

_SERIES_T = 0.25  # below this t = θ², the Taylor series (8 terms, error < 1e-19) is used


@dataclasses.dataclass(frozen=True)
class PCCConfig:
    """Settings of the PCC inverse kinematics.

    Attributes:
        gravity: include the weight's potential in the energy (default False: the usual PCC).
        max_iterations: LM iterations per sample.
        tol: threshold on the ∞-norm of the scaled KKT residual (energy gradient in EI/L·L, tip
            error in L); ``None``: 1e-10 in float64, 1e-5 in float32.
        mu: initial LM damping.
    """

    gravity: bool = False
    max_iterations: int = 100
    tol: float | None = None
    mu: float = 1e-3

    def __post_init__(self) -> None:
        if self.max_iterations < 0:
            raise ValueError(f"PCCConfig.max_iterations must be ≥ 0, got {self.max_iterations}")
        if self.tol is not None and not self.tol > 0:
            raise ValueError(f"PCCConfig.tol must be > 0, got {self.tol}")
        if not self.mu > 0:
            raise ValueError(f"PCCConfig.mu must be > 0, got {self.mu}")


# ------------------------------------------------------------------------------------------------
# Arc kinematics
# ------------------------------------------------------------------------------------------------


def arc_functions(t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A(t) = sin θ/θ, B(t) = (1 − cos θ)/θ², C(t) = (θ − sin θ)/θ³ of t = θ² ≥ 0 (any shape).

    Series below t = 1/4, closed forms above (B as 2·sin²(θ/2)/θ², without cancellation); the
    closed-form branch sees a clamped t, so gradients stay finite at t = 0.
    """
    small = t < _SERIES_T
    th = torch.sqrt(torch.where(small, torch.full_like(t, _SERIES_T), t))
    s, h = torch.sin(th), torch.sin(0.5 * th)
    ser = _series3(t)
    A = torch.where(small, ser[..., 0], s / th)
    B = torch.where(small, ser[..., 1], 2.0 * h * h / (th * th))
    C = torch.where(small, ser[..., 2], (th - s) / (th * th * th))
    return A, B, C


_COEF = [[1.0 / math.factorial(2 * k + f) for f in (1, 2, 3)] for k in range(8)]


def _series3(t: Tensor) -> Tensor:
    """(..., 3): the series of A, B, C at once (Horner, 8 terms)."""
    c = [t.new_tensor(row) for row in _COEF]
    out = c[7].expand(*t.shape, 3)
    for k in range(6, -1, -1):
        out = out * (-t[..., None]) + c[k]
    return out


def _transforms(kappa: Tensor, ell: float) -> Tensor:
    """Homogeneous transforms (..., 4, 4) of arcs of length ℓ with curvatures (..., 2)."""
    kx, ky = kappa[..., 0], kappa[..., 1]
    t = (kx * kx + ky * ky) * ell * ell
    A, B, _ = arc_functions(t)
    a, b = ell * A, ell * ell * B
    z, o = torch.zeros_like(kx), torch.ones_like(kx)
    # R = I + a·û + b·û², û = [[0, 0, κy], [0, 0, −κx], [−κy, κx, 0]]; p = (b·κy, −b·κx, a)
    rows = (
        (1 - b * ky * ky, b * kx * ky, a * ky, b * ky),
        (b * kx * ky, 1 - b * kx * kx, -a * kx, -b * kx),
        (-a * ky, a * kx, 1 - b * (kx * kx + ky * ky), a),
        (z, z, z, o),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def arc(kappa: Tensor, sigma: Tensor | float) -> tuple[Tensor, Tensor]:
    """Local transform of a constant-curvature arc.

    Args:
        kappa: (..., 2) bending curvature (κ_x, κ_y) about the arc's base-frame x and y axes, 1/mm.
        sigma: arc length, mm (broadcasts with ``kappa[..., 0]``).

    Returns:
        quaternion (..., 4) of Exp(σ·û) and position (..., 3) of the arc's end in its base frame, mm.

    Example:
        >>> import torch
        >>> from torchcont.baselines import pcc
        >>> q, p = pcc.arc(torch.tensor([0.0, 1e-3], dtype=torch.float64), 1000.0)
        >>> [round(v, 6) + 0.0 for v in p.tolist()]  # (1 − cos 1)/κ, 0, sin 1/κ
        [459.697694, 0.0, 841.470985]
    """
    sigma = torch.as_tensor(sigma, dtype=kappa.dtype, device=kappa.device)
    kx, ky = kappa[..., 0], kappa[..., 1]
    t = (kx * kx + ky * ky) * sigma * sigma
    A, B, _ = arc_functions(t)
    s2B = sigma * sigma * B
    p = torch.stack((s2B * ky, -s2B * kx, sigma * A), dim=-1)
    v = torch.stack((kx, ky, torch.zeros_like(kx)), dim=-1) * sigma[..., None]
    return quat.exp_map(v), p


def _arc_integral(kappa: Tensor, ell: float) -> Tensor:
    """∫₀^ℓ p(σ) dσ of the arc in its base frame (..., 3), mm²: (ℓ³Cκ_y, −ℓ³Cκ_x, ℓ²B)."""
    kx, ky = kappa[..., 0], kappa[..., 1]
    t = (kx * kx + ky * ky) * ell * ell
    _, B, C = arc_functions(t)
    return torch.stack((ell**3 * C * ky, -(ell**3) * C * kx, ell * ell * B), dim=-1)


def _sections(kappa: Tensor, ell: float, qb: Tensor, base: Tensor) -> tuple[Tensor, Tensor]:
    """Frames at the section ends: quaternions (..., m+1, 4) and positions (..., m+1, 3)."""
    m = kappa.shape[-2]
    qs, ps = [qb.expand(*kappa.shape[:-2], 4)], [base.expand(*kappa.shape[:-2], 3)]
    ql, pl = arc(kappa, ell)
    for j in range(m):
        R = quat.rotation_matrix(qs[-1])
        ps.append(ps[-1] + (R @ pl[..., j, :, None])[..., 0])
        qs.append(quat.multiply(qs[-1], ql[..., j, :]))
    return torch.stack(qs, dim=-2), torch.stack(ps, dim=-2)


def _node_layout(robot: Robot, n: int) -> tuple[list[int], list[float]]:
    """Section index and local arc length of each node s_i = i·L/n (i = 0..n)."""
    m, L = robot.n_sections, robot.length
    ell = L / m
    sec, loc = [], []
    for i in range(n + 1):
        j = min(int(math.floor(i * m / n + 1e-9)), m - 1)
        sec.append(j)
        loc.append(i * L / n - j * ell)
    return sec, loc


def _element_weights(robot: Robot, n: int, dtype, device) -> Tensor:
    """W (n, m): fraction of element i's length in section j (curvature per element = W·κ)."""
    m, L = robot.n_sections, robot.length
    W = torch.zeros(n, m, dtype=torch.float64)
    for i in range(n):
        a, b = i * L / n, (i + 1) * L / n
        for j in range(m):
            lo, hi = max(a, j * L / m), min(b, (j + 1) * L / m)
            if hi > lo:
                W[i, j] = (hi - lo) / (b - a)
    return W.to(dtype=dtype, device=device)


def configuration(robot: Robot, curvatures: Tensor, n_elements: int = 20) -> tuple[Tensor, Tensor]:
    """Node frames of the PCC shape at s_i = i·L/n.

    Args:
        robot: robot (length, n_sections, base pose).
        curvatures: (B, m, 2) section curvatures (κ_x, κ_y), 1/mm, m = robot.n_sections.
        n_elements: n, number of elements of the output sampling.

    Returns:
        positions (B, n+1, 3), mm, and quaternions (B, n+1, 4), unit, scalar first.
    """
    dtype, device = curvatures.dtype, curvatures.device
    base, qb, _ = robot_tensors(robot, dtype, device)
    ell = robot.length / robot.n_sections
    qs, ps = _sections(curvatures, ell, qb, base)
    sec, loc = _node_layout(robot, n_elements)
    idx = torch.tensor(sec, device=device)
    sig = torch.tensor(loc, dtype=dtype, device=device)
    ql, pl = arc(curvatures[:, idx], sig)
    q0, p0 = qs[:, idx], ps[:, idx]
    pos = p0 + (quat.rotation_matrix(q0) @ pl[..., None])[..., 0]
    q = quat.multiply(q0, ql)
    return pos, q / q.norm(dim=-1, keepdim=True)


def forward(robot: Robot, curvatures: Any, n_elements: int = 20) -> Solution:
    """PCC forward kinematics: section curvatures → shape, as a :class:`~torchcont.Solution`.

    Args:
        robot: robot parameters (length, n_sections m, base pose).
        curvatures: (B, m, 2) or (m, 2) section curvatures (κ_x, κ_y) in each section's base
            frame, 1/mm. float32/64; device follows the input.
        n_elements: n, the positions are sampled at s_i = i·L/n like the VC model.

    Returns:
        Solution with formulation "pcc", status CONVERGED, zero tip and contact forces; curvature
        (B, n, 3) is the length-weighted section curvature over each element (torsion 0).

    Raises:
        TypeError, ValueError: malformed input.

    Example:
        >>> import torch, torchcont as tc
        >>> from torchcont.baselines import pcc
        >>> robot = tc.Robot(base_quaternion=(1, 0, 0, 0))
        >>> sol = pcc.forward(robot, torch.zeros(10, 2, dtype=torch.float64))
        >>> sol.tip.tolist()
        [[0.0, 0.0, 1000.0]]
    """
    t0 = time.perf_counter()
    check_common(robot, n_elements, (), None)
    m = robot.n_sections
    device = curvatures.device if isinstance(curvatures, Tensor) else None
    k = check_batch(as_tensor(curvatures, "curvatures", device=device), "curvatures", (m, 2), None)
    pos, q = configuration(robot, k, n_elements)
    return _solution(robot, k, pos, q, None, n_elements, t0)


def _solution(robot, kappa, pos, q, extra, n, t0) -> Solution:
    B, dt, dev = kappa.shape[0], kappa.dtype, kappa.device
    W = _element_weights(robot, n, dt, dev)
    curv = torch.cat((W @ kappa, torch.zeros(B, n, 1, dtype=dt, device=dev)), dim=-1)
    return make_solution(pos, q, curv, "pcc", t0, **(extra or {}))


def energy(robot: Robot, curvatures: Tensor, gravity: bool = False) -> Tensor:
    """Energy of a PCC shape (B,), N·mm: Σ_j ½·EI·ℓ·|κ_j|², plus −w·Σ_j g·∫_j p ds with ``gravity``.

    Args:
        robot: robot parameters.
        curvatures: (B, m, 2) section curvatures, 1/mm.
        gravity: add the weight's potential (exact integral over each arc; zero at the base).
    """
    m, L = robot.n_sections, robot.length
    ell = L / m
    E = 0.5 * robot.EI * ell * (curvatures * curvatures).sum((-1, -2))
    if gravity and robot.weight_per_length > 0:
        base, qb, g = robot_tensors(robot, curvatures.dtype, curvatures.device)
        qs, ps = _sections(curvatures, ell, qb, base)
        integ = (
            ell * (ps[:, :-1] - base)
            + (quat.rotation_matrix(qs[:, :-1]) @ _arc_integral(curvatures, ell)[..., None])[..., 0]
        )
        E = E - robot.weight_per_length * (integ @ g).sum(-1)
    return E


# ------------------------------------------------------------------------------------------------
# Inverse kinematics
# ------------------------------------------------------------------------------------------------


def _initial_arc(robot: Robot, P: Tensor, base: Tensor, qb: Tensor) -> Tensor:
    """(B, m, 2): one arc through the target's direction: equal curvatures k with chord angle kL/2."""
    d = (quat.rotation_matrix(qb).mT @ (P - base)[..., None])[..., 0]  # target in the base frame
    rho = d[:, :2].norm(dim=-1)
    k = 2.0 * torch.atan2(rho, d[:, 2]) / robot.length
    k = torch.where(rho > 1e-9 * robot.length, k, torch.full_like(k, 1e-2 / robot.length))
    ex = torch.where(rho > 1e-9 * robot.length, d[:, 0] / rho.clamp_min(1e-300), torch.ones_like(rho))
    ey = torch.where(rho > 1e-9 * robot.length, d[:, 1] / rho.clamp_min(1e-300), torch.zeros_like(rho))
    kap = torch.stack((-k * ey, k * ex), dim=-1)  # û e3 = (κ_y, −κ_x, 0) ∥ (e_x, e_y)
    return kap[:, None, :].expand(-1, robot.n_sections, 2).clone()


def solve(
    robot: Robot,
    targets: Any,
    n_elements: int = 20,
    config: PCCConfig | None = None,
    init: Any = None,
) -> Solution:
    """PCC inverse kinematics: the minimum-energy section curvatures whose tip is at each target.

    Args:
        robot: robot parameters (m = robot.n_sections arcs of length L/m).
        targets: (B, 3) or (3,) tip targets, mm, world frame. float64 by default; a float32 tensor
            solves in float32; device follows the tensor.
        n_elements: n, output sampling s_i = i·L/n (the unknowns are the 2m section curvatures).
        config: :class:`PCCConfig` (``gravity=True`` adds the weight's potential).
        init: None (default: "vc" with ``gravity=True`` on a heavy robot, else "arc"), "arc"
            (equal curvatures in the target's bending plane, chord angle kL/2 towards the target),
            "vc" (section means of the VC solution's bending curvature, :func:`torchcont.solve`
            with 4m elements; measured on 64 targets of the paper robot with gravity: 100 %
            converged against 84 % from "arc"), "straight" (κ = 0 plus a tiny bend: the straight
            shape is a singular point of the tip map), or section curvatures (B, m, 2) / (m, 2), 1/mm.

    Returns:
        :class:`~torchcont.Solution` (formulation "pcc"). ``tip_force`` (B, 3) N is −μ, the force
        on the tip that holds it at the target in this model; targets farther than L from the base
        are ``Status.INFEASIBLE`` (not solved, finite fields, neighbours untouched).

    Raises:
        TypeError, ValueError: malformed input (shape, dtype, device, NaN/inf, n_elements < 1).

    Example:
        >>> import torchcont as tc
        >>> from torchcont.baselines import pcc
        >>> sol = pcc.solve(tc.Robot.paper(), [[300.0, 0.0, -800.0]])
        >>> bool(sol.converged.all()), float(sol.tip_error.max()) < 1e-6
        (True, True)
    """
    t0 = time.perf_counter()
    config = PCCConfig() if config is None else config
    if not isinstance(config, PCCConfig):
        raise TypeError(f"config must be a torchcont.baselines.pcc.PCCConfig, got {type(config).__name__}")
    P = check_targets(robot, targets, n_elements)
    dt, dev = P.dtype, P.device
    B, m, n, L = P.shape[0], robot.n_sections, int(n_elements), robot.length
    base, qb, g = robot_tensors(robot, dt, dev)
    feasible = reachable(robot, P, base)
    Pg = torch.where(feasible[:, None], P, base + 0.5 * L * quat.tangent(qb))
    if init is None:
        init = "vc" if config.gravity and robot.weight_per_length > 0 else "arc"
    if isinstance(init, str) and init == "vc":
        # section curvature = mean VC bending curvature over the section's 4 elements
        vc = vc_solve(robot, Pg, n_elements=4 * m)
        kap0 = vc.curvature[..., :2].reshape(B, m, 4, 2).mean(2)
        kap0 = torch.where(vc.converged[:, None, None], kap0, _initial_arc(robot, Pg, base, qb))
    elif isinstance(init, str) and init == "arc":
        kap0 = _initial_arc(robot, torch.where(feasible[:, None], P, base + 0.5 * L * quat.tangent(qb)), base, qb)
    elif isinstance(init, str) and init == "straight":
        kap0 = torch.zeros(B, m, 2, dtype=dt, device=dev)
        kap0[..., 0] = 1e-3 / L
    elif isinstance(init, str):
        raise ValueError(f"init must be None, 'arc', 'vc', 'straight' or curvatures (B, {m}, 2), got {init!r}")
    else:
        kap0 = check_batch(as_tensor(init, "init", dt, dev), "init", (m, 2), B).expand(B, m, 2).clone()

    ell = L / m
    w = robot.weight_per_length if config.gravity else 0.0
    F_ref = robot.EI / L**2 + w * L
    E_ref = F_ref * L
    tol = config.tol if config.tol is not None else default_tol(dt)

    T0 = torch.eye(4, dtype=dt, device=dev)
    T0[:3, :3] = quat.rotation_matrix(qb)
    T0[:3, 3] = base

    def lagrangian(Z: Tensor, target: Tensor) -> Tensor:
        """Σ_b of the non-dimensional Lagrangian Ê + μ̂·(p(L) − P)/L; Z (B, 2m+3) = (κ·L, μ̂)."""
        Bz = Z.shape[0]
        kap = Z[:, : 2 * m].reshape(Bz, m, 2) / L
        E = 0.5 * robot.EI * ell * (kap * kap).sum((-1, -2))
        Tl = _transforms(kap, ell)
        T = T0.expand(Bz, 4, 4)
        prefix = []
        for j in range(m):
            prefix.append(T)
            T = T @ Tl[:, j]
        if w > 0:  # Σ_j ∫ p ds = Σ_j T_j·(∫p_local, ℓ), exact
            ones = torch.full((Bz, m, 1), ell, dtype=dt, device=dev)
            loc = torch.cat((_arc_integral(kap, ell), ones), dim=-1)
            integ = (torch.stack(prefix, dim=1) @ loc[..., None])[..., :3, 0]
            E = E - w * (integ @ g).sum(-1)
        return (E / E_ref + (Z[:, 2 * m :] * (T[:, :3, 3] - target)).sum(-1) / L).sum()

    kkt = torch.func.grad(lagrangian)  # (B, 2m+3): [∇_x ℒ̂; (p(L) − P)/L], per sample
    eye_z = torch.eye(2 * m + 3, dtype=dt, device=dev)

    def F_all(Z: Tensor, target: Tensor) -> Tensor:
        return kkt(Z, target)

    def J_all(Z: Tensor, target: Tensor) -> Tensor:
        """(B, 2m+3, 2m+3): samples are independent, so one tangent e_k for all rows gives column k."""

        def column(v: Tensor) -> Tensor:
            return torch.func.jvp(lambda z: kkt(z, target), (Z,), (v.expand_as(Z),))[1]

        return torch.vmap(column)(eye_z).permute(1, 2, 0)

    z = torch.cat((kap0.reshape(B, 2 * m) * L, torch.zeros(B, 3, dtype=dt, device=dev)), dim=1)
    status = torch.full((B,), int(Status.MAX_ITERATIONS), dtype=torch.long, device=dev)
    status[~feasible] = int(Status.INFEASIBLE)
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    lam = torch.full((B,), config.mu, dtype=dt, device=dev)
    Fz = torch.zeros(B, 2 * m + 3, dtype=dt, device=dev)
    Fz[feasible] = F_all(z[feasible], P[feasible])
    res = Fz.abs().amax(1)
    active = feasible & (res > tol)
    status[feasible & ~active] = int(Status.CONVERGED)
    for _ in range(config.max_iterations):
        idx = active.nonzero().squeeze(1)
        if idx.numel() == 0:
            break
        zs, Fs, Ps, ls = z[idx], Fz[idx], P[idx], lam[idx]
        J = J_all(zs, Ps)
        JtJ = J.mT @ J
        scale = torch.diagonal(JtJ, dim1=-2, dim2=-1).amax(-1).clamp_min(1e-300)
        A = JtJ + (ls * scale)[:, None, None] * eye_z
        step, info = torch.linalg.solve_ex(A, -(J.mT @ Fs[..., None]))
        step = step[..., 0]
        good = (info == 0) & torch.isfinite(step).all(-1)
        trial = zs + torch.where(good[:, None], step, torch.zeros_like(step))
        Ft = F_all(trial, Ps)
        c0, c1 = (Fs * Fs).sum(-1), (Ft * Ft).sum(-1)
        acc = good & torch.isfinite(c1) & (c1 < c0)
        z[idx] = torch.where(acc[:, None], trial, zs)
        Fz[idx] = torch.where(acc[:, None], Ft, Fs)
        lam[idx] = torch.where(acc, (ls / 3.0).clamp_min(1e-15), ls * 4.0)
        iters[idx] += 1
        r = Fz[idx].abs().amax(1)
        res[idx] = r
        conv = r <= tol
        div = ~conv & (lam[idx] > 1e10)
        status[idx[conv]] = int(Status.CONVERGED)
        status[idx[div]] = int(Status.DIVERGED)
        active[idx[conv | div]] = False

    kap = z[:, : 2 * m].reshape(B, m, 2) / L
    pos, q = configuration(robot, kap, n)
    tip_err = (pos[:, -1] - P).norm(dim=-1)
    tip_force = -z[:, 2 * m :] * F_ref
    # infeasible samples were not solved: keep their (finite) initial guess, zero force
    tip_force = torch.where(feasible[:, None], tip_force, torch.zeros_like(tip_force))
    extra = dict(tip_force=tip_force, status=status, iterations=iters, residual=res, tip_error=tip_err)
    return _solution(robot, kap, pos, q, extra, n, t0)
