"""The simulated plant: mismatch, scattered airbags, the TRACKER message and the simulated tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from torchcont.envs.airbag_reach import default_robot

from torchcont.hardware import protocol as P
from torchcont.hardware.driver import Device
from torchcont.hardware.errors import DeviceError
from torchcont.hardware.firmware import DeviceConfig, Firmware
from torchcont.hardware.plant import (
    AirbagScatter,
    Mismatch,
    PlantAirbags,
    RobotPlant,
    SimulatedTracker,
    TrackerConfig,
    simulated_plant,
)
from torchcont.hardware.pneumatics import AirbagModel
from torchcont.hardware.simulator import SimulatedDevice

MODEL = default_robot()


# -- TRACKER messages -----------------------------------------------------------------------------
@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 255),
    st.integers(0, P.U32_MAX),
    st.integers(0, P.U32_MAX),
    st.lists(st.tuples(*[st.integers(-(2**31) + 1, 2**31 - 1)] * 3), min_size=1, max_size=P.MAX_MARKERS + 1),
)
def test_tracker_reply_round_trips_in_units_of_10_micrometres(status, boot, sample, points):
    tip, *markers = [tuple(v / 100 for v in p) for p in points]
    msg = P.TrackerReply(status, boot, sample, sample // 2, tip, tuple(markers))
    wire = P.encode(msg, seq=3, session=9)
    [frame] = P.FrameReader().feed(wire)
    back = P.parse(frame)
    assert back.status == status and back.sample_ms == sample and len(back.markers_mm) == len(markers)
    assert np.allclose(back.tip_mm, tip, atol=1e-9) and np.allclose(
        np.reshape(back.markers_mm, (-1, 3)), np.reshape(markers, (-1, 3)), atol=1e-9
    )
    assert len(frame.payload) == 26 + 12 * len(markers) and back.valid == bool(status & P.TRACKER_VALID)


def test_tracker_reply_size_is_checked():
    ok = P.TrackerReply(1, 0, 10, 30, (1.0, 2.0, 3.0)).pack_payload()
    with pytest.raises(P.ProtocolError, match="TRACKER_REPLY with 0 markers must be 26 bytes"):
        P.TrackerReply.unpack_payload(ok + b"\x00")
    with pytest.raises(ValueError, match="at most|must be an integer in"):
        P.TrackerReply(1, 0, 10, 30, (0.0, 0.0, 0.0), ((0.0, 0.0, 0.0),) * (P.MAX_MARKERS + 1)).pack_payload()
    with pytest.raises(ValueError, match="within"):
        P.TrackerReply(1, 0, 10, 30, (3e7, 0.0, 0.0)).pack_payload()
    assert P.Tracker.unpack_payload(b"\x01") == P.Tracker(P.TRACKER_MARKERS)


def test_a_device_without_a_tracker_does_not_know_tracker():
    fw = Firmware(now=0.0)
    [frame] = P.FrameReader().feed(P.encode(P.Tracker(), seq=5, session=0))
    [reply] = P.FrameReader().feed(fw.handle(frame, now=0.01))
    nak = P.parse(reply)
    assert isinstance(nak, P.Nak) and nak.reason == P.NakReason.UNKNOWN_TYPE and nak.request_type == P.MsgType.TRACKER
    with SimulatedDevice(time_scale=100) as sim, Device(sim.url, heartbeat=False) as dev:
        assert not dev.info.flags & P.CAP_TRACKER
        with pytest.raises(DeviceError, match="has no tracker"):
            dev.tracker()


# -- the true robot -------------------------------------------------------------------------------
def test_mismatch_scales_stiffness_and_weight_and_rejects_nonsense():
    true = Mismatch(stiffness=-0.2, weight=0.1).apply(MODEL)
    assert true.EI == pytest.approx(0.8 * MODEL.EI) and true.GJ == pytest.approx(0.8 * MODEL.GJ)
    assert true.weight_per_length == pytest.approx(1.1 * MODEL.weight_per_length) and true.length == MODEL.length
    for bad in (-1.0, math.nan, True):
        with pytest.raises(ValueError, match="Mismatch.stiffness"):
            Mismatch(stiffness=bad)


def test_the_true_robot_sags_more_than_the_model():
    lengths = np.full(30, 67.5)
    lengths[0:3] = (70.0, 66.25, 66.25)  # the base section bends
    model_tip = RobotPlant(MODEL).tip(lengths)
    true_tip = RobotPlant(Mismatch().apply(MODEL)).tip(lengths)
    assert abs(model_tip[0]) > 50.0  # the base section bends: the tip swings out
    # softer and heavier: gravity pulls the bent robot back towards the vertical by ~15 mm
    assert abs(true_tip[0]) < abs(model_tip[0]) - 10.0 and np.linalg.norm(true_tip - model_tip) > 10.0
    with pytest.raises(ValueError, match="needs 30 airbag lengths"):
        RobotPlant(MODEL).shape([67.5] * 29)


# -- airbags --------------------------------------------------------------------------------------
def test_plant_airbags_without_scatter_are_the_nominal_model():
    base = AirbagModel()
    plain = PlantAirbags(base, 30, AirbagScatter(0.0, 0.0, 0.0))
    for a, act, ms in ((50.0, "inflate", 400.0), (80.0, "deflate", 250.0), (60.0, "inflate", 1e6)):
        assert plain.length_after(a, act, ms, airbag=7, token=plain.opening(7)) == pytest.approx(
            base.length_after(a, act, ms)
        )


def test_plant_airbags_differ_by_airbag_and_opening_and_repeat_with_their_seed():
    s = AirbagScatter(tau=0.05, asymptote_mm=1.0, per_opening=0.02, seed=3)
    x, y = PlantAirbags(scatter=s), PlantAirbags(scatter=s)
    tokens = [x.opening(0) for _ in range(5)]
    assert tokens == [y.opening(0) for _ in range(5)] and len(set(tokens)) == 5
    by_airbag = {round(x.length_after(50.0, "inflate", 500.0, airbag=k, token=1.0), 6) for k in range(30)}
    assert len(by_airbag) == 30  # every airbag its own time constant and asymptote
    nominal = AirbagModel().length_after(50.0, "inflate", 500.0)
    assert 0.1 < max(abs(v - nominal) for v in by_airbag) < 3.0
    with pytest.raises(ValueError, match="AirbagScatter.tau"):
        AirbagScatter(tau=0.7)


def test_the_firmware_moves_plant_airbags_one_exponential_per_opening():
    """A pulse of 600 ms, whatever the ticks, is the scattered curve from its opening (the token's)."""
    s = AirbagScatter(tau=0.05, asymptote_mm=1.0, per_opening=0.02, seed=1)
    ticks = [0.003 * k for k in range(1, 400)]
    out = []
    for step in (ticks, ticks[::37]):
        air = PlantAirbags(scatter=s)
        fw = Firmware(DeviceConfig(initial_lengths_mm=(50.0,) * 30), airbag_model=air, now=0.0, time_scale=1.0)
        fw._start([P.WireStep((P.WirePulse(4, P.Valve.INFLATE, 600),))], "vent", 0, 0.0)
        for t in step:
            fw.advance(t)
        fw.advance(1.3)
        token = PlantAirbags(scatter=s).opening(4)
        out.append(fw.lengths[4])
        assert fw.lengths[4] == pytest.approx(PlantAirbags(scatter=s).length_after(50.0, "inflate", 600.0, 4, token))
        assert fw.lengths_at(0.0)[4] == 50.0 and fw.lengths_at(1e9)[4] == fw.lengths[4]
    assert out[0] == pytest.approx(out[1], abs=1e-9)


# -- tracker --------------------------------------------------------------------------------------
class _Clock:
    """A firmware stand-in for the tracker: lengths that change at 100 ms (device time)."""

    boot_counter = 4

    def __init__(self, before, after):
        self.before, self.after = before, after

    def lengths_at(self, t):
        return self.before if t < 100.0 else self.after


def test_tracker_latency_period_noise_and_dropouts():
    straight = tuple([67.5] * 30)
    bent = list(straight)
    bent[0:3] = (70.0, 66.25, 66.25)
    fw = _Clock(straight, tuple(bent))
    plant = RobotPlant(MODEL)
    tr = SimulatedTracker(plant, TrackerConfig(noise_mm=0.0, latency_ms=20.0, period_ms=10.0, markers=(0, 10)))
    early = tr.sample(fw, 115.0)  # the newest sample is from 90 ms: before the move
    late = tr.sample(fw, 125.0, markers=True)  # from 100 ms: after
    assert (early.sample_ms, early.now_ms, late.sample_ms) == (90, 115, 100) and early.boot_counter == 4
    assert early.valid and early.markers_mm == () and len(late.markers_mm) == 2
    assert np.allclose(early.tip_mm, plant.tip(straight), atol=0.01) and np.allclose(
        late.tip_mm, plant.tip(bent), atol=0.01
    )
    assert np.allclose(late.markers_mm[0], MODEL.base_position, atol=0.01)
    noisy = SimulatedTracker(plant, TrackerConfig(noise_mm=1.0, seed=5))
    tips = np.array([noisy.sample(fw, 1000.0 + 10.0 * k).tip_mm for k in range(400)])
    assert np.allclose(tips.mean(0), plant.tip(bent), atol=0.2) and np.allclose(tips.std(0), 1.0, atol=0.15)
    a, b = noisy.sample(fw, 1234.0), noisy.sample(fw, 1236.0)
    assert (a.sample_ms, a.tip_mm) == (b.sample_ms, b.tip_mm) and a.now_ms != b.now_ms  # one period, one sample
    lost = SimulatedTracker(plant, TrackerConfig(dropout=1.0))
    r = lost.sample(fw, 500.0)
    assert not r.valid and r.tip_mm == (0.0, 0.0, 0.0) and lost.dropouts == 1
    with pytest.raises(ValueError, match="marker nodes must be in"):
        SimulatedTracker(plant, TrackerConfig(markers=(21,)))
    with pytest.raises(ValueError, match="dropout"):
        TrackerConfig(dropout=1.5)


def test_tracker_over_the_link_is_read_only_for_any_session():
    with simulated_plant(MODEL, time_scale=100) as sim, Device(sim.url) as dev:
        assert dev.info.flags & P.CAP_TRACKER and not dev.info.flags & P.CAP_LENGTHS_SENSED
        r = dev.tracker()
        assert r.valid and np.allclose(r.tip_mm, (0.0, 0.0, -1000.0), atol=6.0) and r.now_ms >= r.sample_ms
        reader = Device(sim.url, heartbeat=False)
        reader._open_port()
        try:
            got = reader._request(P.Tracker(), P.TrackerReply)  # another session: TRACKER, like STATUS, is answered
            assert got.valid
            assert sim.firmware.requests["TRACKER"] >= 1 and sim.firmware.refused["TRACKER"] == 0
        finally:
            reader._close_port()
        assert np.allclose(sim.true_tip(), (0.0, 0.0, -1000.0), atol=1e-6)
        assert sim.plant.robot.EI == pytest.approx(0.8 * MODEL.EI)
