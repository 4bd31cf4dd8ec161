"""Initial guesses for the inverse model (closed form, from the target alone).

* ``straight``: every node at the base orientation (the paper's start), bent into an arc with an axial
  tip-force guess for targets near the base axis, where the straight rod is a critical point
  (:func:`tilted`), and turned back for targets behind the base tangent plane (:func:`uturn`).
* ``catenary``: the shape of an inextensible chain of length L hung from the base to the target,
  exact in the limit w·L³/EI → ∞ that the paper robot is close to (w·L³/EI ≈ 3.4·10⁵, seed note 7),
  with the chain's tension at the tip as the tip-force guess.
* ``auto`` (default of :func:`torchcont.solve`): ``catenary`` when w·L³/EI ≥ 100, else ``straight``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from . import quaternion as quat
from .robot import Robot

HEAVY = 100.0  # w·L³/EI above which the catenary is the default start
AXIAL_CONE = 0.3  # rad about the base tangent within which the straight start is bent (see tilted)
TAUT = 3e-2  # slack (in L) of a target near the axis below which catenary hands over to tilted


def straight(robot: Robot, B: int, n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(B, n+1, 4): every node at the base orientation."""
    qb = torch.tensor(robot.base_quaternion, dtype=dtype, device=device)
    return qb.expand(B, n + 1, 4).clone()


def is_heavy(robot: Robot) -> bool:
    """True when weight dominates bending stiffness: w·L³/EI ≥ 100."""
    return robot.weight_per_length * robot.length**3 / robot.EI >= HEAVY


# torch's vectorised sinh, cosh and atan2 round differently from their scalar tails, so a sample's
# start would depend on its place in the batch; these forms go through exp, expm1 and atan, which do not.
def _sinh(x: Tensor) -> Tensor:
    return 0.5 * (torch.expm1(x) - torch.expm1(-x))


def _cosh(x: Tensor) -> Tensor:
    return 0.5 * (torch.exp(x) + torch.exp(-x))


def _angle(y: Tensor, x: Tensor) -> Tensor:
    """atan2(y, x) ∈ [0, π] for y ≥ 0, by the half-angle tangent (both denominators > 0)."""
    r = torch.sqrt(x * x + y * y)
    tiny = torch.finfo(x.dtype).tiny
    ahead = 2.0 * torch.atan(y / (r + x).clamp_min(tiny))
    behind = math.pi - 2.0 * torch.atan(y / (r - x).clamp_min(tiny))
    return torch.where(x >= 0, ahead, behind)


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
    eps, tiny = torch.finfo(dt).eps, torch.finfo(dt).tiny  # the guards below hold in float32 too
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
    eh = torch.where(hn[:, None] > 1e-9 * L, hv / hn.clamp_min(tiny)[:, None], perp)
    dy = dy.clamp(-L * (1 - max(1e-9, 8 * eps)), L * (1 - max(1e-9, 8 * eps)))
    # a target (almost) straight below or above gets 1 mm of horizontal offset per metre, but never so
    # much that the chord outgrows the chain (then the tension guess diverges as |target| → L)
    span = torch.sqrt((L * L - dy * dy).clamp_min(1e-30))
    h = torch.where(hn < 1e-3 * L, torch.minimum(torch.full_like(hn, 1e-3 * L), 0.5 * span), hn)
    k = (span / h).clamp_min(1.0 + max(1e-12, 64 * eps))
    # sinh(z)/z = k for z = h/2a; start from the small-z or the large-z asymptote, then Newton
    z = torch.where(k > 10.0, torch.log(2.0 * k * torch.log(2.0 * k)), torch.sqrt(6.0 * (k - 1.0)))
    for _ in range(30):
        z = (z - (_sinh(z) - k * z) / (_cosh(z) - k)).clamp_min(1e-8)
    a = h / (2.0 * z)
    u0 = 0.5 * (torch.log((L + dy) / (L - dy)) - h / a)
    s = torch.linspace(0.0, L, n + 1, dtype=dt, device=dev)
    u = torch.asinh(_sinh(u0)[:, None] + s[None] / a[:, None])
    t = (1.0 / _cosh(u))[..., None] * eh[:, None] + torch.tanh(u)[..., None] * (-down)
    # minimal rotation tb → t; antiparallel tangents turn by π about an axis ⟂ tb
    c = (t * tb).sum(-1, keepdim=True)
    rot = torch.cat((1.0 + c, torch.cross(tb.expand_as(t), t, dim=-1)), dim=-1)
    norm = rot.norm(dim=-1, keepdim=True)
    axis = torch.cross(tb.expand_as(eh), eh, dim=-1)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(tiny)
    flip = torch.cat((torch.zeros_like(axis[:, :1]), axis), dim=-1)[:, None].expand_as(rot)
    rot = torch.where(norm > 1e-6, rot / norm.clamp_min(tiny), flip)
    q = quat.multiply(rot, qb.expand_as(rot))
    q[:, 0] = qb
    tension = robot.weight_per_length * a
    tip_force = tension[:, None] * (eh + _sinh(u[:, -1])[:, None] * (-down))
    # Near full reach on the base axis the chain's tip tension (≈ w·slack/2) is far below the load
    # the rod's stiffness takes when pushed along its axis, and the solver stalled from the chain
    # (slack ≤ 1e-7·L on the paper robot, up to 1e-2·L for stiffer heavy ones): the tilted start takes over.
    taut = (r.norm(dim=-1) > L * (1.0 - TAUT)) & _near_axis(r, tb)
    if bool(taut.any()):
        q_t, f_t = tilted(robot, targets, n)
        q, tip_force = torch.where(taut[:, None, None], q_t, q), torch.where(taut[:, None], f_t, tip_force)
    return q, tip_force


