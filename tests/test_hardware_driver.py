"""The host driver against the simulated lower computer: full runs, injected faults, re-sync, bad input."""

from __future__ import annotations

import os
import random
import re
import socket
import threading

import pytest

from torchcont.actuation import Pulse, Schedule, Step
from torchcont.hardware import protocol as P
from torchcont.hardware.driver import (
    Device,
    DeviceError,
    DeviceFault,
    DeviceReset,
    NakError,
    NoAnswer,
    NotOwner,
    PortError,
    ResyncError,
    WatchdogTripped,
    dry_run,
)
from torchcont.hardware.protocol import DeviceState, NakReason, Valve
from torchcont.hardware.simulator import AirbagModel, DeviceConfig, Faults, SimulatedDevice, plan_lengths

MODEL = AirbagModel()
TIMEOUT = 0.05  # fast retries in tests; the simulator answers in well under a millisecond
# pyserial's socket:// close() sleeps 0.3 s; most tests use a pty (a real tty path) where there is one
PTY = hasattr(os, "openpty")


def random_schedule(seed: int = 0, n_targets: int = 4) -> Schedule:
    """A schedule through random airbag lengths; its lengths_mm come from the simulator's airbag model."""
    rng = random.Random(seed)
    targets = [[rng.uniform(35.0, 100.0) for _ in range(30)] for _ in range(n_targets)]
    return plan_lengths(MODEL, [35.0] * 30, targets, settle_ms=50)


SCHEDULE = random_schedule()


def check_run(sim: SimulatedDevice, schedule: Schedule, result, exact: bool = True) -> float:
    """Nothing lost, nothing twice, every step's lengths as planned; returns the worst length error, mm.

    ``exact=False`` after a move to the start, which ends within the start tolerance, not exactly on it.
    """
    fw = sim.firmware
    with sim.lock:
        assert result.steps_done == result.n_steps == len(schedule.steps)
        assert fw.completed_steps(result.run_id) == list(range(len(schedule.steps)))  # each exactly once, in order
        expected = {
            (k, p.airbag, int(Valve.from_action(p.action))): p.open_ms
            for k, s in enumerate(schedule.steps)
            for p in s.pulses
        }
        got = fw.pulse_ms(result.run_id)
        assert got.keys() == expected.keys()
        assert max(abs(got[k] - v) for k, v in expected.items()) < 1e-6  # no valve time lost or doubled
        worst = 0.0
        for rec in fw.executed:
            if rec.run_id == result.run_id and rec.completed:
                want = schedule.steps[rec.step].lengths_mm
                worst = max(worst, max(abs(a - b) for a, b in zip(rec.lengths_mm, want, strict=True)))
        assert worst < 1.0  # the criterion: within 1 mm of the commanded lengths
        assert worst < 1e-6 or not exact  # and in fact exact: the simulated pneumatics are event-driven
        assert not fw.open
    assert sim.snapshot().all_closed
    return worst


def test_schedule_is_nontrivial():
    assert len(SCHEDULE.steps) >= 15 and SCHEDULE.n_pulses >= 90
    assert 10_000 < SCHEDULE.total_ms < 60_000


def test_full_run_every_command_acknowledged():
    with SimulatedDevice(time_scale=100) as sim:
        seen = []
        with Device(sim.url, timeout=TIMEOUT, log=seen.append) as dev:
            result = dev.run(SCHEDULE, progress=True)
        check_run(sim, SCHEDULE, result)
        assert result.retries == 0 and result.resyncs == 0
        assert seen[-1].request == "STOP"
        kinds = {(a.request, a.reply) for a in result.acks}
        assert kinds <= {
            ("UPLOAD_BEGIN", "ACK"),
            ("UPLOAD_STEPS", "ACK"),
            ("UPLOAD_COMMIT", "ACK"),
            ("EXECUTE", "ACK"),
            ("STATUS", "STATUS_REPLY"),
        }
        assert {"UPLOAD_BEGIN", "UPLOAD_STEPS", "UPLOAD_COMMIT", "EXECUTE", "STATUS"} <= {
            a.request for a in result.acks
        }
        assert result.final_status.device_state == DeviceState.DONE
        st = sim.snapshot()
        assert not st.flags & P.FLAG_WATCHDOG_ARMED  # released by the STOP on exit


