"""``torchcont calibrate MEASUREMENTS --out calibration.json``: fit the model to measured poses.

Exit status: 0 fitted and written; 1 the fit did not converge (nothing written unless
--allow-unconverged); 2 bad input (a malformed file, too few poses, tips not in mm).
"""

from __future__ import annotations

import argparse
import json
import sys

from .fitting import DEFAULT_FIT, DEFAULT_TIMING_FIT, LOSSES, PARAMETERS


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit robot parameters to measured poses (airbag lengths, loads, tracked tip)",
        description=(
            "Fit stiffness, torsion, weight, airbag offset and base pose (and, when the poses were commanded "
            "by valve times, the timing model's asymptotes and rates) to measured poses by least squares over "
            "implicit gradients (docs/calibration.md). Writes calibration.json, which --robot (and --timing) accept."
        ),
    )
    p.add_argument("measurements", help="measurement file (.json or .csv, docs/calibration.md)")
    p.add_argument("--out", default="calibration.json", help="output file (default %(default)s)")
    p.add_argument(
        "--robot",
        metavar="JSON",
        help="nominal robot: Robot fields or a calibration.json (its airbag layout and timing model too; "
        "default: the stand-in, torchcont/calibration/robot_standin.json)",
    )
    p.add_argument(
        "--timing",
        metavar="JSON",
        help="nominal timing model for valve-time poses: 'airbags calibrate' output or a calibration.json "
        "(default: the robot file's, else the placeholders)",
    )
    p.add_argument(
        "--params",
        default=None,
        help=f"comma-separated parameters to fit, of {','.join(PARAMETERS)} (default: {','.join(DEFAULT_FIT)}, "
        f"and {','.join(DEFAULT_TIMING_FIT)} for valve-time poses)",
    )
    p.add_argument("--loss", choices=LOSSES, default="linear", help="least-squares loss (default linear)")
    p.add_argument("--sigma", type=float, default=1.0, help="tracker noise per axis, mm (default 1)")
    p.add_argument("--held-out", type=float, default=0.2, help="share kept out of the fit (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out split")
    p.add_argument("--elements", type=int, default=20, help="elements n, a multiple of n_sections (default 20)")
    p.add_argument("--max-evaluations", type=int, default=50, help="model evaluations at most (default 50)")
    p.add_argument("--plot", metavar="PNG", help="residual plots before/after to this file")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    p.add_argument(
        "--allow-unconverged",
        action="store_true",
        help="write --out even when the fit did not converge (marked in its provenance; exit 0)",
    )


def _fail(msg: str) -> int:
    print(f"torchcont: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from ..actuation.timing import TimingModel
    from . import result as result_io
    from .fitting import default_parameters
    from .format import load_measurements
    from .report import calibrate, summary

    names = None
    if args.params is not None:
        names = tuple(k.strip() for k in args.params.split(",") if k.strip())
        unknown = [k for k in names if k not in PARAMETERS]
        if unknown or not names:
            return _fail(f"--params must name some of {','.join(PARAMETERS)}, got {args.params!r}")
    if not args.sigma > 0:
        return _fail(f"--sigma must be > 0 mm, got {args.sigma}")
    if args.elements < 1 or args.max_evaluations < 1:
        return _fail("--elements and --max-evaluations must be ≥ 1")
    try:
        meas = load_measurements(args.measurements)
        geometry, timing = None, None
        if args.robot is None:
            robot, geometry, timing = result_io.stand_in()
        elif result_io.is_calibration(args.robot):
            robot, geometry, timing = result_io.load(args.robot)
        else:
            robot = result_io.load_robot(args.robot)
        if args.timing:
            timing = TimingModel.load(args.timing)
        if not meas.timed and args.timing is None and (args.robot is None or not result_io.has_timing(args.robot)):
            timing = None  # commanded lengths fit no timing; the placeholders are not copied into the result
        res, stats = calibrate(
            meas,
            robot,
            names or default_parameters(meas),
            geometry=geometry,
            timing=timing,
            held_out=args.held_out,
            seed=args.seed,
            loss=args.loss,
            sigma=args.sigma,
            n_elements=args.elements,
            max_evaluations=args.max_evaluations,
            progress=not args.quiet,
            plot=args.plot,
        )
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    except ImportError as exc:
        return _fail(str(exc))
    if args.json:
        print(json.dumps(stats))
    else:
        print(summary(res, stats))
    if res.at_bound:
        print(f"torchcont: warning: fitted parameters at a bound: {', '.join(res.at_bound)}", file=sys.stderr)
    if res.undetermined:
        print(f"torchcont: warning: undetermined by the poses: {', '.join(res.undetermined)}", file=sys.stderr)
    if not res.converged and not args.allow_unconverged:
        print(
            f"torchcont: error: the calibration did not converge ({res.message}); {args.out} not written "
            "(more --max-evaluations, or --allow-unconverged to write it anyway)",
            file=sys.stderr,
        )
        return 1
    if not res.converged:
        print(f"torchcont: warning: the calibration did not converge ({res.message})", file=sys.stderr)
    result_io.save(args.out, res, stats)
    if not args.json:
        print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    return 0
