"""A synthetic calibration benchmark: measurements of a hidden "true" robot.

The nominal robot is the stiff stand-in (:data:`torchcont.calibration.result.STAND_IN`: the
paper's geometry and weight, EI = 1e6 N·mm², GJ = 8e5 N·mm², airbags at ρ_a = 12 mm, the
placeholder timing model). The hidden robot differs by 20–50 % in EI, GJ, weight per length and
ρ_a (random signs) and has a base that is shifted by a few mm and tilted by ≈ 1°: effects the
nominal model does not have. Poses: random section bendings within the airbag stroke, a third of
them with a hung tip weight; the tracker adds Gaussian noise per axis.

The valve-time variant (``command="valve"``) commands valve open times instead of lengths: the
times the nominal timing model gives for the wanted lengths, from the vented or the full airbag
(random per airbag), at levels spread over the stroke. Its hidden timing model has rates τ 20–50 %
slower or faster than the placeholders and asymptotes whose distance beyond the stroke is 20–50 %
off, so the true lengths are not the wanted ones. ``dead_times=True`` adds hidden dead times
(:data:`DEAD_TIME_MS`, inflating and deflating apart) to that timing model, and a quarter of the
airbags get short correction pulses from their wanted length (up to :data:`SHORT_PULSE_MS`, some
shorter than the dead time) that make them identifiable (:func:`dead_time_poses`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..actuation.geometry import AirbagGeometry, lengths_from_bending
from ..actuation.timing import TimingModel
from ..model.robot import Robot
from . import result
from .fitting import Model, apply, apply_timing
from .format import Measurements

COMMANDS = ("lengths", "valve")
DEAD_TIME_MS = (40.0, 150.0)  # range of the hidden dead times of the valve-time variant, ms
SHORT_PULSE_MS = 400.0  # the short pulses of that variant are U(0, 400) ms


def stand_in() -> Robot:
    """The nominal robot of the benchmark: the stand-in file's (Table 3 with EI = 1e6 N·mm², GJ = 8e5 N·mm²)."""
    return result.stand_in()[0]


def _off(g: torch.Generator) -> float:
    """1 ± U(0.2, 0.5), the sign at random."""
    off = 0.2 + 0.3 * float(torch.rand(1, generator=g, dtype=torch.float32))
    return 1.0 + (1.0 if float(torch.rand(1, generator=g, dtype=torch.float32)) < 0.5 else -1.0) * off


def hidden_truth(seed: int = 0, command: str = "lengths", dead_times: bool = False) -> dict[str, float]:
    """The hidden parameters (names of :data:`fit.PARAMETERS`): 20–50 % off the stand-in, random
    signs; with ``command="valve"`` also the timing model's rates and asymptotes, and with
    ``dead_times`` its dead times, U(:data:`DEAD_TIME_MS`)."""
    g = torch.Generator().manual_seed(10_000 + seed)
    robot, geom, _ = result.stand_in()
    out = {}
    for k, v in (
        ("bending_stiffness", robot.EI),
        ("torsional_stiffness", robot.GJ),
        ("weight_per_length", robot.weight_per_length),
        ("radial_offset", geom.radial_offset),
    ):
        out[k] = v * _off(g)
    shift = (torch.rand(3, generator=g, dtype=torch.float64) * 2 - 1) * 5.0  # mm
    tilt = (torch.rand(2, generator=g, dtype=torch.float64) * 2 - 1) * 0.02  # rad
    out.update(base_x=float(shift[0]), base_y=float(shift[1]), base_z=float(shift[2]))
    out.update(base_tilt_x=float(tilt[0]), base_tilt_y=float(tilt[1]))
    if command == "valve":
        t = result.stand_in()[2] or TimingModel()
        gt = torch.Generator().manual_seed(30_000 + seed)
        out["inflate_tau_ms"] = t.inflate_tau_ms * _off(gt)
        out["deflate_tau_ms"] = t.deflate_tau_ms * _off(gt)
        out["inflate_asymptote"] = t.max_length + (t.inflate_asymptote - t.max_length) * _off(gt)
        out["deflate_asymptote"] = t.min_length - (t.min_length - t.deflate_asymptote) * _off(gt)
        if dead_times:
            lo, hi = DEAD_TIME_MS
            gd = torch.Generator().manual_seed(50_000 + seed)
            d = lo + (hi - lo) * torch.rand(2, generator=gd, dtype=torch.float32)
            out["inflate_delay_ms"], out["deflate_delay_ms"] = float(d[0]), float(d[1])
    return out


