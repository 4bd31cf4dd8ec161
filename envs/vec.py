"""A stable-baselines3 ``VecEnv`` that steps N environments in one batched solve.

The N environments are rows of one :class:`torchcont.envs._core.BatchedCore`: one ``tc.solve`` (Reach) or
``tc.equilibrium`` (AirbagReach) call per step for all of them, on CPU or CUDA, no Python loop over
environments in the physics, and one tensor → numpy copy per step (observations, terminal
observations, rewards and flags packed in one array). Episodes that end are reset inside
``step_wait`` as SB3 expects: ``dones[i]`` is True, ``infos[i]["terminal_observation"]`` holds the
last observation of the finished episode, the returned observation is the first of the next one,
and ``infos[i]["TimeLimit.truncated"]`` says the episode was cut by the time limit (not ended by
success), so that PPO/SAC bootstrap from the terminal observation.

The N envs share one seeded ``torch.Generator``: ``seed(s)`` followed by ``reset()`` (SB3's
convention) makes a run reproducible; env i is not the same episode as a single env seeded s + i.

Example:
    >>> import torchcont.envs as envs
    >>> venv = envs.make_vec("TorchCont/Reach-v0", num_envs=4, seed=0, obstacles=envs.NO_OBSTACLES)
    >>> venv.reset().shape
    (4, 58)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ._core import BatchedCore
from ._gym import info_of, pack

try:
    from gymnasium import spaces
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        "the batched VecEnv needs stable-baselines3: pip install stable-baselines3"
        ' (in a checkout: pip install -e ".[rl]")'
    ) from exc


def _core_class(env_id: str):
    from .airbag_reach import AirbagCore
    from .reach import ReachCore

    cores = {"TorchCont/Reach-v0": ReachCore, "TorchCont/AirbagReach-v0": AirbagCore}
    if env_id not in cores:
        raise ValueError(f"env_id must be one of {sorted(cores)}, got {env_id!r}")
    return cores[env_id]


class BatchedVecEnv(VecEnv):
    """N torchcont environments as one SB3 ``VecEnv``, advanced by one batched solve per step.

    Args:
        core: a :class:`~torchcont.envs._core.BatchedCore` (ReachCore or AirbagCore) with ``num_envs`` rows.
        seed: seed of the shared generator (None: from the OS entropy); ``seed()`` re-seeds it at
            the next ``reset()``.
        render_mode: None or "rgb_array" (``get_images`` draws every env; slow, for inspection).

    Infos (every step, every env): ``is_success``, ``solve_failed``, ``distance_mm``,
    ``contact_force_N``, ``solver_status``, ``TimeLimit.truncated``; plus ``terminal_observation``
    where the episode ended.
    """

    def __init__(self, core: BatchedCore, seed: int | None = None, render_mode: str | None = None) -> None:
        if not isinstance(core, BatchedCore):
            raise TypeError(f"core must be a BatchedCore, got {type(core).__name__}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.core = core
        self.render_mode = render_mode
        lo, hi = core.observation_bounds()
        obs_space = spaces.Box(lo, hi, dtype=np.float32)
        act_space = spaces.Box(-1.0, 1.0, shape=(core.action_dim,), dtype=np.float32)
        super().__init__(core.N, obs_space, act_space)
        self._gen = torch.Generator()
        if seed is None:
            self._gen.seed()
        else:
            self._gen.manual_seed(int(seed))
        self._actions: torch.Tensor | None = None

    # -- SB3 VecEnv API ----------------------------------------------------------------------------

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the shared generator at the next ``reset()``; returns [seed + i] as SB3 does."""
        return super().seed(seed)

    def reset(self) -> np.ndarray:
        if self._seeds[0] is not None:
            self._gen.manual_seed(int(self._seeds[0]))
        self._reset_seeds()
        self._reset_options()
        self.core.reset_envs(None, self._gen)
        return self.core.observe().cpu().numpy()

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, self.core.action_dim):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.core.action_dim}), got {a.shape}")
        self._actions = torch.from_numpy(a).to(self.core.device)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_async must be called before step_wait")
        core = self.core
        r = core.step(self._actions)
        self._actions = None
        terminal_obs = core.observe()
        done = r.terminated | r.truncated
        core.reset_envs(done, self._gen)  # batched reset of the finished envs (no solve)
        new_obs = core.observe() if bool(done.any()) else terminal_obs
        D = core.obs_dim
        block = pack(torch.cat([new_obs, terminal_obs], dim=1), r)  # (N, 2D + 8): the one copy
        obs = block[:, :D].astype(np.float32)
        term_obs = block[:, D : 2 * D].astype(np.float32)
        extra = block[:, 2 * D :]
        rewards = extra[:, 0].astype(np.float32)
        terminated = extra[:, 1] > 0.5
        truncated = extra[:, 2] > 0.5
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [info_of(row) for row in extra]
        for i, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = term_obs[i]
        return obs, rewards, dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the (shared) env description, once per selected env."""
        target = self if hasattr(self, attr_name) and attr_name in ("render_mode",) else self.core
        value = getattr(target, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the core; the N envs share it, so ``indices`` must select all of them."""
        if len(list(self._get_indices(indices))) != self.num_envs:
            raise ValueError("the batched envs share their attributes: set_attr needs every env (indices=None)")
        setattr(self.core, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """Call a method of the core once and return its result for each selected env."""
        out = getattr(self.core, method_name)(*method_args, **method_kwargs)
        return [out for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None for _ in range(self.num_envs)]
        from .render import render_rgb

        return [render_rgb(self.core, i) for i in range(self.num_envs)]


def make_vec(
    env_id: str,
    num_envs: int,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    render_mode: str | None = None,
    **kwargs,
) -> BatchedVecEnv:
    """``num_envs`` copies of ``TorchCont/Reach-v0`` or ``TorchCont/AirbagReach-v0`` in one batched VecEnv.

    Args:
        env_id: a registered id of this package.
        num_envs: N.
        seed: seed of the shared generator.
        device: "cpu" or "cuda" (the solves run there; observations come back as numpy).
        render_mode: None or "rgb_array".
        **kwargs: the env's arguments (``obstacles``, ``max_episode_steps``, ``robot``, …).

    Raises:
        ValueError: unknown env id or bad arguments.
    """
    core = _core_class(env_id)(num_envs=num_envs, device=device, **kwargs)
    return BatchedVecEnv(core, seed=seed, render_mode=render_mode)
