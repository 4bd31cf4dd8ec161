"""Public API: input validation, per-sample statuses, batching, dtypes, formulations."""

import dataclasses
import sys

import numpy as np
import pytest
import torch

import torchcont as tc

ROBOT = tc.Robot.paper()
GOOD = [[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0], [0.0, -450.0, -750.0]]


def test_solution_fields_and_shapes(backend):
    sol = tc.solve(ROBOT, GOOD, n_elements=12, backend=backend)
    B, n = 3, 12
    assert sol.positions.shape == (B, n + 1, 3)
    assert sol.quaternions.shape == (B, n + 1, 4)
    assert sol.tip_force.shape == (B, 3)
    assert sol.contact_forces.shape == (B, n + 1, 3) and not sol.contact_forces.any()
    assert sol.status.shape == sol.iterations.shape == sol.residual.shape == (B,)
    assert (sol.status == tc.Status.CONVERGED).all()
    assert torch.allclose(sol.quaternions.norm(dim=-1), torch.ones(B, n + 1, dtype=torch.float64))
    assert torch.allclose(sol.positions[:, 0], torch.zeros(B, 3, dtype=torch.float64))
    assert torch.allclose(sol.tip, torch.tensor(GOOD, dtype=torch.float64), atol=1e-6)


def test_infeasible_target_is_a_status_and_leaves_neighbours_unchanged(backend):
    targets = torch.tensor([GOOD[0], [0.0, 0.0, -1500.0], GOOD[1], [2000.0, 0.0, 0.0]], dtype=torch.float64)
    sol = tc.solve(ROBOT, targets, backend=backend)
    assert sol.status.tolist() == [tc.Status.CONVERGED, tc.Status.INFEASIBLE, tc.Status.CONVERGED, tc.Status.INFEASIBLE]
    for field in ("positions", "quaternions", "tip_force", "residual", "tip_error"):
        assert torch.isfinite(getattr(sol, field)).all(), field
    alone = tc.solve(ROBOT, targets[[0, 2]], backend=backend)
    assert torch.allclose(sol.positions[[0, 2]], alone.positions, atol=1e-10)
    assert torch.equal(sol.iterations[[0, 2]], alone.iterations)


def test_batch_results_equal_single_solves(backend):
    batch = tc.solve(ROBOT, GOOD, backend=backend)
    for i, t in enumerate(GOOD):
        one = tc.solve(ROBOT, [t], backend=backend)
        assert torch.allclose(one.positions[0], batch.positions[i], atol=1e-9)


def test_float32_follows_the_input_dtype(backend):
    sol = tc.solve(ROBOT, torch.tensor(GOOD, dtype=torch.float32), backend=backend)
    assert sol.positions.dtype == torch.float32
    assert sol.converged.all()
    assert sol.tip_error.max() < 0.05  # mm, float32 tolerance


def test_warm_start_from_a_solution_needs_no_iterations(backend):
    sol = tc.solve(ROBOT, GOOD, backend=backend)
    again = tc.solve(ROBOT, GOOD, init=sol, backend=backend)
    assert again.converged.all() and (again.iterations == 0).all()
    near = tc.solve(ROBOT, torch.tensor(GOOD, dtype=torch.float64) + 5.0, init=sol, backend=backend)
    cold = tc.solve(ROBOT, torch.tensor(GOOD, dtype=torch.float64) + 5.0, init="straight", backend=backend)
    assert near.converged.all() and (near.iterations < cold.iterations).all()


def test_warm_start_damping_converges_a_path_step_faster(backend):
    """30 mm steps from converged neighbours: with μ⁽⁰⁾ = mu_warm the heavy robot's soft twist
    and bending directions are not damped for iterations on end (measured 6.5 → 4.1 mean
    iterations on 1024 such steps); both settings give the same equilibrium."""
    g = torch.Generator().manual_seed(5)
    P = torch.tensor(GOOD, dtype=torch.float64)
    d = torch.randn(P.shape, generator=g, dtype=torch.float64)
    P1 = P + 30.0 * d / d.norm(dim=1, keepdim=True)
    prev = tc.solve(ROBOT, P, backend=backend)
    warm = tc.solve(ROBOT, P1, init=prev, backend=backend)
    plain = tc.solve(ROBOT, P1, init=prev, config=tc.LMConfig(mu_warm=None), backend=backend)
    assert warm.converged.all() and plain.converged.all()
    assert warm.iterations.sum() < plain.iterations.sum()
    assert (warm.positions - plain.positions).abs().max() < 1e-6  # mm


