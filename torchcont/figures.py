"""The figures of ``torchcont reproduce``: one function per figure of the paper (matplotlib, Agg).

Every function takes the results of one experiment of :mod:`torchcont.reproduce` and a PNG path,
draws headless and returns the path. 3D axes have equal scales (:func:`torchcont.plotting.set_equal_3d`)
and show the clamped base (black square), the targets (red crosses), gravity, obstacles (grey
wireframes) and contact forces (orange arrows). matplotlib is imported lazily:
``pip install "torchcont[plot]"``.

Example:
    >>> import numpy as np, tempfile, os
    >>> from torchcont.reproduce import ModelShapes, ShapeExperiment
    >>> pos = np.zeros((1, 3, 3)); pos[0, :, 2] = [0.0, -500.0, -1000.0]
    >>> vc = ModelShapes("VC", pos, ["CONVERGED"], np.zeros(1), 0.01)
    >>> exp = ShapeExperiment(pos[:, -1], ["P1"], {"VC": vc}, {})
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = fig7_configurations(exp, os.path.join(d, "f.png"))
    ...     os.path.getsize(p) > 0
    True
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .model.robot import Robot
from .plotting import _draw_cylinders, _pyplot, set_equal_3d

if TYPE_CHECKING:  # pragma: no cover
    from .reproduce import Fig6Result, ObstacleCase, ShapeExperiment

STYLE = {"VC": "-", "PCC": "--", "PCC+g": "-.", "Cosserat": ":"}
MARKER = {"VC": "o", "PCC": "s", "PCC+g": "D", "Cosserat": "^"}
DPI = 110


def pyplot():
    """matplotlib.pyplot on a headless backend where there is no display (ImportError with the
    ``pip install "torchcont[plot]"`` that fixes it)."""
    return _pyplot()


def _save(fig: Any, path: str | os.PathLike) -> Path:
    plt = pyplot()
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _base_and_gravity(ax: Any, robot: Robot, label: bool = True) -> np.ndarray:
    base = np.asarray(robot.base_position, float)
    ax.scatter(*base, marker="s", s=50, color="k", label="base (clamped)" if label else None, depthshade=False)
    g = np.asarray(robot.gravity, float) * 0.12 * robot.length
    ax.quiver(*base, *g, color="gray", lw=1, arrow_length_ratio=0.3, label="gravity" if label else None)
    return base


def _targets(ax: Any, targets: np.ndarray, label: bool = True, s: float = 60) -> None:
    t = np.asarray(targets, float).reshape(-1, 3)
    ax.scatter(
        t[:, 0], t[:, 1], t[:, 2], marker="x", s=s, color="r", label="target" if label else None, depthshade=False
    )


def _rods(
    ax: Any,
    positions: np.ndarray,
    style: str = "-",
    lw: float = 1.8,
    colors: Sequence[str] | None = None,
    marker: str | None = None,
    alpha: float = 1.0,
) -> None:
    for b, p in enumerate(np.asarray(positions, float)):
        if not np.isfinite(p).all():
            continue
        c = colors[b] if colors is not None else f"C{b % 10}"
        ax.plot(p[:, 0], p[:, 1], p[:, 2], style, color=c, lw=lw, marker=marker, ms=2.0, alpha=alpha)


def _labels3d(ax: Any, view: tuple[float, float]) -> None:
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_xlabel("x (mm)", fontsize=8)
    ax.set_ylabel("y (mm)", fontsize=8)
    ax.set_zlabel("z (mm)", fontsize=8)
    ax.tick_params(labelsize=7)


def _scene(parts: Sequence[np.ndarray]) -> np.ndarray:
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in parts])
    return pts[np.isfinite(pts).all(-1)]


def fig6_error_time(result: Fig6Result, path: str | os.PathLike, robot: Robot | None = None) -> Path:
    """Fig. 6: e_m (log) and calculation time against n for both formulations, with the paper's
    3.04 ms at n = 20, and the VC → Cosserat shape convergence where it was measured.

    Args:
        result: :class:`torchcont.reproduce.Fig6Result`.
        path: PNG file.
        robot: unused (same signature as the other figures).

    Returns:
        ``path``.
    """
    from .reproduce import PAPER

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.3))
    n = np.asarray(result.n)
    colours = {"paper": "tab:red", "kkt": "tab:blue"}
    names = {"paper": "paper (Eq. 33, least squares)", "kkt": "kkt (constrained minimum)"}
    floor = 1e-14
    ax = axes[0]
    for form, sw in result.sweeps.items():
        c = colours.get(form, "k")
        ax.semilogy(n, np.maximum(sw.e_m, floor), "-o", color=c, ms=4, label=f"{names.get(form, form)}: one target")
        ax.semilogy(
            n,
            np.maximum(sw.batch_e_m_median, floor),
            "--",
            color=c,
            lw=1,
            label=f"{form}: median of {result.batch_size} targets",
        )
    ax.set_xlabel("number of elements n")
    ax.set_ylabel("e_m = |r_n − P_des| (mm)")
    ax.set_title("model error e_m", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[1]
    for form, sw in result.sweeps.items():
        c = colours.get(form, "k")
        ax.semilogy(n, sw.time_ms, "-o", color=c, ms=4, label=f"{form}: one target (median of {result.repeats})")
        ax.semilogy(
            n, sw.batch_ms, "--s", color=c, ms=3, lw=1, label=f"{form}: per solve, batch of {result.batch_size}"
        )
    ax.semilogy([20], [PAPER["time_ms_n20"]], "*", color="k", ms=14, label="paper: 3.04 ms (MATLAB, n = 20)")
    ax.set_xlabel("number of elements n")
    ax.set_ylabel("time per solve (ms)")
    ax.set_title("calculation time (this machine)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[2]
    if result.convergence_n:
        from matplotlib.ticker import NullFormatter, ScalarFormatter

        d = np.asarray(result.convergence_mm, float)  # (N, targets)
        labels = result.convergence_labels or [f"target {j + 1}" for j in range(d.shape[1])]
        drawn: list[tuple[np.ndarray, list[str]]] = []  # identical curves (symmetric targets) share a line
        for j in range(d.shape[1]):
            if not np.isfinite(d[:, j]).any():
                continue
            for curve, names in drawn:
                if np.allclose(curve, d[:, j], rtol=1e-6, equal_nan=True):
                    names.append(labels[j])
                    break
            else:
                drawn.append((d[:, j], [labels[j]]))
        for k, (curve, names) in enumerate(drawn):
            ax.loglog(result.convergence_n, curve, "-o", color=f"C{k % 10}", ms=4, label=", ".join(names))
        ax.legend(fontsize=7)
        ax.set_xticks(result.convergence_n)
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("number of elements n (VC)")
        ax.set_ylabel("max node distance to Cosserat (mm)")
        ax.grid(True, which="both", alpha=0.3)
    else:
        ax.text(0.5, 0.5, "Cosserat baseline\nnot available", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    ax.set_title("VC → Cosserat rod as n grows", fontsize=10)
    fig.suptitle("Fig. 6: e_m and calculation time against the number of elements", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def fig7_configurations(
    exp: ShapeExperiment, path: str | os.PathLike, robot: Robot | None = None, view: tuple[float, float] = (15.0, -50.0)
) -> Path:
    """Fig. 7a: the configurations of Experiment 1, one 3D panel per model and one with all of them
    overlaid (line style per model, colour per target), equal axes shared by all panels.

    Args:
        exp: :class:`torchcont.reproduce.ShapeExperiment`.
        path: PNG file.
        robot: for the base and gravity (default ``Robot.paper()``).
        view: (elevation, azimuth), degrees.

    Returns:
        ``path``.
    """
    plt = pyplot()
    robot = robot or Robot.paper()
    names = list(exp.models)
    panels = names + (["all"] if len(names) > 1 else [])
    cols = min(3, len(panels))
    rows = (len(panels) + cols - 1) // cols
    fig = plt.figure(figsize=(4.6 * cols, 4.6 * rows))
    pts = _scene(
        [exp.targets, np.asarray(robot.base_position)[None]]
        + [m.positions for m in exp.models.values() if m.positions is not None]
    )
    colours = [f"C{b % 10}" for b in range(len(exp.targets))]
    for k, name in enumerate(panels):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        _base_and_gravity(ax, robot, label=k == 0)
        _targets(ax, exp.targets, label=k == 0)
        if name == "all":
            for mname, m in exp.models.items():
                if m.positions is not None:
                    _rods(ax, m.positions, STYLE.get(mname, "-"), lw=1.5, colors=colours)
                    ax.plot([], [], STYLE.get(mname, "-"), color="k", label=mname)
            ax.set_title("all models (line style)", fontsize=10)
            ax.legend(fontsize=7, loc="upper left")
        else:
            m = exp.models[name]
            if m.positions is None:
                ax.text2D(
                    0.5,
                    0.5,
                    f"{name}: not available\n{_wrap(m.note)}",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                    fontsize=8,
                )
            else:
                _rods(ax, m.positions, "-", lw=1.8, colors=colours, marker="o")
                bad = [exp.labels[i] for i, s in enumerate(m.status) if s not in ("CONVERGED", "NOT_RUN")]
                if bad:
                    ax.text2D(
                        0.02,
                        0.02,
                        "not converged: " + ", ".join(bad),
                        transform=ax.transAxes,
                        fontsize=7,
                        color="tab:red",
                    )
            ax.set_title(name, fontsize=10)
            if k == 0:
                ax.legend(fontsize=7, loc="upper left")
        for i, t in enumerate(exp.targets):
            ax.text(t[0], t[1], t[2] - 40, exp.labels[i], fontsize=7, color="r")
        set_equal_3d(ax, pts)
        _labels3d(ax, view)
    fig.suptitle("Experiment 1 (Fig. 7a): configurations for the five targets", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def _wrap(text: str, width: int = 40) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width)[:4])


def fig9_sia(
    exp: ShapeExperiment, path: str | os.PathLike, robot: Robot | None = None, view: tuple[float, float] = (40.0, -70.0)
) -> Path:
    """Fig. 9: the SIA path: VC configurations in 3D, the targets and the tips of every model in the
    letters' plane, and the per-point shape differences between the models.

    Args:
        exp: :class:`torchcont.reproduce.ShapeExperiment` (labels "S1"…, letter = first character).
        path: PNG file.
        robot: for the base and gravity (default ``Robot.paper()``).
        view: (elevation, azimuth) of the 3D panel, degrees.

    Returns:
        ``path``.
    """
    plt = pyplot()
    robot = robot or Robot.paper()
    letters = [lab[0] for lab in exp.labels]
    order = list(dict.fromkeys(letters))
    colour_of = {ch: f"C{i}" for i, ch in enumerate(order)}
    colours = [colour_of[ch] for ch in letters]
    fig = plt.figure(figsize=(15, 4.8))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    vc = exp.models.get("VC")
    _base_and_gravity(ax, robot)
    _targets(ax, exp.targets, s=25)
    if vc is not None and vc.positions is not None:
        _rods(ax, vc.positions, "-", lw=0.9, colors=colours, alpha=0.8)
    for ch in order:
        idx = [i for i, c in enumerate(letters) if c == ch]
        t = exp.targets[idx]
        ax.plot(t[:, 0], t[:, 1], t[:, 2], "-", color=colour_of[ch], lw=2)
    set_equal_3d(
        ax,
        _scene(
            [exp.targets, np.asarray(robot.base_position)[None]]
            + ([vc.positions] if vc is not None and vc.positions is not None else [])
        ),
    )
    _labels3d(ax, view)
    ax.set_title("VC configurations along the path", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")

    ax = fig.add_subplot(1, 3, 2)
    for ch in order:
        idx = [i for i, c in enumerate(letters) if c == ch]
        t = exp.targets[idx]
        ax.plot(t[:, 0], t[:, 1], "-", color=colour_of[ch], lw=1, alpha=0.6)
    ax.plot(exp.targets[:, 0], exp.targets[:, 1], "x", color="r", ms=8, label="target")
    for name, m in exp.models.items():
        if m.positions is None:
            continue
        tip = m.tips
        ok = np.isfinite(tip).all(-1)
        ax.plot(tip[ok, 0], tip[ok, 1], MARKER.get(name, "o"), mfc="none", ms=7, label=f"{name} tip")
    for i, lab in enumerate(exp.labels):
        ax.annotate(lab, exp.targets[i, :2], xytext=(3, 3), textcoords="offset points", fontsize=6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    z = float(np.mean(exp.targets[:, 2]))
    ax.set_title(f"tip paths in the plane z = {z:.0f} mm (seen from above)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=5, frameon=False)

    ax = fig.add_subplot(1, 3, 3)
    x = np.arange(len(exp.labels))
    drawn = False
    for k, (pair, d) in enumerate(exp.differences.items()):
        d = np.asarray(d, float)
        if np.isfinite(d).any():
            ax.semilogy(x, np.maximum(d, 1e-6), "-o", ms=3, color=f"C{k + 3}", label=pair)
            drawn = True
    if drawn:
        ax.set_xticks(x, exp.labels, rotation=90, fontsize=6)
        ax.set_ylabel("max node distance (mm)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no baseline available", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    ax.set_title("shape differences between the models", fontsize=10)
    fig.suptitle("Experiment 2 (Fig. 9): the letters SIA", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def fig11_obstacles(
    cases: Sequence[ObstacleCase],
    path: str | os.PathLike,
    robot: Robot | None = None,
    views: Sequence[tuple[float, float]] | None = None,
) -> Path:
    """Fig. 11: the configurations of Experiment 3 wrapped on each cylinder, one 3D panel per
    cylinder: contact nodes (orange dots) and contact forces (orange arrows, scaled to 0.12 L for the
    largest), the shapes without the obstacle (thin grey dashes), targets numbered; below each, the
    same seen along the cylinder's axis (the cylinder is a circle, its inflated radius dashed).

    Args:
        cases: :class:`torchcont.reproduce.ObstacleCase` per cylinder.
        path: PNG file.
        robot: for the base and gravity (default ``Robot.paper()``).
        views: (elevation, azimuth) per panel; default (30°, ±60°): from +x, turned towards the axis.

    Returns:
        ``path``.
    """
    plt = pyplot()
    robot = robot or Robot.paper()
    k = max(len(cases), 1)
    fig = plt.figure(figsize=(6.0 * k, 11.0))
    fmax = max([float(np.linalg.norm(c.contact_forces, axis=-1).max()) for c in cases] + [0.0])
    scale = 0.12 * robot.length / fmax if fmax > 0 else 0.0
    for j, c in enumerate(cases):
        ax = fig.add_subplot(2, k, j + 1, projection="3d")
        _base_and_gravity(ax, robot, label=j == 0)
        _targets(ax, c.targets, label=j == 0)
        colours = [f"C{b % 10}" for b in range(len(c.targets))]
        _rods(ax, c.free_positions, "--", lw=0.8, colors=["0.55"] * len(c.targets))
        _rods(ax, c.positions, "-", lw=2.0, colors=colours, marker="o")
        ax.plot([], [], "--", color="0.55", lw=0.8, label="without the obstacle" if j == 0 else None)
        first = True
        for b in range(len(c.targets)):
            touch = np.asarray(c.contacts[b], bool) & (np.linalg.norm(c.contact_forces[b], axis=-1) > 0)
            if not touch.any():
                continue
            p, f = c.positions[b, touch], c.contact_forces[b, touch] * scale
            ax.scatter(
                p[:, 0],
                p[:, 1],
                p[:, 2],
                s=22,
                color="tab:orange",
                depthshade=False,
                label="contact node / force" if (first and j == 0) else None,
            )
            ax.quiver(p[:, 0], p[:, 1], p[:, 2], *f.T, color="tab:orange", lw=1.4, arrow_length_ratio=0.25)
            first = False
        for i, t in enumerate(c.targets):
            ax.text(t[0], t[1], t[2] - 45, str(i + 1), fontsize=8, color="r")
        pts = _scene([c.positions, c.targets, np.asarray(robot.base_position)[None]])
        _draw_cylinders(ax, [c.cylinder], pts)
        set_equal_3d(ax, pts)
        tilt = c.cylinder.direction[1] * c.cylinder.direction[2]
        v = views[j] if views is not None else (30.0, 60.0 if tilt > 0 else -60.0)
        _labels3d(ax, v)
        bad = [str(i + 1) for i, s in enumerate(c.status) if s != "CONVERGED"]
        title = f"{c.name}" + (f"  (not converged: {', '.join(bad)})" if bad else "")
        ax.set_title(title, fontsize=10)
        if j == 0:
            ax.legend(fontsize=7, loc="upper left")
        _axis_view(fig.add_subplot(2, k, k + j + 1), c, robot, scale, colours)
    if not cases:
        ax = fig.add_subplot(1, 1, 1)
        ax.text(0.5, 0.5, "no obstacle case", ha="center", va="center")
        ax.set_axis_off()
    fig.suptitle(
        f"Experiment 3 (Fig. 11): cylinder obstacles; arrows: contact forces, {scale:.3g} mm/N"
        if scale
        else "Experiment 3 (Fig. 11): cylinder obstacles",
        fontsize=11,
    )
    fig.tight_layout()
    return _save(fig, path)


def _axis_view(ax: Any, c: ObstacleCase, robot: Robot, scale: float, colours: Sequence[str]) -> None:
    """2D projection of an obstacle case along the cylinder's axis: the cylinder is a circle."""
    a = np.asarray(c.cylinder.direction, float)
    e1 = np.cross(a, [0.0, 0.0, 1.0])
    e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-9 else np.array([1.0, 0.0, 0.0])
    e2 = np.cross(a, e1)  # the "up" of this view, towards +z where the axis allows
    if e2[2] < 0:
        e2 = -e2
    if e1[np.argmax(np.abs(e1))] < 0:  # the dominant world axis of e1 points right (a mirror view if needed)
        e1 = -e1
    o = np.asarray(c.cylinder.point, float)

    def uv(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.asarray(p, float) - o
        return d @ e1, d @ e2

    th = np.linspace(0, 2 * np.pi, 200)
    r, ri = c.cylinder.radius, c.cylinder.radius + robot.diameter / 2
    ax.fill(r * np.cos(th), r * np.sin(th), color="0.8", label="cylinder")
    ax.plot(ri * np.cos(th), ri * np.sin(th), "--", color="0.5", lw=0.8, label="inflated by d/2")
    for b in range(len(c.targets)):
        u, v = uv(c.free_positions[b])
        ax.plot(u, v, "--", color="0.6", lw=0.7)
        u, v = uv(c.positions[b])
        ax.plot(u, v, "-o", color=colours[b], lw=1.6, ms=2.0)
        touch = np.asarray(c.contacts[b], bool) & (np.linalg.norm(c.contact_forces[b], axis=-1) > 0)
        if touch.any():
            pu, pv = uv(c.positions[b, touch])
            f = c.contact_forces[b, touch] * scale
            ax.scatter(pu, pv, s=18, color="tab:orange", zorder=3)
            ax.quiver(pu, pv, f @ e1, f @ e2, color="tab:orange", angles="xy", scale_units="xy", scale=1, width=0.004)
    tu, tv = uv(c.targets)
    ax.plot(tu, tv, "x", color="r", ms=8)
    for i in range(len(tu)):
        ax.annotate(str(i + 1), (tu[i], tv[i]), xytext=(3, -10), textcoords="offset points", fontsize=8, color="r")
    bu, bv = uv(np.asarray(robot.base_position, float)[None])
    ax.plot(bu, bv, "s", color="k", ms=7)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    k = int(np.argmax(np.abs(e1)))
    across = f"{'xyz'[k]} (mm)" if abs(e1[k]) > 0.999 else "across the axis (mm)"
    ax.set_xlabel(across, fontsize=8)
    ax.set_ylabel("perpendicular to x and the axis, upwards (mm)" if abs(e1[k]) > 0.999 else "upwards (mm)", fontsize=8)
    ax.set_title(f"{c.name} seen along the cylinder axis", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
