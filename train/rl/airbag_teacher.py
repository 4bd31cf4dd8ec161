"""The teacher of the AirbagReach policy: tip feedback through the model's Jacobian (damped least squares).

:class:`TipFeedback` acts on a :class:`torchcont.envs.airbag_reach.AirbagCore` (N envs): each step
changes the airbag lengths by Δℓ = gain·Jᵀ(JJᵀ + λ²I)⁻¹e for the tip error e = goal − tip, with
J = ∂tip/∂ℓ (3 × 30) of the forward model with contact at the current shape (implicit
differentiation, ``torchcont.solver.implicit``; the active contact set held, so the tip slides
along a cylinder it touches), scaled down as a whole to the ±``max_delta_mm`` step.

It is a function of the state (goal, obstacles, lengths, shape), so DAgger can label the states a
student visits, and it acts on the tip error alone, so the student is a closed-loop controller that
corrects a model that is not the robot (benchmarks/closed_loop.py). Measured against the
model-based plan (inverse model → gravity-compensated lengths, approached at full rate) and against
that plan followed by this feedback within 60 mm of the goal: on 128 validation episodes with 0–3
cylinders (seed 2000) this alone reached 86.7 % (77.4 % of the blocked ones), the plan 76.6 %
(56.6 %), the plan then feedback 82.0 % (64.2 %); train/rl/README.md.
"""

from __future__ import annotations

import numpy as np
import torch

import torchcont as tc
from torchcont.actuation import geometry as airbags


class TipFeedback:
    """AirbagReach teacher: a damped least-squares step of the 30 lengths for the tip error.

    Args:
        damping_mm: λ, mm of tip motion per mm of airbag length (larger: smaller steps near
            singular shapes, such as the straight start).
        gain: fraction of the least-squares step taken.
    """

    name = "tip-feedback"

    def __init__(self, damping_mm: float = 5.0, gain: float = 1.0) -> None:
        if not damping_mm > 0:
            raise ValueError(f"damping_mm must be > 0, got {damping_mm!r}")
        if not 0 < gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {gain!r}")
        self.damping, self.gain = float(damping_mm), float(gain)

    def jacobian(self, core) -> torch.Tensor:
        """(N, 3, 30) ∂tip/∂ℓ at the current lengths and shape (contact set held), mm/mm."""
        lengths = core.lengths.detach().clone().requires_grad_(True)
        rest = airbags.rest_curvature(core.robot, lengths, core.n, core.geometry)
        sol = tc.equilibrium(
            core.robot,
            rest_curvature=rest,
            n_elements=core.n,
            obstacles=core.cylinders(),
            init=core.sol,
            config=core.step_config,
            backend=core.backend,
        )
        rows = [torch.autograd.grad(sol.tip[:, k].sum(), lengths, retain_graph=k < 2)[0] for k in range(3)]
        J = torch.stack(rows, dim=1)
        return torch.where(torch.isfinite(J), J, torch.zeros_like(J))

    def label(self, core) -> np.ndarray:
        """The teacher's action (N, 30) in [−1, 1] at the core's state (deterministic)."""
        J = self.jacobian(core)
        e = (core.goal - core.sol.tip)[:, :, None]  # (N, 3, 1), mm
        eye = torch.eye(3, dtype=J.dtype, device=J.device)
        y = torch.linalg.solve(J @ J.transpose(1, 2) + self.damping**2 * eye, e)
        a = self.gain * (J.transpose(1, 2) @ y)[:, :, 0] / core.max_delta  # (N, 30), units of max_delta_mm
        return (a / a.abs().amax(1, keepdim=True).clamp_min(1.0)).cpu().numpy()

    def __call__(self, core, obs: np.ndarray) -> np.ndarray:
        return self.label(core)
