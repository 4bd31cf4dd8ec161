"""The pinned answers (tests/pin_answers.py): a change to the solver's answers needs a version bump.

Spread measured over 1/2 threads, permuted, halved and one-row batches, processes, the torch backend and numba's
generic CPU target: 1.8e-3 mm, 6.6e-5 N (one 10-outer-iteration contact row; the others ≤ 8e-6 mm, 2e-6 N).
"""

import copy

import pin_answers as pa
import pytest
import torch

import torchcont as tc
from torchcont.solver import api

MM = 0.02  # positions, mm: 10× the spread, 5× below a real change (≥ 0.1 mm)
NEWTON = 1e-3  # tip and contact forces, N: 15× the spread


@pytest.fixture(scope="module")
def pinned():
    return pa.load()


@pytest.fixture(scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def check(pinned: dict, current: dict) -> None:
    """Fail with one message naming what moved and what to do."""
    if pinned["torchcont_version"] != tc.__version__:
        pytest.fail(
            f"pins are for {pinned['torchcont_version']}, package is {tc.__version__}: rewrite them with `{pa.WRITE}`"
        )
    moved = pa.differences({k: pinned["cases"][k] for k in current}, current, MM, NEWTON)
    if moved:
        shown = "; ".join(moved[:6]) + (f"; and {len(moved) - 6} more cases" if len(moved) > 6 else "")
        pytest.fail(
            f"the solver's answers moved while torchcont.__version__ is still {tc.__version__}: bump the version "
            f"(docs/data.md) and rewrite the pins with `{pa.WRITE}`. Moved: {shown}",
            pytrace=False,
        )


def test_pinned_answers(pinned, one_thread):
    check(pinned, pa.compute())


def test_pins_cover_every_case(pinned):
    assert set(pinned["cases"]) == set(pa.cases()), "cases and pins differ: rewrite them with " + pa.WRITE


@pytest.mark.parametrize(
    "change, names",
    [
        (dict(contact=tc.ContactConfig(descent=False)), ["solve/e3.1", "solve/three cylinders"]),
        (dict(continuation=0), ["solve/e3.1", "learned/e3.1"]),  # statuses flip
        (dict(stall_iterations=4), ["solve/free"]),
        (dict(tol=1e-5), ["solve/three cylinders", "equilibrium/e3.1", "equilibrium/free"]),
    ],
    ids=["descent", "continuation", "stall", "tol"],
)
def test_a_changed_solver_default_is_reported(pinned, one_thread, monkeypatch, change, names):
    """A solver default changed (the LMConfig a solve gets without config=), the pins not rewritten: reported."""
    default = api.check_common

    def changed(robot, n_elements, obstacles, config):
        return default(robot, n_elements, obstacles, tc.LMConfig(**change) if config is None else config)

    monkeypatch.setattr(api, "check_common", changed)
    with pytest.raises(pytest.fail.Exception, match=r"answers moved while torchcont.__version__ is still .*bump") as e:
        check(pinned, pa.compute(names))
    assert all(name in str(e.value) for name in names)


def test_another_version_is_told_to_repin(pinned):
    other = dict(pinned, torchcont_version="0.0.0")
    with pytest.raises(pytest.fail.Exception, match=r"pins are for 0\.0\.0, package is .*: rewrite them with `python"):
        check(other, {})


def test_differences_names_the_row_and_the_distance(pinned):
    """A node moved by 0.1 mm, a contact force by 2·NEWTON or a status is reported; smaller moves are not."""
    case = pinned["cases"]["solve/e3.1"]
    i = next(k for k, row in enumerate(case["contact_forces"]) if row)
    small, large = copy.deepcopy(case), copy.deepcopy(case)
    small["positions"][i][5][0] += 0.5 * MM
    small["contact_forces"][i][0][1] += 0.5 * NEWTON
    assert pa.differences({"c": case}, {"c": small}, MM, NEWTON) == []
    large["positions"][i][5][0] += 0.1
    large["contact_forces"][i][0][1] += 2 * NEWTON
    large["status"][0] = "STALLED"
    (moved,) = pa.differences({"c": case}, {"c": large}, MM, NEWTON)
    assert moved.startswith("c: row 0 CONVERGED → STALLED") and f"positions by 0.1 mm (row {i})" in moved
    assert f"contact forces by {2 * NEWTON:.3g} N (row {i})" in moved
