"""Smoke runs of the benchmark scripts (tiny sizes; the numbers live in benchmarks/RESULTS.md)."""

import sys
from pathlib import Path

import numpy as np
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import common  # noqa: E402
import solve_throughput  # noqa: E402

import torchcont as tc  # noqa: E402


def test_workspace_targets_are_reachable_and_below_the_base():
    P = common.workspace_targets(500, seed=1)
    r = P.norm(dim=1)
    assert (r >= 300 - 1e-9).all() and (r <= 950 + 1e-9).all() and (P[:, 2] <= 0).all()
    assert torch.equal(P, common.workspace_targets(500, seed=1))


def test_scipy_baseline_solves_the_same_problem():
    target = torch.tensor([300.0, 0.0, -800.0], dtype=torch.float64)
    res, rinf = solve_throughput.scipy_solve(tc.Robot.paper(), target, n=6)
    assert rinf < 1e-9
    ours = tc.solve(tc.Robot.paper(), target[None], n_elements=6)
    # same unknowns: the tip multiplier found by scipy is ours (tip force = −μ·F_ref)
    F_ref = tc.Robot.paper().EI / 1e6 + 4.0
    assert np.allclose(-res.x[-3:] * F_ref, ours.tip_force[0].numpy(), atol=1e-6)


def test_throughput_script_quick(capsys):
    assert solve_throughput.main(["--quick", "--no-scipy"]) == 0
    out = capsys.readouterr().out
    assert "| float64 | 10 | 16 |" in out


def test_results_section_is_replaced_not_duplicated(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "RESULTS", tmp_path / "RESULTS.md")
    common.write_section("x", "one")
    common.write_section("y", "two")
    common.write_section("x", "three")
    text = (tmp_path / "RESULTS.md").read_text()
    assert text.count("<!-- x -->") == 1 and "three" in text and "one" not in text and "two" in text


def test_lm_step_script_quick(capsys):
    import lm_step

    assert lm_step.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "| LM step alone | 6 | 1 | 16 |" in out and "| solve, init=straight | 6 | 1 | 16 |" in out
    from torchcont.solver import banded

    assert banded.symmetric_lm_step is lm_step.SYMMETRIC


def test_closed_loop_benchmark_smoke(capsys):
    """One held-out path of 2 waypoints: both legs run on the plant and are tabulated."""
    import closed_loop

    cases = closed_loop.held_out_paths(2, 2, closed_loop.Mismatch())
    assert [c.n_obstacles for c in cases] == [0, 1] and cases[0].targets.shape == (2, 3)
    again = closed_loop.held_out_paths(2, 2, closed_loop.Mismatch())
    assert np.array_equal(cases[1].targets, again[1].targets)  # seeded
    assert closed_loop.main(["--paths", "1", "--waypoints", "2", "--time-scale", "200"]) == 0
    out = capsys.readouterr().out
    assert "| open loop | 2 |" in out and "| closed loop | 2 |" in out
