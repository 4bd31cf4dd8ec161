"""torchcont reproduce: the quick run writes every figure and number; figures draw headless."""

import argparse
import json
import math

import numpy as np
import pytest

import torchcont as tc
import torchcont.reproduce as rp
from torchcont.reproduce import cli as reproduce_cli
from torchcont.reproduce import experiments as ex
from torchcont.reproduce import figures, report, runner

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path) -> bool:
    with open(path, "rb") as f:
        head = f.read(8)
    return head == PNG_MAGIC and path.stat().st_size > 5_000


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    import torch

    out = tmp_path_factory.mktemp("reproduce")
    before = torch.get_num_threads()
    rep = rp.run(out, quick=True, progress=False)
    assert torch.get_num_threads() == before  # the run's thread setting is undone
    return rep


def test_quick_run_report_references_every_figure_and_each_is_a_png(quick):
    text = quick.report.read_text(encoding="utf-8")
    assert set(quick.figures) == {"fig6_error_time", "fig7_configurations", "fig9_sia", "fig11_obstacles"}
    for path in quick.figures.values():
        assert path.parent == quick.out_dir
        assert f"]({path.name})" in text, f"report.md does not show {path.name}"
        assert _is_png(path), f"{path} is not a non-empty PNG"
    for heading in (
        "## Summary against the paper",
        "## Fig. 6",
        "## Experiment 1",
        "## Experiment 2",
        "## Experiment 3",
    ):
        assert heading in text
    assert "3.04" in text and "2.045" in text and "2.446" in text  # the paper's numbers are in the summary table


def test_quick_run_summary_json_has_the_numbers_of_each_experiment(quick):
    s = json.loads(quick.summary_path.read_text(encoding="utf-8"))
    f6 = s["fig6"]
    n = f6["n"]
    assert len(n) >= 3 and 20 in n
    for form in ("paper", "kkt"):
        sw = f6["formulations"][form]
        for key in ("e_m", "time_ms", "batch_ms", "batch_e_m_median"):
            assert len(sw[key]) == len(n) and all(v is not None and v >= 0 for v in sw[key]), (form, key)
        assert all(v > 0 for v in sw["time_ms"])
    # kkt meets the target to solver tolerance, Eq. 33 as least squares cannot (seed note 3)
    assert max(f6["formulations"]["kkt"]["e_m"]) < 1e-6
    assert min(f6["formulations"]["paper"]["e_m"]) > 1e-3

    e1 = s["exp1"]
    assert len(e1["targets_mm"]) == 5
    vc = e1["models"]["VC"]
    # the fifth target, (0, 0, −950) mm, is an unstable equilibrium at n = 20 (issue #23): UNSTABLE
    assert vc["available"] and vc["status"] == ["CONVERGED"] * 4 + ["UNSTABLE"]
    assert max(vc["tip_error_mm"]) < 1e-6
    for name in ("PCC", "Cosserat"):
        m = e1["models"][name]
        assert m["available"] or m["note"], f"{name} missing without a reason"
    # the baselines exist: the quick run must have run them (a failure would only show as a note)
    assert e1["models"]["PCC"]["available"], e1["models"]["PCC"]["note"]
    assert e1["models"]["Cosserat"]["status"][0] == "CONVERGED", e1["models"]["Cosserat"]["note"]
    assert e1["differences_mm"]["VC–Cosserat"][0] < 20.0  # same physics, n = 20 discretisation error
    assert set(e1["differences_mm"]) >= {"VC–PCC", "VC–Cosserat"}
    rt = e1["model_error"]
    assert {r["mode"] for r in rt} == {"geometric", "gravity_compensated"}
    paper_geo = next(r for r in rt if r["robot"].startswith("paper") and r["mode"] == "geometric")
    # the paper robot hangs when let go: e_m is a large fraction of L (docs/actuation.md)
    assert np.nanmedian(np.array(paper_geo["e_m_mm"], dtype=float)) > 100.0

    e2 = s["exp2"]
    assert len(e2["targets_mm"]) == 25 and e2["labels"][0] == "S1" and e2["labels"][-1] == "A10"
    assert e2["models"]["VC"]["status"].count("CONVERGED") == 25
    assert max(e2["models"]["VC"]["tip_error_mm"]) < 1e-6

    cases = s["exp3"]["cases"]
    assert set(cases) == {"paper-e3.1", "paper-e3.2"}
    for c in cases.values():
        assert len(c["status"]) == 5
        assert c["contact_nodes"][0] == 0 and all(k > 0 for k in c["contact_nodes"][1:])  # point 1 free, 2–5 touch
        assert max(c["penetration_mm"]) < 0.1
    assert s["exp3"]["mirror_asymmetry_mm"] < 1e-3  # E3.2 is E3.1 mirrored in y
    assert s["warm_up_seconds"] > 0 and s["seconds"] > s["warm_up_seconds"]
    assert f"of which {s['warm_up_seconds']:.0f} s warm-up before the timed solves" in quick.report.read_text()


