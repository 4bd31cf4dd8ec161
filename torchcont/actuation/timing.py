"""Airbag length vs valve open time (Fig. 5): a monotone model, its inverse and its calibration.

Fig. 5 of the paper shows an airbag's length rising from 35 to 100 mm while its compressor valve
is open (red) and falling from 100 to 35 mm while its vacuum valve is open (blue); the data are not
published (seed note 8). torchcont models each direction as a first-order (saturating exponential)
approach to an asymptote, after a dead time t_d (valve and hose delay)::

    inflation:  ℓ(t) = A_in  − (A_in  − ℓ_min)·exp(−(t − t_d,in)⁺/τ_in)     A_in  > ℓ_max     (T1)
    deflation:  ℓ(t) = A_out + (ℓ_max − A_out)·exp(−(t − t_d,out)⁺/τ_out)   A_out < ℓ_min     (T2)

i.e. dℓ/dt = (A − ℓ)/τ while the valve is open: the time to go from a to b does not depend on
where the stroke started, so every pulse can be timed from the current length alone::

    inflate a → b (a < b):  t = t_d,in  + τ_in·ln((A_in − a)/(A_in − b))                       (T3)
    deflate a → b (a > b):  t = t_d,out + τ_out·ln((a − A_out)/(b − A_out))                    (T4)

The asymptotes lie beyond the stroke, so both ends are reached in finite time. The default
parameters are PLACEHOLDERS chosen to look like Fig. 5 (a full stroke in ≈ 3.0 s inflating and
≈ 2.0 s deflating, no dead time; the same numbers as the simulated airbag of
``torchcont.hardware.simulator.AirbagModel``); they are not measurements. Measure (time, length)
pairs on the airbags and fit them with :func:`calibrate`.

Example:
    >>> m = TimingModel()
    >>> move = m.time_to(50.0, 80.0)
    >>> move.action.item(), round(float(move.open_ms), 1)
    (1, 1039.7)
    >>> round(float(m.length_after(50.0, 1, move.open_ms)), 6)
    80.0
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from typing import Any

import numpy as np

from .. import _io
from .._io import atomic_write_bytes

__all__ = ["INFLATE", "DEFLATE", "HOLD", "Move", "TimingModel", "calibrate", "read_timing_csv"]

INFLATE, DEFLATE, HOLD = 1, -1, 0
FORMAT = "torchcont.timing"
VERSION = 1
CALIBRATION_FORMAT = "torchcont-calibration/1"  # calibration.json (torchcont.calibration.result) carries one


@dataclasses.dataclass(frozen=True)
class Move:
    """Valve command(s) to change airbag lengths, shapes as the broadcast of the inputs.

    Attributes:
        action: int array, +1 inflate, −1 deflate, 0 hold (|b − a| within tolerance).
        open_ms: float array, valve open time in ms (0 for hold), dead time included.
    """

    action: np.ndarray
    open_ms: np.ndarray


@dataclasses.dataclass(frozen=True)
class TimingModel:
    """Eqs. (T1)–(T4). Defaults are placeholders until measured (Fig. 5 has no data).

    Attributes:
        min_length, max_length: stroke, mm (35–100 mm, Fig. 5).
        inflate_asymptote: A_in, length the airbag would approach with the compressor valve open
            forever, mm (> max_length). Placeholder 110 mm.
        inflate_tau_ms: τ_in, ms. Placeholder 1500 ms (35 → 100 mm in ≈ 3.0 s).
        inflate_delay_ms: t_d,in, dead time of every valve opening before the length moves, ms.
            Placeholder 0. With a dead time, pulses do not compose (two pulses of a and b ms move
            less than one of a + b ms): a simulator that integrates in small increments must apply
            it once per opening, not per increment (:attr:`composes`).
        deflate_asymptote: A_out, mm (< min_length). Placeholder 25 mm.
        deflate_tau_ms: τ_out, ms. Placeholder 1000 ms (100 → 35 mm in ≈ 2.0 s).
        deflate_delay_ms: t_d,out, ms. Placeholder 0.
        measured: False for the placeholders; :func:`calibrate` sets True.
        source: where the parameters come from (file name).
        inflate_rms_mm, deflate_rms_mm: RMS residual of the fit, mm (None for the placeholders).
    """

    min_length: float = 35.0
    max_length: float = 100.0
    inflate_asymptote: float = 110.0
    inflate_tau_ms: float = 1500.0
    inflate_delay_ms: float = 0.0
    deflate_asymptote: float = 25.0
    deflate_tau_ms: float = 1000.0
    deflate_delay_ms: float = 0.0
    measured: bool = False
    source: str = "placeholder (no measured data for Fig. 5)"
    inflate_rms_mm: float | None = None
    deflate_rms_mm: float | None = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name in ("measured", "source", "inflate_rms_mm", "deflate_rms_mm"):
                continue
            object.__setattr__(self, f.name, _io.number(getattr(self, f.name), f"TimingModel.{f.name}"))
        if not isinstance(self.measured, bool):
            raise ValueError(f"TimingModel.measured must be true or false, got {self.measured!r:.40}")
        if not isinstance(self.source, str):
            raise ValueError(f"TimingModel.source must be a string, got {self.source!r:.40}")
        for name in ("inflate_rms_mm", "deflate_rms_mm"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _io.number(getattr(self, name), f"TimingModel.{name}"))
        if not 0 < self.min_length < self.max_length:
            raise ValueError(f"TimingModel needs 0 < min_length < max_length, got {self.min_length}, {self.max_length}")
        if not self.inflate_asymptote > self.max_length:
            raise ValueError(
                f"TimingModel.inflate_asymptote must exceed max_length = {self.max_length} mm (else the airbag never "
                f"reaches it), got {self.inflate_asymptote}"
            )
        if not self.deflate_asymptote < self.min_length:
            raise ValueError(
                f"TimingModel.deflate_asymptote must be below min_length = {self.min_length} mm, "
                f"got {self.deflate_asymptote}"
            )
        for name in ("inflate_tau_ms", "deflate_tau_ms"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TimingModel.{name} must be > 0, got {getattr(self, name)}")
        for name in ("inflate_delay_ms", "deflate_delay_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"TimingModel.{name} must be ≥ 0, got {getattr(self, name)}")

    # -- curves of Fig. 5 --------------------------------------------------------------------
    def inflation_curve(self, t_ms: Any) -> np.ndarray:
        """(T1): length (mm) after the compressor valve has been open t ms, starting at min_length."""
        t = np.maximum(np.asarray(t_ms, dtype=float) - self.inflate_delay_ms, 0.0)
        A = self.inflate_asymptote
        return A - (A - self.min_length) * np.exp(-t / self.inflate_tau_ms)

    def deflation_curve(self, t_ms: Any) -> np.ndarray:
        """(T2): length (mm) after the vacuum valve has been open t ms, starting at max_length."""
        t = np.maximum(np.asarray(t_ms, dtype=float) - self.deflate_delay_ms, 0.0)
        A = self.deflate_asymptote
        return A + (self.max_length - A) * np.exp(-t / self.deflate_tau_ms)

    @property
    def composes(self) -> bool:
        """True if two pulses of a and b ms have the effect of one of a + b ms (no dead time)."""
        return self.inflate_delay_ms == 0.0 and self.deflate_delay_ms == 0.0

    @property
    def full_stroke_ms(self) -> tuple[float, float]:
        """(inflate min→max, deflate max→min) open times, ms."""
        i = self.time_to(self.min_length, self.max_length).open_ms
        d = self.time_to(self.max_length, self.min_length).open_ms
        return float(i), float(d)

    # -- the planner's two functions ------------------------------------------------------------
    def time_to(self, a: Any, b: Any, tolerance_mm: float = 0.05) -> Move:
        """Valve and open time to go from length a to length b (Eqs. T3, T4), vectorised.

        Args:
            a, b: current and wanted lengths, mm; arrays (or tensors) that broadcast. Both must
                lie in [min_length, max_length] (1e-9 mm slack).
            tolerance_mm: |b − a| ≤ tolerance gives action 0 and open time 0.

        Returns:
            :class:`Move` (numpy arrays of the broadcast shape).

        Raises:
            ValueError: a length outside the stroke or not finite.
        """
        a = _as_array(a, "a")
        b = _as_array(b, "b")
        for name, x in (("a", a), ("b", b)):
            bad = (x < self.min_length - 1e-9) | (x > self.max_length + 1e-9)
            if bad.any():
                v = x[bad].flat[0] if x.ndim else float(x)
                raise ValueError(f"length {name} = {v:.3f} mm is outside [{self.min_length}, {self.max_length}] mm")
        a, b = np.broadcast_arrays(
            np.clip(a, self.min_length, self.max_length), np.clip(b, self.min_length, self.max_length)
        )
        d = b - a
        action = np.where(d > tolerance_mm, INFLATE, np.where(d < -tolerance_mm, DEFLATE, HOLD)).astype(np.int8)
        Ai, Ao = self.inflate_asymptote, self.deflate_asymptote
        with np.errstate(divide="ignore", invalid="ignore"):
            t_in = self.inflate_delay_ms + self.inflate_tau_ms * np.log((Ai - a) / (Ai - b))  # (T3)
            t_out = self.deflate_delay_ms + self.deflate_tau_ms * np.log((a - Ao) / (b - Ao))  # (T4)
        open_ms = np.where(action == INFLATE, t_in, np.where(action == DEFLATE, t_out, 0.0))
        return Move(action=action, open_ms=open_ms)

    def length_after(self, a: Any, action: Any, open_ms: Any) -> np.ndarray:
        """Length (mm) after opening the ``action`` valve for ``open_ms`` ms from length a.

        ``action``: +1 / −1 / 0 or ``"inflate"`` / ``"deflate"`` / ``"hold"`` (arrays broadcast).

        The exact inverse of :meth:`time_to` (the simulated airbag of ``torchcont.hardware`` uses
        it). Lengths stay inside [min_length, max_length] (the airbag's mechanical stops).
        """
        a = _as_array(a, "a")
        act = _action_array(action)
        t = np.asarray(open_ms, dtype=float)
        if (t < 0).any():
            raise ValueError("open_ms must be ≥ 0")
        Ai, Ao = self.inflate_asymptote, self.deflate_asymptote
        ti = np.maximum(t - self.inflate_delay_ms, 0.0)
        to = np.maximum(t - self.deflate_delay_ms, 0.0)
        up = Ai - (Ai - a) * np.exp(-ti / self.inflate_tau_ms)
        down = Ao + (a - Ao) * np.exp(-to / self.deflate_tau_ms)
        out = np.where(act > 0, up, np.where(act < 0, down, a))
        return np.clip(out, self.min_length, self.max_length)

    # -- JSON -------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: Any) -> TimingModel:
        if not isinstance(d, dict):
            raise ValueError(f"timing parameters must be a JSON object, got {type(d).__name__}")
        if d.get("format") != FORMAT:
            raise ValueError(f"not torchcont timing parameters (format {d.get('format')!r}, expected {FORMAT!r})")
        if d.get("version") != VERSION:
            raise ValueError(f"unsupported timing version {d.get('version')!r} (this torchcont reads {VERSION})")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names - {"format", "version"}
        if unknown:
            raise ValueError(f"unknown timing parameters {sorted(unknown)}")
        return cls(**{k: v for k, v in d.items() if k in names})

    def save(self, path: str | os.PathLike) -> None:
        """Write the parameters as JSON atomically."""
        atomic_write_bytes(path, json.dumps(self.to_dict(), indent=1).encode())

    @classmethod
    def load(cls, path: str | os.PathLike) -> TimingModel:
        """Read parameters written by :meth:`save`, or the timing model of a calibration.json
        (``torchcont calibrate``); ``ValueError`` names the file if malformed or without one."""
        d = _io.load_json(path, "timing parameters")
        if isinstance(d, dict) and d.get("format") == CALIBRATION_FORMAT:
            if d.get("timing") is None:
                raise ValueError(
                    f"{path}: this calibration has no timing model (it was fitted to commanded lengths); "
                    "fit one from valve-time poses or with 'torchcont airbags calibrate'"
                )
            d = d["timing"]
        try:
            return cls.from_dict(d)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: {exc}") from None


_ACTION_NAMES = {"inflate": INFLATE, "deflate": DEFLATE, "hold": HOLD}


def _action_array(action: Any) -> np.ndarray:
    if isinstance(action, str) or (isinstance(action, (list, tuple)) and action and isinstance(action[0], str)):
        names = np.asarray(action)
        bad = ~np.isin(names, list(_ACTION_NAMES))
        if bad.any():
            raise ValueError(f"action must be 'inflate', 'deflate' or 'hold', got {names[bad].flat[0]!r}")
        return np.vectorize(_ACTION_NAMES.get, otypes=[np.int8])(names)
    if hasattr(action, "detach"):
        action = action.detach().cpu().numpy()
    return np.asarray(action)


def _as_array(x: Any, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=float)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite lengths in mm")
    return arr


# ------------------------------------------------------------------------------------------------
# Calibration
# ------------------------------------------------------------------------------------------------


def read_timing_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read measured pairs from a CSV with a header ``direction,time_ms,length_mm``.

    ``direction`` is ``inflate`` (the run starts at min_length, compressor valve open from t = 0)
    or ``deflate`` (starts at max_length, vacuum valve open from t = 0).

    Returns:
        (t_inflate, l_inflate, t_deflate, l_deflate) arrays, ms and mm.

    Raises:
        ValueError: missing columns, an unknown direction, a non-number (the message names the line).
    """
    try:
        f = open(path, newline="")
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    data: dict[str, tuple[list[float], list[float]]] = {"inflate": ([], []), "deflate": ([], [])}
    with f:
        reader = csv.DictReader(f)
        need = {"direction", "time_ms", "length_mm"}
        if reader.fieldnames is None or not need <= {h.strip() for h in reader.fieldnames}:
            raise ValueError(f"{path}: expected a header with columns {sorted(need)}, got {reader.fieldnames}")
        for line, row in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
            d = row["direction"].lower()
            if d not in data:
                raise ValueError(f"{path}:{line}: direction must be 'inflate' or 'deflate', got {row['direction']!r}")
            try:
                t, ell = float(row["time_ms"]), float(row["length_mm"])
            except ValueError:
                raise ValueError(f"{path}:{line}: time_ms and length_mm must be numbers, got {row}") from None
            if not (math.isfinite(t) and math.isfinite(ell)) or t < 0:
                raise ValueError(f"{path}:{line}: need finite time_ms ≥ 0 and length_mm, got {t}, {ell}")
            data[d][0].append(t)
            data[d][1].append(ell)
    ti, li = (np.asarray(v) for v in data["inflate"])
    to, lo = (np.asarray(v) for v in data["deflate"])
    return ti, li, to, lo


def _fit_direction(t: np.ndarray, ell: np.ndarray, start: float, sign: int, guess: TimingModel):
    from scipy.optimize import least_squares

    if t.size < 4:
        raise ValueError(
            f"need at least 4 {'inflation' if sign > 0 else 'deflation'} points to fit 3 parameters, got {t.size}"
        )
    span = max(float(t.max()), 1.0)

    def model(p):
        A, tau, td = p
        return A - (A - start) * np.exp(-np.maximum(t - td, 0.0) / tau)

    def resid(p):
        return model(p) - ell

    if sign > 0:
        p0 = [max(guess.inflate_asymptote, float(ell.max()) + 1.0), guess.inflate_tau_ms, guess.inflate_delay_ms]
        lb, ub = [start + 1e-6, 1e-3, 0.0], [np.inf, 100.0 * span, span]
    else:
        p0 = [min(guess.deflate_asymptote, float(ell.min()) - 1.0), guess.deflate_tau_ms, guess.deflate_delay_ms]
        lb, ub = [-np.inf, 1e-3, 0.0], [start - 1e-6, 100.0 * span, span]
    p0 = np.clip(p0, np.array(lb) + 1e-9, np.array(ub) - 1e-9)
    res = least_squares(resid, p0, bounds=(lb, ub), x_scale=[10.0, span / 4.0, span / 50.0])
    if not res.success:
        raise ValueError(f"calibration did not converge: {res.message}")
    rms = float(np.sqrt(np.mean(res.fun**2)))
    return res.x, rms


def calibrate(
    data: str | os.PathLike | tuple,
    min_length: float = 35.0,
    max_length: float = 100.0,
    source: str | None = None,
) -> TimingModel:
    """Fit (T1) and (T2) to measured (time, length) pairs by least squares (scipy).

    Args:
        data: a CSV path (see :func:`read_timing_csv`) or arrays
            ``(t_inflate, l_inflate, t_deflate, l_deflate)`` (ms, mm). Inflation runs start at
            ``min_length``, deflation runs at ``max_length``, valve opened at t = 0.
        min_length, max_length: the stroke, mm.
        source: recorded in the model (default: the CSV path or "arrays").

    Returns:
        the fitted :class:`TimingModel` (``measured=True``, RMS residual per direction in
        ``inflate_rms_mm`` / ``deflate_rms_mm``).

    Raises:
        ValueError: malformed data, too few points, a fit whose asymptote does not pass the
            stroke end (the airbag never reaches it: measure again or change the stroke).

    Example:
        >>> true = TimingModel(inflate_tau_ms=900.0, deflate_tau_ms=700.0)
        >>> t = np.linspace(0, 4000, 40)
        >>> fit = calibrate((t, true.inflation_curve(t), t, true.deflation_curve(t)))
        >>> round(fit.inflate_tau_ms), round(fit.deflate_tau_ms), fit.measured
        (900, 700, True)
    """
    if isinstance(data, (str, os.PathLike)):
        ti, li, to, lo = read_timing_csv(data)
        src = source or f"calibrated from {os.fspath(data)}"
    else:
        if len(data) != 4:
            raise ValueError("data must be a CSV path or (t_inflate, l_inflate, t_deflate, l_deflate)")
        ti, li, to, lo = (np.asarray(x, dtype=float).ravel() for x in data)
        if ti.shape != li.shape or to.shape != lo.shape:
            raise ValueError("time and length arrays must have the same length per direction")
        if not all(np.isfinite(x).all() for x in (ti, li, to, lo)):
            raise ValueError("calibration data contain NaN or inf")
        src = source or "calibrated from arrays"
    guess = TimingModel(min_length=min_length, max_length=max_length)
    (Ai, taui, tdi), rms_i = _fit_direction(ti, li, min_length, +1, guess)
    (Ao, tauo, tdo), rms_o = _fit_direction(to, lo, max_length, -1, guess)
    try:
        return TimingModel(
            min_length=min_length,
            max_length=max_length,
            inflate_asymptote=float(Ai),
            inflate_tau_ms=float(taui),
            inflate_delay_ms=float(tdi),
            deflate_asymptote=float(Ao),
            deflate_tau_ms=float(tauo),
            deflate_delay_ms=float(tdo),
            measured=True,
            source=src,
            inflate_rms_mm=rms_i,
            deflate_rms_mm=rms_o,
        )
    except ValueError as exc:
        raise ValueError(f"the fitted parameters are not usable: {exc}") from None
