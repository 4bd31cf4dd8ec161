"""Gymnasium conventions of torchcont.envs (issue 25): the time limit is gymnasium's TimeLimit from
the registered spec, the package installs as torchcont.envs, the Reach reward's contact penalty has
its sign, and a policy's metadata cannot make the loader unpickle a file outside its directory."""

import doctest
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

import torchcont.envs as envs  # noqa: E402
from torchcont.envs import evaluation  # noqa: E402
from torchcont.envs._core import ObstacleSampling, RewardWeights  # noqa: E402

from torchcont.cli import main  # noqa: E402

torch.set_num_threads(1)
FAST = dict(n_elements=10, obstacles=envs.NO_OBSTACLES)


def steps_until_done(env, limit: int) -> tuple[int, bool, bool]:
    env.reset(seed=0)
    for k in range(1, limit + 1):
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))  # the tip stays
        if terminated or truncated:
            return k, terminated, truncated
    return limit, False, False


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_the_registered_spec_carries_the_time_limit(env_id):
    spec = gym.spec(env_id)
    assert spec.max_episode_steps == envs.MAX_EPISODE_STEPS == 100
    assert spec.entry_point.startswith("torchcont.envs.")
    env = gym.make(env_id, obstacles=envs.NO_OBSTACLES)
    assert isinstance(env, gym.wrappers.TimeLimit) and env.spec.max_episode_steps == 100


def test_make_with_max_episode_steps_allows_that_many_steps():
    """gym.make(..., max_episode_steps=300) must give 300 steps (it used to end at 100 inside the env)."""
    env = gym.make("TorchCont/Reach-v0", max_episode_steps=300, **FAST)
    assert steps_until_done(env, 400) == (300, False, True)
    assert steps_until_done(gym.make("TorchCont/Reach-v0", **FAST), 400) == (100, False, True)
    assert steps_until_done(gym.make("TorchCont/Reach-v0", max_episode_steps=5, **FAST), 400) == (5, False, True)
    # the env itself never truncates; the batched cores keep their own limit (the VecEnv has no TimeLimit)
    assert steps_until_done(gym.make("TorchCont/Reach-v0", max_episode_steps=-1, **FAST), 120) == (120, False, False)
    core = envs.reach.ReachCore(num_envs=1, n_elements=10, max_episode_steps=3, obstacles=envs.NO_OBSTACLES)
    core.reset_envs(None, torch.Generator().manual_seed(0))
    assert [bool(core.step(torch.zeros(1, 3)).truncated[0]) for _ in range(3)] == [False, False, True]


def test_the_single_env_takes_no_time_limit_argument():
    with pytest.raises(TypeError, match="gym.make\\(id, max_episode_steps=N\\)"):
        envs.ReachEnv(max_episode_steps=50, **FAST)


