"""From a path of airbag lengths (or of tip targets) to a valve :class:`Schedule` (Sect. 3.1, Fig. 5).

Rules (docs/actuation.md):

1. Each path step moves every airbag from the length the schedule expects it to have to the
   step's wanted length, by one valve: inflate if longer, deflate if shorter, nothing if within
   ``tolerance_mm``. Open times come from the :class:`TimingModel` (Eqs. T3, T4), rounded down to
   whole ms so that no pulse overshoots; the expected lengths are recomputed from the rounded times.
2. An airbag never has its inflate and deflate valves open together: it gets one action per path
   step, and at most one pulse per schedule step.
3. At most ``limits.max_open_valves`` valves are open at once: the pulses of a path step are split
   into waves (schedule steps), longest first, so that pulses of similar length share a wave.
4. A move shorter than ``limits.min_pulse_ms`` is not sent; its length error stays and is carried
   into the next path step (where it adds to that step's move), and the residual of every path step
   is recorded in ``metadata["residual_mm"]``. A move longer than ``limits.max_pulse_ms`` is split
   into several pulses in successive waves.
5. Wanted lengths outside [limits.min_length_mm, limits.max_length_mm] are refused with an error
   naming the step and the airbag, unless ``clip=True`` (clipped, listed in ``metadata["clipped"]``).

Example:
    >>> import numpy as np
    >>> path = np.full((2, 10, 3), 67.5)
    >>> path[1, 0] = (60.0, 71.25, 71.25)
    >>> s = build_schedule(path)
    >>> [(p.airbag, p.action) for p in s.steps[0].pulses]
    [(0, 'deflate'), (1, 'inflate'), (2, 'inflate')]
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch

from ..model.robot import Robot
from ..solver.api import solve
from ..solver.result import Solution
from ..solver.status import Status
from .geometry import AirbagGeometry, AirbagLengths, LengthMode, airbag_lengths
from .schedule import Pulse, Schedule, ScheduleLimits, Step
from .timing import DEFLATE, HOLD, INFLATE, TimingModel

__all__ = ["build_schedule", "schedule_for_targets"]


def _path_array(path: Any) -> np.ndarray:
    if isinstance(path, AirbagLengths):
        path = path.flat()
    if isinstance(path, (list, tuple)) and path and all(isinstance(p, AirbagLengths) for p in path):
        path = torch.cat([p.flat() for p in path])
    if isinstance(path, torch.Tensor):
        path = path.detach().cpu().numpy()
    try:
        x = np.asarray(path, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            "path must be an array of airbag lengths (S+1, n_sections, 3) or (S+1, n_airbags), mm"
        ) from None
    if x.ndim == 3 and x.shape[-1] == 3:
        x = x.reshape(x.shape[0], -1)
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"path must have shape (S+1, n_sections, 3) or (S+1, n_airbags), got {np.shape(path)}")
    if not np.isfinite(x).all():
        raise ValueError("path contains NaN or inf lengths")
    return x


def _name(k: int) -> str:
    return f"airbag {k} (section {k // 3}, airbag {k % 3})"


def build_schedule(
    path: Any,
    timing: TimingModel | None = None,
    limits: ScheduleLimits | None = None,
    *,
    clip: bool = False,
    settle_ms: int = 200,
    tolerance_mm: float = 0.05,
    metadata: dict | None = None,
) -> Schedule:
    """Valve schedule that takes the airbags along a path of lengths.

    Args:
        path: airbag lengths (S+1, n_sections, 3) or (S+1, n_airbags), mm (array, tensor, an
            :class:`AirbagLengths` or a list of them); row 0 is where the airbags are now
            (``Schedule.initial_lengths_mm``), rows 1..S the wanted lengths after each path step.
        timing: :class:`TimingModel` (placeholder defaults when None).
        limits: :class:`ScheduleLimits` (defaults when None). Its length range must lie inside the
            timing model's stroke.
        clip: clip wanted lengths to the limits instead of refusing them.
        settle_ms: wait after the last wave of every path step, ms.
        tolerance_mm: moves of at most this size are not made (and not counted as dropped).
        metadata: extra JSON-serialisable entries for ``Schedule.metadata``.

    Returns:
        :class:`Schedule` with ``Step.lengths_mm`` the lengths the timing model expects after each
        step, and metadata: ``timing`` (parameters), ``planner`` (options), ``path_step_end``
        (index of the last schedule step of each path step), ``residual_mm`` (S × n_airbags:
        wanted − expected after each path step), ``dropped_moves`` (per path step: moves shorter
        than the minimum pulse, carried on), ``clipped`` ([path step, airbag, wanted mm] triples).

    Raises:
        ValueError: malformed path, a wanted length outside the limits (names path step and airbag)
            with ``clip=False``, inconsistent limits and timing.

    Example:
        >>> import numpy as np
        >>> path = np.full((3, 10, 3), 67.5)
        >>> path[1:, 2] = (75.0, 63.75, 63.75)
        >>> s = build_schedule(path)
        >>> len(s.steps), s.metadata["path_step_end"]
        (2, [0, 1])
    """
    timing = timing or TimingModel()
    limits = limits or ScheduleLimits()
    if not isinstance(timing, TimingModel):
        raise TypeError(f"timing must be a TimingModel, got {type(timing).__name__}")
    if not isinstance(limits, ScheduleLimits):
        raise TypeError(f"limits must be ScheduleLimits, got {type(limits).__name__}")
    if limits.min_length_mm < timing.min_length - 1e-9 or limits.max_length_mm > timing.max_length + 1e-9:
        raise ValueError(
            f"limits [{limits.min_length_mm}, {limits.max_length_mm}] mm lie outside the timing model's stroke "
            f"[{timing.min_length}, {timing.max_length}] mm"
        )
    if isinstance(settle_ms, bool) or not isinstance(settle_ms, int) or settle_ms < 0:
        raise ValueError(f"settle_ms must be an integer ≥ 0, got {settle_ms!r}")
    if not (math.isfinite(tolerance_mm) and tolerance_mm >= 0):
        raise ValueError(f"tolerance_mm must be a finite number ≥ 0, got {tolerance_mm!r}")
    x = _path_array(path)
    lo, hi = limits.min_length_mm, limits.max_length_mm
    clipped: list[list[float]] = []
    for s in range(x.shape[0]):
        bad = np.flatnonzero((x[s] < lo - 1e-9) | (x[s] > hi + 1e-9))
        if bad.size and not clip:
            k = int(bad[0])
            where = "the initial lengths (path row 0)" if s == 0 else f"path step {s}"
            raise ValueError(
                f"{where}: {_name(k)} needs {x[s, k]:.2f} mm, outside [{lo}, {hi}] mm "
                f"({bad.size} airbag(s) out of range; pass clip=True to clip)"
            )
        clipped += [[s, int(k), float(x[s, k])] for k in bad]
    x = np.clip(x, lo, hi)
    n_airbags = x.shape[1]
    current = x[0].copy()
    steps: list[Step] = []
    path_step_end: list[int] = []
    residual: list[list[float]] = []
    dropped: list[int] = []
    for s in range(1, x.shape[0]):
        want = x[s]
        move = timing.time_to(current, want, tolerance_mm)
        # per airbag: the list of pulse durations (ms, whole) that get it to its length
        queues: dict[int, list[tuple[str, int]]] = {}
        n_dropped = 0
        for k in np.flatnonzero(move.action != HOLD):
            k = int(k)
            action = "inflate" if move.action[k] == INFLATE else "deflate"
            sign = INFLATE if action == "inflate" else DEFLATE
            total = float(move.open_ms[k])
            if math.floor(total) < limits.min_pulse_ms:
                n_dropped += 1  # too short to send: the error stays and is carried on
                continue
            pulses, at = [], float(current[k])
            while True:  # split long moves; every piece is re-timed from where the last one ends
                t = float(timing.time_to(at, want[k], 0.0).open_ms)
                t = min(math.floor(t), limits.max_pulse_ms)
                if t < limits.min_pulse_ms:
                    break
                pulses.append((action, t))
                at = float(timing.length_after(at, sign, t))
                if abs(want[k] - at) <= tolerance_mm or len(pulses) > 1000:
                    break
            queues[k] = pulses
        n_rounds = max((len(v) for v in queues.values()), default=0)
        first_of_step = len(steps)
        for r in range(n_rounds):
            items = sorted(
                ((k, v[r]) for k, v in queues.items() if r < len(v)), key=lambda kv: (-kv[1][1], kv[0])
            )  # longest first: similar pulses share a wave
            for w in range(0, len(items), limits.max_open_valves):
                wave = sorted(items[w : w + limits.max_open_valves])
                for k, (action, t) in wave:
                    current[k] = float(timing.length_after(current[k], INFLATE if action == "inflate" else DEFLATE, t))
                current = np.clip(current, lo, hi)
                steps.append(
                    Step(
                        pulses=tuple(Pulse(k, action, int(t)) for k, (action, t) in wave),
                        lengths_mm=tuple(float(v) for v in current),
                    )
                )
        if len(steps) == first_of_step:  # nothing to move: a wait, so that the path step is visible
            steps.append(Step(pulses=(), lengths_mm=tuple(float(v) for v in current)))
        last = steps[-1]
        steps[-1] = dataclasses.replace(last, settle_ms=settle_ms)
        path_step_end.append(len(steps) - 1)
        residual.append([float(v) for v in want - current])
        dropped.append(n_dropped)
    meta = {
        "timing": timing.to_dict(),
        "planner": {"tolerance_mm": tolerance_mm, "settle_ms": settle_ms, "clip": clip},
        "path_step_end": path_step_end,
        "residual_mm": residual,
        "dropped_moves": dropped,
        "clipped": clipped,
        "wanted_lengths_mm": x.tolist(),
    }
    meta.update(metadata or {})
    return Schedule(
        n_airbags=n_airbags,
        steps=tuple(steps),
        initial_lengths_mm=tuple(float(v) for v in x[0]),
        limits=limits,
        metadata=meta,
    )


def schedule_for_targets(
    robot: Robot,
    targets: Any,
    geometry: AirbagGeometry | None = None,
    timing: TimingModel | None = None,
    limits: ScheduleLimits | None = None,
    *,
    mode: LengthMode | str = LengthMode.GEOMETRIC,
    n_elements: int = 20,
    initial_lengths: Any = None,
    clip: bool = False,
    settle_ms: int = 200,
    allow_unconverged: bool = False,
) -> Schedule:
    """Solve a path of tip targets, map every configuration to airbag lengths and schedule the valves.

    Each target is solved with :func:`~torchcont.solve` warm-started from the previous target's
    solution (the robot moves continuously along the path; the first target starts from the
    default initial guess, and a warm start that does not converge is retried from it).

    Args:
        robot: the robot.
        targets: (S, 3) tip targets in path order, mm.
        geometry, timing, limits: airbag layout, timing model, schedule limits (defaults if None).
        mode: length mode of :func:`~torchcont.actuation.geometry.airbag_lengths`.
        n_elements: n, a multiple of robot.n_sections.
        initial_lengths: (n_sections, 3) or (n_airbags,) lengths the airbags have now, mm; default
            all ``geometry.neutral_length`` (straight sections).
        clip: clip infeasible lengths (and say so in the metadata) instead of refusing them.
        settle_ms: wait after every path step, ms.
        allow_unconverged: build the schedule even if a solve did not converge (refused by default).

    Returns:
        :class:`Schedule`; metadata adds ``robot``, ``targets_mm``, ``geometry``, ``mode``,
        ``n_elements``, ``solver_status`` and ``tip_error_mm`` per target, ``torchcont`` (version)
        and ``clipped_by_geometry`` ([path step, airbag, unclipped mm] for ``clip=True``).

    Raises:
        ValueError: malformed targets, a solve that did not converge (unless allowed), an airbag
            outside the stroke (names the target and airbag) unless ``clip=True``.

    Example:
        >>> import torchcont as tc
        >>> s = schedule_for_targets(tc.Robot.paper(), [[300.0, 0.0, -800.0], [250.0, 100.0, -800.0]])
        >>> len(s.metadata["path_step_end"]), s.metadata["solver_status"]
        (2, ['converged', 'converged'])
    """
    from .. import __version__

    g = geometry or AirbagGeometry()
    P = targets if isinstance(targets, torch.Tensor) else torch.as_tensor(np.asarray(targets, dtype=float))
    if P.ndim == 1 and P.shape[0] == 3:
        P = P[None]
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 1:
        raise ValueError(f"targets must have shape (S, 3), got {tuple(P.shape)}")
    if not torch.isfinite(P).all():
        raise ValueError("targets contain NaN or inf")
    sols: list[Solution] = []
    prev: Solution | None = None
    for s in range(P.shape[0]):
        sol = solve(robot, P[s : s + 1], n_elements=n_elements, init=prev)
        if prev is not None and not bool(sol.converged[0]):
            sol = solve(robot, P[s : s + 1], n_elements=n_elements)
        if not bool(sol.converged[0]) and not allow_unconverged:
            st = Status(int(sol.status[0])).name.lower()
            raise ValueError(f"target {s} {tuple(round(v, 2) for v in P[s].tolist())} mm: the solver ended {st}")
        sols.append(sol)
        prev = sol if bool(sol.converged[0]) else prev
    sol = Solution.cat(sols)
    al = airbag_lengths(robot, sol, g, mode, clip)
    if not clip and not bool(al.feasible.all()):
        s = int(torch.nonzero(~al.feasible)[0, 0])
        i, j = (int(v) for v in torch.nonzero(~al.feasible_mask[s])[0])
        raise ValueError(
            f"target {s} {tuple(round(v, 2) for v in P[s].tolist())} mm: airbag {3 * i + j} (section {i}, airbag {j}) "
            f"needs {float(al.raw_lengths[s, i, j]):.2f} mm, outside [{g.min_length}, {g.max_length}] mm "
            f"({int((~al.feasible).sum())} of {len(al.feasible)} targets infeasible; pass clip=True to clip)"
        )
    n_airbags = 3 * robot.n_sections
    if initial_lengths is None:
        start = np.full(n_airbags, g.neutral_length)
    else:
        start = np.asarray(initial_lengths, dtype=float).reshape(-1)
        if start.shape != (n_airbags,):
            raise ValueError(
                f"initial_lengths must have {n_airbags} values ((n_sections, 3) or flat), "
                f"got shape {np.shape(initial_lengths)}"
            )
    path = np.concatenate([start[None], al.flat().detach().cpu().numpy()])
    meta = {
        "torchcont": __version__,
        "robot": robot.to_dict(),
        "targets_mm": P.tolist(),
        "geometry": g.to_dict(),
        "mode": al.mode.value,
        "n_elements": n_elements,
        "solver_status": [Status(int(v)).name.lower() for v in sol.status],
        "tip_error_mm": [float(v) for v in sol.tip_error],
        # [path step, airbag, unclipped length mm] of lengths that clip=True clipped in the mapping
        "clipped_by_geometry": [
            [int(b) + 1, 3 * int(i) + int(j), float(al.raw_lengths[b, i, j])]
            for b, i, j in torch.nonzero(al.lengths != al.raw_lengths).tolist()
        ],
    }
    return build_schedule(path, timing, limits, clip=clip, settle_ms=settle_ms, metadata=meta)
