"""A cold start in contact for the active-set finish (issue #24): the free shape wrapped round the cylinders.

A free solution that passes through a cylinder is no start for the finish: the exact normals of a
backbone that crosses the axis point out on both sides and pull it apart (docs/model.md, "Cold
starts of the active-set method"). :func:`wrap_start` picks one side per cylinder, the side where
the penetrating nodes mostly lie, pushes every node inside the (inflated) cylinder across to its
mantle on that side, rebuilds an inextensible chain through the pushed nodes (follow the leader
from the base), and turns each node's quaternion by the rotation that carries the free shape's
local chord direction onto the chain's. The pushed nodes are the initial contact set.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..model import quaternion, rod
from ..model.obstacles import Cylinders, _perpendicular, signed_distance


def _rotation_between(a: Tensor, b: Tensor) -> Tensor:
    """The unit quaternion (..., 4) of the least rotation carrying unit a (..., 3) onto unit b;
    for antiparallel a, b a half turn about a perpendicular of a."""
    w = 1.0 + (a * b).sum(-1, keepdim=True)
    v = torch.linalg.cross(a, b)
    flip = w[..., 0] < 1e-12
    q = torch.cat((w, v), -1)
    q = torch.where(flip[..., None], torch.cat((torch.zeros_like(w), _perpendicular(a)), -1), q)
    return q / q.norm(dim=-1, keepdim=True)


def _chord_directions(pos: Tensor) -> Tensor:
    d = pos[:, 1:] - pos[:, :-1]
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-300)


def _node_directions(d: Tensor) -> Tensor:
    """Each node's mean chord direction (B, n+1, 3) from chord directions d (B, n, 3); the base
    and tip nodes take their one chord's."""
    mid = d[:, :-1] + d[:, 1:]
    mid = mid / mid.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    return torch.cat((d[:, :1], mid, d[:, -1:]), 1)


def wrap_positions(cyl: Cylinders, pos: Tensor) -> tuple[Tensor, Tensor]:
    """Nodes inside a cylinder pushed onto its mantle on one side per cylinder.

    Args:
        cyl: B samples, K cylinders (the same unit as ``pos``; inflated by the robot's radius).
        pos: (B, n+1, 3) node positions, the base node first (never moved).

    Returns:
        wrapped (B, n+1, 3) positions and pushed (B, K, n+1) bool, the nodes moved onto cylinder k.
        The side of cylinder k is the mean radial direction of its penetrating nodes (the tip's
        radial direction breaks a tie). A node is pushed perpendicular to the axis, along that side,
        to the mantle: radial coordinates (α, β) on (side, axis × side) become (√(R² − β²), β).
    """
    B, n1, _ = pos.shape
    out = pos.clone()
    pushed = torch.zeros(B, cyl.count, n1, dtype=torch.bool, device=pos.device)
    for k in range(cyl.count):  # each cylinder in turn (K is a handful)
        one = cyl.index((slice(None), slice(k, k + 1)))
        phi, _ = signed_distance(one, out)  # (B, 1, n+1)
        inside = (phi[:, 0] < 0) & (torch.arange(n1, device=pos.device) > 0)
        a = one.direction[:, 0]  # (B, 3)
        v = out - one.point[:, 0, None]
        radial = v - (v * a[:, None]).sum(-1, keepdim=True) * a[:, None]
        side = (radial * inside[..., None]).sum(1) + 1e-3 * radial[:, -1]
        side = side - (side * a).sum(-1, keepdim=True) * a
        norm = side.norm(dim=-1, keepdim=True)
        side = torch.where(norm > 1e-12, side / norm.clamp_min(1e-300), _perpendicular(a))
        across = torch.linalg.cross(a, side)
        alpha = (radial * side[:, None]).sum(-1)
        beta = (radial * across[:, None]).sum(-1)
        R = one.radius[:, 0, None]
        alpha_new = torch.sqrt((R * R - beta * beta).clamp_min(0.0))
        move = inside & (alpha < alpha_new)
        shift = (alpha_new - alpha)[..., None] * side[:, None]
        out = torch.where(move[..., None], out + shift, out)
        pushed[:, k] = move
    return out, pushed


def follow_the_leader(target: Tensor, length: float) -> Tensor:
    """The chain of n links of ``length`` from target[:, 0] whose node i+1 lies on the ray from
    node i towards target[:, i+1] (B, n+1, 3)."""
    nodes = [target[:, 0]]
    for i in range(1, target.shape[1]):
        d = target[:, i] - nodes[-1]
        nodes.append(nodes[-1] + length * d / d.norm(dim=-1, keepdim=True).clamp_min(1e-300))
    return torch.stack(nodes, 1)


def wrap_start(q: Tensor, cyl: Cylinders) -> tuple[Tensor, Tensor]:
    """The free shape ``q`` wrapped round the cylinders, and its initial contact set.

    Args:
        q: (B, n+1, 4) the free solution's node quaternions (base first; non-dimensional, L = 1).
        cyl: obstacles relative to the base, in units of L, inflated by the robot's radius.

    Returns:
        q_wrap (B, n+1, 4) unit quaternions (the base node's unchanged) and contact (B, K, 2n)
        bool: the node candidates (candidate c is node c + 1) that were pushed onto cylinder k.
    """
    B, n1, _ = q.shape
    n = n1 - 1
    zero3 = q.new_zeros(3)
    pos = rod.positions(q, 1.0 / n, zero3)
    wrapped, pushed = wrap_positions(cyl, pos)
    chain = follow_the_leader(wrapped, 1.0 / n)
    turn = _rotation_between(_node_directions(_chord_directions(pos)), _node_directions(_chord_directions(chain)))
    moved = pushed.any(1)
    moved = moved | torch.cat((moved[:, 1:], moved[:, -1:]), 1)  # the node before a pushed one turns too
    moved = torch.cumsum(moved.long(), 1) > 0  # and every node after the first pushed one
    moved[:, 0] = False
    q_new = quaternion.multiply(turn, q)
    q_new = q_new / q_new.norm(dim=-1, keepdim=True)
    q_new = torch.where(moved[..., None], q_new, q)
    contact = torch.zeros(B, cyl.count, 2 * n, dtype=torch.bool, device=q.device)
    contact[..., :n] = pushed[..., 1:]
    return q_new, contact
