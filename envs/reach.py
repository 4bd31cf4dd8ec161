"""``TorchCont/Reach-v0``: task-space reaching with the inverse model and cylinder obstacles."""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

import torchcont as tc
from torchcont.model.obstacles import signed_distance

from ._core import (
    BatchedCore,
    ObstacleSampling,
    RewardWeights,
    _index_copy,
    geometric_infeasibility,
    pad_contacts,
    robot_key,
    workspace_points,
)
from ._gym import CoreEnv, core_kwargs

_START_BANKS: dict = {}


def start_bank(robot: tc.Robot, n_elements: int, size: int = 128, seed: int = 12345) -> tc.Solution:
    """Start configurations of Reach: free solves of ``size`` workspace targets (0.5–0.9 L below the
    base, fixed ``seed``), converged ones only; cached per robot and n. CPU, float64."""
    key = (robot_key(robot), n_elements, size, seed)
    if key not in _START_BANKS:
        gen = torch.Generator().manual_seed(seed)
        P = workspace_points(gen, size, robot.length, 0.5, 0.9) + torch.tensor(robot.base_position, dtype=torch.float64)
        sol = tc.solve(robot, P, n_elements)
        keep = sol.converged.nonzero().squeeze(1)
        if keep.numel() == 0:
            raise RuntimeError("no start configuration converged; check the robot parameters")
        _START_BANKS[key] = sol.index(keep)
    return _START_BANKS[key]


