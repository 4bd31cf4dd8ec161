"""``torchcont hw simulate`` and ``torchcont hw run``: the simulated lower computer and the schedule runner.

Wire into the main parser with :func:`add_parser` and dispatch with :func:`run`::

    torchcont hw simulate [--port TCP_PORT | --pty] [--faults drop=0.1,reboot=3:200,seed=1] [--time-scale 10]
                          [--schedule schedule.json | --initial-length MM [MM ...]] [--duration S]
    torchcont hw run schedule.json --port URL [--dry-run] [--timeout S] [--retries N] [--no-progress]
                     [--no-move] [--timing timing.json]

The simulated airbags power on at the nominal length ℓ_n = 67.5 mm (straight sections), where every
``torchcont airbags schedule`` starts; ``--schedule FILE`` powers them on at that schedule's
``initial_lengths_mm`` (e.g. one from ``torchcont rl export-schedule``), ``--initial-length`` at one
length for all airbags or one per airbag. A device that senses its lengths (the simulator does) is
read before each run: if the airbags are not at the schedule's start, ``hw run`` first moves them
there (planned with ``--timing``, default the placeholder timing model), so schedules can follow
each other on one powered device; ``--no-move`` refuses such a schedule instead (docs/protocol.md §9).

Exit codes (docs/protocol.md §10): 0 done, 1 device or link failure (no answer, port lost, a
refusal, a watchdog trip) or an interrupt (Ctrl-C, SIGTERM, SIGHUP: STOP is sent first), 2 bad input
(malformed schedule or arguments, a schedule beyond the device's limits, with ``--no-move`` a
schedule that does not start where the airbags are), 3 the device reports a fault, 4 another session
holds the device. Errors are one line on stderr: ``torchcont: error: ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
import time

N_AIRBAGS = 30  # the prototype: 10 sections × 3 airbags
EXIT_FAULT, EXIT_NOT_OWNER = 3, 4  # hw run: the device reports a fault / another session holds it
NOMINAL_MM = 67.5  # AirbagGeometry.neutral_length: straight sections, the default start of every planned schedule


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
    sim.add_argument(
        "--faults",
        default="",
        help="fault injection, e.g. drop=0.1,corrupt=0.05,reboot=3:200,fault=5:0,seed=1; also dup=P,dup_s=S "
        "(delayed duplicates), window=KIND:START_S:END_S (KIND drop_rx|drop_tx|corrupt_rx|corrupt_tx|crc_rx|stall), "
        "reboot_on=TYPE, split, delay, delay_s, mute (torchcont.hardware.faults.Faults.parse)",
    )
    sim.add_argument("--time-scale", type=float, default=1.0, help="pneumatics run this many times faster")
    sim.add_argument("--watchdog-ms", type=int, default=1000, help="watchdog timeout, ms (default 1000)")
    sim.add_argument("--watchdog-action", choices=("hold", "vent"), default="hold")
    start = sim.add_mutually_exclusive_group()
    start.add_argument(
        "--initial-length",
        type=float,
        nargs="+",
        metavar="MM",
        help=f"airbag lengths at power-on, mm: one value for all {N_AIRBAGS} airbags or one per airbag "
        f"(default {NOMINAL_MM:g}, the nominal length where 'torchcont airbags schedule' starts)",
    )
    start.add_argument(
        "--schedule",
        metavar="JSON",
        help="power on at this schedule's initial lengths (e.g. one from 'torchcont rl export-schedule')",
    )
    sim.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    r = sub.add_parser("run", help="execute a schedule JSON file on the lower computer")
    r.add_argument("schedule", help="schedule JSON (torchcont.schedule format)")
    r.add_argument("--port", help="pyserial URL or port: /dev/rfcomm0, COM5, socket://host:port, spy://...")
    r.add_argument("--dry-run", action="store_true", help="validate and print what would be sent; no port")
    r.add_argument("--timeout", type=float, default=0.25, help="first reply timeout, s (default 0.25)")
    r.add_argument("--retries", type=int, default=24, help="tries per request (default 24: ≈ 11.6 s before giving up)")
    r.add_argument("--watchdog-ms", type=int, help="set the device watchdog, ms")
    r.add_argument("--watchdog-action", choices=("hold", "vent"), help="set the device watchdog action")
    r.add_argument(
        "--no-move",
        action="store_true",
        help="refuse a schedule that does not start where the (sensed) airbags are, instead of moving there first",
    )
    r.add_argument(
        "--timing",
        metavar="JSON",
        help="timing model that plans the move to the start ('airbags calibrate' output or a calibration.json)",
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--quiet", action="store_true", help="no log of acknowledgements")
    return hw


def _error(message: str, code: int) -> int:
    print(f"torchcont: error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


@contextlib.contextmanager
def _interrupts_say_stop():
    """While inside, Ctrl-C, SIGTERM and SIGHUP raise in the main thread and say at once that STOP goes out.

    SIGTERM and SIGHUP raise :class:`~torchcont.hardware.signals.Terminated` (a KeyboardInterrupt), so
    ``hw run`` stops the device as for Ctrl-C; the line on stderr comes before the STOP's tries.
    """
    from .signals import SIGNALS, Terminated

    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def handler(signum, frame):
        what = "interrupted" if signum == signal.SIGINT else f"terminated ({signal.Signals(signum).name})"
        print(f"torchcont: {what}; sending STOP… (interrupt again to stop waiting for its answer)", file=sys.stderr)
        raise KeyboardInterrupt if signum == signal.SIGINT else Terminated(signum)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, *SIGNALS)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _stop_outcome(dev) -> str:
    """What the STOP after an interrupt achieved, for the last line of ``hw run``."""
    acked = None if dev is None else dev.stop_acked
    if acked:
        return "STOP acknowledged: valves closed"
    if acked is None:
        return "no STOP went out (the port was not open)"
    wd = dev.info.watchdog_ms if dev.info is not None else None
    within = f"within {wd} ms" if wd is not None else "within its watchdog period"
    from .protocol import WatchdogAction

    vent = dev.info is not None and int(dev.info.watchdog_action) == int(WatchdogAction.VENT)
    then = ", then vents the airbags (deflate valves open group by group)" if vent else ""
    return f"STOP not acknowledged; the device's watchdog closes the valves {within} of the last frame it heard{then}"


def run(args: argparse.Namespace) -> int:
    """Run ``torchcont hw simulate|run``; returns the exit code."""
    if args.hw_command == "simulate":
        return _simulate(args)
    return _run(args)


def _simulate(args) -> int:
    from .protocol import U16_MAX, WatchdogAction, check_int, check_watchdog_ms
    from .simulator import DeviceConfig, Faults, SimulatedDevice

    try:
        if not args.pty:
            check_int("--port", args.port, 0, U16_MAX)
        check_watchdog_ms(args.watchdog_ms, "--watchdog-ms")
        if not (math.isfinite(args.duration) and args.duration >= 0):
            raise ValueError(f"--duration must be a finite number ≥ 0 s (0: until Ctrl-C), got {args.duration:g}")
        if not (math.isfinite(args.time_scale) and args.time_scale > 0):
            raise ValueError(f"--time-scale must be a finite number > 0, got {args.time_scale:g}")
        faults = Faults.parse(args.faults)
        lengths, where = _power_on_lengths(args)
        config = DeviceConfig(
            n_airbags=len(lengths),
            watchdog_ms=args.watchdog_ms,
            watchdog_action=WatchdogAction[args.watchdog_action.upper()],
            initial_lengths_mm=lengths,
        )
        sim = SimulatedDevice(port=args.port, pty=args.pty, config=config, time_scale=args.time_scale, faults=faults)
    except ValueError as exc:
        return _error(exc, 2)
    except OSError as exc:
        return _error(f"cannot serve on port {args.port}: {exc.strerror or exc}", 1)
    with sim:
        print(
            f"simulated STM32 on {sim.url} (time scale {args.time_scale:g}; {len(lengths)} airbags at {where}; "
            "Ctrl-C to stop)",
            flush=True,
        )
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


def _power_on_lengths(args) -> tuple[tuple[float, ...], str]:
    """The simulated airbags' power-on lengths (mm) and how to say where they are; ``ValueError`` if bad."""
    from ..actuation.schedule import Schedule

    lo, hi = 35.0, 100.0  # the stroke (Fig. 5)
    if args.schedule is not None:
        schedule = Schedule.load(args.schedule)  # a ValueError names the file and what is wrong
        return schedule.initial_lengths_mm, f"the start of {args.schedule}"
    values = [NOMINAL_MM] if args.initial_length is None else list(args.initial_length)
    if len(values) not in (1, N_AIRBAGS):
        raise ValueError(f"--initial-length takes 1 or {N_AIRBAGS} values, got {len(values)}")
    for k, v in enumerate(values):
        if not (math.isfinite(v) and lo <= v <= hi):
            which = "" if len(values) == 1 else f" (airbag {k})"
            raise ValueError(f"--initial-length must be in [{lo:g}, {hi:g}] mm, got {v:g}{which}")
    if len(values) == 1:
        return (float(values[0]),) * N_AIRBAGS, f"{values[0]:g} mm"
    return tuple(float(v) for v in values), f"{min(values):g}–{max(values):g} mm"


