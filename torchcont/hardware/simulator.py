"""A simulated STM32 lower computer speaking ``docs/protocol.md`` over a TCP socket or a pty.

The simulator has three layers (and :class:`Faults`, in :mod:`~torchcont.hardware.faults`):

* :class:`AirbagModel` (:mod:`~torchcont.hardware.pneumatics`): the pneumatics. An open inflate
  valve drives the airbag length ℓ towards an asymptote above 100 mm, an open deflate valve towards
  one below 35 mm, both as saturating exponentials, clamped to the stroke [35, 100] mm (the shape of
  the paper's Fig. 5; the paper gives no numbers, so the defaults are placeholders, the same as
  ``torchcont.actuation.TimingModel()``). Any object with ``length_after(length_mm, action, ms)``
  (e.g. a calibrated ``torchcont.actuation.TimingModel``) may replace it. A length is always computed
  from the moment its valve opened, so models with a dead time are simulated exactly; a pulse resumed
  after a reset is a new opening (its dead time counts again, as it would on the prototype).
* :class:`Firmware` (:mod:`~torchcont.hardware.firmware`): the device logic, transport-free: valves,
  schedule buffer, execution engine (events at the exact pulse ends, so simulated lengths do not
  depend on thread timing), the progress journal and the owning session kept across resets (backup
  SRAM on the STM32), the boot counter, the session lease, the watchdog, STOP and device faults.
* :class:`SimulatedDevice`: a thread serving the firmware on ``socket://127.0.0.1:PORT`` (several
  clients at once, as several hosts on one link) or on a pty (``/dev/pts/N``, Linux), with seeded
  :class:`Faults` on the link.

Time: ``time_scale`` speeds up the pneumatics only (valve pulses, settle times and airbags run
``time_scale`` times faster than wall time). The watchdog, the boot delay and every protocol timer
run on the wall clock, so a host needs no knowledge of the scale.

Example:
    >>> from torchcont.hardware.driver import Device
    >>> with SimulatedDevice(time_scale=100) as sim, Device(sim.url, heartbeat=False) as dev:
    ...     dev.info.n_airbags, dev.status().device_state.name
    (30, 'IDLE')
"""

from __future__ import annotations

import collections
import os
import random
import select
import socket
import threading
import time

from . import protocol as P
from .faults import FAULT_CODE as FAULT_CODE
from .faults import Faults
from .firmware import FIRMWARE_VERSION as FIRMWARE_VERSION
from .firmware import DeviceConfig, Firmware
from .firmware import StepRecord as StepRecord
from .firmware import WatchdogTrip as WatchdogTrip
from .pneumatics import AirbagModel as AirbagModel
from .pneumatics import plan_lengths as plan_lengths


# -- server ---------------------------------------------------------------------------------------
class _Client:
    """One connection to the simulated device: its receive buffer and frame reader."""

    def __init__(self, handle):
        self.handle = handle  # a socket, or the pty master fd
        self.rx = bytearray()
        self.reader = P.FrameReader()

    def reset(self) -> None:
        self.rx.clear()
        self.reader.reset()


