"""Input checks and the conversions between the public units (mm, N) and the solver's (L, F_ref)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..model import rod
from ..model.obstacles import Cylinders, as_cylinders, signed_distance
from ..model.robot import Robot
from .config import LMConfig
from .contact import ContactResult
from .lm import LMResult
from .residuals import RodProblem
from .result import Solution
from .status import Status

ArrayLike = Tensor | np.ndarray | Sequence


def as_tensor(x: Any, name: str, dtype=None, device=None) -> Tensor:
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
        arr = _numbers(x, name)
        t = torch.as_tensor(arr, dtype=dtype or torch.float64, device=device)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got NaN or inf")
    return t


def _numbers(x: Any, name: str) -> np.ndarray:
    """A float64 array of ``x``; strings ("300"), booleans, None and ragged nesting are refused, also
    inside lists (0-d tensors and arrays in a list are numbers)."""
    if not isinstance(x, np.ndarray):
        items = np.asarray(x, dtype=object)
        for v in items.flat:
            if isinstance(v, (list, tuple)):
                raise TypeError(f"{name} must be a rectangular array of numbers (rows of different lengths)")
            zero_d = isinstance(v, (np.ndarray, Tensor)) and v.ndim == 0 and v.dtype not in (np.bool_, torch.bool)
            if isinstance(v, (bool, np.bool_)) or not (isinstance(v, (int, float, np.number)) or zero_d):
                raise TypeError(f"{name} must hold numbers, got {type(v).__name__} {v!r:.30}")
        try:
            return np.array([float(v) for v in items.flat], dtype=np.float64).reshape(items.shape)
        except OverflowError:
            raise ValueError(f"{name} must be finite, got a number out of the float64 range") from None
    if x.dtype.kind not in "iuf":
        raise TypeError(f"{name} must hold numbers, got an array of {x.dtype}")
    return x.astype(np.float64)


def check_batch(t: Tensor, name: str, trailing: tuple, B: int | None) -> Tensor:
    """Accept (*trailing) or (B, *trailing); return (B or 1, *trailing)."""
    tail = "".join(f", {d}" for d in trailing)
    if tuple(t.shape) == trailing:
        t = t[None]
    if t.dim() != len(trailing) + 1 or tuple(t.shape[1:]) != trailing:
        raise ValueError(f"{name} must have shape (B{tail}), got {tuple(t.shape)}")
    if B is not None and t.shape[0] not in (1, B):
        raise ValueError(f"{name} has batch size {t.shape[0]}, expected {B}")
    return t


def check_common(robot: Robot, n_elements: Any, obstacles: Any, config: LMConfig | None) -> LMConfig:
    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be a torchcont.Robot, got {type(robot).__name__}")
    if isinstance(n_elements, bool) or not isinstance(n_elements, (int, np.integer)) or n_elements < 1:
        raise ValueError(f"n_elements must be an integer ≥ 1, got {n_elements!r}")
    if config is None:
        return LMConfig()
    if not isinstance(config, LMConfig):
        raise TypeError(f"config must be a torchcont.LMConfig, got {type(config).__name__}")
    return config


def robot_tensors(robot: Robot, dtype, device):
    base = torch.tensor(robot.base_position, dtype=dtype, device=device)
    qb = torch.tensor(robot.base_quaternion, dtype=dtype, device=device)
    g = torch.tensor(robot.gravity, dtype=dtype, device=device)
    D = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=dtype, device=device)
    return base, qb, g, D


def initial_quaternions(init: Any, B: int, n: int, qb: Tensor, dtype, device) -> Tensor:
    """Quaternions (B, n+1, 4) from a Solution or a tensor; q_0 set to the base."""
    if isinstance(init, Solution):
        init = init.quaternions
    q = check_batch(as_tensor(init, "init", dtype, device), "init", (n + 1, 4), B).expand(B, n + 1, 4)
    norm = q.norm(dim=-1, keepdim=True)
    if (norm < 1e-6).any():
        raise ValueError("init quaternions must be non-zero")
    q = q / norm
    q = q.clone()
    q[:, 0] = qb  # the base is clamped (its orientation is the robot's, not the guess's)
    return q


INITS = ("auto", "straight", "catenary", "learned")


def batch_slice(x: Any, sl: slice, B: int) -> Any:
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


def check_init(init: Any) -> None:
    if isinstance(init, str) and init not in INITS:
        raise ValueError(f"init must be one of {INITS}, a Solution or a (B, n+1, 4) tensor, got {init!r}")


def scaled_obstacles(robot: Robot, obstacles: Any, B: int, base: Tensor) -> Cylinders | None:
    """The obstacles relative to the base, in units of L, inflated by the robot's radius (seed note 5)."""
    cyl = as_cylinders(obstacles, B, base.dtype, base.device)
    if cyl is None:
        return None
    return cyl.scaled(base, robot.length, 0.5 * robot.diameter)


def inside(cyl: Cylinders, x: Tensor) -> Tensor:
    """(B,) bool: the point x (B, 3) (relative to the base, units of L) is inside an inflated obstacle."""
    phi, _ = signed_distance(cyl, x[:, None, :])
    return (phi < 0).flatten(1).any(1)


def scaled_loads(robot: Robot, n: int, F_ref: Tensor, g: Tensor, D: Tensor, dtype, device):
    L = robot.length
    W = rod.element_forces(n, robot.weight_per_length, L, g, torch.zeros(1, 3, dtype=dtype, device=device))
    gravity_forces = W / F_ref[:, None, None]  # (B, n, 3)
    stiffness = D[None] / (F_ref[:, None] * L * L)
    return gravity_forces, stiffness


def finish(
    robot: Robot,
    problem: RodProblem,
    result: LMResult,
    base: Tensor,
    F_ref: Tensor,
    targets: Tensor | None,
    tip_force: Tensor | None,
    t0: float,
    contact: ContactResult | None = None,
    positions=rod.positions,
) -> Solution:
    """The Solution (mm, N) of a non-dimensional result; ``t0``: the start of the solve (perf_counter);
    ``positions``: the backend's :func:`torchcont.model.rod.positions`."""
    L = robot.length
    n = problem.n
    q = result.state.q
    pos = positions(q, L / n, base)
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


def not_converged(B: int, device) -> Tensor:
    return torch.full((B,), int(Status.MAX_ITERATIONS), dtype=torch.long, device=device)


def warm_multipliers(init: Any, cyl: Cylinders | None, B: int, n: int, F_ref: Tensor) -> Tensor | None:
    """λ (B, K, 2n) in units of F_ref from a Solution of a contact solve with the same obstacles, or None."""
    if cyl is None or not isinstance(init, Solution):
        return None
    lam = init.contact_multipliers
    if lam.shape[1:] != (cyl.count, 2 * n) or lam.shape[0] not in (1, B):
        return None
    return lam.to(F_ref.dtype).expand(B, -1, -1) / F_ref[:, None, None]


def replace_rows(sol: Solution, idx: Tensor, part: Solution) -> None:
    """Write the samples of ``part`` (a re-solve) into rows ``idx`` of ``sol`` (in place); the
    iterations of both attempts add up, so that ``iterations`` counts all the work done."""
    spent = sol.iterations[idx].clone()
    for f in dataclasses.fields(Solution):
        v = getattr(sol, f.name)
        if isinstance(v, Tensor):
            v[idx] = getattr(part, f.name).to(v.dtype)
    sol.iterations[idx] += spent
