"""Contact rows of the residual (Eqs. 34–38, 48) against autograd, and the contact solver."""

import dataclasses

import pytest
import torch

from tests.conftest import SLOW_ON_TORCH
from tests.test_residuals import make_problem
from torchcont.model import quaternion as quat
from torchcont.model import rod
from torchcont.solver.banded import to_dense
from torchcont.solver.residuals import State


def with_contacts(formulation, B=2, n=5, seed=0):
    prob, st = make_problem(formulation, B=B, n=n, seed=seed, moment=False)
    g = torch.Generator().manual_seed(seed + 1)
    spots = [(1, 0.3), (3, 1.0), (n - 1, 0.7)]
    m = len(spots)
    W = torch.zeros(B, m, n, dtype=torch.float64)
    for c, (e, t) in enumerate(spots):
        W[:, c, :e] = 1.0
        W[:, c, e] = t
    N = torch.nn.functional.normalize(torch.randn(B, m, 3, generator=g, dtype=torch.float64), dim=-1)
    prob = dataclasses.replace(
        prob,
        contact_weights=W,
        contact_normals=N,
        contact_offsets=0.1 * torch.randn(B, m, generator=g, dtype=torch.float64),
        contact_multipliers=torch.rand(B, m, generator=g, dtype=torch.float64),
        contact_rho=torch.tensor([2.0, 50.0], dtype=torch.float64)[:B],
    )
    y = 0.3 * torch.randn(B, prob.n_globals, generator=g, dtype=torch.float64)
    return prob, State(st.q, y)


def chart_residual(prob, state, b):
    """Residual of sample b as a function of (δ, y) in the chart at state.q, by autograd of the
    potential E_e + Σ Φ·d − Σ_c f_c n_c·r_c (the contact forces' virtual work, Eq. 34)."""
    n, h0 = prob.n, prob.n_tip
    q = state.q[b : b + 1]
    sub = prob.index(torch.tensor([b]))

    def pulled(d):
        return torch.cat((q[0, :1], quat.multiply(q[0, 1:], quat.exp_map(d))))[None]

    def f(delta, y):
        d = delta.reshape(n, 3)
        e = torch.zeros_like(d, requires_grad=True)
        qq = pulled(d + e)
        base = sub.gravity_forces + (y[None, None, :3] if prob.formulation == "kkt" else -sub.tip_force[:, None])
        disp = rod.element_displacements(qq, 1.0 / n)[0]  # (n, 3)
        r_c = sub.contact_weights[0] @ disp  # (m, 3)
        fc = y[h0:]
        E = rod.elastic_energy(qq, 1.0 / n, sub.stiffness, sub.rest_curvature).sum()
        E = E + rod.potential(qq, 1.0 / n, base).sum() - (fc[:, None] * sub.contact_normals[0] * r_c).sum()
        (grad,) = torch.autograd.grad(E, e, create_graph=True)
        out = [grad.flatten()]
        if prob.formulation == "kkt":
            out.append(disp.sum(0) - sub.target[0])
        gap = (sub.contact_normals[0] * r_c).sum(-1) - sub.contact_offsets[0]
        lam, rho = sub.contact_multipliers[0], sub.contact_rho[0]
        out.append((fc - torch.clamp(lam - rho * gap, min=0.0)) / rho)  # semismooth AL row
        return torch.cat(out)

    return f


@pytest.mark.parametrize("formulation", ["kkt", "forward"])
def test_contact_residual_and_jacobian_match_autograd(formulation):
    prob, state = with_contacts(formulation)
    Fn, Ft, J = prob.evaluate(state)
    A = to_dense(J)
    n = prob.n
    for b in range(2):
        f = chart_residual(prob, state, b)
        delta = torch.zeros(n * 3, dtype=torch.float64, requires_grad=True)
        y = state.y[b].clone().requires_grad_(True)
        F = f(delta, y)
        assert torch.allclose(torch.cat((Fn[b].flatten(), Ft[b])), F.detach(), atol=1e-12)
        Jd, Jy = torch.autograd.functional.jacobian(f, (delta, y))
        assert torch.allclose(A[b], torch.cat((Jd, Jy), dim=1), atol=1e-10)
    engaged = prob.contact_engaged(rod.element_displacements(state.q, 1.0 / n))
    assert engaged.any() and not engaged.all()  # both branches of the row were checked


