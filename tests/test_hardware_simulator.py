"""The simulated lower computer: airbag model, firmware rules (on a fake clock), watchdog, STOP, transports."""

from __future__ import annotations

import math
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchcont.hardware import protocol as P
from torchcont.hardware.driver import Device
from torchcont.hardware.protocol import DeviceState, MsgType, NakReason, Valve, WatchdogAction, WirePulse, WireStep
from torchcont.hardware.simulator import AirbagModel, DeviceConfig, Faults, Firmware, SimulatedDevice, plan_lengths

MODEL = AirbagModel()


# -- airbag model ---------------------------------------------------------------------------------
def test_airbag_model_closed_form_and_bounds():
    m = MODEL
    # inflating from 35 mm: ℓ = 110 − 75 exp(−t/1500), independent evaluation
    assert m.length_after(35.0, "inflate", 1500.0) == pytest.approx(110 - 75 * math.exp(-1))
    assert m.length_after(100.0, "deflate", 1000.0) == pytest.approx(25 + 75 * math.exp(-1))
    assert m.length_after(60.0, "inflate", 1e6) == 100.0 and m.length_after(60.0, "deflate", 1e6) == 35.0
    assert m.length_after(60.0, "inflate", 0.0) == 60.0
    with pytest.raises(ValueError, match="action must be"):
        m.length_after(60.0, "open", 10)
    with pytest.raises(ValueError, match="outside"):
        m.time_to(20.0, 50.0)
    with pytest.raises(ValueError, match="asymptote"):
        AirbagModel(asymptote_inflate_mm=90.0)
    # Fig. 5 scale: a full stroke takes seconds, inflation slower than deflation (placeholder defaults)
    assert 2000 < m.time_to(35.0, 100.0)[1] < 4000 and 1000 < m.time_to(100.0, 35.0)[1] < 3000


@settings(max_examples=200, deadline=None)
@given(
    st.floats(35.0, 100.0),
    st.floats(35.0, 100.0),
    st.floats(0.0, 5000.0),
    st.floats(0.0, 5000.0),
    st.sampled_from(["inflate", "deflate"]),
)
def test_airbag_model_is_monotone_composes_and_inverts(a, b, t1, t2, action):
    m = MODEL
    one = m.length_after(a, action, t1 + t2)
    two = m.length_after(m.length_after(a, action, t1), action, t2)
    assert one == pytest.approx(two, abs=1e-9)  # a split pulse gives the same length (needed for resumes)
    if action == "inflate":
        assert m.length_after(a, action, t1) >= a - 1e-12
    else:
        assert m.length_after(a, action, t1) <= a + 1e-12
    act, ms = m.time_to(a, b)
    assert act == ("inflate" if b >= a else "deflate")
    assert m.length_after(a, act, ms) == pytest.approx(b, abs=1e-9)


def test_plan_lengths_respects_limits_and_predicts_lengths():
    s = plan_lengths(MODEL, [35.0] * 30, [[70.0] * 30, [50.0] * 12 + [35.0] * 18])
    assert all(len(step.pulses) <= 6 for step in s.steps)
    assert all(p.open_ms >= 20 for step in s.steps for p in step.pulses)
    assert s.steps[-1].lengths_mm == pytest.approx([50.0] * 12 + [35.0] * 18, abs=0.05)  # ms rounding only
    with pytest.raises(ValueError, match="must have 30 lengths"):
        plan_lengths(MODEL, [35.0] * 30, [[50.0] * 29])


# -- firmware on a fake clock ---------------------------------------------------------------------
class Host:
    """Drive a Firmware directly with frames and a fake wall clock, as session ``session``."""

    def __init__(self, fw: Firmware, now: float = 0.0, session: int = 0x5E55):
        self.fw, self.now, self.seq, self.session = fw, now, 0, session

    def send(self, msg: P.Message, seq: int | None = None) -> P.Message | None:
        if seq is None:
            self.seq += 1
            seq = self.seq
        elif P.seq_newer(seq, self.seq):
            self.seq = seq  # later requests are numbered on from here, as a host does
        return self.raw(P.to_frame(msg, seq, self.session))

    def raw(self, frame) -> P.Message | None:
        wire = self.fw.handle(frame, self.now)
        if wire is None:
            return None
        [reply] = P.FrameReader().feed(wire)
        assert (reply.seq, reply.session) == (frame.seq, frame.session)  # a reply goes to its requester
        return P.parse(reply)

    def other(self, session: int) -> Host:
        """Another host on the same device and clock."""
        h = Host(self.fw, self.now, session)
        h.seq = 1000
        return h

    def wait(self, seconds: float) -> None:
        self.now += seconds
        self.fw.tick(self.now)


