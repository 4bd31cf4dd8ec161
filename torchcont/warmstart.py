"""The learned inverse model that warm-starts the solver (inference, then LM refinement).

An MLP maps the target, normalised by L (and, for a network with obstacle slots, features of up to
K cylinders, :func:`obstacle_features`), to a configuration: per-element rotation increments δ_i in
the body frame, composed from the clamped base as

    q_0 = q_base,   q_i = q_{i−1} ⊗ Exp(δ_i),  i = 1..n,

and a guess of the tip force (the kkt multiplier, seed note 3); with obstacles also the contact
multipliers λ (B, K, 2n) of Table 2's loop, so that the solve starts in contact. Why this representation:

* Exp maps every δ ∈ ℝ³ to a unit quaternion, so every output is a valid configuration, with the
  base fixed by construction.
* It is continuous both ways on the data: the increments are small (|δ_i| = |ω|·L/n, well below π),
  so the map shape → increments has no wrap-around, unlike absolute per-node axis-angle or Euler
  angles, which jump where a node turns through π (targets above a hanging robot's base turn the
  tip by up to π). Neighbouring quaternions keep the same sign, as the rod's interpolation needs.
* It is the solver's own retraction (q ⊗ Exp(δ)), and the increments are curvature × l.

Training (``train/train_warmstart.py``) fits the increments, the node positions and the tip
position through :func:`torchcont.model.rod.positions` (differentiable), so that the network's own tip
error is what is minimised, not just a proxy.

:func:`learned_init` is what ``tc.solve(..., init="learned")`` calls: it finds a checkpoint made for
that robot and n in ``checkpoints/`` (or the files given), caches the network, and returns the
quaternions; with obstacles ``tc.solve`` calls :func:`learned_contact_start` (a checkpoint with K
obstacle slots; its multipliers start the contact loop in contact). The solver result never
depends on the network being good: the prediction is only LM's starting point; a bad guess costs
iterations, not correctness.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from .model import quaternion as quat
from .model import rod
from .model.initial import catenary
from .model.obstacles import Cylinders, as_cylinders, closest_on_segments, signed_distance
from .model.robot import Robot
from .solver.result import Solution
from .solver.status import Status

CHECKPOINT_FORMAT = "torchcont-warmstart"
CHECKPOINT_VERSION = 1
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


def default_checkpoint() -> Path:
    """Path of the shipped checkpoint for the paper robot at n = 20."""
    return checkpoint_dir() / "warmstart_paper_n20.pt"


def checkpoint_dir() -> Path:
    """Where the learned warm starts are looked for: ``$TORCHCONT_CHECKPOINTS`` if set, else the
    repository's ``checkpoints/`` folder (an editable install; a wheel does not carry it)."""
    env = os.environ.get("TORCHCONT_CHECKPOINTS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "checkpoints"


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


def compose(base_quaternion: Tensor, delta: Tensor) -> Tensor:
    """Quaternions (B, n+1, 4) from the base (4,) and increments δ (B, n, 3): q_i = q_{i−1} ⊗ Exp(δ_i)."""
    B, n, _ = delta.shape
    e = quat.exp_map(delta)
    out = [base_quaternion.to(delta).expand(B, 4)]
    for i in range(n):
        out.append(quat.multiply(out[-1], e[:, i]))
    return torch.stack(out, dim=1)


@dataclasses.dataclass(frozen=True)
class WarmStartConfig:
    """Architecture of the network.

    Attributes:
        hidden: widths of the hidden layers.
        activation: "silu" or "tanh" (smooth: the map target → shape is smooth).
        input_features: names of the input features, in order: the target over L, then
            ``len(SLOT_FEATURES)`` features per obstacle slot (:func:`input_features`; filled in
            from ``obstacle_slots`` when left at the free-space default).
        prior: "none" (the network gives the increments and tip force itself) or "catenary" (it
            gives corrections to the closed-form hanging-chain start of :func:`torchcont.model.initial.catenary`:
            δ = δ_chain + Δδ, f = f_chain + Δf; heavy robots with weight only). The prior is the
            free hanging chain, with obstacles too (the network learns the detour).
        obstacle_slots: K, the number of cylinder slots (0: a free-space network). With K > 0 the
            network also outputs the contact multipliers (B, K, 2n), N.
        multiplier_floor: predicted multipliers below this share of F_ref = EI/L² + wL are set to
            exactly 0 by the predict methods (softplus never gives 0, and a multiplier > 0 gives its
            candidate a contact slot in the solve's first outer iteration).
        backbone_features: with obstacle slots, also give the network where the closed-form hanging
            chain (:func:`torchcont.model.initial.catenary`, the free shape's closed form) meets each
            cylinder: per slot and node j = 1..n, near_j = max(0, b − φ_j) and near_j·∇φ_j, with
            φ_j the signed distance (units of L) of node j to the inflated cylinder and b =
            ``BACKBONE_BAND`` (4n more inputs per slot; needs a robot with weight).
    """

    hidden: tuple[int, ...] = (256, 256, 256)
    activation: str = "silu"
    input_features: tuple[str, ...] = INPUT_FEATURES
    prior: str = "none"
    obstacle_slots: int = 0
    multiplier_floor: float = 0.005
    backbone_features: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "input_features", tuple(self.input_features))
        K = self.obstacle_slots
        if isinstance(K, bool) or not isinstance(K, int) or K < 0:
            raise ValueError(f"obstacle_slots must be an integer ≥ 0, got {K!r}")
        if not (0.0 <= self.multiplier_floor < 1.0):
            raise ValueError(f"multiplier_floor must be in [0, 1), got {self.multiplier_floor!r}")
        if self.backbone_features and not K:
            raise ValueError("backbone_features needs obstacle_slots > 0")
        if K and self.input_features == INPUT_FEATURES and not self.backbone_features:
            object.__setattr__(self, "input_features", input_features(K))
        if self.input_features[3:] and not self.backbone_features and self.input_features != input_features(K):
            raise ValueError(
                f"input_features for obstacle_slots={K} must be torchcont.warmstart.input_features({K}), "
                f"got {len(self.input_features)} names"
            )
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {self.hidden!r}")
        if self.activation not in ("silu", "tanh"):
            raise ValueError(f"activation must be 'silu' or 'tanh', got {self.activation!r}")
        if self.prior not in ("none", "catenary"):
            raise ValueError(f"prior must be 'none' or 'catenary', got {self.prior!r}")
        if tuple(self.input_features[:3]) != INPUT_FEATURES:
            raise ValueError(f"input_features must start with {INPUT_FEATURES}, got {self.input_features!r}")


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