class SimulatedDevice:
    """Serve a :class:`Firmware` on a TCP port (``socket://`` URL) or a pty, in a background thread.

    Args:
        port: TCP port on 127.0.0.1 (0: any free port). Ignored with ``pty=True``.
        pty: serve on a pseudo-terminal instead (Linux/macOS); :attr:`url` is its path.
        config, airbag_model, time_scale, tracker: see :class:`Firmware` (a simulated robot and its
            tracker: :func:`torchcont.hardware.plant.simulated_plant`).
        faults: link and device faults (seeded).

    Over TCP several clients may connect at once (as several hosts sharing one link): each gets the
    replies to its own requests, and the firmware's session rules decide who may drive the device.

    The firmware's records (``executed``, ``watchdog_trips``, ``lengths``...) are read under
    :attr:`lock`, or through :meth:`snapshot`.
    """

    def __init__(
        self,
        port: int = 0,
        pty: bool = False,
        config: DeviceConfig | None = None,
        airbag_model=None,
        time_scale: float = 1.0,
        faults: Faults | None = None,
        tracker=None,
    ):
        self.faults = faults or Faults()
        self.firmware = Firmware(config, airbag_model, time_scale, self.faults, tracker=tracker)
        self.lock = threading.RLock()
        self._rng = random.Random(self.faults.seed)
        self._clients: dict[object, _Client] = {}
        self._out: collections.deque[tuple[float, object, bytes]] = collections.deque()  # (due, handle, bytes)
        self._dups: list[tuple[float, object, bytes]] = []  # host frames to deliver again: (due, handle, encoded)
        self.t_start = time.monotonic()  # fault windows count from here (reset by start())
        self._stop = threading.Event()
        self._listener: socket.socket | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.fault_log: list[str] = []
        self._seen_boots = len(self.firmware.boots)
        if pty:
            import tty

            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            self.url = os.ttyname(self._slave)
            self._clients[self._master] = _Client(self._master)
        else:
            self._listener = socket.create_server(("127.0.0.1", port))
            self._listener.setblocking(False)
            self.url = f"socket://127.0.0.1:{self._listener.getsockname()[1]}"
        self._thread = threading.Thread(target=self._serve, name="torchcont-simulated-stm32", daemon=True)
        self._started = False

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> SimulatedDevice:
        if not self._started:
            self._started = True
            self.t_start = time.monotonic()
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._started:
            self._thread.join(timeout=2.0)
        for c in list(self._clients.values()):
            if isinstance(c.handle, socket.socket):
                c.handle.close()
        if self._listener is not None:
            self._listener.close()
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._clients.clear()
        self._listener = None
        self._master = self._slave = None

    def __enter__(self) -> SimulatedDevice:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- test hooks -----------------------------------------------------------------------------
    def snapshot(self) -> P.StatusReply:
        """The device's STATUS as of now (read locally, not over the link)."""
        with self.lock:
            now = time.monotonic()
            self.firmware.tick(now)
            return self.firmware.status(now=now)

    def reset(self) -> None:
        with self.lock:
            self.firmware.reset(time.monotonic())
            self._lose_buffers()

    def power_cycle(self) -> None:
        with self.lock:
            self.firmware.power_cycle(time.monotonic())
            self._lose_buffers()

    def fault(self, code: int = FAULT_CODE) -> None:
        """A device fault now (valves closed, state ``code`` until a reset)."""
        with self.lock:
            self.firmware.fault(time.monotonic(), code)

    def drop_connection(self) -> None:
        """Close every TCP connection from the device side (a Bluetooth link lost)."""
        with self.lock:
            for handle in [h for h in self._clients if isinstance(h, socket.socket)]:
                self._disconnect(handle)

    # -- loop -----------------------------------------------------------------------------------
    def _lose_buffers(self) -> None:
        """A reset loses the UART buffers."""
        self._out.clear()
        for c in self._clients.values():
            c.reset()

    def _disconnect(self, handle) -> None:
        self._clients.pop(handle, None)
        if isinstance(handle, socket.socket):
            handle.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            with self.lock:
                deadlines = [now + 0.005]
                wd = self.firmware.watchdog_deadline()
                if wd is not None:
                    deadlines.append(wd + 1e-4)
                if self._out:
                    deadlines.append(self._out[0][0])
                deadlines += [due for due, _, _ in self._dups]
                fds = [x for x in (self._listener, *self._clients) if x is not None]
            timeout = max(0.0, min(deadlines) - now)
            try:
                readable, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                readable = []
                time.sleep(timeout)
            with self.lock:
                for fd in readable:
                    if fd is self._listener:
                        self._accept()
                    elif fd in self._clients:
                        self._read(self._clients[fd])
                now = time.monotonic()
                self._deliver_dups(now)
                self.firmware.tick(now)
                if len(self.firmware.boots) != self._seen_boots:
                    self._seen_boots = len(self.firmware.boots)
                    self._lose_buffers()
                self._flush(now)

    def _accept(self) -> None:
        try:
            conn, _ = self._listener.accept()
        except OSError:
            return
        conn.setblocking(True)
        conn.settimeout(1.0)
        self._clients[conn] = _Client(conn)

    def _read(self, client: _Client) -> None:
        fd = client.handle
        try:
            data = os.read(fd, 4096) if isinstance(fd, int) else fd.recv(4096)
        except OSError:
            data = b""
        if not data:
            if isinstance(fd, int):
                time.sleep(0.005)  # pty without a reader on the other side
            else:
                self._disconnect(fd)
            return
        now = time.monotonic()
        if self.faults.mute or now < self.firmware.deaf_until:
            return
        client.rx += data
        *frames, rest = bytes(client.rx).split(P.DELIMITER)
        client.rx = bytearray(rest)
        f, rng = self.faults, self._rng
        t = now - self.t_start
        for enc in frames:
            if not enc:
                continue
            if (f.drop_rx and rng.random() < f.drop_rx) or f.in_window("drop_rx", t):
                self.fault_log.append("drop_rx")
                continue
            if (f.corrupt_rx and rng.random() < f.corrupt_rx) or f.in_window("corrupt_rx", t):
                enc = self._corrupt(enc)
                self.fault_log.append("corrupt_rx")
            elif f.in_window("crc_rx", t):
                enc = self._corrupt_crc(enc)
                self.fault_log.append("crc_rx")
            if f.dup_rx and rng.random() < f.dup_rx:
                self._dups.append((now + f.dup_s, fd, enc))
                self.fault_log.append("dup_rx")
            if not self._handle(client, enc, now):
                return

    def _handle(self, client: _Client, enc: bytes, now: float) -> bool:
        """Feed one encoded frame to the firmware and queue its reply; False if it made the device reset."""
        fw = self.firmware
        for item in client.reader.feed(enc + P.DELIMITER):
            reply = fw.handle(item, now)
            if reply is not None:
                self._send(reply, now, client.handle)
            if now < fw.deaf_until:  # the request made the device reset
                return False
        return True

    def _deliver_dups(self, now: float) -> None:
        """Deliver the duplicated host frames that are due (after the frames that overtook them)."""
        due = [d for d in self._dups if d[0] <= now]
        self._dups = [d for d in self._dups if d[0] > now]
        for _, handle, enc in due:
            client = self._clients.get(handle)
            if client is not None and not self.faults.mute and now >= self.firmware.deaf_until:
                self._handle(client, enc, now)

    def _corrupt(self, enc: bytes) -> bytes:
        b = bytearray(enc)
        i = self._rng.randrange(len(b))
        b[i] ^= self._rng.randrange(1, 256)
        return bytes(b)

    def _corrupt_crc(self, enc: bytes) -> bytes:
        """The frame with one bit of its CRC flipped: the header survives, so the device can NAK BAD_CRC."""
        try:
            raw = bytearray(P.cobs_decode(enc))
        except P.ProtocolError:
            return enc
        raw[-1] ^= 0x01
        return P.cobs_encode(bytes(raw))

    def _send(self, wire: bytes, now: float, handle) -> None:
        f, rng = self.faults, self._rng
        t = now - self.t_start
        if (f.drop_tx and rng.random() < f.drop_tx) or f.in_window("drop_tx", t):
            self.fault_log.append("drop_tx")
            return
        if (f.corrupt_tx and rng.random() < f.corrupt_tx) or f.in_window("corrupt_tx", t):
            wire = self._corrupt(wire[:-1]) + P.DELIMITER
            self.fault_log.append("corrupt_tx")
        due = max(now, self._out[-1][0] if self._out else now)
        stall_end = f.window_end("stall", t)
        if stall_end is not None:
            due = max(due, self.t_start + stall_end)
            self.fault_log.append("stall")
        if f.delay_tx and rng.random() < f.delay_tx:
            due += f.delay_s
            self.fault_log.append("delay_tx")
        pieces = [wire]
        if f.split_tx and rng.random() < f.split_tx and len(wire) > 2:
            cuts = sorted(rng.sample(range(1, len(wire)), min(2, len(wire) - 1)))
            pieces = [wire[i:j] for i, j in zip([0, *cuts], [*cuts, len(wire)], strict=True)]
            self.fault_log.append("split_tx")
        for k, piece in enumerate(pieces):
            self._out.append((due + 0.004 * k, handle, piece))

    def _flush(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            _, handle, data = self._out.popleft()
            if handle not in self._clients:
                continue  # that client has gone
            try:
                if isinstance(handle, int):
                    os.write(handle, data)
                else:
                    handle.sendall(data)
            except OSError:
                if not isinstance(handle, int):
                    self._disconnect(handle)
