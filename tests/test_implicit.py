"""Implicit gradients of solves (torchcont.solver.implicit) against central finite differences, float64.

Each test compares the gradient of a random linear functional of the outputs, projected on a
random direction of the inputs, with the central difference of the same functional along that
direction (one pair of solves), per sample and batched.
"""

import dataclasses

import pytest
import torch

import torchcont as tc
from torchcont.solver import backends, implicit

F64 = torch.float64
FREE_RTOL = 1e-6  # the acceptance level
CONTACT_RTOL = 1e-5  # the contact loop stops at 1e-10 mm here: the difference quotient is noisier
CONTACT = tc.LMConfig(contact=tc.ContactConfig(penetration_tol=1e-10, gap_tol=1e-10, max_outer=60))


def directional(fun, x0: torch.Tensor, eps: float, seed: int = 0):
    """(autograd derivative, central difference) of fun along a random direction at x0."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(x0.shape, generator=g, dtype=F64)
    x = x0.clone().requires_grad_(True)
    value = fun(x)
    (grad,) = torch.autograd.grad(value, x)
    with torch.no_grad():
        fd = (fun(x0 + eps * v) - fun(x0 - eps * v)) / (2 * eps)
    return float((grad * v).sum()), float(fd)


def weights(shape, seed=1):
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=F64)


def outputs(sol: tc.Solution, seed=1) -> torch.Tensor:
    """A random functional of positions, tip force and contact forces."""
    B = len(sol)
    return (
        (sol.positions * weights((B, sol.positions.shape[1], 3), seed)).sum()
        + (sol.tip_force * weights((B, 3), seed + 1)).sum()
        + (sol.contact_forces * weights(sol.contact_forces.shape, seed + 2)).sum()
    )


def assert_close(a: float, b: float, rtol: float) -> None:
    assert abs(a - b) <= rtol * max(abs(b), 1e-12), (a, b)


ROBOT = tc.Robot.paper()
TARGETS = torch.tensor([[300.0, 50.0, -800.0], [100.0, -200.0, -850.0]], dtype=F64)


@pytest.mark.parametrize("rows", [slice(0, 1), slice(0, 2)], ids=["one", "batched"])
def test_inverse_targets(rows, backend):
    P = TARGETS[rows]
    a, b = directional(lambda x: outputs(tc.solve(ROBOT, x, backend=backend)), P, 1e-3)
    assert_close(a, b, FREE_RTOL)


def test_forward_tip_force_and_moment():
    x0 = torch.tensor([[0.02, 0.01, 0.0, 2.0, 1.0, 0.5], [-0.01, 0.03, 0.01, -1.0, 0.5, 0.2]], dtype=F64)

    def fun(x):
        sol = tc.equilibrium(ROBOT, tip_force=x[:, :3], tip_moment=x[:, 3:])
        assert bool(sol.converged.all())
        return outputs(sol)

    a, b = directional(fun, x0, 1e-5)
    assert_close(a, b, FREE_RTOL)


def test_forward_rest_curvature_through_airbag_lengths():
    from torchcont.actuation import geometry

    lengths0 = 67.5 + 8.0 * weights((2, ROBOT.n_sections, 3), seed=5)

    def fun(lengths):
        rest = geometry.rest_curvature(ROBOT, lengths, n_elements=20)
        return outputs(tc.equilibrium(ROBOT, rest_curvature=rest))

    a, b = directional(fun, lengths0, 1e-3)
    assert_close(a, b, FREE_RTOL)


@pytest.mark.parametrize("kind", ["solve", "equilibrium"])
def test_robot_parameters(kind):
    x0 = torch.tensor([2.0, 4.0, 1.5, 0.1, 0.2, 0.3, 0.0, 1.0, 0.05, 0.0], dtype=F64)

    def fun(p):
        robot = implicit.parametrize(
            ROBOT,
            bending_stiffness=p[0] * 1e4,
            weight_per_length=p[1] * 1e-3,
            torsional_stiffness=p[2] * 1e4,
            base_position=p[3:6] * 100,
            base_quaternion=p[6:10],
        )
        if kind == "solve":
            return outputs(tc.solve(robot, TARGETS))
        return outputs(tc.equilibrium(robot, tip_force=torch.tensor([[0.01, 0.02, 0.0]], dtype=F64)))

    a, b = directional(fun, x0, 1e-5)
    assert_close(a, b, FREE_RTOL)


def _cylinder_solve(x: torch.Tensor, backend: str = "auto") -> tc.Solution:
    """x (B, 7): target (3), axis point (3), radius; axis direction of the paper's E3.1."""
    B = x.shape[0]
    cyl = tc.Cylinders.from_tensors(
        x[:, None, 3:6], torch.tensor([0.0, 1.0, 1.42], dtype=F64).expand(B, 1, 3), x[:, 6:7]
    )
    return tc.solve(ROBOT, x[:, :3], obstacles=cyl, config=CONTACT, backend=backend)


