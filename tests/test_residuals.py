"""Residuals and their structured Jacobians against autograd in the local chart q ⊗ Exp(δ)."""

import pytest
import torch

from tests.conftest import random_quaternions
from torchcont.model import quaternion as quat
from torchcont.model import rod
from torchcont.solver.banded import to_dense as densify
from torchcont.solver.residuals import RodProblem, State


def make_problem(formulation, B=2, n=5, seed=0, moment=True, rest=True):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    stiff = torch.rand(B, 3, generator=g, dtype=torch.float64) + 0.5
    kw = dict(formulation=formulation, n=n, stiffness=stiff, gravity_forces=r(B, n, 3))
    if formulation in ("kkt", "paper"):
        kw["target"] = 0.5 * r(B, 3)
    else:
        kw["tip_force"] = r(B, 3)
        kw["tip_moment"] = r(B, 3) if moment else torch.zeros(B, 3, dtype=torch.float64)
    if rest:
        kw["rest_curvature"] = 0.5 * r(B, n, 3)
    prob = RodProblem(**kw)
    q = random_quaternions(B, n, seed=seed)
    y = 0.3 * r(B, prob.n_globals)
    return prob, State(q, y)


def chart_residual(prob: RodProblem, state: State, b: int):
    """Residual of sample b as a function of (δ, y), in the chart at state.q (autograd only)."""
    n = prob.n
    q = state.q[b : b + 1]
    sub = prob.index(torch.tensor([b]))

    def energy(qq, y):
        forces = sub.gravity_forces + (y[None, None] if prob.formulation == "kkt" else -sub.tip_force[:, None])
        return (
            rod.elastic_energy(qq, 1.0 / n, sub.stiffness, sub.rest_curvature) + rod.potential(qq, 1.0 / n, forces)
        ).sum()

    def f(delta, y):
        d = delta.reshape(n, 3)
        d0 = torch.zeros_like(d, requires_grad=True)

        def pulled(dd):
            qn = quat.multiply(q[0, 1:], quat.exp_map(d + dd))
            return torch.cat((q[0, :1], qn))[None]

        qq = pulled(d0)
        (g,) = torch.autograd.grad(energy(qq, y), d0, create_graph=True)
        # chart gradient at δ: derivative w.r.t. δ itself, not the new point's chart
        e = torch.zeros_like(d, requires_grad=True)
        qq2 = torch.cat((q[0, :1], quat.multiply(q[0, 1:], quat.exp_map(d + e))))[None]
        (g,) = torch.autograd.grad(energy(qq2, y), e, create_graph=True)
        res = g
        if prob.formulation == "forward":
            tau = sub.tip_moment[0]
            eps = torch.zeros(3, dtype=torch.float64, requires_grad=True)
            qt = q[0, -1]
            a = quat.multiply(qt, quat.exp_map(d[-1] + eps))
            phi = 2 * quat.multiply(a, quat.conjugate(quat.multiply(qt, quat.exp_map(d[-1]))))[1:]
            (Q,) = torch.autograd.grad((tau * phi).sum(), eps, create_graph=True)
            res = torch.cat((res[:-1], (res[-1] - Q)[None]))
        out = [res.flatten()]
        if prob.formulation == "kkt":
            out.append(rod.element_displacements(qq2, 1.0 / n).sum(1)[0] - sub.target[0])
        return torch.cat(out)

    return f


@pytest.mark.parametrize("formulation", ["kkt", "forward"])
@pytest.mark.parametrize("n", [1, 4, 5])
def test_tangent_jacobian_matches_autograd(formulation, n):
    prob, state = make_problem(formulation, n=n)
    Fn, Ft, J = prob.evaluate(state)
    A = densify(J)
    for b in range(2):
        f = chart_residual(prob, state, b)
        delta = torch.zeros(n * 3, dtype=torch.float64, requires_grad=True)
        y = state.y[b].clone().requires_grad_(True)
        F = f(delta, y)
        assert torch.allclose(torch.cat((Fn[b].flatten(), Ft[b])), F.detach(), atol=1e-12)
        Jd, Jy = torch.autograd.functional.jacobian(f, (delta, y))
        ref = torch.cat((Jd, Jy), dim=1) if Jy.numel() else Jd
        assert torch.allclose(A[b], ref, atol=1e-10)


def test_kkt_jacobian_is_symmetric():
    prob, state = make_problem("kkt", n=6)
    _, _, J = prob.evaluate(state)
    A = densify(J)
    assert torch.allclose(A, A.mT, atol=1e-12)


def test_paper_jacobian_matches_autograd():
    prob, state = make_problem("paper", n=4, rest=False)
    Fn, Ft, J = prob.evaluate(state)
    A = densify(J)
    b, n = 1, 4
    sub = prob.index(torch.tensor([b]))

    def f(x):
        qq = torch.cat((state.q[b, :1], x.reshape(n, 4)))[None]
        Fn_, Ft_, _ = sub.evaluate(State(qq, state.y[b : b + 1]), jacobian=False)
        return torch.cat((Fn_.flatten(), Ft_.flatten()))

    ref = torch.autograd.functional.jacobian(f, state.q[b, 1:].flatten())
    assert torch.allclose(A[b], ref, atol=1e-11)
    # and the stationarity rows are the Euclidean gradient of E_t (autograd)
    qq = state.q[b : b + 1].clone().requires_grad_(True)
    E = (rod.elastic_energy(qq, 1 / n, sub.stiffness) + rod.potential(qq, 1 / n, sub.gravity_forces)).sum()
    (g,) = torch.autograd.grad(E, qq)
    assert torch.allclose(Fn[b, :, :4], g[0, 1:], atol=1e-12)
