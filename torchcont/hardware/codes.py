"""The protocol's numbers: message types, NAK reasons, device states, flag bits and field ranges.

What the frames (:mod:`~torchcont.hardware.framing`) and the messages
(:mod:`~torchcont.hardware.messages`) of :mod:`torchcont.hardware.protocol` are built from: the header
layout and size limits, the enums carried in payloads, the flag bits, :class:`ProtocolError` and the
range checks used for every wire field (host, simulator and CLI).
"""

from __future__ import annotations

import enum
import numbers
import struct

PROTOCOL_VERSION = 2  # 2: session token in the header, HEARTBEAT unanswered, NOT_OWNER and FAULT
HEADER = struct.Struct("<BBHIH")  # version, type, seq, session, payload length
CRC = struct.Struct("<I")
OVERHEAD = HEADER.size + CRC.size  # 14 bytes around the payload
MIN_FRAME = 4 + CRC.size  # version, type, seq and the CRC: the shortest frame of any version
MAX_PAYLOAD = 512
MAX_FRAME = OVERHEAD + MAX_PAYLOAD
MAX_ENCODED = MAX_FRAME + MAX_FRAME // 254 + 2  # COBS worst case, without the delimiter
MAX_AIRBAGS = 32  # valve bitmaps are u32
DELIMITER = b"\x00"
U8_MAX, U16_MAX, U32_MAX = 0xFF, 0xFFFF, 0xFFFF_FFFF
FIELD_MAX = {"B": U8_MAX, "H": U16_MAX, "I": U32_MAX}  # largest value of each struct field code
WATCHDOG_MIN_MS, WATCHDOG_MAX_MS = 50, 60_000  # CONFIG watchdog_ms range, ms (docs/protocol.md §4)
HEARTBEAT_SEQ = 0  # HEARTBEAT always uses seq 0; requests never do (docs/protocol.md §6)
FAULT_MIN = 0x80  # STATUS_REPLY state ≥ this is a device fault with a firmware-specific code


class MsgType(enum.IntEnum):
    """Message types. Requests (host → device) are below 0x80, replies (device → host) at or above."""

    HELLO = 0x01
    CONFIG = 0x02
    UPLOAD_BEGIN = 0x03
    UPLOAD_STEPS = 0x04
    UPLOAD_COMMIT = 0x05
    EXECUTE = 0x06
    STATUS = 0x07
    STOP = 0x08
    HEARTBEAT = 0x09
    TRACKER = 0x0A
    HELLO_REPLY = 0x81
    STATUS_REPLY = 0x87
    TRACKER_REPLY = 0x8A
    ACK = 0x90
    NAK = 0x91


class NakReason(enum.IntEnum):
    """Why a device refused a request (NAK ``reason``); ``detail`` meanings are in docs/protocol.md."""

    BAD_CRC = 1
    BAD_LENGTH = 2
    BAD_VERSION = 3
    UNKNOWN_TYPE = 4
    OUT_OF_RANGE = 5
    BUSY = 6
    SEQUENCE = 7
    NOT_UPLOADED = 8
    BAD_OFFSET = 9
    ALREADY_EXECUTED = 10
    BAD_CHECKSUM = 11
    WATCHDOG = 12
    NOT_OWNER = 13
    FAULT = 14


class DeviceState(enum.IntEnum):
    """The device's execution state (STATUS_REPLY ``state``); a value ≥ :data:`FAULT_MIN` is a fault code."""

    IDLE = 0
    UPLOADING = 1
    READY = 2
    RUNNING = 3
    DONE = 4
    STOPPED = 5
    WATCHDOG = 6


class WatchdogAction(enum.IntEnum):
    """What the watchdog does besides closing every inflate valve."""

    HOLD = 0  # close every valve: the airbags keep their lengths
    VENT = 1  # open the deflate valves group by group (≤ max_open_valves at once) for vent_ms each


class Valve(enum.IntEnum):
    """Which valve of an airbag a pulse opens."""

    INFLATE = 1  # to the compressor
    DEFLATE = 2  # to the vacuum pump

    @classmethod
    def from_action(cls, action: str) -> Valve:
        return {"inflate": cls.INFLATE, "deflate": cls.DEFLATE}[action]

    @property
    def action(self) -> str:
        return self.name.lower()


