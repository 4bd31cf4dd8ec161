import numpy as np

import torchcont as tc
from torchcont.plotting import plot_configuration, set_equal_3d


def test_plot_configuration_draws_every_sample(tmp_path):
    robot = tc.Robot.paper()
    targets = [[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0]]
    sol = tc.solve(robot, targets, n_elements=8)
    fig = plot_configuration(sol, robot, targets=targets)
    ax = fig.axes[0]
    assert len(ax.lines) == 2  # one backbone per sample
    lims = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
    assert np.allclose(lims[:, 1] - lims[:, 0], lims[0, 1] - lims[0, 0])  # equal axes
    path = tmp_path / "f.png"
    plot_configuration(sol, robot, path=str(path))
    assert path.stat().st_size > 10_000


def test_set_equal_3d_contains_points():
    import matplotlib.pyplot as plt

    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    pts = np.array([[0, 0, 0], [10, 1, -3.0]])
    set_equal_3d(ax, pts)
    assert ax.get_xlim()[0] <= 0 and ax.get_xlim()[1] >= 10
    plt.close(fig)


def _overlapping_tick_labels(fig) -> list[tuple[str, str, str]]:
    """Pairs of visible tick labels on one axis whose drawn boxes overlap (axis name, label, label)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    ax = fig.axes[0]
    bad = []
    for name, axis in (("x", ax.xaxis), ("y", ax.yaxis), ("z", ax.zaxis)):
        lo, hi = axis.get_view_interval()
        labels = [
            t.label1
            for t in axis.get_major_ticks()
            if t.label1.get_visible() and t.label1.get_text() and min(lo, hi) <= t.get_loc() <= max(lo, hi)
        ]
        boxes = [(lbl.get_text(), lbl.get_window_extent(renderer)) for lbl in labels]
        for (ta, a), (tb, b) in zip(boxes[:-1], boxes[1:], strict=True):
            if a.overlaps(b):
                bad.append((name, ta, tb))
    return bad


def test_tick_labels_do_not_overlap():
    """`solve --plot` and the env render: no two tick labels of an axis overlap (they did on x and y)."""
    import matplotlib.pyplot as plt

    robot = tc.Robot.paper()
    target = [[100.0, 200.0, -800.0]]
    cyl = tc.Cylinder.preset("paper-e3.1")
    sol = tc.solve(robot, target, n_elements=10, obstacles=[cyl])
    fig = plot_configuration(sol, robot, targets=target, obstacles=[cyl], title="t")
    assert _overlapping_tick_labels(fig) == []
    plt.close(fig)


def test_env_render_tick_labels_do_not_overlap():
    import pytest

    gym = pytest.importorskip("gymnasium")
    import matplotlib.pyplot as plt
    import torchcont.envs  # noqa: F401
    from torchcont.envs import render

    env = gym.make("TorchCont/Reach-v0", render_mode="rgb_array").unwrapped
    env.reset(seed=3)
    captured = {}
    real_close = plt.close

    def keep(fig):  # look at the figure render_rgb draws before it is closed
        captured["fig"] = fig

    try:
        plt.close = keep
        img = render.render_rgb(env.core, 0)
    finally:
        plt.close = real_close
    assert img.shape == (400, 400, 3)
    assert _overlapping_tick_labels(captured["fig"]) == []
    real_close(captured["fig"])
