"""The simulated STM32's firmware: a transport-free state machine speaking ``docs/protocol.md``.

:class:`Firmware` holds the valves, the schedule buffer and the execution engine (events at the exact
pulse ends, so simulated lengths do not depend on thread timing), the progress journal and the owning
session kept across resets (backup SRAM on the STM32), the boot counter, the session lease, the
watchdog, STOP and device faults. It is fed decoded frames and answers wire bytes;
:class:`~torchcont.hardware.simulator.SimulatedDevice` serves it on a socket or a pty.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time

from . import protocol as P
from .faults import FAULT_CODE, Faults
from .pneumatics import AirbagModel
from .protocol import DeviceState, MsgType, NakReason, Valve, WatchdogAction, WirePulse, WireStep

FIRMWARE_VERSION = (2, 0, 0)


# -- configuration --------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class DeviceConfig:
    """What the simulated firmware reports in HELLO_REPLY and enforces.

    Attributes:
        n_airbags: airbags (≤ 32); max_open_valves, min_pulse_ms, max_pulse_ms: the relay limits.
        max_steps: schedule buffer size, steps. max_payload: largest payload accepted, bytes.
        watchdog_ms, watchdog_action, vent_ms: watchdog defaults (CONFIG changes them).
        heartbeat_ms: the heartbeat period the device recommends (0: none; the host picks its own).
        initial_lengths_mm: airbag lengths at power-on, mm (default: all at the stroke minimum, 35 mm, as
            after a VENT). ``torchcont hw simulate`` powers on at the nominal 67.5 mm instead, where
            planned schedules start, or at a schedule's ``initial_lengths_mm`` (``--schedule``).
        sense_lengths: report lengths in STATUS_REPLY (the prototype has no length sensors; the simulator
            knows them).
        boot_counter: the boot counter before the first boot.
        boot_s: wall seconds the device is deaf after a reset.

    Raises:
        ValueError: a value its HELLO_REPLY or CONFIG field cannot carry or the protocol forbids
            (watchdog_ms outside 50 … 60000, vent_ms outside [min_pulse_ms, max_pulse_ms], ...).
    """

    n_airbags: int = 30
    max_open_valves: int = 6
    min_pulse_ms: int = 20
    max_pulse_ms: int = 20_000
    max_steps: int = 4096
    max_payload: int = P.MAX_PAYLOAD
    watchdog_ms: int = 1000
    watchdog_action: WatchdogAction = WatchdogAction.HOLD
    vent_ms: int = 3000
    heartbeat_ms: int = 200
    initial_lengths_mm: tuple[float, ...] | None = None
    sense_lengths: bool = True
    boot_counter: int = 0
    boot_s: float = 0.05

    def __post_init__(self) -> None:
        """Check every value against the HELLO_REPLY / CONFIG fields it is sent in (``ValueError``)."""
        if not 1 <= self.n_airbags <= P.MAX_AIRBAGS:
            raise ValueError(f"n_airbags must be in [1, {P.MAX_AIRBAGS}], got {self.n_airbags}")
        hello = P.HelloReply
        P.check_int("max_open_valves", self.max_open_valves, 1, P.field_max(hello, "max_open_valves"))
        P.check_int("min_pulse_ms", self.min_pulse_ms, 1, P.field_max(hello, "min_pulse_ms"), "ms")
        P.check_int("max_pulse_ms", self.max_pulse_ms, self.min_pulse_ms, P.field_max(hello, "max_pulse_ms"), "ms")
        P.check_int("max_steps", self.max_steps, 1, P.field_max(hello, "max_steps"))
        P.check_int("max_payload", self.max_payload, P.OVERHEAD, P.MAX_PAYLOAD)
        P.check_watchdog_ms(self.watchdog_ms)
        object.__setattr__(self, "watchdog_action", P.watchdog_action(self.watchdog_action))
        P.check_int("vent_ms", self.vent_ms, self.min_pulse_ms, self.max_pulse_ms, "ms")
        P.check_int("heartbeat_ms", self.heartbeat_ms, 0, P.field_max(hello, "heartbeat_ms"), "ms")
        P.check_int("boot_counter", self.boot_counter, 0, P.field_max(hello, "boot_counter"))
        if self.initial_lengths_mm is not None and len(self.initial_lengths_mm) != self.n_airbags:
            raise ValueError(
                f"initial_lengths_mm must have {self.n_airbags} values, got {len(self.initial_lengths_mm)}"
            )


# -- firmware -------------------------------------------------------------------------------------
@dataclasses.dataclass
class StepRecord:
    """One execution of (part of) a step, as the simulated firmware saw it.

    Attributes:
        run_id, step: which step of which run.
        boot: the boot counter while it ran.
        start_ms, end_ms: step-elapsed time at which this execution started and ended, ms.
        completed: True if the step ran to its end; False if a STOP, the watchdog or a reset cut it.
        lengths_mm: airbag lengths when the step completed, mm (``None`` if it did not).
    """

    run_id: int
    step: int
    boot: int
    start_ms: float
    end_ms: float = 0.0
    completed: bool = False
    lengths_mm: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True)
class WatchdogTrip:
    """A watchdog event: wall time of the owner's last valid frame and of the trip, seconds (monotonic)."""

    last_rx: float
    at: float
    action: WatchdogAction
    during_run: bool = True  # a schedule was running (only then does VENT vent)

    @property
    def silence_s(self) -> float:
        return self.at - self.last_rx


