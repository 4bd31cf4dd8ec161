"""The forward warm start (``WarmStartConfig(mode="forward")``): rest curvature → the shape of
``tc.equilibrium``, its checkpoint lookup, the shipped AirbagReach checkpoint and the training script."""

import dataclasses
import json
import sys
from pathlib import Path

import pytest
import torch
from torchcont.envs.airbag_reach import default_robot, forward_start, goal_bank, goal_lengths

import torchcont as tc
from torchcont import warmstart as ws
from torchcont.actuation import geometry as airbags
from torchcont.model import rod

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _rest(robot, B, n, seed=31):
    return airbags.rest_curvature(robot, goal_lengths(robot, B, seed), n)


def test_untrained_network_gives_its_rest_shape_prior_and_unit_quaternions():
    robot = default_robot()
    net = ws.WarmStart(robot, 10, ws.WarmStartConfig(hidden=(8,), mode="forward", prior="rest_shape"))
    w0 = _rest(robot, 3, 10)
    q, f, lam = net.predict(w0)
    assert q.shape == (3, 11, 4) and q.dtype == torch.float64 and f.abs().max() == 0 and lam.shape == (3, 0, 20)
    assert torch.allclose(q.norm(dim=-1), torch.ones(3, 11, dtype=torch.float64), atol=1e-6)
    # zero-initialised last layer: exactly the prior, δ_i = ω0_i·L/n (the shape without gravity)
    assert torch.allclose(ws.increments(q), w0 * robot.length / 10, atol=1e-5)
    assert net.config.input_features == ws.forward_input_features(10) and net.input_dim == 30


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(mode="sideways"), "mode must be"),
        (dict(mode="forward", prior="catenary"), "prior of a forward network"),
        (dict(mode="forward", obstacle_slots=2), "obstacle_slots must be 0"),
        (dict(prior="rest_shape"), "prior must be 'none' or 'catenary'"),
    ],
)
def test_config_refuses_what_a_forward_network_cannot_be(kw, match):
    with pytest.raises(ValueError, match=match):
        ws.WarmStartConfig(hidden=(8,), **kw)


def test_forward_inputs_are_checked():
    net = ws.WarmStart(default_robot(), 10, ws.WarmStartConfig(hidden=(8,), mode="forward"))
    with pytest.raises(ValueError, match=r"rest_curvature must have shape \(B, 10, 3\), got \(2, 3\)"):
        net.predict(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="obstacles must be None"):
        net.predict(torch.zeros(2, 10, 3), [tc.Cylinder((0.0, 0.0, -500.0), (0.0, 1.0, 0.0), 50.0, 300.0)])


def test_lookup_keeps_forward_and_inverse_checkpoints_apart(tmp_path):
    robot = tc.Robot.paper()
    fwd = ws.WarmStart(robot, 10, ws.WarmStartConfig(hidden=(8,), mode="forward", prior="rest_shape"))
    fwd.save(tmp_path / "warmstart_f.pt")
    assert ws.find_checkpoint(robot, 10, [tmp_path], mode="forward") == tmp_path / "warmstart_f.pt"
    # an inverse solve never picks a forward network of the same robot and n
    with pytest.raises(ValueError, match="is a forward network"):
        ws.find_checkpoint(robot, 10, [tmp_path])
    inv = ws.WarmStart(robot, 10, ws.WarmStartConfig(hidden=(8,)))
    inv.save(tmp_path / "warmstart_i.pt")
    assert ws.find_checkpoint(robot, 10, [tmp_path]) == tmp_path / "warmstart_i.pt"
    assert ws.find_checkpoint(robot, 10, [tmp_path], mode="forward") == tmp_path / "warmstart_f.pt"
    with pytest.raises(ValueError, match="no learned forward warm start.*train_warmstart.py"):
        ws.find_checkpoint(robot, 12, [tmp_path], mode="forward")
    back = ws.WarmStart.load(tmp_path / "warmstart_f.pt", robot, 10)
    assert back.config == fwd.config and ws.mode_of(back.metadata) == "forward"
    w0 = _rest(robot, 2, 10)
    assert torch.equal(back.predict(w0)[0], fwd.predict(w0)[0])