def test_contacts_make_the_forward_model_non_conservative():
    prob, _ = with_contacts("forward")
    assert not prob.conservative


# ------------------------------------------------------------------------------------------------
# The contact loop (Table 2) through the public API
# ------------------------------------------------------------------------------------------------

import torchcont as tc  # noqa: E402
from torchcont.model.obstacles import Cylinders, signed_distance  # noqa: E402

ROBOT = tc.Robot.paper()
E31 = tc.Cylinder.preset("paper-e3.1")
PEN = tc.ContactConfig().penetration_tol  # mm
TARGETS = torch.tensor(
    [[100.0, 200.0, -800.0], [300.0, 0.0, -800.0], [-150.0, 250.0, -700.0], [200.0, -100.0, -900.0]],
    dtype=torch.float64,
)


@pytest.fixture(scope="module")
def e31(backend):
    return tc.solve(ROBOT, TARGETS, obstacles=[E31], backend=backend), tc.solve(ROBOT, TARGETS, backend=backend)


def dense_penetration(sol, cyl, samples=50):
    """Deepest point of the polyline backbone inside the inflated cylinder, by dense sampling (mm)."""
    p = sol.positions
    t = torch.linspace(0, 1, samples, dtype=p.dtype)
    pts = p[:, :-1, None] + t[:, None] * (p[:, 1:] - p[:, :-1])[:, :, None]
    c = Cylinders.from_obstacles([cyl], batch=len(sol), dtype=p.dtype)
    phi, _ = signed_distance(c, pts.reshape(len(sol), -1, 3))
    return (-(phi - ROBOT.diameter / 2)).clamp_min(0).flatten(1).amax(1)


def test_free_solution_crosses_and_constrained_does_not(e31, backend):
    sol, free = e31
    assert (dense_penetration(free, E31) > 20).all()  # the hanging robot goes through the cylinder
    assert bool(sol.converged.all())
    pen = dense_penetration(sol, E31)
    assert (pen <= PEN + 1e-9).all(), pen  # ContactConfig.penetration_tol, nodes and segments
    assert torch.allclose(pen, sol.penetration, atol=2e-3)
    assert (sol.tip_error <= 1e-3).all()
    assert (sol.outer_iterations >= 1).all() and sol.contacts.any(1).all()


def test_contact_forces_are_outward_normal_non_negative_and_only_at_contact(e31, backend):
    sol, _ = e31
    f = sol.contact_forces
    p = sol.positions
    a = torch.tensor(E31.direction, dtype=torch.float64)
    c = torch.tensor(E31.point, dtype=torch.float64)
    radial = (p - c) - ((p - c) @ a)[..., None] * a
    touch = f.norm(dim=-1) > 0
    assert touch.any()
    # along the outward normal: no axial part, pointing away from the axis
    assert (f @ a).abs().max() < 1e-9
    assert ((f * radial).sum(-1)[touch] > 0).all()
    # zero where there is a gap: a loaded node is within a sagitta of the surface
    gap = radial.norm(dim=-1) - (E31.radius + ROBOT.diameter / 2)
    assert (gap[touch] < 10.0).all() and (gap[~touch] > -PEN).all()
    assert torch.equal(sol.contacts[..., 0], touch)


def test_global_force_balance(e31, backend):
    """Base reaction = −(weight + tip force + contact forces); the base reaction computed from
    the bending moment at the base must balance the moments of those forces about the base."""
    sol, _ = e31
    w = rod_weights = ROBOT.weight_per_length * ROBOT.length / 20 * torch.ones(21, dtype=torch.float64)
    rod_weights[0] = 0.0
    rod_weights[-1] *= 0.5
    g = torch.tensor(ROBOT.gravity, dtype=torch.float64)
    F_nodes = sol.contact_forces + rod_weights[None, :, None] * g
    F_nodes[:, -1] += sol.tip_force
    total = F_nodes.sum(1)
    # moment of all external forces about the base node
    M = torch.cross(sol.positions, F_nodes, dim=-1).sum(1)
    # the bending moment carried by the first element, world frame: R(q_1)·D·ω_0 (discrete)
    from torchcont.model import quaternion as quat

    D = torch.tensor([ROBOT.EI, ROBOT.EI, ROBOT.GJ], dtype=torch.float64)
    m0 = (quat.rotation_matrix(sol.quaternions[:, 1]) @ (D * sol.curvature[:, 0])[..., None])[..., 0]
    scale = torch.cross(sol.positions, F_nodes, dim=-1).norm(dim=-1).sum(1)
    # the first element's moment balances the moments of the forces beyond it (up to the
    # discretisation, O(L/n) of the base element's lever arm)
    assert ((m0 - M).norm(dim=-1) / scale < 0.1).all()
    assert w.sum() > 0 and total.norm(dim=-1).max() > 0


