"""The pinned answers: a few rows of every solve path whose answers datasets and users depend on.

``python tests/pin_answers.py --write`` solves them and rewrites ``tests/data/pinned_answers.json``
with ``torchcont.__version__``; ``tests/test_pinned_answers.py`` solves them again and compares. A
change that moves them must bump the version (docs/data.md, "bumps the version"), then re-pin.

Each case stores its inputs (targets or loads, mm and N) and what a dataset row stores: status,
node positions (mm), tip force (N) and, with obstacles, the non-zero contact forces (N) per node.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

import torch

import torchcont as tc
from torchcont.actuation import rest_curvature
from torchcont.calibration.result import stand_in
from torchcont.data import ObstacleConfig
from torchcont.data.generate import identity
from torchcont.data.obstacles import chunk_problems, to_cylinders
from torchcont.data.sampling import SamplingConfig

PINS = Path(__file__).parent / "data" / "pinned_answers.json"
WRITE = "python tests/pin_answers.py --write"
DIGITS = 10  # significant digits stored: 1e-7 mm at 1 m, 1e-8 N at 50 N, far below the tolerances
N = 20
PAPER = tc.Robot.paper()
E31 = tc.Cylinder.preset("paper-e3.1")
# benchmarks/solve_throughput.py OBSTACLE_SETS (and train/scenes/three_cylinders.json, a scene network's scene)
THREE = [E31, tc.Cylinder.preset("paper-e3.2"), tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0)]
F64 = dict(dtype=torch.float64)


def _t(rows) -> torch.Tensor:
    return torch.tensor(rows, **F64)


def _workspace(B: int, seed: int, rmin: float = 0.3, rmax: float = 0.95) -> torch.Tensor:
    """(B, 3) targets below the base, distances U(rmin, rmax)·L (benchmarks/common.py workspace_targets), mm."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(B, 3, generator=g, **F64)
    d = d / d.norm(dim=1, keepdim=True)
    d[:, 2] = -d[:, 2].abs()
    return d * (rmin + (rmax - rmin) * torch.rand(B, 1, generator=g, **F64)) * PAPER.length


# awkward free targets: near full reach, behind the base (above its tangent plane), near the axis, beyond reach
AWKWARD = _t([[0.0, 0.0, -995.0], [700.0, 0.0, -700.0], [300.0, 100.0, 150.0], [0.0, 200.0, 400.0],
              [0.5, 0.3, -600.0], [0.0, 0.0, -300.0], [1000.0, 300.0, -200.0]])  # fmt: skip


def _outside(P: torch.Tensor, cylinders) -> torch.Tensor:
    from torchcont.model.obstacles import Cylinders, signed_distance

    phi, _ = signed_distance(Cylinders.from_obstacles(cylinders, batch=len(P)), P[:, None, :])
    return P[(phi > PAPER.radius).flatten(1).all(1)]


def _sampled() -> tuple[torch.Tensor, tc.Cylinders]:
    """Targets and per-sample finite cylinders of chunk 0 of an obstacle dataset (ObstacleConfig defaults)."""
    ident = identity(PAPER, 12, N, 7, 12, SamplingConfig(), tc.LMConfig(), ObstacleConfig())
    P, obs, _ = chunk_problems(PAPER, ident, 0)
    return P, to_cylinders(obs)


def _airbag_rest() -> torch.Tensor:
    """(4, 20, 3) rest curvature of four airbag-length sets of the stand-in robot, 1/mm."""
    g = torch.Generator().manual_seed(3)
    lengths = 67.5 + 6.0 * (2 * torch.rand(4, 10, 3, generator=g, **F64) - 1)
    return rest_curvature(stand_in()[0], lengths, N)


def cases() -> dict[str, Callable[[], tuple[dict, tc.Solution]]]:
    """name → a function returning (its inputs as lists, its Solution)."""
    airbag = stand_in()[0]
    # rows of larger pools: two free targets that STALL, and obstacle targets that take the fallbacks
    # (the stability re-solve and its polish, the contact ray continuation; pool row 240 of the three
    # cylinders ends at MAX_ITERATIONS)
    free = torch.cat((_workspace(12, 1), AWKWARD, _workspace(300, 11, 0.05, 1.0)[[131, 168]]))
    pool = _outside(_workspace(300, 2), [E31])
    e31 = torch.cat((pool[:12], pool[[126, 135]]))
    pool = _outside(_workspace(300, 3), THREE)
    three = torch.cat((pool[:12], pool[[56, 84, 151, 194, 240]]))
    forces = _t([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, -0.03, 0.01], [0.05, 0.05, 0.0], [0.0, 0.0, 0.04]])
    push = _t([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [-0.03, 0.0, 0.0]])  # the E3.1 cylinder touched by each
    rest = _airbag_rest()

    def inv(robot, P, obstacles=(), init=None):
        return lambda: ({"targets": P.tolist()}, tc.solve(robot, P, N, obstacles=obstacles, init=init))

    def fwd(robot, F=None, rest=None, obstacles=(), init=None):
        def run():
            sol = tc.equilibrium(robot, tip_force=F, rest_curvature=rest, n_elements=N, obstacles=obstacles, init=init)
            inputs = {} if F is None else {"tip_force": F.tolist()}
            if rest is not None:
                inputs["rest_curvature_sum"] = rest.sum(dim=(1, 2)).tolist()
            return inputs, sol

        return run

    def sampled():
        P, cyl = _sampled()
        return {"targets": P.tolist(), "radius": cyl.radius.tolist()}, tc.solve(PAPER, P, N, obstacles=cyl)

    return {
        "solve/free": inv(PAPER, free),
        "solve/airbag robot": inv(airbag, _workspace(6, 4)),
        "solve/e3.1": inv(PAPER, e31, [E31]),
        "solve/three cylinders": inv(PAPER, three, THREE),
        "solve/sampled cylinders": sampled,
        "equilibrium/free": fwd(PAPER, forces),
        "equilibrium/e3.1": fwd(PAPER, push, obstacles=[E31]),
        "equilibrium/airbag": fwd(airbag, rest=rest),
        "learned/free": inv(PAPER, free[:12], init="learned"),
        "learned/e3.1": inv(PAPER, e31, [E31], init="learned"),
        "learned/three cylinders": inv(PAPER, three, THREE, init="learned"),
        "learned/airbag forward": fwd(airbag, rest=rest, init="learned"),
    }