MULTIPLIER_BIAS = -6.0  # initial bias of the multiplier outputs: softplus(−6)·F_ref is below the floor


class WarmStart(nn.Module):
    """MLP from targets (and cylinder obstacles) to a starting configuration of the solver, for one
    robot and n.

    Args:
        robot: the robot the network is for (its length, base, weight fix the scaling).
        n_elements: n.
        config: :class:`WarmStartConfig` (``obstacle_slots`` K > 0: a network with obstacle inputs
            that also predicts the contact multipliers).

    Example:
        >>> import torchcont as tc
        >>> net = WarmStart(tc.Robot.paper(), 4, WarmStartConfig(hidden=(8,)))
        >>> q = net.predict(torch.tensor([[300.0, 0.0, -800.0]]))
        >>> tuple(q.shape), bool(torch.allclose(q.norm(dim=-1), torch.ones(1, 5)))
        ((1, 5, 4), True)
        >>> net3 = WarmStart(tc.Robot.paper(), 4, WarmStartConfig(hidden=(8,), obstacle_slots=3))
        >>> cyl = tc.Cylinder((150.0, 0.0, -400.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> q, f, lam = net3.predict_contact(torch.tensor([[300.0, 0.0, -800.0]]), [cyl])
        >>> tuple(lam.shape), bool((lam >= 0).all())
        ((1, 1, 8), True)
    """

    def __init__(self, robot: Robot, n_elements: int, config: WarmStartConfig | None = None) -> None:
        super().__init__()
        if not isinstance(robot, Robot):
            raise TypeError(f"robot must be a torchcont.Robot, got {type(robot).__name__}")
        if isinstance(n_elements, bool) or not isinstance(n_elements, int) or n_elements < 1:
            raise ValueError(f"n_elements must be an integer ≥ 1, got {n_elements!r}")
        self.robot = robot
        self.n_elements = n_elements
        self.config = config or WarmStartConfig()
        if self.config.prior == "catenary" and robot.weight_per_length <= 0:
            raise ValueError("prior='catenary' needs a robot with weight_per_length > 0")
        if self.config.backbone_features:
            if robot.weight_per_length <= 0:
                raise ValueError("backbone_features needs a robot with weight_per_length > 0 (the hanging chain)")
            names = input_features(self.config.obstacle_slots, n_elements)
            if self.config.input_features == INPUT_FEATURES:
                self.config = dataclasses.replace(self.config, input_features=names)
            elif self.config.input_features != names:
                raise ValueError(
                    f"input_features for obstacle_slots={self.config.obstacle_slots} with backbone features at "
                    f"n={n_elements} must be torchcont.warmstart.input_features(K, n), got "
                    f"{len(self.config.input_features)} names"
                )
        act = {"silu": nn.SiLU, "tanh": nn.Tanh}[self.config.activation]
        layers: list[nn.Module] = []
        width = len(self.config.input_features)
        for h in self.config.hidden:
            layers += [nn.Linear(width, h), act()]
            width = h
        K = self.config.obstacle_slots
        # outputs: n·δ (3n), tip force / F_ref (3), then K·2n multiplier logits (obstacle networks)
        layers.append(nn.Linear(width, 3 * n_elements + 3 + K * 2 * n_elements))
        self.net = nn.Sequential(*layers)
        if self.config.prior != "none":  # start as the prior itself: the network learns a correction
            nn.init.zeros_(layers[-1].weight)
            nn.init.zeros_(layers[-1].bias)
        if K:
            with torch.no_grad():  # start with (almost) no contact force
                layers[-1].bias[3 * n_elements + 3 :] = MULTIPLIER_BIAS
        L = robot.length
        self.register_buffer("base", torch.tensor(robot.base_position, dtype=torch.float32))
        self.register_buffer("base_quaternion", torch.tensor(robot.base_quaternion, dtype=torch.float32))
        self.f_ref = robot.EI / L**2 + robot.weight_per_length * L  # N, as in the solver's scaling

    @property
    def input_dim(self) -> int:
        return len(self.config.input_features)

    @property
    def obstacle_slots(self) -> int:
        """K, the number of cylinder slots (0: free space)."""
        return self.config.obstacle_slots

    def inputs(self, targets: Tensor, obstacles=None) -> tuple[Tensor, Tensor, int]:
        """(features (B, input_dim), slot order (B, K), given cylinder count); see :meth:`features`."""
        if targets.dim() != 2 or targets.shape[1] != 3:
            raise ValueError(f"targets must have shape (B, 3), got {tuple(targets.shape)}")
        x = (targets - self.base.to(targets)) / self.robot.length
        K = self.obstacle_slots
        order = torch.zeros(targets.shape[0], 0, dtype=torch.long, device=targets.device)
        count = 0
        if K:
            backbone = None
            if self.config.backbone_features:
                d, _ = self.prior(targets, force=True)
                q = compose(torch.tensor(self.robot.base_quaternion, dtype=d.dtype, device=d.device), d)
                backbone = rod.positions(q, self.robot.length / self.n_elements, self.base.to(q))
            feats, order, count = obstacle_features(self.robot, targets, obstacles, K, backbone)
            x = torch.cat((x, feats.to(x)), dim=1)
        elif obstacles is not None:
            raise ValueError(
                "this warm-start network has no obstacle slots (a free-space checkpoint): "
                "use one trained with obstacles (obstacle_slots > 0)"
            )
        if x.shape[1] != self.input_dim:
            raise ValueError(f"this network expects {self.input_dim} input features, got {x.shape[1]}")
        return x, order, count

    def features(self, targets: Tensor, obstacles=None) -> Tensor:
        """Network input (B, input_dim): (P − base)/L, then K slots of :func:`obstacle_features`
        (networks with obstacle slots; ``obstacles`` None: every slot empty).

        Raises:
            ValueError: targets not (B, 3); obstacles for a free-space network; more cylinders than slots.
        """
        return self.inputs(targets, obstacles)[0]

    def prior(self, targets: Tensor, force: bool = False) -> tuple[Tensor, Tensor] | None:
        """The closed-form start the network corrects: (increments (B, n, 3), tip force (B, 3) N) of
        the hanging chain, computed in float64; None without a prior (unless ``force``)."""
        if self.config.prior == "none" and not force:
            return None
        P = targets.detach().to(torch.float64)
        L = self.robot.length
        base = P.new_tensor(self.robot.base_position)
        reach = (P - base).norm(dim=-1, keepdim=True)
        P = torch.where(reach < 0.999 * L, P, base + (P - base) * (0.999 * L / reach.clamp_min(1e-300)))
        q, f = catenary(self.robot, P, self.n_elements)
        return increments(q), f

    def head(self, x: Tensor, prior: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Increments δ (B, n, 3) rad, tip force (B, 3) N and contact multipliers (B, K, 2n) N
        (softplus × F_ref, ≥ 0, in the canonical slot order of the features; K = 0: empty) from
        features x (B, input_dim) and the prior (required when the config has one)."""
        out = self.net(x)
        n = self.n_elements
        delta = out[:, : 3 * n].reshape(-1, n, 3) / n  # the network outputs δ·n (≈ curvature × L), O(1)
        force = out[:, 3 * n : 3 * n + 3] * self.f_ref
        lam = nn.functional.softplus(out[:, 3 * n + 3 :]).reshape(out.shape[0], self.obstacle_slots, 2 * n)
        lam = lam * self.f_ref
        if self.config.prior != "none":
            if prior is None:
                raise ValueError(
                    f"this network corrects the {self.config.prior!r} start: pass prior=net.prior(targets)"
                )
            delta = delta + prior[0].to(delta)
            force = force + prior[1].to(force)
        return delta, force, lam

    def forward(self, x: Tensor, prior: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """Increments δ (B, n, 3), rad, and tip force (B, 3), N, from features x (B, input_dim) and
        the prior (required when the config has one); :meth:`head` also gives the multipliers."""
        delta, force, _ = self.head(x, prior)
        return delta, force

    def predict_contact(self, targets: Tensor, obstacles=None) -> tuple[Tensor, Tensor, Tensor]:
        """(quaternions (B, n+1, 4), tip force (B, 3) N, contact multipliers (B, C, 2n) N) for targets
        (B, 3) mm and C ≤ K cylinders (see :func:`obstacle_features`), in the dtype and on the device
        of ``targets``. The multipliers are in the order the cylinders were given, zero below
        ``config.multiplier_floor``·F_ref; C = 0 for a free-space network or no obstacles."""
        p = next(self.parameters())
        x, order, count = self.inputs(targets, obstacles)
        delta, force, lam = self.head(x.to(p.dtype), self.prior(targets))
        q = compose(self.base_quaternion.to(delta), delta)
        if self.obstacle_slots:  # back from the canonical order to the given one
            lam = torch.zeros_like(lam).scatter(1, order[..., None].expand_as(lam), lam)[:, :count]
            lam = torch.where(lam < self.config.multiplier_floor * self.f_ref, torch.zeros_like(lam), lam)
        return q.to(targets.dtype), force.to(targets.dtype), lam.to(targets.dtype)

    def predict_all(self, targets: Tensor, obstacles=None) -> tuple[Tensor, Tensor]:
        """(quaternions (B, n+1, 4), tip force (B, 3) N) in the dtype and on the device of ``targets``."""
        q, f, _ = self.predict_contact(targets, obstacles)
        return q, f

    @torch.no_grad()
    def predict(self, targets: Tensor, obstacles=None) -> Tensor:
        """Starting quaternions (B, n+1, 4), unit, q_0 = the base, for targets (B, 3) mm."""
        return self.predict_all(targets, obstacles)[0]

    @torch.no_grad()
    def predict_tip_force(self, targets: Tensor, obstacles=None) -> Tensor:
        """Tip force guess (B, 3), N, for targets (B, 3) mm."""
        return self.predict_all(targets, obstacles)[1]

    @torch.no_grad()
    def predict_start(self, targets: Tensor, obstacles=None):
        """The prediction as a :class:`torchcont.Solution` start (shape, tip force, multipliers) for
        ``tc.solve(..., obstacles=obstacles, init=...)``; see :func:`solution_start`."""
        q, f, lam = self.predict_contact(targets, obstacles)
        return solution_start(self.robot, q, f, lam)

    def tip(self, targets: Tensor, obstacles=None) -> Tensor:
        """The network's own tip position (B, 3), mm (forward kinematics of its prediction, Eq. 27)."""
        q, _ = self.predict_all(targets, obstacles)
        return rod.positions(q, self.robot.length / self.n_elements, self.base.to(q))[:, -1]

    # ------------------------------------------------------------------------------------------
    # Checkpoints
    # ------------------------------------------------------------------------------------------

    def save(self, path: str | Path, metadata: dict | None = None) -> None:
        """Write the weights (float32) and metadata to ``path`` and the metadata to ``path`` + ``.json``."""
        path = Path(path)
        meta = dict(metadata or {})
        meta.update(
            format=CHECKPOINT_FORMAT,
            format_version=CHECKPOINT_VERSION,
            robot=json.loads(json.dumps(dataclasses.asdict(self.robot))),
            n_elements=self.n_elements,
            obstacle_slots=self.obstacle_slots,
            architecture=json.loads(json.dumps(dataclasses.asdict(self.config))),
        )
        state = {k: v.detach().to("cpu", torch.float32).clone() for k, v in self.state_dict().items()}
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"state_dict": state, "metadata": json.dumps(meta)}, path)
        path.with_name(path.name + ".json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path, robot: Robot, n_elements: int, obstacle_slots: int = 0) -> WarmStart:
        """Load a checkpoint made for ``robot``, ``n_elements`` and ``obstacle_slots`` (K; 0: free space).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: not a warm-start checkpoint, or made for another robot, n or K (the differing
                robot fields are named).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no warm-start checkpoint at {path}")
        blob = torch.load(path, map_location="cpu", weights_only=True)
        meta = json.loads(blob["metadata"])
        check_metadata(meta, robot, n_elements, str(path), obstacle_slots)
        arch = dict(meta["architecture"])
        net = cls(robot, n_elements, WarmStartConfig(**arch))
        net.load_state_dict(blob["state_dict"])
        net.metadata = meta
        return net.eval()


def slots_of(meta: dict) -> int:
    """K of a checkpoint's metadata (0 for the free-space checkpoints, which predate the field)."""
    return int(meta.get("architecture", {}).get("obstacle_slots", 0))


def check_metadata(
    meta: dict, robot: Robot, n_elements: int, where: str = "checkpoint", obstacle_slots: int | None = 0
) -> None:
    """Raise ValueError unless ``meta`` describes a warm-start checkpoint for ``robot``, ``n_elements``
    and ``obstacle_slots`` (None: any)."""
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{where} is not a torchcont warm-start checkpoint (format {meta.get('format')!r})")
    if meta.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{where}: checkpoint format_version {meta.get('format_version')!r} is not {CHECKPOINT_VERSION}"
        )
    if int(meta["n_elements"]) != int(n_elements):
        raise ValueError(
            f"{where} was trained for n_elements={meta['n_elements']}, but n_elements={n_elements} was asked"
        )
    mine = json.loads(json.dumps(dataclasses.asdict(robot)))
    if meta["robot"] != mine:
        diff = sorted(k for k in set(mine) | set(meta["robot"]) if mine.get(k) != meta["robot"].get(k))
        detail = ", ".join(f"{k}: checkpoint {meta['robot'].get(k)!r} vs {mine.get(k)!r}" for k in diff)
        raise ValueError(f"{where} was trained for another robot ({detail})")
    if obstacle_slots is not None and slots_of(meta) != int(obstacle_slots):
        raise ValueError(
            f"{where} has obstacle_slots={slots_of(meta)} (cylinder slots), but obstacle_slots={obstacle_slots} "
            "was asked"
        )


