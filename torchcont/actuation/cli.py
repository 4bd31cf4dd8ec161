"""``torchcont airbags …``: airbag lengths, valve schedules and timing calibration from the shell.

Subcommands::

    torchcont airbags lengths --target X Y Z [--mode geometric|gravity_compensated] [--clip] [--json]
    torchcont airbags schedule (--targets FILE.csv | --preset NAME) --out schedule.json [--timing T.json]
    torchcont airbags calibrate data.csv --out timing.json

Exit status: 0 ok, 1 the request could not be met (infeasible lengths, a solve that did not
converge), 2 bad input. Errors are one line on stderr, ``torchcont: error: …``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys

import numpy as np

# Small demonstration paths (mm, world frame: base at the origin, robot hanging along −z). The
# paper's Experiment 1 targets and "SIA" letters have no published coordinates (seed note 8).
PRESETS = {
    "circle": [
        (250.0 * math.cos(2 * math.pi * k / 8), 250.0 * math.sin(2 * math.pi * k / 8), -800.0) for k in range(8)
    ],
    "line": [(300.0, float(y), -800.0) for y in range(-300, 301, 100)],
}


def _err(msg: str) -> None:
    print(f"torchcont: error: {msg}", file=sys.stderr)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``airbags`` with its subcommands to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "airbags",
        help="airbag lengths, valve schedules and timing calibration",
        description="From solved configurations to airbag lengths and valve schedules (docs/actuation.md).",
    )
    sub = p.add_subparsers(dest="airbags_command", required=True)

    def common(q):
        q.add_argument("--elements", type=int, default=20, help="elements n, a multiple of 10 (default 20)")
        q.add_argument(
            "--mode",
            choices=("geometric", "gravity_compensated"),
            default="geometric",
            help="lengths of the solved shape (default) or of its gravity-compensated rest shape",
        )
        q.add_argument("--clip", action="store_true", help="clip lengths outside 35-100 mm (and say so)")
        q.add_argument(
            "--robot",
            metavar="JSON",
            help="Robot fields or a calibration.json (its airbag layout and timing model too; default: the "
            "paper's robot, Table 3)",
        )

    q = sub.add_parser("lengths", help="the 30 airbag lengths for one tip target")
    q.add_argument("--target", nargs=3, type=float, metavar=("X", "Y", "Z"), required=True, help="tip target, mm")
    q.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    common(q)

    q = sub.add_parser("schedule", help="a valve schedule along a path of tip targets")
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--targets", metavar="CSV", help="targets file: one 'x,y,z' row per target, mm (header optional)")
    src.add_argument("--preset", choices=sorted(PRESETS), help="a demonstration path")
    q.add_argument("--out", required=True, metavar="JSON", help="where to write the schedule")
    q.add_argument(
        "--timing",
        metavar="JSON",
        help="timing parameters from 'airbags calibrate' or a calibration.json (default: the --robot "
        "calibration's, else the placeholders)",
    )
    q.add_argument("--max-open-valves", type=int, default=6, help="valves open at once (default 6)")
    q.add_argument("--min-pulse-ms", type=int, default=20, help="shortest valve pulse, ms (default 20)")
    q.add_argument("--settle-ms", type=int, default=200, help="wait after each path step, ms (default 200)")
    common(q)

    q = sub.add_parser("calibrate", help="fit the timing model to measured (time, length) pairs")
    q.add_argument("data", help="CSV with columns direction,time_ms,length_mm (direction: inflate|deflate)")
    q.add_argument("--out", required=True, metavar="JSON", help="where to write the timing parameters")
    return p


def run(args: argparse.Namespace) -> int:
    """Run an ``airbags`` subcommand; returns the exit status."""
    try:
        if args.airbags_command == "lengths":
            return _lengths(args)
        if args.airbags_command == "schedule":
            return _schedule(args)
        if args.airbags_command == "calibrate":
            return _calibrate(args)
    except ValueError as exc:
        _err(str(exc))
        return 2
    _err(f"unknown airbags command {args.airbags_command!r}")
    return 2


def _robot(args):
    """(robot, airbag geometry, timing model or None) of ``--robot``: the paper's robot by default."""
    from ..calibration import result
    from ..model.robot import Robot
    from .geometry import AirbagGeometry

    path = getattr(args, "robot", None)
    if path is None:
        return Robot.paper(), AirbagGeometry(), None
    if result.is_calibration(path):
        return result.load(path)
    return result.load_robot(path), AirbagGeometry(), None


