"""Stability of converged answers (issue #23), against the independent rod of tests/rod_reference.py."""

import dataclasses

import numpy as np
import pytest
import torch
from rod_reference import RodReference

import torchcont as tc
from torchcont.compiled import bridge, layout
from torchcont.model import initial, rod
from torchcont.model import quaternion as quat
from torchcont.model.obstacles import Cylinders, closest_on_segments, signed_distance
from torchcont.solver import backends, descent, fallbacks, stability
from torchcont.solver.inputs import robot_tensors, scaled_loads, scaled_obstacles
from torchcont.solver.residuals import RodProblem, State

STIFF = tc.Robot(young_modulus=6200.0, shear_modulus=2400.0, weight_per_length=0.0)
WRAP = tc.LMConfig(contact=tc.ContactConfig(method="table2", descent=False))  # issue #23's stability step alone
SOFT_HEAVY = tc.Robot(young_modulus=620.0, shear_modulus=240.0)  # 100× the paper's E and G, its weight
WEIGHTLESS = tc.Robot(weight_per_length=0.0)
ONE = [tc.Cylinder((120.0, 0, -500.0), (0, 1, 0), 80.0)]
TWO = [tc.Cylinder((150.0, 0, -400.0), (0, 1, 0), 60.0), tc.Cylinder((-100.0, 100, -700.0), (1, 0, 0), 50.0)]
F64 = torch.float64


def _reference(robot, sol, target=None, tip_force=None, cylinders=()):
    """The reference rod (100 segments) solved from torchcont's shape."""
    ref = RodReference(robot, 100)
    return ref.solve(target=target, tip_force=tip_force, cylinders=cylinders, x0=ref.kappa_from_positions(sol))


# ------------------------------------------------------------------------------------------------
# The two cases of the issue
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [20, 40, 80])
def test_inverse_solve_around_a_cylinder_is_not_the_s_shaped_saddle(n):
    """Issue #23, case 1: n = 20 returned CONVERGED an S-shape (338 N·mm, a restricted Hessian
    eigenvalue of −58) instead of wrapping the cylinder (54 N·mm). With Table 2's loop and no
    energy descent the stability step finds the wrap; the default (the active-set method and the
    descent) ends at n = 20 and 40 on an out-of-plane shape that barely touches (≈ 60.5 N·mm: below
    the S's; below the wrap's 62.8 at n = 20, above its 55.7 at n = 40, where the descent's stable
    answer comes before the finer mesh's), at n = 80 on the wrap: stable either way."""
    P = torch.tensor([[450.0, 0, -560.0]], dtype=F64)
    default = tc.solve(STIFF, P, n_elements=n, obstacles=ONE)
    assert default.status.item() == tc.Status.CONVERGED
    assert float(fallbacks.energy(STIFF, default)) < 70.0
    ref = _reference(STIFF, default.positions[0].numpy(), target=P[0].numpy(), cylinders=ONE)
    assert ref.success and ref.min_eig > 0
    sol = tc.solve(STIFF, P, n_elements=n, obstacles=ONE, config=WRAP)
    assert sol.status.item() == tc.Status.CONVERGED
    assert float(fallbacks.energy(STIFF, sol)) < 70.0  # the wrap, not the S (338)
    ref = _reference(STIFF, sol.positions[0].numpy(), target=P[0].numpy(), cylinders=ONE)
    assert ref.success and ref.min_eig > 0  # the reference rod near the answer is a stable wrap
    assert np.linalg.norm(ref.contact_force) > 1.5 and sol.contact_forces.sum(1).norm() > 1.5
    if n == 80:  # fine enough to compare forces (errors fall as 1/n with segment contact)
        assert np.abs(ref.tip_force - sol.tip_force[0].numpy()).max() < 0.1  # N
        assert np.abs(ref.contact_force - sol.contact_forces.sum(1)[0].numpy()).max() < 0.1
        assert np.abs(ref.at(np.linspace(0, 1, n + 1)) - sol.positions[0].numpy()).max() < 1.5  # mm


@pytest.mark.parametrize("n", [20, 40, 80])
def test_forward_model_reaches_the_stable_minimum(n, backend):
    """Issue #23, case 2: at n = 40 and 80 the energy descent was STALLED 44 and 68 mm away (its
    stall test watched only ‖∇E‖∞, which grows on the way down)."""
    f = torch.tensor([[0.14, 0.0, 0.2]], dtype=F64)
    sol = tc.equilibrium(tc.Robot.paper(), tip_force=f, n_elements=n, backend=backend)
    assert sol.status.item() == tc.Status.CONVERGED
    ref = RodReference(tc.Robot.paper(), 100).solve(tip_force=f[0].numpy())
    assert ref.success and ref.min_eig > 0
    # the continuum's minimum is at (182.07, 0, −889.87) mm; the model's O(n⁻²) error: 4.7 mm at n = 20
    assert np.linalg.norm(sol.tip[0].numpy() - ref.tip) < 2400.0 / n**2


def _discrete_minimum(robot, tip_force, n, seed):
    """The stable minimum of the model's own total potential at n elements, found without the
    solver: scipy's exact-Hessian trust region on E_t(q) (q_j = Exp(v_j) ⊗ q_base, gradient and
    Hessian by autograd) from the straight rod turned by random rotations (≤ 0.3 rad per node).
    Returns (tip (3,) mm, smallest / largest Hessian eigenvalue)."""
    from scipy.optimize import minimize

    from torchcont.model import quaternion as quat

    L = robot.length
    _, qb, g, D = robot_tensors(robot, F64, torch.device("cpu"))
    F_ref = robot.EI / L**2 + robot.weight_per_length * L + tip_force.norm(dim=-1)
    gf, st = scaled_loads(robot, n, F_ref, g, D, F64, torch.device("cpu"))
    problem = RodProblem(formulation="forward", n=n, stiffness=st, gravity_forces=gf,
                         tip_force=tip_force / F_ref[:, None], tip_moment=torch.zeros_like(tip_force))  # fmt: skip

    def shape(v):
        q = quat.multiply(quat.exp_map(v.reshape(1, n, 3)), qb.expand(1, n, 4))
        return torch.cat((qb.expand(1, 1, 4), q), 1)

    def energy(v):
        return problem.energy(State(shape(v), v.new_zeros(1, 0)))[0]

    def fun(x):
        v = torch.tensor(x, requires_grad=True)
        e = energy(v)
        return float(e.detach()), torch.autograd.grad(e, v)[0].numpy()

    def hess(x):
        return torch.autograd.functional.hessian(energy, torch.tensor(x), vectorize=True).numpy()

    x = 0.3 * torch.rand(3 * n, generator=torch.Generator().manual_seed(seed), dtype=F64).numpy()
    x = minimize(fun, x, jac=True, hess=hess, method="trust-exact", options=dict(gtol=1e-11, maxiter=500)).x
    H = hess(x)
    ev = np.linalg.eigvalsh(0.5 * (H + H.T))
    tip = problem.tip_position(shape(torch.tensor(x)))[0].numpy() * L + np.asarray(robot.base_position)
    return tip, ev[0] / ev[-1]