def record(inputs: dict, sol: tc.Solution) -> dict:
    """The stored answer of one case: inputs, then per row status, positions, tip force, contact forces."""
    contact = [
        [[j, *f] for j, f in enumerate(row.tolist()) if any(f)]  # the nodes that carry contact force
        for row in sol.contact_forces.detach().cpu().double()
    ]
    return {
        "inputs": inputs,
        "status": [tc.Status(int(s)).name for s in sol.status],
        "positions": sol.positions.detach().cpu().double().tolist(),
        "tip_force": sol.tip_force.detach().cpu().double().tolist(),
        "contact_forces": contact,
    }


def compute(names=None) -> dict[str, dict]:
    return {name: record(*fn()) for name, fn in cases().items() if names is None or name in names}


def _dense(contact: list, n1: int) -> torch.Tensor:
    out = torch.zeros(len(contact), n1, 3, **F64)
    for i, row in enumerate(contact):
        for j, *f in row:
            out[i, int(j)] = torch.tensor(f, **F64)
    return out


def _worst(a, b) -> tuple[float, int]:
    """Largest distance between rows of a and b (…, 3): (value, row)."""
    d = (torch.as_tensor(a, **F64) - torch.as_tensor(b, **F64)).norm(dim=-1)
    d = d.flatten(1).amax(1) if d.dim() > 1 else d
    return float(d.max()), int(d.argmax())


def differences(pinned: dict, current: dict, mm: float, newton: float) -> list[str]:
    """What moved from ``pinned`` to ``current`` (both :func:`compute`'s form), one phrase per case:
    a status change, or positions farther than ``mm`` (mm), tip or contact forces than ``newton`` (N)."""
    out = []
    for name in sorted(set(pinned) | set(current)):
        if name not in pinned or name not in current:
            out.append(f"{name}: {'new case' if name in current else 'case gone'}")
            continue
        a, b = pinned[name], current[name]
        if len(a["status"]) != len(b["status"]):
            out.append(f"{name}: {len(a['status'])} rows pinned, {len(b['status'])} now")
            continue
        moved = [f"input {k} moved" for k, v in a["inputs"].items() if _far(v, b["inputs"].get(k, []))]
        moved += [f"row {i} {s} → {t}" for i, (s, t) in enumerate(zip(a["status"], b["status"], strict=True)) if s != t]
        n1 = len(a["positions"][0])
        for what, x, y, tol, unit in (
            ("positions", a["positions"], b["positions"], mm, "mm"),
            ("tip force", a["tip_force"], b["tip_force"], newton, "N"),
            ("contact forces", _dense(a["contact_forces"], n1), _dense(b["contact_forces"], n1), newton, "N"),
        ):
            d, row = _worst(x, y)
            if not d <= tol:  # NaN moves too
                moved.append(f"{what} by {d:.3g} {unit} (row {row})")
        if moved:
            out.append(f"{name}: " + ", ".join(moved))
    return out


def _far(x, y) -> bool:
    a, b = torch.tensor(x, **F64), torch.tensor(y, **F64)
    return a.shape != b.shape or not torch.allclose(a, b, rtol=1e-9, atol=1e-12)  # the pins hold DIGITS digits


def load(path: Path = PINS) -> dict:
    return json.loads(path.read_text())


def _round(x, digits: int):
    """``x`` with every float to ``digits`` significant digits (the pins' resolution)."""
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    if isinstance(x, list):
        return [_round(v, digits) for v in x]
    if isinstance(x, dict):
        return {k: _round(v, digits) for k, v in x.items()}
    return x


def write(path: Path = PINS) -> None:
    torch.set_num_threads(1)
    body = {"torchcont_version": tc.__version__, "rewrite": WRITE, "cases": _round(compute(), DIGITS)}
    text = json.dumps(body, indent=1, ensure_ascii=False)
    # one line per innermost list (a node, a force, a target): diffs show which row and node moved
    text = re.sub(r"\[\s*([^\[\]{}]*?)\s*\]", lambda m: "[" + re.sub(r",\s+", ", ", m.group(1)) + "]", text)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help=f"rewrite {PINS.name} with this torchcont's answers")
    args = p.parse_args(argv)
    if not args.write:
        p.print_usage(sys.stderr)
        return 2
    write()
    print(f"wrote {PINS} for torchcont {tc.__version__}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
