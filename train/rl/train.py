"""Train PPO or SAC on a batched torchcont env from a JSON config (issue 7).

    python train/rl/train.py train/rl/ppo_reach.json [--set total_timesteps=4096 --set num_envs=16] [--out DIR]

Config keys (see ``ppo_reach.json``): ``name``, ``algo`` ("ppo" | "sac"), ``env_id``, ``num_envs``,
``total_timesteps``, ``seed``, ``device`` (solver and policy), ``env_kwargs`` (the env's arguments;
``obstacles`` and ``rewards`` as dicts of :class:`torchcont.envs.ObstacleSampling` /
:class:`torchcont.envs.RewardWeights`
fields, ``robot`` as a dict of :class:`torchcont.Robot` fields replacing the env's default robot),
``algo_kwargs`` (passed to the SB3 constructor), ``vec_normalize`` (VecNormalize arguments or
null), ``eval`` (``num_envs``, ``seed``, ``eval_freq_steps``, ``n_eval_episodes``),
``checkpoint_freq_steps`` (optional: model and VecNormalize snapshots in ``checkpoints/``).
``bc_pretrain`` (optional, PPO: behaviour cloning of a scripted baseline first, with
DAgger rounds, see :func:`behaviour_cloning`). ``init_from`` (optional, instead of ``bc_pretrain``):
a trained model's .zip whose weights start the training (fine-tuning), with the observation and
return statistics of its VecNormalize file (named in its .json); the architecture in
``algo_kwargs`` must match. ``eval.deterministic`` (default true): the EvalCallback's action mode.
Ctrl-C in a terminal (SIGINT; a background job of a non-interactive shell ignores it) stops the
training and still writes the model, its statistics and metadata (``"interrupted": true``).
``--set key=value`` overrides a key (dots for nesting, the value parsed as JSON).

Writes to ``--out`` (default ``train/logs/<name>``): ``progress.csv`` (SB3's CSV logger: rollout
and train statistics, ``eval/mean_reward`` and ``eval/success_rate`` of the EvalCallback),
``evaluations.npz``, ``best_model.zip``, the final ``model.zip`` with ``vecnormalize.pkl`` and
``model.json`` (metadata: torchcont, torch and SB3 versions, robot, env and training config,
date, timesteps, wall time, env steps/s).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # torchcont itself when run from a checkout without pip install
    sys.path.insert(0, str(ROOT))


def load_config(path: str, overrides: list[str]) -> dict:
    from torchcont import _io

    try:
        cfg = _io.json_object(_io.load_json(path, "config"), f"config {path}")
    except ValueError as exc:
        raise SystemExit(f"train.py: error: {exc}") from None
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"train.py: error: --set needs key=value, got {item!r}")
        try:
            v = _io.loads_json(value, f"--set {key}")
        except ValueError:  # not JSON: the text itself (a name, a path)
            v = value
        node = cfg
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = v
    return cfg


def env_kwargs(cfg: dict) -> dict:
    """The env's keyword arguments from the config (dicts → ObstacleSampling, RewardWeights, Robot)."""
    from torchcont.envs.evaluation import env_kwargs_from_config

    return env_kwargs_from_config(cfg["env_id"], cfg.get("env_kwargs", {}))


