"""torchcont.calibration: measurement files, the model's Jacobian, the fit, calibration.json, CLI."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

import torchcont as tc
from torchcont import cli
from torchcont.actuation import geometry as actuation
from torchcont.actuation.timing import TimingModel
from torchcont.calibration import fitting, report, result, synthetic
from torchcont.calibration.format import Measurements, load_measurements

F64 = torch.float64


@pytest.fixture(scope="module")
def data():
    return synthetic.generate(24, noise_mm=1.0, seed=3, markers=(500.0,))


def test_measurement_files_round_trip(tmp_path, data):
    clean, _, _ = data
    for name in ("m.json", "m.csv"):
        clean.save(tmp_path / name)
        back = load_measurements(tmp_path / name)
        assert back.ids == clean.ids and back.marker_s == (500.0,)
        for f in ("lengths", "tip", "tip_force", "markers"):
            assert torch.equal(getattr(back, f), getattr(clean, f)), (name, f)


def test_measurement_files_refuse_malformed(tmp_path, data):
    clean, _, _ = data
    d = clean.to_json()
    d["measurements"][3]["tip"] = [1.0, 2.0]
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"measurements\[3\].tip must have shape \(3,\)"):
        load_measurements(tmp_path / "bad.json")
    (tmp_path / "bad.csv").write_text("id,l1_1,l1_2,l1_3,tip_x,tip_y\na,1,2,3,4,5\n")
    with pytest.raises(ValueError, match="'tip_z'"):
        load_measurements(tmp_path / "bad.csv")
    (tmp_path / "nan.csv").write_text("id,l1_1,l1_2,l1_3,tip_x,tip_y,tip_z\na,1,2,x,4,5,6\n")
    with pytest.raises(ValueError, match="row 1, column 'l1_3'"):
        load_measurements(tmp_path / "nan.csv")
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(ValueError, match="torchcont-measurements/1"):
        load_measurements(tmp_path / "other.json")


def test_rest_curvature_matches_actuation_geometry():
    robot = tc.Robot.paper()
    g = actuation.AirbagGeometry(radial_offset=9.5)
    lengths = 67.5 + 10 * torch.randn(3, robot.n_sections, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    ref = actuation.rest_curvature(robot, lengths, 20, g)
    ours = fitting.rest_curvature(lengths, torch.full((3,), 9.5, dtype=F64), g, 20, robot.length)
    torch.testing.assert_close(ours, ref, rtol=1e-13, atol=1e-15)


def test_model_jacobian_matches_finite_differences(data):
    clean, _, _ = data
    sub = clean.index(slice(0, 4))
    names = fitting.DEFAULT_FIT
    model = fitting.Model(synthetic.stand_in(), actuation.AirbagGeometry(), sub, names)
    x0 = np.linspace(-0.2, 0.3, len(names))
    _, J, conv = model.predict(x0)
    assert bool(conv.all()) and J.shape == (4, 6, len(names))  # tip and one marker
    eps = 1e-4

    def cold(x):
        model.init = None  # the same cold start on both sides
        return model.predict(x, False)[0]

    for j in range(len(names)):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += eps
        xm[j] -= eps
        fd = (cold(xp) - cold(xm)) / (2 * eps)
        torch.testing.assert_close(J[..., j], fd, rtol=1e-6, atol=1e-6 * float(fd.abs().max()))


def test_noise_free_fit_recovers_hidden_parameters(data):
    clean, _, truth = data
    res = fitting.fit(synthetic.stand_in(), clean, fitting.DEFAULT_FIT)
    for k in fitting.DEFAULT_FIT:
        assert abs(res.values[k] - truth[k]) <= 1e-6 * max(abs(truth[k]), 1e-3), k
    assert res.converged and res.correlations.shape == (9, 9)
    np.testing.assert_allclose(np.diag(res.correlations), 1.0)


def test_noisy_calibration_beats_nominal_on_held_out(tmp_path, data):
    clean, noisy, truth = data
    res, stats = report.calibrate(noisy, synthetic.stand_in(), held_out=0.25, seed=1, plot=str(tmp_path / "r.png"))
    assert stats["held_out_count"] == 6 and stats["fitted"] == 18
    assert stats["held_out"]["after"]["median"] < 0.05 * stats["held_out"]["before"]["median"]
    assert (tmp_path / "r.png").stat().st_size > 10_000


def test_robust_loss_resists_outliers(data):
    clean, _, truth = data
    tip = clean.tip.clone()
    tip[[2, 9, 15], 0] += 80.0  # three gross tracker outliers
    bad = Measurements(clean.lengths, tip, clean.tip_force)
    names = fitting.DEFAULT_FIT
    errs = {}
    for loss in ("linear", "soft_l1"):
        res = fitting.fit(synthetic.stand_in(), bad, names, loss=loss)
        errs[loss] = abs(res.values["bending_stiffness"] / truth["bending_stiffness"] - 1)
    assert errs["soft_l1"] < 0.02 and errs["soft_l1"] < 0.25 * errs["linear"], errs


def test_calibration_file_loads_as_robot(tmp_path, data):
    clean, _, _ = data
    res, stats = report.calibrate(clean, synthetic.stand_in(), ("bending_stiffness", "radial_offset"), held_out=0)
    path = tmp_path / "calibration.json"
    result.save(path, res, stats)
    robot, geom, timing = result.load(path)
    assert robot == res.robot and geom == res.geometry and timing is None
    assert result.load_robot(path) == res.robot
    (tmp_path / "robot.json").write_text(json.dumps({"bending_stiffness": 5e5}))
    assert result.load_robot(tmp_path / "robot.json").EI == 5e5
    (tmp_path / "bad.json").write_text(json.dumps({"stiffness": 1}))
    with pytest.raises(ValueError, match="unknown fields"):
        result.load_robot(tmp_path / "bad.json")


def test_cli_calibrate(tmp_path, data, capsys):
    _, noisy, _ = data
    noisy.save(tmp_path / "m.csv")
    out = tmp_path / "cal.json"
    rc = cli.main(["calibrate", str(tmp_path / "m.csv"), "--out", str(out), "--quiet", "--json"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["fitted"] + stats["held_out_count"] == 24
    assert result.load_robot(out).EI != synthetic.stand_in().EI
    rc = cli.main(["calibrate", str(tmp_path / "m.csv"), "--params", "stiffness", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--params" in err
    rc = cli.main(["calibrate", str(tmp_path / "missing.csv"), "--quiet"])
    assert rc == 2 and capsys.readouterr().err.startswith("torchcont: error:")


def test_dataset_robot_option_takes_a_calibration(tmp_path, data, capsys):
    clean, _, _ = data
    res, stats = report.calibrate(clean, synthetic.stand_in(), ("bending_stiffness",), held_out=0)
    result.save(tmp_path / "cal.json", res, stats)
    ds = str(tmp_path / "ds")
    args = ["dataset", "generate", "--out", ds, "--samples", "4", "--chunk", "4", "--robot", str(tmp_path / "cal.json")]
    assert cli.main(args) == 0
    capsys.readouterr()
    assert cli.main(["dataset", "info", ds, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["robot"]["bending_stiffness"] == pytest.approx(res.robot.EI)


def test_measurements_with_obstacles_round_trip_and_fit(tmp_path):
    nominal, geom = synthetic.stand_in(), actuation.AirbagGeometry()
    lengths, force = synthetic.poses(6, 4, nominal, geom)
    truth = {"bending_stiffness": 1.3e6, "weight_per_length": 0.003}
    true_robot, true_geom = fitting.apply(nominal, geom, truth)
    free = Measurements(lengths, torch.zeros(6, 3, dtype=F64), force)
    free_tips = fitting.Model(true_robot, true_geom, free, ("bending_stiffness",)).predict(np.zeros(1), False)[0]
    obstacles = []
    for i in range(6):  # even poses: a vertical post 10 mm into the free tip from outside
        x, y, z = free_tips[i].tolist()
        u = torch.tensor([x, y]) / max(math.hypot(x, y), 1e-9)
        off = 30.0 + 20.0 - 10.0  # post radius + robot radius − overlap
        post = tc.Cylinder(point=(x + off * float(u[0]), y + off * float(u[1]), z), direction=(0, 0, 1), radius=30.0)
        obstacles.append((post,) if i % 2 == 0 else ())
    blank = Measurements(lengths, torch.zeros(6, 3, dtype=F64), force, obstacles=obstacles)
    tips, _, conv = fitting.Model(true_robot, true_geom, blank, ("bending_stiffness",)).predict(np.zeros(1), False)
    assert bool(conv.all())
    moved = (tips[:, :3] - free_tips[:, :3]).norm(dim=-1)
    assert bool((moved[0::2] > 1.0).all()) and float(moved[1::2].max()) == 0.0  # the posts push the tips
    meas = Measurements(lengths, tips[:, :3], force, obstacles=obstacles)
    meas.save(tmp_path / "m.json")
    back = load_measurements(tmp_path / "m.json")
    assert back.obstacles == meas.obstacles
    with pytest.raises(ValueError, match="JSON format"):
        meas.save(tmp_path / "m.csv")
    res = fitting.fit(nominal, back, ("bending_stiffness", "weight_per_length"))
    for k, v in truth.items():  # the contact loop stops at 0.01 mm: noise-free is not exact here
        assert abs(res.values[k] / v - 1) < 1e-2, k


# ------------------------------------------------------------------------------------------------
# Valve times as the command: the timing model fitted jointly
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def valve_data():
    return synthetic.generate(30, noise_mm=1.0, seed=2, command="valve")


def test_valve_lengths_match_the_timing_model():
    timing = TimingModel(inflate_delay_ms=40.0, deflate_delay_ms=25.0, inflate_tau_ms=1300.0)
    g = torch.Generator().manual_seed(0)
    t = (torch.rand(5, 10, 3, generator=g, dtype=F64) * 2 - 1) * 2500.0
    t[0, 0] = 0.0
    start = 35.0 + 65.0 * torch.rand(5, 10, 3, generator=g, dtype=F64)
    v = {k: torch.full((5,), getattr(timing, k), dtype=F64) for k in fitting.TIMING_PARAMETERS}
    sign = np.sign(t.numpy()).astype(int)
    for a, default in ((start, None), (torch.where(t < 0, 100.0, 35.0).to(F64), "stops")):
        ours = fitting.valve_lengths(t, None if default else a, v, timing)
        ref = timing.length_after(a.numpy(), sign, np.abs(t.numpy()))
        np.testing.assert_allclose(ours.numpy(), ref, rtol=1e-13, atol=1e-12)
    assert float(fitting.valve_lengths(t, None, v, timing)[0, 0, 0]) == 35.0  # 0 ms: the vented airbag


def test_valve_measurement_files_round_trip_and_refuse_mixtures(tmp_path, valve_data):
    clean, _, _ = valve_data
    starts = Measurements(
        None,
        clean.tip,
        clean.tip_force,
        valve_ms=clean.valve_ms,
        start_lengths=torch.full_like(clean.valve_ms, 50.0),
    )
    for meas in (clean, starts):
        for name in ("v.json", "v.csv"):
            meas.save(tmp_path / name)
            back = load_measurements(tmp_path / name)
            assert back.lengths is None and back.timed
            for f in ("valve_ms", "start_lengths", "tip", "tip_force"):
                a, b = getattr(back, f), getattr(meas, f)
                assert (a is None and b is None) or torch.equal(a, b), (name, f)
    with pytest.raises(ValueError, match="either commanded lengths or valve times"):
        Measurements(clean.valve_ms, clean.tip, clean.tip_force, valve_ms=clean.valve_ms)
    d = clean.to_json()
    d["measurements"][1]["lengths"] = d["measurements"][1]["valve_ms"]
    (tmp_path / "mixed.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"measurements\[1\] has 'lengths'"):
        load_measurements(tmp_path / "mixed.json")
    (tmp_path / "both.csv").write_text("id,l1_1,l1_2,l1_3,t1_1,t1_2,t1_3,tip_x,tip_y,tip_z\na,1,2,3,4,5,6,7,8,9\n")
    with pytest.raises(ValueError, match="not both"):
        load_measurements(tmp_path / "both.csv")


def test_timing_parameters_need_valve_times(data):
    clean, _, _ = data
    with pytest.raises(ValueError, match="need measurements with valve times"):
        fitting.fit(synthetic.stand_in(), clean, ("bending_stiffness", "inflate_tau_ms"))
    assert fitting.default_parameters(clean) == fitting.DEFAULT_FIT


def test_valve_model_jacobian_matches_finite_differences(valve_data):
    clean, _, _ = valve_data
    sub = clean.index(slice(0, 4))
    names = ("bending_stiffness", "radial_offset", *fitting.TIMING_PARAMETERS)
    timing = TimingModel(inflate_delay_ms=30.0, deflate_delay_ms=20.0)  # dead times inside the pulses
    model = fitting.Model(synthetic.stand_in(), actuation.AirbagGeometry(), sub, names, timing=timing)
    x0 = np.linspace(-0.1, 0.15, len(names))
    _, J, conv = model.predict(x0)
    assert bool(conv.all())
    eps = 1e-5

    def cold(x):
        model.init = None
        return model.predict(x, False)[0]

    for j in range(len(names)):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += eps
        xm[j] -= eps
        fd = (cold(xp) - cold(xm)) / (2 * eps)
        torch.testing.assert_close(J[..., j], fd, rtol=1e-6, atol=1e-6 * float(fd.abs().max()), msg=names[j])


def test_noise_free_valve_fit_recovers_robot_and_timing(tmp_path, valve_data):
    clean, _, truth = valve_data
    names = fitting.default_parameters(clean)
    assert set(fitting.DEFAULT_TIMING_FIT) <= set(names)
    res = fitting.fit(synthetic.stand_in(), clean)
    for k in names:
        assert abs(res.values[k] - truth[k]) <= 1e-6 * max(abs(truth[k]), 1e-3), k
    t = res.timing
    assert t.measured and t.inflate_tau_ms == res.values["inflate_tau_ms"]
    assert abs(t.deflate_asymptote / truth["deflate_asymptote"] - 1) < 1e-6
    # the timing model travels in calibration.json and loads where timing is needed
    path = tmp_path / "calibration.json"
    result.save(path, res, {"fitted": len(clean)})
    assert result.load(path)[2] == t and TimingModel.load(path) == t
    assert "valve times" in json.loads(path.read_text())["provenance"]


def test_valve_calibration_with_noise_beats_nominal(valve_data):
    _, noisy, truth = valve_data
    res, stats = report.calibrate(noisy, synthetic.stand_in(), held_out=0.2, seed=0)
    assert stats["held_out"]["after"]["median"] < 0.02 * stats["held_out"]["before"]["median"]
    for k in fitting.DEFAULT_TIMING_FIT:  # within 4 standard errors of the hidden values
        assert abs(res.values[k] - truth[k]) < 4 * res.std_errors[k], k


def test_timing_load_refuses_a_calibration_without_timing(tmp_path, data):
    clean, _, _ = data
    res, stats = report.calibrate(clean, synthetic.stand_in(), ("bending_stiffness",), held_out=0)
    result.save(tmp_path / "cal.json", res, stats)
    with pytest.raises(ValueError, match="no timing model"):
        TimingModel.load(tmp_path / "cal.json")


def test_stand_in_file_is_the_stiff_robot_everywhere():
    from torchcont.envs.airbag_reach import default_robot

    robot, geometry, timing = result.stand_in()
    assert robot == dataclasses.replace(tc.Robot.paper(), bending_stiffness=1e6, torsional_stiffness=8e5)
    assert robot.to_dict() == default_robot().to_dict() and synthetic.stand_in() == robot
    assert geometry == actuation.AirbagGeometry() and timing == TimingModel()
    assert "not fitted" in json.loads(result.STAND_IN.read_text())["provenance"]


def test_calibration_json_reaches_airbags_schedule_and_reproduce(tmp_path, valve_data, capsys):
    """One calibration.json replaces the stand-in and the placeholders wherever they are used."""
    from torchcont.actuation.schedule import Schedule
    from torchcont.reproduce import experiments

    clean, _, _ = valve_data
    res, stats = report.calibrate(clean.index(slice(0, 12)), synthetic.stand_in(), held_out=0)
    cal = tmp_path / "calibration.json"
    result.save(cal, res, stats)
    out = tmp_path / "s.json"
    assert cli.main(["airbags", "schedule", "--preset", "line", "--out", str(out), "--robot", str(cal)]) == 0
    meta = Schedule.load(out).metadata
    assert TimingModel.from_dict(meta["timing"]) == res.timing
    for k, v in res.robot.to_dict().items():  # the robot of the file (its quaternion renormalised on loading)
        np.testing.assert_allclose(meta["robot"][k], v, rtol=1e-14, atol=1e-15, err_msg=k)
    assert "placeholders" not in capsys.readouterr().out
    assert cli.main(["airbags", "schedule", "--preset", "line", "--out", str(out), "--timing", str(cal)]) == 0
    assert TimingModel.from_dict(Schedule.load(out).metadata["timing"]) == res.timing
    capsys.readouterr()
    T = torch.tensor(experiments.EXP1_TARGETS[:1], dtype=F64)
    rows = experiments._round_trip(tc.Robot.paper(), T, cal)
    default = experiments._round_trip(tc.Robot.paper(), T)
    assert rows[2]["robot"].startswith("calibrated") and default[2]["robot"].startswith("stand-in")
    assert rows[2]["e_m_mm"] != default[2]["e_m_mm"]  # a different robot and airbag layout
    rc = cli.main(["reproduce", "--quick", "--out", str(tmp_path / "r"), "--robot", str(tmp_path / "missing.json")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--robot" in err


def test_commands_outside_the_airbag_stroke_are_refused(data, valve_data):
    clean, _, _ = data
    bad = clean.index(torch.arange(len(clean)))
    bad.lengths = bad.lengths.clone()
    bad.lengths[2, 1, 0] = 500.0
    with pytest.raises(ValueError, match=r"measurement m0002: lengths 500 mm is outside the airbag stroke"):
        fitting.fit(synthetic.stand_in(), bad, ("bending_stiffness",))
    timed, _, _ = valve_data
    start = torch.full_like(timed.valve_ms, 67.5)
    start[0, 0, 0] = -5.0
    bad = dataclasses.replace(timed, start_lengths=start)
    with pytest.raises(ValueError, match=r"start_lengths -5 mm is outside the airbag stroke \[35, 100\] mm"):
        fitting.fit(synthetic.stand_in(), bad, ("bending_stiffness",))


def test_noise_free_fit_recovers_hidden_dead_times():
    # the dead times start on their bound (the stand-in's are 0 ms), where the fit used to stop at once
    clean, _, truth = synthetic.generate(40, noise_mm=0.0, seed=1, command="valve", dead_times=True)
    lo, hi = synthetic.DEAD_TIME_MS
    assert lo <= truth["inflate_delay_ms"] <= hi and lo <= truth["deflate_delay_ms"] <= hi
    assert clean.start_lengths is not None and (clean.valve_ms.abs() <= synthetic.SHORT_PULSE_MS).any()
    names = fitting.default_parameters(clean) + ("inflate_delay_ms", "deflate_delay_ms")
    res = fitting.fit(synthetic.stand_in(), clean, names)
    for k in names:
        assert abs(res.values[k] - truth[k]) <= 1e-6 * max(abs(truth[k]), 1e-3), k
    assert res.timing.inflate_delay_ms == res.values["inflate_delay_ms"] and not res.timing.composes
    with pytest.raises(ValueError, match="dead_times needs command='valve'"):
        synthetic.generate(4, dead_times=True)


def test_calibrate_cli_missing_measurements_is_one_line(tmp_path, capsys):
    from torchcont.cli import main

    assert main(["calibrate", str(tmp_path / "nope.csv")]) == 2
    want = f"torchcont: error: cannot read measurements {tmp_path / 'nope.csv'}: No such file or directory"
    assert capsys.readouterr().err.strip() == want
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00binary")
    assert main(["calibrate", str(tmp_path / "bin.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{tmp_path / 'bin.csv'} is not a text CSV file" in err


def test_fewer_coordinates_than_parameters_is_refused(data):
    clean, _, _ = data
    with pytest.raises(ValueError, match="2 poses give 6 measured coordinates, which cannot determine 9 parameters"):
        fitting.fit(synthetic.stand_in(), Measurements(clean.lengths[:2], clean.tip[:2], clean.tip_force[:2]))


def test_tips_in_metres_are_a_one_line_error(data):
    clean, _, _ = data
    metres = dataclasses.replace(clean, tip=clean.tip / 1000.0, markers=None, marker_s=())
    with pytest.raises(ValueError, match=r"tips must be in mm \(metres\?\)"):
        fitting.fit(synthetic.stand_in(), metres, ("bending_stiffness",))


def test_undetermined_parameters_get_infinite_errors_and_are_named(data):
    clean, _, _ = data
    straight = Measurements(torch.full_like(clean.lengths, 67.5), clean.tip, clean.tip_force)
    # equal lengths bend nothing: the airbag offset cannot matter
    res = fitting.fit(synthetic.stand_in(), straight, ("bending_stiffness", "radial_offset"), max_evaluations=4)
    assert res.std_errors["radial_offset"] == math.inf and "radial_offset" in res.undetermined
    assert "undetermined by these poses: " in report.summary(res, _stats_of(res))
    assert json.loads(json.dumps(result.to_json(res, {})))["parameters"]["radial_offset"]["std_error"] is None


def _stats_of(res):
    return {"fitted": 24, "held_out_count": 0, "loss": "linear", "evaluations": res.evaluations, "seconds": 0.0,
            "message": res.message, "sigma_mm": 1.0}  # fmt: skip


def test_a_parameter_that_ends_on_its_bound_is_flagged(data):
    clean, _, truth = data
    far = actuation.AirbagGeometry(radial_offset=100.0)  # its bounds 25–400 mm exclude the true ~9 mm
    res = fitting.fit(synthetic.stand_in(), clean, ("radial_offset",), geometry=far, max_evaluations=15)
    assert res.at_bound == ("radial_offset",) and res.values["radial_offset"] == pytest.approx(25.0)
    assert "AT A BOUND" in report.summary(res, _stats_of(res))


def test_robust_standard_errors_are_not_inflated_by_an_outlier(data):
    _, noisy, _ = data
    tip = noisy.tip.clone()
    tip[3, 0] += 300.0
    bad = Measurements(noisy.lengths, tip, noisy.tip_force)
    plain = Measurements(noisy.lengths, noisy.tip, noisy.tip_force)
    clean = fitting.fit(synthetic.stand_in(), plain, fitting.DEFAULT_FIT)
    robust = fitting.fit(synthetic.stand_in(), bad, fitting.DEFAULT_FIT, loss="soft_l1")
    for k in fitting.DEFAULT_FIT:  # within 30 % of the outlier-free fit's (raw residuals: ~6–50×)
        assert 0.7 * clean.std_errors[k] < robust.std_errors[k] < 1.3 * clean.std_errors[k], k


@pytest.mark.parametrize("loss", ["linear", "soft_l1", "huber", "cauchy", "arctan"])
def test_robust_standard_errors_match_the_spread_of_the_estimates(loss):
    """A line fitted to 60 points of unit noise, 400 times with least_squares' loss (f_scale 2): the mean reported
    standard error is within 12 % of the estimates' spread (0.91–1.05 measured; weighting by ρ′ alone gave 0.77–0.95,
    audit17)."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(1)
    t = np.linspace(-1, 1, 60)
    A = np.stack([np.ones_like(t), t], 1)
    est, ses = [], []
    for _ in range(400):
        y = A @ [1.0, 2.0] + rng.standard_normal(t.size)
        x = least_squares(lambda x, y=y: A @ x - y, [0.0, 0.0], jac=lambda x: A, loss=loss, f_scale=2.0).x
        cov, _ = fitting._covariance(A, fitting.robust_scale(A @ x - y, loss, 2.0, 2))
        est.append(x)
        ses.append(np.sqrt(np.diag(cov)))
    ratio = np.mean(ses, 0) / np.std(est, 0)
    assert np.all(np.abs(ratio - 1.0) < 0.12), ratio  # 400 repeats: ±3.5 % (1σ) of noise


