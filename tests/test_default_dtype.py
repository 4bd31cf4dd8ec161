"""Sampled problems do not depend on torch's default dtype (a script that sets float64 gets the
same datasets, env scenes and calibration poses as one that does not)."""

import torch

import torchcont as tc
from envs._core import ObstacleSampling, sample_obstacles
from torchcont.actuation.timing import TimingModel
from torchcont.calibration import result, synthetic
from torchcont.data import ObstacleConfig
from torchcont.data.obstacles import FIELDS, sample_cylinders


def _under(dtype, fn):
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        return fn()
    finally:
        torch.set_default_dtype(old)


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_obstacle_sampling_is_independent_of_the_default_dtype():
    z = torch.zeros(21, dtype=torch.float64)
    bb = torch.stack([z, z, -torch.linspace(0, 1000, 21, dtype=torch.float64)], -1)[None].expand(64, 21, 3)
    keep = torch.zeros(64, 1, 3, dtype=torch.float64)
    cfg = ObstacleConfig(min_count=1, p_block=0.5)

    def dataset():
        return sample_cylinders(torch.Generator().manual_seed(3), cfg, bb, keep, 20.0)

    _same(_under(torch.float32, dataset), _under(torch.float64, dataset))
    assert set(FIELDS) <= set(dataset())

    start = torch.tensor([[0.0, 0.0, -1000.0]], dtype=torch.float64).expand(64, 3)
    goal = start + torch.tensor([300.0, 100.0, 200.0], dtype=torch.float64)

    def env():
        return sample_obstacles(torch.Generator().manual_seed(5), ObstacleSampling(), start, goal, keep, 20.0)

    _same(_under(torch.float32, env), _under(torch.float64, env))


def test_calibration_poses_are_independent_of_the_default_dtype():
    nominal, geom, timing = result.stand_in()
    timing = timing or TimingModel()

    def truth():
        return synthetic.hidden_truth(4, "valve", dead_times=True)

    def valve():
        return synthetic.dead_time_poses(32, 4, nominal, geom, timing)

    assert _under(torch.float32, truth) == _under(torch.float64, truth)
    for x, y in zip(_under(torch.float32, valve), _under(torch.float64, valve), strict=True):
        assert torch.equal(x, y)


def test_measured_obstacles_keep_their_float64_values():
    from torchcont.calibration.format import Measurements

    cyl = tc.Cylinder((0.1, 0.0, -377.9), (0.0, 1.0, 0.3), 40.0)
    m = Measurements(torch.full((1, 10, 3), 60.0, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64),
                     torch.zeros(1, 3, dtype=torch.float64), obstacles=[[cyl]])  # fmt: skip
    point = _under(torch.float32, m.cylinders).point
    assert point[0, 0].tolist() == [0.1, 0.0, -377.9]