def test_same_results_for_shared_preset_and_per_sample_tensors(e31, backend):
    sol, _ = e31
    B = TARGETS.shape[0]
    c = Cylinders.from_tensors(
        torch.tensor(E31.point, dtype=torch.float64).expand(B, 1, 3).clone(),
        torch.tensor(E31.direction, dtype=torch.float64).expand(B, 1, 3).clone(),
        torch.full((B, 1), E31.radius, dtype=torch.float64),
    )
    sol2 = tc.solve(ROBOT, TARGETS, obstacles=c, backend=backend)
    assert torch.allclose(sol.positions, sol2.positions, atol=1e-9)
    assert torch.allclose(sol.contact_forces, sol2.contact_forces, atol=1e-9)


def test_untouched_obstacles_change_nothing(e31, backend):
    _, free = e31
    far = tc.Cylinder((5000.0, 0.0, 0.0), (0.0, 0.0, 1.0), 50.0)
    sol = tc.solve(ROBOT, TARGETS, obstacles=[far], backend=backend)
    assert torch.equal(sol.positions, free.positions)
    assert (sol.contact_forces == 0).all() and (sol.outer_iterations == 0).all()


def test_infeasible_targets_and_bases_are_statuses_that_leave_the_others_alone(e31, backend):
    sol, _ = e31
    inside = torch.tensor([[0.0, 0.0, -377.9]], dtype=torch.float64)  # on the axis
    mixed = torch.cat((TARGETS[:2], inside))
    out = tc.solve(ROBOT, mixed, obstacles=[E31], backend=backend)
    assert out.status.tolist() == [0, 0, int(tc.Status.INFEASIBLE)]
    assert torch.allclose(out.positions[:2], sol.positions[:2], atol=1e-5)  # to solver precision
    assert torch.isfinite(out.positions).all()
    around_base = tc.Cylinder((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 10.0)
    out = tc.solve(ROBOT, TARGETS[:1], obstacles=[around_base], backend=backend)
    assert out.status.tolist() == [int(tc.Status.INFEASIBLE)]
    with pytest.raises(ValueError, match="formulation='kkt'"):
        tc.solve(ROBOT, TARGETS[:1], obstacles=[E31], formulation="paper", backend=backend)


def test_equilibrium_with_an_obstacle_rests_on_it(backend):
    """The hanging robot lowered onto a cylinder below it: the forward model with contact."""
    cyl = tc.Cylinder((0.0, 10.0, -800.0), (1.0, 0.0, 0.0), 50.0)  # just off the hanging line
    sol = tc.equilibrium(ROBOT, obstacles=[cyl], backend=backend)
    assert bool(sol.converged.all())
    assert sol.penetration.max() <= PEN
    assert sol.contact_forces.norm(dim=-1).sum() > 0


def test_warm_start_from_a_contact_solution_starts_in_contact(e31, backend):
    sol, _ = e31
    step = torch.tensor([5.0, -5.0, 0.0], dtype=torch.float64)
    warm = tc.solve(ROBOT, TARGETS + step, obstacles=[E31], init=sol, backend=backend)
    cold = tc.solve(ROBOT, TARGETS + step, obstacles=[E31], backend=backend)
    assert bool(warm.converged.all()) and (warm.penetration <= PEN).all()
    assert warm.iterations.sum() < cold.iterations.sum()
    assert warm.contact_multipliers.shape == (4, 1, 40) and (warm.contact_multipliers >= 0).all()


def test_failed_warm_contact_start_is_solved_again_cold_unless_told_not_to(e31, monkeypatch):
    """ContactConfig.cold_restart: the samples whose warm contact start fails are re-solved cold
    by default; with False they keep the warm attempt's failed status (no cold solve runs)."""
    import sys

    sol, _ = e31
    step = torch.tensor([60.0, -60.0, 0.0], dtype=torch.float64)
    module = sys.modules["torchcont.solver.api"]
    cold_calls = []
    real = module.solve

    def spy(robot, targets, n_elements=20, obstacles=(), init=None, *args, **kw):
        if init is None and kw.get("_fallback", True):  # a cold solve (the retries run without fallbacks)
            cold_calls.append(len(targets))
        return real(robot, targets, n_elements, obstacles, init, *args, **kw)

    monkeypatch.setattr(module, "solve", spy)
    tight = tc.LMConfig(max_iterations=1, continuation=0, contact=tc.ContactConfig(max_outer=1, inner_max_iterations=1))
    out = spy(ROBOT, TARGETS + step, obstacles=[E31], init=sol, config=tight)
    assert len(cold_calls) == 1 and 0 < cold_calls[0] <= len(TARGETS)  # one cold solve of the failed rows
    cold_calls.clear()
    keep = dataclasses.replace(tight, contact=dataclasses.replace(tight.contact, cold_restart=False))
    out = spy(ROBOT, TARGETS + step, obstacles=[E31], init=sol, config=keep)
    assert cold_calls == [] and not bool(out.converged.all())
    assert torch.isfinite(out.positions).all()


@pytest.mark.parametrize("field, value", [("rho_progress", 0.0), ("rho_progress", 1.5), ("rho_growth", 0.5)])
def test_contact_config_rejects_bad_rho_schedule(field, value):
    with pytest.raises(ValueError, match=field):
        tc.ContactConfig(**{field: value})


def test_damping_retry_can_be_turned_off(monkeypatch):
    """ContactConfig.damping_retry: a cold obstacle solve that fails is solved once more with μI
    damping (marquardt off) by default; with False that re-solve does not run."""
    import sys

    module = sys.modules["torchcont.solver.api"]
    retries = []
    real = module.solve

    def spy(robot, targets, n_elements=20, obstacles=(), init=None, formulation="kkt", config=None, *args, **kw):
        if config is not None and not config.contact.marquardt:
            retries.append(len(targets))
        return real(robot, targets, n_elements, obstacles, init, formulation, config, *args, **kw)

    monkeypatch.setattr(module, "solve", spy)
    tight = tc.LMConfig(max_iterations=2, continuation=0, contact=tc.ContactConfig(max_outer=1, inner_max_iterations=2))
    out = spy(ROBOT, TARGETS, obstacles=[E31], config=tight)
    assert not bool(out.converged.all()) and len(retries) == 1  # the failed rows, once
    retries.clear()
    off = dataclasses.replace(tight, contact=dataclasses.replace(tight.contact, damping_retry=False))
    out = spy(ROBOT, TARGETS, obstacles=[E31], config=off)
    assert retries == [] and not bool(out.converged.all()) and torch.isfinite(out.positions).all()


def test_contact_retries_are_skipped_where_the_energy_descent_follows(monkeypatch):
    """With ``ContactConfig.descent`` (the default) an inverse obstacle solve that fails goes to the
    ray continuation and the descent without the resume and the μI re-solve: on the held-out set
    those cost more CPU than the later fallbacks' conversions of the same samples (docs/model.md).
    Without the descent both still run."""
    import sys

    from torchcont.solver import fallbacks

    module = sys.modules["torchcont.solver.api"]
    retries = []
    real = module.solve

    def spy(robot, targets, n_elements=20, obstacles=(), init=None, formulation="kkt", config=None, *args, **kw):
        if config is not None and (not config.contact.marquardt or not config.contact.finish_first):
            retries.append("damping" if not config.contact.marquardt else "resume")
        return real(robot, targets, n_elements, obstacles, init, formulation, config, *args, **kw)

    monkeypatch.setattr(module, "solve", spy)
    # the later fallbacks would convert the failed rows: this test is about the retries alone
    monkeypatch.setattr(fallbacks, "contact_ray_continuation", lambda *a, **k: None)
    monkeypatch.setattr(fallbacks, "contact_descent", lambda *a, **k: None)
    tight = tc.LMConfig(max_iterations=2, contact=tc.ContactConfig(max_outer=1, inner_max_iterations=2))
    out = spy(ROBOT, TARGETS, obstacles=[E31], config=tight, _stabilise=False)
    assert retries == [] and not bool(out.converged.all())
    off = dataclasses.replace(tight, contact=dataclasses.replace(tight.contact, descent=False))
    out = spy(ROBOT, TARGETS, obstacles=[E31], config=off, _stabilise=False)
    assert retries == ["resume", "damping"] and not bool(out.converged.all())
    retries.clear()  # float32 keeps them (its first loop fails where float64's converges: audit11 F1)
    out = spy(ROBOT, TARGETS.float(), obstacles=[E31], config=tight, _stabilise=False)
    assert retries == ["resume", "damping"] and not bool(out.converged.all())


def test_float32_obstacle_solve_keeps_the_float64_answer():
    """Held-out row 398 (seed 991, two finite cylinders): float32's first contact loop ends at its
    iteration limit where float64's converges; without the resume retry its later fallbacks led to
    another stable answer, 187 N·mm higher in energy and 100 mm away (audit11 F1)."""
    P = [[-631.0901597810068, -349.48244013502443, 455.6739301767161]]
    pt = [[[-407.7934476158832, -163.1879790857945, -21.514683723508007],
           [-183.56832018840493, -200.0511738853112, 38.55471668564032]]]  # fmt: skip
    di = [[[-0.13314655176728313, -0.7664657820873276, -0.6283328740737217],
           [0.4182234534722987, -0.39573956128694965, -0.8176058601784337]]]  # fmt: skip
    ra, le = [[55.48931684455751, 59.68443907549967]], [[441.5041612580377, 217.06784886593442]]
    sols = []
    for dt in (torch.float32, torch.float64):
        T = lambda x, dt=dt: torch.tensor(x, dtype=dt)  # noqa: E731
        cyl = tc.Cylinders.from_tensors(T(pt), T(di), T(ra), T(le), torch.ones(1, 2, dtype=torch.bool))
        sols.append(tc.solve(ROBOT, T(P), obstacles=cyl))
    assert all(bool(s.converged.all()) for s in sols)
    assert float((sols[0].positions.double() - sols[1].positions).norm(dim=-1).max()) < 1.0


def test_weightless_rod_pulled_over_a_cylinder_wraps_on_an_arc_of_its_radius(backend):
    """Closed form: where a weightless rod lies on a cylinder it takes the cylinder's curvature
    1/R (the chords between contact nodes are tangent to it: nodes sit a sagitta l²/8R outside)."""
    robot = tc.Robot(weight_per_length=0.0, diameter=0.0)
    R, n = 130.0, 40
    cyl = tc.Cylinder(point=(0.0, -80.0, -470.0), direction=(1.0, 0.0, 0.0), radius=R)
    target = torch.tensor([[0.0, 150.0, -750.0]], dtype=torch.float64)
    free = tc.solve(robot, target, n_elements=n, backend=backend)
    p = free.positions[0]
    assert (((p[:, 1] + 80.0) ** 2 + (p[:, 2] + 470.0) ** 2).sqrt() < R).any()  # the free rod crosses it
    # the contact loop's answer (its resume retry): the default's descent ends instead on a lower,
    # barely touching shape (0.058 against 0.062 N·mm), where no arc is to be checked
    wrap = tc.LMConfig(contact=tc.ContactConfig(descent=False))
    sol = tc.solve(robot, target, n_elements=n, obstacles=[cyl], backend=backend, config=wrap)
    assert bool(sol.converged.all()) and float(sol.tip_error.max()) < 1e-3
    idx = sol.contacts[0, :, 0].nonzero().squeeze(1)
    assert idx.numel() >= 3
    # in the middle of the wrap (both elements at the node that carries the largest force; the
    # wrap's last node carries a small share and its element is still leaving the arc)
    j = int(sol.contact_forces[0].norm(dim=-1).argmax())
    assert idx[0] < j < idx[-1]
    kappa = sol.curvature[0, j - 1 : j + 1].norm(dim=-1)
    assert torch.allclose(kappa * R, torch.ones_like(kappa), atol=0.05)
    p = sol.positions[0, idx]
    radius = ((p[:, 1] + 80.0) ** 2 + (p[:, 2] + 470.0) ** 2).sqrt()
    sagitta = (robot.length / n) ** 2 / (8 * R)
    assert ((radius - R) >= -PEN).all() and ((radius - R) <= 1.2 * sagitta).all()


def test_large_batches_are_chunked_with_their_per_sample_obstacles(monkeypatch):
    """B above the CPU chunk size: each chunk gets its own rows of a per-sample Cylinders."""
    import sys

    S = sys.modules["torchcont.solver.api"]  # the module (tc.solve is the function)

    B = 6
    T = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64).expand(B, 3).clone()
    far = torch.tensor([[5000.0, 0.0, 0.0]], dtype=torch.float64)
    near = torch.tensor([E31.point], dtype=torch.float64)
    point = torch.where(torch.arange(B)[:, None] % 2 == 0, far, near)
    c = Cylinders.from_tensors(
        point[:, None],
        torch.tensor(E31.direction, dtype=torch.float64).expand(B, 1, 3).clone(),
        torch.full((B, 1), E31.radius, dtype=torch.float64),
    )
    whole = tc.solve(ROBOT, T, obstacles=c)
    monkeypatch.setattr(S, "MIN_CHUNK", 2)
    chunked = tc.solve(ROBOT, T, obstacles=c, cpu_chunk=40)  # chunks of 2 samples
    assert chunked.contacts.flatten(1).any(1).tolist() == [False, True] * 3
    assert torch.allclose(chunked.positions, whole.positions, atol=1e-5)