_CACHE: dict = {}


def find_checkpoint(
    robot: Robot, n_elements: int, search: Sequence[str | Path] | None = None, obstacles: int = 0
) -> Path:
    """The ``warmstart_*.pt`` in ``search`` (default: ``checkpoints/``) whose sidecar JSON matches.

    Args:
        robot, n_elements: what the checkpoint must be made for.
        search: folders or files.
        obstacles: number of cylinders C of the solve: 0 needs a free-space checkpoint; C > 0 the
            one with the fewest obstacle slots K ≥ C (the extra slots stay empty, as in its data).

    Raises:
        ValueError: none matches (the error lists what exists and how to train one).
    """
    files: list[Path] = []
    for s in search if search is not None else [checkpoint_dir()]:
        s = Path(s)
        files += sorted(s.glob("warmstart_*.pt")) if s.is_dir() else [s]
    tried, found = [], []
    for f in files:
        side = f.with_name(f.name + ".json")
        try:
            meta = json.loads(side.read_text())
            check_metadata(meta, robot, n_elements, str(f), None)
            K = slots_of(meta)
            if (obstacles == 0 and K != 0) or (obstacles > 0 and K < obstacles):
                raise ValueError(f"{f} has {K} obstacle slots")
            found.append((K, str(f), f))
        except (OSError, ValueError, KeyError) as exc:
            tried.append(str(exc))
    if found:
        return min(found)[2]
    where = f" (searched {checkpoint_dir()}; set TORCHCONT_CHECKPOINTS to another folder)"
    if obstacles:
        raise ValueError(
            f"no learned warm start with obstacles for this robot at n_elements={n_elements} with ≥ {obstacles} "
            f"cylinder slots: " + ("; ".join(tried) if tried else "no checkpoints found") + where + ". Train one: "
            f"torchcont dataset generate --out DIR --samples 36864 --elements {n_elements} --obstacles "
            f"{max(obstacles, 3)}, then python train/train_warmstart.py --config train/warmstart_obstacles.json "
            "--set dataset=DIR --set out=checkpoints/warmstart_NAME.pt; or use init='auto'"
        )
    raise ValueError(
        f"no learned warm start for this robot at n_elements={n_elements}: "
        + ("; ".join(tried) if tried else "no checkpoints found")
        + where
        + ". Train one with train/train_warmstart.py, or use init='auto'"
    )


