"""Valve schedules from length paths and target paths (torchcont/actuation/planning.py)."""

import math

import numpy as np
import pytest
import torch

import torchcont as tc
from torchcont.actuation import geometry as geo
from torchcont.actuation.planning import build_schedule, schedule_for_targets
from torchcont.actuation.schedule import Schedule, ScheduleLimits
from torchcont.actuation.timing import TimingModel

T = TimingModel()
NEUTRAL = 67.5


def simulate(s: Schedule, timing: TimingModel = T) -> list[np.ndarray]:
    """Execute a schedule on model airbags, pulse by pulse: lengths after each step."""
    x = np.array(s.initial_lengths_mm)
    out = []
    for step in s.steps:
        nxt = x.copy()
        for p in step.pulses:
            nxt[p.airbag] = timing.length_after(x[p.airbag], 1 if p.action == "inflate" else -1, p.open_ms)
        x = nxt
        out.append(x.copy())
    return out


def random_path(seed: int, steps: int, spread: float = 25.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-1.0, 1.0, (steps + 1, 10, 3)) * spread / 12.0
    theta[..., 2] = 0.0
    theta[0] = 0.0
    return geo.lengths_from_bending(torch.as_tensor(theta), geo.AirbagGeometry()).numpy()


def below_minimum_pulse(s: Schedule, current: np.ndarray, wanted: np.ndarray, timing: TimingModel = T) -> bool:
    """Every remaining move is one the planner may drop: shorter than the minimum pulse (+1 ms rounding)."""
    return bool((timing.time_to(current, wanted).open_ms < s.limits.min_pulse_ms + 1).all())


def check_rules(s: Schedule) -> None:
    for step in s.steps:
        assert len(step.pulses) <= s.limits.max_open_valves
        airbags = [p.airbag for p in step.pulses]
        assert len(set(airbags)) == len(airbags)  # never inflate and deflate one airbag at once
        assert all(s.limits.min_pulse_ms <= p.open_ms <= s.limits.max_pulse_ms for p in step.pulses)


def test_schedule_follows_the_path_and_respects_the_rules():
    path = random_path(0, 4)
    s = build_schedule(path)
    check_rules(s)
    sim = simulate(s)
    for k, step in enumerate(s.steps):
        assert np.allclose(sim[k], step.lengths_mm, atol=1e-9)  # the recorded expectation is the model's
    ends = s.metadata["path_step_end"]
    assert len(ends) == 4
    for i, k in enumerate(ends):
        err = np.abs(sim[k] - path[i + 1].reshape(-1))
        assert err.max() < 1.5  # ≤ what a 20 ms pulse moves at the fastest end of the stroke
        assert below_minimum_pulse(s, sim[k], path[i + 1].reshape(-1))
        assert np.allclose(path[i + 1].reshape(-1) - sim[k], s.metadata["residual_mm"][i], atol=1e-9)
        assert s.steps[k].settle_ms == 200
    assert Schedule.from_json(s.to_json()) == s


