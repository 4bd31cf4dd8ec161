"""The Gymnasium side of the envs: one :class:`BatchedCore` with N = 1 behind ``gymnasium.Env``."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ._core import BatchedCore, StepResult

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError('the torchcont environments need gymnasium: pip install -e ".[rl]" in the checkout') from exc


def pack(obs: torch.Tensor, r: StepResult) -> np.ndarray:
    """Observations (N, D) and the step outcome of every env in one (N, D + 8) float64 array: one copy.

    The 8 last columns: reward, terminated, truncated, success, failed, distance (mm), contact
    force (N), solver status."""
    cols = [r.reward, r.terminated, r.truncated, r.success, r.failed, r.distance, r.contact_force, r.status]
    extra = torch.stack([c.to(torch.float64) for c in cols], dim=1)
    return torch.cat([obs.to(torch.float64), extra], dim=1).cpu().numpy()


def info_of(extra: np.ndarray) -> dict[str, Any]:
    """The info dict of one env from the 8 outcome columns of a packed row (see :func:`pack`)."""
    return {
        "is_success": bool(extra[3]),
        "solve_failed": bool(extra[4]),
        "distance_mm": float(extra[5]),
        "contact_force_N": float(extra[6]),
        "solver_status": int(extra[7]),
    }


def core_kwargs(kwargs: dict) -> dict:
    """The single env's arguments for its core, with no time limit of its own: ``gym.make`` adds
    gymnasium's ``TimeLimit`` (the spec's ``max_episode_steps``, or ``gym.make(..., max_episode_steps=N)``)."""
    if "max_episode_steps" in kwargs:
        raise TypeError(
            "the episode limit of a single env is gymnasium's: gym.make(id, max_episode_steps=N) "
            "or gymnasium.wrappers.TimeLimit(env, N), not an env argument"
        )
    return {**kwargs, "max_episode_steps": None}


class CoreEnv(gym.Env):
    """Base of the single environments; subclasses set ``self.core`` and the spaces in ``__init__``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    core: BatchedCore

    def _setup(self, core: BatchedCore, render_mode: str | None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.core = core
        self.render_mode = render_mode
        lo, hi = core.observation_bounds()
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(core.action_dim,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        gen = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**62)))
        self.core.reset_envs(None, gen)
        obs = self.core.observe()[0].cpu().numpy()
        d = float(self.core.distance[0])
        return obs, {"is_success": d <= self.core.tol, "distance_mm": d, "contact_force_N": 0.0}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.core.action_dim,):
            raise ValueError(f"action must have shape ({self.core.action_dim},), got {a.shape}")
        r = self.core.step(torch.from_numpy(a[None]))
        row = pack(self.core.observe(), r)[0]
        D = self.core.obs_dim
        obs, extra = row[:D].astype(np.float32), row[D:]
        return obs, float(extra[0]), bool(extra[1]), bool(extra[2]), info_of(extra)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import render_rgb

        return render_rgb(self.core, 0)
