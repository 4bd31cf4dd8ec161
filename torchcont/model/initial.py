"""Initial guesses for the inverse model (closed form, from the target alone).

* ``straight``: every node at the base orientation (the paper's start).
* ``catenary``: the shape of an inextensible chain of length L hung from the base to the target,
  exact in the limit w·L³/EI → ∞ that the paper robot is close to (w·L³/EI ≈ 3.4·10⁵, seed note 7),
  with the chain's tension at the tip as the tip-force guess.
* ``auto`` (default of :func:`torchcont.solve`): ``catenary`` when w·L³/EI ≥ 100, else ``straight``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import quaternion as quat
from .robot import Robot

HEAVY = 100.0  # w·L³/EI above which the catenary is the default start


def straight(robot: Robot, B: int, n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(B, n+1, 4): every node at the base orientation."""
    qb = torch.tensor(robot.base_quaternion, dtype=dtype, device=device)
    return qb.expand(B, n + 1, 4).clone()


def is_heavy(robot: Robot) -> bool:
    """True when weight dominates bending stiffness: w·L³/EI ≥ 100."""
    return robot.weight_per_length * robot.length**3 / robot.EI >= HEAVY


def catenary(robot: Robot, targets: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """Chain shape from the base to each target and the tip force that holds it.

    In the vertical plane through the base and the target (gravity g, horizontal distance h,
    height Δy of the target above the base), the chain is y = a·cosh((x − x0)/a) + c with
    √(L² − Δy²) = 2a·sinh(h/2a) (solved by Newton's method) and, with u = (x − x0)/a,
    u(0) + u(h) = ln((L + Δy)/(L − Δy)). Its tangent at arc length s is (1, sinh u)/cosh u with
    sinh u(s) = sinh u(0) + s/a; node i takes the minimal rotation of the base tangent onto the
    tangent at s = i·L/n (node 0 stays clamped). The tip force is the tension w·a·(1, sinh u(L)).

    Args:
        robot: robot (its weight per length must be > 0).
        targets: (B, 3) tip targets, mm, with |target − base| < L.
        n: number of elements.

    Returns:
        quaternions (B, n+1, 4) and tip force guesses (B, 3), N.
    """
    dt, dev = targets.dtype, targets.device
    L = robot.length
    base = torch.tensor(robot.base_position, dtype=dt, device=dev)
    qb = torch.tensor(robot.base_quaternion, dtype=dt, device=dev)
    down = torch.tensor(robot.gravity, dtype=dt, device=dev)
    r = targets - base
    dy = -(r @ down)  # height of the target above the base
    hv = r + dy[:, None] * down  # horizontal part
    hn = hv.norm(dim=-1)
    tb = quat.tangent(qb)
    # a horizontal fallback direction (targets straight below or above): ⟂ gravity
    seed = torch.eye(3, dtype=dt, device=dev)[(down.abs()).argmin()]
    perp = seed - (seed @ down) * down
    perp = perp / perp.norm()
    eh = torch.where(hn[:, None] > 1e-9 * L, hv / hn.clamp_min(1e-300)[:, None], perp)
    h = hn.clamp_min(1e-3 * L)
    dy = dy.clamp(-L * (1 - 1e-9), L * (1 - 1e-9))
    k = (torch.sqrt((L * L - dy * dy).clamp_min(1e-30)) / h).clamp_min(1.0 + 1e-12)
    # sinh(z)/z = k for z = h/2a; start from the small-z or the large-z asymptote, then Newton
    z = torch.where(k > 10.0, torch.log(2.0 * k * torch.log(2.0 * k)), torch.sqrt(6.0 * (k - 1.0)))
    for _ in range(30):
        z = (z - (torch.sinh(z) - k * z) / (torch.cosh(z) - k)).clamp_min(1e-8)
    a = h / (2.0 * z)
    u0 = 0.5 * (torch.log((L + dy) / (L - dy)) - h / a)
    s = torch.linspace(0.0, L, n + 1, dtype=dt, device=dev)
    u = torch.asinh(torch.sinh(u0)[:, None] + s[None] / a[:, None])
    t = (1.0 / torch.cosh(u))[..., None] * eh[:, None] + torch.tanh(u)[..., None] * (-down)
    # minimal rotation tb → t; antiparallel tangents turn by π about an axis ⟂ tb
    c = (t * tb).sum(-1, keepdim=True)
    rot = torch.cat((1.0 + c, torch.cross(tb.expand_as(t), t, dim=-1)), dim=-1)
    norm = rot.norm(dim=-1, keepdim=True)
    axis = torch.cross(tb.expand_as(eh), eh, dim=-1)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    flip = torch.cat((torch.zeros_like(axis[:, :1]), axis), dim=-1)[:, None].expand_as(rot)
    rot = torch.where(norm > 1e-6, rot / norm.clamp_min(1e-300), flip)
    q = quat.multiply(rot, qb.expand_as(rot))
    q[:, 0] = qb
    tension = robot.weight_per_length * a
    tip_force = tension[:, None] * (eh + torch.sinh(u[:, -1])[:, None] * (-down))
    return q, tip_force
