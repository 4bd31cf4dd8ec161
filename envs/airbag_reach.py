"""``TorchCont/AirbagReach-v0``: actuator-space reaching: change the 30 airbag lengths, run the forward model."""

from __future__ import annotations

import dataclasses
import math

import torch

import torchcont as tc
from torchcont.actuation import geometry as airbags
from torchcont.calibration.result import stand_in
from torchcont.warmstart import find_checkpoint, learned_forward_start

from ._core import BatchedCore, ObstacleSampling, RewardWeights, _index_copy, pad_contacts, robot_key
from ._gym import CoreEnv, core_kwargs

_BANKS: dict = {}


def default_robot() -> tc.Robot:
    """The stand-in robot file's robot (``torchcont/calibration/robot_standin.json``, not fitted):
    the paper's geometry and weight with EI = 1e6 N·mm², GJ = 8e5 N·mm².

    The paper's backbone alone (EI ≈ 11.9 N·mm², w·L³/EI ≈ 3.4e5) cannot hold any airbag shape
    against gravity (docs/actuation.md, seed note 7); the pressurised airbags and the net make the
    prototype much stiffer, by an amount the paper does not give. Pass the robot of your
    calibration instead: ``robot=torchcont.calibration.result.load_robot("calibration.json")``.
    """
    return stand_in()[0]


def goal_bank(
    robot: tc.Robot, n_elements: int, size: int = 512, seed: int = 2024, max_bend: float = 0.8
) -> tuple[tc.Solution, torch.Tensor]:
    """Reachable goal configurations of AirbagReach: forward solves (gravity, no obstacles) of random
    airbag lengths, cached per robot and n. CPU, float64.

    Each section's bending Θ has magnitude U(0, ``max_bend``) rad and a direction that drifts along
    the robot (random start, N(0, 0.3 rad) steps), mapped to lengths by Eq. G1 (inside the stroke
    for max_bend ≤ 2.7). Kept: converged solves whose tip is ≥ 100 mm from the straight start.
    The solves start from the learned forward start when a checkpoint matches the robot and n
    (:func:`forward_start`; the same answers in 3.8× fewer LM iterations for :func:`default_robot`).

    Returns:
        (Solution of the kept goals, their lengths (G, 30), mm).
    """
    key = (robot_key(robot), n_elements, size, seed, max_bend)
    if key not in _BANKS:
        lengths = goal_lengths(robot, size, seed, max_bend)
        rest = airbags.rest_curvature(robot, lengths, n_elements)
        sol = tc.equilibrium(robot, rest_curvature=rest, n_elements=n_elements, init=forward_start(robot, rest))
        f64 = dict(dtype=torch.float64)
        straight_tip = torch.tensor(robot.base_position, **f64) - robot.length * torch.tensor(robot.gravity, **f64)
        # (the straight start hangs along gravity for the default base orientation)
        far = (sol.tip - straight_tip).norm(dim=-1) >= 100.0
        keep = (sol.converged & far).nonzero().squeeze(1)
        if keep.numel() == 0:
            raise RuntimeError("no goal configuration converged; check the robot parameters")
        _BANKS[key] = (sol.index(keep), lengths.reshape(size, -1)[keep])
    return _BANKS[key]


def goal_lengths(robot: tc.Robot, size: int, seed: int, max_bend: float = 0.8) -> torch.Tensor:
    """Airbag lengths (size, n_sections, 3), mm, of the goal bank (:func:`goal_bank`), float64."""
    g = torch.Generator().manual_seed(seed)
    S = robot.n_sections
    mag = max_bend * torch.rand(size, S, 1, generator=g, dtype=torch.float64)
    ang = 2 * math.pi * torch.rand(size, 1, 1, generator=g, dtype=torch.float64)
    ang = ang + 0.3 * torch.randn(size, S, 1, generator=g, dtype=torch.float64).cumsum(1)
    theta = torch.cat([mag * torch.cos(ang), mag * torch.sin(ang), torch.zeros_like(mag)], -1)
    return airbags.lengths_from_bending(theta)


def forward_start(robot: tc.Robot, rest_curvature: torch.Tensor) -> torch.Tensor | None:
    """The start of a forward solve from rest: the learned forward warm start when a checkpoint for
    this robot and n exists (``checkpoints/warmstart_airbag_n20.pt`` for :func:`default_robot`), else
    None (the straight start). The step solves start from the previous step's solution instead."""
    n = rest_curvature.shape[1]
    try:
        find_checkpoint(robot, n, mode="forward")
    except ValueError:  # none for this robot and n (a damaged one still raises below)
        return None
    return learned_forward_start(robot, rest_curvature, n)