def firmware(**kw) -> tuple[Firmware, Host]:
    scale = kw.pop("time_scale", 1.0)
    faults = kw.pop("faults", None)
    kw.setdefault("watchdog_ms", 60_000)  # tests that want the watchdog set it
    fw = Firmware(DeviceConfig(**kw), time_scale=scale, faults=faults, now=0.0)
    return fw, Host(fw)


def steps(*pulses_per_step, settle=0):
    return tuple(WireStep(tuple(WirePulse(*p) for p in ps), settle) for ps in pulses_per_step)


def upload(h: Host, run_id: int, ws) -> None:
    assert isinstance(h.send(P.UploadBegin(run_id, len(ws))), P.Ack)
    for c in P.chunk_steps(ws):
        assert isinstance(h.send(c), P.Ack)
    assert isinstance(h.send(P.UploadCommit(P.steps_crc(ws))), P.Ack)


def nak(reply) -> tuple[NakReason, int]:
    assert isinstance(reply, P.Nak), reply
    return NakReason(reply.reason), reply.detail


WS = steps([(0, Valve.INFLATE, 400), (1, Valve.DEFLATE, 200)], [(2, Valve.INFLATE, 300)], settle=100)


def test_firmware_runs_a_schedule_with_exact_pulse_times():
    fw, h = firmware(initial_lengths_mm=(60.0,) * 30)
    info = h.send(P.Hello())
    assert isinstance(info, P.HelloReply) and info.n_airbags == 30 and info.boot_counter == 0
    upload(h, 7, WS)
    assert isinstance(h.send(P.Execute(7, 0)), P.Ack)
    h.wait(0.25)  # 250 ms: airbag 0 inflating, 1 closed after 200 ms
    st_ = h.send(P.Status())
    assert st_.device_state == DeviceState.RUNNING and st_.inflate_open == 1 and st_.deflate_open == 0
    h.wait(1.0)
    st_ = h.send(P.Status())
    assert st_.device_state == DeviceState.DONE and st_.next_step == 2 and st_.all_closed
    assert fw.completed_steps(7) == [0, 1]
    assert fw.pulse_ms(7) == {(0, 0, 1): 400, (0, 1, 2): 200, (1, 2, 1): 300}
    expect = [MODEL.length_after(60.0, "inflate", 400), MODEL.length_after(60.0, "deflate", 200)]
    expect += [MODEL.length_after(60.0, "inflate", 300)]
    assert fw.lengths[:3] == pytest.approx(expect, abs=1e-9) and fw.lengths[3:] == [60.0] * 27
    assert st_.lengths_mm[:3] == pytest.approx(expect, abs=0.006)  # 0.01 mm on the wire


def test_repeated_sequence_number_is_answered_from_the_cache_not_executed_twice():
    fw, h = firmware()
    h.send(P.Hello())
    upload(h, 9, WS)
    first = h.send(P.Execute(9, 0), seq=100)
    again = h.send(P.Execute(9, 0), seq=100)
    assert first == again and isinstance(first, P.Ack)
    assert fw.requests["EXECUTE"] == 1 and len(fw.executed) == 1
    assert nak(h.send(P.Stop(), seq=100)) == (NakReason.SEQUENCE, 100)  # same seq, other content
    h.wait(2.0)
    assert fw.completed_steps(9) == [0, 1]
    # an EXECUTE with a new seq for a finished run is refused: steps never run twice
    assert nak(h.send(P.Execute(9, 0))) == (NakReason.ALREADY_EXECUTED, 2)
    assert nak(h.send(P.Execute(9, 1))) == (NakReason.ALREADY_EXECUTED, 2)


@pytest.mark.parametrize(
    "bad, detail",
    [
        (steps([(30, 1, 100)]), 0),  # airbag out of range
        (steps([(0, 1, 100)], [(0, 1, 19)]), 1),  # pulse below min_pulse_ms
        (steps([(0, 1, 20001)]), 0),  # above max_pulse_ms
        (steps([(0, 3, 100)]), 0),  # no such valve
        (steps([(0, 1, 100), (0, 2, 100)]), 0),  # inflate and deflate one airbag at once
        (steps([(a, 1, 100) for a in range(7)]), 0),  # more valves than max_open_valves
    ],
)
def test_out_of_range_steps_are_refused(bad, detail):
    fw, h = firmware()
    h.send(P.Hello())
    assert isinstance(h.send(P.UploadBegin(1, len(bad))), P.Ack)
    assert nak(h.send(P.UploadSteps(0, bad))) == (NakReason.OUT_OF_RANGE, detail)
    assert nak(h.send(P.UploadCommit(P.steps_crc(bad)))) == (NakReason.NOT_UPLOADED, 0)
    assert nak(h.send(P.Execute(1, 0)))[0] == NakReason.NOT_UPLOADED
    assert fw.executed == [] and not fw.open


