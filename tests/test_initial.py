import dataclasses

import pytest
import torch

import torchcont as tc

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
