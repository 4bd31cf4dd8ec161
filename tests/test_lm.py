"""The batched LM directly: per-sample state, isolation of failing samples, statuses."""

import dataclasses

import numpy as np
import pytest
import torch

import torchcont as tc
from tests.conftest import BACKENDS
from torchcont.solver.residuals import RodProblem, State


def _problem(B=4, n=8):
    robot = tc.Robot.paper()
    from torchcont.solver.inputs import robot_tensors, scaled_loads

    F_ref = torch.full((B,), robot.EI / 1e6 + 4.0, dtype=torch.float64)
    _, qb, g, D = robot_tensors(robot, torch.float64, torch.device("cpu"))
    gf, st = scaled_loads(robot, n, F_ref, g, D, torch.float64, "cpu")
    targets = torch.tensor(
        [[0.3, 0.0, -0.8], [-0.2, 0.35, -0.6], [0.0, -0.45, -0.75], [0.4, 0.4, -0.5]], dtype=torch.float64
    )
    prob = RodProblem("kkt", n, st, gf, target=targets[:B])
    state = State(qb.expand(B, n + 1, 4).clone(), torch.zeros(B, 3, dtype=torch.float64))
    return prob, state


def test_a_broken_sample_is_a_status_and_leaves_the_others_unchanged(backend):
    levenberg_marquardt = BACKENDS[backend].levenberg_marquardt
    prob, state = _problem()
    clean = levenberg_marquardt(prob, state, tc.LMConfig())
    broken = dataclasses.replace(prob, stiffness=prob.stiffness.clone())
    broken.stiffness[1] = float("nan")
    res = levenberg_marquardt(broken, state, tc.LMConfig())
    assert res.status[1] == tc.Status.DIVERGED
    keep = torch.tensor([0, 2, 3])
    assert (res.status[keep] == tc.Status.CONVERGED).all()
    # the compiled loop runs each sample alone; the torch loop's smaller active set may round differently
    atol = 0.0 if backend == "compiled" else 1e-12
    torch.testing.assert_close(res.state.q[keep], clean.state.q[keep], rtol=0, atol=atol)
    assert torch.equal(res.iterations[keep], clean.iterations[keep])
    assert torch.isfinite(res.state.q[keep]).all()


def test_inactive_samples_are_not_run_and_not_touched(backend):
    levenberg_marquardt = BACKENDS[backend].levenberg_marquardt
    prob, state = _problem()
    active = torch.tensor([True, False, True, False])
    res = levenberg_marquardt(prob, state, tc.LMConfig(), active=active)
    assert res.status.tolist()[1::2] == [tc.Status.NOT_RUN] * 2
    assert torch.equal(res.state.q[~active], state.q[~active]) and (res.iterations[~active] == 0).all()


def test_iteration_budget_gives_max_iterations(backend):
    levenberg_marquardt = BACKENDS[backend].levenberg_marquardt
    prob, state = _problem()
    res = levenberg_marquardt(prob, state, tc.LMConfig(max_iterations=2, stall_iterations=100))
    assert (res.status == tc.Status.MAX_ITERATIONS).all() and (res.iterations == 2).all()


def test_converged_samples_stop_iterating(backend):
    levenberg_marquardt = BACKENDS[backend].levenberg_marquardt
    prob, state = _problem()
    res = levenberg_marquardt(prob, state, tc.LMConfig())
    assert (res.status == tc.Status.CONVERGED).all()
    assert res.iterations.min() < res.iterations.max()  # each sample stopped on its own
    assert (res.residual <= tc.LMConfig().tolerance(torch.float64)).all()