@pytest.mark.parametrize("n", [20, 40, pytest.param(80, marks=pytest.mark.slow)])  # n = 80: ~2 min of scipy
def test_forward_answer_is_the_discrete_models_own_minimum(n):
    """Issue #23, case 2 at the same n: the forward answer is the stable minimum of the model's own
    energy (found by scipy from a random start, not by the solver) to 2 mm."""
    f = torch.tensor([[0.14, 0.0, 0.2]], dtype=F64)
    sol = tc.equilibrium(tc.Robot.paper(), tip_force=f, n_elements=n)
    assert sol.status.item() == tc.Status.CONVERGED
    tip, low = _discrete_minimum(tc.Robot.paper(), f, n, seed=n)
    assert low > 0  # a minimum
    assert np.linalg.norm(sol.tip[0].numpy() - tip) < 2.0  # mm


# ------------------------------------------------------------------------------------------------
# Agreement with the reference on several more problems
# ------------------------------------------------------------------------------------------------

CASES = [
    # (robot, target or tip force, obstacles, n); tolerances below are for n ≥ 20
    ("inverse stiff 2D, one cylinder", STIFF, dict(target=[450.0, 0, -560.0]), ONE, 80),
    ("inverse paper 3D", tc.Robot.paper(), dict(target=[-200.0, 350.0, -600.0]), (), 40),
    ("inverse soft heavy 3D", SOFT_HEAVY, dict(target=[300.0, 200.0, -700.0]), (), 20),
    ("inverse weightless 3D", WEIGHTLESS, dict(target=[500.0, -300.0, -500.0]), (), 40),
    ("inverse soft heavy 3D, two cylinders", SOFT_HEAVY, dict(target=[350.0, 150.0, -750.0]), TWO, 40),
    ("forward paper 2D", tc.Robot.paper(), dict(tip_force=[0.14, 0.0, 0.2]), (), 40),
    ("forward soft heavy 3D", SOFT_HEAVY, dict(tip_force=[0.3, -0.2, 0.1]), (), 20),
    ("forward stiff 3D", STIFF, dict(tip_force=[1.0, 2.0, 0.5]), (), 40),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_converged_answers_match_the_reference_rod(case):
    _, robot, load, cylinders, n = case
    if "target" in load:
        sol = tc.solve(robot, torch.tensor([load["target"]], dtype=F64), n_elements=n, obstacles=cylinders)
    else:
        sol = tc.equilibrium(robot, tip_force=torch.tensor([load["tip_force"]], dtype=F64), n_elements=n)
    assert sol.status.item() == tc.Status.CONVERGED
    ref = _reference(robot, sol.positions[0].numpy(), cylinders=cylinders, **load)
    assert ref.success and ref.min_eig > 0
    assert np.abs(ref.at(np.linspace(0, 1, n + 1)) - sol.positions[0].numpy()).max() < 3.0  # mm
    assert np.abs(ref.tip_force - sol.tip_force[0].numpy()).max() < 0.06  # N
    assert np.abs(ref.contact_force - sol.contact_forces.sum(1)[0].numpy()).max() < 0.06  # N


def test_forward_contact_answer_matches_the_reference_rod():
    """The tip force of a contact solve, given to the forward model with the same cylinder."""
    P = torch.tensor([[450.0, 0, -560.0]], dtype=F64)
    inv = tc.solve(STIFF, P, n_elements=80, obstacles=ONE)
    fwd = tc.equilibrium(STIFF, tip_force=inv.tip_force, n_elements=80, obstacles=ONE, init=inv)
    assert fwd.status.item() == tc.Status.CONVERGED
    ref = _reference(STIFF, fwd.positions[0].numpy(), tip_force=inv.tip_force[0].numpy(), cylinders=ONE)
    assert ref.success and ref.min_eig > 0
    assert np.abs(ref.at(np.linspace(0, 1, 81)) - fwd.positions[0].numpy()).max() < 3.0
    assert np.abs(ref.contact_force - fwd.contact_forces.sum(1)[0].numpy()).max() < 0.1


FORWARD_CONTACT = [
    # (robot, the tip force (N) or the target (mm) of an inverse contact solve whose tip force it
    # takes, obstacles, n); the forward solves start from the default start
    ("paper 3D, one cylinder", tc.Robot.paper(), dict(target=[300.0, 100.0, -700.0]), ONE, 40),
    ("paper 2D, one cylinder (another branch)", tc.Robot.paper(), dict(target=[400.0, 0.0, -650.0]), ONE, 40),
    ("soft heavy 3D, two cylinders", SOFT_HEAVY, dict(target=[350.0, 150.0, -750.0]), TWO, 40),
    ("stiff weightless 2D, one cylinder", STIFF, dict(tip_force=[0.024, 0.0, 0.0]),
     [tc.Cylinder((361.8, 0.0, -658.2), (0, 1, 0), 40.0)], 40),
    ("stiff weightless 3D, two cylinders", STIFF, dict(tip_force=[0.024, 0.012, 0.0]),
     [tc.Cylinder((188.1, 89.0, -458.3), (0, 1, 0), 40.0), tc.Cylinder((402.2, 196.1, -713.0), (1, 0, 0.3), 40.0)],
     40),
]  # fmt: skip


@pytest.mark.parametrize("case", FORWARD_CONTACT, ids=[c[0] for c in FORWARD_CONTACT])
def test_forward_contact_answers_are_stable_minima_of_the_reference_rod(case):
    """The forward contact path lands on a stable minimum (issue #23): the reference rod started
    from its shape stays there (3 mm) with a positive definite restricted Hessian and the same
    contact force; gravity on and off, 2D and 3D, one and two cylinders."""
    _, robot, load, cylinders, n = case
    if "target" in load:
        f = tc.solve(robot, torch.tensor([load["target"]], dtype=F64), n_elements=n, obstacles=cylinders).tip_force
    else:
        f = torch.tensor([load["tip_force"]], dtype=F64)
    fwd = tc.equilibrium(robot, tip_force=f, n_elements=n, obstacles=cylinders)
    assert fwd.status.item() == tc.Status.CONVERGED
    contact = fwd.contact_forces.sum(1)[0].numpy()
    assert np.linalg.norm(contact) > 1e-3  # N: in contact
    ref = _reference(robot, fwd.positions[0].numpy(), tip_force=f[0].numpy(), cylinders=cylinders)
    assert ref.min_eig > 0
    # mm; largest next to the clamp, where n = 40 elements are coarse (3.0 mm for the paper robot in 2D)
    assert np.abs(ref.at(np.linspace(0, 1, n + 1)) - fwd.positions[0].numpy()).max() < 4.0
    assert np.abs(ref.contact_force - contact).max() < 0.1 * np.linalg.norm(contact) + 2e-3  # N


def _forward_saddle(robot, sol, tip_force, cylinders):
    """(fails the O(n) test, smallest dense restricted eigenvalue / largest) of forward answers."""
    n, L = sol.quaternions.shape[1] - 1, robot.length
    base, _, g, D = robot_tensors(robot, F64, tip_force.device)
    F_ref = robot.EI / L**2 + robot.weight_per_length * L + tip_force.norm(dim=-1)
    gf, st = scaled_loads(robot, n, F_ref, g, D, F64, tip_force.device)
    f = tip_force / F_ref[:, None]
    problem = RodProblem(formulation="forward", n=n, stiffness=st, gravity_forces=gf, tip_force=f,
                         tip_moment=torch.zeros_like(f))  # fmt: skip
    cyl = scaled_obstacles(robot, cylinders, len(sol), base)
    rows = torch.arange(len(sol))
    ok, blocks = fallbacks.stability_of(problem, sol, F_ref, cyl, tc.LMConfig(), rows, backends.COMPILED)
    return ~ok, stability.lowest_mode(*blocks)[0]


def test_forward_contact_saddle_is_replaced_by_a_stable_answer_of_lower_energy():
    """Given the tip force and the answer of an inverse contact solve (stable with the tip held),
    the forward contact loop returns that shape, which under the dead load is a saddle; the
    release replaces it by the stable answer of lowest total potential among its re-solves. The
    reference rod agrees: started from the saddle it leaves it, from the new answer it stays."""
    robot = tc.Robot.paper()
    cylinders = [tc.Cylinder.preset("paper-e3.1")]
    P = torch.tensor([[-97.90912282522478, -18.757024000346124, -400.1868191878092]], dtype=F64)
    inv = tc.solve(robot, P, n_elements=20, obstacles=cylinders)
    f = inv.tip_force
    old = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=cylinders, init=inv, _stabilise=False)
    new = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=cylinders, init=inv)
    # a saddle under the dead load: the forward loop's least squares settle within a few mm of the inverse shape
    assert old.status.item() == tc.Status.CONVERGED and (old.positions - inv.positions).norm(dim=-1).max() < 5.0
    fails, low = _forward_saddle(robot, old, f, cylinders)
    assert fails.item() and low.item() < -stability.SADDLE_TOL
    assert new.status.item() == tc.Status.CONVERGED and (new.positions - old.positions).norm(dim=-1).max() > 50.0
    assert not _forward_saddle(robot, new, f, cylinders)[0].item()
    e_old, e_new = (fallbacks._forward_energy(robot, s, f, None) for s in (old, new))
    assert float(e_new) < float(e_old)
    ref_old = _reference(robot, old.positions[0].numpy(), tip_force=f[0].numpy(), cylinders=cylinders)
    ref_new = _reference(robot, new.positions[0].numpy(), tip_force=f[0].numpy(), cylinders=cylinders)
    assert np.abs(ref_old.at(np.linspace(0, 1, 21)) - old.positions[0].numpy()).max() > 50.0  # mm: it leaves
    assert ref_new.min_eig > 0 and np.abs(ref_new.at(np.linspace(0, 1, 21)) - new.positions[0].numpy()).max() < 15.0
    no_resolves = tc.LMConfig(continuation=0)
    held = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=cylinders, init=inv, config=no_resolves)
    assert held.status.item() == tc.Status.UNSTABLE


