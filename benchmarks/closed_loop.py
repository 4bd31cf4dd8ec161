"""Closed-loop benchmark (issue #27): open loop and closed loop on the same held-out paths and plant.

The plant (torchcont.hardware.plant.simulated_plant) is the simulated lower computer whose airbags
(their own scattered timing, noise per opening) bend a true robot 20 % softer and 10 % heavier than
the controller's model (the stiff stand-in of TorchCont/AirbagReach-v0), watched by a tracker with
1 mm noise per axis, 20 ms latency, 100 Hz. Held-out paths: P paths of W waypoints, each the tips
of the true robot's forward solves along a straight line between two random airbag settings (seed
not the AirbagReach goal bank's), in scenes of 0–3 cylinders placed beside the path's shapes
(torchcont.envs sampling, the path's backbones kept out). Every controller runs every path on a fresh
plant with the same seeds. Reported: the true final tip error per waypoint (the plant's noise-free
tip), the measured one, the controller's compute per waypoint (start + refine + lengths + schedule)
and the stops.

Controllers are factories ``(model, n_elements) -> LengthController`` (torchcont.control) in
CONTROLLERS, each with the corrections it may make; a policy plugs in the same way:

    CONTROLLERS["policy"] = Leg(lambda model, n: MyPolicyController(...), max_corrections=10)

    python benchmarks/closed_loop.py                # writes its RESULTS.md section and docs/control.png
    python benchmarks/closed_loop.py --contact      # scenes the path runs into: docs/control_contact.png
    python benchmarks/closed_loop.py --paths 2      # smoke size, prints only
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont.actuation import geometry as airbags  # noqa: E402
from torchcont.control import ControlStop, ModelController, run_path  # noqa: E402
from torchcont.hardware.driver import Device  # noqa: E402
from torchcont.hardware.plant import Mismatch, TrackerConfig, simulated_plant  # noqa: E402

FIGURE = Path(__file__).resolve().parent.parent / "docs" / "control.png"
SEED = 7027  # held out: the AirbagReach goal bank uses 2024


@dataclasses.dataclass(frozen=True)
class Leg:
    """One controller of the comparison: its factory and how many corrections it may make per waypoint."""

    make: Callable[[tc.Robot, int], object]
    max_corrections: int = 3
    tolerance_mm: float = 2.0


CONTROLLERS: dict[str, Leg] = {
    "open loop": Leg(lambda model, n: ModelController(model, n, gain=0.0), max_corrections=0),
    "closed loop": Leg(lambda model, n: ModelController(model, n), max_corrections=3),
}

# The policy leg (benchmarks/closed_loop_policy.py): the shipped AirbagReach policy, one policy step
# per move, up to its episode length per waypoint, until the measured error is within its own tolerance.
from closed_loop_policy import MOVES, SHIPPED, PolicyController, policy_tolerance, preload  # noqa: E402

POLICY_NOTE = (
    "\n\nPolicy: `checkpoints/airbag_reach_ppo.zip` (TorchCont/AirbagReach-v0, train/rl/README.md), one policy step "
    "(at most 2 mm per airbag) per move, up to {moves} moves per waypoint until the measured error is within its "
    "tolerance of {tol:g} mm; its observation is the env's with the tracker's tip and the commanded lengths (the "
    "backbone and contact force from the model at those lengths). Its compute per waypoint is one such step "
    "(observation, network, the model's forward solve), not a whole plan."
)
if SHIPPED.exists():
    preload()
    CONTROLLERS["policy"] = Leg(
        lambda model, n: PolicyController(model, n), max_corrections=MOVES - 1, tolerance_mm=policy_tolerance()
    )


def model_robot() -> tc.Robot:
    from torchcont.envs.airbag_reach import default_robot

    return default_robot()


@dataclasses.dataclass
class Case:
    """A held-out path: its targets (W, 3) mm, its cylinders, and the true start shape's lengths."""

    targets: np.ndarray
    obstacles: list
    n_obstacles: int


