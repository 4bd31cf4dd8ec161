"""Host-side driver for the lower computer: ports, retries, re-sync, heartbeat, running a Schedule.

Ports are opened with ``serial.serial_for_url`` (pyserial, ``pip install "torchcont[hardware]"``),
so a real port (``/dev/rfcomm0``, ``/dev/ttyUSB0``, ``COM5``), ``socket://host:port``, ``loop://`` and
``spy://`` URLs all work. The rules the driver follows are in ``docs/protocol.md``:

* every request is answered exactly once; a request without an answer within ``timeout`` seconds is
  sent again *with the same sequence number* (the device answers a repeat from its cache and does not
  act twice), ``retries`` times, the timeout growing by ``backoff`` each try;
* a lost port (I/O error) is reopened with backoff, ``reconnects`` times;
* every reply carries the device's boot counter; a change means the device reset: the driver
  re-syncs (HELLO, CONFIG, re-upload) and resumes from the step the device's retained progress
  journal names. The device refuses to run a finished step again; if the journal is gone (power loss)
  the driver stops with :class:`ResyncError` instead of guessing;
* the watchdog is fed by STATUS polls during a run and by a heartbeat thread in between;
* leaving the context manager (normally or by an exception) sends STOP: every valve closed.

Example (against the simulator):
    >>> from torchcont.hardware.simulator import AirbagModel, SimulatedDevice, plan_lengths
    >>> sched = plan_lengths(AirbagModel(), [35.0] * 30, [[40.0] * 3 + [35.0] * 27])
    >>> with SimulatedDevice(time_scale=50) as sim, Device(sim.url) as dev:
    ...     result = dev.run(sched, progress=False)
    >>> result.steps_done, result.n_steps
    (1, 1)
"""

from __future__ import annotations

import dataclasses
import secrets
import sys
import threading
import time
from collections.abc import Callable

from . import protocol as P
from .protocol import DeviceState, MsgType, NakReason, WatchdogAction, WireStep


class DeviceError(RuntimeError):
    """The device or the link failed; the message is one line that says what and where."""


class PortError(DeviceError):
    """The port cannot be opened or reopened."""


class NoAnswer(DeviceError):
    """The device did not answer a request after every retry."""


class NakError(DeviceError):
    """The device refused a request; ``nak`` holds the reason and detail."""

    def __init__(self, message: str, nak: P.Nak):
        super().__init__(message)
        self.nak = nak


class ResyncError(DeviceError):
    """After a device reset the run cannot be resumed without risking a step twice."""


class DeviceReset(DeviceError):
    """The device reset since the last HELLO (its boot counter changed); ``hello()`` re-syncs.

    :meth:`Device.run` recovers from it by itself; other commands raise it.
    """

    def __init__(self, url: str, old: int | None, new: int):
        super().__init__(f"device {url} reset (boot counter {old} → {new}); say hello() to re-sync")
        self.boot_counter = new


_RETRANSMIT = object()


def _serial():
    try:
        import serial
    except ImportError:
        raise ImportError('torchcont.hardware needs pyserial: pip install "torchcont[hardware]"') from None
    return serial


@dataclasses.dataclass(frozen=True)
class AckRecord:
    """One answered request.

    Attributes:
        t: seconds since the port was opened.
        seq: sequence number. request, reply: message type names. attempts: tries it took.
        detail: a short description (ACK'd step range, NAK reason...).
    """

    t: float
    seq: int
    request: str
    reply: str
    attempts: int
    detail: str = ""

    def __str__(self) -> str:
        tries = "" if self.attempts == 1 else f" after {self.attempts} tries"
        detail = f"  {self.detail}" if self.detail else ""
        return f"{self.t:8.3f} s  #{self.seq:<5d} {self.request:<13} → {self.reply}{tries}{detail}"


@dataclasses.dataclass(frozen=True)
class RunResult:
    """The outcome of :meth:`Device.run`.

    Attributes:
        run_id: the run identifier sent to the device.
        n_steps, steps_done: steps in the schedule / completed on the device.
        resyncs: device resets recovered from. retries: requests sent more than once (sum of extra tries).
        seconds: wall time of the run, s.
        acks: every answered request, in order.
        final_status: the last STATUS_REPLY.
    """

    run_id: int
    n_steps: int
    steps_done: int
    resyncs: int
    retries: int
    seconds: float
    acks: tuple[AckRecord, ...]
    final_status: P.StatusReply | None