def straight_start(robot: tc.Robot, n_elements: int, geometry: airbags.AirbagGeometry) -> tc.Solution:
    """The equilibrium of neutral airbag lengths (straight sections) under gravity, one sample."""
    key = ("start", robot_key(robot), n_elements, dataclasses.astuple(geometry))
    if key not in _BANKS:
        L0 = torch.full((1, robot.n_sections, 3), geometry.neutral_length, dtype=torch.float64)
        sol = tc.equilibrium(
            robot, rest_curvature=airbags.rest_curvature(robot, L0, n_elements, geometry), n_elements=n_elements
        )
        if not bool(sol.converged[0]):
            raise RuntimeError("the straight start did not converge; check the robot parameters")
        _BANKS[key] = sol
    return _BANKS[key]


class AirbagCore(BatchedCore):
    """AirbagReach: the action changes the airbag lengths; the forward model with contact gives the shape."""

    def __init__(
        self,
        robot: tc.Robot | None = None,
        num_envs: int = 1,
        n_elements: int = 20,
        max_delta_mm: float = 2.0,
        max_episode_steps: int | None = 100,
        success_tolerance_mm: float = 10.0,
        progress_scale_mm: float = 30.0,
        obstacles: ObstacleSampling | None = None,
        rewards: RewardWeights | None = None,
        device: str | torch.device = "cpu",
        lm_config: tc.LMConfig | None = None,
        backend: str = "auto",
        goal_bank_size: int = 512,
    ) -> None:
        robot = robot or default_robot()
        if not max_delta_mm > 0:
            raise ValueError(f"max_delta_mm must be > 0, got {max_delta_mm!r}")
        super().__init__(
            robot,
            num_envs,
            n_elements,
            max_episode_steps,
            success_tolerance_mm,
            obstacles if obstacles is not None else ObstacleSampling(),
            rewards or RewardWeights(),
            progress_scale_mm=progress_scale_mm,
            device=device,
            lm_config=lm_config,
            backend=backend,
        )
        g = self.geometry
        worst = 2.0 / (3.0 * g.radial_offset) * (g.max_length - g.min_length) * 1.5  # largest |Θ| of the stroke
        if worst / (n_elements // robot.n_sections) > math.pi:
            raise ValueError(
                f"n_elements = {n_elements} lets the airbags bend an element by more than π; "
                f"use at least {2 * robot.n_sections}"
            )
        self.action_dim = 3 * robot.n_sections
        self.max_delta = float(max_delta_mm)
        start = straight_start(robot, n_elements, g)
        self._start = pad_contacts(start, self.K)
        sols, lengths = goal_bank(robot, n_elements, goal_bank_size)
        self._goal_positions = sols.positions
        self._goal_lengths = lengths
        self.goal_index = torch.zeros(self.N, dtype=torch.int64)

    def _draw_starts(self, M: int, gen: torch.Generator):
        rows = torch.zeros(M, dtype=torch.int64)
        lengths = torch.full((M, self.action_dim), self.geometry.neutral_length, dtype=torch.float64)
        return _index_copy(self._start, rows, torch.device("cpu")), lengths

    def _draw_goals(self, start: tc.Solution, gen: torch.Generator):
        rows = torch.randint(0, self._goal_positions.shape[0], (len(start),), generator=gen)
        self._last_goal_rows = rows
        pos = self._goal_positions[rows]
        mid = 0.5 * (pos[:, 1:] + pos[:, :-1])
        return pos[:, -1].clone(), torch.cat([pos, mid], dim=1)

    def reset_envs(self, mask, gen):
        super().reset_envs(mask, gen)
        if hasattr(self, "_last_goal_rows"):
            idx = torch.arange(self.N) if mask is None else mask.cpu().nonzero().squeeze(1)
            self.goal_index[idx] = self._last_goal_rows
            del self._last_goal_rows

    def _advance(self, a: torch.Tensor):
        g = self.geometry
        wanted = self.lengths + self.max_delta * a
        new_lengths = wanted.clamp(g.min_length, g.max_length)
        # infeasibility: mean overshoot past the stroke, in units of one full action step
        infeasible = (wanted - new_lengths).abs().mean(1) / self.max_delta
        rest = airbags.rest_curvature(self.robot, new_lengths, self.n, g)

        def solve(pick, config):
            cyl, init = pick(self.cylinders()), pick(self.sol)
            return tc.equilibrium(
                self.robot,
                rest_curvature=pick(rest),
                n_elements=self.n,
                obstacles=cyl,
                init=init,
                config=config,
                backend=self.backend,
            )

        new = self.solve_step(solve)
        return new, new_lengths, infeasible


class AirbagReachEnv(CoreEnv):
    """Reach a goal with the tip by changing the lengths of the 30 airbags; forward model with gravity and contact.

    **Robot.** By default :func:`default_robot`: the paper's geometry and weight with a stiffness
    EI = 1e6 N·mm², GJ = 8e5 N·mm². The paper's own backbone (EI ≈ 11.9 N·mm²) cannot hold a shape
    against gravity (docs/actuation.md): with it every airbag setting would hang like a chain. The
    real stiffness must be calibrated; pass the calibrated robot as ``robot=``.

    Each step sets the lengths, maps them to rest curvature (``torchcont.actuation.geometry.
    rest_curvature``, Eq. G2: 10 sections × 3 airbags, each section's bending spread evenly over its
    elements) and solves the forward model ``tc.equilibrium(robot, rest_curvature=...,
    obstacles=...)`` under gravity, warm-started from the current shape (so the robot stays on its
    branch around an obstacle). The mean length of a section's airbags (its common mode) does not
    change the inextensible backbone.

    ## Action Space
    ``Box(-1, 1, (30,), float32)``: change of each airbag length, scaled by ``max_delta_mm``
    (default ±2 mm per step). Airbag k is airbag k % 3 of section k // 3 (the schedules'
    numbering). Lengths are clipped to the 35–100 mm stroke; the overshoot is penalised.

    ## Observation Space
    ``Box(low, high, (97,), float32)``, the same layout as ``TorchCont/Reach-v0``: goal, tip,
    goal − tip, 5 backbone nodes (units of L, relative to the base), the 30 commanded airbag
    lengths (ℓ − 67.5)/32.5 (35–100 mm ↦ [−1, 1]), total contact force / robot weight, 3
    obstacle slots of 9 (point, direction, radius / L, length / L, mask; zero when empty), and the
    goal offset in units of ``progress_scale_mm``, clipped to length 1.

    ## Rewards
    ``progress·(d_before − d_after)/progress_scale_mm − contact·Σ|f_contact| (N) −
    infeasible·(mean over the 30 airbags of the length asked for beyond the stroke, in units of
    max_delta_mm) − failed_solve·[the solve failed] + success·[d_after ≤ tolerance]``; weights of
    :class:`RewardWeights` (defaults 1, 0.1, 1, 1, 10), ``progress_scale_mm`` = 30.

    ## Starting State
    All airbags at the neutral 67.5 mm: the straight robot hanging along gravity. The goal is the
    tip of a configuration drawn from a bank of forward solves of random airbag settings (reachable
    by construction without obstacles; :func:`goal_bank`); 0–3 finite cylinders as in Reach, clear of
    the base, the start backbone and the goal configuration's backbone. Seeded by ``reset(seed=...)``.

    ## Episode End
    ``terminated`` when the tip is within ``success_tolerance_mm`` (default 10 mm) of the goal
    (``info["is_success"]``); ``truncated`` by gymnasium's ``TimeLimit`` after the
    spec's ``max_episode_steps`` (100; ``gym.make(..., max_episode_steps=N)``). A forward solve
    that does not converge leaves the state unchanged (shape and lengths: the command is not
    applied), costs ``failed_solve`` and sets ``info["solve_failed"]``.

    ## Arguments
    ``robot`` (default :func:`default_robot`), ``n_elements`` (20, a multiple of 10, ≥ 20),
    ``max_delta_mm`` (2), ``success_tolerance_mm`` (10),
    ``progress_scale_mm`` (30), ``obstacles`` (:class:`ObstacleSampling`), ``rewards``,
    ``device``, ``lm_config``, ``backend`` (as in ``tc.solve``), ``goal_bank_size`` (512), ``render_mode``
    (None or "rgb_array").

    Example:
        >>> import gymnasium as gym, torchcont.envs as envs
        >>> env = gym.make("TorchCont/AirbagReach-v0", obstacles=envs.ObstacleSampling(max_count=0))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape
        ((58,), (30,))
    """

    def __init__(self, render_mode: str | None = None, **kwargs) -> None:
        self._setup(AirbagCore(num_envs=1, **core_kwargs(kwargs)), render_mode)