def test_open_valve_cap_splits_a_path_step_into_waves():
    path = np.full((2, 30), NEUTRAL)
    path[1, 0::3], path[1, 1::3], path[1, 2::3] = 55.0, 73.75, 73.75  # all 30 airbags move
    for cap in (1, 6, 7, 30):
        s = build_schedule(path, limits=ScheduleLimits(max_open_valves=cap))
        check_rules(s)
        assert len(s.steps) == -(-30 // cap)
        assert sum(len(st.pulses) for st in s.steps) == 30
        # longest pulses first, so similar pulses share a wave
        longest = [max(p.open_ms for p in st.pulses) for st in s.steps]
        assert longest == sorted(longest, reverse=True)
        assert np.allclose(simulate(s)[-1], path[1], atol=0.05)


def test_moves_below_the_minimum_pulse_are_carried_not_lost():
    # 0.5 mm per path step: each move alone is shorter than a 100 ms pulse (≈ 2.7 mm), together not
    path = np.full((21, 30), NEUTRAL)
    path[:, 4] = NEUTRAL + 0.5 * np.arange(21)
    assert T.time_to(path[0, 4], path[1, 4]).open_ms < 100
    s = build_schedule(path, limits=ScheduleLimits(min_pulse_ms=100))
    check_rules(s)
    dropped = s.metadata["dropped_moves"]
    assert dropped[0] == 1 and sum(dropped) >= 3
    sent = [p for st in s.steps for p in st.pulses]
    assert sent and all(p.airbag == 4 and p.action == "inflate" for p in sent)
    final = simulate(s)[-1]
    res = s.metadata["residual_mm"]
    assert abs(res[-1][4] - (path[-1, 4] - final[4])) < 1e-9
    assert abs(path[-1, 4] - final[4]) < T.length_after(NEUTRAL, 1, 100) - NEUTRAL  # below one minimum pulse
    # residuals grow while moves are dropped and shrink when a pulse is sent
    r4 = [r[4] for r in res]
    assert max(r4) > 2.0 and min(r4) < max(r4)


def test_long_moves_are_split_below_the_maximum_pulse():
    path = np.full((2, 30), NEUTRAL)
    path[0, 7], path[1, 7] = 35.0, 100.0  # a full stroke, ≈ 3 s, with 1 s pulses at most
    s = build_schedule(path, limits=ScheduleLimits(max_pulse_ms=1000))
    check_rules(s)
    pulses = [p for st in s.steps for p in st.pulses]
    assert len(pulses) == math.ceil(T.full_stroke_ms[0] / 1000) and all(p.airbag == 7 for p in pulses)
    assert len(s.steps) == len(pulses)  # one airbag: every piece in its own wave
    assert abs(simulate(s)[-1][7] - 100.0) < 0.05


def test_infeasible_lengths_are_refused_with_step_and_airbag_or_clipped():
    path = np.full((3, 10, 3), NEUTRAL)
    path[2, 4, 1] = 101.5
    with pytest.raises(ValueError, match=r"path step 2: airbag 13 \(section 4, airbag 1\) needs 101.50 mm"):
        build_schedule(path)
    path0 = path.copy()
    path0[0, 0, 0] = 20.0
    with pytest.raises(ValueError, match="initial lengths"):
        build_schedule(path0)
    s = build_schedule(path, clip=True)
    assert s.metadata["clipped"] == [[2, 13, 101.5]]
    assert abs(simulate(s)[-1][13] - 100.0) < 0.05


def test_an_empty_move_is_a_wait_and_bad_input_is_refused():
    path = np.full((2, 30), NEUTRAL)
    s = build_schedule(path, settle_ms=50)
    assert len(s.steps) == 1 and s.steps[0].pulses == () and s.steps[0].settle_ms == 50
    with pytest.raises(ValueError, match="NaN"):
        build_schedule(np.full((2, 30), np.nan))
    with pytest.raises(ValueError, match="shape"):
        build_schedule(np.zeros((2, 3, 4, 5)))
    with pytest.raises(ValueError, match="settle_ms"):
        build_schedule(path, settle_ms=-1)
    with pytest.raises(ValueError, match="outside the timing model's stroke"):
        build_schedule(path, limits=ScheduleLimits(min_length_mm=30.0))


def test_schedule_for_targets_solves_warm_started_and_records_everything():
    robot = tc.Robot.paper()
    targets = [[300.0, 0.0, -800.0], [250.0, 120.0, -800.0], [150.0, 200.0, -820.0]]
    s = schedule_for_targets(robot, targets)
    check_rules(s)
    m = s.metadata
    assert m["solver_status"] == ["converged"] * 3
    assert m["targets_mm"] == targets and m["robot"]["length"] == 1000.0 and m["mode"] == "geometric"
    assert m["timing"]["format"] == "torchcont.timing" and m["geometry"]["radial_offset"] == 12.0
    assert s.initial_lengths_mm == (67.5,) * 30
    # the schedule ends at the airbag lengths of the solved configurations (up to the minimum pulse)
    sol = tc.solve(robot, targets)
    want = geo.airbag_lengths(robot, sol).flat().numpy()
    sim = simulate(s)
    for i, k in enumerate(m["path_step_end"]):
        assert np.abs(sim[k] - want[i]).max() < 1.5
        assert below_minimum_pulse(s, sim[k], want[i])
    loaded = Schedule.from_json(s.to_json())
    assert loaded == s and loaded.metadata["targets_mm"] == targets


def test_schedule_for_targets_refuses_infeasible_targets_by_name():
    robot = tc.Robot.paper()
    g = geo.AirbagGeometry(radial_offset=40.0)  # a layout that cannot bend far
    with pytest.raises(ValueError, match=r"target 0 .*airbag \d+ \(section \d, airbag \d\) needs .* pass clip=True"):
        schedule_for_targets(robot, [[300.0, 0.0, -500.0]], geometry=g)
    s = schedule_for_targets(robot, [[300.0, 0.0, -500.0]], geometry=g, clip=True)
    clipped = s.metadata["clipped_by_geometry"]
    assert clipped and all(step == 1 and not 35.0 <= raw <= 100.0 for step, _, raw in clipped)
    for _, k, raw in clipped:
        assert s.steps[s.metadata["path_step_end"][0]].lengths_mm[k] == pytest.approx(
            35.0 if raw < 35 else 100.0, abs=0.1
        )
    with pytest.raises(ValueError, match=r"targets must have shape \(S, 3\)"):
        schedule_for_targets(robot, [[1.0, 2.0]])
