"""The active-set finish of the contact solve (solver/active_set.py, compiled/active_set.py)."""

import dataclasses

import pytest
import torch

import torchcont as tc
from tests.conftest import SLOW_ON_TORCH
from tests.test_compiled import CONTACT_TARGETS, _assert_same_answer, _assert_same_loop, _copy
from tests.test_contact import _stationarity
from torchcont.compiled import bridge
from torchcont.model.obstacles import Cylinders, signed_distance
from torchcont.solver import active_set, backends
from torchcont.solver.status import Status

ROBOT = tc.Robot.paper()
E31 = tc.Cylinder.preset("paper-e3.1")
PEN = 1e-2  # mm, ContactConfig.penetration_tol
TABLE2 = tc.LMConfig(contact=tc.ContactConfig(method="table2"))
ACTIVE = tc.LMConfig(contact=tc.ContactConfig(method="active_set"))


def _targets(count=48, seed=3):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(count, 3, generator=g, dtype=torch.float64)
    P = torch.stack((400 * u[:, 0] - 200, 1000 * u[:, 1] - 600, -150 - 650 * u[:, 2]), dim=1)
    P = P[(P.norm(dim=1) < 0.95 * ROBOT.length)]
    phi, _ = signed_distance(Cylinders.from_obstacles([E31], batch=len(P)), P[:, None, :])
    return P[(phi > ROBOT.diameter / 2).flatten(1).all(1)]  # outside the inflated cylinder


@pytest.fixture(scope="module")
def touching():
    """Converged answers (active-set method) of targets whose shape touches the E3.1 cylinder."""
    P = _targets()
    sol = tc.solve(ROBOT, P, obstacles=[E31], config=ACTIVE)
    keep = sol.converged & sol.contacts.flatten(1).any(1)
    assert int(keep.sum()) >= 10
    return P[keep], sol.index(keep)


def test_contact_config_method_is_checked():
    assert tc.ContactConfig().method == "active_set" and tc.ContactConfig().descent  # the defaults (docs/model.md)
    with pytest.raises(ValueError, match="method must be one of"):
        tc.ContactConfig(method="newton")
    with pytest.raises(ValueError, match="finish_iterations"):
        tc.ContactConfig(finish_iterations=0)


@pytest.mark.parametrize("backend", SLOW_ON_TORCH)
def test_its_own_answer_comes_back_unchanged_without_an_iteration(touching, backend):
    """The answer holds each contact on the exact surface with the forces it reports, at its exact
    contact points: a solve started from it (init=) finds it balanced before iterating and returns
    it as it is (on tangent planes put at the previous shape's points it took a median of two LM
    iterations and moved by up to 0.44 mm)."""
    P, sol = touching
    again = tc.solve(ROBOT, P, obstacles=[E31], init=sol, backend=backend, config=ACTIVE)
    assert bool(again.converged.all())
    assert (again.iterations == 0).all(), again.iterations
    torch.testing.assert_close(again.positions, sol.positions, rtol=0, atol=1e-6)  # mm
    torch.testing.assert_close(again.contact_forces, sol.contact_forces, rtol=0, atol=1e-9)  # N


def test_a_neighbour_start_converges_in_a_few_iterations(touching):
    """From the answer of a target 10–30 mm away, with its contact set and forces."""
    P, sol = touching
    g = torch.Generator().manual_seed(5)
    step = torch.randn(len(P), 3, generator=g, dtype=torch.float64)
    step *= (10 + 20 * torch.rand(len(P), 1, generator=g, dtype=torch.float64)) / step.norm(dim=1, keepdim=True)
    P2 = P + step
    phi, _ = signed_distance(Cylinders.from_obstacles([E31], batch=len(P2)), P2[:, None, :])
    ok = (phi > ROBOT.diameter / 2).flatten(1).all(1) & (P2.norm(dim=1) < 0.97 * ROBOT.length)
    new = tc.solve(ROBOT, P2[ok], obstacles=[E31], init=sol.index(ok), config=ACTIVE)
    old = tc.solve(ROBOT, P2[ok], obstacles=[E31], init=sol.index(ok), config=TABLE2)
    assert new.converged.double().mean() >= 0.95
    # on tangent planes these took a median of 6 (the obstacle benchmark's B = 1024: 4, Table 2's 7–8)
    assert new.iterations.double().median() <= 5, new.iterations
    assert new.iterations.double().median() < old.iterations.double().median()
    assert new.iterations.double().mean() < old.iterations.double().mean()


