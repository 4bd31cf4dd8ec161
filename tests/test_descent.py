"""The energy descent in contact (solver/descent.py): its penalty and where it ends."""

import dataclasses

import pytest
import torch

import torchcont as tc
from torchcont.compiled import bridge
from torchcont.model import initial
from torchcont.model import quaternion as quat
from torchcont.model.obstacles import Cylinders, closest_on_segments
from torchcont.model.rod import TangentTerms
from torchcont.solver import backends, descent, fallbacks
from torchcont.solver.api import _Forward, _Inverse
from torchcont.solver.residuals import State

F64 = torch.float64
E31 = [tc.Cylinder.preset("paper-e3.1")]


def _kinked(eps: float) -> torch.Tensor:
    """Two elements (units of L) down from the base, the second turned by eps about y."""
    qb = torch.tensor(tc.Robot.paper().base_quaternion, dtype=F64)
    turn = quat.exp_map(torch.tensor([0.0, eps, 0.0], dtype=F64))
    return torch.stack((qb, qb, quat.multiply(turn, qb)))[None]


def test_penalty_is_continuous_where_a_segment_point_leaves_its_end_node():
    # node 1 sits 0.05 deep in the cylinder; as the kink there turns towards the axis (|eps| ≈ 0.01),
    # the second segment's point of least φ leaves node 1. The contact loop's candidates (nodes, and
    # segment points only away from their ends) then count node 1's depth twice: Π jumped by ½κ·φ²
    cyl = Cylinders.from_obstacles([tc.Cylinder((-0.05, 0.0, -0.5), (0.0, 1.0, 0.0), 0.1)], batch=1)
    kappa = 1e3
    angles = torch.arange(-40, 41) * 5e-4
    pi = torch.tensor([float(descent._penalty(cyl, _kinked(e), 2, kappa, closest_on_segments)[0]) for e in angles])
    assert float(pi.min()) > 1.0  # in contact all along
    assert float(pi.diff().abs().max()) < 1e-3  # the jump was 1.25


def test_descent_from_the_straight_rod_leaves_the_cylinder():
    # audit3 F3: a large tip force, the straight start through the E3.1 cylinder. The descent ended
    # every stage at 13 mm penetration (the line search found no decrease past the jump of Π above),
    # and the contact loop finished it on another shape, 1,093 N·mm above the public answer
    robot = tc.Robot.paper()
    f = (torch.randn(16, 3, generator=torch.Generator().manual_seed(0), dtype=F64) * 0.6)[1:2]
    fw = _Forward.build(robot, f, None, None, 20, E31, None)
    found = descent.penalty_descent(fw.problem, initial.straight(robot, 1, 20, F64, torch.device("cpu")), fw.cyl)
    assert float(found.penetration[0]) * robot.length < 0.01  # mm
    public = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=E31)
    assert public.status.item() == tc.Status.CONVERGED
    init = dataclasses.replace(
        public, quaternions=found.quaternions, contact_multipliers=found.forces * fw.F_ref[:, None, None]
    )
    config = tc.LMConfig()
    warm = dataclasses.replace(config, contact=dataclasses.replace(config.contact, cold_restart=False))
    done = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=E31, init=init, config=warm, _stabilise=False)
    assert done.status.item() == tc.Status.CONVERGED
    energy = fallbacks._forward_energy(robot, done, f, None)
    assert float(energy[0]) < float(fallbacks._forward_energy(robot, public, f, None)[0]) + 0.01  # N·mm
    assert float((done.positions - public.positions).norm(dim=-1).max()) < 1.0  # mm


