"""The model against references it did not write (tests/references.py)."""

import dataclasses
import math

import numpy as np
import pytest
import torch

import torchcont as tc
from tests import references as ref

# Horizontal cantilever along +x (rotation of π/2 about y maps the tangent e3 to e1), weightless.
HORIZONTAL = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
CANTILEVER = tc.Robot(weight_per_length=0.0, base_quaternion=HORIZONTAL, bending_stiffness=1e4, torsional_stiffness=8e3)
L = CANTILEVER.length


def tip_under_load(alpha: float, n: int) -> np.ndarray:
    P = alpha * CANTILEVER.EI / L**2
    sol = tc.equilibrium(CANTILEVER, tip_force=[0.0, 0.0, -P], n_elements=n)
    assert sol.converged.all(), sol.status
    return sol.tip[0].numpy()


@pytest.mark.parametrize("alpha", sorted(ref.BISSHOPP_DRUCKER_TABLE))
@pytest.mark.parametrize("n", [20, 40])
def test_bisshopp_drucker_large_deflection(alpha, n):
    dv, dh, _ = ref.tip_loaded_cantilever(alpha)
    tip = tip_under_load(alpha, n)
    err = math.hypot(tip[0] - L * (1 - dh), tip[2] + L * dv)
    assert err <= ref.TIP_TOLERANCE[n] * L, f"α={alpha} n={n}: tip error {err:.4f} mm"
    assert abs(tip[1]) < 1e-9


def test_quadrature_reproduces_the_published_table():
    for alpha, (v, h) in ref.BISSHOPP_DRUCKER_TABLE.items():
        dv, dh, _ = ref.tip_loaded_cantilever(alpha)
        assert abs(dv - v) < 1e-5 and abs(dh - h) < 1e-5


def test_discretisation_error_is_second_order():
    dv, dh, _ = ref.tip_loaded_cantilever(3.0)
    exact = np.array([L * (1 - dh), 0.0, -L * dv])
    ns = [10, 20, 40, 80]
    errs = [np.linalg.norm(tip_under_load(3.0, n) - exact) for n in ns]
    slope = -np.polyfit(np.log(ns), np.log(errs), 1)[0]
    assert 1.8 < slope < 2.2, (errs, slope)


def test_self_weight_cantilever_against_bvp():
    beta = 3.0  # wL³/EI
    robot = dataclasses.replace(CANTILEVER, weight_per_length=beta * CANTILEVER.EI / L**3)
    x, z = ref.self_weight_cantilever(beta)
    for n, tol in ((20, 1e-3), (40, 5e-4)):
        sol = tc.equilibrium(robot, n_elements=n)
        assert sol.converged.all()
        tip = sol.tip[0].numpy()
        assert math.hypot(tip[0] - x * L, tip[2] - z * L) <= tol * L


@pytest.mark.parametrize("turns", [0.25, 0.5, 0.9])
def test_pure_end_moment_gives_an_arc(turns):
    kappa = 2 * math.pi * turns / L
    robot = CANTILEVER
    x, z = ref.arc_under_end_moment(kappa, L)
    errs = []
    for n in (20, 40, 80):
        sol = tc.equilibrium(robot, tip_moment=[0.0, robot.EI * kappa, 0.0], n_elements=n)
        assert sol.converged.all()
        w = sol.curvature[0]
        # uniform bending about the body y axis, no torsion, no out-of-plane bending: an arc
        assert torch.allclose(w[:, 1], w[:, 1].mean().expand(n), rtol=1e-9)
        # discrete moment balance EI·ω·cos(θ/2) = M with sin(θ/2) = ω·l/2 (θ: turn per element)
        wy, half = w[:, 1].mean().item(), w[:, 1].mean().item() * L / n / 2
        assert abs(wy * math.sqrt(1 - half * half) / kappa - 1.0) < 1e-9
        assert w[:, [0, 2]].abs().max() < 1e-12
        tip = sol.tip[0].numpy()
        errs.append(math.hypot(tip[0] - x, tip[2] - z))
    # the discrete arc converges to the exact one at second order
    assert errs[1] <= 2e-3 * L * (turns / 0.5) ** 2
    assert 3.6 < errs[0] / errs[1] < 4.4 and 3.6 < errs[1] / errs[2] < 4.4, errs


