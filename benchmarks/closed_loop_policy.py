"""The policy leg of benchmarks/closed_loop.py: the shipped AirbagReach policy acting on the plant.

:class:`PolicyController` has the ``LengthController`` interface of ``torchcont.control``
(``reset(lengths_mm)``, then ``(measurement, target, obstacles) → lengths_mm``). Each call is one
policy step: the observation is the one ``TorchCont/AirbagReach-v0`` builds, with the tip (and
everything computed from it: goal − tip, the tip's clearance and normal per cylinder, the goal
offset) taken from the tracker's measurement instead of the model, and the rest from what the host
knows: the commanded lengths, and the backbone and contact force of the controller's model (the
env's stand-in robot) at those lengths. The policy's action changes the commanded lengths by at
most ``max_delta_mm`` per airbag (2 mm), clipped to the stroke, exactly as in the env; the model is
then solved at the new lengths (warm-started, with the scene's cylinders) for the next observation.

Example:
    >>> ctrl = PolicyController(model_robot(), 20)  # doctest: +SKIP
    >>> ctrl.reset(np.full(30, 67.5)); lengths = ctrl(measurement, target, cylinders)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

import torchcont as tc

SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints" / "airbag_reach_ppo.zip"
_POLICIES: dict = {}
MOVES = 100  # policy steps per waypoint at most: the episode length it was trained with


def preload(path: str | Path = SHIPPED, deterministic: bool | None = None, seed: int = 0) -> None:
    """Load the policy (and import stable-baselines3) now, outside any device session: the imports
    take seconds and would starve the driver's heartbeat thread past the device's watchdog."""
    from torchcont.envs import evaluation as ev

    key = (str(path), deterministic)
    if key not in _POLICIES:
        _POLICIES[key] = ev.SB3Policy(path, deterministic=deterministic, seed=seed)


def policy_tolerance(path: str | Path = SHIPPED) -> float:
    """The policy's success tolerance, mm (its episodes ended there; what it learned to reach)."""
    from torchcont.envs.evaluation import read_metadata

    return float(read_metadata(path).get("config", {}).get("env_kwargs", {}).get("success_tolerance_mm", 10.0))


class PolicyController:
    """A trained AirbagReach policy as a length controller: one policy step per call.

    Args:
        model: the controller's robot model (the env's stand-in robot in the benchmark).
        n_elements: n of the model's solves (the policy's env used 20).
        path: the policy's .zip (its .json names the env, its arguments and the VecNormalize file).
        deterministic: mean action (True) or sampled (False); None: the policy's metadata decides.
        seed: seed of the sampled actions.

    Raises:
        ValueError: the policy is not an AirbagReach policy.
    """

    def __init__(
        self,
        model: tc.Robot,
        n_elements: int = 20,
        path: str | Path = SHIPPED,
        deterministic: bool | None = None,
        seed: int = 0,
    ) -> None:
        from torchcont.envs import evaluation as ev
        from torchcont.envs.airbag_reach import AirbagCore

        preload(path, deterministic, seed)  # once per process (see preload)
        self.policy, self.seed = _POLICIES[(str(path), deterministic)], int(seed)
        cfg = self.policy.meta.get("config", {})
        if cfg.get("env_id") != "TorchCont/AirbagReach-v0":
            raise ValueError(f"the policy leg needs a TorchCont/AirbagReach-v0 policy, got {cfg.get('env_id')!r}")
        kw = ev.env_kwargs_from_config(cfg["env_id"], cfg.get("env_kwargs", {}))
        kw = {k: kw[k] for k in ("max_delta_mm", "success_tolerance_mm", "obstacles", "progress_scale_mm") if k in kw}
        # the goals come from the path, so the env's goal bank is kept tiny (its 512 solves would hold
        # the GIL, and with it the driver's heartbeat thread, for seconds)
        self.core = AirbagCore(
            robot=model, num_envs=1, n_elements=n_elements, max_episode_steps=None, goal_bank_size=8, **kw
        )
        self.tolerance_mm = self.core.tol  # the policy's own notion of "reached" (its episodes ended there)
        self._scene: tuple | None = None

    def reset(self, lengths_mm: np.ndarray) -> None:
        """Start a path with the airbags at ``lengths_mm`` (30,), mm; the model is solved at the first call."""
        core = self.core
        core.reset_envs(None, torch.Generator().manual_seed(0))  # allocates the state; goal and scene set per call
        self.policy._rng_state = torch.Generator().manual_seed(self.seed).get_state()  # the same draws every path
        core.lengths[0] = torch.as_tensor(np.asarray(lengths_mm, dtype=float), dtype=torch.float64)
        self._scene = None

    def _set_scene(self, obstacles: Sequence) -> None:
        core = self.core
        cyl = list(obstacles)
        if len(cyl) > core.K:
            raise ValueError(f"the policy observes at most {core.K} cylinders, got {len(cyl)}")
        core.obs_mask[0] = False
        for k, c in enumerate(cyl):
            core.obs_point[0, k] = torch.tensor(c.point, dtype=torch.float64)
            d = torch.tensor(c.direction, dtype=torch.float64)
            core.obs_direction[0, k] = d / d.norm()
            core.obs_radius[0, k] = float(c.radius)
            core.obs_length[0, k] = float(c.length)
            core.obs_mask[0, k] = True
        self._solve_model(init=None)

    def _solve_model(self, init) -> None:
        """The model's shape at the commanded lengths with the scene's cylinders (the env's step solve)."""
        from torchcont.envs._core import pad_contacts

        from torchcont.actuation import geometry as airbags

        core = self.core
        rest = airbags.rest_curvature(core.robot, core.lengths, core.n, core.geometry)
        sol = tc.equilibrium(core.robot, rest_curvature=rest, n_elements=core.n, obstacles=core.cylinders(), init=init)
        if not bool(sol.converged[0]) and init is not None:
            sol = tc.equilibrium(core.robot, rest_curvature=rest, n_elements=core.n, obstacles=core.cylinders())
        core.sol = pad_contacts(sol, core.K) if sol.contacts.shape[-1] != core.K else sol

    def observation(self, tip_mm: np.ndarray) -> np.ndarray:
        """(1, obs_dim) float32: the env's observation with the measured tip (3,) mm in place of the model's."""
        core = self.core
        model_sol = core.sol
        positions = model_sol.positions.clone()
        positions[0, -1] = torch.as_tensor(np.asarray(tip_mm, dtype=float), dtype=positions.dtype)
        core.sol = dataclasses.replace(model_sol, positions=positions)
        try:
            return core.observe().cpu().numpy()
        finally:
            core.sol = model_sol

    def __call__(self, measurement, target: np.ndarray, obstacles: Sequence) -> np.ndarray:
        """Airbag lengths (30,) mm after one policy step from the measured tip toward ``target`` (3,) mm."""
        core = self.core
        scene = tuple((c.point, c.direction, c.radius, c.length) for c in obstacles)
        if scene != self._scene:
            self._set_scene(obstacles)
            self._scene = scene
        core.goal[0] = torch.as_tensor(np.asarray(target, dtype=float), dtype=torch.float64)
        obs = self.observation(measurement.tip_mm)
        a = np.asarray(self.policy(core, obs), dtype=np.float64).reshape(1, -1)
        core.step(torch.as_tensor(a))  # new commanded lengths (stroke-clipped) and the model's shape there
        return core.lengths[0].cpu().numpy().copy()
