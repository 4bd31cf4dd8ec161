"""Gymnasium environments of torchcont (issue 7) and a natively batched stable-baselines3 VecEnv.

Registered ids (on import)::

    TorchCont/Reach-v0        task space: tip displacement → inverse model with contact (envs.reach)
    TorchCont/AirbagReach-v0  actuator space: airbag length changes → forward model (envs.airbag_reach)

``torchcont.envs.vec.BatchedVecEnv`` steps N of them in one batched solve (``make_vec``). Needs gymnasium
(and stable-baselines3 for the VecEnv): ``pip install -e ".[rl]"`` in the checkout.

Installed as ``torchcont.envs`` (``pip install -e ".[rl]"``; the folder ``envs/`` is mapped to that
name by ``[tool.setuptools.package-dir]`` in pyproject.toml, and no top-level ``envs`` package is
installed). Every import inside is relative and the entry points below use this package's own
``__name__``. The registered specs carry ``max_episode_steps=100``: ``gym.make`` wraps the env in
gymnasium's ``TimeLimit`` (``gym.make(id, max_episode_steps=300)`` gives 300 steps), and the
single env never truncates by itself.
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError('the torchcont environments need gymnasium: pip install -e ".[rl]" in the checkout') from exc

from ._core import NO_OBSTACLES, ObstacleSampling, RewardWeights
from .airbag_reach import AirbagReachEnv, default_robot
from .reach import ReachEnv

ENV_IDS = ("TorchCont/Reach-v0", "TorchCont/AirbagReach-v0")
MAX_EPISODE_STEPS = 100  # the registered time limit (gymnasium's TimeLimit) and the cores' default


def _register() -> None:
    entries = (f"{__name__}.reach:ReachEnv", f"{__name__}.airbag_reach:AirbagReachEnv")
    for env_id, entry in zip(ENV_IDS, entries, strict=True):
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry, max_episode_steps=MAX_EPISODE_STEPS)


_register()


def make_vec(env_id: str, num_envs: int, **kwargs):
    """A :class:`torchcont.envs.vec.BatchedVecEnv` of ``num_envs`` copies of a registered env (see there)."""
    from .vec import make_vec as _make_vec

    return _make_vec(env_id, num_envs, **kwargs)


__all__ = [
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "NO_OBSTACLES",
    "AirbagReachEnv",
    "ObstacleSampling",
    "ReachEnv",
    "RewardWeights",
    "default_robot",
    "make_vec",
]