def load_cached(robot: Robot, n_elements: int, device=None, search=None, obstacles: int = 0) -> WarmStart:
    """The warm-start network for ``robot``, ``n_elements`` and ``obstacles`` cylinders (see
    :func:`find_checkpoint`), loaded once and cached (per device and checkpoint folder)."""
    key = (
        robot,
        int(n_elements),
        str(device or "cpu"),
        str(checkpoint_dir()) if search is None else tuple(map(str, search)),
        int(obstacles),
    )
    if key not in _CACHE:
        path = find_checkpoint(robot, n_elements, search, obstacles)
        meta = json.loads(path.with_name(path.name + ".json").read_text())
        with torch.inference_mode(False):  # ordinary parameters, also when first loaded inside tc.solve
            net = WarmStart.load(path, robot, n_elements, slots_of(meta))
            _CACHE[key] = net.to(device or "cpu")
    return _CACHE[key]


def learned_init(robot: Robot, targets: Tensor, n_elements: int) -> Tensor:
    """Starting quaternions (B, n+1, 4) for ``tc.solve(..., init="learned")``.

    Args:
        robot: the robot (a checkpoint for exactly this robot and n must exist in ``checkpoints/``).
        targets: (B, 3) targets, mm; the result has their dtype and device.
        n_elements: n.

    Raises:
        ValueError: no checkpoint for this robot and n.

    Example:
        >>> import torchcont as tc
        >>> P = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64)
        >>> q = learned_init(tc.Robot.paper(), P, 20)
        >>> sol = tc.solve(tc.Robot.paper(), P, 20, init=q)
        >>> bool(sol.converged.all())
        True
    """
    net = load_cached(robot, n_elements, targets.device)
    return net.predict(targets)


