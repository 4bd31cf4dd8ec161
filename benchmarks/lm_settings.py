"""LM settings compared: torchcont's defaults against Table 1 as printed.

    python benchmarks/lm_settings.py          # writes the "lm_settings" section of RESULTS.md

Two robots, cold start, n = 20, float64: the paper robot (heavy, w·L³/EI ≈ 3.4e5) on 1024 workspace
targets, and a stiff weightless cantilever (EI = 1e4 N·mm², horizontal base) on the tips of 256
random forward equilibria (so every target is reachable by construction).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import torchcont as tc  # noqa: E402

# (settings, init): every setting from the straight shape (where they differ most), and the
# default start once for comparison.
CONFIGS = {
    "default": (tc.LMConfig(), "straight"),
    "default, no fallback": (tc.LMConfig(continuation=0), "straight"),
    "default with Table 1's α = 0.4": (tc.LMConfig(alpha=0.4), "straight"),
    "Table 1 exactly (`LMConfig.table1()`)": (tc.LMConfig.table1(), "straight"),
    "Table 1 + λ = μ‖f‖": (tc.LMConfig.table1(damping_power=1.0), "straight"),
    "default with Marquardt scaling": (tc.LMConfig(marquardt=True), "straight"),
    "default, default start (`init='auto'`)": (tc.LMConfig(), "auto"),
}


def cases():
    paper = tc.Robot.paper()
    stiff = tc.Robot(weight_per_length=0.0, base_quaternion=(math.cos(math.pi / 4), 0, math.sin(math.pi / 4), 0))
    stiff = dataclasses.replace(stiff, bending_stiffness=1e4, torsional_stiffness=8e3)
    g = torch.Generator().manual_seed(3)
    forces = 0.03 * torch.randn(256, 3, generator=g, dtype=torch.float64)
    fwd = tc.equilibrium(stiff, tip_force=forces)
    return {
        "paper robot, 1024 workspace targets": (paper, common.workspace_targets(1024, 0)),
        "stiff cantilever, 256 equilibrium tips": (stiff, fwd.tip[fwd.converged]),
    }


def main(quick: bool = False) -> str:
    lines = [
        "## LM settings (`benchmarks/lm_settings.py`)",
        "",
        f"Machine: {common.machine()}. Date: {common.today()}. n = 20, float64, one run each; start from the",
        "straight shape except the last row of each case (`auto`: the catenary for the heavy robot, straight",
        "for the stiff one).",
        "",
        "| case | settings | converged | iterations mean / median / max | solves/s |",
        "|---|---|---|---|---|",
    ]
    for cname, (robot, P) in cases().items():
        if quick:
            P = P[:8]
        for name, (cfg, init) in CONFIGS.items():
            t, s = common.median_time(
                lambda robot=robot, P=P, cfg=cfg, init=init: tc.solve(robot, P, config=cfg, init=init), 1
            )
            it = s.iterations.double()
            row = (
                f"| {cname} | {name} | {100 * s.converged.double().mean():.2f}% | "
                f"{it.mean():.1f} / {it.median():.0f} / {it.max():.0f} | {len(P) / t:.0f} |"
            )
            print(row, flush=True)
            lines.append(row)
    return "\n".join(lines)


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    text = main(quick)
    if not quick:
        common.write_section("lm_settings", text)
        print(f"wrote {common.RESULTS}")