# Held-out targets (ObstacleConfig() per sample, chunk_problems seed 991, B = 1024; rows 265, 103
# and 134) that every stage before the inverse descent left failing (issue #24): a backbone whose
# free shape lies deep in a finite cylinder (STALLED), and saddles among three (UNSTABLE). Rows 265
# and 134 ended at a tip error of 7.4e-5 and 9.8e-6 mm before the descent's answers were polished.
HELD_OUT = {
    "stalled": (
        [92.6082348250422, -353.1274362415918, -401.75252916553956],
        [((56.964371990281066, -187.22818509693712, -552.2933435686),
          (-0.9377068081314913, -0.3370218064752731, 0.0843933880348098), 74.68096019353649, 2 * 124.16473057103228)],
    ),
    "unstable": (
        [421.05015017331624, -563.9323251999069, -451.5330503444401],
        [((174.0341246051881, -170.77076375427689, -478.6436075309397),
          (-0.8814574971244693, -0.24116101251207878, -0.4060468529704611), 57.6114057407177, 2 * 105.45864125374634),
         ((52.57663058320375, -234.10274801273226, -468.7659320174542),
          (-0.21493671488649482, 0.7468178054691701, -0.6293372498335169), 71.7410133417199, 2 * 141.4420797102089),
         ((246.5904490552374, -193.47466298369682, -407.846986550485),
          (-0.9759901239227965, -0.21181712398687763, -0.05076203296846954), 60.07966867017789, 344.92398787632294)],
    ),
    "unstable, polished": (
        [-469.8516967495784, -185.92979453283513, -259.17009922459783],
        [((-91.07083556527148, -28.06368696293787, -357.53798640748687),
          (0.8955622843648252, -0.27894130931228917, -0.3466409392763668), 61.96302591016966, 2 * 186.3058715456354),
         ((-106.32170661686827, -83.43098492072576, -347.98022284738266),
          (-0.5181450631278195, -0.548929867507774, -0.6558976247206311), 39.23878100258983, 2 * 132.89881807174498),
         ((-397.6165064121568, 61.93034125997545, -329.3328169929466),
          (-0.7557258036535757, 0.6194433893729542, -0.2125285793824059), 46.802197332628566, 2 * 242.60626089326368)],
    ),
}  # fmt: skip


def _held_out(name):
    target, cyls = HELD_OUT[name]
    return torch.tensor([target], dtype=F64), [tc.Cylinder(p, d, r, length) for p, d, r, length in cyls]


DESCENT = tc.LMConfig(contact=tc.ContactConfig(descent=True))  # the default
NO_DESCENT = tc.LMConfig(contact=tc.ContactConfig(descent=False))


@pytest.mark.parametrize("name", sorted(HELD_OUT))
def test_inverse_descent_converts_a_failed_held_out_target(name):
    robot = tc.Robot.paper()
    target, cyls = _held_out(name)
    before = tc.solve(robot, target, obstacles=cyls, config=NO_DESCENT)
    assert not bool(before.converged) and (name == "stalled") == (before.status.item() != tc.Status.UNSTABLE)
    sol = tc.solve(robot, target, obstacles=cyls, config=DESCENT)
    assert sol.status.item() == tc.Status.CONVERGED
    # converged to the LM tolerance (Table 2: tip error ≤ 1.3e-8 mm), not only to stall_tol (audit9 F3)
    assert float(sol.residual) <= DESCENT.tolerance(F64)
    assert float(sol.tip_error) < 1e-7 and float(sol.penetration) <= 0.01  # mm
    assert bool(sol.contacts.any()) and float(sol.contact_multipliers.min()) >= 0.0
    # stable: the restricted Hessian test on the returned answer
    case = _Inverse.build(robot, target, 20, cyls, "kkt", None)
    ok, _ = fallbacks.stability_of(case.problem, sol, case.F_ref, case.cyl, tc.LMConfig(), torch.tensor([0]),
                                   backends.select("auto", target.device, F64, "kkt", 20), blocks=False)  # fmt: skip
    assert bool(ok.all())


# Held-out row 221 (seed 991, B = 1024): the contact solve fails (MAX_ITERATIONS); the shifted step's
# descents from both starts end on answers that are not stable, the step on |H| from the answer converts it.
OLD_STEP = (
    [702.6362161717262, 596.267392300413, -96.66299398586652],
    [((503.8243692498207, 445.7969836521011, -195.6571297842782),
      (0.3863856790265353, -0.1981800578016082, -0.9007945224816559), 33.74235791398224, 322.99282349431235),
     ((461.3995154158841, 300.91123810637066, -174.29963989782658),
      (0.04517841944881027, 0.8835756431001485, 0.4661040584850836), 62.87003343135076, 462.6081319252748),
     ((93.67828528846492, 158.60794381244543, -362.4046941022075),
      (0.8173659099161932, -0.24551299173689312, -0.5211874328830982), 52.08481143042315, 207.6109072748793)],
)  # fmt: skip


