"""``torchcont hw simulate`` / ``torchcont hw run``: exit codes, one-line errors, valves left closed."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import threading

import pytest

from torchcont.hardware import cli
from torchcont.hardware import protocol as P
from torchcont.hardware.simulator import AirbagModel, Faults, SimulatedDevice, plan_lengths


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="torchcont")
    sub = p.add_subparsers(dest="command", required=True)
    cli.add_parser(sub)
    return p.parse_args(argv)


@pytest.fixture
def schedule_file(tmp_path):
    s = plan_lengths(AirbagModel(), [35.0] * 30, [[50.0] * 30, [40.0] * 30])
    path = tmp_path / "schedule.json"
    s.save(path)
    return path, s


def _hw_run_while(sim, argv: list[str], action) -> int:
    """``hw run ARGV --port sim`` while ``action(sim)`` runs in a thread (a signal, a cut link); its exit code."""
    t = threading.Thread(target=action, args=(sim,))
    t.start()
    try:
        return cli.run(parse([*argv, "--port", sim.url]))
    finally:
        t.join(timeout=5)


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("torchcont: error:")]
    assert len(lines) == 1, err
    return lines[0]


def test_hw_run_executes_a_schedule_with_a_log_of_acks(schedule_file, capsys):
    path, s = schedule_file
    with SimulatedDevice(time_scale=100) as sim:
        rc = cli.run(parse(["hw", "run", str(path), "--port", sim.url, "--timeout", "0.05"]))
        out, err = capsys.readouterr()
        assert rc == 0, err
        assert f"done: {len(s.steps)}/{len(s.steps)} steps" in out and "valves closed" in out
        assert "UPLOAD_COMMIT" in err and "EXECUTE" in err and "→ ACK" in err
        assert sim.firmware.completed_steps(sim.firmware.executed[0].run_id) == list(range(len(s.steps)))
        assert sim.snapshot().all_closed


def test_hw_run_dry_run_needs_no_port(schedule_file, capsys):
    path, s = schedule_file
    assert cli.run(parse(["hw", "run", str(path), "--dry-run"])) == 0
    out = capsys.readouterr().out
    assert s.table() in out and "dry run:" in out


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"format": "something else"}), "not a torchcont schedule"),
        ("OUT_OF_RANGE", "outside [35.0, 100.0] mm"),
        ("METADATA", "metadata must be a JSON object, got str 'abc'"),
    ],
)
def test_hw_run_malformed_schedule_is_exit_2(tmp_path, schedule_file, capsys, content, message):
    path = tmp_path / "bad.json"
    if content == "OUT_OF_RANGE":
        d = schedule_file[1].to_dict()
        d["steps"][0]["lengths_mm"][3] = 120.0
        content = json.dumps(d)
    if content == "METADATA":
        content = json.dumps({**schedule_file[1].to_dict(), "metadata": "abc"})
    path.write_text(content)
    with SimulatedDevice() as sim:
        assert cli.run(parse(["hw", "run", str(path), "--port", sim.url])) == 2
        line = one_error_line(capsys.readouterr().err)
        assert message in line and str(path) in line
        assert sim.firmware.requests == {}  # nothing was sent


def test_hw_run_missing_file_and_missing_port(tmp_path, schedule_file, capsys):
    assert cli.run(parse(["hw", "run", str(tmp_path / "nope.json"), "--port", "loop://"])) == 2
    assert "cannot read schedule" in one_error_line(capsys.readouterr().err)
    assert cli.run(parse(["hw", "run", str(schedule_file[0])])) == 2
    assert "--port is required" in one_error_line(capsys.readouterr().err)


def test_hw_run_unknown_port_is_exit_1(schedule_file, capsys):
    assert cli.run(parse(["hw", "run", str(schedule_file[0]), "--port", "/dev/no-such-port"])) == 1
    assert "cannot open port /dev/no-such-port" in one_error_line(capsys.readouterr().err)


def test_hw_run_silent_device_is_exit_1_and_valves_closed(schedule_file, capsys):
    with SimulatedDevice(faults=Faults(mute=True)) as sim:
        argv = ["hw", "run", str(schedule_file[0]), "--port", sim.url, "--timeout", "0.02", "--retries", "2"]
        assert cli.run(parse(argv)) == 1
        assert "no answer from" in one_error_line(capsys.readouterr().err)
        assert sim.snapshot().all_closed


def test_hw_run_schedule_beyond_device_limits_is_exit_2(tmp_path, capsys):
    from torchcont.actuation import Pulse, Schedule, ScheduleLimits, Step

    limits = ScheduleLimits(min_pulse_ms=5)
    s = Schedule(30, (Step((Pulse(0, "inflate", 10),)),), (50.0,) * 30, limits=limits)
    path = tmp_path / "short.json"
    s.save(path)
    with SimulatedDevice() as sim:
        assert cli.run(parse(["hw", "run", str(path), "--port", sim.url, "--timeout", "0.05"])) == 2
        assert "pulse of 10 ms" in one_error_line(capsys.readouterr().err)
        assert "UPLOAD_BEGIN" not in sim.firmware.requests and sim.snapshot().all_closed


def test_hw_simulate_serves_and_stops(capsys):
    args = parse(["hw", "simulate", "--duration", "0.3", "--time-scale", "10", "--faults", "seed=3"])
    assert cli.run(args) == 0
    out = capsys.readouterr().out
    assert "simulated STM32 on socket://127.0.0.1:" in out and "valves closed" in out


def test_hw_simulate_and_run_talk_to_each_other(schedule_file, capsys):
    """`hw simulate` in one thread (as a user would in one terminal), `hw run` against it."""
    sim_args = parse(["hw", "simulate", "--pty", "--duration", "1", "--time-scale", "100", "--initial-length", "35"])
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(cli.run(sim_args)))
    t.start()
    try:
        for _ in range(100):
            out = capsys.readouterr().out
            if "simulated STM32 on " in out:
                break
            threading.Event().wait(0.02)
        url = out.split("simulated STM32 on ", 1)[1].split()[0]
        run_args = parse(["hw", "run", str(schedule_file[0]), "--port", url, "--timeout", "0.05", "--quiet"])
        assert cli.run(run_args) == 0
        assert "done:" in capsys.readouterr().out
    finally:
        t.join(timeout=5)
    assert rc == [0]


def test_hw_simulate_bad_faults_is_exit_2(capsys):
    assert cli.run(parse(["hw", "simulate", "--faults", "explode=1", "--duration", "0.1"])) == 2
    assert "unknown fault 'explode'" in one_error_line(capsys.readouterr().err)


HB = "(20 heartbeats of ≥ 10 ms per period)"  # why a host asks for no watchdog under 200 ms


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--watchdog-ms", "70000"], f"--watchdog-ms must be an integer in [200, 60000] ms {HB}, got 70000"),
        (["--watchdog-ms", "-1"], f"--watchdog-ms must be an integer in [200, 60000] ms {HB}, got -1"),
        (["--watchdog-ms", "10"], f"--watchdog-ms must be an integer in [200, 60000] ms {HB}, got 10"),
        (["--watchdog-ms", "150"], f"--watchdog-ms must be an integer in [200, 60000] ms {HB}, got 150"),
        (["--timeout", "inf"], "--timeout must be a finite number > 0 s"),
    ],
    ids=["watchdog-high", "watchdog-negative", "watchdog-low", "watchdog-below-20-heartbeats", "timeout-inf"],
)
def test_hw_run_out_of_range_arguments_are_exit_2_before_anything_is_sent(schedule_file, capsys, argv, message):
    with SimulatedDevice() as sim:
        assert cli.run(parse(["hw", "run", str(schedule_file[0]), "--port", sim.url, *argv])) == 2
        assert message in one_error_line(capsys.readouterr().err)
        assert sim.firmware.requests == {} and not sim.firmware.armed


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--port", "99999"], "--port must be an integer in [0, 65535], got 99999"),
        (["--watchdog-ms", "70000"], "--watchdog-ms must be an integer in [50, 60000] ms, got 70000"),
        (["--duration", "nan"], "--duration must be a finite number ≥ 0 s (0: until Ctrl-C), got nan"),
        (["--duration", "-1"], "--duration must be a finite number ≥ 0 s (0: until Ctrl-C), got -1"),
        (["--duration", "inf"], "--duration must be a finite number ≥ 0 s (0: until Ctrl-C), got inf"),
        (["--time-scale", "nan"], "--time-scale must be a finite number > 0, got nan"),
        (["--time-scale", "0"], "--time-scale must be a finite number > 0, got 0"),
    ],
    ids=["port", "watchdog", "duration-nan", "duration-negative", "duration-inf", "time-scale-nan", "time-scale-0"],
)
def test_hw_simulate_out_of_range_arguments_are_exit_2(capsys, argv, message):
    """Refused before serving: `--duration nan` or `-1` used to serve forever."""
    t = threading.Timer(5.0, lambda: os.kill(os.getpid(), signal.SIGINT))  # a regression ends, not hangs
    t.start()
    try:
        assert cli.run(parse(["hw", "simulate", "--duration", "0.1", *argv])) == 2
    finally:
        t.cancel()
    assert message in one_error_line(capsys.readouterr().err)


def test_hw_run_device_fault_is_exit_3_and_valves_closed(schedule_file, capsys):
    """A device fault (state 200) is its own exit code, not 2 (bad input)."""
    from torchcont.hardware.protocol import FAULT_MIN

    path, s = schedule_file
    with SimulatedDevice(time_scale=100, faults=Faults(fault_at=((1, 30),))) as sim:
        argv = ["hw", "run", str(path), "--port", sim.url, "--timeout", "0.05", "--no-progress", "--quiet"]
        assert cli.run(parse(argv)) == cli.EXIT_FAULT == 3
        line = one_error_line(capsys.readouterr().err)
        assert "device fault at step 1: fault 200" in line
        st = sim.snapshot()
        assert st.state == 200 >= FAULT_MIN and st.all_closed
        # a second run on the faulted device is refused up front with the same code
        assert cli.run(parse(argv)) == 3
        assert "device fault (fault 200): UPLOAD_BEGIN refused until the device is reset" in one_error_line(
            capsys.readouterr().err
        )


def test_hw_run_against_a_device_another_session_holds_is_exit_4(schedule_file, capsys):
    from torchcont.hardware.driver import Device

    path, s = schedule_file
    with SimulatedDevice(time_scale=100) as sim:
        with Device(sim.url, timeout=0.05) as owner:
            argv = ["hw", "run", str(path), "--port", sim.url, "--timeout", "0.05", "--no-progress", "--quiet"]
            assert cli.run(parse(argv)) == cli.EXIT_NOT_OWNER == 4
            line = one_error_line(capsys.readouterr().err)
            assert "is held by another session: HELLO refused" in line
            assert owner.status().flags & P.FLAG_OWNER  # still the owner's
        assert cli.run(parse(argv)) == 0  # released on close: free for the next session
        assert "done:" in capsys.readouterr().out


def test_hw_run_step_beyond_the_wire_format_is_exit_2_and_names_the_step(tmp_path, capsys):
    from torchcont.actuation import Pulse, Schedule, Step

    s = Schedule(30, (Step((Pulse(0, "inflate", 100),), settle_ms=70_000),), (35.0,) * 30)
    path = tmp_path / "long.json"
    s.save(path)
    assert cli.run(parse(["hw", "run", str(path), "--dry-run"])) == 2
    assert "step 0: does not fit the wire format: settle_ms" in one_error_line(capsys.readouterr().err)
    with SimulatedDevice() as sim:
        assert cli.run(parse(["hw", "run", str(path), "--port", sim.url, "--timeout", "0.05", "--quiet"])) == 2
        assert "step 0: does not fit the wire format: settle_ms" in one_error_line(capsys.readouterr().err)
        assert "UPLOAD_BEGIN" not in sim.firmware.requests


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="POSIX signals")
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_hw_run_terminated_by_a_signal_stops_the_device_like_ctrl_c(tmp_path, capsys, signame):
    """SIGTERM/SIGHUP mid-run: STOP sent (valves closed, watchdog released), one line, exit 1 as for Ctrl-C."""
    from torchcont.hardware.protocol import DeviceState

    sig = getattr(signal, signame)
    before = signal.getsignal(sig)
    s = plan_lengths(AirbagModel(), [35.0] * 30, [[90.0] * 30])  # ≈ 15 s of valve time at time scale 1
    path = tmp_path / "long.json"
    s.save(path)
    unhandled = []

    def signal_when_running(sim) -> None:
        for _ in range(300):
            if sim.snapshot().device_state == DeviceState.RUNNING:
                break
            threading.Event().wait(0.01)
        if signal.getsignal(sig) == before:  # no handler of hw run's: the signal would kill pytest
            unhandled.append(signame)
            sim.power_cycle()  # end the run quickly another way; the test fails below
        else:
            os.kill(os.getpid(), sig)

    argv = ["hw", "run", str(path), "--timeout", "0.05", "--no-progress", "--quiet"]
    with SimulatedDevice(time_scale=1, pty=hasattr(os, "openpty")) as sim:
        rc = _hw_run_while(sim, argv, signal_when_running)
        assert not unhandled, f"{signame} has no handler during hw run"
        assert rc == 1
        err = capsys.readouterr().err
        assert f"terminated ({signame}); STOP acknowledged: valves closed" in one_error_line(err)
        assert err.index(f"torchcont: terminated ({signame}); sending STOP…") < err.index("torchcont: error:")
        st = sim.snapshot()
        assert st.all_closed and st.device_state == DeviceState.STOPPED and not sim.firmware.armed
    assert signal.getsignal(sig) == before  # the handler is hw run's only while it runs


def test_hw_run_interrupted_while_the_link_is_down_says_the_stop_was_not_acknowledged(tmp_path, capsys):
    """Ctrl-C with the link gone: "sending STOP…" at once, the unanswered STOPs in the log, and no claim of a STOP."""
    import dataclasses

    from torchcont.hardware.protocol import DeviceState

    s = plan_lengths(AirbagModel(), [35.0] * 30, [[90.0] * 30])
    path = tmp_path / "long.json"
    s.save(path)

    def cut_then_interrupt(sim) -> None:
        for _ in range(300):
            if sim.snapshot().device_state == DeviceState.RUNNING:
                break
            threading.Event().wait(0.01)
        sim.faults = dataclasses.replace(sim.faults, mute=True)  # the link goes
        threading.Event().wait(0.1)
        os.kill(os.getpid(), signal.SIGINT)

    argv = ["hw", "run", str(path), "--timeout", "0.05", "--retries", "3", "--no-progress"]
    with SimulatedDevice(time_scale=1, pty=hasattr(os, "openpty")) as sim:
        rc = _hw_run_while(sim, argv, cut_then_interrupt)
        assert rc == 1
        err = capsys.readouterr().err
        line = one_error_line(err)
        assert "interrupted; STOP not acknowledged; the device's watchdog closes the valves within 1000 ms" in line
        assert "STOP sent" not in line
        assert err.index("torchcont: interrupted; sending STOP…") < err.index("torchcont: error:")
        log = [ln for ln in err.splitlines() if "STOP" in ln and "NO ANSWER" in ln]
        assert len(log) == 2  # run()'s STOP and close()'s STOP RELEASE, each logged unanswered
        assert "INTERRUPTED" in err  # the request the Ctrl-C cut short is in the log too


def test_hw_run_resyncs_a_reset_during_its_config(schedule_file, capsys):
    """The device resets as CONFIG (from --watchdog-ms) arrives: hw run says HELLO again and completes."""
    with SimulatedDevice(time_scale=50, faults=Faults(reboot_on=("CONFIG",))) as sim:
        argv = ["hw", "run", str(schedule_file[0]), "--port", sim.url, "--watchdog-ms", "2000", "--no-progress"]
        assert cli.run(parse([*argv, "--quiet"])) == 0, capsys.readouterr().err
        assert "boot 1" in capsys.readouterr().out
        assert sim.firmware.watchdog_ms == 2000 and sim.firmware.boot_counter == 1


def test_hw_run_a_reset_seen_by_its_final_status_is_one_line_for_the_cli(schedule_file, capsys, monkeypatch):
    """A reset after the schedule (the final STOP or STATUS; run() re-syncs by itself): exit 1 and one line that says
    what to do on the command line, not the Python API's "say hello()"."""
    from torchcont.hardware import driver
    from torchcont.hardware.errors import DeviceReset

    real_run, real_status, done = driver.Device.run, driver.Device.status, []

    def run(self, *a, **k):
        out = real_run(self, *a, **k)
        done.append(True)
        return out

    def status(self):  # the schedule's own polls answer; the one after it meets a reset
        if done:
            raise DeviceReset(self.url, 3, 4)
        return real_status(self)

    monkeypatch.setattr(driver.Device, "run", run)
    monkeypatch.setattr(driver.Device, "status", status)
    with SimulatedDevice(time_scale=50) as sim:
        argv = ["hw", "run", str(schedule_file[0]), "--port", sim.url, "--no-progress", "--quiet"]
        assert cli.run(parse(argv)) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "reset (boot counter 3 → 4) after the schedule" in line and "torchcont hw run" in line
    assert "hello()" not in line


