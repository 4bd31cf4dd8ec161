"""Command line: ``torchcont reproduce [--out DIR] [--quick]`` (see :mod:`torchcont.reproduce`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..calibration import result
from . import runner
from .experiments import COMPILE_TIME, RUN_TIME

DEFAULT_OUT = "reproduce_out"


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``reproduce`` subcommand to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiments with the three models and write a report with figures",
        description=(
            "Reproduce Fig. 6 (e_m and time vs n), Experiment 1 (Fig. 7), Experiment 2 (SIA, Fig. 9) and "
            "Experiment 3 (cylinders, Fig. 11) with the VC, PCC and Cosserat models; writes report.md, "
            f"summary.json and PNG figures. A first run compiles the solver kernels once ({COMPILE_TIME} on 2 "
            "cores) before the timed solves; no published time includes it."
        ),
    )
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help="output folder (default %(default)s)")
    p.add_argument(
        "--quick", action="store_true", help=f"a small run for CI ({RUN_TIME['quick']} once the kernels are compiled)"
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help=f"nothing on stderr: no progress bars and no status lines (a first run then compiles for {COMPILE_TIME} "
        "in silence)",
    )
    p.add_argument(
        "--robot",
        metavar="JSON",
        help="a calibration.json (torchcont calibrate) for Experiment 1's airbag round trip, beside the paper's "
        "robot (default: the stand-in robot file, not fitted)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        metavar="N",
        help="torch threads for the run (default 1: robust on shared cores; 0: torch's default)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``torchcont reproduce``; 0 ok, 1 failure, 2 bad input (one line on stderr)."""
    out = Path(args.out)
    threads = getattr(args, "threads", 1)
    if threads < 0:
        print(f"torchcont: error: --threads must be ≥ 0, got {threads}", file=sys.stderr)
        return 2
    if out.exists() and not out.is_dir():
        print(f"torchcont: error: --out must be a folder, got the file {out}", file=sys.stderr)
        return 2
    calibration = getattr(args, "robot", None)
    if calibration is not None:
        try:
            result.load(calibration)
        except (ValueError, OSError) as exc:
            print(f"torchcont: error: --robot: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 2
    try:
        rep = runner.run(
            out,
            quick=bool(args.quick),
            progress=not getattr(args, "no_progress", False),
            threads=threads or None,
            calibration=calibration,
        )
    except ImportError as exc:
        print(f"torchcont: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"torchcont: error: cannot write to {out}: {exc}", file=sys.stderr)
        return 1
    print(f"report: {rep.report}  ({len(rep.figures)} figures, summary {rep.summary_path.name}, {rep.seconds:.0f} s)")
    return 0