def _lengths(args) -> int:
    import torch

    from ..solver.api import solve
    from ..solver.status import Status
    from .geometry import airbag_lengths

    robot, geometry, _ = _robot(args)
    target = torch.tensor([args.target], dtype=torch.float64)
    if not torch.isfinite(target).all():
        raise ValueError("--target must be finite numbers")
    _check_elements(args.elements, robot.n_sections)
    sol = solve(robot, target, n_elements=args.elements)
    status = Status(int(sol.status[0]))
    if status != Status.CONVERGED:
        _err(f"the solver ended {status.name} for target {tuple(args.target)}")
        return 1
    al = airbag_lengths(robot, sol, geometry, mode=args.mode, clip=args.clip)
    if args.json:
        out = {
            "target_mm": list(args.target),
            "mode": al.mode.value,
            "lengths_mm": al.lengths[0].tolist(),
            "feasible_mask": al.feasible_mask[0].tolist(),
            "feasible": bool(al.feasible[0]),
            "clipped": bool(al.clipped[0]),
        }
        print(json.dumps(out))
    else:
        print(f"target ({args.target[0]:.1f}, {args.target[1]:.1f}, {args.target[2]:.1f}) mm, mode {al.mode.value}")
        print(al.table())
    return 0 if bool(al.feasible[0]) or args.clip else 1


def _check_elements(elements: int, n_sections: int) -> None:
    if elements < 1 or elements % n_sections:
        raise ValueError(f"--elements must be a positive multiple of {n_sections}, got {elements}")


def _check_schedule_args(args, n_sections: int) -> None:
    """Bad ``airbags schedule`` arguments are bad input (exit 2), found before any planning."""
    from ..hardware.protocol import U16_MAX
    from .schedule import ScheduleLimits

    max_pulse_ms = ScheduleLimits().max_pulse_ms
    _check_elements(args.elements, n_sections)
    if args.max_open_valves < 1:
        raise ValueError(f"--max-open-valves must be ≥ 1, got {args.max_open_valves}")
    if not 1 <= args.min_pulse_ms <= max_pulse_ms:
        raise ValueError(f"--min-pulse-ms must be in [1, {max_pulse_ms}] ms (the pulse limit), got {args.min_pulse_ms}")
    if not 0 <= args.settle_ms <= U16_MAX:
        raise ValueError(f"--settle-ms must be in [0, {U16_MAX}] ms (a u16 on the wire), got {args.settle_ms}")


def _read_targets(path: str) -> np.ndarray:
    rows = []
    try:
        f = open(path, newline="")
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    with f:
        for line, row in enumerate(csv.reader(f), start=1):
            cells = [c.strip() for c in row if c.strip()]
            if not cells or cells[0].startswith("#"):
                continue
            try:
                vals = [float(c) for c in cells]
            except ValueError:
                if line == 1 and not rows:
                    continue  # header
                raise ValueError(f"{path}:{line}: expected three numbers x,y,z, got {row}") from None
            if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{path}:{line}: expected three finite numbers x,y,z, got {row}")
            rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no targets")
    return np.asarray(rows)


def _schedule(args) -> int:
    from .planning import schedule_for_targets
    from .schedule import ScheduleLimits
    from .timing import TimingModel

    robot, geometry, calibrated_timing = _robot(args)
    _check_schedule_args(args, robot.n_sections)
    targets = np.asarray(PRESETS[args.preset]) if args.preset else _read_targets(args.targets)
    timing = TimingModel.load(args.timing) if args.timing else calibrated_timing or TimingModel()
    try:
        limits = ScheduleLimits(
            max_open_valves=args.max_open_valves,
            min_pulse_ms=args.min_pulse_ms,
            min_length_mm=timing.min_length,
            max_length_mm=timing.max_length,
        )
        sched = schedule_for_targets(
            robot,
            targets,
            geometry,
            timing=timing,
            limits=limits,
            mode=args.mode,
            n_elements=args.elements,
            clip=args.clip,
            settle_ms=args.settle_ms,
        )
    except ValueError as exc:  # the arguments are checked above: the request cannot be met (infeasible lengths)
        _err(str(exc))
        return 1
    try:
        sched.save(args.out)
    except OSError as exc:
        _err(f"cannot write {args.out}: {exc.strerror}")
        return 1
    print(sched.table())
    if not timing.measured:
        print("note: timing parameters are placeholders (no measured Fig. 5 data); run 'torchcont airbags calibrate'")
    print(f"schedule written to {args.out}")
    return 0


def _calibrate(args) -> int:
    from .timing import calibrate

    model = calibrate(args.data)
    try:
        model.save(args.out)
    except OSError as exc:
        _err(f"cannot write {args.out}: {exc.strerror}")
        return 1
    inf_ms, def_ms = model.full_stroke_ms
    print(
        f"inflate: asymptote {model.inflate_asymptote:.2f} mm, tau {model.inflate_tau_ms:.1f} ms, "
        f"delay {model.inflate_delay_ms:.1f} ms, rms {model.inflate_rms_mm:.3f} mm; full stroke {inf_ms:.0f} ms"
    )
    print(
        f"deflate: asymptote {model.deflate_asymptote:.2f} mm, tau {model.deflate_tau_ms:.1f} ms, "
        f"delay {model.deflate_delay_ms:.1f} ms, rms {model.deflate_rms_mm:.3f} mm; full stroke {def_ms:.0f} ms"
    )
    print(f"timing parameters written to {args.out}")
    return 0
