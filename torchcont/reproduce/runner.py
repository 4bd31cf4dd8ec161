"""``torchcont reproduce``'s driver: warm up, run the experiments, draw the figures, write the report."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from ..model.robot import Robot
from . import figures, report
from .experiments import (
    COMPILE_TIME,
    RUN_TIME,
    Progress,
    experiment1,
    experiment2,
    experiment3,
    fig6,
    kernels_cached,
    warm_up,
)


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


def run(
    out_dir: str | os.PathLike,
    quick: bool = False,
    progress: bool = True,
    threads: int | None = 1,
    calibration: str | os.PathLike | None = None,
) -> Report:
    """Run every experiment, draw the figures and write ``report.md`` and ``summary.json``.

    First a warm-up (:func:`~torchcont.reproduce.experiments.warm_up`) runs each kind of solve
    once: on a first run it compiles the solver kernels, and no published time includes that.
    The progress bar starts after it, so its rate and ETA are those of the experiments.

    Args:
        out_dir: folder for report.md, summary.json and the PNG figures (created if missing).
        quick: small n list, small batch, Cosserat on one target of Experiment 1 only, no PCC+g
            (every figure is still drawn; :data:`~torchcont.reproduce.experiments.RUN_TIME`).
        progress: status lines and a tqdm progress bar on stderr (also for the Cosserat solves);
            False: nothing on stderr.
        threads: torch intra-op threads during the run (restored afterwards); ``None`` keeps torch's
            setting. Default 1: the solves here are small batches, and on a 2-core machine shared
            with other processes two threads made the quick run 10× slower (91 s instead of 8 s,
            measured: OpenMP threads wait for each other when a core is taken). Results do not
            depend on it; the times in the report do, and the report says which was used.
        calibration: a calibration.json whose robot and airbag layout the airbag round trip of
            Experiment 1 uses beside the paper's robot (default: the stand-in file, not fitted).

    Returns:
        :class:`Report`.

    Raises:
        ImportError: matplotlib is missing (``pip install matplotlib``).
        ValueError: ``threads`` is not None or a positive int.

    Example:
        >>> rep = run("reproduce_out", quick=True, progress=False)  # doctest: +SKIP
        >>> rep.report.name  # doctest: +SKIP
        'report.md'
    """
    figures.pyplot()  # fail early, before minutes of solving, if matplotlib is missing
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be None or an int ≥ 1, got {threads!r}")
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _run(out_dir, quick, Progress(progress), calibration)
    finally:
        torch.set_num_threads(old_threads)


def _run(out_dir: str | os.PathLike, quick: bool, bar: Progress, calibration=None) -> Report:
    t_start = time.perf_counter()
    machine = report.describe_machine()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot = Robot.paper()
    if kernels_cached() is False:
        bar.note(
            f"torchcont reproduce: compiling the solver kernels once ({COMPILE_TIME} on 2 cores; cached for "
            "later runs) …"
        )
    else:
        bar.note("torchcont reproduce: warming up the solver …")
    warm = warm_up(robot)
    n_list = [5, 20, 50] if quick else [5, 10, 15, 20, 25, 30, 40, 50, 60, 80, 100]
    repeats, batch, batch_repeats = (3, 16, 1) if quick else (7, 256, 3)
    steps = 2 * len(n_list) + (4 if quick else 5) + (2 if quick else 3) + 2 + 4 + 1
    mode = "quick" if quick else "full"
    bar.note(f"torchcont reproduce: warm-up {warm:.0f} s; now the {mode} run ({RUN_TIME[mode]} on 2 cores) …")
    bar.open(steps)
    try:
        f6 = fig6(robot, n_list, repeats, batch, bar, batch_repeats)
        e1 = experiment1(robot, quick, bar, f6, calibration)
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
        summary = report.summary(robot, f6, e1, e2, e3, figs, quick, warm, machine, t_start)
        text = report.markdown(summary, f6, e1, e2, e3, figs, quick)
        summary["seconds"] = time.perf_counter() - t_start
        report_path = out / "report.md"
        report_path.write_text(text, encoding="utf-8")
        summary_path = out / "summary.json"
        data = report.to_json(summary)
        summary_path.write_text(json.dumps(data, indent=1, ensure_ascii=False), encoding="utf-8")
        bar.done()
    finally:
        bar.close()
    return Report(out, report_path, summary_path, figs, data, time.perf_counter() - t_start)
