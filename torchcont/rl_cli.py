"""``torchcont rl …``: evaluate RL policies on the torchcont envs and export a chosen path as a valve schedule.

Subcommands::

    torchcont rl evaluate --policy PATH|straight-line|detour|model-based [--env ID] [--episodes 200]
                          [--seed S] [--out DIR] [--no-baseline] [--frames] [--robot calibration.json]
    torchcont rl export-schedule --policy PATH|straight-line|detour --out schedule.json [--seed S] [--clip]
                                 [--robot calibration.json]

``evaluate`` runs the episodes in one batched env (``torchcont.envs.evaluation``), with the scripted baselines
of the env on the same seeded episodes (for Reach the straight-line tip motion and the detour that
slides around the cylinders, for AirbagReach the model-based controller), prints the success rate,
final distance, contact force and path length, and writes ``report.md``, ``results.json`` and
(``--frames``) PNG frames of episode 0 to ``--out``. ``export-schedule`` rolls out one Reach
episode, maps the configurations it passed through (with contact) to airbag lengths and writes the
valve schedule (``torchcont.actuation.planning.build_schedule``) that ``torchcont hardware`` accepts.
``--robot`` (a calibration.json or Robot fields) replaces the env's robot (and a policy's recorded
one); ``export-schedule`` also takes its airbag layout and timing model (``--timing`` wins).

Needs gymnasium and stable-baselines3 (``pip install -e ".[rl]"``, which installs the envs as
``torchcont.envs``). Progress goes to stderr (``--no-progress``: none). Exit status (docs/cli.md):
0 ok, 1 the request could not be met (an exported episode that missed its goal, or whose airbag
lengths leave the stroke without ``--clip``), 2 bad input; errors are one line on stderr,
``torchcont: error: …``. A policy's ``.json`` may name its VecNormalize file only inside the
policy's own directory (that file is unpickled).

Example:
    >>> import argparse
    >>> sub = argparse.ArgumentParser(prog="torchcont").add_subparsers(dest="command")
    >>> _ = add_parser(sub)
    >>> sub.choices["rl"].parse_args(["evaluate", "--policy", "straight-line", "--episodes", "4"]).episodes
    4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

BASELINES = ("straight-line", "detour", "model-based")
REACH_BASELINES = ("straight-line", "detour")
ENV_IDS = ("TorchCont/Reach-v0", "TorchCont/AirbagReach-v0")


def _err(msg: str) -> None:
    print(f"torchcont: error: {msg}", file=sys.stderr)


def _envs():
    """The env package ``torchcont.envs`` and its ``evaluation`` module."""
    try:
        import torchcont.envs as envs
        import torchcont.envs.evaluation as evaluation
    except ImportError as exc:
        raise ImportError(
            "torchcont rl needs gymnasium, stable-baselines3 and torchcont.envs: "
            f'pip install -e ".[rl]" in the repository: {exc}'
        ) from exc
    return envs, evaluation


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``rl`` with its subcommands to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "rl",
        help="evaluate RL policies, export a chosen path as an airbag schedule",
        description="Reinforcement learning on the torchcont environments (envs/, train/rl/).",
    )
    sub = p.add_subparsers(dest="rl_command", required=True)

    q = sub.add_parser("evaluate", help="success rate, distance, contact force and path length vs the baseline")
    q.add_argument(
        "--policy", required=True, help="a trained model (.zip with its .json) or straight-line|detour|model-based"
    )
    q.add_argument("--env", choices=ENV_IDS, help="env id (default: the model's, or the baseline's env)")
    q.add_argument("--episodes", type=int, default=200, help="episodes (default 200)")
    q.add_argument("--seed", type=int, default=12345, help="seed of the held-out episodes (default 12345)")
    q.add_argument("--out", default="reports/rl", help="report directory (default reports/rl)")
    q.add_argument("--no-baseline", action="store_true", help="do not run the scripted baseline")
    q.add_argument("--frames", action="store_true", help="write PNG frames of episode 0 (needs matplotlib)")
    q.add_argument("--max-steps", type=int, help="episode time limit (default: the env's or the model's)")
    q.add_argument("--device", default="cpu", help="solver device (default cpu)")
    q.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _robot_option(q)
    _action_mode(q)

    q = sub.add_parser("export-schedule", help="roll out one Reach episode and write its airbag valve schedule")
    q.add_argument("--policy", required=True, help="a trained Reach model (.zip) or straight-line|detour")
    q.add_argument("--seed", type=int, default=0, help="seed of the episode (default 0)")
    q.add_argument("--out", required=True, metavar="JSON", help="where to write the schedule")
    q.add_argument("--clip", action="store_true", help="clip airbag lengths outside 35-100 mm (and record it)")
    q.add_argument("--timing", metavar="JSON", help="timing parameters from 'airbags calibrate' (default placeholders)")
    _robot_option(q)
    _action_mode(q)
    return p


def _robot_option(q: argparse.ArgumentParser) -> None:
    q.add_argument(
        "--robot",
        metavar="JSON",
        help="Robot fields or a calibration.json (default: the env's robot: the paper's for Reach, the stand-in "
        "for AirbagReach)",
    )


def _action_mode(q: argparse.ArgumentParser) -> None:
    """--stochastic / --deterministic (default None: the model's metadata decides)."""
    m = q.add_mutually_exclusive_group()
    m.add_argument(
        "--stochastic",
        dest="deterministic",
        action="store_false",
        default=None,
        help="sample the trained policy's actions (seeded) instead of its mean action",
    )
    m.add_argument(
        "--deterministic",
        dest="deterministic",
        action="store_true",
        help="the mean action (default unless the model's metadata says otherwise)",
    )


def run(args: argparse.Namespace) -> int:
    """Run an ``rl`` subcommand; returns the exit status."""
    try:
        if args.rl_command == "evaluate":
            return _evaluate(args)
        if args.rl_command == "export-schedule":
            return _export(args)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        _err(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return 2
    _err(f"unknown rl command {args.rl_command!r}")
    return 2


def _policy(spec: str, ev, env_id: str | None, device: str, deterministic: bool | None = None,
            default_env: str | None = None):  # fmt: skip
    """(policy, env_id, env_kwargs) for a baseline name or a model path (``default_env``: the env of a policy
    whose metadata names none, where no ``env_id`` is given)."""
    if spec == "straight-line":
        return ev.StraightLine(), env_id or ENV_IDS[0], {}
    if spec == "detour":
        return ev.Detour(), env_id or ENV_IDS[0], {}
    if spec == "model-based":
        return ev.ModelBased(), env_id or ENV_IDS[1], {}
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"--policy {spec!r}: no such file (or use one of {', '.join(BASELINES)})")
    pol = ev.SB3Policy(path, device="cpu", deterministic=deterministic)
    cfg = pol.meta.get("config", {})
    trained = cfg.get("env_id")
    if env_id is not None and trained is not None and env_id != trained:
        raise ValueError(f"--policy {spec!r} was trained on {trained}, not {env_id}")
    env = env_id or trained or default_env
    if env not in ENV_IDS:
        raise ValueError(f"cannot tell the env of {spec!r}: pass --env")
    return pol, env, ev.env_kwargs_from_config(env, cfg.get("env_kwargs", {}))


def _evaluate(args) -> int:
    from . import _io

    if args.episodes < 1:
        raise ValueError(f"--episodes must be ≥ 1, got {args.episodes}")
    args.device = str(_io.device(args.device))
    _, ev = _envs()
    policy, env_id, kw = _policy(args.policy, ev, args.env, args.device, args.deterministic)
    if isinstance(policy, (ev.StraightLine, ev.Detour)) and env_id != ENV_IDS[0]:
        raise ValueError(f"{args.policy} is a Reach baseline (TorchCont/Reach-v0)")
    if isinstance(policy, ev.ModelBased) and env_id != ENV_IDS[1]:
        raise ValueError("model-based is an AirbagReach baseline (TorchCont/AirbagReach-v0)")
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise ValueError(f"--max-steps must be ≥ 1, got {args.max_steps}")
        kw["max_episode_steps"] = args.max_steps
    if args.robot is not None:
        kw["robot"] = ev.load_robot_file(args.robot, env_id)[0]
    results, frames = [], [] if args.frames else None
    runs = [policy]
    if not args.no_baseline and args.policy not in BASELINES:
        runs += [ev.StraightLine(), ev.Detour()] if env_id == ENV_IDS[0] else [ev.ModelBased()]
    show = not args.no_progress
    if show:  # the first line within seconds: what runs, and how much of it (a few minutes at 200 episodes)
        names = ", ".join(getattr(p, "name", type(p).__name__) for p in runs)
        print(f"evaluating {names} on {env_id}: {args.episodes} episodes each, seed {args.seed}", file=sys.stderr)
    for k, pol in enumerate(runs):
        core = ev.make_core(env_id, args.episodes, device=args.device, **kw)
        results.append(ev.run_episodes(core, pol, args.seed, env_id, frames=frames if k == 0 else None, progress=show))
        if show:
            s = results[-1].summary()
            print(f"  {results[-1].policy}: success {100 * s['success_rate']:.1f} %", file=sys.stderr)
    path = ev.write_report(results, Path(args.out), frames)
    for res in results:
        s, b = res.summary(), res.summary(res.blocked)
        line = (
            f"{res.policy}: success {100 * s['success_rate']:.1f} % of {s['episodes']}, "
            f"final distance median {s['final_distance_mm_median']:.1f} mm, mean contact {s['mean_contact_N']:.3f} N, "
            f"path {s['path_length_mm_mean']:.0f} mm"
        )
        if b["episodes"]:
            line += f"; blocked: success {100 * b['success_rate']:.1f} % of {b['episodes']}"
        print(line)
    print(f"report: {path}")
    return 0


def _export(args) -> int:
    _, ev = _envs()
    policy, env_id, kw = _policy(args.policy, ev, None, "cpu", args.deterministic, default_env=ENV_IDS[0])
    if env_id != ENV_IDS[0] or isinstance(policy, ev.ModelBased):
        raise ValueError("export-schedule takes a Reach policy (TorchCont/Reach-v0), straight-line or detour")
    from torchcont.actuation.timing import TimingModel

    layout, timing = {}, None
    if args.robot is not None:
        kw["robot"], layout["geometry"], timing = ev.load_robot_file(args.robot, env_id)
    timing = TimingModel.load(args.timing) if args.timing else timing
    core = ev.make_core(env_id, 1, **kw)
    sols: list = []
    res = ev.run_episodes(core, policy, args.seed, env_id, record_solutions=sols)
    try:
        schedule = ev.chosen_path_schedule(core.robot, sols, clip=args.clip, timing=timing, **layout)
    except ValueError as exc:  # lengths outside the stroke: the request cannot be met (exit 1, not bad input)
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        _err(msg.replace("pass clip=True to clip", "pass --clip to clip them"))
        return 1
    schedule.metadata["episode"] = {
        "seed": args.seed,
        "policy": res.policy,
        "success": bool(res.success[0]),
        "final_distance_mm": float(res.final_distance_mm[0]),
        "obstacles": [o.__dict__ for o in core.obstacle_list(0)],
        "goal_mm": core.goal[0].tolist(),
    }
    schedule.save(args.out)
    print(
        f"{len(sols) - 1} path steps → {len(schedule.steps)} schedule steps, {schedule.total_ms} ms, "
        f"success {bool(res.success[0])}, final distance {float(res.final_distance_mm[0]):.1f} mm → {args.out}"
    )
    return 0 if bool(res.success[0]) else 1


__all__ = ["add_parser", "run"]