def dry_run(schedule, max_payload: int = P.MAX_PAYLOAD) -> str:
    """Validate ``schedule`` against the wire format and describe what would be sent; no port needed.

    Raises:
        ValueError: if the schedule does not fit the protocol (more than 32 airbags, a step too big).

    Example:
        >>> from torchcont.actuation import Pulse, Schedule, Step
        >>> s = Schedule(30, (Step((Pulse(0, "inflate", 100),)),), (50.0,) * 30)
        >>> dry_run(s).splitlines()[-1]
        'dry run: 1 steps, 1 pulses, 0.10 s of valve time; would send 1 UPLOAD_STEPS frames, 74 bytes in all'
    """
    if schedule.n_airbags > P.MAX_AIRBAGS:
        raise ValueError(
            f"the protocol addresses at most {P.MAX_AIRBAGS} airbags, the schedule has {schedule.n_airbags}"
        )
    steps = [WireStep.from_step(s) for s in schedule.steps]
    chunks = P.chunk_steps(steps, max_payload)
    msgs: list[P.Message] = [P.UploadBegin(1, len(steps)), *chunks, P.UploadCommit(P.steps_crc(steps)), P.Execute(1, 0)]
    n_bytes = sum(len(P.encode(m, 0)) for m in msgs)
    return (
        f"{schedule.table()}\n"
        f"dry run: {len(steps)} steps, {schedule.n_pulses} pulses, {schedule.total_ms / 1000:.2f} s of valve time; "
        f"would send {len(chunks)} UPLOAD_STEPS frames, {n_bytes} bytes in all"
    )