@pytest.mark.parametrize("rows", [[0], [1], [0, 1]], ids=["first", "second", "batched"])
def test_contact_touching(rows, backend):
    P = torch.tensor([[-50.0, 200.0, -500.0], [40.0, 100.0, -850.0]], dtype=F64)[rows]
    x0 = torch.cat((P, torch.tensor([0.0, 0.0, -377.9, 70.0], dtype=F64).expand(len(rows), 4)), 1)
    sol = _cylinder_solve(x0, backend)
    assert bool(sol.converged.all()) and bool((sol.contact_forces.norm(dim=-1) > 0).any(1).all())
    a, b = directional(lambda x: outputs(_cylinder_solve(x, backend)), x0, 1e-3)
    assert_close(a, b, CONTACT_RTOL)


def test_contact_not_touching():
    x0 = torch.tensor([[300.0, 50.0, -800.0, 500.0, 0.0, -377.9, 70.0]], dtype=F64)
    sol = _cylinder_solve(x0)
    assert bool(sol.converged.all()) and float(sol.contact_forces.abs().max()) == 0.0
    x = x0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(outputs(_cylinder_solve(x)), x)
    assert float(g[0, 3:].abs().max()) == 0.0  # a cylinder that is not touched has no influence
    a, b = directional(lambda x: outputs(_cylinder_solve(x)), x0, 1e-3)
    assert_close(a, b, FREE_RTOL)


def test_no_grad_inputs_return_plain_tensors():
    sol = tc.solve(ROBOT, TARGETS)
    assert not sol.positions.requires_grad


def test_unconverged_samples_get_zero_gradient():
    # the second target is out of reach: INFEASIBLE, its gradient is zero, the first one's is not
    P = torch.tensor([[300.0, 50.0, -800.0], [0.0, 0.0, -1200.0]], dtype=F64, requires_grad=True)
    sol = tc.solve(ROBOT, P)
    assert sol.status.tolist()[1] == int(tc.Status.INFEASIBLE)
    (g,) = torch.autograd.grad(sol.positions.sum(), P)
    assert float(g[1].abs().max()) == 0.0 and float(g[0].abs().max()) > 0


def test_parametrize_validation():
    with pytest.raises(ValueError, match="parametrize takes"):
        implicit.parametrize(ROBOT, young_modulus=torch.tensor(1.0))
    with pytest.raises(ValueError, match=r"must have shape \(3,\)"):
        implicit.parametrize(ROBOT, base_position=torch.zeros(2))
    with pytest.raises(TypeError, match="floating-point tensor"):
        implicit.parametrize(ROBOT, bending_stiffness=3.0)
    robot = implicit.parametrize(ROBOT, bending_stiffness=torch.tensor(5e3, dtype=F64))
    assert isinstance(robot, tc.Robot) and robot.EI == 5e3 and "tensors" not in robot.to_dict()


def test_paper_formulation_refused():
    P = TARGETS.clone().requires_grad_(True)
    with pytest.raises(ValueError, match="formulation='kkt'"):
        tc.solve(ROBOT, P, formulation="paper")


def test_contact_jacobian_matches_forward_mode_autograd():
    # the analytic J (solver's banded J + moving contact points and normals) against forward-mode
    # autograd of the whole residual, at converged contact solves
    P = torch.tensor([[-50.0, 200.0, -500.0], [40.0, 100.0, -850.0], [300.0, 50.0, -800.0]], dtype=F64)
    cyl = [tc.Cylinder.preset("paper-e3.1")]
    sol = tc.solve(ROBOT, P, obstacles=cyl, config=CONTACT)
    assert bool(sol.converged.all())
    args = dict(robot=ROBOT, targets=P, n_elements=20, obstacles=cyl, rest_curvature=None)
    inp = implicit._inputs("solve", sol, args)
    con = implicit._active_contacts(sol, inp.F_ref, 20)
    assert con is not None and bool(con.on.any(1).all())
    res = implicit._Residual(inp, sol.quaternions, -sol.tip_force / inp.F_ref[:, None], con)
    J, Ja = res.jacobian(), res.jacobian_autograd()
    # equal up to terms proportional to the residual the solver leaves (the charts differ there)
    assert float((J - Ja).abs().max()) <= 1e-6 * float(Ja.abs().max())


