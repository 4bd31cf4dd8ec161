"""Env steps/s of the batched VecEnv (issue 7) with and without obstacles, and end-to-end PPO steps/s.

    python benchmarks/env_throughput.py                  # N = 1, 64, 512, 1024, 4096; writes RESULTS.md
    python benchmarks/env_throughput.py --quick          # smoke size, prints only
    python benchmarks/env_throughput.py --device cuda    # the solves on the GPU

Each case builds ``envs.make_vec(env_id, N)``, resets it, takes one untimed step (warm-up) and then
times ``venv.step`` with uniform random actions until ``--steps`` steps or ``--budget`` seconds have
passed (at least one timed step): env steps/s = N / median step time (the median, because the
2-core machine is shared and single steps can be slowed by other jobs; the mean is in the JSON). That is everything SB3
sees: the batched solve, rewards, auto-resets, the one tensor → numpy copy and the info dicts.
Random actions make the robot wander, so the obstacle cases see contact about as often as a young
policy does. PPO: ``PPO("MlpPolicy")`` on VecMonitor(the batched Reach env), total time of
``learn`` (rollouts and updates) / timesteps.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))
import common  # noqa: E402

import envs  # noqa: E402


def env_case(env_id: str, N: int, obstacles: bool, steps: int, budget: float, device: str, seed: int = 0) -> dict:
    kw = {} if obstacles else {"obstacles": envs.NO_OBSTACLES}
    t0 = time.perf_counter()
    venv = envs.make_vec(env_id, N, seed=seed, device=device, **kw)
    venv.reset()
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    A = venv.action_space.shape[0]
    venv.step(rng.uniform(-1, 1, (N, A)).astype(np.float32))  # warm-up
    times, failed, t_start = [], 0, time.perf_counter()
    while len(times) < steps and (not times or time.perf_counter() - t_start < budget):
        a = rng.uniform(-1, 1, (N, A)).astype(np.float32)
        t0 = time.perf_counter()
        _, _, _, infos = venv.step(a)
        times.append(time.perf_counter() - t0)
        failed += sum(i["solve_failed"] for i in infos)
    timed, dt = len(times), sum(times)
    contact = float((venv.core.sol.contact_forces.norm(dim=-1).sum(-1) > 0).float().mean())
    return {
        "env": env_id.split("/")[1],
        "N": N,
        "obstacles": obstacles,
        "timed_steps": timed,
        "seconds": dt,
        "env_steps_per_s": N / statistics.median(times),  # median step: robust to other jobs' bursts
        "env_steps_per_s_mean": N * timed / dt,
        "failed_share": failed / (N * timed),
        "in_contact_share": contact,
        "setup_s": setup,
    }


def ppo_case(N: int, obstacles: bool, timesteps: int, device: str) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    kw = {} if obstacles else {"obstacles": envs.NO_OBSTACLES}
    venv = VecMonitor(envs.make_vec("TorchCont/Reach-v0", N, seed=0, device=device, **kw))
    n_steps = max(8, timesteps // (2 * N))
    model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=min(2048, n_steps * N), n_epochs=5, seed=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    dt = time.perf_counter() - t0
    return {
        "N": N,
        "obstacles": obstacles,
        "timesteps": int(model.num_timesteps),
        "seconds": dt,
        "steps_per_s": model.num_timesteps / dt,
        "n_steps": n_steps,
        "n_epochs": 5,
    }


def table(rows: list[dict], ppo: list[dict]) -> str:
    out = [
        "| env | N | obstacles | env steps/s (median step) | timed steps | failed solves | in contact (last step) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['env']} | {r['N']} | {'0–3 cylinders' if r['obstacles'] else 'none'} | "
            f"{r['env_steps_per_s']:,.0f} | {r['timed_steps']} | {100 * r['failed_share']:.1f} % | "
            f"{100 * r['in_contact_share']:.1f} % |"
        )
    out += ["", "| PPO on Reach | N | obstacles | timesteps | steps/s (rollouts + updates) |", "|---|---|---|---|---|"]
    for p in ppo:
        out.append(
            f"| PPO | {p['N']} | {'0–3 cylinders' if p['obstacles'] else 'none'} | {p['timesteps']} | "
            f"{p['steps_per_s']:,.0f} |"
        )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke size (N = 1, 16), print only")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 512, 1024, 4096])
    ap.add_argument("--steps", type=int, default=5, help="timed steps per case at most (default 5)")
    ap.add_argument("--budget", type=float, default=20.0, help="seconds per case before stopping (default 20)")
    ap.add_argument("--ppo-timesteps", type=int, default=4096)
    ap.add_argument("--airbag", action="store_true", help="also AirbagReach (slower forward solves)")
    ap.add_argument("--airbag-sizes", type=int, nargs="+", default=[1, 64, 512])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--note", default="", help="a line about the machine's load, written into RESULTS.md")
    args = ap.parse_args(argv)
    sizes = [1, 16] if args.quick else args.sizes
    steps, budget = (2, 5.0) if args.quick else (args.steps, args.budget)
    ids = ["TorchCont/Reach-v0"] + (["TorchCont/AirbagReach-v0"] if args.airbag else [])
    rows = []
    for env_id in ids:
        for obstacles in (False, True):
            for N in sizes if env_id.endswith("/Reach-v0") or args.quick else args.airbag_sizes:
                r = env_case(env_id, N, obstacles, steps, budget, args.device)
                print(json.dumps(r), flush=True)
                rows.append(r)
    ppo = []
    for N, obstacles in ((64, True), (512, False)) if not args.quick else ((16, False),):
        p = ppo_case(N, obstacles, 512 if args.quick else args.ppo_timesteps, args.device)
        print(json.dumps(p), flush=True)
        ppo.append(p)
    text = (
        "## Batched env throughput (`benchmarks/env_throughput.py`)\n\n"
        f"Machine: {common.machine()}. Date: {common.today()}.\n"
        + (f"{args.note}\n" if args.note else "")
        + "\n`venv.step` of `envs.make_vec(id, N)` with uniform random actions, after one warm-up step; at most "
        f"{steps} timed steps or {budget:g} s per case (the large obstacle cases time a single step). n = 20, "
        "float64, the env's step budget (`envs._core.STEP_LM_CONFIG`), with the steps that run out of it solved "
        "again with `RETRY_LM_CONFIG`. Reach tip targets inside a cylinder slide onto its surface "
        "(`target_clearance_mm = 1`). Obstacles: 0–3 finite cylinders per env (`ObstacleSampling()`). "
        "Failed solves: share of env steps whose solve did not converge (state kept). The env cases time the "
        "first steps after a reset, when few robots touch an obstacle (last column); the PPO case runs into "
        "steady state, where more do, which is why it is slower than the env case of the same N.\n\n"
        + table(rows, ppo)
        + "\n\nAnchors of issue 7: PyElastica obstacle benchmarks ≈ 35–90 steps/s; a quasi-static concentric-tube "
        "reach env ≈ 25 steps/s. Goals of issue 7: ≥ 10,000 env steps/s at N = 1024 with obstacles, "
        "PPO ≥ 2,000 steps/s.\n"
    )
    if not args.quick:
        common.write_section("env_throughput", text)
        (Path(__file__).with_name("env_throughput.json")).write_text(json.dumps({"env": rows, "ppo": ppo}, indent=2))
    print(text)
    return 0


if __name__ == "__main__":
    torch.set_num_threads(torch.get_num_threads())
    raise SystemExit(main())
