"""Host-side driver for the lower computer: ports, sessions, retries, re-sync, heartbeat, running a Schedule.

Ports are opened with ``serial.serial_for_url`` (pyserial: ``pip install pyserial``, or
``pip install -e ".[hardware]"`` in a checkout), so a real port (``/dev/rfcomm0``, ``/dev/ttyUSB0``,
``COM5``), ``socket://host:port``, ``loop://`` and ``spy://`` URLs all work. The rules the driver
follows are in ``docs/protocol.md``:

* every frame carries this :class:`Device`'s random session token; HELLO claims the device for it
  and the device refuses other sessions' commands (NAK NOT_OWNER → :class:`NotOwner`) until this
  one releases it (STOP RELEASE, sent on close) or falls silent for the watchdog time;
* every request is answered exactly once; a request without an answer within ``timeout`` seconds is
  sent again *with the same sequence number* (the device answers a repeat from its cache and does not
  act twice), ``retries`` times, the timeout growing by ``backoff`` each try up to ``max_timeout``;
* a heartbeat thread sends HEARTBEAT (unanswered) whenever nothing was written for
  :attr:`Device.heartbeat_s` (a twentieth of the watchdog), on its own path: it never waits behind a
  request or its retries, so the watchdog hears from a live host however many frames are lost;
* a lost port (I/O error) is reopened with backoff, ``reconnects`` times;
* every reply carries the device's boot counter; a change means the device reset: the driver
  re-syncs (HELLO, CONFIG, re-upload) and resumes from the step the device's retained progress
  journal names. The device refuses to run a finished step again; if the journal is gone (power loss)
  the driver stops with :class:`ResyncError` instead of guessing;
* a device that senses its airbag lengths is read before a run; ``move_to_start=True`` first drives
  the airbags from where they are to the schedule's start (a separate run, planned with a
  :class:`~torchcont.actuation.TimingModel`), so schedules can follow each other on one session;
* leaving the context manager (normally or by an exception) sends STOP: every valve closed. A device
  left open without ``with`` or :meth:`Device.close` gets a best-effort STOP (release) when the
  interpreter exits (``sys.exit``, an uncaught exception), bounded to about a second;
* once a request went unanswered after every retry (the link is dead), later STOPs get one short
  try each, so shutting down takes ``timeout`` per STOP instead of the full retry schedule.

Example (against the simulator):
    >>> from torchcont.hardware.simulator import AirbagModel, SimulatedDevice, plan_lengths
    >>> sched = plan_lengths(AirbagModel(), [35.0] * 30, [[40.0] * 3 + [35.0] * 27])
    >>> with SimulatedDevice(time_scale=50) as sim, Device(sim.url) as dev:
    ...     result = dev.run(sched, progress=False)
    >>> result.steps_done, result.n_steps
    (1, 1)
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import secrets
import sys
import threading
import time
import weakref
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


class NotOwner(NakError):
    """Another session holds the device (NAK NOT_OWNER): this one may read STATUS but not drive or stop it."""


class WatchdogTripped(DeviceError):
    """The device's watchdog tripped (it heard nothing from this session for ``watchdog_ms``)."""


class DeviceFault(DeviceError):
    """The device reports a fault state (≥ 0x80, or one this protocol does not define); ``state`` is its code."""

    def __init__(self, message: str, state: int):
        super().__init__(message)
        self.state = state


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
_EXIT_STOP_TRIES = 3  # STOP tries at interpreter exit on a live link, at ``timeout`` each
HEARTBEATS_PER_WATCHDOG = 20  # a false trip needs this many heartbeats lost in a row (0.3²⁰ ≈ 3e-11 at 30 % loss)
MIN_HEARTBEAT_MS = 10  # floor of the heartbeat period, whatever the device reports (heartbeat_ms = 0 included)
HELLO_HEARTBEAT_MS = 50  # the period until HELLO_REPLY tells the watchdog (a twentieth of the usual 1000 ms)
MOVE_PASSES = 3  # moves towards a schedule's start before giving up (each corrects the last one's error)
_OPEN_DEVICES: weakref.WeakSet[Device] = weakref.WeakSet()  # opened and not yet closed


