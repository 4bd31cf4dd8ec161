"""Controllers: (plant measurement, target, obstacles) → airbag lengths.

:class:`ModelController` is the model-based one of docs/control.md: propose a start (the learned
inverse model where a checkpoint matches the robot, n and, with obstacles, the scene; else the previous
waypoint's solution; else the solver's default), refine with the inverse solver (contact included),
map the shape to airbag lengths (gravity compensated: the rest shape that sags into the solved one
under its weight, ``torchcont.actuation.airbag_lengths``; the model's contact forces are not leaned
on), and correct for the measured error by re-solving for a target shifted by it. With ``gain=0``
it is the open loop: the model alone. Any object with the :class:`LengthController` interface can
be run by :func:`torchcont.control.run_path` (a policy, e.g.).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch


@dataclasses.dataclass(frozen=True)
class Measurement:
    """What the tracker said after a move: the mean of a few fresh valid samples (outliers left out).

    Attributes:
        tip_mm: (3,) tip position, mm, world frame.
        markers_mm: (M, 3) marker positions, mm (M = 0 without markers).
        sample_ms: device time of the newest sample used, ms.
        samples: how many samples were averaged.
        rejected: samples left out as outliers (farther than ``reject_mm`` from their median).
        lengths_mm: (30,) the airbag lengths the host expects after the last move (its timing model's
            prediction for the valve times sent; the prototype does not sense them), mm; None if unknown.
    """

    tip_mm: np.ndarray
    markers_mm: np.ndarray
    sample_ms: int
    samples: int
    lengths_mm: np.ndarray | None = None
    rejected: int = 0


class ControlStop(RuntimeError):
    """The loop stopped on purpose after STOP. ``reason``: tracking, unreachable, length_limit, controller,
    driver, fault; ``valves_closed``: a STATUS after the STOP showed every valve closed (None: not asked yet)."""

    def __init__(self, reason: str, message: str, valves_closed: bool | None = None):
        super().__init__(message)
        self.reason, self.valves_closed = reason, valves_closed


class LengthController(Protocol):
    """The interface :func:`torchcont.control.run_path` drives.

    ``reset(lengths_mm)`` starts a path with the airbags at ``lengths_mm`` (30,); each call gets the
    latest :class:`Measurement` (after the previous move; the robot at rest before the first), the
    waypoint's target (3,) mm and the scene's cylinders, and returns the airbag lengths (30,) mm to
    go to. Raise :class:`ControlStop` (reason ``unreachable`` or ``length_limit``) to stop safely.
    """

    def reset(self, lengths_mm: np.ndarray) -> None: ...

    def __call__(self, measurement: Measurement, target: np.ndarray, obstacles: Sequence) -> np.ndarray: ...


@dataclasses.dataclass
class Command:
    """The last command of a :class:`ModelController`, for the log.

    Attributes:
        target_mm: the (shifted) target the inverse model was solved for, (3,) mm.
        lengths_mm: (30,) airbag lengths, mm.
        contact_force_n: total contact force of the model's solution, N.
        start: where the solve started ("learned", "previous", "default").
        compute_ms: wall time of the call, ms (start, refine, lengths).
        iterations: LM iterations of the solve.
    """

    target_mm: np.ndarray
    lengths_mm: np.ndarray
    contact_force_n: float
    start: str
    compute_ms: float
    iterations: int


REACH = 0.995  # commands are kept within this fraction of L from the base (the robot is inextensible)


class ModelController:
    """Model-based control: learned start, inverse solve with contact, gravity-compensated lengths, correction.

    The first command of a waypoint solves the inverse model for the target plus a shift s, the
    model's error as last measured; each measurement after a command for target T corrects it,
    s ← s + gain·(T − measured), and the inverse model is solved again for T + s. The shift carries on
    from waypoint to waypoint (the model's error varies slowly over the workspace), so later waypoints
    start nearer. A shifted target beyond 0.995 L keeps only its direction; one inside an obstacle
    falls back to the target itself. ``gain=0`` is the open loop (no correction, no shift).

    Re-solving was chosen over a Jacobian step of the lengths through the model's forward map by
    measurement (docs/control.md): 4.6 / 10.9 mm against 5.7 / 11.8 mm median / p95 on the benchmark.

    Args:
        robot: the controller's model of the robot (e.g. ``torchcont.envs.airbag_reach.default_robot()``
            or a calibrated one).
        n_elements: n of the inverse model.
        gain: correction gain in (0, 1] (1: the whole measured error), or 0 for the open loop.
        geometry: the airbag layout (``AirbagGeometry()`` when None).
        max_shift_mm: largest accumulated shift, mm; a larger one means the model cannot reach the target.
        config: :class:`torchcont.LMConfig` of the solves.

    Example:
        >>> from torchcont.envs.airbag_reach import default_robot
        >>> c = ModelController(default_robot())
        >>> c.reset(np.full(30, 67.5))
        >>> lengths = c(None, np.array([200.0, 0.0, -900.0]), [])
        >>> lengths.shape, bool(((lengths >= 35) & (lengths <= 100)).all())
        ((30,), True)
    """

    def __init__(
        self,
        robot,
        n_elements: int = 20,
        gain: float = 1.0,
        geometry=None,
        max_shift_mm: float = 300.0,
        config=None,
    ):
        from ..actuation.geometry import AirbagGeometry

        if isinstance(gain, bool) or not (isinstance(gain, (int, float)) and 0.0 <= gain <= 1.0):
            raise ValueError(f"gain must be in [0, 1], got {gain!r}")
        self.robot, self.n, self.gain = robot, int(n_elements), float(gain)
        self.geometry = geometry or AirbagGeometry()
        self.max_shift_mm, self.config = float(max_shift_mm), config
        self.commands: list[Command] = []
        self.reset(np.full(3 * robot.n_sections, self.geometry.neutral_length))

    def reset(self, lengths_mm) -> None:
        self.shift = np.zeros(3)
        self._target: np.ndarray | None = None
        self._solution = None
        self._scene: tuple | None = None
        self.last: Command | None = None

    def warm_up(self, target, obstacles: Sequence = ()) -> None:
        """Compile the kernels this controller runs (minutes on a cold numba cache) before a device is open.

        Per scene (without the obstacles, then with them) commands ``target`` (3,) mm as a path
        would: once from the learned or default start, once more as a correction from that solution
        (the contact finish compiles only there), each with its gravity-compensated lengths; then
        forgets it all. A first command compiled while the device waits for heartbeats would trip
        its watchdog. A target the model cannot reach is no error here (the path stops on it later).
        """
        target = np.asarray(target, dtype=float).reshape(3)
        off = Measurement(target + np.array([2.0, 0.0, 0.0]), np.zeros((0, 3)), 0, 1)
        neutral = np.full(3 * self.robot.n_sections, self.geometry.neutral_length)
        for scene in [()] + ([tuple(obstacles)] if len(obstacles) else []):
            self.reset(neutral)
            try:
                self(None, target, scene)
                self(off, target, scene)
            except ControlStop:
                pass
        self.commands.clear()
        self.reset(neutral)

    def _learned(self, obstacles) -> bool:
        """Whether ``init="learned"`` starts anywhere but the default start: a checkpoint for the robot
        and n, and with obstacles one of exactly this scene (``tc.solve`` takes the default start for a
        general network's, :func:`torchcont.warmstart.learned_solve_start`)."""
        from ..warmstart import load_cached, scene_key, scene_of

        scene = scene_key(list(obstacles)) if obstacles else None
        try:
            net = load_cached(self.robot, self.n, obstacles=len(obstacles), scene=scene)
        except ValueError:
            return False
        return not obstacles or scene_of(getattr(net, "metadata", {})) is not None

    def __call__(self, measurement: Measurement | None, target, obstacles: Sequence = ()) -> np.ndarray:
        t0 = time.perf_counter()
        target = np.asarray(target, dtype=float).reshape(3)
        obstacles = tuple(obstacles)
        if obstacles != self._scene:  # a new scene: the old solution's contacts do not apply
            self._scene, self._solution = obstacles, None
        if measurement is not None and self._target is not None and self.gain > 0:
            self.shift = self.shift + self.gain * (self._target - np.asarray(measurement.tip_mm, dtype=float))
            if np.linalg.norm(self.shift) > self.max_shift_mm:
                raise ControlStop(
                    "unreachable",
                    f"the measured error needs a target shift of {np.linalg.norm(self.shift):.0f} mm "
                    f"(> {self.max_shift_mm:.0f} mm): the model cannot bring the tip to {_fmt(target)}",
                )
        base = np.asarray(self.robot.base_position, dtype=float)
        if np.linalg.norm(target - base) > self.robot.length:
            raise ControlStop(
                "unreachable",
                f"target {_fmt(target)} is {np.linalg.norm(target - base):.0f} mm from the base, beyond the "
                f"robot's length {self.robot.length:g} mm",
            )
        self._target = target
        return self._inverse(target + self.shift, obstacles, t0)

    def _inverse(self, cmd: np.ndarray, obstacles: tuple, t0: float) -> np.ndarray:
        import torchcont as tc

        from ..actuation.geometry import airbag_lengths

        base = np.asarray(self.robot.base_position, dtype=float)
        reach = np.linalg.norm(cmd - base)
        if reach > REACH * self.robot.length:  # a shift beyond the inextensible robot's reach: only its direction
            cmd = base + (cmd - base) * (REACH * self.robot.length / reach)
        P = torch.tensor(cmd[None], dtype=torch.float64)
        if self._solution is not None:
            start, init = "previous", self._solution
        elif self._learned(obstacles):
            start, init = "learned", "learned"
        else:
            start, init = "default", "auto"
        sol = tc.solve(self.robot, P, self.n, obstacles=obstacles, init=init, config=self.config)
        if not bool(sol.converged[0]) and start != "default":  # a bad start: once more from the default
            start = "default"
            sol = tc.solve(self.robot, P, self.n, obstacles=obstacles, config=self.config)
        if int(sol.status[0]) == int(tc.Status.INFEASIBLE) and not np.array_equal(cmd, self._target):
            # the shifted target lies inside an (inflated) obstacle or out of reach: aim at the target itself
            P = torch.tensor(self._target[None], dtype=torch.float64)
            cmd, start = self._target, "default"
            sol = tc.solve(self.robot, P, self.n, obstacles=obstacles, config=self.config)
        if not bool(sol.converged[0]):
            inside = _inside(cmd, obstacles) if int(sol.status[0]) == int(tc.Status.INFEASIBLE) else None
            if inside is not None:
                k, phi = inside
                where = "inside" if phi < 0 else "within the clearance of"
                raise ControlStop(
                    "unreachable",
                    f"target {_fmt(cmd)} lies {where} cylinder {k} ({phi:+.1f} mm from its surface)",
                )
            raise ControlStop(
                "unreachable",
                f"the model finds no stable shape with its tip at {_fmt(cmd)} "
                f"(status {tc.Status(int(sol.status[0])).name})",
            )
        # gravity only: a rest shape that leans on the model's contact forces curls away where the true
        # robot meets the cylinder elsewhere (benchmark with contact: 7 of 16 paths stopped, 2 without)
        al = airbag_lengths(self.robot, sol.quaternions, self.geometry, mode="gravity_compensated")
        lengths = al.lengths[0].reshape(-1).detach().cpu().numpy().astype(float)
        if not bool(al.feasible[0]):
            k = int(np.argmax(np.maximum(self.geometry.min_length - lengths, lengths - self.geometry.max_length)))
            raise ControlStop(
                "length_limit",
                f"target {_fmt(cmd)} needs airbag {k} at {lengths[k]:.1f} mm, outside "
                f"[{self.geometry.min_length:g}, {self.geometry.max_length:g}] mm",
            )
        self._solution = sol
        return self._command(cmd, lengths, start, int(sol.iterations[0]), t0)

    def _command(self, cmd, lengths: np.ndarray, start: str, its: int, t0: float) -> np.ndarray:
        force = float(self._solution.contact_forces[0].norm(dim=-1).sum())
        self.last = Command(np.asarray(cmd), lengths, force, start, 1000.0 * (time.perf_counter() - t0), its)
        self.commands.append(self.last)
        return lengths


def _inside(point, obstacles) -> tuple[int, float] | None:
    """(index, signed surface distance mm) of the cylinder nearest ``point`` (3,) mm, or None without cylinders."""
    from ..model.obstacles import Cylinders, signed_distance

    if not obstacles:
        return None
    cyl = Cylinders.from_obstacles(list(obstacles), 1)
    phi, _ = signed_distance(cyl, torch.tensor(np.asarray(point, dtype=float)[None, None], dtype=cyl.point.dtype))
    phi = phi[0, :, 0]
    k = int(phi.argmin())
    return k, float(phi[k])


def _fmt(p) -> str:
    return "(" + ", ".join(f"{float(v):.1f}" for v in p) + ") mm"
