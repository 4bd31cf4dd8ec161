"""A/B of the scene bank's start (issue #24): ``init="learned"`` with the fit through stored neighbours
(``SceneBank.start``, the default) against the nearest stored solution alone, and the default start.

    python benchmarks/bank_start.py --dataset /tmp/cstart/ds_obst --rounds 7

The one- and three-cylinder cases of ``benchmarks/warmstart.py --obstacles`` (``heldout_cases``, B = 1,024),
n = 20, one thread. Each round runs every start once, in turn (the order reversed every other round), in this
one process; CPU time (``time.process_time``) includes the start. "× default" and "× nearest" are the medians
of the rounds' ratios (solves per CPU-second against those of that start). "moved": targets whose answer is > 1 mm
(largest node distance) from the default start's.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import warmstart  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont.data import TorchcontDataset  # noqa: E402
from torchcont.warmstart import bank  # noqa: E402


def nearest_alone(self, targets, segment, base):
    """``SceneBank.start`` without the fit: the nearest stored solution (the start before the fit)."""
    idx, d = self.nearest(targets)
    return idx, d, self.quaternions[idx], self.tip_force[idx], self.multipliers[idx]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True, help="the warm-start benchmark's obstacle dataset")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--batch", type=int, default=1024)
    args = ap.parse_args()
    warmstart._set_threads(1)  # torch's and numba's
    robot, n = tc.Robot.paper(), 20
    cases = warmstart.heldout_cases(robot, TorchcontDataset(args.dataset), args.batch)
    fit = bank.SceneBank.start

    def learned(P, cyl, start):
        bank.SceneBank.start = start
        try:
            return tc.solve(robot, P, n, obstacles=cyl, init="learned")
        finally:
            bank.SceneBank.start = fit

    for case, (P, cyl) in cases.items():
        if case.startswith("held"):  # no scene, no bank
            continue
        runs = {
            "default": lambda P=P, cyl=cyl: tc.solve(robot, P, n, obstacles=cyl),
            "nearest": lambda P=P, cyl=cyl: learned(P, cyl, nearest_alone),
            "fit": lambda P=P, cyl=cyl: learned(P, cyl, fit),
        }
        sols = {k: f() for k, f in runs.items()}  # warm: the network, the bank and its positions, numba
        cpu: dict[str, list[float]] = {k: [] for k in runs}
        for r in range(args.rounds):
            for k, f in runs.items() if r % 2 == 0 else reversed(runs.items()):
                t = time.process_time()
                sols[k] = f()
                cpu[k].append(time.process_time() - t)
        print(f"{case}: B = {len(P)}, {args.rounds} rounds, one thread")
        for k, s in sols.items():
            it = s.iterations.double()
            moved = int(((s.positions - sols["default"].positions).norm(dim=-1).amax(1) > 1).sum())
            ratio = statistics.median(a / b for a, b in zip(cpu["default"], cpu[k], strict=True))
            near = statistics.median(a / b for a, b in zip(cpu["nearest"], cpu[k], strict=True))
            print(f"  {k:8s} CPU {statistics.median(cpu[k]):.4f} s ({ratio:.2f}× default, {near:.2f}× nearest)  "
                  f"LM its mean {it.mean():.3f} median {it.median():.0f} p90 {it.quantile(0.9):.0f} max {it.max():.0f} "
                  f"converged {s.converged.double().mean():.2%}  moved {moved}  rounds "
                  f"{' '.join(f'{x:.3f}' for x in cpu[k])}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