def test_upload_and_execute_rules():
    fw, h = firmware(max_steps=10)
    h.send(P.Hello())
    assert nak(h.send(P.UploadSteps(0, WS)))[0] == NakReason.NOT_UPLOADED
    assert nak(h.send(P.UploadBegin(1, 11))) == (NakReason.OUT_OF_RANGE, 10)
    assert nak(h.send(P.UploadBegin(0, 1)))[0] == NakReason.OUT_OF_RANGE  # run_id 0 is reserved
    h.send(P.UploadBegin(1, 2))
    assert nak(h.send(P.UploadSteps(1, WS[:1]))) == (NakReason.BAD_OFFSET, 0)
    assert nak(h.send(P.UploadSteps(0, WS + WS[:1]))) == (NakReason.OUT_OF_RANGE, 2)
    assert nak(h.send(P.UploadCommit(0))) == (NakReason.NOT_UPLOADED, 0)
    h.send(P.UploadSteps(0, WS))
    assert nak(h.send(P.UploadCommit(P.steps_crc(WS) ^ 1)))[0] == NakReason.BAD_CHECKSUM
    assert isinstance(h.send(P.UploadCommit(P.steps_crc(WS))), P.Ack)
    assert nak(h.send(P.Execute(2, 0)))[0] == NakReason.NOT_UPLOADED  # other run id
    assert nak(h.send(P.Execute(1, 3))) == (NakReason.OUT_OF_RANGE, 2)
    assert isinstance(h.send(P.Execute(1, 0)), P.Ack)
    assert nak(h.send(P.Execute(1, 0)))[0] == NakReason.BUSY
    assert nak(h.send(P.UploadBegin(3, 1)))[0] == NakReason.BUSY
    assert nak(h.send(P.Config(500, 0, 1000)))[0] == NakReason.BUSY
    # protocol-level refusals
    sid = h.session
    assert nak(h.raw(P.Frame(MsgType.HELLO, 50, version=3, session=sid))) == (NakReason.BAD_VERSION, 2)
    assert nak(h.raw(P.Frame(0x42, 51, session=sid)))[0] == NakReason.UNKNOWN_TYPE
    assert nak(h.raw(P.Frame(MsgType.ACK, 52, P.Ack(1, 0).pack_payload(), session=sid)))[0] == NakReason.UNKNOWN_TYPE
    assert nak(h.raw(P.Frame(MsgType.EXECUTE, 53, b"\x01", session=sid)))[0] == NakReason.BAD_LENGTH
    h.send(P.Stop())
    assert nak(h.send(P.Config(10, 0, 1000))) == (NakReason.OUT_OF_RANGE, 0)
    assert nak(h.send(P.Config(500, 2, 1000)))[0] == NakReason.OUT_OF_RANGE


def test_bad_crc_gets_an_advisory_nak_and_is_counted():
    fw, h = firmware()
    raw = bytearray(P.to_frame(P.Status(), 77, 0xABCD).pack())
    raw[-1] ^= 0xFF
    [err] = P.FrameReader().feed(P.cobs_encode(bytes(raw)) + b"\x00")
    wire = fw.handle(err, 0.0)
    [reply] = P.FrameReader().feed(wire)
    assert (reply.seq, reply.session) == (77, 0xABCD) and nak(P.parse(reply))[0] == NakReason.BAD_CRC
    assert fw.status().error_count == 1 and fw.status().last_error == NakReason.BAD_CRC
    assert fw.cache is None  # not cached: the retransmission is acted on


@pytest.mark.parametrize("action", [WatchdogAction.HOLD, WatchdogAction.VENT])
def test_watchdog_closes_inflate_valves_when_the_host_goes_silent(action):
    fw, h = firmware(initial_lengths_mm=(60.0,) * 30, watchdog_ms=300)
    h.send(P.Hello())
    h.send(P.Config(300, int(action), 500))
    upload(h, 4, steps([(a, Valve.INFLATE, 5000) for a in range(6)]))
    h.send(P.Execute(4, 0))
    h.wait(0.29)
    assert fw.watchdog_trips == [] and fw.status().inflate_open == 0b111111
    h.wait(0.02)  # 310 ms of silence
    [trip] = fw.watchdog_trips
    assert trip.silence_s == pytest.approx(0.31) and trip.action == action
    s = fw.status()
    assert s.inflate_open == 0 and s.device_state == DeviceState.WATCHDOG and s.flags & P.FLAG_WATCHDOG_TRIPPED
    assert fw.executed[0].completed is False and fw.executed[0].end_ms == pytest.approx(310)
    held = list(fw.lengths)
    if action == WatchdogAction.HOLD:
        assert s.deflate_open == 0
        h.wait(1.0)
        assert fw.lengths == held
    else:  # vents in groups of max_open_valves
        assert s.deflate_open == 0b111111
        h.wait(0.6)
        assert fw.status().deflate_open == 0b111111 << 6
        h.wait(5 * 0.5)
        assert fw.status().all_closed
        assert all(x < y for x, y in zip(fw.lengths, held, strict=True))
    assert nak(h.send(P.Execute(4, 0)))[0] == NakReason.WATCHDOG
    h.send(P.Hello())  # re-arms and clears the trip; the journal lets the run resume
    assert fw.status().device_state == DeviceState.READY
    assert isinstance(h.send(P.Execute(4, 0)), P.Ack)
    h.wait(0.1)
    assert fw.executed[-1].start_ms == pytest.approx(310)