def test_paper_formulation_is_overdetermined():
    kkt = tc.solve(ROBOT, GOOD[:1], n_elements=10)
    paper = tc.solve(ROBOT, GOOD[:1], n_elements=10, formulation="paper", config=tc.LMConfig(max_iterations=200))
    assert paper.formulation == "paper"
    assert torch.isfinite(paper.positions).all()
    # Eq. 33 has no tip force: its least-squares solution cannot put the tip on the target
    assert paper.tip_error.item() > 1.0 > 1e3 * kkt.tip_error.item()
    assert paper.residual.item() > 1e3 * kkt.residual.item()
    assert torch.equal(paper.tip_force, torch.zeros_like(paper.tip_force))


def test_table1_config_runs_the_paper_settings(backend):
    cfg = tc.LMConfig.table1()
    assert (cfg.alpha, cfg.beta, cfg.mu, cfg.w, cfg.sigma_low, cfg.sigma_high) == (0.4, 0.55, 0.1, 2.0, 0.45, 0.75)
    # GJ in the paper's ratio to EI: with the paper's GJ (EI/GJ ≈ 1,090) the n = 20 answer is a
    # saddle of the discrete energy (a zig-zag twist, docs/model.md "Stability"), UNSTABLE
    stiff = dataclasses.replace(ROBOT, weight_per_length=0.0, bending_stiffness=1e4, torsional_stiffness=7750.0)
    assert tc.solve(stiff, [[300.0, 0.0, -900.0]], config=cfg, backend=backend).converged.all()
    # On the heavy paper robot Table 1 as printed, from the straight shape, ends in a local minimum
    # of ½‖f‖² for this target (measured; the defaults converge): a clean status, finite fields.
    sol = tc.solve(ROBOT, GOOD[:1], config=cfg, init="straight", backend=backend)
    assert sol.status.item() in (tc.Status.DIVERGED, tc.Status.MAX_ITERATIONS)
    assert torch.isfinite(sol.positions).all() and sol.tip_error.item() > 1e-3


def test_rest_curvature_bends_the_forward_model(backend):
    robot = dataclasses.replace(ROBOT, weight_per_length=0.0)
    kappa = np.zeros((20, 3))
    kappa[:, 0] = 1e-3  # uniform bending about the body x axis, 1/mm
    sol = tc.equilibrium(robot, rest_curvature=kappa, backend=backend)
    assert sol.converged.all()
    # weightless and unloaded: the shape is the rest shape
    assert torch.allclose(sol.curvature[0, :, 0], torch.full((20,), 1e-3, dtype=torch.float64), rtol=1e-9)


@pytest.mark.parametrize(
    "targets, exc, msg",
    [
        ([[1.0, 2.0]], ValueError, r"targets must have shape \(B, 3\), got \(1, 2\)"),
        (torch.zeros(2, 3, 1), ValueError, r"targets must have shape \(B, 3\)"),
        ([[float("nan"), 0.0, -500.0]], ValueError, "finite"),
        ([[float("inf"), 0.0, -500.0]], ValueError, "finite"),
        (torch.zeros(2, 3, dtype=torch.int64), TypeError, "floating-point"),
        (torch.zeros(0, 3, dtype=torch.float64), ValueError, "at least one row"),
        ("abc", TypeError, "targets must hold numbers, got str"),
    ],
)
def test_bad_targets_raise_clear_errors(targets, exc, msg):
    with pytest.raises(exc, match=msg):
        tc.solve(ROBOT, targets)


