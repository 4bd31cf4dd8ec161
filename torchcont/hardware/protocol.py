"""The host ↔ lower-computer (STM32) binary protocol: COBS framing, CRC-32, frames and messages.

Pure Python (no pyserial). The normative description, with golden test vectors, is
``docs/protocol.md``; this module is its reference implementation and the tests hold the two equal.

On the wire a frame is ``COBS(header ‖ payload ‖ crc) ‖ 0x00``::

    offset  size  field
    0       1     version          PROTOCOL_VERSION (2)
    1       1     type             MsgType (requests < 0x80, replies ≥ 0x80)
    2       2     seq              u16, little-endian; a reply carries its request's seq
    4       4     session          u32, the sender's session token; a reply carries its request's
    8       2     length           u16, payload length N (≤ MAX_PAYLOAD)
    10      N     payload          message fields, little-endian
    10+N    4     crc              CRC-32/ISO-HDLC of bytes 0 … 9+N, little-endian

Example:
    >>> wire = encode(Hello(), seq=1, session=0x0A0B0C0D)
    >>> wire.hex(" ")
    '04 02 01 01 05 0d 0c 0b 0a 01 05 9e 50 56 9f 00'
    >>> reader = FrameReader()
    >>> [frame] = reader.feed(wire)
    >>> parse(frame), hex(frame.session)
    (Hello(), '0xa0b0c0d')
"""

from __future__ import annotations

import dataclasses
import enum
import numbers
import struct
import zlib
from collections.abc import Iterable, Sequence
from typing import ClassVar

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
    HELLO_REPLY = 0x81
    STATUS_REPLY = 0x87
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


def field_max(cls: type[Message], name: str) -> int:
    """The largest value field ``name`` of fixed-format message ``cls`` can carry (from its ``FORMAT``).

    Example:
        >>> field_max(Config, "vent_ms"), field_max(UploadBegin, "run_id")
        (65535, 4294967295)
    """
    names = [f.name for f in dataclasses.fields(cls)]
    return FIELD_MAX[cls.FORMAT[1 + names.index(name)]]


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


def check_watchdog_ms(value, name: str = "watchdog_ms") -> int:
    """``value`` if it is a valid CONFIG watchdog timeout (50 … 60000 ms), else ``ValueError``."""
    return check_int(name, value, WATCHDOG_MIN_MS, WATCHDOG_MAX_MS, "ms")


def check_step(step: WireStep) -> WireStep:
    """``step`` if it fits a step record: u16 settle_ms, ≤ 255 pulses of u8 airbag, u8 valve, u16 open_ms.

    Only the field widths: what the device accepts (airbag < n_airbags, valve 1 or 2, pulse limits)
    is :meth:`torchcont.hardware.driver.Device.check`'s and the device's business.

    Raises:
        ValueError: naming the first field that does not fit (the caller adds the step index).
    """
    try:
        check_int("settle_ms", step.settle_ms, 0, U16_MAX, "ms")
        check_int("the number of pulses", len(step.pulses), 0, U8_MAX)
        for j, p in enumerate(step.pulses):
            check_int(f"pulse {j} airbag", p.airbag, 0, U8_MAX)
            check_int(f"pulse {j} valve", p.valve, 0, U8_MAX)
            check_int(f"pulse {j} open_ms", p.open_ms, 0, U16_MAX, "ms")
    except ValueError as exc:
        raise ValueError(f"does not fit the wire format: {exc}") from None
    return step


