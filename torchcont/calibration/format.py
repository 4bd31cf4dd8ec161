"""Measurement files for calibration: JSON or CSV, units mm and N (docs/calibration.md).

One measurement is one static pose of the robot: the command of every airbag (its length, or the
time its valve was open), an optional tip load, and the measured tip position (optionally more
markers along the body), all in the robot's world frame (base at ``Robot.base_position``, gravity
along ``Robot.gravity``).

Valve times instead of lengths (``valve_ms``, signed, ms): t > 0 opened the compressor valve for
t ms from the vented airbag (at the timing model's min_length), t < 0 the vacuum valve for |t| ms
from the full airbag (max_length), 0 left it vented; ``start_lengths`` (mm, optional) gives other
starting lengths. The lengths are then the timing model's (T1)–(T4), whose rates are fitted.

JSON::

    {"format": "torchcont-measurements/1",
     "units": {"length": "mm", "force": "N"},
     "markers_mm": [500.0],                       # arc lengths s of extra markers (optional)
     "measurements": [
        {"id": "pose-001",
         "lengths": [[67.5, 67.5, 67.5], ...],   # n_sections × 3 airbag lengths, mm, or instead
         "valve_ms": [[850.0, -560.0, 0.0], ...], # n_sections × 3 signed valve open times, ms
         "start_lengths": [[35.0, 100.0, 35.0], ...],  # mm, optional with valve_ms
         "tip_force": [0.0, 0.0, -0.1],          # N, optional (a hung weight: (0, 0, −m·g))
         "tip": [12.3, -4.5, -987.6],            # measured tip, mm
         "markers": [[x, y, z]],                 # one per markers_mm entry, mm (optional)
         "obstacles": [{"point": [0, 0, -700], "direction": [0, 1, 0], "radius": 50,
                        "length": null}]},         # cylinders the body touched, mm (optional)
        ...]}

CSV: one row per measurement with a header; columns ``id``, ``l{section}_{airbag}`` (1-based,
e.g. ``l1_1 … l10_3``) or ``t{section}_{airbag}`` (valve ms) with optional ``start{section}_{airbag}``
(mm), optional ``fx, fy, fz`` (N), ``tip_x, tip_y, tip_z`` (mm), and per marker at arc length S mm
``m{S}_x, m{S}_y, m{S}_z``. Obstacles need the JSON form.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .. import _io
from ..model.obstacles import Cylinder, Cylinders

FORMAT = "torchcont-measurements/1"
_MARKER = re.compile(r"^m([0-9.]+)_([xyz])$")
_LENGTH = re.compile(r"^l([0-9]+)_([123])$")
_VALVE = re.compile(r"^t([0-9]+)_([123])$")
_START = re.compile(r"^start([0-9]+)_([123])$")


@dataclasses.dataclass
class Measurements:
    """M measurements (float64, CPU).

    Attributes:
        lengths: (M, S, 3) commanded airbag lengths, mm (S = n_sections), or None with ``valve_ms``.
        tip: (M, 3) measured tip positions, mm.
        tip_force: (M, 3) tip loads, N (zeros where none).
        markers: (M, K, 3) measured marker positions, mm, or None (K = 0).
        marker_s: (K,) arc lengths of the markers from the base, mm.
        ids: M names.
        obstacles: per measurement a tuple of :class:`~torchcont.Cylinder` (mm), or None (none).
        valve_ms: (M, S, 3) signed valve open times, ms (+ compressor, − vacuum), or None with ``lengths``.
        start_lengths: (M, S, 3) airbag lengths before the valves opened, mm, or None: the vented
            airbag (min_length) for t ≥ 0, the full one (max_length) for t < 0.
    """

    lengths: Tensor | None
    tip: Tensor
    tip_force: Tensor
    markers: Tensor | None = None
    marker_s: tuple[float, ...] = ()
    ids: list[str] = dataclasses.field(default_factory=list)
    obstacles: list[tuple[Cylinder, ...]] | None = None
    valve_ms: Tensor | None = None
    start_lengths: Tensor | None = None

    def __post_init__(self) -> None:
        M = self.tip.shape[0] if self.tip.dim() == 2 else -1
        if self.tip.shape != (M, 3) or M < 1:
            raise ValueError(f"measurements: tip must have shape (M, 3) with M ≥ 1, got {tuple(self.tip.shape)}")
        if (self.lengths is None) == (self.valve_ms is None):
            raise ValueError("measurements: give either commanded lengths or valve times (valve_ms), not both or none")
        if self.start_lengths is not None and self.valve_ms is None:
            raise ValueError("measurements: start_lengths go with valve times (valve_ms)")
        for name in ("lengths", "valve_ms", "start_lengths"):
            t = getattr(self, name)
            if t is not None and (t.dim() != 3 or t.shape[0] != M or t.shape[2] != 3):
                raise ValueError(f"measurements: {name} must have shape ({M}, S, 3), got {tuple(t.shape)}")
        if self.start_lengths is not None and self.start_lengths.shape != self.valve_ms.shape:
            raise ValueError(
                f"measurements: start_lengths must have the shape of valve_ms {tuple(self.valve_ms.shape)}, "
                f"got {tuple(self.start_lengths.shape)}"
            )
        if self.tip_force.shape != (M, 3):
            raise ValueError(f"measurements: tip_force must have shape ({M}, 3), got {tuple(self.tip_force.shape)}")
        K = len(self.marker_s)
        if K and (self.markers is None or self.markers.shape != (M, K, 3)):
            shape = None if self.markers is None else tuple(self.markers.shape)
            raise ValueError(f"measurements: markers must have shape ({M}, {K}, 3), got {shape}")
        for name in ("lengths", "tip", "tip_force", "markers", "valve_ms", "start_lengths"):
            t = getattr(self, name)
            if t is not None and not bool(torch.isfinite(t).all()):
                raise ValueError(f"measurements: {name} must be finite numbers")
        if not self.ids:
            self.ids = [f"m{i:04d}" for i in range(M)]
        if len(self.ids) != M:
            raise ValueError(f"measurements: {len(self.ids)} ids for {M} measurements")
        if self.obstacles is not None:
            if len(self.obstacles) != M:
                raise ValueError(f"measurements: {len(self.obstacles)} obstacle lists for {M} measurements")
            self.obstacles = [tuple(o) for o in self.obstacles]
            if not any(self.obstacles):
                self.obstacles = None

    def __len__(self) -> int:
        return self.tip.shape[0]

    @property
    def n_sections(self) -> int:
        return (self.lengths if self.lengths is not None else self.valve_ms).shape[1]

    @property
    def timed(self) -> bool:
        """True if the commands are valve times (the timing model is part of the model)."""
        return self.valve_ms is not None

    def index(self, idx) -> Measurements:
        ids = [self.ids[i] for i in torch.arange(len(self))[idx].tolist()]
        rows = torch.arange(len(self))[idx].tolist()

        def sub(t):
            return None if t is None else t[idx]

        obstacles = None if self.obstacles is None else [self.obstacles[i] for i in rows]
        return Measurements(
            sub(self.lengths), self.tip[idx], self.tip_force[idx], sub(self.markers), self.marker_s, ids, obstacles,
            sub(self.valve_ms), sub(self.start_lengths),
        )  # fmt: skip

    def cylinders(self) -> Cylinders | None:
        """The obstacles as a per-sample :class:`~torchcont.Cylinders` (padded, masked), or None."""
        if self.obstacles is None:
            return None
        K = max(len(o) for o in self.obstacles)
        M = len(self)
        point, direction = torch.zeros(M, K, 3, dtype=torch.float64), torch.zeros(M, K, 3, dtype=torch.float64)
        direction[..., 2] = 1.0
        radius, length = torch.ones(M, K, dtype=torch.float64), torch.full((M, K), math.inf, dtype=torch.float64)
        mask = torch.zeros(M, K, dtype=torch.bool)
        for i, obs in enumerate(self.obstacles):
            for k, c in enumerate(obs):
                point[i, k] = torch.tensor(c.point, dtype=torch.float64)
                direction[i, k] = torch.tensor(c.direction, dtype=torch.float64)
                radius[i, k] = c.radius
                length[i, k] = math.inf if c.length is None else c.length
                mask[i, k] = True
        return Cylinders.from_tensors(point, direction, radius, length, mask)

    def to_json(self) -> dict:
        rows = []
        for i in range(len(self)):
            row: dict[str, Any] = {"id": self.ids[i]}
            if self.lengths is not None:
                row["lengths"] = self.lengths[i].tolist()
            else:
                row["valve_ms"] = self.valve_ms[i].tolist()
                if self.start_lengths is not None:
                    row["start_lengths"] = self.start_lengths[i].tolist()
            row.update(tip_force=self.tip_force[i].tolist(), tip=self.tip[i].tolist())
            if self.markers is not None:
                row["markers"] = self.markers[i].tolist()
            if self.obstacles is not None and self.obstacles[i]:
                row["obstacles"] = [dataclasses.asdict(c) for c in self.obstacles[i]]
            rows.append(row)
        return {
            "format": FORMAT,
            "units": {"length": "mm", "force": "N"},
            "markers_mm": list(self.marker_s),
            "measurements": rows,
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write JSON (``.json``) or CSV (any other suffix)."""
        path = Path(path)
        if path.suffix.lower() == ".json":
            path.write_text(json.dumps(self.to_json(), indent=1))
            return
        if self.obstacles is not None:
            raise ValueError("measurements with obstacles need the JSON format (a .json path)")
        S = self.n_sections
        commands = [(self.lengths, "l")] if self.lengths is not None else [(self.valve_ms, "t")]
        if self.start_lengths is not None:
            commands.append((self.start_lengths, "start"))
        header = ["id"] + [f"{c}{s + 1}_{j + 1}" for _, c in commands for s in range(S) for j in range(3)]
        header += ["fx", "fy", "fz", "tip_x", "tip_y", "tip_z"]
        header += [f"m{_fmt(s)}_{a}" for s in self.marker_s for a in "xyz"]
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            for i in range(len(self)):
                row = [self.ids[i], *(v for t, _ in commands for v in t[i].flatten().tolist())]
                row += self.tip_force[i].tolist()
                row += self.tip[i].tolist()
                if self.markers is not None:
                    row += self.markers[i].flatten().tolist()
                w.writerow([row[0]] + [repr(float(v)) for v in row[1:]])