def test_other_bad_arguments():
    with pytest.raises(ValueError, match="n_elements must be an integer ≥ 1, got 0"):
        tc.solve(ROBOT, GOOD, n_elements=0)
    with pytest.raises(ValueError, match="n_elements"):
        tc.solve(ROBOT, GOOD, n_elements=2.5)
    with pytest.raises(TypeError, match="robot must be a torchcont.Robot"):
        tc.solve("paper", GOOD)
    with pytest.raises(ValueError, match="formulation must be 'kkt' or 'paper'"):
        tc.solve(ROBOT, GOOD, formulation="cosserat")
    with pytest.raises(TypeError, match="config must be a torchcont.LMConfig"):
        tc.solve(ROBOT, GOOD, config={"mu": 1})
    with pytest.raises(TypeError, match="init has dtype torch.float32 but the other inputs are torch.float64"):
        tc.solve(ROBOT, torch.tensor(GOOD, dtype=torch.float64), init=torch.ones(3, 21, 4, dtype=torch.float32))
    with pytest.raises(ValueError, match=r"init must have shape \(B, 21, 4\)"):
        tc.solve(ROBOT, GOOD, init=torch.ones(3, 20, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="init must be one of"):
        tc.solve(ROBOT, GOOD, init="neural")
    with pytest.raises(TypeError, match=r"obstacles\[0\] must be a torchcont.Cylinder"):
        tc.solve(ROBOT, GOOD, obstacles=[object()])
    with pytest.raises(ValueError, match="tip_force must have shape"):
        tc.equilibrium(ROBOT, tip_force=[1.0, 2.0])
    with pytest.raises(ValueError, match="incompatible batch sizes"):
        tc.equilibrium(
            ROBOT, tip_force=torch.zeros(2, 3, dtype=torch.float64), tip_moment=torch.zeros(3, 3, dtype=torch.float64)
        )
    with pytest.raises(ValueError, match=r"rest_curvature must have shape \(B, 20, 3\)"):
        tc.equilibrium(ROBOT, rest_curvature=np.zeros((19, 3)))


@pytest.mark.parametrize(
    "kw, msg",
    [
        (
            dict(tip_force=torch.zeros(0, 3, dtype=torch.float64)),
            r"tip_force must have at least one row, got shape \(0, 3\)",
        ),
        (dict(tip_moment=np.zeros((0, 3))), "tip_moment must have at least one row"),
        (
            dict(n_elements=4, rest_curvature=torch.zeros(0, 4, 3, dtype=torch.float64)),
            "rest_curvature must have at least",
        ),
        (
            dict(
                tip_force=torch.zeros(1, 3, dtype=torch.float64),
                obstacles=tc.Cylinders.from_tensors(
                    *(torch.ones(0, 1, *t, dtype=torch.float64) for t in ((3,), (3,), ()))
                ),
            ),
            "obstacles must have at least one sample",
        ),
    ],
)
def test_equilibrium_rejects_an_empty_load_batch(kw, msg):
    """As solve does for targets (was: RuntimeError 'cannot reshape tensor of 0 elements')."""
    with pytest.raises(ValueError, match=msg):
        tc.equilibrium(ROBOT, **kw)


def test_chunked_cpu_batches_equal_one_batch():
    targets = torch.tensor(GOOD * 3, dtype=torch.float64)
    init = tc.solve(ROBOT, targets, n_elements=10)
    whole = tc.solve(ROBOT, targets + 3.0, n_elements=10, init=init, cpu_chunk=0)
    S = sys.modules["torchcont.solver.api"]

    parts = []
    orig = S.Solution.cat
    S.Solution.cat = staticmethod(lambda ps: parts.extend(ps) or orig(ps))
    try:
        # 9 samples in chunks of ≥ 1024 are one chunk: nothing is split
        one = tc.solve(ROBOT, targets + 3.0, n_elements=10, init=init, cpu_chunk=40)
        assert not parts
        big = torch.cat([targets + 3.0] * 120)  # 1080 samples, n = 10: two chunks (1024 + 56)
        split = tc.solve(ROBOT, big, n_elements=10, cpu_chunk=1)
        assert [len(p) for p in parts] == [1024, 56]
    finally:
        S.Solution.cat = orig
    for field in ("positions", "tip_force", "status", "iterations"):
        assert torch.allclose(getattr(one, field).double(), getattr(whole, field).double(), atol=1e-10), field
    ref = tc.solve(ROBOT, big, n_elements=10, cpu_chunk=0)
    assert torch.allclose(split.positions, ref.positions, atol=1e-9) and len(split) == 1080


@pytest.mark.parametrize(
    "kw, exc, msg",
    [
        (dict(backend="gpu"), ValueError, r"^backend must be one of \('auto', 'torch', 'compiled'\), got 'gpu'"),
        (dict(backend="compiled", n_elements=1), ValueError, "^backend='compiled' runs on the CPU, n_elements ≥ 2"),
        (dict(backend="compiled", formulation="paper"), ValueError, "formulation 'paper'"),
        (dict(cpu_chunk=-1), ValueError, "^cpu_chunk must be ≥ 0, got -1"),
        (dict(cpu_chunk=1.5), TypeError, "^cpu_chunk must be an integer, got 1.5"),
    ],
)
def test_backend_and_chunk_keywords_are_checked(kw, exc, msg):
    with pytest.raises(exc, match=msg):
        tc.solve(ROBOT, GOOD, **kw)


def test_equilibrium_with_a_tip_moment_is_not_compiled():
    with pytest.raises(ValueError, match="^backend='compiled' .*, a tip moment"):
        tc.equilibrium(ROBOT, tip_moment=[0.0, 1.0, 0.0], backend="compiled")
    assert tc.equilibrium(ROBOT, tip_moment=[0.0, 1.0, 0.0]).converged.all()  # auto: the torch loop


def test_model_dispatches_to_the_baselines():
    T = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64)
    sol = tc.solve(ROBOT, T, model="pcc")
    assert sol.formulation == "pcc" and bool(sol.converged.all()) and float(sol.tip_error.max()) < 1e-6
    with pytest.raises(ValueError, match="model must be one of"):
        tc.solve(ROBOT, T, model="fem")
    with pytest.raises(ValueError, match="does not take obstacles"):
        tc.solve(ROBOT, T, model="pcc", obstacles=[tc.Cylinder.preset("paper-e3.1")])
    with pytest.raises(ValueError, match="does not take backend"):
        tc.solve(ROBOT, T, model="cosserat", backend="torch")


