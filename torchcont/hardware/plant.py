"""A simulated plant that is not the model: airbags, a "true" robot and a tip tracker behind the simulator.

The simulated lower computer (:class:`~torchcont.hardware.simulator.SimulatedDevice`) moves its airbags
with :class:`PlantAirbags`: the placeholder pneumatics of :class:`~torchcont.hardware.pneumatics.AirbagModel`
with a time constant and asymptotes of their own per airbag (fixed at power-on) and a random error
per valve opening, so the lengths reached differ from what the host's timing model plans. Those
lengths set the rest curvature (:func:`torchcont.actuation.rest_curvature`) of a **true robot** whose
stiffness and weight differ from the controller's model by a :class:`Mismatch`; its forward equilibrium
under gravity and the obstacles (:func:`torchcont.equilibrium`, contact included) is the shape, and a
:class:`SimulatedTracker` reports the tip (and optionally marker nodes) with noise, latency and
dropouts over the TRACKER message (docs/protocol.md §4). The simulator's link and device faults
(:class:`~torchcont.hardware.faults.Faults`) still apply. :func:`simulated_plant` builds the whole.

Example:
    >>> import torchcont as tc
    >>> from torchcont.envs.airbag_reach import default_robot
    >>> from torchcont.hardware.driver import Device
    >>> with simulated_plant(default_robot(), time_scale=100) as sim, Device(sim.url) as dev:
    ...     r = dev.tracker()
    >>> r.valid, abs(r.tip_mm[2] + 1000.0) < 10.0  # straight down, 1 mm noise
    (True, True)
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
from collections.abc import Sequence

import numpy as np
import torch

from . import protocol as P
from .faults import Faults
from .firmware import DeviceConfig
from .pneumatics import AirbagModel
from .simulator import SimulatedDevice


# -- the true robot -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Mismatch:
    """How the plant's true robot differs from the controller's model, as relative errors.

    Attributes:
        stiffness: true EI and GJ = model's × (1 + stiffness). Default −0.2: 20 % softer.
        weight: true weight per length = model's × (1 + weight). Default +0.1: 10 % heavier.

    Both defaults make the true robot sag more than the model predicts (the benchmark's case).

    Example:
        >>> import torchcont as tc
        >>> r = Mismatch().apply(tc.Robot.paper())
        >>> round(r.EI / tc.Robot.paper().EI, 3), round(r.weight_per_length / tc.Robot.paper().weight_per_length, 3)
        (0.8, 1.1)
    """

    stiffness: float = -0.2
    weight: float = 0.1

    def __post_init__(self) -> None:
        for name in ("stiffness", "weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > -1.0):
                raise ValueError(f"Mismatch.{name} must be a finite relative error > -1, got {v!r}")

    def apply(self, robot):
        """The true robot: ``robot`` with its stiffnesses and weight scaled."""
        return dataclasses.replace(
            robot,
            bending_stiffness=robot.EI * (1.0 + self.stiffness),
            torsional_stiffness=robot.GJ * (1.0 + self.stiffness),
            weight_per_length=robot.weight_per_length * (1.0 + self.weight),
        )


class RobotPlant:
    """The true robot's shape for airbag lengths: rest curvature (Eq. G2), forward equilibrium with contact.

    The robot moves continuously, so it stays on its branch around an obstacle: each solve starts
    from the previous shape, and lengths more than ``step_mm`` from the last solved ones are reached
    through intermediate lengths (a straight line, at most ``step_mm`` per airbag and solve). Answers
    are cached per lengths. Thread-safe.

    Args:
        robot: the true robot (e.g. ``Mismatch().apply(model)``).
        obstacles: cylinders (as :func:`torchcont.equilibrium` takes them).
        n_elements: n, a multiple of ``robot.n_sections``.
        geometry: the airbag layout (:class:`torchcont.actuation.AirbagGeometry`; default when None).
        step_mm: largest length change of an airbag between two solves, mm.
    """

    def __init__(self, robot, obstacles: Sequence = (), n_elements: int = 20, geometry=None, step_mm: float = 2.0):
        from ..actuation.geometry import AirbagGeometry

        self.robot, self.obstacles, self.n = robot, tuple(obstacles), int(n_elements)
        self.geometry = geometry or AirbagGeometry()
        self._last = None
        self._last_lengths: np.ndarray | None = None
        self.step_mm = float(step_mm)
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()
        self.solves = 0
        self.failures = 0  # forward solves that did not converge (the tracker reports them invalid)

    def shape(self, lengths_mm: Sequence[float]):
        """The true :class:`~torchcont.Solution` (one sample) for 3·n_sections airbag lengths, mm.

        Raises:
            ValueError: a wrong number of lengths.
        """
        import torchcont as tc

        from ..actuation.geometry import rest_curvature

        k = 3 * self.robot.n_sections
        if len(lengths_mm) != k:
            raise ValueError(f"the plant needs {k} airbag lengths, got {len(lengths_mm)}")
        key = tuple(round(float(x), 6) for x in lengths_mm)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            goal = np.asarray(key)
            path = [goal]
            if self._last_lengths is not None:  # through intermediate lengths, as the robot moves
                steps = max(1, int(np.ceil(np.abs(goal - self._last_lengths).max() / self.step_mm)))
                path = [self._last_lengths + (goal - self._last_lengths) * (j / steps) for j in range(1, steps + 1)]
            for x in path:
                w0 = rest_curvature(self.robot, torch.tensor(x[None], dtype=torch.float64), self.n, self.geometry)
                sol = tc.equilibrium(
                    self.robot, rest_curvature=w0, n_elements=self.n, obstacles=self.obstacles, init=self._last
                )
                self.solves += 1
                if not bool(sol.converged[0]):
                    self.failures += 1
                    break
                self._last, self._last_lengths = sol, x
            self._cache[key] = sol
            while len(self._cache) > 64:
                self._cache.popitem(last=False)
            return sol

    def tip(self, lengths_mm: Sequence[float]) -> np.ndarray:
        """True tip (3,), mm; NaN where the forward solve did not converge."""
        sol = self.shape(lengths_mm)
        if not bool(sol.converged[0]):
            return np.full(3, np.nan)
        return sol.tip[0].detach().cpu().numpy().astype(float)


# -- airbags --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AirbagScatter:
    """How the plant's airbags differ from the timing model (seeded normal draws).

    Attributes:
        tau: σ of each airbag's relative time-constant error, fixed at power-on (default 5 %).
        asymptote_mm: σ of each airbag's asymptote error, fixed at power-on, mm (default 1 mm).
        per_opening: σ of the relative time-constant error of each valve opening (default 1 %).
        seed: seed of the draws.
    """

    tau: float = 0.05
    asymptote_mm: float = 1.0
    per_opening: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("tau", "asymptote_mm", "per_opening"):
            v = getattr(self, name)
            if not (
                isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < (5.0 if name == "asymptote_mm" else 0.5)
            ):
                raise ValueError(
                    f"AirbagScatter.{name} must be in [0, {5.0 if name == 'asymptote_mm' else 0.5}), got {v!r}"
                )


class PlantAirbags:
    """The plant's pneumatics: :class:`AirbagModel` curves with per-airbag parameters and per-opening noise.

    The firmware asks :meth:`opening` for a token when a valve opens and computes the length from that
    opening on with it, so a pulse is one smooth exponential whatever the simulator's tick.

    Args:
        base: the nominal curves (default: the placeholders, the same as the host's ``TimingModel()``).
        n_airbags: airbags.
        scatter: :class:`AirbagScatter`.
    """

    def __init__(self, base: AirbagModel | None = None, n_airbags: int = 30, scatter: AirbagScatter | None = None):
        self.base = base or AirbagModel()
        self.scatter = scatter or AirbagScatter()
        self.min_mm, self.max_mm = self.base.min_mm, self.base.max_mm
        rng = np.random.default_rng(self.scatter.seed)
        s = self.scatter
        self._tau = np.exp(s.tau * rng.standard_normal((n_airbags, 2)))  # × τ_in, τ_out
        self._asym = s.asymptote_mm * rng.standard_normal((n_airbags, 2))  # + A_in, A_out, mm
        self._rng = np.random.default_rng([self.scatter.seed, 1])

    def opening(self, airbag: int) -> float:
        """A new valve opening of ``airbag``: its time-constant factor."""
        return float(np.exp(self.scatter.per_opening * self._rng.standard_normal()))

    def length_after(
        self, length_mm: float, action: str, ms: float, airbag: int = 0, token: float | None = None
    ) -> float:
        """Length after ``ms`` of ``action`` from ``length_mm`` for ``airbag`` and opening ``token``, mm."""
        b = self.base
        f = 1.0 if token is None else token
        j = 0 if action == "inflate" else 1
        if action not in ("inflate", "deflate"):
            raise ValueError(f"action must be 'inflate' or 'deflate', got {action!r}")
        tau = (b.tau_inflate_ms if j == 0 else b.tau_deflate_ms) * self._tau[airbag, j] * f
        if j == 0:
            a = b.asymptote_inflate_mm + self._asym[airbag, 0]
            return min(b.max_mm, a - (a - length_mm) * math.exp(-ms / tau))
        a = b.asymptote_deflate_mm + self._asym[airbag, 1]
        return max(b.min_mm, a + (length_mm - a) * math.exp(-ms / tau))


# -- tracker --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """The simulated tracker (an optical or electromagnetic tip tracker).

    Attributes:
        noise_mm: σ of the Gaussian noise per axis, mm (default 1 mm).
        latency_ms: age of the newest sample when it is read, device ms (default 20 ms).
        period_ms: one sample every this many device ms (default 10 ms: 100 Hz); reads within one
            period get the same sample.
        dropout: probability that a sample is invalid (the tracker lost the tip).
        markers: backbone node indices (0 = base … n = tip) also reported when asked (TRACKER flag bit 0).
        seed: seed of the noise and the dropouts (each sample is drawn from the seed and its index).
    """

    noise_mm: float = 1.0
    latency_ms: float = 20.0
    period_ms: float = 10.0
    dropout: float = 0.0
    markers: tuple[int, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        def ok(v, lo):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= lo

        if not ok(self.noise_mm, 0.0):
            raise ValueError(f"TrackerConfig.noise_mm must be a finite number ≥ 0 mm, got {self.noise_mm!r}")
        if not ok(self.latency_ms, 0.0):
            raise ValueError(f"TrackerConfig.latency_ms must be a finite number ≥ 0 ms, got {self.latency_ms!r}")
        if not (ok(self.period_ms, 0.0) and self.period_ms > 0):
            raise ValueError(f"TrackerConfig.period_ms must be a finite number > 0 ms, got {self.period_ms!r}")
        if not (ok(self.dropout, 0.0) and self.dropout <= 1.0):
            raise ValueError(f"TrackerConfig.dropout must be in [0, 1], got {self.dropout!r}")
        if len(self.markers) > P.MAX_MARKERS:
            raise ValueError(f"at most {P.MAX_MARKERS} markers fit a TRACKER_REPLY, got {len(self.markers)}")


class SimulatedTracker:
    """Answers TRACKER for the firmware: the true shape of the lengths ``latency_ms`` ago, with noise.

    Args:
        plant: the :class:`RobotPlant`.
        config: :class:`TrackerConfig`.

    Raises:
        ValueError: a marker index outside 0 … n.
    """

    def __init__(self, plant: RobotPlant, config: TrackerConfig | None = None):
        self.plant, self.config = plant, config or TrackerConfig()
        bad = [m for m in self.config.markers if not 0 <= m <= plant.n]
        if bad:
            raise ValueError(f"marker nodes must be in [0, {plant.n}], got {bad}")
        self.samples = 0  # TRACKER requests answered
        self.dropouts = 0

    def sample(self, firmware, now_ms: float, markers: bool = False) -> P.TrackerReply:
        """The TRACKER_REPLY at device time ``now_ms`` (physics ms of ``firmware``)."""
        c = self.config
        index = max(0, math.floor((now_ms - c.latency_ms) / c.period_ms))
        t = index * c.period_ms
        rng = np.random.default_rng([c.seed, index])
        drop = rng.random() < c.dropout
        noise = c.noise_mm * rng.standard_normal((1 + len(c.markers), 3))
        self.samples += 1
        sol = None if drop else self.plant.shape(firmware.lengths_at(t))
        boot = firmware.boot_counter
        stamp, now = int(t) & P.U32_MAX, int(now_ms) & P.U32_MAX
        if sol is None or not bool(sol.converged[0]):
            self.dropouts += 1
            return P.TrackerReply(0, boot, stamp, now, (0.0, 0.0, 0.0), ())
        pos = sol.positions[0].detach().cpu().numpy()
        tip = tuple(float(v) for v in pos[-1] + noise[0])
        marks = (
            tuple(tuple(float(v) for v in pos[m] + noise[1 + k]) for k, m in enumerate(c.markers)) if markers else ()
        )
        return P.TrackerReply(P.TRACKER_VALID, boot, stamp, now, tip, marks)


# -- the whole plant --------------------------------------------------------------------------------
class SimulatedPlant(SimulatedDevice):
    """A :class:`SimulatedDevice` whose airbags drive a true robot watched by a tracker (see the module).

    Attributes:
        plant: the :class:`RobotPlant` (``plant.robot`` is the true robot).
        tracker: the :class:`SimulatedTracker`.
    """

    def __init__(self, plant: RobotPlant, tracker: SimulatedTracker, **kw):
        super().__init__(tracker=tracker, **kw)
        self.plant, self.tracker = plant, tracker

    def true_lengths(self) -> tuple[float, ...]:
        """The airbag lengths now, mm (what the host cannot see without length sensors)."""
        with self.lock:
            return tuple(self.firmware.lengths)

    def true_tip(self) -> np.ndarray:
        """The true tip now (3,), mm, without tracker noise (NaN where the forward solve failed)."""
        return self.plant.tip(self.true_lengths())


def simulated_plant(
    model,
    obstacles: Sequence = (),
    mismatch: Mismatch | None = None,
    tracker: TrackerConfig | None = None,
    airbags: AirbagScatter | None = None,
    n_elements: int = 20,
    time_scale: float = 1.0,
    faults: Faults | None = None,
    config: DeviceConfig | None = None,
    port: int = 0,
) -> SimulatedPlant:
    """A simulated device with a plant that is not ``model``: the lab setup of docs/control.md.

    Args:
        model: the controller's robot; the true robot is ``mismatch.apply(model)``.
        obstacles: cylinders of the scene (the true robot touches them).
        mismatch: :class:`Mismatch` (default: 20 % softer, 10 % heavier).
        tracker: :class:`TrackerConfig` (default: 1 mm noise, 20 ms latency, 100 Hz, no dropouts).
        airbags: :class:`AirbagScatter` (default: 5 % τ, 1 mm asymptotes per airbag, 1 % per opening).
        n_elements: n of the true robot's forward model.
        time_scale: the pneumatics run this many times faster than the wall clock (the tracker's
            latency and period are device time, so they scale too).
        faults: the simulator's link and device faults.
        config: the device's :class:`DeviceConfig` (default: the prototype's limits, airbags powered on
            at the neutral 67.5 mm, **no length sensing**: the host knows the airbags only through the
            tracker, as on the prototype).
        port: TCP port (0: any free one).

    Returns:
        a started-on-``with`` :class:`SimulatedPlant` (``url`` for :class:`~torchcont.hardware.driver.Device`).
    """
    mismatch = mismatch or Mismatch()
    true = mismatch.apply(model)
    plant = RobotPlant(true, obstacles, n_elements)
    n_airbags = 3 * model.n_sections
    if config is None:
        neutral = plant.geometry.neutral_length
        config = DeviceConfig(n_airbags=n_airbags, initial_lengths_mm=(neutral,) * n_airbags, sense_lengths=False)
    pneumatics = PlantAirbags(n_airbags=config.n_airbags, scatter=airbags)
    # the first solve of a process dispatches the compiled kernels (≈ 1 s): not inside the serving
    # thread, where it would hold the firmware past its watchdog
    lo = getattr(pneumatics, "min_mm", 35.0)
    plant.shape(config.initial_lengths_mm or (lo,) * config.n_airbags)
    return SimulatedPlant(
        plant,
        SimulatedTracker(plant, tracker),
        port=port,
        config=config,
        airbag_model=pneumatics,
        time_scale=time_scale,
        faults=faults,
    )
