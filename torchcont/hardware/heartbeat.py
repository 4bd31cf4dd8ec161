"""The heartbeat thread that keeps the device's watchdog and the session's lease fed.

HEARTBEAT is unanswered and goes on its own path: the thread takes only the write lock, so it
never waits behind a request or its retries, and the watchdog hears from a live host however many
frames are lost (``docs/protocol.md`` §6). :class:`HeartbeatMixin` is part of
:class:`~torchcont.hardware.driver.Device`.
"""

from __future__ import annotations

import threading
import time

from . import protocol as P
from .errors import DeviceError, PortError, _one_line

HEARTBEATS_PER_WATCHDOG = 20  # a false trip needs this many heartbeats lost in a row (0.3²⁰ ≈ 3e-11 at 30 % loss)
MIN_HEARTBEAT_MS = 10  # floor of the heartbeat period, whatever the device reports (heartbeat_ms = 0 included)
MIN_WATCHDOG_MS = HEARTBEATS_PER_WATCHDOG * MIN_HEARTBEAT_MS  # the shortest watchdog a host asks for (200 ms)
HELLO_HEARTBEAT_MS = 50  # the period until HELLO_REPLY tells the watchdog (a twentieth of the usual 1000 ms)


class HeartbeatMixin:
    """HEARTBEAT sending for a :class:`~torchcont.hardware.session.Session`: one frame, the period and the thread.

    Uses the session's ``info``, ``url``, ``session``, ``_port``, ``_wlock``, ``_last_tx``,
    ``_hb_stop`` and ``_hb_thread``.
    """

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

    def _start_heartbeat(self) -> None:
        self._hb_stop.clear()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="torchcont-heartbeat", daemon=True)
        self._hb_thread.start()

    def _stop_heartbeat(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2.0)
            self._hb_thread = None
