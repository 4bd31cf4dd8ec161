"""``torchcont airbags …`` (torchcont/actuation/cli.py), through a parser built here."""

import argparse
import json

import numpy as np
import pytest

from torchcont.actuation import cli
from torchcont.actuation.schedule import Schedule
from torchcont.actuation.timing import TimingModel


def main(argv):
    p = argparse.ArgumentParser(prog="torchcont")
    cli.add_parser(p.add_subparsers(dest="command", required=True))
    return cli.run(p.parse_args(argv))


def test_lengths_table_and_json(capsys):
    assert main(["airbags", "lengths", "--target", "300", "0", "-800"]) == 0
    out = capsys.readouterr().out
    assert out.count(" ok") == 30 and "feasible: 0 of 30" in out
    assert main(["airbags", "lengths", "--target", "300", "0", "-800", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert np.shape(d["lengths_mm"]) == (10, 3) and d["feasible"] is True


def test_lengths_infeasible_target_fails_unless_clipped(capsys):
    # straight below the base at half the length: the slack U needs a section bent by ≈ 3.6 rad
    assert main(["airbags", "lengths", "--target", "0", "0", "-500"]) == 1
    assert "INFEASIBLE" in capsys.readouterr().out
    assert main(["airbags", "lengths", "--target", "0", "0", "-500", "--clip"]) == 0
    assert "clipped" in capsys.readouterr().out


def test_schedule_from_csv_and_preset(tmp_path, capsys):
    csv = tmp_path / "t.csv"
    csv.write_text("x,y,z\n300,0,-800\n250,100,-800\n")
    out = tmp_path / "s.json"
    assert main(["airbags", "schedule", "--targets", str(csv), "--out", str(out), "--max-open-valves", "4"]) == 0
    s = Schedule.load(out)
    assert s.metadata["targets_mm"] == [[300.0, 0.0, -800.0], [250.0, 100.0, -800.0]]
    assert all(len(st.pulses) <= 4 for st in s.steps)
    text = capsys.readouterr().out
    assert "steps" in text and "placeholders" in text
    assert main(["airbags", "schedule", "--preset", "line", "--out", str(out)]) == 0
    assert len(Schedule.load(out).metadata["targets_mm"]) == len(cli.PRESETS["line"])


def test_calibrate_writes_timing_json(tmp_path, capsys):
    true = TimingModel(inflate_tau_ms=1000.0, deflate_tau_ms=900.0)
    t = np.linspace(0.0, 5000.0, 30)
    rows = ["direction,time_ms,length_mm"]
    rows += [f"inflate,{a},{b}" for a, b in zip(t, true.inflation_curve(t), strict=True)]
    rows += [f"deflate,{a},{b}" for a, b in zip(t, true.deflation_curve(t), strict=True)]
    data = tmp_path / "fig5.csv"
    data.write_text("\n".join(rows))
    out = tmp_path / "timing.json"
    assert main(["airbags", "calibrate", str(data), "--out", str(out)]) == 0
    fit = TimingModel.load(out)
    assert fit.measured and abs(fit.inflate_tau_ms - 1000.0) < 1.0
    assert "tau 1000.0 ms" in capsys.readouterr().out
    # the fitted parameters drive a schedule
    s = tmp_path / "s.json"
    assert main(["airbags", "schedule", "--preset", "line", "--timing", str(out), "--out", str(s)]) == 0
    assert Schedule.load(s).metadata["timing"]["inflate_tau_ms"] == pytest.approx(1000.0, abs=1.0)


def test_bad_input_gives_one_line_errors(tmp_path, capsys):
    bad = tmp_path / "t.csv"
    bad.write_text("1,2\n")
    assert main(["airbags", "schedule", "--targets", str(bad), "--out", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchcont: error:") and "three" in err and err.count("\n") == 1
    assert main(["airbags", "calibrate", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "t.json")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["airbags", "lengths", "--target", "0", "0", "-500", "--elements", "15"]) == 2
    assert "multiple of 10" in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--max-open-valves", "0"], "--max-open-valves must be ≥ 1, got 0"),
        (["--elements", "15"], "--elements must be a positive multiple of 10, got 15"),
        (["--settle-ms", "-1"], "--settle-ms must be in [0, 65535] ms"),
        (["--settle-ms", "70000"], "--settle-ms must be in [0, 65535] ms (a u16 on the wire), got 70000"),
        (["--min-pulse-ms", "30000"], "--min-pulse-ms must be in [1, 20000] ms"),
    ],
    ids=["max-open-valves", "elements", "settle-negative", "settle-u16", "min-pulse"],
)
def test_schedule_bad_arguments_are_exit_2_before_planning(tmp_path, capsys, argv, message):
    out = tmp_path / "s.json"
    assert main(["airbags", "schedule", "--preset", "line", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("torchcont: error: ") and message in err
    assert not out.exists()  # nothing written that `hw run` would then refuse


def test_rl_export_schedule_with_infeasible_lengths_is_exit_1_and_names_the_flag(tmp_path, capsys, monkeypatch):
    """`torchcont rl export-schedule` (torchcont/rl_cli.py): lengths outside the stroke cannot be met (1, not 2).

    The env package is replaced by a stub whose rollout visits a length the airbags cannot reach, so the
    real planner raises its error; no gymnasium needed.
    """
    import types

    from torchcont import rl_cli
    from torchcont.actuation.planning import build_schedule

    ev = types.SimpleNamespace(
        StraightLine=type("StraightLine", (), {}),
        Detour=type("Detour", (), {}),
        ModelBased=type("ModelBased", (), {}),
        make_core=lambda env_id, n, **kw: types.SimpleNamespace(robot=None),
        run_episodes=lambda *a, **kw: None,
        chosen_path_schedule=lambda robot, sols, clip=False, timing=None: build_schedule(
            np.array([[50.0] * 30, [50.0] * 29 + [33.0]]), clip=clip
        ),
    )
    monkeypatch.setattr(rl_cli, "_envs", lambda: (None, ev))
    p = argparse.ArgumentParser(prog="torchcont")
    rl_cli.add_parser(p.add_subparsers(dest="command", required=True))
    out = tmp_path / "s.json"
    assert rl_cli.run(p.parse_args(["rl", "export-schedule", "--policy", "detour", "--out", str(out)])) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs 33.00 mm, outside [35.0, 100.0] mm" in err
    assert "pass --clip" in err and "clip=True" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda text: "[" * 100_000 + "]" * 100_000, "nested more than 64 levels"),
        (lambda text: text.replace('"inflate_tau_ms": 1500.0', '"inflate_tau_ms": 1e999'), "out of the float64 range"),
        (lambda text: text.replace('"inflate_tau_ms": 1500.0', '"inflate_tau_ms": Infinity'), "not a finite number"),
        (lambda text: text.replace('"inflate_tau_ms": 1500.0', '"inflate_tau_ms": "400"'), "must be a finite number"),
        (lambda text: text.replace('"inflate_tau_ms": 1500.0', '"inflate_tau_ms": true'), "must be a finite number"),
        (lambda text: text.replace('"measured": false', '"measured": "no"'), "measured must be true or false"),
    ],
    ids=["deep", "overflow", "infinity", "string", "boolean", "measured"],
)
def test_hostile_timing_files_are_exit_2_with_one_line(tmp_path, capsys, edit, message):
    timing = tmp_path / "t.json"
    TimingModel().save(timing)
    text = json.dumps(json.loads(timing.read_text()))  # one line: "key": value
    assert '"inflate_tau_ms": 1500.0' in text and '"measured": false' in text
    timing.write_text(edit(text))
    out = tmp_path / "s.json"
    assert main(["airbags", "schedule", "--preset", "line", "--timing", str(timing), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("torchcont: error: ") and message in err, err
    assert not out.exists()


def test_lengths_reports_the_status_as_the_enum_spells_it(capsys):
    assert main(["airbags", "lengths", "--target", "0", "0", "-1500"]) == 1
    assert "the solver ended INFEASIBLE" in capsys.readouterr().err