def test_inverse_fallback_goes_on_to_the_old_step_where_the_shifted_step_fails(monkeypatch):
    # fallbacks.DESCENT_TRIES: the step on |H| after the shifted step, for the rows it leaves failing
    robot = tc.Robot.paper()
    target = torch.tensor([OLD_STEP[0]], dtype=F64)
    cyls = [tc.Cylinder(p, d, r, length) for p, d, r, length in OLD_STEP[1]]
    sol = tc.solve(robot, target, obstacles=cyls)
    assert sol.status.item() == tc.Status.CONVERGED and float(sol.residual) <= DESCENT.tolerance(F64)
    assert float(sol.penetration) <= 0.01 and bool(sol.contacts.any())  # mm
    monkeypatch.setattr(fallbacks, "DESCENT_TRIES", tuple(t for t in fallbacks.DESCENT_TRIES if t[1]))
    assert len(fallbacks.DESCENT_TRIES) == 2  # the shifted step from both starts
    assert tc.solve(robot, target, obstacles=cyls).status.item() != tc.Status.CONVERGED


def test_inverse_descent_goes_downhill_from_a_saddle_and_holds_the_tip():
    # issue #23's case 1: without the stability step the solve returns an S-shaped saddle round the
    # cylinder (no contact, 338 N·mm); the stable answer wraps the cylinder at 54 N·mm
    robot = tc.Robot(young_modulus=6200.0, shear_modulus=2400.0, weight_per_length=0.0)
    target = torch.tensor([[450.0, 0, -560.0]], dtype=F64)
    cyls = [tc.Cylinder((120.0, 0, -500.0), (0, 1, 0), 80.0)]
    saddle = tc.solve(robot, target, obstacles=cyls, _stabilise=False)
    assert saddle.status.item() == tc.Status.CONVERGED and not bool(saddle.contacts.any())
    case = _Inverse.build(robot, target, 20, cyls, "kkt", None)
    mu = -saddle.tip_force / case.F_ref[:, None]
    fwd = dataclasses.replace(case.problem, formulation="forward", tip_force=-mu, tip_moment=None)
    pi0 = descent._merit(fwd, case.cyl, saddle.quaternions, 1e2, 1e2, closest_on_segments)
    q = saddle.quaternions.clone()
    pi = descent._minimise(fwd, q, case.cyl, 1e2, 1e2, descent.STAGE_TOL, closest_on_segments)
    assert float(pi) < float(pi0) - 0.1  # a stage goes downhill, off the saddle
    found = descent.inverse_descent(case.problem, saddle.quaternions, case.cyl, mu)
    assert float(found.tip_miss) * robot.length < 0.05  # mm
    assert float(found.penetration) * robot.length < 0.5  # mm: ≈ force/κ at κ = 10⁵ (the exact solve ends it)
    shape = dataclasses.replace(saddle, quaternions=found.quaternions)
    e_saddle, e_found = (float(fallbacks.energy(robot, s)) for s in (saddle, shape))
    assert e_found < e_saddle - 100.0  # N·mm: the wrap (≈ 54) against the saddle (≈ 338)


def test_inverse_descent_needs_an_inverse_problem():
    robot = tc.Robot.paper()
    fw = _Forward.build(robot, torch.tensor([[0.1, 0.0, 0.1]], dtype=F64), None, None, 20, E31, None)
    with pytest.raises(ValueError, match="inverse"):
        descent.inverse_descent(fw.problem, initial.straight(robot, 1, 20, F64, torch.device("cpu")), fw.cyl,
                                torch.zeros(1, 3, dtype=F64))  # fmt: skip


def test_contact_descent_keeps_only_stable_answers(monkeypatch):
    # every answer "unstable": the descent's converged contact answers must not turn the STALLED
    # held-out target CONVERGED (the fallback offers them to the stability test, not the status)
    robot = tc.Robot.paper()
    target, cyls = _held_out("stalled")

    def unstable(problem, sol, F_ref, cyl, config, idx, backend, blocks=True):
        return torch.zeros(idx.numel(), dtype=torch.bool), None

    monkeypatch.setattr(fallbacks, "stability_of", unstable)
    before = tc.solve(robot, target, obstacles=cyls, config=NO_DESCENT)
    sol = tc.solve(robot, target, obstacles=cyls, config=DESCENT)
    assert sol.status.item() == before.status.item() != tc.Status.CONVERGED


# ---------------------------------------------------------------------------------------------
# The compiled descent (compiled/descent.py) against the torch reference
# ---------------------------------------------------------------------------------------------