@pytest.mark.parametrize("backend", SLOW_ON_TORCH)
def test_the_answer_balances_its_forces_and_meets_the_acceptance(touching, backend):
    """Stationarity under the reported forces (autograd of the rod's energy), forces ≥ 0 along the
    outward normals and only at contacts, penetration ≤ 0.01 mm, for a warm and a cold answer."""
    P, sol = touching
    g = torch.Generator().manual_seed(9)
    warm = tc.solve(ROBOT, P + 15 * torch.randn(len(P), 3, generator=g, dtype=torch.float64).clamp(-1, 1),
                    obstacles=[E31], init=sol, backend=backend, config=ACTIVE)  # fmt: skip
    for s in (sol, warm):
        conv = s.converged
        assert conv.double().mean() >= 0.9
        assert float(_stationarity(ROBOT, s)[conv].max()) < 1e-5
        assert float(s.penetration[conv].max()) <= PEN + 1e-9
        assert (s.contact_multipliers >= 0).all()
        f = s.contact_forces.norm(dim=-1)
        assert (f[~s.contacts.any(-1)] == 0).all()
        # each node force points away from the cylinder's axis (outward)
        axis = torch.tensor(E31.direction, dtype=torch.float64)
        axis = axis / axis.norm()
        rel = s.positions - torch.tensor(E31.point, dtype=torch.float64)
        radial = rel - (rel @ axis)[..., None] * axis
        assert ((s.contact_forces * radial).sum(-1)[s.contacts.any(-1)] > 0).all()


def _captured_finishes(monkeypatch, run):
    """The arguments of every finish that ``run()`` starts on the compiled backend."""
    real, calls = bridge.finish_contact, []

    def spy(problem, start, cyl, config, contact, active, length, forces):
        calls.append((problem, _copy(start), cyl, config, contact, active.clone(), length, forces.clone()))
        return real(problem, start, cyl, config, contact, active, length, forces)

    with monkeypatch.context() as m:
        m.setattr(bridge, "finish_contact", spy)
        contact = backends._contact(bridge.solve_contact, spy)
        m.setattr(backends, "COMPILED", dataclasses.replace(backends.COMPILED, solve_contact=contact))
        run()
    return calls


def _both(call):
    problem, start, cyl, config, contact, active, length, forces = call
    got = bridge.finish_contact(problem, _copy(start), cyl, config, contact, active, length, forces)
    want = active_set.finish(problem, _copy(start), cyl, config, contact, active, length, forces)
    return got, want


def _warm_finish_call(monkeypatch, P):
    """The arguments (a list) of the first finish of a warm start from the answers of P, moved by
    (20, −15, 10) mm."""
    first = tc.solve(ROBOT, P, obstacles=[E31], config=ACTIVE)
    step = torch.tensor([20.0, -15.0, 10.0])
    calls = _captured_finishes(
        monkeypatch, lambda: tc.solve(ROBOT, P + step, obstacles=[E31], init=first, config=ACTIVE)
    )
    return list(calls[0])


def test_compiled_finish_takes_the_same_steps_as_the_torch_finish(monkeypatch):
    """A warm start from neighbours' answers, one sample left out: the first two solves step for
    step, then the whole finish to its tolerance."""
    P = torch.tensor(CONTACT_TARGETS, dtype=torch.float64)
    call = _warm_finish_call(monkeypatch, P)
    call[5] = call[5].clone()
    call[5][3] = False
    two = list(call)
    two[4] = dataclasses.replace(call[4], finish_iterations=2)
    got, want = _both(tuple(two))
    assert bool(got.node_contacts.any())
    _assert_same_loop(got, want)
    assert got.outer[3] == 0 and got.result.status[3] == call[1].status[3]
    got, want = _both(tuple(call))
    assert int((got.result.status == int(Status.CONVERGED)).sum()) >= len(P) - 2
    _assert_same_answer(got, want, mm=1e-4)


