"""The energy descent in contact (solver/descent.py): its penalty and where it ends."""

import dataclasses

import torch

import torchcont as tc
from torchcont.model import initial
from torchcont.model import quaternion as quat
from torchcont.model.obstacles import Cylinders
from torchcont.solver import descent, fallbacks
from torchcont.solver.api import _Forward

F64 = torch.float64
E31 = [tc.Cylinder.preset("paper-e3.1")]


def _kinked(eps: float) -> torch.Tensor:
    """Two elements (units of L) down from the base, the second turned by eps about y."""
    qb = torch.tensor(tc.Robot.paper().base_quaternion, dtype=F64)
    turn = quat.exp_map(torch.tensor([0.0, eps, 0.0], dtype=F64))
    return torch.stack((qb, qb, quat.multiply(turn, qb)))[None]


def test_penalty_is_continuous_where_a_segment_point_leaves_its_end_node():
    # node 1 sits 0.05 deep in the cylinder; as the kink there turns towards the axis (|eps| ≈ 0.01),
    # the second segment's point of least φ leaves node 1. The contact loop's candidates (nodes, and
    # segment points only away from their ends) then count node 1's depth twice: Π jumped by ½κ·φ²
    cyl = Cylinders.from_obstacles([tc.Cylinder((-0.05, 0.0, -0.5), (0.0, 1.0, 0.0), 0.1)], batch=1)
    kappa = 1e3
    pi = torch.tensor([float(descent._penalty(cyl, _kinked(e), 2, kappa)[0]) for e in torch.arange(-40, 41) * 5e-4])
    assert float(pi.min()) > 1.0  # in contact all along
    assert float(pi.diff().abs().max()) < 1e-3  # the jump was 1.25


def test_descent_from_the_straight_rod_leaves_the_cylinder():
    # audit3 F3: a large tip force, the straight start through the E3.1 cylinder. The descent ended
    # every stage at 13 mm penetration (the line search found no decrease past the jump of Π above),
    # and the contact loop finished it on another shape, 1,093 N·mm above the public answer
    robot = tc.Robot.paper()
    f = (torch.randn(16, 3, generator=torch.Generator().manual_seed(0), dtype=F64) * 0.6)[1:2]
    fw = _Forward.build(robot, f, None, None, 20, E31, None)
    found = descent.penalty_descent(fw.problem, initial.straight(robot, 1, 20, F64, torch.device("cpu")), fw.cyl)
    assert float(found.penetration[0]) * robot.length < 0.01  # mm
    public = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=E31)
    assert public.status.item() == tc.Status.CONVERGED
    init = dataclasses.replace(
        public, quaternions=found.quaternions, contact_multipliers=found.forces * fw.F_ref[:, None, None]
    )
    config = tc.LMConfig()
    warm = dataclasses.replace(config, contact=dataclasses.replace(config.contact, cold_restart=False))
    done = tc.equilibrium(robot, tip_force=f, n_elements=20, obstacles=E31, init=init, config=warm, _stabilise=False)
    assert done.status.item() == tc.Status.CONVERGED
    energy = fallbacks._forward_energy(robot, done, f, None)
    assert float(energy[0]) < float(fallbacks._forward_energy(robot, public, f, None)[0]) + 0.01  # N·mm
    assert float((done.positions - public.positions).norm(dim=-1).max()) < 1.0  # mm
