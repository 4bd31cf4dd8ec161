"""Regenerate the figures of README.md: ``python docs/make_figures.py``."""

from pathlib import Path

import torch

import torchcont as tc
from torchcont.plotting import plot_configuration

HERE = Path(__file__).resolve().parent


def main() -> None:
    robot = tc.Robot.paper()
    targets = torch.tensor(
        [
            [300.0, 0.0, -800.0],
            [-250.0, 400.0, -700.0],
            [0.0, -550.0, -650.0],
            [150.0, 100.0, -450.0],
            [600.0, 0.0, -600.0],
        ],
        dtype=torch.float64,
    )
    sol = tc.solve(robot, targets)
    assert sol.converged.all()
    plot_configuration(
        sol,
        robot,
        targets=targets,
        path=str(HERE / "solve.png"),
        title="tc.solve: five targets, n = 20 (paper robot, hanging along −z)",
    )
    print(f"wrote {HERE / 'solve.png'}")


if __name__ == "__main__":
    main()