# -- CRC and COBS ---------------------------------------------------------------------------------
def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (the zlib/Ethernet CRC): poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF.

    Example:
        >>> hex(crc32(b"123456789"))
        '0xcbf43926'
    """
    return zlib.crc32(data) & 0xFFFFFFFF


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` without any 0x00 byte (the delimiter is not added).

    Example:
        >>> cobs_encode(b"\\x11\\x00\\x22").hex(" ")
        '02 11 02 22'
    """
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(0xFF)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Invert :func:`cobs_encode`; ``ProtocolError`` (BAD_CRC) on a zero byte or a truncated block.

    Example:
        >>> cobs_decode(bytes.fromhex("02 11 02 22"))
        b'\\x11\\x00"'
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise ProtocolError(f"bad COBS block at byte {i} (code {code}, {n - i} bytes left)", NakReason.BAD_CRC)
        block = data[i + 1 : end]
        if 0 in block:
            raise ProtocolError("zero byte inside a COBS frame", NakReason.BAD_CRC)
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# -- frames ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Frame:
    """One decoded frame (CRC already checked).

    Attributes:
        type: message type byte (a :class:`MsgType` value when known).
        seq: sequence number, 0 … 65535.
        payload: the message fields.
        version: protocol version byte of the sender.
        session: the sender's session token (a reply: its request's), 0 … 2³² − 1.
    """

    type: int
    seq: int
    payload: bytes = b""
    version: int = PROTOCOL_VERSION
    session: int = 0

    def pack(self) -> bytes:
        """Header ‖ payload ‖ CRC (before COBS)."""
        if not 0 <= self.seq <= 0xFFFF:
            raise ValueError(f"seq must be in [0, 65535], got {self.seq}")
        check_int("session", self.session, 0, U32_MAX)
        if len(self.payload) > MAX_PAYLOAD:
            raise ValueError(f"payload must be at most {MAX_PAYLOAD} bytes, got {len(self.payload)}")
        raw = HEADER.pack(self.version, self.type, self.seq, self.session, len(self.payload)) + bytes(self.payload)
        return raw + CRC.pack(crc32(raw))

    def encode(self) -> bytes:
        """The bytes on the wire: COBS of :meth:`pack` and the 0x00 delimiter."""
        return cobs_encode(self.pack()) + DELIMITER

    @classmethod
    def unpack(cls, raw: bytes) -> Frame:
        """Check the CRC and the length field of a decoded frame; ``ProtocolError`` if either is wrong.

        A frame with a good CRC and another version byte comes back with only its version, type and
        seq (the fields every version has at the same offsets), so :func:`parse` can answer BAD_VERSION.
        """
        seq = int.from_bytes(raw[2:4], "little") if len(raw) >= 4 else None
        type_ = raw[1] if len(raw) >= 2 else None
        session = int.from_bytes(raw[4:8], "little") if len(raw) >= 12 else None
        if len(raw) < MIN_FRAME:
            raise ProtocolError(
                f"frame of {len(raw)} bytes is shorter than {MIN_FRAME}", NakReason.BAD_CRC, seq, type_, session
            )
        if crc32(raw[:-4]) != CRC.unpack_from(raw, len(raw) - 4)[0]:
            raise ProtocolError("CRC mismatch", NakReason.BAD_CRC, seq, type_, session)
        if raw[0] != PROTOCOL_VERSION:  # version, type and seq sit at the same offsets in every version
            return cls(type=type_, seq=seq, version=raw[0])  # parse() answers BAD_VERSION
        if len(raw) < OVERHEAD:
            raise ProtocolError(
                f"frame of {len(raw)} bytes is shorter than the {OVERHEAD} of a header and CRC",
                NakReason.BAD_LENGTH,
                seq,
                type_,
            )
        version, type_, seq, session, length = HEADER.unpack_from(raw)
        if length != len(raw) - OVERHEAD or length > MAX_PAYLOAD:
            raise ProtocolError(
                f"length field says {length} payload bytes, the frame has {len(raw) - OVERHEAD}",
                NakReason.BAD_LENGTH,
                seq,
                type_,
                session,
            )
        return cls(type=type_, seq=seq, payload=bytes(raw[HEADER.size : -4]), version=version, session=session)


class FrameReader:
    """Reassemble frames from a byte stream cut anywhere (split frames, several frames per read).

    :meth:`feed` returns, in order, a :class:`Frame` for every good frame and a :class:`ProtocolError`
    for every bad one (its ``seq`` is the untrusted header value, or ``None``). Empty frames (two
    delimiters in a row) are skipped; an over-long frame is discarded up to the next delimiter.

    Example:
        >>> wire = encode(Heartbeat(), seq=7)
        >>> r = FrameReader()
        >>> r.feed(wire[:3]), [f.seq for f in r.feed(wire[3:])]
        ([], [7])
    """

    def __init__(self, max_encoded: int = MAX_ENCODED):
        self._buf = bytearray()
        self._overflow = False
        self.max_encoded = max_encoded
        self.errors = 0

    def reset(self) -> None:
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes) -> list[Frame | ProtocolError]:
        *complete, tail = bytes(data).split(DELIMITER)
        out: list[Frame | ProtocolError] = []
        for chunk in complete:
            out.extend(self._complete(chunk))
        self._append(tail)
        return out

    def _append(self, chunk: bytes) -> None:
        if not self._overflow:
            self._buf += chunk
            if len(self._buf) > self.max_encoded:
                self._overflow = True
                self._buf.clear()

    def _complete(self, chunk: bytes) -> list[Frame | ProtocolError]:
        self._append(chunk)
        overflow, enc = self._overflow, bytes(self._buf)
        self.reset()
        if not overflow and not enc:
            return []
        try:
            if overflow:
                raise ProtocolError(f"frame longer than {self.max_encoded} bytes", NakReason.BAD_LENGTH)
            return [Frame.unpack(cobs_decode(enc))]
        except ProtocolError as exc:
            self.errors += 1
            return [exc]


