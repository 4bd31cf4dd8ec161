"""Cost of implicit gradients (issue #26): the solve, and what the gradient adds, side by side.

For B workspace targets (n = 20, float64) the script times, in one process:
  forward   — ``tc.solve`` with inputs that need no grad (the solver alone);
  attach    — the same solve with ``requires_grad`` targets, minus ``forward`` (the Jacobian at the
              converged point, built once per solve);
  backward  — ``loss.backward()`` for a loss of positions and tip force (one adjoint solve and one
              vector–Jacobian product of the torch residual).
Free solves and solves against the paper's cylinder E3.1 (the samples touch it or not). Goal:
attach + backward ≤ 1× forward (free), ≤ 2× (contact). Free problems solve the adjoint with the
backend's banded Jacobian (compiled: O(n) block elimination); contact problems densely.

    python benchmarks/implicit.py            # B = 1024, writes the RESULTS.md section
    python benchmarks/implicit.py --B 16     # smoke size, prints only
    python benchmarks/implicit.py --threads 2   # torch and kernel threads (default 1: the box is shared)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import torch  # noqa: E402

import torchcont as tc  # noqa: E402


def measure(robot, P, obstacles, repeats: int) -> dict:
    fw, at, bw, conv, touching = [], [], [], None, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        tc.solve(robot, P, obstacles=obstacles)
        fw.append(time.perf_counter() - t0)
        x = P.clone().requires_grad_(True)
        t0 = time.perf_counter()
        sol = tc.solve(robot, x, obstacles=obstacles)
        at.append(time.perf_counter() - t0 - fw[-1])
        loss = sol.positions.square().sum() + sol.tip_force.sum()
        t0 = time.perf_counter()
        loss.backward()
        bw.append(time.perf_counter() - t0)
        conv = float(sol.converged.double().mean())
        touching = float((sol.contact_forces.norm(dim=-1) > 0).any(1).double().mean())
    med = statistics.median
    return {"forward": med(fw), "attach": med(at), "backward": med(bw), "converged": conv, "touching": touching}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch (and kernel) threads, default 1")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    robot = tc.Robot.paper()
    P = common.workspace_targets(args.B, seed=0)
    for obstacles in ((), [tc.Cylinder.preset("paper-e3.1")]):  # compile the kernels, warm autograd
        x = P[:8].clone().requires_grad_(True)
        tc.solve(robot, x, obstacles=obstacles).positions.sum().backward()
    rows = []
    for name, obstacles in (("free", ()), ("contact (E3.1)", [tc.Cylinder.preset("paper-e3.1")])):
        r = measure(robot, P, obstacles, args.repeats)
        extra = r["attach"] + r["backward"]
        rows.append(
            f"| {name} | {r['forward']:.3f} | {r['attach']:.3f} | {r['backward']:.3f} | "
            f"{extra / r['forward']:.2f}× | {100 * r['converged']:.1f} % | {100 * r['touching']:.1f} % |"
        )
    body = "\n".join(
        [
            "## Implicit gradients (`benchmarks/implicit.py`)",
            "",
            f"{common.today()}, {common.machine()}. B = {args.B} workspace targets (seed 0), n = 20, float64,",
            "both in one process, one after the other per repeat (the ratio is what this measures),",
            f"median of {args.repeats}. Seconds: forward = `tc.solve` without grad; attach = the extra time of the",
            "same solve with `requires_grad` targets (the Jacobian at the answer); backward = `loss.backward()`.",
            "",
            "| problem | forward s | attach s | backward s | (attach + backward) / forward | converged | touching |",
            "|---|---|---|---|---|---|---|",
            *rows,
        ]
    )
    print(body)
    if args.B == 1024:
        common.write_section("implicit", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