def learned_start(robot: Robot, targets: Tensor, n_elements: int) -> tuple[Tensor, Tensor]:
    """Like :func:`learned_init`, with the predicted tip force (B, 3), N, as well.

    For the kkt solve the tip force is the multiplier's start, y = −f / F_ref (F_ref = EI/L² + wL):
    with it the shipped network's start needs 3.4 LM iterations on average instead of 4.6
    (benchmarks/RESULTS.md).

    Example:
        >>> import torchcont as tc
        >>> q, f = learned_start(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 20)
        >>> tuple(q.shape), tuple(f.shape)
        ((1, 21, 4), (1, 3))
    """
    net = load_cached(robot, n_elements, targets.device)
    with torch.no_grad():
        return net.predict_all(targets)


def learned_contact_start(robot: Robot, targets: Tensor, n_elements: int, obstacles):
    """The start of ``tc.solve(..., obstacles=obstacles, init="learned")``: a :class:`torchcont.Solution`
    with the predicted shape, tip force and contact multipliers (B, C, 2n), N, of the checkpoint
    with obstacle slots for this robot and n (:func:`find_checkpoint`). ``tc.solve`` starts Table
    2's loop from it in contact and re-solves cold the samples that do not converge that way.

    Args:
        robot: the robot.
        targets: (B, 3) targets, mm.
        n_elements: n.
        obstacles: the cylinders as given to ``tc.solve`` (a :class:`~torchcont.Cylinders` of B or 1
            samples, or Cylinder objects), C of them.

    Raises:
        ValueError: no checkpoint with ≥ C obstacle slots for this robot and n (the message says
            how to train one).

    Example:
        >>> import torchcont as tc
        >>> cyl = tc.Cylinder((150.0, 0.0, -400.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> st = learned_contact_start(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 20, [cyl])
        >>> tuple(st.contact_multipliers.shape)
        (1, 1, 40)
    """
    cyl = as_cylinders(obstacles, targets.shape[0], targets.dtype, targets.device)
    count = 0 if cyl is None else cyl.count
    net = load_cached(robot, n_elements, targets.device, obstacles=count)
    return net.predict_start(targets, cyl)