def held_out_paths(
    P: int, W: int, mismatch: Mismatch, n: int = 20, seed: int = SEED, contact: bool = False
) -> list[Case]:
    """P paths of W waypoints: the true robot's tips along lines between random airbag settings.

    Path p has p % 4 cylinders, drawn by the AirbagReach sampler (the first across the path with
    probability 0.5) clear of the straight start and of every waypoint's free shape (beside the
    path: the model must plan around them, the true robot does not touch them at the targets).
    With ``contact``, only of the upper half of each free shape, so the lower half may run into
    them; the targets are then the true robot's contact equilibria along the path (each solve
    warm-started from the previous one, as the robot moves). A path whose solves do not all
    converge is drawn again (up to 5 times), else kept without cylinders.
    """
    from torchcont.envs._core import ObstacleSampling, sample_obstacles
    from torchcont.envs.airbag_reach import goal_lengths, straight_start

    model = model_robot()
    true = mismatch.apply(model)
    g = torch.Generator().manual_seed(seed)
    ends = goal_lengths(model, 2 * P, seed, max_bend=0.5)
    straight = straight_start(true, n, airbags.AirbagGeometry())
    cases = []
    for p in range(P):
        u = torch.linspace(0.0, 1.0, W, dtype=torch.float64)[:, None, None]
        lengths = (1 - u) * ends[2 * p] + u * ends[2 * p + 1]
        rest = airbags.rest_curvature(true, lengths, n)
        free = tc.equilibrium(true, rest_curvature=rest, n_elements=n)
        targets, cyl = free.tip.numpy(), []
        k = p % 4  # 0–3 cylinders, in turn
        upto = n // 2 + 1 if contact else n + 1
        mids = 0.5 * (free.positions[:, 1:upto] + free.positions[:, : upto - 1])
        keep = torch.cat([straight.positions[0], free.positions[:, :upto].reshape(-1, 3), mids.reshape(-1, 3)])[None]
        for _ in range(5 if k else 0):
            cfg = ObstacleSampling(min_count=k, max_count=k)
            out = sample_obstacles(g, cfg, free.tip[:1], free.tip[-1:], keep, true.diameter / 2)
            draw = [
                tc.Cylinder(
                    tuple(out["point"][0, j].tolist()),
                    tuple(out["direction"][0, j].tolist()),
                    float(out["radius"][0, j]),
                    float(out["length"][0, j]),
                )
                for j in range(k)
                if bool(out["mask"][0, j])
            ]
            tips, sol, ok = [], straight, True
            for w in range(W):
                sol = tc.equilibrium(true, rest_curvature=rest[w : w + 1], n_elements=n, obstacles=draw, init=sol)
                ok = ok and bool(sol.converged[0])
                tips.append(sol.tip[0].numpy())
            if ok:
                targets, cyl = np.array(tips), draw
                break
        cases.append(Case(targets, cyl, len(cyl)))
    return cases


def run_leg(name: str, leg: Leg, cases: list[Case], mismatch: Mismatch, time_scale: float, n: int = 20) -> dict:
    model = model_robot()
    true_err, meas_err, compute, cpu, corr, stops, records = [], [], [], [], [], [], []
    t0 = time.perf_counter()
    for i, case in enumerate(cases):
        tracker = TrackerConfig(seed=SEED + i)
        with simulated_plant(model, case.obstacles, mismatch, tracker, time_scale=time_scale) as sim:
            with Device(sim.url) as dev:
                ctrl = leg.make(model, n)
                try:
                    res = run_path(
                        dev,
                        ctrl,
                        case.targets,
                        case.obstacles,
                        max_corrections=leg.max_corrections,
                        tolerance_mm=leg.tolerance_mm,
                        truth=sim.true_tip,
                    )
                except ControlStop as exc:
                    stops.append(f"path {i}: {exc.reason}: {exc}")
                    continue
        true_err += res.true_error_mm.tolist()
        meas_err += res.final_error_mm.tolist()
        compute += res.compute_ms.tolist()
        cpu += res.compute_cpu_ms.tolist()
        corr += res.correction_compute_ms.tolist()
        records += [dict(r, path=i, obstacles=case.n_obstacles) for r in res.records if r["event"] == "step"]
    return {
        "name": name,
        "true_error_mm": np.asarray(true_err),
        "measured_error_mm": np.asarray(meas_err),
        "compute_ms": np.asarray(compute),
        "compute_cpu_ms": np.asarray(cpu),
        "correction_ms": np.asarray(corr),
        "stops": stops,
        "records": records,
        "seconds": time.perf_counter() - t0,
    }


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def summary(legs: list[dict], L: float, cases: list[Case]) -> str:
    rows = [
        "| controller | waypoints | true final error median / p95 (mm) | % of L median / p95 | "
        "measured median (mm) | moves per waypoint (mean) | compute per waypoint, CPU median / p95 (ms) | "
        "wall median (ms) | per correction, wall median (ms) | stops | benchmark wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for leg in legs:
        e, c = leg["true_error_mm"], leg["compute_ms"]
        rows.append(
            f"| {leg['name']} | {len(e)} | {_pct(e, 50):.2f} / {_pct(e, 95):.2f} | "
            f"{100 * _pct(e, 50) / L:.2f} / {100 * _pct(e, 95) / L:.2f} | {_pct(leg['measured_error_mm'], 50):.2f} | "
            f"{(len(c) + len(leg['correction_ms'])) / max(len(c), 1):.2f} | "
            f"{_pct(leg['compute_cpu_ms'], 50):.2f} / {_pct(leg['compute_cpu_ms'], 95):.2f} | {_pct(c, 50):.2f} | "
            f"{_pct(leg['correction_ms'], 50):.2f} | {len(leg['stops'])} | {leg['seconds']:.0f} |".replace(
                "| nan |", "| — |"
            )
        )
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=16, help="held-out paths (default 16: 4 of each of 0–3 cylinders)")
    ap.add_argument("--waypoints", type=int, default=5)
    ap.add_argument("--time-scale", type=float, default=50.0)
    ap.add_argument("--only", action="append", default=[], help="run only this controller (repeatable)")
    ap.add_argument("--contact", action="store_true", help="scenes whose cylinders the path's shapes run into")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    full = args.paths == 16 and args.waypoints == 5 and not args.only
    mismatch = Mismatch()
    cases = held_out_paths(args.paths, args.waypoints, mismatch, contact=args.contact)
    legs = [
        run_leg(k, v, cases, mismatch, args.time_scale)
        for k, v in CONTROLLERS.items()
        if not args.only or k in args.only
    ]
    L = model_robot().length
    table = summary(legs, L, cases)
    print(table)
    for leg in legs:
        for s in leg["stops"]:
            print(f"{leg['name']}: {s}")
    if full:
        write(legs, table, cases, args)
    return 0


