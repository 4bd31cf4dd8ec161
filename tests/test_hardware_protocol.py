"""The wire codec: COBS, CRC-32, frames, messages; golden vectors shared with docs/protocol.md."""

from __future__ import annotations

import re
import shutil
import struct
import subprocess
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchcont.hardware import protocol as P
from torchcont.hardware.protocol import (
    Ack,
    Config,
    Execute,
    Frame,
    FrameReader,
    Heartbeat,
    Hello,
    HelloReply,
    MsgType,
    Nak,
    NakReason,
    ProtocolError,
    Status,
    StatusReply,
    Stop,
    UploadBegin,
    UploadCommit,
    UploadSteps,
    Valve,
    WirePulse,
    WireStep,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
RUN = 0x12345678
STEPS = (
    WireStep((WirePulse(0, Valve.INFLATE, 120), WirePulse(4, Valve.DEFLATE, 80)), settle_ms=50),
    WireStep((WirePulse(29, Valve.INFLATE, 20000),), settle_ms=0),
)
SESSION, OTHER = 0x00C0FFEE, 0x5EC0DD00  # the host's session token (a zero byte, for COBS) and another host's
# the messages behind docs/protocol.md §11 (name -> message, seq, session)
GOLDEN = {
    "HELLO seq=1": (Hello(), 1, SESSION),
    "HELLO_REPLY seq=1": (HelloReply(2, 2, 0, 0, 0, 30, 6, 20, 20000, 4096, 512, 1000, 0, 3, 200), 1, SESSION),
    "CONFIG seq=2": (Config(1000, 1, 3000), 2, SESSION),
    "UPLOAD_BEGIN seq=3": (UploadBegin(RUN, 2), 3, SESSION),
    "UPLOAD_STEPS seq=4": (UploadSteps(0, STEPS), 4, SESSION),
    "UPLOAD_COMMIT seq=5": (UploadCommit(0xB73D4D23), 5, SESSION),
    "EXECUTE seq=6": (Execute(RUN, 0), 6, SESSION),
    "ACK seq=6": (Ack(MsgType.EXECUTE, 2), 6, SESSION),
    "STATUS seq=7": (Status(), 7, SESSION),
    "STATUS_REPLY seq=7": (
        StatusReply(3, 0x33, 2, 1, 1, RUN, 2, 2, RUN, 1, 40, 1 << 29, 0, (50.0, 62.5, 35.0)),
        7,
        SESSION,
    ),
    "STOP seq=8": (Stop(P.STOP_RELEASE), 8, SESSION),
    "NAK seq=9": (Nak(MsgType.EXECUTE, NakReason.ALREADY_EXECUTED, 1, 2), 9, SESSION),
    "HEARTBEAT seq=0": (Heartbeat(), P.HEARTBEAT_SEQ, SESSION),
    "HELLO seq=40 (another host)": (Hello(), 40, OTHER),
    "NAK seq=40 (another host)": (Nak(MsgType.HELLO, NakReason.NOT_OWNER, 1000, 2), 40, OTHER),
    "TRACKER seq=10": (P.Tracker(P.TRACKER_MARKERS), 10, SESSION),
    "TRACKER_REPLY seq=10": (
        P.TrackerReply(P.TRACKER_VALID, 2, 12340, 12360, (150.25, -20.5, -960.0), ((0.0, 0.0, 0.0),)),
        10,
        SESSION,
    ),
}


def doc_vectors() -> dict[str, tuple[bytes, bytes]]:
    text = DOC.read_text()
    block = text.split("<!-- golden:begin -->", 1)[1].split("<!-- golden:end -->", 1)[0]
    out, name = {}, None
    for line in block.splitlines():
        if line.startswith("```") or not line.strip():
            continue
        m = re.match(r"\s+(frame|wire):\s+([0-9a-f ]+)$", line)
        if m is None:
            name = line.strip()
            out[name] = {}
        else:
            out[name][m.group(1)] = bytes.fromhex(m.group(2))
    return {k: (v["frame"], v["wire"]) for k, v in out.items()}


# -- CRC and COBS ---------------------------------------------------------------------------------
def test_crc_check_value_and_parameters():
    assert P.crc32(b"123456789") == 0xCBF43926  # CRC-32/ISO-HDLC check value
    assert "0xCBF43926" in DOC.read_text()

    def bitwise(data: bytes) -> int:  # independent implementation from the parameters in the doc
        c = 0xFFFFFFFF
        for b in data:
            c ^= b
            for _ in range(8):
                c = (c >> 1) ^ (0xEDB88320 if c & 1 else 0)
        return c ^ 0xFFFFFFFF

    for data in (b"", b"\x00", b"torchcont", bytes(range(256))):
        assert P.crc32(data) == bitwise(data)


@pytest.mark.parametrize(
    "raw, enc",
    [  # the examples of Cheshire & Baker / Wikipedia
        ("00", "01 01"),
        ("00 00", "01 01 01"),
        ("00 11 00", "01 02 11 01"),
        ("11 22 00 33", "03 11 22 02 33"),
        ("11 22 33 44", "05 11 22 33 44"),
        ("11 00 00 00", "02 11 01 01 01"),
        ("", "01"),
    ],
)
def test_cobs_known_vectors(raw, enc):
    assert P.cobs_encode(bytes.fromhex(raw)) == bytes.fromhex(enc)
    assert P.cobs_decode(bytes.fromhex(enc)) == bytes.fromhex(raw)


def test_cobs_long_blocks():
    data = bytes(range(1, 255))  # 254 non-zero bytes: one full block
    enc = P.cobs_encode(data)
    assert enc[0] == 0xFF and enc[1:255] == data and enc[255:] == b"\x01"
    assert P.cobs_decode(enc) == data
    assert P.cobs_decode(enc[:255]) == data  # the canonical form without the empty last block
    data = bytes(range(256))  # Wikipedia example 7
    assert P.cobs_encode(data)[:2] == b"\x01\xff"


@pytest.mark.parametrize("enc", ["00", "03 11", "02 11 00", "05 11 22 33"])
def test_cobs_rejects_malformed(enc):
    with pytest.raises(ProtocolError) as e:
        P.cobs_decode(bytes.fromhex(enc))
    assert e.value.reason == NakReason.BAD_CRC


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=700))
def test_cobs_round_trip(data):
    enc = P.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert P.cobs_decode(enc) == data


