"""The closed loop on the device: command, schedule, execute, measure, correct; stop safely.

:func:`run_path` drives a :class:`~torchcont.hardware.driver.Device` (the prototype, or the simulated
plant of :func:`torchcont.hardware.plant.simulated_plant`) along a path of tip targets with any
:class:`~torchcont.control.controller.LengthController`. Per waypoint: ask the controller for airbag
lengths (35–100 mm), plan the valve schedule from where the airbags are believed to be
(:func:`torchcont.actuation.build_schedule`, the device's limits), run it through the driver (each run
a new run id: the device runs every step once), read the tracker, and repeat up to
``max_corrections`` times while the measured error exceeds ``tolerance_mm``. Every step is one JSON
object of the log. Any stop (tracking lost, unreachable target, length limit, driver or device
fault) sends STOP, checks that every valve is closed, logs the stop and raises :class:`ControlStop`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence

import numpy as np

from ..hardware import protocol as P
from ..hardware.errors import DeviceError, DeviceFault
from .controller import ControlStop, LengthController, Measurement


@dataclasses.dataclass
class PathResult:
    """What :func:`run_path` did.

    Attributes:
        records: one dict per step (the JSON lines of the log), in order.
        final_error_mm: (W,) measured |tip − target| after each waypoint's last move, mm.
        true_error_mm: (W,) the same from the plant's true tip where ``truth`` was given (else NaN), mm.
        compute_ms: (W,) controller compute of each waypoint's first command (start, refine, lengths,
            schedule), wall time, ms.
        compute_cpu_ms: (W,) the same in CPU time of the calling thread (what other processes on a
            shared machine do not inflate), ms.
        correction_compute_ms: wall time of every correction, ms.
        runs: run ids of the schedules executed, in order.
        lengths_mm: (30,) the airbag lengths the host believes in at the end, mm.
    """

    records: list[dict]
    final_error_mm: np.ndarray
    true_error_mm: np.ndarray
    compute_ms: np.ndarray
    compute_cpu_ms: np.ndarray
    correction_compute_ms: np.ndarray
    runs: list[int]
    lengths_mm: np.ndarray


def _limits(device, timing):
    from ..actuation.schedule import ScheduleLimits

    info = device.info
    return ScheduleLimits(
        max_open_valves=info.max_open_valves,
        min_pulse_ms=info.min_pulse_ms,
        max_pulse_ms=info.max_pulse_ms,
        min_length_mm=timing.min_length,
        max_length_mm=timing.max_length,
    )


def measure(
    device,
    samples: int = 3,
    lost_after: int = 10,
    poll_s: float = 0.002,
    markers: bool = False,
    max_reads: int = 2000,
    reject_mm: float = 10.0,
) -> Measurement:
    """The mean of ``samples`` fresh valid tracker samples (taken after this call began), outliers rejected.

    A sample is fresh when its ``sample_ms`` is at or after the device clock of the first reply
    (older ones predate the move, the tracker's latency); distinct samples are distinct
    ``sample_ms``. ``lost_after`` distinct invalid samples in a row (dropouts: distinct
    ``sample_ms``, not polls, so a blink of a few samples does not stop the robot however fast the
    host polls) is lost tracking, and so is a tracker that sends no fresh sample in ``max_reads``
    reads (a stopped clock).

    A sample whose tip is more than ``reject_mm`` from the per-axis median of the samples (a
    reflection, a marker swap) is left out of the mean and counted in ``Measurement.rejected``;
    when fewer than half of them agree with the median the tracker cannot be trusted: lost tracking.

    Raises:
        ControlStop: reason ``tracking`` (lost tracking).
    """
    if not (isinstance(lost_after, int) and lost_after >= 1):
        raise ValueError(f"lost_after must be an integer ≥ 1, got {lost_after!r}")
    if not reject_mm > 0:
        raise ValueError(f"reject_mm must be > 0 mm, got {reject_mm!r}")
    first = device.tracker(markers)
    since, seen, tips, marks, invalid = first.now_ms, set(), [], [], set()
    reply, reads = first, 1
    while len(tips) < samples:
        if not reply.valid:
            invalid.add(reply.sample_ms)
            if len(invalid) >= lost_after:
                raise ControlStop(
                    "tracking",
                    f"tracking lost: {len(invalid)} invalid tracker samples in a row "
                    f"(distinct sample times, {reads} reads)",
                )
        else:
            invalid.clear()
            if _not_before(reply.sample_ms, since) and reply.sample_ms not in seen:
                seen.add(reply.sample_ms)
                tips.append(reply.tip_mm)
                marks.append(reply.markers_mm)
        if len(tips) < samples:
            if reads >= max_reads:
                raise ControlStop("tracking", f"tracking lost: {len(tips)} fresh tracker samples in {reads} reads")
            time.sleep(poll_s)
            reply, reads = device.tracker(markers), reads + 1
    tip = np.asarray(tips, dtype=float)
    keep = np.linalg.norm(tip - np.median(tip, axis=0), axis=1) <= reject_mm
    if 2 * int(keep.sum()) < len(tips):
        raise ControlStop(
            "tracking",
            f"tracking lost: only {int(keep.sum())} of {len(tips)} tracker samples within {reject_mm:g} mm "
            "of their median",
        )
    m = (
        np.asarray(marks, dtype=float).reshape(len(tips), -1, 3)[keep].mean(0)
        if marks and marks[0]
        else np.zeros((0, 3))
    )
    newest = max(seen, key=lambda t: (t - since) & P.U32_MAX)
    return Measurement(tip[keep].mean(0), m, newest, int(keep.sum()), rejected=int((~keep).sum()))


def _not_before(stamp: int, since: int) -> bool:
    """``stamp`` is at or after ``since`` on the device's u32 ms clock, which wraps (docs/protocol.md)."""
    return (stamp - since) & P.U32_MAX < 1 << 31


def plan_move(belief, wanted, timing, limits, settle_ms: int = 200):
    """The :class:`~torchcont.actuation.Schedule` from ``belief`` to ``wanted`` (30 lengths each, mm).

    A move shorter than one shortest pulse cannot be made directly (``build_schedule`` drops it,
    and near the base one such move of 0.5 mm is ~15 mm at the tip). Such an airbag first moves away
    by 1.25 shortest pulses and then to ``wanted``: two pulses of at least the shortest each, whose
    difference is the small move (to the ms of the timing model).
    """
    from ..actuation.planning import build_schedule

    belief, wanted = np.asarray(belief, dtype=float), np.asarray(wanted, dtype=float)
    k = len(belief)
    t = np.full(k, float(limits.min_pulse_ms))
    up = np.asarray(timing.length_after(belief, np.ones(k), t)) - belief
    down = belief - np.asarray(timing.length_after(belief, -np.ones(k), t))
    delta = wanted - belief
    need = np.abs(delta) >= 0.05  # build_schedule's tolerance: smaller moves are not made at all
    # (≤: a move to a stroke end that one shortest pulse reaches exactly, clamped, is too short as well)
    small = need & (np.abs(delta) <= np.where(delta > 0, up, down) + 1e-9)
    rows = [belief]
    if small.any():
        away = 1.25 * np.maximum(up, down)
        via = np.where(small, belief - np.sign(delta) * away, wanted)
        lo, hi = limits.min_length_mm, limits.max_length_mm
        # near a stroke end the airbag moves away on the other side first (overshooting the target)
        flip = small & ((via < lo) | (via > hi))
        via = np.where(flip, wanted + np.sign(delta) * away, via)
        via = np.clip(via, lo, hi)
        rows.append(via)
    rows.append(wanted)
    return build_schedule(np.stack(rows), timing, limits, settle_ms=settle_ms)


class _LogFailed(Exception):
    """The ``log`` function of :func:`run_path` raised (after the record was kept)."""


def _safe_stop(device) -> bool:
    """STOP; True when a STATUS afterwards shows every valve closed (False if the device cannot tell)."""
    try:
        device.stop()
        return bool(device.status().all_closed)
    except DeviceError:
        return False


def run_path(
    device,
    controller: LengthController,
    path,
    obstacles: Sequence = (),
    *,
    max_corrections: int = 3,
    tolerance_mm: float = 2.0,
    samples: int = 3,
    timing=None,
    settle_ms: int = 200,
    initial_lengths_mm=None,
    log: Callable[[dict], None] | None = None,
    truth: Callable[[], np.ndarray] | None = None,
    lost_after: int = 10,
    markers: bool = False,
    reject_mm: float = 10.0,
) -> PathResult:
    """Drive ``device`` along ``path`` with ``controller`` (see the module).

    Args:
        device: an open :class:`~torchcont.hardware.driver.Device` with a tracker (HELLO_REPLY flags bit 2).
        controller: a :class:`LengthController` (:class:`ModelController`, a policy, ...).
        path: (W, 3) tip targets, mm.
        obstacles: the scene's :class:`~torchcont.Cylinder` list (given to the controller).
        max_corrections: moves after the first per waypoint (0: open loop).
        tolerance_mm: a waypoint is reached when the measured error is at most this, mm.
        samples: tracker samples averaged per measurement (3 or more reject one outlier).
        timing: the host's :class:`~torchcont.actuation.TimingModel` (placeholders when None).
        settle_ms: wait after each move, ms (device time).
        initial_lengths_mm: (30,) where the airbags are at the start, mm (default: the neutral 67.5 mm,
            where ``torchcont hw simulate`` and the plant power on).
        log: called with every record (e.g. a JSON-lines writer).
        truth: returns the true tip (3,) mm (a simulated plant's ``true_tip``), logged beside the measurement.
        lost_after: distinct invalid tracker samples in a row (distinct ``sample_ms``) that mean lost tracking.
        markers: also measure the tracker's markers (``Measurement.markers_mm``, for a policy).
        reject_mm: a tracker sample this far from the median of a measurement's samples is an
            outlier, left out (:func:`measure`; counted in the log's ``rejected_samples``), mm.

    Returns:
        :class:`PathResult`.

    Raises:
        ControlStop: after STOP (valves closed), with ``reason`` ``tracking``, ``unreachable``,
            ``length_limit``, ``controller``, ``driver``, ``fault`` or ``log`` (the ``log`` function
            raised); its message is one line.
        KeyboardInterrupt: re-raised after STOP and a ``stop`` record with reason ``interrupted``;
            its ``valves_closed`` attribute says whether a STATUS showed every valve closed.
        ValueError: a malformed path or argument (before anything moves).
    """
    from ..actuation.timing import TimingModel

    targets = np.asarray(path, dtype=float)
    if targets.ndim != 2 or targets.shape[1] != 3 or len(targets) == 0 or not np.isfinite(targets).all():
        raise ValueError(f"path must be finite (W, 3) tip targets with W ≥ 1, got shape {targets.shape}")
    if isinstance(max_corrections, bool) or not isinstance(max_corrections, int) or max_corrections < 0:
        raise ValueError(f"max_corrections must be an integer ≥ 0, got {max_corrections!r}")
    if not (isinstance(samples, int) and samples >= 1):
        raise ValueError(f"samples must be an integer ≥ 1, got {samples!r}")
    if device.info is None:
        raise DeviceError(f"device {device.url} is not open")
    timing = timing or TimingModel()
    limits = _limits(device, timing)
    n_airbags = device.info.n_airbags
    belief = np.full(n_airbags, 67.5) if initial_lengths_mm is None else np.asarray(initial_lengths_mm, dtype=float)
    if belief.shape != (n_airbags,):
        raise ValueError(f"initial_lengths_mm must have {n_airbags} values, got shape {belief.shape}")
    records: list[dict] = []
    runs: list[int] = []
    final, true_final, first_ms, first_cpu, corr_ms = [], [], [], [], []
    t_start = time.monotonic()

    log_failed: list[BaseException] = []

    def emit(rec: dict) -> None:
        rec = {"t_s": round(time.monotonic() - t_start, 4), **rec}
        records.append(rec)
        if log is not None and not log_failed:
            try:
                log(rec)
            except Exception as exc:  # a full disk, an unserialisable value: stop the robot, not the record
                log_failed.append(exc)
                raise _LogFailed(f"the log failed: {type(exc).__name__}: {exc}") from exc

    def stop(reason: str, message: str, **extra) -> ControlStop:
        closed = _safe_stop(device)
        try:
            emit({"event": "stop", "reason": reason, "message": message, "valves_closed": closed, **extra})
        except _LogFailed:
            pass  # the stop record is in ``records``; the log had failed before
        return ControlStop(reason, message, valves_closed=closed)

    def read():
        return measure(device, samples, lost_after, markers=markers, reject_mm=reject_mm)

    def drive() -> None:
        nonlocal belief
        controller.reset(belief.copy())
        try:
            m = dataclasses.replace(read(), lengths_mm=belief.copy())
        except ControlStop as exc:
            raise stop(exc.reason, str(exc)) from None
        except DeviceFault as exc:
            raise stop("fault", str(exc)) from None
        except DeviceError as exc:
            raise stop("driver", str(exc)) from None
        start = {"tip_mm": m.tip_mm.tolist(), "lengths_mm": belief.tolist(), "rejected_samples": m.rejected}
        emit({"event": "start", **start})
        for w, target in enumerate(targets):
            for c in range(max_corrections + 1):
                t0, c0 = time.perf_counter(), time.thread_time()
                try:
                    wanted = np.asarray(controller(m, target, obstacles), dtype=float).reshape(-1)
                    if wanted.shape != (n_airbags,):
                        raise ValueError(
                            f"the controller returned lengths of shape {wanted.shape}, expected ({n_airbags},)"
                        )
                    if not np.isfinite(wanted).all():
                        bad = int(np.flatnonzero(~np.isfinite(wanted))[0])
                        raise ValueError(f"the controller returned non-finite lengths (airbag {bad})")
                    out = (wanted < limits.min_length_mm - 1e-9) | (wanted > limits.max_length_mm + 1e-9)
                    if out.any():
                        k = int(np.flatnonzero(out)[0])
                        raise ControlStop(
                            "length_limit",
                            f"airbag {k} asked for {wanted[k]:.2f} mm, outside "
                            f"[{limits.min_length_mm:g}, {limits.max_length_mm:g}] mm",
                        )
                    sched = plan_move(belief, wanted, timing, limits, settle_ms)
                except ControlStop as exc:
                    raise stop(exc.reason, f"waypoint {w}: {exc}", waypoint=w) from None
                except Exception as exc:  # a controller or planner error after the robot has moved: stop safely
                    raise stop("controller", f"waypoint {w}: {type(exc).__name__}: {exc}", waypoint=w) from exc
                compute, cpu = 1000.0 * (time.perf_counter() - t0), 1000.0 * (time.thread_time() - c0)
                (first_ms if c == 0 else corr_ms).append(compute)
                if c == 0:
                    first_cpu.append(cpu)
                expected = np.asarray(sched.steps[-1].lengths_mm) if sched.steps else belief
                run = None
                try:
                    if sched.steps:
                        result = device.run(sched, progress=False, start_tolerance_mm=None)
                        run = result.run_id
                        runs.append(run)
                    belief = expected
                    m = dataclasses.replace(read(), lengths_mm=belief.copy())
                except ControlStop as exc:
                    raise stop(exc.reason, f"waypoint {w}: {exc}", waypoint=w, run_id=run) from None
                except DeviceFault as exc:
                    raise stop("fault", f"waypoint {w}: {exc}", waypoint=w, run_id=run) from None
                except DeviceError as exc:
                    raise stop("driver", f"waypoint {w}: {exc}", waypoint=w, run_id=run) from None
                err = float(np.linalg.norm(m.tip_mm - target))
                cmd = getattr(controller, "last", None)
                rec = {
                    "event": "step",
                    "waypoint": w,
                    "correction": c,
                    "target_mm": target.tolist(),
                    "command_mm": None if cmd is None else np.asarray(cmd.target_mm).tolist(),
                    "lengths_mm": [round(float(x), 4) for x in wanted],
                    "expected_lengths_mm": [round(float(x), 4) for x in belief],
                    "run_id": run,
                    "steps": len(sched.steps),
                    "valve_ms": int(sched.total_ms),
                    "measured_mm": m.tip_mm.tolist(),
                    "rejected_samples": m.rejected,
                    "error_mm": err,
                    "reached": err <= tolerance_mm,
                    "compute_ms": compute,
                    "compute_cpu_ms": cpu,
                    "contact_force_n": None if cmd is None else cmd.contact_force_n,
                    "start": None if cmd is None else cmd.start,
                }
                true_err = float("nan")
                if truth is not None:
                    tip = np.asarray(truth(), dtype=float)
                    true_err = float(np.linalg.norm(tip - target))
                    rec["true_mm"], rec["true_error_mm"] = tip.tolist(), true_err
                emit(rec)
                if err <= tolerance_mm:
                    break
            final.append(err)
            true_final.append(true_err)
        missed = [w for w, e in enumerate(final) if not e <= tolerance_mm]
        emit({"event": "done", "waypoints": len(targets), "runs": len(runs), "not_reached": missed})

    try:
        drive()
    except KeyboardInterrupt as exc:  # Ctrl-C (or SIGTERM raised as one): stop, confirm the valves, log it
        why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__  # Terminated: SIGTERM
        exc.valves_closed = stop("interrupted", f"interrupted ({why})").valves_closed
        raise
    except _LogFailed as exc:
        raise stop("log", str(exc)) from exc.__cause__
    return PathResult(
        records=records,
        final_error_mm=np.asarray(final),
        true_error_mm=np.asarray(true_final),
        compute_ms=np.asarray(first_ms),
        compute_cpu_ms=np.asarray(first_cpu),
        correction_compute_ms=np.asarray(corr_ms),
        runs=runs,
        lengths_mm=belief,
    )


def jsonl_writer(path) -> tuple[Callable[[dict], None], Callable[[], None]]:
    """A log function that appends each record as one JSON line to ``path``, and its close function.

    Non-finite numbers (NaN, ±inf) are written as ``null``.
    """
    f = open(path, "w", encoding="utf-8")  # noqa: SIM115 - closed by the returned function

    def write(rec: dict) -> None:
        f.write(json.dumps(_finite(rec), allow_nan=False, default=_jsonable) + "\n")
        f.flush()

    return write, f.close


def _finite(x):
    """``x`` with every non-finite float (NaN, ±inf) as None: JSON has no NaN (a lost true tip, a failed solve)."""
    if isinstance(x, float):
        return x if x == x and abs(x) != float("inf") else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (np.floating, np.ndarray)):
        return _finite(x.tolist())
    return x


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
