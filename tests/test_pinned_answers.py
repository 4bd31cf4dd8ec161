"""The pinned answers (tests/pin_answers.py): a change to the solver's answers needs a version bump.

Measured spread of the pins under 1 and 2 threads, a permuted batch, halves, one row at a time and
separate processes: SPREAD_MM / SPREAD_N; tolerance MM / NEWTON, far below a real change (≥ 0.1 mm or a status).
"""

import pin_answers as pa
import pytest
import torch

import torchcont as tc
from torchcont.solver import api

MM = 1e-3  # positions, mm
NEWTON = 1e-5  # tip and contact forces, N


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
        (dict(tol=1e-7), ["solve/sampled cylinders"]),  # 0.03 mm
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
