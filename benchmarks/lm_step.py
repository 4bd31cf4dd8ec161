"""The LM direction of free kkt solves: normal equations against the complex-shift solve.

    python benchmarks/lm_step.py            # writes the "lm_step" section of RESULTS.md
    python benchmarks/lm_step.py --quick    # smoke size, prints only

For a symmetric Jacobian (the kkt model without contacts) torchcont computes the LM direction
(JᵀJ + λI)⁻¹JᵀF as Re[(J + i√λ)⁻¹F] (`banded.symmetric_lm_step`) instead of forming and
factorising JᵀJ (`banded.lm_step`). Both give the same step, so a solve takes the same iterations
either way; this script measures what the change buys, in one process, alternating the two
variants (A, B, A, B, ...) so that both see the same machine:

* the step alone, B = 1024 (median of 7 calls);
* whole solves, B = 1024 paper-robot workspace targets, from the default start and from the
  straight one (median of 3 of each variant);
* steps of the batched Reach env without obstacles, N = 1024 (median of 4 steps of each variant).

Times are this process's CPU seconds (the shared 2-core machine's speed changes from minute to
minute; CPU time is less affected than wall-clock time) and each row is run with 1 and with 2
torch threads (with 2 threads CPU time counts both).
"""

from __future__ import annotations

import argparse
import dataclasses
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

import torchcont as tc  # noqa: E402
from torchcont.solver import backends, banded  # noqa: E402

SYMMETRIC = banded.symmetric_lm_step


def _normal_equations(J, Fn, Ft, lam):
    return banded.lm_step(J, Fn, Ft, lam, False)


VARIANTS = {"normal equations (`lm_step`)": _normal_equations, "complex shift (`symmetric_lm_step`)": SYMMETRIC}


def _cpu(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def _alternate(make_fn, repeats: int) -> list[float]:
    """Median CPU seconds of each variant, the variants alternating; make_fn() → a callable."""
    times = {name: [] for name in VARIANTS}
    try:
        for _ in range(repeats):
            for name, step in VARIANTS.items():
                banded.symmetric_lm_step = step
                times[name].append(_cpu(make_fn()))
    finally:
        banded.symmetric_lm_step = SYMMETRIC
    return [statistics.median(t) for t in times.values()]


def _captured_problem(robot, P, n):
    """The RodProblem and start state of tc.solve's first LM call (on the torch backend)."""
    real, box = backends.TORCH, {}

    def spy(problem, state, config, *a, **k):
        box.setdefault("p", (problem, state))
        return real.levenberg_marquardt(problem, state, config, *a, **k)

    backends.TORCH = dataclasses.replace(real, levenberg_marquardt=spy)
    try:
        tc.solve(robot, P, n_elements=n, backend="torch")
    finally:
        backends.TORCH = real
    return box["p"]


def run(B: int, ns: list[int], threads: list[int], env_N: int) -> list[dict]:
    robot = tc.Robot.paper()
    P = common.workspace_targets(B, 0)
    rows = []
    for th in threads:
        torch.set_num_threads(th)
        for n in ns:
            problem, state = _captured_problem(robot, P, n)
            Fn, Ft, J = problem.evaluate(state, jacobian=True)
            lam = torch.full((B,), 1e-4, dtype=Fn.dtype)
            t = _alternate(lambda J=J, Fn=Fn, Ft=Ft, lam=lam: lambda: banded.symmetric_lm_step(J, Fn, Ft, lam), 7)
            rows.append(dict(what="LM step alone", n=n, threads=th, B=B, old=t[0], new=t[1], its=None))
            for init in ("auto", "straight"):
                tc.solve(robot, P[:64], n_elements=n, init=init)
                sol = tc.solve(robot, P, n_elements=n, init=init)
                t = _alternate(lambda n=n, init=init: lambda: tc.solve(robot, P, n_elements=n, init=init), 3)
                its = int(sol.iterations.sum())
                rows.append(dict(what=f"solve, init={init}", n=n, threads=th, B=B, old=t[0], new=t[1], its=its))
                print(rows[-1], flush=True)
        if env_N:
            import envs

            def env_step():
                venv = envs.make_vec("TorchCont/Reach-v0", env_N, seed=0, obstacles=envs.NO_OBSTACLES)
                venv.reset()
                rng = np.random.default_rng(0)
                venv.step(rng.uniform(-1, 1, (env_N, 3)).astype(np.float32))
                a = rng.uniform(-1, 1, (env_N, 3)).astype(np.float32)
                return lambda: venv.step(a)

            t = _alternate(env_step, 4)
            what = "Reach env step, no obstacles"
            rows.append(dict(what=what, n=20, threads=th, B=env_N, old=t[0], new=t[1], its=None))
            print(rows[-1], flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    old, new = VARIANTS
    out = [
        "## LM step of free kkt solves (`benchmarks/lm_step.py`)",
        "",
        f"Machine: {common.machine()}. Date: {common.today()}.",
        "",
        "Paper robot, float64, B = 1024 workspace targets; the two variants alternate in one process. "
        "Times: CPU seconds of this process (medians), so with 2 threads they count both threads. "
        "`its`: LM iterations summed over the batch, equal for both variants (same steps). "
        "With 2 threads the gain shrinks: the complex solve's (B, 3, 3) operations are too small for "
        "torch to split over threads, the normal equations' larger ones are not.",
        "",
        f"| what | n | threads | B | {old} CPU ms | {new} CPU ms | speed-up | its |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        its = "" if r["its"] is None else f"{r['its']:,}"
        out.append(
            f"| {r['what']} | {r['n']} | {r['threads']} | {r['B']} | {1e3 * r['old']:.1f} | {1e3 * r['new']:.1f} | "
            f"{r['old'] / r['new']:.2f}× | {its} |"
        )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke size; print only, do not write RESULTS.md")
    args = ap.parse_args(argv)
    if args.quick:
        text = markdown(run(16, [6], [1], 0))
        print(text)
        return 0
    text = markdown(run(1024, [20, 40, 80], [1, 2], 1024))
    common.write_section("lm_step", text)
    print(f"wrote {common.RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
