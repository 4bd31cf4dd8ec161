"""The batched simulation shared by the single environments and the vector environment.

One :class:`BatchedCore` holds the state of N environments as tensors with batch dimension N
(the solved configuration as a :class:`torchcont.Solution`, goals, airbag lengths, obstacles,
step counters) and advances all of them with one batched solve per step. The Gymnasium envs are
cores with N = 1; :class:`torchcont.envs.vec.BatchedVecEnv` is a core with N environments. The physics,
rewards and episode rules are therefore the same code in both.

Units: mm, N. Observations are in units of the robot length L (see :meth:`BatchedCore.observe`).
Randomness comes only from the ``torch.Generator`` passed to :meth:`BatchedCore.reset_envs`
(CPU; draws are moved to the core's device), so a seeded run is reproducible.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

import torchcont as tc
from torchcont.actuation import geometry as airbags
from torchcont.data.obstacles import CylinderSampling, empty_slots, place_slot
from torchcont.model.obstacles import signed_distance
from torchcont.solver.backends import BACKENDS

# ------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the envs' "Rewards" section).

    Attributes:
        progress: per ``progress_scale_mm`` of distance to the goal gained in a step.
        success: bonus on the step that reaches the goal.
        contact: per N of total contact force (sum of |f| over the nodes) after the step.
        infeasible: per unit of airbag infeasibility (env-specific, see the env docstring).
        failed_solve: penalty of a step whose solve did not converge (the state is kept).
    """

    progress: float = 1.0
    success: float = 10.0
    contact: float = 0.1
    infeasible: float = 1.0
    failed_solve: float = 1.0


@dataclasses.dataclass(frozen=True)
class ObstacleSampling(CylinderSampling):
    """How the 0–``max_count`` cylinders of an episode are drawn.

    Slot k of an episode holds a cylinder if k < count, count uniform in [min_count, max_count],
    and a placement was found. Slot 0 is a *blocking* cylinder with probability ``p_block``: its
    centre lies on the straight segment from the start tip to the goal (fraction U(0.3, 0.7), plus
    N(0, 20 mm) noise), its axis perpendicular to that segment, so the straight path is blocked.
    The other slots are centred around that segment (fraction U(0, 1), plus N(0, 150 mm)). A
    placement is accepted if the inflated cylinder (radius + d/2 + ``clearance_mm``, length
    + 2·(d/2 + clearance)) keeps clear of the base, the start backbone, the goal (and, for
    AirbagReach, the goal's backbone); ``tries`` candidates are drawn per slot, the first accepted
    one is used, else the slot stays empty (mask False).

    Attributes:
        max_count: K, the padded number of obstacle slots in the observation (0: no obstacles).
        min_count: fewest cylinders per episode.
        p_block: probability that slot 0 blocks the straight path.
        radius_mm: (low, high) uniform radius, mm (before inflation by the robot's radius).
        length_mm: (low, high) uniform length of the finite cylinder, mm.
        clearance_mm: extra clearance of the start and goal, mm.
        tries: candidates per slot.
    """

    p_block: float = 0.5


NO_OBSTACLES = ObstacleSampling(max_count=0, min_count=0)
# The solver settings of an env step without a user lm_config: a small budget from the previous
# shape, Table 1's α = 0.4, no continuation, and neither the μI nor the resume retry (the step's
# second attempt is RETRY_LM_CONFIG below); Table 2's loop (cheaper per step here than the active-set
# finish) and no energy descent. Measured trade-offs: docs/model.md, History and "Defaults".
STEP_LM_CONFIG = tc.LMConfig(
    alpha=0.4,
    max_iterations=12,
    continuation=0,
    contact=tc.ContactConfig(
        max_outer=4, inner_max_iterations=12, damping_retry=False, resume=False, method="table2", descent=False
    ),
)
# The steps that ran out of that budget (MAX_ITERATIONS or STALLED) are solved again from the same
# start with a larger one and the default active-set method, which finishes in contact where Table 2's
# loop keeps running out of iterations; both budgets keep ContactConfig.cold_restart (docs/model.md, History).
RETRY_LM_CONFIG = tc.LMConfig(alpha=0.4, max_iterations=30, continuation=0, contact=tc.ContactConfig(descent=False))
RETRY_STATUSES = (int(tc.Status.MAX_ITERATIONS), int(tc.Status.STALLED))
N_BACKBONE = 5  # backbone nodes in the observation (besides the tip)
OBSTACLE_FEATURES = 13  # point (3), direction (3), radius, length, mask, tip clearance, tip normal (3)