def test_a_sample_whose_solve_fails_leaves_the_finish(monkeypatch):
    """Solves of one LM iteration fail (neither converged nor stalled below stall_tol): after
    FINISH_FAILURES of them a sample leaves the finish (for Table 2's loop), not after
    finish_iterations, on both backends alike."""
    P = torch.tensor(CONTACT_TARGETS, dtype=torch.float64)
    call = _warm_finish_call(monkeypatch, P)
    call[4] = dataclasses.replace(call[4], inner_max_iterations=1)
    got, want = _both(tuple(call))
    failed = got.result.status != int(Status.CONVERGED)
    assert bool(failed.any())
    assert call[4].finish_iterations > active_set.FINISH_FAILURES
    assert (got.outer[failed] == active_set.FINISH_FAILURES).all()
    torch.testing.assert_close(got.outer, want.outer)
    torch.testing.assert_close(got.result.status, want.result.status)


def test_table2_stays_available_and_reproduce_uses_it():
    from torchcont.reproduce import experiments

    assert experiments.EXP3_CONFIG.contact.method == "table2"
    P = torch.tensor(CONTACT_TARGETS[:4], dtype=torch.float64)
    a = tc.solve(ROBOT, P, obstacles=[E31], config=TABLE2)
    b = tc.solve(ROBOT, P, obstacles=[E31], config=ACTIVE)
    assert bool(a.converged.all()) and bool(b.converged.all())
    # the same answers to the acceptance: a segment contact's point is re-centred by the finish
    torch.testing.assert_close(a.positions, b.positions, rtol=0, atol=1.0)  # mm