# Forward contact answers that the candidates before the energy descent (the default start, the
# pushes, the load ramp in contact, the finer mesh) left UNSTABLE: tip forces of inverse contact
# solves of the stability sweep, the forward solve from the default start (issue #23).
DESCENT = [
    ("paper 3D, one cylinder, n = 20", tc.Robot.paper(),
     [-0.007252994665235349, -0.21009630485955397, 1.1554866884253865], [tc.Cylinder.preset("paper-e3.1")], 20, 5.0),
    # since the descent's penalty is continuous (audit3 F3) its answer here is another stable minimum,
    # 426 N·mm lower, touching lightly; the reference's tip is 4.4 mm from it
    ("paper 3D, two cylinders, n = 40", tc.Robot.paper(), [0.3052478659687337, 0.8826716183609248, 1.622997770651733],
     TWO, 40, 5.0),
]  # fmt: skip


def _without_descent(robot, sol, rows, *args):
    """A stand-in for ``fallbacks._descent`` that finds nothing (the forward contact path before it)."""
    failed = sol.index(rows)
    failed.status[:] = int(tc.Status.MAX_ITERATIONS)
    return failed


@pytest.mark.parametrize("case", DESCENT, ids=[c[0] for c in DESCENT])
def test_forward_contact_energy_descent_finds_the_stable_minimum(case, monkeypatch):
    """Where every other re-solve of a forward contact saddle fails, the energy descent in contact
    (:mod:`torchcont.solver.descent`) finds a stable answer: the reference rod started from it
    stays there with a positive definite restricted Hessian, the same tip and contact force."""
    _, robot, force, cylinders, n, mm = case
    f = torch.tensor([force], dtype=F64)
    with monkeypatch.context() as m:
        m.setattr(fallbacks, "_descent", _without_descent)
        before = tc.equilibrium(robot, tip_force=f, n_elements=n, obstacles=cylinders)
    assert before.status.item() == tc.Status.UNSTABLE
    fwd = tc.equilibrium(robot, tip_force=f, n_elements=n, obstacles=cylinders)
    assert fwd.status.item() == tc.Status.CONVERGED
    assert not _forward_saddle(robot, fwd, f, cylinders)[0].item()
    contact = fwd.contact_forces.sum(1)[0].numpy()
    assert np.linalg.norm(contact) > 1e-3  # N: in contact
    ref = _reference(robot, fwd.positions[0].numpy(), tip_force=f[0].numpy(), cylinders=cylinders)
    assert ref.min_eig > 0
    assert np.abs(ref.at(np.linspace(0, 1, n + 1)) - fwd.positions[0].numpy()).max() < mm
    assert np.linalg.norm(ref.tip - fwd.tip[0].numpy()) < mm
    assert np.abs(ref.contact_force - contact).max() < 0.1 * np.linalg.norm(contact) + 2e-3  # N