def _uniform(gen: torch.Generator, shape, lo: float, hi: float) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=gen, dtype=torch.float64)


def _normal(gen: torch.Generator, shape) -> Tensor:
    """Standard normal draws as float64, drawn in float32 whatever torch's default dtype (the
    scenes' stream: a float64 draw would consume the generator differently)."""
    return torch.randn(shape, generator=gen, dtype=torch.float32).double()


def _unit(x: Tensor) -> Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _keep_out_points(positions: Tensor) -> Tensor:
    """Nodes and segment midpoints of backbones (M, n+1, 3) → (M, 2n+1, 3)."""
    mid = 0.5 * (positions[:, 1:] + positions[:, :-1])
    return torch.cat([positions, mid], dim=1)


def sample_obstacles(
    gen: torch.Generator,
    cfg: ObstacleSampling,
    start_tip: Tensor,
    goal: Tensor,
    keep_out: Tensor,
    inflate_mm: float,
) -> dict[str, Tensor]:
    """Draw the cylinders of M episodes (CPU, float64), vectorised over episodes and tries.

    Args:
        gen: CPU generator.
        cfg: the sampling rules.
        start_tip: (M, 3) start tip, mm.
        goal: (M, 3) goal, mm.
        keep_out: (M, P, 3) points the inflated cylinders must not contain, mm.
        inflate_mm: robot radius d/2, mm (the solver inflates obstacles by it).

    Returns:
        dict of point (M, K, 3), direction (M, K, 3), radius (M, K), length (M, K), mask (M, K) bool.
    """
    M, K, T = start_tip.shape[0], cfg.max_count, cfg.tries
    out = empty_slots(M, K)
    if K == 0 or M == 0:
        return out
    count = torch.randint(cfg.min_count, cfg.max_count + 1, (M,), generator=gen)
    seg = goal - start_tip  # (M, 3)
    for k in range(K):  # the ≤ 3 obstacle slots, each vectorised over episodes and tries
        if k == 0:
            u = _uniform(gen, (M, T, 1), 0.3, 0.7)
            centre_block = start_tip[:, None] + u * seg[:, None] + 20.0 * _normal(gen, (M, T, 3))
            u = _uniform(gen, (M, T, 1), 0.0, 1.0)
            centre_free = start_tip[:, None] + u * seg[:, None] + 150.0 * _normal(gen, (M, T, 3))
            block = torch.rand(M, generator=gen, dtype=torch.float32) < cfg.p_block
            centre = torch.where(block[:, None, None], centre_block, centre_free)
        else:
            u = _uniform(gen, (M, T, 1), 0.0, 1.0)
            centre = start_tip[:, None] + u * seg[:, None] + 150.0 * _normal(gen, (M, T, 3))
        rnd = _normal(gen, (M, T, 3))
        axis = torch.linalg.cross(seg[:, None].expand(M, T, 3), rnd)
        degenerate = axis.norm(dim=-1, keepdim=True) < 1e-9
        axis = _unit(torch.where(degenerate, rnd, axis))
        r = _uniform(gen, (M, T), *cfg.radius_mm)
        h = _uniform(gen, (M, T), *cfg.length_mm)
        place_slot(out, k, k < count, centre, axis, r, h, keep_out, inflate_mm + cfg.clearance_mm)
    return out


def workspace_points(gen: torch.Generator, M: int, length: float, rmin: float, rmax: float) -> Tensor:
    """(M, 3) points below the base: uniform direction in the lower half-space, distance U(rmin, rmax)·L."""
    d = _unit(torch.randn(M, 3, generator=gen, dtype=torch.float64))
    d[:, 2] = -d[:, 2].abs()
    r = _uniform(gen, (M, 1), rmin, rmax)
    return d * r * length


# Fields of a Solution whose size depends on the obstacles of the solve (contacts (B, n+1, K), the
# contact multipliers of the warm start): the solver drops an all-empty obstacle set, so their
# shape can change from one step to the next. Where the shapes differ, the rows that do not take the
# new value are reset to zeros, which means "no contact" (a cold contact start).