def _exact_problem(n=6, seed=0, where="mantle"):
    """A kkt problem of n elements, a random shape and two exact contact slots on one cylinder: node
    3 and the interior point of segment 3 (the cylinder put 0.01 L beyond that point). ``where``:
    "mantle" an infinite cylinder; "rim" a finite one inflated by 0.02 L (Cylinders.scaled) whose
    core cap lies just before segment 3, so both points face the rounded rim; "cap" the same
    cylinder turned so that nodes 3 and 4 face a cap."""
    from torchcont.model import rod
    from torchcont.solver.residuals import RodProblem, State

    g = torch.Generator().manual_seed(seed)
    q = torch.zeros(1, n + 1, 4, dtype=torch.float64)
    q[..., 0] = 1
    q[:, 1:] += 0.3 * torch.randn(1, n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    q[:, 0] = torch.tensor([1.0, 0, 0, 0])
    pos = rod.positions(q, 1.0 / n, torch.zeros(3, dtype=torch.float64))[0]
    axis = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    axis = axis / axis.norm()
    d3 = pos[4] - pos[3]
    side = torch.linalg.cross(axis, d3)
    point = 0.5 * (pos[3] + pos[4]) + 0.06 * side / side.norm()
    order = torch.tensor([[2, n + 3]])  # obstacle 0: node 3, segment 3
    if where == "mantle":
        cyl = Cylinders.from_obstacles([tc.Cylinder(tuple(point.tolist()), tuple(axis.tolist()), 0.05)], batch=1)
    elif where == "rim":  # raw radius 0.03, core cap 0.005 before the nearer end of segment 3
        ends = torch.stack(((pos[3] - point) @ axis, (pos[4] - point) @ axis))
        centre = point - (0.1 + 0.005 - float(ends.min())) * axis
        raw = tc.Cylinder(tuple(centre.tolist()), tuple(axis.tolist()), 0.03, length=0.2)
        cyl = Cylinders.from_obstacles([raw], batch=1).scaled(torch.zeros(3, dtype=torch.float64), 1.0, 0.02)
    else:  # a cap facing nodes 3 and 4 from 0.01 L beyond their mean axial position
        ax = d3 / d3.norm()
        centre = 0.5 * (pos[3] + pos[4]) - (float((pos[4] - pos[3]) @ ax) / 2 + 0.01 + 0.3) * ax
        raw = tc.Cylinder(tuple(centre.tolist()), tuple(ax.tolist()), 0.5, length=0.6)
        cyl = Cylinders.from_obstacles([raw], batch=1).scaled(torch.zeros(3, dtype=torch.float64), 1.0, 0.02)
        order = torch.tensor([[2, 3]])
    m = 2
    f64 = dict(dtype=torch.float64)
    problem = RodProblem(
        "kkt", n, torch.tensor([[0.5, 0.6, 0.4]], **f64), 0.3 * torch.randn(1, n, 3, generator=g, **f64),
        target=torch.zeros(1, 3, **f64), contact_weights=torch.zeros(1, m, n, **f64),
        contact_normals=torch.zeros(1, m, 3, **f64), contact_offsets=torch.zeros(1, m, **f64),
        contact_multipliers=torch.tensor([[0.2, 0.3]], **f64), contact_rho=torch.tensor([1e4], **f64),
    )  # fmt: skip
    problem = active_set.exact_slots(problem, cyl, order, torch.ones(1, m, dtype=torch.bool), n)
    mu = 0.1 * torch.randn(1, 3, generator=g, **f64)
    y = torch.cat((mu, torch.tensor([[0.25, 0.35]], **f64), torch.zeros(1, problem.n_contacts - m, **f64)), 1)
    return problem, State(q, y)


def _fd_node_rows(problem, state, eps=1e-6):
    """∂Fn/∂δ (3n, 3n) by central differences in the chart q_j ⊗ Exp(δ_j)."""
    n = problem.n
    out = torch.zeros(3 * n, 3 * n, dtype=torch.float64)
    for j in range(n):
        for k in range(3):
            dx = torch.zeros(1, n, 3, dtype=torch.float64)
            dx[0, j, k] = eps
            zero = torch.zeros_like(state.y)
            one = torch.ones(1, dtype=torch.float64)
            Fp = problem.evaluate(problem.retract(state, dx, zero, one), jacobian=False)[0]
            Fm = problem.evaluate(problem.retract(state, -dx, zero, one), jacobian=False)[0]
            out[:, 3 * j + k] = ((Fp - Fm) / (2 * eps)).flatten()
    return out


def test_exact_rows_carry_the_geometric_stiffness_of_the_turning_normal_and_the_sliding_point():
    """The node rows' dependence on the contact geometry (the normal that turns with the contact
    point, a segment's closest point that slides) is the stiffness slots' Σ κ·z zᵀ, against finite
    differences of the exact rows minus those of the same planes held fixed; the contact rows'
    Jacobian is n·∂r_c/∂δ (the envelope theorem)."""
    problem, state = _exact_problem()
    n, m = problem.n, 2
    at, geometry = problem.on_shape(state.q)
    terms = geometry[0]
    assert terms[-1][2][0, :m].tolist() == [-1.0, -1.0] and bool((terms[-2][2][0, :m] != 0).tolist() == [False, True])
    assert terms[-4][2][0, :m].tolist() == [0.0, 0.0]  # a node and a segment's interior point, on the mantle
    fixed = dataclasses.replace(at, contact_geometry=None)
    G = _fd_node_rows(problem, state) - _fd_node_rows(fixed, state)
    _, Ft, J = problem.evaluate(state)
    rho = float(problem.contact_rho)
    Jt, Jy = J.Jt[0, :, 3:], J.Jy[0, :, :, 3:]  # (n, slots, 3), (n, 3, slots): contact rows and columns
    K = sum(-rho * torch.outer(Jy[:, :, a].flatten(), Jt[:, a].flatten()) for a in range(m, problem.n_contacts))
    assert float(G.abs().max()) > 1e-3  # the geometry matters here
    torch.testing.assert_close(K, G, rtol=0, atol=1e-7)
    assert (Ft[0, 3 + m :] == 0).all()  # the stiffness slots' rows
    # the contact rows: φ + (f − λ)/ρ, their Jacobian against finite differences
    eps = 1e-6
    for j in range(n):
        for k in range(3):
            dx = torch.zeros(1, n, 3, dtype=torch.float64)
            dx[0, j, k] = eps
            zero, one = torch.zeros_like(state.y), torch.ones(1, dtype=torch.float64)
            Fp = problem.evaluate(problem.retract(state, dx, zero, one), jacobian=False)[1][0, 3 : 3 + m]
            Fm = problem.evaluate(problem.retract(state, -dx, zero, one), jacobian=False)[1][0, 3 : 3 + m]
            torch.testing.assert_close(Jt[j, :m, k], (Fp - Fm) / (2 * eps), rtol=0, atol=1e-8)


@pytest.mark.parametrize("where", ["rim", "cap"])
def test_exact_rows_carry_the_geometric_stiffness_on_the_rounded_rim_and_none_on_a_cap(where):
    """On the rim of a finite cylinder inflated by the robot's ball (a torus about the core's rim
    circle) the normal also turns in the meridian plane (curvature 1/(φ + d/2)) and about the axis
    with n_r/ρ: the stiffness slots (−1, −4, and −2 for the sliding point) against finite
    differences, as on the mantle; on a flat cap there is none."""
    problem, state = _exact_problem(where=where)
    m = 2
    cand = problem.contact_geometry[0, :, 8].tolist()
    assert cand.count(-4.0) == m  # one meridian slot per contact on a finite, rounded cylinder
    at, (terms, _) = problem.on_shape(state.q)
    fixed = dataclasses.replace(at, contact_geometry=None)
    G = _fd_node_rows(problem, state) - _fd_node_rows(fixed, state)
    _, Ft, J = problem.evaluate(state)
    rho = float(problem.contact_rho)
    Jt, Jy = J.Jt[0, :, 3:], J.Jy[0, :, :, 3:]
    K = sum(-rho * torch.outer(Jy[:, :, a].flatten(), Jt[:, a].flatten()) for a in range(m, problem.n_contacts))
    if where == "rim":
        assert (terms[-4][2][0, :m] == -1).all() and float(terms[-2][2][0, 1]) != 0  # on the rim, sliding
        assert float(G.abs().max()) > 1e-3
    else:
        assert (terms[-1][2][0, :m] == 0).all() and (terms[-4][2][0, :m] == 0).all()  # flat: none
        assert float(K.abs().max()) == 0
    torch.testing.assert_close(K, G, rtol=0, atol=1e-7)
    assert (Ft[0, 3 + m :] == 0).all()


def test_compiled_finish_matches_the_torch_finish_on_the_rounded_rim(monkeypatch):
    """A finite cylinder (300 mm) that the answers touch at its rounded rim or caps: from the
    neighbours' answers, the first two solves of both finishes step for step (the stiffness slots
    −1, −2, −4 of assembly.exact_planes against RodProblem._stiffness_slots), every sample in
    contact at the rim or a cap."""
    cyl = tc.Cylinder((0.0, 150.0, -377.9 + 1.42 * 150), (0.0, 1.0, 1.42), 70.0, length=300.0)
    P = torch.tensor(CONTACT_TARGETS, dtype=torch.float64)
    first = tc.solve(ROBOT, P, obstacles=[cyl], config=ACTIVE)
    c = Cylinders.from_obstacles([cyl], batch=1).scaled(torch.zeros(3, dtype=torch.float64), 1.0, ROBOT.diameter / 2)
    ax = ((first.positions - c.point[0, 0]) @ c.direction[0, 0]).abs()
    beyond = (ax > float(c.half_length[0, 0] - c.rounding[0, 0])) & first.contacts.any(-1)
    assert bool(beyond.any())  # contacts beyond the straight mantle: the rim or a cap
    step = torch.tensor([10.0, -10.0, 5.0])
    calls = _captured_finishes(
        monkeypatch, lambda: tc.solve(ROBOT, P + step, obstacles=[cyl], init=first, config=ACTIVE)
    )
    call = list(calls[0])
    two = list(call)
    two[4] = dataclasses.replace(call[4], finish_iterations=2)
    got, want = _both(tuple(two))
    assert bool(got.node_contacts.any())
    # a solve that ends at the rounding floor (residual ~1e-11, the tolerance) may take one more
    # iteration on one backend; everything else is step for step
    assert (got.result.iterations - want.result.iterations).abs().max() <= 1
    got.result.iterations = want.result.iterations
    _assert_same_loop(got, want)


# The obstacle benchmark's cases (benchmarks/solve_throughput.py OBSTACLE_SETS)
THREE = [E31, tc.Cylinder.preset("paper-e3.2"), tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0)]


