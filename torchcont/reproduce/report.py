"""The outputs of ``torchcont reproduce``: ``summary.json`` (every number) and ``report.md``.

:func:`summary` collects the results of :mod:`torchcont.reproduce.experiments` into one JSON-able
dict, :func:`markdown` writes the report around it and the figures' file names.

Example:
    >>> to_json({"a": float("nan"), "b": np.arange(2)})
    {'a': None, 'b': [0, 1]}
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..model.robot import Robot
from .experiments import (
    FIG6_TARGET,
    N_ELEMENTS,
    PAPER,
    SIA_CENTRE_Y,
    SIA_CENTRES,
    SIA_HEIGHT,
    SIA_PLANE_Z,
    Fig6Result,
    ModelShapes,
    ObstacleCase,
    ShapeExperiment,
)


def describe_machine() -> str:
    """The CPU, cores, torch and Python versions and the load average, in one line."""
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


def to_json(x: Any) -> Any:
    """JSON-able copy: numpy → lists, NaN/inf → None."""
    if isinstance(x, dict):
        return {str(k): to_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_json(x.tolist())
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


def summary(
    robot: Robot,
    f6: Fig6Result,
    e1: ShapeExperiment,
    e2: ShapeExperiment,
    e3: list[ObstacleCase],
    figures: dict[str, Path],
    quick: bool,
    warm_up_seconds: float,
    machine: str,
    started: float,
) -> dict[str, Any]:
    """Every number of the run (numpy arrays kept; :func:`to_json` makes it JSON-able).

    Args:
        robot: the robot of the experiments.
        f6, e1, e2, e3: the results of :mod:`torchcont.reproduce.experiments`.
        figures: figure name → PNG path.
        quick: whether this was the quick run.
        warm_up_seconds: the warm-up before the timed solves (compilation on a first run), s.
        machine: :func:`describe_machine` at the start of the run.
        started: ``time.perf_counter()`` at the start of the run (``seconds`` counts from it).
    """
    out: dict[str, Any] = {
        "torchcont": __version__,
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine,
        "quick": quick,
        "robot": {**dataclasses.asdict(robot), "EI": robot.EI, "GJ": robot.GJ},
        "n_elements": N_ELEMENTS,
        "paper": PAPER,
        "warm_up_seconds": warm_up_seconds,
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
        "figures": {k: v.name for k, v in figures.items()},
    }
    if len(e3) == 2:
        mirror = np.array([1.0, -1.0, 1.0])
        out["exp3"]["mirror_asymmetry_mm"] = float(np.abs(e3[0].positions * mirror - e3[1].positions).max())
    out["seconds"] = time.perf_counter() - started
    return out


def markdown(
    summary: dict[str, Any],
    f6: Fig6Result,
    e1: ShapeExperiment,
    e2: ShapeExperiment,
    e3: list[ObstacleCase],
    figures: dict[str, Path],
    quick: bool,
) -> str:
    """report.md: a header, the summary against the paper, one section per figure, the command.

    Args:
        summary: :func:`summary` of the run.
        f6, e1, e2, e3: the results of :mod:`torchcont.reproduce.experiments`.
        figures: figure name → PNG path (the report links the file names).
        quick: whether this was the quick run.
    """
    L = summary["robot"]["length"]
    md = [
        "# torchcont reproduce: the paper's figures with three models",
        "",
        f"Run {summary['date']} on {summary['machine']}; torchcont {summary['torchcont']}; "
        f"{'**quick run** (fewer n, fewer targets, some models skipped)' if quick else 'full run'}; "
        f"{summary['seconds']:.0f} s, of which {summary['warm_up_seconds']:.0f} s warm-up before the timed solves "
        "(compiling the solver kernels on a first run; no time below includes it). Robot: `tc.Robot.paper()` "
        f"(L = {L:.0f} mm, EI = {summary['robot']['EI']:.3g} N·mm², w = {summary['robot']['weight_per_length']} "
        "N/mm, hanging from the origin along −z). n = 20 elements unless stated. Every number is in `summary.json`.",
        "",
        "Models: **VC** = `tc.solve` (kkt), the paper's variable-curvature model; **PCC** = one constant-curvature "
        "arc per section, minimum bending energy, no gravity (`torchcont.baselines.pcc`); **PCC+g** = the same with "
        "the weight's potential; **Cosserat** = Kirchhoff rod with gravity by multiple shooting "
        "(`torchcont.baselines.cosserat`). Shape difference = largest distance between the two models' nodes "
        "at the same arc lengths s_i = i·L/n.",
        "",
    ]
    md += _summary_table(f6, e1, e2, e3, L)
    md += _fig6_section(f6, figures)
    md += _experiment1_section(e1, figures)
    md += _experiment2_section(e2, figures)
    md += _experiment3_section(e3, figures, summary)
    md += [
        "## Reproduce",
        "",
        "```bash",
        "torchcont reproduce --out reproduce_out" + (" --quick" if quick else ""),
        "```",
        "",
    ]
    return "\n".join(md)


def _summary_table(
    f6: Fig6Result, e1: ShapeExperiment, e2: ShapeExperiment, e3: list[ObstacleCase], L: float
) -> list[str]:
    """The summary table: the paper's numbers beside this run's."""
    md: list[str] = []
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
    return md


def _fig6_section(f6: Fig6Result, figures: dict[str, Path]) -> list[str]:
    """Fig. 6: e_m and time against n, and the VC → Cosserat convergence."""
    kk, pp = f6.sweeps["kkt"], f6.sweeps["paper"]
    md: list[str] = []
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
    return md


def _experiment1_section(e1: ShapeExperiment, figures: dict[str, Path]) -> list[str]:
    """Experiment 1: tips, shape differences and the airbag round trip."""
    md: list[str] = []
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
        "lengths are far outside the 35–100 mm stroke. The second robot is that of a calibration.json "
        "(`torchcont reproduce --robot calibration.json`; by default the stand-in robot file, EI = 1e6 N·mm², "
        "not fitted) and shows what the round trip measures on a robot that can hold a shape.",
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
    return md


def _experiment2_section(e2: ShapeExperiment, figures: dict[str, Path]) -> list[str]:
    """Experiment 2: the SIA letters."""
    md: list[str] = []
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
    return md


def _experiment3_section(e3: list[ObstacleCase], figures: dict[str, Path], summary: dict[str, Any]) -> list[str]:
    """Experiment 3: the cylinders."""
    md: list[str] = []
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
    if "mirror_asymmetry_mm" in summary["exp3"]:
        asym = summary["exp3"]["mirror_asymmetry_mm"]
        md += ["", f"Mirror check: E3.2's shapes are E3.1's mirrored in y to {_fmt(asym, 2)} mm."]
    md += ["", "Solve time: " + ", ".join(f"{c.name} {c.seconds:.2f} s" for c in e3) + ".", ""]
    return md
