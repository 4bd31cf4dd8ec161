"""The host ↔ lower-computer (STM32) binary protocol: COBS framing, CRC-32, frames and messages.

Pure Python (no pyserial). The normative description, with golden test vectors, is
``docs/protocol.md``; this module is its reference implementation and the tests hold the two equal. It
gathers three modules: :mod:`~torchcont.hardware.codes` (message types, NAK reasons, states, flags,
field ranges), :mod:`~torchcont.hardware.framing` (CRC-32, COBS, :class:`Frame`, :class:`FrameReader`)
and :mod:`~torchcont.hardware.messages` (the message dataclasses, :func:`encode`, :func:`parse`).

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

from .codes import (
    CAP_LENGTHS_SENSED,
    CAP_PROGRESS_RETAINED,
    CAP_TRACKER,
    CRC,
    DELIMITER,
    FAULT_MIN,
    FIELD_MAX,
    FLAG_LENGTHS_SENSED,
    FLAG_OWNED,
    FLAG_OWNER,
    FLAG_REBOOTED,
    FLAG_WATCHDOG_ARMED,
    FLAG_WATCHDOG_TRIPPED,
    HEADER,
    HEARTBEAT_SEQ,
    MAX_AIRBAGS,
    MAX_ENCODED,
    MAX_FRAME,
    MAX_MARKERS,
    MAX_PAYLOAD,
    MIN_FRAME,
    OVERHEAD,
    PROTOCOL_VERSION,
    STOP_RELEASE,
    TRACKER_MARKERS,
    TRACKER_UNIT_MM,
    TRACKER_VALID,
    U8_MAX,
    U16_MAX,
    U32_MAX,
    WATCHDOG_MAX_MS,
    WATCHDOG_MIN_MS,
    DeviceState,
    MsgType,
    NakReason,
    ProtocolError,
    Valve,
    WatchdogAction,
    check_int,
    check_watchdog_ms,
    is_fault,
    seq_newer,
    state_name,
    watchdog_action,
)
from .framing import (
    Frame,
    FrameReader,
    cobs_decode,
    cobs_encode,
    crc32,
)
from .messages import (
    MESSAGES,
    Ack,
    Config,
    Execute,
    Heartbeat,
    Hello,
    HelloReply,
    Message,
    Nak,
    Status,
    StatusReply,
    Stop,
    Tracker,
    TrackerReply,
    UploadBegin,
    UploadCommit,
    UploadSteps,
    WirePulse,
    WireStep,
    check_step,
    chunk_steps,
    encode,
    field_max,
    parse,
    steps_crc,
    to_frame,
)

__all__ = [
    "PROTOCOL_VERSION",
    "HEADER",
    "CRC",
    "OVERHEAD",
    "MIN_FRAME",
    "MAX_PAYLOAD",
    "MAX_FRAME",
    "MAX_ENCODED",
    "MAX_AIRBAGS",
    "DELIMITER",
    "U8_MAX",
    "U16_MAX",
    "U32_MAX",
    "FIELD_MAX",
    "WATCHDOG_MIN_MS",
    "WATCHDOG_MAX_MS",
    "HEARTBEAT_SEQ",
    "FAULT_MIN",
    "MsgType",
    "NakReason",
    "DeviceState",
    "WatchdogAction",
    "Valve",
    "FLAG_WATCHDOG_ARMED",
    "FLAG_LENGTHS_SENSED",
    "FLAG_REBOOTED",
    "FLAG_WATCHDOG_TRIPPED",
    "FLAG_OWNED",
    "FLAG_OWNER",
    "CAP_LENGTHS_SENSED",
    "CAP_PROGRESS_RETAINED",
    "CAP_TRACKER",
    "TRACKER_MARKERS",
    "TRACKER_VALID",
    "TRACKER_UNIT_MM",
    "MAX_MARKERS",
    "STOP_RELEASE",
    "state_name",
    "is_fault",
    "ProtocolError",
    "check_int",
    "field_max",
    "watchdog_action",
    "check_watchdog_ms",
    "seq_newer",
    "check_step",
    "crc32",
    "cobs_encode",
    "cobs_decode",
    "Frame",
    "FrameReader",
    "WirePulse",
    "WireStep",
    "Message",
    "Hello",
    "HelloReply",
    "Config",
    "UploadBegin",
    "UploadSteps",
    "UploadCommit",
    "Execute",
    "Status",
    "StatusReply",
    "Stop",
    "Heartbeat",
    "Tracker",
    "TrackerReply",
    "Ack",
    "Nak",
    "MESSAGES",
    "to_frame",
    "encode",
    "parse",
    "steps_crc",
    "chunk_steps",
]
