"""Hand-written derivatives and the paper's assembled form against autograd (float64)."""

import torch
from torch import Tensor

from torchcont.model import quaternion as quat
from torchcont.model import rod


def assembled_gradient(q: Tensor, element_length: float, stiffness: Tensor, forces: Tensor) -> Tensor:
    """The paper's assembled form q_aᵀK + f_gᵀU of Eqs. 20–31, with l_r restored (seed note 2).

    K_i = l_r·Φᵀ Γ_iᵀ Dᵀ (Γ_i Φ − Γ'_i Ψ) (Eq. 22, 8×8 per element), assembled with overlapping
    4×4 blocks into the 4(n+1)×4(n+1) matrix K (Eq. 24); the load term is written through the
    element forces: Σ_i Φ_iᵀ ∂d_i/∂q_{i−1,i}, the matrix U of Eqs. 27–29. Dense and slow: it shows that
    the solver's residual is the paper's equation (compared with autograd below).

    Args:
        q: (B, n+1, 4); element_length: l_r, mm; stiffness: (3,) = (EI, EI, GJ); forces: Φ (B, n, 3).

    Returns:
        ∂E_t/∂q_a (B, 4(n+1)).
    """
    B, n1, _ = q.shape
    lr = float(element_length)
    eye = torch.eye(4, dtype=q.dtype, device=q.device)
    zero = torch.zeros_like(eye)
    Psi = torch.cat((zero, eye), dim=1)  # Eq. 18
    Phi = torch.cat((-eye, eye), dim=1) / lr
    D = torch.diag(stiffness)
    Kq = torch.zeros(B, 4 * n1, dtype=q.dtype, device=q.device)
    for i in range(1, n1):
        qq = torch.cat((q[:, i - 1], q[:, i]), dim=-1)  # Eq. 16
        Gi = quat.gamma(q[:, i])  # Γ at q_i, Eqs. 17, 19
        dq = qq @ Phi.T  # q'_i
        Gpi = quat.gamma(dq)  # Γ'_i = Γ(q'_i)
        K = lr * Phi.T @ Gi.mT @ D.T @ (Gi @ Phi - Gpi @ Psi)  # Eq. 22 (× l_r)
        Kq[:, 4 * (i - 1) : 4 * (i + 1)] += (qq[:, None, :] @ K)[:, 0]
    _, S = rod.bases(q.dtype, q.device)
    a, b = q[:, :-1], q[:, 1:]
    Sa = torch.einsum("kij,bnj->bnki", S, a)
    Sb = torch.einsum("kij,bnj->bnki", S, b)
    ga = (forces[..., None] * (2 * Sa + Sb)).sum(-2) * lr / 3
    gb = (forces[..., None] * (Sa + 2 * Sb)).sum(-2) * lr / 3
    U = torch.zeros_like(Kq)
    for i in range(1, n1):
        U[:, 4 * (i - 1) : 4 * i] += ga[:, i - 1]
        U[:, 4 * i : 4 * (i + 1)] += gb[:, i - 1]
    return Kq + U


def _energy(q, lr, D, forces, rest):
    return rod.elastic_energy(q, lr, D, rest) + rod.potential(q, lr, forces)


def test_curvature_matches_eq19_gamma_phi():
    from tests.conftest import random_quaternions

    q = random_quaternions(2, 6)
    lr = 7.0
    w = rod.curvature(q, lr)
    ref = torch.stack([quat.gamma(q[:, i]) @ ((q[:, i] - q[:, i - 1]) / lr)[..., None] for i in range(1, 7)], 1)
    assert torch.allclose(w, ref[..., 0], atol=1e-14)


def test_element_displacement_is_exact_integral():
    from tests.conftest import random_quaternions

    q = random_quaternions(1, 3, spread=0.8)
    lr = 2.0
    d = rod.element_displacements(q, lr)
    t = torch.linspace(0, 1, 20001, dtype=torch.float64)
    a, b = q[0, 0], q[0, 1]
    qt = (1 - t)[:, None] * a + t[:, None] * b
    integral = torch.trapezoid(quat.tangent(qt), t, dim=0) * lr
    assert torch.allclose(d[0, 0], integral, atol=1e-8)