# Forward contact saddles of the stability sweep (n = 20, paper robot) that stayed UNSTABLE with 30
# descent steps per stage: the way down rolls the backbone round the cylinder (about 80 steps at
# κ = 10²), and the stages after a cut-short one ended on the penalty's kinks (issue #23).
ROLLING = [
    ("one cylinder, default start", dict(tip_force=[-0.009906054260133017, -0.057643094979804715, 1.3502848819063893]),
     [tc.Cylinder.preset("paper-e3.1")], 8.0),
    ("three cylinders, default start", dict(tip_force=[0.0003633132416200533, 0.12102475425763592, 0.5782046148048011]),
     [tc.Cylinder.preset("paper-e3.1"), tc.Cylinder.preset("paper-e3.2"),
      tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0)], 6.0),
    ("one cylinder, from the inverse answer",
     dict(target=[-58.75482143297918, -143.17678404457575, -297.14294755741713]), [tc.Cylinder.preset("paper-e3.1")],
     16.0),
]  # fmt: skip


@pytest.mark.parametrize("case", ROLLING, ids=[c[0] for c in ROLLING])
def test_forward_contact_descent_follows_the_way_down_to_its_end(case):
    """The energy descent runs each stage to its minimum (or until Π stops falling), so these
    saddles, UNSTABLE with the cut-short stages, become stable answers: the reference rod started
    from them stays within the n = 20 discretisation error (segment contact: O(1/n)) with a
    positive definite restricted Hessian and the same contact force (10 %)."""
    _, load, cylinders, mm = case
    robot = tc.Robot.paper()
    init = None
    if "target" in load:
        init = tc.solve(robot, torch.tensor([load["target"]], dtype=F64), n_elements=20, obstacles=cylinders)
        f = init.tip_force
    else:
        f = torch.tensor([load["tip_force"]], dtype=F64)
    fwd = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=cylinders, init=init)
    assert fwd.status.item() == tc.Status.CONVERGED
    assert not _forward_saddle(robot, fwd, f, cylinders)[0].item()
    contact = fwd.contact_forces.sum(1)[0].numpy()
    assert np.linalg.norm(contact) > 0.1  # N: pressed against the cylinder
    ref = _reference(robot, fwd.positions[0].numpy(), tip_force=f[0].numpy(), cylinders=cylinders)
    assert ref.min_eig > 0
    assert np.abs(ref.at(np.linspace(0, 1, 21)) - fwd.positions[0].numpy()).max() < mm
    assert np.abs(ref.contact_force - contact).max() < 0.1 * np.linalg.norm(contact)


def test_forward_contact_descent_takes_the_shifted_step_first(monkeypatch):
    """``fallbacks.DESCENT_TRIES`` in the forward fallback as in the inverse ones: the shifted step
    (3x less descent CPU on these saddles, the same answers; docs/model.md) from the saddle first."""
    _, load, cylinders, _ = ROLLING[0]
    real, calls = fallbacks._descent, []

    def spy(robot, sol, rows, problem, F_ref, cyl, config, resolve, start, backend, shifted=False):
        calls.append((start, shifted))
        return real(robot, sol, rows, problem, F_ref, cyl, config, resolve, start, backend, shifted)

    monkeypatch.setattr(fallbacks, "_descent", spy)
    f = torch.tensor([load["tip_force"]], dtype=F64)
    fwd = tc.equilibrium(tc.Robot.paper(), tip_force=f, n_elements=20, obstacles=cylinders)
    assert fwd.status.item() == tc.Status.CONVERGED and calls[0] == ("answer", True)


def test_free_solves_do_not_run_the_descent(monkeypatch):
    """Free forward and inverse solves never reach the contact descent (their cost is unchanged)."""

    def refuse(*args, **kwargs):
        raise AssertionError("penalty_descent called for a free solve")

    for name in ("TORCH", "COMPILED"):  # the backend's descents (compiled/descent.py on the CPU)
        patched = dataclasses.replace(getattr(backends, name), penalty_descent=refuse, inverse_descent=refuse)
        monkeypatch.setattr(backends, name, patched)
    f = torch.tensor([[0.14, 0.0, 0.2], [0.0, 0.3, -0.1]], dtype=F64)
    assert bool(tc.equilibrium(tc.Robot.paper(), tip_force=f, n_elements=20).converged.all())
    P = torch.tensor([[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0]], dtype=F64)
    assert bool(tc.solve(tc.Robot.paper(), P, n_elements=20, init="straight").converged.all())


def test_penalty_descent_needs_a_conservative_problem():
    robot = tc.Robot.paper()
    sol = tc.equilibrium(robot, tip_force=torch.tensor([[0.1, 0.0, 0.0]], dtype=F64), n_elements=4)
    base, _, g, D = robot_tensors(robot, F64, torch.device("cpu"))
    F_ref = torch.full((1,), robot.EI / robot.length**2, dtype=F64)
    gf, st = scaled_loads(robot, 4, F_ref, g, D, F64, torch.device("cpu"))
    kkt = RodProblem(formulation="kkt", n=4, stiffness=st, gravity_forces=gf, target=torch.zeros(1, 3, dtype=F64))
    cyl = scaled_obstacles(robot, ONE, 1, base)
    with pytest.raises(ValueError, match="conservative forward problem"):
        descent.penalty_descent(kkt, sol.quaternions, cyl)


