"""Throughput of the batched inverse solve, and the same targets with scipy one at a time.

    python benchmarks/solve_throughput.py            # full grid, writes benchmarks/RESULTS.md
    python benchmarks/solve_throughput.py --quick    # smoke size, prints only
    python benchmarks/solve_throughput.py --obstacles   # the obstacle cases of issue #3

Cold start from the straight configuration, targets from :func:`common.workspace_targets`,
default LMConfig. Times are medians of repeated runs; ratios are measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont.model import quaternion as quat  # noqa: E402
from torchcont.solver.banded import to_dense  # noqa: E402
from torchcont.solver.inputs import robot_tensors, scaled_loads  # noqa: E402
from torchcont.solver.residuals import RodProblem, State  # noqa: E402


def run_grid(Bs, ns, dtypes, seed=0, device="cpu", init="straight"):
    robot = tc.Robot.paper()
    rows = []
    tc.solve(robot, common.workspace_targets(4, 99).to(device), n_elements=10)  # warm-up
    for dtype in dtypes:
        for n in ns:
            for B in Bs:
                P = common.workspace_targets(B, seed).to(device=device, dtype=dtype)
                if B == 1:  # one target at a time: median over distinct targets
                    Ps = common.workspace_targets(21, seed + 1).to(device=device, dtype=dtype)
                    times, sols = [], []
                    for i in range(len(Ps)):
                        one = Ps[i : i + 1]
                        t, s = common.median_time(lambda one=one, n=n: tc.solve(robot, one, n_elements=n, init=init), 1)
                        times.append(t)
                        sols.append(s)
                    t = statistics.median(times)
                    conv = float(np.mean([s.converged.item() for s in sols]))
                    iters = torch.cat([s.iterations for s in sols]).double().cpu()
                    em = max(s.tip_error.max().item() for s in sols if s.converged.all())
                else:
                    reps = 3 if B * n <= 1024 * 40 else 1
                    t, s = common.median_time(lambda P=P, n=n: tc.solve(robot, P, n_elements=n, init=init), reps)
                    conv = s.converged.double().mean().item()
                    iters = s.iterations.double().cpu()
                    em = s.tip_error[s.converged].max().item()
                rows.append(
                    dict(
                        dtype=str(dtype).replace("torch.", "") + ("" if device == "cpu" else f" {device}"),
                        n=n,
                        B=B,
                        seconds=t,
                        solves_per_s=B / t,
                        converged=conv,
                        it_median=iters.median().item(),
                        it_p90=iters.quantile(0.9).item(),
                        it_p99=iters.quantile(0.99).item(),
                        it_max=iters.max().item(),
                        em_max_mm=em,
                        us_per_sample_iteration=1e6 * t / float(iters.sum()),
                    )
                )
                r = rows[-1]
                print(
                    f"{r['dtype']:8s} n={n:3d} B={B:5d}  {r['solves_per_s']:9.1f} solves/s  conv {100 * conv:6.2f}%  "
                    f"it med {r['it_median']:.0f} p99 {r['it_p99']:.0f}  e_m max {em:.1e} mm",
                    flush=True,
                )
    return rows


# --------------------------------------------------------------------------------------------
# scipy.optimize.least_squares on the same residual and Jacobian, one target at a time.
# --------------------------------------------------------------------------------------------


def _right_jacobian(v: np.ndarray) -> np.ndarray:
    """J_r(δ) (3, 3): Exp(δ + dδ) = Exp(δ)·Exp(J_r(δ)·dδ) to first order."""
    th = np.linalg.norm(v)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    if th < 1e-8:
        return np.eye(3) - 0.5 * K
    return np.eye(3) - (1 - math.cos(th)) / th**2 * K + (th - math.sin(th)) / th**3 * K @ K


def scipy_solve(robot, target, n):
    """Solve one target with scipy's MINPACK LM; unknowns x = (δ_1..δ_n, μ) in the chart at the
    straight configuration, residual and Jacobian from torchcont's (Jacobian mapped by J_r(δ))."""
    from scipy.optimize import least_squares

    L = robot.length
    F_ref = torch.tensor([robot.EI / L**2 + robot.weight_per_length * L], dtype=torch.float64)
    base, qb, g, D = robot_tensors(robot, torch.float64, torch.device("cpu"))
    gf, st = scaled_loads(robot, n, F_ref, g, D, torch.float64, "cpu")
    prob = RodProblem("kkt", n, st, gf, target=(target[None] - base) / L)
    q0 = qb.expand(1, n + 1, 4)

    def state(x):
        d = torch.from_numpy(x[: 3 * n].reshape(1, n, 3))
        q = torch.cat((q0[:, :1], quat.multiply(q0[:, 1:], quat.exp_map(d))), dim=1)
        return State(q, torch.from_numpy(x[3 * n :].reshape(1, 3)))

    def fun(x):
        Fn, Ft, _ = prob.evaluate(state(x), jacobian=False)
        return torch.cat((Fn.flatten(), Ft.flatten())).numpy()

    def jac(x):
        _, _, J = prob.evaluate(state(x))
        A = to_dense(J)[0].numpy().copy()
        for j in range(n):
            A[:, 3 * j : 3 * j + 3] = A[:, 3 * j : 3 * j + 3] @ _right_jacobian(x[3 * j : 3 * j + 3])
        return A

    res = least_squares(
        fun, np.zeros(3 * n + 3), jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000
    )
    return res, np.abs(res.fun).max()


