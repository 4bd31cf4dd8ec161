"""The learned warm start (torchcont.warmstart): representation, checkpoints, and solves from it."""

import dataclasses
import json

import pytest
import torch

import torchcont as tc
from torchcont import warmstart as ws
from torchcont.data.sampling import chunk_generator, sample_targets
from torchcont.model import quaternion as quat
from torchcont.model import rod

torch.set_num_threads(1)
ROBOT = tc.Robot.paper()


def test_increments_and_compose_are_inverse(rq):
    q = rq(6, 10, seed=2, spread=0.6)
    q = torch.cat((torch.tensor(ROBOT.base_quaternion, dtype=torch.float64).expand(6, 1, 4), q[:, 1:]), dim=1)
    d = ws.increments(q)
    assert d.shape == (6, 10, 3)
    assert torch.allclose(ws.compose(q[0, 0], d), q, atol=1e-12)
    # sign-exact: a rotation by more than π between neighbours (q̄_{i−1} q_i with negative scalar) survives
    big = torch.tensor([[[0.0, 0.0, 1.9 * torch.pi]]], dtype=torch.float64)
    q2 = ws.compose(torch.tensor([1.0, 0, 0, 0], dtype=torch.float64), big)
    assert q2[0, 1, 0] < 0
    assert torch.allclose(ws.increments(q2), big, atol=1e-12)
    # Exp∘Log = id on unit quaternions
    u = quat.exp_map(torch.randn(50, 3, dtype=torch.float64))
    assert torch.allclose(quat.exp_map(ws.log_map(u)), u, atol=1e-12)


def test_prediction_is_unit_with_the_base_fixed():
    net = ws.WarmStart(ROBOT, 7, ws.WarmStartConfig(hidden=(16, 16)))
    P = sample_targets(ROBOT, 9, chunk_generator(0, 0))
    for dtype in (torch.float32, torch.float64):
        q = net.predict(P.to(dtype))
        assert q.shape == (9, 8, 4) and q.dtype == dtype
        assert torch.allclose(q.norm(dim=-1), torch.ones(9, 8, dtype=dtype), atol=1e-5)
        assert torch.allclose(q[:, 0], torch.tensor(ROBOT.base_quaternion, dtype=dtype).expand(9, 4))
    assert net.predict_tip_force(P).shape == (9, 3)
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        net.predict(P[:, :2])
    with pytest.raises(ValueError, match="n_elements"):
        ws.WarmStart(ROBOT, 0)


