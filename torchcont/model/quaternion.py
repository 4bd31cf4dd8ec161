"""Unit-quaternion kinematics (Sect. 2.1, Eqs. 2, 3, 5, 6, 41).

Quaternions are scalar first, ``q = (q1, q2, q3, q4)`` as in the paper, stored in the last
dimension of a tensor ``(..., 4)``. Products are Hamilton products.
"""

from __future__ import annotations

import torch
from torch import Tensor


def multiply(p: Tensor, q: Tensor) -> Tensor:
    """Hamilton product p ⊗ q. Shapes (..., 4) broadcast."""
    p0, p1, p2, p3 = p.unbind(-1)
    q0, q1, q2, q3 = q.unbind(-1)
    return torch.stack(
        (
            p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3,
            p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
            p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1,
            p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0,
        ),
        dim=-1,
    )


def conjugate(q: Tensor) -> Tensor:
    """q̄ = (q1, −q2, −q3, −q4). Shape (..., 4)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def rotation_matrix(q: Tensor) -> Tensor:
    """R(q) of Eq. 2 (..., 3, 3) from q (..., 4). Exact rotation for unit q."""
    q1, q2, q3, q4 = q.unbind(-1)
    rows = (
        (q1 * q1 + q2 * q2 - q3 * q3 - q4 * q4, 2 * (q2 * q3 - q1 * q4), 2 * (q2 * q4 + q1 * q3)),
        (2 * (q2 * q3 + q1 * q4), q1 * q1 - q2 * q2 + q3 * q3 - q4 * q4, 2 * (q3 * q4 - q1 * q2)),
        (2 * (q2 * q4 - q1 * q3), 2 * (q3 * q4 + q1 * q2), q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def tangent(q: Tensor) -> Tensor:
    """Backbone tangent T = R(q)·e3 (Eqs. 3, 41). (..., 4) → (..., 3)."""
    q1, q2, q3, q4 = q.unbind(-1)
    return torch.stack(
        (2 * (q2 * q4 + q1 * q3), 2 * (q3 * q4 - q1 * q2), q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4), dim=-1
    )


def gamma(q: Tensor) -> Tensor:
    """Γ(q) of Eq. 6 (..., 3, 4): ω = Γ(q)·q' is the body-frame curvature (Eq. 5)."""
    q1, q2, q3, q4 = q.unbind(-1)
    rows = ((-q2, q1, q4, -q3), (-q3, -q4, q1, q2), (-q4, q3, -q2, q1))
    return 2 * torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def exp_map(v: Tensor) -> Tensor:
    """Exp of a rotation vector v (..., 3), rad → unit quaternion (..., 4).

    Uses a Taylor expansion near zero so that the result and its gradient stay finite.
    """
    theta2 = (v * v).sum(-1, keepdim=True)
    theta = theta2.clamp_min(1e-30).sqrt()
    small = theta2 < 1e-8
    half = 0.5 * theta
    scale = torch.where(small, 0.5 - theta2 / 48.0, torch.sin(half) / theta)
    w = torch.where(small, 1.0 - theta2 / 8.0, torch.cos(half))
    return torch.cat((w, scale * v), dim=-1)


def right_basis(q: Tensor) -> Tensor:
    """Columns q ⊗ (0, e_k), k = 1..3: (..., 4, 3).

    For a body-frame increment δ (rad), q ⊗ Exp(δ) = q + ½·right_basis(q)·δ + O(|δ|²).
    """
    q1, q2, q3, q4 = q.unbind(-1)
    cols = ((-q2, q1, q4, -q3), (-q3, -q4, q1, q2), (-q4, q3, -q2, q1))
    # q ⊗ e_k as column k; note right_basis(q)ᵀ = Γ(q)/2 (Eq. 6).
    return torch.stack([torch.stack(c, dim=-1) for c in cols], dim=-1)


def from_rotation_matrix(R: Tensor) -> Tensor:
    """Unit quaternion (..., 4), scalar first, non-negative scalar part, from R (..., 3, 3)."""
    m = R
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack(
        (
            torch.stack(
                (1 + t, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]), -1
            ),
            torch.stack(
                (
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ),
                -1,
            ),
            torch.stack(
                (
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                ),
                -1,
            ),
            torch.stack(
                (
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                ),
                -1,
            ),
        ),
        dim=-2,
    )
    diag = torch.stack(
        (
            1 + t,
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ),
        -1,
    )
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)
