"""Reproduce the paper's figures and experiments (Sect. 3) with the three models side by side.

:func:`run` runs every experiment, draws one PNG per figure (:mod:`torchcont.figures`) and writes a
self-contained Markdown report ``report.md`` and a ``summary.json`` with every number into one
folder. The command line is ``torchcont reproduce [--out DIR] [--quick]``.

Models (all on the paper robot, :meth:`torchcont.Robot.paper`, n = 20 elements unless stated):

* **VC** — the paper's variable-curvature quaternion model, :func:`torchcont.solve` (kkt).
* **PCC** — piecewise constant curvature, one arc per section (:mod:`torchcont.baselines.pcc`, the
  usual kinematic PCC without gravity; the full run adds ``PCC+g`` with the weight's potential).
* **Cosserat** — Kirchhoff rod with gravity by multiple shooting (:mod:`torchcont.baselines.cosserat`).

A baseline that is missing or fails is reported as such in every table (its error message), never
replaced by numbers of another model.

Experiments and their documented choices (the paper gives no coordinates, seed note 8):

* **Fig. 6** — e_m = |r_n − P_des| and calculation time against the number of elements n, for
  ``formulation="paper"`` (Eq. 33 as least squares) and ``"kkt"``; one target
  :data:`FIG6_TARGET` timed as the median of several single solves (B = 1), plus the time per
  solve in one batch of workspace targets (uniform directions below the base, distances
  0.3–0.95 L, seed 0). The paper: 3.04 ms at n = 20 (MATLAB, one target).
* **Experiment 1 (Fig. 7)** — the five targets :data:`EXP1_TARGETS` (mm); tips, pairwise shape
  differences (largest distance between nodes at the same arc lengths s_i = i·L/n) and the model
  error e_m of the round trip through airbag lengths (:func:`torchcont.actuation.model_error`).
* **Experiment 2 (Fig. 9)** — the letters "SIA" as paths of 10, 5 and 10 points in the horizontal
  plane z = :data:`SIA_PLANE_Z` mm, letters :data:`SIA_HEIGHT` mm tall (along +y), centred at
  x = −180, 0, 180 mm and y = :data:`SIA_CENTRE_Y` mm (away from the vertical through the base),
  read from above (+z, x to the right). VC solves each letter's points in order, each started from
  the previous point's solution (a warm start that fails is retried cold); PCC and Cosserat solve
  the 25 points in one batch from their default starts.
* **Experiment 3 (Fig. 11)** — the cylinders ``paper-e3.1`` and ``paper-e3.2``
  (:meth:`torchcont.Cylinder.preset`) with five targets each (:data:`EXP3_TARGETS`): point 1 free,
  points 2–5 below the cylinder, where the hanging robot must wrap around it; the E3.2 targets are
  the mirror images (y → −y) of the E3.1 targets, as the cylinders are (a symmetry check). All
  targets have x ≠ 0: x = 0 is a symmetric bifurcation (the hanging robot meets the axis plane).

Example:
    >>> import torchcont.reproduce as rp
    >>> len(rp.EXP1_TARGETS), rp.sia_targets()[0].shape, sorted(rp.EXP3_TARGETS)
    (5, (25, 3), ['paper-e3.1', 'paper-e3.2'])
    >>> rep = rp.run("reproduce_out", quick=True)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import platform
import statistics
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .model.obstacles import Cylinder
from .model.robot import Robot
from .solver.api import solve
from .solver.result import Solution
from .solver.status import Status

FIG6_TARGET: tuple[float, float, float] = (300.0, 0.0, -800.0)
"""The single target of Fig. 6's timing and e_m curve, mm."""

EXP1_TARGETS: tuple[tuple[float, float, float], ...] = (
    (300.0, 0.0, -800.0),
    (0.0, 300.0, -800.0),
    (-300.0, 0.0, -800.0),
    (0.0, -300.0, -800.0),
    (0.0, 0.0, -950.0),
)
"""Experiment 1: four targets 300 mm off the vertical at z = −800 mm and one below the base, mm
(the same as the hardware examples, docs/protocol.md)."""

SIA_PLANE_Z = -800.0
"""Experiment 2: height of the horizontal plane of the letters, mm."""
SIA_HEIGHT = 150.0
"""Experiment 2: letter height (along +y), mm."""
SIA_CENTRES = (-180.0, 0.0, 180.0)
"""Experiment 2: x of the centres of S, I, A, mm."""
SIA_CENTRE_Y = 200.0
"""Experiment 2: y of the letters' centre line, mm. The word lies 125–275 mm off the vertical
through the base: near the vertical the slack hanging robot's fold can turn either way, and
warm-started and cold solves of the same point then differ by up to 150 mm (measured with the word
centred on the vertical while building this experiment); off it, the path is unambiguous."""

EXP3_TARGETS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "paper-e3.1": (
        (600.0, 0.0, -500.0),
        (400.0, -100.0, -700.0),
        (250.0, 50.0, -850.0),
        (150.0, 100.0, -850.0),
        (80.0, 150.0, -850.0),
    ),
}
EXP3_TARGETS["paper-e3.2"] = tuple((x, -y, z) for x, y, z in EXP3_TARGETS["paper-e3.1"])

PAPER = {
    "time_ms_n20": 3.04,
    "endpoint_error_percent": {"VC": 2.045, "PCC": 3.01, "Cosserat": 2.54, "VC with obstacle": 2.446},
    "e_m_trend": "falls from n = 5 to 20, rises from 20 to 50 (Fig. 6)",
}
"""The paper's numbers (seed README): errors are against the physical prototype, % of L."""

STIFF_EI = 1e6
"""Bending stiffness of the 'calibrated' robot of the e_m round trip, N·mm² (docs/actuation.md)."""

N_ELEMENTS = 20
MODELS = ("VC", "PCC", "PCC+g", "Cosserat")


# ------------------------------------------------------------------------------------------------
# Results
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ModelShapes:
    """One model's solutions of a set of B targets (numpy, batch first).

    Attributes:
        name: "VC", "PCC", "PCC+g" or "Cosserat".
        positions: (B, n+1, 3) node positions at s_i = i·L/n, mm; NaN for samples not run; None if
            the model is not available.
        status: B status names (:class:`torchcont.Status`), "NOT_RUN" for samples not run.
        tip_error: (B,) |tip − target|, mm (NaN where not run).
        seconds: wall-clock time of all its solves, s.
        note: why the model (or some samples) did not run, or how it was run.
    """

    name: str
    positions: np.ndarray | None
    status: list[str]
    tip_error: np.ndarray
    seconds: float
    note: str = ""

    @property
    def available(self) -> bool:
        return self.positions is not None

    @property
    def tips(self) -> np.ndarray | None:
        """(B, 3) tip positions, mm."""
        return None if self.positions is None else self.positions[:, -1]