# -- frames ---------------------------------------------------------------------------------------
frames = st.builds(
    Frame,
    type=st.integers(0, 255),
    seq=st.integers(0, 0xFFFF),
    payload=st.binary(max_size=P.MAX_PAYLOAD),
    session=st.integers(0, 0xFFFFFFFF),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(frames, min_size=1, max_size=4), st.data())
def test_frames_round_trip_through_a_split_stream(fs, data):
    wire = b"".join(f.encode() for f in fs)
    assert wire.count(0) == len(fs)  # one delimiter per frame, nothing else is zero
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=6)))
    reader, out = FrameReader(), []
    for a, b in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        out += reader.feed(wire[a:b])
    assert out == fs


@settings(max_examples=100, deadline=None)
@given(frames, st.integers(0, 10**6), st.integers(1, 255))
def test_random_single_byte_corruption_is_detected(frame, where, xor):
    wire = bytearray(frame.encode())
    wire[where % (len(wire) - 1)] ^= xor
    out = FrameReader().feed(bytes(wire) + b"\x00")
    assert not any(isinstance(x, Frame) for x in out)


EXHAUSTIVE = ["HELLO seq=1", "UPLOAD_STEPS seq=4", "STATUS_REPLY seq=7", "NAK seq=9", "HEARTBEAT seq=0"]


@pytest.mark.parametrize("name", EXHAUSTIVE)
def test_every_single_byte_corruption_of_the_wire_is_detected(name):
    """All 255 wrong values at every position of the encoded frame, delimiter included."""
    msg, seq, session = GOLDEN[name]
    wire = P.encode(msg, seq, session)
    follower = P.encode(Heartbeat(), 1234, OTHER)
    n = 0
    for i in range(len(wire)):
        for v in range(256):
            if v == wire[i]:
                continue
            bad = wire[:i] + bytes([v]) + wire[i + 1 :]
            # the receiver sees the corrupted frame and then a good one; nothing but the good one may pass
            out = FrameReader().feed(bad + follower)
            accepted = [x for x in out if isinstance(x, Frame)]
            if i == len(wire) - 1 and v != 0:  # delimiter lost: the two frames merge and are both rejected
                assert accepted == []
            else:
                assert accepted == [Frame.unpack(P.cobs_decode(follower[:-1]))], (i, v)
            n += 1
    assert n == 255 * len(wire)


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_every_single_byte_corruption_of_the_frame_is_detected(name):
    """Before COBS: CRC-32 catches every error burst of ≤ 32 bits, so every changed byte."""
    msg, seq, session = GOLDEN[name]
    raw = P.to_frame(msg, seq, session).pack()
    for i in range(len(raw)):
        for v in range(256):
            if v != raw[i]:
                with pytest.raises(ProtocolError):
                    Frame.unpack(raw[:i] + bytes([v]) + raw[i + 1 :])


