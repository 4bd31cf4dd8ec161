"""Cylinder obstacles (Sect. 2.4): geometry, signed distance, closest points, presets.

A cylinder has an axis through ``point`` along ``direction`` and a radius; ``length=None`` makes
it infinite, otherwise it is a finite cylinder centred on ``point`` with flat caps. The contact
model checks the backbone's centreline, so obstacles are inflated by the robot's radius d/2
(seed note 5: the paper's "w2 = w1 + d/2"): the Minkowski sum with a ball of radius d/2, i.e. the
mantle at R + d/2, the caps of a finite cylinder moved out by d/2 and its rim rounded (a torus of
tube radius d/2), so that φ_inflated = φ_raw − d/2 and the normal is defined everywhere outside.

Two forms:

* :class:`Cylinder` — one obstacle, plain floats, validated; shared by every sample.
* :class:`Cylinders` — a batched description: point (B, K, 3), direction (B, K, 3), radius (B, K),
  half_length (B, K) (``inf`` for infinite), a mask (B, K) for samples with fewer than K
  obstacles and the rounding (B, K) of the rim (0 for the raw obstacles; :meth:`Cylinders.scaled`
  inflates by d/2 with a rounding of d/2). Every obstacle argument of :func:`torchcont.solve` becomes one of these.

Signed distance φ > 0 outside, < 0 inside; the outward normal is ∇φ. φ is convex (the cylinder
is a convex set), so along a backbone segment it has a single minimum, and its tangent plane at
any point is a supporting half-space: a point on the outer side of the plane cannot be inside.

Example:
    >>> import torch, torchcont as tc
    >>> cyl = tc.Cylinder(point=(0.0, 0.0, -400.0), direction=(0.0, 1.0, 0.0), radius=70.0)
    >>> c = tc.Cylinders.from_obstacles([cyl], batch=1, dtype=torch.float64)
    >>> phi, normal = signed_distance(c, torch.tensor([[[0.0, 0.0, -300.0]]], dtype=torch.float64))
    >>> float(phi[0, 0, 0]), normal[0, 0, 0].tolist()
    (30.0, [0.0, 0.0, 1.0])
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .robot import unit

Vec3 = tuple[float, float, float]
FLOAT_DTYPES = (torch.float32, torch.float64)


def _real(x: Any) -> float | None:
    """x as a float if it is one real number (int, float, a numpy scalar, a 0-d array or tensor), else None."""
    if isinstance(x, (Tensor, np.ndarray)):
        if x.ndim != 0:
            return None
        x = x.item()
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real):
        return None
    return float(x)


def _vec3(x: Any, name: str) -> Vec3:
    try:
        v = tuple(_real(c) for c in x)
    except TypeError:
        raise ValueError(f"{name} must be 3 numbers, got {x!r}") from None
    if len(v) != 3 or None in v:
        raise ValueError(f"{name} must be 3 numbers, got {x!r}")
    if not all(math.isfinite(c) for c in v):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return v  # type: ignore[return-value]


def _float_tensor(x: Any, name: str, dtype: torch.dtype, device: torch.device | None) -> Tensor:
    """A float32/float64 tensor as it is, anything else as an array of numbers in ``dtype``.

    Integer and other non-float tensors are refused, as :func:`torchcont.solve` refuses them for its
    targets; numpy arrays and nested sequences are converted, as there.
    """
    if isinstance(x, Tensor):
        if x.dtype not in FLOAT_DTYPES:
            raise TypeError(f"Cylinders {name} must be a float32 or float64 tensor, got dtype {x.dtype}")
        return x
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"Cylinders {name} must be a tensor or an array of numbers, got {type(x).__name__}") from exc
    return torch.as_tensor(arr, dtype=dtype, device=device)


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """One cylinder obstacle, in mm, world frame.

    Attributes:
        point: a point of the axis (the centre of a finite cylinder), mm.
        direction: axis direction (normalised on construction).
        radius: radius, mm (> 0), before inflation by the robot's radius.
        length: ``None`` (infinite) or the length of a finite cylinder with flat caps, mm (> 0).

    Numbers may be Python, numpy or 0-d torch scalars; they are stored as Python floats.

    Raises:
        ValueError: not a number, NaN/inf, a zero direction, a radius or length ≤ 0.
    """

    point: Vec3
    direction: Vec3
    radius: float
    length: float | None = None

    def __post_init__(self) -> None:
        p = _vec3(self.point, "Cylinder point")
        d, norm = unit(_vec3(self.direction, "Cylinder direction"))  # scaled: no overflow for huge components
        if norm < 1e-12:
            raise ValueError(f"Cylinder direction must be non-zero, got {self.direction!r}")
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "direction", d)
        r = _real(self.radius)
        if r is None or not math.isfinite(r) or r <= 0:
            raise ValueError(f"Cylinder radius must be a finite number > 0 (mm), got {self.radius!r}")
        object.__setattr__(self, "radius", r)
        if self.length is not None:
            h = _real(self.length)
            if h is None or not math.isfinite(h) or h <= 0:
                raise ValueError(
                    f"Cylinder length must be None (infinite) or a finite number > 0 (mm), got {self.length!r}"
                )
            object.__setattr__(self, "length", h)

    @classmethod
    def preset(cls, name: str) -> Cylinder:
        """The obstacles of the paper's Experiment 3 (Sect. 3.4), in torchcont's frame and units.

        The paper gives the axes as −1.42y + z + 37.79 = 0 (E3.1) and 1.42y + z + 37.79 = 0 (E3.2),
        in cm, radius 7 cm. Read as lines in the y–z plane (x = 0) of a frame with the base at the
        origin and z up (the robot hangs along −z, seed note 7): the axis passes through
        (0, 0, −377.9) mm with direction (0, 1, ±1.42)/|·|; radius 70 mm; infinite.

        Names: ``"paper-e3.1"``, ``"paper-e3.2"``.
        """
        if name not in PRESETS:
            raise ValueError(f"unknown obstacle preset {name!r}; choose one of {sorted(PRESETS)}")
        return PRESETS[name]


PRESETS: dict[str, Cylinder] = {
    "paper-e3.1": Cylinder(point=(0.0, 0.0, -377.9), direction=(0.0, 1.0, 1.42), radius=70.0),
    "paper-e3.2": Cylinder(point=(0.0, 0.0, -377.9), direction=(0.0, 1.0, -1.42), radius=70.0),
}


@dataclasses.dataclass
class Cylinders:
    """A batch of obstacle sets. B samples, up to K cylinders each.

    Attributes:
        point: (B, K, 3) axis point, mm (or any length unit, see :meth:`scaled`).
        direction: (B, K, 3) unit axis direction.
        radius: (B, K) radius.
        half_length: (B, K) half of the length; ``inf`` for an infinite cylinder.
        mask: (B, K) bool, True where the cylinder exists.
        rounding: (B, K) radius of the rounded rim of a finite cylinder (radius and half_length
            are its outer sizes): the set of points within ``rounding`` of the cylinder of radius
            radius − rounding and half length half_length − rounding. None: 0 (a sharp rim).

    point, direction, radius, half_length and rounding share one dtype (float32 or float64) and device.

    Raises:
        TypeError: a field that is not a tensor, a non-float (e.g. integer) tensor, mixed dtypes,
            a mask that is not bool.
        ValueError: wrong shapes, mixed devices, NaN/inf, a zero direction, a radius or
            half_length ≤ 0, a rounding < 0 or above radius or half_length (in present slots).
    """

    point: Tensor
    direction: Tensor
    radius: Tensor
    half_length: Tensor
    mask: Tensor
    rounding: Tensor | None = None

    def __post_init__(self) -> None:
        if self.rounding is None and isinstance(self.radius, Tensor):
            self.rounding = torch.zeros_like(self.radius)
        for name in ("point", "direction", "radius", "half_length", "mask", "rounding"):
            t = getattr(self, name)
            if not isinstance(t, Tensor):
                kind = type(t).__name__
                raise TypeError(f"Cylinders {name} must be a tensor, got {kind} (from_tensors converts arrays)")
        for name in ("point", "direction", "radius", "half_length", "rounding"):
            t = getattr(self, name)
            if t.dtype not in FLOAT_DTYPES:
                raise TypeError(f"Cylinders {name} must be a float32 or float64 tensor, got dtype {t.dtype}")
            if t.dtype != self.radius.dtype:
                raise TypeError(f"Cylinders {name} has dtype {t.dtype} but radius has {self.radius.dtype}")
        for name in ("point", "direction", "half_length", "mask", "rounding"):
            t = getattr(self, name)
            if t.device != self.radius.device:
                raise ValueError(f"Cylinders {name} is on {t.device} but radius is on {self.radius.device}")
        B, K = self.radius.shape[:2] if self.radius.dim() == 2 else (None, None)
        if B is None:
            raise ValueError(f"Cylinders radius must have shape (B, K), got {tuple(self.radius.shape)}")
        for name, t, shape in (
            ("point", self.point, (B, K, 3)),
            ("direction", self.direction, (B, K, 3)),
            ("half_length", self.half_length, (B, K)),
            ("mask", self.mask, (B, K)),
            ("rounding", self.rounding, (B, K)),
        ):
            if tuple(t.shape) != shape:
                raise ValueError(f"Cylinders {name} must have shape {shape}, got {tuple(t.shape)}")
        if self.mask.dtype != torch.bool:
            raise TypeError(f"Cylinders mask must be a bool tensor, got {self.mask.dtype}")
        m = self.mask
        if not (torch.isfinite(self.point[m]).all() and torch.isfinite(self.direction[m]).all()):
            raise ValueError("Cylinders point and direction must be finite")
        if not (torch.isfinite(self.radius[m]).all() and (self.radius[m] > 0).all()):
            raise ValueError("Cylinders radius must be finite and > 0")
        if (self.half_length[m].isnan().any()) or (self.half_length[m] <= 0).any():
            raise ValueError("Cylinders half_length must be > 0 (inf for an infinite cylinder)")
        rc = self.rounding[m]
        if not (torch.isfinite(rc).all() and (rc >= 0).all()):
            raise ValueError("Cylinders rounding must be finite and >= 0")
        if ((rc > self.radius[m]) | (rc > self.half_length[m])).any():
            raise ValueError("Cylinders rounding must not exceed the radius or the half_length")
        # Divide by the largest component first: the norm of (1e200, 1e200, 0) would overflow to inf
        # and the direction become zero. Absent slots keep what they hold.
        present = m[..., None]
        big = self.direction.abs().amax(-1, keepdim=True)
        scaled = self.direction / torch.where(present & (big > 0), big, torch.ones_like(big))
        norm = scaled.norm(dim=-1, keepdim=True)  # in [1, √3] where present and non-zero
        if ((big * norm)[..., 0][m] < 1e-12).any():
            raise ValueError("Cylinders direction must be non-zero")
        self.direction = scaled / torch.where(present, norm, torch.ones_like(norm))

    @property
    def batch(self) -> int:
        return self.radius.shape[0]

    @property
    def count(self) -> int:
        return self.radius.shape[1]

    @classmethod
    def from_tensors(
        cls,
        point: Tensor,
        direction: Tensor,
        radius: Tensor,
        length: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Cylinders:
        """Per-sample obstacles: point (B, K, 3), direction (B, K, 3), radius (B, K), length (B, K)
        (``inf`` or None: infinite), mask (B, K) (None: all present). Units mm.

        Tensors must be float32 or float64 (an integer tensor is a TypeError, as for the targets of
        :func:`torchcont.solve`); numpy arrays and sequences are converted to the dtype and device
        of the tensor arguments (float64 on the CPU if there are none). ``mask`` must be bool.

        Raises:
            TypeError, ValueError: as :class:`Cylinders`.
        """
        ref = next((t for t in (point, direction, radius, length) if isinstance(t, Tensor)), None)
        dtype = ref.dtype if ref is not None and ref.dtype in FLOAT_DTYPES else torch.float64
        device = None if ref is None else ref.device
        point = _float_tensor(point, "point", dtype, device)
        direction = _float_tensor(direction, "direction", dtype, device)
        radius = _float_tensor(radius, "radius", dtype, device)
        length = None if length is None else _float_tensor(length, "length", dtype, device)
        half = torch.full_like(radius, math.inf) if length is None else 0.5 * length
        if mask is None:
            mask = torch.ones(radius.shape, dtype=torch.bool, device=radius.device)
        elif not isinstance(mask, Tensor):
            try:
                mask = torch.as_tensor(np.asarray(mask), device=radius.device)
            except (TypeError, ValueError, RuntimeError) as exc:
                raise TypeError(f"Cylinders mask must be a bool tensor or array, got {type(mask).__name__}") from exc
        return cls(point, direction, radius, half, mask)

    @classmethod
    def from_obstacles(cls, obstacles: Sequence[Cylinder], batch: int, dtype=torch.float64, device=None) -> Cylinders:
        """The same cylinders for every one of ``batch`` samples."""
        K = len(obstacles)
        kw = dict(dtype=dtype, device=device)
        point = torch.tensor([c.point for c in obstacles], **kw).reshape(1, K, 3).expand(batch, K, 3)
        direction = torch.tensor([c.direction for c in obstacles], **kw).reshape(1, K, 3).expand(batch, K, 3)
        radius = torch.tensor([c.radius for c in obstacles], **kw).reshape(1, K).expand(batch, K)
        half = torch.tensor([math.inf if c.length is None else 0.5 * c.length for c in obstacles], **kw)
        half = half.reshape(1, K).expand(batch, K)
        mask = torch.ones(batch, K, dtype=torch.bool, device=device)
        return cls(point.clone(), direction.clone(), radius.clone(), half.clone(), mask)

    @classmethod
    def _derived(cls, point, direction, radius, half_length, mask, rounding=None) -> Cylinders:
        """A Cylinders made from a validated one (rows, broadcast, rescaled): the checks and the
        normalisation of ``__post_init__`` would only repeat themselves. rounding None: 0."""
        obj = object.__new__(cls)
        obj.point, obj.direction, obj.radius, obj.half_length, obj.mask = point, direction, radius, half_length, mask
        obj.rounding = torch.zeros_like(radius) if rounding is None else rounding
        return obj

    def index(self, idx) -> Cylinders:
        return Cylinders._derived(*(getattr(self, f.name)[idx] for f in _FIELDS))

    def expand(self, B: int) -> Cylinders:
        if self.batch == B:
            return self
        if self.batch != 1:
            raise ValueError(f"obstacles have batch size {self.batch}, expected 1 or {B}")
        return Cylinders._derived(*(getattr(self, f.name).expand(B, *getattr(self, f.name).shape[1:]) for f in _FIELDS))

    def scaled(self, origin: Tensor, length: float, inflate: float) -> Cylinders:
        """Obstacles relative to ``origin`` (3,) in units of ``length``, inflated by ``inflate`` (mm):
        the Minkowski sum with a ball of that radius (radius and half length + ``inflate``, the
        rounding of the rim + ``inflate``); an infinite cylinder only grows its radius."""
        return Cylinders._derived(
            (self.point - origin) / length,
            self.direction,
            (self.radius + inflate) / length,
            (self.half_length + inflate) / length,
            self.mask,
            (self.rounding + inflate) / length,
        )


_FIELDS = dataclasses.fields(Cylinders)


def as_cylinders(obstacles: Any, batch: int, dtype: torch.dtype, device: torch.device) -> Cylinders | None:
    """Normalise the ``obstacles`` argument of the public API; None when there are none.

    Accepts ``()``/None, a :class:`Cylinder`, a sequence of them, or a :class:`Cylinders`.
    """
    if obstacles is None:
        return None
    if isinstance(obstacles, Cylinder):
        obstacles = (obstacles,)
    if isinstance(obstacles, Cylinders):
        c = obstacles
        for name in ("point", "direction", "radius", "half_length"):
            t = getattr(c, name)
            if t.dtype != dtype:
                raise TypeError(f"obstacles.{name} has dtype {t.dtype} but the targets are {dtype}")
            if t.device != device:
                raise ValueError(f"obstacles.{name} is on {t.device} but the targets are on {device}")
        if c.count == 0:
            return None
        return c.expand(batch)
    try:
        obstacles = tuple(obstacles)
    except TypeError:
        raise TypeError(
            f"obstacles must be a Cylinder, a sequence of Cylinder or a Cylinders, got {type(obstacles).__name__}"
        ) from None
    if not obstacles:
        return None
    for k, o in enumerate(obstacles):
        if not isinstance(o, Cylinder):
            raise TypeError(f"obstacles[{k}] must be a torchcont.Cylinder, got {type(o).__name__}")
    return Cylinders.from_obstacles(obstacles, batch, dtype, device)


# ------------------------------------------------------------------------------------------------
# Signed distance and closest points
# ------------------------------------------------------------------------------------------------


NEWTON_STEPS = 3  # closest_on_segments: Newton steps after the golden section
NEWTON_H = 1e-6  # their central difference in t


def _perpendicular(a: Tensor) -> Tensor:
    """A unit vector ⟂ a (…, 3), for points exactly on the axis."""
    e = torch.zeros_like(a)
    use_x = a[..., 0].abs() < 0.9
    e[..., 0] = torch.where(use_x, 1.0, 0.0)
    e[..., 1] = torch.where(use_x, 0.0, 1.0)
    v = e - (e * a).sum(-1, keepdim=True) * a
    return v / v.norm(dim=-1, keepdim=True)


def signed_distance(cyl: Cylinders, x: Tensor) -> tuple[Tensor, Tensor]:
    """φ and ∇φ of every cylinder at every point.

    Args:
        cyl: B samples, K cylinders.
        x: (B, N, 3) points (same length unit as ``cyl``).

    Returns:
        phi (B, K, N): signed distance (> 0 outside; +inf for masked cylinders);
        normal (B, K, N, 3): outward unit normal ∇φ.
    """
    v = x[:, None, :, :] - cyl.point[:, :, None, :]  # (B, K, N, 3)
    a = cyl.direction[:, :, None, :]
    s = (v * a).sum(-1)  # axial coordinate
    radial = v - s[..., None] * a
    rho = radial.norm(dim=-1)
    on_axis = rho < 1e-12
    e_r = radial / rho.clamp_min(1e-300)[..., None]
    e_r = torch.where(on_axis[..., None], _perpendicular(a.expand_as(radial)), e_r)
    R = cyl.radius[:, :, None]
    H = cyl.half_length[:, :, None]
    rc = cyl.rounding[:, :, None]
    dr = rho - R
    da = s.abs() - H  # −inf for infinite cylinders
    e_a = torch.sign(s)[..., None] * a
    e_a = torch.where((s == 0)[..., None], a.expand_as(e_a), e_a)
    # beyond the rim of the core cylinder (radius R − rc, half length H − rc): distance to its rim
    # circle, less the rounding (a sharp rim where rc = 0)
    qr, qa = dr + rc, da + rc
    corner = (qr > 0) & (qa > 0)
    dr_p, da_p = qr.clamp_min(0), qa.clamp_min(0)
    outside = torch.sqrt(dr_p * dr_p + da_p * da_p)
    phi = torch.where(corner, outside - rc, torch.maximum(dr, da))  # else inside, or facing a face: the larger
    nc = (dr_p[..., None] * e_r + da_p[..., None] * e_a) / outside.clamp_min(1e-300)[..., None]
    normal = torch.where(corner[..., None], nc, torch.where((dr >= da)[..., None], e_r, e_a))
    phi = torch.where(cyl.mask[:, :, None], phi, torch.full_like(phi, math.inf))
    return phi, normal


def closest_on_segments(
    cyl: Cylinders, a: Tensor, b: Tensor, iterations: int = 30, cutoff: float | None = None
) -> Tensor:
    """Parameter t ∈ [0, 1] of the point of each segment a + t(b − a) with the least φ.

    φ is convex along a line, so the minimiser is unique (up to flat stretches). For an infinite
    cylinder it is closed form (the radial distance is the norm of an affine function of t); for a
    finite one the same point is right unless it lies beyond a cap or inside, and only those
    segments are refined by a golden-section search of ``iterations`` steps.

    With ``cutoff``, a segment that provably stays farther than ``cutoff`` from the cylinder is not
    refined: φ is 1-Lipschitz, so min_t φ ≥ min(φ(a), φ(b)) − |b − a|/2, and where that bound
    exceeds ``cutoff`` the returned t is the infinite cylinder's, at which φ > cutoff too. Callers
    that only need the exact point of the segments within ``cutoff`` (the contact loop's band)
    skip most of the search.

    Args:
        cyl: B samples, K cylinders.
        a, b: (B, N, 3) segment end points.
        iterations: golden-section steps.
        cutoff: distance beyond which a segment's point need not be exact (same unit as ``cyl``).

    Returns:
        t (B, K, N).
    """
    A = cyl.direction[:, :, None, :]
    va = a[:, None] - cyl.point[:, :, None, :]
    ab = (b - a)[:, None].expand_as(va)
    ra = va - (va * A).sum(-1, keepdim=True) * A
    rab = ab - (ab * A).sum(-1, keepdim=True) * A
    den = (rab * rab).sum(-1)
    t = torch.where(den > 1e-30, -(ra * rab).sum(-1) / den.clamp_min(1e-30), torch.zeros_like(den)).clamp(0.0, 1.0)
    finite = torch.isfinite(cyl.half_length)
    if not bool(finite.any()):
        return t
    # For a finite cylinder the closest point of the infinite one is still the answer when it lies
    # radially outside and between the ends of the straight mantle (there φ_finite = φ_infinite ≤
    # φ_finite elsewhere). Only the other segments (near a cap or the rim, or inside) are refined,
    # by golden section.
    R = cyl.radius[:, :, None].expand_as(t)
    H = cyl.half_length[:, :, None].expand_as(t)
    Q = cyl.rounding[:, :, None].expand_as(t)
    x = va + t[..., None] * ab  # relative to the axis point
    s_ax = (x * A).sum(-1)
    rho = (x - s_ax[..., None] * A).norm(dim=-1)
    refine = finite[:, :, None] & ((s_ax.abs() > H - Q) | (rho < R))
    if not bool(refine.any()):
        return t
    idx = refine.nonzero(as_tuple=True)
    va_r, ab_r, A_r = va[idx], ab[idx], A.expand_as(va)[idx]
    R_r, H_r, Q_r = R[idx] - Q[idx], H[idx] - Q[idx], Q[idx]  # the core cylinder, its rounding

    def phi_at(tt: Tensor) -> Tensor:
        v = va_r + tt[:, None] * ab_r
        s_ = (v * A_r).sum(-1)
        dr = (v - s_[:, None] * A_r).norm(dim=-1) - R_r
        da = s_.abs() - H_r
        out = torch.sqrt(dr.clamp_min(0) ** 2 + da.clamp_min(0) ** 2)
        return out + torch.minimum(torch.maximum(dr, da), torch.zeros_like(dr)) - Q_r

    if cutoff is not None:
        zeros = torch.zeros_like(R_r)
        bound = torch.minimum(phi_at(zeros), phi_at(zeros + 1.0)) - 0.5 * ab_r.norm(dim=-1)
        near = bound <= cutoff
        if not bool(near.any()):
            return t
        idx = tuple(i[near] for i in idx)
        va_r, ab_r, A_r, R_r, H_r, Q_r = va_r[near], ab_r[near], A_r[near], R_r[near], H_r[near], Q_r[near]

    lo, hi = torch.zeros_like(R_r), torch.ones_like(R_r)
    g = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = phi_at(x1), phi_at(x2)
    for _ in range(iterations):
        left = f1 < f2
        hi = torch.where(left, x2, hi)
        lo = torch.where(left, lo, x1)
        x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
        f1, f2 = phi_at(x1), phi_at(x2)
    tg = 0.5 * (lo + hi)
    ends = torch.stack((torch.zeros_like(tg), torch.ones_like(tg), tg), -1)
    vals = torch.stack([phi_at(ends[:, i]) for i in range(3)], -1)
    tb = ends.gather(-1, vals.argmin(-1, keepdim=True))[:, 0]

    # The golden section finds t only to √ε of the flat minimum (≈ 1e-8): Newton steps on the
    # slope g = ∇φ·(b − a) (exact) with its derivative by central differences bring an interior
    # point to the root, where the rounded rim and the mantle are smooth (caps: g constant, no step).
    def slope(tt: Tensor) -> Tensor:
        v = va_r + tt[:, None] * ab_r
        s_ = (v * A_r).sum(-1, keepdim=True)
        radial = v - s_ * A_r
        rho = radial.norm(dim=-1, keepdim=True)
        e_r = radial / rho.clamp_min(1e-300)
        e_a = torch.where(s_ >= 0, A_r, -A_r)
        qr, qa = rho - R_r[:, None], s_.abs() - H_r[:, None]  # from the core
        out = torch.sqrt(qr.clamp_min(0) ** 2 + qa.clamp_min(0) ** 2).clamp_min(1e-300)
        nc = (qr.clamp_min(0) * e_r + qa.clamp_min(0) * e_a) / out
        nrm = torch.where((qr > 0) & (qa > 0), nc, torch.where(qr >= qa, e_r, e_a))
        return (nrm * ab_r).sum(-1)

    g_best, f_best = slope(tb).abs(), phi_at(tb)
    live = (tb > 0) & (tb < 1)
    for _ in range(NEWTON_STEPS):
        if not bool(live.any()):
            break
        g0 = slope(tb)
        d2 = (slope(tb + NEWTON_H) - slope(tb - NEWTON_H)) / (2 * NEWTON_H)
        tn = tb - g0 / torch.where(d2 > 0, d2, torch.ones_like(d2))
        inside = (tn > 0) & (tn < 1)
        tn = torch.where(inside, tn, tb)
        g_new, f_new = slope(tn).abs(), phi_at(tn)
        better = live & (d2 > 0) & inside & (g_new < g_best) & (f_new <= f_best)  # (a kink: no step)
        tb, g_best, f_best = (torch.where(better, x, y) for x, y in ((tn, tb), (g_new, g_best), (f_new, f_best)))
        live = better
    t = t.clone()
    t[idx] = tb
    return t
