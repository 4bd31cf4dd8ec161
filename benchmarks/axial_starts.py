"""Converged share of the default start near the base axis, at |P| → L and behind the base (issue #23).

Grid: polar angles from the base tangent × distances up to full reach, in one vertical plane, for the
paper robot, a weightless robot, the AirbagReach stand-in, a stiff weightless robot and two stiffer
robots with the paper's weight, n = 20, ``init="auto"`` (and the paper robot from ``init="straight"``).
In front of the base tangent plane (α ≤ π/2) a target counts as reachable when it lies within the
chord of the circular arc of length L tangent to the base in its direction (d ≤ sin α/α); behind it
(α > π/2, above the base of the hanging robot) up to 0.9 L (nearer full reach the rod has to turn
back within an element or two). ``formulation="paper"`` (Eq. 33 as least squares) leaves a residual and
is never CONVERGED: its rows count the tips within 1 mm of the target instead, from ``init="straight"``
(the same starts) and from the straight rod. Prints one line per robot and writes its section of
benchmarks/RESULTS.md; run it before and after a change.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont.calibration.result import stand_in  # noqa: E402
from torchcont.model import initial  # noqa: E402

# rad from the base tangent (−z); beyond π/2 behind the base tangent plane, π straight above the base
ANGLES = (0.0, 1e-6, 1e-3, 1e-2, 0.1, 0.2, 0.3, 0.6, 1.0, 1.5)
ANGLES += (1.6, 2.0, 2.5, 3.0, math.pi - 0.1, math.pi - 1e-3, math.pi)
BEHIND_REACH = 0.9  # of L: the farthest target behind the tangent plane that counts
DISTANCES = (0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999, 1 - 1e-4, 1 - 1e-6, 1 - 1e-8, 1.0)  # of L


def grid(length: float) -> torch.Tensor:
    """(len(ANGLES)·len(DISTANCES), 3) targets below the base, mm."""
    a = torch.tensor(ANGLES, dtype=torch.float64)[:, None]
    d = torch.tensor(DISTANCES, dtype=torch.float64)[None] * length
    return torch.stack((d * torch.sin(a), torch.zeros_like(d * a), -d * torch.cos(a)), -1).reshape(-1, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cases = {
        "paper": (tc.Robot.paper(), "auto"),
        "paper, init=straight": (tc.Robot.paper(), "straight"),
        "weightless": (tc.Robot(weight_per_length=0.0), "auto"),
        "stiff weightless (E = 6,200 MPa)": (
            tc.Robot(young_modulus=6200.0, shear_modulus=2400.0, weight_per_length=0.0),
            "auto",
        ),
        "stand-in": (stand_in()[0], "auto"),
        "E = 620 MPa (w·L³/EI = 3,364)": (tc.Robot(young_modulus=620.0, shear_modulus=240.0), "auto"),
        "E = 6,200 MPa (w·L³/EI = 336)": (tc.Robot(young_modulus=6200.0, shear_modulus=2400.0), "auto"),
    }
    a = torch.tensor(ANGLES, dtype=torch.float64)[:, None]
    d = torch.tensor(DISTANCES, dtype=torch.float64)[None]
    # reachable: within the chord of the circular arc tangent to the base through that direction
    chord = torch.where(a > 0, torch.sin(a) / a.clamp_min(1e-300), torch.ones_like(a))
    reach = d <= torch.where(a > math.pi / 2, torch.full_like(a, BEHIND_REACH), chord) + 1e-15
    rows = {
        "on the axis": a <= 1e-6,
        "0 < angle < 0.3 rad": (a > 1e-6) & (a < 0.3),
        "in front": a <= math.pi / 2,
        "behind the tangent plane": a > math.pi / 2,
        "all": a >= 0,
    }
    table = ["| robot, start | " + " | ".join(rows) + " |", "|---" * (len(rows) + 1) + "|"]
    paper = tc.Robot.paper()
    straight = initial.straight(paper, len(grid(paper.length)), args.n, torch.float64, torch.device("cpu"))
    runs = [(name, robot, init, "kkt") for name, (robot, init) in cases.items()]
    runs += [("paper, formulation=paper, init=straight (tip within 1 mm)", paper, "straight", "paper"),
             ("paper, formulation=paper, the straight rod (tip within 1 mm)", paper, straight, "paper")]  # fmt: skip
    for name, robot, init, formulation in runs:
        P = grid(robot.length)
        sol = tc.solve(robot, P, n_elements=args.n, init=init, formulation=formulation)
        if formulation == "paper":  # its residual does not vanish: the tip error counts
            ok = (sol.tip - P).norm(dim=-1) < 1.0
        else:
            ok = sol.status == int(tc.Status.CONVERGED)
        ok = ok.reshape(len(ANGLES), len(DISTANCES))
        parts = []
        for sel in rows.values():
            m = (sel & reach).expand_as(ok)
            parts.append(f"{int(ok[m].sum())}/{int(m.sum())}")
        print(
            f"{name}: converged of the reachable targets: "
            + "; ".join(f"{k} {v}" for k, v in zip(rows, parts, strict=True))
        )
        table.append(f"| {name} | " + " | ".join(parts) + " |")
    text = "\n".join([
        "## Starts near the base axis and behind the base (`benchmarks/axial_starts.py`)",
        "",
        f"Machine: {common.machine()}. Date: {common.today()}.",
        "",
        f"Converged of the reachable targets of a grid of {len(ANGLES)} angles from the base tangent × "
        f"{len(DISTANCES)} distances up to full reach (behind the base tangent plane up to {BEHIND_REACH} L), "
        f"n = {args.n}, float64.",
        "",
        *table,
    ])  # fmt: skip
    common.write_section("axial_starts", text)
    print(f"wrote {common.RESULTS}")


if __name__ == "__main__":
    main()