def build_envs(cfg: dict):
    import torchcont.envs as envs
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    kw = env_kwargs(cfg)
    dev = cfg.get("device", "cpu")
    train_env = VecMonitor(envs.make_vec(cfg["env_id"], cfg["num_envs"], seed=cfg["seed"], device=dev, **kw))
    ev = cfg.get("eval", {})
    eval_env = VecMonitor(
        envs.make_vec(cfg["env_id"], ev.get("num_envs", 8), seed=ev.get("seed", cfg["seed"] + 1000), device=dev, **kw)
    )
    vn = cfg.get("vec_normalize")
    if vn:
        train_env = VecNormalize(train_env, **vn)
        eval_env = VecNormalize(
            eval_env, training=False, norm_reward=False, **{k: v for k, v in vn.items() if k == "norm_obs"}
        )
    return train_env, eval_env


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", help="JSON config (train/rl/*.json)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--out", help="output directory (default train/logs/<name>)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.set)

    import stable_baselines3 as sb3
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.logger import configure

    import torchcont as tc

    algo = {"ppo": PPO, "sac": SAC}.get(cfg["algo"].lower())
    if algo is None:
        raise SystemExit(f"train.py: error: algo must be 'ppo' or 'sac', got {cfg['algo']!r}")
    out = Path(args.out or ROOT / "train" / "logs" / cfg["name"])
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg["seed"])
    train_env, eval_env = build_envs(cfg)
    model = algo(
        "MlpPolicy", train_env, seed=cfg["seed"], device=cfg.get("device", "cpu"), **cfg.get("algo_kwargs", {})
    )
    model.set_logger(configure(str(out), ["csv", "stdout"]))
    if cfg.get("init_from"):
        if cfg.get("bc_pretrain"):
            raise SystemExit("train.py: error: give either init_from or bc_pretrain, not both")
        start_from(model, train_env, Path(cfg["init_from"]))
    if cfg.get("bc_pretrain"):
        w0, c0 = time.perf_counter(), time.process_time()
        bc = behaviour_cloning(model, train_env, cfg["bc_pretrain"], cfg["seed"])
        bc["wall_s"], bc["cpu_s"] = time.perf_counter() - w0, time.process_time() - c0
        (out / "bc_pretrain.json").write_text(json.dumps(bc, indent=2))
        model.save(str(out / "bc_model.zip"))  # the cloned policy before RL, for comparison
        if cfg.get("vec_normalize"):
            train_env.save(str(out / "bc_vecnormalize.pkl"))
        print(f"behaviour cloning of the {bc['teacher']} baseline: {bc}")
    ev = cfg.get("eval", {})
    freq = max(1, int(ev.get("eval_freq_steps", 50_000)) // cfg["num_envs"])  # EvalCallback counts vec steps
    callback = EvalCallback(
        eval_env,
        n_eval_episodes=int(ev.get("n_eval_episodes", 32)),
        eval_freq=freq,
        log_path=str(out),
        best_model_save_path=str(out),
        deterministic=bool(ev.get("deterministic", True)),
        verbose=0,
    )
    every = int(cfg.get("checkpoint_freq_steps", 0))
    if every > 0:  # a long run that is stopped keeps its latest policy and normalisation statistics
        ckpt = CheckpointCallback(
            max(1, every // cfg["num_envs"]),
            str(out / "checkpoints"),
            name_prefix=cfg["name"],
            save_vecnormalize=bool(cfg.get("vec_normalize")),
        )
        callback = CallbackList([callback, ckpt])
    t0 = time.perf_counter()
    interrupted = False
    try:
        if int(cfg["total_timesteps"]) > 0:  # 0: the behaviour-cloned policy is the result
            model.learn(total_timesteps=int(cfg["total_timesteps"]), callback=callback)
    except KeyboardInterrupt:  # Ctrl-C / SIGINT: keep what was trained, marked as such
        interrupted = True
        print(f"interrupted at {model.num_timesteps} steps: saving the model as it is", file=sys.stderr)
    wall = time.perf_counter() - t0
    model.save(str(out / "model.zip"))
    norm = None
    if cfg.get("vec_normalize"):
        norm = "vecnormalize.pkl"
        train_env.save(str(out / norm))
    meta = {
        "torchcont": tc.__version__,
        "torch": torch.__version__,
        "stable_baselines3": sb3.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "config": cfg,
        "robot": train_env.unwrapped.core.robot.to_dict() if hasattr(train_env, "unwrapped") else None,
        "num_timesteps": int(model.num_timesteps),
        "interrupted": interrupted,
        "wall_s": wall,
        "env_steps_per_s": model.num_timesteps / wall,
        "vecnormalize": norm,
        "deterministic": bool(ev.get("deterministic", True)),  # how the evaluations acted
        "last_eval_success_rate": _last_success(out),
    }
    (out / "model.json").write_text(json.dumps(meta, indent=2, default=str))
    print(f"trained {model.num_timesteps} steps in {wall:.1f} s ({meta['env_steps_per_s']:.0f} steps/s) → {out}")
    return 0


def start_from(model, train_env, path: Path) -> None:
    """Load the weights of the model at ``path`` (.zip) into ``model`` and, if its metadata names
    one, the observation and return statistics of its VecNormalize file into ``train_env``."""
    import pickle

    if not path.exists():
        raise SystemExit(f"train.py: error: init_from: no such file {str(path)!r}")
    model.set_parameters(str(path), exact_match=True, device=model.device)
    from torchcont.envs.evaluation import read_metadata, vecnormalize_path

    try:
        norm = vecnormalize_path(path, read_metadata(path))
    except ValueError as exc:
        raise SystemExit(f"train.py: error: init_from: {exc}") from None
    if norm:
        if not hasattr(train_env, "obs_rms"):
            raise SystemExit("train.py: error: init_from has VecNormalize statistics; set vec_normalize in the config")
        with open(norm, "rb") as f:
            vn = pickle.load(f)
        train_env.obs_rms, train_env.ret_rms = vn.obs_rms, vn.ret_rms
    print(f"started from {path}" + (f" with {norm.name}" if norm else ""), flush=True)


TEACHERS = ("straight-line", "detour", "plan-then-feedback")


def make_teacher(name: str, seed: int, kwargs: dict | None = None):
    """The scripted teacher ``name`` of :data:`TEACHERS` (plan-then-feedback: AirbagReach, ``airbag_teacher.py``)."""
    from torchcont.envs.evaluation import Detour, StraightLine

    if name not in TEACHERS:
        raise SystemExit(f"train.py: error: bc_pretrain.teacher must be one of {TEACHERS}, got {name!r}")
    if name == "plan-then-feedback":
        import importlib.util

        spec = importlib.util.spec_from_file_location("airbag_teacher", Path(__file__).with_name("airbag_teacher.py"))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.PlanThenFeedback(**(kwargs or {}))
    return Detour(seed=seed) if name == "detour" else StraightLine()


def behaviour_cloning(model, train_env, bc: dict, seed: int) -> dict:
    """Pretrain a PPO actor (and critic) on a scripted baseline before RL.

    Round 0 rolls out ``steps`` vec steps of the teacher (``torchcont.envs.evaluation.StraightLine``,
    ``Detour`` or ``airbag_teacher.PlanThenFeedback``) with Gaussian action noise ``noise`` in the
    training env (which also warms up VecNormalize's statistics); each of the ``dagger_rounds``
    further rounds rolls out the current student (noise ``dagger_noise``) and labels the states it
    visits with the teacher's action (DAgger: the student learns to recover from its own mistakes).
    The labels are the teacher's deterministic action (``Detour.label``: without its random kick out
    of a failed step). After every round the actor's mean is fitted to the teacher's action at every
    state collected so far (MSE, ``epochs`` passes, Adam at ``lr``) and the critic to the discounted
    returns of the rollouts (bootstrapped with 0 where a collection stops); at the end the policy's
    log std is set to ``log_std``.

    Config keys: teacher ("straight-line", default, "detour", or "plan-then-feedback" for AirbagReach,
    with ``teacher_kwargs`` for :class:`airbag_teacher.PlanThenFeedback`), steps (200), noise (0.3),
    dagger_rounds (0), dagger_steps (= steps), dagger_noise (0.1), epochs (20), batch_size (2048),
    lr (1e-3), log_std (−1.2). Returns the fit's final losses and each round's success rate.
    """
    import numpy as np
    import torch

    teacher = bc.get("teacher", "straight-line")
    base = make_teacher(teacher, seed, bc.get("teacher_kwargs"))
    core = train_env.unwrapped.core
    rng = np.random.default_rng(seed)
    steps = int(bc.get("steps", 200))
    policy = model.policy
    gamma = model.gamma
    obs_all, act_all, ret_all, rates = [], [], [], []
    train_env.reset()
    for rnd in range(1 + int(bc.get("dagger_rounds", 0))):
        noise = float(bc.get("noise", 0.3)) if rnd == 0 else float(bc.get("dagger_noise", 0.1))
        raw, target, rewards, dones, successes = [], [], [], [], []
        for _ in range(steps if rnd == 0 else int(bc.get("dagger_steps", steps))):
            o = train_env.get_original_obs().copy()
            raw.append(o)
            target.append(base.label(core) if hasattr(base, "label") else base(core, None))
            if rnd == 0:  # the teacher acts (the label itself, but for the detour's random kick)
                act = base(core, None) if teacher == "detour" else target[-1]
            else:  # the student acts
                with torch.no_grad():
                    o_t = torch.as_tensor(train_env.normalize_obs(o), dtype=torch.float32)
                    act = policy.get_distribution(o_t).distribution.mean.numpy()
            act = np.clip(act + noise * rng.standard_normal(act.shape), -1.0, 1.0).astype(np.float32)
            _, r, d, infos = train_env.step(act)
            rewards.append(r)
            dones.append(d)
            successes += [bool(i.get("is_success")) for i, dd in zip(infos, d, strict=True) if dd]
        ret = np.zeros_like(rewards[0])
        returns = []
        for r, d in zip(reversed(rewards), reversed(dones), strict=True):
            ret = r + gamma * (1.0 - d) * ret
            returns.append(ret.copy())
        returns.reverse()
        obs_all.append(np.concatenate(raw))
        act_all.append(np.concatenate(target))
        ret_all.append(np.concatenate(returns))
        rates.append(float(np.mean(successes)) if successes else None)
        loss_pi, loss_v = _fit(policy, train_env, obs_all, act_all, ret_all, bc, seed + rnd)
        print(
            f"behaviour cloning round {rnd}: {sum(map(len, obs_all))} states, success of the rollouts "
            f"{rates[-1]}, actor MSE {loss_pi:.2e}",
            flush=True,
        )
    with torch.no_grad():
        policy.log_std.fill_(float(bc.get("log_std", -1.2)))
    return {
        "teacher": teacher,
        "samples": int(sum(map(len, obs_all))),
        "actor_mse": loss_pi,
        "critic_mse": loss_v,
        "collection_success_rate": rates[0],
        "dagger_success_rates": rates[1:],
    }


def _fit(policy, train_env, obs_all, act_all, ret_all, bc: dict, seed: int) -> tuple[float, float]:
    """Fit the actor's mean to the teacher's actions and the critic to the returns (MSE, Adam)."""
    import numpy as np
    import torch

    obs = torch.as_tensor(train_env.normalize_obs(np.concatenate(obs_all)), dtype=torch.float32)
    act = torch.as_tensor(np.concatenate(act_all), dtype=torch.float32)
    ret = torch.as_tensor(np.concatenate(ret_all), dtype=torch.float32)
    opt = torch.optim.Adam(policy.parameters(), lr=float(bc.get("lr", 1e-3)))
    gen = torch.Generator().manual_seed(seed)
    bs = int(bc.get("batch_size", 2048))
    for _ in range(int(bc.get("epochs", 20))):
        for idx in torch.randperm(len(obs), generator=gen).split(bs):
            mean = policy.get_distribution(obs[idx]).distribution.mean
            values = policy.predict_values(obs[idx])[:, 0]
            loss_pi = ((mean - act[idx]) ** 2).mean()
            loss_v = ((values - ret[idx]) ** 2).mean()
            opt.zero_grad()
            (loss_pi + 0.5 * loss_v).backward()
            opt.step()
    return float(loss_pi.detach()), float(loss_v.detach())


def _last_success(out: Path):
    import numpy as np

    f = out / "evaluations.npz"
    if not f.exists():
        return None
    d = np.load(f)
    if "successes" not in d or len(d["successes"]) == 0:
        return None
    return float(np.mean(d["successes"][-1]))


if __name__ == "__main__":
    raise SystemExit(main())
