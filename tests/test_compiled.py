"""The compiled backend (torchcont.compiled) against the torch code it replaces."""

import dataclasses
import pathlib

import numpy as np
import pytest
import torch
from numba import njit, prange

import torchcont as tc
from torchcont.compiled import bridge
from torchcont.compiled.assembly import displacements
from torchcont.compiled.geometry import signed_distance_point
from torchcont.compiled.steps import (
    bordered_scratch,
    bordered_step,
    complex_scratch,
    complex_step,
    positive_definite_batch,
)
from torchcont.model import initial, rod
from torchcont.model.obstacles import Cylinders, closest_on_segments, signed_distance
from torchcont.solver import backends, banded
from torchcont.solver import contact as contact_module
from torchcont.solver import lm as LM
from torchcont.solver.config import LMConfig
from torchcont.solver.residuals import RodProblem, State
from torchcont.solver.status import Status

# ---------------------------------------------------------------------------------------------
# Batch wrappers of the per-sample kernels, for the comparisons below (the library calls the
# kernels only inside its loops)
# ---------------------------------------------------------------------------------------------


@njit(parallel=True, cache=True)
def bordered_batch(Jd, Ju, Jt, Jc, cslope, inv_rho, Fn, Ft, lam, marquardt, dx, dy, gx, gy, failed):
    n, m = Jc.shape[1], Jc.shape[2]
    for b in prange(Fn.shape[0]):
        sc = bordered_scratch(n, m, dy.shape[1] - m)
        ok = bordered_step(
            Jd[b],
            Ju[b],
            Jt[b],
            Jc[b],
            cslope[b],
            inv_rho[b],
            Fn[b],
            Ft[b],
            lam[b],
            marquardt,
            sc,
            dx[b],
            dy[b],
            gx[b],
            gy[b],
        )
        failed[b] = not ok


@njit(parallel=True, cache=True)
def step_batch(Jd, Ju, Jt, Fn, Ft, lam, dx, dy, failed):
    n = Fn.shape[1]
    for b in prange(Fn.shape[0]):
        YU, YR, A, L, inv, M = complex_scratch(n)
        ok = complex_step(Jd[b], Ju[b], Jt[b], Fn[b], Ft[b], lam[b], YU, YR, A, L, inv, M, dx[b], dy[b])
        if not ok:  # the normal equations, as banded.symmetric_lm_step
            g1, g2 = np.empty((n, 3)), np.empty(3)
            ok = bordered_step(
                Jd[b], Ju[b], Jt[b], np.zeros((n, 0, 3)), np.zeros(0), 1.0, Fn[b], Ft[b], lam[b], False,
                bordered_scratch(n, 0, 3), dx[b], dy[b], g1, g2,
            )  # fmt: skip
        failed[b] = not ok


@njit(parallel=True, cache=True)
def signed_distance_batch(point, direction, radius, half, rounding, mask, x, phi, normal):
    """obstacles.signed_distance for every (sample, cylinder, point), same formulas."""
    B, K = radius.shape
    N = x.shape[1]
    for bk in prange(B * K):
        bb = bk // K
        k = bk % K
        for j in range(N):
            phi[bb, k, j] = signed_distance_point(
                point[bb, k], direction[bb, k], radius[bb, k], half[bb, k], rounding[bb, k], mask[bb, k], x[bb, j],
                normal[bb, k, j],
            )  # fmt: skip


@njit(parallel=True, cache=True)
def displacements_batch(q, lr, d):
    """rod.element_displacements for every sample."""
    for b in prange(q.shape[0]):
        displacements(q[b], lr, d[b])


def symmetric_step(Jd, Ju, Jt, Fn, Ft, lam):
    """The kernels' LM step of a free kkt solve for blocks as bridge.blocks returns them: (dx, dy, failed)."""
    B, n = Fn.shape[:2]
    dx, dy = np.empty((B, n, 3)), np.empty((B, 3))
    failed = np.empty(B, dtype=np.bool_)
    arrays = (bridge._array(x, *x.shape) for x in (Jd, Ju, Jt, Fn, Ft, lam))
    bridge.run(step_batch, *arrays, dx, dy, failed)
    return torch.from_numpy(dx), torch.from_numpy(dy), torch.from_numpy(failed)


