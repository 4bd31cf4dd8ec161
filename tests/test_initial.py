import dataclasses
import math

import pytest
import torch

import torchcont as tc
from torchcont.model import initial

ROBOT = tc.Robot.paper()
GOOD = [[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0], [0.0, -450.0, -750.0]]


def test_initial_guesses():
    targets = torch.tensor(GOOD, dtype=torch.float64)
    straight = tc.solve(ROBOT, targets, init="straight")
    cat = tc.solve(ROBOT, targets, init="catenary")
    auto = tc.solve(ROBOT, targets)
    assert straight.converged.all() and cat.converged.all()
    assert (cat.iterations < straight.iterations).all()  # the heavy robot is close to a chain
    assert torch.equal(auto.iterations, cat.iterations)  # auto picks the catenary for it
    stiff = dataclasses.replace(ROBOT, bending_stiffness=1e5)  # w·L³/EI = 40: not heavy
    assert torch.equal(tc.solve(stiff, targets).iterations, tc.solve(stiff, targets, init="straight").iterations)
    with pytest.raises(ValueError, match="weight_per_length > 0"):
        tc.solve(dataclasses.replace(ROBOT, weight_per_length=0.0), targets, init="catenary")


def test_catenary_guess_is_a_chain_through_the_target():
    from torchcont.model import initial, rod

    targets = torch.tensor(GOOD + [[0.0, 0.0, -400.0], [100.0, 0.0, 200.0]], dtype=torch.float64)
    q, f = initial.catenary(ROBOT, targets, 200)
    assert torch.isfinite(q).all() and torch.isfinite(f).all()
    assert torch.allclose(q.norm(dim=-1), torch.ones(5, 201, dtype=torch.float64))
    tip = rod.positions(q, ROBOT.length / 200, torch.zeros(3, dtype=torch.float64))[:, -1]
    assert (tip - targets).norm(dim=-1).max() < 0.02 * ROBOT.length  # the chain ends near the target


AXIAL = [[0.0, 0.0, -z] for z in (100.0, 500.0, 900.0, 990.0, 999.9, 999.999)]


def _robot(name):
    from torchcont.calibration.result import stand_in

    return {
        "weightless": lambda: tc.Robot(weight_per_length=0.0),
        "stand-in": lambda: stand_in()[0],
        "E=620": lambda: tc.Robot(young_modulus=620.0, shear_modulus=240.0),  # w·L³/EI = 3,364: catenary
        "E=6200": lambda: tc.Robot(young_modulus=6200.0, shear_modulus=2400.0),  # w·L³/EI = 336: catenary
    }[name]()


@pytest.mark.parametrize("robot", ["weightless", "stand-in", "E=620", "E=6200"])
def test_default_start_converges_on_the_base_axis(robot):
    # the straight rod is a critical point of the tip map along its axis: the straight start stalled
    # on all of these, the catenary near full reach
    robot = _robot(robot)
    targets = torch.tensor(AXIAL + [[1.0, 0.0, -500.0], [0.0, 10.0, -900.0]], dtype=torch.float64)
    sol = tc.solve(robot, targets, n_elements=20)
    assert sol.converged.all(), sol.status
    assert (sol.positions[:, -1] - targets).norm(dim=-1).max() < 1e-6


def test_axial_load_is_near_the_solved_tip_force():
    from torchcont.model import initial

    target = torch.tensor([[0.0, 0.0, -999.9]], dtype=torch.float64)
    for robot in (_robot("weightless"), _robot("stand-in"), _robot("E=6200"), ROBOT):
        sol = tc.solve(robot, target, n_elements=20)
        assert sol.converged.all()
        assert abs(float(sol.tip_force[0, 2]) / initial.axial_load(robot, 20) - 1.0) < 0.1


def test_tilted_start_bends_only_near_the_axis():
    from torchcont.model import initial

    targets = torch.tensor([[0.0, 0.0, -500.0], [300.0, 0.0, -700.0], [0.0, 0.0, -1000.0]], dtype=torch.float64)
    q, f = initial.tilted(ROBOT, targets, 20)
    straight = initial.straight(ROBOT, 3, 20, torch.float64, torch.device("cpu"))
    assert torch.equal(q[1], straight[1]) and torch.equal(f[1:], torch.zeros(2, 3, dtype=torch.float64))
    assert torch.allclose(q[2], straight[2], atol=1e-12)  # full reach: straight and unloaded
    assert (q[0] - straight[0]).abs().max() > 0.1 and f[0, 2] > 0  # bent, pushed back along the axis
    assert torch.equal(q[:, 0], straight[:, 0])  # the base stays clamped


