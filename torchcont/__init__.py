"""torchcont: batched quasi-static models of soft continuum robots in PyTorch.

Public surface::

    import torchcont as tc
    robot = tc.Robot.paper()
    sol = tc.solve(robot, targets)              # inverse model: tip targets → shapes
    sol = tc.equilibrium(robot, tip_force=...)  # forward model: loads → shape
"""

from .lm import LMConfig, Status
from .robot import Robot
from .solve import Solution, equilibrium, solve

__version__ = "0.1.0"

__all__ = ["LMConfig", "Robot", "Solution", "Status", "equilibrium", "solve", "__version__"]
