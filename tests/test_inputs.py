"""Hostile inputs at the solver's entry points: one clear error for bad input, a per-sample status
(never an exception for the batch, never a NaN) for a sample that cannot be solved."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torchcont as tc

ROBOT = tc.Robot.paper()


@pytest.mark.parametrize(
    "targets, what",
    [
        ([["300", 0, -800]], "str"),
        ([[True, 0, -800]], "bool"),
        ([[np.bool_(True), 0, -800]], "bool"),
        ([[None, 0, -800]], "NoneType"),
        (np.array([["300", "0", "-800"]]), "<U"),
    ],
)
def test_targets_must_be_numbers(targets, what):
    with pytest.raises(TypeError, match=f"targets must hold numbers, got .*{what}"):
        tc.solve(ROBOT, targets, 4)


def test_numbers_in_lists_and_arrays_are_accepted():
    a = tc.solve(ROBOT, [[300, 0, -800]], 4)
    b = tc.solve(ROBOT, np.array([[300.0, 0.0, -800.0]], dtype=np.float32).astype(np.float64), 4)
    assert a.converged.all() and torch.equal(a.positions, b.positions)


def test_a_huge_load_in_one_sample_does_not_raise_for_the_batch():
    # the saddle test's block inverse raised LinAlgError for the whole batch (n = 1 runs the torch loop)
    f = torch.tensor([[0.1, 0.0, 0.0], [1e200, 0.0, 0.0]], dtype=torch.float64)
    sol = tc.equilibrium(ROBOT, tip_force=f, n_elements=1)
    assert sol.status.shape == (2,) and sol.converged[0]
    assert torch.isfinite(sol.positions).all()
    alone = tc.equilibrium(ROBOT, tip_force=f[:1], n_elements=1)
    assert torch.allclose(sol.positions[:1], alone.positions, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_targets_at_exactly_the_length_get_a_status_and_no_nan(dtype):
    # |P| = L: straight down (the hanging shape) is an equilibrium; sideways needs an infinite
    # force. float32 gave DIVERGED with NaN tip forces (the start's guards were float64 numbers).
    P = torch.tensor([[0.0, 0.0, -1000.0], [600.0, 0.0, -800.0], [1000.0, 0.0, 0.0]], dtype=dtype)
    sol = tc.solve(ROBOT, P, 20)
    assert torch.isfinite(sol.tip_force).all() and torch.isfinite(sol.positions).all()
    assert sol.status[0] == tc.Status.CONVERGED
    assert not sol.converged[1:].any()  # no finite tip force holds them: a status, not CONVERGED


def test_ragged_huge_and_zero_d_entries():
    with pytest.raises(TypeError, match="rectangular"):
        tc.solve(ROBOT, [[300, 0, -800], [0, 0]], 4)
    with pytest.raises(ValueError, match="out of the float64 range"):
        tc.solve(ROBOT, [[10**400, 0, -800]], 4)
    a = tc.solve(ROBOT, [[torch.tensor(300.0), 0, np.float64(-800.0)]], 4)
    b = tc.solve(ROBOT, [[300.0, 0.0, -800.0]], 4)
    assert torch.equal(a.positions, b.positions)
