"""Shared input checks and small helpers of the baseline models (PCC, Cosserat rod)."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import torch
from torch import Tensor

from ..model.robot import Robot
from ..solver.inputs import as_tensor, check_batch, check_common
from ..solver.result import Solution
from ..solver.status import Status


def check_targets(robot: Robot, targets: Any, n_elements: Any) -> Tensor:
    """Validate like :func:`torchcont.solve`: (B, 3) or (3,), finite, float32/64; device follows the input.

    Returns:
        (B, 3) tensor (float64 unless a float32 tensor came in).
    """
    check_common(robot, n_elements, (), None)
    device = targets.device if isinstance(targets, Tensor) else None
    P = check_batch(as_tensor(targets, "targets", device=device), "targets", (3,), None)
    if P.shape[0] == 0:
        raise ValueError("targets must have at least one row, got shape (0, 3)")
    return P


def robot_tensors(robot: Robot, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """(base position (3,), base quaternion (4,), unit gravity (3,))."""
    base = torch.tensor(robot.base_position, dtype=dtype, device=device)
    qb = torch.tensor(robot.base_quaternion, dtype=dtype, device=device)
    g = torch.tensor(robot.gravity, dtype=dtype, device=device)
    return base, qb, g


def default_tol(dtype: torch.dtype) -> float:
    """Convergence threshold on the ∞-norm of a scaled residual."""
    return 1e-10 if dtype == torch.float64 else 1e-5


def reachable(robot: Robot, P: Tensor, base: Tensor) -> Tensor:
    """(B,) bool: |P − base| ≤ L (targets beyond are ``Status.INFEASIBLE``)."""
    return (P - base).norm(dim=-1) <= robot.length


def make_solution(
    positions: Tensor,
    quaternions: Tensor,
    curvature: Tensor,
    formulation: str,
    t0: float,
    *,
    tip_force: Tensor | None = None,
    status: Tensor | None = None,
    iterations: Tensor | None = None,
    residual: Tensor | None = None,
    tip_error: Tensor | None = None,
) -> Solution:
    """A :class:`~torchcont.Solution` of a model without obstacles; missing fields get their neutral
    value (zero forces, CONVERGED, no contacts)."""
    B, n1, _ = positions.shape
    dt, dev = positions.dtype, positions.device
    zeros = torch.zeros(B, dtype=dt, device=dev)
    kw = dict(
        positions=positions,
        quaternions=quaternions,
        tip_force=torch.zeros(B, 3, dtype=dt, device=dev) if tip_force is None else tip_force,
        contact_forces=torch.zeros(B, n1, 3, dtype=dt, device=dev),
        status=torch.full((B,), int(Status.CONVERGED), dtype=torch.long, device=dev) if status is None else status,
        iterations=torch.zeros(B, dtype=torch.long, device=dev) if iterations is None else iterations,
        residual=zeros if residual is None else residual,
        tip_error=zeros.clone() if tip_error is None else tip_error,
        curvature=curvature,
        formulation=formulation,
        seconds=time.perf_counter() - t0,
    )
    # fields of the obstacle feature (no contact in these models)
    neutral = {
        "contacts": lambda: torch.zeros(B, n1, 0, dtype=torch.bool, device=dev),
        "penetration": lambda: zeros.clone(),
        "outer_iterations": lambda: torch.zeros(B, dtype=torch.long, device=dev),
        "contact_multipliers": lambda: torch.zeros(B, 0, 2 * (n1 - 1), dtype=dt, device=dev),
    }
    for f in dataclasses.fields(Solution):
        if f.name not in kw and f.name in neutral:
            kw[f.name] = neutral[f.name]()
    return Solution(**kw)
