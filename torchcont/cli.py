"""Command line: ``torchcont solve --target X Y Z [--elements N] [--json] [--plot out.png]``."""

from __future__ import annotations

import argparse
import json
import sys

import torch

from . import __version__
from .lm import LMConfig, Status
from .robot import Robot
from .solve import solve

DEFAULT_TARGET = (300.0, 0.0, -800.0)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one clear line and exit code 2
        self.exit(2, f"torchcont: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="torchcont", description="Quasi-static models of soft continuum robots.")
    p.add_argument("--version", action="version", version=f"torchcont {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser(
        "solve",
        help="inverse model: the shape of the paper's robot with its tip at a target",
        description="Solve the inverse model (Eqs. 31-33, kkt formulation) for the robot of Table 3.",
    )
    s.add_argument(
        "--target",
        nargs=3,
        type=float,
        metavar=("X", "Y", "Z"),
        default=DEFAULT_TARGET,
        help="tip target in mm, world frame (base at the origin, hanging along -z); default %(default)s",
    )
    s.add_argument("--elements", type=int, default=20, help="number of elements n (default 20)")
    s.add_argument("--formulation", choices=("kkt", "paper"), default="kkt", help="default kkt")
    s.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    s.add_argument("--plot", metavar="PNG", help="draw the configuration to this file")
    return p


def _solve(args) -> int:
    if args.elements < 1:
        print(f"torchcont: error: --elements must be ≥ 1, got {args.elements}", file=sys.stderr)
        return 2
    robot = Robot.paper()
    target = torch.tensor([args.target], dtype=torch.float64)
    if not torch.isfinite(target).all():
        print("torchcont: error: --target must be finite numbers", file=sys.stderr)
        return 2
    solve(robot, target, n_elements=2, config=LMConfig(max_iterations=1))  # warm up torch's kernels
    sol = solve(robot, target, n_elements=args.elements, formulation=args.formulation)
    status = Status(int(sol.status[0]))
    out = {
        "status": status.name.lower(),
        "target_mm": list(args.target),
        "tip_mm": sol.tip[0].tolist(),
        "tip_error_mm": float(sol.tip_error[0]),
        "tip_force_N": sol.tip_force[0].tolist(),
        "iterations": int(sol.iterations[0]),
        "residual": float(sol.residual[0]),
        "time_ms": 1e3 * sol.seconds,
        "n_elements": args.elements,
        "formulation": args.formulation,
    }
    if args.plot:
        try:
            from .plotting import plot_configuration

            title = f"n = {args.elements}, {status.name.lower()}, tip error {out['tip_error_mm']:.2e} mm"
            plot_configuration(sol, robot, targets=target, path=args.plot, title=title)
        except (ImportError, OSError) as exc:
            print(f"torchcont: error: cannot write the plot: {exc}", file=sys.stderr)
            return 1
        out["plot"] = args.plot
    if args.json:
        print(json.dumps(out))
    else:
        f = out["tip_force_N"]
        print(f"status      {out['status']}")
        print(f"target      ({args.target[0]:.1f}, {args.target[1]:.1f}, {args.target[2]:.1f}) mm")
        print(f"tip error   {out['tip_error_mm']:.3e} mm")
        print(f"tip force   ({f[0]:.4f}, {f[1]:.4f}, {f[2]:.4f}) N")
        print(f"iterations  {out['iterations']}")
        print(f"time        {out['time_ms']:.1f} ms")
        if args.plot:
            print(f"plot        {args.plot}")
    return 0 if status == Status.CONVERGED else 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "solve":
        return _solve(args)
    return 2  # pragma: no cover - argparse requires a command


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
