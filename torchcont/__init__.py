"""torchcont: batched quasi-static models of soft continuum robots in PyTorch.

Public surface::

    import torchcont as tc
    robot = tc.Robot.paper()
    sol = tc.solve(robot, targets)              # inverse model: tip targets → shapes
    sol = tc.equilibrium(robot, tip_force=...)  # forward model: loads → shape
    sol = tc.solve(robot, targets, obstacles=[tc.Cylinder.preset("paper-e3.1")])  # with contact
    sol = tc.solve(robot, targets, backend="torch")  # the batched torch loops (CUDA's) on the CPU

Layout: :mod:`torchcont.model` (robot, quaternions, rod, obstacles, starts; pure torch),
:mod:`torchcont.solver` (residuals, banded steps, LM and contact loops, fallbacks, entry points)
and :mod:`torchcont.compiled` (the numba CPU backend, reached only through its bridge).
"""

from . import baselines  # noqa: F401  (registers solve(model="pcc"|"cosserat"))
from .model.obstacles import Cylinder, Cylinders
from .model.robot import Robot
from .solver.api import equilibrium, solve
from .solver.config import ContactConfig, LMConfig
from .solver.result import Solution
from .solver.status import Status

__version__ = "0.2.0.dev2"

__all__ = [
    "ContactConfig",
    "Cylinder",
    "Cylinders",
    "LMConfig",
    "Robot",
    "Solution",
    "Status",
    "equilibrium",
    "solve",
    "__version__",
]