def test_penalty_descent_answer_does_not_depend_on_its_batch():
    # from the straight rod under a tip force ~ along the base axis the slope along the saddle's
    # negative eigenvector is at rounding level: its side was the eigensolver's sign (alone and in a
    # batch of two, two minima 0.2 apart in q)
    from torchcont.solver.api import _Forward

    robot = tc.Robot.paper()
    f = torch.tensor([[-0.007252994665235349, -0.21009630485955397, 1.1554866884253865]], dtype=F64)
    out = []
    for F in (f, f.expand(2, 3).clone()):
        fw = _Forward.build(robot, F, None, None, 20, [tc.Cylinder.preset("paper-e3.1")], None)
        q0 = initial.straight(robot, len(F), 20, F64, torch.device("cpu"))
        out.append(descent.penalty_descent(fw.problem, q0, fw.cyl).quaternions[0])
    assert float((out[0] - out[1]).abs().max()) < 1e-5


def test_lowest_mode_restricts_to_the_null_space_of_dependent_constraints():
    # a constraint given twice (a node contact and a segment contact at its end) is one constraint:
    # the restricted Hessian is the same as with it once (it used to drop one more dimension)
    g = torch.Generator().manual_seed(4)
    n = 4
    A = torch.randn(1, 3 * n, 3 * n, generator=g, dtype=F64)
    H = (A @ A.mT).reshape(1, n, 3, n, 3) - 3.0 * torch.eye(3 * n, dtype=F64).reshape(1, n, 3, n, 3)
    Jd = torch.stack([H[:, k, :, k] for k in range(n)], 1)
    Ju = torch.stack([H[:, k, :, k + 1] for k in range(n - 1)] + [torch.zeros(1, 3, 3, dtype=F64)], 1)
    C = torch.randn(1, n, 3, 2, generator=g, dtype=F64)
    once = stability.lowest_mode(Jd, Ju, stability.Border(C, torch.zeros(1, 2, dtype=F64)))
    doubled = stability.Border(torch.cat((C, C[..., 1:]), -1), torch.zeros(1, 3, dtype=F64))
    twice = stability.lowest_mode(Jd, Ju, doubled)
    torch.testing.assert_close(twice[0], once[0])
    torch.testing.assert_close(twice[1].abs(), once[1].abs())


# ------------------------------------------------------------------------------------------------
# The test itself
# ------------------------------------------------------------------------------------------------


def _kkt_state(robot, P, sol):
    n = sol.quaternions.shape[1] - 1
    L = robot.length
    base, _, g, D = robot_tensors(robot, F64, P.device)
    F_ref = torch.full((P.shape[0],), robot.EI / L**2 + robot.weight_per_length * L, dtype=F64)
    gf, st = scaled_loads(robot, n, F_ref, g, D, F64, P.device)
    problem = RodProblem(formulation="kkt", n=n, stiffness=st, gravity_forces=gf, target=(P - base) / L)
    return problem, State(sol.quaternions, -sol.tip_force / F_ref[:, None])


def _random_border(B, n, m, seed):
    g = torch.Generator().manual_seed(seed)
    C = torch.randn(B, n, 3, m, generator=g, dtype=F64)
    E = torch.zeros(B, m, dtype=F64)
    E[:, -1] = 1.0 + torch.rand(B, generator=g, dtype=F64)  # a curvature column (a mild one)
    C[..., -1] *= 0.2
    E[::3, 0] = -1.0  # an unused slot
    C[::3, :, :, 0] = 0.0
    return stability.Border(C, E)


@pytest.mark.parametrize("m", [0, 1, 4])
def test_inertia_test_agrees_with_the_dense_restricted_hessian(m):
    """The O(n) sweep (torch and compiled) against the dense eigenvalues of the restricted
    Hessian, on random symmetric block-tridiagonal matrices shifted around definiteness."""
    B, n = 60, 7
    g = torch.Generator().manual_seed(m)
    X = torch.randn(B, n, 3, 3, generator=g, dtype=F64)
    Jd = X @ X.mT + torch.linspace(-1.5, 3.0 + m, B, dtype=F64)[:, None, None, None] * torch.eye(3, dtype=F64)
    Ju = 0.4 * torch.randn(B, n, 3, 3, generator=g, dtype=F64)
    Ju[:, -1] = 0.0
    b = _random_border(B, n, m, m) if m else stability.Border(Jd.new_zeros(B, n, 3, 0), Jd.new_zeros(B, 0))
    low, _ = stability.lowest_mode(Jd, Ju, b)
    dense = low > 0
    assert 5 < int(dense.sum()) < B - 5  # both kinds present
    assert torch.equal(stability.inertia_test(Jd, Ju, b), dense)
    assert torch.equal(bridge.restricted_positive_definite(Jd, Ju, b.C, b.E), dense)


def test_saddle_is_flagged_and_unstable_without_fallbacks():
    """The S-shape of case 1 fails the test in both backends; with ``continuation=0`` (no
    re-solves) it is reported UNSTABLE, not CONVERGED."""
    P = torch.tensor([[450.0, 0, -560.0]], dtype=F64)
    s = tc.solve(STIFF, P, n_elements=20, obstacles=ONE, _stabilise=False)  # the S, clear of the cylinder
    problem, state = _kkt_state(STIFF, P, s)
    assert s.converged.all() and not s.contact_forces.any()
    assert not stability.stable(problem, state).any()
    assert not stability.stable(problem, state, compiled=False).any()
    ref = _reference(STIFF, s.positions[0].numpy(), target=P[0].numpy())
    assert ref.min_eig < 0  # the reference agrees: a saddle
    compressed = tc.equilibrium(WEIGHTLESS, tip_force=[0.0, 0.0, 0.01], config=tc.LMConfig(continuation=0))
    assert compressed.status.item() == tc.Status.UNSTABLE  # a straight column under 340× its Euler load
    buckled = tc.equilibrium(WEIGHTLESS, tip_force=[0.0, 0.0, 0.01])
    straight_tip = torch.tensor([0.0, 0.0, -1000.0], dtype=F64)
    assert buckled.status.item() == tc.Status.CONVERGED and (buckled.tip[0] - straight_tip).norm() > 100.0


def test_stable_answers_pass_in_both_backends():
    robot = tc.Robot.paper()
    g = torch.Generator().manual_seed(0)
    d = torch.randn(48, 3, generator=g, dtype=F64)
    P = d / d.norm(dim=1, keepdim=True) * (300.0 + 600.0 * torch.rand(48, 1, generator=g, dtype=F64))
    sol = tc.solve(robot, P)
    assert sol.converged.all()
    problem, state = _kkt_state(robot, P, sol)
    assert stability.stable(problem, state).all() and stability.stable(problem, state, compiled=False).all()


