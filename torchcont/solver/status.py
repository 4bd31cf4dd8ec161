"""The per-sample outcome of a solve: one definition, whose codes the compiled kernels use too."""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """Per-sample outcome of a solve."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    DIVERGED = 2
    INFEASIBLE = 3
    STALLED = 4
    NOT_RUN = 5
    UNSTABLE = 6  # an equilibrium, but not a stable one: no re-solve found a stable answer