def run_scipy(ns, count, seed=0):
    robot = tc.Robot.paper()
    rows = []
    for n in ns:
        P = common.workspace_targets(count, seed)
        times, ok = [], 0
        for i in range(count):
            t0 = time.perf_counter()
            res, rinf = scipy_solve(robot, P[i], n)
            times.append(time.perf_counter() - t0)
            ok += rinf <= 1e-9
        P1024 = common.workspace_targets(1024, seed)
        t_batch, s = common.median_time(
            lambda P1024=P1024, n=n: tc.solve(robot, P1024, n_elements=n, init="straight"), 1
        )
        rows.append(
            dict(
                n=n,
                targets=count,
                scipy_ms_median=1e3 * statistics.median(times),
                scipy_solves_per_s=count / sum(times),
                scipy_converged=ok / count,
                torchcont_B1024_solves_per_s=1024 / t_batch,
            )
        )
        r = rows[-1]
        ours = r["torchcont_B1024_solves_per_s"]
        print(
            f"scipy n={n}: {r['scipy_ms_median']:.1f} ms/solve median, {r['scipy_solves_per_s']:.1f} solves/s, "
            f"converged {100 * r['scipy_converged']:.0f}% | torchcont B=1024: {ours:.0f}/s "
            f"→ {ours / r['scipy_solves_per_s']:.0f}×",
            flush=True,
        )
    return rows


