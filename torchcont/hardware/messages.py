"""The protocol's messages: one dataclass per message type, its payload encoding, and step records.

A message is packed into a :class:`~torchcont.hardware.framing.Frame` by :func:`to_frame` /
:func:`encode` and read back by :func:`parse`; the field layouts are in ``docs/protocol.md``.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Iterable, Sequence
from typing import ClassVar

from .codes import (
    FIELD_MAX,
    MAX_MARKERS,
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    TRACKER_UNIT_MM,
    TRACKER_VALID,
    U8_MAX,
    U16_MAX,
    DeviceState,
    MsgType,
    NakReason,
    ProtocolError,
    Valve,
    check_int,
)
from .framing import Frame, crc32


# -- field ranges ---------------------------------------------------------------------------------
def field_max(cls: type[Message], name: str) -> int:
    """The largest value field ``name`` of fixed-format message ``cls`` can carry (from its ``FORMAT``).

    Example:
        >>> field_max(Config, "vent_ms"), field_max(UploadBegin, "run_id")
        (65535, 4294967295)
    """
    names = [f.name for f in dataclasses.fields(cls)]
    return FIELD_MAX[cls.FORMAT[1 + names.index(name)]]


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
class Tracker(Message):
    """Host → device: the latest tip sample of the tracker (``flags`` bit 0: with the markers). Read-only."""

    TYPE: ClassVar[MsgType] = MsgType.TRACKER
    FORMAT: ClassVar[str] = "<B"
    flags: int = 0


_I32 = 0x7FFF_FFFF


@dataclasses.dataclass(frozen=True)
class TrackerReply(Message):
    """Device → host: one tracker sample, its device timestamps and whether it is valid.

    Attributes:
        status: bit 0 :data:`TRACKER_VALID` (clear: a dropout, the position fields are 0).
        boot_counter: the device's boot counter.
        sample_ms: device clock when the sample was taken (the tracker's latency before ``now_ms``), ms.
        now_ms: device clock when the reply was built, ms (u32, wraps after 49.7 days).
        tip_mm: (x, y, z) tip position, mm, world frame, carried as i32 in 0.01 mm.
        markers_mm: marker positions, mm (empty unless asked for), each as the tip.
    """

    TYPE: ClassVar[MsgType] = MsgType.TRACKER_REPLY
    HEAD: ClassVar[str] = "<BBIIIiii"
    status: int
    boot_counter: int
    sample_ms: int
    now_ms: int
    tip_mm: tuple[float, float, float]
    markers_mm: tuple[tuple[float, float, float], ...] = ()

    @property
    def valid(self) -> bool:
        return bool(self.status & TRACKER_VALID)

    def pack_payload(self) -> bytes:
        check_int("TRACKER_REPLY status", self.status, 0, U8_MAX)
        check_int("TRACKER_REPLY markers", len(self.markers_mm), 0, MAX_MARKERS)
        for name in ("boot_counter", "sample_ms", "now_ms"):
            check_int(f"TRACKER_REPLY {name}", getattr(self, name), 0, FIELD_MAX["I"])
        units = []
        for p in (self.tip_mm, *self.markers_mm):
            if len(p) != 3:
                raise ValueError(f"TRACKER_REPLY positions need 3 coordinates, got {len(p)}")
            for x in p:
                v = round(x / TRACKER_UNIT_MM)
                if not -_I32 <= v <= _I32:
                    raise ValueError(f"TRACKER_REPLY coordinates must be within ±21474836.47 mm, got {x}")
                units.append(v)
        n = len(self.markers_mm)
        head = struct.pack(self.HEAD, self.status, n, self.boot_counter, self.sample_ms, self.now_ms, *units[:3])
        return head + struct.pack(f"<{3 * n}i", *units[3:])

    @classmethod
    def unpack_payload(cls, payload: bytes) -> TrackerReply:
        size = struct.calcsize(cls.HEAD)
        if len(payload) < size:
            raise ProtocolError(f"TRACKER_REPLY payload shorter than {size} bytes", NakReason.BAD_LENGTH)
        status, n, boot, sample, now, *tip = struct.unpack_from(cls.HEAD, payload)
        if len(payload) != size + 12 * n:
            raise ProtocolError(f"TRACKER_REPLY with {n} markers must be {size + 12 * n} bytes", NakReason.BAD_LENGTH)
        flat = struct.unpack_from(f"<{3 * n}i", payload, size)
        markers = tuple(tuple(v * TRACKER_UNIT_MM for v in flat[3 * k : 3 * k + 3]) for k in range(n))
        return cls(status, boot, sample, now, tuple(v * TRACKER_UNIT_MM for v in tip), markers)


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
        Tracker,
        TrackerReply,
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
