"""Public entry points: the inverse model :func:`solve` and the forward model :func:`equilibrium`."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from . import banded, initial, kernels, rod, stability
from .contact import effective_force_tol, solve_contact
from .lm import LMConfig, LMResult, Status, levenberg_marquardt
from .obstacles import Cylinder, Cylinders, as_cylinders, signed_distance
from .residuals import RodProblem, State
from .robot import Robot

ArrayLike = Tensor | np.ndarray | Sequence


@dataclasses.dataclass
class Solution:
    """Result of :func:`solve` or :func:`equilibrium`; every tensor keeps the batch dimension B.

    Attributes:
        positions: (B, n+1, 3) node positions r_0..r_n, mm, world frame.
        quaternions: (B, n+1, 4) node orientations (unit, scalar first); q_0 is the base.
        tip_force: (B, 3) external force on the tip, N, world frame. For :func:`solve` (kkt) it is
            the force that holds the tip at the target (−μ, seed note 3); for :func:`equilibrium`
            the given force. The ``paper`` formulation has no tip force: zeros.
        contact_forces: (B, n+1, 3) contact force per node, N, world frame (zero without obstacles).
            A contact inside a segment shares its force with the segment's end nodes.
        status: (B,) int64, values of :class:`Status`.
        iterations: (B,) LM iterations.
        residual: (B,) ∞-norm of the scaled residual at the end (non-dimensional: forces in
            units of EI/L² + wL, lengths in L).
        tip_error: (B,) |r_n − P_des|, mm (the paper's model error e_m); zeros for equilibrium.
        curvature: (B, n, 3) body-frame curvature per element, 1/mm (ω_x, ω_y bending, ω_z torsion).
        formulation: "kkt", "paper" or "forward".
        seconds: wall-clock time of the solve.
        contacts: (B, n+1, K) bool: node j carries contact force from obstacle k (K = 0 without
            obstacles).
        penetration: (B,) largest depth of any node or segment inside an (inflated) obstacle, mm.
        outer_iterations: (B,) outer iterations of the contact loop (Table 2); 0 without contact.
        contact_multipliers: (B, K, 2n) augmented-Lagrangian multiplier of every contact
            candidate (nodes 1..n, then the interior points of segments 0..n−1), N. A Solution
            passed as ``init=`` hands them on, so that a nearby solve starts in contact.
    """

    positions: Tensor
    quaternions: Tensor
    tip_force: Tensor
    contact_forces: Tensor
    status: Tensor
    iterations: Tensor
    residual: Tensor
    tip_error: Tensor
    curvature: Tensor
    formulation: str
    seconds: float
    contacts: Tensor
    penetration: Tensor
    outer_iterations: Tensor
    contact_multipliers: Tensor

    @property
    def converged(self) -> Tensor:
        """(B,) bool."""
        return self.status == int(Status.CONVERGED)

    @property
    def tip(self) -> Tensor:
        """(B, 3) tip position r_n, mm."""
        return self.positions[:, -1]

    def __len__(self) -> int:
        return self.positions.shape[0]

    def index(self, idx) -> Solution:
        """The samples ``idx`` (a slice, index tensor or bool mask) as a new Solution."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, v in kw.items():
            if isinstance(v, Tensor):
                kw[name] = v[idx]
        return Solution(**kw)

    @staticmethod
    def cat(parts: Sequence[Solution]) -> Solution:
        """Concatenate solutions along the batch dimension (seconds add up)."""
        kw = {}
        for f in dataclasses.fields(Solution):
            vals = [getattr(p, f.name) for p in parts]
            if isinstance(vals[0], Tensor):
                kw[f.name] = torch.cat(vals, dim=0)
            elif f.name == "seconds":
                kw[f.name] = float(sum(vals))
            else:
                kw[f.name] = vals[0]
        return Solution(**kw)


def _without_autograd(fn):
    """Run a solver entry point under ``torch.inference_mode`` and return ordinary tensors.

    The solver never differentiates through torch's autograd (its Jacobians are analytic), but
    every torch operation outside inference mode still passes autograd's dispatch and version
    counting. Inside, a tiny batch, where that fixed cost per operation is the whole cost of an LM
    iteration, runs faster (measured 2026-12-15, one thread: 12 touching single-target obstacle
    solves 1.37 → 1.13 s of CPU, the same iterates). The returned Solution's tensors are copied
    out of inference mode, so that callers may update them in place or use them in autograd.
    Nested calls (the fallbacks' re-solves) run inside the outer one's mode, and a caller already
    in inference mode gets the inference tensors as they are. The baselines (``model`` other than
    "vc") use autograd Jacobians and run as they are.
    """

    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def run(*args, **kwargs):
        model = signature.bind_partial(*args, **kwargs).arguments.get("model", "vc")
        if torch.is_inference_mode_enabled() or model != "vc":
            return fn(*args, **kwargs)
        with torch.inference_mode():
            sol = fn(*args, **kwargs)
        fields = {f.name: getattr(sol, f.name) for f in dataclasses.fields(sol)}
        return dataclasses.replace(sol, **{k: v.clone() for k, v in fields.items() if isinstance(v, Tensor)})

    return run


# ------------------------------------------------------------------------------------------------
# Input validation
# ------------------------------------------------------------------------------------------------


def _as_tensor(x: Any, name: str, dtype=None, device=None) -> Tensor:
    if isinstance(x, Tensor):
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
        if x.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"{name} must be float32 or float64, got {x.dtype}")
        if dtype is not None and x.dtype != dtype:
            raise TypeError(f"{name} has dtype {x.dtype} but the other inputs are {dtype}")
        if device is not None and x.device != device:
            raise ValueError(f"{name} is on {x.device} but the other inputs are on {device}")
        t = x
    else:
        try:
            arr = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be a tensor or an array of numbers, got {type(x).__name__}") from exc
        t = torch.as_tensor(arr, dtype=dtype or torch.float64, device=device)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got NaN or inf")
    return t


