"""calibration.json: the calibrated robot, airbag layout and timing model, with the fit's statistics.

::

    {"format": "torchcont-calibration/1",
     "provenance": "where the values come from",
     "robot": {Robot fields},                 # loads with Robot(**d["robot"])
     "airbag_geometry": {AirbagGeometry fields},
     "timing": {TimingModel fields} | null,   # fitted from valve-time poses, else copied if given
     "parameters": {name: {"value", "std_error", "nominal", "unit"}},
     "correlations": {"names": [...], "matrix": [[...]]},
     "converged": bool, "at_bound": [names], "undetermined": [names],  # of the fit (absent: not fitted)
     "fit": {"measurements", "held_out", "loss", "sigma_mm", "tip_error_mm": {...}, ...} | null}

:func:`load_robot` reads either this file or a plain JSON object of Robot fields, so every
command that takes ``--robot`` takes a calibration. :data:`STAND_IN` is the file of the stiff
stand-in robot (not fitted: no prototype measurements) that every default uses until a lab's
calibration.json replaces it (:func:`stand_in`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from pathlib import Path
from typing import Any

from .. import _io
from ..actuation.geometry import AirbagGeometry
from ..actuation.timing import TimingModel
from ..model.robot import Robot
from .fitting import PARAMETERS, TIMING_PARAMETERS, FitResult

FORMAT = "torchcont-calibration/1"
STAND_IN = Path(__file__).resolve().with_name("robot_standin.json")


def to_json(result: FitResult, stats: dict[str, Any], timing: TimingModel | None = None) -> dict:
    """The calibration.json object of a fit; ``timing`` (default ``result.timing``) fills its timing slot."""
    robot = dataclasses.asdict(result.robot)
    timing = timing or result.timing
    fitted = [k for k in result.names if k in TIMING_PARAMETERS]
    return {
        "format": FORMAT,
        "provenance": f"fitted by torchcont calibrate to {stats.get('fitted', '?')} measured poses"
        + (" (valve times: the timing model fitted jointly)" if fitted else "")
        + ("" if result.converged else f"; DID NOT CONVERGE ({result.message})")
        + (f"; at a bound: {', '.join(result.at_bound)}" if result.at_bound else "")
        + (f"; undetermined: {', '.join(result.undetermined)}" if result.undetermined else ""),
        "robot": robot,
        "airbag_geometry": dataclasses.asdict(result.geometry),
        "timing": None if timing is None else timing.to_dict(),
        "parameters": {
            k: {
                "value": result.values[k],
                "std_error": _finite(result.std_errors[k]),  # null: undetermined (infinite)
                "nominal": result.nominal[k],
                "unit": PARAMETERS[k].unit,
            }
            for k in result.names
        },
        "correlations": {
            "names": list(result.names),
            "matrix": [[_finite(c) for c in row] for row in result.correlations.tolist()],
        },
        "converged": result.converged,
        "at_bound": list(result.at_bound),
        "undetermined": list(result.undetermined),
        "fit": stats,
    }


def _finite(x: float) -> float | None:
    """JSON has no inf or NaN: None for them."""
    return x if math.isfinite(x) else None


def save(path: str | os.PathLike, result: FitResult, stats: dict[str, Any], timing: TimingModel | None = None) -> None:
    _io.atomic_write_bytes(path, json.dumps(to_json(result, stats, timing), indent=1).encode())


def _read(path: str | os.PathLike) -> Any:
    return _io.load_json(path, "robot file")


def _robot(d: Any, path: str | os.PathLike) -> Robot:
    """A Robot from a JSON object of its fields; unknown fields and non-numbers are refused by name."""
    d = _io.json_object(d, f"robot file {path}")
    names = {f.name for f in dataclasses.fields(Robot)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"robot file {path}: unknown fields {unknown} (torchcont.Robot has {sorted(names)})")
    try:
        return Robot(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"robot file {path}: {str(exc).splitlines()[0]}") from None


def load(path: str | os.PathLike) -> tuple[Robot, AirbagGeometry, TimingModel | None]:
    """(robot, airbag geometry, timing model or None) of a calibration.json.

    Raises:
        ValueError: not a calibration file, or fields a Robot/AirbagGeometry refuses.
    """
    d = _read(path)
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ValueError(f"{path}: expected a JSON object with format {FORMAT!r}")
    robot = _robot(d.get("robot"), path)
    try:
        geometry = AirbagGeometry(**d.get("airbag_geometry") or {})
        timing = TimingModel.from_dict(d["timing"]) if d.get("timing") else None
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: malformed calibration ({exc})") from None
    return robot, geometry, timing


def is_calibration(path: str | os.PathLike) -> bool:
    """True if ``path`` is a calibration.json (not a plain JSON of Robot fields)."""
    d = _read(path)
    return isinstance(d, dict) and d.get("format") == FORMAT


def has_timing(path: str | os.PathLike) -> bool:
    """True if ``path`` is a calibration.json that carries a timing model."""
    return is_calibration(path) and load(path)[2] is not None


@functools.lru_cache(maxsize=1)
def _stand_in() -> tuple[Robot, AirbagGeometry, TimingModel | None]:
    return load(STAND_IN)


def stand_in() -> tuple[Robot, AirbagGeometry, TimingModel | None]:
    """(robot, airbag geometry, timing model) of :data:`STAND_IN`: Table 3's geometry and weight with
    EI = 1e6 N·mm², GJ = 8e5 N·mm², ρ_a = 12 mm and the placeholder timing model, not fitted.

    Example:
        >>> robot, geometry, timing = stand_in()
        >>> robot.EI, geometry.radial_offset, timing.measured
        (1000000.0, 12.0, False)
    """
    return _stand_in()


def load_robot(path: str | os.PathLike) -> Robot:
    """The Robot of a calibration.json, or of a JSON object of Robot fields.

    Raises:
        ValueError: neither.
    """
    d = _read(path)
    if isinstance(d, dict) and d.get("format") == FORMAT:
        return load(path)[0]
    return _robot(d, path)