def test_loop_verdicts_agree_with_the_separate_test():
    """The compiled loop's own test of its converged answers (on its last Jacobian, issue #23)
    gives the verdicts of the O(n) test run on them afterwards: straight-start inverse solves of
    the paper robot (many land on folded saddles) and forward solves of a weightless robot under
    tip forces along its axis (straight columns, half of them beyond their Euler load: saddles) and
    bent by a small lateral force."""
    robot = tc.Robot.paper()
    g = torch.Generator().manual_seed(3)
    d = torch.randn(256, 3, generator=g, dtype=F64)
    d[:, 2] = -d[:, 2].abs()
    P = d / d.norm(dim=1, keepdim=True) * (300.0 + 650.0 * torch.rand(256, 1, generator=g, dtype=F64))
    problem, _ = _kkt_state(robot, P, tc.solve(robot, P[:1].expand(256, 3)))
    start = State(initial.straight(robot, 256, 20, F64, P.device), P.new_zeros(256, 3))
    res = bridge.levenberg_marquardt(problem, start, tc.LMConfig(), stability=True)
    conv = res.status == tc.Status.CONVERGED
    separate = stability.stable(problem, res.state)
    assert not bool((res.stable & ~conv).any())
    assert int((conv & ~separate).sum()) > 10 and int((conv & separate).sum()) > 10  # both kinds
    assert torch.equal(res.stable[conv], separate[conv])

    f = torch.zeros(64, 3, dtype=F64)
    f[:, 2] = torch.linspace(-0.01, 0.01, 64, dtype=F64)  # N, along the axis: pulling to pushing
    f[::2, 0] = 1e-4  # every other one bent: solved by the loop, not converged at the start
    L, n = WEIGHTLESS.length, 20
    F_ref = WEIGHTLESS.EI / L**2 + f.norm(dim=-1)
    _, _, gw, Dw = robot_tensors(WEIGHTLESS, F64, f.device)
    gf, st = scaled_loads(WEIGHTLESS, n, F_ref, gw, Dw, F64, f.device)
    fp = RodProblem(formulation="forward", n=n, stiffness=st, gravity_forces=gf, tip_force=f / F_ref[:, None],
                    tip_moment=torch.zeros_like(f))  # fmt: skip
    s0 = State(initial.straight(WEIGHTLESS, 64, n, F64, f.device), f.new_zeros(64, 0))
    res = bridge.levenberg_marquardt(fp, s0, tc.LMConfig(), stability=True)
    conv = res.status == tc.Status.CONVERGED
    separate = bridge.positive_definite(fp, res.state)
    assert int((conv & ~separate).sum()) > 5 and int((conv & separate).sum()) > 5
    assert torch.equal(res.stable[conv], separate[conv])


def test_status_codes_match_the_kernels():
    assert (layout.CONVERGED, layout.MAX_ITERATIONS, layout.DIVERGED, layout.STALLED, layout.NOT_RUN) == (
        tc.Status.CONVERGED,
        tc.Status.MAX_ITERATIONS,
        tc.Status.DIVERGED,
        tc.Status.STALLED,
        tc.Status.NOT_RUN,
    )
    assert int(tc.Status.UNSTABLE) == 6 and len({int(s) for s in tc.Status}) == len(tc.Status)


def test_unstable_samples_do_not_disturb_their_neighbours():
    f = torch.tensor([[0.0, 0.0, 0.01], [0.01, 0.0, 0.0]], dtype=F64)  # compressing, bending
    cfg = tc.LMConfig(continuation=0)
    both = tc.equilibrium(WEIGHTLESS, tip_force=f, config=cfg)
    alone = tc.equilibrium(WEIGHTLESS, tip_force=f[1:], config=cfg)
    assert both.status.tolist() == [tc.Status.UNSTABLE, tc.Status.CONVERGED]
    assert torch.allclose(both.positions[1], alone.positions[0], atol=1e-10)


def test_energy_of_a_solution():
    """solve.energy, which chooses among the re-solves of a saddle."""
    robot = dataclasses.replace(WEIGHTLESS, base_quaternion=(1.0, 0.0, 0.0, 0.0))
    kappa = 1e-3
    sol = tc.equilibrium(robot, tip_moment=[0.0, robot.EI * kappa, 0.0])
    # an arc of curvature κ: ½ EI κ² L
    # an arc of curvature κ: ½ EI κ² L (to the model's discretisation of the curvature, Eq. 5)
    assert float(fallbacks.energy(robot, sol)) == pytest.approx(0.5 * robot.EI * kappa**2 * robot.length, rel=2e-3)
    heavy = tc.equilibrium(tc.Robot.paper())  # hanging straight: −w L²/2 of potential, no bending
    assert float(fallbacks.energy(tc.Robot.paper(), heavy)) == pytest.approx(-0.004 * 1000.0**2 / 2, rel=1e-3)


# ------------------------------------------------------------------------------------------------
# The contacts' geometric stiffness on the exact geometry (the rounded rim, caps, segment points)
# ------------------------------------------------------------------------------------------------

VERTICAL = [tc.Cylinder((150.0, 0, -600.0), (0, 0, 1), 60.0, length=200.0)]
HORIZONTAL = [tc.Cylinder((250.0, 0, -450.0), (1, 0, 0), 40.0, length=200.0)]
WIDE = [tc.Cylinder((150.0, 0, -750.0), (0, 0, 1), 150.0, length=200.0)]
# (name, obstacles, target mm, stable by the finite differences, stable by the radius-as-curvature
# border of the earlier test); paper robot, n = 20, the contact loop's answers (_stabilise=False)
EXACT_CASES = [
    ("rim, a segment point over it: stable, the radius said saddle", VERTICAL,
     [156.1199868927672, 15.903390830841051, -479.4066202568405], True, False),
    ("rim, a segment point over it: saddle, the radius said stable", HORIZONTAL,
     [375.2166538055201, 34.98429297114083, -345.9054098096313], False, True),
    ("cap, nodes on it: stable", WIDE, [281.8744832985753, 43.96771050009374, -476.9241884351191], True, True),
    ("mantle, a segment point on it: saddle", VERTICAL,
     [311.24289810898847, -31.620944888752117, -554.1215063725239], False, False),
]  # fmt: skip