def _check_batch(t: Tensor, name: str, trailing: tuple, B: int | None) -> Tensor:
    """Accept (*trailing) or (B, *trailing); return (B or 1, *trailing)."""
    tail = "".join(f", {d}" for d in trailing)
    if tuple(t.shape) == trailing:
        t = t[None]
    if t.dim() != len(trailing) + 1 or tuple(t.shape[1:]) != trailing:
        raise ValueError(f"{name} must have shape (B{tail}), got {tuple(t.shape)}")
    if B is not None and t.shape[0] not in (1, B):
        raise ValueError(f"{name} has batch size {t.shape[0]}, expected {B}")
    return t


def _check_common(robot: Robot, n_elements: Any, obstacles: Any, config: LMConfig | None) -> LMConfig:
    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be a torchcont.Robot, got {type(robot).__name__}")
    if isinstance(n_elements, bool) or not isinstance(n_elements, (int, np.integer)) or n_elements < 1:
        raise ValueError(f"n_elements must be an integer ≥ 1, got {n_elements!r}")
    if config is None:
        return LMConfig()
    if not isinstance(config, LMConfig):
        raise TypeError(f"config must be a torchcont.LMConfig, got {type(config).__name__}")
    return config


def _robot_tensors(robot: Robot, dtype, device):
    base = torch.tensor(robot.base_position, dtype=dtype, device=device)
    qb = torch.tensor(robot.base_quaternion, dtype=dtype, device=device)
    g = torch.tensor(robot.gravity, dtype=dtype, device=device)
    D = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=dtype, device=device)
    return base, qb, g, D


def _initial_quaternions(init: Any, B: int, n: int, qb: Tensor, dtype, device) -> Tensor:
    """Quaternions (B, n+1, 4) from a Solution or a tensor; q_0 set to the base."""
    if isinstance(init, Solution):
        init = init.quaternions
    q = _check_batch(_as_tensor(init, "init", dtype, device), "init", (n + 1, 4), B).expand(B, n + 1, 4)
    norm = q.norm(dim=-1, keepdim=True)
    if (norm < 1e-6).any():
        raise ValueError("init quaternions must be non-zero")
    q = q / norm
    q = q.clone()
    q[:, 0] = qb  # the base is clamped (its orientation is the robot's, not the guess's)
    return q


INITS = ("auto", "straight", "catenary", "learned")
MIN_CHUNK = 1024  # CPU batches are never split below this many samples (LMConfig.cpu_chunk)


def _batch_slice(x: Any, sl: slice, B: int) -> Any:
    """Rows ``sl`` of a per-sample input (Solution, Cylinders, tensor or array with batch dimension B)."""
    if isinstance(x, Solution):
        return x.index(sl) if len(x) == B else x
    if isinstance(x, Cylinders):
        return x.index(sl) if x.batch == B else x
    if isinstance(x, (Tensor, np.ndarray)) and x.ndim == 3 and x.shape[0] == B:
        return x[sl]
    if isinstance(x, (list, tuple)) and len(x) == B and np.ndim(x) == 3:
        return np.asarray(x)[sl]
    return x


def _check_init(init: Any) -> None:
    if isinstance(init, str) and init not in INITS:
        raise ValueError(f"init must be one of {INITS}, a Solution or a (B, n+1, 4) tensor, got {init!r}")


def _obstacles(robot: Robot, obstacles: Any, B: int, base: Tensor) -> Cylinders | None:
    """The obstacles relative to the base, in units of L, inflated by the robot's radius (seed note 5)."""
    cyl = as_cylinders(obstacles, B, base.dtype, base.device)
    if cyl is None:
        return None
    return cyl.scaled(base, robot.length, 0.5 * robot.diameter)


def _inside(cyl: Cylinders, x: Tensor) -> Tensor:
    """(B,) bool: the point x (B, 3) (relative to the base, units of L) is inside an inflated obstacle."""
    phi, _ = signed_distance(cyl, x[:, None, :])
    return (phi < 0).flatten(1).any(1)


def _scaled(robot: Robot, n: int, F_ref: Tensor, g: Tensor, D: Tensor, dtype, device):
    L = robot.length
    W = rod.element_forces(n, robot.weight_per_length, L, g, torch.zeros(1, 3, dtype=dtype, device=device))
    gravity_forces = W / F_ref[:, None, None]  # (B, n, 3)
    stiffness = D[None] / (F_ref[:, None] * L * L)
    return gravity_forces, stiffness


def _finish(robot, problem: RodProblem, result, base, F_ref, targets, tip_force, t0, contact=None) -> Solution:
    L = robot.length
    n = problem.n
    q = result.state.q
    pos = rod.positions(q, L / n, base)
    B = q.shape[0]
    if problem.formulation == "kkt":
        tip_force = -result.state.y[:, :3] * F_ref[:, None]
    elif tip_force is None:
        tip_force = torch.zeros(B, 3, dtype=q.dtype, device=q.device)
    tip_error = (pos[:, -1] - targets).norm(dim=-1) if targets is not None else torch.zeros_like(F_ref)
    if contact is None:
        forces = torch.zeros(B, n + 1, 3, dtype=q.dtype, device=q.device)
        contacts = torch.zeros(B, n + 1, 0, dtype=torch.bool, device=q.device)
        penetration = torch.zeros_like(F_ref)
        outer = torch.zeros_like(result.iterations)
        multipliers = q.new_zeros(B, 0, 2 * n)
    else:
        forces = contact.node_forces * F_ref[:, None, None]
        contacts, penetration, outer = contact.node_contacts, contact.penetration * L, contact.outer
        multipliers = contact.multipliers * F_ref[:, None, None]
    return Solution(
        positions=pos,
        quaternions=q,
        tip_force=tip_force.expand(B, 3).clone(),
        contact_forces=forces,
        contacts=contacts,
        penetration=penetration,
        outer_iterations=outer,
        contact_multipliers=multipliers,
        status=result.status,
        iterations=result.iterations,
        residual=result.residual,
        tip_error=tip_error,
        curvature=rod.curvature(q, L / n),
        formulation=problem.formulation,
        seconds=time.perf_counter() - t0,
    )


# ------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------