def test_lmconfig_validation():
    with pytest.raises(ValueError, match="alpha must be in"):
        tc.LMConfig(alpha=1.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        tc.LMConfig().mu = 3.0


def test_lmconfig_bounds():
    for kw in (
        dict(beta=0.0),
        dict(w=1.0),
        dict(sigma_low=0.8, sigma_high=0.5),
        dict(mu_min=1.0, mu_max=0.5),
        dict(mu_warm=0.0),
    ):
        with pytest.raises(ValueError, match="LMConfig"):
            tc.LMConfig(**kw)


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(tol=float("inf")), "tol must be finite, got inf"),  # was: every sample CONVERGED in 0 iterations
        (dict(mu=float("inf")), "mu must be finite"),
        (dict(alpha=float("nan")), "alpha must be finite"),
        (dict(mu_max=float("inf")), "mu_max must be finite"),
        (dict(mu=1e13), "mu must be < mu_max"),  # was: every sample DIVERGED
        (dict(mu=1e12), "mu must be < mu_max"),
        (dict(mu_warm=1e13), "mu_warm must be < mu_max"),
        (dict(tol=0.0), "tol must be > 0 or None, got 0.0"),
        (dict(max_iterations=-1), "max_iterations must be ≥ 0, got -1"),
        (dict(stall_iterations=np.int64(0)), "stall_iterations must be ≥ 1, got 0"),
    ],
)
def test_lmconfig_rejects_non_finite_and_out_of_range_values(kw, msg):
    with pytest.raises(ValueError, match=f"^LMConfig: {msg}"):
        tc.LMConfig(**kw)


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(max_iterations=2.5), "max_iterations must be an integer, got 2.5"),
        (dict(max_iterations=5.0), "max_iterations must be an integer"),
        (dict(stall_iterations=1.5), "stall_iterations must be an integer"),
        (dict(continuation=2.5), "continuation must be an integer"),
        (dict(max_backtracks=True), "max_backtracks must be an integer, got True"),
        (dict(max_iterations="5"), "max_iterations must be an integer, got '5'"),
        (dict(max_iterations=None), "max_iterations must be an integer, got None"),
        (dict(marquardt="no"), "marquardt must be a bool, got 'no'"),
        (dict(marquardt=1), "marquardt must be a bool, got 1"),
        (dict(alpha=None), "alpha must be a real number, got None"),
        (dict(tol="1e-9"), "tol must be a real number or None"),
        (dict(mu=True), "mu must be a real number, got True"),
        (dict(contact=tc.LMConfig()), "contact must be a ContactConfig, got LMConfig"),
    ],
)
def test_lmconfig_rejects_wrong_types(kw, msg):
    with pytest.raises(TypeError, match=f"^LMConfig: {msg}"):
        tc.LMConfig(**kw)


def test_lmconfig_accepts_numpy_scalars_as_plain_python_values():
    cfg = tc.LMConfig(
        max_iterations=np.int64(7), beta=np.float32(0.5), mu=1, marquardt=np.bool_(False), tol=None, mu_warm=None
    )
    assert cfg.max_iterations == 7 and type(cfg.max_iterations) is int
    assert cfg.beta == 0.5 and type(cfg.beta) is float and type(cfg.mu) is float
    assert cfg.marquardt is False and cfg.tol is None and cfg.mu_warm is None
    assert tc.LMConfig.table1() == tc.LMConfig.table1()  # the presets still validate


def test_warm_damping_applies_to_solution_starts_only():
    cfg = tc.LMConfig()
    assert cfg.for_warm_start().mu == cfg.mu_warm and cfg.for_warm_start().alpha == cfg.alpha
    assert tc.LMConfig(mu_warm=None).for_warm_start().mu == cfg.mu
    assert tc.LMConfig.table1().mu_warm is None  # Table 1 has one μ⁽⁰⁾
    with pytest.raises(ValueError, match="stall_iterations"):
        tc.ContactConfig(frozen_stall_iterations=0)


def test_fused_line_search_of_small_batches_takes_the_same_steps(monkeypatch):
    """Small batches try the full step and β..β³ in one evaluation: the accepted steps, and so
    the iterations and the answer, are those of the sequential search."""
    import torchcont as tc
    from torchcont.solver import lm

    robot = tc.Robot.paper()
    P = torch.tensor([[300.0, 0.0, -800.0], [100.0, 200.0, -700.0], [-600.0, 100.0, -500.0]], dtype=torch.float64)
    monkeypatch.setattr(lm, "FUSED_SEARCH_BELOW", 32)
    fused = tc.solve(robot, P, init="straight", backend="torch")  # the batched line search is the torch loop's
    monkeypatch.setattr(lm, "FUSED_SEARCH_BELOW", 0)
    plain = tc.solve(robot, P, init="straight", backend="torch")
    assert bool(fused.converged.all()) and torch.equal(fused.iterations, plain.iterations)
    assert torch.allclose(fused.positions, plain.positions, atol=1e-9)
