"""plot_path: the figure of a controlled path."""

from __future__ import annotations

import pytest

import torchcont as tc
from torchcont.control.plots import plot_path


def _step(w, c, err, force=0.0, true=True):
    r = {"event": "step", "waypoint": w, "correction": c, "target_mm": [100.0 * w, 0.0, -900.0],
         "measured_mm": [100.0 * w + err, 0.0, -900.0], "error_mm": err, "contact_force_n": force}  # fmt: skip
    if true:
        r["true_mm"], r["true_error_mm"] = r["measured_mm"], err
    return r


def test_plot_path_draws_three_panels_and_writes_a_png(tmp_path):
    records = [{"event": "start"}, _step(0, 0, 30.0), _step(0, 1, 4.0, 0.5), _step(1, 0, 20.0), _step(1, 1, 2.0)]
    fig = plot_path(records, [tc.Cylinder((50.0, 0.0, -600.0), (0.0, 1.0, 0.0), 20.0, 200.0)])
    a, b, c = fig.axes  # (b): measured, true and a grey line at each of the 2 waypoints
    assert len(b.lines) == 2 + 2 and [round(y, 3) for y in c.lines[0].get_ydata()] == [0.0, 0.5, 0.0, 0.0]
    plot_path([_step(0, 0, 5.0, true=False)], path=str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").stat().st_size > 5_000


def test_plot_path_needs_a_step():
    with pytest.raises(ValueError, match="no step records"):
        plot_path([{"event": "start"}, {"event": "stop"}])
