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
``learn`` (rollouts and updates) / timesteps, the median of ``--ppo-repeats`` fresh runs (3; a run
of 4,096 timesteps on 512 envs takes about 2 s and scatters by ±15 % on this machine). The obstacle
rows after ``--steady`` untimed steps (20) show the steady state, when more robots touch.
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
import torchcont.envs as envs  # noqa: E402


def env_case(
    env_id: str, N: int, obstacles: bool, steps: int, budget: float, device: str, seed: int = 0, warmup: int = 1
) -> dict:
    kw = {} if obstacles else {"obstacles": envs.NO_OBSTACLES}
    t0 = time.perf_counter()
    venv = envs.make_vec(env_id, N, seed=seed, device=device, **kw)
    venv.reset()
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    A = venv.action_space.shape[0]
    for _ in range(warmup):  # untimed
        venv.step(rng.uniform(-1, 1, (N, A)).astype(np.float32))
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
        "warmup": warmup,
        "timed_steps": timed,
        "seconds": dt,
        "env_steps_per_s": N / statistics.median(times),  # median step: robust to other jobs' bursts
        "env_steps_per_s_mean": N * timed / dt,
        "failed_share": failed / (N * timed),
        "in_contact_share": contact,
        "setup_s": setup,
    }


def ppo_case(N: int, obstacles: bool, timesteps: int, device: str, repeats: int = 1) -> dict:
    """PPO on the batched Reach env: ``repeats`` fresh runs of ``timesteps``; median steps/s and range."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    kw = {} if obstacles else {"obstacles": envs.NO_OBSTACLES}
    n_steps = max(8, timesteps // (2 * N))
    rates, seconds = [], []
    for _ in range(repeats):
        venv = VecMonitor(envs.make_vec("TorchCont/Reach-v0", N, seed=0, device=device, **kw))
        model = PPO(
            "MlpPolicy", venv, n_steps=n_steps, batch_size=min(2048, n_steps * N), n_epochs=5, seed=0, device="cpu"
        )
        t0 = time.perf_counter()
        model.learn(total_timesteps=timesteps)
        seconds.append(time.perf_counter() - t0)
        rates.append(model.num_timesteps / seconds[-1])
    return {
        "N": N,
        "obstacles": obstacles,
        "timesteps": int(model.num_timesteps),
        "repeats": repeats,
        "seconds": seconds,
        "steps_per_s": statistics.median(rates),
        "steps_per_s_all": rates,
        "n_steps": n_steps,
        "n_epochs": 5,
    }


def table(rows: list[dict], ppo: list[dict]) -> str:
    out = [
        "| env | N | obstacles | after steps | env steps/s (median step) | env steps/s (mean) | timed steps "
        "| failed solves | in contact (last step) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['env']} | {r['N']} | {'0–3 cylinders' if r['obstacles'] else 'none'} | {r.get('warmup', 1)} | "
            f"{r['env_steps_per_s']:,.0f} | {r['env_steps_per_s_mean']:,.0f} | {r['timed_steps']} | "
            f"{100 * r['failed_share']:.1f} % | "
            f"{100 * r['in_contact_share']:.1f} % |"
        )
    out += [
        "",
        "| PPO on Reach | N | obstacles | timesteps | runs | steps/s (rollouts + updates), median | range |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in ppo:
        rates = p.get("steps_per_s_all", [p["steps_per_s"]])
        out.append(
            f"| PPO | {p['N']} | {'0–3 cylinders' if p['obstacles'] else 'none'} | {p['timesteps']} | "
            f"{len(rates)} | {p['steps_per_s']:,.0f} | {min(rates):,.0f}–{max(rates):,.0f} |"
        )
    return "\n".join(out)


def render(rows: list[dict], ppo: list[dict], meta: dict) -> str:
    """The RESULTS.md section from the measured rows (also ``--render`` of a saved JSON)."""
    return (
        "## Batched env throughput (`benchmarks/env_throughput.py`)\n\n"
        f"Machine: {meta['machine']}. Date: {meta['date']}.\n"
        + (f"{meta['note']}\n" if meta.get("note") else "")
        + "\n`venv.step` of `envs.make_vec(id, N)` with uniform random actions, after one untimed step (column "
        "'after steps'; the last rows after more, in steady state); at most "
        f"{meta['steps']} timed steps or {meta['budget']:g} s per case (the large obstacle cases time a single "
        "step). n = 20, "
        "float64, the env's step budget (`envs._core.STEP_LM_CONFIG`), with the steps that run out of it solved "
        "again with `RETRY_LM_CONFIG`. Reach tip targets inside a cylinder slide onto its surface "
        "(`target_clearance_mm = 1`). Obstacles: 0–3 finite cylinders per env (`ObstacleSampling()`). "
        "Failed solves: share of env steps whose solve did not converge (state kept). Most env cases time the "
        "first steps after a reset, when few robots touch an obstacle (last column); the rows after more steps, "
        "and the PPO case, run in steady state, where more do, which is why they are slower. Median step: N / "
        "the median step time (robust to other jobs on the shared machine); mean: N · steps / their total time. "
        "With obstacles the slow steps are the ones with retries, not noise, so the mean is the rate a training "
        "run sees.\n\n"
        + table(rows, ppo)
        + "\n\nAnchors of issue 7: PyElastica obstacle benchmarks ≈ 35–90 steps/s; a quasi-static concentric-tube "
        "reach env ≈ 25 steps/s. Goals of issue 7: ≥ 10,000 env steps/s at N = 1024 with obstacles, "
        "PPO ≥ 2,000 steps/s.\n"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke size (N = 1, 16), print only")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 512, 1024, 4096])
    ap.add_argument("--steps", type=int, default=5, help="timed steps per case at most (default 5)")
    ap.add_argument("--budget", type=float, default=20.0, help="seconds per case before stopping (default 20)")
    ap.add_argument("--ppo-timesteps", type=int, default=4096)
    ap.add_argument("--ppo-repeats", type=int, default=3, help="fresh PPO runs per case (median and range)")
    ap.add_argument(
        "--steady", type=int, default=20, help="untimed steps before the extra steady-state rows (default 20; 0: none)"
    )
    ap.add_argument("--steady-sizes", type=int, nargs="+", default=[64, 1024], help="N of the steady-state rows")
    ap.add_argument("--airbag", action="store_true", help="also AirbagReach (slower forward solves)")
    ap.add_argument("--airbag-sizes", type=int, nargs="+", default=[1, 64, 512])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--render", metavar="JSON", help="rewrite the RESULTS.md section from a saved run's JSON")
    ap.add_argument("--note", default="", help="a line about the machine's load, written into RESULTS.md")
    args = ap.parse_args(argv)
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        common.write_section("env_throughput", render(saved["env"], saved["ppo"], saved["meta"]))
        return 0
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
    if args.steady and not args.quick:  # Reach with obstacles once the robots have wandered into contact
        for N in args.steady_sizes:
            r = env_case("TorchCont/Reach-v0", N, True, steps, budget, args.device, warmup=args.steady)
            print(json.dumps(r), flush=True)
            rows.append(r)
    ppo = []
    for N, obstacles in ((64, True), (512, False)) if not args.quick else ((16, False),):
        ts, reps = (512, 1) if args.quick else (args.ppo_timesteps, args.ppo_repeats)
        p = ppo_case(N, obstacles, ts, args.device, reps)
        print(json.dumps(p), flush=True)
        ppo.append(p)
    meta = {"machine": common.machine(), "date": common.today(), "steps": steps, "budget": budget, "note": args.note}
    text = render(rows, ppo, meta)
    if not args.quick:
        common.write_section("env_throughput", text)
        (Path(__file__).with_name("env_throughput.json")).write_text(
            json.dumps({"env": rows, "ppo": ppo, "meta": meta}, indent=2)
        )
    print(text)
    return 0


if __name__ == "__main__":
    torch.set_num_threads(torch.get_num_threads())
    raise SystemExit(main())
