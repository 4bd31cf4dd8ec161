"""Cost of the stability test of converged answers (issue #23): the same solve with and without it.

    python benchmarks/stability_cost.py                 # B = 1024, n = 20, both backends, prints
    python benchmarks/stability_cost.py --repeats 9 --backends compiled

The free inverse solve of the paper robot (default start, ``common.workspace_targets``), float64,
timed alternately with the stability step (as released) and without it (``_stabilise=False``), in
one process; the cost is the difference of the medians (and of the fastest runs: the box's load
from other processes only adds time) over the solve without it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402


def measure(backend: str, B: int, n: int, repeats: int, seed: int = 0) -> dict:
    robot = tc.Robot.paper()
    P = common.workspace_targets(B, seed)
    tc.solve(robot, P[:64], n_elements=n, backend=backend)  # warm-up (compilation)
    times = {True: [], False: []}
    converged = {}
    for _ in range(repeats):
        for on in (False, True):  # alternated: the box's load drifts alike for both
            t0 = time.perf_counter()
            sol = tc.solve(robot, P, n_elements=n, backend=backend, _stabilise=on)
            times[on].append(time.perf_counter() - t0)
            converged[on] = sol.converged.double().mean().item()
    off, on = statistics.median(times[False]), statistics.median(times[True])
    lo_off, lo_on = min(times[False]), min(times[True])
    return dict(backend=backend, B=B, n=n, off_ms=1e3 * off, on_ms=1e3 * on, cost=(on - off) / off,
                min_cost=(lo_on - lo_off) / lo_off, converged_off=converged[False],
                converged_on=converged[True])  # fmt: skip


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", type=int, default=1024)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backends", nargs="+", default=["compiled", "torch"])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"{common.machine()}, {common.today()}, {args.threads} thread(s)")
    for backend in args.backends:
        r = measure(backend, args.B, args.n, args.repeats)
        print(
            f"{r['backend']:9s} B = {r['B']}, n = {r['n']}: solve {r['off_ms']:.1f} ms without the test, "
            f"{r['on_ms']:.1f} ms with it (medians): +{100 * r['cost']:.1f} %, of the fastest runs "
            f"+{100 * r['min_cost']:.1f} % "
            f"(converged {100 * r['converged_off']:.1f} % / {100 * r['converged_on']:.1f} %)"
        )


if __name__ == "__main__":
    main()