def test_equilibrium_warm_started_from_a_contact_solution(backend):
    cyl = tc.Cylinder((0.0, 10.0, -800.0), (1.0, 0.0, 0.0), 50.0)
    first = tc.equilibrium(ROBOT, obstacles=[cyl], backend=backend)
    push = torch.tensor([[0.0, 0.02, 0.0]], dtype=torch.float64)  # a small sideways tip force
    warm = tc.equilibrium(ROBOT, tip_force=push, obstacles=[cyl], init=first, backend=backend)
    cold = tc.equilibrium(ROBOT, tip_force=push, obstacles=[cyl], backend=backend)
    assert bool(warm.converged.all()) and warm.penetration.max() <= PEN
    assert torch.allclose(warm.positions, cold.positions, atol=1e-2)
    assert warm.iterations.sum() <= cold.iterations.sum()


@pytest.mark.parametrize("backend", SLOW_ON_TORCH)
def test_stalled_contact_solve_is_recovered_along_the_target_ray(backend):
    """A target behind a horizontal cylinder that the free solution passes through: the contact loop
    alone stalls; the ray continuation (taut tip at 0.97 L, then paying out slack, warm-started in
    contact) converges, with every stage's iterations counted."""
    robot = tc.Robot.paper()
    cyls = [
        tc.Cylinder.preset("paper-e3.1"),
        tc.Cylinder.preset("paper-e3.2"),
        tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0),
    ]
    target = [[-383.0, 79.0, -596.0]]
    loop = tc.ContactConfig(resume=False, damping_retry=False)  # the contact loop alone, no retries
    alone = tc.solve(robot, target, obstacles=cyls, config=tc.LMConfig(continuation=0, contact=loop), backend=backend)
    sol = tc.solve(robot, target, obstacles=cyls, backend=backend, _stabilise=False)  # the continuation's own answer
    assert not bool(alone.converged)
    assert bool(sol.converged)
    assert float(sol.tip_error) < 1e-3 and float(sol.penetration) <= PEN + 1e-9
    assert int(sol.iterations) > int(alone.iterations)
    assert bool(sol.contacts.any())
    # That answer fails the stability test (restricted eigenvalue −0.033 of the largest; the
    # reference rod started there descends 33 mm to 24 N·mm less). The pushes and the finer mesh
    # return to saddles (UNSTABLE, issue #23); the inverse energy descent in contact
    # (ContactConfig.descent) finds a stable answer of lower energy (issue #24)
    from torchcont.solver import fallbacks

    no_descent = tc.LMConfig(contact=tc.ContactConfig(descent=False))
    unstable = tc.solve(robot, target, obstacles=cyls, backend=backend, config=no_descent)
    assert unstable.status.item() == tc.Status.UNSTABLE
    public = tc.solve(robot, target, obstacles=cyls, backend=backend)  # the descent is the default
    assert public.status.item() == tc.Status.CONVERGED
    # a contact solve accepts a stall below stall_tol (1e-7 scaled): tip error ≲ 1e-4 mm (docs/model.md)
    assert float(public.tip_error) < 1e-4 and float(public.penetration) <= PEN + 1e-9
    assert float(fallbacks.energy(robot, public)) < float(fallbacks.energy(robot, sol))


