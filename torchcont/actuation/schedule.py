"""Airbag valve schedules: the plain data object that goes from the planner to the hardware.

A schedule is a sequence of steps. In one step every listed valve opens at the same instant and
closes after its own open time; the next step starts when the longest pulse of the step has ended
(plus the step's ``settle_ms``). Airbag ``k`` is airbag ``k % 3`` of section ``k // 3`` (three
airbags per section at 120°, Sect. 3.1). Each airbag has two valves: one to the compressor
(``"inflate"``) and one to the vacuum pump (``"deflate"``); a step never opens both for one airbag.

Example:
    >>> s = Schedule(n_airbags=30, initial_lengths_mm=(50.0,) * 30,
    ...              steps=(Step(pulses=(Pulse(0, "inflate", 120), Pulse(4, "deflate", 80))),))
    >>> Schedule.from_json(s.to_json()) == s
    True
    >>> s.total_ms
    120
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from typing import Any

from .. import _io
from .._io import atomic_write_bytes

ACTIONS = ("inflate", "deflate")
FORMAT = "torchcont.schedule"
VERSION = 1


@dataclasses.dataclass(frozen=True)
class Pulse:
    """One valve opening.

    Attributes:
        airbag: airbag index, 0 … n_airbags−1 (section = airbag // 3).
        action: ``"inflate"`` (compressor valve) or ``"deflate"`` (vacuum valve).
        open_ms: how long the valve stays open, ms (integer).
    """

    airbag: int
    action: str
    open_ms: int


@dataclasses.dataclass(frozen=True)
class Step:
    """Pulses that start together.

    Attributes:
        pulses: the valve openings of this step; at most one per airbag.
        lengths_mm: the airbag lengths expected after the step, mm (n_airbags values), or ``None``.
        settle_ms: wait after the last valve of the step has closed, ms.
    """

    pulses: tuple[Pulse, ...] = ()
    lengths_mm: tuple[float, ...] | None = None
    settle_ms: int = 0

    @property
    def duration_ms(self) -> int:
        return max((p.open_ms for p in self.pulses), default=0) + self.settle_ms


@dataclasses.dataclass(frozen=True)
class ScheduleLimits:
    """Limits a schedule must respect (the firmware checks them again).

    Attributes:
        max_open_valves: most valves open at the same time.
        min_pulse_ms: shortest valve opening the relays can make, ms.
        max_pulse_ms: longest single opening, ms.
        min_length_mm, max_length_mm: airbag stroke (Fig. 5: 35–100 mm).
    """

    max_open_valves: int = 6
    min_pulse_ms: int = 20
    max_pulse_ms: int = 20_000
    min_length_mm: float = 35.0
    max_length_mm: float = 100.0


@dataclasses.dataclass(frozen=True)
class Schedule:
    """A validated sequence of valve steps for ``n_airbags`` airbags.

    Attributes:
        n_airbags: number of airbags (30 on the prototype: 10 sections × 3).
        steps: the steps, executed in order.
        initial_lengths_mm: airbag lengths the schedule starts from, mm (n_airbags values).
        limits: the limits the schedule was planned for.
        metadata: free JSON-serialisable information (robot, targets, timing parameters, version);
            integers within ±(2^63 − 1), the range the JSON reader accepts.

    Raises:
        ValueError: on construction, if any pulse or step breaks the limits (message names the step).
    """

    n_airbags: int
    steps: tuple[Step, ...]
    initial_lengths_mm: tuple[float, ...]
    limits: ScheduleLimits = ScheduleLimits()
    metadata: dict = dataclasses.field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", tuple(self.steps))
        object.__setattr__(
            self, "initial_lengths_mm", _io.numbers(tuple(self.initial_lengths_mm), "initial_lengths_mm")
        )
        self.validate()

    # -- checks ---------------------------------------------------------------------------------
    def validate(self) -> None:
        """Check every step against the limits; raise ``ValueError`` naming the first bad item."""
        lim = self.limits
        if not isinstance(self.n_airbags, int) or self.n_airbags < 1:
            raise ValueError(f"n_airbags must be a positive integer, got {self.n_airbags!r}")
        if lim.max_open_valves < 1 or lim.min_pulse_ms < 1 or lim.max_pulse_ms < lim.min_pulse_ms:
            raise ValueError(f"inconsistent schedule limits: {lim}")
        if not lim.min_length_mm < lim.max_length_mm:
            raise ValueError(f"min_length_mm must be < max_length_mm, got {lim}")
        self._check_lengths(self.initial_lengths_mm, "initial_lengths_mm")
        for k, step in enumerate(self.steps):
            where = f"step {k}"
            if not isinstance(step, Step):
                raise ValueError(f"{where}: expected a Step, got {type(step).__name__}")
            if len(step.pulses) > lim.max_open_valves:
                raise ValueError(f"{where}: {len(step.pulses)} valves open at once, the limit is {lim.max_open_valves}")
            if not isinstance(step.settle_ms, int) or step.settle_ms < 0:
                raise ValueError(f"{where}: settle_ms must be an integer ≥ 0, got {step.settle_ms!r}")
            seen: set[int] = set()
            for j, p in enumerate(step.pulses):
                at = f"{where} pulse {j}"
                if not isinstance(p, Pulse):
                    raise ValueError(f"{at}: expected a Pulse, got {type(p).__name__}")
                if not isinstance(p.airbag, int) or not 0 <= p.airbag < self.n_airbags:
                    raise ValueError(f"{at}: airbag must be an integer in [0, {self.n_airbags}), got {p.airbag!r}")
                if p.action not in ACTIONS:
                    raise ValueError(f"{at}: action must be one of {ACTIONS}, got {p.action!r}")
                if not isinstance(p.open_ms, int) or not lim.min_pulse_ms <= p.open_ms <= lim.max_pulse_ms:
                    raise ValueError(
                        f"{at}: open_ms must be an integer in [{lim.min_pulse_ms}, {lim.max_pulse_ms}], "
                        f"got {p.open_ms!r}"
                    )
                if p.airbag in seen:
                    raise ValueError(f"{at}: airbag {p.airbag} has two valves in one step (inflate and deflate?)")
                seen.add(p.airbag)
            if step.lengths_mm is not None:
                self._check_lengths(step.lengths_mm, f"{where} lengths_mm")

    def _check_lengths(self, lengths: Sequence[float], name: str) -> None:
        lim = self.limits
        if len(lengths) != self.n_airbags:
            raise ValueError(f"{name} must have {self.n_airbags} values, got {len(lengths)}")
        for k, x in enumerate(lengths):
            if not (_io.is_number(x) and math.isfinite(x)):
                raise ValueError(f"{name}[{k}] must be a finite number, got {x!r}")
            if not lim.min_length_mm - 1e-9 <= x <= lim.max_length_mm + 1e-9:
                raise ValueError(f"{name}[{k}] = {x:.3f} mm is outside [{lim.min_length_mm}, {lim.max_length_mm}] mm")

    # -- derived --------------------------------------------------------------------------------
    @property
    def total_ms(self) -> int:
        """Duration of the whole schedule, ms."""
        return sum(s.duration_ms for s in self.steps)

    @property
    def n_pulses(self) -> int:
        return sum(len(s.pulses) for s in self.steps)

    def table(self) -> str:
        """A plain-text table: one row per pulse (step, airbag, section, valve, open time)."""
        rows = [f"{'step':>4}  {'airbag':>6}  {'section':>7}  {'valve':<7}  {'open ms':>7}  {'length after':>12}"]
        for k, step in enumerate(self.steps):
            for p in step.pulses:
                after = "" if step.lengths_mm is None else f"{step.lengths_mm[p.airbag]:.1f} mm"
                rows.append(f"{k:>4}  {p.airbag:>6}  {p.airbag // 3:>7}  {p.action:<7}  {p.open_ms:>7}  {after:>12}")
            if not step.pulses:
                rows.append(f"{k:>4}  {'-':>6}  {'-':>7}  {'(wait)':<7}  {step.settle_ms:>7}")
        rows.append(f"{len(self.steps)} steps, {self.n_pulses} pulses, {self.total_ms / 1000:.2f} s")
        return "\n".join(rows)

    # -- JSON -----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "n_airbags": self.n_airbags,
            "limits": dataclasses.asdict(self.limits),
            "initial_lengths_mm": list(self.initial_lengths_mm),
            "steps": [
                {
                    "pulses": [dataclasses.asdict(p) for p in s.pulses],
                    "lengths_mm": None if s.lengths_mm is None else list(s.lengths_mm),
                    "settle_ms": s.settle_ms,
                }
                for s in self.steps
            ],
            "metadata": self.metadata,
        }

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, d: Any) -> Schedule:
        """Build and validate a schedule from its JSON form; ``ValueError`` says what is wrong.

        Numbers must be JSON numbers: ``"67.5"``, ``true`` and non-finite values are refused."""
        d = _io.json_object(d, "a schedule")
        if d.get("format") != FORMAT:
            raise ValueError(f"not a torchcont schedule (format {d.get('format')!r:.40}, expected {FORMAT!r})")
        if d.get("version") != VERSION:
            raise ValueError(f"unsupported schedule version {d.get('version')!r:.40} (this torchcont reads {VERSION})")
        metadata = _io.json_object(d.get("metadata", {}), "metadata")
        for key in ("n_airbags", "steps", "initial_lengths_mm"):
            if key not in d:
                raise ValueError(f"malformed schedule: no {key!r}")
        n = _io.integer(d["n_airbags"], "n_airbags", 1, 10_000)
        raw_limits = _io.json_object(d.get("limits", {}), "limits")
        fields = {f.name: f.type for f in dataclasses.fields(ScheduleLimits)}
        unknown = sorted(set(raw_limits) - set(fields))
        if unknown:
            raise ValueError(f"limits: unknown keys {unknown}")
        limits = ScheduleLimits(
            **{
                k: (_io.integer(v, f"limits.{k}") if fields[k] == "int" else _io.number(v, f"limits.{k}"))
                for k, v in raw_limits.items()
            }
        )
        if not isinstance(d["steps"], list):
            raise ValueError(f"steps must be an array, got {type(d['steps']).__name__}")
        steps = []
        for k, s in enumerate(d["steps"]):
            s = _io.json_object(s, f"step {k}")
            pulses = s.get("pulses", [])
            if not isinstance(pulses, list):
                raise ValueError(f"step {k}: pulses must be an array, got {type(pulses).__name__}")
            ps = []
            for j, p in enumerate(pulses):
                at = f"step {k} pulse {j}"
                p = _io.json_object(p, at)
                missing = [key for key in ("airbag", "action", "open_ms") if key not in p]
                if missing:
                    raise ValueError(f"{at}: no {missing[0]!r}")
                airbag = _io.integer(p["airbag"], f"{at}: airbag")
                ps.append(Pulse(airbag, p["action"], _io.integer(p["open_ms"], f"{at}: open_ms")))
            lengths = s.get("lengths_mm")
            steps.append(
                Step(
                    pulses=tuple(ps),
                    lengths_mm=None if lengths is None else _io.numbers(lengths, f"step {k} lengths_mm", n),
                    settle_ms=_io.integer(s.get("settle_ms", 0), f"step {k}: settle_ms"),
                )
            )
        return cls(
            n_airbags=n,
            steps=tuple(steps),
            initial_lengths_mm=_io.numbers(d["initial_lengths_mm"], "initial_lengths_mm", n),
            limits=limits,
            metadata=dict(metadata),
        )

    @classmethod
    def from_json(cls, text: str) -> Schedule:
        return cls.from_dict(_io.loads_json(text, "schedule"))

    def save(self, path: str | os.PathLike) -> None:
        """Write the schedule as JSON atomically (a temporary file, then a rename)."""
        atomic_write_bytes(path, self.to_json(indent=1).encode())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Schedule:
        """Read and validate a schedule file; ``ValueError`` (with the path) if it is malformed."""
        d = _io.load_json(path, "schedule")
        try:
            return cls.from_dict(d)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
