"""Section geometry (torchcont/actuation/geometry.py) against closed forms and independent geometry."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchcont as tc
from torchcont.actuation import geometry as geo
from torchcont.model import quaternion as quat
from torchcont.model import rod

G = geo.AirbagGeometry()
ROBOT = tc.Robot.paper()
WEIGHTLESS = dataclasses.replace(ROBOT, weight_per_length=0.0, bending_stiffness=1e4, torsional_stiffness=8e3)
L, S = ROBOT.length, ROBOT.n_sections
LS = L / S


def arc_quaternions(kappa: float, phi: float, n: int, q0=ROBOT.base_quaternion) -> torch.Tensor:
    """Constant-curvature arc built by hand: the tangent turns toward body direction (cos φ, sin φ, 0).

    With d3' = ω × d3 = (ω_y, −ω_x, 0) in body coordinates, ω = κ(−sin φ, cos φ, 0).
    """
    q0 = torch.tensor(q0, dtype=torch.float64)
    w = kappa * torch.tensor([-math.sin(phi), math.cos(phi), 0.0], dtype=torch.float64)
    s = torch.arange(n + 1, dtype=torch.float64)[:, None] * (L / n)
    return quat.multiply(q0.expand(n + 1, 4), quat.exp_map(s * w))[None]


def offset_curve_lengths(q: torch.Tensor, robot: tc.Robot, rho: float) -> torch.Tensor:
    """Independent geometry: length of the polyline through the airbag attachment points
    r_i + ρ·R(q_i)·(cos θ_j, sin θ_j, 0) minus the backbone polyline, summed per section (B, S, 3)."""
    n = q.shape[1] - 1
    r = rod.positions(q, robot.length / n, torch.zeros(3, dtype=q.dtype))
    R = quat.rotation_matrix(q)
    out = []
    for th in G.angles:
        nj = torch.tensor([math.cos(th), math.sin(th), 0.0], dtype=q.dtype)
        p = r + rho * R @ nj
        out.append((p.diff(dim=1).norm(dim=-1) - r.diff(dim=1).norm(dim=-1)).reshape(q.shape[0], S, -1).sum(-1))
    return torch.stack(out, -1)


@pytest.mark.parametrize("phi", [0.0, 0.7, 2.0 * math.pi / 3, 4.0])
@pytest.mark.parametrize("n", [10, 20, 40])
def test_constant_curvature_arc_gives_the_closed_form_lengths(phi, n):
    kappa = 1.5e-2
    out = geo.airbag_lengths(ROBOT, arc_quaternions(kappa, phi, n))
    # closed form: ℓ_j = ℓ_n − ρ_a·κ·ℓ_s·cos(θ_j − φ), the same in every section
    expected = torch.tensor([G.neutral_length - G.radial_offset * kappa * LS * math.cos(t - phi) for t in G.angles])
    assert torch.allclose(out.lengths[0], expected.expand(S, 3).double(), atol=1e-10)
    assert torch.allclose(out.bending[0, :, 2], torch.zeros(S, dtype=torch.float64), atol=1e-12)  # no twist
    assert bool(out.feasible[0]) and not bool(out.clipped[0])


def test_bending_toward_an_airbag_shortens_it_and_lengthens_the_others():
    for j, th in enumerate(G.angles):
        out = geo.airbag_lengths(ROBOT, arc_quaternions(1e-2, th, 20))
        ell = out.lengths[0, 0]
        assert ell[j] < G.neutral_length - 1.0
        assert all(ell[k] > G.neutral_length for k in range(3) if k != j)
        assert int(ell.argmin()) == j


def test_lengths_match_the_offset_curve_of_a_solved_shape():
    """Independent of Eq. G1: measure the airbags' paths on solved configurations (n = 200)."""
    robot = dataclasses.replace(ROBOT, bending_stiffness=3e4, torsional_stiffness=2.4e4)
    sol = tc.solve(robot, [[300.0, 200.0, -800.0], [-400.0, 100.0, -700.0]], n_elements=200)
    assert sol.converged.all()
    measured = offset_curve_lengths(sol.quaternions, robot, G.radial_offset)
    out = geo.airbag_lengths(robot, sol)
    assert measured.abs().max() > 1.0  # the test is not trivial: sections are bent
    assert torch.allclose(out.lengths - G.neutral_length, measured, atol=2e-3)


