"""Warm starts of the inverse solve compared: cold, closed form, nearest neighbour, previous solution
along a path, and the learned network (issue 6, section 3).

    python benchmarks/warmstart.py --dataset /tmp/ds100k     # writes the "warmstart" section of RESULTS.md
    python benchmarks/warmstart.py --dataset DIR --quick      # smoke size, prints only
    python benchmarks/warmstart.py --obstacles --dataset LAB  # obstacle scenes: section "warmstart_obstacles"
    python benchmarks/warmstart.py --obstacles --dataset /tmp/ds_obst  # per-sample cylinders: learned start
                                                                         # with obstacles, "warmstart_obstacles_learned"
    python benchmarks/warmstart.py --airbag   # forward start of the AirbagReach robot: "warmstart_airbag"

Paper robot, n = 20, float64, default LMConfig (same tolerance for every start), B = 1024 held-out
targets drawn with the dataset's sampler from a seed the dataset does not use. Times are medians
over rounds that run every start once in turn (wall clock and this process's CPU time) and include
computing the start (network inference, nearest-neighbour search). Starts:

* ``straight``: every node at the base orientation (the cold start of issue 2).
* ``auto``: the default, the closed-form hanging chain through base and target (initial.catenary).
* nearest neighbour: the stored solution whose target is closest (torch.cdist over the dataset).
* previous solution along a path: S-shaped paths of closely spaced targets, each solve started from
  the previous point's Solution (shape and tip force), 1024 paths batched per step.
* learned: ``WarmStart.predict`` from the shipped checkpoint (quaternions only, as
  ``learned_init`` gives them), and with its tip-force guess as well.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont import warmstart as ws  # noqa: E402
from torchcont.data import SamplingConfig, TorchcontDataset, chunk_generator, sample_targets  # noqa: E402
from torchcont.model import rod  # noqa: E402

HELDOUT_SEED = 987_654  # no dataset of this repository uses it


class _NoScenes:  # a free-space dataset read as "no scenes" (run_obstacles_learned then refuses it)
    scenes = 0


ACCURACY_MM = 1e-6  # issue 2's e_m goal: below it two final tip errors are equally good


def solution_init(q: torch.Tensor, tip_force: torch.Tensor, robot: tc.Robot) -> tc.Solution:
    """A Solution that carries only a shape and a tip force, to pass as ``init`` (tc.solve reads
    ``quaternions`` and, for kkt, ``tip_force``); the other fields are placeholders of batch size B."""
    B, n1, _ = q.shape
    kw = {}
    for f in dataclasses.fields(tc.Solution):
        if f.name == "quaternions":
            kw[f.name] = q
        elif f.name == "tip_force":
            kw[f.name] = tip_force
        elif f.name == "positions":
            kw[f.name] = rod.positions(q, robot.length / (n1 - 1), torch.tensor(robot.base_position, dtype=q.dtype))
        elif f.name == "formulation":
            kw[f.name] = "kkt"
        elif f.name == "seconds":
            kw[f.name] = 0.0
        else:
            kw[f.name] = torch.zeros(B, dtype=q.dtype)
    return tc.Solution(**kw)


def tip_error_of(q: torch.Tensor, robot: tc.Robot, P: torch.Tensor) -> torch.Tensor:
    n = q.shape[1] - 1
    pos = rod.positions(q, robot.length / n, torch.tensor(robot.base_position, dtype=q.dtype))
    return (pos[:, -1] - P).norm(dim=-1)


def stats(name: str, seconds: float, sol: tc.Solution, B: int, start_error=None, note: str = "") -> dict:
    it = sol.iterations.double()
    conv = sol.converged
    e = sol.tip_error[conv].double()
    row = dict(
        start=name,
        B=B,
        seconds=seconds,
        solves_per_s=B / seconds,
        converged=float(conv.double().mean()),
        it_mean=float(it.mean()),
        it_median=float(it.median()),
        it_p90=float(it.quantile(0.9)),
        it_p99=float(it.quantile(0.99)),
        it_max=float(it.max()),
        final_tip_error_median_mm=float(e.median()) if len(e) else float("nan"),
        final_tip_error_max_mm=float(e.max()) if len(e) else float("nan"),
        note=note,
    )
    if start_error is not None:
        s = start_error.double()
        row.update(start_error_median_mm=float(s.median()), start_error_p95_mm=float(s.quantile(0.95)))
    return row


def s_paths(count: int, steps: int, seed: int, L: float, size: float = 200.0) -> torch.Tensor:
    """(steps+1, count, 3) targets along S-shaped paths ("S" of height ``size`` mm, two half circles),
    each at a random place within 0.7 L of the base and in a random plane through the vertical."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.0, 1.0, steps + 1, dtype=torch.float64)
    # the S in its plane (u, v): three quarters of the upper circle (centre (0, r), counter-clockwise
    # from (r, r) to (0, 0)), then three quarters of the lower one (centre (0, −r), clockwise from
    # (0, 0) to (−r, −r)); equal steps in t are equal steps of arc length
    r = size / 4
    a = 3 * math.pi * t  # upper: angle 0 → 3π/2
    b = math.pi / 2 - 3 * math.pi * (t - 0.5)  # lower: angle π/2 → −π
    u = torch.where(t <= 0.5, r * torch.cos(a), r * torch.cos(b))
    v = torch.where(t <= 0.5, r + r * torch.sin(a), -r + r * torch.sin(b))
    centre = sample_targets(tc.Robot.paper(), count, g, SamplingConfig(margin=0.3))
    phi = 2 * math.pi * torch.rand(count, generator=g, dtype=torch.float64)
    e1 = torch.stack((torch.cos(phi), torch.sin(phi), torch.zeros_like(phi)), -1)  # horizontal
    e2 = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(count, 3)
    return centre[None] + u[:, None, None] * e1[None] + v[:, None, None] * e2[None]


