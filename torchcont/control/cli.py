"""``torchcont control``: drive the robot along a path of tip targets in a closed loop (docs/control.md).

    torchcont control --preset circle --simulate --log steps.jsonl --plot control.png
    torchcont control --targets path.csv --obstacles scene.json --port /dev/rfcomm0 --robot calibration.json

Exit status: 0 every waypoint done (one not reached within --tolerance is named on stdout and in the
log's ``done`` record); 1 a safe stop (lost tracking, an unreachable target, a length
limit, a driver failure, a log that cannot be written: valves closed, one line on stderr); 2 bad input
(nothing moved); 3 a device fault; 4 another session holds the device; 130 interrupted (Ctrl-C: STOP sent,
a ``stop`` record with reason ``interrupted`` logged).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np


def _err(msg: str, code: int) -> int:
    print(f"torchcont: error: {msg}", file=sys.stderr)
    return code


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``control`` to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "control",
        help="closed-loop control along a path of tip targets (tracker feedback, safe stops)",
        description="Plan, refine, execute and correct along a path of tip targets (docs/control.md).",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--targets", metavar="FILE", help="targets: CSV rows 'x,y,z' (mm, header optional) or a JSON list")
    src.add_argument("--preset", choices=("circle", "line"), help="a demonstration path (torchcont airbags presets)")
    dev = p.add_mutually_exclusive_group(required=True)
    dev.add_argument("--port", metavar="URL", help="the lower computer (pyserial URL or port name) with a tracker")
    dev.add_argument(
        "--simulate", action="store_true", help="against the simulated plant (a true robot off the model, a tracker)"
    )
    p.add_argument("--obstacles", metavar="JSON", help="cylinders: a list of {point, direction, radius[, length]}, mm")
    p.add_argument(
        "--robot",
        metavar="JSON",
        help="the controller's robot: a calibration.json (its robot, airbag layout and timing model) or Robot "
        "fields (default: the stand-in)",
    )
    p.add_argument("--elements", type=int, default=20, help="elements n of the model, a multiple of 10 (default 20)")
    p.add_argument("--corrections", type=int, default=3, help="corrections per waypoint (default 3; 0: open loop)")
    p.add_argument("--tolerance", type=float, default=2.0, help="waypoint reached within this, mm (default 2)")
    p.add_argument(
        "--samples", type=int, default=3, help="tracker samples per measurement, outliers left out (default 3)"
    )
    p.add_argument(
        "--lost-after",
        type=int,
        default=10,
        help="tracking is lost after this many invalid tracker samples in a row (distinct sample times; default 10)",
    )
    p.add_argument(
        "--timing",
        metavar="JSON",
        help="the airbags' timing model (torchcont airbags calibrate, or a calibration.json; default: the "
        "--robot calibration's, else the placeholders)",
    )
    p.add_argument("--log", metavar="JSONL", help="write every step as one JSON line")
    p.add_argument("--plot", metavar="PNG", help="plot path, errors and contact forces")
    s = p.add_argument_group("simulated plant (--simulate)")
    s.add_argument("--stiffness-mismatch", type=float, default=-0.2, help="true EI, GJ = model × (1 + this) (−0.2)")
    s.add_argument("--weight-mismatch", type=float, default=0.1, help="true weight = model × (1 + this) (0.1)")
    s.add_argument("--tracker-noise", type=float, default=1.0, help="tracker noise per axis, mm (1)")
    s.add_argument("--latency-ms", type=float, default=20.0, help="tracker latency, device ms (20)")
    s.add_argument("--dropout", type=float, default=0.0, help="probability of a tracker dropout (0)")
    s.add_argument("--time-scale", type=float, default=50.0, help="pneumatics run this many times faster (50)")
    s.add_argument("--faults", metavar="SPEC", help="simulator faults, e.g. drop=0.1,reboot=3:100 (torchcont hw)")
    s.add_argument("--seed", type=int, default=0, help="seed of the plant's airbags and tracker (0)")
    return p


def _targets(args) -> np.ndarray:
    from .._io import load_json
    from ..actuation.cli import PRESETS, _read_targets

    if args.preset:
        return np.asarray(PRESETS[args.preset], dtype=float)
    if args.targets.lower().endswith(".json"):
        data = load_json(args.targets, "targets file")
        try:
            arr = np.asarray(data, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{args.targets}: expected a list of [x, y, z] targets") from None
        if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0 or not np.isfinite(arr).all():
            raise ValueError(f"{args.targets}: expected a non-empty list of finite [x, y, z] targets, got {arr.shape}")
        return arr
    return _read_targets(args.targets)


def _obstacles(path: str | None) -> list:
    from .._io import load_json
    from ..model.obstacles import Cylinder

    if path is None:
        return []
    data = load_json(path, "obstacles file")
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of cylinders, got {type(data).__name__}")
    out = []
    for k, c in enumerate(data):
        if not isinstance(c, dict) or not {"point", "direction", "radius"} <= set(c):
            raise ValueError(f"{path}: cylinder {k} needs point, direction and radius (mm)")
        extra = set(c) - {"point", "direction", "radius", "length"}
        if extra:
            raise ValueError(f"{path}: cylinder {k} has unknown keys {sorted(extra)}")
        try:
            out.append(Cylinder(c["point"], c["direction"], c["radius"], c.get("length")))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: cylinder {k}: {exc}") from None
    return out


def _check(args) -> None:
    for name in ("tolerance", "tracker_noise", "latency_ms", "time_scale"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0) or (name in ("tolerance", "time_scale") and v <= 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number > 0, got {v}")
    if not 0.0 <= args.dropout <= 1.0:
        raise ValueError(f"--dropout must be in [0, 1], got {args.dropout}")
    if args.corrections < 0:
        raise ValueError(f"--corrections must be ≥ 0, got {args.corrections}")
    if args.samples < 1:
        raise ValueError(f"--samples must be ≥ 1, got {args.samples}")
    if args.lost_after < 1:
        raise ValueError(f"--lost-after must be ≥ 1, got {args.lost_after}")
    if args.seed < 0:
        raise ValueError(f"--seed must be ≥ 0, got {args.seed}")
    if args.elements < 10 or args.elements % 10:
        raise ValueError(f"--elements must be a positive multiple of 10, got {args.elements}")
    for name in ("stiffness_mismatch", "weight_mismatch"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > -1):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite relative error > -1, got {v}")


def run(args) -> int:
    from ..hardware.errors import DeviceError, DeviceFault, NotOwner

    try:
        _check(args)
        targets = _targets(args)
        obstacles = _obstacles(args.obstacles)
        robot, geometry, fitted_timing = _robot(args.robot)
        timing = _timing(args.timing) if args.timing else fitted_timing or _timing(None)
        faults = None
        if args.faults:
            from ..hardware.faults import Faults

            faults = Faults.parse(args.faults)
    except ValueError as exc:
        return _err(str(exc), 2)
    from .controller import ControlStop, ModelController
    from .loop import jsonl_writer, run_path

    log, close = (None, None)
    if args.log:
        try:
            log, close = jsonl_writer(args.log)
        except OSError as exc:
            return _err(f"cannot write {args.log}: {exc.strerror}", 2)
    code, result, stopped = 0, None, {}

    def record(rec: dict) -> None:
        if rec.get("event") == "stop":
            stopped.update(rec)
        if log is not None:
            log(rec)

    try:
        ctrl = ModelController(robot, args.elements, gain=1.0 if args.corrections else 0.0, geometry=geometry)
        ctrl.warm_up(targets[0], obstacles)  # compile before the device is open: its watchdog does not wait
        with _device(args, robot, geometry, obstacles, faults) as (dev, truth):
            result = run_path(
                dev,
                ctrl,
                targets,
                obstacles,
                max_corrections=args.corrections,
                tolerance_mm=args.tolerance,
                samples=args.samples,
                timing=timing,
                log=record,
                truth=truth,
                lost_after=args.lost_after,
            )
    except ControlStop as exc:
        valves = "valves closed" if exc.valves_closed else "valves NOT confirmed closed"
        code = _err(f"stopped ({exc.reason}), {valves}: {exc}", 3 if exc.reason == "fault" else 1)
    except NotOwner as exc:
        code = _err(str(exc), 4)
    except DeviceFault as exc:
        code = _err(str(exc), 3)
    except DeviceError as exc:
        code = _err(str(exc), 1)
    except ValueError as exc:
        code = _err(str(exc), 2)
    except KeyboardInterrupt:
        if stopped.get("reason") == "interrupted":
            valves = "valves closed" if stopped.get("valves_closed") else "valves NOT confirmed closed"
            code = _err(f"interrupted, STOP sent, {valves}", 130)
        else:  # before anything moved
            code = _err("interrupted", 130)
    finally:
        if close is not None:
            close()
    if result is not None:
        e = result.final_error_mm
        print(
            f"{len(e)} waypoints, {len(result.runs)} schedules run; measured final tip error median "
            f"{np.median(e):.2f} mm, max {np.max(e):.2f} mm; compute per waypoint median "
            f"{np.median(result.compute_cpu_ms):.1f} ms CPU ({np.median(result.compute_ms):.1f} ms wall)"
        )
        if np.isfinite(result.true_error_mm).all():
            print(f"true final tip error (simulated plant): median {np.median(result.true_error_mm):.2f} mm")
        missed = np.flatnonzero(~(e <= args.tolerance))
        if len(missed):
            print(
                f"{len(missed)} of {len(e)} waypoints not reached within {args.tolerance:g} mm "
                f"(waypoints {', '.join(str(int(w)) for w in missed[:10])}{', ...' if len(missed) > 10 else ''})"
            )
    records = result.records if result is not None else None
    if args.plot and records is None and args.log:
        records = _read_log(args.log)
    if args.plot and records:
        from .plots import plot_path

        try:
            plot_path(records, obstacles, path=args.plot, title=f"torchcont control: {_name(args)}")
        except ValueError as exc:  # a stop before the first move
            print(f"torchcont: no plot: {exc}", file=sys.stderr)
        else:
            print(f"plot: {args.plot}")
    return code


def _name(args) -> str:
    return args.preset or Path(args.targets).name


def _read_log(path: str) -> list[dict]:
    import json

    try:
        with open(path, encoding="utf-8") as f:
            return [json.loads(line) for line in f if line.strip()]
    except (OSError, ValueError):
        return []


def _robot(path: str | None):
    """(robot, airbag geometry, timing model or None): a calibration.json gives all three."""
    from ..actuation.geometry import AirbagGeometry

    if path is None:
        from ..envs.airbag_reach import default_robot

        return default_robot(), AirbagGeometry(), None
    from ..calibration import result

    if result.is_calibration(path):
        return result.load(path)
    return result.load_robot(path), AirbagGeometry(), None


def _timing(path: str | None):
    from ..actuation.timing import TimingModel

    return TimingModel() if path is None else TimingModel.load(path)


class _device:
    """``with _device(args, ...) as (dev, truth)``: the port, or a simulated plant and its true tip."""

    def __init__(self, args, robot, geometry, obstacles, faults):
        self.args, self.robot, self.geometry, self.obstacles, self.faults = args, robot, geometry, obstacles, faults
        self.sim = None
        self.dev = None

    def __enter__(self):
        from ..hardware.driver import Device

        a = self.args
        truth = None
        url = a.port
        if a.simulate:
            from ..hardware.plant import AirbagScatter, Mismatch, TrackerConfig, simulated_plant

            self.sim = simulated_plant(
                self.robot,
                self.obstacles,
                Mismatch(a.stiffness_mismatch, a.weight_mismatch),
                TrackerConfig(noise_mm=a.tracker_noise, latency_ms=a.latency_ms, dropout=a.dropout, seed=a.seed),
                AirbagScatter(seed=a.seed),
                n_elements=a.elements,
                time_scale=a.time_scale,
                faults=self.faults,
            )
            # the true robot bends with the controller's airbag offset ρ_a (simulated_plant takes no layout;
            # its power-on shape at the neutral lengths is straight whatever ρ_a)
            self.sim.plant.geometry = self.geometry
            self.sim.start()
            url, truth = self.sim.url, self.sim.true_tip
        try:
            self.dev = Device(url).open()
        except BaseException:
            if self.sim is not None:
                self.sim.close()
            raise
        return self.dev, truth

    def __exit__(self, *exc):
        try:
            self.dev.close()
        finally:
            if self.sim is not None:
                self.sim.close()