# -- messages -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class WirePulse:
    """One valve opening inside an uploaded step: airbag index, :class:`Valve`, open time in ms."""

    airbag: int
    valve: int
    open_ms: int


@dataclasses.dataclass(frozen=True)
class WireStep:
    """One step as uploaded: its pulses (all open together) and the settle time after them, ms."""

    pulses: tuple[WirePulse, ...]
    settle_ms: int = 0

    @classmethod
    def from_step(cls, step) -> WireStep:
        """From a :class:`torchcont.actuation.Step`."""
        pulses = tuple(WirePulse(p.airbag, int(Valve.from_action(p.action)), p.open_ms) for p in step.pulses)
        return cls(pulses=pulses, settle_ms=step.settle_ms)

    @property
    def duration_ms(self) -> int:
        return max((p.open_ms for p in self.pulses), default=0) + self.settle_ms

    def pack(self) -> bytes:
        """The step record; ``ValueError`` (see :func:`check_step`) if a field does not fit."""
        check_step(self)
        out = bytearray(struct.pack("<HB", self.settle_ms, len(self.pulses)))
        for p in self.pulses:
            out += struct.pack("<BBH", p.airbag, p.valve, p.open_ms)
        return bytes(out)

    @classmethod
    def unpack_from(cls, data: bytes, offset: int) -> tuple[WireStep, int]:
        if offset + 3 > len(data):
            raise ProtocolError("truncated step record", NakReason.BAD_LENGTH)
        settle, n = struct.unpack_from("<HB", data, offset)
        offset += 3
        if offset + 4 * n > len(data):
            raise ProtocolError("truncated step record", NakReason.BAD_LENGTH)
        pulses = tuple(WirePulse(*struct.unpack_from("<BBH", data, offset + 4 * j)) for j in range(n))
        return cls(pulses=pulses, settle_ms=settle), offset + 4 * n


class Message:
    """Base of the message dataclasses: a fixed ``FORMAT`` (struct) or custom pack/unpack."""

    TYPE: ClassVar[MsgType]
    FORMAT: ClassVar[str] = "<"

    def pack_payload(self) -> bytes:
        """The payload; ``ValueError`` naming the field if a value does not fit its wire width."""
        values = dataclasses.astuple(self)
        for f, code, v in zip(dataclasses.fields(self), self.FORMAT[1:], values, strict=True):
            check_int(f"{self.TYPE.name} {f.name}", v, 0, FIELD_MAX[code])
        return struct.pack(self.FORMAT, *values)

    @classmethod
    def unpack_payload(cls, payload: bytes) -> Message:
        size = struct.calcsize(cls.FORMAT)
        if len(payload) != size:
            raise ProtocolError(
                f"{cls.TYPE.name} payload must be {size} bytes, got {len(payload)}", NakReason.BAD_LENGTH
            )
        return cls(*struct.unpack(cls.FORMAT, payload))


@dataclasses.dataclass(frozen=True)
class Hello(Message):
    """Host → device: who are you? Claims the device for the frame's session, arms the watchdog, clears a trip."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO


@dataclasses.dataclass(frozen=True)
class HelloReply(Message):
    """Device → host: identity, limits and the boot counter."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO_REPLY
    FORMAT: ClassVar[str] = "<BBBBIBBHHHHHBBH"
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    boot_counter: int
    n_airbags: int
    max_open_valves: int
    min_pulse_ms: int
    max_pulse_ms: int
    max_steps: int
    max_payload: int
    watchdog_ms: int
    watchdog_action: int
    flags: int
    heartbeat_ms: int


@dataclasses.dataclass(frozen=True)
class Config(Message):
    """Host → device: watchdog timeout (ms), action (:class:`WatchdogAction`) and vent time per group (ms)."""

    TYPE: ClassVar[MsgType] = MsgType.CONFIG
    FORMAT: ClassVar[str] = "<HBH"
    watchdog_ms: int
    watchdog_action: int
    vent_ms: int