def run(dataset: Path, checkpoints: list[Path], B: int, rounds: int, paths: int | None, steps: int) -> dict:
    robot = tc.Robot.paper()
    n = 20
    ds = TorchcontDataset(dataset, fields=("targets", "quaternions", "tip_force"))
    if ds.n_elements != n:
        raise SystemExit(f"the dataset has n = {ds.n_elements}, the benchmark needs n = {n}")
    sampling = SamplingConfig(**ds.identity["sampling"])
    P = sample_targets(robot, B, chunk_generator(HELDOUT_SEED, 0), sampling)
    nets = []
    for path in checkpoints or [ws.default_checkpoint()]:
        net = ws.WarmStart.load(path, robot, n)
        label = "MLP + chain prior" if net.config.prior == "catenary" else "MLP"
        nets.append((f"learned {label}", net, path))
    tc.solve(robot, P[:8], n)  # warm-up
    T = ds.tensors

    def nn():
        return torch.cdist(P, T["targets"]).argmin(dim=1)

    def learned(net, with_force):
        with torch.no_grad():
            q, f, _ = net.predict(P)
        return solution_init(q, f, robot) if with_force else q

    # (name, function giving the Solution, samples solved, start tip error or None, note)
    methods = [
        ("straight (cold)", lambda: tc.solve(robot, P, n, init="straight"), B, None, ""),
        ("auto (closed-form hanging chain)", lambda: tc.solve(robot, P, n, init="auto"), B, None, ""),
    ]
    idx = nn()
    nn_err = tip_error_of(T["quaternions"][idx], robot, P)
    methods += [
        ("nearest neighbour (shape)", lambda: tc.solve(robot, P, n, init=T["quaternions"][nn()]), B, nn_err, ""),
        (
            "nearest neighbour (shape + tip force)",
            lambda: (
                lambda i: tc.solve(robot, P, n, init=solution_init(T["quaternions"][i], T["tip_force"][i], robot))
            )(nn()),
            B,
            nn_err,
            "",
        ),
    ]
    L = robot.length
    network = {}
    for label, net, path in nets:
        with torch.no_grad():
            q_net, _, _ = net.predict(P)
        net_err = tip_error_of(q_net, robot, P)
        network[label] = dict(
            checkpoint=str(path),
            median_mm=float(net_err.median()),
            p95_mm=float(net_err.quantile(0.95)),
            max_mm=float(net_err.max()),
            median_pct_L=float(100 * net_err.median() / L),
            p95_pct_L=float(100 * net_err.quantile(0.95) / L),
        )
        methods += [
            (
                f"{label} (shape, as learned_init)",
                lambda net=net: tc.solve(robot, P, n, init=learned(net, False)),
                B,
                net_err,
                "",
            ),
            (
                f"{label} (shape + tip force)",
                lambda net=net: tc.solve(robot, P, n, init=learned(net, True)),
                B,
                net_err,
                "",
            ),
        ]
    # previous solution along S paths
    path = s_paths(B if paths is None else paths, steps, HELDOUT_SEED + 1, robot.length)
    first = tc.solve(robot, path[0], n)
    spacing = (path[1:] - path[:-1]).norm(dim=-1)
    m = path.shape[1]

    def along():
        prev, out = first, []
        for k in range(1, steps + 1):
            prev = tc.solve(robot, path[k], n, init=prev)
            out.append(prev)
        return tc.Solution.cat(out)

    methods.append(
        (
            "previous solution along S paths",
            along,
            m * steps,
            torch.cat([(path[k - 1] - path[k]).norm(dim=-1) for k in range(1, steps + 1)]),
            f"{m} paths × {steps} steps, spacing {float(spacing.median()):.0f} mm; start error = distance to "
            "the previous target",
        )
    )
    # round-robin: every round runs every start once, so a change of the machine's load hits all
    walls = {name: [] for name, *_ in methods}
    cpus = {name: [] for name, *_ in methods}
    sols = {}
    for r in range(rounds):
        for name, fn, _, _, _ in methods:
            t0, c0 = time.perf_counter(), time.process_time()
            sols[name] = fn()
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(time.process_time() - c0)
            print(f"round {r + 1}/{rounds} {name:50s} {walls[name][-1]:7.2f} s", flush=True)
    rows = []
    for name, _, count, err, note in methods:
        row = stats(name, statistics.median(walls[name]), sols[name], count, err, note)
        row["cpu_seconds"] = statistics.median(cpus[name])
        row["solves_per_cpu_s"] = count / row["cpu_seconds"]
        rows.append(row)
        print(
            f"{name:50s} {row['solves_per_s']:7.0f} solves/s  {row['solves_per_cpu_s']:7.0f} per CPU-s  "
            f"conv {100 * row['converged']:6.2f}%  it mean {row['it_mean']:.2f} med {row['it_median']:.0f} "
            f"p99 {row['it_p99']:.0f} max {row['it_max']:.0f}",
            flush=True,
        )
    # never worse than the cold start on any sample's final accuracy
    cold = sols["straight (cold)"]
    checks = {}
    for name in [k for k in sols if k.startswith("learned")]:
        s = sols[name]
        checks[name] = dict(
            cold_converged_learned_not=int((cold.converged & ~s.converged).sum()),
            final_error_worse_beyond_1e6mm=int(
                (s.tip_error > torch.maximum(cold.tip_error, torch.tensor(ACCURACY_MM))).sum()
            ),
            final_error_larger_at_all=int((s.tip_error > cold.tip_error).sum()),
            max_final_error_mm=float(s.tip_error.max()),
            cold_max_final_error_mm=float(cold.tip_error.max()),
        )
        print(name, checks[name])
    nearest = dict(median_mm=float(nn_err.median()), p95_mm=float(nn_err.quantile(0.95)), dataset_samples=len(ds))
    print("network-only tip error:", network, "nearest neighbour:", nearest)
    return dict(
        rows=rows,
        checks=checks,
        network=network,
        nearest=nearest,
        machine=common.machine(),
        date=common.today(),
        B=B,
        rounds=rounds,
        load_average=os.getloadavg() if hasattr(os, "getloadavg") else None,
    )


# ------------------------------------------------------------------------------------------------
# With obstacles (--obstacles): a fixed set of obstacle scenes, held-out targets in the same scenes
# ------------------------------------------------------------------------------------------------


def timed_rounds(methods, rounds: int):
    """Run every (name, fn) of ``methods`` once per round, in turn (round-robin, so that a change of the
    machine's load hits every start alike). Returns per name: wall times and CPU times (lists, s),
    the samples ``tc.solve`` re-solved cold in the last round, and the last round's Solution.

    The re-solves are counted where a warm contact start leaves samples unconverged: tc.solve's
    recursive call solve(robot, P[redo], n, obstacles, None, ...) goes through the module global,
    which a wrapper replaces for the duration (tc.solve, called by the methods, is the original
    function object)."""
    solve_module = sys.modules["torchcont.solver.api"]
    original, redone = solve_module.solve, [0]

    def counting(*a, **k):
        # the cold re-solve of a failed warm start; the fallbacks' own re-solves pass _fallback=False
        if len(a) > 4 and a[4] is None and k.get("_fallback", True):
            redone[0] += len(a[1])
        return original(*a, **k)

    walls = {name: [] for name, _ in methods}
    cpus = {name: [] for name, _ in methods}
    resolved, sols = {}, {}
    width = max(len(name) for name, _ in methods)
    solve_module.solve = counting
    try:
        for r in range(rounds):
            for name, fn in methods:
                redone[0] = 0
                t0, c0 = time.perf_counter(), time.process_time()
                sols[name] = fn()
                walls[name].append(time.perf_counter() - t0)
                cpus[name].append(time.process_time() - c0)
                resolved[name] = redone[0]
                print(f"round {r + 1}/{rounds} {name:{width}s} {walls[name][-1]:7.2f} s", flush=True)
    finally:
        solve_module.solve = original
    return walls, cpus, resolved, sols


def against_cold(s: tc.Solution, cold: tc.Solution) -> dict:
    """Per-sample comparison of a warm-started obstacle solve with the cold one on the same problems."""
    both = cold.converged & s.converged
    return dict(
        cold_converged_this_not=int((cold.converged & ~s.converged).sum()),
        this_converged_cold_not=int((s.converged & ~cold.converged).sum()),
        both_converged=int(both.sum()),
        final_error_worse_beyond_1e6mm=int(
            (both & (s.tip_error > torch.maximum(cold.tip_error, torch.tensor(ACCURACY_MM)))).sum()
        ),
        penetration_worse_beyond_1e3mm=int((both & (s.penetration > cold.penetration + 1e-3)).sum()),
        max_final_error_mm=float(s.tip_error[s.converged].max()) if s.converged.any() else float("nan"),
        max_penetration_mm=float(s.penetration[s.converged].max()) if s.converged.any() else float("nan"),
    )


def obstacle_stats(name: str, seconds: float, cpu: float, sol: tc.Solution, count: int, touching, note="") -> dict:
    """stats() plus penetration and the same numbers over the samples that touch (per the cold solve)."""
    row = stats(name, seconds, sol, count, note=note)
    row["cpu_seconds"] = cpu
    row["solves_per_cpu_s"] = count / cpu
    conv = sol.converged
    pen = sol.penetration[conv].double()
    row["penetration_max_mm"] = float(pen.max()) if len(pen) else float("nan")
    row["in_contact"] = float(sol.contacts.flatten(1).any(1).double().mean())
    t = touching
    row["touching"] = int(t.sum())
    row["touching_converged"] = float(conv[t].double().mean()) if t.any() else float("nan")
    row["touching_it_mean"] = float(sol.iterations[t].double().mean()) if t.any() else float("nan")
    row["touching_outer_mean"] = float(sol.outer_iterations[t].double().mean()) if t.any() else float("nan")
    row["free_it_mean"] = float(sol.iterations[~t].double().mean()) if (~t).any() else float("nan")
    return row


