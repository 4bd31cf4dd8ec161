"""Ship a trained policy into checkpoints/: the model, its VecNormalize file and an evaluation sidecar.

    python train/rl/ship.py train/logs/ppo_airbag_reach_bc --name airbag_reach_ppo [--episodes 200] [--seed 12345]

Reads ``model.zip`` (or ``--model bc_model.zip``), its VecNormalize file and the training metadata
(``model.json``, ``bc_pretrain.json``) from the run directory, picks the action mode (mean action
or sampled) by the success rate on validation episodes (``--validation-seed``, not the held-out
seed), evaluates both modes and the env's scripted baseline on the held-out episodes (the episodes
of ``torchcont rl evaluate --policy checkpoints/NAME.zip --seed SEED --episodes E``, which
reproduces the chosen mode's numbers), and writes ``checkpoints/NAME.zip``,
``NAME_vecnormalize.pkl`` and ``NAME.json``. Final tip errors are given in mm and in % of the robot
length L.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def summarise(res, length_mm: float) -> dict:
    """Success, blocked success and final tip error (median, p95; mm and % of L) of an EvalResult."""
    d = res.final_distance_mm
    out = {
        "success": float(res.success.mean()),
        "blocked_success": float(res.success[res.blocked].mean()) if res.blocked.any() else None,
        "blocked_episodes": int(res.blocked.sum()),
        "final_tip_error_mm": {"median": float(np.median(d)), "p95": float(np.percentile(d, 95))},
        "final_tip_error_pct_L": {
            "median": float(100 * np.median(d) / length_mm),
            "p95": float(100 * np.percentile(d, 95) / length_mm),
        },
        "steps_mean": float(res.steps.mean()),
        "failed_solves_per_episode": float(res.failed_solves.mean()),
        "mean_contact_N": float(res.mean_contact_N.mean()),
    }
    return out


def evaluate(model: Path, deterministic: bool, episodes: int, seed: int):
    from torchcont.envs import evaluation as ev

    pol = ev.SB3Policy(model, deterministic=deterministic)
    cfg = pol.meta["config"]
    kw = ev.env_kwargs_from_config(cfg["env_id"], cfg.get("env_kwargs", {}))
    core = ev.make_core(cfg["env_id"], episodes, **kw)
    return ev.run_episodes(core, pol, seed, cfg["env_id"]), core


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="training output directory (train.py --out)")
    ap.add_argument("--name", required=True, help="checkpoint name (checkpoints/NAME.zip)")
    ap.add_argument("--model", default="model.zip", help="model file in the run directory (default model.zip)")
    ap.add_argument("--episodes", type=int, default=200, help="held-out episodes (default 200)")
    ap.add_argument("--seed", type=int, default=12345, help="held-out seed (default 12345, rl evaluate's)")
    ap.add_argument("--validation-seed", type=int, default=2000, help="seed of the episodes that pick the mode")
    ap.add_argument("--validation-episodes", type=int, default=128)
    ap.add_argument("--out", default=str(ROOT / "checkpoints"), help="destination (default checkpoints/)")
    args = ap.parse_args(argv)
    run, out = Path(args.run), Path(args.out)
    meta_file = run / (Path(args.model).stem + ".json")
    if not meta_file.exists():
        meta_file = run / "model.json"
    if not (run / args.model).is_file() or not meta_file.is_file():
        print(f"ship.py: error: {run} has no {args.model} with its metadata (model.json)", file=sys.stderr)
        return 2
    meta = json.loads(meta_file.read_text())
    bc_file = run / "bc_pretrain.json"
    if bc_file.exists():
        meta["bc_pretrain"] = json.loads(bc_file.read_text())
    norm = meta.get("vecnormalize")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run / args.model, out / f"{args.name}.zip")
    if norm:
        meta["vecnormalize"] = f"{args.name}_vecnormalize.pkl"
        shutil.copyfile(run / norm, out / meta["vecnormalize"])
    meta["deterministic"] = True
    dest = out / f"{args.name}.json"
    dest.write_text(json.dumps(meta, indent=2, default=str))  # the loader reads it from here on

    from torchcont.envs import evaluation as ev

    length = float(meta["robot"]["length"]) if meta.get("robot") else 1000.0
    val = {}
    for det in (True, False):
        res, _ = evaluate(dest.with_suffix(".zip"), det, args.validation_episodes, args.validation_seed)
        val["deterministic" if det else "stochastic"] = summarise(res, length)
        print(f"validation ({'mean action' if det else 'sampled'}): {val['deterministic' if det else 'stochastic']}")
    deterministic = val["deterministic"]["success"] >= val["stochastic"]["success"]
    held = {
        "episodes": args.episodes,
        "seed": args.seed,
        "date": datetime.date.today().isoformat(),
        "robot_length_mm": length,
        "validation": {"episodes": args.validation_episodes, "seed": args.validation_seed, **val},
    }
    for det in (True, False):
        res, core = evaluate(dest.with_suffix(".zip"), det, args.episodes, args.seed)
        held["deterministic" if det else "stochastic"] = summarise(res, length)
        print(f"held out ({'mean action' if det else 'sampled'}): {held['deterministic' if det else 'stochastic']}")
    env_id = meta["config"]["env_id"]
    kw = ev.env_kwargs_from_config(env_id, meta["config"].get("env_kwargs", {}))
    baselines = [ev.ModelBased()] if env_id == "TorchCont/AirbagReach-v0" else [ev.StraightLine(), ev.Detour()]
    for base in baselines:
        res = ev.run_episodes(ev.make_core(env_id, args.episodes, **kw), base, args.seed, env_id)
        held[base.name.replace("-", "_")] = summarise(res, length)
        print(f"held out ({base.name}): {held[base.name.replace('-', '_')]}")
    meta["deterministic"] = deterministic
    meta["held_out"] = held
    meta["source"] = f"train/rl/ship.py {run} --name {args.name} (model {args.model})"
    dest.write_text(json.dumps(meta, indent=2, default=str))
    print(f"→ {dest} ({'mean action' if deterministic else 'sampled actions'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