def _stationarity(robot, sol):
    """Largest |∂Π/∂δ_i| of the returned shape under gravity, the tip force and the reported contact
    forces, relative to the moments of those loads (an independent check: the rod's energy by
    autograd, the loads as node forces; exact to rounding for a free solve)."""
    q0 = sol.quaternions
    B, N, _ = q0.shape
    n, L = N - 1, robot.length
    l = L / n  # noqa: E741
    dt = q0.dtype
    m = torch.full((n,), robot.weight_per_length * l, dtype=dt)
    m[-1] *= 0.5
    nodal = m[None, :, None] * torch.tensor(robot.gravity, dtype=dt) + sol.contact_forces[:, 1:]
    nodal[:, -1] += sol.tip_force
    distal = nodal.flip(1).cumsum(1).flip(1)  # Σ_{j ≥ i} F_j: the load beyond element i
    stiff = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=dt)

    def chords(q):  # element displacements, Simpson's rule on the quadratic tangent (exact)
        a, b = q[:, :-1], q[:, 1:]
        return l / 6 * (quat.tangent(a) + 4 * quat.tangent(0.5 * (a + b)) + quat.tangent(b))

    delta = torch.zeros(B, n, 3, dtype=dt, requires_grad=True)
    q = torch.cat((q0[:, :1], quat.multiply(q0[:, 1:], quat.exp_map(delta))), 1)
    w = rod.curvature(q, l)
    energy = 0.5 * l * (w * w * stiff).sum((1, 2)) - (distal * chords(q)).sum((1, 2))
    (grad,) = torch.autograd.grad(energy.sum(), delta)
    scale = distal.norm(dim=-1).amax(1) * l + robot.EI / L
    return grad.norm(dim=-1).amax(1) / scale


