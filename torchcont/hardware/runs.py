"""Running a schedule on the device: upload, execute, follow, recover from resets, move to the start.

:class:`ScheduleRunner` is the part of :class:`~torchcont.hardware.driver.Device` that checks a
:class:`~torchcont.actuation.Schedule` against the device's limits, uploads it in chunks, executes it,
follows it with STATUS polls, re-syncs after a device reset (resuming where the device's progress
journal says, nothing run twice) and, with ``move_to_start``, first drives the airbags to the
schedule's start. :func:`dry_run` checks a schedule against the wire format without a port.
"""

from __future__ import annotations

import dataclasses
import secrets
import sys
import time

from . import protocol as P
from .errors import DeviceError, DeviceFault, DeviceReset, ResyncError, WatchdogTripped
from .protocol import DeviceState, WireStep
from .session import AckRecord

MOVE_PASSES = 3  # moves towards a schedule's start before giving up (each corrects the last one's error)


@dataclasses.dataclass(frozen=True)
class RunResult:
    """The outcome of :meth:`Device.run`.

    Attributes:
        run_id: the run identifier sent to the device.
        n_steps, steps_done: steps in the schedule / completed on the device.
        resyncs: device resets recovered from. retries: requests sent more than once (sum of extra tries).
        seconds: wall time of the call (the move to the start included), s.
        acks: every answered request, in order.
        final_status: the last STATUS_REPLY.
        move_steps: steps run first to bring the airbags to the schedule's start (``move_to_start``).
    """

    run_id: int
    n_steps: int
    steps_done: int
    resyncs: int
    retries: int
    seconds: float
    acks: tuple[AckRecord, ...]
    final_status: P.StatusReply | None
    move_steps: int = 0


def dry_run(schedule, max_payload: int = P.MAX_PAYLOAD) -> str:
    """Validate ``schedule`` against the wire format and describe what would be sent; no port needed.

    Raises:
        ValueError: if the schedule does not fit the protocol (more than 32 airbags, more than 65535
            steps, a step with a field too wide such as settle_ms > 65535 ms, a step too big); names the step.

    Example:
        >>> from torchcont.actuation import Pulse, Schedule, Step
        >>> s = Schedule(30, (Step((Pulse(0, "inflate", 100),)),), (50.0,) * 30)
        >>> dry_run(s).splitlines()[-1]
        'dry run: 1 steps, 1 pulses, 0.10 s of valve time; would send 1 UPLOAD_STEPS frames, 90 bytes in all'
    """
    steps = _wire_steps(schedule)
    chunks = P.chunk_steps(steps, max_payload)
    msgs: list[P.Message] = [P.UploadBegin(1, len(steps)), *chunks, P.UploadCommit(P.steps_crc(steps)), P.Execute(1, 0)]
    n_bytes = sum(len(P.encode(m, 0)) for m in msgs)
    return (
        f"{schedule.table()}\n"
        f"dry run: {len(steps)} steps, {schedule.n_pulses} pulses, {schedule.total_ms / 1000:.2f} s of valve time; "
        f"would send {len(chunks)} UPLOAD_STEPS frames, {n_bytes} bytes in all"
    )


def _wire_steps(schedule) -> list[WireStep]:
    """The schedule's step records; ``ValueError`` naming the step if one does not fit the wire format."""
    if schedule.n_airbags > P.MAX_AIRBAGS:
        raise ValueError(
            f"the protocol addresses at most {P.MAX_AIRBAGS} airbags, the schedule has {schedule.n_airbags}"
        )
    n_max = P.field_max(P.UploadBegin, "n_steps")
    if len(schedule.steps) > n_max:
        raise ValueError(f"the protocol carries at most {n_max} steps, the schedule has {len(schedule.steps)}")
    steps = []
    for k, s in enumerate(schedule.steps):
        try:
            steps.append(P.check_step(WireStep.from_step(s)))
        except ValueError as exc:
            raise ValueError(f"step {k}: {exc}") from None
    return steps


