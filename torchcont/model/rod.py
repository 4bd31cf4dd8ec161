"""Rod discretisation and energies (Sect. 2.1, Eqs. 5–31).

The backbone is cut into n elements of length l_r = L/n. Node i carries a quaternion q_i
(i = 0..n, q_0 clamped to the base). Within element i the quaternion is interpolated linearly
between a = q_{i−1} and b = q_i. Then

* curvature (Eqs. 5, 6, 18, 19): ω_i = Γ(q_i)·(q_i − q_{i−1})/l_r = (2/l_r)·vec(ā ⊗ b), a bilinear
  form ω_{i,k} = (2/l_r)·aᵀG_k b. Eq. 15 of the paper divides by 2; Eq. 18 divides by l_r, which is
  right (seed note 1).
* elastic energy (Eqs. 9–11): E_e = Σ_i ½·l_r·(ω_i − ω0_i)ᵀD(ω_i − ω0_i), D = diag(EI, EI, GJ). The
  element length l_r of the integral of Eq. 11 is kept; Eqs. 20–22 drop it (seed note 2).
  ω0 is an optional rest curvature (actuation); the paper has ω0 = 0.
* element displacement (Eqs. 3, 26): d_i = ∫ T(q(σ)) dσ over the element, exact for the linear
  interpolation: d_{i,k} = (l_r/3)(aᵀS_k a + aᵀS_k b + bᵀS_k b), where T_k(q) = qᵀS_k q is the
  third column of R(q) (Eq. 41). Node positions r_i = r_0 + Σ_{j≤i} d_j (Eq. 27).
* gravity (Eq. 25): the integral of the weight's work is taken by the trapezoidal rule on the
  nodes, i.e. lumped weights w·l_r at nodes 1..n−1 and w·l_r/2 at the tip. As printed, Eqs. 27–29
  put the whole weight through one matrix U whose entries carry sign typos; torchcont writes the
  same virtual work through the internal forces instead (tests/test_rod.py checks it against the
  paper's assembled form).

Every load that acts through positions (weight, tip force, the tip multiplier) enters as
Σ_i Φ_i·d_i with Φ_i (N) the force carried by element i; this is what keeps the problem banded.

All functions are batched: quaternions ``q (B, n+1, 4)``; element-wise tensors ``(B, n, ...)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import quaternion as quat


def _bilinear_basis(dtype: torch.dtype, device: torch.device) -> Tensor:
    """G (3, 4, 4) with vec(ā ⊗ b)_k = aᵀ G_k b."""
    eye = torch.eye(4, dtype=dtype, device=device)
    prod = quat.multiply(quat.conjugate(eye)[:, None, :], eye[None, :, :])  # (4, 4, 4): [i, j, :]
    return prod[..., 1:].permute(2, 0, 1).contiguous()


def _tangent_basis(dtype: torch.dtype, device: torch.device) -> Tensor:
    """S (3, 4, 4) symmetric with T_k(q) = qᵀ S_k q (Eq. 41)."""
    s = torch.zeros(3, 4, 4, dtype=dtype, device=device)
    # T_x = 2(q2q4 + q1q3), T_y = 2(q3q4 − q1q2), T_z = q1² − q2² − q3² + q4² (0-based indices below).
    s[0, 1, 3] = s[0, 3, 1] = 1.0
    s[0, 0, 2] = s[0, 2, 0] = 1.0
    s[1, 2, 3] = s[1, 3, 2] = 1.0
    s[1, 0, 1] = s[1, 1, 0] = -1.0
    s[2] = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=dtype, device=device))
    return s


_CACHE: dict = {}


def bases(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """(G, S), each (3, 4, 4), cached per dtype and device."""
    key = (dtype, str(device))
    if key not in _CACHE:
        with torch.inference_mode(False):  # cached constants are ordinary tensors (see solve._without_autograd)
            _CACHE[key] = (_bilinear_basis(dtype, device), _tangent_basis(dtype, device))
    return _CACHE[key]


def curvature(q: Tensor, element_length: float | Tensor) -> Tensor:
    """Body-frame curvature per element, Eqs. 5, 6, 18, 19.

    Args:
        q: node quaternions (B, n+1, 4).
        element_length: l_r, mm (scalar or (B,)).

    Returns:
        ω (B, n, 3), 1/mm: bending about the body x and y axes, torsion about z.
    """
    G, _ = bases(q.dtype, q.device)
    a, b = q[:, :-1], q[:, 1:]
    u = torch.einsum("bni,kij,bnj->bnk", a, G, b)
    return 2.0 * u / _as_b11(element_length, q)


def element_displacements(q: Tensor, element_length: float | Tensor) -> Tensor:
    """d_i = ∫ T dσ over each element, exact for linearly interpolated q (Eq. 26). (B, n, 3), mm."""
    _, S = bases(q.dtype, q.device)
    a, b = q[:, :-1], q[:, 1:]
    Sa = torch.einsum("kij,bnj->bnki", S, a)
    Sb = torch.einsum("kij,bnj->bnki", S, b)
    quad = (a[:, :, None, :] * (Sa + Sb)).sum(-1) + (b[:, :, None, :] * Sb).sum(-1)
    return quad * _as_b11(element_length, q) / 3.0


def positions(q: Tensor, element_length: float | Tensor, base_position: Tensor) -> Tensor:
    """Node positions r_0..r_n (B, n+1, 3), mm (Eq. 27). ``base_position`` (3,) or (B, 3)."""
    d = element_displacements(q, element_length)
    r0 = base_position.expand(q.shape[0], 3)[:, None, :]
    return torch.cat((r0, r0 + torch.cumsum(d, dim=1)), dim=1)


def node_weights(n: int, weight_per_length: float, length: float, dtype, device) -> Tensor:
    """Lumped nodal weights for nodes 1..n (n,), N: trapezoidal rule of Eq. 25."""
    w = torch.full((n,), weight_per_length * length / n, dtype=dtype, device=device)
    w[-1] *= 0.5
    return w


def element_forces(n: int, weight_per_length: float, length: float, gravity: Tensor, tip_force: Tensor) -> Tensor:
    """Φ_i (B, n, 3), N: minus the force that the distal part exerts through element i.

    The potential of weight and tip force is −Σ_j m_j g·r_j − f·r_n = Σ_i Φ_i·d_i with
    Φ_i = −(f + g·Σ_{j≥i} m_j).

    Args:
        gravity: unit gravity direction (3,).
        tip_force: external force on the tip (B, 3), N.
    """
    m = node_weights(n, weight_per_length, length, tip_force.dtype, tip_force.device)
    below = torch.flip(torch.cumsum(torch.flip(m, [0]), 0), [0])  # Σ_{j≥i} m_j
    return -(tip_force[:, None, :] + below[None, :, None] * gravity)


def elastic_energy(
    q: Tensor, element_length: float | Tensor, stiffness: Tensor, rest_curvature: Tensor | None = None
) -> Tensor:
    """E_e (B,), N·mm (Eq. 11 with l_r). ``stiffness`` (3,) = (EI, EI, GJ) or (B, 3)."""
    lr = _as_b11(element_length, q)
    w = curvature(q, element_length)
    if rest_curvature is not None:
        w = w - rest_curvature
    D = stiffness if stiffness.dim() == 2 else stiffness[None]
    return 0.5 * (lr[..., 0] * (w * w * D[:, None, :]).sum(-1)).sum(-1)


def potential(q: Tensor, element_length: float | Tensor, forces: Tensor) -> Tensor:
    """Σ_i Φ_i·d_i (B,), N·mm: potential of all loads that act through positions."""
    return (forces * element_displacements(q, element_length)).sum((-1, -2))


# ----------------------------------------------------------------------------------------------
# Analytic derivatives. Element i has inputs (a, b) = (q_{i−1}, q_i); the node-wise assembly is in
# residuals.py. All derivatives are checked against autograd in tests/test_rod.py.
# ----------------------------------------------------------------------------------------------


class ElementDerivatives:
    """Gradients and Hessians of Π = E_e + Σ Φ·d per element, with respect to (a, b).

    Attributes (B, n = number of elements):
        omega (B, n, 3): curvature, 1/mm.
        moment (B, n, 3): body-frame bending/torsion moment D(ω − ω0), N·mm.
        grad_a, grad_b (B, n, 4): ∂Π_i/∂a, ∂Π_i/∂b.
        H_aa, H_ab, H_bb (B, n, 4, 4): second derivatives (H_ba = H_abᵀ).
        dd_a, dd_b (B, n, 3, 4): ∂d_i/∂a, ∂d_i/∂b (the element's displacement Jacobians).
    """

    def __init__(
        self,
        q: Tensor,
        element_length: Tensor,
        stiffness: Tensor,
        forces: Tensor,
        rest_curvature: Tensor | None = None,
        hessian: bool = True,
    ) -> None:
        G, S = bases(q.dtype, q.device)
        lr = element_length.reshape(-1, 1, 1)  # (B or 1, 1, 1)
        a, b = q[:, :-1], q[:, 1:]
        D = stiffness.reshape(-1, 1, 3)
        Gb = torch.einsum("kij,bnj->bnki", G, b)  # ∂u_k/∂a (B, n, 3, 4)
        Ga = torch.einsum("kij,bni->bnkj", G, a)  # ∂u_k/∂b
        u = (Gb * a[:, :, None, :]).sum(-1)
        self.omega = 2.0 * u / lr
        rel = self.omega if rest_curvature is None else self.omega - rest_curvature
        self.moment = D * rel
        # E_i = ½ l Σ D_k (2u_k/l − ω0_k)²  ⇒  ∂E_i/∂u_k = 2 m_k.
        two_m = 2.0 * self.moment
        Sa = torch.einsum("kij,bnj->bnki", S, a)
        Sb = torch.einsum("kij,bnj->bnki", S, b)
        lr3 = lr[..., None] / 3.0
        self.dd_a = lr3 * (2.0 * Sa + Sb)
        self.dd_b = lr3 * (Sa + 2.0 * Sb)
        F = forces[..., None]  # (B, n, 3, 1)
        self.grad_a = (two_m[..., None] * Gb).sum(-2) + (F * self.dd_a).sum(-2)
        self.grad_b = (two_m[..., None] * Ga).sum(-2) + (F * self.dd_b).sum(-2)
        if not hessian:
            return
        c = (4.0 * D / lr).reshape(-1, 1, 3, 1, 1)  # 4·D_k/l_r, broadcast over (n, 4, 4)
        FS = torch.einsum("bnk,kij->bnij", forces, S) * (element_length.reshape(-1, 1, 1, 1) / 3.0)
        self.H_aa = (c * Gb[..., :, None] * Gb[..., None, :]).sum(2) + 2.0 * FS
        self.H_bb = (c * Ga[..., :, None] * Ga[..., None, :]).sum(2) + 2.0 * FS
        self.H_ab = (c * Gb[..., :, None] * Ga[..., None, :]).sum(2) + torch.einsum("bnk,kij->bnij", two_m, G) + FS


def _as_b11(x: float | Tensor, like: Tensor) -> Tensor:
    if isinstance(x, Tensor):
        return x.reshape(-1, 1, 1).to(like)
    return like.new_tensor(float(x)).reshape(1, 1, 1)


# ----------------------------------------------------------------------------------------------
# Tangent-space element terms (fast path of the kkt and forward formulations).
#
# In the chart a → a ⊗ Exp(α), b → b ⊗ Exp(β) (da = ½Q(a)α, Q = quaternion.right_basis) every
# derivative of the element is bilinear or trilinear in (a, b, load) with constant coefficients,
# because Q(q) is linear in q. The coefficients are contracted once into constant tensors, so each
# block costs one GEMM of an outer product instead of chains of tiny 4×4 matrix products.
# ----------------------------------------------------------------------------------------------

_TCACHE: dict = {}


def _tangent_constants(dtype: torch.dtype, device: torch.device) -> dict:
    key = (dtype, str(device))
    if key not in _TCACHE:
        with torch.inference_mode(False):  # cached constants are ordinary tensors
            _TCACHE[key] = _make_tangent_constants(dtype, device)
    return _TCACHE[key]


def _make_tangent_constants(dtype: torch.dtype, device: torch.device) -> dict:
    """The constant tensors of :class:`TangentTerms` (see :func:`_tangent_constants`)."""
    G, S = bases(dtype, device)
    E = quat.right_basis(torch.eye(4, dtype=dtype, device=device))  # E[i] = Q(e_i), (4, 4, 3)
    c = {
        # ∂u_k/∂α_j = Σ b_l a_i CUa[l, i, k, j]   (u_k = aᵀG_k b)
        "Ua": 0.5 * torch.einsum("krl,irj->likj", G, E).reshape(16, 9),
        # ∂u_k/∂β_j = Σ a_l b_i CUb[l, i, k, j]
        "Ub": 0.5 * torch.einsum("klr,irj->likj", G, E).reshape(16, 9),
        # ½ (S_k x)ᵀ Q(y) = Σ x_l y_i CS[l, i, k, j]
        "S": 0.5 * torch.einsum("krl,irj->likj", S, E).reshape(16, 9),
        # ½ Σ_k m_k Q(a)ᵀ G_k Q(b)
        "M": 0.5 * torch.einsum("irx,krs,jsy->ijkxy", E, G, E).reshape(48, 9),
        # Σ_k F_k Q(a)ᵀ S_k Q(b)
        "F": torch.einsum("irx,krs,jsy->ijkxy", E, S, E).reshape(48, 9),
        # (G_k x, S_k x)_r and (G_kᵀ x, S_k x)_r stacked, rows (matrix, k, r), for x (4, N)
        "GS": torch.stack((G, S)).reshape(24, 4).contiguous(),
        "GtS": torch.stack((G.transpose(1, 2), S)).reshape(24, 4).contiguous(),
        # ½Q(q)ᵀg = Σ q_i g_r P[i, r, j]
        "P": 0.5 * E.reshape(16, 3).contiguous(),
    }
    return c


def _outer(x: Tensor, y: Tensor) -> Tensor:
    """Outer product of feature-major vectors: x (i, N), y (j, N) → (i·j, N)."""
    return (x[:, None] * y[None]).flatten(0, 1)


def _contract(C: Tensor, x: Tensor, y: Tensor, z: Tensor | None = None) -> Tensor:
    """Σ x_l y_i (z_k) C[l, i, (k), :] for feature-major x, y, z; C (·, 9) → (3, 3, N)."""
    o = _outer(x, y)
    if z is not None:
        o = _outer(o, z)
    return (C.T @ o).unflatten(0, (3, 3))


def _batch_major(xs: tuple[Tensor, ...], B: int) -> list[Tensor]:
    """Feature-major tensors (..., B·n) → views (B, n, ...) of one batch-major copy."""
    flat = torch.cat([x.reshape(-1, x.shape[-1]) for x in xs]).T.contiguous().unflatten(0, (B, -1))
    out, k = [], 0
    for x in xs:
        w = x.numel() // x.shape[-1]
        out.append(flat[..., k : k + w].unflatten(-1, x.shape[:-1]) if x.dim() > 2 else flat[..., k : k + w])
        k += w
    return out


class TangentTerms:
    """Per-element first and second derivatives of Π_i = E_i + Φ_i·d_i in the (α, β) chart.

    Attributes (B, n elements):
        omega, moment (B, n, 3): curvature 1/mm and moment D(ω − ω0) N·mm (or scaled units).
        d (B, n, 3): element displacement (Eq. 26).
        ga, gb (B, n, 3): ∂Π_i/∂α, ∂Π_i/∂β.
        qga, qgb (B, n): aᵀ∂Π_i/∂a and bᵀ∂Π_i/∂b (Euclidean), for the unit-norm multipliers.
        Da, Db (B, n, 3, 3): ∂d_i/∂α, ∂d_i/∂β.
        Taa, Tab, Tbb (B, n, 3, 3): ∂²Π_i/∂α², ∂²Π_i/∂α∂β, ∂²Π_i/∂β² without the retraction's
            second-order term (added per node as ¼·(qᵀ∂Π/∂q)·I with a minus sign).

    The terms are computed feature-major, every intermediate of shape (features, B·n), and
    returned batch-major (views of one copy): with the B·n elements innermost every elementwise
    and outer product runs over one long contiguous axis (measured: outer products of 4-vectors
    7× faster than with the features innermost, where each row is 4 to 48 numbers long).
    """

    def __init__(
        self,
        q: Tensor,
        element_length: float,
        stiffness: Tensor,
        forces: Tensor,
        rest_curvature: Tensor | None = None,
        hessian: bool = True,
    ) -> None:
        lr = float(element_length)
        C = _tangent_constants(q.dtype, q.device)
        B, n = q.shape[0], q.shape[1] - 1
        a, b = q[:, :-1].reshape(-1, 4).T.contiguous(), q[:, 1:].reshape(-1, 4).T.contiguous()  # (4, N)
        D = stiffness.reshape(-1, 3).T[:, :, None].expand(3, B, n).reshape(3, -1)  # (3, N)
        F = forces.reshape(-1, 3).T.contiguous()
        Gb, Sb = (C["GS"] @ b).unflatten(0, (2, 3, 4))  # ∂u_k/∂a = G_k b; S_k b  (3, 4, N)
        Ga, Sa = (C["GtS"] @ a).unflatten(0, (2, 3, 4))  # ∂u_k/∂b = G_kᵀ a; S_k a
        u = (a * Gb).sum(1)  # (3, N)
        omega = 2.0 * u / lr
        rel = omega if rest_curvature is None else omega - rest_curvature.reshape(-1, 3).T
        moment = D * rel
        Taa_, Tab_, Tbb_ = (a * Sa).sum(1), (a * Sb).sum(1), (b * Sb).sum(1)  # T(x, y)_k = xᵀS_k y
        l3 = lr / 3.0
        d = l3 * (Taa_ + Tab_ + Tbb_)
        two_m = 2.0 * moment
        wm, wF = two_m[:, None], (l3 * F)[:, None]
        grad_a = (wm * Gb + wF * (2.0 * Sa + Sb)).sum(0)  # ∂Π_i/∂a (Euclidean) (4, N)
        grad_b = (wm * Ga + wF * (Sa + 2.0 * Sb)).sum(0)
        ga = C["P"].T @ _outer(a, grad_a)  # ½Q(a)ᵀ∂Π_i/∂a: the chart gradient (3, N)
        gb = C["P"].T @ _outer(b, grad_b)
        mu = (two_m * u).sum(0)
        self.qga = (mu + l3 * (F * (2.0 * Taa_ + Tab_)).sum(0)).reshape(B, n)
        self.qgb = (mu + l3 * (F * (Tab_ + 2.0 * Tbb_)).sum(0)).reshape(B, n)
        self.omega, self.moment, self.d, self.ga, self.gb = _batch_major((omega, moment, d, ga, gb), B)
        if not hessian:
            return
        Ua = _contract(C["Ua"], b, a)  # ∂u_k/∂α_j (3k, 3j, N)
        Ub = _contract(C["Ub"], a, b)
        # W(x, y) = ½(S_k x)ᵀQ(y) is linear in x: Da = l3·(2W(a, a) + W(b, a)) = l3·W(2a + b, a).
        Da = l3 * _contract(C["S"], 2.0 * a + b, a)
        Db = l3 * _contract(C["S"], a + 2.0 * b, b)
        c = (4.0 / lr) * D[:, None]  # c_k = 4·D_k/l_r (3, 1, N)
        cUb = c * Ub
        quad = lambda X, Y: (X[:, :, None] * Y[:, None]).sum(0)  # noqa: E731  Σ_k X_ki Y_kj per element
        Taa = quad(Ua, c * Ua) + (lr / 6.0) * _contract(C["F"], a, a, F)
        Tbb = quad(Ub, cUb) + (lr / 6.0) * _contract(C["F"], b, b, F)
        Tab = quad(Ua, cUb) + _contract(C["M"], a, b, moment) + (lr / 12.0) * _contract(C["F"], a, b, F)
        self.Da, self.Db, self.Taa, self.Tab, self.Tbb = _batch_major((Da, Db, Taa, Tab, Tbb), B)
