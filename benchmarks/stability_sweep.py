"""Sweep of random inverse, forward and contact problems: is every CONVERGED answer stable (issue #23)?

    python benchmarks/stability_sweep.py            # about 10,000 problems, writes benchmarks/RESULTS.md
    python benchmarks/stability_sweep.py --quick    # smoke size, prints only

Each group is solved twice, n = 20, float64: without the stability step (``_stabilise=False``,
the solver before issue #23: its answers are tested here, "caught" are the CONVERGED ones that
fail) and as released. Every CONVERGED answer of the release is then checked again with the dense
restricted Hessian (:func:`torchcont.stability.lowest_mode`, independent of the O(n) inertia
count): "saddles left" must be 0. Forward groups: the free energy mode with the old stall test
(``lm.ENERGY_PROGRESS = inf``) and the new one; forward contact solves given the tip force of an
inverse contact solve, started from its answer (``init=``) and from the default start, and how
many return the inverse answer's shape.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont.model.obstacles import Cylinders, signed_distance  # noqa: E402
from torchcont.solver import backends, fallbacks, lm, stability  # noqa: E402
from torchcont.solver.inputs import robot_tensors, scaled_loads, scaled_obstacles  # noqa: E402
from torchcont.solver.residuals import RodProblem  # noqa: E402

N = 20
ROBOTS = {
    "paper (straight start)": (tc.Robot.paper(), "straight"),
    "stiff weightless": (tc.Robot(young_modulus=6200.0, shear_modulus=2400.0, weight_per_length=0.0), "auto"),
    "soft heavy (10× E)": (tc.Robot(young_modulus=62.0, shear_modulus=24.0), "auto"),
}
CYLINDERS = {
    "one cylinder": [tc.Cylinder.preset("paper-e3.1")],
    "three cylinders": [
        tc.Cylinder.preset("paper-e3.1"),
        tc.Cylinder.preset("paper-e3.2"),
        tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0),
    ],
}


def _problem(robot, sol, formulation, targets=None, tip_force=None):
    B, n = sol.quaternions.shape[0], sol.quaternions.shape[1] - 1
    L = robot.length
    base, _, g, D = robot_tensors(robot, torch.float64, torch.device("cpu"))
    F_ref = torch.full((B,), robot.EI / L**2 + robot.weight_per_length * L, dtype=torch.float64)
    if tip_force is not None:
        F_ref = F_ref + tip_force.norm(dim=-1)
    gf, st = scaled_loads(robot, n, F_ref, g, D, torch.float64, torch.device("cpu"))
    if formulation == "kkt":
        problem = RodProblem(formulation="kkt", n=n, stiffness=st, gravity_forces=gf, target=(targets - base) / L)
    else:
        f = tip_force / F_ref[:, None]
        problem = RodProblem(
            formulation="forward", n=n, stiffness=st, gravity_forces=gf, tip_force=f, tip_moment=torch.zeros_like(f)
        )
    return problem, F_ref, base


def _tested(robot, sol, formulation, targets=None, tip_force=None, cylinders=()):
    """(fails the O(n) test, dense saddle) per CONVERGED sample (others False)."""
    problem, F_ref, base = _problem(robot, sol, formulation, targets, tip_force)
    cyl = scaled_obstacles(robot, cylinders, len(sol), base) if len(cylinders) else None
    conv = sol.converged.nonzero().squeeze(1)
    fails = torch.zeros(len(sol), dtype=torch.bool)
    saddle = torch.zeros(len(sol), dtype=torch.bool)
    if conv.numel():
        ok, (Jd, Ju, b) = fallbacks.stability_of(problem, sol, F_ref, cyl, tc.LMConfig(), conv, backends.COMPILED)
        fails[conv] = ~ok
        low = torch.cat([stability.lowest_mode(Jd[i : i + 256], Ju[i : i + 256],
                                               stability.Border(b.C[i : i + 256], b.E[i : i + 256]))[0]
                         for i in range(0, conv.numel(), 256)])  # fmt: skip
        saddle[conv] = low < -stability.SADDLE_TOL
    return fails, saddle


def _row(group, B, before, after, fails_before, saddle_after, t_before, t_after, note=""):
    caught = fails_before
    status = after.status
    return dict(
        group=group,
        B=B,
        converged_before=before.converged.double().mean().item(),
        caught=int(caught.sum()),
        caught_converged=int((caught & after.converged).sum()),
        caught_unstable=int((caught & (status == tc.Status.UNSTABLE)).sum()),
        converged_after=after.converged.double().mean().item(),
        unstable_after=int((status == tc.Status.UNSTABLE).sum()),
        saddles_left=int(saddle_after.sum()),
        seconds_before=t_before,
        seconds_after=t_after,
        note=note,
    )


def run(B_inv, B_fwd, B_cyl):
    rows = []
    for name, (robot, init) in ROBOTS.items():
        P = common.workspace_targets(B_inv, 1)
        t = time.perf_counter()
        before = tc.solve(robot, P, N, init=init, _stabilise=False)
        tb = time.perf_counter() - t
        t = time.perf_counter()
        after = tc.solve(robot, P, N, init=init)
        ta = time.perf_counter() - t
        fb, _ = _tested(robot, before, "kkt", P)
        _, sa = _tested(robot, after, "kkt", P)
        rows.append(_row(f"inverse, {name}", B_inv, before, after, fb, sa, tb, ta))
        print(rows[-1], flush=True)
    robot = tc.Robot.paper()
    for name, cyls in CYLINDERS.items():
        P = common.workspace_targets(4 * B_cyl, 2)
        c = Cylinders.from_obstacles(cyls, batch=len(P))
        phi, _ = signed_distance(c, P[:, None, :])
        P = P[(phi > robot.diameter / 2).flatten(1).all(1)][:B_cyl]
        t = time.perf_counter()
        before = tc.solve(robot, P, N, obstacles=cyls, _stabilise=False)
        tb = time.perf_counter() - t
        t = time.perf_counter()
        after = tc.solve(robot, P, N, obstacles=cyls)
        ta = time.perf_counter() - t
        fb, _ = _tested(robot, before, "kkt", P, cylinders=cyls)
        _, sa = _tested(robot, after, "kkt", P, cylinders=cyls)
        rows.append(_row(f"inverse, paper, {name}", len(P), before, after, fb, sa, tb, ta))
        print(rows[-1], flush=True)
        f = after.tip_force[after.converged][:B_fwd]
        inv = after.index(after.converged.nonzero().squeeze(1)[:B_fwd])
        for start in ("the inverse answer", "the default start"):
            init = inv if start == "the inverse answer" else None
            t = time.perf_counter()
            before = tc.equilibrium(robot, tip_force=f, n_elements=N, obstacles=cyls, init=init, _stabilise=False)
            tb = time.perf_counter() - t
            t = time.perf_counter()
            fwd = tc.equilibrium(robot, tip_force=f, n_elements=N, obstacles=cyls, init=init)
            ta = time.perf_counter() - t
            fb, _ = _tested(robot, before, "forward", tip_force=f, cylinders=cyls)
            _, sa = _tested(robot, fwd, "forward", tip_force=f, cylinders=cyls)
            same = ((fwd.positions - inv.positions).norm(dim=-1).amax(1) < 1.0) & fwd.converged
            note = f"{100 * same.double().mean().item():.1f} % return the inverse answer's shape (< 1 mm)"
            rows.append(_row(f"forward, paper, {name}, from {start}", len(f), before, fwd, fb, sa, tb, ta, note))
            print(rows[-1], flush=True)
    g = torch.Generator().manual_seed(3)
    d = torch.randn(B_fwd, 3, generator=g, dtype=torch.float64)
    f = d / d.norm(dim=1, keepdim=True) * 0.5 * torch.rand(B_fwd, 1, generator=g, dtype=torch.float64)
    old = lm.ENERGY_PROGRESS
    lm.ENERGY_PROGRESS = float("inf")  # the stall test before issue #23
    try:
        t = time.perf_counter()
        before = tc.equilibrium(robot, tip_force=f, n_elements=N)
        tb = time.perf_counter() - t
    finally:
        lm.ENERGY_PROGRESS = old
    t = time.perf_counter()
    after = tc.equilibrium(robot, tip_force=f, n_elements=N)
    ta = time.perf_counter() - t
    fb, _ = _tested(robot, before, "forward", tip_force=f)
    _, sa = _tested(robot, after, "forward", tip_force=f)
    stalled = int((before.status == tc.Status.STALLED).sum())
    rows.append(_row("forward, paper, |f| ≤ 0.5 N", B_fwd, before, after, fb, sa, tb, ta,
                     f"STALLED with the old stall test: {stalled}"))  # fmt: skip
    print(rows[-1], flush=True)
    return rows


def markdown(rows, header):
    total = sum(r["B"] for r in rows)
    out = [
        "## Stability sweep (issue #23): is every CONVERGED answer a stable equilibrium?",
        "",
        header,
        "",
        f"`benchmarks/stability_sweep.py`, {total:,} problems, n = 20, float64. 'Before': the same solve "
        "without the stability step; 'caught': its CONVERGED answers that fail the restricted-Hessian "
        "test; what became of them in the release (CONVERGED after a re-solve, or UNSTABLE). 'Saddles "
        "left': CONVERGED answers of the release whose dense restricted Hessian has an eigenvalue below "
        "−1e-9 × its largest.",
        "",
        "| group | B | converged before | caught | → converged | → UNSTABLE | converged after | UNSTABLE "
        "| saddles left | s before / after | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['group']} | {r['B']} | {100 * r['converged_before']:.1f}% | {r['caught']} | "
            f"{r['caught_converged']} | {r['caught_unstable']} | {100 * r['converged_after']:.1f}% | "
            f"{r['unstable_after']} | {r['saddles_left']} | {r['seconds_before']:.1f} / {r['seconds_after']:.1f} | "
            f"{r['note']} |"
        )
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke size; print only, do not write RESULTS.md")
    args = ap.parse_args(argv)
    sizes = (32, 16, 16) if args.quick else (1024, 1024, 1024)
    rows = run(*sizes)
    text = markdown(rows, f"Machine: {common.machine()}. Date: {common.today()}.")
    if args.quick:
        print(text)
    else:
        common.write_section("stability_sweep", text)
        print(f"wrote {common.RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
