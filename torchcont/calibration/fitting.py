"""Least-squares calibration of the model to measured poses, over implicit gradients.

The model of a measurement: airbag lengths (commanded, or the timing model's (T1)–(T4) of the
commanded valve times, with fitted rates) → rest curvature (Eq. G2 of docs/actuation.md, with
the fitted airbag offset ρ_a) → forward equilibrium under gravity and the tip load
(:func:`torchcont.equilibrium`) → tip and marker positions. Its Jacobian with respect to the
parameters comes from :mod:`torchcont.solver.implicit` (one backward pass per measured coordinate,
every sample with its own copy of the parameters). ``scipy.optimize.least_squares`` (trust-region
reflective) fits the residuals (predicted − measured)/σ within bounds, optionally with a robust loss.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ..actuation.geometry import AirbagGeometry
from ..actuation.timing import TimingModel
from ..model import quaternion
from ..model.robot import Robot
from ..solver import implicit
from ..solver.api import equilibrium
from ..solver.result import Solution
from ..solver.status import Status
from .format import Measurements


@dataclasses.dataclass(frozen=True)
class Parameter:
    """A fitted parameter: ``log`` ones are fitted as log((p − o)/(p_nominal − o)) with o the
    timing model's field ``origin`` (0 without one: p stays beyond it), the others as
    (p − p_nominal)/scale (``nonnegative``: p ≥ 0)."""

    name: str
    unit: str
    log: bool
    scale: float = 1.0
    bounds: tuple[float, float] = (-math.inf, math.inf)  # in the fitted variable
    origin: str | None = None
    nonnegative: bool = False


PARAMETERS = {
    p.name: p
    for p in (
        Parameter("bending_stiffness", "N·mm²", True, bounds=(math.log(0.05), math.log(20.0))),
        Parameter("torsional_stiffness", "N·mm²", True, bounds=(math.log(0.05), math.log(20.0))),
        Parameter("weight_per_length", "N/mm", True, bounds=(math.log(0.1), math.log(10.0))),
        Parameter("radial_offset", "mm", True, bounds=(math.log(0.25), math.log(4.0))),
        Parameter("base_x", "mm", False, 10.0, (-10.0, 10.0)),
        Parameter("base_y", "mm", False, 10.0, (-10.0, 10.0)),
        Parameter("base_z", "mm", False, 10.0, (-10.0, 10.0)),
        Parameter("base_tilt_x", "rad", False, 0.1, (-3.0, 3.0)),
        Parameter("base_tilt_y", "rad", False, 0.1, (-3.0, 3.0)),
        # a turn of the robot about the vertical through its base: a tracker frame yawed about the
        # vertical (gravity stays vertical, so the two are the same); opt-in, not in DEFAULT_FIT
        Parameter("base_yaw", "rad", False, 0.1, (-math.pi / 0.1, math.pi / 0.1)),
        # the timing model (T1)–(T4), with valve times as the command: asymptotes beyond the stroke
        Parameter("inflate_asymptote", "mm", True, bounds=(math.log(0.1), math.log(10.0)), origin="max_length"),
        Parameter("inflate_tau_ms", "ms", True, bounds=(math.log(0.1), math.log(10.0))),
        Parameter("inflate_delay_ms", "ms", False, 50.0, (-math.inf, 20.0), nonnegative=True),
        Parameter("deflate_asymptote", "mm", True, bounds=(math.log(0.1), math.log(10.0)), origin="min_length"),
        Parameter("deflate_tau_ms", "ms", True, bounds=(math.log(0.1), math.log(10.0))),
        Parameter("deflate_delay_ms", "ms", False, 50.0, (-math.inf, 20.0), nonnegative=True),
    )
}
TIMING_PARAMETERS = tuple(k for k in PARAMETERS if k.startswith(("inflate_", "deflate_")))
ROBOT_PARAMETERS = tuple(k for k in PARAMETERS if k not in TIMING_PARAMETERS)
# nine: identifiable from tips under airbag bending and hung weights (base_yaw only with --params)
DEFAULT_FIT = tuple(k for k in ROBOT_PARAMETERS if k != "base_yaw")
# with valve times: the rates and asymptotes too (dead times only with --params: they need short pulses)
DEFAULT_TIMING_FIT = ("inflate_asymptote", "inflate_tau_ms", "deflate_asymptote", "deflate_tau_ms")


def default_parameters(meas: Measurements) -> tuple[str, ...]:
    """:data:`DEFAULT_FIT`, and :data:`DEFAULT_TIMING_FIT` where the commands are valve times."""
    return DEFAULT_FIT + (DEFAULT_TIMING_FIT if meas.timed else ())


LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")


def nominal_values(robot: Robot, geometry: AirbagGeometry, timing: TimingModel | None = None) -> dict[str, float]:
    """The parameters' values of a robot, airbag layout and timing model (base offsets and tilts are 0)."""
    timing = timing or TimingModel()
    return {
        **{k: getattr(timing, k) for k in TIMING_PARAMETERS},
        "bending_stiffness": robot.EI,
        "torsional_stiffness": robot.GJ,
        "weight_per_length": robot.weight_per_length,
        "radial_offset": geometry.radial_offset,
        "base_x": 0.0,
        "base_y": 0.0,
        "base_z": 0.0,
        "base_tilt_x": 0.0,
        "base_tilt_y": 0.0,
        "base_yaw": 0.0,
    }


