import dataclasses

import numpy as np
import pytest

import torchcont as tc


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(length=-1.0), "length must be > 0"),
        (dict(rod_diameter=float("nan")), "rod_diameter must be a finite number"),
        (dict(gravity=(0.0, 0.0, 0.0)), "gravity must be a non-zero direction"),
        (dict(base_quaternion=(0.0, 0.0, 0.0, 0.0)), "base_quaternion must be non-zero"),
        (dict(base_position=(1.0, 2.0)), "base_position must be 3 finite numbers"),
        (dict(n_sections=0), "n_sections must be a positive int"),
    ],
)
def test_robot_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        tc.Robot(**kw)


def test_robot_paper_parameters_and_replace():
    r = tc.Robot.paper()
    assert (r.length, r.diameter, r.rod_diameter, r.young_modulus, r.shear_modulus) == (1000, 40, 2.5, 6.2, 2.4)
    assert r.weight_per_length == 0.004 and r.n_sections == 10
    assert abs(r.EI - 6.2 * np.pi * 2.5**4 / 64) < 1e-12 and abs(r.GJ - 2.4 * np.pi * 2.5**4 / 32) < 1e-12
    for f in dataclasses.fields(r):
        dataclasses.replace(r, **{f.name: getattr(r, f.name)})
    assert dataclasses.replace(r, bending_stiffness=5.0).EI == 5.0


@pytest.mark.parametrize(
    "name, value, unit",
    [
        ("gravity", (0.0, 0.0, -1e200), (0.0, 0.0, -1.0)),  # was: (0, 0, -0), a weightless robot
        ("gravity", (1.7e308, -1.7e308, 0.0), (0.5**0.5, -(0.5**0.5), 0.0)),
        ("gravity", (0.0, 3e-200, 4e-200), None),  # below the non-zero threshold: still rejected
        ("base_quaternion", (0.0, 1e200, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0)),  # was: (0, 0, 0, 0)
        ("base_quaternion", (1e300, 1e300, 1e300, 1e300), (0.5, 0.5, 0.5, 0.5)),
    ],
)
def test_huge_directions_normalise_without_overflow(name, value, unit):
    if unit is None:
        with pytest.raises(ValueError, match=f"{name} must be a non-zero"):
            tc.Robot(**{name: value})
        return
    got = getattr(tc.Robot(**{name: value}), name)
    assert all(np.isfinite(got)) and abs(float(np.linalg.norm(got)) - 1.0) < 1e-15
    assert np.allclose(got, unit, rtol=0, atol=1e-15)


def test_robot_takes_numpy_scalars_and_refuses_bools_and_non_vectors():
    import numpy as np

    r = tc.Robot(length=np.float32(1000.0), weight_per_length=np.float64(0.004), n_sections=np.int64(10))
    assert type(r.length) is float and r.length == 1000.0 and type(r.n_sections) is int
    for kw in (dict(n_sections=True), dict(length=True), dict(gravity=5.0), dict(base_position=None)):
        with pytest.raises(ValueError, match="Robot"):
            tc.Robot(**kw)


@pytest.mark.parametrize(
    "kw, scale",
    [
        (dict(length=1e300), "L²"),
        (dict(length=1e-300), "L²"),
        (dict(rod_diameter=1e-300), "EI"),
        (dict(bending_stiffness=1e-250), "EI"),
        (dict(young_modulus=1e250, rod_diameter=1e30), "EI"),
    ],
)
def test_robots_whose_scales_overflow_are_refused_at_construction(kw, scale):
    # valid fields whose products overflow or vanish failed deep inside solve (OverflowError,
    # ZeroDivisionError); now the Robot itself says which scale is out of range
    with pytest.raises(ValueError, match=f"out of range: {scale} ="):
        tc.Robot(**kw)


def test_a_negligible_weight_is_accepted_like_none():
    assert tc.Robot(weight_per_length=1e-250).weight_per_length == 1e-250
