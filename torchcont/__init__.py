"""torchcont: batched quasi-static models of soft continuum robots in PyTorch.

Public surface::

    import torchcont as tc
    robot = tc.Robot.paper()
    sol = tc.solve(robot, targets)              # inverse model: tip targets → shapes
    sol = tc.equilibrium(robot, tip_force=...)  # forward model: loads → shape
    sol = tc.solve(robot, targets, obstacles=[tc.Cylinder.preset("paper-e3.1")])  # with contact
"""

from .contact import ContactConfig
from .lm import LMConfig, Status
from .obstacles import Cylinder, Cylinders
from .robot import Robot
from .solve import Solution, equilibrium, solve

__version__ = "0.2.0.dev0"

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