def test_heartbeats_keep_the_watchdog_quiet_and_release_disarms_it():
    fw, h = firmware(watchdog_ms=200)
    h.wait(5.0)
    assert fw.watchdog_trips == []  # not armed before HELLO
    h.send(P.Hello())
    for _ in range(20):
        h.wait(0.15)
        h.send(P.Heartbeat())
    assert fw.watchdog_trips == []
    h.send(P.Stop(P.STOP_RELEASE))
    h.wait(5.0)
    assert fw.watchdog_trips == []
    h.send(P.Hello())
    h.wait(0.21)
    assert len(fw.watchdog_trips) == 1


def test_stop_closes_every_valve_before_it_answers():
    fw, h = firmware(initial_lengths_mm=(50.0,) * 30)
    h.send(P.Hello())
    ws = steps([(a, Valve.INFLATE if a % 2 else Valve.DEFLATE, 3000) for a in range(6)])
    upload(h, 5, ws)
    h.send(P.Execute(5, 0))
    h.wait(0.5)
    assert fw.status().inflate_open and fw.status().deflate_open
    assert isinstance(h.send(P.Stop()), P.Ack)
    [(lengths, closed)] = fw.stop_acks
    assert closed and not fw.open and fw.status().device_state == DeviceState.STOPPED
    h.wait(1.0)
    assert tuple(fw.lengths) == lengths  # nothing moves after STOP
    assert isinstance(h.send(P.Stop()), P.Ack)  # idempotent


def test_reset_keeps_the_journal_and_a_resume_completes_the_interrupted_pulses():
    fw, h = firmware(initial_lengths_mm=(50.0,) * 30, faults=Faults(reboot_at=((1, 120),)))
    h.send(P.Hello())
    upload(h, 11, WS)
    h.send(P.Execute(11, 0))
    h.wait(2.0)
    assert fw.boot_counter == 1 and not fw.open  # reset at step 1, 120 ms
    s = fw.status()
    assert (s.progress_run_id, s.next_step, s.step_elapsed_ms) == (11, 1, 120)
    assert s.flags & P.FLAG_REBOOTED and s.device_state == DeviceState.IDLE and s.run_id == 0
    assert nak(h.send(P.Execute(11, 1)))[0] == NakReason.NOT_UPLOADED  # the schedule was in RAM
    reply = h.send(P.Hello())
    assert reply.boot_counter == 1
    upload(h, 11, WS)
    assert nak(h.send(P.Execute(11, 0))) == (NakReason.ALREADY_EXECUTED, 1)
    assert nak(h.send(P.Execute(11, 2))) == (NakReason.OUT_OF_RANGE, 1)
    assert isinstance(h.send(P.Execute(11, 1)), P.Ack)
    h.wait(1.0)
    assert fw.completed_steps(11) == [0, 1]
    assert fw.pulse_ms(11) == pytest.approx({(0, 0, 1): 400, (0, 1, 2): 200, (1, 2, 1): 300})
    assert fw.lengths[2] == pytest.approx(MODEL.length_after(50.0, "inflate", 300), abs=1e-9)
    assert [(r.step, r.boot, r.start_ms, r.completed) for r in fw.executed] == [
        (0, 0, 0.0, True),
        (1, 0, 0.0, False),
        (1, 1, 120.0, True),
    ]


def test_power_cycle_loses_the_journal():
    fw, h = firmware()
    h.send(P.Hello())
    upload(h, 3, WS)
    h.send(P.Execute(3, 0))
    h.wait(0.1)
    fw.power_cycle(h.now)
    assert fw.status().progress_run_id == 0 and fw.boot_counter == 1


