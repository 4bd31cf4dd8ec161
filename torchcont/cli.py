"""Command line: ``torchcont solve|reproduce|airbags|hw|control|dataset|rl|calibrate ...`` (``torchcont --help``)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
from pathlib import Path

import torch

from . import __version__, rl_cli
from .actuation import cli as airbags_cli
from .calibration import cli as calibrate_cli
from .calibration.result import load_robot
from .control import cli as control_cli
from .data import cli as dataset_cli
from .hardware import cli as hw_cli
from .model.obstacles import PRESETS, Cylinder
from .model.robot import Robot
from .reproduce import cli as reproduce_cli
from .solver.api import solve
from .solver.config import LMConfig
from .solver.status import Status

_SUBCOMMANDS = {
    "reproduce": reproduce_cli,
    "airbags": airbags_cli,
    "hw": hw_cli,
    "control": control_cli,
    "dataset": dataset_cli,
    "rl": rl_cli,
    "calibrate": calibrate_cli,
}

DEFAULT_TARGET = (300.0, 0.0, -800.0)
PLOT_NAME = "solve.png"  # the file `solve --plot DIR` writes inside DIR
EXIT_PIPE = 141  # 128 + SIGPIPE: the reader of stdout went away (`torchcont ... | head -1`)
EXIT_INTERRUPT = 130  # 128 + SIGINT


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
    s.add_argument(
        "--obstacle",
        nargs=7,
        type=float,
        action="append",
        default=[],
        metavar=("PX", "PY", "PZ", "DX", "DY", "DZ", "R"),
        help="an infinite cylinder: a point of its axis, its direction and radius (mm); repeatable",
    )
    s.add_argument(
        "--obstacle-preset",
        action="append",
        default=[],
        choices=sorted(PRESETS),
        metavar="NAME",
        help=f"a cylinder of the paper's Experiment 3 (Sect. 3.4): {', '.join(sorted(PRESETS))}; repeatable",
    )
    s.add_argument("--preset", action="append", default=[], help=argparse.SUPPRESS)  # renamed: a one-line hint
    s.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    s.add_argument(
        "--robot", metavar="JSON", help="Robot fields or a calibration.json (default: the paper's robot, Table 3)"
    )
    s.add_argument(
        "--plot", metavar="PATH", help=f"draw the configuration to this image file (a directory: {PLOT_NAME} in it)"
    )
    for module in _SUBCOMMANDS.values():
        module.add_parser(sub)
    return p


def _error(msg: str, code: int = 2) -> int:
    print(f"torchcont: error: {msg}", file=sys.stderr)
    return code


def plot_path(arg: str) -> Path:
    """Where ``--plot ARG`` writes: ARG itself, or ``ARG/solve.png`` for a directory.

    Raises:
        ValueError: the folder does not exist, or the suffix is not an image format matplotlib writes.
    """
    path = Path(arg)
    if path.is_dir() or arg.endswith(("/", os.sep)):
        if not path.is_dir():
            raise ValueError(f"--plot {arg}: no such directory")
        return path / PLOT_NAME
    if not path.parent.is_dir():
        raise ValueError(f"--plot {arg}: the directory {path.parent} does not exist")
    if path.suffix.lower() not in _PLOT_FORMATS:
        raise ValueError(f"--plot {arg}: the file name must end in one of {', '.join(_PLOT_FORMATS)}")
    return path


_PLOT_FORMATS = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def _solve(args) -> int:
    if args.preset:
        return _error("solve --preset is now --obstacle-preset (--preset names a target path in 'airbags schedule')")
    if args.elements < 1:
        return _error(f"--elements must be ≥ 1, got {args.elements}")
    if args.plot:
        try:
            args.plot = str(plot_path(args.plot))
        except ValueError as exc:
            return _error(str(exc))
    try:
        robot = load_robot(args.robot) if args.robot else Robot.paper()
    except ValueError as exc:
        return _error(str(exc))
    target = torch.tensor([args.target], dtype=torch.float64)
    if not torch.isfinite(target).all():
        print("torchcont: error: --target must be finite numbers", file=sys.stderr)
        return 2
    try:
        obstacles = [Cylinder(tuple(o[:3]), tuple(o[3:6]), o[6]) for o in args.obstacle]
    except ValueError as exc:
        print(f"torchcont: error: --obstacle: {exc}", file=sys.stderr)
        return 2
    obstacles += [Cylinder.preset(name) for name in args.obstacle_preset]
    if obstacles and args.formulation != "kkt":
        print("torchcont: error: obstacles need --formulation kkt", file=sys.stderr)
        return 2
    solve(robot, target, n_elements=2, config=LMConfig(max_iterations=1))  # warm up torch's kernels
    sol = solve(robot, target, n_elements=args.elements, formulation=args.formulation, obstacles=obstacles)
    status = Status(int(sol.status[0]))
    out = {
        "status": status.name,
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
    if obstacles:
        touching = sol.contacts[0].any(-1).nonzero().squeeze(-1).tolist()
        out["obstacles"] = [dataclasses.asdict(o) for o in obstacles]
        out["contact_nodes"] = touching
        out["contact_forces_N"] = {str(j): sol.contact_forces[0, j].tolist() for j in touching}
        out["penetration_mm"] = float(sol.penetration[0])
        out["outer_iterations"] = int(sol.outer_iterations[0])
    if args.plot:
        try:
            from .plotting import plot_configuration

            title = f"n = {args.elements}, {status.name}, tip error {out['tip_error_mm']:.2e} mm"
            plot_configuration(sol, robot, targets=target, path=args.plot, title=title, obstacles=obstacles)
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
        if obstacles:
            total = sol.contact_forces[0].norm(dim=-1).sum()
            print(f"contact     nodes {out['contact_nodes']}, total {float(total):.4f} N, ", end="")
            print(f"penetration {out['penetration_mm']:.1e} mm, {out['outer_iterations']} outer iterations")
        print(f"time        {out['time_ms']:.1f} ms")
        if args.plot:
            print(f"plot        {args.plot}")
    return 0 if status == Status.CONVERGED else 1


def _run(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "solve":
        return _solve(args)
    if args.command in _SUBCOMMANDS:
        return _SUBCOMMANDS[args.command].run(args)
    return 2  # pragma: no cover - argparse requires a command


def main(argv: list[str] | None = None) -> int:
    """Run ``torchcont`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status (docs/cli.md):
    0 ok, 1 the run finished but the request was not met, 2 bad input, 130 interrupted, 141 the
    reader of the output went away."""
    try:
        try:
            code = _run(argv)
        finally:  # also after argparse's SystemExit (--help, --version): a closed pipe shows here, not at exit
            sys.stdout.flush()
        return code
    except BrokenPipeError:
        with contextlib.suppress(OSError):  # stop quietly, as cat does; nothing more can reach the reader
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_PIPE
    except KeyboardInterrupt:
        print("torchcont: interrupted", file=sys.stderr)
        return EXIT_INTERRUPT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