FAULTS = {
    "drops": Faults(seed=1, drop_rx=0.2, drop_tx=0.2),
    "corruption": Faults(seed=2, corrupt_rx=0.2, corrupt_tx=0.2),
    "split frames": Faults(seed=3, split_tx=0.6),
    "delayed acks": Faults(seed=4, delay_tx=0.2, delay_s=0.12),
    "reboot mid-step": Faults(seed=5, reboot_at=((6, 150),)),
    "reboot at a step boundary": Faults(seed=6, reboot_at=((4, 0),)),
    "everything": Faults(
        seed=7,
        drop_rx=0.05,
        drop_tx=0.05,
        corrupt_rx=0.05,
        corrupt_tx=0.05,
        split_tx=0.3,
        delay_tx=0.05,
        delay_s=0.1,
        reboot_at=((3, 40), (11, 300)),
    ),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_full_run_under_faults(name):
    faults = FAULTS[name]
    with SimulatedDevice(time_scale=100, faults=faults, pty=PTY and name != "everything") as sim:
        with Device(sim.url, timeout=TIMEOUT, retries=12, poll_s=0.01) as dev:
            result = dev.run(SCHEDULE, progress=False)
        check_run(sim, SCHEDULE, result)
        fired = set(sim.fault_log)
        for kind in ("drop_rx", "drop_tx", "corrupt_rx", "corrupt_tx", "split_tx", "delay_tx"):
            if getattr(faults, kind) >= 0.2:
                assert kind in fired, f"{kind} never fired: the test did not exercise it"
        if faults.drop_rx or faults.drop_tx or faults.corrupt_rx or faults.delay_tx:
            assert result.retries > 0
        assert result.resyncs == len(faults.reboot_at) == sim.firmware.boot_counter
        if faults.reboot_at:
            interrupted = [r for r in sim.firmware.executed if not r.completed]
            assert len(interrupted) == len(faults.reboot_at)
            assert [(r.step, r.end_ms) for r in interrupted] == [(s, e) for s, e in faults.reboot_at]


def test_power_loss_mid_run_stops_rather_than_guessing():
    with SimulatedDevice(time_scale=10) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            timer = threading.Timer(0.4, sim.power_cycle)
            timer.start()
            try:
                with pytest.raises(ResyncError, match="lost its progress journal"):
                    dev.run(SCHEDULE, progress=False)
            finally:
                timer.cancel()
        with sim.lock:
            done = sim.firmware.completed_steps(sim.firmware.executed[0].run_id)
            assert done == list(range(len(done))) and 0 < len(done) < len(SCHEDULE.steps)
        assert sim.snapshot().all_closed


def test_reconnects_after_the_link_drops():
    sched = random_schedule(seed=3, n_targets=2)
    with SimulatedDevice(time_scale=20) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            timer = threading.Timer(0.2, sim.drop_connection)
            timer.start()
            result = dev.run(sched, progress=False)
            timer.join()
        check_run(sim, sched, result)


def test_the_same_schedule_runs_twice_and_a_finished_run_is_refused():
    sched = random_schedule(seed=4, n_targets=1)
    back = plan_lengths(MODEL, sched.steps[-1].lengths_mm, [[35.0] * 30])
    with SimulatedDevice(time_scale=100, pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            r1 = dev.run(sched, progress=False)
            dev.run(back, progress=False)
            r2 = dev.run(sched, progress=False)
            assert r1.run_id != r2.run_id
            with pytest.raises(NakError, match="already_executed") as e:
                dev.execute(r2.run_id, 0)
            assert e.value.nak.reason == NakReason.ALREADY_EXECUTED
        for r in (r1, r2):
            assert sim.firmware.completed_steps(r.run_id) == list(range(len(sched.steps)))


def test_schedule_beyond_the_device_limits_is_refused_before_sending():
    with SimulatedDevice(config=DeviceConfig(max_open_valves=3, max_steps=100), pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            with pytest.raises(ValueError, match="step 0: 6 valves at once, the device allows 3"):
                dev.run(SCHEDULE, progress=False)
            small = Schedule(30, (Step((Pulse(0, "inflate", 50),)),) * 101, (50.0,) * 30)
            with pytest.raises(ValueError, match="101 steps, the device holds 100"):
                dev.run(small, progress=False)
        assert "UPLOAD_BEGIN" not in sim.firmware.requests


def test_out_of_range_command_gets_a_nak():
    with SimulatedDevice() as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            dev._request(P.UploadBegin(5, 1))
            bad = P.UploadSteps(0, (P.WireStep((P.WirePulse(31, Valve.INFLATE, 100),)),))
            with pytest.raises(NakError, match="refused UPLOAD_STEPS: out_of_range") as e:
                dev._request(bad)
            assert e.value.nak.detail == 0
            assert any(a.reply == "NAK" for a in dev.acks)
        assert sim.snapshot().all_closed


def test_leaving_the_context_on_an_exception_stops_the_device():
    with SimulatedDevice(time_scale=1, pty=PTY) as sim:
        with pytest.raises(RuntimeError, match="operator"):
            with Device(sim.url, timeout=TIMEOUT) as dev:
                dev.upload(SCHEDULE, 77)
                dev.execute(77, 0)
                assert not sim.snapshot().all_closed
                raise RuntimeError("operator pulled the plug")
        st = sim.snapshot()
        assert st.all_closed and st.device_state == DeviceState.STOPPED
        assert sim.firmware.stop_acks and sim.firmware.stop_acks[-1][1]


def test_giving_up_after_a_reset_leaves_the_valves_closed():
    with SimulatedDevice(time_scale=1) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            timer = threading.Timer(0.3, sim.reset)
            timer.start()
            with pytest.raises(ResyncError, match="reset 1 times during the run; giving up"):
                dev.run(SCHEDULE, progress=False, max_resyncs=0)
            timer.join()
        st = sim.snapshot()
        assert st.all_closed and sim.firmware.stop_acks  # STOP was sent on the way out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("url", [f"socket://127.0.0.1:{free_port()}", "/dev/does-not-exist", "nosuch://x"])
def test_unknown_port_is_a_one_line_error(url):
    with pytest.raises(PortError, match="cannot open port") as e:
        Device(url, timeout=TIMEOUT).open()
    assert "\n" not in str(e.value) and url in str(e.value)


@pytest.mark.parametrize("where", ["mute", "loop"])
def test_silent_device_is_reported_and_valves_stay_closed(where):
    if where == "loop":
        dev = Device("loop://", timeout=0.02, retries=3, heartbeat=False)
        with pytest.raises(NoAnswer, match="no answer from loop:// to HELLO after 3 tries"):
            dev.open()
        return
    with SimulatedDevice(faults=Faults(mute=True)) as sim:
        with pytest.raises(NoAnswer, match="no answer from socket://.* to HELLO after 3 tries") as e:
            Device(sim.url, timeout=0.02, retries=3).open()
        assert "\n" not in str(e.value)
        assert sim.snapshot().all_closed and sim.firmware.requests == {}


def test_commands_need_an_open_port():
    dev = Device("loop://")
    with pytest.raises(DeviceError, match="not open"):
        dev.status()
    with pytest.raises(DeviceError, match="not open"):
        dev.run(SCHEDULE)
    with pytest.raises(ValueError, match="timeouts must be > 0"):
        Device("loop://", timeout=0)


def test_dry_run_validates_and_describes_without_a_port():
    text = dry_run(SCHEDULE)
    assert text.startswith(SCHEDULE.table())
    last = text.splitlines()[-1]
    assert f"{len(SCHEDULE.steps)} steps, {SCHEDULE.n_pulses} pulses" in last and "UPLOAD_STEPS frames" in last
    with pytest.raises(ValueError, match="at most 32 airbags"):
        dry_run(Schedule(33, (), (50.0,) * 33))
    with pytest.raises(ValueError, match="payload bytes"):
        dry_run(SCHEDULE, max_payload=20)


def test_commands_outside_run_report_a_reset_and_stop_still_works():
    with SimulatedDevice() as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            sim.reset()
            threading.Event().wait(0.1)  # the device boots (deaf for boot_s)
            with pytest.raises(DeviceReset, match=r"reset \(boot counter 0 → 1\)"):
                dev.status()
            dev.stop()  # an emergency stop is never refused for a reset
            assert dev.hello().boot_counter == 1
            assert dev.status().boot_counter == 1


def test_run_refuses_a_schedule_that_does_not_start_where_the_airbags_are():
    with SimulatedDevice(config=DeviceConfig(initial_lengths_mm=(50.0,) * 30), pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            with pytest.raises(ValueError, match="airbag 0 is at 50.00 mm, the schedule starts it at 35.00 mm"):
                dev.run(SCHEDULE, progress=False)
        assert "UPLOAD_BEGIN" not in sim.firmware.requests


def test_simulator_follows_the_actuation_timing_model_with_dead_time():
    """The simulator takes torchcont.actuation.TimingModel (duck-typed) and the planner's schedules."""
    import numpy as np

    from torchcont.actuation import TimingModel, build_schedule

    timing = TimingModel(inflate_delay_ms=40.0, deflate_delay_ms=30.0, inflate_tau_ms=1200.0)
    rng = np.random.default_rng(0)
    path = np.concatenate([np.full((1, 30), 67.5), rng.uniform(40.0, 95.0, size=(3, 30))])
    sched = build_schedule(path, timing, settle_ms=20)
    cfg = DeviceConfig(initial_lengths_mm=tuple(path[0]))
    with SimulatedDevice(time_scale=100, airbag_model=timing, config=cfg, pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            result = dev.run(sched, progress=False)
        check_run(sim, sched, result)
    ends = sched.metadata["path_step_end"]
    want = path[1:] - np.asarray(sched.metadata["residual_mm"])  # expected = wanted − residual
    assert np.allclose([sched.steps[k].lengths_mm for k in ends], want, atol=1e-9)


EXPERIMENT_1 = [
    (300.0, 0.0, -800.0),
    (0.0, 300.0, -800.0),
    (-300.0, 0.0, -800.0),
    (0.0, -300.0, -800.0),
    (0.0, 0.0, -950.0),
]


@pytest.mark.parametrize(
    "faults", [Faults(), Faults(seed=11, drop_rx=0.1, drop_tx=0.1, corrupt_tx=0.05, split_tx=0.3, reboot_at=((5, 60),))]
)
def test_experiment_1_end_to_end(faults):
    """The paper's Experiment 1: tip targets → solved shapes → airbag lengths → schedule → device.

    Its fifth target, (0, 0, −950) mm, is an unstable equilibrium of the discrete model at n = 20
    (issue #23: UNSTABLE, and the stable shape at n = 40 needs an airbag below 35 mm): the planner
    refuses it, and the other four run."""
    import numpy as np

    import torchcont as tc
    from torchcont.actuation import TimingModel, schedule_for_targets

    robot, timing = tc.Robot.paper(), TimingModel()
    with pytest.raises(ValueError, match=r"\(0.0, 0.0, -950.0\) mm: the solver ended UNSTABLE"):
        schedule_for_targets(robot, EXPERIMENT_1[4:], timing=timing)
    sched = schedule_for_targets(robot, EXPERIMENT_1[:4], timing=timing)
    assert sched.metadata["solver_status"] == ["converged"] * 4
    assert max(sched.metadata["tip_error_mm"]) < 1e-3
    cfg = DeviceConfig(initial_lengths_mm=sched.initial_lengths_mm)
    with SimulatedDevice(
        time_scale=50, airbag_model=timing, config=cfg, faults=faults, pty=PTY and not faults.reboot_at
    ) as sim:
        with Device(sim.url, timeout=TIMEOUT, retries=12, poll_s=0.01) as dev:
            result = dev.run(sched, progress=False)
        check_run(sim, sched, result)
        assert result.resyncs == len(faults.reboot_at)
        # at the end of each target's moves the airbags are within 1 mm of the lengths the geometry wants
        wanted = np.asarray(sched.metadata["residual_mm"]) + np.asarray(
            [sched.steps[k].lengths_mm for k in sched.metadata["path_step_end"]]
        )
        with sim.lock:
            done = {r.step: r.lengths_mm for r in sim.firmware.executed if r.completed and r.run_id == result.run_id}
        got = np.asarray([done[k] for k in sched.metadata["path_step_end"]])
        assert np.abs(got - wanted).max() < 1.0


def test_device_configures_the_watchdog():
    with SimulatedDevice(pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT, watchdog_ms=300, watchdog_action="vent", vent_ms=500) as dev:
            assert (dev.info.watchdog_ms, dev.info.watchdog_action) == (300, 1)
            assert dev.heartbeat_s == pytest.approx(0.015)  # a twentieth of the watchdog
            with sim.lock:
                fw = sim.firmware
                assert (fw.watchdog_ms, fw.watchdog_action, fw.vent_ms) == (300, P.WatchdogAction.VENT, 500)
            with pytest.raises(ValueError, match=r"watchdog_ms must be an integer in \[200, 60000\] ms .*got 10"):
                dev.configure(watchdog_ms=10)  # checked here, before anything is sent
            with pytest.raises(NakError, match="out_of_range"):
                dev._request(P.Config(10, 0, 3000))  # the device checks it too


def test_missing_pyserial_says_how_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "serial", None)
    with pytest.raises(ImportError, match=r'pip install pyserial \(in a checkout: pip install -e "\.\[hardware\]"\)'):
        Device("loop://").open()
    assert "UPLOAD_STEPS" in dry_run(SCHEDULE)  # the dry run needs no pyserial


# -- reliability: shutdown paths, argument ranges, resets while idle, dead links ------------------
_CHILD = r"""
import sys, types
pkg = types.ModuleType("torchcont")  # the driver without the package __init__ (which imports torch)
pkg.__path__ = [sys.argv[1]]
sys.modules["torchcont"] = pkg
from torchcont.hardware import protocol as P
from torchcont.hardware.driver import Device

url, mode = sys.argv[2], sys.argv[3]
dev = Device(url, timeout=0.05).open()  # no `with`, no close()
step = P.WireStep((P.WirePulse(0, P.Valve.INFLATE, 5000), P.WirePulse(1, P.Valve.INFLATE, 5000)))
dev._request(P.UploadBegin(9, 1))
dev._request(P.UploadSteps(0, (step,)))
dev._request(P.UploadCommit(P.steps_crc([step])))
dev.execute(9)
if mode == "exit":
    sys.exit(0)
raise RuntimeError("a bug in the script after EXECUTE")
"""


@pytest.mark.parametrize("mode", ["exit", "exception"])
def test_an_open_device_is_stopped_when_the_interpreter_exits(mode):
    """No `with`, then sys.exit(0) or an uncaught exception: the valves close at once, not at the watchdog."""
    import subprocess
    import sys
    from pathlib import Path

    import torchcont

    root = str(Path(torchcont.__file__).parent)
    with SimulatedDevice(config=DeviceConfig(watchdog_ms=10_000), pty=PTY) as sim:
        p = subprocess.run(
            [sys.executable, "-c", _CHILD, root, sim.url, mode], capture_output=True, text=True, timeout=30
        )
        assert p.returncode == (0 if mode == "exit" else 1), p.stderr
        with sim.lock:
            fw = sim.firmware
            assert fw.requests["EXECUTE"] == 1 and fw.executed  # it was running
            assert fw.stop_acks and fw.stop_acks[-1][1]  # STOP arrived, valves closed
            assert not fw.armed  # STOP RELEASE: the host left on purpose
        st = sim.snapshot()
        assert st.all_closed and st.device_state == DeviceState.STOPPED


def test_a_failed_open_after_hello_releases_the_watchdog():
    """HELLO arms the watchdog: whatever fails after it, STOP (release) goes out before the port closes."""
    cfg = DeviceConfig(watchdog_action="vent", watchdog_ms=200)
    with SimulatedDevice(config=cfg, pty=PTY) as sim:
        # checked before anything is sent
        with pytest.raises(ValueError, match=r"watchdog_ms must be an integer in \[200, 60000\] ms .*got 10"):
            Device(sim.url, timeout=TIMEOUT, watchdog_ms=10)
        assert sim.firmware.requests == {}
        # the vent time is checked against the device's pulse range, known only after HELLO
        with pytest.raises(ValueError, match=r"vent_ms must be an integer in \[20, 20000\] ms"):
            Device(sim.url, timeout=TIMEOUT, vent_ms=5).open()
        with sim.lock:
            assert sim.firmware.requests["HELLO"] == 1 and "CONFIG" not in sim.firmware.requests
            assert sim.firmware.requests["STOP"] == 1 and not sim.firmware.armed
        # the device refuses CONFIG (BUSY: a schedule left running by this session's earlier connection)
        with Device(sim.url, timeout=TIMEOUT) as dev:
            dev.upload(SCHEDULE, 5)
            dev.execute(5)
            dev._close_port()  # gone without STOP
        # another session may not even say HELLO while that lease runs, and sends no STOP
        with pytest.raises(NotOwner, match="held by another session: HELLO refused"):
            Device(sim.url, timeout=TIMEOUT, watchdog_ms=300).open()
        again = Device(sim.url, timeout=TIMEOUT, watchdog_ms=300)
        again.session, again._seq = dev.session, dev._seq  # the same session (token and numbering), reconnecting
        with pytest.raises(NakError, match="refused CONFIG: busy"):
            again.open()
        with sim.lock:
            assert sim.firmware.requests["STOP"] == 2 and not sim.firmware.armed and not sim.firmware.open
            assert sim.firmware.owner == 0  # released
        threading.Event().wait(0.3)  # longer than the watchdog: it stays quiet, nothing vents
        assert not sim.firmware.watchdog_trips and sim.snapshot().all_closed


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda dev: dev.configure(watchdog_ms=100_000), r"watchdog_ms must be an integer in \[200, 60000\] ms"),
        (lambda dev: dev.configure(vent_ms=-1), r"vent_ms must be an integer in \[0, 65535\] ms, got -1"),
        (lambda dev: dev.configure(watchdog_action="bogus"), "watchdog_action must be 'hold' or 'vent'"),
        (
            lambda dev: dev.run(SCHEDULE, progress=False, run_id=2**32),
            r"run_id must be an integer in \[1, 4294967295\]",
        ),
        (lambda dev: dev.run(SCHEDULE, progress=False, run_id=-5), "run_id must be an integer in .* got -5"),
    ],
    ids=["watchdog_ms", "vent_ms", "watchdog_action", "run_id-2**32", "run_id-negative"],
)
def test_out_of_range_arguments_are_value_errors_before_sending(call, message):
    with SimulatedDevice(pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT, heartbeat=False) as dev:
            before = dict(sim.firmware.requests)
            with pytest.raises(ValueError, match=message):
                call(dev)
            assert sim.firmware.requests == before  # nothing was sent


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"poll_s": -1}, "poll_s must be finite and > 0 s"),
        ({"backoff": 0}, "backoff must be a finite factor ≥ 1"),
        ({"timeout": float("inf")}, "timeouts must be > 0 s and finite"),
        ({"watchdog_action": "bogus"}, "watchdog_action must be 'hold' or 'vent'"),
        ({"watchdog_ms": 70_000}, r"watchdog_ms must be an integer in \[200, 60000\] ms .*got 70000"),
    ],
    ids=["poll_s", "backoff", "timeout", "watchdog_action", "watchdog_ms"],
)
def test_device_arguments_are_checked_on_construction(kw, message):
    with pytest.raises(ValueError, match=message):
        Device("loop://", **kw)


