"""One-call calibration (held-out split, fit, statistics) and its report (text, residual plots)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from ..actuation.geometry import AirbagGeometry
from ..actuation.timing import TimingModel
from ..model.robot import Robot
from .fitting import PARAMETERS, FitResult, Model, default_parameters, fit
from .format import Measurements


def split(M: int, held_out: float, seed: int) -> tuple[Tensor, Tensor]:
    """(fit rows, held-out rows): a random ``held_out`` share of M (at least one each when > 0)."""
    if not 0 <= held_out < 1:
        raise ValueError(f"held_out must be a share in [0, 1), got {held_out!r}")
    perm = torch.randperm(M, generator=torch.Generator().manual_seed(seed))
    k = 0 if held_out == 0 else min(max(1, round(held_out * M)), M - 1)
    return perm[k:].sort().values, perm[:k].sort().values


def residuals(
    robot: Robot, geometry: AirbagGeometry, meas: Measurements, n_elements: int, timing: TimingModel | None = None
) -> tuple[Tensor, Tensor]:
    """(predicted − measured tip (M, 3) mm, converged (M,)) of a robot (and timing model, for
    valve-time measurements) on the measurements."""
    model = Model(robot, geometry, meas, ("bending_stiffness",), n_elements, timing=timing)
    pred, _, conv = model.predict(torch.zeros(1).numpy(), jacobian=False)
    return pred[:, :3] - meas.tip, conv


def _stats(err: Tensor, conv: Tensor) -> dict[str, float]:
    e = err.norm(dim=-1)[conv]
    if e.numel() == 0:
        return {"median": math.nan, "rms": math.nan, "max": math.nan, "unsolved": int((~conv).sum())}
    return {
        "median": float(e.median()),
        "rms": float(e.square().mean().sqrt()),
        "max": float(e.max()),
        "unsolved": int((~conv).sum()),
    }


def calibrate(
    meas: Measurements,
    robot: Robot,
    parameters: Sequence[str] | None = None,
    geometry: AirbagGeometry | None = None,
    held_out: float = 0.2,
    seed: int = 0,
    loss: str = "linear",
    sigma: float = 1.0,
    n_elements: int = 20,
    max_evaluations: int = 50,
    progress: bool = False,
    plot: str | None = None,
    timing: TimingModel | None = None,
) -> tuple[FitResult, dict[str, Any]]:
    """Fit on all but a held-out share of the measurements; report tip errors before and after.

    Args:
        meas: the measurements.
        robot: the nominal robot (start of the fit).
        parameters, geometry, loss, sigma, n_elements, max_evaluations, progress, timing: as :func:`fit`.
        held_out: share of the measurements kept out of the fit (0: none).
        seed: of the split.
        plot: a PNG path for the residual plots, or None.

    Returns:
        (FitResult, statistics): tip errors (mm: median, rms, max, unsolved) of the nominal and the
        calibrated model on the fitted and the held-out measurements, sizes, loss and timing.

    Example:
        >>> from torchcont.calibration import synthetic
        >>> clean, noisy, truth = synthetic.generate(12, noise_mm=0.0)
        >>> res, stats = calibrate(clean, synthetic.stand_in(), ("bending_stiffness",), held_out=0.25)
        >>> stats["held_out"]["after"]["median"] < stats["held_out"]["before"]["median"]
        True
    """
    geometry = geometry or AirbagGeometry()
    parameters = tuple(default_parameters(meas) if parameters is None else parameters)
    rows, rest = split(len(meas), held_out, seed)
    train = meas.index(rows)
    result = fit(robot, train, parameters, geometry, n_elements, loss, sigma, max_evaluations, progress, timing)
    stats: dict[str, Any] = {
        "measurements": len(meas),
        "fitted": int(rows.numel()),
        "held_out_count": int(rest.numel()),
        "parameters": list(parameters),
        "loss": loss,
        "sigma_mm": sigma,
        "n_elements": n_elements,
        "evaluations": result.evaluations,
        "seconds": result.seconds,
        "converged": result.converged,
        "message": result.message,
        "at_bound": list(result.at_bound),
        "undetermined": list(result.undetermined),
    }
    errors = {}
    for name, part in (("fit", rows), ("held_out", rest)):
        if part.numel() == 0:
            continue
        sub = meas.index(part)
        before = residuals(robot, geometry, sub, n_elements, timing)
        after = residuals(result.robot, result.geometry, sub, n_elements, result.timing)
        stats[name] = {"before": _stats(*before), "after": _stats(*after)}
        errors[name] = (before, after)
        if name == "fit":
            stats["worst"], stats["outliers"] = _worst(after[0], after[1], sub.ids, sigma)
    if plot:
        plot_residuals(errors, plot)
        stats["plot"] = str(plot)
    return result, stats


OUTLIER_SIGMA = 5.0  # a fitted measurement with a tip coordinate off by more than this many σ is flagged
WORST = 3


def _worst(err: Tensor, conv: Tensor, ids: Sequence[str], sigma: float) -> tuple[list[dict], list[str]]:
    """(the WORST fitted measurements by |tip residual| of the calibrated model, ids of those with a
    coordinate beyond OUTLIER_SIGMA·σ): where to look for a bad measurement (a swapped marker, a typo)."""
    e = err.norm(dim=-1).masked_fill(~conv, -1.0)
    order = torch.argsort(e, descending=True)[:WORST]
    worst = [{"id": ids[int(i)], "error_mm": float(e[i])} for i in order if e[i] >= 0]
    far = ((err.abs() > OUTLIER_SIGMA * sigma).any(-1) & conv).nonzero().flatten()
    return worst, [ids[int(i)] for i in far]


def plot_residuals(errors: dict, path: str) -> None:
    """Tip residuals before and after calibration, per axis and as histograms of |e| (PNG)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ImportError('plots need matplotlib: pip install "torchcont[plot]"') from exc
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for col, (label, key) in enumerate((("before (nominal)", 0), ("after (calibrated)", 1))):
        ax = axes[0, col]
        for name, marker in (("fit", "o"), ("held_out", "^")):
            if name not in errors:
                continue
            err, conv = errors[name][key]
            e = err[conv]
            for a, c in zip(range(3), ("C0", "C1", "C2"), strict=True):
                ax.scatter(
                    range(e.shape[0]), e[:, a], s=8, marker=marker, color=c, alpha=0.7, label=f"{'xyz'[a]} ({name})"
                )
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(f"tip residual per axis, {label}")
        ax.set_xlabel("measurement")
        ax.set_ylabel("predicted − measured, mm")
        ax.legend(fontsize=7, ncol=2)
        ax = axes[1, col]
        for name in ("fit", "held_out"):
            if name not in errors:
                continue
            err, conv = errors[name][key]
            ax.hist(err[conv].norm(dim=-1).numpy(), bins=30, alpha=0.6, label=name)
        ax.set_title(f"|tip error|, {label}")
        ax.set_xlabel("mm")
        ax.set_ylabel("measurements")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(result: FitResult, stats: dict[str, Any]) -> str:
    """A few lines of text: parameters with standard errors, tip errors before/after."""
    lines = [f"fitted {stats['fitted']} measurements ({stats['held_out_count']} held out), loss {stats['loss']}, "]
    lines[0] += f"{stats['evaluations']} evaluations, {stats['seconds']:.1f} s: {stats['message']}"
    if not result.converged:
        lines.append("  DID NOT CONVERGE: the values below are where the fit stopped, not a calibration")
    for k in result.names:
        v, s, nom = result.values[k], result.std_errors[k], result.nominal[k]
        flag = " UNDETERMINED" if k in result.undetermined else ""
        flag += " AT A BOUND" if k in result.at_bound else ""
        lines.append(f"  {k:20s} {v:14.6g} ± {s:9.3g} {PARAMETERS[k].unit:6s} (nominal {nom:.6g}){flag}")
    if result.undetermined:
        lines.append(
            f"  undetermined by these poses: {', '.join(result.undetermined)} (bend the robot more ways, hang "
            "weights, or fit fewer parameters)"
        )
    for name in ("fit", "held_out"):
        if name in stats:
            b, a = stats[name]["before"], stats[name]["after"]
            lines.append(
                f"  tip error {name:8s} median {b['median']:8.3f} → {a['median']:7.3f} mm, "
                f"rms {b['rms']:8.3f} → {a['rms']:7.3f} mm, unsolved {b['unsolved']} → {a['unsolved']}"
            )
    if stats.get("worst"):
        worst = ", ".join(f"{w['id']} {w['error_mm']:.2f} mm" for w in stats["worst"])
        lines.append(f"  worst fitted: {worst}")
    if stats.get("outliers"):
        ids = stats["outliers"]
        lines.append(
            f"  {len(ids)} fitted measurements off by > {OUTLIER_SIGMA:g}σ ({stats['sigma_mm']:g} mm): "
            f"{', '.join(ids[:10])}{', ...' if len(ids) > 10 else ''} (check them; --loss soft_l1 down-weights them)"
        )
    big = [
        (result.names[i], result.names[j], float(result.correlations[i, j]))
        for i in range(len(result.names))
        for j in range(i)
        if abs(result.correlations[i, j]) > 0.9
    ]
    for a, b, c in big:
        lines.append(f"  strongly correlated: {a} / {b} ({c:+.3f})")
    return "\n".join(lines)