@dataclasses.dataclass(frozen=True)
class UploadBegin(Message):
    """Host → device: a new schedule of ``n_steps`` steps for run ``run_id`` (≠ 0) follows."""

    TYPE: ClassVar[MsgType] = MsgType.UPLOAD_BEGIN
    FORMAT: ClassVar[str] = "<IH"
    run_id: int
    n_steps: int


@dataclasses.dataclass(frozen=True)
class UploadSteps(Message):
    """Host → device: steps ``first_step`` … ``first_step + len(steps) − 1``."""

    TYPE: ClassVar[MsgType] = MsgType.UPLOAD_STEPS
    first_step: int
    steps: tuple[WireStep, ...]

    def pack_payload(self) -> bytes:
        check_int("UPLOAD_STEPS first_step", self.first_step, 0, U16_MAX)
        check_int("UPLOAD_STEPS count", len(self.steps), 0, U8_MAX)
        return struct.pack("<HB", self.first_step, len(self.steps)) + b"".join(s.pack() for s in self.steps)

    @classmethod
    def unpack_payload(cls, payload: bytes) -> UploadSteps:
        if len(payload) < 3:
            raise ProtocolError("UPLOAD_STEPS payload shorter than 3 bytes", NakReason.BAD_LENGTH)
        first, count = struct.unpack_from("<HB", payload)
        offset, steps = 3, []
        for _ in range(count):
            step, offset = WireStep.unpack_from(payload, offset)
            steps.append(step)
        if offset != len(payload):
            raise ProtocolError(f"UPLOAD_STEPS has {len(payload) - offset} bytes after its steps", NakReason.BAD_LENGTH)
        return cls(first_step=first, steps=tuple(steps))


@dataclasses.dataclass(frozen=True)
class UploadCommit(Message):
    """Host → device: all steps sent; ``steps_crc`` is the CRC-32 of every step record in order."""

    TYPE: ClassVar[MsgType] = MsgType.UPLOAD_COMMIT
    FORMAT: ClassVar[str] = "<I"
    steps_crc: int


@dataclasses.dataclass(frozen=True)
class Execute(Message):
    """Host → device: run the committed schedule ``run_id`` from step ``from_step``."""

    TYPE: ClassVar[MsgType] = MsgType.EXECUTE
    FORMAT: ClassVar[str] = "<IH"
    run_id: int
    from_step: int


@dataclasses.dataclass(frozen=True)
class Status(Message):
    """Host → device: report your state."""

    TYPE: ClassVar[MsgType] = MsgType.STATUS


@dataclasses.dataclass(frozen=True)
class StatusReply(Message):
    """Device → host: state, progress journal, valve bitmaps (bit k = airbag k) and lengths if sensed."""

    TYPE: ClassVar[MsgType] = MsgType.STATUS_REPLY
    HEAD: ClassVar[str] = "<BBIHBIHHIHIIIB"
    state: int
    flags: int
    boot_counter: int
    error_count: int
    last_error: int
    run_id: int
    n_steps: int
    steps_received: int
    progress_run_id: int
    next_step: int
    step_elapsed_ms: int
    inflate_open: int
    deflate_open: int
    lengths_mm: tuple[float, ...] = ()

    def pack_payload(self) -> bytes:
        fields = dataclasses.astuple(self)[:-1]
        for f, code, v in zip(dataclasses.fields(self)[:-1], self.HEAD[1:], fields, strict=False):
            check_int(f"STATUS_REPLY {f.name}", v, 0, FIELD_MAX[code])
        lengths = [round(x * 100) for x in self.lengths_mm]
        if any(not 0 <= v <= 0xFFFF for v in lengths):
            raise ValueError(f"lengths must be in [0, 655.35] mm, got {self.lengths_mm}")
        return struct.pack(self.HEAD, *fields, len(lengths)) + struct.pack(f"<{len(lengths)}H", *lengths)

    @classmethod
    def unpack_payload(cls, payload: bytes) -> StatusReply:
        size = struct.calcsize(cls.HEAD)
        if len(payload) < size:
            raise ProtocolError(f"STATUS_REPLY payload shorter than {size} bytes", NakReason.BAD_LENGTH)
        *fields, n = struct.unpack_from(cls.HEAD, payload)
        if len(payload) != size + 2 * n:
            raise ProtocolError(f"STATUS_REPLY with {n} lengths must be {size + 2 * n} bytes", NakReason.BAD_LENGTH)
        lengths = tuple(v / 100 for v in struct.unpack_from(f"<{n}H", payload, size))
        return cls(*fields, lengths_mm=lengths)

    @property
    def device_state(self) -> DeviceState:
        """The state as a :class:`DeviceState`; ``ValueError`` for a fault code (see :func:`is_fault`)."""
        return DeviceState(self.state)

    @property
    def all_closed(self) -> bool:
        return self.inflate_open == 0 and self.deflate_open == 0