def test_curvature_from_the_solution_agrees_with_element_rotations():
    sol = tc.solve(ROBOT, [[300.0, 0.0, -800.0]], n_elements=20)
    theta = geo.element_rotations(sol.quaternions)
    # discrete curvature (2/l)·sin(θ/2)·axis (docs/model.md)
    lr = L / 20
    a = theta.norm(dim=-1, keepdim=True)
    assert torch.allclose(sol.curvature, theta * torch.sin(a / 2) / (a / 2) / lr, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=2), st.floats(-10.0, 10.0))
def test_lengths_bending_round_trip(bend, common):
    theta = torch.tensor([bend[0], bend[1], 0.0], dtype=torch.float64)
    ell = geo.lengths_from_bending(theta, G)
    assert abs(float(ell.mean()) - G.neutral_length) < 1e-10  # the backbone is inextensible
    assert torch.allclose(geo.bending_from_lengths(ell, G), theta, atol=1e-12)
    # a common-mode change is invisible to the bending and reported separately
    assert torch.allclose(geo.bending_from_lengths(ell + common, G), theta, atol=1e-12)
    assert abs(float(geo.section_common_mode(ell + common, G)) - common) < 1e-10


def test_rest_curvature_of_an_arc_and_weightless_equilibrium_reproduces_it_exactly():
    kappa, phi, n = 1.2e-2, 0.4, 20
    q_arc = arc_quaternions(kappa, phi, n)
    lengths = geo.airbag_lengths(ROBOT, q_arc).lengths
    w0 = geo.rest_curvature(ROBOT, lengths, n_elements=n)
    assert w0.shape == (1, n, 3)
    assert torch.allclose(w0, rod.curvature(q_arc, L / n), atol=1e-13)  # constant, the arc's discrete curvature
    sol = tc.equilibrium(WEIGHTLESS, rest_curvature=w0, n_elements=n)
    assert sol.converged.all()
    assert torch.allclose(sol.quaternions * sol.quaternions[..., :1].sign(), q_arc * q_arc[..., :1].sign(), atol=1e-9)
    # and the shape is the circle: hanging along −z with d1 = +x, bending toward (cos φ, sin φ) in (x, −y)
    chord = (1 - math.cos(kappa * L)) / kappa
    exact = torch.tensor([chord * math.cos(phi), -chord * math.sin(phi), -math.sin(kappa * L) / kappa])
    assert (sol.tip[0] - exact.double()).norm() < 1.0  # O(n⁻²) discretisation of the positions (Eq. 26)
    # the round trip lengths → rest curvature → forward shape → lengths closes
    back = geo.airbag_lengths(WEIGHTLESS, sol).lengths
    assert torch.allclose(back, lengths, atol=1e-7)