@contextlib.contextmanager
def hw_simulate(capsys, argv: list[str], duration: float = 3.0):
    """``torchcont hw simulate ARGV`` on a free TCP port in a thread, as in a second terminal; yields its URL."""
    from torchcont.cli import main

    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(main(["hw", "simulate", "--duration", str(duration), *argv])))
    t.start()
    try:
        out = ""
        for _ in range(250):
            out += capsys.readouterr().out
            if "simulated STM32 on " in out:
                break
            threading.Event().wait(0.02)
        assert "simulated STM32 on socket://127.0.0.1:" in out, out
        yield out.split("simulated STM32 on ", 1)[1].split()[0]
    finally:
        t.join(timeout=duration + 5)
    assert rc == [0]


def test_readme_hardware_workflow_three_schedules_on_one_simulator(tmp_path, capsys):
    """README: `airbags schedule --preset circle`, `hw simulate`, then `hw run` three times in a row.

    Each schedule ends away from where the next starts: `hw run` reads the sensed lengths and moves
    the airbags to the schedule's start first, so no restart of `hw simulate` is needed.
    """
    from torchcont.actuation.geometry import AirbagGeometry
    from torchcont.actuation.schedule import Schedule
    from torchcont.cli import main

    circle = tmp_path / "circle.json"
    assert main(["airbags", "schedule", "--preset", "circle", "--out", str(circle)]) == 0
    schedule = Schedule.load(circle)
    assert schedule.initial_lengths_mm == (AirbagGeometry().neutral_length,) * 30 == (cli.NOMINAL_MM,) * 30
    assert max(abs(a - cli.NOMINAL_MM) for a in schedule.steps[-1].lengths_mm) > 1.0  # it ends elsewhere
    other = tmp_path / "other.json"
    start = [40.0 + k for k in range(30)]
    plan_lengths(AirbagModel(), start, [[60.0] * 30]).save(other)
    capsys.readouterr()
    run = ["hw", "run", "--timeout", "0.05", "--no-progress", "--quiet", "--port"]
    with hw_simulate(capsys, ["--time-scale", "100"], duration=6.0) as url:  # the default power-on lengths
        assert url.startswith("socket://127.0.0.1:")
        for k, path in enumerate([circle, other, circle]):
            assert main([*run, url, str(path)]) == 0, capsys.readouterr().err
            out = capsys.readouterr().out
            n = len(Schedule.load(path).steps)
            assert f"done: {n}/{n} steps" in out and "valves closed" in out
            assert ("moving to its start" in out) == (k > 0)  # the first starts where the device powers on
        # --no-move: the old behaviour, a refusal with the reason (circle ends away from its start)
        assert main([*run, url, str(circle), "--no-move"]) == 2
        assert "the schedule starts it at 67.50 mm" in one_error_line(capsys.readouterr().err)