def test_the_installed_package_is_torchcont_envs_only(tmp_path):
    """From outside the checkout: torchcont.envs imports and makes the env; no top-level envs package."""
    code = (
        "import importlib.util, gymnasium as gym, torchcont.envs\n"
        "env = gym.make('TorchCont/Reach-v0', n_elements=10, obstacles=torchcont.envs.NO_OBSTACLES)\n"
        "print(env.reset(seed=0)[0].shape, importlib.util.find_spec('envs'), torchcont.envs.__name__)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["(58,)", "None", "torchcont.envs"]


@pytest.mark.parametrize("module", ["reach", "airbag_reach", "vec"])
def test_docstring_examples(module):
    """The envs' doctests, run under the installed name (pytest would import the folder as 'envs')."""
    import importlib

    mod = importlib.import_module(f"torchcont.envs.{module}")
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def _contact_core(weights: RewardWeights):
    """Reach with a horizontal cylinder 5 mm into the backbone's middle: the next step presses on it."""
    core = envs.reach.ReachCore(
        num_envs=1, n_elements=10, obstacles=ObstacleSampling(max_count=1, min_count=1), rewards=weights
    )
    core.reset_envs(None, torch.Generator().manual_seed(2))
    f64 = dict(dtype=torch.float64)
    mid = core.sol.positions[0, 5]
    core.obs_point[0, 0] = mid + torch.tensor([20.0 + 0.5 * core.robot.diameter - 5.0, 0.0, 0.0], **f64)
    core.obs_direction[0, 0] = torch.tensor([0.0, 1.0, 0.0], **f64)
    core.obs_radius[0, 0], core.obs_length[0, 0] = 20.0, 200.0
    core.obs_mask[:] = True
    return core


def test_the_contact_penalty_lowers_the_reward():
    """The same step with contact weight 0.1 and 0: the reward differs by exactly −0.1·Σ|f_contact|,
    at a non-zero contact force (the older reward test ran at zero force, so a flipped sign survived)."""
    a = torch.tensor([[0.3, 0.0, 0.0]], dtype=torch.float64)
    with_penalty = _contact_core(RewardWeights(contact=0.1)).step(a)
    without = _contact_core(RewardWeights(contact=0.0)).step(a)
    assert int(with_penalty.status[0]) == 0 and not bool(with_penalty.failed[0])
    force = float(with_penalty.contact_force[0])
    assert force > 0.1  # N: the backbone really presses on the cylinder
    assert float(with_penalty.contact_force[0]) == pytest.approx(float(without.contact_force[0]), abs=1e-12)
    diff = float(with_penalty.reward[0] - without.reward[0])
    assert diff == pytest.approx(-0.1 * force, rel=1e-9) and diff < 0


# -- rl evaluate: the policy's own directory only ------------------------------------------------


def _fake_policy(folder: Path, norm) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "model.zip").write_bytes(b"PK\x05\x06" + b"\0" * 18)  # an empty zip: never loaded here
    (folder / "model.json").write_text(json.dumps({"config": {"algo": "ppo"}, "vecnormalize": norm}))
    return folder / "model.zip"


class _Boom:
    def __reduce__(self):
        return (Path.touch, (Path(os.environ["TC_PWNED"]),))


@pytest.mark.parametrize("norm", ["../evil.pkl", "/tmp/evil.pkl", "sub/evil.pkl", "..", 5, "link.pkl"])
def test_vecnormalize_outside_the_policy_directory_is_refused(tmp_path, capsys, monkeypatch, norm):
    import pickle

    pwned = tmp_path / "pwned"
    monkeypatch.setenv("TC_PWNED", str(pwned))
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps(_Boom()))
    model = _fake_policy(tmp_path / "policy", norm)
    (tmp_path / "policy" / "link.pkl").symlink_to(tmp_path / "evil.pkl")
    with pytest.raises(ValueError, match="vecnormalize"):
        evaluation.vecnormalize_path(model, evaluation.read_metadata(model))
    assert main(["rl", "evaluate", "--policy", str(model), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchcont: error:") and "vecnormalize" in err and err.count("\n") == 1
    assert not pwned.exists()


def test_vecnormalize_in_the_policy_directory_is_found(tmp_path):
    model = _fake_policy(tmp_path, "vecnormalize.pkl")
    (tmp_path / "vecnormalize.pkl").write_bytes(b"")
    assert evaluation.vecnormalize_path(model, evaluation.read_metadata(model)) == tmp_path / "vecnormalize.pkl"
    assert evaluation.vecnormalize_path(model, {}) is None


@pytest.mark.parametrize(
    "meta, message",
    [("[" * 5000 + "]" * 5000, "nested more than 64"), ("{", "not valid JSON"), ("[1]", "must be a JSON object")],
)
def test_hostile_policy_metadata_is_one_line(tmp_path, capsys, meta, message):
    model = _fake_policy(tmp_path, None)
    (tmp_path / "model.json").write_text(meta)
    assert main(["rl", "evaluate", "--policy", str(model), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_a_damaged_policy_zip_is_one_line(tmp_path, capsys):
    model = _fake_policy(tmp_path, None)
    assert main(["rl", "evaluate", "--policy", str(model), "--episodes", "1", "--no-progress"]) == 2
    assert "cannot load the PPO policy" in capsys.readouterr().err


def test_rl_evaluate_shows_progress(tmp_path, capsys):
    argv = ["rl", "evaluate", "--policy", "straight-line", "--episodes", "2", "--max-steps", "3"]
    argv += ["--out", str(tmp_path)]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "evaluating straight-line on TorchCont/Reach-v0: 2 episodes each" in err
    assert "episode" in err  # the tqdm bar
