"""What the warm-start network sees and gives: its input features and its shape representation.

Inputs: the target over L (``INPUT_FEATURES``) and, for a network with obstacle slots, 12 numbers
per cylinder slot (:func:`obstacle_features`, optionally 4n per slot where the closed-form hanging
chain meets the cylinder); for a forward network the rest curvature (:func:`forward_input_features`).

Output shape: per-element rotation increments δ_i in the body frame, composed from the clamped base as

    q_0 = q_base,   q_i = q_{i−1} ⊗ Exp(δ_i),  i = 1..n   (:func:`compose`, inverse :func:`increments`).

Why this representation:

* Exp maps every δ ∈ ℝ³ to a unit quaternion, so every output is a valid configuration, with the
  base fixed by construction.
* It is continuous both ways on the data: the increments are small (|δ_i| = |ω|·L/n, well below π),
  so the map shape → increments has no wrap-around, unlike absolute per-node axis-angle or Euler
  angles, which jump where a node turns through π (targets above a hanging robot's base turn the
  tip by up to π). Neighbouring quaternions keep the same sign, as the rod's interpolation needs.
* It is the solver's own retraction (q ⊗ Exp(δ)), and the increments are curvature × l.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..model import quaternion as quat
from ..model.obstacles import Cylinders, as_cylinders, closest_on_segments, signed_distance
from ..model.robot import Robot

INPUT_FEATURES = ("target_x/L", "target_y/L", "target_z/L")
# per cylinder slot (see obstacle_features): centre relative to the base / L, the axis as the
# sign-free tensor a·aᵀ, radius / L and length / L (before the solver's inflation), present
SLOT_FEATURES = ("centre_x/L", "centre_y/L", "centre_z/L", "axx", "ayy", "azz", "axy", "axz", "ayz", "radius/L")
SLOT_FEATURES = SLOT_FEATURES + ("length/L", "mask")
LENGTH_CAP = 3.0  # lengths saturate at 3 L (an infinite cylinder is one of 3 L centred at the base's foot point)


BACKBONE_BAND = 0.05  # backbone features: nodes of the reference shape closer than 0.05 L to an obstacle


def input_features(obstacle_slots: int = 0, backbone_nodes: int = 0) -> tuple[str, ...]:
    """Names of the network inputs for ``obstacle_slots`` cylinder slots (slot k's as ``obs<k>.<name>``),
    with ``backbone_nodes`` = n per-node features per slot for a network with ``backbone_features``."""
    names = [f"obs{k}.{f}" for k in range(obstacle_slots) for f in SLOT_FEATURES]
    for k in range(obstacle_slots):
        for j in range(1, backbone_nodes + 1):
            names += [f"obs{k}.near{j}", f"obs{k}.push{j}_x", f"obs{k}.push{j}_y", f"obs{k}.push{j}_z"]
    return INPUT_FEATURES + tuple(names)


def forward_input_features(n_elements: int) -> tuple[str, ...]:
    """Names of the inputs of a forward network (``WarmStartConfig(mode="forward")``) at n: the rest
    curvature ω0 (B, n, 3) of each element times the section length L / n_sections (rad, the bend
    of a section; O(1) for the airbag strokes), row by row."""
    return tuple(f"rest{i}_{c}*L/sections" for i in range(1, n_elements + 1) for c in "xyz")


def log_map(q: Tensor) -> Tensor:
    """Rotation vector v (..., 3), rad, with Exp(v) = q exactly (sign included) for unit q (..., 4).

    The angle |v| = 2·atan2(|q_vec|, q_scalar) lies in [0, 2π): q and −q give different vectors.
    The sign matters here: the rod interpolates neighbouring quaternions linearly (Eq. 26), so
    q_i and −q_i are different shapes of element i.
    """
    w, v = q[..., 0], q[..., 1:]
    s = v.norm(dim=-1)
    angle = 2.0 * torch.atan2(s, w)
    scale = torch.where(s > 1e-12, angle / s.clamp_min(1e-300), 2.0 / w.clamp_min(1e-300))
    return v * scale[..., None]


def increments(q: Tensor) -> Tensor:
    """Body-frame increments δ_i = Log(q̄_{i−1} ⊗ q_i) (B, n, 3), rad, of quaternions (B, n+1, 4);
    :func:`compose` inverts it."""
    return log_map(quat.multiply(quat.conjugate(q[:, :-1]), q[:, 1:]))


# Hamilton product as a bilinear form: (a ⊗ b)_k = Σ_ij a_i b_j HAMILTON[i, j, k] (scalar first)
HAMILTON = torch.stack([quat.multiply(u, torch.eye(4, dtype=torch.float64)) for u in torch.eye(4, dtype=torch.float64)])


def compose(base_quaternion: Tensor, delta: Tensor) -> Tensor:
    """Quaternions (B, n+1, 4) from the base (4,) and increments δ (B, n, 3): q_i = q_{i−1} ⊗ Exp(δ_i).

    Each step is one matmul and one bmm (the product's bilinear form) instead of the 28 elementwise
    operations of ``quaternion.multiply``: 0.8 instead of 1.4 ms at B = 1024, n = 20 (float32, one
    thread), a third of a forward network's inference. Same products up to rounding.
    """
    B, n, _ = delta.shape
    e = quat.exp_map(delta)
    H = HAMILTON.to(delta).reshape(4, 16)
    out = [base_quaternion.to(delta).expand(B, 4)]
    for i in range(n):
        left = torch.matmul(out[-1], H).reshape(B, 4, 4)  # left[b, j, k] = Σ_i q_i H[i, j, k]
        out.append(torch.bmm(e[:, i, None], left)[:, 0])
    return torch.stack(out, dim=1)


def obstacle_features(
    robot: Robot, targets: Tensor, obstacles, slots: int, backbone: Tensor | None = None
) -> tuple[Tensor, Tensor, int]:
    """Per-slot cylinder features in a canonical slot order, for a network with ``slots`` slots.

    Representation, per cylinder (``SLOT_FEATURES``, 12 numbers; an empty slot is all zeros):

    * centre − base, over L. For a finite cylinder its centre; an infinite cylinder has no centre,
      so the foot of the perpendicular from the base onto the axis is used (any point of the axis
      describes the same cylinder; this one is unique).
    * the axis as a·aᵀ (a_x², a_y², a_z², a_x a_y, a_x a_z, a_y a_z): a and −a are the same
      cylinder, and unlike flipping a to a canonical sign, a·aᵀ is continuous in the axis.
    * radius / L and length / L as given (before the solver's inflation by d/2); lengths saturate
      at ``LENGTH_CAP`` = 3 L (an infinite cylinder reads as 3 L centred at its foot point: within
      the robot's reach |r − base| ≤ L the two are the same obstacle).
    * mask: 1 for a cylinder, 0 for an empty slot.

    Slot order: the cylinders are sorted by the signed distance of the inflated cylinder to the
    chord base → target (nearest first, empty slots last), so the features, and the network, do
    not depend on the order in which the cylinders are given; the multipliers are handed back in
    the given order (``order``). Not built in: rotations of the whole problem about the vertical
    (a symmetry of the hanging robot) and translations; the network learns them from the data.

    Args:
        robot: the robot (base, length, diameter).
        targets: (B, 3) targets, mm.
        obstacles: a :class:`~torchcont.Cylinders` (B or 1 samples, mm, as given to ``tc.solve``),
            a :class:`~torchcont.Cylinder` or a sequence of them, or None (every slot empty).
        slots: K, the network's slots; fewer cylinders are padded with empty slots.
        backbone: optional (B, n+1, 3) node positions of a reference shape, mm: then 4n features
            per slot follow the K·12 (see ``WarmStartConfig.backbone_features``), slots in the same order.

    Returns:
        features (B, K·12 [+ K·4n]), order (B, K) int64 (sorted slot j holds given slot order[:, j]; the
        padding slots have indices ≥ the given count), and the given count.

    Raises:
        ValueError: more cylinders than slots.

    Example:
        >>> import torchcont as tc
        >>> P = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64)
        >>> far = tc.Cylinder((0.0, 900.0, 0.0), (1.0, 0.0, 0.0), 50.0, 300.0)
        >>> near = tc.Cylinder((150.0, 0.0, -400.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> x, order, count = obstacle_features(tc.Robot.paper(), P, [far, near], 3)
        >>> tuple(x.shape), order.tolist(), count
        ((1, 36), [[1, 0, 2]], 2)
    """
    B = targets.shape[0]
    dt, dev = targets.dtype, targets.device
    cyl = as_cylinders(obstacles, B, dt, dev) if obstacles is not None else None
    count = 0 if cyl is None else cyl.count
    if count > slots:
        raise ValueError(f"this network has {slots} obstacle slots, got {count} cylinders")
    L = robot.length
    base = torch.tensor(robot.base_position, dtype=dt, device=dev)
    pad = slots - count

    def padded(t: Tensor | None, shape: tuple, fill: float) -> Tensor:
        extra = torch.full((B, pad, *shape), fill, dtype=dt, device=dev)
        return extra if t is None else torch.cat((t.expand(B, *t.shape[1:]).to(dt), extra), dim=1)

    point = padded(None if cyl is None else cyl.point, (3,), 0.0)
    axis = padded(None if cyl is None else cyl.direction, (3,), 0.0)
    axis[:, count:, 0] = 1.0
    radius = padded(None if cyl is None else cyl.radius, (), 1.0)
    half = padded(None if cyl is None else cyl.half_length, (), 1.0)
    mask = torch.zeros(B, slots, dtype=torch.bool, device=dev)
    if cyl is not None:
        mask[:, :count] = cyl.mask.expand(B, count)
    full = Cylinders(point, axis, radius, half, mask)
    # canonical order: signed distance of the inflated cylinder to the chord base → target
    probe = full.scaled(base, L, 0.5 * robot.diameter)
    a = torch.zeros(B, 1, 3, dtype=dt, device=dev)
    b = ((targets - base) / L)[:, None]
    t = closest_on_segments(probe, a, b)  # (B, K, 1)
    x = a + t * (b - a)  # (B, K, 3): each cylinder's nearest chord point
    phi, _ = signed_distance(probe, x)  # (B, K, K): keep the own cylinder's
    k = torch.arange(slots, device=dev)
    key = phi[:, k, k]
    order = torch.argsort(torch.where(mask, key, torch.full_like(key, float("inf"))), dim=1, stable=True)
    finite = torch.isfinite(half)
    foot = point + ((base - point) * axis).sum(-1, keepdim=True) * axis
    centre = torch.where(finite[..., None], point, foot)
    length = torch.where(finite, 2 * half, torch.full_like(half, float("inf"))).clamp(max=LENGTH_CAP * L) / L
    ax, ay, az = axis.unbind(-1)
    feats = torch.cat(
        (
            (centre - base) / L,
            torch.stack((ax * ax, ay * ay, az * az, ax * ay, ax * az, ay * az), -1),
            (radius / L)[..., None],
            length[..., None],
            torch.ones_like(radius)[..., None],
        ),
        dim=-1,
    )
    feats = torch.where(mask[..., None], feats, torch.zeros_like(feats))
    feats = feats.gather(1, order[..., None].expand(-1, -1, feats.shape[-1])).flatten(1)
    if backbone is not None:
        phi, normal = signed_distance(probe, ((backbone[:, 1:].to(dt) - base) / L))  # (B, K, n), (B, K, n, 3)
        near = (BACKBONE_BAND - phi).clamp_min(0)  # 0 for empty slots (φ = +inf)
        per = torch.cat((near[..., None], near[..., None] * normal), -1)  # (B, K, n, 4)
        per = per.gather(1, order[:, :, None, None].expand_as(per))
        feats = torch.cat((feats, per.flatten(1)), dim=1)
    return feats, order, count