def test_frame_errors_name_the_reason():
    raw = P.to_frame(Heartbeat(), 5).pack()
    with pytest.raises(ProtocolError, match="shorter") as e:
        Frame.unpack(raw[:5])
    assert e.value.reason == NakReason.BAD_CRC
    # a frame whose length field lies, but with a correct CRC (a buggy sender)
    body = struct.pack("<BBHIH", P.PROTOCOL_VERSION, MsgType.HEARTBEAT, 5, 9, 3)
    with pytest.raises(ProtocolError, match="length field") as e:
        Frame.unpack(body + P.CRC.pack(P.crc32(body)))
    assert e.value.reason == NakReason.BAD_LENGTH and (e.value.seq, e.value.session) == (5, 9)
    # a good CRC but shorter than this version's header
    body = struct.pack("<BBHH", P.PROTOCOL_VERSION, MsgType.HEARTBEAT, 5, 0)
    with pytest.raises(ProtocolError, match="shorter than the 14") as e:
        Frame.unpack(body + P.CRC.pack(P.crc32(body)))
    assert e.value.reason == NakReason.BAD_LENGTH
    with pytest.raises(ValueError, match="payload must be at most 512"):
        Frame(1, 1, bytes(513)).pack()


def test_reader_discards_overlong_frames_and_recovers():
    reader = FrameReader()
    out = reader.feed(b"\x01" * (P.MAX_ENCODED + 10))
    assert out == []
    out = reader.feed(b"\x00" + P.encode(Status(), 3))
    assert isinstance(out[0], ProtocolError) and out[0].reason == NakReason.BAD_LENGTH
    assert isinstance(out[1], Frame) and out[1].seq == 3
    assert reader.feed(b"\x00\x00") == []  # empty frames are ignored


# -- messages -------------------------------------------------------------------------------------
pulses = st.builds(WirePulse, st.integers(0, 255), st.sampled_from([1, 2]), st.integers(0, 0xFFFF))
steps = st.builds(WireStep, st.lists(pulses, max_size=8).map(tuple), st.integers(0, 0xFFFF))
u8, u16, u32 = st.integers(0, 255), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF)
messages = st.one_of(
    st.just(Hello()),
    st.just(Status()),
    st.just(Heartbeat()),
    st.builds(HelloReply, *[u8] * 4, u32, u8, u8, u16, u16, u16, u16, u16, u8, u8, u16),
    st.builds(Config, u16, u8, u16),
    st.builds(UploadBegin, u32, u16),
    st.builds(UploadSteps, u16, st.lists(steps, max_size=10).map(tuple)),
    st.builds(UploadCommit, u32),
    st.builds(Execute, u32, u16),
    st.builds(
        StatusReply,
        u8,
        u8,
        u32,
        u16,
        u8,
        u32,
        u16,
        u16,
        u32,
        u16,
        u32,
        u32,
        u32,
        st.lists(st.integers(0, 65535).map(lambda v: v / 100), max_size=32).map(tuple),
    ),
    st.builds(Stop, u8),
    st.builds(Ack, u8, u32),
    st.builds(Nak, u8, u8, u16, u32),
)


@settings(max_examples=300, deadline=None)
@given(messages, u16, u32)
def test_messages_round_trip(msg, seq, session):
    [frame] = FrameReader().feed(P.encode(msg, seq, session))
    assert (frame.seq, frame.session, frame.type) == (seq, session, msg.TYPE)
    assert P.parse(frame) == msg


def test_state_names_and_faults():
    assert [P.state_name(s) for s in (0, 3, 6)] == ["idle", "running", "watchdog"]
    assert P.state_name(200) == "fault 200" and P.state_name(0x80) == "fault 128"
    assert P.state_name(7) == "unknown state 7"
    assert [P.is_fault(s) for s in (0, 6, 7, 127, 128, 200, 255)] == [False, False, True, True, True, True, True]
    with pytest.raises(ValueError, match="session must be an integer in"):
        Frame(1, 1, session=2**32).pack()