def test_a_step_beyond_the_wire_format_is_refused_before_anything_is_sent():
    big = Schedule(
        30, (Step((Pulse(0, "inflate", 100),)), Step((Pulse(0, "inflate", 100),), settle_ms=70_000)), (35.0,) * 30
    )
    message = r"step 1: does not fit the wire format: settle_ms must be an integer in \[0, 65535\] ms, got 70000"
    with pytest.raises(ValueError, match=message):
        dry_run(big)
    with SimulatedDevice(pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT, heartbeat=False) as dev:
            with pytest.raises(ValueError, match=message):
                dev.check(big)
            with pytest.raises(ValueError, match=message):
                dev.run(big, progress=False)
        assert "UPLOAD_BEGIN" not in sim.firmware.requests and sim.snapshot().all_closed


@pytest.mark.parametrize("sense", [True, False])
def test_a_reset_while_idle_is_recovered_from_whether_or_not_lengths_are_sensed(sense):
    sched = random_schedule(0, 1)
    with SimulatedDevice(time_scale=100, config=DeviceConfig(sense_lengths=sense), pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT, heartbeat=False) as dev:
            sim.reset()
            threading.Event().wait(0.1)  # the device boots (deaf for boot_s)
            result = dev.run(sched, progress=False)
        assert result.resyncs == 1
        check_run(sim, sched, result)