def _shapes_in_contact():
    """Two forward problems under E3.1's cylinder (n = 20) and two perturbed straight shapes that
    lie 7–8 segments deep in it; a target for the tip term."""
    robot = tc.Robot.paper()
    f = (torch.randn(16, 3, generator=torch.Generator().manual_seed(0), dtype=F64) * 0.6)[1:3]
    fw = _Forward.build(robot, f, None, None, 20, E31, None)
    q0 = initial.straight(robot, 2, 20, F64, torch.device("cpu"))
    dx = 0.05 * torch.randn(2, 20, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    q = fw.problem.retract(State(q0, q0.new_zeros(2, 0)), dx, q0.new_zeros(2, 0), torch.ones(2, dtype=F64)).q
    target = torch.tensor([[0.3, 0.1, -0.8]], dtype=F64).expand(2, 3)
    return fw, q, target


@pytest.mark.parametrize("kappa, k_tip", [(1e3, 0.0), (1e4, 1e3)])
def test_compiled_newton_model_matches_torch(kappa, k_tip):
    # Π, ∇Π and the modified Hessian of one step: every term (the energy's Hessian under the
    # penalty loads, κ·GᵀG, −(p/ρ)·TᵀT, k·JᵀJ) is well above the tolerance, so dropping one fails
    fw, q, target = _shapes_in_contact()
    problem = dataclasses.replace(fw.problem, target=target) if k_tip else fw.problem
    g, H, floor = descent._model(problem, q, fw.cyl, kappa, k_tip, closest_on_segments)
    pi = descent._merit(problem, fw.cyl, q, kappa, k_tip, closest_on_segments)
    pi_c, g_c, H_c, floor_c = bridge.descent_model(problem, q, fw.cyl, kappa, k_tip)
    p = descent._penalty(fw.cyl, q, 20, kappa, closest_on_segments)[1]
    assert bool(((p > 0).sum((1, 2)) >= 5).all())  # in contact
    scale = H.abs().amax((1, 2), keepdim=True)
    assert float(((H - H_c).abs() / scale).max()) < 1e-12
    assert float(((g - g_c).abs() / g.abs().amax(1, keepdim=True)).max()) < 1e-12
    assert torch.allclose(pi, pi_c, rtol=1e-13, atol=0) and torch.allclose(floor[:, 0], floor_c, rtol=1e-13, atol=0)
    _, p, W, N, _ = descent._penalty(fw.cyl, q, 20, kappa, closest_on_segments)
    tt = TangentTerms(q, 1 / 20, problem.stiffness, problem.element_forces(State(q, q.new_zeros(2, 0))), None)
    GG, TT = descent._hessian_terms(fw.cyl, p, W, N, tt)
    assert float((TT.abs().amax((1, 2)) / scale[:, 0, 0]).min()) > 1e-6  # the smallest term, still resolved


@pytest.mark.parametrize("shifted", [False, True])
def test_compiled_descent_matches_torch(shifted):
    # the whole forward descent (4 stages) and the inverse descent (AL stages and tip rounds) from
    # issue #23's saddle, with either step: the same minimum, forces and tip multiplier
    fw, q, _ = _shapes_in_contact()
    a = descent.penalty_descent(fw.problem, q, fw.cyl, shifted=shifted)
    b = bridge.penalty_descent(fw.problem, q, fw.cyl, shifted=shifted)
    assert float((a.quaternions - b.quaternions).abs().max()) < 1e-9
    assert float((a.forces - b.forces).abs().max()) < 1e-8 and torch.allclose(a.energy, b.energy, rtol=1e-12)
    assert torch.allclose(a.penetration, b.penetration, rtol=1e-6)
    robot = tc.Robot(young_modulus=6200.0, shear_modulus=2400.0, weight_per_length=0.0)
    target = torch.tensor([[450.0, 0, -560.0]], dtype=F64)
    cyls = [tc.Cylinder((120.0, 0, -500.0), (0, 1, 0), 80.0)]
    saddle = tc.solve(robot, target, n_elements=10, obstacles=cyls, _stabilise=False)
    case = _Inverse.build(robot, target, 10, cyls, "kkt", None)
    mu = -saddle.tip_force / case.F_ref[:, None]
    a = descent.inverse_descent(case.problem, saddle.quaternions, case.cyl, mu, shifted=shifted)
    b = bridge.inverse_descent(case.problem, saddle.quaternions, case.cyl, mu, shifted=shifted)
    assert float(a.penetration) > 1e-7  # in contact
    assert float((a.quaternions - b.quaternions).abs().max()) < 1e-8
    assert float((a.tip_multiplier - b.tip_multiplier).abs().max()) < 1e-6 * float(a.tip_multiplier.abs().max())
    assert float((a.forces - b.forces).abs().max()) < 1e-6 * float(a.forces.abs().max())
    assert torch.allclose(a.tip_miss, b.tip_miss, rtol=1e-4, atol=1e-12)


def test_compiled_descent_answer_does_not_depend_on_its_batch():
    # audit8 F1: one sample per thread, nothing shared: a row's descent is bit-identical alone and
    # among other rows (the torch path's vectorised transcendentals round per batch size)
    robot = tc.Robot.paper()
    target, cyls = _held_out("unstable")
    others = target + torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, -30.0, 10.0]], dtype=F64)
    case = _Inverse.build(robot, others, 20, cyls, "kkt", None)
    q0 = initial.straight(robot, 3, 20, F64, torch.device("cpu"))
    mu = torch.zeros(3, 3, dtype=F64)
    batch = bridge.inverse_descent(case.problem, q0, case.cyl, mu)
    alone = bridge.inverse_descent(case.problem.index(torch.tensor([0])), q0[:1], case.cyl.index(torch.tensor([0])),
                                   mu[:1])  # fmt: skip
    for name in ("quaternions", "forces", "penetration", "energy", "tip_multiplier", "tip_miss"):
        assert torch.equal(getattr(batch, name)[:1], getattr(alone, name)), name