@dataclasses.dataclass
class Sweep:
    """Fig. 6 for one formulation; every array has one entry per n.

    Attributes:
        e_m: (N,) |r_n − P_des| for :data:`FIG6_TARGET`, mm.
        status: N status names of that solve.
        time_ms: (N,) median wall-clock time of one solve (B = 1), ms.
        batch_ms: (N,) time per solve in one batch of ``batch_size`` targets, ms.
        batch_e_m_median: (N,) median e_m over the batch, mm.
        batch_converged: (N,) fraction of the batch that converged.
    """

    e_m: np.ndarray
    status: list[str]
    time_ms: np.ndarray
    batch_ms: np.ndarray
    batch_e_m_median: np.ndarray
    batch_converged: np.ndarray


@dataclasses.dataclass
class Fig6Result:
    """Fig. 6: e_m and time against n (``sweeps`` by formulation), and the VC → Cosserat shape
    convergence: ``convergence_mm[i][j]`` is the largest node distance between the VC solution with
    ``convergence_n[i]`` elements and the Cosserat solution for the Experiment 1 target
    ``convergence_labels[j]``, mm (NaN where Cosserat did not converge; empty if it did not run)."""

    n: list[int]
    sweeps: dict[str, Sweep]
    batch_size: int
    repeats: int
    target: tuple[float, float, float]
    batch_repeats: int = 1
    convergence_n: list[int] = dataclasses.field(default_factory=list)
    convergence_mm: list[list[float]] = dataclasses.field(default_factory=list)
    convergence_labels: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class ShapeExperiment:
    """Experiments 1 and 2: targets, each model's shapes, pairwise shape differences.

    Attributes:
        targets: (B, 3) targets, mm.
        labels: B labels (e.g. "S3").
        models: by model name.
        differences: "A–B" → (B,) largest distance between nodes at the same arc lengths, mm.
        extra: experiment-specific numbers (JSON-able).
    """

    targets: np.ndarray
    labels: list[str]
    models: dict[str, ModelShapes]
    differences: dict[str, np.ndarray]
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class ObstacleCase:
    """One cylinder of Experiment 3 (VC model with contact).

    Attributes:
        name: the preset name.
        cylinder: the obstacle.
        targets: (B, 3) mm.
        positions: (B, n+1, 3) with the obstacle, mm.
        free_positions: (B, n+1, 3) the same targets without the obstacle, mm.
        contact_forces: (B, n+1, 3) N.
        contacts: (B, n+1) bool, node touches.
        status: B names; penetration (B,) mm; outer_iterations, iterations (B,); tip_error (B,) mm.
        seconds: time of the obstacle solve, s.
    """

    name: str
    cylinder: Cylinder
    targets: np.ndarray
    positions: np.ndarray
    free_positions: np.ndarray
    contact_forces: np.ndarray
    contacts: np.ndarray
    status: list[str]
    penetration: np.ndarray
    outer_iterations: np.ndarray
    iterations: np.ndarray
    tip_error: np.ndarray
    seconds: float


@dataclasses.dataclass
class Report:
    """What :func:`run` wrote.

    Attributes:
        out_dir: the folder.
        report: path of report.md.
        summary_path: path of summary.json.
        figures: figure name → PNG path.
        summary: the numbers of summary.json.
        seconds: wall-clock time of the whole run, s.
    """

    out_dir: Path
    report: Path
    summary_path: Path
    figures: dict[str, Path]
    summary: dict[str, Any]
    seconds: float


# ------------------------------------------------------------------------------------------------
# Targets
# ------------------------------------------------------------------------------------------------


def sia_targets(
    plane_z: float = SIA_PLANE_Z,
    height: float = SIA_HEIGHT,
    centres: tuple[float, float, float] = SIA_CENTRES,
    centre_y: float = SIA_CENTRE_Y,
) -> tuple[np.ndarray, list[str]]:
    """The "SIA" letters as 10, 5 and 10 tip targets in the plane z = ``plane_z``.

    S: two circular arcs of radius h/4 (upper one counter-clockwise from 30° to 270°, lower one
    clockwise from 90° to −150°), 10 points at equal arc length from the top right to the bottom
    left. I: 5 points from the top down. A: 7 points from the left foot over the apex to the right
    foot, then the bar at half height (back up the right leg, across, to the left leg).

    Args:
        plane_z: z of the plane, mm.
        height: letter height h along +y, mm.
        centres: x of the letter centres, mm.
        centre_y: y of the letters' centre line, mm.

    Returns:
        ((25, 3) targets in mm, 25 labels "S1"…"A10").

    Example:
        >>> t, labels = sia_targets()
        >>> t.shape, labels[0], labels[10], labels[-1]
        ((25, 3), 'S1', 'I1', 'A10')
    """
    h = float(height)
    r = h / 4
    s_pts = []
    for k in range(10):
        a = 480.0 * k / 9
        if a <= 240.0:
            th = math.radians(30.0 + a)
            s_pts.append((r * math.cos(th), r + r * math.sin(th)))
        else:
            th = math.radians(90.0 - (a - 240.0))
            s_pts.append((r * math.cos(th), -r + r * math.sin(th)))
    i_pts = [(0.0, h / 2 - h * k / 4) for k in range(5)]
    w = h / 3  # half width of the A's feet
    leg = [(-w + w * k / 3, -h / 2 + h * k / 3) for k in range(4)]  # left foot → apex
    leg += [(w * k / 3, h / 2 - h * k / 3) for k in range(1, 4)]  # apex → right foot
    bar = [(w / 2, 0.0), (0.0, 0.0), (-w / 2, 0.0)]
    a_pts = leg + bar
    out, labels = [], []
    for letter, pts, cx in (("S", s_pts, centres[0]), ("I", i_pts, centres[1]), ("A", a_pts, centres[2])):
        for j, (u, v) in enumerate(pts):
            out.append((cx + u, centre_y + v, plane_z))
            labels.append(f"{letter}{j + 1}")
    return np.asarray(out, dtype=float), labels


