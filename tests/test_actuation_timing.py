"""Airbag timing model (torchcont/actuation/timing.py): curves, inverse, calibration, JSON."""

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchcont.actuation.timing import DEFLATE, HOLD, INFLATE, TimingModel, calibrate, read_timing_csv

M = TimingModel()
lengths = st.floats(35.0, 100.0)


def test_curves_are_monotone_and_span_the_stroke():
    t = np.linspace(0.0, 20000.0, 2001)
    up, down = M.inflation_curve(t), M.deflation_curve(t)
    assert up[0] == M.min_length and down[0] == M.max_length
    assert (np.diff(up) >= 0).all() and (np.diff(down) <= 0).all()
    assert (np.diff(up[2:]) > 0).all()  # strictly after the dead time
    t_in, t_out = M.full_stroke_ms
    assert abs(M.inflation_curve(t_in) - M.max_length) < 1e-9
    assert abs(M.deflation_curve(t_out) - M.min_length) < 1e-9
    assert 1000 < t_in < 10000 and 1000 < t_out < 10000
    assert not M.measured and "placeholder" in M.source


@settings(max_examples=100, deadline=None)
@given(lengths, lengths)
def test_time_to_and_length_after_are_inverse(a, b):
    move = M.time_to(a, b)
    if abs(b - a) <= 0.05:
        assert move.action == HOLD and move.open_ms == 0.0
        return
    assert move.action == (INFLATE if b > a else DEFLATE)
    assert move.open_ms > (M.inflate_delay_ms if b > a else M.deflate_delay_ms)
    assert abs(float(M.length_after(a, move.action, move.open_ms)) - b) < 1e-9


@settings(max_examples=50, deadline=None)
@given(st.lists(lengths, min_size=3, max_size=3, unique=True).map(sorted))
def test_moves_compose_like_the_ode(abc):
    """dℓ/dt = (A − ℓ)/τ: going a → c takes as long as a → b → c (less one dead time)."""
    a, b, c = abc
    if b - a < 0.1 or c - b < 0.1:
        return
    for lo, mid, hi in ((a, b, c), (c, b, a)):
        whole = float(M.time_to(lo, hi).open_ms)
        parts = float(M.time_to(lo, mid).open_ms) + float(M.time_to(mid, hi).open_ms)
        delay = M.inflate_delay_ms if hi > lo else M.deflate_delay_ms
        assert abs(parts - delay - whole) < 1e-6


def test_time_to_is_vectorised_and_takes_tensors():
    a = torch.tensor([[40.0, 90.0, 60.0]], dtype=torch.float64)
    b = np.array([[80.0], [60.0]])
    move = M.time_to(a, b)
    assert move.action.shape == (2, 3) and move.open_ms.shape == (2, 3)
    assert move.action.tolist() == [[INFLATE, DEFLATE, INFLATE], [INFLATE, DEFLATE, HOLD]]
    assert move.open_ms[1, 2] == 0.0
    # monotone: a longer move takes longer
    assert M.time_to(40.0, 90.0).open_ms > M.time_to(40.0, 80.0).open_ms > M.time_to(50.0, 80.0).open_ms


def test_out_of_range_lengths_are_refused():
    with pytest.raises(ValueError, match="outside"):
        M.time_to(30.0, 50.0)
    with pytest.raises(ValueError, match="outside"):
        M.time_to(50.0, [60.0, 101.0])
    with pytest.raises(ValueError, match="finite"):
        M.time_to(np.nan, 50.0)
    with pytest.raises(ValueError, match="inflate_asymptote"):
        TimingModel(inflate_asymptote=99.0)
    with pytest.raises(ValueError, match="deflate_asymptote"):
        TimingModel(deflate_asymptote=36.0)
    with pytest.raises(ValueError, match="tau"):
        TimingModel(inflate_tau_ms=0.0)


def synthetic(true: TimingModel, seed: int, noise: float = 0.3, n: int = 60):
    rng = np.random.default_rng(seed)
    ti = np.sort(rng.uniform(0.0, 6000.0, n))
    to = np.sort(rng.uniform(0.0, 5000.0, n))
    li = true.inflation_curve(ti) + rng.normal(0.0, noise, n)
    lo = true.deflation_curve(to) + rng.normal(0.0, noise, n)
    return ti, li, to, lo