def test_summary_names_the_worst_measurements_and_the_outliers(data):
    _, noisy, _ = data
    tip = noisy.tip.clone()
    tip[5, 1] += 60.0
    bad = Measurements(noisy.lengths, tip, noisy.tip_force, ids=noisy.ids)
    res, stats = report.calibrate(bad, synthetic.stand_in(), loss="soft_l1", held_out=0)
    assert stats["worst"][0]["id"] == noisy.ids[5] and stats["outliers"] == [noisy.ids[5]]
    text = report.summary(res, stats)
    assert f"worst fitted: {noisy.ids[5]}" in text and "off by > 5σ (1 mm)" in text and "unsolved 0 → 0" in text


def test_cli_an_unconverged_fit_exits_1_and_writes_nothing(tmp_path, data, capsys):
    _, noisy, _ = data
    noisy.save(tmp_path / "m.csv")
    out = tmp_path / "cal.json"
    args = ["calibrate", str(tmp_path / "m.csv"), "--out", str(out), "--quiet", "--max-evaluations", "2"]
    assert cli.main(args) == 1
    err = capsys.readouterr().err
    assert "the calibration did not converge" in err and "not written" in err and not out.exists()
    assert cli.main([*args, "--allow-unconverged"]) == 0
    assert "did not converge" in capsys.readouterr().err
    saved = json.loads(out.read_text())
    assert "DID NOT CONVERGE" in saved["provenance"] and saved["converged"] is False


def test_a_tracker_frame_yawed_about_the_vertical_is_absorbed_by_base_yaw(data):
    clean, _, truth = data
    th = math.radians(5.0)
    c, s = math.cos(th), math.sin(th)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    base = torch.tensor(synthetic.stand_in().base_position, dtype=F64)
    yawed = Measurements(clean.lengths, (clean.tip - base) @ R.T + base, clean.tip_force)
    names = (*fitting.DEFAULT_FIT, "base_yaw")
    res = fitting.fit(synthetic.stand_in(), yawed, names)
    err, _ = fitting.tip_errors(res.robot, res.geometry, yawed)
    assert float(err.max()) < 1e-3 and res.values["base_yaw"] == pytest.approx(th, abs=1e-6)
    assert res.values["bending_stiffness"] == pytest.approx(truth["bending_stiffness"], rel=1e-5)
    without, _ = fitting.tip_errors(fitting.fit(synthetic.stand_in(), yawed).robot, res.geometry, yawed)
    assert float(without.max()) > 5.0  # the nine parameters cannot turn the robot about the vertical
