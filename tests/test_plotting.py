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