def _near_axis(r: Tensor, tb: Tensor) -> Tensor:
    """(B,) True where r (B, 3) lies within :data:`AXIAL_CONE` of the base tangent tb (3,)."""
    along = r @ tb
    return _angle((r - along[:, None] * tb).norm(dim=-1), along) < AXIAL_CONE


def _bend_angle(d: Tensor, b: float) -> Tensor:
    """Turning angle θ ∈ (0, π] of a unit-length rod, straight over 1 − b and then a circular arc over
    b, whose tip lies at distance d ∈ (0, 1] from its base (bisection: the distance falls with θ)."""

    def dist(th: Tensor) -> Tensor:
        return torch.hypot(1.0 - b + b * torch.sin(th) / th, b * (1.0 - torch.cos(th)) / th)

    lo, hi = torch.zeros_like(d), torch.full_like(d, math.pi)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        longer = dist(mid) > d
        lo, hi = torch.where(longer, mid, lo), torch.where(longer, hi, mid)
    return 0.5 * (lo + hi)


def axial_load(robot: Robot, n: int) -> float:
    """The tip force, N, at which the hanging rod of n elements buckles when its tip is pushed back
    along its axis: 20.19·EI/L² (clamped–pinned Euler load) + 0.35·w·L for a light rod, and for a
    heavy one (:func:`is_heavy`) 1.9·(EI·w²)^(1/3), a column buckled over its lowest ℓ = P/w, raised
    by (h/ℓ)^(1/2) where ℓ is shorter than an element h = L/n. The constants are those of the solved
    robots at |P| → L (w·L³/EI = 0 to 3.4·10⁵, n = 20 and 40)."""
    L, EI, w = robot.length, robot.EI, robot.weight_per_length
    if not is_heavy(robot):
        return 20.19 * EI / L**2 + 0.35 * w * L
    load = 1.9 * (EI * w * w) ** (1.0 / 3.0)
    return load * max(1.0, L / n / (load / w)) ** 0.5


def _uturn_angle(d: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor]:
    """Turning angle θ ∈ [α, 2α] of a unit-length rod that turns at constant curvature through θ
    over its first a and runs straight after, with its tip on the ray at angle α from the base
    tangent at distance d ∈ [sin α/α, 1] (bisection: the distance falls from 1 at θ = α, a = 0, to
    sin α/α at θ = 2α, a = 1, the whole rod an arc). In the plane (u along the tangent, v across),
    tip(a) = (cos θ, sin θ) + a·w(θ), w = (sin θ/θ − cos θ, (1 − cos θ)/θ − sin θ): the a of
    the ray is closed form for each θ. Returns (θ, a), rad and units of L."""

    def reach(th: Tensor) -> tuple[Tensor, Tensor]:
        cu, cv = torch.cos(th), torch.sin(th)
        wu, wv = torch.sin(th) / th - cu, (1.0 - cu) / th - cv
        au, av = torch.cos(alpha), torch.sin(alpha)
        a = -(cu * av - cv * au) / (wu * av - wv * au)  # tip × ray direction = 0
        return a, (cu + a * wu) * au + (cv + a * wv) * av

    lo, hi = alpha.clone(), 2.0 * alpha
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        farther = reach(mid)[1] > d
        lo, hi = torch.where(farther, mid, lo), torch.where(farther, hi, mid)
    th = 0.5 * (lo + hi)
    return th, reach(th)[0].clamp(1e-6, 1.0)


