import json
import subprocess
import sys

import pytest

import torchcont as tc
from torchcont.cli import main


def test_solve_json(capsys):
    assert main(["solve", "--target", "300", "0", "-800", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "CONVERGED"
    assert out["tip_error_mm"] < 1e-6
    assert len(out["tip_force_N"]) == 3 and out["iterations"] > 0 and out["time_ms"] > 0


def test_solve_text_and_plot(tmp_path, capsys):
    png = tmp_path / "robot.png"
    assert main(["solve", "--target", "-200", "300", "-700", "--elements", "10", "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "status      CONVERGED" in text and "tip force" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_infeasible_target_exits_nonzero(capsys):
    assert main(["solve", "--target", "0", "0", "-1500", "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["status"] == "INFEASIBLE"


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["solve", "--target", "1", "2"], "expected 3 arguments"),
        (["solve", "--target", "a", "b", "c"], "invalid float value"),
        (["solve", "--elements", "0"], "--elements must be ≥ 1"),
        (["solve", "--target", "nan", "0", "0"], "--target must be finite"),
        (["bogus"], "invalid choice"),
        (["solve", "--obstacle", "0", "0", "-400", "0", "0", "0", "70"], "direction must be non-zero"),
        (["solve", "--obstacle-preset", "paper-e9"], "invalid choice"),
        (["solve", "--obstacle-preset", "paper-e3.1", "--formulation", "paper"], "obstacles need --formulation kkt"),
        (["solve", "--preset", "paper-e3.1"], "solve --preset is now --obstacle-preset"),
        (["solve", "--plot", "/nonexistent/dir/robot.png"], "the directory /nonexistent/dir does not exist"),
        (["solve", "--plot", "/nonexistent/dir/"], "--plot /nonexistent/dir/: no such directory"),
        (["solve", "--plot", "robot.txt"], "the file name must end in one of .png"),
        (["dataset", "generate", "--out", "/tmp/x", "--samples", "2", "--device", "bogus"], "--device must be cpu"),
        (["rl", "evaluate", "--policy", "straight-line", "--device", "bogus"], "--device must be cpu"),
    ],
)
def test_bad_arguments_one_line_nonzero_exit(argv, msg):
    proc = subprocess.run([sys.executable, "-m", "torchcont.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], proc.stderr


def test_solve_with_a_preset_obstacle_reports_the_contacts(tmp_path, capsys):
    png = tmp_path / "wrap.png"
    argv = ["solve", "--target", "100", "200", "-800", "--obstacle-preset", "paper-e3.1", "--json", "--plot", str(png)]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "CONVERGED" and out["penetration_mm"] <= tc.ContactConfig().penetration_tol
    assert out["contact_nodes"] and set(out["contact_forces_N"]) == {str(j) for j in out["contact_nodes"]}
    assert out["obstacles"][0]["radius"] == 70.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_solve_plot_into_a_directory(tmp_path, capsys):
    assert main(["solve", "--elements", "10", "--plot", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["plot"] == str(tmp_path / "solve.png")
    assert (tmp_path / "solve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "argv, codes",
    [
        (["solve", "--elements", "4"], (141,)),
        (["solve", "--elements", "4", "--json"], (141,)),
        (["--version"], (0, 141)),  # argparse drops a failed write of --version/--help itself and exits 0
        (["airbags", "schedule", "--help"], (0, 141)),
    ],
)
def test_a_closed_output_pipe_ends_quietly(argv, codes):
    """`torchcont ... | head -1`: the reader is gone before the first write; no traceback, exit 141."""
    import os

    r, w = os_pipe()
    proc = subprocess.run([sys.executable, "-m", "torchcont.cli", *argv], stdout=w, stderr=subprocess.PIPE, text=True)
    os.close(w)
    assert proc.returncode in codes, proc.stderr
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr, proc.stderr


def os_pipe():
    import os

    r, w = os.pipe()
    os.close(r)  # the reader has gone: the first write fails with EPIPE
    return r, w


def test_head_minus_one_prints_no_traceback(tmp_path):
    cmd = f"{sys.executable} -m torchcont.cli solve --elements 4 | head -1"
    proc = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True)
    assert proc.stdout.startswith("status") and proc.stderr == "", proc.stderr
    assert proc.returncode in (0, 141)


def test_solve_takes_a_robot_file(tmp_path, capsys):
    # a stiff robot holds (300, 0, -800) with another tip force than the paper's hanging one
    (tmp_path / "robot.json").write_text(json.dumps({"bending_stiffness": 1e6, "torsional_stiffness": 8e5}))
    assert main(["solve", "--target", "300", "0", "-800", "--json", "--robot", str(tmp_path / "robot.json")]) == 0
    stiff = json.loads(capsys.readouterr().out)
    assert main(["solve", "--target", "300", "0", "-800", "--json"]) == 0
    paper = json.loads(capsys.readouterr().out)
    assert stiff["status"] == paper["status"] == "CONVERGED"
    assert abs(stiff["tip_force_N"][0] - paper["tip_force_N"][0]) > 0.1
    (tmp_path / "bad.json").write_text('{"length": "1000"}')
    assert main(["solve", "--target", "300", "0", "-800", "--robot", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("torchcont: error: robot file") and "length" in err and "\n" not in err
