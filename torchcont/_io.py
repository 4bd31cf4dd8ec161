"""Input and output helpers shared by the command line and the file formats (schedules, timing,
datasets, policies): atomic writes, strict JSON reading, typed checks of JSON values, devices.

Every reader of a JSON file goes through :func:`load_json` / :func:`loads_json`, so hostile input
(``NaN``, ``1e999``, 100,000 nested brackets, a string where a number belongs) ends in one
``ValueError`` that names the file and the field, never in a traceback from deep inside.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

MAX_JSON_DEPTH = 64  # arrays/objects inside each other; torchcont's files use at most 5
MAX_JSON_INT = 2**63 - 1  # larger integers are refused (numbers are float64 / int64 downstream)


def atomic_write_bytes(
    path: str | os.PathLike, data: bytes, before_replace: Callable[[Path], None] | None = None
) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same directory, fsync, then
    :func:`os.replace` (atomic on POSIX), so a reader never sees a half-written file and a killed
    writer leaves the old file (or none).

    Args:
        path: destination; its directory is created if needed.
        data: the bytes.
        before_replace: called with the temporary path after the write, before the rename.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if before_replace is not None:
            before_replace(tmp)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    with contextlib.suppress(OSError):  # persist the rename (not supported everywhere)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# ------------------------------------------------------------------------------------------------
# Strict JSON
# ------------------------------------------------------------------------------------------------


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a finite number (JSON has no NaN or Infinity)")


def _finite_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise ValueError(f"{text[:30]} is out of the float64 range")
    return x


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > 19:  # before int(): no 4,300-digit conversions
        raise ValueError(f"integer {text[:30]}… is out of range (|x| ≤ 2^63 − 1)")
    x = int(text)
    if abs(x) > MAX_JSON_INT:
        raise ValueError(f"integer {text} is out of range (|x| ≤ 2^63 − 1)")
    return x


def _depth(obj: Any) -> int:
    """Nesting depth of lists/dicts, without recursion."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, (list, dict)):
            deepest = max(deepest, d)
            if d > MAX_JSON_DEPTH:
                return d
            stack.extend((v, d + 1) for v in (x.values() if isinstance(x, dict) else x))
    return deepest


def loads_json(text: str | bytes, what: str = "JSON") -> Any:
    """Parse JSON strictly: finite numbers only (no ``NaN``/``Infinity``, nothing that overflows
    float64), integers within int64, at most :data:`MAX_JSON_DEPTH` levels of nesting.

    Raises:
        ValueError: ``"{what} is not valid JSON: …"`` (one line) for any of these.

    Example:
        >>> loads_json('{"a": [1, 2.5]}')
        {'a': [1, 2.5]}
        >>> loads_json('[1e999]')
        Traceback (most recent call last):
        ValueError: JSON is not valid JSON: 1e999 is out of the float64 range
    """
    try:
        obj = json.loads(text, parse_constant=_no_constant, parse_float=_finite_float, parse_int=_bounded_int)
    except RecursionError:
        raise ValueError(f"{what} is not valid JSON: nested more than {MAX_JSON_DEPTH} levels deep") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{what} is not valid JSON: not UTF-8 text ({exc.reason})") from None
    except ValueError as exc:  # JSONDecodeError is a ValueError, and so are the parse_* errors above
        raise ValueError(f"{what} is not valid JSON: {str(exc).splitlines()[0]}") from None
    if _depth(obj) > MAX_JSON_DEPTH:
        raise ValueError(f"{what} is not valid JSON: nested more than {MAX_JSON_DEPTH} levels deep")
    return obj


def load_json(path: str | os.PathLike, what: str = "file") -> Any:
    """Read and parse a JSON file strictly (:func:`loads_json`).

    Raises:
        ValueError: the file cannot be read, or is not strict JSON; the message names the file.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    return loads_json(data, f"{what} {path}")


# ------------------------------------------------------------------------------------------------
# Typed JSON values (a string "300" or a boolean is never a number)
# ------------------------------------------------------------------------------------------------


def is_number(x: Any) -> bool:
    """True for an int or float that is not a bool (JSON ``true`` is not 1)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def number(x: Any, name: str) -> float:
    """``x`` as a finite float; ``ValueError`` for strings, booleans, None, NaN and ±inf.

    Example:
        >>> number(3, "x"), number(2.5, "x")
        (3.0, 2.5)
        >>> number("300", "target[0]")
        Traceback (most recent call last):
        ValueError: target[0] must be a finite number, got '300'
    """
    if is_number(x):
        try:
            v = float(x)
        except OverflowError:
            v = math.inf
        if math.isfinite(v):
            return v
    raise ValueError(f"{name} must be a finite number, got {x!r:.60}")


def integer(x: Any, name: str, low: int | None = None, high: int | None = None) -> int:
    """``x`` as an int (2.0 passes, 2.5, "2", True and ±inf do not), optionally in [low, high].

    Example:
        >>> integer(4.0, "n")
        4
        >>> integer(float("inf"), "settle_ms")
        Traceback (most recent call last):
        ValueError: settle_ms must be an integer, got inf
    """
    ok = isinstance(x, int) and not isinstance(x, bool)
    if isinstance(x, float) and math.isfinite(x) and x == int(x):
        x, ok = int(x), True
    if not ok:
        raise ValueError(f"{name} must be an integer, got {x!r:.60}")
    if (low is not None and x < low) or (high is not None and x > high):
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {x}")
    return x


def numbers(x: Any, name: str, length: int | None = None) -> tuple[float, ...]:
    """A JSON array of finite numbers (of ``length`` items if given) as a tuple of floats."""
    if not isinstance(x, (list, tuple)):
        raise ValueError(f"{name} must be an array of numbers, got {type(x).__name__} {x!r:.40}")
    if length is not None and len(x) != length:
        raise ValueError(f"{name} must have {length} values, got {len(x)}")
    return tuple(number(v, f"{name}[{k}]") for k, v in enumerate(x))


def json_object(x: Any, name: str) -> dict:
    """``x`` if it is a JSON object (dict), else ``ValueError``."""
    if not isinstance(x, dict):
        raise ValueError(f"{name} must be a JSON object, got {type(x).__name__} {x!r:.40}")
    return x


# ------------------------------------------------------------------------------------------------
# Devices
# ------------------------------------------------------------------------------------------------


def device(text: str, name: str = "--device"):
    """A :class:`torch.device` from user text (``cpu``, ``cuda``, ``cuda:1``, ``mps``), checked to exist.

    Raises:
        ValueError: not a device string torch knows, or the device is not available here.

    Example:
        >>> device("cpu")
        device(type='cpu')
        >>> device("bogus")
        Traceback (most recent call last):
        ValueError: --device must be cpu, cuda or cuda:N, got 'bogus'
    """
    import torch

    try:
        dev = torch.device(str(text))
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(f"{name} must be cpu, cuda or cuda:N, got {text!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{name} {text}: CUDA is not available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{name} {text}: there are {torch.cuda.device_count()} CUDA devices")
    elif dev.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise ValueError(f"{name} {text}: MPS is not available")
    elif dev.type != "cpu":
        raise ValueError(f"{name} must be cpu, cuda or cuda:N, got {text!r}")
    return dev