def _run(args) -> int:
    from ..actuation.schedule import Schedule
    from ..actuation.timing import TimingModel
    from .driver import Device, DeviceError, DeviceFault, DeviceReset, NotOwner, dry_run
    from .session import check_host_watchdog_ms
    from .signals import Terminated

    try:
        schedule = Schedule.load(args.schedule)
        timing = TimingModel.load(args.timing) if args.timing is not None else None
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
    if not (math.isfinite(args.timeout) and args.timeout > 0) or args.retries < 1:
        return _error("--timeout must be a finite number > 0 s and --retries ≥ 1", 2)
    if args.watchdog_ms is not None:
        try:
            check_host_watchdog_ms(args.watchdog_ms, "--watchdog-ms")
        except ValueError as exc:
            return _error(exc, 2)
    from tqdm.auto import tqdm

    def log(rec) -> None:
        if not args.quiet and (rec.request != "STATUS" or rec.reply in ("NO ANSWER", "INTERRUPTED")):
            tqdm.write(str(rec), file=sys.stderr)

    dev = None
    try:
        dev = Device(
            args.port,
            timeout=args.timeout,
            retries=args.retries,
            watchdog_ms=args.watchdog_ms,
            watchdog_action=args.watchdog_action,
            log=log,
        )
        with _interrupts_say_stop(), dev:
            info = dev.info
            print(
                f"device: firmware {info.fw_major}.{info.fw_minor}.{info.fw_patch}, protocol {info.protocol_version}, "
                f"boot {info.boot_counter}, {info.n_airbags} airbags, ≤ {info.max_open_valves} valves at once",
                flush=True,
            )
            result = dev.run(schedule, progress=not args.no_progress, move_to_start=not args.no_move, timing=timing)
            dev.stop()
            st = dev.status()
            polls = sum(a.request == "STATUS" for a in result.acks)
            moved = f" after {result.move_steps} steps moving to its start" if result.move_steps else ""
            print(
                f"done: {result.steps_done}/{result.n_steps} steps{moved} in {result.seconds:.2f} s, "
                f"{len(result.acks)} requests answered ({polls} status polls), {result.retries} retries, "
                f"{result.resyncs} re-syncs; valves {'closed' if st.all_closed else 'OPEN'}"
            )
            return 0 if st.all_closed else 1
    except ValueError as exc:
        return _error(exc, 2)
    except DeviceFault as exc:
        return _error(exc, EXIT_FAULT)
    except NotOwner as exc:
        return _error(exc, EXIT_NOT_OWNER)
    except DeviceReset as exc:  # outside run() (which re-syncs by itself): the final STOP or STATUS
        return _error(
            f"device {exc.url} reset (boot counter {exc.old_boot_counter} → {exc.boot_counter}) after the schedule; "
            "run `torchcont hw run` again to re-sync and see its state",
            1,
        )
    except DeviceError as exc:
        return _error(exc, 1)
    except ImportError as exc:
        return _error(exc, 1)
    except Terminated as exc:
        return _error(f"terminated ({exc.signame}); {_stop_outcome(dev)}", 1)
    except KeyboardInterrupt:
        return _error(f"interrupted; {_stop_outcome(dev)}", 1)