def markdown(grid, sp, header, init="straight"):
    start = {
        "straight": "cold start from the straight configuration",
        "auto": "start from the closed-form hanging-chain shape (`init='auto'`, the default, = catenary here)",
    }.get(init, f"init={init!r}")
    title = "" if init == "straight" else f", init = {init}"
    lines = [
        f"## Inverse solve throughput (`benchmarks/solve_throughput.py`{title})",
        "",
        header,
        "",
        f"Paper robot (Table 3), {start}, default `LMConfig` (kkt, float64",
        "tolerance ‖f‖∞ ≤ 1e-11, float32 2e-5), targets uniform in direction below the base and in distance",
        "0.3–0.95 L. B = 1: median over 21 single-target solves. Larger B: median of 3 runs (1 run when",
        "B·n > 40960). e_m = |r_n − P_des| of converged samples.",
        "",
        "| dtype | n | B | solves/s | converged | iterations median / p90 / p99 / max | µs per sample-iteration "
        "| e_m max (mm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in grid:
        lines.append(
            f"| {r['dtype']} | {r['n']} | {r['B']} | {r['solves_per_s']:.0f} | {100 * r['converged']:.2f}% | "
            f"{r['it_median']:.0f} / {r['it_p90']:.0f} / {r['it_p99']:.0f} / {r['it_max']:.0f} | "
            f"{r['us_per_sample_iteration']:.0f} | {r['em_max_mm']:.1e} |"
        )
    if sp:
        lines += [
            "",
            "Same targets, one at a time, with `scipy.optimize.least_squares(method='lm')` on the same residual",
            "and Jacobian (x = rotation increments in the chart at the straight shape, and μ):",
            "",
            "| n | targets | scipy ms/solve (median) | scipy solves/s (whole loop) | scipy converged "
            "| torchcont B=1024 solves/s | ratio to the loop | ratio to scipy's median solve |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in sp:
            ours = r["torchcont_B1024_solves_per_s"]
            ratio = ours / r["scipy_solves_per_s"]
            ratio_median = ours * r["scipy_ms_median"] / 1e3
            lines.append(
                f"| {r['n']} | {r['targets']} | {r['scipy_ms_median']:.1f} | {r['scipy_solves_per_s']:.1f} | "
                f"{100 * r['scipy_converged']:.0f}% | {ours:.0f} | {ratio:.0f}× | {ratio_median:.0f}× |"
            )
        lines += [
            "",
            "The loop ratio counts every scipy solve, including those that end at `max_nfev` = 2000 without",
            "converging; the median ratio compares with a typical single scipy solve.",
        ]
    return "\n".join(lines)


OBSTACLE_SETS = {
    "one cylinder (paper E3.1)": [tc.Cylinder.preset("paper-e3.1")],
    "three cylinders": [
        tc.Cylinder.preset("paper-e3.1"),
        tc.Cylinder.preset("paper-e3.2"),
        tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0),
    ],
}


# contact settings side by side in one run: the default, it without the energy descent, Experiment 3's
METHODS = {
    "active_set (default)": tc.ContactConfig(),
    "active_set, no descent": tc.ContactConfig(descent=False),
    "table2, no descent": tc.ContactConfig(method="table2", descent=False),
}


def _warm_rows(robot, P, cyls, sol, n, cfg, seed):
    """Iterations from the converged touching answers themselves, and from them for targets moved
    10–30 mm in a random direction (feasible ones only): (own, neighbour) Solutions."""
    from torchcont.model.obstacles import Cylinders, signed_distance

    ok = sol.converged & sol.contacts.flatten(1).any(1)
    ok[0] |= not bool(ok.any())  # a smoke-size batch may touch nothing: one row keeps the table filled
    own = tc.solve(robot, P[ok], n_elements=n, obstacles=cyls, init=sol.index(ok), config=cfg)
    g = torch.Generator().manual_seed(seed + 1)
    step = torch.randn(len(P), 3, generator=g, dtype=P.dtype)
    step *= (10 + 20 * torch.rand(len(P), 1, generator=g, dtype=P.dtype)) / step.norm(dim=1, keepdim=True)
    P2 = P + step
    phi, _ = signed_distance(Cylinders.from_obstacles(cyls, batch=len(P2)), P2[:, None, :])
    near = ok & (phi > robot.diameter / 2).flatten(1).all(1) & (P2.norm(dim=1) < 0.98 * robot.length)
    near[ok.nonzero()[0]] |= not bool(near.any())
    t0 = time.perf_counter()
    nb = tc.solve(robot, P2[near], n_elements=n, obstacles=cyls, init=sol.index(near), config=cfg)
    return own, nb, time.perf_counter() - t0


def run_obstacles(B, n=20, seed=0):
    """Free and obstacle solves of the same B feasible targets (default start), timed in one run, for
    each contact method; then the warm starts from the answers (own answer, neighbour)."""
    from torchcont.model.obstacles import Cylinders, signed_distance

    robot = tc.Robot.paper()
    rows = []
    for name, cyls in OBSTACLE_SETS.items():
        P = common.workspace_targets(4 * B, seed)
        c = Cylinders.from_obstacles(cyls, batch=len(P))
        phi, _ = signed_distance(c, P[:, None, :])
        P = P[(phi > robot.diameter / 2).flatten(1).all(1)][:B]  # feasible: outside every inflated cylinder
        for method, contact in METHODS.items():
            cfg = tc.LMConfig(contact=contact)
            tc.solve(robot, P[:8], n_elements=n, obstacles=cyls, config=cfg)  # warm-up
            t_free, free = common.median_time(lambda P=P: tc.solve(robot, P, n_elements=n), 1)
            t_obs, sol = common.median_time(
                lambda P=P, c=cyls, cfg=cfg: tc.solve(robot, P, n_elements=n, obstacles=c, config=cfg), 1
            )
            touched = sol.contacts.flatten(1).any(1)
            conv = sol.converged
            outer = sol.outer_iterations[touched].double()
            own, nb, t_nb = _warm_rows(robot, P, cyls, sol, n, cfg, seed)
            rows.append(
                dict(
                    obstacles=name,
                    method=method,
                    B=len(P),
                    n=n,
                    free_per_s=len(P) / t_free,
                    obstacle_per_s=len(P) / t_obs,
                    ratio=t_obs / t_free,
                    converged=conv.double().mean().item(),
                    touched=touched.double().mean().item(),
                    converged_touched=conv[touched].double().mean().item() if touched.any() else float("nan"),
                    outer_median=outer.median().item() if touched.any() else 0.0,
                    outer_max=int(sol.outer_iterations.max()),
                    iters_free_median=free.iterations.double().median().item(),
                    iters_touched_median=sol.iterations[touched].double().median().item() if touched.any() else 0.0,
                    penetration_max=sol.penetration[conv].max().item(),
                    own_median=own.iterations.double().median().item(),
                    own_mean=own.iterations.double().mean().item(),
                    neighbour_count=len(nb),
                    neighbour_median=nb.iterations.double().median().item(),
                    neighbour_mean=nb.iterations.double().mean().item(),
                    neighbour_converged=nb.converged.double().mean().item(),
                    neighbour_ratio=t_nb / len(nb) / (t_free / len(P)),
                )
            )
            print(rows[-1], flush=True)
    return rows


def obstacle_markdown(rows, header):
    out = [
        "## Obstacles (issues #3, #24): B feasible targets, n = 20, float64, default start",
        "",
        header,
        "",
        "Same targets solved free and with the cylinders, timed in the same run (one repetition each), for",
        "each contact setting (the default `ContactConfig`, it without `descent`, Table 2's loop alone).",
        "Own answer: `init=` the converged touching answers themselves;",
        "neighbour: `init=` those answers for their targets moved 10–30 mm in a random direction (the",
        "feasible ones; time per solve against the free solve's).",
        "",
        "| obstacles | method | B | free solves/s | obstacle solves/s | cost ratio | converged | touching | "
        "converged (touching) | outer its median / max | LM its free / touching (median) | max penetration (mm) "
        "| own answer: LM its median / mean | neighbour: LM its median / mean, converged, cost ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['obstacles']} | {r['method']} | {r['B']} | {r['free_per_s']:,.0f} | {r['obstacle_per_s']:,.0f} | "
            f"{r['ratio']:.1f}× | {100 * r['converged']:.1f}% | {100 * r['touched']:.1f}% | "
            f"{100 * r['converged_touched']:.1f}% | {r['outer_median']:.0f} / {r['outer_max']} | "
            f"{r['iters_free_median']:.0f} / {r['iters_touched_median']:.0f} | {r['penetration_max']:.1e} | "
            f"{r['own_median']:.0f} / {r['own_mean']:.1f} | {r['neighbour_median']:.0f} / {r['neighbour_mean']:.1f}, "
            f"{100 * r['neighbour_converged']:.1f}%, {r['neighbour_ratio']:.1f}× |"
        )
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke size; print only, do not write RESULTS.md")
    ap.add_argument("--no-scipy", action="store_true")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (the scipy baseline always runs on the CPU)")
    ap.add_argument("--sizes", help="comma-separated batch sizes (default 1,64,1024,8192)")
    ap.add_argument("--elements", help="comma-separated n (default 10,20,40,80)")
    ap.add_argument("--section", default="solve_throughput", help="RESULTS.md section to write")
    ap.add_argument("--init", default="straight", help="straight (the cold start of issue #2) or auto")
    ap.add_argument("--json", type=Path, help="also write the raw rows here")
    ap.add_argument("--from-json", type=Path, help="re-render RESULTS.md from rows written earlier")
    ap.add_argument("--obstacles", action="store_true", help="the obstacle cases (issue #3) instead of the grid")
    args = ap.parse_args(argv)
    if args.obstacles:
        rows = obstacle_markdown(
            run_obstacles(16 if args.quick else 1024), f"Machine: {common.machine()}. Date: {common.today()}."
        )
        if args.quick:
            print(rows)
        else:
            common.write_section("solve_obstacles", rows)
            print(f"wrote {common.RESULTS}")
        return 0
    if args.from_json:
        raw = json.loads(args.from_json.read_text())
        header = f"Machine: {raw['machine']}. Date: {raw['date']}."
        common.write_section(args.section, markdown(raw["grid"], raw["scipy"], header, raw.get("init", "straight")))
        print(f"wrote {common.RESULTS}")
        return 0
    if args.quick:
        grid = run_grid([1, 16], [10], [torch.float64], device=args.device, init=args.init)
        sp = [] if args.no_scipy else run_scipy([10], 2)
    else:
        Bs = [int(v) for v in args.sizes.split(",")] if args.sizes else [1, 64, 1024, 8192]
        ns = [int(v) for v in args.elements.split(",")] if args.elements else [10, 20, 40, 80]
        grid = run_grid(Bs, ns, [torch.float64, torch.float32], device=args.device, init=args.init)
        sp = [] if args.no_scipy else run_scipy(ns, 32)
    header = f"Machine: {common.machine()}. Date: {common.today()}."
    text = markdown(grid, sp, header, args.init)
    if args.json:
        args.json.write_text(
            json.dumps(
                dict(grid=grid, scipy=sp, machine=common.machine(), date=common.today(), init=args.init), indent=1
            )
        )
    if not args.quick:
        common.write_section(args.section, text)
        print(f"wrote {common.RESULTS}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