def _workspace_targets(obstacles, count, seed=0):
    """The benchmark's targets (benchmarks/common.workspace_targets): uniform directions below the
    base, 0.3–0.95 L, outside every inflated cylinder."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(4 * count, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    d[:, 2] = -d[:, 2].abs()
    P = d * (0.3 + 0.65 * torch.rand(4 * count, 1, generator=g, dtype=torch.float64)) * ROBOT.length
    phi, _ = signed_distance(Cylinders.from_obstacles(obstacles, batch=len(P)), P[:, None, :])
    return P[(phi > ROBOT.diameter / 2).flatten(1).all(1)][:count]


@pytest.mark.parametrize("obstacles", [[E31], THREE], ids=["one", "three"])
def test_a_cold_start_reaches_the_answers_of_the_whole_loop_then_the_finish(obstacles):
    """The cold path (``finish_after`` outer iterations of Table 2's loop, then the finish) against
    the old one (all ``max_outer`` of them first): as many converged, the same answers on the
    samples both converge (a target near a bifurcation may settle on the other side of a
    cylinder: at most one in 48 moves by more than 0.1 mm), every answer meeting the acceptance
    (stationarity with the reported forces, forces ≥ 0 and only at contacts, penetration)."""
    P = _workspace_targets(obstacles, 48, seed=11)
    new_cfg = ACTIVE
    assert new_cfg.contact.finish_after < new_cfg.contact.max_outer
    old_cfg = tc.LMConfig(contact=dataclasses.replace(ACTIVE.contact, finish_after=ACTIVE.contact.max_outer))
    new = tc.solve(ROBOT, P, obstacles=obstacles, config=new_cfg)
    old = tc.solve(ROBOT, P, obstacles=obstacles, config=old_cfg)
    touching = new.contacts.flatten(1).any(1)
    assert int(touching.sum()) >= 24
    assert int(new.converged.sum()) >= int(old.converged.sum())
    both = new.converged & old.converged
    moved = (new.positions - old.positions).norm(dim=-1).amax(1)[both]
    assert int((moved > 0.1).sum()) <= 1, moved  # mm
    assert float(moved.median()) < 1e-3
    conv = new.converged
    assert float(_stationarity(ROBOT, new)[conv].max()) < 1e-5
    assert float(new.penetration[conv].max()) <= PEN + 1e-9
    assert (new.contact_multipliers >= 0).all()
    assert (new.contact_forces.norm(dim=-1)[~new.contacts.any(-1)] == 0).all()
    # the answers are the finish's: a solve started from them costs no iteration (but where the
    # finish failed and the loop's answer stands: one in 42 here, a few iterations)
    again = tc.solve(ROBOT, P[conv & touching], obstacles=obstacles, init=new.index(conv & touching), config=ACTIVE)
    assert int((again.iterations > 0).sum()) <= 1 and int(again.iterations.max()) <= 5, again.iterations


def test_a_cold_start_hands_what_the_finish_leaves_to_the_rest_of_the_loop(monkeypatch):
    """A sample that the finish does not converge goes on with Table 2's loop from the loop's own
    state, for the outer iterations it has left (one the loop had converged keeps that answer);
    its iterations count all three, and its answer is the loop's."""
    P = torch.tensor(CONTACT_TARGETS[:4], dtype=torch.float64)
    real = bridge.finish_contact
    calls = []

    def failing(problem, start, cyl, config, contact, active, length, forces):
        out = real(problem, start, cyl, config, contact, active, length, forces)
        out.result.status = torch.where(active, int(Status.MAX_ITERATIONS), out.result.status)
        calls.append(active.clone())
        return out

    loops = []
    real_loop = bridge.solve_contact

    def loop(problem, start, cyl, config, contact, active, length, multipliers=None):
        out = real_loop(problem, start, cyl, config, contact, active, length, multipliers)
        loops.append((contact.max_outer, multipliers is not None, active.clone(), out.result.status.clone()))
        return out

    with monkeypatch.context() as m:
        contact = backends._contact(loop, failing)
        m.setattr(backends, "COMPILED", dataclasses.replace(backends.COMPILED, solve_contact=contact))
        sol = tc.solve(ROBOT, P, obstacles=[E31], config=ACTIVE, _fallback=False)
    k, K = ACTIVE.contact.finish_after, ACTIVE.contact.max_outer
    assert len(loops) == 2 and len(calls) == 1
    assert loops[0][:2] == (k, False)  # the loop's first k outer iterations from the free solution
    assert loops[1][:2] == (K - k, True)  # then the rest, from its state and multipliers
    handed = loops[1][2]
    assert bool(handed.any()) and torch.equal(handed, calls[0] & (loops[0][3] != int(Status.CONVERGED)))
    table2 = tc.solve(ROBOT, P, obstacles=[E31], config=TABLE2, _fallback=False)
    assert bool(sol.converged.all()) and bool(table2.converged.all())
    assert (sol.iterations[handed] > table2.iterations[handed]).all()  # loop, finish and loop again
    # the same contact equilibrium as the loop's, to its acceptance (0.01 mm)
    torch.testing.assert_close(sol.positions, table2.positions, rtol=0, atol=0.1)  # mm


def test_a_cold_start_with_many_contacts_left_unconverged_skips_the_finish(monkeypatch):
    """A sample that the loop's first outer iterations leave unconverged with more than
    ``FINISH_MAX_CONTACTS`` contacts goes on with the loop's remaining outer iterations without
    the finish (which converged none of them); the loop's converged samples in contact are still
    polished, and every sample converges as with Table 2."""
    P = torch.tensor(CONTACT_TARGETS[:4], dtype=torch.float64)
    real, real_loop = bridge.finish_contact, bridge.solve_contact
    calls, loops = [], []

    def fin(problem, start, cyl, config, contact, active, length, forces):
        calls.append(active.clone())
        return real(problem, start, cyl, config, contact, active, length, forces)

    def loop(problem, start, cyl, config, contact, active, length, multipliers=None):
        out = real_loop(problem, start, cyl, config, contact, active, length, multipliers)
        loops.append((active.clone(), out.result.status.clone(), (out.multipliers > 0).flatten(1).sum(1)))
        return out

    with monkeypatch.context() as m:
        m.setattr(active_set, "FINISH_MAX_CONTACTS", 0, raising=False)  # every unconverged one has more
        contact = backends._contact(loop, fin)
        m.setattr(backends, "COMPILED", dataclasses.replace(backends.COMPILED, solve_contact=contact))
        sol = tc.solve(ROBOT, P, obstacles=[E31], config=ACTIVE, _fallback=False)
    first, status, contacts = loops[0]
    unfinished = first & (status != int(Status.CONVERGED))
    assert bool(unfinished.any()) and bool((contacts[unfinished] > 0).all())
    polished = first & ~unfinished & (contacts > 0)
    assert len(calls) == (1 if bool(polished.any()) else 0)
    if calls:
        assert torch.equal(calls[0], polished)
    assert len(loops) == 2 and torch.equal(loops[1][0], unfinished)  # straight to the rest of the loop
    assert bool(sol.converged.all())


@pytest.mark.parametrize("max_outer", [4, 5, 6, 7])
def test_the_contact_limit_keeps_the_finish_where_few_outer_iterations_are_left(max_outer):
    """Where the loop has fewer than ``FINISH_SKIP_LEFT`` outer iterations left after the finish, a
    sample with many contacts still gets the finish (audit5 F1 and audit6 F3: a 10-contact E3.1
    sample came back MAX_ITERATIONS or STALLED instead of CONVERGED with 0–3 left)."""
    P = _targets(40, seed=5)[15:16]
    cfg = tc.LMConfig(contact=tc.ContactConfig(method="active_set", max_outer=max_outer))
    sol = tc.solve(ROBOT, P, obstacles=[E31], config=cfg, _fallback=False)
    assert sol.status.tolist() == [int(Status.CONVERGED)]


@pytest.mark.parametrize("backend", SLOW_ON_TORCH)
def test_a_cold_start_reports_infeasible_and_unreachable_targets_as_such(backend):
    """Targets inside the cylinder or beyond the robot's length are INFEASIBLE without a solve; one
    straight below the base behind the cylinder, 0.99 L away, has no equilibrium (the backbone
    cannot wrap the cylinder with 1 % slack) and ends unconverged with its penetration after the
    loop, the finish and the fallbacks; none of them disturbs the others."""
    good = torch.tensor(CONTACT_TARGETS[:2], dtype=torch.float64)
    bad = torch.tensor([[0.0, 0.0, -377.9], [0.0, 0.0, -1100.0], [0.0, 0.0, -990.0]], dtype=torch.float64)
    sol = tc.solve(ROBOT, torch.cat((good, bad)), obstacles=[E31], config=ACTIVE, backend=backend)
    alone = tc.solve(ROBOT, good, obstacles=[E31], config=ACTIVE, backend=backend)
    assert sol.status[:4].tolist() == [0, 0, int(Status.INFEASIBLE), int(Status.INFEASIBLE)]
    assert int(sol.status[4]) in (int(Status.STALLED), int(Status.MAX_ITERATIONS))
    assert float(sol.penetration[4]) > PEN
    assert torch.isfinite(sol.positions).all()
    torch.testing.assert_close(sol.positions[:2], alone.positions, rtol=0, atol=1e-5)  # mm


@pytest.mark.parametrize("backend", SLOW_ON_TORCH)
def test_forward_contact_solves_the_loop_leaves_are_finished(backend):
    """Tip forces of inverse contact solves whose forward solve from the default start ran out of
    Table 2's outer iterations (a segment's contact point sliding 0.02–0.4 mm off its plane): the
    finish from the loop's state converges them, stable, balanced and outside the cylinder."""
    f = torch.tensor(
        [[-0.08374886647311847, -0.2783580883672843, 1.773948674718432],
         [-0.04387699090693713, 0.3092836322854771, 0.9359304823699189],
         [0.033926601554621176, 0.5630468028097669, 1.1705086078435374],
         [-0.014193013160430768, 0.6062971505735757, 1.6730594693268583]], dtype=torch.float64,
    )  # fmt: skip
    sol = tc.equilibrium(ROBOT, tip_force=f, n_elements=20, obstacles=[E31], backend=backend)
    assert bool(sol.converged.all()), sol.status
    assert float(_stationarity(ROBOT, sol).max()) < 1e-5
    assert float(sol.penetration.max()) <= PEN + 1e-9
    assert (sol.contact_multipliers >= 0).all() and bool(sol.contacts.any(-1).any(-1).all())


def test_resume_retry_of_the_active_set_method_runs_table2_first_from_the_failed_answer():
    """fallbacks.contact_retries: the resume (a warm start from the failed answer) runs Table 2's
    loop first (``finish_first=False``, then the polish); a finish from that answer, which the
    finish has just failed from or skipped, converged 6 of 64 held-out samples at the largest cost
    of the finish after the first polish (docs/model.md). The damping retry is a cold start."""
    from torchcont.solver import fallbacks

    P = _targets(count=8)[:2]
    sol = tc.solve(ROBOT, P, obstacles=[E31], config=ACTIVE)
    sol.status[1] = int(Status.STALLED)
    calls = []

    def resolve(rows, targets, init, config, fallback):
        calls.append((rows.clone(), init, config.contact))
        return sol.index(rows)  # fails again: every retry runs

    fallbacks.contact_retries(sol, torch.ones(2, dtype=torch.bool), ACTIVE, resolve)
    assert len(calls) == 2
    (rows, init, resume), (_, init2, damping) = calls
    assert rows.tolist() == [1] and init is not None and init2 is None
    assert resume.method == "active_set" and not resume.finish_first and not resume.cold_restart
    assert damping.method == "active_set" and damping.finish_first and not damping.marquardt


def test_finish_first_false_runs_the_loop_then_polishes_to_an_answer_that_costs_nothing(touching):
    """ContactConfig.finish_first=False (the resume retry): Table 2's warm start first — from an own
    answer it iterates, where the finish first costs nothing — then the finish polishes what the
    loop converged in contact, so the next solve from that answer costs no iteration again."""
    P, sol = touching
    loop_first = tc.LMConfig(contact=tc.ContactConfig(method="active_set", finish_first=False))
    again = tc.solve(ROBOT, P, obstacles=[E31], init=sol, config=loop_first)
    assert bool(again.converged.all())
    assert int(again.iterations.sum()) > 0  # the loop ran: its multiplier updates move the start
    assert float(again.penetration.max()) <= PEN
    third = tc.solve(ROBOT, P, obstacles=[E31], init=again, config=ACTIVE)
    assert bool(third.converged.all())
    assert (third.iterations == 0).all(), third.iterations
    with pytest.raises(TypeError, match="finish_first must be a bool"):
        tc.ContactConfig(finish_first=1)