class ReachCore(BatchedCore):
    """Reach: the action moves the tip target; the inverse model with contact gives the shape."""

    action_dim = 3

    def __init__(
        self,
        robot: tc.Robot | None = None,
        num_envs: int = 1,
        n_elements: int = 20,
        step_mm: float = 30.0,
        max_episode_steps: int | None = 100,
        success_tolerance_mm: float = 10.0,
        max_reach: float = 0.97,
        target_clearance_mm: float | None = 1.0,
        goal_distance: tuple[float, float] = (0.4, 0.9),
        obstacles: ObstacleSampling | None = None,
        rewards: RewardWeights | None = None,
        device: str | torch.device = "cpu",
        lm_config: tc.LMConfig | None = None,
        backend: str = "auto",
    ) -> None:
        robot = robot or tc.Robot.paper()
        if not step_mm > 0:
            raise ValueError(f"step_mm must be > 0, got {step_mm!r}")
        if not 0 < max_reach < 1:
            raise ValueError(f"max_reach must be in (0, 1) (a fraction of L), got {max_reach!r}")
        if target_clearance_mm is not None and not target_clearance_mm >= 0:
            raise ValueError(f"target_clearance_mm must be ≥ 0 or None, got {target_clearance_mm!r}")
        lo, hi = goal_distance
        if not 0 < lo <= hi <= max_reach:
            raise ValueError(
                f"goal_distance must be (low, high) with 0 < low ≤ high ≤ max_reach, got {goal_distance!r}"
            )
        super().__init__(
            robot,
            num_envs,
            n_elements,
            max_episode_steps,
            success_tolerance_mm,
            obstacles if obstacles is not None else ObstacleSampling(),
            rewards or RewardWeights(),
            progress_scale_mm=step_mm,
            device=device,
            lm_config=lm_config,
            backend=backend,
        )
        self.step_mm = float(step_mm)
        self.max_reach = float(max_reach)
        self.target_clearance = None if target_clearance_mm is None else float(target_clearance_mm)
        self.goal_distance = (float(lo), float(hi))
        bank = start_bank(robot, n_elements)
        self._bank = pad_contacts(bank, self.K)
        self._bank_lengths, _ = geometric_infeasibility(robot, bank, self.geometry)

    def _draw_starts(self, M: int, gen: torch.Generator):
        rows = torch.randint(0, len(self._bank), (M,), generator=gen)
        return _index_copy(self._bank, rows, torch.device("cpu")), self._bank_lengths[rows]

    def _draw_goals(self, start: tc.Solution, gen: torch.Generator):
        M = len(start)
        base = self.base.cpu()
        goal = workspace_points(gen, M, self.robot.length, *self.goal_distance) + base
        return goal, torch.zeros(M, 0, 3, dtype=torch.float64)

    def targets(self, actions: Tensor) -> Tensor:
        """(N, 3) tip targets of actions (N, 3) in [−1, 1]: tip + step_mm·a, pulled back to
        ``max_reach``·L from the base and, with ``target_clearance_mm``, pushed out of the inflated
        cylinders (:meth:`clear_of_obstacles`)."""
        target = self._within_reach(self.sol.tip + self.step_mm * actions)
        if self.K and self.target_clearance is not None:
            target = self._within_reach(self.clear_of_obstacles(target))
        return target

    def _within_reach(self, target: Tensor) -> Tensor:
        rel = target - self.base
        r = rel.norm(dim=-1, keepdim=True)
        limit = self.max_reach * self.robot.length
        return self.base + rel * torch.clamp(limit / r.clamp_min(1e-9), max=1.0)

    def clear_of_obstacles(self, points: Tensor, passes: int = 3) -> Tensor:
        """(N, 3) points moved out of every cylinder inflated by the robot's radius plus
        ``target_clearance_mm`` (the solver's inflated cylinder, the Minkowski sum with the robot's
        ball, grown by the clearance),
        along its outward normal onto its surface: the nearest surface point, exact for one
        cylinder (φ is the distance to the nearest face inside a convex body); ``passes`` rounds
        over all cylinders for overlapping ones. Points outside are unchanged."""
        cyl = self.cylinders()
        pad = 0.5 * self.robot.diameter + self.target_clearance
        grown = dataclasses.replace(
            cyl, radius=cyl.radius + pad, half_length=cyl.half_length + pad, rounding=cyl.rounding + pad
        )
        x = points
        for _ in range(passes):
            phi, normal = signed_distance(grown, x[:, None])  # (N, K, 1), (N, K, 1, 3)
            depth = (-phi[..., 0]).clamp_min(0.0)  # (N, K), 0 outside and for empty slots (φ = +inf)
            if not bool((depth > 0).any()):
                break
            k = depth.argmax(1)  # the deepest cylinder first
            rows = torch.arange(x.shape[0], device=x.device)
            x = x + depth[rows, k, None] * normal[rows, k, 0]
        return x

    def _advance(self, a: Tensor):
        target = self.targets(a)

        def solve(pick, config):
            cyl, init = pick(self.cylinders()), pick(self.sol)
            return tc.solve(
                self.robot, pick(target), self.n, obstacles=cyl, init=init, config=config, backend=self.backend
            )

        new = self.solve_step(solve)
        lengths, infeasible = geometric_infeasibility(self.robot, new, self.geometry)
        return new, lengths, infeasible