class Device:
    """A client for the lower computer (real STM32 or :class:`~torchcont.hardware.simulator.SimulatedDevice`).

    Args:
        url: a pyserial URL or port name.
        timeout: first reply timeout, s (grows by ``backoff`` each retry, up to ``max_timeout``).
        write_timeout: port write timeout, s.
        retries: tries per request before :class:`NoAnswer`.
        backoff, max_timeout: retry timeout growth factor and cap, s.
        reconnects: reopen attempts after a port error.
        heartbeat: send HEARTBEAT from a background thread whenever the link is idle.
        watchdog_ms, watchdog_action, vent_ms: sent with CONFIG after HELLO when given.
        poll_s: STATUS poll period during :meth:`run`, s.
        log: called with each :class:`AckRecord` as it happens (e.g. ``print``).
        baudrate: for real serial ports.

    Raises:
        PortError: if the port cannot be opened. NoAnswer: if the device never answers HELLO.
    """

    def __init__(
        self,
        url: str,
        *,
        timeout: float = 0.25,
        write_timeout: float = 1.0,
        retries: int = 8,
        backoff: float = 1.5,
        max_timeout: float = 2.0,
        reconnects: int = 3,
        heartbeat: bool = True,
        watchdog_ms: int | None = None,
        watchdog_action: WatchdogAction | str | None = None,
        vent_ms: int | None = None,
        poll_s: float = 0.02,
        log: Callable[[AckRecord], None] | None = None,
        baudrate: int = 115200,
    ):
        if not timeout > 0 or not write_timeout > 0:
            raise ValueError(f"timeouts must be > 0 s, got timeout={timeout}, write_timeout={write_timeout}")
        if retries < 1:
            raise ValueError(f"retries must be ≥ 1, got {retries}")
        self.url = url
        self.timeout, self.write_timeout, self.retries = timeout, write_timeout, retries
        self.backoff, self.max_timeout, self.reconnects = backoff, max_timeout, reconnects
        self.poll_s, self.log, self.baudrate = poll_s, log, baudrate
        if isinstance(watchdog_action, str):
            watchdog_action = WatchdogAction[watchdog_action.upper()]
        self._config = (watchdog_ms, watchdog_action, vent_ms)
        self._use_heartbeat = heartbeat
        self._lock = threading.RLock()
        self._port = None
        self._reader = P.FrameReader()
        self._seq = secrets.randbelow(0x10000)
        self._boot: int | None = None
        self._t0 = time.monotonic()
        self._last_tx = 0.0
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.info: P.HelloReply | None = None
        self.acks: list[AckRecord] = []
        self.retries_total = 0

    # -- port -----------------------------------------------------------------------------------
    def open(self) -> Device:
        """Open the port, say HELLO (and CONFIG), start the heartbeat; returns self."""
        with self._lock:
            self._open_port()
            try:
                self.hello()
                if any(v is not None for v in self._config):
                    self.configure(*self._config)
            except BaseException:
                self._close_port()
                raise
        if self._use_heartbeat:
            self._hb_stop.clear()
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="torchcont-heartbeat", daemon=True)
            self._hb_thread.start()
        return self

    def _open_port(self) -> None:
        serial = _serial()
        poll = min(0.02, self.timeout)
        try:
            try:
                port = serial.serial_for_url(
                    self.url, baudrate=self.baudrate, timeout=poll, write_timeout=self.write_timeout, exclusive=True
                )
            except (TypeError, ValueError) as exc:
                if "exclusive" not in str(exc):
                    raise
                port = serial.serial_for_url(
                    self.url, baudrate=self.baudrate, timeout=poll, write_timeout=self.write_timeout
                )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortError(f"cannot open port {self.url}: {_one_line(exc)}") from None
        self._port = port
        self._reader.reset()
        try:
            port.write(P.DELIMITER)  # flush a receiver that holds half a frame
        except (serial.SerialException, OSError):
            pass

    def _close_port(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except Exception:  # noqa: BLE001 - closing a broken port must not mask the real error
                pass
            self._port = None

    def _reconnect(self, why: Exception) -> None:
        self._close_port()
        delay = self.timeout
        for _ in range(self.reconnects):
            time.sleep(delay)
            try:
                self._open_port()
                return
            except PortError:
                delay = min(delay * 2, self.max_timeout)
        raise PortError(f"lost port {self.url} ({_one_line(why)}) and could not reopen it")

    def close(self) -> None:
        """STOP (valves closed, watchdog released), stop the heartbeat, close the port."""
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2.0)
            self._hb_thread = None
        with self._lock:
            if self._port is not None:
                try:
                    self.stop(release=True)
                except DeviceError:
                    pass
                self._close_port()

    def __enter__(self) -> Device:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- transactions ---------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _write(self, data: bytes) -> None:
        serial = _serial()
        for attempt in range(2):
            try:
                self._port.write(data)
                self._last_tx = time.monotonic()
                return
            except serial.SerialTimeoutException:
                return  # counts as a lost frame: the retry loop sends it again
            except (serial.SerialException, OSError) as exc:
                if attempt:
                    raise PortError(f"cannot write to {self.url}: {_one_line(exc)}") from None
                self._reconnect(exc)

    def _wait(self, seq: int, timeout: float):
        serial = _serial()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                data = self._port.read(max(1, self._port.in_waiting))
            except (serial.SerialException, OSError) as exc:
                self._reconnect(exc)
                return None
            if not data:
                continue
            for item in self._reader.feed(data):
                if isinstance(item, P.ProtocolError):
                    continue  # a corrupted reply: wait for the retry
                if item.seq != seq or item.type < 0x80:
                    continue  # a stale reply to an earlier try, or an echo (loop://)
                try:
                    msg = P.parse(item)
                except P.ProtocolError:
                    continue
                if isinstance(msg, P.Nak) and msg.reason == NakReason.BAD_CRC:
                    return _RETRANSMIT
                return msg
        return None

    def _transact(self, msg: P.Message, check_boot: bool = True) -> P.Message:
        """Send ``msg`` until answered; the reply (ACK, NAK or data). Raises NoAnswer, DeviceReset."""
        with self._lock:
            if self._port is None:
                raise DeviceError(f"port {self.url} is not open")
            seq = self._next_seq()
            wire = P.encode(msg, seq)
            timeout, waited = self.timeout, 0.0
            for attempt in range(1, self.retries + 1):
                self._write(wire)
                t = time.monotonic()
                reply = self._wait(seq, timeout)
                waited += time.monotonic() - t
                if reply is None or reply is _RETRANSMIT:
                    if reply is None:
                        timeout = min(timeout * self.backoff, self.max_timeout)
                    continue
                self.retries_total += attempt - 1
                self._record(seq, msg, reply, attempt)
                boot = getattr(reply, "boot_counter", None)
                if check_boot and not isinstance(msg, P.Hello) and self._boot is not None and boot != self._boot:
                    raise DeviceReset(self.url, self._boot, boot)
                return reply
            self.retries_total += self.retries - 1
            raise NoAnswer(
                f"no answer from {self.url} to {msg.TYPE.name} after {self.retries} tries ({waited:.1f} s); "
                "is the device on and is this its port?"
            )

    def _record(self, seq: int, msg: P.Message, reply: P.Message, attempts: int) -> None:
        detail = ""
        if isinstance(reply, P.Nak):
            detail = f"{_reason(reply.reason)} (detail {reply.detail})"
        elif isinstance(msg, P.UploadSteps):
            detail = f"steps {msg.first_step}–{msg.first_step + len(msg.steps) - 1}"
        elif isinstance(msg, P.Execute):
            detail = f"from step {msg.from_step}"
        elif isinstance(reply, P.StatusReply):
            detail = f"{DeviceState(reply.state).name.lower()}, next step {reply.next_step}"
        rec = AckRecord(time.monotonic() - self._t0, seq, msg.TYPE.name, reply.TYPE.name, attempts, detail)
        self.acks.append(rec)
        if self.log is not None:
            self.log(rec)

    def _request(self, msg: P.Message, expect: type[P.Message] = P.Ack, check_boot: bool = True) -> P.Message:
        reply = self._transact(msg, check_boot)
        if isinstance(reply, P.Nak):
            raise NakError(
                f"device refused {msg.TYPE.name}: {_reason(reply.reason)} (detail {reply.detail})",
                reply,
            )
        if not isinstance(reply, expect):
            raise DeviceError(f"device answered {msg.TYPE.name} with {reply.TYPE.name}, expected {expect.TYPE.name}")
        return reply

    # -- commands -------------------------------------------------------------------------------
    def hello(self) -> P.HelloReply:
        """HELLO: the device's identity, limits and boot counter (also arms its watchdog)."""
        info = self._request(P.Hello(), P.HelloReply)
        if info.protocol_version != P.PROTOCOL_VERSION:
            raise DeviceError(f"device speaks protocol {info.protocol_version}, this driver {P.PROTOCOL_VERSION}")
        self.info, self._boot = info, info.boot_counter
        return info

    def configure(self, watchdog_ms=None, watchdog_action=None, vent_ms=None) -> None:
        """CONFIG: watchdog timeout (ms) and action (``"hold"``/``"vent"``), vent time per group (ms)."""
        info = self.info
        if isinstance(watchdog_action, str):
            watchdog_action = WatchdogAction[watchdog_action.upper()]
        wd = info.watchdog_ms if watchdog_ms is None else int(watchdog_ms)
        act = info.watchdog_action if watchdog_action is None else int(watchdog_action)
        vent = 3000 if vent_ms is None else int(vent_ms)
        self._request(P.Config(wd, act, vent))
        self._config = (wd, WatchdogAction(act), vent)
        self.info = dataclasses.replace(info, watchdog_ms=wd, watchdog_action=act)

    def status(self) -> P.StatusReply:
        """STATUS: state, progress, valve bitmaps, lengths (if sensed)."""
        return self._request(P.Status(), P.StatusReply)

    def heartbeat(self) -> None:
        self._request(P.Heartbeat())

    def stop(self, release: bool = False) -> None:
        """Emergency stop: the device closes every valve before it answers (also right after a reset)."""
        self._request(P.Stop(P.STOP_RELEASE if release else 0), check_boot=False)

    @property
    def heartbeat_s(self) -> float:
        """The heartbeat period, s: the device's recommendation, at most a quarter of its watchdog."""
        info = self.info
        return min(info.heartbeat_ms, info.watchdog_ms / 4) / 1000.0

    def _heartbeat_loop(self) -> None:
        while not self._hb_stop.wait(self.heartbeat_s / 4):
            if time.monotonic() - self._last_tx >= self.heartbeat_s:
                try:
                    with self._lock:
                        if self._port is not None and time.monotonic() - self._last_tx >= self.heartbeat_s:
                            self._transact(P.Heartbeat())
                except DeviceError:
                    pass  # the next command sees the same problem and reports it

    # -- schedules ------------------------------------------------------------------------------
    def check(self, schedule) -> None:
        """Raise ``ValueError`` if ``schedule`` breaks the device's limits (checked before anything is sent)."""
        info = self.info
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
        self._request(P.Execute(run_id, from_step))

    def run(
        self,
        schedule,
        progress: bool = True,
        run_id: int | None = None,
        max_resyncs: int = 5,
        start_tolerance_mm: float | None = 1.0,
    ) -> RunResult:
        """Upload and execute ``schedule``, following it to the end with a progress bar.

        Device resets are recovered from (re-upload, resume where the device's journal says, nothing run
        twice). On any error or interrupt the device is sent STOP before the exception propagates.

        Args:
            schedule: a :class:`torchcont.actuation.Schedule`.
            progress: show a tqdm progress bar (stderr).
            run_id: run identifier (default: random).
            max_resyncs: device resets to recover from before giving up.
            start_tolerance_mm: if the device senses airbag lengths, refuse to start when they differ
                from ``schedule.initial_lengths_mm`` by more than this (mm); ``None`` skips the check.

        Raises:
            ValueError: the schedule breaks the device's limits or does not start where the airbags are.
            NakError, NoAnswer, ResyncError, DeviceError: the device refused, went silent, lost its state.
        """
        from tqdm.auto import tqdm

        if self.info is None:
            raise DeviceError(f"device {self.url} is not open (use `with Device(url) as dev:`)")
        self.check(schedule)
        if start_tolerance_mm is not None and self.info.flags & P.CAP_LENGTHS_SENSED:
            now = self.status().lengths_mm
            off = [(abs(a - b), k) for k, (a, b) in enumerate(zip(now, schedule.initial_lengths_mm, strict=False))]
            worst, k = max(off, key=lambda t: t[0], default=(0.0, 0))  # the first worst airbag
            if worst > start_tolerance_mm:
                raise ValueError(
                    f"airbag {k} is at {now[k]:.2f} mm, the schedule starts it at "
                    f"{schedule.initial_lengths_mm[k]:.2f} mm (tolerance {start_tolerance_mm} mm)"
                )
        run_id = run_id or (secrets.randbits(32) or 1)
        n = len(schedule.steps)
        durations = [s.duration_ms for s in schedule.steps]
        t_start, acks_before, retries_before = time.monotonic(), len(self.acks), self.retries_total
        prog = {"done": 0}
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
            resyncs=resyncs,
            retries=self.retries_total - retries_before,
            seconds=time.monotonic() - t_start,
            acks=tuple(self.acks[acks_before:]),
            final_status=st,
        )

    def _resync(self, run_id: int, n: int, done: int, execute_sent: bool) -> int:
        """After a device reset: HELLO, CONFIG, read the journal; the step to resume from."""
        self.hello()
        wd, act, vent = self._config
        if any(v is not None for v in (wd, act, vent)):
            self.configure(wd, act, vent)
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
            state = DeviceState(st.state)
            if st.progress_run_id == run_id and st.next_step == n and state in (DeviceState.DONE, DeviceState.READY):
                return st
            if state == DeviceState.WATCHDOG:
                raise DeviceError(f"device watchdog tripped at step {st.next_step} (host silent too long)")
            if state != DeviceState.RUNNING:
                raise DeviceError(f"device stopped running at step {st.next_step} (state {state.name.lower()})")
            if st.next_step != last_step:
                last_change, last_step = time.monotonic(), st.next_step
            stall = 5.0 + 2.0 * durations[min(st.next_step, n - 1)] / 1000.0
            if time.monotonic() - last_change > stall:
                raise DeviceError(f"no progress from step {st.next_step} for {stall:.1f} s")
            time.sleep(self.poll_s)


LowerComputer = Device  # the paper's name for the STM32 side


def _reason(code: int) -> str:
    try:
        return NakReason(code).name.lower()
    except ValueError:
        return f"reason {code}"


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


__all__ = [
    "AckRecord",
    "Device",
    "DeviceError",
    "DeviceReset",
    "LowerComputer",
    "MsgType",
    "NakError",
    "NoAnswer",
    "PortError",
    "ResyncError",
    "RunResult",
    "dry_run",
]