@pytest.mark.parametrize("which", ["inverse", "forward"])
def test_descent_skips_a_row_that_is_not_finite(which):
    # audit8 F3: a failed row whose answer is NaN, handed to the descent, must keep its answer and
    # status (no descent, no re-solve from a NaN start), and its batch-mate is descended as usual
    robot = tc.Robot.paper()
    target, cyls = _held_out("stalled")
    P = target.expand(2, 3).clone()
    if which == "inverse":
        case = _Inverse.build(robot, P, 20, cyls, "kkt", None)
        sol = tc.solve(robot, P, obstacles=cyls)
    else:
        f = torch.tensor([[0.3, 0.0, 0.4]], dtype=F64).expand(2, 3)
        case = _Forward.build(robot, f, None, None, 20, E31, None)
        sol = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=E31)
    sol.quaternions[1] = float("nan")
    sol.tip_force[1] = float("nan")
    sol.status[1] = int(tc.Status.DIVERGED)
    seen = []

    def resolve(rows, scale, init, config, fallbacks_, n_elements=None):
        seen.append(rows.clone())
        assert bool(torch.isfinite(init.quaternions).all())
        return init

    backend = backends.select("auto", P.device, F64, case.problem.formulation, 20)
    rows = torch.tensor([0, 1])
    if which == "inverse":
        out = fallbacks._inverse_descent(robot, sol, rows, case.problem, case.F_ref, case.cyl, tc.LMConfig(), resolve,
                                         "answer", backend)  # fmt: skip
    else:
        out = fallbacks._descent(robot, sol, rows, case.problem, case.F_ref, case.cyl, tc.LMConfig(), resolve, "answer",
                                 backend)  # fmt: skip
    assert [r.tolist() for r in seen] == [[0]]
    assert out.status[1].item() == tc.Status.DIVERGED and int(out.iterations[1]) == 0
    assert bool(torch.isnan(out.quaternions[1]).all()) and bool(torch.isfinite(out.quaternions[0]).all())


def test_torch_descent_ignores_an_absent_slot_holding_nan():
    # audit9 F2: Cylinders allows NaN in an absent slot; the torch descent multiplied its zero force
    # by the slot's NaN normal, t and radius, and stalled (the compiled kernel skips absent slots)
    robot = tc.Robot.paper()
    c = tc.Cylinders.from_obstacles([tc.Cylinder.preset("paper-e3.1")], batch=1)
    nan = float("nan")

    def pad(x):
        return torch.cat([x, torch.full_like(x[:, :1], nan)], 1)

    cyl = tc.Cylinders(pad(c.point), pad(c.direction), pad(c.radius), pad(c.half_length),
                       torch.tensor([[True, False]]), pad(c.rounding))  # fmt: skip
    target = torch.tensor([[0.3, 0.0, 0.4]], dtype=F64)
    padded = _Forward.build(robot, target, None, None, 20, cyl, None)
    alone = _Forward.build(robot, target, None, None, 20, c, None)
    q = initial.straight(robot, 1, 20, F64, torch.device("cpu"))
    g, H, _ = descent._model(padded.problem, q, padded.cyl, 1e3, 0.0, closest_on_segments)
    assert bool(torch.isfinite(g).all() & torch.isfinite(H).all())
    a = descent.penalty_descent(padded.problem, q, padded.cyl)
    b = descent.penalty_descent(alone.problem, q, alone.cyl)
    torch.testing.assert_close(a.quaternions, b.quaternions, rtol=0, atol=1e-12)
