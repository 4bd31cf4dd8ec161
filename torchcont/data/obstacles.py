"""Per-sample cylinder obstacles for datasets: how they are drawn, and the chunk's problems.

Two layouts (:class:`ObstacleConfig`):

* ``scenes = 0``: every sample has its own 0–K cylinders. With probability ``p_block`` slot 0
  *blocks* the sample's free solution: its centre lies on the free backbone (solved first, with
  the default start) at a share U(0.3, 0.8) of the arc length, plus N(0, 10 mm) noise, its axis
  perpendicular to the backbone's tangent there and passing the backbone at a sideways distance
  U(−1, 1)·(r + d/2), so that the free shape cuts into the inflated cylinder and the
  solve has to make contact. The other slots are centred near a random node of the free
  backbone (N(0, 150 mm)), axis uniform on the sphere.
* ``scenes = S > 0``: a fixed set of S obstacle scenes (a lab with a fixed layout), drawn once
  from ``scene_seed`` alone (not from the dataset's seed, so datasets of other seeds, e.g. held-out
  targets, share the scenes), each blocking the free solution of a reference target (same rules,
  the reference targets drawn with margin 0.3). Every sample picks a scene uniformly; its target is
  redrawn while it lies inside an inflated cylinder of that scene.
* ``cylinders`` given (with ``scenes = 1``): the one scene is those cylinders, as given (a known lab
  layout, e.g. the paper's Experiment 3; the data of a scene-specific warm start).

A placement is accepted if the cylinder inflated by the robot's radius d/2 plus ``clearance_mm``
(radius + pad, length + 2·pad) contains neither the base, a point 0.05 L down the base's axis, nor
the sample's target (scenes: the base points only; targets are then redrawn); ``tries`` candidates
per slot, the first accepted one is used, else the slot stays empty (mask False). This follows
``torchcont.envs.ObstacleSampling`` (the RL environment's sampler), but blocks the free *backbone*
rather than the straight start-to-goal segment (a dataset has no start configuration).

Everything is drawn from generators seeded by (seed, chunk, stream) (see
:func:`~torchcont.data.sampling.chunk_generator`), so a chunk is a deterministic function of
the dataset's identity and its index.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from ..model.obstacles import Cylinder, Cylinders, signed_distance
from ..model.quaternion import tangent
from ..model.robot import Robot
from ..solver.api import solve
from .sampling import SamplingConfig, chunk_generator, sample_targets

FIELDS = ("point", "direction", "radius", "length", "mask")  # stored as "obstacles.<field>"
TARGET_ROUNDS = 64  # redraws of a target that falls inside an obstacle of its scene


@dataclasses.dataclass(frozen=True)
class CylinderSampling:
    """The fields every cylinder sampler shares (datasets: :class:`ObstacleConfig`; envs:
    ``torchcont.envs.ObstacleSampling``), validated by :func:`check_sampling`. See the subclasses for what
    ``p_block`` blocks and what is kept clear."""

    max_count: int = 3
    min_count: int = 0
    p_block: float = 0.7
    radius_mm: tuple[float, float] = (30.0, 80.0)
    length_mm: tuple[float, float] = (200.0, 500.0)
    clearance_mm: float = 10.0
    tries: int = 8

    def __post_init__(self) -> None:
        check_sampling(self)


@dataclasses.dataclass(frozen=True)
class ObstacleConfig(CylinderSampling):
    """How the cylinders of a dataset are drawn (recorded in the manifest's ``identity.obstacles``).

    Attributes:
        max_count: K, the padded number of cylinder slots per sample (≥ 1).
        min_count: fewest cylinders per sample (or per scene).
        p_block: probability that slot 0 blocks the free backbone.
        radius_mm: (low, high) uniform radius, mm (before the solver's inflation by d/2).
        length_mm: (low, high) uniform length of the finite cylinder, mm.
        clearance_mm: extra clearance of base and target, mm.
        tries: candidates per slot.
        scenes: 0: obstacles per sample; S > 0: S fixed scenes shared by all samples.
        scene_seed: seed of the scenes (independent of the dataset seed).
        cylinders: () (scenes are drawn), or the one fixed scene (needs ``scenes = 1``): up to
            ``max_count`` cylinders, each (px, py, pz, dx, dy, dz, radius, length) in mm, length
            None for an infinite cylinder (see :func:`scene_cylinders`).

    Example:
        >>> ObstacleConfig(max_count=2).max_count
        2
    """

    scenes: int = 0
    scene_seed: int = 0
    cylinders: tuple = ()

    def __post_init__(self) -> None:
        check_sampling(self, min_slots=1)
        for name in ("scenes", "scene_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"ObstacleConfig.{name} must be an integer ≥ 0, got {v!r}")
        if self.cylinders:
            if self.scenes != 1:
                raise ValueError(f"ObstacleConfig.cylinders is one fixed scene: it needs scenes=1, got {self.scenes}")
            if len(self.cylinders) > self.max_count:
                count, K = len(self.cylinders), self.max_count
                raise ValueError(f"ObstacleConfig.cylinders has {count} cylinders, more than max_count={K}")
            object.__setattr__(self, "cylinders", tuple(_cylinder_row(c) for c in self.cylinders))

    @classmethod
    def from_dict(cls, d: dict) -> ObstacleConfig:
        """Inverse of ``dataclasses.asdict`` after a JSON round trip (lists back to tuples)."""
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def _cylinder_row(c) -> tuple:
    """One fixed-scene cylinder as (px, py, pz, dx, dy, dz, radius, length or None), validated by
    :class:`torchcont.Cylinder` (a Cylinder itself is accepted too)."""
    if isinstance(c, Cylinder):
        cyl = c
    else:
        if not isinstance(c, (list, tuple)) or len(c) != 8:
            raise ValueError(
                f"ObstacleConfig.cylinders: each cylinder must be (px, py, pz, dx, dy, dz, radius, length), got {c!r}"
            )
        cyl = Cylinder(tuple(c[:3]), tuple(c[3:6]), c[6], c[7])
    return (*cyl.point, *cyl.direction, cyl.radius, cyl.length)


def scene_cylinders(cfg: ObstacleConfig) -> list[Cylinder]:
    """The fixed scene of ``cfg.cylinders`` as :class:`torchcont.Cylinder` objects (empty if none)."""
    return [Cylinder(tuple(c[:3]), tuple(c[3:6]), c[6], c[7]) for c in cfg.cylinders]


def check_sampling(cfg, min_slots: int = 0) -> None:
    """Validate the cylinder-sampling fields that :class:`ObstacleConfig` and ``torchcont.envs.ObstacleSampling``
    share (max_count, min_count, p_block, radius_mm, length_mm, clearance_mm, tries).

    Raises:
        ValueError: naming the class and the field, with what arrived.
    """
    name = type(cfg).__name__
    for f in ("max_count", "min_count", "tries"):
        v = getattr(cfg, f)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name}.{f} must be an integer ≥ 0, got {v!r}")
    if cfg.max_count < min_slots:
        raise ValueError(f"{name}.max_count must be ≥ {min_slots} (no obstacles: None), got {cfg.max_count}")
    if cfg.min_count > cfg.max_count:
        raise ValueError(f"{name}.min_count must be in [0, max_count], got {cfg.min_count!r}")
    if cfg.tries < 1:
        raise ValueError(f"{name}.tries must be ≥ 1, got {cfg.tries!r}")
    if not 0.0 <= cfg.p_block <= 1.0:
        raise ValueError(f"{name}.p_block must be in [0, 1], got {cfg.p_block!r}")
    for f in ("radius_mm", "length_mm"):
        lo, hi = getattr(cfg, f)
        if not 0 < lo <= hi:
            raise ValueError(f"{name}.{f} must be (low, high) with 0 < low ≤ high, got {(lo, hi)!r}")
    if cfg.clearance_mm < 0:
        raise ValueError(f"{name}.clearance_mm must be ≥ 0, got {cfg.clearance_mm!r}")


def empty_slots(M: int, K: int) -> dict[str, Tensor]:
    """M samples of K empty cylinder slots (mask False; harmless placeholder: unit x axis, radius
    and length 1), float64 on the CPU, in the layout of :func:`sample_cylinders`."""
    direction = torch.zeros(M, K, 3, dtype=torch.float64)
    direction[..., 0] = 1.0
    return dict(
        point=torch.zeros(M, K, 3, dtype=torch.float64),
        direction=direction,
        radius=torch.ones(M, K, dtype=torch.float64),
        length=torch.ones(M, K, dtype=torch.float64),
        mask=torch.zeros(M, K, dtype=torch.bool),
    )


def place_slot(
    out: dict[str, Tensor],
    k: int,
    wanted: Tensor,
    centre: Tensor,
    axis: Tensor,
    radius: Tensor,
    length: Tensor,
    keep_out: Tensor,
    pad: float,
) -> None:
    """Fill slot k of ``out`` (see :func:`empty_slots`) with the first of T candidates per sample whose
    cylinder, grown by ``pad`` mm (radius + pad, length + 2·pad), contains none of ``keep_out``.

    Args:
        out: the slots, updated in place.
        k: slot index.
        wanted: (M,) bool, samples that get a cylinder in this slot (the drawn count is > k).
        centre, axis: (M, T, 3) candidates, mm and unit.
        radius, length: (M, T) mm.
        keep_out: (M, P, 3) points to keep clear, mm.
        pad: extra radius, mm (the robot's radius and a clearance).

    A sample with no accepted candidate keeps the slot empty.
    """
    M, T = radius.shape
    probe = Cylinders.from_tensors(centre, axis, radius + pad, length + 2 * pad, torch.ones(M, T, dtype=torch.bool))
    phi, _ = signed_distance(probe, keep_out)  # (M, T, P)
    ok = phi.amin(-1) > 0
    first = ok.to(torch.int64).argmax(1)  # first accepted try (0 if none)
    take = ok.any(1) & wanted
    rows = torch.arange(M)
    for name, cand in (("point", centre), ("direction", axis), ("radius", radius), ("length", length)):
        pick = cand[rows, first]
        out[name][:, k] = torch.where(take.reshape(-1, *([1] * (pick.dim() - 1))), pick, out[name][:, k])
    out["mask"][:, k] = take


def _uniform(gen: torch.Generator, shape, lo: float, hi: float) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=gen, dtype=torch.float64)


def _unit(x: Tensor) -> Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _base_points(robot: Robot, M: int) -> Tensor:
    """(M, 2, 3): the base and the point 0.05 L down the base's axis (the clamped first element)."""
    base = torch.tensor(robot.base_position, dtype=torch.float64)
    t0 = tangent(torch.tensor(robot.base_quaternion, dtype=torch.float64)[None])[0]
    pts = torch.stack((base, base + 0.05 * robot.length * t0))
    return pts[None].expand(M, 2, 3)


def to_cylinders(obs: dict[str, Tensor]) -> Cylinders:
    """:class:`torchcont.Cylinders` from the stored arrays (point (B, K, 3), ..., mask (B, K))."""
    return Cylinders.from_tensors(obs["point"], obs["direction"], obs["radius"], obs["length"], obs["mask"])


def inside(obs: dict[str, Tensor], points: Tensor, pad: float) -> Tensor:
    """(B,) bool: point b (B, 3) lies inside a cylinder of sample b inflated by ``pad`` mm."""
    probe = Cylinders.from_tensors(
        obs["point"], obs["direction"], obs["radius"] + pad, obs["length"] + 2 * pad, obs["mask"]
    )
    phi, _ = signed_distance(probe, points[:, None, :])  # (B, K, 1)
    return (phi[..., 0] <= 0).any(dim=1)


def sample_cylinders(
    gen: torch.Generator, cfg: ObstacleConfig, backbones: Tensor, keep_out: Tensor, inflate_mm: float
) -> dict[str, Tensor]:
    """Draw the cylinders of M samples, vectorised over samples and tries (CPU, float64).

    Args:
        gen: CPU generator.
        cfg: the sampling rules.
        backbones: (M, n+1, 3) free backbone of each sample, mm (slot 0 blocks it).
        keep_out: (M, P, 3) points the inflated cylinders must not contain, mm.
        inflate_mm: the robot's radius d/2, mm (the solver inflates obstacles by it).

    Returns:
        dict of point (M, K, 3) mm, direction (M, K, 3) unit, radius (M, K) mm, length (M, K) mm,
        mask (M, K) bool. Empty slots hold a harmless placeholder (unit x axis, radius and length 1).

    Example:
        >>> import torchcont as tc
        >>> bb = torch.stack([torch.zeros(5), torch.zeros(5), -torch.linspace(0, 1000, 5)], -1)[None]
        >>> keep = torch.zeros(1, 1, 3, dtype=torch.float64)
        >>> o = sample_cylinders(torch.Generator().manual_seed(0), ObstacleConfig(min_count=1), bb.double(), keep, 20.0)
        >>> o["point"].shape, bool(o["mask"][0, 0])
        (torch.Size([1, 3, 3]), True)
    """
    M, n1, _ = backbones.shape
    K, T = cfg.max_count, cfg.tries
    out = empty_slots(M, K)
    if M == 0:
        return out
    count = torch.randint(cfg.min_count, cfg.max_count + 1, (M,), generator=gen)
    block = torch.rand(M, generator=gen, dtype=torch.float32) < cfg.p_block
    rows = torch.arange(M)
    n = n1 - 1
    for k in range(K):
        # blocking candidate: a point of the backbone at arc-length share s, axis ⟂ its tangent
        s = _uniform(gen, (M, T), 0.3, 0.8) * n
        i = s.floor().long().clamp(0, n - 1)
        w = (s - i)[..., None]
        a = backbones[rows[:, None], i]
        b = backbones[rows[:, None], i + 1]
        on = (1 - w) * a + w * b + 10.0 * torch.randn(M, T, 3, generator=gen, dtype=torch.float64)
        rnd = torch.randn(M, T, 3, generator=gen, dtype=torch.float64)
        axis_block = torch.linalg.cross(b - a, rnd)
        axis_block = _unit(torch.where(axis_block.norm(dim=-1, keepdim=True) < 1e-9, rnd, axis_block))
        # free candidate: near a random node, random axis
        j = torch.randint(0, n1, (M, T), generator=gen)
        near = backbones[rows[:, None], j] + 150.0 * torch.randn(M, T, 3, generator=gen, dtype=torch.float64)
        axis_free = _unit(torch.randn(M, T, 3, generator=gen, dtype=torch.float64))
        r = _uniform(gen, (M, T), *cfg.radius_mm)
        h = _uniform(gen, (M, T), *cfg.length_mm)
        # the axis passes the backbone at a distance U(−1, 1)·(r + d/2) (sideways, ⟂ axis and tangent):
        # the free shape cuts into the inflated cylinder by anything from nothing to its full width
        side = _unit(torch.linalg.cross(axis_block, b - a))
        on = on + (_uniform(gen, (M, T), -1.0, 1.0) * (r + inflate_mm))[..., None] * side
        blocking = (block & (k == 0))[:, None, None]
        centre = torch.where(blocking, on, near)
        axis = torch.where(blocking, axis_block, axis_free)
        place_slot(out, k, k < count, centre, axis, r, h, keep_out, inflate_mm + cfg.clearance_mm)
    return out


def scenes(robot: Robot, cfg: ObstacleConfig, n_elements: int) -> dict[str, Tensor]:
    """The S fixed scenes of ``cfg`` (S = cfg.scenes ≥ 1): dict of (S, K, ...) arrays as in
    :func:`sample_cylinders`. A function of (robot, cfg, n_elements) only.

    Example:
        >>> import torchcont as tc
        >>> s = scenes(tc.Robot.paper(), ObstacleConfig(scenes=2, min_count=1), 8)
        >>> tuple(s["radius"].shape), bool(s["mask"][:, 0].all())
        ((2, 3), True)
    """
    if cfg.scenes < 1:
        raise ValueError(f"scenes needs ObstacleConfig.scenes ≥ 1, got {cfg.scenes}")
    if cfg.cylinders:  # the one given scene, padded to max_count slots
        out = empty_slots(1, cfg.max_count)
        given = Cylinders.from_obstacles(scene_cylinders(cfg), batch=1)
        C = given.count
        out["point"][:, :C], out["direction"][:, :C], out["radius"][:, :C] = given.point, given.direction, given.radius
        out["length"][:, :C] = 2 * given.half_length
        out["mask"][:, :C] = True
        return out
    gen = chunk_generator(cfg.scene_seed, 0, stream=2)
    ref = sample_targets(robot, cfg.scenes, gen, SamplingConfig(margin=0.3))
    backbones = solve(robot, ref, n_elements, init="auto").positions.detach().cpu().double()
    keep = _base_points(robot, cfg.scenes)
    return sample_cylinders(gen, cfg, backbones, keep, 0.5 * robot.diameter)


def chunk_problems(
    robot: Robot, ident: dict, k: int, scene_set: dict[str, Tensor] | None = None
) -> tuple[Tensor, dict[str, Tensor], Tensor | None]:
    """The targets, obstacles and scene indices of chunk k of an obstacle dataset.

    Args:
        robot: the dataset's robot.
        ident: the dataset's identity (``ident["obstacles"]`` a dict of :class:`ObstacleConfig`).
        k: chunk index.
        scene_set: :func:`scenes` of the config (computed when None and the config has scenes).

    Returns:
        targets (C, 3) mm, obstacles dict (C, K, ...) as in :func:`sample_cylinders`, and the
        scene index (C,) int64 of each sample (None without scenes).
    """
    cfg = ObstacleConfig.from_dict(ident["obstacles"])
    C, N = ident["chunk"], ident["samples"]
    count = min(C, N - k * C)
    if count <= 0:
        raise ValueError(f"chunk {k} is out of range for {N} samples in chunks of {C}")
    sampling = SamplingConfig(**ident["sampling"])
    g_target = chunk_generator(ident["seed"], k)
    g_obst = chunk_generator(ident["seed"], k, stream=1)
    P = sample_targets(robot, count, g_target, sampling)
    pad = 0.5 * robot.diameter + cfg.clearance_mm
    if cfg.scenes:
        scene_set = scenes(robot, cfg, ident["n_elements"]) if scene_set is None else scene_set
        scene = torch.randint(0, cfg.scenes, (count,), generator=g_obst)
        obs = {f: scene_set[f][scene].clone() for f in FIELDS}
        for _ in range(TARGET_ROUNDS):  # redraw the targets that lie inside an obstacle of their scene
            bad = inside(obs, P, pad).nonzero().squeeze(1)
            if bad.numel() == 0:
                break
            P[bad] = sample_targets(robot, int(bad.numel()), g_target, sampling)
        return P, obs, scene
    free = solve(robot, P, ident["n_elements"], init="auto").positions.detach().cpu().double()
    keep = torch.cat((_base_points(robot, count), P[:, None, :]), dim=1)
    return P, sample_cylinders(g_obst, cfg, free, keep, 0.5 * robot.diameter), None