def test_solutions_are_ordinary_tensors_that_autograd_and_in_place_updates_accept():
    """The solver runs in torch.inference_mode (solver.api._without_autograd); what it returns, and the
    constants it caches on first use, are ordinary tensors."""
    from torchcont.model import rod
    from torchcont.solver import banded

    rod._CACHE.clear()
    rod._TCACHE.clear()
    banded._DENSE_INDEX.clear()
    cyl = tc.Cylinder.preset("paper-e3.1")
    sol = tc.solve(ROBOT, GOOD, n_elements=12, obstacles=[cyl])  # builds the caches inside the solve
    eq = tc.equilibrium(ROBOT, tip_force=[[0.0, 0.0, -0.1]], n_elements=12)
    for s in (sol, eq):
        for f in dataclasses.fields(s):
            v = getattr(s, f.name)
            assert not (isinstance(v, torch.Tensor) and v.is_inference()), f.name
    sol.positions[0, 0] += 0.0  # in place: an inference tensor would raise here
    caches = [*rod._CACHE.values(), *rod._TCACHE.values(), *banded._DENSE_INDEX.values()]
    flat = [t for c in caches for t in (c.values() if isinstance(c, dict) else c)]
    flat = [x for t in flat for x in (t if isinstance(t, tuple) else (t,))]
    assert flat and not any(t.is_inference() for t in flat)
    q = sol.quaternions.clone().requires_grad_(True)
    E = rod.elastic_energy(q, ROBOT.length / 12, torch.tensor([ROBOT.EI, ROBOT.EI, ROBOT.GJ], dtype=torch.float64))
    (g,) = torch.autograd.grad(E.sum(), q)
    assert torch.isfinite(g).all()
    with torch.inference_mode():  # a caller already in inference mode gets the solver's tensors
        assert tc.solve(ROBOT, GOOD[:1], n_elements=12).positions.is_inference()


def _hessian_eigenvalues(robot, sol):
    """Eigenvalues of the energy's Hessian in the chart at the solution, by autograd of the rod's
    elastic energy and the loads' potential (independent of the solver's Jacobian)."""
    from torchcont.model import quaternion as quat
    from torchcont.model import rod

    q0 = sol.quaternions[0]
    n = q0.shape[0] - 1
    l = robot.length / n  # noqa: E741
    stiff = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=q0.dtype)
    m = torch.full((n,), robot.weight_per_length * l, dtype=q0.dtype)
    m[-1] *= 0.5
    nodal = m[:, None] * torch.tensor(robot.gravity, dtype=q0.dtype)
    nodal[-1] += sol.tip_force[0]
    distal = nodal.flip(0).cumsum(0).flip(0)

    def energy(delta):
        q = torch.cat((q0[:1], quat.multiply(q0[1:], quat.exp_map(delta.reshape(n, 3)))))[None]
        a, b = q[:, :-1], q[:, 1:]
        d = l / 6 * (quat.tangent(a) + 4 * quat.tangent(0.5 * (a + b)) + quat.tangent(b))
        w = rod.curvature(q, l)
        return 0.5 * l * (w * w * stiff).sum() - (distal * d[0]).sum()

    H = torch.autograd.functional.hessian(energy, torch.zeros(3 * n, dtype=q0.dtype))
    return torch.linalg.eigvalsh(0.5 * (H + H.T))


@pytest.mark.parametrize(
    "robot, force",
    [
        (tc.Robot(weight_per_length=0.0, base_quaternion=(1, 0, 0, 0)), (0.0, 0.0, -10.0)),  # a column, compressed
        (tc.Robot.paper(), (0.0, 0.0, 5.0)),  # the hanging robot pushed up by more than its weight
    ],
)
def test_equilibrium_leaves_the_unstable_straight_shape(robot, force, backend):
    """Under a compressive axial tip force the straight rod is an equilibrium (zero gradient) but
    no minimum; the forward model must return a stable one: a lower energy, a Hessian with no
    negative eigenvalue."""
    sol = tc.equilibrium(robot, tip_force=[force], n_elements=12, backend=backend)
    assert bool(sol.converged.all())
    axis = torch.tensor(force, dtype=torch.float64) / torch.tensor(force).norm()
    straight_tip = torch.tensor(robot.base_position, dtype=torch.float64) - robot.length * axis  # against the force
    assert float((sol.tip[0] - straight_tip).norm()) > 0.5 * robot.length  # it folded over
    ev = _hessian_eigenvalues(robot, sol)
    assert float(ev[0]) > -1e-9 * float(ev.abs().max()), ev[:3]
