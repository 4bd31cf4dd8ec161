"""The figure of a controlled path: the path in 3D, the error of every move, the model's contact forces."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..plotting import _draw_cylinders, _pyplot, set_equal_3d, set_ticks


def plot_path(records: Sequence[dict], obstacles: Sequence = (), path: str | None = None, title: str | None = None):
    """Plot the JSON-lines records of :func:`torchcont.control.run_path` (its ``PathResult.records``).

    Three panels: (a) targets, measured tips (and the plant's true tips where logged) in 3D with the
    cylinders; (b) the measured (and true) tip error after every move, log scale, waypoints marked;
    (c) the total contact force of the model's solution of each command, N.

    Args:
        records: the records (dicts with ``event`` ``"step"`` are plotted).
        obstacles: the scene's cylinders.
        path: write a PNG there (the figure is closed); None returns the figure.
        title: figure title.

    Raises:
        ValueError: no step record. ImportError: without matplotlib (``pip install matplotlib``).
    """
    steps = [r for r in records if r.get("event") == "step"]
    if not steps:
        raise ValueError("no step records to plot (the log has no executed move)")
    plt = _pyplot()
    targets = np.array([r["target_mm"] for r in steps])
    measured = np.array([r["measured_mm"] for r in steps])
    has_true = all("true_mm" in r for r in steps)
    fig = plt.figure(figsize=(14, 4.6))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    wp = [i for i, r in enumerate(steps) if i + 1 == len(steps) or steps[i + 1]["waypoint"] != r["waypoint"]]
    ax.plot(*targets[wp].T, "o-", color="tab:blue", label="targets", ms=4)
    ax.plot(*measured.T, ".", color="tab:orange", label="measured tip (every move)", ms=4)
    if has_true:
        true = np.array([r["true_mm"] for r in steps])
        ax.plot(*true[wp].T, "x", color="tab:green", label="true tip (last move)", ms=6)
    pts = np.concatenate([targets, measured, np.zeros((1, 3))])
    if obstacles:
        _draw_cylinders(ax, obstacles, pts)
    set_equal_3d(ax, pts)
    set_ticks(ax)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("(a) path", fontsize=9)
    ax = fig.add_subplot(1, 3, 2)
    x = np.arange(len(steps))
    ax.semilogy(x, [max(r["error_mm"], 1e-2) for r in steps], "o-", ms=3, label="measured")
    if has_true:
        ax.semilogy(x, [max(r["true_error_mm"], 1e-2) for r in steps], "x", ms=4, label="true")
    for i, r in enumerate(steps):
        if r["correction"] == 0:
            ax.axvline(i - 0.5, color="0.85", lw=0.8, zorder=0)
    ax.set_xlabel("move (grey lines: a new waypoint)")
    ax.set_ylabel("tip error (mm)")
    ax.legend(fontsize=7)
    ax.set_title("(b) tip error after each move", fontsize=9)
    ax = fig.add_subplot(1, 3, 3)
    ax.plot(x, [r.get("contact_force_n") or 0.0 for r in steps], "o-", ms=3, color="tab:red")
    ax.set_xlabel("move")
    ax.set_ylabel("total contact force of the model (N)")
    ax.set_title("(c) contact forces", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return None
    return fig
