"""``torchcont hw simulate`` and ``torchcont hw run``: the simulated lower computer and the schedule runner.

Wire into the main parser with :func:`add_parser` and dispatch with :func:`run`::

    torchcont hw simulate [--port TCP_PORT | --pty] [--faults drop=0.1,reboot=3:200,seed=1] [--time-scale 10]
    torchcont hw run schedule.json --port URL [--dry-run] [--timeout S] [--retries N] [--no-progress]

Exit codes: 0 done, 1 device or link failure, 2 bad input (malformed schedule, bad arguments).
Errors are one line on stderr: ``torchcont: error: ...``.
"""

from __future__ import annotations

import argparse
import sys
import time


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``hw`` command (with ``simulate`` and ``run``) to an argparse subparsers object."""
    hw = subparsers.add_parser(
        "hw",
        help="hardware: run valve schedules on the lower computer, or simulate one",
        description="Talk to the STM32 lower computer (docs/protocol.md) or simulate it.",
    )
    sub = hw.add_subparsers(dest="hw_command", required=True)
    sim = sub.add_parser("simulate", help="serve a simulated lower computer on a TCP port or a pty")
    where = sim.add_mutually_exclusive_group()
    where.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: any free port)")
    where.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal instead (Linux)")
    sim.add_argument("--faults", default="", help="fault injection, e.g. drop=0.1,corrupt=0.05,reboot=3:200,seed=1")
    sim.add_argument("--time-scale", type=float, default=1.0, help="pneumatics run this many times faster")
    sim.add_argument("--watchdog-ms", type=int, default=1000, help="watchdog timeout, ms (default 1000)")
    sim.add_argument("--watchdog-action", choices=("hold", "vent"), default="hold")
    sim.add_argument("--initial-length", type=float, default=35.0, help="airbag lengths at power-on, mm")
    sim.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    r = sub.add_parser("run", help="execute a schedule JSON file on the lower computer")
    r.add_argument("schedule", help="schedule JSON (torchcont.schedule format)")
    r.add_argument("--port", help="pyserial URL or port: /dev/rfcomm0, COM5, socket://host:port, spy://...")
    r.add_argument("--dry-run", action="store_true", help="validate and print what would be sent; no port")
    r.add_argument("--timeout", type=float, default=0.25, help="first reply timeout, s (default 0.25)")
    r.add_argument("--retries", type=int, default=8, help="tries per request (default 8)")
    r.add_argument("--watchdog-ms", type=int, help="set the device watchdog, ms")
    r.add_argument("--watchdog-action", choices=("hold", "vent"), help="set the device watchdog action")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--quiet", action="store_true", help="no log of acknowledgements")
    return hw


def _error(message: str, code: int) -> int:
    print(f"torchcont: error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


def run(args: argparse.Namespace) -> int:
    """Run ``torchcont hw simulate|run``; returns the exit code."""
    if args.hw_command == "simulate":
        return _simulate(args)
    return _run(args)


def _simulate(args) -> int:
    from .protocol import WatchdogAction
    from .simulator import DeviceConfig, Faults, SimulatedDevice

    try:
        faults = Faults.parse(args.faults)
        config = DeviceConfig(
            watchdog_ms=args.watchdog_ms,
            watchdog_action=WatchdogAction[args.watchdog_action.upper()],
            initial_lengths_mm=(args.initial_length,) * 30,
        )
        if not 35.0 <= args.initial_length <= 100.0:
            raise ValueError(f"--initial-length must be in [35, 100] mm, got {args.initial_length}")
        sim = SimulatedDevice(port=args.port, pty=args.pty, config=config, time_scale=args.time_scale, faults=faults)
    except ValueError as exc:
        return _error(exc, 2)
    except OSError as exc:
        return _error(f"cannot serve on port {args.port}: {exc.strerror or exc}", 1)
    with sim:
        print(f"simulated STM32 on {sim.url} (time scale {args.time_scale:g}; Ctrl-C to stop)", flush=True)
        try:
            t_end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
            while time.monotonic() < t_end:
                time.sleep(min(0.1, max(0.0, t_end - time.monotonic())))
        except KeyboardInterrupt:
            pass
        st = sim.snapshot()
        fw = sim.firmware
        print(
            f"stopped: boot {st.boot_counter}, {sum(r.completed for r in fw.executed)} steps executed, "
            f"{len(fw.watchdog_trips)} watchdog trips, valves {'closed' if st.all_closed else 'OPEN'}",
            flush=True,
        )
    return 0


def _run(args) -> int:
    from ..actuation.schedule import Schedule
    from .driver import Device, DeviceError, dry_run

    try:
        schedule = Schedule.load(args.schedule)
    except ValueError as exc:
        return _error(exc, 2)
    if args.dry_run:
        try:
            print(dry_run(schedule))
        except ValueError as exc:
            return _error(exc, 2)
        return 0
    if not args.port:
        return _error("--port is required (or use --dry-run)", 2)
    if args.timeout <= 0 or args.retries < 1:
        return _error("--timeout must be > 0 and --retries ≥ 1", 2)
    from tqdm.auto import tqdm

    def log(rec) -> None:
        if not args.quiet and rec.request != "STATUS":
            tqdm.write(str(rec), file=sys.stderr)

    try:
        with Device(
            args.port,
            timeout=args.timeout,
            retries=args.retries,
            watchdog_ms=args.watchdog_ms,
            watchdog_action=args.watchdog_action,
            log=log,
        ) as dev:
            info = dev.info
            print(
                f"device: firmware {info.fw_major}.{info.fw_minor}.{info.fw_patch}, protocol {info.protocol_version}, "
                f"boot {info.boot_counter}, {info.n_airbags} airbags, ≤ {info.max_open_valves} valves at once",
                flush=True,
            )
            result = dev.run(schedule, progress=not args.no_progress)
            dev.stop()
            st = dev.status()
            polls = sum(a.request == "STATUS" for a in result.acks)
            print(
                f"done: {result.steps_done}/{result.n_steps} steps in {result.seconds:.2f} s, "
                f"{len(result.acks)} requests answered ({polls} status polls), {result.retries} retries, "
                f"{result.resyncs} re-syncs; valves {'closed' if st.all_closed else 'OPEN'}"
            )
            return 0 if st.all_closed else 1
    except ValueError as exc:
        return _error(exc, 2)
    except DeviceError as exc:
        return _error(exc, 1)
    except ImportError as exc:
        return _error(exc, 1)
    except KeyboardInterrupt:
        return _error("interrupted; STOP sent", 1)