@atexit.register
def _stop_open_devices() -> None:
    """At interpreter exit: best-effort STOP (release) to every device still open, then close its port."""
    for dev in list(_OPEN_DEVICES):
        dev._close_at_exit()


def _serial():
    try:
        import serial
    except ImportError:
        raise ImportError(
            'torchcont.hardware needs pyserial: pip install pyserial (in a checkout: pip install -e ".[hardware]")'
        ) from None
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


class Device:
    """A client for the lower computer (real STM32 or :class:`~torchcont.hardware.simulator.SimulatedDevice`).

    Args:
        url: a pyserial URL or port name.
        timeout: first reply timeout, s (grows by ``backoff`` each retry, up to ``max_timeout``).
        write_timeout: port write timeout, s.
        retries: tries per request before :class:`NoAnswer` (defaults: 24 tries, ≈ 11.6 s in all,
            so that even at 30 % loss each way a request fails once in 10⁷).
        backoff, max_timeout: retry timeout growth factor and cap, s.
        reconnects: reopen attempts after a port error.
        heartbeat: send HEARTBEAT from a background thread whenever nothing was written for
            :attr:`heartbeat_s` (requests and their retries in flight or not).
        watchdog_ms, watchdog_action, vent_ms: sent with CONFIG after HELLO when given: watchdog
            timeout, ms (50 … 60000), ``"hold"``/``"vent"`` (or a :class:`WatchdogAction`), vent time
            per group, ms (the device's pulse range, checked after HELLO).
        poll_s: STATUS poll period during :meth:`run`, s (> 0).
        log: called with each :class:`AckRecord` as it happens (e.g. ``print``).
        baudrate: for real serial ports.

    Raises:
        ValueError: on construction, for an argument out of range (nothing is sent).
        PortError: if the port cannot be opened. NoAnswer: if the device never answers HELLO.
    """

    def __init__(
        self,
        url: str,
        *,
        timeout: float = 0.25,
        write_timeout: float = 1.0,
        retries: int = 24,
        backoff: float = 1.5,
        max_timeout: float = 0.5,
        reconnects: int = 3,
        heartbeat: bool = True,
        watchdog_ms: int | None = None,
        watchdog_action: WatchdogAction | str | None = None,
        vent_ms: int | None = None,
        poll_s: float = 0.02,
        log: Callable[[AckRecord], None] | None = None,
        baudrate: int = 115200,
    ):
        if not (_finite_positive(timeout) and _finite_positive(write_timeout)):
            raise ValueError(f"timeouts must be > 0 s and finite, got timeout={timeout}, write_timeout={write_timeout}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 1:
            raise ValueError(f"retries must be an integer ≥ 1, got {retries!r}")
        if not (_finite_positive(backoff) and backoff >= 1):
            raise ValueError(f"backoff must be a finite factor ≥ 1, got {backoff}")
        if not _finite_positive(max_timeout):
            raise ValueError(f"max_timeout must be finite and > 0 s, got {max_timeout}")
        if isinstance(reconnects, bool) or not isinstance(reconnects, int) or reconnects < 0:
            raise ValueError(f"reconnects must be an integer ≥ 0, got {reconnects!r}")
        if not _finite_positive(poll_s):
            raise ValueError(f"poll_s must be finite and > 0 s, got {poll_s}")
        self.url = url
        self.timeout, self.write_timeout, self.retries = timeout, write_timeout, retries
        self.backoff, self.max_timeout, self.reconnects = backoff, max_timeout, reconnects
        self.poll_s, self.log, self.baudrate = poll_s, log, baudrate
        self._config = _config_values(watchdog_ms, watchdog_action, vent_ms)
        self._use_heartbeat = heartbeat
        self._lock = threading.RLock()  # one request at a time
        self._wlock = threading.Lock()  # one frame written at a time; the heartbeat takes only this one
        self._port = None
        self._reader = P.FrameReader()
        self.session = secrets.randbits(32) or 1  # this host's session token (0 holds nothing)
        self._seq = secrets.randbelow(0x10000)
        self._boot: int | None = None
        self._t0 = time.monotonic()
        self._last_tx = 0.0
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._link_dead = False  # a request went unanswered after every retry; cleared by any reply
        self._closing = False
        self.info: P.HelloReply | None = None
        self.acks: list[AckRecord] = []
        self.retries_total = 0

    # -- port -----------------------------------------------------------------------------------
    def open(self) -> Device:
        """Open the port, say HELLO (and CONFIG), start the heartbeat; returns self.

        HELLO arms the device's watchdog, so if anything after it fails (CONFIG refused, a value out
        of the device's range, an interrupt) the device is sent STOP (release) before the port closes.
        """
        with self._lock:
            self._closing, self._link_dead = False, False
            self._open_port()
            # the heartbeat runs from before HELLO: the first HELLO to arrive arms the watchdog even if
            # its reply is lost, and the heartbeats (ignored by a device this session does not hold)
            # keep it fed while HELLO is retried
            if self._use_heartbeat:
                self._hb_stop.clear()
                self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="torchcont-heartbeat", daemon=True)
                self._hb_thread.start()
            try:
                self.hello()
            except BaseException:  # refused (another session holds the device) or no answer: nothing to stop
                self._stop_heartbeat()
                self._close_port()
                raise
            try:
                if any(v is not None for v in self._config):
                    self.configure(*self._config)
            except BaseException:
                try:
                    self.stop(release=True)
                except DeviceError:
                    pass  # best effort: the error that made open() fail is the one to report
                finally:
                    self._stop_heartbeat()
                    self._close_port()
                raise
            _OPEN_DEVICES.add(self)
        return self

    def _stop_heartbeat(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2.0)
            self._hb_thread = None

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
        with self._wlock:
            self._port = port
        self._reader.reset()
        try:
            port.write(P.DELIMITER)  # flush a receiver that holds half a frame
        except (serial.SerialException, OSError):
            pass

    def _close_port(self) -> None:
        with self._wlock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001 - closing a broken port must not mask the real error
                pass

    def _reconnect(self, why: Exception) -> None:
        self._close_port()
        if self._closing:
            raise PortError(f"lost port {self.url} ({_one_line(why)}) while closing it")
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
        """STOP (valves closed, session released), stop the heartbeat, close the port.

        The heartbeat runs until the STOP is answered (its retries must not starve the watchdog).
        The port is closed whatever happens during the STOP (a second Ctrl-C, a dead link); the
        interrupt still propagates.
        """
        try:
            with self._lock:
                if self._port is not None:
                    try:
                        self.stop(release=True)
                    except DeviceError:
                        pass
        finally:
            self._stop_heartbeat()
            self._closing = True
            with self._lock:
                self._close_port()
            _OPEN_DEVICES.discard(self)

    def _close_at_exit(self) -> None:
        """Interpreter exit with the device still open: STOP (release) within about a second, close."""
        if not self._lock.acquire(timeout=self.max_timeout + 0.5):  # another thread's request: within a try
            self._hb_stop.set()
            return
        self._closing = True  # a lost port is not reopened on the way out
        try:
            if self._port is not None:
                tries = 1 if self._link_dead else min(self.retries, _EXIT_STOP_TRIES)
                try:
                    self._request(P.Stop(P.STOP_RELEASE), check_boot=False, retries=tries, grow=False)
                except Exception:  # noqa: BLE001 - best effort while the interpreter exits
                    pass
        finally:
            self._hb_stop.set()
            self._close_port()
            self._lock.release()
            _OPEN_DEVICES.discard(self)

    def __enter__(self) -> Device:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- transactions ---------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF or 1  # seq 0 is the heartbeat's
        return self._seq

    def _write(self, data: bytes) -> None:
        serial = _serial()
        for attempt in range(2):
            try:
                with self._wlock:
                    if self._port is None:
                        raise serial.SerialException("port closed")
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
                if item.version != P.PROTOCOL_VERSION:
                    raise DeviceError(
                        f"device {self.url} speaks protocol version {item.version}, this driver {P.PROTOCOL_VERSION}"
                    )
                if item.session != self.session:
                    continue  # another host's reply on a shared link
                try:
                    msg = P.parse(item)
                except P.ProtocolError:
                    continue
                if isinstance(msg, P.Nak) and msg.reason == NakReason.BAD_CRC:
                    return _RETRANSMIT
                return msg
        return None

    def _transact(
        self,
        msg: P.Message,
        check_boot: bool = True,
        retries: int | None = None,
        grow: bool = True,
    ) -> P.Message:
        """Send ``msg`` until answered; the reply (ACK, NAK or data). Raises NoAnswer, DeviceReset.

        ``retries`` (default :attr:`retries`) tries, the timeout growing by ``backoff`` (up to
        ``max_timeout``) unless not ``grow``.
        """
        retries = self.retries if retries is None else retries
        with self._lock:
            if self._port is None:
                raise DeviceError(f"port {self.url} is not open")
            seq = self._next_seq()
            wire = P.encode(msg, seq, self.session)
            timeout, waited = self.timeout, 0.0
            for attempt in range(1, retries + 1):
                self._write(wire)
                t = time.monotonic()
                reply = self._wait(seq, timeout)
                waited += time.monotonic() - t
                if reply is None or reply is _RETRANSMIT:
                    if reply is None and grow:
                        timeout = min(timeout * self.backoff, self.max_timeout)
                    continue
                self._link_dead = False
                self.retries_total += attempt - 1
                self._record(seq, msg, reply, attempt)
                boot = getattr(reply, "boot_counter", None)
                if check_boot and not isinstance(msg, P.Hello) and self._boot is not None and boot != self._boot:
                    raise DeviceReset(self.url, self._boot, boot)
                return reply
            self.retries_total += retries - 1
            self._link_dead = True
            raise NoAnswer(
                f"no answer from {self.url} to {msg.TYPE.name} after {retries} tries ({waited:.1f} s); "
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
            detail = f"{P.state_name(reply.state)}, next step {reply.next_step}"
        rec = AckRecord(time.monotonic() - self._t0, seq, msg.TYPE.name, reply.TYPE.name, attempts, detail)
        self.acks.append(rec)
        if self.log is not None:
            self.log(rec)

    def _request(self, msg: P.Message, expect: type[P.Message] = P.Ack, check_boot: bool = True, **kw) -> P.Message:
        reply = self._transact(msg, check_boot, **kw)
        if isinstance(reply, P.Nak):
            name = msg.TYPE.name
            if reply.reason == NakReason.NOT_OWNER:
                raise NotOwner(
                    f"device {self.url} is held by another session: {name} refused (it is free once that session "
                    f"releases it, or after {reply.detail} ms more of its silence)",
                    reply,
                )
            if reply.reason == NakReason.WATCHDOG:
                wd = f" for {self.info.watchdog_ms} ms" if self.info is not None else ""
                raise WatchdogTripped(
                    f"device watchdog tripped (nothing from this host reached it{wd}): {name} refused until HELLO"
                )
            if reply.reason == NakReason.FAULT:
                raise DeviceFault(
                    f"device fault ({P.state_name(reply.detail)}): {name} refused until the device is reset",
                    reply.detail,
                )
            raise NakError(f"device refused {name}: {_reason(reply.reason)} (detail {reply.detail})", reply)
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
        """CONFIG: watchdog timeout (ms) and action (``"hold"``/``"vent"``), vent time per group (ms).

        ``None`` keeps the device's value (vent time: 3000 ms, within the device's pulse range).

        Raises:
            ValueError: a value out of range (watchdog 50 … 60000 ms, vent time within the device's
                [min_pulse_ms, max_pulse_ms]); checked before anything is sent.
            NakError: the device refused (e.g. BUSY while a schedule runs).
        """
        info = self.info
        if info is None:
            raise DeviceError(f"device {self.url} is not open (use `with Device(url) as dev:`)")
        watchdog_ms, watchdog_action, vent_ms = _config_values(watchdog_ms, watchdog_action, vent_ms)
        wd = info.watchdog_ms if watchdog_ms is None else watchdog_ms
        act = info.watchdog_action if watchdog_action is None else int(watchdog_action)
        vent = min(max(3000, info.min_pulse_ms), info.max_pulse_ms) if vent_ms is None else vent_ms
        P.check_int("vent_ms", vent, info.min_pulse_ms, info.max_pulse_ms, "ms (the device's pulse range)")
        self._request(P.Config(wd, act, vent))
        self._config = (wd, WatchdogAction(act), vent)
        self.info = dataclasses.replace(info, watchdog_ms=wd, watchdog_action=act)

    def status(self) -> P.StatusReply:
        """STATUS: state, progress, valve bitmaps, lengths (if sensed)."""
        return self._request(P.Status(), P.StatusReply)

    def heartbeat(self) -> None:
        """Send one HEARTBEAT (unanswered: it feeds the watchdog and the lease); the thread does this by itself."""
        with self._wlock:
            if self._port is None:
                raise DeviceError(f"port {self.url} is not open")
            try:
                self._port.write(P.encode(P.Heartbeat(), P.HEARTBEAT_SEQ, self.session))
                self._last_tx = time.monotonic()
            except Exception as exc:  # noqa: BLE001 - pyserial raises several types; the request path reconnects
                raise PortError(f"cannot write to {self.url}: {_one_line(exc)}") from None

    def stop(self, release: bool = False) -> None:
        """Emergency stop: the device closes every valve before it answers (also right after a reset).

        Once a request went unanswered after every retry (the link is dead), a STOP gets one try of
        ``timeout`` s instead of the whole retry schedule, so giving up stays quick; any reply makes the
        link live again.
        """
        tries = 1 if self._link_dead else None
        self._request(P.Stop(P.STOP_RELEASE if release else 0), check_boot=False, retries=tries)

    @property
    def heartbeat_s(self) -> float:
        """The heartbeat period, s: a twentieth of the watchdog, shorter if the device asks, never under 10 ms.

        A device's ``heartbeat_ms`` of 0 (no recommendation) or a nonsensical watchdog cannot make
        the heartbeat thread spin: the period is at least ``MIN_HEARTBEAT_MS``. Before HELLO is
        answered (the watchdog is not known yet) it is ``HELLO_HEARTBEAT_MS``.
        """
        info = self.info
        if info is None:  # HELLO not answered yet
            return HELLO_HEARTBEAT_MS / 1000.0
        period = info.watchdog_ms / HEARTBEATS_PER_WATCHDOG
        if info.heartbeat_ms > 0:
            period = min(period, info.heartbeat_ms)
        return max(period, MIN_HEARTBEAT_MS) / 1000.0

    def _heartbeat_loop(self) -> None:
        while True:
            period = self.heartbeat_s
            if self._hb_stop.wait(period / 4):
                return
            if time.monotonic() - self._last_tx >= period:
                try:
                    self.heartbeat()
                except DeviceError:
                    pass  # a broken port: the request path reconnects and reports

    # -- schedules ------------------------------------------------------------------------------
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


LowerComputer = Device  # the paper's name for the STM32 side


def _reason(code: int) -> str:
    try:
        return NakReason(code).name.lower()
    except ValueError:
        return f"reason {code}"


def _finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def _config_values(watchdog_ms, watchdog_action, vent_ms) -> tuple[int | None, WatchdogAction | None, int | None]:
    """CONFIG values checked against the protocol (``None``: keep the device's); ``ValueError`` if not."""
    if watchdog_ms is not None:
        watchdog_ms = P.check_watchdog_ms(watchdog_ms)
    if watchdog_action is not None:
        watchdog_action = P.watchdog_action(watchdog_action)
    if vent_ms is not None:
        vent_ms = P.check_int("vent_ms", vent_ms, 0, P.field_max(P.Config, "vent_ms"), "ms")
    return watchdog_ms, watchdog_action, vent_ms


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


__all__ = [
    "AckRecord",
    "Device",
    "DeviceError",
    "DeviceFault",
    "DeviceReset",
    "LowerComputer",
    "MsgType",
    "NakError",
    "NoAnswer",
    "NotOwner",
    "PortError",
    "ResyncError",
    "RunResult",
    "WatchdogTripped",
    "dry_run",
]
