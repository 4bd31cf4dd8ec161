"""Calibration benchmark (issue #26): recover a hidden robot from 200 synthetic measurements.

The hidden robot (torchcont.calibration.synthetic) is 20–50 % off the stiff stand-in in EI, GJ,
weight per length and airbag offset, with a shifted and tilted base. Three variants: the poses are
commanded by airbag lengths (nine parameters), or by valve open times through a hidden timing
model whose rates and asymptotes are 20–50 % off the placeholders (thirteen parameters: the
timing model's fitted jointly), or (valve_dead) by valve times through a timing model that also
has hidden dead times, with short correction pulses among the poses (fifteen parameters: the dead
times named in the fit; first fitted without them). Each variant, from the stand-in:
  noise-free — all 200 measurements; the relative error of every recovered parameter (goal ≤ 1 %);
  1 mm noise — 160 fitted, 40 held out; the calibrated and the nominal model's held-out tip error
               against the noise-free tips (goal ≤ 1 mm median) and against the noisy ones
               (floor ≈ 1.6 mm = the noise's median norm); fit time (goal < 1 min on 2 cores).

    python benchmarks/calibration.py            # all variants: the RESULTS.md section and docs/calibration.png
    python benchmarks/calibration.py --M 30 --command valve   # smoke size, prints only
    python benchmarks/calibration.py --write meas.csv --command valve   # only write the noisy measurements
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import torch  # noqa: E402

from torchcont.calibration import fitting, report, result, synthetic  # noqa: E402

FIGURE = Path(__file__).resolve().parent.parent / "docs" / "calibration.png"


VARIANTS = ("lengths", "valve", "valve_dead")  # valve_dead: valve times, hidden dead times named in the fit


def variant(name: str, M: int, seed: int, figure: Path | None) -> list[str]:
    """The RESULTS.md lines of one variant: commanded lengths, valve times, valve times with dead times."""
    command, dead = ("valve", True) if name == "valve_dead" else (name, False)
    clean, noisy, truth = synthetic.generate(M, noise_mm=1.0, seed=seed, command=command, dead_times=dead)
    nominal, geometry, timing = result.stand_in()
    names = fitting.default_parameters(clean)
    unnamed = []
    if dead:  # first without naming them: what ignoring the dead times costs
        t0 = time.perf_counter()
        blind = fitting.fit(nominal, clean, names)
        worst = max(names, key=lambda k: abs(blind.values[k] - truth[k]) / abs(truth[k]))
        rel = abs(blind.values[worst] - truth[worst]) / abs(truth[worst])
        unnamed = [
            f"Noise-free, dead times not named ({blind.evaluations} evaluations, {time.perf_counter() - t0:.1f} s): "
            f"worst parameter {worst}, {100 * rel:.0f} % off.",
            "",
        ]
        names = names + ("inflate_delay_ms", "deflate_delay_ms")
    t0 = time.perf_counter()
    exact = fitting.fit(nominal, clean, names)
    t_exact = time.perf_counter() - t0
    nominal_values = fitting.nominal_values(nominal, geometry, timing)
    rows = []
    for k in names:
        rel = abs(exact.values[k] - truth[k]) / abs(truth[k])
        rows.append(f"| {k} | {nominal_values[k]:.6g} | {truth[k]:.6g} | {exact.values[k]:.6g} | {100 * rel:.2e} % |")

    train, held = report.split(M, 0.2, seed)
    t0 = time.perf_counter()
    res, stats = report.calibrate(noisy, nominal, names, held_out=0.2, seed=seed, plot=figure and str(figure))
    t_noisy = time.perf_counter() - t0
    sub_clean, sub_noisy = clean.index(held), noisy.index(held)
    lines = {}
    for label, robot, geom, tm in (
        ("nominal (stand-in)", nominal, geometry, timing),
        ("calibrated", res.robot, res.geometry, res.timing),
    ):
        e_clean, conv = report.residuals(robot, geom, sub_clean, 20, tm)
        e_noisy, _ = report.residuals(robot, geom, sub_noisy, 20, tm)
        c, nz = e_clean.norm(dim=-1)[conv], e_noisy.norm(dim=-1)[conv]
        lines[label] = (float(c.median()), float(c.max()), float(nz.median()), int((~conv).sum()))
    noise_floor = float((sub_noisy.tip - sub_clean.tip).norm(dim=-1).median())
    se_rows = [
        f"| {k} | {res.values[k]:.6g} | {res.std_errors[k]:.3g} | {truth[k]:.6g} | "
        f"{abs(res.values[k] - truth[k]) / max(res.std_errors[k], 1e-300):.2f} |"
        for k in names
    ]
    what = (
        "commanded airbag lengths"
        if command == "lengths"
        else "valve open times (the nominal timing model's times to wanted lengths, from the vented or the full "
        "airbag at random; the hidden timing model's rates τ and asymptote distances 20–50 % off the placeholders)"
    )
    if dead:
        lo, hi = synthetic.DEAD_TIME_MS
        what += (
            f", with hidden dead times U({lo:.0f}, {hi:.0f}) ms (the stand-in's are 0) and a quarter of the airbags "
            f"given short correction pulses of ±U(0, {synthetic.SHORT_PULSE_MS:.0f}) ms from their wanted length"
        )
    return [
        f"### Command: {what}",
        "",
        *unnamed,
        f"{len(names)} parameters fitted from the stand-in. Noise-free, all {M} fitted "
        f"({exact.evaluations} evaluations, {t_exact:.1f} s):",
        "",
        "| parameter | nominal | hidden | recovered | relative error |",
        "|---|---|---|---|---|",
        *rows,
        "",
        f"1 mm tracker noise per axis, {stats['fitted']} fitted, {stats['held_out_count']} held out "
        f"({res.evaluations} evaluations, {t_noisy:.1f} s including the before/after evaluation):",
        "",
        "| model | held-out tip error vs noise-free tips, median / max mm | vs noisy tips, median mm | unsolved |",
        "|---|---|---|---|",
        *[f"| {k} | {v[0]:.3f} / {v[1]:.3f} | {v[2]:.3f} | {v[3]} |" for k, v in lines.items()],
        "",
        f"Median norm of the noise itself on the held-out tips: {noise_floor:.3f} mm.",
        "",
        "| parameter | fitted (noisy) | standard error | hidden | |error| / standard error |",
        "|---|---|---|---|---|",
        *se_rows,
        "",
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--M", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--command", choices=("all", *VARIANTS), default="all", help="which variant(s)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the box is shared)")
    ap.add_argument("--write", metavar="FILE", help="write the 1 mm-noise measurements (.json or .csv) and stop")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    full = args.M == 200 and not args.write and args.command == "all"
    if args.write:
        name = "lengths" if args.command == "all" else args.command
        command = "valve" if name == "valve_dead" else name
        _, noisy, _ = synthetic.generate(
            args.M, noise_mm=1.0, seed=args.seed, command=command, dead_times=name == "valve_dead"
        )
        noisy.save(args.write)
        print(f"wrote {args.M} measurements ({command}) of a hidden robot (1 mm tracker noise) to {args.write}")
        return 0
    commands = VARIANTS if args.command == "all" else (args.command,)
    body = [
        "## Calibration (`benchmarks/calibration.py`)",
        "",
        f"{common.today()}, {common.machine()}. {args.M} synthetic measurements (seed {args.seed}) of the",
        "hidden robot of `torchcont.calibration.synthetic`, fitted from the stand-in robot file",
        "(`torchcont/calibration/robot_standin.json`: EI = 1e6 N·mm², GJ = 8e5 N·mm², ρ_a = 12 mm, base at the",
        "origin, the placeholder timing model); n = 20, linear loss.",
        "",
    ]
    for command in commands:
        body += variant(command, args.M, args.seed, FIGURE if full and command == "lengths" else None)
    text = "\n".join(body)
    print(text)
    if full:
        common.write_section("calibration", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
