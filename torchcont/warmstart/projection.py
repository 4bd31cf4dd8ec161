"""A predicted shape moved out of the (inflated) cylinders before the solve, and its contact set.

A network's shape can cut through an obstacle (the solution never does). :func:`project_free`
moves it onto the free space with the least change of its joint rotations, keeping the tip where it
was asked to be: Gauss–Newton steps on

    φ_c(ω) ≥ m  for every contact candidate c (nodes 1..n and each segment's point closest to
                 each cylinder, as the solver checks them; m = ``margin_mm``),
    r_n(ω) = P   (the target, when given),

each step the least-norm ω (B, n, 3) that satisfies the linearised rows of the candidates closer
than ``HOLD`` × m (those between m and HOLD·m are held where they are) and of the tip. ω_k is a
world-frame rotation of nodes k..n: q_m ← Exp(Σ_{k≤m} ω_k) ⊗ q_m, so every shape stays a valid
configuration (unit quaternions, the base quaternion fixed, the element lengths of Eq. 26, which are
invariant under a common rotation of an element's end quaternions). To first order ω_k turns every
point beyond node k about the midpoint p_k of element k−1 (half of element k−1 turns with it):

    Δx = Σ_k ω_k × a_k(x),   a_k = x − p_k for points past node k, ½·t·d_{k−1} on element k−1.

A last few steps without the tip rows push out what the two kinds of rows left in conflict.

:func:`contact_set` turns a shape and predicted multipliers into the fields of a
:class:`torchcont.Solution` (node forces and contacts) that a start in contact carries.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..model import quaternion as quat
from ..model import rod
from ..model.obstacles import Cylinders, as_cylinders, closest_on_segments, signed_distance
from ..model.robot import Robot

HOLD = 3.0  # candidates within HOLD × margin of a cylinder are held at their distance (no drift back in)
MAX_STEP_RAD = 0.5  # a step turns no joint by more than this (the linearisation holds)
DAMPING = 1e-6  # Levenberg term of the row system (J Jᵀ + D·I), units of L²: duplicate rows stay solvable


def candidates(
    cyl: Cylinders, pos: Tensor, cutoff: float | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Every contact candidate of the shape: nodes 1..n, then each segment's point closest to each
    cylinder (the solver's candidates, :mod:`torchcont.solver.contact`).

    Args:
        cyl: K cylinders, same unit and origin as ``pos`` (inflated by the robot's radius).
        pos: (B, n+1, 3) node positions.
        cutoff: segments farther than this from a cylinder get an approximate closest point (their
            φ is > cutoff there too; :func:`~torchcont.model.obstacles.closest_on_segments`).

    Returns:
        phi (B, K, 2n) signed distance (+inf for masked cylinders and for segments whose closest
        point is an end node, which the node candidate covers), normal (B, K, 2n, 3), the element e
        (2n,) long, t (B, K, 2n) and the point x (B, K, 2n, 3): candidate c < n is node c+1
        (e = c, t = 1), c ≥ n the point r_e + t·d_e of segment e = c − n.
    """
    B, n1, _ = pos.shape
    n, K = n1 - 1, cyl.count
    phi_n, nrm_n = signed_distance(cyl, pos[:, 1:])
    a, b = pos[:, :-1], pos[:, 1:]
    t = closest_on_segments(cyl, a, b, cutoff=cutoff)  # (B, K, n)
    x = a[:, None] + t[..., None] * (b - a)[:, None]  # (B, K, n, 3)
    own = Cylinders._derived(  # each cylinder at its own segment points: B·K batches of one cylinder
        cyl.point.reshape(B * K, 1, 3),
        cyl.direction.reshape(B * K, 1, 3),
        cyl.radius.reshape(B * K, 1),
        cyl.half_length.reshape(B * K, 1),
        cyl.mask.reshape(B * K, 1),
    )
    phi_s, nrm_s = signed_distance(own, x.reshape(B * K, n, 3))
    phi_s, nrm_s = phi_s.reshape(B, K, n), nrm_s.reshape(B, K, n, 3)
    interior = (t > 1e-3) & (t < 1 - 1e-3)  # the solver's SEGMENT_END
    phi_s = torch.where(interior, phi_s, torch.full_like(phi_s, float("inf")))
    e = torch.cat((torch.arange(n, device=pos.device), torch.arange(n, device=pos.device)))
    points = torch.cat((pos[:, None, 1:].expand(B, K, n, 3), x), dim=2)
    return (
        torch.cat((phi_n, phi_s), 2),
        torch.cat((nrm_n, nrm_s), 2),
        e,
        torch.cat((torch.ones_like(t), t), 2),
        points,
    )