# ------------------------------------------------------------------------------------------------
# Starts from stored solutions: nearest neighbour in a dataset, previous solution along a path
# ------------------------------------------------------------------------------------------------


def solution_start(robot: Robot, quaternions: Tensor, tip_force: Tensor, contact_multipliers: Tensor | None = None):
    """A :class:`torchcont.Solution` that carries only a start, to pass as ``tc.solve(init=...)``.

    ``tc.solve`` reads the shape, the tip force (kkt) and, with obstacles of the same count K, the
    contact multipliers (the contact loop then starts in contact, see :func:`torchcont.solve`);
    the other fields are placeholders (status NOT_RUN).

    Args:
        robot: robot (for the positions of the shape).
        quaternions: (B, n+1, 4) unit, scalar first.
        tip_force: (B, 3) N.
        contact_multipliers: (B, K, 2n) N, or None (no contact start: a (B, 0, 2n) empty tensor).

    Example:
        >>> import torchcont as tc
        >>> s = tc.solve(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 8)
        >>> st = solution_start(tc.Robot.paper(), s.quaternions, s.tip_force)
        >>> int(tc.solve(tc.Robot.paper(), torch.tensor([[305.0, 0.0, -800.0]]), 8, init=st).iterations[0]) <= 3
        True
    """
    B, n1, _ = quaternions.shape
    n = n1 - 1
    if tip_force.shape != (B, 3):
        raise ValueError(f"tip_force must have shape ({B}, 3), got {tuple(tip_force.shape)}")
    dt, dev = quaternions.dtype, quaternions.device
    if contact_multipliers is None:
        contact_multipliers = torch.zeros(B, 0, 2 * n, dtype=dt, device=dev)
    if contact_multipliers.dim() != 3 or contact_multipliers.shape[0] != B or contact_multipliers.shape[2] != 2 * n:
        raise ValueError(
            f"contact_multipliers must have shape ({B}, K, {2 * n}), got {tuple(contact_multipliers.shape)}"
        )
    K = contact_multipliers.shape[1]
    base = torch.tensor(robot.base_position, dtype=dt, device=dev)
    zeros = torch.zeros(B, dtype=dt, device=dev)
    return Solution(
        positions=rod.positions(quaternions, robot.length / n, base),
        quaternions=quaternions,
        tip_force=tip_force,
        contact_forces=torch.zeros(B, n1, 3, dtype=dt, device=dev),
        status=torch.full((B,), int(Status.NOT_RUN), dtype=torch.long, device=dev),
        iterations=torch.zeros(B, dtype=torch.long, device=dev),
        residual=zeros,
        tip_error=zeros,
        curvature=torch.zeros(B, n, 3, dtype=dt, device=dev),
        formulation="kkt",
        seconds=0.0,
        contacts=torch.zeros(B, n1, K, dtype=torch.bool, device=dev),
        penetration=zeros,
        outer_iterations=torch.zeros(B, dtype=torch.long, device=dev),
        contact_multipliers=contact_multipliers.to(dt),
    )