@pytest.mark.parametrize("kind", ["solve", "equilibrium"])
def test_compiled_free_jacobian_equals_torch_assembly(kind):
    from torchcont.solver import banded
    from torchcont.solver.residuals import State

    if kind == "solve":
        sol = tc.solve(ROBOT, TARGETS)
        args = dict(robot=ROBOT, targets=TARGETS, n_elements=20, rest_curvature=None)
        y = -sol.tip_force / ROBOT.EI  # any y: J depends on it through the tip multiplier's load
    else:
        f = torch.tensor([[0.01, 0.02, 0.0], [0.0, -0.01, 0.03]], dtype=F64)
        sol = tc.equilibrium(ROBOT, tip_force=f)
        args = dict(robot=ROBOT, tip_force=f, tip_moment=None, n_elements=20, rest_curvature=None)
        y = f.new_zeros(2, 0)
    inp = implicit._inputs(kind, sol, args)
    res = implicit._Residual(inp, sol.quaternions, y, None)
    problem = implicit.RodProblem(
        inp.formulation, 20, inp.stiffness, inp.gravity_forces, inp.target, inp.tip_force, inp.tip_moment
    )
    state = State(sol.quaternions, y)
    Jc = backends.COMPILED.jacobian(problem, state)
    a = banded.to_dense(Jc)
    b = banded.to_dense(problem.evaluate(state)[2])
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))
    assert res.jacobian().shape == a.shape
    # the O(n) compiled adjoint solve against the pivoted dense one, and against the torch backend's
    g = weights((2, a.shape[1]), seed=3)
    lam, ok = backends.COMPILED.adjoint(Jc, g)
    ref, ok_ref = backends.TORCH.adjoint(problem.evaluate(state)[2], g)
    assert bool(ok.all()) and bool(ok_ref.all())
    torch.testing.assert_close(lam, ref, rtol=1e-9, atol=1e-9 * float(ref.abs().max()))
    torch.testing.assert_close(a.mT @ lam[..., None], g[..., None], rtol=1e-9, atol=1e-9)


def test_compiled_adjoint_falls_back_to_pivoted_solve():
    """A symmetric J whose first pivot block is zero (block elimination without pivoting fails) is
    solved by the dense LU for that sample; a singular J gives ok False and zeros."""
    from torchcont.solver import banded

    B, n = 3, 2
    eye = torch.eye(3, dtype=F64)
    Jd = torch.zeros(B, n, 3, 3, dtype=F64)
    Ju = torch.zeros(B, n, 3, 3, dtype=F64)
    Ju[:, 0] = eye  # T = [[0, I], [I, 0]]
    Jt = weights((B, n, 3, 3), seed=4)
    Jd[0, 0], Jd[0, 1] = 4 * eye, 3 * eye  # sample 0: a plain positive definite T
    Jt[2] = 0.0  # sample 2: no border coupling, J singular
    J = banded.BandedJacobian(
        torch.cat((torch.zeros_like(Ju[:, :1]), Ju[:, :-1].mT), 1), Jd, Ju, Jt.mT, Jt, torch.zeros(B, 3, 3, dtype=F64)
    )
    g = weights((B, 3 * n + 3), seed=5)
    lam, ok = backends.COMPILED.adjoint(J, g)
    assert ok.tolist() == [True, True, False]
    A = banded.to_dense(J)
    torch.testing.assert_close((A.mT @ lam[..., None])[:2, :, 0], g[:2], rtol=1e-10, atol=1e-10)
    assert bool((lam[2] == 0).all())


def test_values_are_the_solvers():
    x0 = torch.tensor([[-50.0, 200.0, -500.0, 0.0, 0.0, -377.9, 70.0]], dtype=F64)
    plain = _cylinder_solve(x0)
    graded = _cylinder_solve(x0.clone().requires_grad_(True))
    for name in ("positions", "quaternions", "tip_force", "contact_forces", "curvature", "tip_error"):
        assert torch.equal(getattr(plain, name), getattr(graded, name).detach()), name
        assert getattr(graded, name).requires_grad, name