def apply(robot: Robot, geometry: AirbagGeometry, values: dict[str, float]) -> tuple[Robot, AirbagGeometry]:
    """A robot and layout with ``values`` (names of :data:`PARAMETERS`) in place of theirs; base
    offsets are added to the base position, tilts rotate the base about its body x and y axes, the
    yaw about the vertical (−gravity)."""
    v = {**nominal_values(robot, geometry), **values}
    base = tuple(b + v[k] for b, k in zip(robot.base_position, ("base_x", "base_y", "base_z"), strict=True))
    qb = _tilted(torch.tensor(robot.base_quaternion, dtype=torch.float64), v["base_tilt_x"], v["base_tilt_y"])
    qb = _yawed(qb, v["base_yaw"], robot.gravity)
    bad = [k for k in ("bending_stiffness", "torsional_stiffness", "radial_offset") if not v[k] > 0]
    if bad or not v["weight_per_length"] >= 0:
        raise ValueError(f"calibration values must be positive, got { ({k: v[k] for k in bad}) }")
    new = dataclasses.replace(
        robot,
        bending_stiffness=float(v["bending_stiffness"]),
        torsional_stiffness=float(v["torsional_stiffness"]),
        weight_per_length=float(v["weight_per_length"]),
        base_position=base,
        base_quaternion=tuple(qb.tolist()),
    )
    return new, dataclasses.replace(geometry, radial_offset=float(v["radial_offset"]))


def apply_timing(timing: TimingModel, values: dict[str, float], source: str) -> TimingModel:
    """``timing`` with the timing values of ``values`` (names of :data:`TIMING_PARAMETERS`), marked measured."""
    new = {k: float(v) for k, v in values.items() if k in TIMING_PARAMETERS}
    return dataclasses.replace(timing, **new, measured=True, source=source, inflate_rms_mm=None, deflate_rms_mm=None)


def valve_lengths(valve_ms: Tensor, start: Tensor | None, v: dict[str, Tensor], timing: TimingModel) -> Tensor:
    """Airbag lengths (M, S, 3) mm after signed valve times (M, S, 3) ms (Eqs. T1–T2 from the start:
    ``start`` (M, S, 3) mm, or the vented airbag for t ≥ 0 and the full one for t < 0),
    differentiable in the timing values ``v`` (name → (M,) tensor)."""
    lo, hi = timing.min_length, timing.max_length
    a = start if start is not None else torch.where(valve_ms < 0, hi, lo).to(valve_ms.dtype)

    def p(k):
        return v[k][:, None, None]

    ti = torch.clamp(valve_ms - p("inflate_delay_ms"), min=0.0)
    to = torch.clamp(-valve_ms - p("deflate_delay_ms"), min=0.0)
    Ai, Ao = p("inflate_asymptote"), p("deflate_asymptote")
    up = Ai - (Ai - a) * torch.exp(-ti / p("inflate_tau_ms"))  # (T1) from a
    down = Ao + (a - Ao) * torch.exp(-to / p("deflate_tau_ms"))  # (T2) from a
    return torch.clamp(torch.where(valve_ms > 0, up, torch.where(valve_ms < 0, down, a)), lo, hi)