def test_hw_simulate_starts_at_a_schedules_initial_lengths(tmp_path, capsys):
    """A schedule that starts from uneven lengths (as `rl export-schedule` writes): --schedule or 30 values."""
    from torchcont.cli import main

    start = [35.0 + 2.0 * k for k in range(30)]
    path = tmp_path / "uneven.json"
    plan_lengths(AirbagModel(), start, [[60.0] * 30]).save(path)
    run = ["hw", "run", str(path), "--timeout", "0.05", "--no-progress", "--quiet", "--port"]
    for argv in (["--schedule", str(path)], ["--initial-length", *map(str, start)]):
        with hw_simulate(capsys, ["--time-scale", "100", *argv], duration=2.0) as url:
            assert main([*run, url]) == 0, capsys.readouterr().err
            assert "done: " in capsys.readouterr().out
    with hw_simulate(capsys, ["--time-scale", "100"], duration=1.5) as url:  # the nominal start
        assert main([*run, url, "--no-move"]) == 2
        assert "airbag 0 is at 67.50 mm, the schedule starts it at 35.00 mm" in one_error_line(capsys.readouterr().err)
        assert main([*run, url]) == 0  # moves there first
        assert "moving to its start" in capsys.readouterr().out


def test_readme_rl_export_schedule_runs_on_the_simulator(tmp_path, capsys):
    """README: `rl export-schedule --policy checkpoints/reach_ppo.zip --seed 2`, then `hw simulate --schedule`."""
    pytest.importorskip("gymnasium")
    pytest.importorskip("stable_baselines3")
    from pathlib import Path

    from torchcont.actuation.schedule import Schedule
    from torchcont.cli import main

    policy = Path(__file__).resolve().parents[1] / "checkpoints" / "reach_ppo.zip"
    if not policy.exists():
        pytest.skip("checkpoints/reach_ppo.zip is not in this checkout")
    path = tmp_path / "s.json"
    assert main(["rl", "export-schedule", "--policy", str(policy), "--seed", "2", "--out", str(path)]) == 0
    assert len(set(Schedule.load(path).initial_lengths_mm)) > 1  # one length per airbag
    capsys.readouterr()
    with hw_simulate(capsys, ["--time-scale", "100", "--schedule", str(path)]) as url:
        assert main(["hw", "run", str(path), "--port", url, "--timeout", "0.05", "--no-progress", "--quiet"]) == 0
        assert "valves closed" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--initial-length", "50", "60"], "--initial-length takes 1 or 30 values, got 2"),
        (["--initial-length", "30"], "--initial-length must be in [35, 100] mm, got 30"),
        (["--initial-length", *["50"] * 29, "101"], "--initial-length must be in [35, 100] mm, got 101 (airbag 29)"),
        (["--initial-length", "nan"], "--initial-length must be in [35, 100] mm, got nan"),
        (["--schedule", "no-such-schedule.json"], "cannot read schedule no-such-schedule.json"),
    ],
    ids=["count", "low", "one-of-30", "nan", "missing-schedule"],
)
def test_hw_simulate_bad_initial_lengths_are_exit_2(capsys, argv, message):
    assert cli.run(parse(["hw", "simulate", "--duration", "0.1", *argv])) == 2
    assert message in one_error_line(capsys.readouterr().err)
