"""Figures (matplotlib, imported lazily: ``pip install "torchcont[plot]"``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .robot import Robot
from .solve import Solution


def _pyplot():
    try:
        import matplotlib

        if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg") and not _has_display():
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError('plotting needs matplotlib: pip install "torchcont[plot]"') from exc
    return plt


def _has_display() -> bool:
    import os

    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def set_equal_3d(ax: Any, points: np.ndarray) -> None:
    """Equal scale on the three axes of a 3D ``ax`` around ``points`` (N, 3)."""
    lo, hi = points.min(0), points.max(0)
    centre, half = (lo + hi) / 2, max((hi - lo).max() / 2, 1e-9) * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))


def plot_configuration(
    sol: Solution,
    robot: Robot,
    targets: Any = None,
    path: str | None = None,
    title: str | None = None,
    force_scale: float | None = None,
    view: tuple[float, float] = (12.0, -35.0),
):
    """Draw the backbone of every sample of ``sol`` in 3D, with the base, targets and tip forces.

    Args:
        sol: a :class:`Solution` (all B samples are drawn).
        robot: the robot (base position, length for the force-arrow scale).
        targets: optional (B, 3) targets, mm.
        path: if given, the figure is saved there (PNG, 150 dpi) and closed.
        title: figure title.
        force_scale: mm per N of the tip-force arrows; default: 0.15·L / largest force.
        view: (elevation, azimuth) of the camera, degrees.

    Returns:
        The matplotlib figure (closed if ``path`` was given).
    """
    plt = _pyplot()
    pos = sol.positions.detach().cpu().numpy()
    forces = sol.tip_force.detach().cpu().numpy()
    fig = plt.figure(figsize=(6.4, 6.4))
    ax = fig.add_subplot(projection="3d")
    pts = [pos.reshape(-1, 3), np.asarray(robot.base_position)[None]]
    for b in range(pos.shape[0]):
        ax.plot(pos[b, :, 0], pos[b, :, 1], pos[b, :, 2], "-o", ms=2.5, lw=2, color=f"C{b % 10}")
    base = np.asarray(robot.base_position)
    ax.scatter(*base, marker="s", s=60, color="k", label="base (clamped)")
    if targets is not None:
        t = np.asarray(targets.detach().cpu() if hasattr(targets, "detach") else targets, dtype=float).reshape(-1, 3)
        ax.scatter(t[:, 0], t[:, 1], t[:, 2], marker="x", s=80, color="r", label="target")
        pts.append(t)
    fmax = np.linalg.norm(forces, axis=-1).max()
    if fmax > 0:
        scale = force_scale if force_scale is not None else 0.15 * robot.length / fmax
        tips = pos[:, -1]
        ax.quiver(
            tips[:, 0], tips[:, 1], tips[:, 2], *(forces * scale).T, color="tab:purple", lw=1.5, label="tip force"
        )
        pts.append(tips + forces * scale)
    g = np.asarray(robot.gravity) * 0.1 * robot.length
    ax.quiver(*base, *g, color="gray", lw=1, arrow_length_ratio=0.3, label="gravity")
    set_equal_3d(ax, np.concatenate(pts))
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(loc="upper left", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=150)
        plt.close(fig)
    return fig