def _fmt(s: float) -> str:
    return str(int(s)) if float(s).is_integer() else repr(float(s))


def _numbers(x: Any, shape: tuple, what: str) -> Tensor:
    try:
        t = torch.tensor(x, dtype=torch.float64)
    except (TypeError, ValueError):
        raise ValueError(f"measurements: {what} must be numbers, got {x!r}") from None
    if tuple(t.shape) != shape:
        raise ValueError(f"measurements: {what} must have shape {shape}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"measurements: {what} must be finite")
    return t


def from_json(data: Any) -> Measurements:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"measurements: expected a JSON object with format {FORMAT!r}, got {got!r}")
    rows = data.get("measurements")
    if not isinstance(rows, list) or not rows:
        raise ValueError("measurements: 'measurements' must be a non-empty list")
    marker_s = tuple(float(s) for s in data.get("markers_mm", []))
    command = "valve_ms" if isinstance(rows[0], dict) and "valve_ms" in rows[0] else "lengths"
    first = rows[0].get(command) if isinstance(rows[0], dict) else None
    S = len(first) if isinstance(first, list) else 0
    if S < 1:
        raise ValueError("measurements: every measurement needs 'lengths' (or 'valve_ms'), n_sections × 3 numbers")
    starts = isinstance(rows[0], dict) and "start_lengths" in rows[0]
    L, T, F, Mk, ids, obs, St = [], [], [], [], [], [], []
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise ValueError(f"measurements[{i}] must be an object, got {type(r).__name__}")
        for key in (command, "tip"):
            if key not in r:
                raise ValueError(f"measurements[{i}] has no {key!r} (the first measurement has it)")
        other = "lengths" if command == "valve_ms" else "valve_ms"
        if other in r:
            raise ValueError(f"measurements[{i}] has {other!r}: one file gives either lengths or valve times")
        if ("start_lengths" in r) != starts:
            raise ValueError(f"measurements[{i}]: 'start_lengths' must be given for every measurement or for none")
        L.append(_numbers(r[command], (S, 3), f"measurements[{i}].{command}"))
        if starts:
            St.append(_numbers(r["start_lengths"], (S, 3), f"measurements[{i}].start_lengths"))
        T.append(_numbers(r["tip"], (3,), f"measurements[{i}].tip"))
        F.append(_numbers(r.get("tip_force", [0.0, 0.0, 0.0]), (3,), f"measurements[{i}].tip_force"))
        if marker_s:
            Mk.append(_numbers(r.get("markers"), (len(marker_s), 3), f"measurements[{i}].markers"))
        ids.append(str(r.get("id", f"m{i:04d}")))
        obs.append(_cylinders(r.get("obstacles", []), i))
    markers = torch.stack(Mk) if marker_s else None
    obstacles = obs if any(obs) else None
    cmd = torch.stack(L)
    lengths, valve = (None, cmd) if command == "valve_ms" else (cmd, None)
    start = torch.stack(St) if starts else None
    return Measurements(lengths, torch.stack(T), torch.stack(F), markers, marker_s, ids, obstacles, valve, start)


