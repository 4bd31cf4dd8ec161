"""The simulated airbags' pneumatics: :class:`AirbagModel` and a small planner, :func:`plan_lengths`.

An open inflate valve drives the airbag length ℓ towards an asymptote above 100 mm, an open deflate
valve towards one below 35 mm, both as saturating exponentials, clamped to the stroke [35, 100] mm
(the shape of the paper's Fig. 5; the paper gives no numbers, so the defaults are placeholders, the
same as ``torchcont.actuation.TimingModel()``). Used by :class:`~torchcont.hardware.firmware.Firmware`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence


@dataclasses.dataclass(frozen=True)
class AirbagModel:
    """Airbag length under an open valve: saturating exponentials clamped to the stroke (Fig. 5 shape).

    Inflating for t ms: ℓ(t) = min(max_mm, A⁺ − (A⁺ − ℓ₀)·exp(−t/τ⁺)); deflating:
    ℓ(t) = max(min_mm, A⁻ + (ℓ₀ − A⁻)·exp(−t/τ⁻)). The asymptotes A⁺ > max_mm and A⁻ < min_mm make
    both ends of the stroke reachable in finite time. Defaults are placeholders (no data in the paper):
    35 → 100 mm takes ≈ 3.0 s of inflation, 100 → 35 mm ≈ 2.0 s of deflation.

    Attributes:
        tau_inflate_ms, tau_deflate_ms: time constants τ⁺, τ⁻, ms.
        asymptote_inflate_mm, asymptote_deflate_mm: A⁺, A⁻, mm.
        min_mm, max_mm: stroke, mm.

    Example:
        >>> m = AirbagModel()
        >>> round(m.length_after(50.0, "inflate", 500), 3), m.length_after(50.0, "deflate", 10_000)
        (67.008, 35.0)
        >>> m.time_to(50.0, 67.008)[0], round(m.time_to(50.0, 67.008)[1])
        ('inflate', 500)
    """

    tau_inflate_ms: float = 1500.0
    tau_deflate_ms: float = 1000.0
    asymptote_inflate_mm: float = 110.0
    asymptote_deflate_mm: float = 25.0
    min_mm: float = 35.0
    max_mm: float = 100.0

    def __post_init__(self) -> None:
        if not (self.tau_inflate_ms > 0 and self.tau_deflate_ms > 0):
            raise ValueError(f"time constants must be > 0 ms, got {self.tau_inflate_ms}, {self.tau_deflate_ms}")
        if not self.asymptote_deflate_mm < self.min_mm < self.max_mm < self.asymptote_inflate_mm:
            raise ValueError(
                "need asymptote_deflate_mm < min_mm < max_mm < asymptote_inflate_mm, got "
                f"{self.asymptote_deflate_mm}, {self.min_mm}, {self.max_mm}, {self.asymptote_inflate_mm}"
            )

    def length_after(self, length_mm: float, action: str, ms: float) -> float:
        """Length after ``ms`` of ``action`` ("inflate" or "deflate") starting from ``length_mm``, mm."""
        if ms < 0:
            raise ValueError(f"ms must be ≥ 0, got {ms}")
        if action == "inflate":
            a = self.asymptote_inflate_mm
            return min(self.max_mm, a - (a - length_mm) * math.exp(-ms / self.tau_inflate_ms))
        if action == "deflate":
            a = self.asymptote_deflate_mm
            return max(self.min_mm, a + (length_mm - a) * math.exp(-ms / self.tau_deflate_ms))
        raise ValueError(f"action must be 'inflate' or 'deflate', got {action!r}")

    def time_to(self, start_mm: float, end_mm: float) -> tuple[str, float]:
        """The valve and open time (ms, not rounded) that take an airbag from ``start_mm`` to ``end_mm``."""
        for x in (start_mm, end_mm):
            if not self.min_mm <= x <= self.max_mm:
                raise ValueError(f"length {x} mm is outside [{self.min_mm}, {self.max_mm}] mm")
        if end_mm >= start_mm:
            a = self.asymptote_inflate_mm
            return "inflate", self.tau_inflate_ms * math.log((a - start_mm) / (a - end_mm))
        a = self.asymptote_deflate_mm
        return "deflate", self.tau_deflate_ms * math.log((start_mm - a) / (end_mm - a))


def plan_lengths(
    model, start_mm: Sequence[float], targets_mm: Sequence[Sequence[float]], limits=None, settle_ms: int = 0
):
    """A :class:`torchcont.actuation.Schedule` that drives the airbags through ``targets_mm`` with ``model``.

    ``model`` is an :class:`AirbagModel` (``time_to(a, b) -> (action, ms)``, ``length_after``).

    A small planner for the simulator and its tests (the real one is ``torchcont.actuation.planning``):
    each target is reached by steps of at most ``limits.max_open_valves`` pulses, open times rounded
    to whole ms; changes needing less than ``min_pulse_ms`` are skipped. Every step's ``lengths_mm``
    is the model's prediction for the rounded times, so a faithful device ends each step there.

    Example:
        >>> s = plan_lengths(AirbagModel(), [50.0] * 30, [[60.0] * 30])
        >>> len(s.steps), round(s.steps[-1].lengths_mm[0], 1)
        (5, 60.0)
    """
    from ..actuation.schedule import Pulse, Schedule, ScheduleLimits, Step

    limits = limits or ScheduleLimits()
    cur = [float(x) for x in start_mm]
    steps = []
    for k, target in enumerate(targets_mm):
        if len(target) != len(cur):
            raise ValueError(f"targets_mm[{k}] must have {len(cur)} lengths, got {len(target)}")
        moves = []
        for a, (x, y) in enumerate(zip(cur, target, strict=True)):
            action, ms = model.time_to(x, y)
            ms = min(round(ms), limits.max_pulse_ms)
            if ms >= limits.min_pulse_ms:
                moves.append(Pulse(a, action, int(ms)))
        for k in range(0, len(moves), limits.max_open_valves):
            group = tuple(moves[k : k + limits.max_open_valves])
            for p in group:
                cur[p.airbag] = float(model.length_after(cur[p.airbag], p.action, p.open_ms))
            steps.append(Step(pulses=group, lengths_mm=tuple(cur), settle_ms=settle_ms))
    return Schedule(n_airbags=len(cur), steps=tuple(steps), initial_lengths_mm=tuple(start_mm), limits=limits)