def poses(M: int, seed: int, robot: Robot, geometry: AirbagGeometry, max_bend: float = 0.2):
    """(lengths (M, S, 3) mm, tip_force (M, 3) N): random bendings of up to ``max_bend`` rad per
    section (within the stroke), every third pose with a hung weight of 0.2–1 N."""
    g = torch.Generator().manual_seed(seed)
    S = robot.n_sections
    phi = 2 * torch.pi * torch.rand(M, 1, generator=g, dtype=torch.float64) + 0.6 * torch.randn(
        M, S, generator=g, dtype=torch.float64
    )
    mag = max_bend * torch.rand(M, S, generator=g, dtype=torch.float64)
    bend = torch.stack((mag * torch.cos(phi), mag * torch.sin(phi), torch.zeros_like(mag)), -1)
    lengths = lengths_from_bending(bend, geometry)
    force = torch.zeros(M, 3, dtype=torch.float64)
    hung = torch.arange(M) % 3 == 2
    force[hung, 2] = -(0.2 + 0.8 * torch.rand(int(hung.sum()), generator=g, dtype=torch.float64))
    return lengths, force


def valve_poses(M: int, seed: int, robot: Robot, geometry: AirbagGeometry, timing: TimingModel, max_bend: float = 0.2):
    """(valve_ms (M, S, 3) signed ms, tip_force (M, 3) N): the nominal timing model's times to the
    lengths of :func:`poses` moved to a random level of the stroke per section (so the times span
    it), each airbag from the vented (t > 0) or the full (t < 0) airbag at random."""
    valve_ms, _, force = _valve_poses(M, seed, robot, geometry, timing, max_bend)
    return valve_ms, force


def dead_time_poses(
    M: int, seed: int, robot: Robot, geometry: AirbagGeometry, timing: TimingModel, max_bend: float = 0.2
):
    """(valve_ms (M, S, 3) signed ms, tip_force (M, 3) N, start_lengths (M, S, 3) mm): the poses of
    :func:`valve_poses`, with a quarter of the airbags given a short pulse of ±U(0,
    :data:`SHORT_PULSE_MS`) ms from the wanted length instead (a correction after a move; some
    shorter than the dead time, so the airbag does not move); the others start vented or full."""
    valve_ms, want, force = _valve_poses(M, seed, robot, geometry, timing, max_bend)
    g = torch.Generator().manual_seed(60_000 + seed)
    short = torch.rand(valve_ms.shape, generator=g, dtype=torch.float32) < 0.25
    sign = torch.where(torch.rand(valve_ms.shape, generator=g, dtype=torch.float32) < 0.5, -1.0, 1.0).to(torch.float64)
    pulse = sign * SHORT_PULSE_MS * torch.rand(valve_ms.shape, generator=g, dtype=torch.float64)
    start = torch.where(valve_ms < 0, timing.max_length, timing.min_length).to(torch.float64)
    return torch.where(short, pulse, valve_ms), force, torch.where(short, want, start)