def write(legs, table, cases, args) -> None:
    counts = [c.n_obstacles for c in cases]
    scene = (
        "cylinders the lower half of the path's shapes runs into (the targets are contact equilibria)"
        if args.contact
        else "cylinders beside the path's shapes"
    )
    stops = "".join(f"\n- {leg['name']}: {s}" for leg in legs for s in leg["stops"])
    body = (
        f"## Closed loop{' with contact' if args.contact else ''} (issue #27, `benchmarks/closed_loop.py"
        f"{' --contact' if args.contact else ''}`)\n\n"
        f"{common.machine()}, {common.today()}. {len(cases)} held-out paths × {args.waypoints} waypoints, "
        f"{scene} (per path: {', '.join(str(counts.count(k)) + ' with ' + str(k) for k in range(4))}); plant: "
        f"true robot {Mismatch().stiffness:+.0%} stiffness, {Mismatch().weight:+.0%} weight, scattered airbags "
        "(5 % τ, 1 mm asymptotes per airbag, 1 % per opening), tracker 1 mm per axis, 20 ms latency, 100 Hz; "
        f"simulator time scale {args.time_scale:g}. Errors: the plant's true tip against the target after each "
        "waypoint's last move (waypoints of paths that stopped are not counted; the stops are listed). Compute: "
        "the controller's first command of a waypoint (start, refine, lengths, schedule), one thread, CPU time of "
        "the thread and wall time (the 2-core machine was shared with other jobs).\n\n"
        + table
        + (POLICY_NOTE.format(tol=policy_tolerance(), moves=MOVES) if any(x["name"] == "policy" for x in legs) else "")
        + ("\n\nStops:" + stops if stops else "")
        + "\n"
    )
    common.write_section("closed_loop_contact" if args.contact else "closed_loop", body)
    from torchcont.control.plots import plot_path

    leg = next(leg for leg in legs if leg["name"].startswith("closed loop"))
    done = {r["path"] for r in leg["records"]}
    pick = max(done, key=lambda i: (cases[i].n_obstacles, -i))  # the first path with the most cylinders
    figure = FIGURE.with_name("control_contact.png") if args.contact else FIGURE
    plot_path(
        [r for r in leg["records"] if r["path"] == pick],
        cases[pick].obstacles,
        path=str(figure),
        title=f"{leg['name']}: held-out path {pick}, {cases[pick].n_obstacles} cylinders, simulated plant",
    )


if __name__ == "__main__":
    raise SystemExit(main())