def test_after_a_dead_link_each_shutdown_stop_gets_one_short_try():
    """Device silent mid-run: STATUS exhausts its retries, then the STOPs of run() and close() get one try each."""
    import dataclasses
    import time

    sent: list[tuple[float, int]] = []  # (time, message type) of every frame written
    with SimulatedDevice(time_scale=1, pty=PTY) as sim:
        dev = Device(sim.url, timeout=TIMEOUT, retries=4, heartbeat=False)
        write = dev._write

        def spy(data: bytes) -> None:
            for frame in P.FrameReader().feed(data):
                sent.append((time.monotonic(), frame.type))
            write(data)

        dev._write = spy
        with pytest.raises(NoAnswer, match="to STATUS after 4 tries"):
            with dev:
                threading.Timer(0.2, lambda: setattr(sim, "faults", dataclasses.replace(sim.faults, mute=True))).start()
                dev.run(SCHEDULE, progress=False)
        t_dead = max(t for t, ty in sent if ty == P.MsgType.STATUS)
        stops = [t for t, ty in sent if ty == P.MsgType.STOP and t > t_dead]
        assert len(stops) == 2  # one STOP from run(), one STOP RELEASE from close(): one try each
        assert stops[-1] - stops[0] < 3 * TIMEOUT  # one timeout apart, not a whole retry schedule (≈ 0.4 s)
        assert dev._port is None