def _valve_poses(M: int, seed: int, robot: Robot, geometry: AirbagGeometry, timing: TimingModel, max_bend: float):
    """(valve_ms, wanted lengths (M, S, 3) mm, tip_force) of :func:`valve_poses`."""
    lengths, force = poses(M, seed, robot, geometry, max_bend)
    g = torch.Generator().manual_seed(40_000 + seed)
    S = robot.n_sections
    lo, hi = timing.min_length + 3.0, timing.max_length - 3.0
    level = lo + (hi - lo) * torch.rand(M, S, 1, generator=g, dtype=torch.float64)
    want = (lengths - geometry.neutral_length + level).clamp(timing.min_length + 0.5, timing.max_length - 0.5)
    full = torch.rand(M, S, 3, generator=g, dtype=torch.float32) < 0.5
    start = torch.where(full, timing.max_length, timing.min_length).to(torch.float64)
    t = torch.from_numpy(np.asarray(timing.time_to(start.numpy(), want.numpy(), 0.0).open_ms, dtype=np.float64))
    return torch.where(full, -t, t), want, force


def generate(
    n_measurements: int = 200,
    noise_mm: float = 1.0,
    seed: int = 0,
    n_elements: int = 20,
    markers: tuple = (),
    command: str = "lengths",
    dead_times: bool = False,
) -> tuple[Measurements, Measurements, dict[str, float]]:
    """(noise-free measurements, noisy measurements, hidden values) of the benchmark.

    ``command``: "lengths" (commanded airbag lengths) or "valve" (valve open times, the hidden
    timing model in between); ``dead_times`` (valve only): hidden dead times and short pulses.
    Poses the true robot cannot hold (an unconverged equilibrium) are replaced by new ones.

    Raises:
        ValueError: an unknown ``command``, or ``dead_times`` without valve times.
    """
    if command not in COMMANDS:
        raise ValueError(f"command must be one of {COMMANDS}, got {command!r}")
    if dead_times and command != "valve":
        raise ValueError(f"dead_times needs command='valve', got command={command!r}")
    nominal, geom, timing = result.stand_in()
    timing = timing or TimingModel()
    truth = hidden_truth(seed, command, dead_times)
    true_robot, true_geom = apply(nominal, geom, truth)
    true_timing = apply_timing(timing, truth, "synthetic: the hidden timing model") if command == "valve" else None

    def draw(count: int, s: int):
        if dead_times:
            return dead_time_poses(count, s, nominal, geom, timing)
        if command == "valve":
            return (*valve_poses(count, s, nominal, geom, timing), None)
        return (*poses(count, s, nominal, geom), None)

    cmd, force, start = draw(n_measurements, seed)

    def measurements(tips, mk):
        if command == "valve":
            return Measurements(None, tips, force, mk, tuple(markers), valve_ms=cmd, start_lengths=start)
        return Measurements(cmd, tips, force, mk, tuple(markers))

    for attempt in range(5):
        zeros = torch.zeros(n_measurements, 3, dtype=torch.float64)
        dummy = torch.zeros(n_measurements, len(markers), 3, dtype=torch.float64) if markers else None
        meas = measurements(zeros, dummy)
        model = Model(true_robot, true_geom, meas, ("bending_stiffness",), n_elements, timing=true_timing)
        pred, _, conv = model.predict(torch.zeros(1).numpy(), jacobian=False)
        if bool(conv.all()):
            break
        bad = (~conv).nonzero().squeeze(1)
        new_c, new_f, new_s = draw(bad.numel(), seed + 1 + attempt)
        cmd[bad], force[bad] = new_c, new_f
        if start is not None:
            start[bad] = new_s
    else:
        raise RuntimeError("synthetic: the true robot could not hold every pose")
    tips = pred[:, :3]
    mk = None
    if markers:
        mk = pred[:, 3:].reshape(n_measurements, len(markers), 3)
    clean = measurements(tips, mk)
    g = torch.Generator().manual_seed(20_000 + seed)
    noisy_tips = tips + noise_mm * torch.randn(tips.shape, generator=g, dtype=torch.float64)
    noisy_mk = None if mk is None else mk + noise_mm * torch.randn(mk.shape, generator=g, dtype=torch.float64)
    noisy = measurements(noisy_tips, noisy_mk)
    return clean, noisy, truth