def test_save_load_round_trip_and_refusals(tmp_path):
    net = ws.WarmStart(ROBOT, 5, ws.WarmStartConfig(hidden=(8,)))
    path = tmp_path / "warmstart_test.pt"
    net.save(path, {"note": "test"})
    side = json.loads((tmp_path / "warmstart_test.pt.json").read_text())
    assert side["n_elements"] == 5 and side["note"] == "test" and side["robot"]["length"] == 1000.0
    back = ws.WarmStart.load(path, ROBOT, 5)
    P = sample_targets(ROBOT, 4, chunk_generator(1, 0))
    assert torch.equal(back.predict(P), net.predict(P))
    with pytest.raises(ValueError, match="n_elements=5, but n_elements=6"):
        ws.WarmStart.load(path, ROBOT, 6)
    stiff = dataclasses.replace(ROBOT, bending_stiffness=100.0)
    with pytest.raises(ValueError, match="another robot.*bending_stiffness"):
        ws.WarmStart.load(path, stiff, 5)
    with pytest.raises(FileNotFoundError):
        ws.WarmStart.load(tmp_path / "missing.pt", ROBOT, 5)
    torch.save({"state_dict": {}, "metadata": json.dumps({"format": "other"})}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a torchcont warm-start"):
        ws.WarmStart.load(tmp_path / "x.pt", ROBOT, 5)
    # the search by metadata finds this file for (robot, 5) and explains why not for others
    assert ws.find_checkpoint(ROBOT, 5, [tmp_path]) == path
    with pytest.raises(ValueError, match="no learned warm start"):
        ws.find_checkpoint(stiff, 5, [tmp_path])


def test_shipped_checkpoint_is_small_and_described():
    path = ws.default_checkpoint()
    assert path.is_file() and path.stat().st_size < 2e6
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    for key in (
        "torchcont_version",
        "torch_version",
        "robot",
        "n_elements",
        "solver",
        "training",
        "dataset",
        "metrics",
    ):
        assert key in meta, key
    assert meta["n_elements"] == 20 and len(meta["dataset"]["hash_sha256"]) == 64
    with pytest.raises(ValueError, match="no learned warm start"):
        ws.learned_init(ROBOT, torch.zeros(1, 3, dtype=torch.float64) + 100.0, 10)


def test_learned_start_needs_fewer_iterations_than_straight():
    P = sample_targets(ROBOT, 24, chunk_generator(424242, 0))
    q = ws.learned_init(ROBOT, P, 20)
    assert q.shape == (24, 21, 4) and q.dtype == torch.float64
    # the network alone already puts the tip near the target (held-out median ≈ 1 % L)
    tip = rod.positions(q, ROBOT.length / 20, torch.zeros(3, dtype=torch.float64))[:, -1]
    assert float((tip - P).norm(dim=1).median()) < 50.0
    warm = tc.solve(ROBOT, P, 20, init=q)
    cold = tc.solve(ROBOT, P, 20, init="straight")
    assert warm.converged.all()
    assert warm.tip_error.max() < 1e-6
    assert warm.iterations.double().mean() < 0.5 * cold.iterations.double().mean()


def test_a_bad_start_costs_iterations_not_correctness():
    P = sample_targets(ROBOT, 16, chunk_generator(5, 0))
    g = torch.Generator().manual_seed(0)
    q = torch.randn(16, 21, 4, generator=g, dtype=torch.float64)  # random, uncorrelated nodes
    sol = tc.solve(ROBOT, P, 20, init=q)
    ok = sol.converged
    assert set(sol.status.tolist()) <= {int(s) for s in tc.Status}
    # whatever converged is a correct answer: tip on the target, residual within tolerance
    assert (sol.tip_error[ok] < 1e-6).all()
    assert (sol.residual[ok] <= 1e-11).all()
    # and whatever did not converge says so (never a wrong "converged")
    assert ((sol.tip_error > 1e-6) <= ~ok).all()


def test_benchmark_script_quick(tmp_path, capsys):
    import sys
    from pathlib import Path

    from torchcont.data import generate

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import warmstart as bench

    generate(tmp_path, ROBOT, samples=64, n_elements=20, seed=1, chunk=64, progress=False)
    assert bench.main(["--dataset", str(tmp_path), "--quick"]) == 0
    out = capsys.readouterr().out
    assert "| straight (cold) |" in out and "learned MLP + chain prior (shape + tip force)" in out
    assert "previous solution along S paths" in out
    # the S path is continuous: equal steps of arc length
    p = bench.s_paths(2, 12, 0, 1000.0)
    d = (p[1:] - p[:-1]).norm(dim=-1)
    assert torch.allclose(d, d[0, 0].expand_as(d), rtol=1e-9)


def test_solve_with_init_learned_uses_the_shipped_network():
    import torchcont as tc

    robot = tc.Robot.paper()
    T = torch.tensor([[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0], [0.0, 0.0, -1500.0]], dtype=torch.float64)
    learned = tc.solve(robot, T, init="learned")
    straight = tc.solve(robot, T, init="straight")
    assert learned.status.tolist() == [0, 0, int(tc.Status.INFEASIBLE)]
    assert (learned.iterations[:2] < straight.iterations[:2]).all()
    assert float(learned.tip_error[:2].max()) < 1e-6
    # the network's start is near the answer: it gets the warm damping μ⁽⁰⁾ = mu_warm (measured on
    # 1024 workspace targets: 3.35 → 2.92 mean LM iterations)
    g = torch.Generator().manual_seed(3)
    d = torch.randn(64, 3, generator=g, dtype=torch.float64)
    d[:, 2] = -d[:, 2].abs()
    P = d / d.norm(dim=1, keepdim=True) * (400.0 + 500.0 * torch.rand(64, 1, generator=g, dtype=torch.float64))
    warm = tc.solve(robot, P, init="learned")
    plain = tc.solve(robot, P, init="learned", config=tc.LMConfig(mu_warm=None))
    assert warm.converged.all() and plain.converged.all()
    assert warm.iterations.sum() < plain.iterations.sum()
    with pytest.raises(ValueError):
        tc.solve(robot, T, n_elements=17, init="learned")  # no checkpoint for n = 17


def test_nearest_samples_respect_scenes_against_brute_force():
    g = torch.Generator().manual_seed(0)
    stored = torch.randn(50, 3, generator=g, dtype=torch.float64) * 300
    stored_scene = torch.randint(0, 3, (50,), generator=g)
    P = torch.randn(20, 3, generator=g, dtype=torch.float64) * 300
    scene = torch.randint(0, 3, (20,), generator=g)
    idx = ws.nearest_samples(stored, P, stored_scene, scene)
    for b in range(20):
        best = min((float((stored[i] - P[b]).norm()), i) for i in range(50) if stored_scene[i] == scene[b])[1]
        assert int(idx[b]) == best
    assert torch.equal(ws.nearest_samples(stored, P), torch.cdist(P, stored).argmin(1))
    with pytest.raises(ValueError, match="no stored sample has scene 7"):
        ws.nearest_samples(stored, P[:1], stored_scene, torch.tensor([7]))
    with pytest.raises(ValueError, match="both"):
        ws.nearest_samples(stored, P, stored_scene)


def test_solution_start_carries_shape_force_and_multipliers():
    P = torch.tensor([[300.0, 0.0, -800.0], [-200.0, 300.0, -700.0]], dtype=torch.float64)
    sol = tc.solve(ROBOT, P, 8)
    lam = torch.rand(2, 3, 16, dtype=torch.float64)
    st = ws.solution_start(ROBOT, sol.quaternions, sol.tip_force, lam)
    assert torch.allclose(st.positions, sol.positions, atol=1e-9)  # the shape's own forward kinematics
    assert torch.equal(st.contact_multipliers, lam) and st.contacts.shape == (2, 9, 3)
    assert (st.status == int(tc.Status.NOT_RUN)).all()
    again = tc.solve(ROBOT, P, 8, init=ws.solution_start(ROBOT, sol.quaternions, sol.tip_force))
    assert again.converged.all() and int(again.iterations.max()) <= 1  # started at the solution
    with pytest.raises(ValueError, match="contact_multipliers"):
        ws.solution_start(ROBOT, sol.quaternions, sol.tip_force, torch.zeros(2, 3, 5, dtype=torch.float64))


def test_benchmark_script_quick_with_obstacle_scenes(tmp_path, capsys):
    import sys
    from pathlib import Path

    from torchcont.data import ObstacleConfig, generate

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import warmstart as bench

    cfg = ObstacleConfig(max_count=2, min_count=1, scenes=2)
    generate(tmp_path, ROBOT, samples=24, n_elements=20, seed=1, chunk=24, progress=False, obstacles=cfg)
    assert bench.main(["--dataset", str(tmp_path), "--obstacles", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "## Warm starts with obstacles" in out and "| cold (default start + Table 2's loop) | held-out (8) |" in out
    assert "contact multipliers" in out and "previous solution along S paths (with contact multipliers)" in out


def test_checkpoint_folder_can_be_moved_with_an_environment_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    assert ws.checkpoint_dir() == tmp_path
    with pytest.raises(ValueError, match="TORCHCONT_CHECKPOINTS"):
        ws.find_checkpoint(tc.Robot.paper(), 20)