def test_shipped_airbag_checkpoint_starts_forward_solves_near_their_answer():
    robot, n = default_robot(), 20
    path = ws.find_checkpoint(robot, n, mode="forward")
    assert path.name == "warmstart_airbag_n20.pt" and path.stat().st_size < 2e6
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    for key in ("torchcont_version", "torch_version", "date", "robot", "solver", "training", "dataset", "metrics"):
        assert key in meta, key
    assert len(meta["dataset"]["hash_sha256"]) == 64
    w0 = _rest(robot, 64, n, seed=4242)  # not a seed of the training data
    q = ws.learned_forward_start(robot, w0, n)
    cold = tc.equilibrium(robot, rest_curvature=w0, n_elements=n)
    warm = tc.equilibrium(robot, rest_curvature=w0, n_elements=n, init=q)
    assert cold.converged.all() and warm.converged.all()
    assert (warm.positions - cold.positions).norm(dim=-1).max() < 1e-5  # the same answer
    # the network alone puts the tip within a few mm of the answer, and the solve needs < 1/2.5 the iterations
    tip = rod.positions(q, robot.length / n, torch.tensor(robot.base_position, dtype=torch.float64))[:, -1]
    assert float((tip - cold.tip).norm(dim=-1).median()) < 10.0
    assert warm.iterations.double().mean() < cold.iterations.double().mean() / 2.5


def test_airbag_env_goal_bank_uses_the_learned_start_when_one_matches():
    robot = default_robot()
    w0 = _rest(robot, 4, 20)
    assert forward_start(robot, w0) is not None
    other = dataclasses.replace(robot, bending_stiffness=2e6)
    assert forward_start(other, airbags.rest_curvature(other, goal_lengths(other, 4, 31), 20)) is None
    sol, lengths = goal_bank(robot, 20, size=32, seed=77)
    rest = airbags.rest_curvature(robot, lengths.reshape(-1, robot.n_sections, 3), 20)
    cold = tc.equilibrium(robot, rest_curvature=rest, n_elements=20)
    assert (sol.positions - cold.positions).norm(dim=-1).max() < 1e-5
    assert sol.iterations.double().mean() < cold.iterations.double().mean() / 2.5


def test_training_script_forward_mode_writes_a_loadable_checkpoint(tmp_path):
    sys.path.insert(0, str(ROOT / "train"))
    import train_warmstart

    out = tmp_path / "warmstart_tiny.pt"
    data = {"samples": 64, "seed": 3, "max_bend": [0.2, 0.8], "drift": [0.0, 0.3], "chunk": 32}
    args = ["--config", str(ROOT / "train" / "warmstart_airbag_forward.json"), "--set", f"data={json.dumps(data)}"]
    args += ["--set", "epochs=1", "--set", "hidden=[16]", "--set", f"out={out}", "--set", f"log_dir={tmp_path}"]
    assert train_warmstart.main(args) == 0
    net = ws.WarmStart.load(out, default_robot(), 20)
    meta = net.metadata
    assert net.config.mode == "forward" and meta["dataset"]["samples"] == 64 and meta["formulation"] == "forward"
    assert (tmp_path / "loss.csv").read_text().count("\n") == 2


def test_benchmark_airbag_quick(capsys):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import warmstart as bench

    assert bench.main(["--airbag", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "| straight (default) |" in out and "| learned (`warmstart_airbag_n20.pt`) |" in out


def test_equilibrium_init_learned_uses_the_forward_network():
    robot = default_robot()
    w0 = torch.zeros(4, 20, 3, dtype=torch.float64)
    w0[:, :, 0] = torch.linspace(0.0, 0.004, 4, dtype=torch.float64)[:, None]
    learned = tc.equilibrium(robot, rest_curvature=w0, n_elements=20, init="learned")
    by_hand = tc.equilibrium(robot, rest_curvature=w0, n_elements=20, init=ws.learned_forward_start(robot, w0, 20))
    straight = tc.equilibrium(robot, rest_curvature=w0, n_elements=20)
    assert learned.converged.all() and torch.equal(learned.iterations, by_hand.iterations)
    assert int(learned.iterations.sum()) < int(straight.iterations.sum())
    assert torch.allclose(learned.positions, straight.positions, atol=1e-6)
    with pytest.raises(ValueError):
        tc.equilibrium(tc.Robot.paper(), rest_curvature=w0, n_elements=20, init="learned")  # no paper network
