"""The experiments of ``torchcont reproduce`` (Sect. 3 of the paper) with the three models side by side.

Each experiment is one function returning a result dataclass with the batch first (numpy);
:mod:`torchcont.reproduce.figures` draws them, :mod:`torchcont.reproduce.report` writes them as
Markdown and JSON, and :func:`torchcont.reproduce.run` runs them all.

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
    >>> import torchcont.reproduce.experiments as rp
    >>> len(rp.EXP1_TARGETS), rp.sia_targets()[0].shape, sorted(rp.EXP3_TARGETS)
    (5, (25, 3), ['paper-e3.1', 'paper-e3.2'])
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
from tqdm.auto import tqdm

from ..actuation import model_error
from ..baselines import cosserat, pcc
from ..calibration import result
from ..compiled import bridge
from ..model.obstacles import Cylinder
from ..model.robot import Robot
from ..solver.api import equilibrium, solve
from ..solver.config import ContactConfig, LMConfig
from ..solver.result import Solution
from ..solver.status import Status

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


class Progress:
    """The run's tqdm bar on stderr and its status lines (both silent with ``enabled=False``).

    The bar is created by :meth:`open`, after the warm-up, so that the compilation of the
    kernels does not enter its rate and ETA.
    """

    def __init__(self, enabled: bool, stream: TextIO | None = None):
        self.enabled = enabled
        self.stream = stream
        self.bar: tqdm | None = None

    def note(self, text: str) -> None:
        """One status line on stderr (above the bar if one is open)."""
        if not self.enabled:
            return
        stream = self.stream or sys.stderr
        if self.bar is not None:
            self.bar.write(text, file=stream)
        else:
            print(text, file=stream, flush=True)

    def open(self, total: int) -> None:
        if self.enabled:
            self.bar = tqdm(total=total, desc="reproduce", unit="step", dynamic_ncols=True, file=self.stream)

    def start(self, what: str) -> None:
        if self.bar is not None:
            self.bar.set_description(what)

    def done(self, k: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(k)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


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


def _baseline(name: str, progress: bool = False) -> tuple[Callable | None, str]:
    """(solve function of a baseline, "") or (None, why it is unavailable); ``progress`` shows the
    Cosserat solves' own bar (they take tens of seconds)."""
    if name == "PCC":
        return (lambda robot, targets, n_elements: pcc.solve(robot, targets, n_elements=n_elements)), ""
    if name == "PCC+g":
        cfg = pcc.PCCConfig(gravity=True)
        return (lambda robot, targets, n_elements: pcc.solve(robot, targets, n_elements=n_elements, config=cfg)), ""
    return (
        lambda robot, targets, n_elements: cosserat.solve(robot, targets, n_elements=n_elements, progress=progress)
    ), ""


def _run_baseline(
    name: str, robot: Robot, targets: torch.Tensor, n_elements: int, note: str = "", progress: bool = False
) -> ModelShapes:
    """Solve ``targets`` with a baseline; a missing module or an exception becomes a note."""
    fn, why = _baseline(name, progress)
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


# ------------------------------------------------------------------------------------------------
# Experiments
# ------------------------------------------------------------------------------------------------


COMPILE_TIME = "2–3 minutes"
"""How long a first run compiles the solver kernels on two cores (165 s measured on a fresh clone of a
quiet box, the free, contact-loop and active-set finish kernels; docs/reproduce/README.md)."""
RUN_TIME = {"quick": "10–15 s", "full": "1–2 minutes"}
"""How long the runs take once the kernels are compiled, on two shared cores (docs/reproduce/README.md)."""


def kernels_cached() -> bool | None:
    """True when numba's disk cache holds the compiled solver kernels, False when the first solve
    of this process will compile them, None where the numba version hides its cache."""
    return bridge.cached()


def warm_up(robot: Robot) -> float:
    """Run each kind of solve of the experiments once — a free kkt solve, one against a cylinder and
    the forward model — so that compiling the kernels (the first run) and other first-call costs
    fall outside the timed solves. Returns its wall-clock time, s."""
    t0 = time.perf_counter()
    target = torch.tensor([EXP3_TARGETS["paper-e3.1"][1]], dtype=torch.float64)
    solve(robot, target, n_elements=N_ELEMENTS)
    solve(robot, target, n_elements=N_ELEMENTS, obstacles=[Cylinder.preset("paper-e3.1")], config=EXP3_CONFIG)
    equilibrium(robot, tip_force=torch.zeros(1, 3, dtype=torch.float64), n_elements=N_ELEMENTS)
    return time.perf_counter() - t0


def fig6(
    robot: Robot, n_list: list[int], repeats: int, batch_size: int, progress: Progress, batch_repeats: int = 1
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
    robot: Robot,
    quick: bool,
    progress: Progress,
    fig6_result: Fig6Result | None = None,
    calibration: str | os.PathLike | None = None,
) -> ShapeExperiment:
    """Experiment 1: five targets, the models side by side, and the airbag round trip e_m (for the
    paper's robot and the robot of ``calibration``, a calibration.json; default the stand-in file
    :data:`torchcont.calibration.result.STAND_IN`).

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
    fine = _run_baseline("Cosserat", robot, T[idx], n_fine, progress=progress.enabled)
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
    extra = {"model_error": _round_trip(robot, T, calibration)}
    progress.done()
    return ShapeExperiment(T.numpy(), labels, models, _differences(models), extra)


def _round_trip(robot: Robot, T: torch.Tensor, calibration: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """e_m through airbag lengths (torchcont.actuation.model_error) for the paper robot and the robot
    (and airbag layout) of a calibration.json, by default the stand-in file (not fitted)."""
    if calibration is None:
        cal, cal_geom, _ = result.stand_in()
        cname = f"stand-in (EI = {cal.EI:.0e} N·mm², not fitted: {result.STAND_IN.name})"
    else:
        cal, cal_geom, _ = result.load(calibration)
        cname = f"calibrated (EI = {cal.EI:.3g} N·mm², {Path(calibration).name})"
    rows = []
    for rname, rb, geom in (("paper (EI = 11.9 N·mm²)", robot, None), (cname, cal, cal_geom)):
        for mode in ("geometric", "gravity_compensated"):
            try:
                me = model_error(rb, T, geometry=geom, mode=mode, n_elements=N_ELEMENTS)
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


def experiment2(robot: Robot, quick: bool, progress: Progress) -> ShapeExperiment:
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
        models["Cosserat"] = _run_baseline(
            "Cosserat", robot, T, n, "one batch, started from a cold VC solve", progress=progress.enabled
        )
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


# Experiment 3 is the paper's method: Table 2's contact loop, not the active-set finish nor the descent
EXP3_CONFIG = LMConfig(contact=ContactConfig(method="table2", descent=False))


def experiment3(robot: Robot, progress: Progress) -> list[ObstacleCase]:
    """Experiment 3: the two cylinder presets, five targets each (VC with contact)."""
    cases = []
    for name, targets in EXP3_TARGETS.items():
        progress.start(f"Exp. 3 {name}")
        cyl = Cylinder.preset(name)
        T = torch.tensor(targets, dtype=torch.float64)
        t0 = time.perf_counter()
        sol = solve(robot, T, n_elements=N_ELEMENTS, obstacles=[cyl], config=EXP3_CONFIG)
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
