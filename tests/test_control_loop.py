"""The closed loop against the simulated plant: it corrects, it runs every step once under faults, it stops safely."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from torchcont.envs.airbag_reach import default_robot

from torchcont.actuation import ScheduleLimits, TimingModel
from torchcont.control import ControlStop, ModelController, run_path
from torchcont.control.loop import measure, plan_move
from torchcont.hardware.driver import Device
from torchcont.hardware.faults import Faults
from torchcont.hardware.plant import TrackerConfig, simulated_plant

MODEL = default_robot()
PATH = np.array([[150.0, 0.0, -960.0], [200.0, 60.0, -930.0]])  # reachable, ~15–25 mm open-loop error
SCALE = 200.0


def _run(controller, corrections, *, path=PATH, obstacles=(), tracker=None, faults=None, log=None, **kw):
    log = [] if log is None else log
    write = getattr(log, "append", log)
    with simulated_plant(MODEL, obstacles, tracker=tracker, time_scale=SCALE, faults=faults) as sim:
        with Device(sim.url) as dev:
            try:
                res = run_path(dev, controller, path, obstacles, max_corrections=corrections, log=write, **kw,
                               truth=sim.true_tip)  # fmt: skip
            except ControlStop as exc:
                res = exc
            closed = sim.snapshot().all_closed
        return res, log, sim.firmware, closed


def test_closed_loop_corrects_what_the_open_loop_leaves():
    open_, _, _, _ = _run(ModelController(MODEL, gain=0.0), 0)
    closed, log, fw, _ = _run(ModelController(MODEL), 3)
    assert open_.true_error_mm.min() > 10.0  # 20 % softer, 10 % heavier: the model alone misses by cm
    assert closed.true_error_mm.max() < 20.0  # 2 % of L
    assert closed.true_error_mm.mean() < 0.5 * open_.true_error_mm.mean()
    steps = [r for r in log if r["event"] == "step"]
    assert [r["correction"] for r in steps][0] == 0 and max(r["correction"] for r in steps) >= 1
    assert all(abs(r["error_mm"] - r["true_error_mm"]) < 4.0 for r in steps)  # 1 mm noise, 3 samples averaged
    assert log[0]["event"] == "start" and log[-1]["event"] == "done"
    # the measurement is what the plant's true tip says, within the tracker's noise
    assert np.allclose(steps[-1]["measured_mm"], steps[-1]["true_mm"], atol=4.0)
    assert len(closed.compute_ms) == len(PATH) and (closed.compute_cpu_ms > 0).all()


def test_every_step_runs_once_under_link_faults_and_a_reset():
    faults = Faults(seed=4, drop_rx=0.1, drop_tx=0.1, corrupt_rx=0.05, corrupt_tx=0.05, reboot_at=((1, 40),))
    res, log, fw, closed = _run(ModelController(MODEL), 2, faults=faults)
    assert not isinstance(res, ControlStop), res
    assert len(fw.boots) == 2  # the reset happened (and was recovered from)
    runs = {r["run_id"]: r["steps"] for r in log if r["event"] == "step" and r["run_id"] is not None}
    assert runs and set(runs) == set(res.runs)
    for run, n in runs.items():
        assert fw.completed_steps(run) == list(range(n)), run  # none twice, none skipped
    assert closed


def test_lost_tracking_stops_with_valves_closed():
    res, log, fw, closed = _run(ModelController(MODEL), 3, tracker=TrackerConfig(dropout=1.0), lost_after=4)
    assert isinstance(res, ControlStop) and res.reason == "tracking" and "tracking lost" in str(res)
    assert log[-1]["event"] == "stop" and log[-1]["valves_closed"] and closed
    assert fw.requests["STOP"] >= 1 and not fw.executed  # nothing moved without a measurement


def test_lost_tracking_after_a_move_stops_there():
    """The tracker loses the tip after the first move: that schedule ran whole, nothing after it."""
    ctrl = ModelController(MODEL)
    with simulated_plant(MODEL, time_scale=SCALE) as sim, Device(sim.url) as dev:

        def blind(m, target, obstacles):  # the second command: from now on every sample is a dropout
            if ctrl.commands:
                sim.tracker.config = dataclasses.replace(sim.tracker.config, dropout=1.0)
            return ctrl(m, target, obstacles)

        blind.reset = ctrl.reset
        log = []
        with pytest.raises(ControlStop, match="tracking lost") as info:
            run_path(dev, blind, PATH, max_corrections=3, log=log.append, lost_after=3)
        assert info.value.reason == "tracking" and sim.snapshot().all_closed and log[-1]["valves_closed"]
        fw = sim.firmware
        first, second = [r["run_id"] for r in log if r.get("run_id")]  # the move measured, the one not
        assert log[-1]["run_id"] == second and len(ctrl.commands) == 2 and fw.journal[0] == second
        assert fw.completed_steps(first) == list(range(log[1]["steps"]))
        assert fw.completed_steps(second) == list(range(fw.upload_n))  # the second ran whole, then the stop
        assert {r.run_id for r in fw.executed} == {first, second}


def test_an_unreachable_target_stops_before_anything_moves():
    res, log, fw, closed = _run(ModelController(MODEL), 1, path=np.array([[0.0, 0.0, -1200.0]]))
    assert isinstance(res, ControlStop) and res.reason == "unreachable"
    assert "is 1200 mm from the base, beyond the robot's length 1000 mm" in str(res)
    assert not fw.executed and closed and log[-1]["valves_closed"]


class _Fixed:
    """A controller that asks for the same lengths whatever it measures."""

    def __init__(self, lengths):
        self.lengths = np.asarray(lengths, dtype=float)

    def reset(self, lengths_mm):
        pass

    def __call__(self, measurement, target, obstacles):
        return self.lengths


def test_a_length_outside_the_stroke_stops_before_it_is_sent():
    want = np.full(30, 67.5)
    want[13] = 101.5
    res, log, fw, closed = _run(_Fixed(want), 0)
    assert isinstance(res, ControlStop) and res.reason == "length_limit"
    assert "airbag 13 asked for 101.50 mm, outside [35, 100] mm" in str(res) and not fw.executed and closed


def test_a_device_fault_stops_with_valves_closed():
    want = np.full(30, 67.5)
    want[:6] = 75.0
    res, log, fw, closed = _run(_Fixed(want), 0, faults=Faults(fault_at=((0, 30),)))
    assert isinstance(res, ControlStop) and res.reason == "fault" and "device fault" in str(res)
    assert closed and log[-1]["valves_closed"] and fw.executed and not fw.executed[0].completed


def test_measure_waits_for_samples_after_the_move():
    with simulated_plant(MODEL, tracker=TrackerConfig(latency_ms=50.0, period_ms=10.0), time_scale=SCALE) as sim:
        with Device(sim.url) as dev:
            first = dev.tracker()
            m = measure(dev, samples=4)
    assert m.samples == 4 and m.sample_ms >= first.now_ms  # every sample used is younger than the call
    assert np.allclose(m.tip_mm, (0.0, 0.0, -1000.0), atol=2.5)


def test_small_moves_are_made_as_two_pulses():
    timing, limits = TimingModel(), ScheduleLimits()
    start = np.full(30, 67.5)
    want = start.copy()
    want[0] += 0.3  # below one 20 ms pulse (≈ 0.57 mm here)
    want[5] -= 2.0  # a normal move
    direct = plan_move(start, want, timing, ScheduleLimits(min_pulse_ms=1))
    sched = plan_move(start, want, timing, limits)
    assert sorted(p.airbag for s in direct.steps for p in s.pulses) == [0, 5]
    moves = [(p.airbag, p.action) for s in sched.steps for p in s.pulses]
    assert moves.count((0, "deflate")) == 1 and moves.count((0, "inflate")) == 1 and (5, "deflate") in moves
    assert sched.steps[-1].lengths_mm[0] == pytest.approx(want[0], abs=0.04)  # to the ms of the model
    assert min(p.open_ms for s in sched.steps for p in s.pulses) >= limits.min_pulse_ms


def test_run_path_rejects_a_bad_path_before_anything_moves():
    with simulated_plant(MODEL, time_scale=SCALE) as sim, Device(sim.url) as dev:
        for bad in ([[0.0, 0.0]], [], [[0.0, 0.0, float("nan")]]):
            with pytest.raises(ValueError, match=r"path must be finite \(W, 3\)"):
                run_path(dev, ModelController(MODEL), bad)
        with pytest.raises(ValueError, match="max_corrections"):
            run_path(dev, ModelController(MODEL), PATH, max_corrections=-1)
        assert not sim.firmware.executed


def test_a_tracker_whose_samples_never_get_fresh_is_lost_tracking():
    with simulated_plant(MODEL, tracker=TrackerConfig(latency_ms=1e9), time_scale=SCALE) as sim:
        with Device(sim.url) as dev:
            with pytest.raises(ControlStop, match="tracking lost: 0 fresh tracker samples in 20 reads") as info:
                measure(dev, samples=3, max_reads=20)
    assert info.value.reason == "tracking"


class _FailsSecond(_Fixed):
    """Moves once, then its planner raises (a bug in a user's controller after the robot has moved)."""

    calls = 0

    def __call__(self, measurement, target, obstacles):
        self.calls += 1
        if self.calls > 1:
            return np.full(30, np.nan)
        return self.lengths


def test_a_controller_error_after_a_move_stops_with_valves_closed():
    want = np.full(30, 67.5)
    want[:3] = 72.0
    res, log, fw, closed = _run(_FailsSecond(want), 2)
    assert isinstance(res, ControlStop) and res.reason == "controller" and res.valves_closed
    assert "non-finite lengths (airbag 0)" in str(res) and fw.executed and closed
    assert log[-1]["event"] == "stop" and log[-1]["valves_closed"]


class _WrappingTracker:
    """A tracker whose u32 device clock wraps 30 ms after the first read."""

    def __init__(self):
        self.now = (1 << 32) - 30

    def tracker(self, markers=False):
        from torchcont.hardware import protocol as P

        self.now += 10
        stamp = (self.now - 5) & P.U32_MAX
        return P.TrackerReply(P.TRACKER_VALID, 1, stamp, self.now & P.U32_MAX, (1.0, 2.0, 3.0), ())


def test_measure_reads_across_the_device_clock_wrap():
    m = measure(_WrappingTracker(), samples=5, poll_s=0.0, max_reads=50)
    assert m.samples == 5 and np.allclose(m.tip_mm, (1.0, 2.0, 3.0)) and m.sample_ms < 100  # the newest: after the wrap


def test_a_move_to_the_stroke_floor_shorter_than_one_pulse_is_made():
    timing, limits = TimingModel(), ScheduleLimits()
    start = np.full(30, 67.5)
    start[0] = 35.19  # one shortest deflate pulse would overshoot the floor: clamped, it lands on 35 exactly
    want = start.copy()
    want[0] = 35.0
    sched = plan_move(start, want, timing, limits)
    assert sched.steps and sched.steps[-1].lengths_mm[0] == pytest.approx(35.0, abs=0.05)


class _ScriptedTracker:
    """A 100 Hz tracker on a clock the test steps: each read advances ``step_ms``; sample k (stamp 10 k ms)
    is a dropout when k is in ``drop``, and ``outliers`` maps k to an offset of its tip (a reflection)."""

    def __init__(self, drop=(), outliers=None, step_ms=1):
        self.now, self.step, self.drop, self.outliers, self.reads = 100, step_ms, set(drop), outliers or {}, 0

    def tracker(self, markers=False):
        from torchcont.hardware import protocol as P

        self.reads += 1
        self.now += self.step
        k = self.now // 10
        if k in self.drop:
            return P.TrackerReply(0, 1, 10 * k, self.now, (0.0, 0.0, 0.0), ())
        tip = np.array([100.0, 0.0, -950.0]) + np.asarray(self.outliers.get(k, (0.0, 0.0, 0.0)))
        return P.TrackerReply(P.TRACKER_VALID, 1, 10 * k, self.now, tuple(tip), ())


def test_a_blink_of_a_few_samples_is_not_lost_tracking_however_fast_the_host_polls():
    # 3 samples (30 ms) invalid, polled every 1 ms: 30 invalid replies but 3 invalid samples
    dev = _ScriptedTracker(drop={11, 12, 13})
    m = measure(dev, samples=3, poll_s=0.0)
    assert m.samples == 3 and np.allclose(m.tip_mm, (100.0, 0.0, -950.0)) and dev.reads > 30
    with pytest.raises(ControlStop, match=r"tracking lost: 10 invalid tracker samples in a row \(distinct sample"):
        measure(_ScriptedTracker(drop=set(range(11, 40))), samples=3, poll_s=0.0)


def test_one_outlier_sample_does_not_move_the_measurement():
    dev = _ScriptedTracker(outliers={12: (150.0, 0.0, 0.0)}, step_ms=10)
    m = measure(dev, samples=3, poll_s=0.0)
    assert np.allclose(m.tip_mm, (100.0, 0.0, -950.0)) and m.samples == 2 and m.rejected == 1
    with pytest.raises(ControlStop, match="only 0 of 2 tracker samples within 10 mm of their median"):
        measure(_ScriptedTracker(outliers={12: (150.0, 0.0, 0.0)}, step_ms=10), samples=2, poll_s=0.0)


def test_a_nan_in_a_record_is_written_as_null(tmp_path):
    import json

    from torchcont.control.loop import jsonl_writer

    write, close = jsonl_writer(tmp_path / "l.jsonl")
    write({"error_mm": float("nan"), "true_mm": [1.0, float("inf"), np.float64("nan")], "n": 3})
    close()
    assert json.loads((tmp_path / "l.jsonl").read_text()) == {"error_mm": None, "true_mm": [1.0, None, None], "n": 3}


class _Interrupts(_Fixed):
    """Moves once, then Ctrl-C arrives while it computes the next command."""

    calls = 0

    def __call__(self, measurement, target, obstacles):
        self.calls += 1
        if self.calls > 1:
            raise KeyboardInterrupt
        return self.lengths


def test_ctrl_c_stops_logs_and_confirms_the_valves_then_reraises():
    want = np.full(30, 67.5)
    want[:3] = 72.0
    with simulated_plant(MODEL, time_scale=SCALE) as sim, Device(sim.url) as dev:
        log = []
        with pytest.raises(KeyboardInterrupt) as info:
            run_path(dev, _Interrupts(want), PATH, max_corrections=2, log=log.append)
        assert sim.snapshot().all_closed and sim.firmware.requests["STOP"] >= 1
    assert log[-1]["event"] == "stop" and log[-1]["reason"] == "interrupted" and log[-1]["valves_closed"]
    assert info.value.valves_closed is True


def test_a_log_that_fails_mid_run_stops_safely():
    want = np.full(30, 67.5)
    want[:3] = 72.0
    seen = []

    def log(rec):
        if rec["event"] == "step":
            raise OSError(28, "No space left on device")
        seen.append(rec)

    res, _, fw, closed = _run(_Fixed(want), 1, log=log)
    assert isinstance(res, ControlStop) and res.reason == "log" and res.valves_closed
    assert "the log failed: OSError" in str(res) and closed and fw.executed
    assert [r["event"] for r in seen] == ["start"]  # nothing after the failure was written
