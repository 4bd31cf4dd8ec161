"""A session with the lower computer: the port, sequence numbers, requests, retries and reconnects.

:class:`Session` holds the port and the session token, sends each request until it is answered
(same sequence number on every try, the timeout growing by ``backoff``), reopens a lost port, turns
NAKs into exceptions and notices a device reset by its boot counter; it also has the single-frame
commands (HELLO, CONFIG, STATUS, STOP). Running schedules is :mod:`~torchcont.hardware.runs`'s
business, the heartbeat :mod:`~torchcont.hardware.heartbeat`'s; :class:`~torchcont.hardware.driver.Device`
is the three together.
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import secrets
import threading
import time
import weakref
from collections.abc import Callable
from typing import TypeVar

from . import protocol as P
from . import signals
from .errors import (
    DeviceError,
    DeviceFault,
    DeviceReset,
    NakError,
    NoAnswer,
    NotOwner,
    PortError,
    WatchdogTripped,
    _one_line,
)
from .heartbeat import MIN_WATCHDOG_MS, HeartbeatMixin
from .protocol import NakReason, WatchdogAction

_RETRANSMIT = object()
_EXIT_STOP_TRIES = 3  # STOP tries at interpreter exit on a live link, at ``timeout`` each
# immediate retransmissions on NAK BAD_CRC within one try; they keep that try's deadline, so a burst of
# corruption costs time, not tries, and the retry budget stays ≈ 11.6 s whatever the link does
CRC_RETRANSMITS_PER_TRY = 3
_OPEN_DEVICES: weakref.WeakSet[Session] = weakref.WeakSet()  # opened and not yet closed
_S = TypeVar("_S", bound="Session")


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


class Session(HeartbeatMixin):
    """The port, requests and single-frame commands of :class:`~torchcont.hardware.driver.Device` (its arguments)."""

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
        # whether a STOP was acknowledged since the last EXECUTE (None: none sent since; False: sent, never ACKed)
        self.stop_acked: bool | None = None
        self._signals_held = False

    def open(self: _S) -> _S:
        """Open the port, say HELLO (and CONFIG), start the heartbeat; returns self.

        HELLO arms the device's watchdog, so if anything after it fails (CONFIG refused, a value out
        of the device's range, an interrupt) the device is sent STOP (release) before the port closes;
        a HELLO that was written but not answered (no answer, an interrupt) may have claimed the
        device, so that path sends STOP (release) with one try. A device reset while CONFIG is sent
        is re-synced once (HELLO again, CONFIG again).

        In the main thread, while the device is open, SIGTERM and SIGHUP whose handler is the default
        raise :class:`~torchcont.hardware.signals.Terminated` (a KeyboardInterrupt): the ``with`` block
        sends its STOP, and the process dies by the signal once the last device is closed.
        """
        with self._lock:
            self._closing, self._link_dead = False, False
            self._open_port()
            try:  # a signal from here on finds the handlers held and is given back with the port
                self._signals_held = signals.hold()
                # the heartbeat runs from before HELLO: the first HELLO to arrive arms the watchdog even if
                # its reply is lost, and the heartbeats (ignored by a device this session does not hold)
                # keep it fed while HELLO is retried
                if self._use_heartbeat:
                    self._start_heartbeat()
            except BaseException:
                self._leave()
                raise
            try:
                self.hello()
            except NakError:  # refused (another session holds the device): nothing claimed, nothing to stop
                self._leave()
                raise
            except BaseException:  # no answer, an interrupt, a reply we cannot use: HELLO may have claimed it
                try:
                    self.stop(release=True, tries=1)
                except DeviceError:
                    pass  # best effort: the error that made open() fail is the one to report
                finally:
                    self._leave()
                raise
            try:
                if any(v is not None for v in self._config):
                    try:
                        self._configure(*self._config)
                    except DeviceReset:  # the device reset as CONFIG went out: re-sync once
                        self.hello()
                        self._configure(*self._config)
            except BaseException:
                try:
                    self.stop(release=True)
                except DeviceError:
                    pass  # best effort: the error that made open() fail is the one to report
                finally:
                    self._leave()
                raise
            _OPEN_DEVICES.add(self)
        return self

    def _leave(self) -> None:
        """Stop the heartbeat, close the port, give back the signal handlers (open() failed or close())."""
        self._stop_heartbeat()
        self._close_port()
        if self._signals_held:
            self._signals_held = False
            signals.release()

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
            _OPEN_DEVICES.discard(self)
            with self._lock:
                self._leave()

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
            _OPEN_DEVICES.discard(self)
            try:
                self._close_port()
                if self._signals_held:
                    self._signals_held = False
                    signals.release()
            finally:
                self._lock.release()

    def __enter__(self: _S) -> _S:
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

    def _wait(self, seq: int, deadline: float):
        """The reply to ``seq`` that arrives before ``deadline`` (monotonic s), ``_RETRANSMIT`` or None."""
        serial = _serial()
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
            timeout, t_first, tries, bad_crc = self.timeout, time.monotonic(), 0, 0
            try:
                for tries in range(1, retries + 1):
                    self._write(wire)
                    deadline, resent = time.monotonic() + timeout, 0
                    reply = self._wait(seq, deadline)
                    while reply is _RETRANSMIT:  # NAK BAD_CRC: resend at once, within this try's deadline
                        bad_crc += 1
                        if resent < CRC_RETRANSMITS_PER_TRY:
                            resent += 1
                            self._write(wire)
                        reply = self._wait(seq, deadline)
                    if reply is None:
                        if grow:
                            timeout = min(timeout * self.backoff, self.max_timeout)
                        continue
                    self._link_dead = False
                    self.retries_total += tries - 1
                    self._record(seq, msg, reply, tries)
                    boot = getattr(reply, "boot_counter", None)
                    if check_boot and not isinstance(msg, P.Hello) and self._boot is not None and boot != self._boot:
                        raise DeviceReset(self.url, self._boot, boot)
                    return reply
            except KeyboardInterrupt:
                self._log_unanswered(seq, msg, "INTERRUPTED", tries, f"after {time.monotonic() - t_first:.1f} s")
                raise
            waited = time.monotonic() - t_first
            self.retries_total += retries - 1
            self._link_dead = True
            why = "is the device on and is this its port?"
            if bad_crc:
                why = f"the device answered only NAK BAD_CRC ({bad_crc}): the link corrupts what this host sends"
            self._log_unanswered(seq, msg, "NO ANSWER", retries, f"after {waited:.1f} s")
            raise NoAnswer(
                f"no answer from {self.url} to {msg.TYPE.name} after {retries} tries ({waited:.1f} s); {why}"
            )

    def _log_unanswered(self, seq: int, msg: P.Message, what: str, attempts: int, detail: str) -> None:
        """Tell ``log`` about a request that got no reply (it is not in :attr:`acks`, which holds answered ones)."""
        if self.log is not None:
            self.log(AckRecord(time.monotonic() - self._t0, seq, msg.TYPE.name, what, max(attempts, 1), detail))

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
            ValueError: a value out of range (watchdog 200 … 60000 ms, vent time within the device's
                [min_pulse_ms, max_pulse_ms]); checked before anything is sent.
            NakError: the device refused (e.g. BUSY while a schedule runs).
        """
        self._configure(*_config_values(watchdog_ms, watchdog_action, vent_ms))

    def _configure(self, watchdog_ms, watchdog_action, vent_ms) -> None:
        """CONFIG with values already checked (the constructor's, or the last CONFIG's on a re-sync)."""
        info = self.info
        if info is None:
            raise DeviceError(f"device {self.url} is not open (use `with Device(url) as dev:`)")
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

    def stop(self, release: bool = False, tries: int | None = None) -> None:
        """Emergency stop: the device closes every valve before it answers (also right after a reset).

        Once a request went unanswered after every retry (the link is dead), or a STOP was interrupted
        (the user stopped waiting), a STOP gets one try of ``timeout`` s instead of the whole retry
        schedule (``tries``, default :attr:`retries`), so giving up stays quick; any reply makes the link
        live again. :attr:`stop_acked` says whether a STOP was acknowledged since the last EXECUTE.
        """
        tries = 1 if self._link_dead else tries
        try:
            self._request(P.Stop(P.STOP_RELEASE if release else 0), check_boot=False, retries=tries, grow=tries != 1)
        except BaseException as exc:
            if self.stop_acked is not True:
                self.stop_acked = False
            if isinstance(exc, KeyboardInterrupt):
                self._link_dead = True
            raise
        self.stop_acked = True