@pytest.mark.parametrize("seed", [0, 1])
def test_calibrate_recovers_known_parameters_from_noisy_data(seed):
    true = TimingModel(
        inflate_asymptote=108.0,
        inflate_tau_ms=900.0,
        inflate_delay_ms=60.0,
        deflate_asymptote=28.0,
        deflate_tau_ms=1700.0,
        deflate_delay_ms=25.0,
    )
    fit = calibrate(synthetic(true, seed))
    assert fit.measured
    assert abs(fit.inflate_asymptote - 108.0) < 1.0 and abs(fit.deflate_asymptote - 28.0) < 1.5
    assert abs(fit.inflate_tau_ms / 900.0 - 1) < 0.05 and abs(fit.deflate_tau_ms / 1700.0 - 1) < 0.05
    assert abs(fit.inflate_delay_ms - 60.0) < 20.0 and abs(fit.deflate_delay_ms - 25.0) < 30.0
    assert 0.2 < fit.inflate_rms_mm < 0.4 and 0.2 < fit.deflate_rms_mm < 0.4  # the noise, not a misfit
    # what matters for planning: the open times agree with the truth within a few per cent
    a, b = np.array([40.0, 60.0, 90.0]), np.array([90.0, 45.0, 50.0])
    assert np.allclose(fit.time_to(a, b).open_ms, true.time_to(a, b).open_ms, rtol=0.05)


def test_calibrate_from_csv_writes_json_that_loads_back(tmp_path):
    true = TimingModel(inflate_tau_ms=1100.0, deflate_tau_ms=800.0)
    ti, li, to, lo = synthetic(true, 3, noise=0.2)
    csv = tmp_path / "fig5.csv"
    rows = ["direction,time_ms,length_mm"]
    rows += [f"inflate,{t},{v}" for t, v in zip(ti, li, strict=True)] + [
        f"deflate,{t},{v}" for t, v in zip(to, lo, strict=True)
    ]
    csv.write_text("\n".join(rows) + "\n")
    got = read_timing_csv(csv)
    assert np.allclose(got[0], ti) and np.allclose(got[3], lo)
    fit = calibrate(csv)
    assert abs(fit.inflate_tau_ms / 1100.0 - 1) < 0.05
    assert str(csv) in fit.source
    out = tmp_path / "timing.json"
    fit.save(out)
    assert json.loads(out.read_text())["format"] == "torchcont.timing"
    assert TimingModel.load(out) == fit
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # atomic: no temp left


def test_malformed_calibration_data_is_rejected(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,length\n1,2\n")
    with pytest.raises(ValueError, match="expected a header"):
        calibrate(bad)
    bad.write_text("direction,time_ms,length_mm\nsideways,1,40\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: direction"):
        calibrate(bad)
    bad.write_text("direction,time_ms,length_mm\ninflate,abc,40\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: time_ms and length_mm must be numbers"):
        calibrate(bad)
    with pytest.raises(ValueError, match="cannot read"):
        calibrate(tmp_path / "missing.csv")
    t = np.linspace(0, 3000, 3)
    with pytest.raises(ValueError, match="at least 4"):
        calibrate((t, M.inflation_curve(t), t, M.deflation_curve(t)))
    # an airbag that never gets to 100 mm: refused, not forced
    t = np.linspace(0, 6000, 40)
    weak = 90.0 - 55.0 * np.exp(-t / 800.0)
    with pytest.raises(ValueError, match="not usable.*inflate_asymptote"):
        calibrate((t, weak, t, M.deflation_curve(t)))


def test_load_rejects_bad_files(tmp_path):
    p = tmp_path / "t.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        TimingModel.load(p)
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="not torchcont timing"):
        TimingModel.load(p)
    d = M.to_dict()
    d["tau"] = 3
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="unknown timing parameters"):
        TimingModel.load(p)
    d = M.to_dict()
    d["inflate_tau_ms"] = "fast"
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="inflate_tau_ms must be a finite number"):
        TimingModel.load(p)
    assert math.isfinite(TimingModel.from_dict(M.to_dict()).inflate_tau_ms)


def test_string_actions_and_composition():
    """The simulator interface: ``length_after(length_mm, "inflate"|"deflate", ms)``; pulses compose
    when there is no dead time, and do not when there is one."""
    assert M.composes
    for action in ("inflate", "deflate"):
        one = float(M.length_after(60.0, action, 700.0))
        two = float(M.length_after(float(M.length_after(60.0, action, 300.0)), action, 400.0))
        assert abs(one - two) < 1e-12
    assert float(M.length_after(60.0, "hold", 500.0)) == 60.0
    assert M.length_after([50.0, 60.0], ["inflate", "deflate"], 500.0).tolist() == [
        float(M.length_after(50.0, INFLATE, 500.0)),
        float(M.length_after(60.0, DEFLATE, 500.0)),
    ]
    with pytest.raises(ValueError, match="action must be"):
        M.length_after(50.0, "vent", 10.0)
    lagged = TimingModel(inflate_delay_ms=40.0)
    assert not lagged.composes
    one = float(lagged.length_after(60.0, "inflate", 700.0))
    two = float(lagged.length_after(float(lagged.length_after(60.0, "inflate", 300.0)), "inflate", 400.0))
    assert two < one - 0.1
    assert abs(float(lagged.length_after(60.0, "inflate", 40.0)) - 60.0) < 1e-12  # nothing moves in the dead time