def penetration(robot: Robot, quaternions: Tensor, obstacles) -> Tensor:
    """(B,) largest depth, mm, of a node or segment of the shape inside a cylinder inflated by the
    robot's radius (as the solver checks it); 0 outside.

    Example:
        >>> import torchcont as tc
        >>> q = tc.model.initial.straight(tc.Robot.paper(), 1, 20, torch.float64, None)
        >>> cyl = tc.Cylinder((0.0, 0.0, -500.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> float(penetration(tc.Robot.paper(), q, [cyl])[0])  # the straight shape runs through its axis
        70.0
    """
    B, n1, _ = quaternions.shape
    cyl = _scaled(robot, obstacles, quaternions)
    if cyl is None:
        return quaternions.new_zeros(B)
    pos = rod.positions(quaternions, 1.0 / (n1 - 1), quaternions.new_zeros(3))
    phi = candidates(cyl, pos)[0]
    return (-phi).clamp_min(0).flatten(1).amax(1) * robot.length


def _scaled(robot: Robot, obstacles, like: Tensor) -> Cylinders | None:
    """The cylinders relative to the base, in units of L, inflated by d/2 (the solver's view)."""
    cyl = as_cylinders(obstacles, like.shape[0], like.dtype, like.device)
    if cyl is None:
        return None
    base = torch.tensor(robot.base_position, dtype=like.dtype, device=like.device)
    return cyl.scaled(base, robot.length, 0.5 * robot.diameter)


def _levers(pos: Tensor, e: Tensor, t: Tensor, x: Tensor) -> Tensor:
    """a (B, m, n, 3): the lever of joint k = 1..n (column k−1) for points x (B, m, 3) at (e, t) of
    the shape with nodes pos (B, n+1, 3); Δx = Σ_k ω_k × a_k."""
    n = pos.shape[1] - 1
    mid = 0.5 * (pos[:, :-1] + pos[:, 1:])  # p_k, the midpoint of element k−1, k = 1..n
    d = pos[:, 1:] - pos[:, :-1]
    k = torch.arange(1, n + 1, device=pos.device)
    past = (k <= e[..., None])[..., None]  # joint k before the candidate's element
    on = (k == e[..., None] + 1)[..., None]  # joint k at the far end of the candidate's element
    d_e = d.gather(1, e[..., None].expand(*e.shape, 3))  # (B, m, 3)
    a_past = x[:, :, None] - mid[:, None]
    a_on = (0.5 * t)[..., None, None] * d_e[:, :, None]
    zero = torch.zeros_like(a_past)
    return torch.where(past, a_past, torch.where(on, a_on.expand_as(a_past), zero))


