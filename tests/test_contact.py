"""Contact rows of the residual (Eqs. 34–38, 48) against autograd, and the contact solver."""

import dataclasses

import pytest
import torch

from tests.test_residuals import make_problem
from torchcont import quaternion as quat
from torchcont import rod
from torchcont.banded import to_dense
from torchcont.residuals import State


def with_contacts(formulation, B=2, n=5, seed=0):
    prob, st = make_problem(formulation, B=B, n=n, seed=seed, moment=False)
    g = torch.Generator().manual_seed(seed + 1)
    spots = [(1, 0.3), (3, 1.0), (n - 1, 0.7)]
    m = len(spots)
    W = torch.zeros(B, m, n, dtype=torch.float64)
    for c, (e, t) in enumerate(spots):
        W[:, c, :e] = 1.0
        W[:, c, e] = t
    N = torch.nn.functional.normalize(torch.randn(B, m, 3, generator=g, dtype=torch.float64), dim=-1)
    prob = dataclasses.replace(
        prob,
        contact_weights=W,
        contact_normals=N,
        contact_offsets=0.1 * torch.randn(B, m, generator=g, dtype=torch.float64),
        contact_multipliers=torch.rand(B, m, generator=g, dtype=torch.float64),
        contact_rho=torch.tensor([2.0, 50.0], dtype=torch.float64)[:B],
    )
    y = 0.3 * torch.randn(B, prob.n_globals, generator=g, dtype=torch.float64)
    return prob, State(st.q, y)


def chart_residual(prob, state, b):
    """Residual of sample b as a function of (δ, y) in the chart at state.q, by autograd of the
    potential E_e + Σ Φ·d − Σ_c f_c n_c·r_c (the contact forces' virtual work, Eq. 34)."""
    n, h0 = prob.n, prob.n_tip
    q = state.q[b : b + 1]
    sub = prob.index(torch.tensor([b]))

    def pulled(d):
        return torch.cat((q[0, :1], quat.multiply(q[0, 1:], quat.exp_map(d))))[None]

    def f(delta, y):
        d = delta.reshape(n, 3)
        e = torch.zeros_like(d, requires_grad=True)
        qq = pulled(d + e)
        base = sub.gravity_forces + (y[None, None, :3] if prob.formulation == "kkt" else -sub.tip_force[:, None])
        disp = rod.element_displacements(qq, 1.0 / n)[0]  # (n, 3)
        r_c = sub.contact_weights[0] @ disp  # (m, 3)
        fc = y[h0:]
        E = rod.elastic_energy(qq, 1.0 / n, sub.stiffness, sub.rest_curvature).sum()
        E = E + rod.potential(qq, 1.0 / n, base).sum() - (fc[:, None] * sub.contact_normals[0] * r_c).sum()
        (grad,) = torch.autograd.grad(E, e, create_graph=True)
        out = [grad.flatten()]
        if prob.formulation == "kkt":
            out.append(disp.sum(0) - sub.target[0])
        gap = (sub.contact_normals[0] * r_c).sum(-1) - sub.contact_offsets[0]
        lam, rho = sub.contact_multipliers[0], sub.contact_rho[0]
        out.append((fc - torch.clamp(lam - rho * gap, min=0.0)) / rho)  # semismooth AL row
        return torch.cat(out)

    return f


@pytest.mark.parametrize("formulation", ["kkt", "forward"])
def test_contact_residual_and_jacobian_match_autograd(formulation):
    prob, state = with_contacts(formulation)
    Fn, Ft, J = prob.evaluate(state)
    A = to_dense(J)
    n = prob.n
    for b in range(2):
        f = chart_residual(prob, state, b)
        delta = torch.zeros(n * 3, dtype=torch.float64, requires_grad=True)
        y = state.y[b].clone().requires_grad_(True)
        F = f(delta, y)
        assert torch.allclose(torch.cat((Fn[b].flatten(), Ft[b])), F.detach(), atol=1e-12)
        Jd, Jy = torch.autograd.functional.jacobian(f, (delta, y))
        assert torch.allclose(A[b], torch.cat((Jd, Jy), dim=1), atol=1e-10)
    engaged = prob.contact_engaged(rod.element_displacements(state.q, 1.0 / n))
    assert engaged.any() and not engaged.all()  # both branches of the row were checked


def test_contacts_make_the_forward_model_non_conservative():
    prob, _ = with_contacts("forward")
    assert not prob.conservative
