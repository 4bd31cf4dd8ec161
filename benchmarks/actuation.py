"""Airbag feasibility over the workspace and the model error e_m (docs/actuation.md, section 1 and 2).

    python benchmarks/actuation.py            # prints the markdown tables of docs/actuation.md
    python benchmarks/actuation.py --write    # and writes the "actuation" section of RESULTS.md

Feasibility: the paper robot, 500 workspace targets (common.workspace_targets, seed 0), n = 20 and
40, default AirbagGeometry. e_m: 8 targets (workspace_targets(8, seed=1, rmin=0.5, rmax=0.9)), the
paper robot and stiffer ones (torsional stiffness 0.8·EI), both length modes, n = 10, 20, 40.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont.actuation import geometry as geo  # noqa: E402


def feasibility() -> str:
    robot = tc.Robot.paper()
    P = common.workspace_targets(500, 0)
    r = P.norm(dim=1) / robot.length
    rows = [
        "| n | converged | feasible | max section bend, median / p90 / p99 (rad) | by distance 0.3–0.5 / 0.5–0.7 / "
        "0.7–0.85 / 0.85–0.95 L |",
        "|---|---|---|---|---|",
    ]
    for n in (20, 40):
        sol = tc.solve(robot, P, n_elements=n)
        al = geo.airbag_lengths(robot, sol)
        ok = sol.converged
        bend = al.bending[..., :2].norm(dim=-1).amax(1)
        qs = torch.quantile(bend[ok], torch.tensor([0.5, 0.9, 0.99], dtype=bend.dtype)).tolist()
        by = []
        for lo, hi in ((0.3, 0.5), (0.5, 0.7), (0.7, 0.85), (0.85, 0.95)):
            s = (r >= lo) & (r < hi) & ok
            by.append(f"{100 * al.feasible[s].double().mean():.1f} %")
        rows.append(
            f"| {n} | {int(ok.sum())}/{len(ok)} | {100 * al.feasible[ok].double().mean():.1f} % | "
            + " / ".join(f"{v:.2f}" for v in qs)
            + " | "
            + " / ".join(by)
            + " |"
        )
    return "\n".join(rows)


def model_errors() -> str:
    paper = tc.Robot.paper()
    T = common.workspace_targets(8, 1, rmin=0.5, rmax=0.9)
    rows = [
        "| EI (N·mm²) | mode | e_m n = 10 | e_m n = 20 | e_m n = 40 | lengths feasible (n = 20) | "
        "forward converged n = 10 / 20 / 40 |",
        "|---|---|---|---|---|---|---|",
    ]
    for EI in (None, 1e4, 1e5, 1e6):
        robot = paper if EI is None else dataclasses.replace(paper, bending_stiffness=EI, torsional_stiffness=0.8 * EI)
        for mode in ("geometric", "gravity_compensated"):
            cells, conv, feas = [], [], ""
            for n in (10, 20, 40):
                me = geo.model_error(robot, T, mode=mode, n_elements=n)
                e = me.error[torch.isfinite(me.error)]
                cells.append("n/a" if e.numel() == 0 else f"{float(e.median()):.1f} / {float(e.max()):.1f}")
                if e.numel() < len(me.error):
                    cells[-1] += f" ({len(me.error) - e.numel()} not run)"
                conv.append(str(int(me.forward.converged.sum())))
                if n == 20:
                    feas = f"{int(me.lengths.feasible.sum())}/{len(T)}"
            rows.append(f"| {robot.EI:.3g} | {mode} | " + " | ".join(cells) + f" | {feas} | {' / '.join(conv)} |")
    return "\n".join(rows) + "\n\ne_m: median / max over the 8 targets, mm (finite values only)."


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--write", action="store_true", help="write the 'actuation' section of RESULTS.md")
    args = p.parse_args()
    text = (
        f"Machine: {common.machine()}; {common.today()}.\n\n"
        f"Airbag lengths of solved configurations (paper robot, default AirbagGeometry):\n\n{feasibility()}\n\n"
        f"Model error e_m (target → solve → lengths → equilibrium under gravity, no tip force):\n\n{model_errors()}\n"
    )
    print(text)
    if args.write:
        common.write_section("actuation", text)


if __name__ == "__main__":
    main()