def _set_rows(sol: tc.Solution, idx: Tensor, part: tc.Solution) -> None:
    """Write the rows ``part`` into ``sol`` at ``idx`` (in place; obstacle-sized fields: zeros)."""
    for f in dataclasses.fields(tc.Solution):
        v = getattr(sol, f.name)
        if isinstance(v, Tensor):
            p = getattr(part, f.name)
            v[idx] = p.to(v.device, v.dtype) if p.shape[1:] == v.shape[1:] else 0


def _merge(old: tc.Solution, new: tc.Solution, ok: Tensor) -> tc.Solution:
    """Samples of ``new`` where ok (N,), else of ``old``."""
    kw = {}
    for f in dataclasses.fields(tc.Solution):
        a, b = getattr(old, f.name), getattr(new, f.name)
        if isinstance(a, Tensor):
            b = b.to(a.device)
            if b.shape != a.shape:
                a = torch.zeros_like(b)
            m = ok.reshape(-1, *([1] * (b.dim() - 1)))
            kw[f.name] = torch.where(m, b, a.to(b.dtype))
        else:
            kw[f.name] = b if f.name != "formulation" else a
    return tc.Solution(**kw)


def pad_contacts(sol: tc.Solution, K: int) -> tc.Solution:
    """A copy of ``sol`` whose ``contacts`` has K obstacle columns (False), for a consistent state."""
    kw = {f.name: getattr(sol, f.name) for f in dataclasses.fields(tc.Solution)}
    B, n1 = sol.positions.shape[:2]
    kw = {k: (v.clone() if isinstance(v, Tensor) else v) for k, v in kw.items()}
    kw["contacts"] = torch.zeros(B, n1, K, dtype=torch.bool, device=sol.positions.device)
    kw["contact_forces"] = torch.zeros_like(sol.positions)
    return tc.Solution(**kw)


@dataclasses.dataclass
class StepResult:
    """Per-environment outcome of one batched step; tensors (N,) on the core's device."""

    reward: Tensor
    terminated: Tensor
    truncated: Tensor
    success: Tensor
    failed: Tensor
    distance: Tensor  # mm, after the step
    contact_force: Tensor  # N, total after the step
    status: Tensor  # solver status of the step's solve (int)


# ------------------------------------------------------------------------------------------------
# The core
# ------------------------------------------------------------------------------------------------


