"""The teacher of the AirbagReach policy: the model-based plan, then tip feedback through the model's Jacobian.

:class:`PlanThenFeedback` acts on a :class:`torchcont.envs.airbag_reach.AirbagCore` (N envs):

* **plan** (far from the goal): the env's ``ModelBased`` baseline, replanned for every env whose
  goal changed (a reset): the inverse model with the episode's cylinders for the goal, mapped to
  gravity-compensated airbag lengths, approached at the largest allowed rate.
* **feedback** (within ``feedback_radius_mm`` of the goal, or where the inverse solve failed): a
  damped least-squares step of the lengths for the tip error e = goal − tip,
  Δℓ = gain·Jᵀ(JJᵀ + λ²I)⁻¹e, with J = ∂tip/∂ℓ (3 × 30) of the forward model with contact at the
  current shape (implicit differentiation, ``torchcont.solver.implicit``), scaled down as a whole
  to the ±``max_delta_mm`` step.

Both are functions of the state (goal, obstacles, lengths, shape), so DAgger can label the states a
student visits. Measured on 128 validation episodes (seed 2000, 0–3 cylinders): this teacher
reaches 82.0 %, the plan alone 76.6 %, the feedback alone everywhere 86.7 %; but the student of
the feedback alone (same DAgger schedule) reached 57.8 % against this one's 75.8 %, and did not do
better on a mismatched plant (train/rl/README.md), so this is the teacher of the shipped policy.
"""

from __future__ import annotations

import numpy as np
import torch

import torchcont as tc
from torchcont.actuation import geometry as airbags


class PlanThenFeedback:
    """AirbagReach teacher: model-based plan far from the goal, Jacobian tip feedback near it.

    Args:
        feedback_radius_mm: tip distance to the goal below which the feedback step acts, mm.
        damping_mm: λ of the damped least squares, mm of tip motion per mm of airbag length.
        gain: fraction of the least-squares step taken (< 1 against overshoot of the nonlinear model).
    """

    name = "plan-then-feedback"

    def __init__(self, feedback_radius_mm: float = 60.0, damping_mm: float = 2.0, gain: float = 0.7) -> None:
        if not feedback_radius_mm >= 0:
            raise ValueError(f"feedback_radius_mm must be ≥ 0, got {feedback_radius_mm!r}")
        if not damping_mm > 0:
            raise ValueError(f"damping_mm must be > 0, got {damping_mm!r}")
        if not 0 < gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {gain!r}")
        self.radius, self.damping, self.gain = float(feedback_radius_mm), float(damping_mm), float(gain)
        self.goal: torch.Tensor | None = None
        self.target: torch.Tensor | None = None
        self.planned: torch.Tensor | None = None

    def _replan(self, core) -> None:
        """Plan the envs whose goal changed since the last call (all on the first)."""
        if self.goal is None or self.goal.shape != core.goal.shape:
            self.goal = torch.full_like(core.goal, float("nan"))
            self.target = core.lengths.clone()
            self.planned = torch.zeros(core.N, dtype=torch.bool, device=core.device)
        new = (self.goal != core.goal).any(1)
        if not bool(new.any()):
            return
        idx = new.nonzero().squeeze(1)
        cyl = core.cylinders()
        sol = tc.solve(
            core.robot,
            core.goal[idx],
            core.n,
            obstacles=cyl.index(idx) if isinstance(cyl, tc.Cylinders) else cyl,
            config=core.lm_config,
            backend=core.backend,
        )
        al = airbags.airbag_lengths(core.robot, sol, core.geometry, mode="gravity_compensated", clip=True)
        self.target[idx] = torch.where(sol.converged[:, None], al.flat().to(self.target), core.lengths[idx])
        self.planned[idx] = sol.converged.to(self.planned.device)
        self.goal[idx] = core.goal[idx]

    def jacobian(self, core, idx: torch.Tensor) -> torch.Tensor:
        """(M, 3, 30) ∂tip/∂ℓ of the envs ``idx`` (M,) at their lengths and shape (contact set held), mm/mm."""
        lengths = core.lengths[idx].detach().clone().requires_grad_(True)
        rest = airbags.rest_curvature(core.robot, lengths, core.n, core.geometry)
        cyl = core.cylinders()
        sol = tc.equilibrium(
            core.robot,
            rest_curvature=rest,
            n_elements=core.n,
            obstacles=cyl.index(idx) if isinstance(cyl, tc.Cylinders) else cyl,
            init=core.sol.index(idx),
            config=core.step_config,
            backend=core.backend,
        )
        rows = [torch.autograd.grad(sol.tip[:, k].sum(), lengths, retain_graph=k < 2)[0] for k in range(3)]
        J = torch.stack(rows, dim=1)
        return torch.where(torch.isfinite(J), J, torch.zeros_like(J))

    def feedback(self, core, idx: torch.Tensor) -> torch.Tensor:
        """(M, 30) damped least-squares action of the envs ``idx`` for their tip error, in units of max_delta_mm."""
        J = self.jacobian(core, idx)
        e = (core.goal[idx] - core.sol.tip[idx])[:, :, None]  # (M, 3, 1), mm
        eye = torch.eye(3, dtype=J.dtype, device=J.device)
        y = torch.linalg.solve(J @ J.transpose(1, 2) + self.damping**2 * eye, e)
        dl = self.gain * (J.transpose(1, 2) @ y)[:, :, 0]  # (N, 30), mm
        a = dl / core.max_delta
        scale = a.abs().amax(1, keepdim=True).clamp_min(1.0)
        return a / scale

    def label(self, core) -> np.ndarray:
        """The teacher's action (N, 30) in [−1, 1] at the core's state (deterministic)."""
        self._replan(core)
        plan = ((self.target - core.lengths) / core.max_delta).clamp(-1.0, 1.0)
        near = (core.goal - core.sol.tip).norm(dim=-1) < self.radius
        use_feedback = near | ~self.planned
        a = plan.clone()
        if bool(use_feedback.any()):
            idx = use_feedback.nonzero().squeeze(1)
            a[idx] = self.feedback(core, idx).to(a)
        return a.cpu().numpy()

    def __call__(self, core, obs: np.ndarray) -> np.ndarray:
        return self.label(core)
