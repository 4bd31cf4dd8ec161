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
  act twice, and refuses an older seq: a reordered copy), ``retries`` times, the timeout growing by
  ``backoff`` each try up to ``max_timeout``; a NAK BAD_CRC is resent at once within the try;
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
  interpreter exits (``sys.exit``, an uncaught exception), bounded to about a second. While a device
  is open, SIGTERM and SIGHUP with their default handler raise
  :class:`~torchcont.hardware.signals.Terminated` in the main thread, so a terminated script stops the
  device the same way, then dies by the signal;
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

from . import protocol as P
from .codes import MsgType
from .errors import (
    DeviceError,
    DeviceFault,
    DeviceReset,
    NakError,
    NoAnswer,
    NotOwner,
    PortError,
    ResyncError,
    WatchdogTripped,
)
from .heartbeat import HEARTBEATS_PER_WATCHDOG as HEARTBEATS_PER_WATCHDOG
from .heartbeat import HELLO_HEARTBEAT_MS as HELLO_HEARTBEAT_MS
from .heartbeat import MIN_HEARTBEAT_MS as MIN_HEARTBEAT_MS
from .runs import MOVE_PASSES as MOVE_PASSES
from .runs import RunResult, ScheduleRunner, dry_run
from .session import AckRecord, Session


class Device(ScheduleRunner, Session):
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
            timeout, ms (200 … 60000: 20 heartbeats of ≥ 10 ms fit in it), ``"hold"``/``"vent"`` (or a
            :class:`WatchdogAction`), vent time per group, ms (the device's pulse range, checked after HELLO).
        poll_s: STATUS poll period during :meth:`run`, s (> 0).
        log: called with each :class:`AckRecord` as it happens (e.g. ``print``), and with a record whose
            reply is ``"NO ANSWER"`` or ``"INTERRUPTED"`` for a request that got none (not in ``acks``).
        baudrate: for real serial ports.

    Raises:
        ValueError: on construction, for an argument out of range (nothing is sent).
        PortError: if the port cannot be opened. NoAnswer: if the device never answers HELLO.
    """

    def tracker(self, markers: bool = False) -> P.TrackerReply:
        """TRACKER: the tracker's latest tip sample (and marker positions if ``markers``), read-only.

        Check ``valid`` (a dropout carries no position) and ``sample_ms`` against ``now_ms`` (its age on
        the device clock, the tracker's latency).

        Raises:
            DeviceError: the device has no tracker (HELLO_REPLY flags bit 2 clear), or it is not open.
        """
        if self.info is None:
            raise DeviceError(f"device {self.url} is not open (use `with Device(url) as dev:`)")
        if not self.info.flags & P.CAP_TRACKER:
            raise DeviceError(f"device {self.url} has no tracker (HELLO_REPLY flags bit 2 is clear)")
        return self._request(P.Tracker(P.TRACKER_MARKERS if markers else 0), P.TrackerReply)


LowerComputer = Device  # the paper's name for the STM32 side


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