class BatchedCore:
    """State and rules of N environments; subclasses define the action and the solve.

    Subclasses implement ``action_dim``, ``_draw_starts(idx, gen)`` (start Solution rows and
    airbag lengths), ``_draw_goals(start, gen)`` and ``_advance(actions)``.
    """

    action_dim: int = 0

    def __init__(
        self,
        robot: tc.Robot,
        num_envs: int,
        n_elements: int,
        max_episode_steps: int | None,
        success_tolerance_mm: float,
        obstacles: ObstacleSampling,
        rewards: RewardWeights,
        progress_scale_mm: float,
        device: str | torch.device = "cpu",
        lm_config: tc.LMConfig | None = None,
        backend: str = "auto",
    ) -> None:
        if not isinstance(robot, tc.Robot):
            raise TypeError(f"robot must be a torchcont.Robot, got {type(robot).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int ≥ 1, got {num_envs!r}")
        if isinstance(n_elements, bool) or not isinstance(n_elements, int) or n_elements % robot.n_sections:
            raise ValueError(
                f"n_elements must be a multiple of robot.n_sections = {robot.n_sections} (airbag sections), "
                f"got {n_elements!r}"
            )
        if max_episode_steps is not None and (not isinstance(max_episode_steps, int) or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be an int ≥ 1 or None (no limit), got {max_episode_steps!r}")
        if not success_tolerance_mm > 0:
            raise ValueError(f"success_tolerance_mm must be > 0, got {success_tolerance_mm!r}")
        if not isinstance(obstacles, ObstacleSampling):
            raise TypeError(f"obstacles must be an ObstacleSampling, got {type(obstacles).__name__}")
        if not isinstance(rewards, RewardWeights):
            raise TypeError(f"rewards must be a RewardWeights, got {type(rewards).__name__}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.robot = robot
        self.N = num_envs
        self.n = n_elements
        self.max_steps = max_episode_steps
        self.tol = float(success_tolerance_mm)
        self.obstacle_cfg = obstacles
        self.K = obstacles.max_count
        self.w = rewards
        self.progress_scale = float(progress_scale_mm)
        self.device = torch.device(device)
        self.lm_config = lm_config
        self.backend = backend  # the solver's loops, passed to every step's tc.solve / tc.equilibrium
        # step solves start from the previous shape: a small iteration budget, and a solve that
        # does not make it is a failed step (state kept, penalty) instead of a long tail
        self.step_config = lm_config if lm_config is not None else STEP_LM_CONFIG
        self.geometry = airbags.AirbagGeometry()
        self.base = torch.tensor(robot.base_position, dtype=torch.float64, device=self.device)
        self._bb_idx = torch.tensor(
            [round(self.n * j / (N_BACKBONE + 1)) for j in range(1, N_BACKBONE + 1)], device=self.device
        )
        N, K, dev = self.N, self.K, self.device
        f64 = dict(dtype=torch.float64, device=dev)
        self.goal = torch.zeros(N, 3, **f64)
        self.lengths = torch.full((N, 3 * robot.n_sections), self.geometry.neutral_length, **f64)
        self.obs_point = torch.zeros(N, K, 3, **f64)
        self.obs_direction = torch.zeros(N, K, 3, **f64)
        self.obs_direction[..., 0] = 1.0
        self.obs_radius = torch.ones(N, K, **f64)
        self.obs_length = torch.ones(N, K, **f64)
        self.obs_mask = torch.zeros(N, K, dtype=torch.bool, device=dev)
        self.steps = torch.zeros(N, dtype=torch.int64, device=dev)
        self.distance = torch.zeros(N, **f64)
        self.sol: tc.Solution | None = None

    # -- spaces ------------------------------------------------------------------------------------

    @property
    def obs_dim(self) -> int:
        return 3 + 3 + 3 + 3 * N_BACKBONE + 3 * self.robot.n_sections + 1 + OBSTACLE_FEATURES * self.K + 3

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) float32 arrays of the observation, matching the clamps of :meth:`observe`."""
        ns = 3 * self.robot.n_sections
        lo = [-2.0] * 6 + [-4.0] * 3 + [-2.0] * (3 * N_BACKBONE) + [-3.0] * ns + [0.0]
        hi = [2.0] * 6 + [4.0] * 3 + [2.0] * (3 * N_BACKBONE) + [3.0] * ns + [10.0]
        lo += [-4.0, -4.0, -4.0, -1.0, -1.0, -1.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0, -1.0] * self.K
        hi += [4.0, 4.0, 4.0, 1.0, 1.0, 1.0, 1.0, 4.0, 1.0, 4.0, 1.0, 1.0, 1.0] * self.K
        lo += [-1.0] * 3  # the goal offset in steps (see observe)
        hi += [1.0] * 3
        return np.asarray(lo, np.float32), np.asarray(hi, np.float32)

    # -- obstacles ------------------------------------------------------------------------------------

    def cylinders(self) -> tc.Cylinders | tuple:
        """The per-env obstacles as a :class:`torchcont.Cylinders` (``()`` without obstacle slots)."""
        if self.K == 0:
            return ()
        return tc.Cylinders.from_tensors(
            self.obs_point, self.obs_direction, self.obs_radius, self.obs_length, self.obs_mask
        )

    def obstacle_list(self, i: int) -> list[tc.Cylinder]:
        """The cylinders of env i as a list of :class:`torchcont.Cylinder` (for drawing and reports)."""
        out = []
        for k in range(self.K):
            if bool(self.obs_mask[i, k]):
                out.append(
                    tc.Cylinder(
                        point=tuple(self.obs_point[i, k].tolist()),
                        direction=tuple(self.obs_direction[i, k].tolist()),
                        radius=float(self.obs_radius[i, k]),
                        length=float(self.obs_length[i, k]),
                    )
                )
        return out

    # -- episodes ------------------------------------------------------------------------------------

    def reset_envs(self, mask: Tensor | None, gen: torch.Generator) -> None:
        """Start new episodes in the envs where ``mask`` (N,) is True (all if None); no solve needed."""
        if mask is None:
            idx = torch.arange(self.N, device=self.device)
        else:
            idx = mask.nonzero().squeeze(1)
        M = int(idx.numel())
        if M == 0:
            return
        start, lengths = self._draw_starts(M, gen)  # Solution on CPU (M rows), (M, 30)
        goal, goal_keep_out = self._draw_goals(start, gen)  # (M, 3), (M, P', 3)
        keep = torch.cat([_keep_out_points(start.positions.cpu()), goal[:, None], goal_keep_out], dim=1)
        obst = sample_obstacles(gen, self.obstacle_cfg, start.tip.cpu(), goal, keep, 0.5 * self.robot.diameter)
        if self.sol is None:  # first reset: allocate the state with the right shapes
            rows = torch.zeros(self.N, dtype=torch.int64)
            self.sol = _index_copy(start, rows, self.device)
        _set_rows(self.sol, idx, start)
        dev = self.device
        self.goal[idx] = goal.to(dev)
        self.lengths[idx] = lengths.to(dev)
        self.obs_point[idx] = obst["point"].to(dev)
        self.obs_direction[idx] = obst["direction"].to(dev)
        self.obs_radius[idx] = obst["radius"].to(dev)
        self.obs_length[idx] = obst["length"].to(dev)
        self.obs_mask[idx] = obst["mask"].to(dev)
        self.steps[idx] = 0
        self.distance[idx] = (self.sol.tip[idx] - self.goal[idx]).norm(dim=-1)

    def step(self, actions: Tensor) -> StepResult:
        """Advance every env by one action (N, action_dim) in [−1, 1] (clipped); one batched solve."""
        if self.sol is None:
            raise RuntimeError("reset the environment before stepping it")
        a = torch.as_tensor(actions, dtype=torch.float64, device=self.device)
        if a.shape != (self.N, self.action_dim):
            raise ValueError(f"actions must have shape ({self.N}, {self.action_dim}), got {tuple(a.shape)}")
        if not torch.isfinite(a).all():
            raise ValueError("actions must be finite, got NaN or inf")
        a = a.clamp(-1.0, 1.0)
        new, new_lengths, infeasible = self._advance(a)
        ok = new.status == int(tc.Status.CONVERGED)
        self.sol = _merge(self.sol, new, ok)
        self.lengths = torch.where(ok[:, None], new_lengths, self.lengths)
        d_old = self.distance
        d_new = (self.sol.tip - self.goal).norm(dim=-1)
        self.distance = d_new
        self.steps += 1
        success = d_new <= self.tol
        if self.max_steps is None:  # no limit here: the Gymnasium env leaves it to gymnasium's TimeLimit
            truncated = torch.zeros_like(success)
        else:
            truncated = (self.steps >= self.max_steps) & ~success
        contact = self.sol.contact_forces.norm(dim=-1).sum(-1)
        infeasible = torch.where(ok, infeasible, torch.zeros_like(infeasible))  # a kept state asks for nothing new
        w = self.w
        reward = (
            w.progress * (d_old - d_new) / self.progress_scale
            - w.contact * contact
            - w.infeasible * infeasible
            - w.failed_solve * (~ok).to(torch.float64)
            + w.success * success.to(torch.float64)
        )
        return StepResult(reward, success, truncated, success, ~ok, d_new, contact, new.status)

    def solve_step(self, solve: Callable[[Callable, tc.LMConfig], tc.Solution]) -> tc.Solution:
        """One batched solve of a step, ``solve(pick, config)``, where ``pick(x)`` selects the rows to
        solve of a tensor, Solution or Cylinders (all of them first), with the budget of
        ``step_config``; without a user ``lm_config``, the envs whose solve ran out of that budget are
        solved again with :data:`RETRY_LM_CONFIG` (from the same start)."""
        new = solve(lambda x: x, self.step_config)
        if self.lm_config is not None:
            return new
        retry = (new.status[:, None] == torch.tensor(RETRY_STATUSES, device=new.status.device)).any(1)
        if bool(retry.any()):
            idx = retry.nonzero().squeeze(1)

            def pick(x):
                if isinstance(x, tuple):  # no obstacles
                    return x
                return x[idx] if isinstance(x, Tensor) else x.index(idx)

            _set_rows(new, idx, solve(pick, RETRY_LM_CONFIG))
        return new

    def observe(self) -> Tensor:
        """(N, obs_dim) float32 observation.

        Layout: goal (3), tip (3), goal − tip (3), 5 backbone nodes (15) [positions relative to the
        base / L]; 30 airbag lengths (ℓ − ℓ_n)/(ℓ_max − ℓ_n) (35–100 mm ↦ [−1, 1]); total contact
        force / robot weight (1); then K obstacle slots of point (3, relative to the base / L),
        axis direction (3), radius / L, length / L, mask (1 present, 0 padding), the tip's clearance
        (φ(tip) − d/2)/s in steps s = progress_scale_mm (clamped to [−1, 4]) and the cylinder's
        outward normal at the tip (3) (all zero when absent); last the goal offset in steps,
        (goal − tip)/max(|goal − tip|, s) (3: the unit direction far from the goal, linear in the
        offset within one step of it, so that the last millimetres are as visible to a policy as the first metre).
        Every entry is clamped to ``observation_bounds``.
        """
        L = self.robot.length
        tip = (self.sol.tip - self.base) / L
        goal = (self.goal - self.base) / L
        bb = ((self.sol.positions[:, self._bb_idx] - self.base) / L).flatten(1)
        g = self.geometry
        ln = (self.lengths - g.neutral_length) / (g.max_length - g.neutral_length)
        weight = max(self.robot.weight_per_length * L, 1e-9)
        cf = self.sol.contact_forces.norm(dim=-1).sum(-1, keepdim=True) / weight
        parts = [goal, tip, goal - tip, bb, ln, cf]
        if self.K:
            m = self.obs_mask.to(torch.float64)
            phi, normal = signed_distance(self.cylinders(), self.sol.tip[:, None])
            clearance = (phi[..., 0] - 0.5 * self.robot.diameter) / self.progress_scale
            clearance = torch.where(self.obs_mask, clearance, torch.zeros_like(clearance)).clamp(-1.0, 4.0)
            ob = (
                torch.cat(
                    [
                        (self.obs_point - self.base) / L,
                        self.obs_direction,
                        self.obs_radius[..., None] / L,
                        self.obs_length[..., None] / L,
                        m[..., None],
                        clearance[..., None],
                        torch.where(self.obs_mask[..., None], normal[:, :, 0], torch.zeros_like(normal[:, :, 0])),
                    ],
                    dim=-1,
                )
                * m[..., None]
            )
            parts.append(ob.flatten(1))
        offset = self.goal - self.sol.tip
        parts.append(offset / offset.norm(dim=-1, keepdim=True).clamp_min(self.progress_scale))
        obs = torch.cat(parts, dim=1)
        lo, hi = self._bounds_t()
        return torch.maximum(torch.minimum(obs, hi), lo).to(torch.float32)

    def _bounds_t(self) -> tuple[Tensor, Tensor]:
        if not hasattr(self, "_bounds_cache"):
            lo, hi = self.observation_bounds()
            self._bounds_cache = (
                torch.as_tensor(lo, dtype=torch.float64, device=self.device),
                torch.as_tensor(hi, dtype=torch.float64, device=self.device),
            )
        return self._bounds_cache

    # -- subclass interface ---------------------------------------------------------------------------

    def _draw_starts(self, M: int, gen: torch.Generator) -> tuple[tc.Solution, Tensor]:
        raise NotImplementedError

    def _draw_goals(self, start: tc.Solution, gen: torch.Generator) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def _advance(self, actions: Tensor) -> tuple[tc.Solution, Tensor, Tensor]:
        raise NotImplementedError


def _index_copy(sol: tc.Solution, rows: Tensor, device: torch.device) -> tc.Solution:
    """Rows ``rows`` of ``sol`` as a new Solution on ``device`` (fresh storage)."""
    kw = {}
    for f in dataclasses.fields(tc.Solution):
        v = getattr(sol, f.name)
        kw[f.name] = v[rows.to(v.device)].to(device).clone() if isinstance(v, Tensor) else v
    return tc.Solution(**kw)


def robot_key(robot: tc.Robot) -> tuple:
    return tuple(sorted(robot.to_dict().items()))


def geometric_infeasibility(robot: tc.Robot, sol: tc.Solution, geometry: airbags.AirbagGeometry) -> tuple:
    """Geometric airbag lengths (N, 30) of configurations and the share (N,) of airbags outside the stroke."""
    al = airbags.airbag_lengths(robot, sol, geometry)
    return al.flat(), 1.0 - al.feasible_mask.flatten(1).to(torch.float64).mean(1)


__all__ = [
    "BatchedCore",
    "NO_OBSTACLES",
    "ObstacleSampling",
    "RewardWeights",
    "StepResult",
]