def project_free(
    robot: Robot,
    quaternions: Tensor,
    obstacles,
    targets: Tensor | None = None,
    margin_mm: float = 0.1,
    iterations: int = 20,
    push_iterations: int = 10,
) -> Tensor:
    """The shape moved out of every inflated cylinder by the least turn of its joints (see the module).

    Samples that are already free (every candidate at least ``margin_mm`` outside) are returned as
    they are; the others get Gauss–Newton steps until they are free and, with ``targets``, their tip
    is within 0.1 mm of the target, at most ``iterations`` with the tip rows and then
    ``push_iterations`` without them.

    Args:
        robot: the robot (length, diameter, base).
        quaternions: (B, n+1, 4) the shape, unit, scalar first, q_0 the base.
        obstacles: the cylinders as given to ``tc.solve`` (a :class:`~torchcont.Cylinders` of B or 1
            samples, Cylinder objects, or None/() for none), mm.
        targets: (B, 3) tip targets, mm, or None (then the tip is free to move).
        margin_mm: the distance outside the inflated cylinder a candidate is moved to, mm.
        iterations, push_iterations: step limits (with and without the tip rows).

    Returns:
        quaternions (B, n+1, 4), same dtype and device.

    Raises:
        ValueError: quaternions not (B, n+1, 4) with n ≥ 1, targets not (B, 3), margin_mm < 0.

    Example:
        >>> import torchcont as tc
        >>> robot = tc.Robot.paper()
        >>> q = tc.model.initial.straight(robot, 1, 20, torch.float64, None)
        >>> cyl = tc.Cylinder((0.0, 0.0, -500.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> p = project_free(robot, q, [cyl])
        >>> float(penetration(robot, p, [cyl])[0]), bool(torch.allclose(p[:, 0], q[:, 0]))
        (0.0, True)
    """
    if quaternions.dim() != 3 or quaternions.shape[2] != 4 or quaternions.shape[1] < 2:
        raise ValueError(f"quaternions must have shape (B, n+1, 4) with n ≥ 1, got {tuple(quaternions.shape)}")
    B, n1, _ = quaternions.shape
    n = n1 - 1
    if targets is not None and tuple(targets.shape) != (B, 3):
        raise ValueError(f"targets must have shape ({B}, 3), got {tuple(targets.shape)}")
    if not margin_mm >= 0:
        raise ValueError(f"margin_mm must be ≥ 0, got {margin_mm!r}")
    cyl = _scaled(robot, obstacles, quaternions)
    if cyl is None:
        return quaternions
    L = robot.length
    dt, dev = quaternions.dtype, quaternions.device
    zero3 = torch.zeros(3, dtype=dt, device=dev)
    goal = None
    if targets is not None:
        goal = (targets.to(dt) - torch.tensor(robot.base_position, dtype=dt, device=dev)) / L
    m = margin_mm / L
    tip_tol = 0.1 / L
    q = quaternions.clone()
    rows = torch.arange(B, device=dev)
    for it in range(iterations + push_iterations):
        with_tip = goal is not None and it < iterations
        qi = q[rows]
        pos = rod.positions(qi, 1.0 / n, zero3)
        phi, normal, e, t, x = candidates(cyl.index(rows), pos, cutoff=2 * HOLD * m)
        phi, normal, t, x = phi.flatten(1, 2), normal.flatten(1, 2), t.flatten(1, 2), x.flatten(1, 2)
        e = e.repeat(cyl.count)
        need = (phi < 0.5 * m).any(1)  # pushed to m; within half of it counts as out
        if it == 0:  # only the shapes that start inside are moved
            moved = need
        need &= moved[rows] if it else need
        if with_tip:
            need |= moved[rows] & ((goal[rows] - pos[:, -1]).norm(dim=-1) > tip_tol)
        keep = need.nonzero().squeeze(1)
        if keep.numel() == 0:
            break
        rows, qi, pos = rows[keep], qi[keep], pos[keep]
        phi, normal, t, x = phi[keep], normal[keep], t[keep], x[keep]
        held = phi < HOLD * m
        c = int(held.sum(1).max())
        order = torch.argsort((~held).to(torch.int8), dim=1, stable=True)[:, :c]  # the rows first
        sel = held.gather(1, order)
        ph = phi.gather(1, order)
        nr = normal.gather(1, order[..., None].expand(-1, -1, 3))
        lever = _levers(pos, e[order], t.gather(1, order), x.gather(1, order[..., None].expand(-1, -1, 3)))
        J = torch.linalg.cross(lever, nr[:, :, None].expand_as(lever), dim=-1)  # (Bi, c, n, 3): a × n
        J = torch.where(sel[..., None, None], J, torch.zeros_like(J)).flatten(2)
        r = torch.where(sel, (m - ph).clamp_min(0), torch.zeros_like(ph))
        if with_tip:  # Δr_n = Σ_k ω_k × (r_n − p_k): row i is (r_n − p_k) × e_i
            a = pos[:, -1:, None] - 0.5 * (pos[:, None, :-1] + pos[:, None, 1:])  # (Bi, 1, n, 3)
            eye = torch.eye(3, dtype=dt, device=dev)[None, :, None]  # (1, 3, 1, 3)
            Jt = torch.linalg.cross(a.expand(-1, 3, -1, -1), eye.expand(len(keep), -1, n, -1), dim=-1)
            J = torch.cat((J, Jt.flatten(2)), 1)
            r = torch.cat((r, goal[rows] - pos[:, -1]), 1)
        # the least-norm ω of the rows J ω = r (Levenberg-damped), each joint's turn capped
        A = J @ J.transpose(1, 2) + DAMPING * torch.eye(J.shape[1], dtype=dt, device=dev)
        w = (J.transpose(1, 2) @ torch.linalg.solve(A, r[..., None]))[..., 0].reshape(-1, n, 3)
        w = w / (w.norm(dim=-1).amax(1).clamp_min(MAX_STEP_RAD) / MAX_STEP_RAD)[:, None, None]
        qn = qi.clone()
        qn[:, 1:] = quat.multiply(quat.exp_map(torch.cumsum(w, dim=1)), qi[:, 1:])  # q_m ← Exp(Σ_{k≤m} ω_k) ⊗ q_m
        q[rows] = qn / qn.norm(dim=-1, keepdim=True)
    return q


