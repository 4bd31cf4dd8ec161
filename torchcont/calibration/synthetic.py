"""A synthetic calibration benchmark: measurements of a hidden "true" robot.

The nominal robot is the stiff stand-in of docs/actuation.md (the paper's geometry and weight,
EI = 1e6 N·mm², GJ = 8e5 N·mm², airbags at ρ_a = 12 mm). The hidden robot differs by 20–50 % in
EI, GJ, weight per length and ρ_a (random signs) and has a base that is shifted by a few mm and
tilted by ≈ 1°: effects the nominal model does not have. Poses: random section bendings within
the airbag stroke, a third of them with a hung tip weight; the tracker adds Gaussian noise per axis.
"""

from __future__ import annotations

import dataclasses

import torch

from ..actuation.geometry import AirbagGeometry, lengths_from_bending
from ..model.robot import Robot
from .fitting import Model, apply
from .format import Measurements


def stand_in() -> Robot:
    """The nominal robot of the benchmark: Table 3 with EI = 1e6 N·mm², GJ = 8e5 N·mm²."""
    return dataclasses.replace(Robot.paper(), bending_stiffness=1e6, torsional_stiffness=8e5)


def hidden_truth(seed: int = 0) -> dict[str, float]:
    """The hidden parameters (names of :data:`fit.PARAMETERS`): 20–50 % off the stand-in, random signs."""
    g = torch.Generator().manual_seed(10_000 + seed)
    robot, geom = stand_in(), AirbagGeometry()
    out = {}
    for k, v in (
        ("bending_stiffness", robot.EI),
        ("torsional_stiffness", robot.GJ),
        ("weight_per_length", robot.weight_per_length),
        ("radial_offset", geom.radial_offset),
    ):
        off = 0.2 + 0.3 * float(torch.rand(1, generator=g))
        sign = 1.0 if float(torch.rand(1, generator=g)) < 0.5 else -1.0
        out[k] = v * (1.0 + sign * off)
    shift = (torch.rand(3, generator=g, dtype=torch.float64) * 2 - 1) * 5.0  # mm
    tilt = (torch.rand(2, generator=g, dtype=torch.float64) * 2 - 1) * 0.02  # rad
    out.update(base_x=float(shift[0]), base_y=float(shift[1]), base_z=float(shift[2]))
    out.update(base_tilt_x=float(tilt[0]), base_tilt_y=float(tilt[1]))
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


def generate(
    n_measurements: int = 200, noise_mm: float = 1.0, seed: int = 0, n_elements: int = 20, markers: tuple = ()
) -> tuple[Measurements, Measurements, dict[str, float]]:
    """(noise-free measurements, noisy measurements, hidden values) of the benchmark.

    Poses the true robot cannot hold (an unconverged equilibrium) are replaced by new ones.
    """
    nominal, geom = stand_in(), AirbagGeometry()
    truth = hidden_truth(seed)
    lengths, force = poses(n_measurements, seed, nominal, geom)
    true_robot, true_geom = apply(nominal, geom, truth)
    for _ in range(5):
        zeros = torch.zeros(n_measurements, 3, dtype=torch.float64)
        dummy = torch.zeros(n_measurements, len(markers), 3, dtype=torch.float64) if markers else None
        meas = Measurements(lengths, zeros, force, dummy, tuple(markers))
        model = Model(true_robot, true_geom, meas, ("bending_stiffness",), n_elements)
        pred, _, conv = model.predict(torch.zeros(1).numpy(), jacobian=False)
        if bool(conv.all()):
            break
        bad = (~conv).nonzero().squeeze(1)
        new_l, new_f = poses(bad.numel(), seed + 1 + _, nominal, geom)
        lengths[bad], force[bad] = new_l, new_f
    else:
        raise RuntimeError("synthetic: the true robot could not hold every pose")
    tips = pred[:, :3]
    mk = None
    if markers:
        mk = pred[:, 3:].reshape(n_measurements, len(markers), 3)
    clean = Measurements(lengths, tips, force, mk, tuple(markers))
    g = torch.Generator().manual_seed(20_000 + seed)
    noisy_tips = tips + noise_mm * torch.randn(tips.shape, generator=g, dtype=torch.float64)
    noisy_mk = None if mk is None else mk + noise_mm * torch.randn(mk.shape, generator=g, dtype=torch.float64)
    noisy = Measurements(lengths, noisy_tips, force, noisy_mk, tuple(markers))
    return clean, noisy, truth