class Firmware:
    """The simulated lower computer's logic (transport-free, not thread-safe: the server holds a lock).

    Args:
        config: limits and defaults.
        airbag_model: ``length_after(length_mm, action, ms)``; default :class:`AirbagModel`.
        time_scale: physics runs this many times faster than the wall clock.
        faults: only ``reboot_at`` is used here (the link faults live in :class:`SimulatedDevice`).
        now: wall time of power-on, s (``time.monotonic()``).
        tracker: a tip tracker answering TRACKER (``sample(firmware, now_ms, markers) -> TrackerReply``,
            e.g. :class:`torchcont.hardware.plant.SimulatedTracker`); None: TRACKER is NAK UNKNOWN_TYPE.

    An airbag model with ``opening(airbag)`` (e.g. :class:`torchcont.hardware.plant.PlantAirbags`) is
    asked for a token at each valve opening and answers ``length_after(length, action, ms, airbag, token)``:
    airbags that differ from each other and from one opening to the next.
    """

    def __init__(
        self,
        config: DeviceConfig | None = None,
        airbag_model=None,
        time_scale: float = 1.0,
        faults: Faults | None = None,
        now: float | None = None,
        tracker=None,
    ):
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be a finite number > 0, got {time_scale}")
        self.config = config or DeviceConfig()
        self.model = airbag_model if airbag_model is not None else AirbagModel()
        self.tracker = tracker
        self._tokens = hasattr(self.model, "opening")
        self.time_scale = float(time_scale)
        self.t0 = time.monotonic() if now is None else now
        c = self.config
        lo = getattr(self.model, "min_mm", getattr(self.model, "min_length", 35.0))
        self.lengths = list(c.initial_lengths_mm) if c.initial_lengths_mm is not None else [float(lo)] * c.n_airbags
        self.phys_ms = 0.0
        self.boot_counter = c.boot_counter
        self.journal = [0, 0, 0.0]  # retained across resets: run_id, next_step, step_elapsed_ms
        self.owner = 0  # the session holding the device; retained across resets like the journal
        self.reboots_pending = list(faults.reboot_at) if faults else []
        self.reboots_on = list(faults.reboot_on) if faults else []  # request types that reset the device
        self.faults_pending = list(faults.fault_at) if faults else []
        # records for tests
        self.executed: list[StepRecord] = []
        self.open_ms: collections.Counter = collections.Counter()  # (run_id, step, airbag, valve) -> ms
        self.watchdog_trips: list[WatchdogTrip] = []
        self.stop_acks: list[tuple[tuple[float, ...], bool]] = []  # (lengths, all valves closed) at each STOP ACK
        self.requests: collections.Counter = collections.Counter()  # processed (not cached) requests by type
        self.stale: collections.Counter = collections.Counter()  # the holder's requests refused as older (§6)
        self.refused: collections.Counter = collections.Counter()  # NOT_OWNER refusals by request type
        self.heartbeats = 0  # HEARTBEATs from the owner
        # (physics ms, lengths) whenever the lengths moved: what a tracker with a latency sees
        self.history: collections.deque[tuple[float, tuple[float, ...]]] = collections.deque(maxlen=4096)
        self.history.append((0.0, tuple(self.lengths)))
        self.boots: list[float] = []
        self._boot(now=self.t0, first=True)

    # -- reset ----------------------------------------------------------------------------------
    def _boot(self, now: float, first: bool = False) -> None:
        c = self.config
        if not first:
            self.boot_counter += 1
        self.boots.append(now)
        self.open: dict[int, Valve] = {}
        self._pulse: dict[int, list[float]] = {}  # airbag -> [length when the valve opened, ms open so far]
        self.state = DeviceState.IDLE
        self.program: list[WireStep] | None = None
        self.kind: str | None = None  # "schedule" or "vent"
        self.cur = 0
        self.elapsed = 0.0
        self.record: StepRecord | None = None
        self.upload: list[WireStep] = []
        self.upload_run_id = 0
        self.upload_n = 0
        self.committed = False
        self.armed = False
        self.tripped = False
        self.rebooted = not first
        self.watchdog_ms = c.watchdog_ms
        self.watchdog_action = WatchdogAction(c.watchdog_action)
        self.vent_ms = c.vent_ms
        self.last_rx = now  # the owner's last good frame (feeds the watchdog and the lease); the lease restarts at boot
        self.cache: tuple[int, bytes, bytes] | None = None  # the owner's last request: seq, frame, reply wire bytes
        self.error_count = 0
        self.last_error = 0
        self.deaf_until = now + (0.0 if first else c.boot_s)

    def reset(self, now: float) -> None:
        """A reset (watchdog reset, brown-out): valves close, RAM is lost, the journal survives."""
        self.advance(now)
        self._reset_now(now)

    def _reset_now(self, now: float) -> None:
        self._abort()
        self._boot(now)

    def power_cycle(self, now: float) -> None:
        """Power loss: like :meth:`reset`, and the progress journal and the owning session are lost too."""
        self.reset(now)
        self.journal = [0, 0, 0.0]
        self.owner = 0

    def fault(self, now: float, code: int = FAULT_CODE) -> None:
        """A device fault (over-pressure, a relay driver): valves closed, run aborted, state ``code`` until a reset."""
        self.advance(now)
        self._fault_now(code)

    def _fault_now(self, code: int = FAULT_CODE) -> None:
        if not P.FAULT_MIN <= code <= P.U8_MAX:
            raise ValueError(f"a fault code must be in [{P.FAULT_MIN}, 255], got {code}")
        self._abort()
        self.state = code

    # -- physics --------------------------------------------------------------------------------
    def physics_ms(self, now: float) -> float:
        return (now - self.t0) * 1000.0 * self.time_scale

    def advance(self, now: float) -> None:
        """Run valves and airbags up to wall time ``now``, event by event (pulse ends are exact)."""
        target = self.physics_ms(now)
        while self.phys_ms < target:
            dt = target - self.phys_ms
            event = None
            if self.kind is not None:
                step = self.program[self.cur]
                ends = [p.open_ms for p in step.pulses if p.open_ms > self.elapsed] + [step.duration_ms]
                if self.kind == "schedule":
                    pending = self.reboots_pending + self.faults_pending
                    ends += [e for s, e in pending if s == self.cur and e >= self.elapsed]
                event = min(ends)
                dt = min(dt, event - self.elapsed)
            self._flow(dt)
            self.phys_ms += dt
            if event is not None and self.elapsed + dt >= event - 1e-9:
                self.elapsed = float(event)
                if self._events(now):
                    self.phys_ms = target  # reset: nothing more happens in this call
            else:
                self.elapsed += dt

    def _flow(self, dt: float) -> None:
        if dt <= 0:
            return
        for a, v in self.open.items():
            pulse = self._pulse[a]
            pulse[1] += dt  # from the valve's opening: exact for models with a dead time too
            if self._tokens:
                self.lengths[a] = float(self.model.length_after(pulse[0], v.action, pulse[1], a, pulse[2]))
            else:
                self.lengths[a] = float(self.model.length_after(pulse[0], v.action, pulse[1]))
            if self.kind == "schedule":
                self.open_ms[(self.journal[0], self.cur, a, int(v))] += dt
        if self.open:
            self.history.append((self.phys_ms + dt, tuple(self.lengths)))
        if self.kind == "schedule":
            self.journal[2] = self.elapsed + dt

    def _events(self, now: float) -> bool:
        """Handle what happens at ``self.elapsed`` in the current step; True if the device reset."""
        while self.kind is not None:
            if self.kind == "schedule":
                hit = [r for r in self.reboots_pending if r[0] == self.cur and abs(r[1] - self.elapsed) < 1e-9]
                if hit:
                    self.reboots_pending.remove(hit[0])
                    self._reset_now(min(now, self.t0 + self.phys_ms / (1000.0 * self.time_scale)))
                    return True
                hit = [r for r in self.faults_pending if r[0] == self.cur and abs(r[1] - self.elapsed) < 1e-9]
                if hit:
                    self.faults_pending.remove(hit[0])
                    self._fault_now()
                    return False
            step = self.program[self.cur]
            for p in step.pulses:
                if p.open_ms <= self.elapsed:
                    self.open.pop(p.airbag, None)
                    self._pulse.pop(p.airbag, None)
            if self.elapsed < step.duration_ms:
                return False
            if self.kind == "schedule":
                self.record.end_ms, self.record.completed = self.elapsed, True
                self.record.lengths_mm = tuple(self.lengths)
                self.journal[1], self.journal[2] = self.cur + 1, 0.0
            self.cur += 1
            if self.cur == len(self.program):
                self.kind, self.program, self.record = None, None, None
                if self.state == DeviceState.RUNNING:
                    self.state = DeviceState.DONE
                return False
            self._start_step(0.0)
        return False

    def _start_step(self, elapsed: float) -> None:
        self.elapsed = float(elapsed)
        if self.kind == "schedule":
            self.record = StepRecord(self.journal[0], self.cur, self.boot_counter, self.elapsed)
            self.executed.append(self.record)
        for p in self.program[self.cur].pulses:
            if p.open_ms > self.elapsed:
                self.open[p.airbag] = Valve(p.valve)
                token = self.model.opening(p.airbag) if self._tokens else None
                self._pulse[p.airbag] = [self.lengths[p.airbag], 0.0, token]

    def _start(self, program: list[WireStep], kind: str, first: int, elapsed: float) -> None:
        self.program, self.kind, self.cur = program, kind, first
        if first >= len(program):
            self.kind, self.program = None, None
            return
        self._start_step(elapsed)

    def _abort(self) -> None:
        if self.record is not None and not self.record.completed:
            self.record.end_ms = self.elapsed
        self.open.clear()
        self._pulse.clear()
        self.kind, self.program, self.record = None, None, None

    # -- watchdog -------------------------------------------------------------------------------
    def watchdog_deadline(self) -> float | None:
        if self.armed and not self.tripped:
            return self.last_rx + self.watchdog_ms / 1000.0
        return None

    def tick(self, now: float) -> None:
        """Advance physics and check the watchdog at wall time ``now``."""
        self.advance(now)
        self._check_watchdog(now)

    def _check_watchdog(self, now: float) -> None:
        deadline = self.watchdog_deadline()
        if deadline is not None and now > deadline:
            self._trip(now)

    def _trip(self, now: float) -> None:
        running = self.kind == "schedule"
        self._abort()  # every valve closed (inflate valves first on the real board)
        self.tripped = True
        if not P.is_fault(int(self.state)):
            self.state = DeviceState.WATCHDOG
        self.watchdog_trips.append(WatchdogTrip(self.last_rx, now, self.watchdog_action, running))
        # VENT only when the trip cut a running schedule: a robot at rest (a finished, stopped or
        # never started schedule) keeps its shape
        if self.watchdog_action == WatchdogAction.VENT and running:
            g = self.config.max_open_valves
            groups = [range(a, min(a + g, self.config.n_airbags)) for a in range(0, self.config.n_airbags, g)]
            program = [WireStep(tuple(WirePulse(a, Valve.DEFLATE, self.vent_ms) for a in grp)) for grp in groups]
            self._start(program, "vent", 0, 0.0)

    # -- protocol -------------------------------------------------------------------------------
    def leased(self, now: float) -> bool:
        """Whether the owner's lease runs at ``now``: up to and including ``watchdog_ms`` past its last frame.

        The same comparison as the watchdog's (it trips only when ``now`` is past that instant), so the
        lease lapses exactly when the watchdog trips, never an instant before.
        """
        return self.owner != 0 and now <= self.last_rx + self.watchdog_ms / 1000.0

    def lease_left_ms(self, now: float) -> float:
        """How long the owner's lease still runs, ms (0: no owner or lapsed): ``watchdog_ms`` past its last frame."""
        if not self.leased(now):
            return 0.0
        return max(0.0, self.last_rx + self.watchdog_ms / 1000.0 - now) * 1000.0

    def _not_owner_detail(self, now: float) -> int:
        """NAK NOT_OWNER's detail: the ms left of the lease, at least 1 while it runs (0 would read as lapsed)."""
        return min(max(1, math.ceil(round(self.lease_left_ms(now), 6))), P.U16_MAX)

    def handle(self, item: P.Frame | P.ProtocolError, now: float) -> bytes | None:
        """Answer one received frame (or framing error) at wall time ``now``; the reply's wire bytes."""
        self.advance(now)
        if now < self.deaf_until:  # booting
            return None
        if isinstance(item, P.ProtocolError):
            self.error_count += 1
            self.last_error = int(item.reason)
            if item.reason == NakReason.BAD_CRC and item.seq is not None:  # advisory: retransmit now
                return self._nak_wire(item.type or 0, NakReason.BAD_CRC, 0, item.seq, item.session or 0)
            return None
        frame = item
        session = frame.session
        is_owner = session != 0 and session == self.owner
        if is_owner:
            self.last_rx = now  # any good frame from the owner feeds the watchdog and renews the lease
        else:
            self._check_watchdog(now)  # a trip that is due comes before another session's claim
        try:
            msg = P.parse(frame)
        except P.ProtocolError as exc:
            detail = P.PROTOCOL_VERSION if exc.reason == NakReason.BAD_VERSION else 0
            return P.encode(self._nak(frame.type, exc.reason, detail), frame.seq, session)
        t = msg.TYPE
        if t >= 0x80:
            return P.encode(self._nak(t, NakReason.UNKNOWN_TYPE), frame.seq, session)
        if isinstance(msg, P.Heartbeat):  # never answered or cached; another session's feeds nothing
            self.heartbeats += is_owner
            return None
        # a frame from another session is refused unless it only reads (STATUS), claims a free device
        # (HELLO), or stops one nobody holds; it feeds nothing and never touches the owner's cache
        leased = self.leased(now)
        allowed = isinstance(msg, (P.Hello, P.Status, P.Tracker)) or (isinstance(msg, P.Stop) and not leased)
        if not is_owner and not allowed:
            self.refused[t.name] += 1
            return P.encode(self._nak(t, NakReason.NOT_OWNER, self._not_owner_detail(now)), frame.seq, session)
        raw = frame.pack()
        if is_owner and self.cache is not None and frame.seq == self.cache[0] and t != MsgType.HELLO:
            if raw == self.cache[1]:
                return self.cache[2]  # a retransmission: same answer, nothing done twice
            return self._nak_wire(t, NakReason.SEQUENCE, self.cache[0], frame.seq, session)
        stale = self.cache is not None and frame.seq != self.cache[0] and not P.seq_newer(frame.seq, self.cache[0])
        if is_owner and stale:
            # older than the last request acted on: a delayed duplicate the link reordered; never act on it
            self.stale[t.name] += 1
            return self._nak_wire(t, NakReason.SEQUENCE, self.cache[0], frame.seq, session)
        if self.reboots_on and t.name in self.reboots_on:  # injected: the device resets as this request arrives
            self.reboots_on.remove(t.name)
            self._reset_now(now)
            return None
        boot = self.boot_counter
        reply = self._dispatch(msg, now, session)
        if self.boot_counter != boot:  # the device reset while acting on the request: no answer
            return None
        wire = P.encode(reply, frame.seq, session)
        if session != 0 and session == self.owner:
            self.cache = (frame.seq, raw, wire)
        return wire

    def _nak(self, type_: int, reason: NakReason, detail: int = 0) -> P.Nak:
        self.last_error = int(reason)
        return P.Nak(type_ & 0xFF, int(reason), detail & 0xFFFF, self.boot_counter)

    def _nak_wire(self, type_: int, reason: NakReason, detail: int, seq: int, session: int) -> bytes:
        return P.encode(self._nak(type_, reason, detail), seq, session)

    def _ack(self, msg: P.Message) -> P.Ack:
        return P.Ack(int(msg.TYPE), self.boot_counter)

    def _dispatch(self, msg: P.Message, now: float, session: int) -> P.Message:
        c = self.config
        t = msg.TYPE
        self.requests[t.name] += 1
        running = self.kind == "schedule"
        drives = isinstance(msg, (P.Config, P.UploadBegin, P.UploadSteps, P.UploadCommit, P.Execute))
        if drives and P.is_fault(int(self.state)):
            return self._nak(t, NakReason.FAULT, int(self.state))
        if drives and self.tripped:
            return self._nak(t, NakReason.WATCHDOG)
        if isinstance(msg, P.Hello):
            if session == 0:
                return self._nak(t, NakReason.OUT_OF_RANGE)  # session 0 cannot hold the device
            if session != self.owner:
                if self.leased(now):
                    self.refused[t.name] += 1
                    return self._nak(t, NakReason.NOT_OWNER, self._not_owner_detail(now))
                self.owner, self.cache = session, None  # a free device (or a lapsed lease): claimed
            self.last_rx = now
            self.armed, self.rebooted = True, False
            if self.tripped:
                self._abort()  # stop venting
                self.tripped = False
                if not P.is_fault(int(self.state)):
                    self.state = DeviceState.READY if self.committed else DeviceState.IDLE
            caps = (P.CAP_LENGTHS_SENSED if c.sense_lengths else 0) | P.CAP_PROGRESS_RETAINED
            caps |= P.CAP_TRACKER if self.tracker is not None else 0
            return P.HelloReply(
                P.PROTOCOL_VERSION,
                *FIRMWARE_VERSION,
                self.boot_counter,
                c.n_airbags,
                c.max_open_valves,
                c.min_pulse_ms,
                c.max_pulse_ms,
                c.max_steps,
                c.max_payload,
                self.watchdog_ms,
                int(self.watchdog_action),
                caps,
                c.heartbeat_ms,
            )
        if isinstance(msg, P.Config):
            if running:
                return self._nak(t, NakReason.BUSY)
            if not P.WATCHDOG_MIN_MS <= msg.watchdog_ms <= P.WATCHDOG_MAX_MS:
                return self._nak(t, NakReason.OUT_OF_RANGE, 0)
            if msg.watchdog_action not in (0, 1):
                return self._nak(t, NakReason.OUT_OF_RANGE, 1)
            if not c.min_pulse_ms <= msg.vent_ms <= c.max_pulse_ms:
                return self._nak(t, NakReason.OUT_OF_RANGE, 2)
            self.watchdog_ms, self.watchdog_action, self.vent_ms = (
                msg.watchdog_ms,
                WatchdogAction(msg.watchdog_action),
                msg.vent_ms,
            )
            return self._ack(msg)
        if isinstance(msg, P.UploadBegin):
            if running:
                return self._nak(t, NakReason.BUSY)
            if msg.run_id == 0 or msg.n_steps > c.max_steps:
                return self._nak(t, NakReason.OUT_OF_RANGE, c.max_steps)
            self.upload, self.upload_run_id, self.upload_n, self.committed = [], msg.run_id, msg.n_steps, False
            self.state = DeviceState.UPLOADING
            return self._ack(msg)
        if isinstance(msg, P.UploadSteps):
            if self.state != DeviceState.UPLOADING:
                return self._nak(t, NakReason.NOT_UPLOADED)
            if msg.first_step != len(self.upload):
                return self._nak(t, NakReason.BAD_OFFSET, len(self.upload))
            if msg.first_step + len(msg.steps) > self.upload_n:
                return self._nak(t, NakReason.OUT_OF_RANGE, self.upload_n)
            for k, s in enumerate(msg.steps):
                if not self._step_ok(s):
                    return self._nak(t, NakReason.OUT_OF_RANGE, msg.first_step + k)
            self.upload.extend(msg.steps)
            return self._ack(msg)
        if isinstance(msg, P.UploadCommit):
            if self.state != DeviceState.UPLOADING or len(self.upload) != self.upload_n:
                return self._nak(t, NakReason.NOT_UPLOADED, len(self.upload))
            if P.steps_crc(self.upload) != msg.steps_crc:
                return self._nak(t, NakReason.BAD_CHECKSUM)
            self.committed, self.state = True, DeviceState.READY
            return self._ack(msg)
        if isinstance(msg, P.Execute):
            if self.tripped:
                return self._nak(t, NakReason.WATCHDOG)
            if running:
                return self._nak(t, NakReason.BUSY)
            if not self.committed or msg.run_id != self.upload_run_id:
                return self._nak(t, NakReason.NOT_UPLOADED)
            if msg.from_step > self.upload_n:
                return self._nak(t, NakReason.OUT_OF_RANGE, self.upload_n)
            elapsed = 0.0
            if self.journal[0] == msg.run_id:
                if msg.from_step < self.journal[1]:
                    return self._nak(t, NakReason.ALREADY_EXECUTED, self.journal[1])
                if msg.from_step > self.journal[1]:
                    return self._nak(t, NakReason.OUT_OF_RANGE, self.journal[1])
                elapsed = self.journal[2]  # finish the interrupted step's pulses, nothing twice
            else:
                self.journal = [msg.run_id, msg.from_step, 0.0]
            self.state = DeviceState.RUNNING
            self._start(self.upload, "schedule", msg.from_step, elapsed)
            if self.kind is None:
                self.state = DeviceState.DONE
            else:
                self._events(now)  # zero-length steps complete at once
            return self._ack(msg)
        if isinstance(msg, P.Status):
            return self.status(session, now)
        if isinstance(msg, P.Tracker):  # read-only, like STATUS; a device without a tracker does not know it
            if self.tracker is None:
                return self._nak(t, NakReason.UNKNOWN_TYPE)
            return self.tracker.sample(self, self.phys_ms, bool(msg.flags & P.TRACKER_MARKERS))
        if isinstance(msg, P.Stop):
            self._abort()  # valves closed before the ACK is built
            if self.state in (DeviceState.RUNNING, DeviceState.WATCHDOG):
                self.state = DeviceState.STOPPED
            if msg.flags & P.STOP_RELEASE and session == self.owner:
                self.armed, self.owner = False, 0  # the session ends: the device is free
            self.stop_acks.append((tuple(self.lengths), not self.open))
            return self._ack(msg)
        return self._nak(t, NakReason.UNKNOWN_TYPE)  # pragma: no cover - every request type is handled

    def _step_ok(self, s: WireStep) -> bool:
        c = self.config
        airbags = [p.airbag for p in s.pulses]
        return (
            len(s.pulses) <= c.max_open_valves
            and len(set(airbags)) == len(airbags)
            and all(p.airbag < c.n_airbags for p in s.pulses)
            and all(p.valve in (Valve.INFLATE, Valve.DEFLATE) for p in s.pulses)
            and all(c.min_pulse_ms <= p.open_ms <= c.max_pulse_ms for p in s.pulses)
        )

    def status(self, session: int = 0, now: float | None = None) -> P.StatusReply:
        """The STATUS_REPLY for ``session`` (its FLAG_OWNER bit) at wall time ``now`` (default: the last event)."""
        owned = self.owner != 0 and (now is None or self.leased(now))
        flags = (
            (P.FLAG_WATCHDOG_ARMED if self.armed else 0)
            | (P.FLAG_LENGTHS_SENSED if self.config.sense_lengths else 0)
            | (P.FLAG_REBOOTED if self.rebooted else 0)
            | (P.FLAG_WATCHDOG_TRIPPED if self.tripped else 0)
            | (P.FLAG_OWNED if owned else 0)
            | (P.FLAG_OWNER if owned and session == self.owner else 0)
        )
        inflate = sum(1 << a for a, v in self.open.items() if v == Valve.INFLATE)
        deflate = sum(1 << a for a, v in self.open.items() if v == Valve.DEFLATE)
        return P.StatusReply(
            int(self.state),
            flags,
            self.boot_counter,
            min(self.error_count, 0xFFFF),
            self.last_error,
            self.upload_run_id,
            self.upload_n,
            len(self.upload),
            self.journal[0],
            self.journal[1],
            min(int(self.journal[2]), 0xFFFFFFFF),
            inflate,
            deflate,
            tuple(self.lengths) if self.config.sense_lengths else (),
        )

    def lengths_at(self, phys_ms: float) -> tuple[float, ...]:
        """The airbag lengths at physics time ``phys_ms`` (the latest recorded at or before it), mm."""
        for t, lengths in reversed(self.history):
            if t <= phys_ms:
                return lengths
        return self.history[0][1]

    # -- for tests ------------------------------------------------------------------------------
    def completed_steps(self, run_id: int) -> list[int]:
        """Indices of the steps of ``run_id`` that ran to their end, in execution order."""
        return [r.step for r in self.executed if r.run_id == run_id and r.completed]

    def pulse_ms(self, run_id: int) -> dict[tuple[int, int, int], float]:
        """Total time each valve of each step of ``run_id`` was open: (step, airbag, valve) → ms."""
        return {(s, a, v): ms for (r, s, a, v), ms in self.open_ms.items() if r == run_id}