def contact_set(robot: Robot, quaternions: Tensor, obstacles, multipliers: Tensor) -> tuple[Tensor, Tensor]:
    """The node contact forces and contacts of a shape with candidate multipliers, as a
    :class:`torchcont.Solution` reports them: each candidate's multiplier along its outward normal
    (a segment point's shared (1 − t, t) between its end nodes, as the solver does).

    Args:
        robot: the robot.
        quaternions: (B, n+1, 4) the shape.
        obstacles: the K cylinders (as given to ``tc.solve``), mm.
        multipliers: (B, K, 2n) N, ≥ 0 (nodes 1..n, then segments 0..n−1).

    Returns:
        contact_forces (B, n+1, 3) N, world frame; contacts (B, n+1, K) bool.
    """
    B, n1, _ = quaternions.shape
    n = n1 - 1
    cyl = _scaled(robot, obstacles, quaternions)
    K = 0 if cyl is None else cyl.count
    if tuple(multipliers.shape) != (B, K, 2 * n):
        raise ValueError(f"multipliers must have shape ({B}, {K}, {2 * n}), got {tuple(multipliers.shape)}")
    forces = quaternions.new_zeros(B, K, n1, 3)
    if K:
        pos = rod.positions(quaternions, 1.0 / n, quaternions.new_zeros(3))
        _, normal, e, t, _ = candidates(cyl, pos)
        f = multipliers.to(quaternions)[..., None] * normal  # (B, K, 2n, 3)
        lo = torch.where(torch.arange(2 * n, device=t.device) < n, torch.zeros_like(t), 1.0 - t)
        e = e.expand(B, K, 2 * n)[..., None].expand(-1, -1, -1, 3)
        forces.scatter_add_(2, e, lo[..., None] * f)
        forces.scatter_add_(2, e + 1, (1.0 - lo)[..., None] * f)
    return forces.sum(1), (forces.norm(dim=-1) > 0).permute(0, 2, 1)