def test_forward_contact_tip_force_and_cylinder():
    robot = dataclasses.replace(ROBOT, bending_stiffness=1e6, torsional_stiffness=8e5)
    x0 = torch.tensor([[0.3, 0.0, -0.5, 60.0, 0.0, -700.0, 50.0], [0.5, 0.1, 0.0, 80.0, 0.0, -600.0, 40.0]], dtype=F64)

    def fun(x):
        B = x.shape[0]
        axis = torch.tensor([0.0, 1.0, 0.2], dtype=F64).expand(B, 1, 3)
        cyl = tc.Cylinders.from_tensors(x[:, None, 3:6], axis, x[:, 6:7])
        sol = tc.equilibrium(robot, tip_force=x[:, :3], obstacles=cyl, config=CONTACT)
        assert bool(sol.converged.all()) and bool((sol.contact_forces.norm(dim=-1) > 0).any(1).all())
        return outputs(sol)

    a, b = directional(fun, x0, 1e-3)
    assert_close(a, b, CONTACT_RTOL)


def _finite_cylinder_solve(x: torch.Tensor) -> tc.Solution:
    """x (B, 8): target (3), axis point (3), radius, length of a finite cylinder on E3.1's axis."""
    B = x.shape[0]
    cyl = tc.Cylinders.from_tensors(
        x[:, None, 3:6], torch.tensor([0.0, 1.0, 1.42], dtype=F64).expand(B, 1, 3), x[:, 6:7], x[:, 7:8]
    )
    return tc.solve(ROBOT, x[:, :3], obstacles=cyl, config=CONTACT)


def test_contact_on_the_rim_of_a_finite_cylinder():
    # a segment draped over the rounded rim: its point is the closest point of the finite cylinder,
    # not of the infinite axis (which left the row 0.29 mm off the surface and the gradient 0.7 % off)
    x0 = torch.tensor([[-42.212560725466915, -8.39996177934222, -372.1334575939436,
                        0.0, 150.0, -377.9 + 1.42 * 150, 70.0, 300.0]], dtype=F64)  # fmt: skip
    sol = _finite_cylinder_solve(x0)
    n = sol.quaternions.shape[1] - 1
    assert bool(sol.converged.all()) and float(sol.contact_multipliers[..., n:].max()) > 0  # a segment contact
    for seed in range(2):
        a, b = directional(lambda x, s=seed: outputs(_finite_cylinder_solve(x), s), x0, 1e-3, seed)
        assert_close(a, b, CONTACT_RTOL)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_phi_normal_derivatives_are_finite_on_the_axis(dtype):
    # the centre of a cap: ρ = 0, where a clamp at 1e-300 underflowed to 0 in float32 (NaN in reverse mode)
    p, a = torch.zeros(3, dtype=dtype), torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    R, H, Q = (torch.tensor(v, dtype=dtype) for v in (5.0, 4.0, 1.0))

    def f(x):
        phi, normal = implicit._phi_normal(x, p, a, R, H, Q)
        return torch.cat((phi[None], normal))

    J = torch.autograd.functional.jacobian(f, torch.tensor([0.0, 0.0, 4.0], dtype=dtype))
    assert bool(torch.isfinite(J).all())
    assert torch.allclose(J[0], torch.tensor([0.0, 0.0, 1.0], dtype=dtype))  # ∇φ on the cap: its normal


def test_the_calibration_docs_snippet_gives_the_finite_difference_gradient():
    """docs/calibration.md's example runs verbatim, converges and its EI gradient matches a central difference
    (with EI raised alone its answer was UNSTABLE and every gradient silently zero)."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "calibration.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    scope: dict = {}
    exec(code, scope)
    EI, GJ, target = scope["EI"], scope["GJ"], scope["target"]
    h = 1e2

    def force(ei):
        robot = implicit.parametrize(tc.Robot.paper(), bending_stiffness=ei, torsional_stiffness=GJ)
        return float(tc.solve(robot, target.detach()).tip_force.norm())

    fd = (force(EI.detach() + h) - force(EI.detach() - h)) / (2 * h)
    assert float(EI.grad) != 0.0 and float(EI.grad) == pytest.approx(fd, rel=1e-4)
    assert target.grad.abs().max() > 0