def test_close_closes_the_port_even_if_its_stop_is_interrupted():
    """A second Ctrl-C during close()'s STOP: the interrupt propagates, the port is closed anyway."""
    with SimulatedDevice(pty=PTY) as sim:
        dev = Device(sim.url, timeout=TIMEOUT).open()

        def interrupted(release: bool = False) -> None:
            raise KeyboardInterrupt

        dev.stop = interrupted
        with pytest.raises(KeyboardInterrupt):
            dev.close()
        assert dev._port is None and dev._hb_thread is None
        from torchcont.hardware import session

        assert dev not in session._OPEN_DEVICES  # nothing left for the exit hook


# -- a lossy link (Bluetooth), schedules in a row, one owner ------------------------------------------
def lossy_schedule() -> Schedule:
    """10 steps from the nominal 67.5 mm through two random shapes (≈ 10 s of valve time)."""
    rng = random.Random(0)
    targets = [[rng.uniform(45.0, 90.0) for _ in range(30)] for _ in range(2)]
    return plan_lengths(MODEL, [67.5] * 30, targets, settle_ms=50)


LOSSY = {
    "10% drop + 5% corruption + a reboot": lambda seed: Faults(
        seed=seed, drop_rx=0.1, drop_tx=0.1, corrupt_rx=0.05, corrupt_tx=0.05, reboot_at=((3, 100),)
    ),
    "30% drop": lambda seed: Faults(seed=seed, drop_rx=0.3, drop_tx=0.3),
}
# the defaults' proportions (1000 ms watchdog, 0.25 s first timeout, 0.5 s cap) at a quarter of the time
LOSSY_WATCHDOG_MS, LOSSY_TIMEOUT = 250, 0.0625


@pytest.mark.parametrize("name", list(LOSSY))
def test_twenty_seeded_runs_over_a_lossy_link_complete_without_a_false_trip(name):
    """Issue #25: 20 seeds each, watchdog action VENT: every run completes, no trip, no vent, no step twice.

    Three lost requests used to be 0.25 + 0.375 + 0.56 s of silence (more than the watchdog) while the
    heartbeat waited behind the retrying request: now the heartbeat has its own path.
    """
    sched = lossy_schedule()
    assert sched.steps[3].duration_ms > 100  # the reboot point exists
    final = sched.steps[-1].lengths_mm
    failures = []
    for seed in range(20):
        faults = LOSSY[name](seed)
        cfg = DeviceConfig(
            watchdog_ms=LOSSY_WATCHDOG_MS, watchdog_action="vent", initial_lengths_mm=sched.initial_lengths_mm
        )
        with SimulatedDevice(time_scale=100, faults=faults, config=cfg, pty=PTY) as sim:
            try:
                kw = {"timeout": LOSSY_TIMEOUT, "max_timeout": 2 * LOSSY_TIMEOUT, "watchdog_action": "vent"}
                with Device(sim.url, **kw) as dev:
                    result = dev.run(sched, progress=False)
                    dev.stop()  # what `hw run` does after a run
                    dev.status()
            except (DeviceError, ValueError) as exc:  # ValueError: the start check after a vent
                failures.append(f"seed {seed}: {type(exc).__name__}: {exc}")
                continue
            with sim.lock:
                fw = sim.firmware
                trips, armed, lengths = list(fw.watchdog_trips), fw.armed, tuple(fw.lengths)
            if trips:
                failures.append(f"seed {seed}: {len(trips)} watchdog trips, first after {trips[0].silence_s:.3f} s")
            if armed:
                failures.append(f"seed {seed}: the watchdog is still armed after close (STOP RELEASE lost)")
            if max(abs(a - b) for a, b in zip(lengths, final, strict=True)) > 1e-6:  # e.g. vented after the end
                failures.append(f"seed {seed}: airbags moved after the schedule completed")
            if result.resyncs != len(faults.reboot_at):
                failures.append(f"seed {seed}: {result.resyncs} re-syncs, {len(faults.reboot_at)} reboots")
            try:
                check_run(sim, sched, result)  # each step exactly once, exact valve times
            except AssertionError as exc:
                failures.append(f"seed {seed}: {exc}")
    assert not failures, "\n".join(failures)


def test_a_finished_schedule_is_not_vented_when_the_host_then_vanishes():
    """VENT is for a trip that cuts a running schedule; a robot at rest keeps its shape."""
    sched = random_schedule(seed=8, n_targets=1)
    cfg = DeviceConfig(watchdog_ms=150, watchdog_action="vent", initial_lengths_mm=sched.initial_lengths_mm)
    with SimulatedDevice(time_scale=100, config=cfg, pty=PTY) as sim:
        dev = Device(sim.url, timeout=TIMEOUT, watchdog_action="vent").open()
        dev.run(sched, progress=False)
        dev._stop_heartbeat()
        dev._close_port()  # gone without STOP: a genuine trip follows
        threading.Event().wait(0.5)
        with sim.lock:
            [trip] = sim.firmware.watchdog_trips
            assert not trip.during_run and trip.action == P.WatchdogAction.VENT
            assert tuple(sim.firmware.lengths) == sched.steps[-1].lengths_mm  # nothing vented
        assert sim.snapshot().all_closed