@pytest.mark.parametrize("slack", [1.0, 1e-2, 1e-4, 1e-5])
def test_catenary_start_converges_up_to_full_reach(slack):
    # a 1 mm horizontal offset made the chord longer than the chain: a tension guess of 1.8e6 N, and
    # (0, 0, −999.9999) STALLED 0.4 mm off
    from torchcont.model import initial

    targets = torch.tensor([[0.0, 0.0, -(1000.0 - slack)], [1e-4, 0.0, -(1000.0 - slack)]], dtype=torch.float64)
    _, f = initial.catenary(ROBOT, targets, 20)
    assert f.norm(dim=-1).max() < ROBOT.weight_per_length * ROBOT.length
    sol = tc.solve(ROBOT, targets, n_elements=20)
    assert sol.converged.all(), sol.status


BEHIND = [[0.0, 0.0, 300.0], [0.0, 0.0, 700.0], [300.0, 0.0, 300.0], [0.0, -200.0, 500.0], [600.0, 0.0, 100.0]]


def test_uturn_start_puts_the_tip_on_targets_behind_the_base():
    from torchcont.model import initial, rod

    targets = torch.tensor(BEHIND + [[100.0, 0.0, 10.0], [300.0, 0.0, -700.0]], dtype=torch.float64)
    q, f = initial.uturn(ROBOT, targets, 400)
    tip = rod.positions(q, ROBOT.length / 400, torch.zeros(3, dtype=torch.float64))[:, -1]
    assert (tip[:5] - targets[:5]).norm(dim=-1).max() < 2.0  # mm: the arc-then-straight ends on the target
    r, d = targets[5], targets[5].norm()  # beside the base, closer than one arc's chord: the arc, towards it
    assert float(tip[5] @ r) / (tip[5].norm() * d) > 0.999 and tip[5].norm() > d
    straight = initial.straight(ROBOT, 7, 400, torch.float64, torch.device("cpu"))
    assert torch.equal(q[6], straight[6])  # in front of the tangent plane: straight
    assert torch.equal(q[:, 0], straight[:, 0]) and torch.equal(f, torch.zeros_like(f))


@pytest.mark.parametrize("robot", ["weightless", "stand-in"])
def test_default_start_converges_behind_the_base(robot):
    # the straight rod is a critical point of the tip map for a target on its axis behind it:
    # (0, 0, 300) mm STALLED for a light robot from the straight start
    robot = _robot(robot)
    targets = torch.tensor(BEHIND, dtype=torch.float64)
    sol = tc.solve(robot, targets, n_elements=20)
    assert sol.converged.all(), sol.status
    assert (sol.positions[:, -1] - targets).norm(dim=-1).max() < 1e-6


def test_light_robot_reaches_targets_straight_above_its_base():
    # 0.9 L on the axis above the base (and 1e-3 rad off it): the KKT Jacobian is nearly singular
    # (the shape turned about the base tangent keeps base, tip and energy), LM approaches without
    # halving ‖f‖∞ in 8 iterations and STALLED 49–64 mm off; the patient restart converges them
    robot = _robot("weightless")
    d = 0.9 * robot.length
    targets = torch.tensor([[0.0, 0.0, d], [d * math.sin(1e-3), 0.0, d * math.cos(1e-3)]], dtype=torch.float64)
    targets = targets + torch.tensor(robot.base_position, dtype=torch.float64)
    sol = tc.solve(robot, targets, n_elements=20)
    assert sol.converged.all(), sol.status
    assert (sol.positions[:, -1] - targets).norm(dim=-1).max() < 1e-6


def test_starts_and_solves_do_not_depend_on_the_batch():
    """A sample's start, and its solve, are bit-identical alone and in any batch: torch's vectorised
    sinh/cosh/atan2 round differently from their scalar tails, which made a failing sample's answer
    (and status) depend on its neighbours."""
    robot = tc.Robot.paper()
    g = torch.Generator().manual_seed(3)
    d = torch.randn(13, 3, generator=g, dtype=torch.float64)
    P = torch.tensor(robot.base_position, dtype=torch.float64) + 700.0 * d / d.norm(dim=1, keepdim=True)
    P[-1] = torch.tensor(robot.base_position, dtype=torch.float64) + torch.tensor([0.0, 10.0, 400.0])  # behind
    for start in (initial.catenary, initial.tilted, initial.uturn):
        q, f = start(robot, P, 20)
        for i in range(len(P)):
            q1, f1 = start(robot, P[i : i + 1], 20)
            assert torch.equal(q1[0], q[i]) and torch.equal(f1[0], f[i]), (start.__name__, i)
    cyl = [tc.Cylinder.preset("paper-e3.1")]
    every = tc.solve(robot, P[:7], 20, obstacles=cyl)
    for i in range(7):
        one = tc.solve(robot, P[i : i + 1], 20, obstacles=cyl)
        assert torch.equal(one.positions[0], every.positions[i]) and int(one.iterations[0]) == int(every.iterations[i])
