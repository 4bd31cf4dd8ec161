import json
import subprocess
import sys

import pytest

import torchcont as tc
from torchcont.cli import main


def test_solve_json(capsys):
    assert main(["solve", "--target", "300", "0", "-800", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "converged"
    assert out["tip_error_mm"] < 1e-6
    assert len(out["tip_force_N"]) == 3 and out["iterations"] > 0 and out["time_ms"] > 0


def test_solve_text_and_plot(tmp_path, capsys):
    png = tmp_path / "robot.png"
    assert main(["solve", "--target", "-200", "300", "-700", "--elements", "10", "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "status      converged" in text and "tip force" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_infeasible_target_exits_nonzero(capsys):
    assert main(["solve", "--target", "0", "0", "-1500", "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["status"] == "infeasible"


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["solve", "--target", "1", "2"], "expected 3 arguments"),
        (["solve", "--target", "a", "b", "c"], "invalid float value"),
        (["solve", "--elements", "0"], "--elements must be ≥ 1"),
        (["solve", "--target", "nan", "0", "0"], "--target must be finite"),
        (["bogus"], "invalid choice"),
        (["solve", "--obstacle", "0", "0", "-400", "0", "0", "0", "70"], "direction must be non-zero"),
        (["solve", "--preset", "paper-e9"], "invalid choice"),
        (["solve", "--preset", "paper-e3.1", "--formulation", "paper"], "obstacles need --formulation kkt"),
    ],
)
def test_bad_arguments_one_line_nonzero_exit(argv, msg):
    proc = subprocess.run([sys.executable, "-m", "torchcont.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], proc.stderr


def test_solve_with_a_preset_obstacle_reports_the_contacts(tmp_path, capsys):
    png = tmp_path / "wrap.png"
    argv = ["solve", "--target", "100", "200", "-800", "--preset", "paper-e3.1", "--json", "--plot", str(png)]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "converged" and out["penetration_mm"] <= tc.ContactConfig().penetration_tol
    assert out["contact_nodes"] and set(out["contact_forces_N"]) == {str(j) for j in out["contact_nodes"]}
    assert out["obstacles"][0]["radius"] == 70.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