def test_small_deflection_matches_linear_beam_theory(backend):
    P = 1e-4 * CANTILEVER.EI / L**2
    sol = tc.equilibrium(CANTILEVER, tip_force=[0.0, 0.0, -P], n_elements=20, backend=backend)
    delta = -sol.tip[0, 2].item()
    lin = ref.linear_tip_deflection(P, L, CANTILEVER.EI)
    assert abs(delta - lin) / lin < 2e-3  # O(n⁻²) discretisation error, exact in the limit


def _random_rotation(seed):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(4, generator=g, dtype=torch.float64)
    return q / q.norm()


def test_whole_problem_is_rotation_and_translation_invariant(backend):
    from torchcont.model import quaternion as quat

    robot = tc.Robot.paper()
    targets = torch.tensor([[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0]], dtype=torch.float64)
    sol = tc.solve(robot, targets, backend=backend)
    qR = _random_rotation(4)
    R = quat.rotation_matrix(qR)
    t = torch.tensor([10.0, -20.0, 5.0], dtype=torch.float64)
    moved = dataclasses.replace(
        robot,
        base_position=tuple(t.tolist()),
        base_quaternion=tuple(quat.multiply(qR, torch.tensor(robot.base_quaternion, dtype=torch.float64)).tolist()),
        gravity=tuple((R @ torch.tensor(robot.gravity, dtype=torch.float64)).tolist()),
    )
    sol2 = tc.solve(moved, targets @ R.T + t, backend=backend)
    assert sol.converged.all() and sol2.converged.all()
    assert torch.allclose(sol2.positions, sol.positions @ R.T + t, atol=1e-7)
    assert torch.allclose(sol2.tip_force, sol.tip_force @ R.T, atol=1e-9)


def _forward_hessian_min_eig(robot, sol):
    """Smallest eigenvalue of the forward problem's Hessian at ``sol`` under its own tip force."""
    from torchcont.solver.banded import to_dense as densify
    from torchcont.solver.inputs import robot_tensors, scaled_loads
    from torchcont.solver.residuals import RodProblem, State

    F_ref = robot.EI / L**2 + robot.weight_per_length * L + sol.tip_force.norm(dim=-1)
    _, _, g, D = robot_tensors(robot, torch.float64, torch.device("cpu"))
    gf, st = scaled_loads(robot, sol.curvature.shape[1], F_ref, g, D, torch.float64, "cpu")
    prob = RodProblem("forward", sol.curvature.shape[1], st, gf, tip_force=sol.tip_force / F_ref[:, None])
    _, _, J = prob.evaluate(State(sol.quaternions, torch.zeros(len(sol), 0, dtype=torch.float64)))
    return torch.linalg.eigvalsh(densify(J))[:, 0]


@pytest.mark.parametrize("which", ["stiff", "paper"])
def test_solve_and_equilibrium_agree(which, backend):
    # Round trip: a dead tip load → stable equilibrium → its tip as target → solve returns the
    # same shape and the same tip force; and that force fed back to equilibrium gives the shape.
    if which == "stiff":
        robot = CANTILEVER
        forces = torch.tensor([[0.0, 0.0, -0.02], [0.01, 0.015, -0.03]], dtype=torch.float64)
    else:
        robot = tc.Robot.paper()
        forces = torch.tensor([[1.0, 0.0, -0.5], [0.6, -0.9, 0.8]], dtype=torch.float64)
    fwd = tc.equilibrium(robot, tip_force=forces, backend=backend)
    assert fwd.converged.all()
    assert (_forward_hessian_min_eig(robot, fwd) > 0).all()
    sol = tc.solve(robot, fwd.tip, backend=backend)
    assert sol.converged.all()
    assert torch.allclose(sol.tip_force, forces, atol=1e-7)
    assert torch.allclose(sol.positions, fwd.positions, atol=1e-5)
    back = tc.equilibrium(robot, tip_force=sol.tip_force, backend=backend)
    assert torch.allclose(back.positions, sol.positions, atol=1e-5)