@_without_autograd
def solve(
    robot: Robot,
    targets: ArrayLike,
    n_elements: int = 20,
    obstacles: Sequence = (),
    init: Any = None,
    formulation: str = "kkt",
    config: LMConfig | None = None,
    rest_curvature: ArrayLike | None = None,
    model: str = "vc",
    *,
    _fallback: bool = True,  # internal: the re-solves inside the obstacle fallbacks run without them
    _stabilise: bool = True,  # internal: the re-solves from a push off a saddle are not tested again here
) -> Solution:
    """Inverse model: the equilibrium shape whose tip is at each target (Eqs. 31–33).

    Args:
        robot: robot parameters.
        targets: (B, 3) or (3,) desired tip positions P_des, mm, world frame. float64 by default;
            a float32 tensor solves in float32. Device follows the tensor.
        n_elements: number of elements n (≥ 1).
        obstacles: cylinders the backbone may touch but not enter (Sect. 2.4): a
            :class:`~torchcont.Cylinder`, a sequence of them (shared by every sample) or a
            :class:`~torchcont.Cylinders` (per sample). They are inflated by the robot's radius;
            the contact loop is Table 2's (see :mod:`torchcont.contact`, parameters in
            ``config.contact``). A target or a base inside an inflated obstacle is INFEASIBLE.
        init: "auto" (default: "catenary" for heavy robots, w·L³/EI ≥ 100, with the kkt formulation
            and no rest curvature; else "straight"), "straight" (every node at the base orientation, the paper's start),
            "catenary" (the hanging-chain shape through base and target, and its tip tension as
            the tip-force guess; see :mod:`torchcont.initial`), "learned" (the warm-start network
            shipped in ``checkpoints/`` for this robot and n, :mod:`torchcont.warmstart`; with
            obstacles the one with obstacle slots, whose contact multipliers start the contact
            loop in contact, at Table 2's ρ⁽⁰⁾; a clear ValueError if there is none), a previous
            :class:`Solution` (shape and tip force), or quaternions (B, n+1, 4). A Solution and "learned" are
            starts near the answer: their free solve begins with μ⁽⁰⁾ = ``config.mu_warm``.
        formulation: "kkt" (constrained minimum, seed note 3) or "paper" (Eq. 33 as least squares).
        config: :class:`LMConfig`; ``LMConfig()`` when None.
        rest_curvature: optional (B, n, 3) or (n, 3) rest curvature ω0 per element, 1/mm.
        model: "vc" (the paper's variable-curvature model, default), or one of its baselines
            (Sect. 3): "pcc" (piecewise constant curvature, minimum bending energy,
            :mod:`torchcont.baselines.pcc`) or "cosserat" (Kirchhoff rod by multiple shooting,
            :mod:`torchcont.baselines.cosserat`). The baselines take no obstacles, formulation,
            rest curvature or LMConfig; ``init`` is passed on.

    Returns:
        :class:`Solution`. Targets farther than L from the base (or inside an obstacle) are
        ``Status.INFEASIBLE`` and are not solved; they never affect the other samples.

    Raises:
        TypeError, ValueError: malformed input (shape, dtype, device, NaN/inf, n_elements < 1).

    Example:
        >>> import torchcont as tc
        >>> sol = tc.solve(tc.Robot.paper(), [[300.0, 0.0, -800.0]])
        >>> bool(sol.converged.all()), float(sol.tip_error.max()) < 1e-6
        (True, True)
    """
    t0 = time.perf_counter()
    if model != "vc":
        return _baseline(model, robot, targets, n_elements, obstacles, init, formulation, config, rest_curvature)
    config = _check_common(robot, n_elements, obstacles, config)
    if formulation not in ("kkt", "paper"):
        raise ValueError(f"formulation must be 'kkt' or 'paper', got {formulation!r}")
    device = targets.device if isinstance(targets, Tensor) else None
    P = _check_batch(_as_tensor(targets, "targets", device=device), "targets", (3,), None)
    dtype, device = P.dtype, P.device
    B, n = P.shape[0], int(n_elements)
    if B == 0:
        raise ValueError("targets must have at least one row, got shape (0, 3)")
    # chunks of ≥ 1024 samples: smaller batches pay more fixed per-operation cost than they save in cache
    chunk = max(MIN_CHUNK, config.cpu_chunk // n) if config.cpu_chunk and device.type == "cpu" else B
    if B > chunk:
        _check_init(init)
        parts = []
        for s in range(0, B, chunk):
            sl = slice(s, min(s + chunk, B))
            parts.append(
                solve(
                    robot,
                    P[sl],
                    n,
                    _batch_slice(obstacles, sl, B),
                    _batch_slice(init, sl, B),
                    formulation,
                    config,
                    _batch_slice(rest_curvature, sl, B),
                    _fallback=_fallback,
                    _stabilise=_stabilise,
                )
            )
        out = Solution.cat(parts)
        out.seconds = time.perf_counter() - t0
        return out
    base, qb, g, D = _robot_tensors(robot, dtype, device)
    cyl = _obstacles(robot, obstacles, B, base)
    cyl_mm = as_cylinders(obstacles, B, dtype, device)  # as given (not inflated), for re-solves
    if cyl is not None and formulation != "kkt":
        raise ValueError(f"obstacles need formulation='kkt' (the paper form has no contact), got {formulation!r}")
    rest = None
    if rest_curvature is not None:
        rest = _check_batch(_as_tensor(rest_curvature, "rest_curvature", dtype, device), "rest_curvature", (n, 3), B)
        rest = rest.expand(B, n, 3)
    _check_init(init)
    L = robot.length
    F_ref = torch.full((B,), robot.EI / L**2 + robot.weight_per_length * L, dtype=dtype, device=device)
    reach = (P - base).norm(dim=-1)
    feasible = reach <= L
    if cyl is not None:
        feasible &= ~_inside(cyl, (P - base) / L) & ~_inside(cyl, torch.zeros_like(P))
    y = torch.zeros(B, 3 if formulation == "kkt" else 0, dtype=dtype, device=device)
    predicted = False  # the start is the warm-start network's guess, not a solution
    if init is None:
        init = "auto"
    if init == "auto":
        heavy = initial.is_heavy(robot) and rest is None and formulation == "kkt"
        init = "catenary" if heavy else "straight"
    if init == "straight":
        q = initial.straight(robot, B, n, dtype, device)
    elif init == "catenary":
        if robot.weight_per_length <= 0:
            raise ValueError("init='catenary' needs a robot with weight_per_length > 0")
        # infeasible targets are not solved; give them a reachable point for the guess
        Pg = torch.where(feasible[:, None], P, base + (P - base) * (0.99 * L / reach.clamp_min(1e-300))[:, None])
        q, f_guess = initial.catenary(robot, Pg, n)
        if formulation == "kkt":
            y = -f_guess / F_ref[:, None]
    elif init == "learned":
        from .warmstart import learned_contact_start, learned_start  # the shipped networks, cached

        predicted = True

        if cyl is not None:  # the obstacle network: shape, tip force and contact multipliers (warm below)
            init = learned_contact_start(robot, P, n, cyl_mm)
            q, f_guess = init.quaternions, init.tip_force
        else:
            q, f_guess = learned_start(robot, P, n)
        q, f_guess = q.to(dtype), f_guess.to(dtype)
        if formulation == "kkt":
            y = -f_guess / F_ref[:, None]
    else:
        q = _initial_quaternions(init, B, n, qb, dtype, device)
        if formulation == "kkt" and isinstance(init, Solution) and init.formulation == "kkt":
            y = (-init.tip_force.to(dtype) / F_ref[:, None]).expand(B, 3).clone()
    gravity_forces, stiffness = _scaled(robot, n, F_ref, g, D, dtype, device)
    problem = RodProblem(
        formulation=formulation,
        n=n,
        stiffness=stiffness,
        gravity_forces=gravity_forces,
        target=(P - base) / L,
        rest_curvature=None if rest is None else rest * L,
    )
    warm = _warm_multipliers(init, cyl, B, n, F_ref)
    if warm is not None:
        # A previous contact solution: start the contact loop from it, in contact, instead of
        # from a free solution that passes through the obstacle. Samples that do not converge
        # this way are solved again cold (free solve, then Table 2's loop), unless
        # config.contact.cold_restart is False.
        start = LMResult(
            State(q, y),
            _not_converged(B, device),
            torch.zeros_like(P[:, 0], dtype=torch.long),
            torch.full_like(P[:, 0], float("inf")),
        )
        # The network's guess is no contact equilibrium (its shape may lie deep inside a cylinder):
        # Table 2's soft ρ⁽⁰⁾, not warm_rho, which assumes the multipliers of a solution (measured
        # 2026-12-15, docs/data.md: 51.0 instead of 55.7 mean LM iterations).
        loop = dataclasses.replace(config.contact, warm_rho=config.contact.rho) if predicted else config.contact
        contact = solve_contact(problem, start, cyl, config, loop, feasible, L, multipliers=warm)
        result = contact.result
        result.status[~feasible] = int(Status.INFEASIBLE)
        sol = _finish(robot, problem, result, base, F_ref, P, None, t0, contact)
        redo = (feasible & ~sol.converged).nonzero().squeeze(1)
        if redo.numel() and config.contact.cold_restart:
            cold = solve(
                robot,
                P[redo],
                n,
                cyl_mm.index(redo),
                "auto",
                formulation,
                config,
                None if rest is None else rest[redo],
                _stabilise=False,
            )
            _replace_rows(sol, redo, cold)
        if _stabilise and formulation == "kkt":
            _stabilise_inverse(robot, P, n, cyl_mm, cyl, config, rest, sol, problem, F_ref)
        sol.seconds = time.perf_counter() - t0
        return sol
    near = isinstance(init, Solution) or (isinstance(init, str) and init == "learned")  # a start near the answer
    start_config = config.for_warm_start() if near else config
    result = levenberg_marquardt(problem, State(q, y), start_config, active=feasible)
    if formulation == "kkt" and config.continuation:
        _ray_continuation(problem, result, qb, config)
    contact = None
    if cyl is not None:  # Table 2: the free solution first, then the interference loop
        contact = solve_contact(problem, result, cyl, config, config.contact, feasible, L)
        result = contact.result
    result.status[~feasible] = int(Status.INFEASIBLE)
    sol = _finish(robot, problem, result, base, F_ref, P, None, t0, contact)
    if cyl is not None and _fallback:
        # The few contact solves that fail are tried again: first the loop goes on for another
        # max_outer iterations from where it stopped (its shape and multipliers, ρ = warm_rho),
        # then with inner solves to full tolerance where they were inexact, then with Table 1's
        # μI damping instead of the Marquardt scaling (each setting solves some that the other
        # does not).
        retries = [dict(cold_restart=False)] if config.contact.resume else []
        if config.contact.inner_tol_factor > 0:
            retries.append(dict(inner_tol_factor=0.0))
        if config.contact.marquardt and config.contact.damping_retry:
            retries.append(dict(inner_tol_factor=0.0, marquardt=False))
        for change in retries:
            redo = (feasible & ~sol.converged).nonzero().squeeze(1)
            if not redo.numel():
                break
            resume = "cold_restart" in change  # a warm start from the failed attempt itself
            again = solve(
                robot,
                P[redo],
                n,
                cyl_mm.index(redo),
                sol.index(redo) if resume else None,
                formulation,
                dataclasses.replace(config, contact=dataclasses.replace(config.contact, **change)),
                None if rest is None else rest[redo],
                _fallback=False,
                _stabilise=False,
            )
            ok = again.converged
            _replace_rows(sol, redo[ok], again.index(ok))
            sol.iterations[redo[~ok]] += again.iterations[~ok]
        if config.continuation:
            _contact_ray_continuation(robot, P, n, cyl_mm, formulation, config, rest, sol, feasible, base)
    if _stabilise and formulation == "kkt":
        _stabilise_inverse(robot, P, n, cyl_mm, cyl, config, rest, sol, problem, F_ref)
    sol.seconds = time.perf_counter() - t0
    return sol


PUSH_STEPS = (0.05, 0.3)  # rad: largest element rotation of the pushes off an inverse saddle


def energy(robot: Robot, sol: Solution, rest_curvature: Tensor | None = None) -> Tensor:
    """(B,) elastic energy plus the weight's potential of the shapes of ``sol``, N·mm (no tip load)."""
    q = sol.quaternions
    n = q.shape[1] - 1
    _, _, g, D = _robot_tensors(robot, q.dtype, q.device)
    W = rod.element_forces(n, robot.weight_per_length, robot.length, g, q.new_zeros(1, 3))
    lr = robot.length / n
    return rod.elastic_energy(q, lr, D, rest_curvature) + rod.potential(q, lr, W)


def _stability_of(problem, sol: Solution, F_ref: Tensor, cyl, config: LMConfig, idx: Tensor):
    """(B',) stability of rows ``idx`` of ``sol``, and the (Jd, Ju, Border) of the test."""
    sub = problem.index(idx)
    y_tip = (
        (-sol.tip_force[idx] / F_ref[idx, None])
        if problem.formulation == "kkt"
        else sol.tip_force.new_zeros(idx.numel(), 0)
    )
    lam = sol.contact_multipliers[idx] / F_ref[idx, None, None] if cyl is not None else None
    ftol = effective_force_tol(config.contact, sol.positions.dtype)
    slots, state, tang, radius = stability.with_contacts(sub, sol.quaternions[idx], y_tip, lam, _rows(cyl, idx), ftol)
    compiled = config.kernels and kernels.ENABLED
    Jd, Ju, b = stability.border(slots, state, tang, radius, use_kernels=compiled)
    if compiled and state.q.device.type == "cpu":
        ok = kernels.restricted_positive_definite(Jd, Ju, b.C, b.E).to(state.q.device)
    else:
        ok = stability.inertia_test(Jd, Ju, b)
    return ok, (Jd, Ju, b), state


FINE_MESH_OUTER = 3  # × max_outer for the contact loop started from the finer mesh's answer


def _from_finer_mesh(robot, P, n, cyl_mm, config, rest) -> tuple[Solution, Tensor]:
    """Solve on 2n elements, then on n from that answer (every other node; the fine node and
    segment multipliers gathered on the coarse candidates), in contact: (Solution, iterations)."""
    fine = solve(robot, P, 2 * n, cyl_mm, None, "kkt", config, None if rest is None else rest.repeat_interleave(2, 1),
                 _stabilise=False)  # fmt: skip
    lam = fine.contact_multipliers  # (B, K, 4n): fine nodes 1..2n, then fine segments 0..2n−1
    nodes, segs = lam[..., : 2 * n], lam[..., 2 * n :]
    coarse = torch.cat((nodes[..., 1::2], nodes[..., 0::2] + segs[..., 0::2] + segs[..., 1::2]), -1)
    init = dataclasses.replace(
        fine, quaternions=fine.quaternions[:, ::2], positions=fine.positions[:, ::2], contact_multipliers=coarse
    )
    loop = dataclasses.replace(config.contact, max_outer=FINE_MESH_OUTER * config.contact.max_outer, cold_restart=False)
    sol = solve(robot, P, n, cyl_mm, init, "kkt", dataclasses.replace(config, contact=loop), rest, _stabilise=False)
    return sol, fine.iterations + sol.iterations


def _rows(cyl, idx):
    return None if cyl is None else cyl.index(idx)


def _stabilise_inverse(robot, P, n, cyl_mm, cyl, config, rest, sol: Solution, problem, F_ref) -> None:
    """Every CONVERGED inverse answer must be a stable equilibrium (in place; issue #23).

    The restricted Hessian test of :mod:`torchcont.stability` runs on every converged sample (the
    tip constraint and the contacts that carry force). A sample that fails is solved again from
    other starts, and the stable converged answer of lowest energy replaces it: for a robot with
    weight, from the hanging-chain start (a heavy robot's straight start often ends on a folded
    equilibrium); then pushed along the eigenvector of its most negative restricted eigenvalue,
    both ways, by ``PUSH_STEPS`` (largest element rotation), until every sample has a stable
    answer; then, with obstacles, from the answer on a mesh twice as fine (:func:`_from_finer_mesh`). Where none is
    found (or ``config.continuation`` is 0: no re-solves) the sample is Status.UNSTABLE.
    """
    conv = sol.converged.nonzero().squeeze(1)
    if not conv.numel():
        return
    ok, blocks, _ = _stability_of(problem, sol, F_ref, cyl, config, conv)
    bad = conv[~ok]
    if not bad.numel():
        return
    sel = (~ok).nonzero().squeeze(1)
    Jd, Ju, b = blocks
    low, vec = stability.lowest_mode(Jd[sel], Ju[sel], stability.Border(b.C[sel], b.E[sel]))
    saddle = low < -stability.SADDLE_TOL
    bad, vec = bad[saddle], vec[saddle]
    if not bad.numel():  # the O(n) test was inconclusive (a singular pivot), the dense one is not
        return
    B = bad.numel()
    found = torch.zeros(B, dtype=torch.bool, device=P.device)
    if config.continuation:
        sub = problem.index(bad)
        cyl_b = _rows(cyl, bad)
        rest_b = None if rest is None else rest[bad]
        best = sol.index(bad)
        best_e = torch.full((B,), float("inf"), dtype=P.dtype, device=P.device)
        spent = torch.zeros_like(sol.iterations[bad])

        def offer(rows: Tensor, again: Solution, used: Tensor) -> None:
            """Keep the answers of ``again`` (for local rows ``rows``) that are stable and lower."""
            spent[rows] += used
            conv2 = again.converged.nonzero().squeeze(1)
            if not conv2.numel():
                return
            good = torch.zeros_like(rows, dtype=torch.bool)
            good[conv2] = _stability_of(sub.index(rows), again, F_ref[bad[rows]], _rows(cyl_b, rows), config, conv2)[0]
            e = energy(robot, again, None if rest_b is None else rest_b[rows])
            better = good & (e < best_e[rows])
            if bool(better.any()):
                _replace_rows(best, rows[better], again.index(better))
                best_e[rows[better]] = e[better]
                found[rows[better]] = True

        def obstacles(rows: Tensor):
            return cyl_mm.index(bad[rows]) if cyl_mm is not None else ()

        everyone = torch.arange(B, device=P.device)
        if robot.weight_per_length > 0 and rest_b is None:
            # a heavy robot's straight start can end on a folded equilibrium: the hanging-chain start
            again = solve(robot, P[bad], n, obstacles(everyone), "catenary", "kkt", config, None, _stabilise=False)
            offer(everyone, again, again.iterations)
        st = State(sol.quaternions[bad], sub.target.new_zeros(B, 3))
        unit = vec / vec.norm(dim=-1).amax(1).clamp_min(1e-300)[:, None, None]
        ones = torch.ones(B, dtype=P.dtype, device=P.device)
        for step in PUSH_STEPS:
            for sign in (1.0, -1.0):
                left = (~found).nonzero().squeeze(1)
                if not left.numel():
                    break
                pushed = sub.index(left).retract(st.index(left), sign * step * unit[left], st.y[left], ones[left]).q
                start = dataclasses.replace(sol.index(bad[left]), quaternions=pushed)  # tip force, contacts kept
                rest_l = None if rest_b is None else rest_b[left]
                again = solve(robot, P[bad[left]], n, obstacles(left), start, "kkt", config, rest_l, _stabilise=False)
                offer(left, again, again.iterations)
        left = (~found).nonzero().squeeze(1)
        if left.numel() and cyl_mm is not None:
            # the stable answer may wrap a cylinder that no push reaches: from a finer mesh, in contact
            rest_l = None if rest_b is None else rest_b[left]
            again, used = _from_finer_mesh(robot, P[bad[left]], n, obstacles(left), config, rest_l)
            offer(left, again, used)
        total = sol.iterations[bad] + spent
        fi = found.nonzero().squeeze(1)
        if fi.numel():
            _replace_rows(sol, bad[fi], best.index(fi))
        sol.iterations[bad] = total
    sol.status[bad[~found]] = int(Status.UNSTABLE)


# Intermediate stages of the contact ray continuation stop at these tolerances (scaled residual;
# penetration and gap in mm); the last stage uses the caller's.
CONTACT_STAGE_TOL = 1e-6
CONTACT_STAGE_MM = 0.1
CONTACT_STAGE_BUDGET = dict(max_outer=6, inner_max_iterations=20)


def _contact_ray_continuation(robot, P, n, cyl_mm, formulation, config, rest, sol, feasible, base) -> None:
    """Re-solve the obstacle samples that still fail along their target's ray (in place).

    The contact loop starts from the free solution, which for some targets passes deep through an
    obstacle with the target right behind it (the backbone has to wrap around the cylinder); there
    the loop can stall far from any solution. Like :func:`_ray_continuation` of free solves, the
    fallback first puts the tip at 0.97·L along the target's direction (a taut shape, usually clear
    of the obstacles or barely touching them), then pays out slack in ``config.continuation − 1``
    stages to the target itself, each stage warm-started in contact from the previous one (a
    quasi-static path). Intermediate stages stop at loose tolerances; the last one is the caller's.
    Rows that converge replace the failed ones; the iterations of every stage count.
    """
    redo = (feasible & ~sol.converged).nonzero().squeeze(1)
    if not redo.numel():
        return
    rel = P[redo] - base
    dist = rel.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    start = dist.clamp_min(0.97 * robot.length)
    K = config.continuation
    fracs = [1.0] if K == 1 else [k / (K - 1) for k in range(K)]
    cyl = cyl_mm.index(redo)
    rest_r = None if rest is None else rest[redo]
    prev, spent = "auto", torch.zeros_like(sol.iterations[redo])
    for i, f in enumerate(fracs):
        last = i == len(fracs) - 1
        mm = {} if last else dict(penetration_tol=CONTACT_STAGE_MM, gap_tol=CONTACT_STAGE_MM, **CONTACT_STAGE_BUDGET)
        cfg = dataclasses.replace(
            config,
            continuation=0,
            tol=config.tol if last else max(CONTACT_STAGE_TOL, config.tolerance(P.dtype)),
            contact=dataclasses.replace(config.contact, cold_restart=i == 0, **mm),
        )
        target = base + rel / dist * (start + (dist - start) * f)
        prev = solve(robot, target, n, cyl, prev, formulation, cfg, rest_r, _fallback=False, _stabilise=False)
        spent += prev.iterations
    ok = prev.converged
    earlier = spent - prev.iterations  # the stages before the last
    _replace_rows(sol, redo[ok], prev.index(ok))
    sol.iterations[redo[ok]] += earlier[ok]
    sol.iterations[redo[~ok]] += spent[~ok]


def _not_converged(B: int, device) -> Tensor:
    return torch.full((B,), int(Status.MAX_ITERATIONS), dtype=torch.long, device=device)


def _warm_multipliers(init: Any, cyl: Cylinders | None, B: int, n: int, F_ref: Tensor) -> Tensor | None:
    """λ (B, K, 2n) in units of F_ref from a Solution of a contact solve with the same obstacles, or None."""
    if cyl is None or not isinstance(init, Solution):
        return None
    lam = init.contact_multipliers
    if lam.shape[1:] != (cyl.count, 2 * n) or lam.shape[0] not in (1, B):
        return None
    return lam.to(F_ref.dtype).expand(B, -1, -1) / F_ref[:, None, None]


def _replace_rows(sol: Solution, idx: Tensor, part: Solution) -> None:
    """Write the samples of ``part`` (a re-solve) into rows ``idx`` of ``sol`` (in place); the
    iterations of both attempts add up, so that ``iterations`` counts all the work done."""
    spent = sol.iterations[idx].clone()
    for f in dataclasses.fields(Solution):
        v = getattr(sol, f.name)
        if isinstance(v, Tensor):
            v[idx] = getattr(part, f.name).to(v.dtype)
    sol.iterations[idx] += spent


MODELS = ("vc", "pcc", "cosserat")


def _baseline(model, robot, targets, n_elements, obstacles, init, formulation, config, rest_curvature) -> Solution:
    """``solve(..., model="pcc"|"cosserat")``: the baselines of Sect. 3 behind the same call."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    has_obstacles = isinstance(obstacles, (Cylinder, Cylinders)) or bool(tuple(obstacles or ()))
    unsupported = {
        "obstacles": has_obstacles,
        "formulation": formulation != "kkt",
        "config": config is not None,
        "rest_curvature": rest_curvature is not None,
    }
    bad = [k for k, v in unsupported.items() if v]
    if bad:
        raise ValueError(f"model={model!r} does not take {', '.join(bad)}; those apply to the VC model only")
    from .baselines import cosserat, pcc

    if model == "pcc":
        return pcc.solve(robot, targets, n_elements, init=init)
    return cosserat.solve(robot, targets, n_elements, init="vc" if init is None else init)


def _ray_continuation(problem: RodProblem, result, qb: Tensor, config: LMConfig) -> None:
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
    _run_stages(result, idx, stages, state, config)


@_without_autograd
def equilibrium(
    robot: Robot,
    tip_force: ArrayLike | None = None,
    tip_moment: ArrayLike | None = None,
    rest_curvature: ArrayLike | None = None,
    n_elements: int = 20,
    obstacles: Sequence = (),
    init: Any = None,
    config: LMConfig | None = None,
) -> Solution:
    """Forward model: the equilibrium shape under gravity and the given loads (Eq. 31).

    Args:
        robot: robot parameters.
        tip_force: (B, 3) or (3,) external force on the tip, N, world frame.
        tip_moment: (B, 3) or (3,) external moment on the tip, N·mm, world frame (fixed direction).
        rest_curvature: (B, n, 3) or (n, 3) rest curvature ω0 per element, 1/mm (actuation).
        n_elements, obstacles, init, config: as in :func:`solve`. With obstacles the batch size is
            also that of a per-sample :class:`~torchcont.Cylinders`; a base inside an obstacle is
            INFEASIBLE. (The contact loop solves the equilibrium equations by least squares, so,
            unlike the free forward model, it does not select the stable branch by energy.)

    Returns:
        :class:`Solution` with B = the batch size of the loads (1 if none is batched).

    Example:
        >>> import torchcont as tc
        >>> robot = tc.Robot(weight_per_length=0.0, base_quaternion=(1, 0, 0, 0))
        >>> sol = tc.equilibrium(robot, tip_moment=[0.0, robot.EI * 1e-3, 0.0])  # κ = 1e-3 /mm
        >>> bool(sol.converged.all())
        True
    """
    t0 = time.perf_counter()
    config = _check_common(robot, n_elements, obstacles, config)
    n = int(n_elements)
    given = [x for x in (tip_force, tip_moment, rest_curvature, init) if isinstance(x, Tensor)]
    dtype = given[0].dtype if given else torch.float64
    device = given[0].device if given else torch.device("cpu")
    f = tau = rest = None
    if tip_force is not None:
        f = _check_batch(_as_tensor(tip_force, "tip_force", dtype, device), "tip_force", (3,), None)
    if tip_moment is not None:
        tau = _check_batch(_as_tensor(tip_moment, "tip_moment", dtype, device), "tip_moment", (3,), None)
    if rest_curvature is not None:
        rest = _check_batch(_as_tensor(rest_curvature, "rest_curvature", dtype, device), "rest_curvature", (n, 3), None)
    for name, t in (("tip_force", f), ("tip_moment", tau), ("rest_curvature", rest)):
        if t is not None and t.shape[0] == 0:
            raise ValueError(f"{name} must have at least one row, got shape {tuple(t.shape)}")
    if isinstance(obstacles, Cylinders) and obstacles.batch == 0:
        raise ValueError(
            f"obstacles must have at least one sample, got radius of shape {tuple(obstacles.radius.shape)}"
        )
    sizes = {t.shape[0] for t in (f, tau, rest) if t is not None} - {1}
    if isinstance(obstacles, Cylinders) and obstacles.batch != 1:
        sizes.add(obstacles.batch)
    if len(sizes) > 1:
        raise ValueError(
            f"tip_force, tip_moment, rest_curvature and obstacles have incompatible batch sizes {sorted(sizes)}"
        )
    B = sizes.pop() if sizes else 1
    f = (f if f is not None else torch.zeros(1, 3, dtype=dtype, device=device)).expand(B, 3)
    tau = (tau if tau is not None else torch.zeros(1, 3, dtype=dtype, device=device)).expand(B, 3)
    if rest is not None:
        rest = rest.expand(B, n, 3)
    base, qb, g, D = _robot_tensors(robot, dtype, device)
    cyl = _obstacles(robot, obstacles, B, base)
    if init is None or (isinstance(init, str) and init == "straight"):
        q = initial.straight(robot, B, n, dtype, device)
    elif isinstance(init, str):
        raise ValueError(f"init of equilibrium must be None, 'straight', a Solution or a tensor, got {init!r}")
    else:
        q = _initial_quaternions(init, B, n, qb, dtype, device)
    L = robot.length
    F_ref = robot.EI / L**2 + robot.weight_per_length * L + f.norm(dim=-1) + tau.norm(dim=-1) / L
    if rest is not None:
        F_ref = F_ref + robot.EI * rest.norm(dim=-1).amax(-1) / L
    gravity_forces, stiffness = _scaled(robot, n, F_ref, g, D, dtype, device)
    problem = RodProblem(
        formulation="forward",
        n=n,
        stiffness=stiffness,
        gravity_forces=gravity_forces,
        tip_force=f / F_ref[:, None],
        tip_moment=tau / (F_ref[:, None] * L),
        rest_curvature=None if rest is None else rest * L,
    )
    feasible = torch.ones(B, dtype=torch.bool, device=device)
    if cyl is not None:
        feasible &= ~_inside(cyl, torch.zeros(B, 3, dtype=dtype, device=device))
    warm = _warm_multipliers(init, cyl, B, n, F_ref)
    if warm is not None:  # start in contact from a previous contact solution (see solve)
        start = LMResult(
            State(q, q.new_zeros(B, 0)),
            _not_converged(B, device),
            torch.zeros_like(f[:, 0], dtype=torch.long),
            torch.full_like(f[:, 0], float("inf")),
        )
        contact = solve_contact(problem, start, cyl, config, config.contact, feasible, L, multipliers=warm)
        contact.result.status[~feasible] = int(Status.INFEASIBLE)
        sol = _finish(robot, problem, contact.result, base, F_ref, None, f, t0, contact)
        redo = (feasible & ~sol.converged).nonzero().squeeze(1)
        if redo.numel() and config.contact.cold_restart:
            cold = equilibrium(
                robot,
                f[redo],
                tau[redo],
                None if rest is None else rest[redo],
                n,
                as_cylinders(obstacles, B, dtype, device).index(redo),
                None,
                config,
            )
            _replace_rows(sol, redo, cold)
        if problem.conservative:
            _mark_unstable(problem, sol, F_ref, cyl, config)
        sol.seconds = time.perf_counter() - t0
        return sol
    result = levenberg_marquardt(problem, State(q, q.new_zeros(B, 0)), config, active=feasible)
    if config.continuation:
        _load_ramp(problem, result, qb, config)
    if problem.conservative:
        _leave_saddles(problem, result, config, SADDLE_TRIES if config.continuation else 0)
    contact = None
    if cyl is not None:
        contact = solve_contact(problem, result, cyl, config, config.contact, feasible, L)
        result = contact.result
    result.status[~feasible] = int(Status.INFEASIBLE)
    sol = _finish(robot, problem, result, base, F_ref, None, f, t0, contact)
    if cyl is not None and problem.conservative:
        _mark_unstable(problem, sol, F_ref, cyl, config)
    return sol


def _mark_unstable(problem, sol: Solution, F_ref: Tensor, cyl, config: LMConfig) -> None:
    """Converged forward contact answers that fail the stability test (confirmed densely) are
    Status.UNSTABLE (in place): the contact loop solves the equilibrium equations by least
    squares, so it may land on an unstable equilibrium; there is no push off it here."""
    conv = sol.converged.nonzero().squeeze(1)
    if not conv.numel():
        return
    ok, (Jd, Ju, b), _ = _stability_of(problem, sol, F_ref, cyl, config, conv)
    sel = (~ok).nonzero().squeeze(1)
    if not sel.numel():
        return
    low, _ = stability.lowest_mode(Jd[sel], Ju[sel], stability.Border(b.C[sel], b.E[sel]))
    sol.status[conv[sel[low < -stability.SADDLE_TOL]]] = int(Status.UNSTABLE)


SADDLE_TOL = 1e-9  # smallest Hessian eigenvalue below −this × the largest: not a minimum
SADDLE_STEP = 0.05  # rad: largest element rotation of the push off a saddle
SADDLE_TRIES = 3
SADDLE_ITERATIONS = 300  # LM iterations of each descent from a saddle


def _leave_saddles(problem: RodProblem, result, config: LMConfig, tries: int = SADDLE_TRIES) -> None:
    """Second-order check of converged energy-mode solves (in place): a saddle is left downhill.

    A gradient that vanishes is not yet a stable equilibrium: a straight rod under an axial
    compressive tip force is an equilibrium with zero gradient, and the straight start of the
    load ramp lands exactly on it. Where the Hessian of the energy (the symmetric Jacobian of the
    conservative forward problem) has an eigenvalue below −``SADDLE_TOL`` × its largest, the
    shape is pushed along that eigenvector (largest element rotation ``SADDLE_STEP``) and solved
    again (up to ``SADDLE_ITERATIONS`` LM iterations), up to ``SADDLE_TRIES`` times; a push is kept
    only where it converges to a lower energy. Part of the fallbacks: ``config.continuation = 0``
    turns the pushes off (``tries`` = 0). Samples that stay on a saddle are Status.UNSTABLE.
    """
    # the way down from a saddle can be long (a column folding over): a patient stall test
    descent = dataclasses.replace(
        config,
        max_iterations=max(config.max_iterations, SADDLE_ITERATIONS),
        stall_iterations=max(config.stall_iterations, SADDLE_ITERATIONS),
    )
    for attempt in range(tries + 1):
        conv = (result.status == int(Status.CONVERGED)).nonzero().squeeze(1)
        if not conv.numel():
            return
        # a block Cholesky (O(n)) clears the minima; the dense eigensolver sees only the rest
        sub, state = problem.index(conv), result.state.index(conv)
        if kernels.applies(sub, state, config):
            Jd, Ju = kernels.evaluate(sub, state)[2:4]
            suspect = ~kernels.positive_definite(Jd, Ju).to(conv.device)
        else:
            _, _, J = sub.evaluate(state)
            _, suspect = banded.block_tridiagonal_solve(J.Jd, J.Ju, J.Jd.new_zeros(*J.Jd.shape[:3], 1), require_pd=True)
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
        res = levenberg_marquardt(s_sub, pushed, descent)
        better = (res.status == int(Status.CONVERGED)) & (s_sub.energy(res.state) < e0)
        keep = conv[si[better]]
        result.state.q[keep] = res.state.q[better]
        result.residual[keep] = res.residual[better]
        result.iterations[conv[si]] += res.iterations
        if not bool(better.any()):
            result.status[conv[si]] = int(Status.UNSTABLE)
            return


def _load_ramp(problem: RodProblem, result, qb: Tensor, config: LMConfig) -> None:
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

    _run_stages(result, idx, [stage(k) for k in range(1, K + 1)], state, config)


def _to_redo(result) -> Tensor:
    redo = (result.status == int(Status.STALLED)) | (result.status == int(Status.MAX_ITERATIONS))
    return redo.nonzero().squeeze(1)


def _run_stages(result, idx: Tensor, stages: list, state: State, config: LMConfig) -> None:
    """Solve ``stages`` in order (loose tolerance but the last), write back the samples that converge."""
    iters = torch.zeros_like(idx)
    ok = torch.ones_like(idx, dtype=torch.bool)
    for k, stage in enumerate(stages):
        last = k == len(stages) - 1
        res = levenberg_marquardt(stage, state, config, active=ok, tol=None if last else 1e-3)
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
