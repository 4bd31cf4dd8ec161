"""``torchcont control``: a path against the simulated plant, its log and plot, bad input, safe stops."""

from __future__ import annotations

import json

import pytest

from torchcont.cli import main

FAST = ["--simulate", "--time-scale", "200"]


def test_a_path_against_the_simulated_plant_logs_every_step_and_plots(tmp_path, capsys):
    path = tmp_path / "path.csv"
    path.write_text("x,y,z\n150,0,-960\n200,60,-930\n")
    log, png = tmp_path / "steps.jsonl", tmp_path / "control.png"
    code = main(["control", "--targets", str(path), *FAST, "--log", str(log), "--plot", str(png)])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "2 waypoints" in out.out and "true final tip error (simulated plant): median" in out.out
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert records[0]["event"] == "start" and records[-1]["event"] == "done"
    steps = [r for r in records if r["event"] == "step"]
    assert {r["waypoint"] for r in steps} == {0, 1} and all(len(r["lengths_mm"]) == 30 for r in steps)
    # 2 % of L: the open loop misses by ~60 mm, one closed-loop run ends 2–9 mm off (timed tracker reads)
    assert steps[-1]["true_error_mm"] < 20.0
    assert png.stat().st_size > 10_000


def test_a_json_path_and_obstacles_file(tmp_path, capsys):
    (tmp_path / "p.json").write_text(json.dumps([[150.0, 0.0, -960.0]]))
    far = [{"point": [600.0, 0.0, 0.0], "direction": [0.0, 1.0, 0.0], "radius": 20.0, "length": 100.0}]
    (tmp_path / "o.json").write_text(json.dumps(far))
    code = main(["control", "--targets", str(tmp_path / "p.json"), "--obstacles", str(tmp_path / "o.json"), *FAST])
    assert code == 0, capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--dropout", "2"], "--dropout must be in [0, 1], got 2.0"),
        (["--corrections", "-1"], "--corrections must be ≥ 0, got -1"),
        (["--elements", "15"], "--elements must be a positive multiple of 10, got 15"),
        (["--time-scale", "0"], "--time-scale must be a finite number > 0, got 0.0"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args, message, capsys):
    assert main(["control", "--preset", "line", *FAST, *args]) == 2
    err = capsys.readouterr().err
    assert err == f"torchcont: error: {message}\n"


def test_bad_files_exit_2_before_anything_moves(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2\n")
    assert main(["control", "--targets", str(bad), *FAST]) == 2
    assert "expected three finite numbers x,y,z" in capsys.readouterr().err
    obs = tmp_path / "o.json"
    obs.write_text(json.dumps([{"point": [0, 0, 0], "radius": 5}]))
    assert main(["control", "--preset", "line", "--obstacles", str(obs), *FAST]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cylinder 0 needs point, direction and radius" in err


def test_lost_tracking_exits_1_with_valves_closed(tmp_path, capsys):
    log = tmp_path / "steps.jsonl"
    assert main(["control", "--preset", "line", *FAST, "--dropout", "1", "--log", str(log)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("torchcont: error: stopped (tracking), valves closed: tracking lost") and err.count("\n") == 1
    last = json.loads(log.read_text().splitlines()[-1])
    assert last["event"] == "stop" and last["valves_closed"] is True


def test_an_unreachable_target_exits_1(tmp_path, capsys):
    (tmp_path / "p.csv").write_text("0,0,-1500\n")
    assert main(["control", "--targets", str(tmp_path / "p.csv"), *FAST]) == 1
    assert "stopped (unreachable)" in capsys.readouterr().err


def test_a_device_fault_exits_3(capsys):
    assert main(["control", "--preset", "circle", *FAST, "--faults", "fault=0:10"]) == 3
    err = capsys.readouterr().err
    assert "stopped (fault), valves closed" in err and "device fault" in err


def test_a_negative_seed_is_named(capsys):
    assert main(["control", "--preset", "line", "--simulate", "--seed", "-1"]) == 2
    assert capsys.readouterr().err.strip() == "torchcont: error: --seed must be ≥ 0, got -1"