def nearest_samples(
    stored_targets: Tensor,
    targets: Tensor,
    stored_scene: Tensor | None = None,
    scene: Tensor | None = None,
) -> Tensor:
    """Index (B,) of the stored sample whose target is nearest to each target, among the samples
    of the same obstacle scene when scenes are given.

    Args:
        stored_targets: (N, 3) targets of the stored samples, mm.
        targets: (B, 3) new targets, mm.
        stored_scene: (N,) int64 scene of each stored sample, or None.
        scene: (B,) int64 scene of each new target (with ``stored_scene``).

    Raises:
        ValueError: shapes, or a scene with no stored sample.

    Example:
        >>> T = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]])
        >>> nearest_samples(T, torch.tensor([[0.9, 0, 0], [0.9, 0, 0]]), torch.tensor([0, 0, 1]), torch.tensor([0, 1]))
        tensor([1, 2])
    """
    if targets.dim() != 2 or targets.shape[1] != 3 or stored_targets.dim() != 2 or stored_targets.shape[1] != 3:
        raise ValueError(
            f"targets must be (B, 3) and stored_targets (N, 3), "
            f"got {tuple(targets.shape)}, {tuple(stored_targets.shape)}"
        )
    if (stored_scene is None) != (scene is None):
        raise ValueError("give both stored_scene and scene, or neither")
    targets = targets.to(stored_targets.dtype)
    if scene is None:
        return torch.cdist(targets, stored_targets).argmin(dim=1)
    out = torch.empty(targets.shape[0], dtype=torch.long, device=targets.device)
    for s in torch.unique(scene).tolist():
        rows = (scene == s).nonzero().squeeze(1)
        pool = (stored_scene == s).nonzero().squeeze(1)
        if pool.numel() == 0:
            raise ValueError(f"no stored sample has scene {s}")
        out[rows] = pool[torch.cdist(targets[rows], stored_targets[pool]).argmin(dim=1)]
    return out


