"""What crosses into the kernels: the status codes and the order of the settings arrays, by name.

The bridge packs each settings array from the tuple of field names below (``LMConfig`` and
``ContactConfig`` fields, or values it computes, such as ``tol``), and the kernels read them by the
same names through the index tuples (``prm[LM_REAL.alpha]``): a new setting is one name here and
its use in the kernel.
"""

from __future__ import annotations

import collections

from ..solver.status import Status

CONVERGED = int(Status.CONVERGED)
MAX_ITERATIONS = int(Status.MAX_ITERATIONS)
DIVERGED = int(Status.DIVERGED)
STALLED = int(Status.STALLED)
NOT_RUN = int(Status.NOT_RUN)  # (INFEASIBLE and UNSTABLE are set outside the kernels)

# The LM loop (lm.solve_one): LMConfig fields, and the energy mode's Armijo slack and progress test.
LM_REALS = (
    "alpha", "beta", "mu", "w", "sigma_low", "sigma_high", "damping_power", "mu_min", "mu_max", "energy_slack",
    "energy_progress",
)  # fmt: skip
LM_INTS = ("max_iterations", "max_backtracks", "stall_iterations")
# The contact loop (contact.contact_sample) and the active-set finish (active_set._finish_sample):
# ContactConfig fields, lengths in units of L, and the tolerances and constants the bridge derives.
CONTACT_REALS = (
    "rho_growth", "rho_max", "penetration_tol", "gap_tol", "band", "tol", "final_tol", "multiplier", "segment_end",
    "rho_progress", "force_tol", "warm_rho", "finish_rho", "finish_join",
)  # fmt: skip
CONTACT_INTS = ("max_outer", "golden_steps", "finish_iterations", "finish_failures")


def _index(name: str, fields: tuple[str, ...]):
    """A namedtuple whose field ``f`` is the position of ``f`` in ``fields`` (numba reads it as a constant)."""
    return collections.namedtuple(name, fields)(*range(len(fields)))


LM_REAL = _index("LMReal", LM_REALS)
LM_INT = _index("LMInt", LM_INTS)
CONTACT_REAL = _index("ContactReal", CONTACT_REALS)
CONTACT_INT = _index("ContactInt", CONTACT_INTS)

# The energy descents in contact (descent.descent_sample): the constants of solver/descent.py by name.
DESCENT_REALS = (
    "max_rotation", "curvature_floor", "negative_step", "armijo", "progress", "shortest", "gradient_tol", "stage_tol",
    "saddle_gradient", "tie_tol", "stall_fall", "tip_tol", "final_kappa", "segment_end", "shift_start",
)  # fmt: skip
DESCENT_INTS = ("stage_iterations", "stall_window", "lengths", "golden_steps")
DESCENT_REAL = _index("DescentReal", DESCENT_REALS)
DESCENT_INT = _index("DescentInt", DESCENT_INTS)