def test_straight_rod_positions():
    q = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(1, 5, 4)
    r = rod.positions(q, 2.5, torch.zeros(3, dtype=torch.float64))
    assert torch.allclose(r[0, :, 2], torch.arange(5, dtype=torch.float64) * 2.5)


def test_element_derivatives_gradcheck():
    from tests.conftest import random_quaternions

    B, n = 2, 5
    q = random_quaternions(B, n, seed=3)
    lr = torch.full((B,), 0.2, dtype=torch.float64)
    D = torch.tensor([[1.3, 0.7, 0.4], [2.0, 2.0, 1.5]], dtype=torch.float64)
    forces = torch.randn(B, n, 3, dtype=torch.float64)
    rest = 0.3 * torch.randn(B, n, 3, dtype=torch.float64)
    ed = rod.ElementDerivatives(q, lr, D, forces, rest)
    # gradient per element, against autograd of the energy written independently
    qv = q.clone().requires_grad_(True)
    E = _energy(qv, 0.2, D, forces, rest).sum()
    (g,) = torch.autograd.grad(E, qv)
    node_grad = torch.zeros_like(q)
    node_grad[:, :-1] += ed.grad_a
    node_grad[:, 1:] += ed.grad_b
    assert torch.allclose(node_grad, g, atol=1e-12)
    # Hessian blocks against autograd Hessian of one sample
    H = torch.autograd.functional.hessian(lambda x: _energy(x[None], 0.2, D[:1], forces[:1], rest[:1]).sum(), q[0])
    for e in range(n):
        Haa = H[e, :, e, :]
        Hab = H[e, :, e + 1, :]
        Hbb = H[e + 1, :, e + 1, :]
        # node blocks mix two elements; compare the element that owns the pair (a, b) through H_ab
        assert torch.allclose(Hab, ed.H_ab[0, e], atol=1e-11)
        if e == 0:
            assert torch.allclose(Haa, ed.H_aa[0, 0], atol=1e-11)
        if e == n - 1:
            assert torch.allclose(Hbb, ed.H_bb[0, -1], atol=1e-11)
        else:
            assert torch.allclose(Hbb, ed.H_bb[0, e] + ed.H_aa[0, e + 1], atol=1e-11)


def test_gradcheck_energy_function():
    from tests.conftest import random_quaternions

    q = random_quaternions(1, 4, seed=5).requires_grad_(True)
    D = torch.tensor([1.0, 1.0, 0.5], dtype=torch.float64)
    forces = torch.randn(1, 4, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: _energy(x, 0.3, D, forces, None), (q,))


def test_assembled_form_eqs_20_31_equals_autograd():
    from tests.conftest import random_quaternions

    B, n, lr = 3, 6, 0.25
    q = random_quaternions(B, n, seed=7)
    D = torch.tensor([1.7, 1.7, 0.9], dtype=torch.float64)
    forces = torch.randn(B, n, 3, dtype=torch.float64)
    qv = q.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(_energy(qv, lr, D, forces, None).sum(), qv)
    assembled = assembled_gradient(q, lr, D, forces)
    assert torch.allclose(assembled, g.reshape(B, -1), atol=1e-12)


def test_element_forces_sum_weights():
    g = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    F = rod.element_forces(4, 0.01, 100.0, g, torch.zeros(1, 3, dtype=torch.float64))
    # element 0 carries the whole weight (minus the base's half element): 0.01 N/mm × (100 − 12.5) mm
    assert torch.allclose(F[0, 0], torch.tensor([0, 0, 0.875], dtype=torch.float64))
    assert torch.allclose(F[0, -1], torch.tensor([0, 0, 0.125], dtype=torch.float64))