def test_time_scale_speeds_up_the_pneumatics_only():
    fw, h = firmware(time_scale=10.0, watchdog_ms=300)
    h.send(P.Hello())
    upload(h, 2, WS)
    h.send(P.Execute(2, 0))
    h.wait(0.08)  # 800 ms of pneumatics: both steps (500 + 400 ms) not yet done
    assert fw.status().next_step == 1
    h.wait(0.02)
    assert fw.status().next_step == 2
    h.wait(0.25)  # 350 ms wall of silence > 300 ms watchdog: wall time, not scaled
    assert len(fw.watchdog_trips) == 1


# -- over real transports -------------------------------------------------------------------------
def test_watchdog_fires_within_its_time_over_tcp_when_the_host_stops():
    with SimulatedDevice(time_scale=1.0, config=DeviceConfig(watchdog_ms=250)) as sim:
        dev = Device(sim.url, heartbeat=False, timeout=0.1).open()
        try:
            ws = plan_lengths(MODEL, [35.0] * 30, [[90.0] * 6 + [35.0] * 24])
            dev.upload(ws, 21)
            dev.execute(21, 0)
            t_last = time.monotonic()
            deadline = t_last + 3.0
            while not sim.firmware.watchdog_trips and time.monotonic() < deadline:
                time.sleep(0.01)
            with sim.lock:
                [trip] = sim.firmware.watchdog_trips
                assert 0.25 <= trip.silence_s <= 0.25 + 0.15  # fired within its configured time (+ thread slack)
                assert trip.last_rx <= t_last + 0.05
            s = sim.snapshot()
            assert s.all_closed and s.device_state == DeviceState.WATCHDOG
        finally:
            dev._close_port()


def test_heartbeat_thread_keeps_an_idle_device_armed():
    with SimulatedDevice(config=DeviceConfig(watchdog_ms=200, heartbeat_ms=40)) as sim:
        with Device(sim.url, timeout=0.1) as dev:
            time.sleep(0.8)
            assert sim.firmware.watchdog_trips == []
            assert sim.firmware.heartbeats > 0 and [a.request for a in dev.acks] == ["HELLO"]  # unanswered
            assert dev.status().flags & P.FLAG_WATCHDOG_ARMED
        time.sleep(0.4)  # STOP with RELEASE on exit: no trip afterwards
        assert sim.firmware.watchdog_trips == []


@pytest.mark.parametrize(
    "watchdog_ms, heartbeat_ms, period_s",
    [(1000, 40, 0.04), (1000, 0, 0.05), (50, 0, 0.01), (1000, 200, 0.05)],
    ids=["device-asks-40ms", "no-recommendation", "floor", "a-twentieth-of-the-watchdog"],
)
def test_heartbeat_period_follows_the_watchdog_and_never_spins(watchdog_ms, heartbeat_ms, period_s):
    """A device reporting heartbeat_ms = 0 (or a tiny watchdog) must not busy-loop the heartbeat thread."""
    with SimulatedDevice(config=DeviceConfig(watchdog_ms=watchdog_ms, heartbeat_ms=heartbeat_ms)) as sim:
        with Device(sim.url, timeout=0.1) as dev:
            assert dev.info.heartbeat_ms == heartbeat_ms
            assert dev.heartbeat_s == pytest.approx(period_s)
            with sim.lock:
                before = sim.firmware.heartbeats
            t0 = time.monotonic()
            time.sleep(0.5)
            with sim.lock:
                sent = sim.firmware.heartbeats - before
            elapsed = time.monotonic() - t0
        assert 1 <= sent <= elapsed / period_s + 2  # at most one per period: the thread sleeps between them


@pytest.mark.skipif(not hasattr(__import__("os"), "openpty"), reason="needs a pty")
@pytest.mark.parametrize("spy", [False, True])
def test_runs_over_a_pty_and_spy(spy, tmp_path):
    sched = plan_lengths(MODEL, [35.0] * 30, [[45.0] * 30])
    with SimulatedDevice(pty=True, time_scale=50) as sim:
        url = f"spy://{sim.url}?file={tmp_path / 'spy.txt'}" if spy else sim.url
        with Device(url, timeout=0.1) as dev:
            result = dev.run(sched, progress=False)
        assert result.steps_done == len(sched.steps)
        assert sim.firmware.completed_steps(result.run_id) == list(range(len(sched.steps)))
        assert sim.snapshot().all_closed
    if spy:
        log = (tmp_path / "spy.txt").read_text()
        assert " TX " in log and " RX " in log