# STATUS_REPLY flags
FLAG_WATCHDOG_ARMED = 0x01
FLAG_LENGTHS_SENSED = 0x02
FLAG_REBOOTED = 0x04  # set at boot, cleared by HELLO
FLAG_WATCHDOG_TRIPPED = 0x08
FLAG_OWNED = 0x10  # a session holds the device (its lease runs)
FLAG_OWNER = 0x20  # ... and it is the session that asked
# HELLO_REPLY flags
CAP_LENGTHS_SENSED = 0x01
CAP_PROGRESS_RETAINED = 0x02  # the progress journal survives a reset (backup SRAM)
CAP_TRACKER = 0x04  # a tip tracker answers TRACKER (docs/protocol.md §4); without it: NAK UNKNOWN_TYPE
# TRACKER flags and TRACKER_REPLY status
TRACKER_MARKERS = 0x01  # also report the marker positions
TRACKER_VALID = 0x01  # the sample holds a position (clear: the tracker lost the tip, a dropout)
TRACKER_UNIT_MM = 0.01  # positions are i32 in units of 0.01 mm
MAX_MARKERS = 40  # (512 − 26) // 12 marker positions fit a payload
# STOP flags
STOP_RELEASE = 0x01  # also disarm the watchdog and end the session (the host is leaving)


def state_name(state: int) -> str:
    """A STATUS_REPLY ``state`` in words: its :class:`DeviceState` name, or ``fault N`` / ``unknown state N``.

    Example:
        >>> state_name(3), state_name(200), state_name(9)
        ('running', 'fault 200', 'unknown state 9')
    """
    if state >= FAULT_MIN:
        return f"fault {state}"
    try:
        return DeviceState(state).name.lower()
    except ValueError:
        return f"unknown state {state}"


def is_fault(state: int) -> bool:
    """True for a state this protocol version does not define as normal: a fault code (≥ 0x80) or unknown."""
    return state not in DeviceState._value2member_map_


class ProtocolError(ValueError):
    """A frame or message that does not follow the protocol; ``reason`` is the NAK a device answers."""

    def __init__(
        self,
        message: str,
        reason: NakReason,
        seq: int | None = None,
        type_: int | None = None,
        session: int | None = None,
    ):
        super().__init__(message)
        self.reason = reason
        self.seq = seq
        self.type = type_
        self.session = session  # the (untrusted) header's session, when it survived


# -- field ranges ---------------------------------------------------------------------------------
def check_int(name: str, value, lo: int, hi: int, unit: str = "") -> int:
    """``value`` as an ``int`` if it is an integer in [lo, hi]; ``ValueError`` naming the field otherwise.

    The one range check used for every wire field (host, simulator and CLI), so an out-of-range value
    is a clear error at the boundary instead of a ``struct.error`` deep inside a send.

    Example:
        >>> check_int("run_id", 7, 1, U32_MAX)
        7
        >>> check_int("settle_ms", 70_000, 0, U16_MAX, "ms")
        Traceback (most recent call last):
        ...
        ValueError: settle_ms must be an integer in [0, 65535] ms, got 70000
    """
    unit = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}]{unit}, got {value!r}")
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}]{unit}, got {value}")
    return int(value)


def watchdog_action(value) -> WatchdogAction:
    """A :class:`WatchdogAction` from itself, its value (0, 1) or its name (``"hold"``, ``"vent"``, any case).

    Example:
        >>> watchdog_action("vent"), watchdog_action(0)
        (<WatchdogAction.VENT: 1>, <WatchdogAction.HOLD: 0>)
    """
    if isinstance(value, str):
        try:
            return WatchdogAction[value.upper()]
        except KeyError:
            pass
    elif isinstance(value, numbers.Integral) and not isinstance(value, bool):
        try:
            return WatchdogAction(int(value))
        except ValueError:
            pass
    names = " or ".join(repr(a.name.lower()) for a in WatchdogAction)
    raise ValueError(f"watchdog_action must be {names} (or a WatchdogAction), got {value!r}")


def seq_newer(seq: int, than: int) -> bool:
    """Whether request ``seq`` is newer than ``than`` by 16-bit serial-number arithmetic (RFC 1982).

    Newer means 1 … 32767 ahead modulo 65536, so the host's wrap 65535 → 1 (it skips the heartbeat's
    seq 0) is two ahead; 32768 … 65535 ahead (and equal) is not newer.

    Example:
        >>> seq_newer(1, 65535), seq_newer(65535, 1), seq_newer(7, 7)
        (True, False, False)
    """
    return 0 < (seq - than) & U16_MAX < 0x8000


def check_watchdog_ms(value, name: str = "watchdog_ms") -> int:
    """``value`` if it is a valid CONFIG watchdog timeout (50 … 60000 ms), else ``ValueError``."""
    return check_int(name, value, WATCHDOG_MIN_MS, WATCHDOG_MAX_MS, "ms")