def test_sia_targets_are_the_three_letters_in_the_plane():
    t, labels = rp.sia_targets(plane_z=-850.0, height=150.0, centre_y=0.0)
    assert t.shape == (25, 3)
    assert [lab[0] for lab in labels] == ["S"] * 10 + ["I"] * 5 + ["A"] * 10
    assert np.all(t[:, 2] == -850.0)
    for letter in "SIA":
        y = t[[i for i, lab in enumerate(labels) if lab[0] == letter], 1]
        assert y.max() - y.min() == pytest.approx(150.0, abs=1.0)
        assert np.abs(y).max() <= 75.0 + 1e-9
    assert np.allclose(t[10:15, 0], 0.0) and np.allclose(np.diff(t[10:15, 1]), -37.5)  # I: top to bottom
    # the default word: off the vertical through the base, every point reachable
    t, _ = rp.sia_targets()
    assert np.linalg.norm(t[:, :2], axis=1).min() > 100.0
    assert np.linalg.norm(t, axis=1).max() < 0.9 * tc.Robot.paper().length


def test_a_missing_or_failing_baseline_is_reported_not_faked(monkeypatch):
    import torch

    def broken(robot, targets, n_elements):
        raise RuntimeError("boom")

    monkeypatch.setattr(ex, "_baseline", lambda name, progress=False: (broken, ""))
    T = torch.tensor(rp.EXP1_TARGETS, dtype=torch.float64)
    m = ex._run_baseline("PCC", tc.Robot.paper(), T, 20)
    assert not m.available and "boom" in m.note and m.status == ["NOT_RUN"] * 5
    assert np.isnan(m.tip_error).all()
    assert report._model_cell(m, 0) == "n/a"
    monkeypatch.setattr(ex, "_baseline", lambda name, progress=False: (None, "module not there"))
    assert ex._run_baseline("Cosserat", tc.Robot.paper(), T, 20).note == "module not there"
    vc = ex._from_solution("VC", tc.solve(tc.Robot.paper(), T), T, 0.0)
    d = ex._differences({"VC": vc, "PCC": m})
    assert np.isnan(d["VC–PCC"]).all()
    d = ex._differences({"VC": vc, "Cosserat": vc})
    assert np.all(d["VC–Cosserat"] == 0.0)


# ------------------------------------------------------------------------------------------------
# Figures on small synthetic inputs
# ------------------------------------------------------------------------------------------------


def _hanging(targets: np.ndarray, n: int = 10) -> np.ndarray:
    """(B, n+1, 3) straight segments from the base to each target (a stand-in shape)."""
    s = np.linspace(0.0, 1.0, n + 1)[None, :, None]
    return s * np.asarray(targets, float)[:, None, :]


def _shapes(targets, names=("VC", "PCC", "Cosserat"), missing=("Cosserat",)):
    B = len(targets)
    models = {}
    for k, name in enumerate(names):
        if name in missing:
            models[name] = ex._missing(name, B, "not available in this test")
        else:
            pos = _hanging(targets) + 5.0 * k
            models[name] = rp.ModelShapes(name, pos, ["CONVERGED"] * B, np.zeros(B), 0.1)
    return rp.ShapeExperiment(
        np.asarray(targets, float), [f"P{i + 1}" for i in range(B)], models, ex._differences(models)
    )