def bordered_lm_step(Jd, Ju, Jt, Jc, slope, inv_rho, Fn, Ft, lam, marquardt: bool):
    """The kernels' bordered LM step (contacts, Marquardt scaling): (dx, dy, gx, gy, failed)."""
    B, n = Fn.shape[:2]
    h = Ft.shape[1]
    dx, dy, gx, gy = np.empty((B, n, 3)), np.empty((B, h)), np.empty((B, n, 3)), np.empty((B, h))
    failed = np.empty(B, dtype=np.bool_)
    arrays = [bridge._array(x, *x.shape) for x in (Jd, Ju, Jt, Jc, slope, inv_rho, Fn, Ft, lam)]
    bridge.run(bordered_batch, *arrays, marquardt, dx, dy, gx, gy, failed)
    return tuple(torch.from_numpy(x) for x in (dx, dy, gx, gy, failed))


def compiled_signed_distance(cyl, x):
    B, K, N = cyl.radius.shape[0], cyl.count, x.shape[1]
    phi, normal = np.empty((B, K, N)), np.empty((B, K, N, 3))
    a = bridge._array
    args = (
        a(cyl.point, B, K, 3), a(cyl.direction, B, K, 3), a(cyl.radius, B, K), a(cyl.half_length, B, K),
        a(cyl.rounding, B, K), np.ascontiguousarray(cyl.mask.expand(B, K).numpy()), a(x, B, N, 3),
    )  # fmt: skip
    bridge.run(signed_distance_batch, *args, phi, normal)
    return torch.from_numpy(phi), torch.from_numpy(normal)


def compiled_element_displacements(q, element_length):
    d = np.empty((q.shape[0], q.shape[1] - 1, 3))
    bridge.run(displacements_batch, bridge._array(q, *q.shape), float(element_length), d)
    return torch.from_numpy(d)


def _targets(B: int, g: torch.Generator) -> torch.Tensor:
    """Reachable targets (units of L): random directions below the base, 0.3–0.9 L away."""
    v = torch.randn(B, 3, generator=g, dtype=torch.float64)
    v[:, 2] = -v[:, 2].abs()
    return v / v.norm(dim=1, keepdim=True) * (0.3 + 0.6 * torch.rand(B, 1, generator=g, dtype=torch.float64))


