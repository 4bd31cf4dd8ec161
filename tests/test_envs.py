"""The Gymnasium environments (envs/) and the batched SB3 VecEnv (issue 7)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

import torchcont.envs as envs  # noqa: E402
import torchcont.envs.evaluation  # noqa: E402
from torchcont.envs._core import ObstacleSampling  # noqa: E402
from torchcont.envs.vec import make_vec  # noqa: E402

import torchcont as tc  # noqa: E402

FEW = dict(max_episode_steps=8)


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_gymnasium_and_sb3_check_env_pass(env_id):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gym.make(env_id, **FEW).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning of either checker fails the test
        gym_check(env, skip_render_check=True)
        sb3_check(env, warn=True)


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_seeded_rollouts_are_identical_and_seeds_differ(env_id):
    def rollout(seed):
        env = gym.make(env_id, **FEW)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(3):
            obs, r, *_ = env.step(env.action_space.sample())
            out += [obs, np.array([r], np.float32)]
        return np.concatenate(out)

    a, b, c = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_reach_obstacles_are_clear_of_start_and_goal_and_block_the_straight_line():
    core = envs.reach.ReachCore(num_envs=400)
    core.reset_envs(None, torch.Generator().manual_seed(0))
    from torchcont.model.obstacles import signed_distance

    cyl = core.cylinders()
    pts = torch.cat([core.sol.positions, core.goal[:, None]], dim=1)
    phi, _ = signed_distance(cyl, pts)  # (N, K, P), real radius
    assert bool((phi > 0.5 * core.robot.diameter).all())  # clear by at least the robot's radius
    counts = torch.bincount(core.obs_mask.sum(1), minlength=4)
    assert (counts > 50).all(), counts  # 0, 1, 2 and 3 cylinders all occur
    # a blocking slot 0 crosses the straight segment tip → goal
    seg = torch.linspace(0, 1, 50, dtype=torch.float64)[None, :, None]
    line = core.sol.tip[:, None] + seg * (core.goal - core.sol.tip)[:, None]
    phi_line, _ = signed_distance(cyl, line)
    blocked = (phi_line[:, 0].amin(-1) < 0) & core.obs_mask[:, 0]
    assert 0.2 < float(blocked.float().mean()) < 0.7


@pytest.mark.parametrize("seed", [4, 5])  # 4: the tip beside a cylinder
def test_observation_layout_matches_state(seed):
    env = gym.make("TorchCont/Reach-v0").unwrapped
    obs, _ = env.reset(seed=seed)
    core = env.core
    L = core.robot.length
    np.testing.assert_allclose(obs[0:3], core.goal[0].numpy() / L, atol=1e-6)
    np.testing.assert_allclose(obs[3:6], core.sol.tip[0].numpy() / L, atol=1e-6)
    np.testing.assert_allclose(obs[6:9], obs[0:3] - obs[3:6], atol=1e-6)
    K = core.K
    F = 13
    slots = obs[55 : 55 + F * K].reshape(K, F)
    np.testing.assert_array_equal(slots[:, 8], core.obs_mask[0].numpy().astype(np.float32))
    assert (slots[slots[:, 8] == 0] == 0).all()  # padding is zero
    # the tip's clearance (in steps) and the outward normal, against the lateral-surface geometry
    tip = core.sol.tip[0].numpy()
    beside = 0
    for k in np.flatnonzero(slots[:, 8]):
        p, a = core.obs_point[0, k].numpy(), core.obs_direction[0, k].numpy()
        v = tip - p
        radial = v - (v @ a) * a
        if abs(v @ a) <= 0.5 * float(core.obs_length[0, k]):  # beside the cylinder, not past a cap
            gap = np.linalg.norm(radial) - float(core.obs_radius[0, k]) - 0.5 * core.robot.diameter
            assert slots[k, 9] == pytest.approx(min(gap / core.progress_scale, 4.0), abs=1e-5)
            np.testing.assert_allclose(slots[k, 10:13], radial / np.linalg.norm(radial), atol=1e-6)
            beside += 1
    assert beside == (seed == 4)
    # the goal offset in steps: the unit direction far away, offset / step_mm within one step
    offset = (core.goal[0] - core.sol.tip[0]).numpy()
    expected = offset / max(np.linalg.norm(offset), core.progress_scale)
    np.testing.assert_allclose(obs[55 + F * K :], expected, atol=1e-6)
    assert obs.shape == (58 + F * K,)


def test_failed_solve_keeps_the_state_and_is_penalised(backend):
    """A target inside an (inflated) obstacle is INFEASIBLE: nothing moves, the penalty is paid
    (without the default projection of the targets out of the obstacles)."""
    core = envs.reach.ReachCore(
        num_envs=2, obstacles=ObstacleSampling(max_count=1, min_count=1), target_clearance_mm=None, backend=backend
    )
    core.reset_envs(None, torch.Generator().manual_seed(1))
    tip = core.sol.tip.clone()
    # put env 0's cylinder right where its next target will be (20 mm along +x), env 1's far away
    core.obs_point[0, 0] = tip[0] + torch.tensor([20.0, 0.0, 0.0], dtype=torch.float64)
    core.obs_direction[0, 0] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    core.obs_radius[0, 0], core.obs_length[0, 0] = 5.0, 20.0
    core.obs_point[1, 0] = torch.tensor([5000.0, 0.0, 0.0], dtype=torch.float64)
    core.obs_mask[:] = True
    before = core.sol.positions.clone()
    lengths = core.lengths.clone()
    d0 = core.distance.clone()
    a = torch.tensor([[2.0 / 3.0, 0.0, 0.0], [2.0 / 3.0, 0.0, 0.0]], dtype=torch.float64)
    r = core.step(a)
    assert r.failed.tolist() == [True, False]
    assert int(r.status[0]) == int(tc.Status.INFEASIBLE)
    assert torch.equal(core.sol.positions[0], before[0]) and torch.equal(core.lengths[0], lengths[0])
    assert float(r.reward[0]) == pytest.approx(-core.w.failed_solve, abs=1e-12)  # no progress, no contact
    assert float(r.distance[0]) == pytest.approx(float(d0[0]))
    assert float((core.sol.tip[1] - tip[1] - torch.tensor([20.0, 0, 0]).double()).norm()) < 1e-6  # env 1 moved


def test_targets_inside_an_obstacle_slide_onto_its_surface():
    """A tip target inside an inflated cylinder moves to its nearest surface point (plus the
    clearance): the step succeeds and the tip lands there, computed here by hand."""
    core = envs.reach.ReachCore(num_envs=2, obstacles=ObstacleSampling(max_count=1, min_count=1))
    core.reset_envs(None, torch.Generator().manual_seed(1))
    tip = core.sol.tip.clone()
    f64 = dict(dtype=torch.float64)
    # env 0: a thin horizontal cylinder (axis along y) 40 mm beside the tip, 3 mm below it;
    # env 1: the same 5 m away
    axis = tip[0] + torch.tensor([40.0, 0.0, -3.0], **f64)
    core.obs_point[0, 0] = axis
    core.obs_point[1, 0] = torch.tensor([5000.0, 0.0, 0.0], **f64)
    core.obs_direction[:, 0] = torch.tensor([0.0, 1.0, 0.0], **f64)
    core.obs_radius[:, 0], core.obs_length[:, 0] = 2.0, 400.0
    core.obs_mask[:] = True
    a = torch.tensor([[2.0 / 3.0, 0.0, 0.0], [2.0 / 3.0, 0.0, 0.0]], **f64)  # 20 mm along +x
    target = tip + 20.0 * a / (2.0 / 3.0)
    # by hand: radial vector from the axis (y is along it), pushed to radius 2 + d/2 + 1 mm
    radial = target[0] - axis
    radial[1] = 0.0
    R = 2.0 + 0.5 * core.robot.diameter + 1.0
    assert float(radial.norm()) < R  # the raw target is inside
    expected = axis + radial / radial.norm() * R
    expected[1] = target[0, 1]
    assert torch.allclose(core.targets(a)[0], expected, atol=1e-9)
    assert torch.equal(core.targets(a)[1], target[1])  # outside: unchanged
    r = core.step(a)
    assert r.failed.tolist() == [False, False], r.status
    assert float((core.sol.tip[0] - expected).norm()) < 1e-6
    with pytest.raises(ValueError, match="target_clearance_mm"):
        envs.reach.ReachCore(target_clearance_mm=-1.0)


def test_success_terminates_with_is_success():
    env = gym.make("TorchCont/Reach-v0", obstacles=envs.NO_OBSTACLES).unwrapped
    env.reset(seed=0)
    core = env.core
    core.goal[0] = core.sol.tip[0] + torch.tensor([15.0, -10.0, 5.0], dtype=torch.float64)
    core.distance[0] = (core.goal[0] - core.sol.tip[0]).norm()
    _, reward, terminated, truncated, info = env.step(np.array([0.5, -1 / 3, 1 / 6], np.float32))
    assert terminated and not truncated and info["is_success"] and info["distance_mm"] < 1e-6
    assert reward > core.w.success


def test_vec_env_auto_resets_with_terminal_observation():
    venv = make_vec("TorchCont/Reach-v0", num_envs=6, seed=0, obstacles=envs.NO_OBSTACLES, max_episode_steps=3)
    obs = venv.reset()
    core = venv.core
    # env 2 reaches its goal on the first step; the others run into the time limit at step 3
    core.goal[2] = core.sol.tip[2] + torch.tensor([0.0, 6.0, 0.0], dtype=torch.float64)
    core.distance[2] = 6.0
    goal_before = core.goal.clone()
    actions = np.zeros((6, 3), np.float32)
    actions[2] = (0.0, 0.2, 0.0)
    obs, rewards, dones, infos = venv.step(actions)
    assert dones.tolist() == [False, False, True, False, False, False]
    term = infos[2]["terminal_observation"]
    assert infos[2]["is_success"] and not infos[2]["TimeLimit.truncated"]
    np.testing.assert_allclose(term[0:3], goal_before[2].numpy() / 1000.0, atol=1e-6)  # the old goal
    assert not np.allclose(obs[2, 0:3], term[0:3])  # a new episode started
    np.testing.assert_allclose(obs[2, 0:3], core.goal[2].numpy() / 1000.0, atol=1e-6)
    assert "terminal_observation" not in infos[0]
    for _ in range(2):
        obs, rewards, dones, infos = venv.step(np.zeros((6, 3), np.float32))
    assert dones.tolist() == [True, True, False, True, True, True]
    assert all(infos[i]["TimeLimit.truncated"] for i in (0, 1, 3, 4, 5))
    assert not infos[2]["TimeLimit.truncated"]
    assert int(core.steps[0]) == 0 and int(core.steps[2]) == 2


def test_vec_env_matches_the_single_env_physics(backend):
    """The batched step of N envs equals N single steps (same starts, goals, obstacles and actions)."""
    venv = make_vec("TorchCont/Reach-v0", num_envs=4, seed=1, backend=backend)
    venv.reset()
    core = venv.core
    prev = [core.sol.index(torch.tensor([i])) for i in range(4)]  # copies (index with a tensor)
    actions = np.random.default_rng(0).uniform(-1, 1, (4, 3)).astype(np.float32)
    obs_b, rew_b, _, _ = venv.step(actions)
    for i in range(4):
        single = envs.reach.ReachCore(num_envs=1, backend=backend)
        single.reset_envs(None, torch.Generator().manual_seed(0))
        for name in ("goal", "lengths", "obs_point", "obs_direction", "obs_radius", "obs_length", "obs_mask"):
            getattr(single, name)[0] = getattr(core, name)[i]
        single.sol = prev[i]
        single.distance[0] = (single.sol.tip[0] - single.goal[0]).norm()
        r = single.step(torch.as_tensor(actions[i : i + 1]))
        np.testing.assert_allclose(single.observe()[0].numpy(), obs_b[i], atol=1e-5)
        assert float(r.reward[0]) == pytest.approx(float(rew_b[i]), abs=1e-4)


def test_airbag_action_clips_lengths_and_penalises_the_overshoot(backend):
    env = gym.make("TorchCont/AirbagReach-v0", obstacles=envs.NO_OBSTACLES, backend=backend).unwrapped
    env.reset(seed=0)
    core = env.core
    core.lengths[0, 0] = 99.0  # 1 mm below the stroke end
    a = np.zeros(30, np.float32)
    a[0] = 1.0  # asks for 101 mm
    d0 = float(core.distance[0])
    _, reward, _, _, info = env.step(a)
    assert not info["solve_failed"]
    assert float(core.lengths[0, 0]) == 100.0 and float(core.lengths[0, 1]) == 67.5
    # reward = progress/30 mm − 0.1·contact − 1·(mean overshoot / max_delta) = … − (1 mm / 30) / 2 mm
    expected = (d0 - info["distance_mm"]) / 30.0 - 0.1 * info["contact_force_N"] - (1.0 / 30.0) / 2.0
    assert reward == pytest.approx(expected, abs=1e-9)


def test_sb3_ppo_runs_on_the_batched_env():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    venv = VecMonitor(make_vec("TorchCont/Reach-v0", num_envs=16, seed=0, max_episode_steps=10))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=1, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    assert len(model.ep_info_buffer) > 0  # episodes ended and were reported by VecMonitor


def test_render_rgb_array():
    pytest.importorskip("matplotlib")
    env = gym.make("TorchCont/Reach-v0", render_mode="rgb_array")
    env.reset(seed=2)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.std() > 0


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="n_elements"):
        envs.reach.ReachCore(n_elements=15)
    with pytest.raises(ValueError, match="render_mode"):
        envs.ReachEnv(render_mode="ansi")
    with pytest.raises(ValueError, match="env_id"):
        make_vec("TorchCont/Nope-v0", 2)
    env = gym.make("TorchCont/Reach-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, np.float32))


def _cli(argv):
    import argparse

    from torchcont import rl_cli

    parser = argparse.ArgumentParser(prog="torchcont")
    rl_cli.add_parser(parser.add_subparsers(dest="command"))
    return rl_cli.run(parser.parse_args(argv))


def test_rl_cli_evaluate_writes_a_report(tmp_path):
    import json

    rc = _cli(
        ["rl", "evaluate", "--policy", "straight-line", "--episodes", "4", "--max-steps", "3", "--out", str(tmp_path)]
    )
    assert rc == 0
    data = json.loads((tmp_path / "results.json").read_text())
    s = data["straight-line"]["all"]
    assert s["episodes"] == 4 and 0.0 <= s["success_rate"] <= 1.0 and s["steps_mean"] <= 3
    assert "| straight-line | all | 4 |" in (tmp_path / "report.md").read_text()


def test_rl_cli_runs_the_shipped_policy_sampled_by_default_and_deterministic_on_request(tmp_path):
    import json
    from pathlib import Path

    policy = str(Path(__file__).resolve().parents[1] / "checkpoints" / "reach_ppo.zip")
    base = ["rl", "evaluate", "--policy", policy, "--episodes", "2", "--max-steps", "2", "--no-baseline"]
    assert _cli(base + ["--out", str(tmp_path / "a")]) == 0
    assert _cli(base + ["--deterministic", "--out", str(tmp_path / "b")]) == 0
    assert list(json.loads((tmp_path / "a" / "results.json").read_text())) == ["reach_ppo.zip (stochastic)"]
    assert list(json.loads((tmp_path / "b" / "results.json").read_text())) == ["reach_ppo.zip"]
    with pytest.raises(SystemExit):
        _cli(base + ["--deterministic", "--stochastic"])


def test_rl_cli_bad_input_is_exit_2(tmp_path, capsys):
    assert _cli(["rl", "evaluate", "--policy", str(tmp_path / "none.zip")]) == 2
    assert capsys.readouterr().err.startswith("torchcont: error: ")
    assert _cli(["rl", "evaluate", "--policy", "model-based", "--env", "TorchCont/Reach-v0"]) == 2


def _calibration_file(tmp_path, name="calibration.json", **geometry):
    """A copy of the stand-in calibration.json with its robot 10 % stiffer and the given layout changes."""
    import json
    from pathlib import Path

    import torchcont

    d = json.loads((Path(torchcont.__file__).parent / "calibration" / "robot_standin.json").read_text())
    d["robot"]["bending_stiffness"] = 1.1e6
    d["airbag_geometry"].update(geometry)
    path = tmp_path / name
    path.write_text(json.dumps(d))
    return path


def test_rl_cli_robot_replaces_the_envs_robot(tmp_path, monkeypatch):
    import json

    import torchcont.envs.evaluation as ev

    made = []
    make_core = ev.make_core
    monkeypatch.setattr(ev, "make_core", lambda *a, **kw: made.append(make_core(*a, **kw)) or made[-1])
    fields = tmp_path / "robot.json"
    fields.write_text(json.dumps({"bending_stiffness": 2e5, "weight_per_length": 0.002}))
    base = ["rl", "evaluate", "--episodes", "2", "--max-steps", "2", "--no-progress"]
    assert _cli(base + ["--policy", "straight-line", "--robot", str(fields), "--out", str(tmp_path / "a")]) == 0
    assert made[-1].robot.EI == 2e5 and made[-1].robot.weight_per_length == 0.002
    cal = _calibration_file(tmp_path)
    assert _cli(base + ["--policy", "model-based", "--robot", str(cal), "--out", str(tmp_path / "b")]) == 0
    assert made[-1].robot.EI == 1.1e6 and made[-1].robot.GJ == 8e5


def test_rl_cli_bad_robot_is_exit_2(tmp_path, capsys):
    base = ["rl", "evaluate", "--episodes", "1", "--max-steps", "1", "--no-progress", "--out", str(tmp_path)]
    bad = tmp_path / "bad.json"
    bad.write_text('{"bending_stiffness": "stiff"}')
    for path in (bad, tmp_path / "missing.json"):
        assert _cli(base + ["--policy", "straight-line", "--robot", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"torchcont: error: --robot {path}: ") and err.count("\n") == 1
    moved = _calibration_file(tmp_path, radial_offset=15.0)  # the envs cannot use another airbag layout
    assert _cli(base + ["--policy", "model-based", "--robot", str(moved)]) == 2
    assert "default airbag layout" in capsys.readouterr().err
    out = tmp_path / "schedule.json"
    assert _cli(["rl", "export-schedule", "--policy", "straight-line", "--robot", str(bad), "--out", str(out)]) == 2
    assert not out.exists()


def test_rl_cli_export_schedule_uses_the_calibration(tmp_path):
    from torchcont.actuation.schedule import Schedule

    cal = _calibration_file(tmp_path, radial_offset=15.0)  # Reach maps to airbags only here: any layout
    out = [tmp_path / "a.json", tmp_path / "b.json"]
    argv = ["rl", "export-schedule", "--policy", "straight-line", "--seed", "2", "--clip"]
    assert _cli(argv + ["--out", str(out[0])]) in (0, 1)
    assert _cli(argv + ["--robot", str(cal), "--out", str(out[1])]) in (0, 1)
    a, b = Schedule.load(out[0]), Schedule.load(out[1])
    assert a.metadata["robot"]["bending_stiffness"] < 12.0 and b.metadata["robot"]["bending_stiffness"] == 1.1e6
    assert a.steps != b.steps  # another robot and layout: other airbag lengths


def test_exported_schedule_is_accepted_by_the_hardware_dry_run(tmp_path):
    from torchcont.actuation.schedule import Schedule
    from torchcont.hardware.driver import dry_run

    out = tmp_path / "schedule.json"
    rc = _cli(["rl", "export-schedule", "--policy", "straight-line", "--seed", "2", "--out", str(out)])
    assert rc == 0  # this seeded episode reaches its goal
    schedule = Schedule.load(out)
    assert schedule.metadata["episode"]["success"] and len(schedule.steps) > 0
    assert isinstance(dry_run(schedule), str)


def _train_module():
    """train/rl/train.py as a module (it is a script, not part of a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "train" / "rl" / "train.py"
    spec = importlib.util.spec_from_file_location("rl_train", path)
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    return train


def test_train_script_smoke(tmp_path):
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    train = _train_module()
    sets = [
        "total_timesteps=128",
        "num_envs=8",
        "algo_kwargs.n_steps=8",
        "algo_kwargs.batch_size=32",
        "algo_kwargs.n_epochs=1",
        "env_kwargs.max_episode_steps=4",
        "env_kwargs.obstacles.max_count=0",
        "eval.num_envs=4",
        "eval.n_eval_episodes=4",
        "eval.eval_freq_steps=64",
    ]
    argv = [str(root / "train" / "rl" / "ppo_reach.json"), "--out", str(tmp_path)]
    for s in sets:
        argv += ["--set", s]
    assert train.main(argv) == 0
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["num_timesteps"] >= 128 and meta["last_eval_success_rate"] is not None
    assert "eval/success_rate" in (tmp_path / "progress.csv").read_text().splitlines()[0]
    assert (tmp_path / "model.zip").exists() and (tmp_path / "vecnormalize.pkl").exists()


def test_train_script_fine_tunes_from_the_shipped_policy(tmp_path):
    """init_from: the training starts from the shipped weights and VecNormalize statistics."""
    import json
    import pickle
    from pathlib import Path

    from stable_baselines3 import PPO

    root = Path(__file__).resolve().parents[1]
    train = _train_module()
    sets = ["total_timesteps=32", "num_envs=4", "algo_kwargs.n_steps=8", "algo_kwargs.batch_size=32"]
    sets += ["algo_kwargs.n_epochs=1", "env_kwargs.max_episode_steps=4", "eval.num_envs=2"]
    sets += ["eval.n_eval_episodes=2", "eval.eval_freq_steps=10000", "checkpoint_freq_steps=0"]
    sets += [f"init_from={json.dumps(str(root / 'checkpoints' / 'reach_ppo.zip'))}"]
    argv = [str(root / "train" / "rl" / "ppo_reach_finetune.json"), "--out", str(tmp_path)]
    for s in sets:
        argv += ["--set", s]
    assert train.main(argv) == 0
    shipped = PPO.load(str(root / "checkpoints" / "reach_ppo.zip"), device="cpu").policy.state_dict()
    tuned = PPO.load(str(tmp_path / "model.zip"), device="cpu").policy.state_dict()
    assert shipped.keys() == tuned.keys()
    # one small update: close to the start, not equal to it (and not a fresh initialisation)
    diff = max(float((shipped[k] - tuned[k]).abs().max()) for k in shipped)
    assert 0 < diff < 0.05
    with open(root / "checkpoints" / "reach_ppo_vecnormalize.pkl", "rb") as f:
        start = pickle.load(f).obs_rms
    with open(tmp_path / "vecnormalize.pkl", "rb") as f:
        end = pickle.load(f).obs_rms
    assert end.count > start.count and np.allclose(end.mean[:3], start.mean[:3], atol=0.05)
    with pytest.raises(SystemExit, match="init_from"):
        train.main(argv[:1] + ["--out", str(tmp_path), "--set", "init_from=nope.zip"])


def test_train_script_behaviour_cloning_fits_the_straight_line(tmp_path):
    """bc_pretrain: the PPO actor fitted to the baseline reproduces its actions on fresh states."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    train = _train_module()
    cfg = train.load_config(
        str(root / "train" / "rl" / "ppo_reach_bc.json"),
        ["num_envs=32", "env_kwargs.obstacles.max_count=0", "eval.num_envs=2"],
    )
    from stable_baselines3 import PPO

    tr, _ = train.build_envs(cfg)
    model = PPO("MlpPolicy", tr, seed=0, **cfg["algo_kwargs"])
    bc = train.behaviour_cloning(model, tr, dict(cfg["bc_pretrain"], steps=50, epochs=40, batch_size=128), 0)
    assert bc["samples"] == 1600 and bc["actor_mse"] < 1e-2
    tr.reset()
    core = tr.unwrapped.core
    for _ in range(3):  # states the fit has not seen
        tr.step(envs.evaluation.StraightLine()(core, None).astype(np.float32))
    act, _ = model.predict(tr.normalize_obs(tr.get_original_obs()), deterministic=True)
    want = envs.evaluation.StraightLine()(core, None)
    # Robust statistics over the 32 envs × 3 components: a single state near a kink of the baseline
    # (the action shrinks once the goal is closer than one step) can be off by more.
    err = np.abs(act - want)
    assert np.median(err) < 0.05 and np.quantile(err, 0.9) < 0.2, (act, want)
    assert json.dumps(bc)  # the summary written to bc_pretrain.json


def test_train_script_dagger_rounds_with_the_detour_teacher():
    """bc_pretrain with the detour teacher: round 0 rolls out the teacher, each DAgger round the
    student, and every visited state is labelled with the teacher's deterministic action."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    train = _train_module()
    cfg = train.load_config(
        str(root / "train" / "rl" / "ppo_reach_detour.json"),
        ["num_envs=8", "env_kwargs.obstacles.max_count=1", "env_kwargs.max_episode_steps=6", "eval.num_envs=2"],
    )
    from stable_baselines3 import PPO

    tr, _ = train.build_envs(cfg)
    model = PPO("MlpPolicy", tr, seed=0, **cfg["algo_kwargs"])
    bc = dict(cfg["bc_pretrain"], steps=6, dagger_rounds=2, dagger_steps=3, epochs=2, batch_size=16)
    out = train.behaviour_cloning(model, tr, bc, 0)
    assert out["teacher"] == "detour" and out["samples"] == 8 * (6 + 3 + 3)
    assert len(out["dagger_success_rates"]) == 2 and np.isfinite(out["actor_mse"])
    with pytest.raises(SystemExit, match="teacher"):
        train.behaviour_cloning(model, tr, dict(bc, teacher="oracle"), 0)


def test_shipped_reach_policy_loads_and_acts():
    """checkpoints/reach_ppo.zip: its metadata, its VecNormalize statistics and the env's observation agree."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "checkpoints" / "reach_ppo.zip"
    pol = envs.evaluation.SB3Policy(path)
    assert pol.meta["config"]["env_id"] == "TorchCont/Reach-v0" and pol.obs_rms is not None
    kw = envs.evaluation.env_kwargs_from_config("TorchCont/Reach-v0", pol.meta["config"]["env_kwargs"])
    core = envs.evaluation.make_core("TorchCont/Reach-v0", 2, **dict(kw, max_episode_steps=3))
    res = envs.evaluation.run_episodes(core, pol, 0, "TorchCont/Reach-v0")
    assert res.steps.tolist() == [3, 3] or bool(res.success.any())
    assert np.isfinite(res.final_distance_mm).all()


def test_step_retry_finishes_a_solve_that_table2_runs_out_on():
    """Episode seed 0 of the shipped Reach policy (the README's export-schedule example): from step 7 on, Table 2's
    loop ran out of iterations in both the step and the retry budget on every step (the tip on its target, the
    contact forces not balanced) and the episode ended 628 mm from its goal; the retry's active-set method
    converges them (docs/model.md, "The RL envs' step budgets")."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "checkpoints" / "reach_ppo.zip"
    pol = envs.evaluation.SB3Policy(path)
    kw = envs.evaluation.env_kwargs_from_config("TorchCont/Reach-v0", pol.meta["config"]["env_kwargs"])
    core = envs.evaluation.make_core("TorchCont/Reach-v0", 1, **kw)
    core.reset_envs(None, torch.Generator().manual_seed(0))
    statuses = []
    for _ in range(12):
        r = core.step(torch.as_tensor(np.asarray(pol(core, core.observe().numpy()), dtype=np.float64)))
        statuses.append(int(r.status[0]))
    assert statuses == [int(tc.Status.CONVERGED)] * 12, statuses


def test_sb3_policy_samples_repeatably_without_touching_the_global_rng():
    """SB3Policy(deterministic=False): seeded samples around the mean action; the global RNG is untouched."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "checkpoints" / "reach_ppo.zip"
    core = envs.evaluation.make_core("TorchCont/Reach-v0", 4, max_episode_steps=3)
    core.reset_envs(None, torch.Generator().manual_seed(0))
    obs = core.observe().numpy()
    mean = envs.evaluation.SB3Policy(path)(core, obs)
    a = envs.evaluation.SB3Policy(path, deterministic=False, seed=7)
    b = envs.evaluation.SB3Policy(path, deterministic=False, seed=7)
    torch.manual_seed(123)  # (loading an SB3 model reseeds the global RNG itself)
    state = torch.get_rng_state()
    a1, a2, b1 = a(core, obs), a(core, obs), b(core, obs)
    assert torch.equal(torch.get_rng_state(), state)
    assert np.array_equal(a1, b1) and not np.array_equal(a1, a2)  # same seed, same draws; new draws differ
    std = float(np.exp(a.model.policy.log_std.detach().numpy()).mean())
    assert 0 < np.abs(a1 - mean).mean() < 4 * std and "stochastic" in a.name and a.deterministic is False


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_vec_env_on_cuda_matches_cpu():
    actions = np.random.default_rng(0).uniform(-1, 1, (32, 3)).astype(np.float32)
    out = []
    for device in ("cpu", "cuda"):
        venv = make_vec("TorchCont/Reach-v0", num_envs=32, seed=0, device=device)
        venv.reset()
        obs, rewards, dones, _ = venv.step(actions)
        assert venv.core.sol.positions.device.type == device
        out.append((obs, rewards))
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-4)
    np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-3)


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_env_steps_agree_on_both_backends(env_id):
    """One batched step with obstacles on the torch loops (CUDA's path) and on the compiled ones:
    the same statuses and, to the solver's tolerance, the same observations."""
    actions = np.random.default_rng(3).uniform(-1, 1, (8, 30 if "Airbag" in env_id else 3)).astype(np.float32)
    out = {}
    for backend in ("torch", "compiled"):
        venv = make_vec(env_id, num_envs=8, seed=2, backend=backend)
        venv.reset()
        obs, rewards, _, _ = venv.step(actions)
        out[backend] = (obs, rewards, venv.core.sol.status.clone())
    assert torch.equal(out["torch"][2], out["compiled"][2])
    assert bool((out["compiled"][2] == int(tc.Status.CONVERGED)).any())
    np.testing.assert_allclose(out["torch"][0], out["compiled"][0], atol=1e-4)
    np.testing.assert_allclose(out["torch"][1], out["compiled"][1], atol=1e-3)


def test_env_rejects_an_unknown_backend():
    with pytest.raises(ValueError, match=r"^backend must be one of \('auto', 'torch', 'compiled'\), got 'gpu'"):
        envs.reach.ReachCore(num_envs=1, backend="gpu")


def test_detour_goes_around_blocking_cylinders():
    """Episodes whose straight path is blocked by a cylinder (where the straight-line baseline
    pushes into it: 0 of 73 blocked held-out episodes, benchmarks/RESULTS.md): the detour reaches
    the goals."""
    kw = dict(obstacles=ObstacleSampling(min_count=1, max_count=1, p_block=1.0), max_episode_steps=60)
    core = envs.evaluation.make_core("TorchCont/Reach-v0", 4, **kw)
    res = envs.evaluation.run_episodes(core, envs.evaluation.Detour(), 5, "TorchCont/Reach-v0")
    assert res.blocked.all()
    assert res.success.all(), (res.success, res.final_distance_mm)


def test_detour_rejects_bad_margins():
    with pytest.raises(ValueError, match="margin"):
        envs.evaluation.Detour(margin_mm=50.0, influence_mm=40.0)


def test_env_step_retries_the_solves_that_ran_out_of_the_step_budget():
    """Without a user lm_config a step that hits the cheap step budget is solved again with the
    default solver; with a user lm_config the env keeps that config's outcome."""
    tight = tc.LMConfig(max_iterations=1, continuation=0)
    a = torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64)
    kw = dict(obstacles=ObstacleSampling(max_count=0))
    statuses = []
    for user in (None, tight):
        core = envs.evaluation.make_core("TorchCont/Reach-v0", 1, lm_config=user, **kw)
        core.step_config = tight  # the step budget: one LM iteration
        core.reset_envs(None, torch.Generator().manual_seed(0))
        statuses.append(int(core.step(a).status[0]))
    assert statuses == [int(tc.Status.CONVERGED), int(tc.Status.MAX_ITERATIONS)]
