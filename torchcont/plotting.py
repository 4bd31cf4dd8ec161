"""Figures (matplotlib, imported lazily: ``pip install "torchcont[plot]"``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .model.obstacles import as_cylinders
from .model.robot import Robot
from .solver.result import Solution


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
    obstacles: Any = (),
):
    """Draw the backbone of every sample of ``sol`` in 3D, with the base, targets and tip forces.

    With ``obstacles`` (a Cylinder, a sequence of them or a Cylinders; sample 0's are drawn) the
    cylinders are drawn as wireframes (their real radius, not the inflated one), the contact nodes
    are marked and the contact forces drawn as arrows.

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
    cf = sol.contact_forces.detach().cpu().numpy()
    cmax = np.linalg.norm(cf, axis=-1).max() if cf.size else 0.0
    if cmax > 0:
        cscale = 0.1 * robot.length / cmax
        for b in range(pos.shape[0]):
            touch = np.linalg.norm(cf[b], axis=-1) > 0
            p, f = pos[b, touch], cf[b, touch] * cscale
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=25, color="tab:orange", label="contact" if b == 0 else None)
            ax.quiver(p[:, 0], p[:, 1], p[:, 2], *f.T, color="tab:orange", lw=1.2)
    _draw_cylinders(ax, obstacles, np.concatenate(pts))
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


def _draw_cylinders(ax: Any, obstacles: Any, points: np.ndarray) -> None:
    """Wireframe cylinders (sample 0 of a batch), cut to the extent of ``points`` (N, 3)."""
    import torch

    cyl = as_cylinders(obstacles, 1, torch.float64, torch.device("cpu"))
    if cyl is None:
        return
    lo, hi = points.min(0), points.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 + 1e-9
    for k in range(cyl.count):
        if not bool(cyl.mask[0, k]):
            continue
        p = cyl.point[0, k].double().numpy()
        a = cyl.direction[0, k].double().numpy()
        r = float(cyl.radius[0, k])
        h = float(cyl.half_length[0, k])
        s0 = float(np.dot(centre - p, a))
        extent = min(h, abs(s0) + 1.5 * half) if np.isfinite(h) else abs(s0) + 1.5 * half
        s = np.linspace(-extent, extent, 30) if np.isfinite(h) else np.linspace(s0 - 1.5 * half, s0 + 1.5 * half, 60)
        e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        th = np.linspace(0, 2 * np.pi, 40)
        S, T = np.meshgrid(s, th)
        X = (
            p[:, None, None]
            + a[:, None, None] * S
            + r * (e1[:, None, None] * np.cos(T) + e2[:, None, None] * np.sin(T))
        )
        # keep the part inside the scene box so that an infinite cylinder does not swamp the plot
        inside = np.all(np.abs(X - centre[:, None, None]) <= 1.2 * half, axis=0)
        X = np.where(inside, X, np.nan)
        ax.plot_surface(X[0], X[1], X[2], color="tab:gray", alpha=0.25, linewidth=0, label=None)
        ax.plot_wireframe(X[0], X[1], X[2], color="tab:gray", lw=0.3, rstride=5, cstride=6)