def scene_paths(robot, obs_cfg, scene_set, count: int, steps: int, seed: int):
    """(steps+1, count, 3) S-paths (as s_paths) and their scene (count,): scenes assigned in turn,
    paths with a point inside an inflated obstacle of their scene left out (drawn until ``count``)."""
    from torchcont.data.obstacles import FIELDS, inside

    pad = 0.5 * robot.diameter + obs_cfg.clearance_mm
    kept_paths, kept_scene, round_ = [], [], 0
    while sum(p.shape[1] for p in kept_paths) < count and round_ < 50:
        path = s_paths(2 * count, steps, seed + round_, robot.length)
        scene = torch.arange(2 * count) % obs_cfg.scenes
        obs = {f: scene_set[f][scene] for f in FIELDS}
        bad = torch.zeros(2 * count, dtype=torch.bool)
        for k in range(steps + 1):
            bad |= inside(obs, path[k], pad)
        kept_paths.append(path[:, ~bad])
        kept_scene.append(scene[~bad])
        round_ += 1
    return torch.cat(kept_paths, dim=1)[:, :count], torch.cat(kept_scene)[:count]


def run_obstacles(dataset: Path, B: int, rounds: int, paths: int, steps: int) -> dict:
    from torchcont.data.obstacles import FIELDS, chunk_problems, scenes, to_cylinders

    robot = tc.Robot.paper()
    n = 20
    ds = TorchcontDataset(dataset)
    cfg = ds.obstacle_config
    if ds.n_elements != n or cfg is None or not cfg.scenes:
        raise SystemExit(f"--obstacles needs a dataset with n = {n} and obstacle scenes (dataset generate --scenes S)")
    scene_set = scenes(robot, cfg, n)
    ident = dict(ds.identity, seed=HELDOUT_SEED, samples=B, chunk=B, chunks=1)
    P, obs, scene = chunk_problems(robot, ident, 0, scene_set)
    cyl = to_cylinders(obs)
    T = ds.tensors
    tc.solve(robot, P[:8], n, obstacles=cyl.index(slice(0, 8)))  # warm-up
    path, path_scene = scene_paths(robot, cfg, scene_set, paths, steps, HELDOUT_SEED + 1)
    m = path.shape[1]
    path_cyl = to_cylinders({f: scene_set[f][path_scene] for f in FIELDS})
    path_all = path[1:].reshape(-1, 3)
    path_all_cyl = to_cylinders({f: scene_set[f][path_scene.repeat(steps)] for f in FIELDS})  # step-major
    first = tc.solve(robot, path[0], n, obstacles=path_cyl)

    def along():
        prev, out = first, []
        for k in range(1, steps + 1):
            prev = tc.solve(robot, path[k], n, obstacles=path_cyl, init=prev)
            out.append(prev)
        return tc.Solution.cat(out)

    def along_shape_only():
        prev, out = first, []
        for k in range(1, steps + 1):
            st = ws.solution_start(robot, prev.quaternions, prev.tip_force)
            prev = tc.solve(robot, path[k], n, obstacles=path_cyl, init=st)
            out.append(prev)
        return tc.Solution.cat(out)

    methods = [
        ("cold (default start + Table 2's loop)", lambda: tc.solve(robot, P, n, obstacles=cyl), "held"),
        (
            "nearest neighbour, same scene (shape + tip force)",
            lambda: tc.solve(robot, P, n, obstacles=cyl, init=ws.dataset_start(ds, P, scene, multipliers=False)),
            "held",
        ),
        (
            "nearest neighbour, same scene (shape + tip force + contact multipliers)",
            lambda: tc.solve(robot, P, n, obstacles=cyl, init=ws.dataset_start(ds, P, scene)),
            "held",
        ),
        ("cold on the path targets", lambda: tc.solve(robot, path_all, n, obstacles=path_all_cyl), "path"),
        ("previous solution along S paths (shape + tip force)", along_shape_only, "path"),
        ("previous solution along S paths (with contact multipliers)", along, "path"),
    ]
    walls, cpus, resolved, sols = timed_rounds([(name, fn) for name, fn, _ in methods], rounds)
    cold_held = sols[methods[0][0]]
    cold_path = sols["cold on the path targets"]
    touch = {"held": cold_held.contacts.flatten(1).any(1), "path": cold_path.contacts.flatten(1).any(1)}
    rows, checks = [], {}
    for name, _, which in methods:
        count = B if which == "held" else m * steps
        row = obstacle_stats(
            name, statistics.median(walls[name]), statistics.median(cpus[name]), sols[name], count, touch[which]
        )
        row["targets"] = which
        row["resolved_cold"] = resolved[name]
        rows.append(row)
        cold = cold_held if which == "held" else cold_path
        s = sols[name]
        if s is not cold:
            checks[name] = against_cold(s, cold)
        print(
            f"{name:75s} {row['solves_per_s']:6.0f} solves/s {row['solves_per_cpu_s']:6.0f}/CPU-s "
            f"conv {100 * row['converged']:6.2f}% it {row['it_mean']:.2f} (touching {row['touching_it_mean']:.2f}, "
            f"free {row['free_it_mean']:.2f}) pen max {row['penetration_max_mm']:.1e}",
            flush=True,
        )
    nn_idx = ws.nearest_samples(T["targets"], P, T["scene"], scene)
    nn_dist = (T["targets"][nn_idx] - P).norm(dim=1)
    return dict(
        rows=rows,
        checks=checks,
        B=B,
        rounds=rounds,
        paths=m,
        steps=steps,
        spacing_mm=float((path[1:] - path[:-1]).norm(dim=-1).median()),
        dataset_samples=len(ds),
        dataset_in_contact=float(T["contacts"].flatten(1).any(1).double().mean()),
        obstacles=ds.identity["obstacles"],
        nn_distance_median_mm=float(nn_dist.median()),
        nn_distance_p95_mm=float(nn_dist.quantile(0.95)),
        machine=common.machine(),
        date=common.today(),
        load_average=os.getloadavg() if hasattr(os, "getloadavg") else None,
    )