@pytest.mark.parametrize("backend", SLOW_ON_TORCH)
def test_reported_contact_forces_balance_the_returned_shape(backend):
    """The shape is in equilibrium with exactly the forces reported: no force the solve held but
    does not report (a pulling force, or one across a gap), none reported on a moved plane."""
    g = torch.Generator().manual_seed(3)
    u = torch.rand(48, 3, generator=g, dtype=torch.float64)
    P = torch.stack((400 * u[:, 0] - 200, 1000 * u[:, 1] - 600, -150 - 650 * u[:, 2]), dim=1)
    P = P[(P.norm(dim=1) < 0.95 * ROBOT.length)]
    phi, _ = signed_distance(Cylinders.from_obstacles([E31], batch=len(P)), P[:, None, :])
    P = P[(phi > ROBOT.diameter / 2).flatten(1).all(1)]  # targets outside the inflated cylinder
    sol = tc.solve(ROBOT, P, obstacles=[E31], backend=backend)
    touch = sol.contacts.flatten(1).any(1)
    assert sol.converged.double().mean() >= 0.95 and touch.sum() >= 10
    free = tc.solve(ROBOT, P, backend=backend)
    assert float(_stationarity(ROBOT, free).max()) < 1e-9  # the check itself, on free solves
    rel = _stationarity(ROBOT, sol)[sol.converged]
    assert float(rel.max()) < 1e-5, rel
    assert (sol.contact_forces.norm(dim=-1)[sol.contacts.flatten(2).any(-1).logical_not()] == 0).all()
