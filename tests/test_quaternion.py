import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchcont.model import quaternion as quat


def _q(vals):
    q = torch.tensor(vals, dtype=torch.float64)
    return q / q.norm()


quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: sum(x * x for x in v) > 1e-3
)


@settings(max_examples=50, deadline=None)
@given(quats, quats)
def test_rotation_matrix_is_a_homomorphism(a, b):
    qa, qb = _q(a), _q(b)
    Rab = quat.rotation_matrix(quat.multiply(qa, qb))
    assert torch.allclose(Rab, quat.rotation_matrix(qa) @ quat.rotation_matrix(qb), atol=1e-12)
    R = quat.rotation_matrix(qa)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(quat.tangent(qa), R[:, 2], atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(quats)
def test_from_rotation_matrix_round_trip(a):
    q = _q(a)
    q = torch.where(q[0] < 0, -q, q)
    back = quat.from_rotation_matrix(quat.rotation_matrix(q))
    assert torch.allclose(back, q, atol=1e-9) or torch.allclose(back, -q, atol=1e-9)


def test_gamma_gives_body_curvature():
    # q(s) = q0 ⊗ Exp(s·ω) has constant body curvature ω: Γ(q)·q' = ω (Eqs. 5, 6).
    q0 = _q([0.3, -0.5, 0.7, 0.2])
    w = torch.tensor([0.3, -1.1, 0.4], dtype=torch.float64)
    s = torch.tensor(0.37, dtype=torch.float64, requires_grad=True)
    q = quat.multiply(q0, quat.exp_map(s * w))
    dq = torch.stack([torch.autograd.grad(q[k], s, retain_graph=True)[0] for k in range(4)])
    assert torch.allclose(quat.gamma(q.detach()) @ dq, w, atol=1e-12)


def test_right_basis_is_the_retraction_derivative():
    q = _q([0.1, 0.9, -0.3, 0.2])
    d = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    J = torch.autograd.functional.jacobian(lambda v: quat.multiply(q, quat.exp_map(v)), d)
    assert torch.allclose(J, 0.5 * quat.right_basis(q), atol=1e-12)
    assert torch.allclose(quat.right_basis(q).T, 0.5 * quat.gamma(q), atol=1e-12)


def test_exp_map_small_and_large_angles():
    v = torch.tensor([[1e-9, 0, 0], [0, 0, torch.pi]], dtype=torch.float64)
    q = quat.exp_map(v)
    assert torch.allclose(q.norm(dim=-1), torch.ones(2, dtype=torch.float64))
    assert torch.allclose(q[1], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64), atol=1e-12)