def _contact_answer(cylinders, target):
    """(problem, F_ref, inflated cylinders, Solution, forces (B, K, 2n) units of F_ref) of the
    paper robot's contact solve of ``target`` (B, 3) without the stability step. Without the
    descent, so that the contact retries run (they find the rim answer of EXACT_CASES' "rim, a
    segment point over it"; the ray continuation a free one)."""
    robot = tc.Robot.paper()
    config = tc.LMConfig(contact=tc.ContactConfig(descent=False))
    sol = tc.solve(robot, target, n_elements=20, obstacles=cylinders, config=config, _stabilise=False)
    problem, _ = _kkt_state(robot, target, sol)
    F_ref = torch.full((target.shape[0],), robot.EI / robot.length**2 + robot.weight_per_length * robot.length,
                       dtype=F64)  # fmt: skip
    base = robot_tensors(robot, F64, target.device)[0]
    return problem, F_ref, scaled_obstacles(robot, cylinders, target.shape[0], base), sol


def _chart(q0, X):
    """The shapes q0 (n+1, 4) rotated by X (E, n, 3) at the free nodes, as the solver's δ."""
    E, n = X.shape[:2]
    qf = quat.multiply(q0[None, 1:].expand(E, n, 4), quat.exp_map(X))
    return torch.cat((q0[None, :1].expand(E, 1, 4), qf / qf.norm(dim=-1, keepdim=True)), 1)


def _contact_points(cyl, pos, k, c, t=None):
    """(φ (E,), point (E, 3), cylinder k alone) of candidate c (node c + 1, or segment c − n at its
    closest point, or at the fixed t) on the shapes' positions pos (E, n+1, 3)."""
    n = pos.shape[1] - 1
    one = lambda v: v[:, k : k + 1]  # noqa: E731
    ck = Cylinders._derived(one(cyl.point), one(cyl.direction), one(cyl.radius), one(cyl.half_length),
                            one(cyl.mask), one(cyl.rounding))  # fmt: skip
    if c < n:
        x = pos[:, c + 1 : c + 2]
    else:
        a, b = pos[:, c - n : c - n + 1], pos[:, c - n + 1 : c - n + 2]
        tt = closest_on_segments(ck, a, b)[:, 0, :, None] if t is None else t
        x = a + tt * (b - a)
    return signed_distance(ck, x)[0][:, 0, 0], x[:, 0], ck


def _fd_restricted_spectrum(robot, cylinders, q0, tip_force, forces, radius_model=False, h=1e-4):
    """Eigenvalues of the Hessian of the Lagrangian L = E + weight − f_tip·r_n − Σ f_c φ_c (N·mm),
    by central differences of L over the free nodes' rotations, on the null space of the tip's and
    the active contacts' gradients (by differences too): independent of the solver's assembly.
    ``radius_model``: φ_c replaced by the earlier test's model, the tangent plane at the answer's
    point (a segment's t fixed) with the curvature 1/R of the inflated radius across the axis where
    the normal is within 60° of radial (n·Δr + (v·Δr)²/2R, v = a × n), else flat."""
    n, L = q0.shape[0] - 1, robot.length
    N = 3 * n
    base, _, g, D = robot_tensors(robot, F64, q0.device)
    W = rod.element_forces(n, robot.weight_per_length, L, g, q0.new_zeros(1, 3))
    pos0 = rod.positions(q0[None], 1.0 / n, q0.new_zeros(3))
    cyl0 = scaled_obstacles(robot, cylinders, 1, base)
    active = (forces > 0).nonzero().tolist()
    frozen = []  # per contact: (t, x, n, v, R) at the answer
    for k, c in active:
        t = None
        if c >= n:
            _, _, ck = _contact_points(cyl0, pos0, k, c)
            t = closest_on_segments(ck, pos0[:, c - n : c - n + 1], pos0[:, c - n + 1 : c - n + 2])[:, 0, :, None]
        _, x, ck = _contact_points(cyl0, pos0, k, c, t)
        nrm = signed_distance(ck, x[:, None])[1][0, 0, 0]
        v = torch.linalg.cross(cyl0.direction[0, k], nrm)
        v = v / v.norm() if v.norm() > 0.5 else torch.zeros_like(v)
        frozen.append((t, x[0], nrm, v, cyl0.radius[0, k]))

    def phis(pos):
        cyl = scaled_obstacles(robot, cylinders, pos.shape[0], base)
        out = []
        for (k, c), (t, x0, nrm, v, R) in zip(active, frozen, strict=True):
            if radius_model:
                d = _contact_points(cyl, pos, k, c, None if t is None else t.expand(pos.shape[0], 1, 1))[1] - x0
                out.append(d @ nrm + (d @ v) ** 2 / (2 * R))
            else:
                out.append(_contact_points(cyl, pos, k, c)[0])
        return out

    def lagrangian(X):
        q = _chart(q0, X.reshape(-1, n, 3))
        pos = rod.positions(q, 1.0 / n, q.new_zeros(3))
        val = rod.elastic_energy(q, L / n, D, None) + rod.potential(q, L / n, W) - L * (pos[:, -1] * tip_force).sum(-1)
        for (k, c), phi in zip(active, phis(pos), strict=True):
            val = val - L * forces[k, c] * phi
        return val

    Id = torch.eye(N, dtype=F64) * h
    pp, pm = (Id[:, None, :] + Id[None, :, :]).reshape(-1, N), (Id[:, None, :] - Id[None, :, :]).reshape(-1, N)
    val = lagrangian(torch.cat((pp, pm, -pm, -pp))).reshape(4, N, N)
    H = (val[0] - val[1] - val[2] + val[3]) / (4 * h * h)
    pos = rod.positions(_chart(q0, torch.cat((Id, -Id)).reshape(-1, n, 3)), 1.0 / n, q0.new_zeros(3))
    rows = [pos[:, -1, i] for i in range(3)] + phis(pos)
    G = torch.stack([(r[:N] - r[N:]) / (2 * h) for r in rows], 1)
    Z = torch.linalg.svd(G, full_matrices=True)[0][:, G.shape[1] :]
    return torch.linalg.eigvalsh(Z.mT @ (0.5 * (H + H.mT)) @ Z)