def _check_stroke(lengths: Tensor | None, what: str, lo: float, hi: float, ids: Sequence[str]) -> None:
    """A commanded or starting airbag length outside the stroke [lo, hi] mm is a one-line error."""
    if lengths is None:
        return
    bad = ((lengths < lo - 1e-9) | (lengths > hi + 1e-9)).flatten(1).any(1).nonzero().flatten()
    if len(bad):
        i = int(bad[0])
        got = lengths[i].flatten()
        worst = float(got[(got - (lo + hi) / 2).abs().argmax()])
        raise ValueError(f"measurement {ids[i]}: {what} {worst:g} mm is outside the airbag stroke [{lo:g}, {hi:g}] mm")


def _tilted(qb: Tensor, tx, ty) -> Tensor:
    """q_b ⊗ Exp((tx, ty, 0)) (…, 4): the base turned about its body x and y axes."""
    tx, ty = torch.as_tensor(tx, dtype=qb.dtype), torch.as_tensor(ty, dtype=qb.dtype)
    v = torch.stack(torch.broadcast_tensors(tx, ty, torch.zeros_like(tx)), -1)
    return quaternion.multiply(qb.expand(*v.shape[:-1], 4), quaternion.exp_map(v))


def _yawed(qb: Tensor, yaw, gravity) -> Tensor:
    """Exp(yaw · up) ⊗ q_b (…, 4): the base turned by ``yaw`` rad about the vertical up = −gravity."""
    up = -torch.tensor(gravity, dtype=qb.dtype)
    up = up / up.norm()
    yaw = torch.as_tensor(yaw, dtype=qb.dtype)
    q = quaternion.exp_map(yaw[..., None] * up)
    return quaternion.multiply(q, qb.expand(*q.shape[:-1], 4))


def rest_curvature(lengths: Tensor, radial_offset: Tensor, geometry: AirbagGeometry, n: int, length: float) -> Tensor:
    """ω0 (M, n, 3), 1/mm, of :func:`torchcont.actuation.geometry.rest_curvature`, differentiable
    in the lengths (M, S, 3) and a per-sample airbag offset ρ_a (M,) mm."""
    S = lengths.shape[1]
    b = n // S
    th = torch.tensor(geometry.angles, dtype=lengths.dtype, device=lengths.device)
    k = (2.0 / (3.0 * radial_offset))[:, None]
    bx = k * (lengths * torch.sin(th)).sum(-1)  # (G2)
    by = -k * (lengths * torch.cos(th)).sum(-1)
    theta = torch.stack((bx, by, torch.zeros_like(bx)), -1) / b  # per element
    angle = theta.norm(dim=-1, keepdim=True)
    half = 0.5 * angle.clamp_min(1e-300)
    scale = torch.where(angle > 1e-12, torch.sin(half) / half, 1.0 - angle * angle / 24.0)
    return (theta * scale / (length / n)).repeat_interleave(b, dim=1)


def marker_positions(positions: Tensor, s: Sequence[float], length: float) -> Tensor:
    """Points at arc lengths ``s`` (K,) mm along the backbone (B, K, 3), linear between nodes."""
    n = positions.shape[1] - 1
    out = []
    for sk in s:
        u = min(max(sk / length * n, 0.0), float(n))
        i = min(int(math.floor(u)), n - 1)
        t = u - i
        out.append((1 - t) * positions[:, i] + t * positions[:, i + 1])
    return torch.stack(out, 1)