def _problem(B: int, n: int, seed: int, rest: float = 0.0, spread: float = 0.2) -> tuple[RodProblem, State]:
    """A kkt problem of the paper robot (scaled as tc.solve scales it) with reachable targets and a
    state near the straight shape."""
    g = torch.Generator().manual_seed(seed)
    robot = tc.Robot.paper()
    L = robot.length
    F_ref = robot.EI / L**2 + robot.weight_per_length * L
    # the weight as tc.solve scales it: Φ_i = −g·Σ_{j≥i} m_j / F_ref (rod.element_forces)
    gravity = torch.tensor(robot.gravity, dtype=torch.float64)
    weight = rod.element_forces(n, robot.weight_per_length, L, gravity, torch.zeros(1, 3, dtype=torch.float64))
    stiffness = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=torch.float64) / (F_ref * L**2)
    problem = RodProblem(
        formulation="kkt",
        n=n,
        stiffness=stiffness.expand(B, 3),
        gravity_forces=(weight / F_ref).expand(B, n, 3).contiguous(),
        target=_targets(B, g),
        rest_curvature=rest * torch.randn(B, n, 3, generator=g, dtype=torch.float64) if rest else None,
    )
    q = initial.straight(robot, B, n, torch.float64, torch.device("cpu"))  # hanging, tangent −z
    q[:, 1:] += spread * torch.randn(B, n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    y = 0.3 * spread * torch.randn(B, 3, generator=g, dtype=torch.float64)
    return problem, State(q, y)


@pytest.mark.parametrize("n, rest", [(2, 0.0), (5, 0.5), (20, 0.0), (20, 0.5)])
def test_residual_and_jacobian_equal_the_torch_terms(n, rest):
    problem, state = _problem(16, n, seed=n, rest=rest)
    Fn, Ft, Jd, Ju, Jt, _, _ = bridge.blocks(problem, state)
    Fn0, Ft0, J = problem.evaluate(state)
    for got, want in ((Fn, Fn0), (Ft, Ft0), (Jd, J.Jd), (Ju, J.Ju), (Jt, J.Jt)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-13)
    # the blocks the kernels do not store follow from the symmetry of the kkt Jacobian
    torch.testing.assert_close(J.Jl[:, 1:], Ju[:, :-1].mT, rtol=0, atol=1e-15)
    torch.testing.assert_close(J.Jy, Jt.mT, rtol=0, atol=1e-15)
    assert not J.Jty.any()
    Fr, Ftr, *_ = bridge.blocks(problem, state, jacobian=False)
    torch.testing.assert_close(Fr, Fn0, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(Ftr, Ft0, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("lam", [1e-9, 1e-3, 10.0])
def test_step_equals_the_banded_steps(lam):
    problem, state = _problem(40, 20, seed=3)
    Fn, Ft, Jd, Ju, Jt, _, _ = bridge.blocks(problem, state)
    _, _, J = problem.evaluate(state)
    lam_b = torch.full((40,), lam, dtype=torch.float64)
    dx, dy, failed = symmetric_step(Jd, Ju, Jt, Fn, Ft, lam_b)
    assert not failed.any()
    dx0, dy0, *_ = banded.symmetric_lm_step(J, Fn, Ft, lam_b)  # B ≥ 32: the complex-shift step
    scale = dx0.abs().amax()
    torch.testing.assert_close(dx, dx0, rtol=0, atol=1e-9 * scale)
    torch.testing.assert_close(dy, dy0, rtol=0, atol=1e-9 * scale)
    # the fallback where the complex solve fails: the bordered normal equations without contacts
    none = torch.zeros(40, 20, 0, 3, dtype=torch.float64), torch.zeros(40, 0, dtype=torch.float64)
    dxn, dyn, *_, failed = bordered_lm_step(Jd, Ju, Jt, *none, torch.ones(40), Fn, Ft, lam_b, False)
    dx1, dy1, *_ = banded.lm_step(J, Fn, Ft, lam_b, False)
    assert not failed.any()
    torch.testing.assert_close(dxn, dx1, rtol=0, atol=1e-8 * scale)
    torch.testing.assert_close(dyn, dy1, rtol=0, atol=1e-8 * scale)


def test_solve_takes_the_same_iterations_as_the_torch_loop():
    problem, state = _problem(48, 20, seed=5, rest=0.05, spread=0.0)  # the straight start
    active = torch.ones(48, dtype=torch.bool)
    active[7] = False
    tol = torch.full((48,), 1e-11, dtype=torch.float64)
    tol[3] = 1e-4
    config = LMConfig()
    got = bridge.levenberg_marquardt(problem, state, config, active=active, tol=tol)
    want = LM.levenberg_marquardt(problem, state, config, active=active, tol=tol)
    assert torch.equal(got.status, want.status)
    assert torch.equal(got.iterations, want.iterations)
    assert (got.status == int(Status.CONVERGED)).sum() >= 30
    assert got.status[7] == int(Status.NOT_RUN) and torch.equal(got.state.q[7], state.q[7])
    torch.testing.assert_close(got.residual[7], want.residual[7])
    conv = got.status == int(Status.CONVERGED)
    torch.testing.assert_close(got.state.q[conv], want.state.q[conv], rtol=0, atol=1e-9)
    torch.testing.assert_close(got.state.y[conv], want.state.y[conv], rtol=0, atol=1e-9)
    assert got.residual[3] <= 1e-4  # its own, looser tolerance


def test_a_bad_sample_does_not_touch_the_others():
    problem, state = _problem(8, 10, seed=9)
    clean = bridge.levenberg_marquardt(problem, state, LMConfig())
    q = state.q.clone()
    q[2, 4] = float("nan")
    got = bridge.levenberg_marquardt(problem, State(q, state.y), LMConfig())
    assert got.status[2] == int(Status.DIVERGED) and got.iterations[2] == 0
    others = torch.arange(8) != 2
    assert torch.equal(got.state.q[others], clean.state.q[others])
    assert torch.equal(got.iterations[others], clean.iterations[others])


def test_public_solve_agrees_and_float32_comes_back_as_float32():
    robot = tc.Robot.paper()
    P = torch.tensor([[200.0, 100.0, -700.0], [0.0, 0.0, -2000.0], [-350.0, 250.0, -500.0]], dtype=torch.float64)
    a = tc.solve(robot, P, init="straight")
    b = tc.solve(robot, P, init="straight", backend="torch")
    assert a.status.tolist() == b.status.tolist() == [0, int(Status.INFEASIBLE), 0]
    assert torch.equal(a.iterations, b.iterations)
    torch.testing.assert_close(a.positions, b.positions, rtol=0, atol=1e-6)  # mm
    assert not a.positions.is_inference()
    c = tc.solve(robot, P.float(), init="straight")
    assert c.positions.dtype == torch.float32 and c.status.tolist() == [0, int(Status.INFEASIBLE), 0]
    torch.testing.assert_close(c.positions[[0, 2]].double(), a.positions[[0, 2]], rtol=0, atol=0.05)


def test_torch_thread_count_is_kept():
    problem, state = _problem(4, 5, seed=1)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        bridge.levenberg_marquardt(problem, state, LMConfig())
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)


def test_auto_picks_the_compiled_backend_where_it_covers_the_solve():
    cpu, f64 = torch.device("cpu"), torch.float64
    select = backends.select
    assert select("auto", cpu, f64, "kkt", 5) is backends.COMPILED
    assert select("auto", cpu, torch.float32, "kkt", 5) is backends.COMPILED
    assert select("auto", cpu, f64, "paper", 5) is backends.TORCH
    assert select("auto", cpu, f64, "kkt", 1) is backends.TORCH
    assert select("auto", cpu, f64, "forward", 5, torch.zeros(4, 3)) is backends.COMPILED  # the energy mode
    assert select("auto", cpu, f64, "forward", 5, torch.ones(4, 3)) is backends.TORCH  # a fixed-direction moment
    assert select("auto", torch.device("meta"), f64, "kkt", 5) is backends.TORCH  # not the CPU
    assert select("torch", cpu, f64, "kkt", 5) is backends.TORCH
    with pytest.raises(ValueError, match="^backend='compiled' runs on the CPU.*formulation 'paper'"):
        select("compiled", cpu, f64, "paper", 5)
    with pytest.raises(ValueError, match=r"^backend must be one of \('auto', 'torch', 'compiled'\), got 'numba'"):
        select("numba", cpu, f64, "kkt", 5)


def test_generated_hessian_is_up_to_date():
    codegen = pytest.importorskip("torchcont.compiled._codegen")  # needs sympy (a dependency of torch)
    path = pathlib.Path(bridge.__file__).with_name("_element_hessian.py")
    assert path.read_text() == codegen.generate(), "run: python -m torchcont.compiled._codegen"


# ---------------------------------------------------------------------------------------------
# Contacts: the inner solves of the augmented-Lagrangian loop (torchcont.solver.contact)
# ---------------------------------------------------------------------------------------------

CONTACT_TARGETS = [
    [100.0, 200.0, -800.0], [0.0, 250.0, -700.0], [-150.0, 300.0, -650.0], [50.0, 150.0, -850.0],
    [200.0, 350.0, -500.0], [-50.0, 400.0, -550.0], [120.0, -200.0, -800.0], [0.0, 320.0, -600.0],
]  # fmt: skip


@pytest.fixture(scope="module")
def contact_problem():
    """The first inner solve with contact slots of a torch contact loop (E3.1 cylinder)."""
    captured = []
    real = contact_module.levenberg_marquardt

    def spy(problem, state, config, *args, **kwargs):
        if problem.n_contacts and not captured:
            captured.append((problem, State(state.q.clone(), state.y.clone()), config, kwargs.get("tol")))
        return real(problem, state, config, *args, **kwargs)

    robot = tc.Robot.paper()
    P = torch.tensor(CONTACT_TARGETS, dtype=torch.float64)
    contact_module.levenberg_marquardt = spy  # the torch contact loop's inner solves
    try:
        tc.solve(robot, P, obstacles=[tc.Cylinder.preset("paper-e3.1")], backend="torch")
    finally:
        contact_module.levenberg_marquardt = real
    assert captured, "no contact solve"
    return captured[0]


def test_contact_residual_and_jacobian_equal_the_torch_terms(contact_problem):
    problem, state, _, _ = contact_problem
    h0 = 3
    Fn, Ft, Jd, Ju, Jt, Jc, slope = bridge.blocks(problem, state)
    Fn0, Ft0, J = problem.evaluate(state)
    assert problem.n_contacts >= 2 and bool(slope.any())
    for got, want in (
        (Fn, Fn0), (Ft, Ft0), (Jd, J.Jd), (Ju, J.Ju), (Jt, J.Jt[:, :, :h0]),
        (slope[:, None, :, None] * Jc, J.Jt[:, :, h0:]),  # contact rows: slope · ∂(n·r_c)/∂δ
        (-Jc.mT, J.Jy[..., h0:]),  # force columns: minus the generalized force
    ):  # fmt: skip
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(
        torch.diagonal(J.Jty[:, h0:, h0:], dim1=1, dim2=2), (1 / problem.contact_rho)[:, None].expand_as(slope)
    )


@pytest.mark.parametrize("marquardt", [True, False])
def test_bordered_step_equals_banded_lm_step(contact_problem, marquardt):
    problem, state, _, _ = contact_problem
    Fn, Ft, Jd, Ju, Jt, Jc, slope = bridge.blocks(problem, state)
    _, _, J = problem.evaluate(state)
    lam = torch.full((Fn.shape[0],), 1e-3, dtype=torch.float64)
    dx, dy, gx, gy, failed = bordered_lm_step(Jd, Ju, Jt, Jc, slope, 1 / problem.contact_rho, Fn, Ft, lam, marquardt)
    dx0, dy0, gx0, gy0, failed0 = banded.lm_step(J, Fn, Ft, lam, marquardt)
    assert not failed.any() and not failed0.any()
    for got, want in ((dx, dx0), (dy, dy0), (gx, gx0), (gy, gy0)):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-10 * want.abs().amax())


@pytest.mark.parametrize("frozen", [False, True])
def test_contact_inner_solve_takes_the_same_iterations(contact_problem, frozen):
    problem, state, config, tol = contact_problem
    if frozen:  # the re-solve of contact.solve_contact with each contact's branch fixed
        d = rod.element_displacements(state.q, 1.0 / problem.n)
        problem = dataclasses.replace(problem, contact_frozen=problem.contact_engaged(d))
    got = bridge.levenberg_marquardt(problem, state, config, tol=tol)
    want = LM.levenberg_marquardt(problem, state, config, tol=tol)
    assert torch.equal(got.status, want.status) and torch.equal(got.iterations, want.iterations)
    conv = got.status == int(Status.CONVERGED)
    assert conv.sum() >= len(conv) // 2
    torch.testing.assert_close(got.state.q[conv], want.state.q[conv], rtol=0, atol=1e-8)
    torch.testing.assert_close(got.state.y[conv], want.state.y[conv], rtol=0, atol=1e-8)


def test_public_contact_solve_agrees():
    robot = tc.Robot.paper()
    P = torch.tensor(CONTACT_TARGETS, dtype=torch.float64)
    cyl = [tc.Cylinder.preset("paper-e3.1")]
    a = tc.solve(robot, P, obstacles=cyl)
    b = tc.solve(robot, P, obstacles=cyl, backend="torch")
    assert a.status.tolist() == b.status.tolist() and bool(a.converged.all())
    assert torch.equal(a.iterations, b.iterations)
    assert bool(a.contacts.any())
    torch.testing.assert_close(a.positions, b.positions, rtol=0, atol=1e-3)  # mm, the contact tolerance
    # N: the loop stops at 1e-3 mm of penetration and gap, which leaves the forces known to ~1e-4 N
    torch.testing.assert_close(a.contact_forces, b.contact_forces, rtol=1e-3, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# Geometry: signed distance and closest points on segments (torchcont.model.obstacles)
# ---------------------------------------------------------------------------------------------


def _random_cylinders(B: int, K: int, seed: int):

    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    length = torch.where(rand(B, K) < 0.7, 0.2 + rand(B, K), torch.full((B, K), float("inf"), dtype=torch.float64))
    cyl = Cylinders.from_tensors(0.3 * (rand(B, K, 3) - 0.5), rand(B, K, 3) - 0.5, 0.05 + 0.1 * rand(B, K), length)
    cyl.mask[1, -1] = False
    a = 0.6 * (rand(B, 20, 3) - 0.5)
    return cyl, a, a + 0.1 * (rand(B, 20, 3) - 0.5)


@pytest.mark.parametrize("rounded", [False, True])
def test_signed_distance_equals_the_torch_formulas(rounded):
    cyl, x, _ = _random_cylinders(64, 3, seed=0)
    if rounded:  # inflated by 0.02 as the solver inflates by d/2: a rounded rim
        cyl = cyl.scaled(torch.zeros(3, dtype=torch.float64), 1.0, 0.02)
    x[0, 0] = cyl.point[0, 0]  # on an axis: the normal is any unit vector ⟂ the axis, as in torch
    x[2, 1] = cyl.point[2, 1] + 0.5 * cyl.half_length[2, 1].clamp(max=1) * cyl.direction[2, 1]
    phi, normal = compiled_signed_distance(cyl, x)
    phi0, normal0 = signed_distance(cyl, x)
    assert torch.equal(torch.isinf(phi), torch.isinf(phi0)) and bool(torch.isinf(phi[1, -1]).all())
    finite = torch.isfinite(phi0)
    torch.testing.assert_close(phi[finite], phi0[finite], rtol=0, atol=1e-14)
    torch.testing.assert_close(normal, normal0, rtol=0, atol=1e-14)


@pytest.mark.parametrize("cutoff", [None, 0.005])
@pytest.mark.parametrize("rounded", [False, True])
def test_closest_points_equal_the_torch_search(cutoff, rounded):
    cyl, a, b = _random_cylinders(64, 3, seed=1)
    if rounded:
        cyl = cyl.scaled(torch.zeros(3, dtype=torch.float64), 1.0, 0.02)
    t = bridge.closest_on_segments(cyl, a, b, 30, cutoff)
    t0 = closest_on_segments(cyl, a, b, 30, cutoff)
    # the same 30 golden-section and Newton steps; a comparison of two nearly equal φ may go the
    # other way, which moves t by at most the last bracket (0.618³⁰ ≈ 5e-7)
    assert (t - t0).abs().max() <= 1e-6
    assert ((t - t0).abs() > 1e-12).float().mean() < 0.01


def test_equilibrium_energy_mode_matches_the_torch_loop():
    """tc.equilibrium minimises E_t (lm.py, energy mode). Near convergence its Armijo test compares
    energies that differ by less than their rounding, so the kernels and torch may take a different
    last step: the statuses and iteration counts agree for nearly every sample, not all."""
    g = torch.Generator().manual_seed(4)
    robot = tc.Robot.paper()
    f = 0.5 * torch.randn(128, 3, generator=g, dtype=torch.float64)
    rest = 0.002 * torch.randn(128, 20, 3, generator=g, dtype=torch.float64)
    a = tc.equilibrium(robot, tip_force=f, rest_curvature=rest)
    b = tc.equilibrium(robot, tip_force=f, rest_curvature=rest, backend="torch")
    same = (a.iterations == b.iterations) & (a.status == b.status)
    assert same.float().mean() >= 0.95
    assert a.converged.float().mean() >= b.converged.float().mean() - 0.02
    both = a.converged & b.converged & same
    torch.testing.assert_close(a.positions[both], b.positions[both], rtol=0, atol=1e-6)  # mm


def test_element_displacements_equal_the_torch_sums():
    g = torch.Generator().manual_seed(5)
    q = torch.randn(32, 21, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(
        compiled_element_displacements(q, 0.05), rod.element_displacements(q, 0.05), rtol=0, atol=1e-15
    )


def test_forward_contact_solves_take_the_same_iterations():
    """tc.equilibrium with an obstacle: the forward model's contact loop (no tip unknowns)."""
    captured = []
    real = contact_module.levenberg_marquardt

    def spy(problem, state, config, *args, **kwargs):
        if problem.n_contacts and len(captured) < 2:
            captured.append((problem, State(state.q.clone(), state.y.clone()), config, kwargs.get("tol")))
        return real(problem, state, config, *args, **kwargs)

    robot = tc.Robot.paper()
    g = torch.Generator().manual_seed(0)
    f = torch.zeros(32, 3, dtype=torch.float64)
    f[:, 1] = 0.02 + 0.3 * torch.rand(32, generator=g, dtype=torch.float64)  # swings the tip into it
    cyl = [tc.Cylinder(point=(0.0, 80.0, -700.0), direction=(1.0, 0.0, 0.0), radius=40.0)]
    contact_module.levenberg_marquardt = spy
    try:
        want = tc.equilibrium(robot, tip_force=f, obstacles=cyl, backend="torch")
    finally:
        contact_module.levenberg_marquardt = real
    assert len(captured) == 2 and bool(want.contacts.any(1).any(-1).float().mean() > 0.5)
    for problem, state, config, tol in captured:
        assert problem.formulation == "forward"
        got = bridge.levenberg_marquardt(problem, state, config, tol=tol)
        ref = LM.levenberg_marquardt(problem, state, config, tol=tol)
        assert torch.equal(got.status, ref.status) and torch.equal(got.iterations, ref.iterations)
        torch.testing.assert_close(got.state.q, ref.state.q, rtol=0, atol=1e-9)
    got = tc.equilibrium(robot, tip_force=f, obstacles=cyl)
    assert got.status.tolist() == want.status.tolist() and torch.equal(got.iterations, want.iterations)
    torch.testing.assert_close(got.positions, want.positions, rtol=0, atol=1e-3)  # mm


# ---------------------------------------------------------------------------------------------
# The whole contact loop compiled (bridge.solve_contact) against the torch loop of solver/contact.py
# ---------------------------------------------------------------------------------------------


def _copy(r):
    state = State(r.state.q.clone(), r.state.y.clone())
    return LM.LMResult(state, r.status.clone(), r.iterations.clone(), r.residual.clone())


def _captured_loops(monkeypatch, run):
    """The arguments of every contact loop that ``run()`` starts (on the compiled backend)."""
    real, calls = bridge.solve_contact, []

    def spy(problem, start, cyl, config, contact, active, length, multipliers=None):
        calls.append((problem, _copy(start), cyl, config, contact, active.clone(), length, multipliers))
        return real(problem, start, cyl, config, contact, active, length, multipliers)

    with monkeypatch.context() as m:
        m.setattr(backends, "COMPILED", dataclasses.replace(backends.COMPILED, solve_contact=spy))
        run()
    return calls


def _both_loops(call):
    problem, start, cyl, config, contact, active, length, multipliers = call
    got = bridge.solve_contact(problem, _copy(start), cyl, config, contact, active, length, multipliers)
    want = contact_module.solve_contact(problem, _copy(start), cyl, config, contact, active, length, multipliers)
    return got, want


def _assert_same_loop(got, want):
    """Same statuses, LM and outer iterations, and the same states up to rounding."""
    assert got.result.status.tolist() == want.result.status.tolist()
    assert torch.equal(got.result.iterations, want.result.iterations) and torch.equal(got.outer, want.outer)
    torch.testing.assert_close(got.result.state.q, want.result.state.q, rtol=0, atol=1e-9)
    torch.testing.assert_close(got.result.state.y, want.result.state.y, rtol=0, atol=1e-8)
    torch.testing.assert_close(got.multipliers, want.multipliers, rtol=0, atol=1e-8)  # units of F_ref
    torch.testing.assert_close(got.node_forces, want.node_forces, rtol=0, atol=1e-8)
    torch.testing.assert_close(got.penetration, want.penetration, rtol=0, atol=1e-12)  # units of L
    assert torch.equal(got.node_contacts, want.node_contacts)


def _assert_same_answer(got, want, mm):
    """The whole loop: the same statuses and the same answer to the loop's tolerance. (Its stalls
    and ρ growth amplify rounding: in a few samples the iterates part after a few outer
    iterations, as they do in the torch loop for a start perturbed by 1e-15.)"""
    assert got.result.status.tolist() == want.result.status.tolist()
    conv = got.result.status == int(Status.CONVERGED)
    n = got.result.state.q.shape[1] - 1
    r = lambda x: rod.positions(x.result.state.q[conv], 1.0 / n, torch.zeros(3, dtype=torch.float64))  # noqa: E731
    torch.testing.assert_close(r(got), r(want), rtol=0, atol=mm)
    assert float(got.penetration[conv].max()) <= 1e-5  # ContactConfig.penetration_tol, 0.01 mm, in units of L


def _first_outer_iterations(call, k=2):
    problem, start, cyl, config, contact, active, length, multipliers = call
    return (problem, start, cyl, config, dataclasses.replace(contact, max_outer=k), active, length, multipliers)


@pytest.mark.parametrize("obstacles", ["one", "three"])
def test_compiled_contact_loop_takes_the_same_steps_as_the_torch_loop(monkeypatch, obstacles):
    robot = tc.Robot.paper()
    P = torch.tensor(CONTACT_TARGETS, dtype=torch.float64)
    cyl = [tc.Cylinder.preset("paper-e3.1")]
    if obstacles == "three":
        cyl += [tc.Cylinder(point=(150.0, 300.0, -600.0), direction=(1.0, 0.0, 0.2), radius=30.0, length=200.0),
                tc.Cylinder(point=(-300.0, 0.0, -500.0), direction=(0.0, 0.0, 1.0), radius=40.0)]  # fmt: skip
    calls = _captured_loops(monkeypatch, lambda: tc.solve(robot, P, obstacles=cyl))
    got, want = _both_loops(_first_outer_iterations(calls[0]))
    assert bool(got.node_contacts.any())
    _assert_same_loop(got, want)
    got, want = _both_loops(calls[0])
    # the bare loop (no retries) converges all but at most one of these targets
    assert int((got.result.status == int(Status.CONVERGED)).sum()) >= len(P) - 1
    _assert_same_answer(got, want, mm=1e-4)  # units of L: 0.1 mm


def test_compiled_contact_loop_warm_start_and_inactive_samples(monkeypatch):
    """The warm start of a step (multipliers of a previous contact solve, ρ = warm_rho), with one
    sample left out (``active`` False: returned as it came)."""
    robot = tc.Robot.paper()
    P = torch.tensor(CONTACT_TARGETS, dtype=torch.float64)
    cyl = [tc.Cylinder.preset("paper-e3.1")]
    first = tc.solve(robot, P, obstacles=cyl)
    calls = _captured_loops(
        monkeypatch, lambda: tc.solve(robot, P + torch.tensor([20.0, -15.0, 10.0]), obstacles=cyl, init=first)
    )
    call = list(calls[0])
    assert call[7] is not None  # multipliers: a warm start
    call[5] = call[5].clone()
    call[5][3] = False
    got, want = _both_loops(_first_outer_iterations(tuple(call)))
    _assert_same_loop(got, want)
    assert got.outer[3] == 0 and torch.equal(got.result.state.q[3], call[1].state.q[3])
    assert torch.equal(got.multipliers[3], call[7][3].clamp_min(0))
    got, want = _both_loops(tuple(call))
    _assert_same_answer(got, want, mm=1e-4)


def test_compiled_forward_contact_loop_takes_the_same_steps(monkeypatch):
    robot = tc.Robot.paper()
    g = torch.Generator().manual_seed(0)
    f = torch.zeros(32, 3, dtype=torch.float64)
    f[:, 1] = 0.02 + 0.3 * torch.rand(32, generator=g, dtype=torch.float64)
    cyl = [tc.Cylinder(point=(0.0, 80.0, -700.0), direction=(1.0, 0.0, 0.0), radius=40.0)]
    calls = _captured_loops(monkeypatch, lambda: tc.equilibrium(robot, tip_force=f, obstacles=cyl))
    got, want = _both_loops(calls[0])
    assert bool(got.node_contacts.any(1).any(-1).float().mean() > 0.5)
    _assert_same_loop(got, want)


def test_positive_definite_agrees_with_a_dense_cholesky():
    """The compiled block-Cholesky test of the saddle check against torch's dense Cholesky."""
    g = torch.Generator().manual_seed(0)
    B, n = 200, 6
    A = torch.randn(B, n, 3, 3, dtype=torch.float64, generator=g)
    shift = torch.linspace(-1.0, 3.0, B, dtype=torch.float64)[:, None, None, None]
    D = A @ A.mT + shift * torch.eye(3, dtype=torch.float64)
    U = 0.5 * torch.randn(B, n, 3, 3, dtype=torch.float64, generator=g)
    zeros = torch.zeros(B, n, 3, 0, dtype=torch.float64)
    Jl = torch.cat((torch.zeros_like(U[:, :1]), U[:, :-1].mT), 1)
    H = banded.to_dense(banded.BandedJacobian(Jl, D, U, zeros, zeros.mT, torch.zeros(B, 0, 0, dtype=torch.float64)))
    want = torch.linalg.cholesky_ex(H)[1] == 0
    assert 0.2 < want.double().mean() < 0.8  # both kinds in the batch
    got = np.empty(B, dtype=np.bool_)
    bridge.run(positive_definite_batch, D.numpy(), U.numpy(), got)
    assert torch.equal(torch.from_numpy(got), want)


def test_the_disk_cache_of_every_kernel_is_keyed_by_the_whole_package():
    """A kernel compiles in the kernels it calls from the other files of torchcont/compiled: its
    cache must go stale when any of them changes, not only its own file."""
    from torchcont.compiled import jit
    from torchcont.compiled.contact import contact_batch
    from torchcont.compiled.lm import solve_batch

    for kernel in (solve_batch, contact_batch):
        locator = kernel._cache._impl._locator
        assert isinstance(locator, jit._PackageStamp)
        assert locator.get_source_stamp() == jit._package_stamp()
    assert {name for name, *_ in jit._package_stamp()} >= {"steps.py", "assembly.py", "layout.py", "lm.py"}


def test_settings_are_packed_by_name():
    """The bridge packs LMConfig's fields in the order of layout.LM_REALS; the kernels read them by
    the same names."""
    from torchcont.compiled import layout

    cfg = LMConfig(alpha=0.3, mu_max=1e9, max_backtracks=7)
    prm, iprm = bridge._lm_settings(cfg)
    assert prm[layout.LM_REAL.alpha] == 0.3 and prm[layout.LM_REAL.mu_max] == 1e9
    assert prm[layout.LM_REAL.energy_slack] == LM.ENERGY_SLACK
    assert iprm[layout.LM_INT.max_backtracks] == 7 and len(prm) == len(layout.LM_REALS)
    assert (layout.CONVERGED, layout.STALLED, layout.NOT_RUN) == (Status.CONVERGED, Status.STALLED, Status.NOT_RUN)
    with pytest.raises(KeyError, match="no value for the kernel setting 'nope'"):
        bridge._pack(("nope",), np.float64, cfg)


def test_compiled_positions_equal_the_model_positions():
    from torchcont.compiled import bridge
    from torchcont.model import rod

    g = torch.Generator().manual_seed(0)
    q = torch.randn(16, 21, 4, dtype=torch.float64, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    base = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    assert torch.allclose(bridge.positions(q, 50.0, base), rod.positions(q, 50.0, base), atol=1e-12, rtol=0)