def workspace_targets(B: int, seed: int = 0, length: float = 1000.0) -> torch.Tensor:
    """(B, 3) float64 targets of the hanging robot: uniform directions below the base (z ≤ 0) and
    distances uniform in 0.3–0.95 L, mm (as ``benchmarks/common.workspace_targets``).

    Example:
        >>> workspace_targets(4).shape
        torch.Size([4, 3])
    """
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(B, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    d[:, 2] = -d[:, 2].abs()
    r = 0.3 + 0.65 * torch.rand(B, 1, generator=g, dtype=torch.float64)
    return d * r * length


# ------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------


class _Progress:
    """A tqdm bar over the run's steps (a no-op with ``enabled=False``)."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc="reproduce", unit="step", dynamic_ncols=True)

    def start(self, what: str) -> None:
        if self.bar is not None:
            self.bar.set_description(what)

    def done(self, k: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(k)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _names(status: torch.Tensor) -> list[str]:
    return [Status(int(s)).name for s in status.tolist()]


def _from_solution(name: str, sol: Solution, targets: torch.Tensor, seconds: float, note: str = "") -> ModelShapes:
    pos = sol.positions.detach().double().cpu().numpy()
    err = (sol.tip.detach().double().cpu() - targets.double().cpu()).norm(dim=-1).numpy()
    return ModelShapes(name, pos, _names(sol.status), err, seconds, note)


def _missing(name: str, B: int, note: str, seconds: float = 0.0) -> ModelShapes:
    return ModelShapes(name, None, ["NOT_RUN"] * B, np.full(B, np.nan), seconds, note)


def _subset(name: str, part: ModelShapes, idx: list[int], B: int, note: str) -> ModelShapes:
    """Expand a model run on the samples ``idx`` to all B samples (NaN / NOT_RUN elsewhere)."""
    if part.positions is None:
        return dataclasses.replace(part, status=["NOT_RUN"] * B, tip_error=np.full(B, np.nan), note=part.note)
    pos = np.full((B, *part.positions.shape[1:]), np.nan)
    pos[idx] = part.positions
    status = ["NOT_RUN"] * B
    err = np.full(B, np.nan)
    for j, i in enumerate(idx):
        status[i] = part.status[j]
        err[i] = part.tip_error[j]
    return ModelShapes(name, pos, status, err, part.seconds, note)


def _baseline(name: str) -> tuple[Callable | None, str]:
    """(solve function of a baseline, "") or (None, why it is unavailable)."""
    module = {"PCC": "pcc", "PCC+g": "pcc", "Cosserat": "cosserat"}[name]
    try:
        import importlib

        mod = importlib.import_module(f"torchcont.baselines.{module}")
        fn = mod.solve
    except Exception as exc:  # noqa: BLE001 - a missing/broken baseline is reported, not raised
        return None, f"torchcont.baselines.{module} unavailable: {type(exc).__name__}: {exc}"
    if name == "PCC+g":
        try:
            cfg = mod.PCCConfig(gravity=True)
        except Exception as exc:  # noqa: BLE001
            return None, f"PCCConfig(gravity=True) unavailable: {type(exc).__name__}: {exc}"
        return (lambda robot, targets, n_elements: fn(robot, targets, n_elements=n_elements, config=cfg)), ""
    return (lambda robot, targets, n_elements: fn(robot, targets, n_elements=n_elements)), ""


def _run_baseline(name: str, robot: Robot, targets: torch.Tensor, n_elements: int, note: str = "") -> ModelShapes:
    """Solve ``targets`` with a baseline; a missing module or an exception becomes a note."""
    fn, why = _baseline(name)
    B = targets.shape[0]
    if fn is None:
        return _missing(name, B, why)
    t0 = time.perf_counter()
    try:
        sol = fn(robot, targets, n_elements)
    except Exception as exc:  # noqa: BLE001
        last = traceback.extract_tb(exc.__traceback__)[-1]
        return _missing(
            name,
            B,
            f"failed: {type(exc).__name__}: {exc} ({Path(last.filename).name}:{last.lineno})",
            time.perf_counter() - t0,
        )
    shapes = _from_solution(name, sol, targets, time.perf_counter() - t0, note)
    if sol.positions.shape[1] != n_elements + 1:
        return _missing(name, B, f"returned {sol.positions.shape[1]} nodes, expected {n_elements + 1}")
    return shapes


def _differences(models: dict[str, ModelShapes]) -> dict[str, np.ndarray]:
    """Pairwise largest node distance at the same arc lengths, (B,) mm; NaN where either is missing."""
    out = {}
    names = [m for m in MODELS if m in models]
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            pa, pb = models[a].positions, models[b].positions
            if pa is None or pb is None:
                B = len(models[a].status)
                out[f"{a}–{b}"] = np.full(B, np.nan)
            else:
                out[f"{a}–{b}"] = np.linalg.norm(pa - pb, axis=-1).max(axis=-1)
    return out


def _median_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times), out


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = ""
    if hasattr(os, "getloadavg"):
        load = f", load average {os.getloadavg()[0]:.1f} at the start (other processes share the cores)"
    return (
        f"{cpu}, {os.cpu_count()} logical cores, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"Python {platform.python_version()}, {platform.system()}{load}"
    )


def _json(x: Any) -> Any:
    """JSON-able copy: numpy → lists, NaN/inf → None."""
    if isinstance(x, dict):
        return {str(k): _json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if v == 0:
        return "0"
    if abs(v) < 10 ** -(digits - 1) or abs(v) >= 1e5:
        return f"{v:.{max(digits - 1, 1)}e}"
    return f"{v:.{digits}g}" if abs(v) < 10**digits else f"{v:.0f}"


# ------------------------------------------------------------------------------------------------
# Experiments
# ------------------------------------------------------------------------------------------------


def fig6(
    robot: Robot, n_list: list[int], repeats: int, batch_size: int, progress: _Progress, batch_repeats: int = 1
) -> Fig6Result:
    """Fig. 6: e_m and time against n for both formulations (see the module docstring)."""
    target = torch.tensor([FIG6_TARGET], dtype=torch.float64)
    batch = workspace_targets(batch_size, seed=0, length=robot.length)
    solve(robot, target, n_elements=20)  # warm-up: first-call overheads do not belong to any n
    sweeps = {}
    for form in ("paper", "kkt"):
        rows: dict[str, list] = {k: [] for k in ("e_m", "status", "time", "batch", "bem", "bconv")}
        for n in n_list:
            progress.start(f"Fig. 6 {form} n={n}")
            ms, sol = _median_ms(lambda n=n, form=form: solve(robot, target, n_elements=n, formulation=form), repeats)
            rows["e_m"].append(float(sol.tip_error[0]))
            rows["status"].append(_names(sol.status)[0])
            rows["time"].append(ms)
            bms, bs = _median_ms(
                lambda n=n, form=form: solve(robot, batch, n_elements=n, formulation=form), batch_repeats
            )
            rows["batch"].append(bms / batch_size)
            rows["bem"].append(float(bs.tip_error.median()))
            rows["bconv"].append(float(bs.converged.double().mean()))
            progress.done()
        sweeps[form] = Sweep(
            e_m=np.asarray(rows["e_m"]),
            status=rows["status"],
            time_ms=np.asarray(rows["time"]),
            batch_ms=np.asarray(rows["batch"]),
            batch_e_m_median=np.asarray(rows["bem"]),
            batch_converged=np.asarray(rows["bconv"]),
        )
    return Fig6Result(list(n_list), sweeps, batch_size, repeats, FIG6_TARGET, batch_repeats=batch_repeats)


def experiment1(
    robot: Robot, quick: bool, progress: _Progress, fig6_result: Fig6Result | None = None
) -> ShapeExperiment:
    """Experiment 1: five targets, the models side by side, and the airbag round trip e_m.

    Cosserat is solved with n = 80 output nodes (its integration grid does not depend on n) and
    subsampled to n = 20; the n = 80 shapes also give Fig. 6's VC → Cosserat convergence. The quick
    run solves Cosserat for the first target only and skips PCC+g.
    """
    n = N_ELEMENTS
    T = torch.tensor(EXP1_TARGETS, dtype=torch.float64)
    B = T.shape[0]
    labels = [f"P{i + 1}" for i in range(B)]
    models: dict[str, ModelShapes] = {}
    progress.start("Exp. 1 VC")
    t0 = time.perf_counter()
    models["VC"] = _from_solution("VC", solve(robot, T, n_elements=n), T, time.perf_counter() - t0)
    progress.done()
    progress.start("Exp. 1 PCC")
    models["PCC"] = _run_baseline("PCC", robot, T, n)
    progress.done()
    if quick:
        models["PCC+g"] = _missing("PCC+g", B, "full run only")
    else:
        progress.start("Exp. 1 PCC+g")
        models["PCC+g"] = _run_baseline("PCC+g", robot, T, n)
        progress.done()
    progress.start("Exp. 1 Cosserat")
    idx = [0] if quick else list(range(B))
    n_fine = 80
    fine = _run_baseline("Cosserat", robot, T[idx], n_fine)
    note = "quick run: first target only" if quick else ""
    if fine.positions is not None:
        coarse = dataclasses.replace(fine, positions=fine.positions[:, :: n_fine // n])
        models["Cosserat"] = _subset("Cosserat", coarse, idx, B, note)
        ok = np.array([s == "CONVERGED" for s in fine.status])
        if fig6_result is not None and ok.any():
            fig6_result.convergence_labels = [labels[i] for i in idx]
            for m in (10, 20, 40, 80):
                vc = solve(robot, T[idx], n_elements=m).positions.double().numpy()
                d = np.linalg.norm(vc - fine.positions[:, :: n_fine // m], axis=-1).max(-1)
                fig6_result.convergence_n.append(m)
                fig6_result.convergence_mm.append(np.where(ok, d, np.nan).tolist())
    else:
        models["Cosserat"] = _missing("Cosserat", B, fine.note, fine.seconds)
    progress.done()

    progress.start("Exp. 1 airbag round trip")
    extra = {"model_error": _round_trip(robot, T)}
    progress.done()
    return ShapeExperiment(T.numpy(), labels, models, _differences(models), extra)


def _round_trip(robot: Robot, T: torch.Tensor) -> list[dict[str, Any]]:
    """e_m through airbag lengths (torchcont.actuation.model_error) for the paper robot and a stiff one."""
    try:
        from .actuation import model_error
    except Exception as exc:  # noqa: BLE001
        return [{"robot": "paper", "mode": "-", "error": f"torchcont.actuation unavailable: {exc}"}]
    stiff = dataclasses.replace(robot, bending_stiffness=STIFF_EI, torsional_stiffness=0.8 * STIFF_EI)
    rows = []
    for rname, rb in (("paper (EI = 11.9 N·mm²)", robot), (f"stiff (EI = {STIFF_EI:.0e} N·mm²)", stiff)):
        for mode in ("geometric", "gravity_compensated"):
            try:
                me = model_error(rb, T, mode=mode, n_elements=N_ELEMENTS)
            except Exception as exc:  # noqa: BLE001
                rows.append({"robot": rname, "mode": mode, "error": f"{type(exc).__name__}: {exc}"})
                continue
            rows.append(
                {
                    "robot": rname,
                    "mode": mode,
                    "e_m_mm": me.error.tolist(),
                    "e_m_percent_L": (100 * me.relative_error).tolist(),
                    "lengths_feasible": me.lengths.feasible.tolist(),
                    "inverse_status": _names(me.inverse.status),
                    "forward_status": _names(me.forward.status),
                }
            )
    return rows


def experiment2(robot: Robot, quick: bool, progress: _Progress) -> ShapeExperiment:
    """Experiment 2: the SIA path; VC warm-started point by point within each letter, PCC and
    Cosserat batched.

    Each letter is its own path: its first point is solved from the default start, the others from
    the previous point's solution. The distance between the warm-started and a cold solution of
    each point is reported ("VC warm–cold"): where it is not ~0 the path has stayed on another
    equilibrium of the slack robot. The quick run skips Cosserat (about 1–2 s per target on two
    cores).
    """
    n = N_ELEMENTS
    pts, labels = sia_targets()
    T = torch.tensor(pts, dtype=torch.float64)
    B = T.shape[0]
    progress.start("Exp. 2 VC path")
    sols, warm_failed, prev = [], 0, None
    t0 = time.perf_counter()
    for i in range(B):
        if i > 0 and labels[i][0] != labels[i - 1][0]:
            prev = None  # a new letter: a new path
        s = solve(robot, T[i : i + 1], n_elements=n, init=prev if prev is not None else "auto")
        if prev is not None and not bool(s.converged[0]):
            warm_failed += 1
            s = solve(robot, T[i : i + 1], n_elements=n)
        sols.append(s)
        prev = s
    vc = Solution.cat(sols)
    seconds = time.perf_counter() - t0
    models = {"VC": _from_solution("VC", vc, T, seconds, "warm-started from the previous point of each letter")}
    cold = solve(robot, T, n_elements=n).positions.double().numpy()
    progress.done()
    progress.start("Exp. 2 PCC")
    models["PCC"] = _run_baseline("PCC", robot, T, n, "one batch, default start")
    progress.done()
    if quick:
        models["Cosserat"] = _missing("Cosserat", B, "full run only")
    else:
        progress.start("Exp. 2 Cosserat")
        models["Cosserat"] = _run_baseline("Cosserat", robot, T, n, "one batch, started from a cold VC solve")
        progress.done()
    extra = {
        "plane_z_mm": SIA_PLANE_Z,
        "letter_height_mm": SIA_HEIGHT,
        "letter_centres_x_mm": list(SIA_CENTRES),
        "letter_centre_y_mm": SIA_CENTRE_Y,
        "vc_warm_start_failed_retried_cold": warm_failed,
        "vc_iterations": vc.iterations.tolist(),
        "vc_tip_force_N": vc.tip_force.norm(dim=-1).tolist(),
        "vc_warm_vs_cold_mm": np.linalg.norm(models["VC"].positions - cold, axis=-1).max(-1),
    }
    return ShapeExperiment(T.numpy(), labels, models, _differences(models), extra)


def _contact_nodes(sol: Solution) -> np.ndarray:
    """(B, n+1) bool: node touches any obstacle."""
    if sol.contacts.numel() == 0:
        return np.zeros(sol.positions.shape[:2], bool)
    return sol.contacts.any(-1).numpy()


def experiment3(robot: Robot, progress: _Progress) -> list[ObstacleCase]:
    """Experiment 3: the two cylinder presets, five targets each (VC with contact)."""
    cases = []
    for name, targets in EXP3_TARGETS.items():
        progress.start(f"Exp. 3 {name}")
        cyl = Cylinder.preset(name)
        T = torch.tensor(targets, dtype=torch.float64)
        t0 = time.perf_counter()
        sol = solve(robot, T, n_elements=N_ELEMENTS, obstacles=[cyl])
        sec = time.perf_counter() - t0
        free = solve(robot, T, n_elements=N_ELEMENTS)
        cases.append(
            ObstacleCase(
                name=name,
                cylinder=cyl,
                targets=T.numpy(),
                positions=sol.positions.double().numpy(),
                free_positions=free.positions.double().numpy(),
                contact_forces=sol.contact_forces.double().numpy(),
                contacts=_contact_nodes(sol),
                status=_names(sol.status),
                penetration=sol.penetration.double().numpy(),
                outer_iterations=sol.outer_iterations.numpy(),
                iterations=sol.iterations.numpy(),
                tip_error=sol.tip_error.double().numpy(),
                seconds=sec,
            )
        )
        progress.done()
    return cases


# ------------------------------------------------------------------------------------------------
# Summary and report
# ------------------------------------------------------------------------------------------------


def _shape_summary(e: ShapeExperiment) -> dict[str, Any]:
    return {
        "targets_mm": e.targets,
        "labels": e.labels,
        "models": {
            k: {
                "available": m.available,
                "status": m.status,
                "tip_mm": m.tips if m.available else None,
                "tip_error_mm": m.tip_error,
                "seconds": m.seconds,
                "note": m.note,
            }
            for k, m in e.models.items()
        },
        "differences_mm": e.differences,
        **e.extra,
    }


def _obstacle_summary(c: ObstacleCase) -> dict[str, Any]:
    return {
        "cylinder": dataclasses.asdict(c.cylinder),
        "targets_mm": c.targets,
        "status": c.status,
        "contact_nodes": c.contacts.sum(-1),
        "contact_force_total_N": np.linalg.norm(c.contact_forces, axis=-1).sum(-1),
        "penetration_mm": c.penetration,
        "outer_iterations": c.outer_iterations,
        "iterations": c.iterations,
        "tip_error_mm": c.tip_error,
        "shape_change_vs_free_mm": np.linalg.norm(c.positions - c.free_positions, axis=-1).max(-1),
        "seconds": c.seconds,
    }


def _nanmax(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    return float(np.nanmax(x)) if np.isfinite(x).any() else math.nan


def _nanmedian(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    return float(np.nanmedian(x)) if np.isfinite(x).any() else math.nan


def _xyz(t: Any, digits: int = 0) -> str:
    """A point as (x, y, z) with ``digits`` decimals, never "-0"."""
    return "(" + ", ".join(f"{float(round(float(c), digits)) + 0.0:.{digits}f}" for c in t) + ")"


def _model_cell(m: ModelShapes, i: int) -> str:
    if not m.available:
        return "n/a"
    if m.status[i] == "NOT_RUN":
        return "not run"
    t = m.positions[i, -1]
    s = "" if m.status[i] == "CONVERGED" else f" **{m.status[i]}**"
    return f"{_xyz(t, 1)}, err {_fmt(m.tip_error[i], 2)}{s}"


def _model_notes(models: dict[str, ModelShapes]) -> list[str]:
    out = []
    for k, m in models.items():
        if not m.available:
            out.append(f"- **{k} not available**: {m.note}")
        elif m.note:
            out.append(f"- {k}: {m.note}.")
    return out


def _n20(f6: Fig6Result, form: str, field: str) -> float:
    if 20 not in f6.n:
        return math.nan
    return float(getattr(f6.sweeps[form], field)[f6.n.index(20)])


def _markdown(
    summary: dict[str, Any],
    f6: Fig6Result,
    e1: ShapeExperiment,
    e2: ShapeExperiment,
    e3: list[ObstacleCase],
    figures: dict[str, Path],
    quick: bool,
) -> str:
    L = summary["robot"]["length"]
    md = [
        "# torchcont reproduce: the paper's figures with three models",
        "",
        f"Run {summary['date']} on {summary['machine']}; torchcont {summary['torchcont']}; "
        f"{'**quick run** (fewer n, fewer targets, some models skipped)' if quick else 'full run'}; "
        f"{summary['seconds']:.0f} s. Robot: `tc.Robot.paper()` (L = {L:.0f} mm, EI = "
        f"{summary['robot']['EI']:.3g} N·mm², w = {summary['robot']['weight_per_length']} N/mm, "
        "hanging from the origin along −z). n = 20 elements unless stated. Every number is in `summary.json`.",
        "",
        "Models: **VC** = `tc.solve` (kkt), the paper's variable-curvature model; **PCC** = one constant-curvature "
        "arc per section, minimum bending energy, no gravity (`torchcont.baselines.pcc`); **PCC+g** = the same with "
        "the weight's potential; **Cosserat** = Kirchhoff rod with gravity by multiple shooting "
        "(`torchcont.baselines.cosserat`). Shape difference = largest distance between the two models' nodes "
        "at the same arc lengths s_i = i·L/n.",
        "",
    ]
    # ---- summary table
    md += ["## Summary against the paper", ""]
    md += [
        "The paper's errors are measured against its physical prototype; torchcont has no prototype, so its "
        "numbers are model-against-model differences, solver accuracy (tip error) and the model error of the "
        "round trip through airbag lengths. They can be compared with the paper's in trend and order of "
        "magnitude only, never as the same quantity; the times measure the same task (one inverse solve at "
        "n = 20) on a different machine and in a different language, on cores shared with other processes.",
        "",
        "| figure | the paper | torchcont (this run) |",
        "|---|---|---|",
    ]
    kk = f6.sweeps["kkt"]
    pp = f6.sweeps["paper"]
    md.append(
        f"| Fig. 6: time per solve, n = 20 | {PAPER['time_ms_n20']} ms (MATLAB, one target) | "
        f"kkt {_fmt(_n20(f6, 'kkt', 'time_ms'))} ms (one target), {_fmt(_n20(f6, 'kkt', 'batch_ms'))} ms per solve "
        f"in a batch of {f6.batch_size}; paper formulation {_fmt(_n20(f6, 'paper', 'time_ms'))} ms / "
        f"{_fmt(_n20(f6, 'paper', 'batch_ms'))} ms |"
    )
    trend = ", ".join(f"n={n}: {_fmt(e, 2)}" for n, e in zip(f6.n, pp.e_m, strict=True))
    md.append(
        f"| Fig. 6: e_m vs n | {PAPER['e_m_trend']} | paper formulation (Eq. 33), mm: {trend}; kkt: ≤ "
        f"{_fmt(float(np.nanmax(kk.e_m)), 2)} mm for every n |"
    )
    ee = PAPER["endpoint_error_percent"]
    d1 = e1.differences
    parts = []
    for key in ("VC–PCC", "VC–PCC+g", "VC–Cosserat"):
        if key in d1 and np.isfinite(d1[key]).any():
            parts.append(
                f"{key} {_fmt(100 * _nanmedian(d1[key]) / L, 2)} % (max {_fmt(100 * _nanmax(d1[key]) / L, 2)} %)"
            )
        elif key in d1:
            parts.append(f"{key} n/a")
    tips = []
    for k, m in e1.models.items():
        if not m.available:
            tips.append(f"{k} n/a")
            continue
        ran = [i for i, s in enumerate(m.status) if s != "NOT_RUN"]
        ok = [i for i in ran if m.status[i] == "CONVERGED"]
        worst = _fmt(100 * _nanmax(m.tip_error[ok]) / L, 2) if ok else "—"
        tips.append(f"{k} {len(ok)}/{len(ran)} converged, ≤ {worst} %")
    md.append(
        f"| Exp. 1: endpoint error, % of L | VC {ee['VC']}, PCC {ee['PCC']}, Cosserat {ee['Cosserat']} (vs the "
        f"prototype) | tip errors of the converged solves: "
        + ", ".join(tips)
        + "; shape differences, median over the 5 targets: "
        + "; ".join(parts)
        + " |"
    )
    rt = [r for r in e1.extra.get("model_error", []) if "e_m_mm" in r]
    if rt:
        cells = "; ".join(
            f"{r['robot'].split(' ')[0]} robot {r['mode']}: {_fmt(_nanmedian(r['e_m_percent_L']), 3)} %" for r in rt
        )
        md.append(f"| Exp. 1: e_m round trip through airbag lengths | — | median, % of L: {cells} (see Experiment 1) |")
    d2 = e2.differences
    parts2 = [
        f"{k} median {_fmt(_nanmedian(v), 3)} mm, max {_fmt(_nanmax(v), 3)} mm"
        for k, v in d2.items()
        if np.isfinite(v).any()
    ]
    md.append(
        "| Exp. 2 (SIA): per-point model differences | endpoint errors as above | "
        + ("; ".join(parts2) if parts2 else "n/a")
        + " |"
    )
    pen = max(float(np.max(c.penetration)) for c in e3)
    conv = sum(s == "CONVERGED" for c in e3 for s in c.status)
    tot = sum(len(c.status) for c in e3)
    md.append(
        f"| Exp. 3: with the cylinder | {ee['VC with obstacle']} % (vs the prototype) | {conv}/{tot} converged, "
        f"tip error ≤ {_fmt(max(float(np.max(c.tip_error)) for c in e3), 2)} mm, penetration ≤ {_fmt(pen, 2)} mm |"
    )
    md.append("")

    # ---- Fig. 6
    md += [
        "## Fig. 6: model error and calculation time against the number of elements",
        "",
        f"![Fig. 6]({figures['fig6_error_time'].name})",
        "",
        f"e_m = |r_n − P_des| for the target {FIG6_TARGET} mm; time: median of {f6.repeats} single solves (B = 1); "
        f"batch: median of {f6.batch_repeats} solves of {f6.batch_size} workspace targets "
        "(directions below the base, distances 0.3–0.95 L, "
        "seed 0), time per target and median e_m. The paper formulation solves Eq. 33 as least squares (no tip "
        "force, over-determined): its residual cannot vanish and it ends STALLED; kkt is the consistent "
        "constrained minimum (seed note 3). For the paper robot, whose equilibrium without a tip force is "
        "hanging, the least-squares compromise of Eq. 33 leaves the tip off most targets (the batch "
        "median column), and where it stalls depends on the LM path (the Armijo constant α = 0.4 of "
        "Table 1 stalls far earlier than the default 0.01); its e_m for the one target is therefore not "
        "the paper's curve and need not fall and rise with n the way Fig. 6 does.",
        "",
        "| n | e_m paper (mm) | status | e_m kkt (mm) | time paper (ms) | time kkt (ms) | batch paper (ms/solve) | "
        "batch kkt (ms/solve) | batch median e_m paper (mm) | batch converged kkt |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, n in enumerate(f6.n):
        md.append(
            f"| {n} | {_fmt(pp.e_m[i], 3)} | {pp.status[i]} | {_fmt(kk.e_m[i], 2)} | {_fmt(pp.time_ms[i])} | "
            f"{_fmt(kk.time_ms[i])} | {_fmt(pp.batch_ms[i])} | {_fmt(kk.batch_ms[i])} | "
            f"{_fmt(pp.batch_e_m_median[i], 3)} | {100 * kk.batch_converged[i]:.1f} % |"
        )
    md.append("")
    if f6.convergence_n:
        md += [
            "VC → Cosserat as n grows: largest node distance (mm) between the VC solution with n elements and "
            "the Cosserat solution sampled at the same nodes, Experiment 1 targets (P5, straight below the base, "
            "ends in a tight fold and needs the most elements):",
            "",
            "| n | " + " | ".join(f6.convergence_labels) + " |",
            "|---|" + "---|" * len(f6.convergence_labels),
        ]
        for n, row in zip(f6.convergence_n, f6.convergence_mm, strict=True):
            md.append(f"| {n} | " + " | ".join(_fmt(d, 3) for d in row) + " |")
    else:
        md.append("VC → Cosserat convergence: not available (Cosserat did not run or converge).")
    md.append("")

    # ---- Experiment 1
    md += [
        "## Experiment 1: five targets (Fig. 7a)",
        "",
        f"![Fig. 7]({figures['fig7_configurations'].name})",
        "",
        "Tip of each model (mm) and its distance to the target (err, mm); a status other than CONVERGED is shown.",
        "",
        "| target (mm) | " + " | ".join(e1.models) + " |",
        "|---|" + "---|" * len(e1.models),
    ]
    for i, (lab, t) in enumerate(zip(e1.labels, e1.targets, strict=True)):
        md.append(f"| {lab} {_xyz(t)} | " + " | ".join(_model_cell(m, i) for m in e1.models.values()) + " |")
    md += [
        "",
        "Shape differences (mm):",
        "",
        "| pair | " + " | ".join(e1.labels) + " |",
        "|---|" + "---|" * len(e1.labels),
    ]
    for k, v in e1.differences.items():
        md.append(f"| {k} | " + " | ".join(_fmt(x, 3) for x in v) + " |")
    md += [
        "",
        "Time per model (all targets): "
        + ", ".join(f"{k} {m.seconds:.2f} s" for k, m in e1.models.items() if m.available)
        + ".",
    ]
    md += [""] + _model_notes(e1.models) + [""]
    md += [
        "**e_m round trip through airbag lengths** (`torchcont.actuation.model_error`, docs/actuation.md): "
        "target → VC solve → airbag lengths → rest curvature → forward model under gravity without the tip "
        "force → |tip − target|. *geometric*: the lengths of the solved shape; *gravity_compensated*: the lengths "
        "of the rest shape that the weight sags into the solved shape. The paper robot (EI = 11.9 N·mm², "
        "w·L³/EI ≈ 3.4·10⁵) cannot hold any shape against gravity: let go, it hangs, so its e_m is the distance "
        "from the target to the hanging robot's tip, not a model error in the paper's sense; its compensated "
        "lengths are far outside the 35–100 mm stroke. The stiff robot (EI = 1e6 N·mm², a stand-in for a "
        "calibrated one) shows what the round trip measures on a robot that can hold a shape.",
        "",
        "Per target: e_m in mm (% of L); * where the inverse solve did not converge; 'not run' where the lengths "
        "bend an element by more than π (no rest shape).",
        "",
        "| robot | mode | " + " | ".join(e1.labels) + " | lengths in the stroke | inverse / forward converged |",
        "|---|---|" + "---|" * len(e1.labels) + "---|---|",
    ]
    for r in e1.extra.get("model_error", []):
        if "error" in r:
            md.append(f"| {r['robot']} | {r['mode']} | failed: {r['error']} |")
            continue
        cells = []
        for e, p, st in zip(r["e_m_mm"], r["e_m_percent_L"], r["inverse_status"], strict=True):
            mark = "" if st == "CONVERGED" else "*"
            ok = e is not None and math.isfinite(e)
            cells.append(f"{_fmt(e, 3)} mm ({_fmt(p, 3)} %){mark}" if ok else "not run")
        B = len(r["e_m_mm"])
        fe = sum(bool(x) for x in r["lengths_feasible"])
        ic = sum(s == "CONVERGED" for s in r["inverse_status"])
        fc = sum(s == "CONVERGED" for s in r["forward_status"])
        md.append(f"| {r['robot']} | {r['mode']} | {' | '.join(cells)} | {fe}/{B} | {ic}/{B} / {fc}/{B} |")
    md += [
        "",
        "P5 lies straight below the base, 50 mm closer than L: the straight hanging robot has its tip at "
        "(0, 0, −1000), 50 mm from P5, so e_m ≈ 50 mm there means the forward model hangs straight; a stiff "
        "robot must buckle to reach P5, which is where its inverse solve may not converge (*).",
        "",
    ]

    # ---- Experiment 2
    md += [
        "## Experiment 2: the SIA letters (Fig. 9)",
        "",
        f"![Fig. 9]({figures['fig9_sia'].name})",
        "",
        f"Plane z = {SIA_PLANE_Z:.0f} mm, letters {SIA_HEIGHT:.0f} mm tall along +y, centred at x = "
        f"{', '.join(f'{c:.0f}' for c in SIA_CENTRES)} mm and y = {SIA_CENTRE_Y:.0f} mm, read from above. The "
        "word lies 125–275 mm off the vertical through the base: near the vertical the slack robot's fold can "
        "turn either way, and warm and cold solves of one point differed by up to 150 mm when the word was "
        "centred on it. S: two arcs of radius h/4, 10 points "
        "at equal arc length; I: 5 points top to bottom; A: left foot → apex → right foot (7 points), then the bar "
        "at half height (3 points). Each letter is a path: VC solves its points in order, each started from the "
        "previous point's solution (the first from the default start; warm starts that failed and were retried "
        f"cold: {e2.extra['vc_warm_start_failed_retried_cold']}). PCC and Cosserat solve the 25 points in one "
        "batch from their default starts (Cosserat's is a cold VC solve with 80 elements). *VC warm–cold*: "
        "distance between the warm-started and a cold VC solution of the same point; non-zero where the slack "
        "chain has several equilibria and the path stays on another one (then model differences mix models "
        "and branches).",
        "",
        "| pair | median (mm) | max (mm) | worst point |",
        "|---|---|---|---|",
    ]
    for k, v in e2.differences.items():
        if np.isfinite(v).any():
            md.append(f"| {k} | {_fmt(_nanmedian(v), 3)} | {_fmt(_nanmax(v), 3)} | {e2.labels[int(np.nanargmax(v))]} |")
        else:
            md.append(f"| {k} | n/a | n/a | — |")
    md += [
        "",
        "Per point (mm): ",
        "",
        "| point | target (mm) | " + " | ".join(e2.differences) + " | VC warm–cold | statuses |",
        "|---|---|" + "---|" * len(e2.differences) + "---|---|",
    ]
    wc = e2.extra["vc_warm_vs_cold_mm"]
    for i, (lab, t) in enumerate(zip(e2.labels, e2.targets, strict=True)):
        st = ", ".join(f"{k} {m.status[i]}" for k, m in e2.models.items() if m.status[i] != "CONVERGED")
        md.append(
            f"| {lab} | {_xyz(t, 1)} | "
            + " | ".join(_fmt(v[i], 3) for v in e2.differences.values())
            + f" | {_fmt(wc[i], 3)} | {st or 'all converged'} |"
        )
    md += [
        "",
        "Time per model (25 points): "
        + ", ".join(f"{k} {m.seconds:.2f} s" for k, m in e2.models.items() if m.available)
        + ".",
    ]
    md += [""] + _model_notes(e2.models) + [""]

    # ---- Experiment 3
    md += [
        "## Experiment 3: cylinder obstacles (Fig. 11)",
        "",
        f"![Fig. 11]({figures['fig11_obstacles'].name})",
        "",
        "Cylinders `paper-e3.1` / `paper-e3.2` (axes through (0, 0, −377.9) mm along (0, 1, ±1.42), radius 70 mm, "
        "inflated by the robot's radius 20 mm). Targets: point 1 in free space, points 2–5 below the cylinder "
        "(the robot must wrap around it); E3.2's are E3.1's mirrored in y, x ≠ 0 everywhere (x = 0 is a "
        "symmetric bifurcation). VC (kkt) with the contact loop of Table 2. Shape change = largest node distance "
        "to the solution of the same target without the obstacle.",
        "",
        "| cylinder | point | target (mm) | status | contact nodes | Σ|contact force| (N) | penetration (mm) | "
        "outer iterations | LM iterations | tip error (mm) | shape change (mm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in e3:
        change = np.linalg.norm(c.positions - c.free_positions, axis=-1).max(-1)
        fsum = np.linalg.norm(c.contact_forces, axis=-1).sum(-1)
        for i, t in enumerate(c.targets):
            md.append(
                f"| {c.name} | {i + 1} | {_xyz(t)} | {c.status[i]} | {int(c.contacts[i].sum())} | "
                f"{_fmt(fsum[i], 3)} | {_fmt(c.penetration[i], 2)} | {int(c.outer_iterations[i])} | "
                f"{int(c.iterations[i])} | {_fmt(c.tip_error[i], 2)} | {_fmt(change[i], 3)} |"
            )
    if len(e3) == 2:
        mirror = np.array([1.0, -1.0, 1.0])
        asym = float(np.abs(e3[0].positions * mirror - e3[1].positions).max())
        md += ["", f"Mirror check: E3.2's shapes are E3.1's mirrored in y to {_fmt(asym, 2)} mm."]
        summary["exp3"]["mirror_asymmetry_mm"] = asym
    md += ["", "Solve time: " + ", ".join(f"{c.name} {c.seconds:.2f} s" for c in e3) + ".", ""]
    md += [
        "## Reproduce",
        "",
        "```bash",
        "torchcont reproduce --out reproduce_out" + (" --quick" if quick else ""),
        "```",
        "",
    ]
    return "\n".join(md)


def run(out_dir: str | os.PathLike, quick: bool = False, progress: bool = True, threads: int | None = 1) -> Report:
    """Run every experiment, draw the figures and write ``report.md`` and ``summary.json``.

    Args:
        out_dir: folder for report.md, summary.json and the PNG figures (created if missing).
        quick: small n list, small batch, Cosserat on one target of Experiment 1 only, no PCC+g
            (under a minute on two cores; every figure is still drawn).
        progress: show a tqdm progress bar on stderr.
        threads: torch intra-op threads during the run (restored afterwards); ``None`` keeps torch's
            setting. Default 1: the solves here are small batches, and on a 2-core machine shared
            with other processes two threads made the quick run 10× slower (91 s instead of 8 s,
            measured: OpenMP threads wait for each other when a core is taken). Results do not
            depend on it; the times in the report do, and the report says which was used.

    Returns:
        :class:`Report`.

    Raises:
        ImportError: matplotlib is missing (``pip install "torchcont[plot]"``).
        ValueError: ``threads`` is not None or a positive int.

    Example:
        >>> rep = run("reproduce_out", quick=True, progress=False)  # doctest: +SKIP
        >>> rep.report.name  # doctest: +SKIP
        'report.md'
    """
    from . import figures

    figures.pyplot()  # fail early, before minutes of solving, if matplotlib is missing
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be None or an int ≥ 1, got {threads!r}")
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _run(out_dir, quick, progress)
    finally:
        torch.set_num_threads(old_threads)


def _run(out_dir: str | os.PathLike, quick: bool, progress: bool) -> Report:
    from . import __version__, figures

    t_start = time.perf_counter()
    machine = _machine()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot = Robot.paper()
    n_list = [5, 20, 50] if quick else [5, 10, 15, 20, 25, 30, 40, 50, 60, 80, 100]
    repeats, batch, batch_repeats = (3, 16, 1) if quick else (7, 256, 3)
    steps = 2 * len(n_list) + (4 if quick else 5) + (2 if quick else 3) + 2 + 4 + 1
    bar = _Progress(steps, progress)
    try:
        f6 = fig6(robot, n_list, repeats, batch, bar, batch_repeats)
        e1 = experiment1(robot, quick, bar, f6)
        e2 = experiment2(robot, quick, bar)
        e3 = experiment3(robot, bar)
        figs: dict[str, Path] = {}
        for name, fn, data in (
            ("fig6_error_time", figures.fig6_error_time, f6),
            ("fig7_configurations", figures.fig7_configurations, e1),
            ("fig9_sia", figures.fig9_sia, e2),
            ("fig11_obstacles", figures.fig11_obstacles, e3),
        ):
            bar.start(f"figure {name}")
            figs[name] = out / f"{name}.png"
            fn(data, figs[name], robot=robot)
            bar.done()
        bar.start("report")
        summary: dict[str, Any] = {
            "torchcont": __version__,
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": machine,
            "quick": quick,
            "robot": {**dataclasses.asdict(robot), "EI": robot.EI, "GJ": robot.GJ},
            "n_elements": N_ELEMENTS,
            "paper": PAPER,
            "fig6": {
                "target_mm": f6.target,
                "n": f6.n,
                "repeats": f6.repeats,
                "batch_size": f6.batch_size,
                "batch_repeats": f6.batch_repeats,
                "formulations": {k: dataclasses.asdict(s) for k, s in f6.sweeps.items()},
                "vc_vs_cosserat": {
                    "n": f6.convergence_n,
                    "targets": f6.convergence_labels,
                    "max_node_distance_mm": f6.convergence_mm,
                },
            },
            "exp1": _shape_summary(e1),
            "exp2": _shape_summary(e2),
            "exp3": {"cases": {c.name: _obstacle_summary(c) for c in e3}},
            "figures": {k: v.name for k, v in figs.items()},
        }
        summary["seconds"] = time.perf_counter() - t_start
        text = _markdown(summary, f6, e1, e2, e3, figs, quick)
        summary["seconds"] = time.perf_counter() - t_start
        report = out / "report.md"
        report.write_text(text, encoding="utf-8")
        summary_path = out / "summary.json"
        summary_path.write_text(json.dumps(_json(summary), indent=1, ensure_ascii=False), encoding="utf-8")
        bar.done()
    finally:
        bar.close()
    return Report(out, report, summary_path, figs, _json(summary), time.perf_counter() - t_start)