@dataclasses.dataclass(frozen=True)
class Stop(Message):
    """Host → device: emergency stop (every valve closed before the ACK); flag STOP_RELEASE disarms the watchdog."""

    TYPE: ClassVar[MsgType] = MsgType.STOP
    FORMAT: ClassVar[str] = "<B"
    flags: int = 0


@dataclasses.dataclass(frozen=True)
class Heartbeat(Message):
    """Host → device: I am alive (feeds the watchdog). Unanswered, seq :data:`HEARTBEAT_SEQ`, never cached."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT


@dataclasses.dataclass(frozen=True)
class Ack(Message):
    """Device → host: request of type ``request_type`` done; the device's current boot counter."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    FORMAT: ClassVar[str] = "<BI"
    request_type: int
    boot_counter: int


@dataclasses.dataclass(frozen=True)
class Nak(Message):
    """Device → host: request refused for ``reason`` (:class:`NakReason`) with a reason-specific ``detail``."""

    TYPE: ClassVar[MsgType] = MsgType.NAK
    FORMAT: ClassVar[str] = "<BBHI"
    request_type: int
    reason: int
    detail: int
    boot_counter: int


MESSAGES: dict[int, type[Message]] = {
    m.TYPE: m
    for m in (
        Hello,
        HelloReply,
        Config,
        UploadBegin,
        UploadSteps,
        UploadCommit,
        Execute,
        Status,
        StatusReply,
        Stop,
        Heartbeat,
        Ack,
        Nak,
    )
}


def to_frame(msg: Message, seq: int, session: int = 0) -> Frame:
    """The frame carrying ``msg`` with sequence number ``seq`` from (or, for a reply, to) ``session``."""
    return Frame(type=int(msg.TYPE), seq=seq, payload=msg.pack_payload(), session=session)


def encode(msg: Message, seq: int, session: int = 0) -> bytes:
    """Wire bytes of ``msg`` (COBS-framed, with the delimiter).

    Example:
        >>> encode(Ack(MsgType.STOP, boot_counter=3), seq=9, session=5)[-1]
        0
    """
    return to_frame(msg, seq, session).encode()


def parse(frame: Frame) -> Message:
    """The message in a frame; ``ProtocolError`` with BAD_VERSION, UNKNOWN_TYPE or BAD_LENGTH otherwise."""
    if frame.version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {frame.version}, expected {PROTOCOL_VERSION}", NakReason.BAD_VERSION, frame.seq
        )
    cls = MESSAGES.get(frame.type)
    if cls is None:
        raise ProtocolError(f"unknown message type 0x{frame.type:02x}", NakReason.UNKNOWN_TYPE, frame.seq, frame.type)
    try:
        return cls.unpack_payload(frame.payload)
    except ProtocolError as exc:
        exc.seq, exc.type, exc.session = frame.seq, frame.type, frame.session
        raise


def steps_crc(steps: Iterable[WireStep]) -> int:
    """CRC-32 of the concatenated step records (the UPLOAD_COMMIT check)."""
    return crc32(b"".join(s.pack() for s in steps))


def chunk_steps(steps: Sequence[WireStep], max_payload: int = MAX_PAYLOAD) -> list[UploadSteps]:
    """Split steps into UPLOAD_STEPS messages of at most ``max_payload`` payload bytes and 255 steps.

    Example:
        >>> s = WireStep(pulses=(WirePulse(0, Valve.INFLATE, 100),))
        >>> [len(m.steps) for m in chunk_steps([s] * 300, max_payload=512)]
        [72, 72, 72, 72, 12]
    """
    out: list[UploadSteps] = []
    first, cur, size = 0, [], 3
    for k, s in enumerate(steps):
        try:
            n = len(s.pack())
        except ValueError as exc:
            raise ValueError(f"step {k}: {exc}") from None
        if 3 + n > max_payload:
            raise ValueError(f"step {k} needs {3 + n} payload bytes, the device takes {max_payload}")
        if size + n > max_payload or len(cur) == 255:
            out.append(UploadSteps(first, tuple(cur)))
            first, cur, size = k, [], 3
        cur.append(s)
        size += n
    if cur:
        out.append(UploadSteps(first, tuple(cur)))
    return out