def test_faults_parse_rejects_bad_specs():
    assert Faults.parse("") == Faults()
    assert Faults.parse("split=0.5,delay=0.2,delay_s=0.3,mute=1").mute
    assert Faults.parse("fault=2:10,reboot=1:5,fault=4").fault_at == ((2, 10), (4, 0))
    with pytest.raises(ValueError, match="unknown fault 'explode'"):
        Faults.parse("explode=1")
    with pytest.raises(ValueError, match="must be in"):
        Faults.parse("drop=2")


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"watchdog_ms": 70_000}, r"watchdog_ms must be an integer in \[50, 60000\] ms, got 70000"),
        ({"watchdog_ms": 10}, r"watchdog_ms must be an integer in \[50, 60000\] ms, got 10"),
        ({"vent_ms": 5}, r"vent_ms must be an integer in \[20, 20000\] ms, got 5"),
        ({"heartbeat_ms": 70_000}, r"heartbeat_ms must be an integer in \[0, 65535\] ms"),
        ({"max_pulse_ms": 70_000}, r"max_pulse_ms must be an integer in \[20, 65535\] ms"),
        ({"max_steps": 0}, r"max_steps must be an integer in \[1, 65535\]"),
        ({"watchdog_action": "bogus"}, "watchdog_action must be 'hold' or 'vent'"),
    ],
    ids=["watchdog_ms-high", "watchdog_ms-low", "vent_ms", "heartbeat_ms", "max_pulse_ms", "max_steps", "action"],
)
def test_device_config_is_checked_against_the_fields_it_is_sent_in(kw, message):
    """A value HELLO_REPLY cannot carry would kill the server thread at the first HELLO; refuse it up front."""
    with pytest.raises(ValueError, match=message):
        DeviceConfig(**kw)
    assert DeviceConfig(watchdog_action="vent").watchdog_action is WatchdogAction.VENT


def test_time_scale_must_be_finite():
    with pytest.raises(ValueError, match="time_scale must be a finite number > 0, got inf"):
        Firmware(time_scale=math.inf)


# -- sessions, lease, faults (fake clock) ---------------------------------------------------------
def test_one_session_drives_the_device_others_only_read():
    fw, a = firmware(watchdog_ms=500)
    b = a.other(0xB0B)
    assert isinstance(a.send(P.Hello()), P.HelloReply)
    upload(a, 8, WS)
    first = a.send(P.Execute(8, 0), seq=77)
    assert isinstance(first, P.Ack)
    a.wait(0.1)
    b.now = a.now
    # the other session: HELLO, CONFIG, uploads, EXECUTE, STOP are refused; the lease's ms left in detail
    assert nak(b.send(P.Hello())) == (NakReason.NOT_OWNER, 400)  # the owner was heard 100 ms ago
    for msg in (P.Config(1000, 0, 3000), P.UploadBegin(9, 1), P.Execute(8, 0), P.Stop(), P.Stop(P.STOP_RELEASE)):
        assert nak(b.send(msg))[0] == NakReason.NOT_OWNER
    assert nak(b.send(P.Execute(8, 0), seq=77))[0] == NakReason.NOT_OWNER  # the owner's seq: no cached answer
    st_ = b.send(P.Status())  # reading is allowed
    assert st_.device_state == DeviceState.RUNNING and st_.flags & P.FLAG_OWNED and not st_.flags & P.FLAG_OWNER
    assert b.send(P.Heartbeat()) is None  # ignored
    assert a.send(P.Execute(8, 0), seq=77) == first  # the owner's cache is intact: a retransmission, not acted on
    assert a.send(P.Status()).flags & P.FLAG_OWNER
    assert fw.requests["EXECUTE"] == 1 and fw.stop_acks == [] and fw.open  # nothing was stopped
    a.wait(2.0)
    assert fw.completed_steps(8) == [0, 1]
    assert nak(a.other(0).send(P.Hello())) == (NakReason.OUT_OF_RANGE, 0)  # session 0 holds nothing


def test_the_lease_lapses_with_the_watchdog_and_a_release_frees_the_device_at_once():
    fw, a = firmware(watchdog_ms=300)
    b = a.other(0xB0B)
    a.send(P.Hello())
    for _ in range(5):  # heartbeats renew the lease
        a.wait(0.2)
        assert a.send(P.Heartbeat()) is None
    b.now = a.now + 0.29
    assert nak(b.send(P.Hello())) == (NakReason.NOT_OWNER, 10)
    b.now = a.now + 0.31  # the owner silent for longer than watchdog_ms: the lease has lapsed
    assert isinstance(b.send(P.Hello()), P.HelloReply) and fw.owner == b.session
    a.now = b.now
    assert nak(a.send(P.UploadBegin(1, 1)))[0] == NakReason.NOT_OWNER  # the former owner lost it
    assert isinstance(b.send(P.Stop(P.STOP_RELEASE)), P.Ack) and fw.owner == 0 and not fw.armed
    assert isinstance(a.send(P.Hello()), P.HelloReply)  # free at once after a release