@pytest.mark.parametrize("case", EXACT_CASES, ids=[c[0] for c in EXACT_CASES])
def test_contact_stiffness_on_the_exact_geometry_matches_finite_differences(case):
    """The test's verdict and its lowest restricted eigenvalue against a dense finite-difference
    Hessian of the Lagrangian on the tangent space (rim, cap, segment contacts). On the rounded rim
    the earlier border (the inflated radius as every contact's curvature, a segment's t fixed)
    gave the wrong verdict both ways: the finite differences of that model's Lagrangian agree
    with it, those of the exact φ with the new test."""
    _, cylinders, target, stable_fd, stable_radius = case
    P = torch.tensor([target], dtype=F64)
    problem, F_ref, cyl, sol = _contact_answer(cylinders, P)
    assert sol.status.item() == tc.Status.CONVERGED
    ok, blocks = fallbacks.stability_of(problem, sol, F_ref, cyl, tc.LMConfig(), torch.arange(1), backends.COMPILED)
    low = stability.lowest_mode(*blocks)[0].item()
    ftol = fallbacks.effective_force_tol(tc.LMConfig().contact, F64)
    lam = sol.contact_multipliers[0]
    forces = torch.where(lam / F_ref[0] > ftol, lam, torch.zeros_like(lam))
    assert forces.count_nonzero() > 0
    robot = tc.Robot.paper()
    ev = _fd_restricted_spectrum(robot, cylinders, sol.quaternions[0], sol.tip_force[0], forces)
    fd_low = (ev[0] / ev.abs().max()).item()
    assert (fd_low > 0) == stable_fd and ok.item() == stable_fd
    # the answer is converged to the contact solve's tolerance (stall_tol 1e-7), which bounds the match
    assert abs(low - fd_low) < 1e-3 * abs(fd_low) + 5e-7
    ev_r = _fd_restricted_spectrum(robot, cylinders, sol.quaternions[0], sol.tip_force[0], forces, radius_model=True)
    assert bool(ev_r[0] > 0) == stable_radius


def _dense_parts(Jd, Ju, b):
    """(H − Σ c cᵀ/E over the stiffness columns (B, N, N), projector on the constraint columns
    (B, N, N)) of a test's blocks: what the verdict depends on, independent of the column order."""
    B, n = Jd.shape[:2]
    H = Jd.new_zeros(B, n, 3, n, 3)
    for k in range(n):
        H[:, k, :, k, :] = Jd[:, k]
        if k + 1 < n:
            H[:, k, :, k + 1, :], H[:, k + 1, :, k, :] = Ju[:, k], Ju[:, k].mT
    C = b.C.reshape(B, 3 * n, -1)
    stiff = torch.where(b.E != 0, 1.0 / b.E, torch.zeros_like(b.E))
    H = H.reshape(B, 3 * n, 3 * n) - C @ torch.diag_embed(stiff) @ C.mT
    C0 = torch.where((b.E == 0)[:, None, :], C, torch.zeros_like(C))
    U, S, _ = torch.linalg.svd(C0, full_matrices=False)
    U = torch.where((S > 1e-9 * S.amax(1, keepdim=True))[:, None, :], U, torch.zeros_like(U))
    return 0.5 * (H + H.mT), U @ U.mT


@pytest.mark.parametrize(
    "cylinders, xs, zs",
    [(VERTICAL, (100, 350), (-300, -750)), (HORIZONTAL, (200, 500), (-300, -700)), (WIDE, (50, 350), (-450, -620))],
    ids=["vertical", "horizontal", "wide"],
)
def test_torch_and_compiled_borders_agree_on_contact_answers(cylinders, xs, zs):
    """The torch border (CUDA, float32) and the kernels' on the same answers: the same verdicts,
    the same Hessian with its stiffness terms and the same constraint space, on rim, cap, mantle
    and segment contacts (and free answers in the same batch)."""
    g = torch.Generator().manual_seed(5)
    u = torch.rand(48, 3, generator=g, dtype=F64)
    P = torch.stack((xs[0] + (xs[1] - xs[0]) * u[:, 0], 200 * (u[:, 1] - 0.5), zs[0] + (zs[1] - zs[0]) * u[:, 2]), 1)
    problem, F_ref, cyl, sol = _contact_answer(cylinders, P)
    conv = sol.converged.nonzero().squeeze(1)
    touching = (sol.contact_multipliers[conv] > 0).flatten(1).any(1)
    assert int(touching.sum()) >= 6
    ok_c, (Jd_c, Ju_c, b_c) = fallbacks.stability_of(problem, sol, F_ref, cyl, tc.LMConfig(), conv, backends.COMPILED)
    ftol = fallbacks.effective_force_tol(tc.LMConfig().contact, F64)
    ok_t, (Jd_t, Ju_t, b_t) = fallbacks._stability_rows(problem, sol, F_ref, cyl, ftol, conv, False, True)
    assert torch.equal(ok_c, ok_t)
    H_c, P_c = _dense_parts(Jd_c, Ju_c, b_c)
    H_t, P_t = _dense_parts(Jd_t, Ju_t, b_t)
    scale = H_c.abs().amax((1, 2), keepdim=True)
    assert ((H_c - H_t).abs() / scale).max() < 1e-7  # (the closest points t: golden steps to ~1e-8)
    assert (P_c - P_t).abs().max() < 1e-8
    stiffness = (b_c.E != 0) & (b_c.C.abs().sum((1, 2)) > 0)
    assert bool(stiffness.any())  # the answers have geometric stiffness


def test_unstable_contact_answer_is_not_resolved_from_the_start_it_came_from(monkeypatch):
    """A heavy robot's default start is the hanging chain, so the stability step's re-solve "from
    the hanging-chain start" would repeat the whole solve and its contact fallbacks and find the
    same saddle (issue #24: ≈ 100–660 LM iterations per UNSTABLE held-out target): it is skipped,
    the verdict stays UNSTABLE; with a straight start it is still tried."""
    from torchcont.solver import api

    robot = tc.Robot.paper()
    cyls = [
        tc.Cylinder.preset("paper-e3.1"),
        tc.Cylinder.preset("paper-e3.2"),
        tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0),
    ]
    target = [[-383.0, 79.0, -596.0]]  # the ray continuation's saddle of tests/test_contact.py
    starts, solve = [], api.solve

    def spy(*args, **kwargs):  # the re-solves call api.solve; record their starts
        starts.append(args[4] if len(args) > 4 else kwargs.get("init"))
        return solve(*args, **kwargs)

    monkeypatch.setattr(api, "solve", spy)
    no_descent = tc.LMConfig(contact=tc.ContactConfig(descent=False))  # the descent would convert it
    sol = solve(robot, target, obstacles=cyls, config=no_descent)
    assert sol.status.item() == tc.Status.UNSTABLE
    assert initial.is_heavy(robot) and starts and "catenary" not in starts
    starts.clear()
    solve(robot, target, obstacles=cyls, init="straight", config=no_descent)
    assert "catenary" in starts