class ReachEnv(CoreEnv):
    """Move the tip of the paper's continuum robot to a goal past up to three cylinder obstacles.

    The robot (``tc.Robot.paper()`` by default: 1 m, hanging from the origin along −z under
    gravity) is quasi-static: each step solves the inverse model with contact, ``tc.solve`` with
    the episode's cylinders, for the new tip position, **warm-started from the current
    configuration**. Around an obstacle the quasi-static state is path dependent (which side of the
    cylinder the backbone lies on), and the warm start keeps the robot on its branch.

    ## Action Space
    ``Box(-1, 1, (3,), float32)``: a tip displacement in world x, y, z, scaled by ``step_mm``
    (default ±30 mm per axis). Actions outside [−1, 1] are clipped. The new tip target is pulled
    back onto the sphere of radius ``max_reach``·L (default 0.97 L) around the base if it lies
    beyond it, and a target inside a cylinder (inflated by the robot's radius and
    ``target_clearance_mm``, default 1 mm) is moved to the nearest point of its surface: a tip
    pushed into an obstacle slides along it, as a real tip would, instead of failing the step
    (``target_clearance_mm=None`` turns this off; such a step is then INFEASIBLE).

    ## Observation Space
    ``Box(low, high, (97,), float32)`` with 3 obstacle slots (``9 + 15 + 30 + 1 + 13·K + 3`` in general),
    lengths in units of L, relative to the base:

    | index | meaning |
    |---|---|
    | 0–2 | goal |
    | 3–5 | tip |
    | 6–8 | goal − tip |
    | 9–23 | 5 backbone nodes (evenly spaced, base and tip excluded) |
    | 24–53 | 30 airbag lengths of the current shape (Eq. G1), (ℓ − 67.5)/32.5: 35–100 mm ↦ [−1, 1], clamped to ±3 |
    | 54 | total contact force / robot weight (clamped to [0, 10]) |
    | 55 + 13k … | slot k: axis point (3), direction (3), radius / L, length / L, mask, tip clearance, tip normal (3) |
    | 55 + 13K … 57 + 13K | goal − tip in steps, (goal − tip)/max(‖goal − tip‖, step_mm): length ≤ 1 |

    Slot k is zero if empty. Tip clearance: (φ_k(tip) − d/2)/step_mm, the tip centreline's distance
    from the cylinder inflated by the robot's radius, in steps, clamped to [−1, 4]; tip normal: the
    cylinder's outward normal ∇φ_k at the tip (what a policy needs to slide around it).

    ## Rewards
    Per step, with the weights of :class:`RewardWeights`:
    ``progress·(d_before − d_after)/step_mm − contact·Σ|f_contact| (N) − infeasible·(share of the
    30 airbags whose geometric length lies outside 35–100 mm) − failed_solve·[the solve failed]
    + success·[d_after ≤ tolerance]``. Defaults 1, 0.1, 1, 1, 10.

    ## Starting State
    A configuration drawn from a bank of 128 converged free solves (targets 0.5–0.9 L below the base,
    fixed seed, so the start is a real equilibrium without contact); a goal uniform in direction
    below the base and in distance ``goal_distance`` (default 0.4–0.9 L); 0–3 finite cylinders
    (:class:`ObstacleSampling`; with probability 0.5 the first one blocks the straight line from
    the start tip to the goal), each clear of the base, the start backbone and the goal by the
    robot's radius plus 10 mm. All drawn from the env's seeded RNG (``reset(seed=...)``).

    ## Episode End
    ``terminated`` when the tip is within ``success_tolerance_mm`` (default 10 mm, 1 % of L) of the
    goal (``info["is_success"]`` is then True); ``truncated`` by gymnasium's ``TimeLimit`` after the spec's
    ``max_episode_steps`` (100; ``gym.make(..., max_episode_steps=N)`` changes it, the env itself
    never truncates). **A solve that fails** (any status but CONVERGED: the solver stalled or ran out of
    iterations, e.g. with the backbone caught on a cylinder; or, with ``target_clearance_mm=None``,
    the target lies inside an inflated obstacle, INFEASIBLE) **leaves the state
    unchanged** (shape, tip, airbag lengths), costs ``failed_solve`` and sets
    ``info["solve_failed"]``; ``info["solver_status"]`` is the raw :class:`torchcont.Status`.

    ## Arguments
    ``robot`` (tc.Robot), ``n_elements`` (20), ``step_mm`` (30), ``success_tolerance_mm`` (10),
    ``max_reach`` (0.97), ``target_clearance_mm`` (1; None: no projection out of the obstacles),
    ``goal_distance`` ((0.4, 0.9) of L), ``obstacles`` (:class:`ObstacleSampling`;
    ``ObstacleSampling(max_count=0)`` for none),
    ``rewards`` (:class:`RewardWeights`), ``device`` ("cpu" or "cuda"), ``lm_config``, ``backend``
    ("auto", "torch" or "compiled": the solver's loops, as in ``tc.solve``),
    ``render_mode`` (None or "rgb_array": matplotlib Agg drawing of the robot, goal and cylinders).

    Example:
        >>> import gymnasium as gym, torchcont.envs as envs
        >>> env = gym.make("TorchCont/Reach-v0", obstacles=envs.ObstacleSampling(max_count=0))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape
        ((58,), (3,))
    """

    def __init__(self, render_mode: str | None = None, **kwargs) -> None:
        self._setup(ReachCore(num_envs=1, **core_kwargs(kwargs)), render_mode)
