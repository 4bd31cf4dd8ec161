"""``torchcont hw simulate`` / ``torchcont hw run``: exit codes, one-line errors, valves left closed."""

from __future__ import annotations

import argparse
import json
import threading

import pytest

from torchcont.hardware import cli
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
    ],
)
def test_hw_run_malformed_schedule_is_exit_2(tmp_path, schedule_file, capsys, content, message):
    path = tmp_path / "bad.json"
    if content == "OUT_OF_RANGE":
        d = schedule_file[1].to_dict()
        d["steps"][0]["lengths_mm"][3] = 120.0
        content = json.dumps(d)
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
    sim_args = parse(["hw", "simulate", "--pty", "--duration", "1", "--time-scale", "100"])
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