def markdown_obstacles(res: dict) -> str:
    o = res["obstacles"]
    lines = [
        "## Warm starts with obstacles (`benchmarks/warmstart.py --obstacles`)",
        "",
        f"Machine: {res['machine']}. Date: {res['date']}. Shared machine (load average "
        f"{', '.join(f'{v:.1f}' for v in res['load_average'] or ())} at the end): wall-clock timings are noisy; "
        "solves per CPU-second are less so.",
        "",
        f"A lab with fixed obstacle layouts: {o['scenes']} scenes of {o['min_count']}–{o['max_count']} "
        "finite cylinders "
        f"(radius {o['radius_mm'][0]:.0f}–{o['radius_mm'][1]:.0f} mm, length {o['length_mm'][0]:.0f}–"
        f"{o['length_mm'][1]:.0f} mm, slot 0 crossing the free backbone of a reference target; "
        "`torchcont.data.ObstacleConfig`), drawn once from `scene_seed`. The dataset: "
        f"{res['dataset_samples']:,} converged samples in these scenes "
        f"({100 * res['dataset_in_contact']:.1f} % in contact). Held-out: B = {res['B']} targets of the dataset's "
        "sampler (uniform in |P| ≤ 0.95 L, redrawn while inside an inflated obstacle), each in a random scene, "
        "from an unused seed. Paper robot, n = 20, float64, default `LMConfig` (same tolerances for every start), "
        f"medians over {res['rounds']} round-robin rounds; solves/s include finding the start.",
        f"Nearest neighbour: the stored sample of the same scene with the nearest target (distance median "
        f"{res['nn_distance_median_mm']:.0f} mm, p95 {res['nn_distance_p95_mm']:.0f} mm), passed as a Solution; "
        "with its contact multipliers the contact loop starts in contact (`tc.solve` then re-solves cold the "
        "samples that do not converge that way). Paths: "
        f"{res['paths']} S-shaped paths ({res['steps']} steps of {res['spacing_mm']:.0f} mm, points outside the "
        "obstacles) in the same scenes, each step started from the previous step's Solution; their cold row solves "
        "the same path targets cold. 'Touching': samples whose cold solution is in contact.",
        "",
        "| start | targets | solves/s (wall) | solves per CPU-s | × cold (CPU) | converged | converged (touching) "
        "| LM iterations mean / p99 / max | mean iterations, touching / free | outer its (touching) "
        "| final e_m median / max (mm) | max penetration (mm) | warm start failed, re-solved cold |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cold = {r["targets"]: r for r in res["rows"] if r["start"].startswith("cold")}
    for r in res["rows"]:
        c = cold[r["targets"]]
        lines.append(
            f"| {r['start']} | {'held-out' if r['targets'] == 'held' else 'paths'} ({r['B']}) | "
            f"{r['solves_per_s']:.0f} | {r['solves_per_cpu_s']:.0f} | "
            f"{r['solves_per_cpu_s'] / c['solves_per_cpu_s']:.2f}× | "
            f"{100 * r['converged']:.2f}% | {100 * r['touching_converged']:.2f}% ({r['touching']}) | "
            f"{r['it_mean']:.2f} / {r['it_p99']:.0f} / {r['it_max']:.0f} | "
            f"{r['touching_it_mean']:.1f} / {r['free_it_mean']:.1f} | {r['touching_outer_mean']:.2f} | "
            f"{r['final_tip_error_median_mm']:.1e} / {r['final_tip_error_max_mm']:.1e} | "
            f"{r['penetration_max_mm']:.1e} | {r.get('resolved_cold', 0)} |"
        )
    lines += [
        "",
        "Against the cold start on the same targets (per sample):",
        "",
        "| start | cold converged, this not | this converged, cold not | both converged "
        "| of these: final e_m > max(cold's, 1e-6 mm) | penetration > cold's + 1e-3 mm "
        "| max final e_m, converged (mm) | max penetration, converged (mm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, c in res["checks"].items():
        lines.append(
            f"| {name} | {c['cold_converged_this_not']} | {c['this_converged_cold_not']} | {c['both_converged']} | "
            f"{c['final_error_worse_beyond_1e6mm']} | {c['penetration_worse_beyond_1e3mm']} | "
            f"{c['max_final_error_mm']:.1e} | {c['max_penetration_mm']:.1e} |"
        )
    lines += [
        "",
        "Iterations: for a sample that a warm contact start does not converge, `tc.solve` reports the "
        "iterations of its cold re-solve only (the failed warm attempt is not counted; the last column counts "
        "these samples); its time is in the solves/s columns. Unconverged samples keep their real final tip "
        "error and penetration here. The path rows solve 64-target batches one step after the other "
        "(sequential by nature), the cold rows one batch of all targets: their solves/s are not comparable "
        "batch for batch.",
    ]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# With per-sample obstacles (--obstacles on a dataset without scenes): the learned warm start with
# obstacle inputs against cold and nearest neighbour in a joint target + obstacle feature space
# ------------------------------------------------------------------------------------------------


def heldout_cases(robot: tc.Robot, ds: TorchcontDataset, B: int) -> dict:
    """The problems of the learned-start benchmark: B held-out targets with their own cylinders (the
    dataset's sampler, an unused seed), and B feasible targets with the obstacle benchmark's one- and
    three-cylinder sets (``solve_throughput.OBSTACLE_SETS``, the same targets as there)."""
    from solve_throughput import OBSTACLE_SETS

    from torchcont.data.obstacles import chunk_problems, to_cylinders
    from torchcont.model.obstacles import Cylinders, signed_distance

    ident = dict(ds.identity, seed=HELDOUT_SEED, samples=B, chunk=B, chunks=1)
    P, obs, _ = chunk_problems(robot, ident, 0)
    cases = {"held-out, own 0–3 cylinders": (P, to_cylinders(obs))}
    for name, cyls in OBSTACLE_SETS.items():
        T = common.workspace_targets(4 * B, 0)
        c = Cylinders.from_obstacles(cyls, batch=len(T))
        phi, _ = signed_distance(c, T[:, None, :])
        T = T[(phi > robot.diameter / 2).flatten(1).all(1)][:B]
        cases[name] = (T, Cylinders.from_obstacles(cyls, batch=len(T)))
    return cases


def penetration_mm(robot: tc.Robot, q: torch.Tensor, cyl) -> torch.Tensor:
    """(B,) deepest node or segment of the shape q (B, n+1, 4) inside a cylinder inflated by the
    robot's radius, mm (the contact solver's candidates); 0 outside."""
    from torchcont.solver.contact import _candidates

    base = torch.tensor(robot.base_position, dtype=q.dtype)
    pos = rod.positions(q, 1.0 / (q.shape[1] - 1), torch.zeros(3, dtype=q.dtype))
    phi = _candidates(cyl.scaled(base, robot.length, 0.5 * robot.diameter), pos)[0]
    return (-phi).clamp_min(0).flatten(1).amax(1) * robot.length


def start_stats(robot: tc.Robot, P, cyl, q, lam, touch) -> dict:
    """The network's start alone: tip error, the share of shapes inside a cylinder, its contact set."""
    pen = penetration_mm(robot, q, cyl)
    e = tip_error_of(q, robot, P)
    pred = lam.flatten(1).gt(0).any(1)
    return dict(
        tip_median_mm=float(e.median()),
        tip_p95_mm=float(e.quantile(0.95)),
        inside_share=float((pen > 0.01).double().mean()),
        inside_over_1mm=float((pen > 1.0).double().mean()),
        penetration_p95_mm=float(pen.quantile(0.95)),
        contact_predicted=float(pred.double().mean()),
        contact_recall=float((pred & touch).sum() / touch.sum().clamp_min(1)),
        contact_precision=float((pred & touch).sum() / pred.sum().clamp_min(1)),
    )


def run_obstacles_learned(dataset: Path, checkpoint: Path | None, B: int, rounds: int) -> dict:
    """Default start against ``init="learned"`` on the held-out problems and the one- and
    three-cylinder sets, round-robin in one run."""
    robot = tc.Robot.paper()
    n = 20
    ds = TorchcontDataset(dataset)
    cfg = ds.obstacle_config
    if ds.n_elements != n or cfg is None or cfg.scenes:
        raise SystemExit(f"this benchmark needs a dataset with n = {n} and per-sample obstacles (--obstacles K)")
    K = cfg.max_count
    path = checkpoint or ws.find_checkpoint(robot, n, obstacles=K)
    before = os.environ.get("TORCHCONT_CHECKPOINTS")
    if checkpoint is not None:  # init="learned" reads the checkpoints folder: point it at this file's
        os.environ["TORCHCONT_CHECKPOINTS"] = str(Path(checkpoint).resolve().parent)
    try:
        return _obstacles_learned(robot, n, ds, K, path, B, rounds)
    finally:
        if before is None:
            os.environ.pop("TORCHCONT_CHECKPOINTS", None)
        else:
            os.environ["TORCHCONT_CHECKPOINTS"] = before


TABLE2 = tc.LMConfig(contact=tc.ContactConfig(method="table2", descent=False))  # Table 2's loop alone
# init="learned"'s contact settings from a scene network's contact set (solver/api.py LEARNED_CONTACT)
LEARNED = tc.LMConfig(contact=tc.ContactConfig(method="active_set", finish_rho=1e3))


def _obstacles_learned(robot: tc.Robot, n: int, ds: TorchcontDataset, K: int, path: Path, B: int, rounds: int) -> dict:
    net = ws.load_cached(robot, n, obstacles=K)
    cases = heldout_cases(robot, ds, B)
    for P0, c0 in cases.values():  # warm-up: every network and both contact methods
        for cfg in (None, TABLE2):
            tc.solve(robot, P0[:8], n, obstacles=c0.index(slice(0, 8)), init="learned", config=cfg)

    def start_set(P, c):  # learned_contact_start with Table 2's warm loop from the set
        return tc.solve(robot, P, n, obstacles=c, init=ws.learned_contact_start(robot, P, n, c), config=TABLE2)

    def start_shape(P, c):  # the network's shape and tip force alone: the free solve first
        s = ws.learned_contact_start(robot, P, n, c)
        return tc.solve(robot, P, n, obstacles=c, init=ws.solution_start(robot, s.quaternions, s.tip_force))

    def network_set(P, c, path):  # init="learned" without the scene's bank: the network's contact set
        from torchcont.warmstart import checkpoints

        bank = checkpoints._BANKS.get(path)
        checkpoints._BANKS[path] = None
        try:
            return tc.solve(robot, P, n, obstacles=c, init="learned")
        finally:
            checkpoints._BANKS[path] = bank

    out = []
    for case, (P, cyl) in cases.items():
        scene = ws.scene_key(cyl)
        case_path = ws.find_checkpoint(robot, n, obstacles=cyl.count, scene=scene)
        case_net = ws.load_cached(robot, n, obstacles=cyl.count, scene=scene)
        methods = [
            ("default start", lambda P=P, c=cyl: tc.solve(robot, P, n, obstacles=c)),
            (
                "default start, Table 2's loop (no descent)",
                lambda P=P, c=cyl: tc.solve(robot, P, n, obstacles=c, config=TABLE2),
            ),
        ]
        if ws.scene_of(case_net.metadata) is not None:  # a general network's start carries no contact set
            methods += [
                (
                    "init='learned' (+ contact set, active-set finish)",
                    lambda P=P, c=cyl: tc.solve(robot, P, n, obstacles=c, init="learned"),
                ),
                (
                    "init='learned' without the bank (the network's contact set, active-set finish)",
                    lambda P=P, c=cyl, p=case_path: network_set(P, c, p),
                ),
                ("network shape + tip force only", lambda P=P, c=cyl: start_shape(P, c)),
                ("learned_contact_start (+ contact set), Table 2's warm loop", lambda P=P, c=cyl: start_set(P, c)),
            ]
        else:  # a general network: init="learned" is the default start; the network's own starts for reference
            methods += [
                (
                    "init='learned' (general network: the default start)",
                    lambda P=P, c=cyl: tc.solve(robot, P, n, obstacles=c, init="learned"),
                ),
                ("network shape + tip force (learned_contact_start)", lambda P=P, c=cyl: start_shape(P, c)),
                (
                    "the network's contact set, active-set finish",
                    lambda P=P, c=cyl, net=case_net: tc.solve(
                        robot, P, n, obstacles=c, init=ws.solution_start(robot, *net.predict(P, c)), config=LEARNED
                    ),
                ),
            ]
        print(f"== {case} ({len(P)} targets)", flush=True)
        walls, cpus, resolved, sols = timed_rounds(methods, rounds)
        cold = sols[methods[0][0]]
        touch = cold.contacts.flatten(1).any(1)
        rows, checks = [], {}
        for name, _ in methods:
            s = sols[name]
            row = obstacle_stats(name, statistics.median(walls[name]), statistics.median(cpus[name]), s, len(P), touch)
            row["resolved_cold"] = resolved[name]
            # the ratio within each round, then its median: robust to load that changes between rounds
            d_cpu = cpus[methods[0][0]]
            row["x_default_paired"] = statistics.median([a / b for a, b in zip(d_cpu, cpus[name], strict=True)])
            row["touching_it_median"] = float(s.iterations[touch].double().median()) if touch.any() else float("nan")
            rows.append(row)
            if s is not cold:
                checks[name] = against_cold(s, cold)
            print(
                f"{name:45s} {row['solves_per_s']:6.0f} solves/s {row['solves_per_cpu_s']:6.0f}/CPU-s conv "
                f"{100 * row['converged']:6.2f}% it mean {row['it_mean']:.2f} touching median "
                f"{row['touching_it_median']:.0f} re-solved {resolved[name]}",
                flush=True,
            )
        with torch.no_grad():
            q, _, lam = case_net.predict(P, cyl)
        start = start_stats(robot, P, cyl, q, lam, touch)
        pos = rod.positions(q, robot.length / n, torch.tensor(robot.base_position, dtype=q.dtype))
        start["node_distance_median_mm"] = float((pos - cold.positions).norm(dim=-1).amax(1).median())
        meta = case_net.metadata
        start.update(
            checkpoint=case_path.name,
            scene_specific=ws.scene_of(meta) is not None,
            checkpoint_samples=int(meta.get("dataset", {}).get("samples", 0)),
        )
        print("start:", start, flush=True)
        out.append(dict(case=case, B=len(P), touching=int(touch.sum()), rows=rows, checks=checks, start=start))
    meta = net.metadata
    return dict(
        cases=out,
        B=B,
        rounds=rounds,
        checkpoint=str(path),
        checkpoint_metrics=meta.get("metrics", {}),
        checkpoint_samples=int(meta.get("dataset", {}).get("samples", 0)),
        contact_method=tc.LMConfig().contact.method,
        dataset_samples=len(ds),
        dataset_in_contact=float(ds.tensors["contacts"].flatten(1).any(1).double().mean()),
        obstacles=ds.identity["obstacles"],
        machine=common.machine(),
        date=common.today(),
        load_average=os.getloadavg() if hasattr(os, "getloadavg") else None,
        note=NOTE,
    )


NOTE = ""  # set by --note: what else ran on the machine during the measurement


def markdown_obstacles_learned(res: dict) -> str:
    o = res["obstacles"]
    load = ", ".join(f"{v:.1f}" for v in res["load_average"] or ())
    lines = [
        "## Learned warm start with obstacles (`benchmarks/warmstart.py --obstacles`, per-sample cylinders)",
        "",
        f"Machine: {res['machine']}. Date: {res['date']}. Load average {load} at the end."
        + (f" {res['note']}" if res.get("note") else "")
        + " Wall-clock timings are noisy; compare the solves per CPU-second and the ratios, measured in the "
        "same run (round-robin).",
        "",
        f"Problems, B = {res['B']} each: held-out targets with their own cylinders, drawn by the dataset's sampler "
        f"from an unused seed (`torchcont.data.ObstacleConfig`: {o['min_count']}–{o['max_count']} finite cylinders, "
        f"radius {o['radius_mm'][0]:.0f}–{o['radius_mm'][1]:.0f} mm, length {o['length_mm'][0]:.0f}–"
        f"{o['length_mm'][1]:.0f} mm; with probability {o['p_block']} slot 0 crosses the sample's free backbone), "
        "and the obstacle benchmark's one- and three-cylinder sets on its feasible targets "
        "(`benchmarks/solve_throughput.py`, section solve_obstacles). Each case's checkpoint is the one "
        '`init="learned"` picks (first table): for the held-out problems the general network '
        f"`{Path(res['checkpoint']).name}`; for the two fixed scenes the scene-specific networks trained on "
        "other targets in exactly those cylinders (`torchcont dataset generate --scene`, docs/data.md). The "
        f"held-out sampler is that of the dataset given ({res['dataset_samples']:,} samples, "
        f"{100 * res['dataset_in_contact']:.1f} % in contact). Paper robot, n = 20, float64, default `LMConfig` "
        f"(contact method `{res['contact_method']}`, with its energy descent) unless a row names Table 2's loop "
        '(`ContactConfig(method="table2", descent=False)`), medians over '
        f"{res['rounds']} round-robin rounds; solves/s include computing the start (network inference). "
        "`init='learned'`: with the general network the default start (its starts measured slower, "
        "`warmstart.learned_solve_start`; the network's shape and tip force as `init=`, the free solve first, and its "
        "contact set with the active-set finish are the rows after it); from a scene-specific network its shape, "
        "tip force and predicted contact set and forces, or where the scene's bank of stored solutions "
        "(`<checkpoint>.bank`, the scene dataset's converged samples) has a target within 80 mm, a first-order fit "
        "through the stored contact solutions round it (`SceneBank.start`); from either the active-set finish "
        "starts in contact whatever the config's method "
        "(`tc.solve` re-solves a failure from the default start; last column). 'network shape + tip force only': "
        "the scene network's start without its contact set. `learned_contact_start`: `init=` the Solution it "
        "returns (with the contact set or the stored solution), solved with Table 2's warm "
        "loop. 'The network's starts alone' are the network's, without the bank. "
        "'Touching': samples whose default-start solution is in contact.",
        "",
        "The network's starts alone (forward kinematics, no solver):",
        "",
        "| problems | checkpoint (training samples) | tip error median / p95 (mm) | largest node distance to the "
        "default start's answer, median (mm) | inside > 0.01 mm / > 1 mm | depth p95 (mm) | predicts contact "
        "| recall / precision (touching) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in res["cases"]:
        s = c["start"]
        kind = "scene-specific, " if s.get("scene_specific") else ""
        lines.append(
            f"| {c['case']} | `{s.get('checkpoint', Path(res['checkpoint']).name)}` ({kind}"
            f"{s.get('checkpoint_samples', res['checkpoint_samples']):,}) | "
            f"{s['tip_median_mm']:.1f} / {s['tip_p95_mm']:.1f} | {s.get('node_distance_median_mm', math.nan):.1f} | "
            f"{100 * s['inside_share']:.1f} % / "
            f"{100 * s['inside_over_1mm']:.1f} % | {s['penetration_p95_mm']:.1f} | "
            f"{100 * s['contact_predicted']:.1f} % | {100 * s['contact_recall']:.1f} % / "
            f"{100 * s['contact_precision']:.1f} % |"
        )
    lines += [
        "",
        "| problems | start | solves/s (wall) | solves per CPU-s | × default (CPU, median of the rounds' ratios) "
        "| converged | converged (touching) "
        "| LM iterations mean / median / p99 | touching: median / mean LM iterations | outer its (touching) "
        "| max penetration (mm) | warm start failed, re-solved cold |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in res["cases"]:
        d = c["rows"][0]
        for r in c["rows"]:
            lines.append(
                f"| {c['case']} | {r['start']} | {r['solves_per_s']:.0f} | {r['solves_per_cpu_s']:.0f} | "
                f"{r.get('x_default_paired', r['solves_per_cpu_s'] / d['solves_per_cpu_s']):.2f}× | "
                f"{100 * r['converged']:.2f}% | "
                f"{100 * r['touching_converged']:.2f}% ({r['touching']}) | {r['it_mean']:.1f} / {r['it_median']:.0f} / "
                f"{r['it_p99']:.0f} | {r['touching_it_median']:.0f} / {r['touching_it_mean']:.1f} | "
                f"{r['touching_outer_mean']:.2f} | {r['penetration_max_mm']:.1e} | {r['resolved_cold']} |"
            )
    lines += [
        "",
        "Against the default start on the same problems (per sample):",
        "",
        "| problems | start | default converged, this not | this converged, default not | both converged "
        "| of these: final e_m > max(default's, 1e-6 mm) | max final e_m, converged (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in res["cases"]:
        for name, k in c["checks"].items():
            lines.append(
                f"| {c['case']} | {name} | {k['cold_converged_this_not']} | {k['this_converged_cold_not']} | "
                f"{k['both_converged']} | {k['final_error_worse_beyond_1e6mm']} | {k['max_final_error_mm']:.1e} |"
            )
    lines += [
        "",
        "Iterations count both attempts of a sample whose warm contact start failed and was re-solved cold "
        '(`tc.solve` adds them up); its time is in the solves/s columns. Goals (issue #24): `init="learned"` '
        "≥ 3× the default start's solves/s, a touching target's median ≤ 8 LM iterations, ≥ 99 % converged.",
    ]
    return "\n".join(lines)


def markdown(res: dict) -> str:
    nearest = res["nearest"]
    rows = res["rows"]
    cold = rows[0]
    lines = [
        "## Warm starts (`benchmarks/warmstart.py`)",
        "",
        f"Machine: {res['machine']}. Date: {res['date']}. The machine was shared with other jobs (load average "
        f"{', '.join(f'{v:.1f}' for v in res['load_average'] or ())} at the end): wall-clock timings are noisy; "
        "solves per CPU-second (this process's CPU time) are less so.",
        "",
        f"Paper robot, n = 20, float64, default `LMConfig` (same tolerance for every start), B = {res['B']} held-out",
        "targets drawn with the dataset's sampler (uniform in the ball |P| ≤ 0.95 L) from an unused seed. Solves/s",
        "include computing the start (inference, nearest-neighbour search); medians over "
        f"{res['rounds']} rounds, each round running every start once in turn.",
        f"Nearest neighbour searches the {nearest['dataset_samples']:,} samples of the training dataset.",
        "",
        "Network alone (forward kinematics of the predicted shape, no solver), on these targets:",
        "",
        "| network | checkpoint | tip error median | 95th percentile | max |",
        "|---|---|---|---|---|",
    ]
    shipped = ws.default_checkpoint().resolve()
    for label, e in res["network"].items():
        ship = "" if Path(e["checkpoint"]).resolve() == shipped else " (not shipped)"
        lines.append(
            f"| {label} | `{Path(e['checkpoint']).name}`{ship} | "
            f"**{e['median_mm']:.2f} mm ({e['median_pct_L']:.3f} % L)** | "
            f"{e['p95_mm']:.2f} mm ({e['p95_pct_L']:.3f} % L) | {e['max_mm']:.1f} mm |"
        )
    lines += [
        f"| nearest neighbour | — | {nearest['median_mm']:.2f} mm | {nearest['p95_mm']:.2f} mm | — |",
        "",
        "| start | solves/s (wall) | × cold | solves per CPU-second | × cold | converged | iterations mean / median "
        "/ p90 / p99 / max | × fewer iterations (mean) | start tip error median / p95 (mm) "
        "| final e_m median / max (mm) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        se = (
            f"{r['start_error_median_mm']:.1f} / {r['start_error_p95_mm']:.1f}" if "start_error_median_mm" in r else "—"
        )
        lines.append(
            f"| {r['start']} | {r['solves_per_s']:.0f} | {r['solves_per_s'] / cold['solves_per_s']:.1f}× | "
            f"{r['solves_per_cpu_s']:.0f} | {r['solves_per_cpu_s'] / cold['solves_per_cpu_s']:.1f}× | "
            f"{100 * r['converged']:.2f}% | {r['it_mean']:.2f} / {r['it_median']:.0f} / {r['it_p90']:.0f} / "
            f"{r['it_p99']:.0f} / {r['it_max']:.0f} | {cold['it_mean'] / r['it_mean']:.1f}× | {se} | "
            f"{r['final_tip_error_median_mm']:.1e} / {r['final_tip_error_max_mm']:.1e} |"
        )
    notes = [r for r in rows if r["note"]]
    for r in notes:
        lines += [
            "",
            f"{r['start']}: {r['note']}; every step solves all paths in one batch, sequentially along the paths.",
        ]
    lines += [
        "",
        "Never worse than the cold start (per sample, same targets):",
        "",
        "| start | cold converged, this not | final e_m > max(cold's, 1e-6 mm) | final e_m > cold's at all "
        "| max final e_m (mm) | cold max final e_m (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in res["checks"].items():
        lines.append(
            f"| {name} | {c['cold_converged_learned_not']} | {c['final_error_worse_beyond_1e6mm']} | "
            f"{c['final_error_larger_at_all']} | {c['max_final_error_mm']:.1e} | {c['cold_max_final_error_mm']:.1e} |"
        )
    lines += [
        "",
        "Unconverged samples keep their real final tip error in this comparison. Below 1e-6 mm (issue 2's e_m goal)",
        "two converged answers are equally accurate: both meet the same residual tolerance ‖f‖∞ ≤ 1e-11.",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# Free space, forward model: the stiff robot of TorchCont/AirbagReach-v0 (section "warmstart_airbag")
# --------------------------------------------------------------------------------------------------


def run_airbag(checkpoint: Path | None, B: int = 1024, rounds: int = 5) -> dict:
    """Forward solves ``tc.equilibrium(robot, rest_curvature=ω0)`` of the AirbagReach robot from the
    straight start (its default), the rest shape (ω0 composed, no gravity) and the learned forward
    start (inference included), on B airbag settings drawn as the env's goal bank draws them."""
    from torchcont.envs.airbag_reach import default_robot, goal_lengths

    from torchcont.actuation import geometry as airbags

    torch.set_num_threads(1)
    robot, n = default_robot(), 20
    if checkpoint is None:
        checkpoint = ws.find_checkpoint(robot, n, mode="forward")
    net = ws.WarmStart.load(checkpoint, robot, n)
    lengths = goal_lengths(robot, B, HELDOUT_SEED)
    rest = airbags.rest_curvature(robot, lengths, n)
    rest_net = ws.WarmStart(robot, n, ws.WarmStartConfig(hidden=(1,), mode="forward", prior="rest_shape"))

    def rest_shape():
        return ws.compose(torch.tensor(robot.base_quaternion, dtype=torch.float64), rest_net.prior(rest)[0])

    starts = {
        "straight (default)": lambda: None,
        "rest shape (closed form, no gravity)": rest_shape,
        "learned (`warmstart_airbag_n20.pt`)": lambda: net.predict(rest)[0],
    }
    tc.equilibrium(robot, rest_curvature=rest[:8], n_elements=n)  # warm-up
    wall = {k: [] for k in starts}
    cpu = {k: [] for k in starts}
    sols: dict = {}
    starts_q: dict = {}
    for _ in range(rounds):
        for name, make in starts.items():
            t0, c0 = time.perf_counter(), time.process_time()
            q = make()
            sol = tc.equilibrium(robot, rest_curvature=rest, n_elements=n, init=q)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
            sols[name], starts_q[name] = sol, q
    ref = sols["straight (default)"]
    rows = []
    for name in starts:
        sol = sols[name]
        it = sol.iterations.double()
        q = starts_q[name]
        if q is None:
            start_err = None
        else:
            pos = rod.positions(q, robot.length / n, torch.tensor(robot.base_position, dtype=torch.float64))
            start_err = (pos[:, -1] - ref.tip).norm(dim=-1)
        both = sol.converged & ref.converged
        rows.append(
            {
                "start": name,
                "solves_per_s": B / statistics.median(wall[name]),
                "solves_per_cpu_s": B / statistics.median(cpu[name]),
                "converged": float(sol.converged.double().mean()),
                "it_mean": float(it.mean()),
                "it_median": float(it.median()),
                "it_p90": float(it.quantile(0.9)),
                "it_max": float(it.max()),
                "start_tip_error_median_mm": None if start_err is None else float(start_err.median()),
                "start_tip_error_p95_mm": None if start_err is None else float(start_err.quantile(0.95)),
                "max_node_distance_to_straight_mm": float(
                    (sol.positions - ref.positions).norm(dim=-1).amax(1)[both].max()
                ),
            }
        )
    return {
        "machine": common.machine(),
        "date": common.today(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "B": B,
        "rounds": rounds,
        "checkpoint": str(checkpoint),
        "paper": run_paper_free(B, rounds),
        "network_tip_error_holdout_median_mm": net.metadata.get("metrics", {}).get("tip_error_median_mm"),
        "rows": rows,
    }


def run_paper_free(B: int, rounds: int) -> list[dict]:
    """The paper robot in free space: ``init="auto"`` (the closed-form chain, the default) against
    ``init="learned"`` (the shipped free-space network), B held-out targets, round-robin."""
    robot, n = tc.Robot.paper(), 20
    P = sample_targets(robot, B, chunk_generator(HELDOUT_SEED, 0), SamplingConfig())
    for init in ("auto", "learned"):
        tc.solve(robot, P[:8], n, init=init)  # warm-up (and the network's load)
    wall: dict = {"auto": [], "learned": []}
    cpu: dict = {"auto": [], "learned": []}
    sols = {}
    for _ in range(rounds):
        for init in wall:
            t0, c0 = time.perf_counter(), time.process_time()
            sols[init] = tc.solve(robot, P, n, init=init)
            wall[init].append(time.perf_counter() - t0)
            cpu[init].append(time.process_time() - c0)
    return [
        {
            "start": init,
            "solves_per_s": B / statistics.median(wall[init]),
            "solves_per_cpu_s": B / statistics.median(cpu[init]),
            "converged": float(sols[init].converged.double().mean()),
            "it_mean": float(sols[init].iterations.double().mean()),
            "it_max": float(sols[init].iterations.max()),
        }
        for init in wall
    ]


def markdown_airbag(res: dict) -> str:
    rows = res["rows"]
    base = rows[0]
    lines = [
        "## Learned forward start for the AirbagReach robot (`benchmarks/warmstart.py --airbag`)",
        "",
        f"Machine: {res['machine']}. Date: {res['date']}. Load average "
        f"{', '.join(f'{v:.1f}' for v in res['load_average'] or ())} at the end (the machine was shared).",
        "",
        "`tc.equilibrium(robot, rest_curvature=ω0, n_elements=20)`, free space, gravity, default `LMConfig`, "
        "float64, 1 thread, for the stiff robot of `TorchCont/AirbagReach-v0` (`envs.airbag_reach.default_robot`: "
        "EI = 1e6 N·mm², GJ = 8e5 N·mm²). "
        f"B = {res['B']} airbag settings drawn as the env's goal bank draws them (`goal_lengths`, max bend 0.8 rad, "
        "an unused seed; the training data used another seed and a wider bend range). Solves/s include computing "
        f"the start (network inference); medians over {res['rounds']} rounds, each running every start once in turn. "
        "The env uses the learned start for its goal bank when a checkpoint matches its robot and n; its steps "
        "start from the previous step's solution.",
        "",
        "| start | solves/s (wall) | × straight | solves per CPU-second | × straight | converged "
        "| iterations mean / median / p90 / max | × fewer iterations (mean) | start tip error median / p95 (mm) "
        "| max node distance to the straight start's answer (mm) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        se = (
            "—"
            if r["start_tip_error_median_mm"] is None
            else f"{r['start_tip_error_median_mm']:.1f} / {r['start_tip_error_p95_mm']:.1f}"
        )
        lines.append(
            f"| {r['start']} | {r['solves_per_s']:.0f} | {r['solves_per_s'] / base['solves_per_s']:.2f}× | "
            f"{r['solves_per_cpu_s']:.0f} | {r['solves_per_cpu_s'] / base['solves_per_cpu_s']:.2f}× | "
            f"{100 * r['converged']:.1f}% | {r['it_mean']:.2f} / {r['it_median']:.0f} / {r['it_p90']:.0f} / "
            f"{r['it_max']:.0f} | {base['it_mean'] / r['it_mean']:.2f}× | {se} | "
            f"{r['max_node_distance_to_straight_mm']:.1e} |"
        )
    auto, learned = res["paper"]
    lines += [
        "",
        "The paper robot in free space, same run (`tc.solve`, B held-out targets of the dataset sampler, "
        "default `LMConfig`): the closed-form start is as good as the learned one.",
        "",
        "| start | solves/s (wall) | solves per CPU-second | × auto (CPU) | converged | iterations mean / max |",
        "|---|---|---|---|---|---|",
    ]
    for r in (auto, learned):
        lines.append(
            f'| `init="{r["start"]}"` | {r["solves_per_s"]:.0f} | {r["solves_per_cpu_s"]:.0f} | '
            f"{r['solves_per_cpu_s'] / auto['solves_per_cpu_s']:.2f}× | {100 * r['converged']:.1f}% | "
            f"{r['it_mean']:.2f} / {r['it_max']:.0f} |"
        )
    return "\n".join(lines)


def _set_threads(count: int) -> tuple[int, int]:
    """Set torch's intra-op threads and numba's parallel-loop threads (at most its pool's size); the old pair."""
    import numba

    old = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(count)
    numba.set_num_threads(min(count, numba.config.NUMBA_NUM_THREADS))
    return old


def _emit(args: argparse.Namespace, res: dict, text: str, section: str) -> int:
    """Write the raw results (--json) and print the table (--quick) or write it into RESULTS.md's section."""
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    if args.quick:
        print(text)
    else:
        common.write_section(section, text)
        print(f"wrote {common.RESULTS}")
    return 0


def _main_obstacles(ap: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """The --obstacles sections (per-sample cylinders: the learned start; scenes: cold, neighbour, paths)."""
    if args.from_json:
        res = json.loads(args.from_json.read_text())
        learned = "cases" in res
        section = args.section if args.section != "warmstart" else None
        section = section or ("warmstart_obstacles_learned" if learned else "warmstart_obstacles")
        common.write_section(section, (markdown_obstacles_learned if learned else markdown_obstacles)(res))
        print(f"wrote {common.RESULTS}")
        return 0
    if args.dataset is None:
        ap.error("--dataset is required (or --from-json)")
    per_sample = not (TorchcontDataset(args.dataset, fields=("targets",)).obstacle_config or _NoScenes).scenes
    if args.section != "warmstart":
        section = args.section
    else:
        section = "warmstart_obstacles_learned" if per_sample else "warmstart_obstacles"
    if len(args.checkpoint) > 1:
        ap.error("--obstacles takes at most one --checkpoint")
    ckpt = args.checkpoint[0] if args.checkpoint else None
    if per_sample:
        B, rounds = (4, 1) if args.quick else (args.batch, args.rounds)
        res = run_obstacles_learned(args.dataset, ckpt, B=B, rounds=rounds)
        if args.json:  # before the table: a long run's results survive a rendering error
            args.json.write_text(json.dumps(res, indent=1))
        text = markdown_obstacles_learned(res)
    else:
        if args.quick:
            res = run_obstacles(args.dataset, B=8, rounds=1, paths=4, steps=2)
        else:
            res = run_obstacles(args.dataset, B=args.batch, rounds=args.rounds, paths=args.paths, steps=args.steps)
        text = markdown_obstacles(res)
    return _emit(args, res, text, section)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, help="dataset directory (n = 20) for the nearest neighbour")
    ap.add_argument(
        "--checkpoint",
        type=Path,
        action="append",
        default=[],
        help="warm-start checkpoint(s) (default: the shipped one)",
    )
    ap.add_argument("--quick", action="store_true", help="smoke size; print only, do not write RESULTS.md")
    ap.add_argument("--json", type=Path, help="also write the raw results here")
    ap.add_argument("--from-json", type=Path, help="re-render RESULTS.md from results written earlier with --json")
    ap.add_argument("--section", default="warmstart")
    ap.add_argument("--rounds", type=int, default=3, help="timing rounds (round-robin over the starts)")
    ap.add_argument(
        "--obstacles",
        action="store_true",
        help="the obstacle benchmark: a dataset with obstacle scenes gives section warmstart_obstacles (cold, "
        "nearest neighbour, paths); one with per-sample obstacles (scenes = 0) the learned warm start with obstacle "
        "inputs, section warmstart_obstacles_learned",
    )
    ap.add_argument("--batch", type=int, default=1024, help="obstacles: held-out targets (default 1024)")
    ap.add_argument("--paths", type=int, default=64, help="obstacles: S paths (default 64)")
    ap.add_argument("--steps", type=int, default=16, help="obstacles: steps per path (default 16)")
    ap.add_argument("--note", default="", help="obstacles: a sentence on what else ran on the machine")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="obstacles: torch and numba threads (default 1: the documented figures are one thread)",
    )
    ap.add_argument(
        "--airbag",
        action="store_true",
        help="the forward start of the AirbagReach robot (section warmstart_airbag; no dataset needed)",
    )
    args = ap.parse_args(argv)
    if args.airbag:
        if args.from_json:
            res = json.loads(args.from_json.read_text())
        else:
            ckpt = args.checkpoint[0] if args.checkpoint else None
            res = run_airbag(ckpt, B=16 if args.quick else args.batch, rounds=1 if args.quick else max(args.rounds, 5))
        section = "warmstart_airbag" if args.section == "warmstart" else args.section
        return _emit(args, res, markdown_airbag(res), section)
    if args.obstacles:
        global NOTE
        NOTE = args.note
        if args.threads < 1:
            ap.error(f"--threads must be ≥ 1, got {args.threads}")
        torch_threads, numba_threads = _set_threads(args.threads)
        try:
            return _main_obstacles(ap, args)
        finally:  # an in-process caller (the tests) keeps its threads
            import numba

            torch.set_num_threads(torch_threads)
            numba.set_num_threads(numba_threads)
    if args.from_json:
        common.write_section(args.section, markdown(json.loads(args.from_json.read_text())))
        print(f"wrote {common.RESULTS}")
        return 0
    if args.dataset is None:
        ap.error("--dataset is required (or --from-json)")
    if args.quick:
        res = run(args.dataset, args.checkpoint, B=32, rounds=1, paths=8, steps=3)
    else:
        res = run(args.dataset, args.checkpoint, B=1024, rounds=args.rounds, paths=None, steps=16)
    return _emit(args, res, markdown(res), args.section)


if __name__ == "__main__":
    sys.exit(main())
