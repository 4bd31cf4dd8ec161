"""The AirbagReach policy: its teacher (train/rl/airbag_teacher.py), training and shipping scripts, the checkpoint."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

import torchcont.envs.evaluation as ev  # noqa: E402
from torchcont.envs import NO_OBSTACLES  # noqa: E402

import torchcont as tc  # noqa: E402
from torchcont.actuation import geometry as airbags  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENV = "TorchCont/AirbagReach-v0"
SHIPPED = ROOT / "checkpoints" / "airbag_reach_ppo.zip"


def _script(name: str):
    """A train/rl/ script as a module (they are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"rl_{name}", ROOT / "train" / "rl" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_teacher_jacobian_matches_finite_differences():
    """∂tip/∂ℓ by implicit differentiation agrees with central differences of the forward model."""
    teacher = _script("airbag_teacher").PlanThenFeedback()
    core = ev.make_core(ENV, 2, obstacles=NO_OBSTACLES, max_episode_steps=8)
    core.reset_envs(None, torch.Generator().manual_seed(0))
    for _ in range(4):  # away from the straight start
        core.step(torch.as_tensor(teacher.label(core)))
    idx = torch.arange(2)
    J = teacher.jacobian(core, idx)  # (2, 3, 30)
    assert J.shape == (2, 3, 30) and float(J.abs().max()) > 1.0  # mm of tip per mm of airbag: the lever of L
    h = 1e-3
    for k in (0, 7, 29):
        tips = []
        for s in (1.0, -1.0):
            lengths = core.lengths.clone()
            lengths[:, k] += s * h
            rest = airbags.rest_curvature(core.robot, lengths, core.n, core.geometry)
            sol = tc.equilibrium(core.robot, rest_curvature=rest, n_elements=core.n, init=core.sol)
            assert bool(sol.converged.all())
            tips.append(sol.tip)
        fd = (tips[0] - tips[1]) / (2 * h)
        torch.testing.assert_close(J[:, :, k], fd, rtol=2e-3, atol=2e-3)


def test_teacher_feedback_reaches_goals_that_the_model_based_plan_misses_by_a_few_mm():
    """Without obstacles, to a 2 mm tolerance: the plan alone (the ModelBased baseline) ends a few mm
    off its goals (the model's gravity-compensated lengths are not exact); the teacher's tip feedback
    reaches them."""
    teacher = _script("airbag_teacher").PlanThenFeedback()
    kw = dict(obstacles=NO_OBSTACLES, success_tolerance_mm=2.0)
    res = ev.run_episodes(ev.make_core(ENV, 8, **kw), teacher, 5, ENV)
    base = ev.run_episodes(ev.make_core(ENV, 8, **kw), ev.ModelBased(), 5, ENV)
    assert res.success.all(), res.final_distance_mm
    assert base.success.mean() < 0.5 and np.median(base.final_distance_mm) > 2.0
    with pytest.raises(ValueError, match="gain must be in"):
        _script("airbag_teacher").PlanThenFeedback(gain=0.0)


def test_train_script_dagger_with_the_airbag_teacher_and_ship(tmp_path):
    """train.py: the plan-then-feedback teacher's DAgger rounds, no PPO steps (total_timesteps 0);
    ship.py: the checkpoint, its VecNormalize file and a sidecar with held-out numbers."""
    train = _script("train")
    sets = ["num_envs=4", "env_kwargs.max_episode_steps=3", "eval.num_envs=2", "bc_pretrain.steps=4"]
    sets += ["bc_pretrain.dagger_rounds=1", "bc_pretrain.dagger_steps=2", "bc_pretrain.epochs=1"]
    argv = [str(ROOT / "train" / "rl" / "ppo_airbag_reach_bc.json"), "--out", str(tmp_path / "run")]
    for s in sets:
        argv += ["--set", s]
    assert train.main(argv) == 0
    bc = json.loads((tmp_path / "run" / "bc_pretrain.json").read_text())
    assert bc["teacher"] == "plan-then-feedback" and bc["samples"] == 4 * (4 + 2) and bc["cpu_s"] > 0
    assert json.loads((tmp_path / "run" / "model.json").read_text())["num_timesteps"] == 0
    ship = _script("ship")
    args = [str(tmp_path / "run"), "--name", "p", "--episodes", "2", "--validation-episodes", "2"]
    assert ship.main(args + ["--out", str(tmp_path / "ck")]) == 0
    meta = json.loads((tmp_path / "ck" / "p.json").read_text())
    assert meta["vecnormalize"] == "p_vecnormalize.pkl" and (tmp_path / "ck" / "p_vecnormalize.pkl").is_file()
    held = meta["held_out"]
    mode = "deterministic" if meta["deterministic"] else "stochastic"
    assert held["episodes"] == 2 and set(held) >= {"deterministic", "stochastic", "model_based", "validation"}
    err = held[mode]["final_tip_error_mm"]
    assert err["median"] <= err["p95"] and held[mode]["final_tip_error_pct_L"]["median"] == pytest.approx(
        err["median"] / 10.0
    )
    assert ship.main([str(tmp_path / "nothing"), "--name", "p"]) == 2


@pytest.mark.skipif(not SHIPPED.exists(), reason="checkpoints/airbag_reach_ppo.zip is not in this checkout")
def test_shipped_airbag_policy_loads_acts_and_rl_evaluate_finds_its_env(tmp_path):
    """checkpoints/airbag_reach_ppo.zip: metadata, VecNormalize statistics and the env's observation agree;
    ``torchcont rl evaluate --policy`` reads its env and mode from the sidecar."""
    from torchcont import cli

    pol = ev.SB3Policy(SHIPPED)
    assert pol.meta["config"]["env_id"] == ENV and pol.obs_rms is not None
    assert pol.obs_rms.mean.shape == (97,)
    held = pol.meta["held_out"]
    mode = "deterministic" if pol.deterministic else "stochastic"
    assert held["episodes"] >= 200 and 0.0 < held[mode]["success"] <= 1.0
    kw = ev.env_kwargs_from_config(ENV, pol.meta["config"]["env_kwargs"])
    core = ev.make_core(ENV, 2, **dict(kw, max_episode_steps=3))
    res = ev.run_episodes(core, pol, 0, ENV)
    assert np.isfinite(res.final_distance_mm).all()
    out = tmp_path / "r"
    args = ["rl", "evaluate", "--policy", str(SHIPPED), "--episodes", "2", "--max-steps", "2", "--no-baseline"]
    assert cli.main(args + ["--out", str(out), "--no-progress"]) == 0
    assert list(json.loads((out / "results.json").read_text())) == [pol.name]


@pytest.mark.skipif(not SHIPPED.exists(), reason="checkpoints/airbag_reach_ppo.zip is not in this checkout")
@pytest.mark.parametrize("command", ["evaluate --env TorchCont/Reach-v0 --episodes 1", "export-schedule"])
def test_a_policy_for_the_other_env_is_one_line(tmp_path, capsys, command):
    """``--env`` (or export-schedule's Reach env) against the env the policy was trained on: one line, exit 2
    (it used to reach the env's constructor with the other env's keywords and raise a TypeError)."""
    from torchcont import cli

    argv = ["rl", *command.split(), "--policy", str(SHIPPED), "--out", str(tmp_path / "x.json"), "--no-progress"]
    if command == "export-schedule":
        argv.remove("--no-progress")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("trained on TorchCont/AirbagReach-v0" in err or "takes a Reach policy" in err), err
