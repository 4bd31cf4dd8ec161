"""benchmarks/closed_loop_policy.py: the policy leg of the closed-loop benchmark."""

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import closed_loop_policy as clp  # noqa: E402

import torchcont as tc  # noqa: E402

pytestmark = pytest.mark.skipif(not clp.SHIPPED.exists(), reason="checkpoints/airbag_reach_ppo.zip is not here")


class _Measured:
    def __init__(self, tip):
        self.tip_mm = np.asarray(tip, dtype=float)


def test_policy_controller_observes_the_measured_tip_and_moves_at_most_one_env_step():
    from torchcont.envs.airbag_reach import default_robot

    ctrl = clp.PolicyController(default_robot(), 20)
    ctrl.reset(np.full(30, 67.5))
    cyl = [tc.Cylinder((300.0, 0.0, -700.0), (0.0, 1.0, 0.0), 50.0, 300.0)]
    target = np.array([200.0, 100.0, -900.0])
    lengths = ctrl(_Measured([0.0, 0.0, -1000.0]), target, cyl)
    assert lengths.shape == (30,) and np.abs(lengths - 67.5).max() <= 2.0 + 1e-9
    assert bool(ctrl.core.obs_mask[0, 0]) and not bool(ctrl.core.obs_mask[0, 1:].any())
    core = ctrl.core
    tip = core.sol.tip[0].numpy()
    same = ctrl.observation(tip)
    np.testing.assert_array_equal(same, core.observe().numpy())  # the env's observation of the model's tip
    moved = ctrl.observation(tip + np.array([10.0, 0.0, 0.0]))
    L = core.robot.length
    np.testing.assert_allclose(moved[0, 3:6] - same[0, 3:6], [10.0 / L, 0, 0], atol=1e-6)  # tip
    np.testing.assert_allclose(moved[0, 6:9] - same[0, 6:9], [-10.0 / L, 0, 0], atol=1e-6)  # goal − tip
    np.testing.assert_array_equal(moved[0, 9:55], same[0, 9:55])  # backbone, lengths, contact: the model's
    assert core.sol.tip[0].numpy() == pytest.approx(tip)  # the model's state is left as it was
    again = ctrl(_Measured(tip), target, cyl)
    assert np.abs(again - lengths).max() <= 2.0 + 1e-9
    assert clp.policy_tolerance() > 0


def test_the_benchmark_runs_the_policy_leg_on_the_plant(capsys):
    """benchmarks/closed_loop.py registers the shipped policy as the "policy" leg; it runs a held-out path."""
    import closed_loop

    assert closed_loop.CONTROLLERS["policy"].max_corrections == clp.MOVES - 1
    args = ["--paths", "1", "--waypoints", "2", "--time-scale", "200", "--only", "policy"]
    assert closed_loop.main(args) == 0
    out = capsys.readouterr().out
    assert "| policy | 2 |" in out and "open loop" not in out