def test_forward_model_selects_the_stable_equilibrium(backend):
    # A slack target: the held shape is a U whose last elements would buckle under the same dead
    # load. solve is displacement control; equilibrium is load control and must find a minimum.
    robot = tc.Robot.paper()
    target = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64)
    # (the straight start's own answer: since issue #23 solve replaces it, as it is not stable even
    # with the tip held, by the hanging-chain start's)
    sol = tc.solve(robot, target, init="straight", backend=backend, _stabilise=False)
    assert (_forward_hessian_min_eig(robot, sol) < 0).all()
    assert (_forward_hessian_min_eig(robot, tc.solve(robot, target, init="straight", backend=backend)) > 0).all()
    fwd = tc.equilibrium(robot, tip_force=sol.tip_force, backend=backend)
    assert fwd.converged.all()
    assert (_forward_hessian_min_eig(robot, fwd) > 0).all()
    # and the held shape is still an equilibrium of the forward model (zero iterations from it), an
    # unstable one: UNSTABLE (issue #23; without the fallbacks nothing pushes it off)
    again = tc.equilibrium(
        robot, tip_force=sol.tip_force, init=sol, config=tc.LMConfig(continuation=0), backend=backend
    )
    assert (again.status == tc.Status.UNSTABLE).all() and (again.iterations == 0).all()
    # The inverse problem has both branches. The default start (the hanging chain) finds the one
    # that is also stable under load control: the round trip closes.
    stable = tc.solve(robot, target, backend=backend)
    assert (_forward_hessian_min_eig(robot, stable) > 0).all()
    fwd2 = tc.equilibrium(robot, tip_force=stable.tip_force, backend=backend)
    assert torch.allclose(fwd2.positions, stable.positions, atol=1e-5)


@pytest.mark.parametrize("n", [5, 10, 20, 40, 70, 100])
def test_model_error_at_solver_tolerance_for_every_n(n):
    robot = tc.Robot.paper()
    targets = torch.tensor([[300.0, 0.0, -800.0], [-400.0, 300.0, -500.0], [0.0, 500.0, -700.0]], dtype=torch.float64)
    sol = tc.solve(robot, targets, n_elements=n)
    assert sol.converged.all(), sol.status
    assert sol.tip_error.max() <= 1e-6


def test_solve_tip_force_balances_a_stiff_weightless_rod(backend):
    # weightless cantilever bent by the tip force found by solve: equilibrium reproduces the target
    target = torch.tensor([[700.0, 0.0, -550.0]], dtype=torch.float64)
    sol = tc.solve(CANTILEVER, target, backend=backend)
    assert sol.converged.all()
    # the held shape is an equilibrium under its tip force as a dead load (no fallbacks: as it is)
    fwd = tc.equilibrium(
        CANTILEVER, tip_force=sol.tip_force, init=sol, config=tc.LMConfig(continuation=0), backend=backend
    )
    assert torch.allclose(fwd.tip, target, atol=1e-6)
    # but not a stable one under that load (this force pulls the tip up and back): by default the
    # forward model leaves it for a minimum of the energy
    assert (_forward_hessian_min_eig(CANTILEVER, sol) < 0).all()
    stable = tc.equilibrium(CANTILEVER, tip_force=sol.tip_force, init=sol, backend=backend)
    assert stable.converged.all() and (_forward_hessian_min_eig(CANTILEVER, stable) > 0).all()