def dataset_start(dataset, targets: Tensor, scene: Tensor | None = None, multipliers: bool = True):
    """The nearest stored solution of ``dataset`` (a :class:`torchcont.data.TorchcontDataset`) as a
    start: a Solution with its shape, tip force and (obstacle datasets, ``multipliers``) contact
    multipliers. With scenes, ``scene`` (B,) picks the pool of samples with the same obstacles
    (the multipliers only carry over to a solve with the same cylinders in the same slots).

    Example:
        >>> import tempfile, torchcont as tc
        >>> from torchcont.data import TorchcontDataset, generate
        >>> d = tempfile.mkdtemp()
        >>> _ = generate(d, tc.Robot.paper(), samples=8, n_elements=4, chunk=8, progress=False)
        >>> s = dataset_start(TorchcontDataset(d), torch.tensor([[300.0, 0.0, -800.0]]))
        >>> tuple(s.quaternions.shape)
        (1, 5, 4)
    """
    T = dataset.tensors
    if scene is not None and "scene" not in T:
        raise ValueError("scene given but the dataset has no scenes")
    idx = nearest_samples(T["targets"], targets, T.get("scene") if scene is not None else None, scene)
    lam = T["contact_multipliers"][idx] if multipliers and "contact_multipliers" in T else None
    return solution_start(dataset.robot, T["quaternions"][idx], T["tip_force"][idx], lam)
