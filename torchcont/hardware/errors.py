"""The driver's exceptions: what went wrong with the lower computer or the link, one class a cause.

All derive from :class:`DeviceError`; their messages are one line that says what and where.
"""

from __future__ import annotations

from . import protocol as P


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
        self.url, self.old_boot_counter, self.boot_counter = url, old, new


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (its type name if it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__