def test_the_owner_survives_a_reset_but_not_a_power_loss():
    fw, a = firmware(watchdog_ms=300)
    b = a.other(0xB0B)
    a.send(P.Hello())
    fw.reset(a.now)
    a.wait(0.1)  # booted
    b.now = a.now
    assert nak(b.send(P.Hello()))[0] == NakReason.NOT_OWNER  # the lease restarted at boot
    assert a.send(P.Hello()).boot_counter == 1  # the owner re-syncs
    fw.power_cycle(a.now)
    a.wait(0.1)
    b.now = a.now
    assert isinstance(b.send(P.Hello()), P.HelloReply)  # power loss forgot the owner


def test_vent_only_cuts_a_running_schedule_and_a_trip_refuses_uploads():
    fw, h = firmware(initial_lengths_mm=(60.0,) * 30, watchdog_ms=300)
    h.send(P.Hello())
    h.send(P.Config(300, int(WatchdogAction.VENT), 500))
    upload(h, 4, WS)
    h.send(P.Execute(4, 0))
    for _ in range(10):
        h.wait(0.1)
        h.send(P.Heartbeat())
    assert fw.status().device_state == DeviceState.DONE
    done = list(fw.lengths)
    h.wait(0.4)  # the host goes silent after the schedule completed
    [trip] = fw.watchdog_trips
    assert not trip.during_run and fw.status().all_closed and fw.lengths == done  # held, not vented
    h.wait(5.0)
    assert fw.lengths == done
    for msg in (P.UploadBegin(5, 1), P.Config(300, 0, 500), P.Execute(4, 0)):
        assert nak(h.send(msg))[0] == NakReason.WATCHDOG  # a trip, reported as such
    h.send(P.Hello())
    assert isinstance(h.send(P.UploadBegin(5, 1)), P.Ack)
    h.wait(0.31)  # a trip during the upload: the upload is refused as a trip, not "not uploaded"
    assert nak(h.send(P.UploadSteps(0, WS[:1]))) == (NakReason.WATCHDOG, 0)


def test_a_device_fault_closes_the_valves_and_refuses_to_run_until_a_reset():
    fw, h = firmware(initial_lengths_mm=(60.0,) * 30)
    h.send(P.Hello())
    upload(h, 6, WS)
    h.send(P.Execute(6, 0))
    h.wait(0.1)
    fw.fault(h.now, 201)
    st_ = h.send(P.Status())
    assert st_.state == 201 and P.is_fault(st_.state) and st_.all_closed
    held = list(fw.lengths)
    h.wait(1.0)
    assert fw.lengths == held and fw.completed_steps(6) == []
    for msg in (P.UploadBegin(7, 1), P.Execute(6, 0), P.Config(1000, 0, 3000)):
        assert nak(h.send(msg)) == (NakReason.FAULT, 201)
    assert isinstance(h.send(P.Stop()), P.Ack) and h.send(P.Status()).state == 201  # STOP does not clear it
    with pytest.raises(ValueError, match=r"fault code must be in \[128, 255\]"):
        fw.fault(h.now, 5)
    fw.reset(h.now)
    h.wait(0.1)
    assert h.send(P.Status()).device_state == DeviceState.IDLE


# -- the sequence window, the lease boundary, injected link faults -------------------------------------
def test_an_older_seq_of_the_holder_is_refused_without_acting():
    """A delayed duplicate of EXECUTE (reordered by the link) arriving after STOP: NAK SEQUENCE, valves stay shut."""
    fw, h = firmware()
    h.send(P.Hello())
    upload(h, 9, WS)
    assert isinstance(h.send(P.Execute(9, 0), seq=500), P.Ack)
    execute = P.to_frame(P.Execute(9, 0), 500, h.session)  # the same frame, as the link delivers it again
    h.wait(0.05)
    assert isinstance(h.send(P.Stop()), P.Ack) and not fw.open  # seq 501
    assert nak(h.raw(execute)) == (NakReason.SEQUENCE, 501)  # seq 500 is older than the last one acted on
    assert nak(h.send(P.Status(), seq=400)) == (NakReason.SEQUENCE, 501)  # any type, reads included
    assert fw.requests["EXECUTE"] == 1 and len(fw.executed) == 1 and not fw.open
    assert fw.stale == {"EXECUTE": 1, "STATUS": 1}
    assert fw.cache[0] == 501  # refusing did not move the window
    st_ = h.send(P.Status())  # newer: acted on
    assert st_.device_state == DeviceState.STOPPED and st_.all_closed