class ScheduleRunner:
    """Schedules on a :class:`~torchcont.hardware.session.Session`: check, upload, execute, run, plan a move.

    Uses the session's requests (``_request``, ``status``, ``hello``, ``configure``, ``stop``) and state
    (``info``, ``url``, ``acks``, ``retries_total``, ``poll_s``, ``_config``, ``_port``).
    """

    def check(self, schedule) -> None:
        """Raise ``ValueError`` if ``schedule`` breaks the device's or the wire format's limits.

        Everything an upload could fail on is checked here, before anything is sent: airbag count,
        steps, valves at once, pulse times, field widths (settle_ms ≤ 65535 ms...), each step's
        record fitting the device's payload. The message names the step.
        """
        info = self.info
        if info is None:
            raise DeviceError(f"device {self.url} is not open (use `with Device(url) as dev:`)")
        P.chunk_steps(_wire_steps(schedule), info.max_payload)
        if schedule.n_airbags > info.n_airbags:
            raise ValueError(f"schedule drives {schedule.n_airbags} airbags, the device has {info.n_airbags}")
        if len(schedule.steps) > info.max_steps:
            raise ValueError(f"schedule has {len(schedule.steps)} steps, the device holds {info.max_steps}")
        for k, s in enumerate(schedule.steps):
            if len(s.pulses) > info.max_open_valves:
                raise ValueError(f"step {k}: {len(s.pulses)} valves at once, the device allows {info.max_open_valves}")
            for p in s.pulses:
                if not info.min_pulse_ms <= p.open_ms <= info.max_pulse_ms:
                    raise ValueError(
                        f"step {k}: pulse of {p.open_ms} ms on airbag {p.airbag}, the device takes "
                        f"[{info.min_pulse_ms}, {info.max_pulse_ms}] ms"
                    )

    def upload(self, schedule, run_id: int) -> None:
        """UPLOAD_BEGIN, UPLOAD_STEPS in chunks, UPLOAD_COMMIT (the device checks the CRC of all steps)."""
        self.check(schedule)
        steps = [WireStep.from_step(s) for s in schedule.steps]
        self._request(P.UploadBegin(run_id, len(steps)))
        for chunk in P.chunk_steps(steps, self.info.max_payload):
            self._request(chunk)
        self._request(P.UploadCommit(P.steps_crc(steps)))

    def execute(self, run_id: int, from_step: int = 0) -> None:
        """EXECUTE the committed schedule from ``from_step`` (the device refuses steps it already ran)."""
        self.stop_acked = None  # valves may open from here on: a STOP before this no longer counts
        self._request(P.Execute(run_id, from_step))

    def run(
        self,
        schedule,
        progress: bool = True,
        run_id: int | None = None,
        max_resyncs: int = 5,
        start_tolerance_mm: float | None = 1.0,
        move_to_start: bool = False,
        timing=None,
    ) -> RunResult:
        """Upload and execute ``schedule``, following it to the end with a progress bar.

        Device resets are recovered from (re-upload, resume where the device's journal says, nothing run
        twice). On any error or interrupt the device is sent STOP before the exception propagates.

        Args:
            schedule: a :class:`torchcont.actuation.Schedule`.
            progress: show a tqdm progress bar (stderr).
            run_id: run identifier, 1 … 2³² − 1 (default: random).
            max_resyncs: device resets to recover from before giving up.
            start_tolerance_mm: if the device senses airbag lengths, check before the upload that they
                are within this (mm) of ``schedule.initial_lengths_mm``; ``None`` skips the check.
            move_to_start: when they are not, first run a move from the sensed lengths to the
                schedule's start (planned with ``timing``; up to 3 passes, each correcting what the
                last one missed) instead of refusing. Without length sensing nothing is known, nothing moves.
            timing: the :class:`torchcont.actuation.TimingModel` that plans the move (default: its placeholders).

        Raises:
            ValueError: the schedule breaks the device's limits or does not start where the airbags are
                (without ``move_to_start``), or ``run_id`` is not in [1, 2³² − 1] (checked before
                anything is sent).
            NotOwner: another session holds the device. WatchdogTripped: the device's watchdog tripped.
            DeviceFault: the device reports a fault state.
            NakError, NoAnswer, ResyncError, DeviceError: the device refused, went silent, lost its state,
                or the move did not reach the start.
        """
        from tqdm.auto import tqdm

        if self.info is None:
            raise DeviceError(f"device {self.url} is not open (use `with Device(url) as dev:`)")
        self.check(schedule)
        if run_id is None:
            run_id = secrets.randbits(32) or 1
        run_id = P.check_int("run_id", run_id, 1, P.field_max(P.UploadBegin, "run_id"))
        check_start = start_tolerance_mm is not None and bool(self.info.flags & P.CAP_LENGTHS_SENSED)
        n = len(schedule.steps)
        durations = [s.duration_ms for s in schedule.steps]
        t_start, acks_before, retries_before = time.monotonic(), len(self.acks), self.retries_total
        prog = {"done": 0, "moved": 0, "move_resyncs": 0}
        resyncs, from_step = 0, 0
        upload_needed, execute_sent, finished = True, False, False
        bar = tqdm(total=n, unit="step", desc="schedule", disable=not progress, file=sys.stderr, leave=False)
        st = None
        resync_pending = False
        try:
            while True:
                try:
                    if resync_pending:
                        from_step = self._resync(run_id, n, prog["done"], execute_sent)
                        resync_pending, upload_needed = False, True
                    if check_start:  # in the loop: a reset while idle is recovered from like any other
                        self._reach_start(schedule, start_tolerance_mm, move_to_start, timing, progress, prog)
                        check_start = False
                    if upload_needed:
                        self.upload(schedule, run_id)
                        upload_needed = False
                    if from_step is not None:
                        execute_sent = True
                        self.execute(run_id, from_step)
                        from_step = None
                    st = self._follow(run_id, n, durations, bar, prog)
                    finished = True
                    break
                except DeviceReset:
                    resyncs += 1
                    if resyncs > max_resyncs:
                        raise ResyncError(
                            f"device {self.url} reset {resyncs} times during the run; giving up"
                        ) from None
                    resync_pending = True
        finally:
            bar.close()
            if not finished and self._port is not None:
                try:
                    self.stop()
                except DeviceError:
                    pass
        return RunResult(
            run_id=run_id,
            n_steps=n,
            steps_done=prog["done"],
            resyncs=resyncs + prog["move_resyncs"],
            retries=self.retries_total - retries_before,
            seconds=time.monotonic() - t_start,
            acks=tuple(self.acks[acks_before:]),
            final_status=st,
            move_steps=prog["moved"],
        )

    def _reach_start(self, schedule, tolerance_mm: float, move: bool, timing, progress: bool, prog: dict) -> None:
        """Check the sensed lengths against the schedule's start; move there first if ``move`` (see :meth:`run`)."""
        start = schedule.initial_lengths_mm
        for attempt in range(MOVE_PASSES + 1):
            now = self.status().lengths_mm
            off = [(abs(a - b), k) for k, (a, b) in enumerate(zip(now, start, strict=False))]
            worst, k = max(off, key=lambda t: t[0], default=(0.0, 0))  # the first worst airbag
            if worst <= tolerance_mm:
                return
            where = f"airbag {k} is at {now[k]:.2f} mm, the schedule starts it at {start[k]:.2f} mm"
            if not move:
                raise ValueError(f"{where} (tolerance {tolerance_mm} mm)")
            if attempt == MOVE_PASSES:
                raise DeviceError(
                    f"{where} after {MOVE_PASSES} moves towards it (tolerance {tolerance_mm} mm): "
                    "does the timing model match the airbags?"
                )
            plan = self.plan_move(now[: len(start)], start, timing)
            if not plan.steps:  # every remaining error is below the shortest pulse
                raise DeviceError(f"{where}, a difference below the device's shortest pulse: cannot move there")
            result = self.run(plan, progress=progress, start_tolerance_mm=None)
            prog["moved"] += result.steps_done
            prog["move_resyncs"] += result.resyncs

    def plan_move(self, from_mm, to_mm, timing=None):
        """A :class:`~torchcont.actuation.Schedule` from ``from_mm`` to ``to_mm`` within this device's limits.

        Args:
            from_mm, to_mm: airbag lengths (n_airbags values each), mm; ``from_mm`` is clipped into
                the timing model's stroke (a sensor may read a hair outside it).
            timing: :class:`~torchcont.actuation.TimingModel` (default: its placeholders).

        Raises:
            ValueError: ``to_mm`` outside the stroke, or the two of different lengths.
        """
        import numpy as np

        from ..actuation.planning import build_schedule
        from ..actuation.schedule import ScheduleLimits
        from ..actuation.timing import TimingModel

        info = self.info
        if info is None:
            raise DeviceError(f"device {self.url} is not open (use `with Device(url) as dev:`)")
        timing = TimingModel() if timing is None else timing
        if len(from_mm) != len(to_mm):
            raise ValueError(f"from_mm and to_mm must be as long, got {len(from_mm)} and {len(to_mm)} lengths")
        limits = ScheduleLimits(
            max_open_valves=info.max_open_valves,
            min_pulse_ms=info.min_pulse_ms,
            max_pulse_ms=info.max_pulse_ms,
            min_length_mm=timing.min_length,
            max_length_mm=timing.max_length,
        )
        here = np.clip(np.asarray(from_mm, dtype=float), timing.min_length, timing.max_length)
        path = np.stack([here, np.asarray(to_mm, dtype=float)])
        return build_schedule(path, timing, limits, metadata={"purpose": "move to the start of the next schedule"})

    def _resync(self, run_id: int, n: int, done: int, execute_sent: bool) -> int:
        """After a device reset: HELLO, CONFIG, read the journal; the step to resume from."""
        self.hello()
        wd, act, vent = self._config
        if any(v is not None for v in (wd, act, vent)):
            self._configure(wd, act, vent)
        st = self.status()
        if st.progress_run_id == run_id:
            if st.next_step < done:
                raise ResyncError(
                    f"device journal says step {st.next_step} after reset {st.boot_counter}, "
                    f"but step {done - 1} was already reported done"
                )
            return st.next_step
        if execute_sent:
            raise ResyncError(
                f"device {self.url} reset (boot {st.boot_counter}) and lost its progress journal; "
                f"{done} of {n} steps are known done, the airbag state is unknown: re-plan from measured lengths"
            )
        return 0

    def _follow(self, run_id: int, n: int, durations: list[int], bar, prog: dict) -> P.StatusReply:
        """Poll STATUS until the run is done; ``prog["done"]`` and the bar follow the device's journal."""
        last_change, last_step = time.monotonic(), -1
        while True:
            st = self.status()
            if st.progress_run_id == run_id and st.next_step > prog["done"]:
                bar.update(st.next_step - prog["done"])
                prog["done"] = st.next_step
            if P.is_fault(st.state):
                raise DeviceFault(
                    f"device fault at step {st.next_step}: {P.state_name(st.state)} (the device closes every valve "
                    "on a fault and refuses to run until it is reset)",
                    st.state,
                )
            state = DeviceState(st.state)
            if st.progress_run_id == run_id and st.next_step == n and state in (DeviceState.DONE, DeviceState.READY):
                return st
            if state == DeviceState.WATCHDOG:
                raise WatchdogTripped(
                    f"device watchdog tripped at step {st.next_step} (nothing from this host reached it for "
                    f"{self.info.watchdog_ms} ms)"
                )
            if state != DeviceState.RUNNING:
                raise DeviceError(f"device stopped running at step {st.next_step} (state {state.name.lower()})")
            if st.next_step != last_step:
                last_change, last_step = time.monotonic(), st.next_step
            stall = 5.0 + 2.0 * durations[min(st.next_step, n - 1)] / 1000.0
            if time.monotonic() - last_change > stall:
                raise DeviceError(f"no progress from step {st.next_step} for {stall:.1f} s")
            time.sleep(self.poll_s)