def _reason(code: int) -> str:
    try:
        return NakReason(code).name.lower()
    except ValueError:
        return f"reason {code}"


def _finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def check_host_watchdog_ms(value, name: str = "watchdog_ms") -> int:
    """``value`` if this host may ask for it as the watchdog (200 … 60000 ms), else ``ValueError``.

    The protocol allows 50 ms, but the heartbeat never runs faster than every 10 ms, and a false trip
    must need 20 heartbeats lost in a row (docs/protocol.md §7): 20 × 10 ms = 200 ms.
    """
    return P.check_int(name, value, MIN_WATCHDOG_MS, P.WATCHDOG_MAX_MS, "ms (20 heartbeats of ≥ 10 ms per period)")


def _config_values(watchdog_ms, watchdog_action, vent_ms) -> tuple[int | None, WatchdogAction | None, int | None]:
    """CONFIG values checked against the protocol (``None``: keep the device's); ``ValueError`` if not."""
    if watchdog_ms is not None:
        watchdog_ms = check_host_watchdog_ms(watchdog_ms)
    if watchdog_action is not None:
        watchdog_action = P.watchdog_action(watchdog_action)
    if vent_ms is not None:
        vent_ms = P.check_int("vent_ms", vent_ms, 0, P.field_max(P.Config, "vent_ms"), "ms")
    return watchdog_ms, watchdog_action, vent_ms
