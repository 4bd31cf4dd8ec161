"""Targets over the workspace ball and their coverage statistics (torchcont.data.sampling)."""

import math

import pytest
import torch

import torchcont as tc
from torchcont.data.sampling import SamplingConfig, chunk_generator, coverage, sample_targets

torch.set_num_threads(1)
ROBOT = tc.Robot.paper()


def test_chunk_generators_depend_only_on_seed_and_chunk():
    a = torch.rand(5, generator=chunk_generator(7, 2))
    torch.rand(100, generator=chunk_generator(7, 1))  # drawing elsewhere changes nothing
    assert torch.equal(a, torch.rand(5, generator=chunk_generator(7, 2)))
    assert not torch.equal(a, torch.rand(5, generator=chunk_generator(7, 3)))
    assert not torch.equal(a, torch.rand(5, generator=chunk_generator(8, 2)))
    with pytest.raises(ValueError, match="≥ 0"):
        chunk_generator(-1, 0)


def test_targets_fill_the_ball_uniformly_by_volume():
    cfg = SamplingConfig(margin=0.1)
    P = sample_targets(ROBOT, 40000, chunk_generator(0, 0), cfg)
    r = P.norm(dim=1) / ROBOT.length
    assert r.max() <= 0.9 + 1e-12
    # uniform in a ball of radius R: P(r ≤ x) = (x/R)³; compare at a few radii (binomial σ ≈ 0.0025)
    for x in (0.3, 0.6, 0.8):
        assert abs(float((r <= x).double().mean()) - (x / 0.9) ** 3) < 0.01
    # directions: the whole sphere, above the hanging robot's base as well as below
    cos = P[:, 2] / P.norm(dim=1)
    assert abs(float((cos > 0).double().mean()) - 0.5) < 0.01
    assert abs(float(P[:, 0].mean())) < 10 and abs(float(P[:, 1].mean())) < 10
    assert abs(float((cos**2).mean()) - 1 / 3) < 0.01  # isotropic: E[cos²θ] = 1/3


def test_min_radius_and_base_offset():
    robot = tc.Robot(base_position=(10.0, -20.0, 5.0))
    cfg = SamplingConfig(margin=0.2, min_radius=0.5)
    P = sample_targets(robot, 5000, chunk_generator(1, 0), cfg)
    r = (P - torch.tensor(robot.base_position, dtype=torch.float64)).norm(dim=1) / robot.length
    assert r.min() >= 0.5 - 1e-12 and r.max() <= 0.8 + 1e-12


def test_config_validation():
    with pytest.raises(ValueError, match="margin"):
        SamplingConfig(margin=1.0)
    with pytest.raises(ValueError, match="min_radius"):
        SamplingConfig(margin=0.5, min_radius=0.6)
    with pytest.raises(ValueError, match="kind"):
        SamplingConfig(kind="cube")
    with pytest.raises(ValueError, match="count"):
        sample_targets(ROBOT, -1, chunk_generator(0, 0))


def test_coverage_counts_against_a_hand_made_set():
    L = ROBOT.length
    # four points: r = 0.05, 0.55, 0.55, 0.95 L; above, below, horizontal (+x, −y)
    P = torch.tensor(
        [[0.0, 0.0, 0.05 * L], [0.0, 0.0, -0.55 * L], [0.55 * L, 0.0, 0.0], [0.0, -0.95 * L, 0.0]],
        dtype=torch.float64,
    )
    failed = torch.tensor([False, True, False, True])
    c = coverage(ROBOT, P, failed, radial_bins=10, angular_bins=4)
    assert c.total == 4 and c.failed == 2 and c.failed_share == 0.5
    assert c.radial_counts == [1, 0, 0, 0, 0, 2, 0, 0, 0, 1]
    assert c.radial_failed == [0, 0, 0, 0, 0, 1, 0, 0, 0, 1]
    # cos θ from straight up (−gravity): bins [−1,−.5), [−.5,0), [0,.5), [.5,1]
    assert c.polar_counts == [1, 0, 2, 1] and c.polar_failed == [1, 0, 1, 0]
    assert sum(c.azimuth_counts) == 4
    # expected counts of a uniform ball of radius 0.95 L sum to the total
    assert math.isclose(sum(c.radial_expected), 4.0)
    assert "failed 2 (50.00%)" in c.text()


def test_coverage_of_sampled_targets_matches_the_uniform_expectation():
    P = sample_targets(ROBOT, 30000, chunk_generator(3, 0))
    c = coverage(ROBOT, P)
    assert c.max_deviation() < 0.1
    assert max(c.polar_counts) / min(c.polar_counts) < 1.1
    assert max(c.azimuth_counts) / min(c.azimuth_counts) < 1.1
    merged = type(c).merge([c, c])
    assert merged.total == 60000 and merged.radial_counts == [2 * v for v in c.radial_counts]
