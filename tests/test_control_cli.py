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


def _calibration(tmp_path):
    """A calibration.json with ρ_a = 10 mm and a fitted (measured) timing model."""
    import dataclasses

    from torchcont.envs.airbag_reach import default_robot

    from torchcont.actuation import TimingModel
    from torchcont.actuation.geometry import AirbagGeometry
    from torchcont.calibration.result import FORMAT

    timing = dataclasses.replace(TimingModel(), inflate_tau_ms=1400.0, measured=True, source="fitted")
    cal = {
        "format": FORMAT,
        "robot": dataclasses.asdict(default_robot()),
        "airbag_geometry": dataclasses.asdict(AirbagGeometry(radial_offset=10.0)),
        "timing": timing.to_dict(),
    }
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(cal))
    return path, timing


def _spy(monkeypatch):
    """Record the controller and timing run_path gets, the plant's airbag layout, and the order of
    warm-up and Device.open."""
    import torchcont.control.controller as controller
    import torchcont.control.loop as loop
    import torchcont.hardware.plant as plant
    from torchcont.hardware.driver import Device

    seen, order = {}, []
    real_run, real_plant, real_open = loop.run_path, plant.simulated_plant, Device.open
    real_warm = controller.ModelController.warm_up

    def run_path(dev, ctrl, *a, **kw):
        seen["geometry"], seen["timing"] = ctrl.geometry, kw["timing"]
        return real_run(dev, ctrl, *a, **kw)

    def simulated_plant(*a, **kw):
        seen["sim"] = real_plant(*a, **kw)
        return seen["sim"]

    def warm_up(self, *a, **kw):
        order.append("warm_up")
        return real_warm(self, *a, **kw)

    def open_(self, *a, **kw):
        order.append("open")
        return real_open(self, *a, **kw)

    monkeypatch.setattr(loop, "run_path", run_path)
    monkeypatch.setattr(plant, "simulated_plant", simulated_plant)
    monkeypatch.setattr(controller.ModelController, "warm_up", warm_up)
    monkeypatch.setattr(Device, "open", open_)
    return seen, order


def test_a_calibration_gives_the_controller_and_plant_its_airbag_offset_and_timing(tmp_path, monkeypatch, capsys):
    import dataclasses

    cal, timing = _calibration(tmp_path)
    seen, order = _spy(monkeypatch)
    code = main(["control", "--preset", "line", "--robot", str(cal), "--corrections", "0", *FAST])
    assert code == 0, capsys.readouterr().err
    assert seen["geometry"].radial_offset == 10.0 and seen["sim"].plant.geometry.radial_offset == 10.0
    assert seen["timing"] == timing
    assert order == ["warm_up", "open"]  # the kernels compile before the device's watchdog runs
    # --timing overrides the calibration's
    (tmp_path / "t.json").write_text(json.dumps(dataclasses.replace(timing, inflate_tau_ms=1600.0).to_dict()))
    assert main(["control", "--preset", "line", "--robot", str(cal), "--timing", str(tmp_path / "t.json"),
                 "--corrections", "0", *FAST]) == 0  # fmt: skip
    assert seen["timing"].inflate_tau_ms == 1600.0


def test_the_warm_up_solves_the_scene_before_the_device_opens(tmp_path, monkeypatch, capsys):
    import torchcont as tc

    seen, order = _spy(monkeypatch)
    real_solve = tc.solve

    def solve(*a, **kw):
        if "open" not in order:
            order.append("obstacles" if kw.get("obstacles") else "free")
        return real_solve(*a, **kw)

    monkeypatch.setattr(tc, "solve", solve)
    (tmp_path / "p.json").write_text(json.dumps([[150.0, 0.0, -960.0]]))
    far = [{"point": [600.0, 0.0, 0.0], "direction": [0.0, 1.0, 0.0], "radius": 20.0, "length": 100.0}]
    (tmp_path / "o.json").write_text(json.dumps(far))
    code = main(["control", "--targets", str(tmp_path / "p.json"), "--obstacles", str(tmp_path / "o.json"), *FAST])
    assert code == 0, capsys.readouterr().err
    assert order.index("free") < order.index("open") and order.index("obstacles") < order.index("open")


def test_ctrl_c_exits_130_with_the_stop_logged(tmp_path, monkeypatch, capsys):
    import torchcont.control.controller as controller

    real = controller.ModelController.__call__
    calls = []

    def call(self, *a, **kw):
        calls.append(1)
        if len(calls) > 3:  # two warm-up commands (a command, a correction), the first move, then Ctrl-C
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(controller.ModelController, "__call__", call)
    log = tmp_path / "steps.jsonl"
    assert main(["control", "--preset", "line", *FAST, "--log", str(log)]) == 130
    assert capsys.readouterr().err == "torchcont: error: interrupted, STOP sent, valves closed\n"
    last = json.loads(log.read_text().splitlines()[-1])
    assert last["event"] == "stop" and last["reason"] == "interrupted" and last["valves_closed"] is True


def test_waypoints_beyond_the_tolerance_are_named_not_reached(capsys):
    assert main(["control", "--preset", "line", *FAST, "--corrections", "0", "--tolerance", "0.01"]) == 0
    assert "waypoints not reached within 0.01 mm" in capsys.readouterr().out