def uturn(robot: Robot, targets: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """A start that turns back, for targets behind the base tangent plane ((r − r_0)·t_0 < 0).

    The straight rod is a critical point of the tip map for a target on its axis behind it (no
    first-order motion of the tip along the axis), and from it a light robot stalls there ((0, 0,
    300) mm, weight_per_length = 0). This start bends at constant curvature through θ over its
    first a·L and runs straight after (the shape of a rod pulled back at its tip: no moment at
    the tip, the most bending at the clamp), θ ∈ [α, 2α] and a chosen so that the continuous
    shape's tip lies on the target (:func:`_uturn_angle`; α the target's angle from the base
    tangent; the n elements' tip is off it where a·L is about an element or less, tens of mm near
    full reach: a start, not an answer); targets closer
    than sin α/α·L (beside the base) get the whole rod as one arc through 2α, towards them. The
    turn is towards the target (about a fixed axis for targets on the axis). The tip-force guess
    is zero. Targets in front of the tangent plane keep the straight rod.

    Args:
        robot: robot.
        targets: (B, 3) tip targets, mm.
        n: number of elements.

    Returns:
        quaternions (B, n+1, 4) and tip force guesses (B, 3), N (zero).
    """
    dt, dev = targets.dtype, targets.device
    qb, tb, r, along, ln, e = _target_frame(robot, targets)
    alpha = _angle(ln, along).clamp(math.pi / 2, math.pi)
    d = r.norm(dim=-1).clamp(1e-6, 1.0 - 1e-9)
    theta, a = _uturn_angle(d.clamp_min(torch.sin(alpha) / alpha), alpha)
    s = torch.linspace(0.0, 1.0, n + 1, dtype=dt, device=dev)
    behind = along < 0
    angle = torch.where(behind, theta, torch.zeros_like(theta))[:, None] * (s / a[:, None]).clamp(max=1.0)
    rot = quat.exp_map(angle[..., None] * torch.cross(tb.expand_as(e), e, dim=-1)[:, None])
    return quat.multiply(rot, qb.expand_as(rot)), torch.zeros_like(r)


def _target_frame(robot: Robot, targets: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Base quaternion qb (4,) and tangent tb (3,); targets r (B, 3) from the base in L, their
    components along tb (B,) and across it (norm (B,), unit direction e (B, 3); a fixed
    perpendicular for targets on the axis)."""
    dt, dev = targets.dtype, targets.device
    qb = torch.tensor(robot.base_quaternion, dtype=dt, device=dev)
    tb = quat.tangent(qb)
    r = (targets - torch.tensor(robot.base_position, dtype=dt, device=dev)) / robot.length
    along = r @ tb
    lateral = r - along[:, None] * tb
    ln = lateral.norm(dim=-1)
    seed = torch.eye(3, dtype=dt, device=dev)[tb.abs().argmin()]
    perp = seed - (seed @ tb) * tb
    e = torch.where(ln[:, None] > 1e-12, lateral / ln.clamp_min(1e-12)[:, None], perp / perp.norm())
    return qb, tb, r, along, ln, e


def tilted(robot: Robot, targets: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """The straight start, bent where it is a critical point of the tip map (the start of ``straight``).

    The straight rod cannot move its tip along its own axis to first order, so from it the solver
    stalls on every target within :data:`AXIAL_CONE` of the base tangent. There the rod starts
    straight and ends in a circular arc over its last min(L, P/w) (the part that :func:`axial_load`
    P compresses against its weight; the whole rod when that arc cannot come close enough), bent
    so that the tip is at the target's distance, towards the target (about a fixed axis for targets
    on the axis), with P pushing back along the axis as the tip-force guess. Targets behind the
    base tangent plane start from :func:`uturn`. Other targets keep the straight rod and a zero
    tip force.

    Args:
        robot: robot.
        targets: (B, 3) tip targets, mm.
        n: number of elements.

    Returns:
        quaternions (B, n+1, 4) and tip force guesses (B, 3), N.
    """
    dt, dev = targets.dtype, targets.device
    L, w = robot.length, robot.weight_per_length
    qb, tb, r, along, ln, e = _target_frame(robot, targets)
    near = _near_axis(r, tb)
    load = axial_load(robot, n)
    b = min(1.0, load / (w * L)) if w > 0 else 1.0  # the share of the rod that the load compresses
    d = r.norm(dim=-1).clamp(1e-6, 1.0)
    theta = _bend_angle(d, b)
    whole = theta > math.pi * (1.0 - 1e-9)  # the end arc cannot bring the tip in that far
    theta = torch.where(whole, _bend_angle(d, 1.0), theta)
    s = torch.linspace(0.0, 1.0, n + 1, dtype=dt, device=dev)
    frac = torch.where(whole[:, None], s, ((s - (1.0 - b)) / b).clamp(0.0, 1.0))
    angle = torch.where(near, theta, torch.zeros_like(theta))[:, None] * frac
    rot = quat.exp_map(angle[..., None] * torch.cross(tb.expand_as(e), e, dim=-1)[:, None])
    q = quat.multiply(rot, qb.expand_as(rot))
    # at full reach the straight rod is the answer, and pushing it would make it an unstable one
    f = torch.where((near & (d < 1.0))[:, None], -load * tb.expand_as(r), torch.zeros_like(r))
    behind = along < 0
    if bool(behind.any()):
        q_u, f_u = uturn(robot, targets, n)
        q, f = torch.where(behind[:, None, None], q_u, q), torch.where(behind[:, None], f_u, f)
    return q, f