def _cylinders(x: Any, i: int) -> tuple[Cylinder, ...]:
    if not isinstance(x, list):
        raise ValueError(f"measurements[{i}].obstacles must be a list of cylinders, got {type(x).__name__}")
    out = []
    for k, c in enumerate(x):
        if not isinstance(c, dict) or not {"point", "direction", "radius"} <= set(c):
            raise ValueError(f"measurements[{i}].obstacles[{k}] needs point, direction and radius (mm)")
        try:
            out.append(Cylinder(c["point"], c["direction"], c["radius"], c.get("length")))
        except ValueError as exc:
            raise ValueError(f"measurements[{i}].obstacles[{k}]: {exc}") from None
    return tuple(out)


def from_csv(path: str | os.PathLike) -> Measurements:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise ValueError(f"cannot read measurements {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"measurements: {path} is not a text CSV file ({exc.reason} at byte {exc.start})") from None
    if not rows:
        raise ValueError(f"measurements: {path} has no rows")
    cols = list(rows[0].keys())

    def block(pattern, prefix):
        found = sorted((c for c in cols if pattern.match(c)), key=lambda c: tuple(map(int, pattern.match(c).groups())))
        S = len(found) // 3
        if found and (len(found) != 3 * S or found != [f"{prefix}{s + 1}_{j + 1}" for s in range(S) for j in range(3)]):
            raise ValueError(f"measurements: CSV columns {prefix}1_1, {prefix}1_2, ... must run to {prefix}S_3")
        return found

    lcols, tcols, scols = block(_LENGTH, "l"), block(_VALVE, "t"), block(_START, "start")
    if bool(lcols) == bool(tcols):
        raise ValueError(
            "measurements: CSV needs length columns l1_1 ... l{S}_3 or valve-time columns t1_1 ... t{S}_3 (not both)"
        )
    if scols and (not tcols or len(scols) != len(tcols)):
        raise ValueError("measurements: CSV start columns start1_1 ... go with valve-time columns t1_1 ..., one each")
    ccols = lcols or tcols
    S = len(ccols) // 3
    for c in ("tip_x", "tip_y", "tip_z"):
        if c not in cols:
            raise ValueError(f"measurements: CSV needs a {c!r} column")
    marker_s = sorted({float(_MARKER.match(c).group(1)) for c in cols if _MARKER.match(c)})

    def num(row: dict, c: str, i: int) -> float:
        try:
            v = float(row[c])
        except (TypeError, ValueError):
            raise ValueError(f"measurements: row {i + 1}, column {c!r}: expected a number, got {row[c]!r}") from None
        if not math.isfinite(v):
            raise ValueError(f"measurements: row {i + 1}, column {c!r} is not finite")
        return v

    L, T, F, Mk, ids, St = [], [], [], [], [], []
    for i, r in enumerate(rows):
        L.append([num(r, c, i) for c in ccols])
        St.append([num(r, c, i) for c in scols])
        T.append([num(r, c, i) for c in ("tip_x", "tip_y", "tip_z")])
        F.append([num(r, c, i) if c in r and r[c] not in ("", None) else 0.0 for c in ("fx", "fy", "fz")])
        Mk.append([[num(r, f"m{_fmt(s)}_{a}", i) for a in "xyz"] for s in marker_s])
        ids.append(r.get("id") or f"m{i:04d}")
    f64 = torch.float64
    markers = torch.tensor(Mk, dtype=f64) if marker_s else None
    cmd = torch.tensor(L, dtype=f64).reshape(-1, S, 3)
    start = torch.tensor(St, dtype=f64).reshape(-1, S, 3) if scols else None
    return Measurements(
        None if tcols else cmd,
        torch.tensor(T, dtype=f64),
        torch.tensor(F, dtype=f64),
        markers,
        tuple(marker_s),
        ids,
        valve_ms=cmd if tcols else None,
        start_lengths=start,
    )


def load_measurements(path: str | os.PathLike) -> Measurements:
    """Read a measurement file (``.json``, else CSV).

    Raises:
        ValueError: an unreadable or malformed file (the message names the row and field).
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        return from_json(_io.load_json(path, "measurements"))
    return from_csv(path)