@pytest.mark.parametrize("msg", [HelloReply(*[1] * 15), Execute(1, 2), Ack(1, 2), Nak(1, 2, 3, 4), Config(1, 2, 3)])
def test_wrong_payload_size_is_bad_length(msg):
    payload = msg.pack_payload()
    for bad in (payload[:-1], payload + b"\x01"):
        with pytest.raises(ProtocolError, match="payload must be") as e:
            P.parse(Frame(msg.TYPE, 3, bad))
        assert e.value.reason == NakReason.BAD_LENGTH and e.value.seq == 3


def test_parse_rejects_unknown_types_versions_and_truncated_steps():
    with pytest.raises(ProtocolError, match="unknown message type 0x42") as e:
        P.parse(Frame(0x42, 1))
    assert e.value.reason == NakReason.UNKNOWN_TYPE
    with pytest.raises(ProtocolError, match="protocol version 3") as e:
        P.parse(Frame(MsgType.HELLO, 1, version=3))
    assert e.value.reason == NakReason.BAD_VERSION
    # a version 1 frame (6-byte header, no session) is recognised as such, not as a bad length
    v1 = struct.pack("<BBHH", 1, MsgType.HELLO, 7, 0)
    frame = Frame.unpack(v1 + P.CRC.pack(P.crc32(v1)))
    assert (frame.version, frame.type, frame.seq) == (1, MsgType.HELLO, 7)
    with pytest.raises(ProtocolError, match="protocol version 1, expected 2") as e:
        P.parse(frame)
    assert e.value.reason == NakReason.BAD_VERSION and e.value.seq == 7
    payload = UploadSteps(0, STEPS).pack_payload()
    for bad in (payload[:-1], payload + b"\x00", payload[:2]):
        with pytest.raises(ProtocolError) as e:
            P.parse(Frame(MsgType.UPLOAD_STEPS, 1, bad))
        assert e.value.reason == NakReason.BAD_LENGTH
    with pytest.raises(ValueError, match="lengths must be in"):
        StatusReply(*[0] * 13, lengths_mm=(700.0,)).pack_payload()


@settings(max_examples=50, deadline=None)
@given(st.lists(steps, min_size=1, max_size=300), st.integers(40, 512))
def test_chunks_fit_the_payload_and_keep_the_steps(ws, max_payload):
    if any(3 + len(s.pack()) > max_payload for s in ws):
        with pytest.raises(ValueError, match="payload bytes"):
            P.chunk_steps(ws, max_payload)
        return
    chunks = P.chunk_steps(ws, max_payload)
    assert all(len(c.pack_payload()) <= max_payload and len(c.steps) <= 255 for c in chunks)
    assert [s for c in chunks for s in c.steps] == ws
    assert [c.first_step for c in chunks] == [sum(len(c.steps) for c in chunks[:k]) for k in range(len(chunks))]


def test_wire_step_from_schedule_step():
    from torchcont.actuation import Pulse, Step

    s = WireStep.from_step(Step((Pulse(3, "deflate", 250), Pulse(7, "inflate", 20)), settle_ms=9))
    assert s == WireStep((WirePulse(3, Valve.DEFLATE, 250), WirePulse(7, Valve.INFLATE, 20)), 9)
    assert s.duration_ms == 259
    with pytest.raises(ValueError, match="wire format"):
        WireStep((WirePulse(300, 1, 20),)).pack()


@pytest.mark.parametrize(
    "msg, message",
    [
        (P.Config(70_000, 0, 3000), r"CONFIG watchdog_ms must be an integer in \[0, 65535\], got 70000"),
        (P.Config(1000, 0, -1), r"CONFIG vent_ms must be an integer in \[0, 65535\], got -1"),
        (P.UploadBegin(2**32, 1), r"UPLOAD_BEGIN run_id must be an integer in \[0, 4294967295\]"),
        (P.Execute(7, 1.5), r"EXECUTE from_step must be an integer in \[0, 65535\], got 1.5"),
        (P.Stop(True), r"STOP flags must be an integer in \[0, 255\], got True"),
        (P.UploadSteps(0, (WireStep((), settle_ms=70_000),)), "does not fit the wire format: settle_ms"),
    ],
    ids=["watchdog_ms", "vent_ms", "run_id", "from_step", "flags", "settle_ms"],
)
def test_fields_beyond_their_wire_width_are_value_errors_naming_the_field(msg, message):
    with pytest.raises(ValueError, match=message):
        P.encode(msg, seq=1)


