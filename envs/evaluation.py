"""Evaluation of policies on the batched envs, the scripted baselines, reports and schedule export.

Every evaluation runs E episodes at once: E environments in one :class:`BatchedCore`, each
recording its first episode only (finished envs keep being stepped with zero actions, their
numbers frozen). Metrics per episode: success (tip within the tolerance before the time limit),
final distance (mm), mean and largest total contact force (N), tip path length (mm), steps, failed
solves, and whether the first cylinder blocks the straight line from the start tip to the goal.

Baselines (issue 7):

* :class:`StraightLine` (Reach): move the tip straight toward the goal, step_mm per step at most.
* :class:`Detour` (Reach): the straight line, sliding around the cylinders it meets (tangent bug).
* :class:`ModelBased` (AirbagReach): solve the inverse model with the episode's obstacles for the
  goal once at the start, map the solution to gravity-compensated airbag lengths (clipped to the
  stroke; ``torchcont.actuation.geometry.airbag_lengths``) and move every airbag toward its length
  at the largest allowed rate.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

import torchcont as tc
from torchcont.actuation import geometry as airbags
from torchcont.model.obstacles import signed_distance

from ._core import BatchedCore

Policy = Callable[[BatchedCore, np.ndarray], np.ndarray]


class StraightLine:
    """Reach baseline: a = (goal − tip)·min(1, step_mm/|goal − tip|)/step_mm (straight tip motion)."""

    name = "straight-line"

    def __call__(self, core: BatchedCore, obs: np.ndarray) -> np.ndarray:
        delta = core.goal - core.sol.tip
        d = delta.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        step = delta * torch.clamp(core.step_mm / d, max=1.0)
        return (step / core.step_mm).cpu().numpy()


class Detour:
    """Reach baseline that goes around the cylinders: the straight line, with the tip sliding
    along the obstacles it meets (a tangent-bug rule on the inflated cylinders).

    Per step, u = (goal − tip)/‖goal − tip‖; for every cylinder whose clearance s = φ(tip) − d/2
    (the tip centreline's distance from the cylinder inflated by the robot's radius) is below
    ``influence_mm``, the component of u into the cylinder is removed with weight
    w = clamp((influence − s)/(influence − margin), 0, 1), and below ``margin_mm`` the tip is pushed
    back out by (margin − s). Where the goal lies straight behind a cylinder (the tangential part
    of u under ``tie_break``) the tip goes around the circumference, or over the nearer cap when
    that is shorter. Within 1.5 steps of the goal the tip goes straight (the goal itself is clear).
    A step whose solve failed (the tip did not move) is retried with a random sideways kick.
    The step length is ``step_mm``, or the remaining distance.
    """

    name = "detour"

    def __init__(self, margin_mm: float = 15.0, influence_mm: float = 45.0, tie_break: float = 0.35, seed: int = 0):
        if not 0 <= margin_mm < influence_mm:
            raise ValueError(f"need 0 ≤ margin_mm < influence_mm, got {margin_mm!r}, {influence_mm!r}")
        self.margin, self.influence, self.tie_break = float(margin_mm), float(influence_mm), float(tie_break)
        self.gen = torch.Generator().manual_seed(int(seed))
        self.last_tip: torch.Tensor | None = None

    def direction(self, core: BatchedCore, kick: bool = True) -> torch.Tensor:
        """(N, 3) unit tip direction of this step (``kick=False``: without the random retry kick,
        and without recording the tip: a deterministic label of the state, for imitation)."""
        tip, goal = core.sol.tip, core.goal
        delta = goal - tip
        dist = delta.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        u = delta / dist
        if core.K:
            cyl = core.cylinders()
            phi, nrm = signed_distance(cyl, tip[:, None])
            s = phi[..., 0] - 0.5 * core.robot.diameter  # (N, K) clearance, +inf for empty slots
            n = nrm[:, :, 0]  # (N, K, 3)
            w = ((self.influence - s) / (self.influence - self.margin)).clamp(0.0, 1.0)
            for k in range(core.K):
                nk, wk = n[:, k], w[:, k : k + 1]
                into = (u * nk).sum(-1, keepdim=True).clamp(max=0.0)
                u = u - wk * into * nk
                # goal straight behind: go around the circumference, or over the nearer cap
                a = cyl.direction[:, k]
                tang = u - (u * nk).sum(-1, keepdim=True) * nk
                blocked = (wk > 0) & (tang.norm(dim=-1, keepdim=True) < self.tie_break)
                around = torch.linalg.cross(a, nk)
                around = around * torch.where((around * delta).sum(-1, keepdim=True) < 0, -1.0, 1.0)
                axial = ((tip - cyl.point[:, k]) * a).sum(-1, keepdim=True)
                to_cap = (cyl.half_length[:, k : k + 1] - axial.abs()).clamp_min(0)  # along the axis
                radius = cyl.radius[:, k : k + 1] + 0.5 * core.robot.diameter
                over = torch.sign(axial + (axial == 0).double()) * a
                side = torch.where(to_cap < 0.5 * math.pi * radius, over, around)
                u = torch.where(blocked, u + self.tie_break * side, u)
                push = (self.margin - s[:, k : k + 1]).clamp(min=0.0) / core.step_mm
                u = u + torch.where(torch.isfinite(push), push, torch.zeros_like(push)) * nk
        if kick and self.last_tip is not None and self.last_tip.shape == tip.shape:
            stuck = ((tip - self.last_tip).norm(dim=-1, keepdim=True) < 1e-9) & (dist > core.tol)
            jolt = torch.randn(tip.shape, generator=self.gen, dtype=tip.dtype).to(tip.device)
            u = torch.where(stuck, u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12) + jolt, u)
        if kick:
            self.last_tip = tip.clone()
        u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return torch.where(dist < 1.5 * core.step_mm, delta / dist, u)

    def __call__(self, core: BatchedCore, obs: np.ndarray) -> np.ndarray:
        return self._action(core, True)

    def label(self, core: BatchedCore) -> np.ndarray:
        """The action without the kick (deterministic in the state; the teacher's label for BC)."""
        return self._action(core, False)

    def _action(self, core: BatchedCore, kick: bool) -> np.ndarray:
        delta = core.goal - core.sol.tip
        step = self.direction(core, kick) * torch.clamp(delta.norm(dim=-1, keepdim=True), max=core.step_mm)
        return (step / core.step_mm).cpu().numpy()


class ModelBased:
    """AirbagReach baseline: inverse model with contact → gravity-compensated lengths → move there."""

    name = "model-based"

    def __init__(self) -> None:
        self.target: torch.Tensor | None = None
        self.solve_status: torch.Tensor | None = None

    def plan(self, core: BatchedCore) -> None:
        sol = tc.solve(
            core.robot, core.goal, core.n, obstacles=core.cylinders(), config=core.lm_config, backend=core.backend
        )
        al = airbags.airbag_lengths(core.robot, sol, core.geometry, mode="gravity_compensated", clip=True)
        ok = sol.converged[:, None]
        self.target = torch.where(ok, al.flat(), core.lengths)  # a failed inverse solve: stay
        self.solve_status = sol.status

    def __call__(self, core: BatchedCore, obs: np.ndarray) -> np.ndarray:
        if self.target is None:
            self.plan(core)
        return ((self.target - core.lengths) / core.max_delta).clamp(-1.0, 1.0).cpu().numpy()


def metadata_path(path: Path) -> Path:
    """The metadata file of a saved model: ``model.json`` next to ``model.zip``."""
    return path.with_suffix(".json") if path.suffix == ".zip" else Path(str(path) + ".json")


def read_metadata(path: str | Path) -> dict:
    """The metadata (.json) of the saved model at ``path`` ({} if there is none), read strictly.

    Raises:
        ValueError: the file is not a JSON object (one line, naming the file).
    """
    from torchcont import _io

    meta_path = metadata_path(Path(path))
    if not meta_path.exists():
        return {}
    return _io.json_object(_io.load_json(meta_path, "policy metadata"), f"policy metadata {meta_path}")


def vecnormalize_path(path: str | Path, meta: dict) -> Path | None:
    """The VecNormalize statistics file that the metadata of model ``path`` names, or None.

    The file is unpickled, so it must be a plain file name in the model's own directory (no
    ``../``, no absolute path, no symbolic link out of it): a model's .json cannot make the loader
    run a pickle from elsewhere.

    Raises:
        ValueError: the name is not a plain file name, leaves the directory, or the file is missing.
    """
    norm = meta.get("vecnormalize")
    if norm is None or norm == "":
        return None
    folder = Path(path).parent
    if not isinstance(norm, str) or Path(norm).name != norm or norm in (".", ".."):
        raise ValueError(
            f"policy metadata {metadata_path(Path(path))}: vecnormalize must be a file name in {folder}, "
            f"got {norm!r:.80}"
        )
    file = folder / norm
    if file.resolve().parent != folder.resolve():
        raise ValueError(f"policy metadata: vecnormalize {norm!r} links out of {folder}; refusing to unpickle it")
    if not file.is_file():
        raise ValueError(f"policy metadata names vecnormalize {norm!r}, but {file} does not exist")
    return file


class SB3Policy:
    """A trained stable-baselines3 model (with its VecNormalize statistics, if saved) as a policy.

    ``deterministic``: act with the mean action (True) or sample the policy's distribution, as in
    training (False); None takes the model's metadata (``"deterministic"`` in its .json, default
    True). Sampling draws from a private torch RNG seeded with ``seed``, so an evaluation is
    repeatable and the global RNG is left alone.
    """

    def __init__(self, path: str | Path, device: str = "cpu", deterministic: bool | None = None, seed: int = 0) -> None:
        path = Path(path)
        meta_path = metadata_path(path)
        self.meta = read_metadata(path)
        config = self.meta.get("config", {})
        algo = str(config.get("algo", "ppo") if isinstance(config, dict) else "?").lower()
        from stable_baselines3 import PPO, SAC

        cls = {"ppo": PPO, "sac": SAC}.get(algo)
        if cls is None:
            raise ValueError(f"unknown algorithm {algo!r} in {meta_path}; expected 'ppo' or 'sac'")
        norm = vecnormalize_path(path, self.meta)  # checked before anything is unpickled
        try:
            self.model = cls.load(str(path), device=device)
        except Exception as exc:  # SB3 raises zipfile, pickle and torch errors for a damaged file
            raise ValueError(f"cannot load the {algo.upper()} policy {path}: {type(exc).__name__}: {exc}") from None
        self.obs_rms = None
        if norm is not None:
            import pickle

            with open(norm, "rb") as f:
                vn = pickle.load(f)
            self.obs_rms, self.clip_obs, self.epsilon = vn.obs_rms, vn.clip_obs, vn.epsilon
        self.deterministic = (
            bool(self.meta.get("deterministic", True)) if deterministic is None else bool(deterministic)
        )
        self._rng_state = torch.Generator().manual_seed(int(seed)).get_state()
        self.name = path.name if self.deterministic else f"{path.name} (stochastic)"

    def __call__(self, core: BatchedCore, obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is not None:
            obs = np.clip(
                (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon), -self.clip_obs, self.clip_obs
            ).astype(np.float32)
        if self.deterministic:
            action, _ = self.model.predict(obs, deterministic=True)
            return action
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self._rng_state)
            action, _ = self.model.predict(obs, deterministic=False)
            self._rng_state = torch.get_rng_state()
        return action


@dataclasses.dataclass
class EvalResult:
    """Per-episode numbers of one evaluation (arrays of length E) and what produced them."""

    policy: str
    env_id: str
    seed: int
    success: np.ndarray
    final_distance_mm: np.ndarray
    mean_contact_N: np.ndarray
    max_contact_N: np.ndarray
    path_length_mm: np.ndarray
    steps: np.ndarray
    failed_solves: np.ndarray
    blocked: np.ndarray
    n_obstacles: np.ndarray

    def summary(self, subset: np.ndarray | None = None) -> dict[str, float]:
        m = np.ones_like(self.success, bool) if subset is None else subset
        if not m.any():
            return {"episodes": 0}
        return {
            "episodes": int(m.sum()),
            "success_rate": float(self.success[m].mean()),
            "final_distance_mm_median": float(np.median(self.final_distance_mm[m])),
            "final_distance_mm_mean": float(self.final_distance_mm[m].mean()),
            "mean_contact_N": float(self.mean_contact_N[m].mean()),
            "max_contact_N": float(self.max_contact_N[m].max()),
            "path_length_mm_mean": float(self.path_length_mm[m].mean()),
            "steps_mean": float(self.steps[m].mean()),
            "failed_solves_per_episode": float(self.failed_solves[m].mean()),
        }


def blocked_mask(core: BatchedCore) -> torch.Tensor:
    """(N,) bool: obstacle slot 0 exists and crosses the straight segment from the tip to the goal."""
    if core.K == 0:
        return torch.zeros(core.N, dtype=torch.bool, device=core.device)
    s = torch.linspace(0, 1, 64, dtype=torch.float64, device=core.device)[None, :, None]
    line = core.sol.tip[:, None] + s * (core.goal - core.sol.tip)[:, None]
    phi, _ = signed_distance(core.cylinders(), line)
    return core.obs_mask[:, 0] & (phi[:, 0].amin(-1) < 0.5 * core.robot.diameter)


def run_episodes(
    core: BatchedCore,
    policy: Policy,
    seed: int,
    env_id: str,
    frames: list | None = None,
    frame_env: int = 0,
    record_tips: list | None = None,
    record_solutions: list | None = None,
    progress: bool = False,
) -> EvalResult:
    """Run one episode in each of the core's N envs (seeded) under ``policy``.

    ``frames`` (a list) collects rgb frames of env ``frame_env`` (matplotlib needed);
    ``record_tips`` / ``record_solutions`` collect env ``frame_env``'s tip and Solution per step.
    ``progress``: a tqdm bar on stderr of the finished episodes, with the step count.
    """
    bar = None
    if progress:
        from tqdm import tqdm

        name = getattr(policy, "name", type(policy).__name__)
        bar = tqdm(total=core.N, unit="episode", desc=f"{name} on {env_id}", dynamic_ncols=True, leave=False)
    gen = torch.Generator().manual_seed(int(seed))
    core.reset_envs(None, gen)
    N = core.N
    blocked = blocked_mask(core).cpu().numpy()
    n_obst = core.obs_mask.sum(1).cpu().numpy()
    active = np.ones(N, bool)
    success = np.zeros(N, bool)
    final = core.distance.cpu().numpy().copy()
    contact_sum, contact_max = np.zeros(N), np.zeros(N)
    path, steps, failed = np.zeros(N), np.zeros(N, int), np.zeros(N, int)
    tip = core.sol.tip.clone()
    if isinstance(policy, ModelBased):
        policy.target = None

    def snap():
        if frames is not None:
            from .render import render_rgb

            frames.append(render_rgb(core, frame_env))
        if record_tips is not None:
            record_tips.append(core.sol.tip[frame_env].cpu().numpy().copy())
        if record_solutions is not None:
            record_solutions.append(core.sol.index(torch.tensor([frame_env], device=core.device)))

    snap()
    while active.any():
        obs = core.observe().cpu().numpy()
        a = np.asarray(policy(core, obs), dtype=np.float64)
        a[~active] = 0.0
        r = core.step(torch.as_tensor(a, device=core.device))
        moved = (core.sol.tip - tip).norm(dim=-1).cpu().numpy()
        tip = core.sol.tip.clone()
        cf = r.contact_force.cpu().numpy()
        done = (r.terminated | r.truncated).cpu().numpy()
        f = r.failed.cpu().numpy()
        act = active
        path[act] += moved[act]
        contact_sum[act] += cf[act]
        contact_max[act] = np.maximum(contact_max[act], cf[act])
        steps[act] += 1
        failed[act] += f[act]
        final[act] = r.distance.cpu().numpy()[act]
        success[act] |= r.success.cpu().numpy()[act]
        if active[frame_env]:
            snap()
        if bar is not None:
            bar.update(int((active & done).sum()))
            bar.set_postfix(step=int(steps.max()), success=int(success.sum()))
        active = active & ~done
    if bar is not None:
        bar.close()
    return EvalResult(
        policy=getattr(policy, "name", type(policy).__name__),
        env_id=env_id,
        seed=int(seed),
        success=success,
        final_distance_mm=final,
        mean_contact_N=contact_sum / np.maximum(steps, 1),
        max_contact_N=contact_max,
        path_length_mm=path,
        steps=steps,
        failed_solves=failed,
        blocked=blocked,
        n_obstacles=n_obst,
    )


def env_kwargs_from_config(env_id: str, kwargs: dict) -> dict:
    """An env's keyword arguments from JSON-style values: ``obstacles``/``rewards`` as dicts of
    :class:`ObstacleSampling`/:class:`RewardWeights` fields, ``robot`` as a dict of
    :class:`torchcont.Robot` fields that replace the env's default robot."""
    from ._core import ObstacleSampling, RewardWeights
    from .airbag_reach import default_robot

    kw = dict(kwargs)
    if isinstance(kw.get("obstacles"), dict):
        o = dict(kw["obstacles"])
        for k in ("radius_mm", "length_mm"):
            if k in o:
                o[k] = tuple(o[k])
        kw["obstacles"] = ObstacleSampling(**o)
    if isinstance(kw.get("rewards"), dict):
        kw["rewards"] = RewardWeights(**kw["rewards"])
    if isinstance(kw.get("robot"), dict):
        base = default_robot() if env_id == "TorchCont/AirbagReach-v0" else tc.Robot.paper()
        kw["robot"] = dataclasses.replace(base, **kw["robot"])
    return kw


def load_robot_file(path: str | Path, env_id: str) -> tuple[tc.Robot, airbags.AirbagGeometry, Any]:
    """(robot, airbag geometry, timing model or None) of a ``--robot`` file for the env ``env_id``: a
    calibration.json (``torchcont calibrate``) or a JSON object of :class:`torchcont.Robot` fields.

    The envs map airbag lengths with the default layout (:class:`~torchcont.actuation.geometry.AirbagGeometry`),
    so AirbagReach refuses a calibration whose layout differs from it rather than ignore the fit.

    Raises:
        ValueError: a file that is neither (one line naming the file), or such a layout for AirbagReach.
    """
    from torchcont.calibration import result

    try:
        if result.is_calibration(path):
            robot, geometry, timing = result.load(path)
        else:
            robot, geometry, timing = result.load_robot(path), airbags.AirbagGeometry(), None
    except (ValueError, OSError) as exc:
        raise ValueError(f"--robot {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from exc
    if env_id == "TorchCont/AirbagReach-v0" and geometry != airbags.AirbagGeometry():
        raise ValueError(
            f"--robot {path}: AirbagReach uses the default airbag layout {airbags.AirbagGeometry()}, "
            f"the calibration has {geometry}"
        )
    return robot, geometry, timing


def make_core(env_id: str, num_envs: int, device: str = "cpu", **env_kwargs: Any) -> BatchedCore:
    from .vec import _core_class

    return _core_class(env_id)(num_envs=num_envs, device=device, **env_kwargs)


def write_report(results: list[EvalResult], out: Path, frames: list | None = None) -> Path:
    """``report.md`` (+ ``results.json``, ``frame_XXX.png``) in ``out``; returns the report path."""
    out.mkdir(parents=True, exist_ok=True)
    rows, data = [], {}
    for res in results:
        for label, m in (("all", None), ("blocked", res.blocked), ("not blocked", ~res.blocked)):
            s = res.summary(m)
            data.setdefault(res.policy, {})[label] = s
            if s["episodes"] == 0:
                continue
            rows.append(
                f"| {res.policy} | {label} | {s['episodes']} | {100 * s['success_rate']:.1f} % | "
                f"{s['final_distance_mm_median']:.1f} | {s['mean_contact_N']:.3f} | {s['max_contact_N']:.3f} | "
                f"{s['path_length_mm_mean']:.0f} | {s['steps_mean']:.1f} | {s['failed_solves_per_episode']:.2f} |"
            )
    head = (
        f"# Evaluation on {results[0].env_id} (seed {results[0].seed})\n\n"
        "Episodes run in one batched env; 'blocked': the first cylinder crosses the straight line from the "
        "start tip to the goal.\n\n"
        "| policy | episodes | n | success | final distance median (mm) | mean contact (N) | max contact (N) "
        "| path length (mm) | steps | failed solves / episode |\n|---|---|---|---|---|---|---|---|---|---|\n"
    )
    text = head + "\n".join(rows) + "\n"
    if frames:
        import matplotlib.image as mpimg

        for k, img in enumerate(frames):
            mpimg.imsave(out / f"frame_{k:03d}.png", img)
        text += f"\nFrames of episode 0 ({results[0].policy}): `frame_000.png` … `frame_{len(frames) - 1:03d}.png`.\n"
    (out / "results.json").write_text(json.dumps(data, indent=2))
    path = out / "report.md"
    path.write_text(text)
    return path


def chosen_path_schedule(
    robot: tc.Robot,
    solutions: list[tc.Solution],
    clip: bool = False,
    geometry: airbags.AirbagGeometry | None = None,
    **kw: Any,
):
    """The airbag :class:`~torchcont.actuation.schedule.Schedule` of a rolled-out configuration path.

    The configurations are the env's own (with contact), mapped to geometric airbag lengths (Eq. G1,
    the planner's default mode); row 0 is the start. Uses
    :func:`torchcont.actuation.planning.build_schedule`, which refuses lengths outside the stroke
    unless ``clip``. ``geometry``: the airbag layout (default :class:`~torchcont.actuation.geometry.AirbagGeometry`).
    """
    from torchcont.actuation.planning import build_schedule

    sols = tc.Solution.cat([_strip(s) for s in solutions])
    al = airbags.airbag_lengths(robot, sols, geometry, clip=clip)
    meta = {
        "torchcont": tc.__version__,
        "source": "torchcont rl export-schedule",
        "robot": robot.to_dict(),
        "tips_mm": sols.tip.tolist(),
        "mode": "geometric",
    }
    return build_schedule(al.flat(), clip=clip, metadata=meta, **kw)


def _strip(sol: tc.Solution) -> tc.Solution:
    """Only the fields that concatenate whatever the obstacle count (contacts sized by the obstacles)."""
    kw = {f.name: getattr(sol, f.name) for f in dataclasses.fields(tc.Solution)}
    B, n1 = sol.positions.shape[:2]
    for name, v in list(kw.items()):
        if isinstance(v, torch.Tensor) and name not in (
            "positions",
            "quaternions",
            "tip_force",
            "contact_forces",
            "status",
            "iterations",
            "residual",
            "tip_error",
            "curvature",
            "penetration",
            "outer_iterations",
        ):
            kw[name] = v.new_zeros((B,) + (0,) * (v.dim() - 1))
    return tc.Solution(**kw)


__all__ = [
    "Detour",
    "EvalResult",
    "ModelBased",
    "SB3Policy",
    "StraightLine",
    "blocked_mask",
    "chosen_path_schedule",
    "env_kwargs_from_config",
    "make_core",
    "run_episodes",
    "write_report",
]
