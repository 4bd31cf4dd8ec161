"""Reproduce the paper's figures and experiments (Sect. 3) with the three models side by side.

:func:`run` runs every experiment (:mod:`.experiments`), draws one PNG per figure
(:mod:`.figures`) and writes a self-contained Markdown report ``report.md`` and a ``summary.json``
with every number (:mod:`.report`) into one folder. The command line is
``torchcont reproduce [--out DIR] [--quick]`` (:mod:`.cli`).

Example:
    >>> import torchcont.reproduce as rp
    >>> len(rp.EXP1_TARGETS), rp.sia_targets()[0].shape, sorted(rp.EXP3_TARGETS)
    (5, (25, 3), ['paper-e3.1', 'paper-e3.2'])
    >>> rep = rp.run("reproduce_out", quick=True)  # doctest: +SKIP
"""

from .experiments import (
    EXP1_TARGETS,
    EXP3_TARGETS,
    FIG6_TARGET,
    PAPER,
    Fig6Result,
    ModelShapes,
    ObstacleCase,
    ShapeExperiment,
    Sweep,
    sia_targets,
    workspace_targets,
)
from .runner import Report, run

__all__ = [
    "EXP1_TARGETS",
    "EXP3_TARGETS",
    "FIG6_TARGET",
    "PAPER",
    "Fig6Result",
    "ModelShapes",
    "ObstacleCase",
    "Report",
    "ShapeExperiment",
    "Sweep",
    "run",
    "sia_targets",
    "workspace_targets",
]