def test_range_helpers_name_the_field_and_the_step():
    assert P.field_max(P.Config, "watchdog_action") == 255 and P.field_max(P.HelloReply, "boot_counter") == 2**32 - 1
    assert P.check_watchdog_ms(50) == 50
    with pytest.raises(ValueError, match=r"--watchdog-ms must be an integer in \[50, 60000\] ms, got 70000"):
        P.check_watchdog_ms(70_000, "--watchdog-ms")
    assert P.watchdog_action("VENT") is P.WatchdogAction.VENT and P.watchdog_action(0) is P.WatchdogAction.HOLD
    for bad in ("bogus", 2, True, None):
        with pytest.raises(ValueError, match="watchdog_action must be 'hold' or 'vent'"):
            P.watchdog_action(bad)
    ok = WireStep((WirePulse(0, Valve.INFLATE, 20),))
    with pytest.raises(ValueError, match=r"step 1: does not fit the wire format: pulse 0 open_ms .* got 70000"):
        P.chunk_steps([ok, WireStep((WirePulse(0, Valve.INFLATE, 70_000),))])


# -- golden vectors -------------------------------------------------------------------------------
def test_golden_vectors_equal_the_document():
    vectors = doc_vectors()
    assert set(vectors) == set(GOLDEN)
    assert P.steps_crc(STEPS) == 0xB73D4D23
    for name, (frame_bytes, wire) in vectors.items():
        msg, seq, session = GOLDEN[name]
        assert P.to_frame(msg, seq, session).pack() == frame_bytes, name
        assert P.encode(msg, seq, session) == wire, name
        [frame] = FrameReader().feed(wire)
        assert P.parse(frame) == msg and (frame.seq, frame.session) == (seq, session), name


def test_document_sizes_match_the_codec():
    text = DOC.read_text()
    assert struct.calcsize(HelloReply.FORMAT) == 24 and "— 24 bytes" in text
    assert struct.calcsize(StatusReply.HEAD) == 36 and "36 + 2·n_lengths bytes" in text
    for t in MsgType:
        assert re.search(rf"\|\s*0x{t:02x}\s*\|\s*{t.name}\s*\|", text), t
    for r in NakReason:
        assert re.search(rf"\|\s*{r.value}\s*\|\s*{r.name}\s*\|", text), r


def test_c_reference_in_the_document_agrees(tmp_path):
    """Compile the C routines of docs/protocol.md and compare them with the Python codec."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    code = "\n".join(re.findall(r"```c\n(.*?)```", DOC.read_text(), re.S))
    main = r"""
#include <stdio.h>
int main(void) {
    static uint8_t buf[4096], enc[4200], dec[4200]; size_t n = 0; int c;
    while ((c = getchar()) != EOF) buf[n++] = (uint8_t)c;
    size_t m = cobs_encode(buf, n, enc);
    int k = cobs_decode(enc, m, dec);
    printf("%08x %d ", crc32(buf, n), k == (int)n && memcmp(dec, buf, n) == 0);
    for (size_t i = 0; i < m; i++) printf("%02x", enc[i]);
    printf("\n");
    return 0;
}
"""
    src = tmp_path / "ref.c"
    src.write_text("#include <stdint.h>\n#include <stddef.h>\n#include <string.h>\n" + code + main)
    exe = tmp_path / "ref"
    subprocess.run([cc, "-std=c99", "-O1", "-o", str(exe), str(src)], check=True, capture_output=True, timeout=60)
    cases = [b"", b"123456789", b"\x00", bytes(range(1, 255)), bytes(range(256)) * 3]
    cases += [P.to_frame(m, s, t).pack() for m, s, t in GOLDEN.values()]
    for data in cases:
        out = subprocess.run([str(exe)], input=data, capture_output=True, check=True, timeout=10).stdout.split()
        assert int(out[0], 16) == P.crc32(data)
        assert out[1] == b"1"
        assert bytes.fromhex(out[2].decode()) == P.cobs_encode(data)
