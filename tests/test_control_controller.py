"""ModelController: the inverse model's lengths, the measured shift, the open loop, its stops."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchcont.envs.airbag_reach import default_robot

import torchcont as tc
from torchcont.actuation import airbag_lengths
from torchcont.control import ControlStop, Measurement, ModelController

MODEL = default_robot()
T = np.array([200.0, 0.0, -900.0])


def _m(tip):
    return Measurement(np.asarray(tip, dtype=float), np.zeros((0, 3)), 0, 1)


def test_first_command_is_the_gravity_compensated_inverse_solution():
    c = ModelController(MODEL)
    lengths = c(None, T, ())
    sol = tc.solve(MODEL, torch.tensor(T[None]))
    want = airbag_lengths(MODEL, sol, mode="gravity_compensated").lengths.reshape(-1).numpy()
    assert np.allclose(lengths, want, atol=1e-6) and c.last.start == "default" and c.last.contact_force_n == 0.0
    assert np.array_equal(c.last.target_mm, T) and c.last.compute_ms > 0


def test_a_measured_error_shifts_the_next_solve_and_carries_to_the_next_waypoint():
    c = ModelController(MODEL, gain=0.5)
    c(None, T, ())
    c(_m(T + [0.0, 0.0, -20.0]), T, ())  # the tip hangs 20 mm low: aim 10 mm higher
    assert np.allclose(c.last.target_mm, T + [0.0, 0.0, 10.0]) and c.last.start == "previous"
    nxt = T + [30.0, 0.0, 0.0]
    c(_m(T + [0.0, 0.0, -10.0]), nxt, ())  # the last waypoint's error still counts, at the next one
    assert np.allclose(c.last.target_mm, nxt + [0.0, 0.0, 15.0])
    tip = tc.solve(MODEL, torch.tensor(c.last.target_mm[None]), init=c._solution).tip[0].numpy()
    assert np.allclose(tip, nxt + [0.0, 0.0, 15.0], atol=1e-6)


def test_the_open_loop_never_shifts():
    c = ModelController(MODEL, gain=0.0)
    first = c(None, T, ())
    again = c(_m(T + [0.0, 0.0, -50.0]), T, ())
    assert np.allclose(first, again, atol=1e-6) and np.array_equal(c.last.target_mm, T)


def test_a_shift_beyond_reach_keeps_its_direction_and_a_growing_one_stops():
    c = ModelController(MODEL)
    far = np.array([300.0, 0.0, -945.0])  # 991.5 mm from the base
    c(None, far, ())
    c(_m(far * (1 - 20.0 / np.linalg.norm(far))), far, ())  # 20 mm short: aim at 1011.5 mm, beyond the robot
    assert np.linalg.norm(c.last.target_mm) == pytest.approx(995.0)
    assert np.allclose(c.last.target_mm / 995.0, far / np.linalg.norm(far))
    c = ModelController(MODEL, max_shift_mm=40.0)
    c(None, T, ())
    with pytest.raises(ControlStop, match="target shift of 50 mm") as info:
        c(_m(T + [50.0, 0.0, 0.0]), T, ())
    assert info.value.reason == "unreachable"


def test_contact_forces_of_a_command_against_a_cylinder():
    free = tc.solve(MODEL, torch.tensor(T[None]))
    mid = free.positions[0, 10].numpy()  # a cylinder across the free shape's middle, 40 mm beside it
    c = ModelController(MODEL)
    lengths = c(None, T, [tc.Cylinder(tuple(mid + [40.0, 0.0, 0.0]), (0.0, 1.0, 0.0), 25.0)])
    assert 5.0 < c.last.contact_force_n < 50.0  # the free shape would pass 5 mm inside it (radius 25 + 20 mm)
    assert not np.allclose(lengths, airbag_lengths(MODEL, free, mode="gravity_compensated").lengths.reshape(-1))
    # the rest shape is gravity's only: it does not lean on the cylinder, the tracker corrects the rest
    free_lengths = airbag_lengths(MODEL, c._solution.quaternions, mode="gravity_compensated").lengths.reshape(-1)
    assert np.allclose(lengths, free_lengths.numpy())


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"gain must be in \[0, 1\]"):
        ModelController(MODEL, gain=1.5)


def test_the_learned_start_is_reported_only_where_tc_solve_uses_a_network():
    # audit9 F6: with a general network (cylinders that are no shipped scene) init="learned" is the
    # default start; the controller called it "learned" and re-solved a failure from the same start
    c = ModelController(tc.Robot.paper())
    assert c._learned(())  # the free-space network
    assert c._learned((tc.Cylinder.preset("paper-e3.1"),))  # the E3.1 scene's network
    assert not c._learned((tc.Cylinder((150.0, 0.0, -400.0), (0.0, 1.0, 0.0), 50.0, 300.0),))


def test_a_target_inside_a_cylinder_says_so():
    post = tc.Cylinder((200.0, 0.0, -900.0), (0.0, 1.0, 0.0), 30.0, 200.0)
    with pytest.raises(ControlStop, match=r"target \(200.0, 0.0, -900.0\) mm lies inside cylinder 0 \(-30.0 mm") as e:
        ModelController(MODEL)(None, T, [post])
    assert e.value.reason == "unreachable"
