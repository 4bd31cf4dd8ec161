"""Framing: CRC-32, COBS and the frame (header ‖ payload ‖ CRC) of the host ↔ STM32 protocol.

On the wire a frame is ``COBS(header ‖ payload ‖ crc) ‖ 0x00`` (the layout is in
:mod:`torchcont.hardware.protocol`); this module knows nothing of what a payload means.
"""

from __future__ import annotations

import dataclasses
import zlib

from .codes import (
    CRC,
    DELIMITER,
    HEADER,
    MAX_ENCODED,
    MAX_PAYLOAD,
    MIN_FRAME,
    OVERHEAD,
    PROTOCOL_VERSION,
    U32_MAX,
    NakReason,
    ProtocolError,
    check_int,
)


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
        >>> wire = Frame(type=0x09, seq=7).encode()  # a HEARTBEAT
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