def test_fig6_draws_with_and_without_the_cosserat_convergence(tmp_path):
    n = [5, 20, 50]
    sw = rp.Sweep(
        e_m=np.array([30.0, 40.0, 2.0]),
        status=["STALLED"] * 3,
        time_ms=np.array([1.0, 2.0, 5.0]),
        batch_ms=np.array([0.1, 0.2, 0.5]),
        batch_e_m_median=np.array([100.0, 200.0, 300.0]),
        batch_converged=np.zeros(3),
    )
    kkt = rp.Sweep(np.array([0.0, 1e-11, 1e-12]), ["CONVERGED"] * 3, np.ones(3), np.ones(3), np.zeros(3), np.ones(3))
    res = rp.Fig6Result(n, {"paper": sw, "kkt": kkt}, 16, 3, rp.FIG6_TARGET)
    p = figures.fig6_error_time(res, tmp_path / "a.png")
    assert _is_png(p)
    res.convergence_n, res.convergence_mm = [10, 20, 40], [[12.0, 25.0], [3.0, 14.0], [0.7, float("nan")]]
    res.convergence_labels = ["P1", "P5"]
    assert _is_png(figures.fig6_error_time(res, tmp_path / "b.png"))


def test_fig7_has_one_panel_per_model_plus_the_overlay(tmp_path):
    import matplotlib.pyplot as plt

    exp = _shapes(np.array(rp.EXP1_TARGETS))
    before = set(plt.get_fignums())  # other tests may leave figures open
    p = figures.fig7_configurations(exp, tmp_path / "f7.png")
    assert _is_png(p)
    assert set(plt.get_fignums()) <= before  # closed after saving


def test_fig7_note_of_an_unconverged_target_does_not_cover_the_axes():
    import matplotlib.pyplot as plt

    exp = _shapes(np.array(rp.EXP1_TARGETS), names=("VC", "PCC"), missing=())
    exp.models["PCC"].status[4] = "MAX_ITERATIONS"
    fig = figures._fig7(exp, tc.Robot.paper(), (15.0, -50.0))
    try:
        renderer = fig.canvas.get_renderer()
        ax = fig.axes[1]  # the PCC panel
        note = [t for t in ax.texts if t.get_text().startswith("not converged")]
        assert len(note) == 1 and "P5" in note[0].get_text()
        box = note[0].get_window_extent(renderer)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            labels = [t for t in axis.get_ticklabels() if t.get_text()] + [axis.label]
            for t in labels:
                assert not box.overlaps(t.get_window_extent(renderer)), f"the note covers {t.get_text()!r}"
    finally:
        plt.close(fig)


def test_fig9_and_fig11_draw_headless(tmp_path):
    t, labels = rp.sia_targets()
    exp = _shapes(t, missing=())
    exp.labels = labels
    assert _is_png(figures.fig9_sia(exp, tmp_path / "f9.png"))

    cyl = tc.Cylinder.preset("paper-e3.1")
    T = np.array(rp.EXP3_TARGETS["paper-e3.1"])
    pos = _hanging(T)
    cf = np.zeros_like(pos)
    cf[1:, 4] = (0.5, 0.0, 0.2)
    case = rp.ObstacleCase(
        name="paper-e3.1",
        cylinder=cyl,
        targets=T,
        positions=pos,
        free_positions=pos + 10.0,
        contact_forces=cf,
        contacts=np.linalg.norm(cf, axis=-1) > 0,
        status=["CONVERGED"] * 4 + ["STALLED"],
        penetration=np.zeros(5),
        outer_iterations=np.ones(5, int),
        iterations=np.ones(5, int),
        tip_error=np.zeros(5),
        seconds=0.1,
    )
    assert _is_png(figures.fig11_obstacles([case], tmp_path / "f11.png"))


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def _parse(argv):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    reproduce_cli.add_parser(sub)
    return p.parse_args(argv)