@pytest.mark.parametrize(
    "last, seq, newer",
    [
        (65535, 1, True),
        (65534, 65535, True),
        (65535, 65534, False),
        (1, 65535, False),
        (10, 10 + 0x7FFF, True),
        (10, 10 + 0x8000, False),
        (7, 7, False),
    ],
)
def test_the_window_is_serial_number_arithmetic_across_the_wrap(last, seq, newer):
    """The host wraps 65535 → 1 (seq 0 is the heartbeat's): 1 is newer than 65535; half the circle ahead is not."""
    assert P.seq_newer(seq, last) is newer
    fw, h = firmware()
    h.send(P.Hello(), seq=last)
    reply = h.send(P.Status(), seq=seq)
    if seq == last:
        assert isinstance(reply, P.Nak) and reply.reason == NakReason.SEQUENCE  # same seq, other content
    elif newer:
        assert isinstance(reply, P.StatusReply) and fw.cache[0] == seq
    else:
        assert nak(reply) == (NakReason.SEQUENCE, last) and fw.cache[0] == last


def test_a_new_holder_and_a_reset_start_a_new_window():
    fw, a = firmware(watchdog_ms=200)
    a.send(P.Hello(), seq=30000)
    a.send(P.Stop(P.STOP_RELEASE))  # released: the device is free
    b = a.other(0xB0B)
    b.seq = 5  # far "older" than a's numbering, but b is a new session
    assert isinstance(b.send(P.Hello()), P.HelloReply) and isinstance(b.send(P.Status()), P.StatusReply)
    fw.reset(b.now)
    b.wait(0.1)
    assert isinstance(b.send(P.Status(), seq=3), P.StatusReply)  # the reset lost the window with the cache


def test_the_lease_lapses_exactly_when_the_watchdog_trips():
    """At last_rx + watchdog_ms the lease still runs (no trip yet); an instant later the watchdog has tripped."""
    fw, a = firmware(watchdog_ms=1000)
    a.send(P.Hello())
    upload(a, 7, steps([(0, Valve.INFLATE, 5000)]))
    assert isinstance(a.send(P.Execute(7, 0)), P.Ack)
    b = a.other(0xB0B)
    b.now = a.now + 1.0  # exactly watchdog_ms after a's last frame
    fw.tick(b.now)
    assert nak(b.send(P.Hello()))[0] == NakReason.NOT_OWNER and fw.owner == a.session
    assert fw.status(now=b.now).flags & P.FLAG_OWNED and fw.open and not fw.watchdog_trips
    b.now += 0.001
    assert isinstance(b.send(P.Hello()), P.HelloReply)  # the trip came first: valves closed, then the claim
    assert fw.owner == b.session and len(fw.watchdog_trips) == 1 and not fw.open
    a.now = b.now
    assert nak(a.send(P.Stop()))[0] == NakReason.NOT_OWNER  # the old holder has lost it


def test_faults_parse_windows_duplicates_and_resets_on_a_request():
    f = Faults.parse("window=crc_rx:0.5:1.0,window=stall:2:3,dup=0.2,dup_s=0.4,reboot_on=config,seed=3")
    assert f.windows == (("crc_rx", 0.5, 1.0), ("stall", 2.0, 3.0)) and f.reboot_on == ("CONFIG",)
    assert (f.dup_rx, f.dup_s, f.seed) == (0.2, 0.4, 3)
    assert f.in_window("crc_rx", 0.5) and not f.in_window("crc_rx", 1.0) and f.window_end("stall", 2.5) == 3.0
    for spec, message in [
        ("window=melt:0:1", "fault window must be"),
        ("window=crc_rx:2:1", "fault window must be"),
        ("window=crc_rx:1", "bad fault spec"),
        ("reboot_on=ACK", "reboot_on takes request type names"),
        ("dup=1.5", "must be in"),
    ]:
        with pytest.raises(ValueError, match=message):
            Faults.parse(spec)


def test_a_stall_holds_replies_until_it_ends_then_delivers_them():
    with SimulatedDevice(faults=Faults(windows=(("stall", 0.0, 0.4),))) as sim:
        with Device(sim.url, timeout=0.1, retries=12, heartbeat=False) as dev:
            assert time.monotonic() - sim.t_start >= 0.4  # HELLO's reply waited for the end of the stall
            assert dev.info is not None and dev.acks[0].attempts > 1 and "stall" in sim.fault_log


def test_duplicated_frames_are_deterministic_under_a_seed():
    logs = []
    for _ in range(2):
        with SimulatedDevice(faults=Faults(seed=11, dup_rx=0.5, dup_s=0.05)) as sim:
            with Device(sim.url, timeout=0.1, heartbeat=False) as dev:
                for _ in range(10):
                    dev.status()
            time.sleep(0.1)
            logs.append(list(sim.fault_log))
    assert logs[0] == logs[1] and 0 < logs[0].count("dup_rx") < 12
