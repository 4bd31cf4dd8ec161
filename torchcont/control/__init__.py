"""Closed-loop control of the robot: plan, refine, execute, measure, correct (docs/control.md).

* :mod:`.controller` — :class:`ModelController` (learned start, inverse solve with contact,
  gravity-compensated airbag lengths, correction by a shifted target; ``gain=0``: the open loop) and
  the :class:`LengthController` interface any controller (a policy) implements;
* :mod:`.loop` — :func:`run_path`: schedules through the driver, the tracker, safe stops, the log;
* :mod:`.plots` — :func:`plot_path`: path, error and contact forces;
* :mod:`.cli` — ``torchcont control``.
"""

from .controller import Command, ControlStop, LengthController, Measurement, ModelController
from .loop import PathResult, jsonl_writer, measure, run_path

__all__ = [
    "Command",
    "ControlStop",
    "LengthController",
    "Measurement",
    "ModelController",
    "PathResult",
    "jsonl_writer",
    "measure",
    "run_path",
]