def test_varying_lengths_round_trip_through_the_weightless_forward_model():
    g = torch.Generator().manual_seed(3)
    theta = 0.8 * (torch.rand(2, S, 3, generator=g, dtype=torch.float64) - 0.5)
    theta[..., 2] = 0.0
    lengths = geo.lengths_from_bending(theta, G)
    for n in (10, 30):
        w0 = geo.rest_curvature(ROBOT, lengths, n_elements=n)
        assert torch.allclose(
            w0.reshape(2, S, n // S, 3), w0.reshape(2, S, n // S, 3)[:, :, :1].expand(-1, -1, n // S, -1)
        )
        sol = tc.equilibrium(WEIGHTLESS, rest_curvature=w0, n_elements=n)
        assert sol.converged.all()
        assert torch.allclose(geo.airbag_lengths(WEIGHTLESS, sol).lengths, lengths, atol=1e-7)


def test_infeasible_lengths_are_reported_and_clipped_only_on_request():
    kappa = 1.05 * G.max_bend_angle() / LS  # just beyond the worst-direction limit
    q = arc_quaternions(kappa, 0.0, 20)  # toward airbag 0: it needs less than 35 mm
    out = geo.airbag_lengths(ROBOT, q)
    assert not bool(out.feasible[0]) and not bool(out.clipped[0])
    assert (out.lengths[0, :, 0] < G.min_length).all()  # not clipped silently
    assert (~out.feasible_mask[0, :, 0]).all() and out.feasible_mask[0, :, 1:].all()
    c = geo.airbag_lengths(ROBOT, q, clip=True)
    assert bool(c.clipped[0]) and not bool(c.feasible[0])
    assert torch.allclose(c.lengths[0, :, 0], torch.full((S,), G.min_length, dtype=torch.float64))
    assert torch.equal(c.raw_lengths, out.raw_lengths)
    assert "too short" in c.table() and "INFEASIBLE" in c.table()
    # just inside the limit: feasible
    inside = geo.airbag_lengths(ROBOT, arc_quaternions(0.99 * G.max_bend_angle() / LS, 0.0, 20))
    assert bool(inside.feasible[0])


def test_max_bend_angle_matches_the_lengths():
    for worst, phi in ((True, 0.0), (True, math.pi / 3), (False, math.pi / 6)):  # toward 0, away from 2, 30° off 0
        theta = G.max_bend_angle(worst)
        ell = geo.lengths_from_bending(
            theta * torch.tensor([-math.sin(phi), math.cos(phi), 0.0], dtype=torch.float64), G
        )
        assert abs(float(ell.min()) - G.min_length) < 1e-9 or abs(float(ell.max()) - G.max_length) < 1e-9
        assert float(ell.min()) >= G.min_length - 1e-9 and float(ell.max()) <= G.max_length + 1e-9


def test_default_geometry_covers_solved_configurations_of_the_workspace():
    """Most solved shapes of the paper robot over the reachable workspace fit the 35–100 mm stroke."""
    g = torch.Generator().manual_seed(0)
    d = torch.randn(60, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    d[:, 2] = -d[:, 2].abs()
    P = d * (0.3 + 0.65 * torch.rand(60, 1, generator=g, dtype=torch.float64)) * L
    sol = tc.solve(ROBOT, P)
    assert sol.converged.all()
    out = geo.airbag_lengths(ROBOT, sol)
    assert out.feasible.double().mean() >= 0.95


def test_gravity_moments_make_the_solved_shape_an_equilibrium_without_tip_force():
    robot = dataclasses.replace(ROBOT, bending_stiffness=1e5, torsional_stiffness=8e4)
    sol = tc.solve(robot, [[300.0, 100.0, -800.0], [500.0, 0.0, -600.0]])
    n = 20
    D = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=torch.float64)
    gvec = torch.tensor(robot.gravity, dtype=torch.float64)
    Phi = rod.element_forces(n, robot.weight_per_length, L, gvec, torch.zeros(2, 3, dtype=torch.float64))
    P = quat.right_basis(sol.quaternions)

    def tangent_gradient(rest):
        q = sol.quaternions.clone().requires_grad_(True)
        E = rod.elastic_energy(q, L / n, D, rest) + rod.potential(q, L / n, Phi)
        (gr,) = torch.autograd.grad(E.sum(), q)
        return torch.einsum("bnik,bni->bnk", P, gr)[:, 1:]

    w0 = rod.curvature(sol.quaternions, L / n) - geo.gravity_moments(robot, sol) / D
    assert tangent_gradient(None).abs().max() > 10.0  # without compensation gravity is not balanced
    assert tangent_gradient(w0).abs().max() < 1e-9


def test_model_error_compensated_stiff_robot_is_small_and_geometric_default_robot_hangs():
    targets = [[300.0, 0.0, -800.0], [200.0, -200.0, -900.0]]
    stiff = dataclasses.replace(ROBOT, bending_stiffness=1e6, torsional_stiffness=8e5)
    comp = geo.model_error(stiff, targets, mode="gravity_compensated")
    assert comp.forward.converged.all() and comp.lengths.feasible.all()
    assert (comp.error < 10.0).all()  # only the section averaging of ω0 is left (measured ≈ 1–3 mm)
    geom = geo.model_error(ROBOT, targets, mode="geometric")
    assert geom.forward.converged.all()
    assert (geom.error > 100.0).all()  # the floppy backbone cannot hold the shape against gravity
    # the paper robot's compensated rest shape is far beyond any airbag stroke
    floppy = geo.model_error(ROBOT, targets, mode="gravity_compensated")
    assert not floppy.lengths.feasible.any()
    assert "e_m" in comp.summary()


def test_bad_input_is_rejected_with_clear_messages():
    q = arc_quaternions(1e-3, 0.0, 20)
    with pytest.raises(ValueError, match="multiple of robot.n_sections"):
        geo.airbag_lengths(ROBOT, arc_quaternions(1e-3, 0.0, 15))
    with pytest.raises(ValueError, match=r"shape \(B, n\+1, 4\)"):
        geo.airbag_lengths(ROBOT, q[0])
    with pytest.raises(ValueError, match="mode must be one of"):
        geo.airbag_lengths(ROBOT, q, mode="magic")
    with pytest.raises(ValueError, match=r"lengths must have shape \(B, 10, 3\)"):
        geo.rest_curvature(ROBOT, np.zeros((1, 9, 3)))
    with pytest.raises(ValueError, match="NaN"):
        geo.rest_curvature(ROBOT, np.full((1, 10, 3), np.nan))
    with pytest.raises(ValueError, match="multiple of robot.n_sections"):
        geo.rest_curvature(ROBOT, np.full((1, 10, 3), 67.5), n_elements=25)
    with pytest.raises(ValueError, match="neutral_length"):
        geo.AirbagGeometry(neutral_length=120.0)
    with pytest.raises(ValueError, match="radial_offset"):
        geo.AirbagGeometry(radial_offset=0.0)


def test_gravity_moments_with_node_forces():
    robot = dataclasses.replace(ROBOT, bending_stiffness=1e5, torsional_stiffness=8e4)
    n = 20
    D = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=torch.float64)
    # a shape that is an equilibrium under gravity and a real tip load: no rest curvature is needed
    f = torch.tensor([[0.8, -0.3, 0.5]], dtype=torch.float64)
    sol = tc.equilibrium(robot, tip_force=f, n_elements=n)
    assert sol.converged.all()
    nodes = torch.zeros(1, n + 1, 3, dtype=torch.float64)
    nodes[:, -1] = f
    w0 = rod.curvature(sol.quaternions, L / n) - geo.gravity_moments(robot, sol, nodes) / D
    assert w0.abs().max() < 1e-9
    # arbitrary forces on every node: stationarity of E − Σ f_k·r_k with the compensated ω0 (autograd)
    g = torch.Generator().manual_seed(1)
    nodes = torch.randn(1, n + 1, 3, generator=g, dtype=torch.float64) * 0.2
    w0 = rod.curvature(sol.quaternions, L / n) - geo.gravity_moments(robot, sol, nodes) / D
    gvec = torch.tensor(robot.gravity, dtype=torch.float64)
    Phi = rod.element_forces(n, robot.weight_per_length, L, gvec, torch.zeros(1, 3, dtype=torch.float64))
    q = sol.quaternions.clone().requires_grad_(True)
    r = rod.positions(q, L / n, torch.zeros(3, dtype=torch.float64))
    E = rod.elastic_energy(q, L / n, D, w0) + rod.potential(q, L / n, Phi) - (nodes[:, 1:] * r[:, 1:]).sum()
    (gr,) = torch.autograd.grad(E.sum(), q)
    tangent = torch.einsum("bnik,bni->bnk", quat.right_basis(sol.quaternions), gr)[:, 1:]
    assert tangent.abs().max() < 1e-9
    with pytest.raises(ValueError, match="node_forces must have shape"):
        geo.gravity_moments(robot, sol, nodes[:, 1:])