def test_cli_defaults_and_bad_out(tmp_path, capsys):
    args = _parse(["reproduce"])
    assert args.out == "reproduce_out" and not args.quick
    f = tmp_path / "file.txt"
    f.write_text("x")
    assert reproduce_cli.run(_parse(["reproduce", "--out", str(f), "--quick"])) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchcont: error:") and err.count("\n") == 1


def test_cli_runs_reproduce_with_its_arguments(tmp_path, monkeypatch, capsys):
    seen = {}

    def fake_run(out, quick=False, progress=True, threads=1, calibration=None):
        seen.update(out=out, quick=quick, progress=progress, threads=threads, calibration=calibration)
        (out / "report.md").parent.mkdir(parents=True, exist_ok=True)
        return rp.Report(out, out / "report.md", out / "summary.json", {}, {}, 0.5)

    monkeypatch.setattr(runner, "run", fake_run)
    code = reproduce_cli.run(_parse(["reproduce", "--out", str(tmp_path / "o"), "--quick", "--no-progress"]))
    assert code == 0
    assert seen["quick"] is True and seen["progress"] is False and str(seen["out"]).endswith("o")
    assert seen["threads"] == 1
    assert "report.md" in capsys.readouterr().out
    reproduce_cli.run(_parse(["reproduce", "--out", str(tmp_path / "o"), "--threads", "0"]))
    assert seen["threads"] is None and seen["quick"] is False and seen["calibration"] is None
    assert reproduce_cli.run(_parse(["reproduce", "--threads", "-1"])) == 2
    from torchcont.calibration import result

    reproduce_cli.run(_parse(["reproduce", "--out", str(tmp_path / "o"), "--robot", str(result.STAND_IN)]))
    assert seen["calibration"] == str(result.STAND_IN)  # the round trip's robot file


def test_first_run_says_it_compiles_before_the_warm_up_and_opens_the_bar_after(tmp_path, monkeypatch):
    import io

    stream = io.StringIO()
    seen = {}

    class Stop(Exception):
        pass

    def warm_up(robot):
        seen["said"] = stream.getvalue()
        seen["bar"] = bar.bar
        return 12.0

    def fig6(*args, **kwargs):
        seen["bar_at_fig6"] = bar.bar
        seen["said_at_fig6"] = stream.getvalue()
        raise Stop

    bar = ex.Progress(True, stream)
    monkeypatch.setattr(runner, "kernels_cached", lambda: False)
    monkeypatch.setattr(runner, "warm_up", warm_up)
    monkeypatch.setattr(runner, "fig6", fig6)
    with pytest.raises(Stop):
        runner._run(tmp_path, True, bar)
    said = f"torchcont reproduce: compiling the solver kernels once ({ex.COMPILE_TIME} on 2 cores"
    assert seen["said"].startswith(said)
    assert seen["bar"] is None  # no bar while compiling: its ETA would include the compilation
    assert seen["bar_at_fig6"] is not None and "warm-up 12 s" in seen["said_at_fig6"]
    assert bar.bar is None  # closed on the way out
    monkeypatch.setattr(runner, "kernels_cached", lambda: True)
    stream.truncate(0)
    stream.seek(0)
    with pytest.raises(Stop):
        runner._run(tmp_path, True, bar)
    assert seen["said"].startswith("torchcont reproduce: warming up the solver")
    quiet = ex.Progress(False, stream)
    quiet.note("x")
    quiet.open(3)
    assert quiet.bar is None


def test_run_rejects_bad_threads_and_restores_torch_threads(tmp_path):
    import torch

    before = torch.get_num_threads()
    with pytest.raises(ValueError, match="threads"):
        rp.run(tmp_path, quick=True, progress=False, threads=0)
    assert torch.get_num_threads() == before


def test_json_helper_replaces_nan_and_numpy():
    out = report.to_json({"a": np.array([1.0, math.nan]), "b": (np.float64(2.0), np.int64(3)), "c": np.bool_(True)})
    assert json.loads(json.dumps(out)) == {"a": [1.0, None], "b": [2.0, 3], "c": True}