def test_a_watchdog_trip_during_upload_is_reported_as_such():
    sched = random_schedule(seed=9, n_targets=1)
    steps = [P.WireStep.from_step(s) for s in sched.steps]
    with SimulatedDevice(config=DeviceConfig(watchdog_ms=100), pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT, heartbeat=False) as dev:
            dev._request(P.UploadBegin(5, len(steps)))
            threading.Event().wait(0.3)  # this host goes quiet mid-upload: a genuine trip
            with pytest.raises(WatchdogTripped, match=r"watchdog tripped .*100 ms\): UPLOAD_STEPS refused until HELLO"):
                dev._request(P.chunk_steps(steps)[0])
            assert sim.firmware.watchdog_trips and not sim.firmware.watchdog_trips[0].during_run
            dev.hello()  # clears the trip: the upload can start again
            dev.upload(sched, 6)


def test_three_schedules_in_a_row_each_start_from_where_the_last_one_ended():
    """One powered device, three schedules: the driver reads the lengths and moves to each start first."""
    rng = random.Random(5)
    first = plan_lengths(MODEL, [67.5] * 30, [[rng.uniform(40, 95) for _ in range(30)]], settle_ms=20)
    second = plan_lengths(MODEL, [50.0] * 30, [[rng.uniform(40, 95) for _ in range(30)]], settle_ms=20)
    cfg = DeviceConfig(initial_lengths_mm=(67.5,) * 30)
    with SimulatedDevice(time_scale=200, config=cfg, pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            results = [dev.run(s, progress=False, move_to_start=True) for s in (first, second, first)]
            with pytest.raises(ValueError, match="the schedule starts it at 50.00 mm"):
                dev.run(second, progress=False)  # without move_to_start: refused, as before
        assert [r.move_steps > 0 for r in results] == [False, True, True]
        for r, s in zip(results, (first, second, first), strict=True):
            assert r.steps_done == len(s.steps)
            check_run(sim, s, r, exact=r.move_steps == 0)  # each step once, ≤ 1 mm from the plan
        assert sim.snapshot().all_closed


def test_the_move_to_the_start_corrects_a_wrong_timing_model_in_passes():
    """The device's airbags are 25 % slower than the host's timing model: a second pass fixes the error."""
    from torchcont.actuation import TimingModel

    slow = AirbagModel(tau_inflate_ms=1875.0, tau_deflate_ms=1250.0)
    sched = plan_lengths(MODEL, [67.5] * 30, [[70.0] * 30])
    cfg = DeviceConfig(initial_lengths_mm=(90.0,) * 15 + (40.0,) * 15)
    with SimulatedDevice(time_scale=200, config=cfg, airbag_model=slow, pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            result = dev.run(sched, progress=False, move_to_start=True, timing=TimingModel())
            with sim.lock:
                runs = {r.run_id for r in sim.firmware.executed} - {result.run_id}
        assert len(runs) >= 2  # one move fell short, another finished it
        assert result.steps_done == len(sched.steps)
    no_sense = DeviceConfig(initial_lengths_mm=(90.0,) * 30, sense_lengths=False)
    with SimulatedDevice(time_scale=200, config=no_sense, pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            assert dev.run(sched, progress=False, move_to_start=True).move_steps == 0  # nothing known, nothing moved


def test_a_second_client_can_neither_stop_nor_drive_a_run_it_does_not_own():
    """Two hosts on one link (TCP): the owner's run completes untouched; the other may only read STATUS."""
    from torchcont.hardware.protocol import FLAG_OWNED, FLAG_OWNER

    out: list = []
    with SimulatedDevice(time_scale=20) as sim:
        with Device(sim.url, timeout=TIMEOUT) as owner:
            t = threading.Thread(target=lambda: out.append(owner.run(SCHEDULE, progress=False)))
            t.start()
            try:
                for _ in range(200):
                    if sim.snapshot().device_state == DeviceState.RUNNING:
                        break
                    threading.Event().wait(0.01)
                with pytest.raises(NotOwner, match="held by another session: HELLO refused") as e:
                    Device(sim.url, timeout=TIMEOUT).open()
                assert 0 < e.value.nak.detail <= 1000  # the lease left, ms
                other = Device(sim.url, timeout=TIMEOUT, heartbeat=False)
                other._open_port()
                try:
                    for msg in (P.Stop(), P.Stop(P.STOP_RELEASE), P.UploadBegin(7, 1), P.Execute(7, 0)):
                        with pytest.raises(NotOwner, match=f"{msg.TYPE.name} refused"):
                            other._request(msg)
                    st = other._request(P.Status(), P.StatusReply)  # reading is allowed
                    assert st.device_state == DeviceState.RUNNING and st.flags & FLAG_OWNED
                    assert not st.flags & FLAG_OWNER
                    other.heartbeat()  # ignored: it feeds nothing
                finally:
                    other._close_port()
            finally:
                t.join(timeout=30)
        [result] = out
        check_run(sim, SCHEDULE, result)  # every step once, exact valve times: nothing was stopped or driven
        assert result.retries == 0  # the owner's replies and retransmission cache were never disturbed
        with sim.lock:
            fw = sim.firmware
            assert fw.refused == {"HELLO": 1, "STOP": 2, "UPLOAD_BEGIN": 1, "EXECUTE": 1}
            assert len(fw.stop_acks) == 1  # the owner's STOP RELEASE on close, nobody else's
            assert fw.owner == 0  # released


def test_the_session_survives_a_reset_and_ends_by_release_or_silence():
    with SimulatedDevice(config=DeviceConfig(watchdog_ms=200)) as sim:
        first = Device(sim.url, timeout=TIMEOUT).open()
        sim.reset()
        threading.Event().wait(0.3)  # the device boots; the owner's heartbeats keep its lease
        with pytest.raises(NotOwner):
            Device(sim.url, timeout=TIMEOUT).open()  # the owner is kept with the journal
        assert first.hello().boot_counter == 1  # the owner re-syncs
        first._stop_heartbeat()
        first._close_port()  # gone without STOP RELEASE
        threading.Event().wait(0.3)  # longer than the 200 ms lease
        with Device(sim.url, timeout=TIMEOUT) as second:
            assert second.status().flags & P.FLAG_OWNER  # the lapsed lease was claimed
        with Device(sim.url, timeout=TIMEOUT) as third:  # `second` released the device on close: free at once
            assert third.status().flags & P.FLAG_OWNER
            sim.power_cycle()  # power loss forgets the owner
            threading.Event().wait(0.1)
            with Device(sim.url, timeout=TIMEOUT) as fourth:  # no lease to wait for
                assert fourth.status().flags & P.FLAG_OWNER


def test_a_version_1_device_is_named_as_such():
    """A version-1 device answers a version-2 frame with its own NAK BAD_VERSION; the host says so."""
    import struct

    server = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        conn, _ = server.accept()
        reader = P.FrameReader()
        with conn:
            while data := conn.recv(4096):
                for item in reader.feed(data):
                    if isinstance(item, P.Frame):  # version, type, seq have the same offsets in version 1
                        body = struct.pack("<BBHH", 1, P.MsgType.NAK, item.seq, 8)
                        body += struct.pack("<BBHI", item.type, NakReason.BAD_VERSION, 1, 0)
                        conn.sendall(P.cobs_encode(body + P.CRC.pack(P.crc32(body))) + P.DELIMITER)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        url = f"socket://127.0.0.1:{server.getsockname()[1]}"
        with pytest.raises(DeviceError, match="speaks protocol version 1, this driver 2"):
            Device(url, timeout=TIMEOUT, retries=3, heartbeat=False).open()
    finally:
        server.close()


def test_a_device_fault_mid_run_stops_the_run_with_its_code():
    sched = random_schedule(seed=2, n_targets=1)
    with SimulatedDevice(time_scale=100, faults=Faults(fault_at=((2, 0),)), pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            with pytest.raises(DeviceFault, match="device fault at step 2: fault 200") as e:
                dev.run(sched, progress=False)
            assert e.value.state == 200
            assert [a.detail for a in dev.acks if a.request == "STATUS"][-1] == "fault 200, next step 2"
        with sim.lock:
            assert sim.firmware.completed_steps(sim.firmware.executed[0].run_id) == [0, 1]
        assert sim.snapshot().all_closed


# -- bursts, reordered duplicates, interrupted opens, resets in CONFIG, terminated scripts --------------
def test_a_burst_of_crc_corruption_mid_run_costs_time_not_tries():
    """0.5 s of host frames with a bad CRC (the header intact: NAK BAD_CRC each) during a run: it completes.

    Each NAK BAD_CRC used to be an immediate retransmission counted as one of the 24 tries, so the
    burst used the whole retry budget in milliseconds and the run died with the valves open.
    """
    import dataclasses
    import time

    sched = SCHEDULE  # ≈ 1.9 s at time scale 20: the burst falls well inside it
    with SimulatedDevice(time_scale=20, pty=PTY) as sim:

        def burst_after_execute(rec) -> None:
            if rec.request == "EXECUTE":  # open a 0.5 s window 50 ms after the run starts
                t = time.monotonic() - sim.t_start + 0.05
                sim.faults = dataclasses.replace(sim.faults, windows=(("crc_rx", t, t + 0.5),))

        with Device(sim.url, log=burst_after_execute) as dev:
            result = dev.run(sched, progress=False)
        check_run(sim, sched, result)
        assert sim.fault_log.count("crc_rx") >= 10  # the burst hit the polls (and heartbeats) of the run
        assert not sim.firmware.watchdog_trips
        assert result.retries > 0


def test_a_device_that_hears_only_corrupted_frames_waits_out_every_try_and_says_so():
    """Every host frame with a bad CRC: NoAnswer after the whole retry schedule in time, naming the corruption."""
    import time

    with SimulatedDevice(faults=Faults(windows=(("crc_rx", 0.0, 1e9),)), pty=PTY) as sim:
        dev = Device(sim.url, timeout=TIMEOUT, retries=4, backoff=1.5, max_timeout=1.0)
        t = time.monotonic()
        with pytest.raises(NoAnswer, match=r"to HELLO after 4 tries .*answered only NAK BAD_CRC") as info:
            dev.open()
        elapsed = time.monotonic() - t
        budget = TIMEOUT * (1 + 1.5 + 1.5**2 + 1.5**3)  # the four tries' timeouts
        assert elapsed >= budget + TIMEOUT  # …and the one-try STOP RELEASE on the way out waits its own timeout
        naks = int(re.search(r"NAK BAD_CRC \((\d+)\)", str(info.value)).group(1))
        assert 4 <= naks <= 4 * (1 + 3)  # at most 3 immediate resends a try: no storm


def test_a_reordered_duplicate_of_execute_after_stop_is_not_executed_again():
    """Every host frame delivered again 0.3 s later (EXECUTE's after STOP): older seqs are refused, valves stay shut."""
    import time

    sched = plan_lengths(MODEL, [35.0] * 30, [[90.0] * 3 + [35.0] * 27])  # ≈ 2 s of inflation
    with SimulatedDevice(faults=Faults(dup_rx=1.0, dup_s=0.3), pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT) as dev:
            dev.upload(sched, run_id=42)
            dev.execute(42)
            time.sleep(0.05)
            dev.stop()
            time.sleep(0.5)  # every duplicate (EXECUTE's included) has arrived
            st = dev.status()
            assert st.device_state == DeviceState.STOPPED and st.all_closed
        with sim.lock:
            fw = sim.firmware
            assert fw.requests["EXECUTE"] == 1 and len(fw.executed) == 1
            assert fw.stale["EXECUTE"] == 1 and fw.stale["UPLOAD_BEGIN"] == 1  # seen and refused
            assert "dup_rx" in sim.fault_log


@pytest.mark.parametrize("how", ["no answer", "Ctrl-C"])
def test_an_open_that_fails_during_hello_releases_the_device(how):
    """HELLO arrived (claimed, armed) but its reply was lost; the open fails: STOP RELEASE, one try, goes out."""
    with SimulatedDevice(faults=Faults(windows=(("drop_tx", 0.0, 1e9),)), pty=PTY) as sim:
        dev = Device(sim.url, timeout=TIMEOUT, retries=3)
        if how == "Ctrl-C":
            wait = dev._wait
            calls = []

            def interrupted(seq, deadline):
                calls.append(seq)
                if len(calls) == 1:
                    raise KeyboardInterrupt
                return wait(seq, deadline)

            dev._wait = interrupted
        with pytest.raises(KeyboardInterrupt if how == "Ctrl-C" else NoAnswer):
            dev.open()
        with sim.lock:
            fw = sim.firmware
            assert fw.requests["HELLO"] >= 1 and fw.requests["STOP"] == 1
            assert fw.owner == 0 and not fw.armed  # released: another host may claim it at once
        assert dev._port is None and dev._hb_thread is None and dev.stop_acked is False


def test_a_reset_while_open_sends_config_is_resynced():
    """The device resets as CONFIG arrives: open() says HELLO again and sends CONFIG again, once."""
    with SimulatedDevice(faults=Faults(reboot_on=("CONFIG",)), pty=PTY) as sim:
        with Device(sim.url, timeout=TIMEOUT, watchdog_ms=2000, watchdog_action="vent") as dev:
            assert dev.info.boot_counter == 1 and dev.info.watchdog_ms == 2000
            with sim.lock:
                fw = sim.firmware
                assert fw.boot_counter == 1 and fw.watchdog_ms == 2000 and fw.requests["HELLO"] == 2  # and the re-sync
            assert dev.status().boot_counter == 1  # no DeviceReset afterwards


@pytest.mark.parametrize("ms", [50, 199])
def test_a_watchdog_below_20_heartbeats_is_refused(ms):
    """20 heartbeats of ≥ 10 ms must fit in the watchdog, or a false trip needs fewer than 20 frames lost."""
    with pytest.raises(ValueError, match=rf"watchdog_ms must be an integer in \[200, 60000\] ms .*got {ms}$"):
        Device("loop://", watchdog_ms=ms)
    with SimulatedDevice(pty=PTY) as sim, Device(sim.url, timeout=TIMEOUT) as dev:
        with pytest.raises(ValueError, match=r"\[200, 60000\]"):
            dev.configure(watchdog_ms=ms)
        assert "CONFIG" not in sim.firmware.requests


_TERM_CHILD = r"""
import signal, sys
sys.path.insert(0, sys.argv[1])
signal.signal(getattr(signal, sys.argv[4]), signal.SIG_DFL)  # as a program not started under nohup
from torchcont.hardware.driver import Device
from torchcont.hardware.simulator import AirbagModel, plan_lengths
s = plan_lengths(AirbagModel(), [35.0] * 30, [[90.0] * 30])
log = open(sys.argv[3], "w")  # buffered: its lines reach the file only if the process closes it
try:
    with Device(sys.argv[2]) as dev:
        log.write("running\n")
        dev.run(s, progress=False, start_tolerance_mm=None)
finally:
    log.write("cleaned up\n")
    log.close()
"""


@pytest.mark.skipif(not hasattr(__import__("signal"), "SIGHUP"), reason="POSIX signals")
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_a_library_script_killed_by_a_signal_stops_the_device_then_dies_by_it(signame, tmp_path):
    """`with Device(url) as dev: dev.run(...)` and SIGTERM/SIGHUP: STOP RELEASE first, the program's own cleanup
    (an outer ``finally``, its buffered file), then the signal's exit status (audit17: it died inside close())."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    import torchcont

    root = str(Path(torchcont.__file__).parent.parent)
    with SimulatedDevice(config=DeviceConfig(watchdog_ms=10_000), pty=PTY) as sim:
        log = tmp_path / "child.log"
        argv = [sys.executable, "-c", _TERM_CHILD, root, sim.url, str(log), signame]
        p = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
        try:
            for _ in range(1500):
                if sim.snapshot().device_state == DeviceState.RUNNING:
                    break
                time.sleep(0.01)
            time.sleep(0.1)
            p.send_signal(getattr(signal, signame))
            p.wait(timeout=30)
        finally:
            p.kill()
        assert p.returncode == -getattr(signal, signame), p.stderr.read()
        assert log.read_text() == "running\ncleaned up\n"
        with sim.lock:
            fw = sim.firmware
            assert fw.executed and fw.stop_acks and fw.stop_acks[-1][1]  # it ran, then STOP closed every valve
            assert not fw.armed and fw.owner == 0  # STOP RELEASE: gone on purpose, not by the watchdog
        assert sim.snapshot().all_closed and not sim.firmware.watchdog_trips


def test_an_interrupt_while_open_starts_the_heartbeat_gives_back_the_handlers_and_the_port(monkeypatch):
    """A signal between taking the handlers and HELLO (audit17): the handlers and the port are given back."""
    import signal

    from torchcont.hardware import session, signals

    before, held = signal.getsignal(signal.SIGTERM), signals._holders  # (other tests may leave devices open)

    def interrupted(self):
        raise KeyboardInterrupt

    with SimulatedDevice(pty=PTY) as sim:
        with monkeypatch.context() as m:
            m.setattr(session.Session, "_start_heartbeat", interrupted)
            with pytest.raises(KeyboardInterrupt):
                Device(sim.url, timeout=TIMEOUT).open()
        assert signal.getsignal(signal.SIGTERM) is before and signals._holders == held
        with Device(sim.url, timeout=TIMEOUT) as dev:  # the port was closed: it opens again
            assert dev.status().all_closed


def test_open_devices_hold_the_signal_handlers_and_give_them_back():
    """While a device is open SIGTERM raises in the main thread; a program's own handler is never replaced."""
    import signal

    from torchcont.hardware import signals

    before = signal.getsignal(signal.SIGTERM)
    with SimulatedDevice(pty=PTY) as sim, SimulatedDevice(pty=PTY) as other:
        if before is signal.SIG_DFL:
            with Device(sim.url, timeout=TIMEOUT), Device(other.url, timeout=TIMEOUT) as second:
                assert signal.getsignal(signal.SIGTERM) is signals._handler
                second.close()  # one device still open: still held
                assert signal.getsignal(signal.SIGTERM) is signals._handler
            assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        mine = signal.signal(signal.SIGTERM, lambda *a: None)
        try:
            ours = signal.getsignal(signal.SIGTERM)
            with Device(sim.url, timeout=TIMEOUT):
                assert signal.getsignal(signal.SIGTERM) is ours
        finally:
            signal.signal(signal.SIGTERM, mine)