class Model:
    """Predictions of the measured coordinates and their Jacobian for parameter values."""

    def __init__(
        self,
        robot: Robot,
        geometry: AirbagGeometry,
        meas: Measurements,
        names: Sequence[str],
        n_elements: int = 20,
        sigma: float = 1.0,
        timing: TimingModel | None = None,
    ) -> None:
        if n_elements % robot.n_sections:
            raise ValueError(f"n_elements must be a multiple of n_sections = {robot.n_sections}, got {n_elements}")
        if meas.n_sections != robot.n_sections:
            raise ValueError(f"the measurements have {meas.n_sections} sections, the robot {robot.n_sections}")
        unknown = [k for k in names if k not in PARAMETERS]
        if unknown or not names or len(set(names)) != len(names):
            raise ValueError(f"parameters must be distinct names of {sorted(PARAMETERS)}, got {list(names)}")
        timed = [k for k in names if k in TIMING_PARAMETERS]
        if timed and not meas.timed:
            raise ValueError(
                f"the timing parameters {timed} need measurements with valve times (valve_ms); commanded "
                "lengths do not depend on the timing model"
            )
        self.robot, self.geometry, self.meas, self.names = robot, geometry, meas, tuple(names)
        self.timing = timing or TimingModel()
        _check_stroke(meas.lengths, "lengths", geometry.min_length, geometry.max_length, meas.ids)
        _check_stroke(meas.start_lengths, "start_lengths", self.timing.min_length, self.timing.max_length, meas.ids)
        self.n, self.sigma = int(n_elements), float(sigma)
        self.nominal = nominal_values(robot, geometry, self.timing)
        self.origin = {k: 0.0 if p.origin is None else getattr(self.timing, p.origin) for k, p in PARAMETERS.items()}
        self.init: Solution | None = None  # warm start: the last solve
        self.solves = 0

    def values(self, x: np.ndarray) -> dict[str, float]:
        """Fitted variables → parameter values."""
        out = {}
        for k, xi in zip(self.names, x, strict=True):
            p, o = PARAMETERS[k], self.origin[k]
            out[k] = o + (self.nominal[k] - o) * math.exp(xi) if p.log else self.nominal[k] + p.scale * xi
        return out

    def variables(self, values: dict[str, float]) -> np.ndarray:
        x = []
        for k in self.names:
            p, o = PARAMETERS[k], self.origin[k]
            x.append(
                math.log((values[k] - o) / (self.nominal[k] - o)) if p.log else (values[k] - self.nominal[k]) / p.scale
            )
        return np.array(x)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the fitted variables (a ``nonnegative`` parameter stays ≥ 0)."""
        lo = [
            max(PARAMETERS[k].bounds[0], -self.nominal[k] / PARAMETERS[k].scale)
            if PARAMETERS[k].nonnegative
            else PARAMETERS[k].bounds[0]
            for k in self.names
        ]
        return np.array(lo), np.array([PARAMETERS[k].bounds[1] for k in self.names])

    def derivative(self, values: dict[str, float]) -> np.ndarray:
        """∂p/∂x (K,) at the values."""
        return np.array([values[k] - self.origin[k] if PARAMETERS[k].log else PARAMETERS[k].scale for k in self.names])

    def predict(self, x: np.ndarray, jacobian: bool = True) -> tuple[Tensor, Tensor | None, Tensor]:
        """(predicted coordinates (M, C) mm, ∂/∂x (M, C, K) or None, converged (M,) bool); C = 3(1 + markers)."""
        meas, robot, n = self.meas, self.robot, self.n
        M = len(meas)
        values = self.values(x)
        float_robot, geom = apply(robot, self.geometry, values)
        xt = torch.tensor(x, dtype=torch.float64).expand(M, len(self.names)).clone().requires_grad_(jacobian)
        v = {k: torch.full((M,), self.nominal[k], dtype=torch.float64) for k in PARAMETERS}
        for j, k in enumerate(self.names):
            p, o = PARAMETERS[k], self.origin[k]
            v[k] = o + (self.nominal[k] - o) * torch.exp(xt[:, j]) if p.log else self.nominal[k] + p.scale * xt[:, j]
        base0 = torch.tensor(robot.base_position, dtype=torch.float64)
        base = base0 + torch.stack((v["base_x"], v["base_y"], v["base_z"]), -1)
        qb = _tilted(torch.tensor(robot.base_quaternion, dtype=torch.float64), v["base_tilt_x"], v["base_tilt_y"])
        qb = _yawed(qb, v["base_yaw"], robot.gravity)
        lengths = meas.lengths if not meas.timed else valve_lengths(meas.valve_ms, meas.start_lengths, v, self.timing)
        rest = rest_curvature(lengths, v["radial_offset"], self.geometry, n, robot.length)
        init = self.init if self.init is not None and len(self.init) == M else None
        cyl = meas.cylinders()
        obstacles = () if cyl is None else cyl
        sol = equilibrium(
            float_robot,
            tip_force=meas.tip_force,
            rest_curvature=rest.detach(),
            n_elements=n,
            obstacles=obstacles,
            init=init,
        )
        self.solves += 1
        conv = sol.status == int(Status.CONVERGED)
        if bool(conv.all()):
            self.init = sol
        if jacobian:
            tensors = {
                "bending_stiffness": v["bending_stiffness"],
                "torsional_stiffness": v["torsional_stiffness"],
                "weight_per_length": v["weight_per_length"],
                "base_position": base,
                "base_quaternion": qb,
            }
            fields = {f.name: getattr(float_robot, f.name) for f in dataclasses.fields(Robot)}
            trobot = implicit.TensorRobot(**fields, tensors=tensors)
            args = {
                "robot": trobot,
                "tip_force": meas.tip_force,
                "tip_moment": None,
                "rest_curvature": rest,
                "n_elements": n,
                "obstacles": obstacles,
            }
            with torch.enable_grad():
                sol = implicit.attach("equilibrium", sol, args)
        pred = self._coordinates(sol.positions)
        if not jacobian:
            return pred.detach(), None, conv
        C = pred.shape[1]
        J = torch.zeros(M, C, len(self.names), dtype=torch.float64)
        for c in range(C):
            (g,) = torch.autograd.grad(pred[:, c].sum(), xt, retain_graph=c < C - 1)
            J[:, c] = g
        return pred.detach(), J, conv

    def _coordinates(self, positions: Tensor) -> Tensor:
        parts = [positions[:, -1]]
        if self.meas.marker_s:
            parts.append(marker_positions(positions, self.meas.marker_s, self.robot.length).flatten(1))
        return torch.cat(parts, 1)

    def measured(self) -> Tensor:
        parts = [self.meas.tip]
        if self.meas.markers is not None:
            parts.append(self.meas.markers.flatten(1))
        return torch.cat(parts, 1)


@dataclasses.dataclass
class FitResult:
    """Outcome of :func:`fit`.

    Attributes:
        robot, geometry: the calibrated robot and airbag layout.
        timing: the calibrated timing model (valve-time measurements), else the nominal one given, or None.
        values, std_errors: fitted parameter values and their standard errors (units of PARAMETERS).
        nominal: the starting values.
        correlations: (K, K) correlation matrix of the fitted parameters.
        names: the fitted parameters, in order.
        cost: final ½Σρ(r²) of the fit (r in units of σ).
        evaluations: solves of the 200-measurement batch, iterations of least_squares.
        seconds: wall-clock time of the fit.
        converged: True if least_squares met a tolerance.
        message: least_squares' message.
        at_bound: fitted parameters that ended on a bound of :data:`PARAMETERS` (their value is the
            bound's, not the data's).
        undetermined: fitted parameters the measurements do not determine (a direction of the
            Jacobian with a singular value below 1e-8 of the largest involves them): std_error inf.
    """

    robot: Robot
    geometry: AirbagGeometry
    timing: TimingModel | None
    values: dict[str, float]
    std_errors: dict[str, float]
    nominal: dict[str, float]
    correlations: np.ndarray
    names: tuple[str, ...]
    cost: float
    evaluations: int
    seconds: float
    converged: bool
    message: str
    at_bound: tuple[str, ...] = ()
    undetermined: tuple[str, ...] = ()


RANK_RTOL = 1e-8  # singular values of J below this fraction of the largest: an undetermined direction
RANK_ATOL = 1e-6  # ... or below this at all (σ per unit of the fitted variable: a doubling moves nothing)


def _rho_prime(z: np.ndarray, loss: str) -> np.ndarray:
    """ρ′(z) of least_squares' losses at z = (r / f_scale)²: the weight of each residual at the solution."""
    if loss == "linear":
        return np.ones_like(z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    return 1.0 / (1.0 + z * z)  # arctan


def _rho_second(z: np.ndarray, loss: str) -> np.ndarray:
    """ρ″(z) of least_squares' losses (see :func:`_rho_prime`)."""
    if loss == "linear":
        return np.zeros_like(z)
    if loss == "soft_l1":
        return -0.5 * (1.0 + z) ** -1.5
    if loss == "huber":
        return np.where(z <= 1.0, 0.0, -0.5 * np.maximum(z, 1.0) ** -1.5)
    if loss == "cauchy":
        return -1.0 / (1.0 + z) ** 2
    return -2.0 * z / (1.0 + z * z) ** 2  # arctan


def robust_scale(r: np.ndarray, loss: str, f_scale: float, n_parameters: int) -> float:
    """s² of an M-estimate's covariance s²·(JᵀJ)⁻¹ at residuals r (Huber 1981, §7.6): K²·Σψ²/(n − p) / mean(ψ′)²
    with ψ = ρ′(z)·r, ψ′ = ρ′(z) + 2zρ″(z), z = (r / f_scale)², K = 1 + p/n·var(ψ′)/mean(ψ′)². For the linear loss
    it is Σr²/(n − p) (docs/calibration.md)."""
    z = (r / f_scale) ** 2
    psi = _rho_prime(z, loss) * r
    dpsi = np.maximum(_rho_prime(z, loss) + 2.0 * z * _rho_second(z, loss), np.finfo(float).eps)
    n, m = r.size, float(np.mean(dpsi))
    K = 1.0 + n_parameters / n * float(np.var(dpsi)) / m**2
    return K**2 * float(np.sum(psi**2)) / (n - n_parameters) / m**2


def _covariance(J: np.ndarray, s2: float) -> tuple[np.ndarray, np.ndarray]:
    """(covariance of x (K, K) from the SVD of J (N, K) scaled by s², undetermined (K,) bool): a
    direction with a singular value below RANK_RTOL of the largest (or RANK_ATOL) has infinite variance."""
    _, S, Vt = np.linalg.svd(J, full_matrices=False)
    ok = S > max(RANK_RTOL * (S[0] if S.size else 0.0), RANK_ATOL)
    V = Vt.T
    cov = (V[:, ok] / S[ok] ** 2) @ V[:, ok].T * s2
    # a parameter with a share of an undetermined direction (normalised component ≥ 1e-6) is undetermined itself
    bad = (np.abs(V[:, ~ok]) > 1e-6).any(1) if (~ok).any() else np.zeros(J.shape[1], dtype=bool)
    return cov, bad


def fit(
    robot: Robot,
    meas: Measurements,
    parameters: Sequence[str] | None = None,
    geometry: AirbagGeometry | None = None,
    n_elements: int = 20,
    loss: str = "linear",
    sigma: float = 1.0,
    max_evaluations: int = 50,
    progress: bool = False,
    timing: TimingModel | None = None,
) -> FitResult:
    """Fit ``parameters`` of ``robot`` (its airbag layout and, with valve times, its timing model)
    to the measurements.

    Args:
        robot: the nominal robot (the start of the fit).
        meas: the measurements to fit.
        parameters: names of :data:`PARAMETERS` (default :func:`default_parameters`); timing ones
            need valve-time measurements.
        geometry: the nominal airbag layout (default :class:`AirbagGeometry`).
        timing: the nominal timing model (default :class:`TimingModel`, the placeholders).
        n_elements: elements of the model, a multiple of robot.n_sections.
        loss: least_squares' loss, one of :data:`LOSSES`; robust losses use f_scale = 2σ.
        sigma: expected measurement noise per coordinate, mm (residuals are divided by it).
        max_evaluations: largest number of model evaluations.
        progress: print one line per evaluation to stderr.

    Returns:
        :class:`FitResult`.

    Raises:
        ValueError: unknown parameter or loss, inconsistent sections, timing parameters with
            commanded lengths, fewer measured coordinates than parameters, tips that are not in mm.
    """
    from scipy.optimize import least_squares

    parameters = tuple(default_parameters(meas) if parameters is None else parameters)
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not (sigma > 0 and math.isfinite(sigma)):
        raise ValueError(f"sigma must be a positive number of mm, got {sigma!r}")
    geometry = geometry or AirbagGeometry()
    model = Model(robot, geometry, meas, parameters, n_elements, sigma, timing)
    y = model.measured()
    if y.numel() <= len(parameters):
        raise ValueError(
            f"{len(meas)} poses give {y.numel()} measured coordinates, which cannot determine "
            f"{len(parameters)} parameters: measure more poses (or fit fewer parameters)"
        )
    reach = (meas.tip - torch.tensor(robot.base_position, dtype=meas.tip.dtype)).norm(dim=-1)
    if float(reach.max()) < 0.05 * robot.length:
        raise ValueError(
            f"every measured tip is within {float(reach.max()):.3g} mm of the base, the robot is {robot.length:g} mm "
            "long: tips must be in mm (metres?) in the robot's base frame"
        )
    cache: dict[bytes, tuple] = {}
    t0 = time.perf_counter()

    def evaluate(x: np.ndarray):
        key = np.asarray(x, dtype=np.float64).tobytes()
        if key not in cache:
            cache.clear()
            pred, J, conv = model.predict(x)
            r = ((pred - y) / sigma).flatten().numpy()
            r = np.where(np.repeat(conv.numpy(), pred.shape[1]), r, 0.0)  # an unsolved pose adds nothing
            cache[key] = (r, (J / sigma).reshape(-1, len(parameters)).numpy())
            if progress:
                err = (pred - y)[:, :3].norm(dim=-1)
                vals = ", ".join(f"{k}={v:.4g}" for k, v in model.values(x).items())
                print(
                    f"calibrate: eval {model.solves:3d}  median tip error {float(err.median()):7.3f} mm  "
                    f"unsolved {int((~conv).sum())}  {vals}  ({time.perf_counter() - t0:.1f} s)",
                    file=sys.stderr,
                )
        return cache[key]

    lo, hi = model.bounds()
    # a parameter that starts on its bound (a dead time of 0 ms) stalls the trust-region reflective
    # method at the start (2 evaluations, nothing moved): it starts 0.2 of its scale inside (10 ms)
    x0 = np.where(lo == 0.0, np.minimum(0.2, 0.5 * hi), 0.0)
    res = least_squares(
        lambda x: evaluate(x)[0],
        x0,
        jac=lambda x: evaluate(x)[1],
        bounds=(lo, hi),
        loss=loss,
        f_scale=2.0,
        x_scale="jac",
        max_nfev=max_evaluations,
        method="trf",
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
    )
    values = model.values(res.x)
    r, Jx = evaluate(res.x)
    # covariance of x: s²·(JᵀJ)⁻¹ with the M-estimate's s² (robust_scale), in units of σ². With a robust loss
    # the residuals beyond 5 robust σ (1.4826 × the median |r|) are the outliers the loss set aside: they are left
    # out (a 300 mm outlier otherwise inflates every standard error several times)
    keep = np.ones(r.size, dtype=bool)
    if loss != "linear":
        spread = 1.4826 * float(np.median(np.abs(r[r != 0]))) if (r != 0).any() else 0.0
        keep = np.abs(r) <= 5.0 * spread if spread > 0 else keep
    dof = int(keep.sum()) - len(parameters)
    if dof < 1:
        raise ValueError(
            f"{int(keep.sum())} residuals are left for {len(parameters)} parameters: nothing is left to estimate "
            "their errors from (measure more poses)"
        )
    s2 = robust_scale(r[keep], loss, 2.0, len(parameters))  # f_scale = 2 as in least_squares above
    cov_x, undetermined = _covariance(Jx[keep], s2)
    dpdx = model.derivative(values)  # ∂p/∂x at the solution
    cov = cov_x * np.outer(dpdx, dpdx)
    se = np.where(undetermined, math.inf, np.sqrt(np.clip(np.diag(cov), 0, None)))
    scale = np.where((se > 0) & np.isfinite(se), se, 1.0)
    corr = np.where(undetermined[:, None] | undetermined[None, :], math.nan, cov / np.outer(scale, scale))
    on_bound = np.isclose(res.x, lo, rtol=0, atol=1e-6) | np.isclose(res.x, hi, rtol=0, atol=1e-6)
    new_robot, new_geom = apply(robot, geometry, values)
    new_timing = timing
    if meas.timed:
        source = f"fitted jointly with the robot by torchcont calibrate to {len(meas)} valve-time poses"
        new_timing = apply_timing(model.timing, values, source)
    return FitResult(
        robot=new_robot,
        geometry=new_geom,
        timing=new_timing,
        values=values,
        std_errors=dict(zip(parameters, se.tolist(), strict=True)),
        nominal={k: model.nominal[k] for k in parameters},
        correlations=corr,
        names=tuple(parameters),
        cost=float(res.cost),
        evaluations=model.solves,
        seconds=time.perf_counter() - t0,
        converged=bool(res.status > 0),
        message=str(res.message),
        at_bound=tuple(k for k, b in zip(parameters, on_bound, strict=True) if b),
        undetermined=tuple(k for k, b in zip(parameters, undetermined, strict=True) if b),
    )


def tip_errors(
    robot: Robot, geometry: AirbagGeometry, meas: Measurements, n_elements: int = 20, timing: TimingModel | None = None
) -> tuple[Tensor, Tensor]:
    """(|predicted − measured| of the tip (M,) mm, converged (M,)) for a robot, layout and timing model."""
    model = Model(robot, geometry, meas, ("bending_stiffness",), n_elements, timing=timing)
    pred, _, conv = model.predict(np.zeros(1), jacobian=False)
    return (pred[:, :3] - meas.tip).norm(dim=-1), conv
