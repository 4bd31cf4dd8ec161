"""Section geometry: backbone configuration ↔ airbag lengths (Sect. 3.1, seed note 8).

The paper gives no formula from a configuration to the lengths of the origami airbags (OAs); this
module defines one and documents every assumption (``docs/actuation.md``).

Geometry of one section (robot.n_sections sections of length ℓ_s = L/n_sections each)::

          disk i+1   ───┬──────●──────┬───      ● backbone (inextensible, length ℓ_s per section)
                        │      │      │
        airbag j ──▶    ║      │      ║  ◀── ℓ_ij: airbag length between the disks (35–100 mm)
                        ║      │      ║
          disk i     ───┴──────●──────┴───
                        ◀─ρ_a─▶                  airbags at angle θ_j = θ_0 + 2πj/3 about e3,
                                                  radial offset ρ_a, in the body frame of the disk

An airbag runs parallel to the backbone at a fixed offset ρ_a·(cos θ_j, sin θ_j, 0) in the body
frame (d1, d2, d3 = R(q)e1, R(q)e2, R(q)e3; tangent d3, Eq. 3). With d_k' = ω × d_k (ω the
body-frame curvature of Eq. 5, ω = 2·vec(q̄ ⊗ q')) the offset curve's tangent in body coordinates is
e3 + ρ_a[cos θ (0, ω_z, −ω_y) + sin θ (−ω_z, 0, ω_x)], so without torsion its length is

    ℓ_ij = ℓ_n + ρ_a·(Θ_x sin θ_j − Θ_y cos θ_j),       Θ = ∫_section ω ds  (rad, body frame)   (G1)

with ℓ_n the airbag length of the straight section. (G1) is exact for any bending that varies
along the section (it is linear in ω) and does not depend on where between the disks the bending
happens. Bending toward airbag j means the tangent turns toward +n_j, i.e. (ω_y, −ω_x) ∥ n_j;
then ρ_a(Θ_x sin θ_j − Θ_y cos θ_j) = −ρ_a|Θ| < 0: the airbag on the inside of the bend shortens.

The three airbags at 120° sum to 3ℓ_n for any bending: the mean airbag length of a section is ℓ_n,
fixed by the section's length, which the inextensible backbone keeps. Lengths whose mean differs from ℓ_n cannot be
realised by the model: :func:`rest_curvature` uses only their differences, and
:func:`section_common_mode` reports the difference.

Inverse of (G1) (Σ_j sin²θ_j = Σ_j cos²θ_j = 3/2, Σ_j sin θ_j cos θ_j = 0):

    Θ_x = (2/(3ρ_a))·Σ_j ℓ_ij sin θ_j,        Θ_y = −(2/(3ρ_a))·Σ_j ℓ_ij cos θ_j.              (G2)

Discretisation: the bending of element e is taken as its exact relative rotation vector
θ_e = Log(q̄_{e−1} ⊗ q_e) (rad), so that a constant-curvature arc maps exactly; the inverse spreads
Θ evenly over the b = n/n_sections elements of the section and returns the rest curvature that the
rod model needs for that rotation, ω0 = (2/l_r)·sin(|θ_e|/2)·θ_e/|θ_e| (the discrete curvature of
Eq. 18 is (2/l_r)·sin(θ/2)·axis, docs/model.md). A weightless robot with that rest curvature
relaxes to exactly that shape.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any

import torch
from torch import Tensor

from ..model import quaternion as quat
from ..model import rod
from ..model.robot import Robot
from ..solver.api import equilibrium, solve
from ..solver.result import Solution
from ..solver.status import Status

__all__ = [
    "AirbagGeometry",
    "AirbagLengths",
    "LengthMode",
    "ModelError",
    "airbag_lengths",
    "gravity_moments",
    "lengths_from_bending",
    "bending_from_lengths",
    "element_rotations",
    "model_error",
    "rest_curvature",
    "section_bending",
    "section_common_mode",
]


@dataclasses.dataclass(frozen=True)
class AirbagGeometry:
    """Where the airbags sit on a section. Assumed values: the paper gives none (seed note 8).

    Attributes:
        radial_offset: ρ_a, distance of an airbag's axis from the backbone, mm. 12 mm puts three
            airbags of ≈ 16 mm diameter inside the robot's 40 mm diameter (Table 3).
        neutral_length: ℓ_n, airbag length of a straight section, mm. The middle of the stroke
            (35 + 100)/2 = 67.5 mm gives the same reserve for shortening and lengthening; the rest
            of the 100 mm section (L/n_sections) is disks and fittings, 32.5 mm per section.
        first_angle: θ_0, angle of airbag 0 from the body x axis d1, rad; airbag j is at
            θ_0 + 2πj/3 (counter-clockwise about the tangent d3).
        min_length, max_length: airbag stroke, mm (Fig. 5: 35–100 mm).

    With these defaults every bending direction is feasible up to a section bending angle
    |Θ| ≤ (ℓ_n − min_length)/ρ_a = 2.71 rad (155°), i.e. a mean section curvature of
    2.71e-2 /mm for 100 mm sections (:meth:`max_bend_angle`); toward the most favourable
    directions (30° off an airbag, θ_j ± π/6) 3.13 rad.

    Example:
        >>> g = AirbagGeometry()
        >>> round(g.max_bend_angle(), 3), round(g.max_bend_angle(worst=False), 3)
        (2.708, 3.127)
        >>> [round(a, 4) for a in g.angles]
        [0.0, 2.0944, 4.1888]
    """

    radial_offset: float = 12.0
    neutral_length: float = 67.5
    first_angle: float = 0.0
    min_length: float = 35.0
    max_length: float = 100.0

    def __post_init__(self) -> None:
        for name in ("radial_offset", "neutral_length", "first_angle", "min_length", "max_length"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"AirbagGeometry.{name} must be a finite number, got {v!r}")
        if self.radial_offset <= 0:
            raise ValueError(f"AirbagGeometry.radial_offset must be > 0 mm, got {self.radial_offset!r}")
        if not 0 < self.min_length < self.max_length:
            raise ValueError(
                f"AirbagGeometry needs 0 < min_length < max_length, got {self.min_length!r}, {self.max_length!r}"
            )
        if not self.min_length < self.neutral_length < self.max_length:
            raise ValueError(
                f"AirbagGeometry.neutral_length must lie inside ({self.min_length}, {self.max_length}) mm, "
                f"got {self.neutral_length!r}"
            )

    @property
    def angles(self) -> tuple[float, float, float]:
        """θ_j = θ_0 + 2πj/3, rad, j = 0, 1, 2."""
        return tuple(self.first_angle + 2.0 * math.pi * j / 3.0 for j in range(3))

    def max_bend_angle(self, worst: bool = True) -> float:
        """Largest feasible section bending angle |Θ|, rad.

        Args:
            worst: True: the limit for every bending direction (reached bending straight toward or
                away from one airbag, which then moves by ρ_a|Θ|); False: toward the most favourable
                direction, 30° off an airbag, where the two most loaded airbags move by ρ_a|Θ|·cos 30°.
        """
        reserve = min(self.neutral_length - self.min_length, self.max_length - self.neutral_length)
        c = 1.0 if worst else math.cos(math.pi / 6.0)
        return reserve / (self.radial_offset * c)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class LengthMode(str, enum.Enum):
    """How a solved configuration becomes airbag lengths (see :func:`airbag_lengths`)."""

    GEOMETRIC = "geometric"
    GRAVITY_COMPENSATED = "gravity_compensated"


@dataclasses.dataclass
class AirbagLengths:
    """Airbag lengths of a batch of configurations.

    Attributes:
        lengths: (B, n_sections, 3) airbag lengths, mm; clipped to the stroke only if ``clip=True``.
        raw_lengths: (B, n_sections, 3) lengths before any clipping, mm.
        feasible_mask: (B, n_sections, 3) bool, raw length within [min_length, max_length].
        feasible: (B,) bool, every airbag of the sample feasible.
        clipped: (B,) bool, clipping changed at least one length of the sample.
        bending: (B, n_sections, 3) section rotation Θ that the lengths encode, rad, body frame
            (x, y bending; z is the section's torsion, which airbags cannot set: reported only).
        mode: the :class:`LengthMode` used.
        geometry: the :class:`AirbagGeometry` used.
    """

    lengths: Tensor
    raw_lengths: Tensor
    feasible_mask: Tensor
    feasible: Tensor
    clipped: Tensor
    bending: Tensor
    mode: LengthMode
    geometry: AirbagGeometry

    def flat(self) -> Tensor:
        """(B, 3·n_sections) lengths in airbag order k = 3·section + j (the schedule's numbering)."""
        return self.lengths.reshape(self.lengths.shape[0], -1)

    def table(self, sample: int = 0) -> str:
        """Plain-text table of one sample: section, airbag, length, feasibility."""
        g = self.geometry
        rows = [f"{'section':>7}  {'airbag':>6}  {'angle':>6}  {'length mm':>9}  status"]
        for i in range(self.lengths.shape[1]):
            for j in range(3):
                raw = float(self.raw_lengths[sample, i, j])
                ok = bool(self.feasible_mask[sample, i, j])
                note = "ok" if ok else ("too short" if raw < g.min_length else "too long")
                if not ok and bool(self.clipped[sample]):
                    note += f" (clipped from {raw:.1f})"
                deg = math.degrees(g.angles[j]) % 360.0
                rows.append(f"{i:>7}  {3 * i + j:>6}  {deg:>5.0f}°  {float(self.lengths[sample, i, j]):>9.2f}  {note}")
        n_bad = int((~self.feasible_mask[sample]).sum())
        rows.append(
            f"{'feasible' if bool(self.feasible[sample]) else 'INFEASIBLE'}: {n_bad} of "
            f"{self.feasible_mask[sample].numel()} airbags outside [{g.min_length}, {g.max_length}] mm"
            + (", clipped" if bool(self.clipped[sample]) else "")
        )
        return "\n".join(rows)


# ------------------------------------------------------------------------------------------------
# Validation helpers
# ------------------------------------------------------------------------------------------------


def _elements_per_section(n: int, robot: Robot) -> int:
    if n % robot.n_sections:
        raise ValueError(
            f"the number of elements must be a multiple of robot.n_sections = {robot.n_sections} "
            f"(each section needs whole elements), got {n}"
        )
    return n // robot.n_sections


def _quaternions(configuration: Any) -> Tensor:
    q = configuration.quaternions if isinstance(configuration, Solution) else configuration
    if not isinstance(q, Tensor):
        q = torch.as_tensor(q, dtype=torch.float64)
    if q.ndim != 3 or q.shape[-1] != 4 or q.shape[1] < 2:
        raise ValueError(f"quaternions must have shape (B, n+1, 4) with n ≥ 1, got {tuple(q.shape)}")
    if not q.dtype.is_floating_point:
        raise TypeError(f"quaternions must be a floating-point tensor, got {q.dtype}")
    if not torch.isfinite(q).all():
        raise ValueError("quaternions contain NaN or inf")
    return q


def _check_lengths(lengths: Any, robot: Robot) -> Tensor:
    x = lengths if isinstance(lengths, Tensor) else torch.as_tensor(lengths, dtype=torch.float64)
    if x.ndim == 2 and x.shape[-1] == 3 * robot.n_sections:
        x = x.reshape(x.shape[0], robot.n_sections, 3)
    if x.ndim != 3 or x.shape[1:] != (robot.n_sections, 3):
        raise ValueError(
            f"lengths must have shape (B, {robot.n_sections}, 3) or (B, {3 * robot.n_sections}), got {tuple(x.shape)}"
        )
    if not x.dtype.is_floating_point:
        x = x.to(torch.float64)
    if not torch.isfinite(x).all():
        raise ValueError("lengths contain NaN or inf")
    return x


# ------------------------------------------------------------------------------------------------
# Configuration → lengths
# ------------------------------------------------------------------------------------------------


def element_rotations(q: Tensor) -> Tensor:
    """Exact relative rotation vector of every element, θ_e = Log(q̄_{e−1} ⊗ q_e), rad.

    Args:
        q: node quaternions (B, n+1, 4).

    Returns:
        (B, n, 3) rotation vectors in the body frame of the element's proximal node.
    """
    rel = quat.multiply(quat.conjugate(q[:, :-1]), q[:, 1:])
    rel = torch.where(rel[..., :1] < 0, -rel, rel)  # shortest rotation
    v = rel[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, rel[..., :1])
    # angle/s → 2 as s → 0 (taylor: 2/w); keeps the result finite for straight elements
    scale = torch.where(s > 1e-12, angle / s.clamp_min(1e-300), 2.0 / rel[..., :1])
    return v * scale


def section_bending(configuration: Solution | Tensor, robot: Robot) -> Tensor:
    """Θ_i = ∫ ω ds over every section (sum of the element rotations), rad, body frame.

    Args:
        configuration: a :class:`~torchcont.Solution` or node quaternions (B, n+1, 4); n must be a
            multiple of ``robot.n_sections``.
        robot: the robot (for ``n_sections``).

    Returns:
        (B, n_sections, 3): (Θ_x, Θ_y) bending, Θ_z torsion of each section, rad.

    Raises:
        ValueError: n not a multiple of n_sections, or malformed quaternions.

    Example:
        >>> import torchcont as tc
        >>> q = torch.tensor([[1.0, 0, 0, 0]]).repeat(21, 1)[None].double()
        >>> section_bending(q, tc.Robot.paper()).shape
        torch.Size([1, 10, 3])
    """
    q = _quaternions(configuration)
    B, n = q.shape[0], q.shape[1] - 1
    b = _elements_per_section(n, robot)
    return element_rotations(q).reshape(B, robot.n_sections, b, 3).sum(2)


def lengths_from_bending(bending: Tensor, geometry: AirbagGeometry | None = None) -> Tensor:
    """Eq. (G1): airbag lengths (…, 3) mm from section bending Θ (…, 3) rad (Θ_z is ignored).

    Example:
        >>> g = AirbagGeometry()
        >>> lengths_from_bending(torch.tensor([0.0, 1.0, 0.0]), g)  # bend toward airbag 0 (+d1)
        tensor([55.5000, 73.5000, 73.5000])
    """
    g = geometry or AirbagGeometry()
    th = torch.tensor(g.angles, dtype=bending.dtype, device=bending.device)
    bx, by = bending[..., 0:1], bending[..., 1:2]
    return g.neutral_length + g.radial_offset * (bx * torch.sin(th) - by * torch.cos(th))  # (G1)


def bending_from_lengths(lengths: Tensor, geometry: AirbagGeometry | None = None) -> Tensor:
    """Eq. (G2): section bending Θ (…, 3) rad (Θ_z = 0) from airbag lengths (…, 3) mm.

    The common mode (mean length − ℓ_n) does not enter: the backbone is inextensible.

    Example:
        >>> g = AirbagGeometry()
        >>> bending_from_lengths(torch.tensor([55.5, 73.5, 73.5], dtype=torch.float64), g).round(decimals=12)
        tensor([0., 1., 0.], dtype=torch.float64)
    """
    g = geometry or AirbagGeometry()
    th = torch.tensor(g.angles, dtype=lengths.dtype, device=lengths.device)
    k = 2.0 / (3.0 * g.radial_offset)
    bx = k * (lengths * torch.sin(th)).sum(-1)  # (G2)
    by = -k * (lengths * torch.cos(th)).sum(-1)
    return torch.stack((bx, by, torch.zeros_like(bx)), -1)


def section_common_mode(lengths: Any, geometry: AirbagGeometry | None = None) -> Tensor:
    """Mean airbag length of each section minus ℓ_n, mm (B, n_sections): what the inextensible
    backbone cannot follow (0 for lengths made by :func:`airbag_lengths`)."""
    g = geometry or AirbagGeometry()
    x = lengths if isinstance(lengths, Tensor) else torch.as_tensor(lengths, dtype=torch.float64)
    return x.mean(-1) - g.neutral_length


def gravity_moments(robot: Robot, configuration: Solution | Tensor, node_forces: Tensor | None = None) -> Tensor:
    """Body-frame moments m_e = D(ω_e − ω0_e) (B, n, 3), N·mm, that hold a shape under gravity alone.

    Solves the discrete equilibrium of the rod model (rod.py: E = Σ ½ l_r (ω−ω0)ᵀD(ω−ω0) + Σ Φ·d,
    δE = 0 on the unit sphere of every free node) for the element moments, with the element forces
    Φ of gravity (plus ``node_forces``, e.g. obstacle contact forces) and no tip force. Node i
    couples the moments of its two elements, so the 3n × 3n system is block bidiagonal and is
    solved from the tip back to the base. With ω0 = ω − D⁻¹m the given shape is an equilibrium
    under those loads with no tip force.

    Args:
        robot: weight, gravity direction, length.
        configuration: :class:`~torchcont.Solution` or quaternions (B, n+1, 4).
        node_forces: optional (B, n+1, 3) external forces on the nodes, N, world frame (node 0, the
            clamped base, is ignored); e.g. ``sol.contact_forces``. Never pass ``sol.tip_force``:
            it is the force that holds the inverse solution, which the robot does not have.

    Returns:
        (B, n, 3) moments, N·mm.
    """
    q = _quaternions(configuration)
    B, n = q.shape[0], q.shape[1] - 1
    lr = robot.length / n
    G, S = rod.bases(q.dtype, q.device)
    g = torch.tensor(robot.gravity, dtype=q.dtype, device=q.device)
    Phi = rod.element_forces(n, robot.weight_per_length, robot.length, g, q.new_zeros(B, 3))  # (B, n, 3)
    if node_forces is not None:
        f = torch.as_tensor(node_forces, dtype=q.dtype, device=q.device)
        if f.shape != (B, n + 1, 3):
            raise ValueError(f"node_forces must have shape ({B}, {n + 1}, 3), got {tuple(f.shape)}")
        # Φ_e = −(sum of the external forces on the nodes distal to element e, nodes e+1..n)
        Phi = Phi - torch.flip(torch.cumsum(torch.flip(f[:, 1:], [1]), 1), [1])
    a, b = q[:, :-1], q[:, 1:]
    Gb = torch.einsum("kij,bnj->bnki", G, b)  # ∂u_k/∂a (B, n, 3, 4)
    Ga = torch.einsum("kij,bni->bnkj", G, a)  # ∂u_k/∂b
    Sa = torch.einsum("kij,bnj->bnki", S, a)
    Sb = torch.einsum("kij,bnj->bnki", S, b)
    dd_a, dd_b = lr / 3.0 * (2.0 * Sa + Sb), lr / 3.0 * (Sa + 2.0 * Sb)
    fa = torch.einsum("bnk,bnki->bni", Phi, dd_a)  # load gradient on the proximal node (B, n, 4)
    fb = torch.einsum("bnk,bnki->bni", Phi, dd_b)
    P = quat.right_basis(q)  # (B, n+1, 4, 3)
    # ∂E_e/∂u_k = 2 m_k: moment columns acting on the distal (A) and proximal (C) node
    A = 2.0 * torch.einsum("bnik,bnji->bnkj", P[:, 1:], Ga)  # (B, n, 3, 3): node e+1, element e
    C = 2.0 * torch.einsum("bnik,bnji->bnkj", P[:, :-1], Gb)  # node e, element e
    m = q.new_zeros(B, n, 3)
    nxt = q.new_zeros(B, 3)
    for e in range(n - 1, -1, -1):  # node e+1: A_e m_e + C_{e+1} m_{e+1} + loads = 0
        load = torch.einsum("bik,bi->bk", P[:, e + 1], fb[:, e])
        if e + 1 < n:
            load = load + torch.einsum("bik,bi->bk", P[:, e + 1], fa[:, e + 1]) + (C[:, e + 1] @ nxt[..., None])[..., 0]
        m[:, e] = torch.linalg.solve(A[:, e], -load)
        nxt = m[:, e]
    return m


def _rotations_from_curvature(omega: Tensor, lr: float) -> tuple[Tensor, Tensor]:
    """Element rotation vectors θ_e (rad) whose discrete curvature (2/l_r)·sin(θ/2)·axis is ω.

    Returns (θ, ok) with ok (B, n) False where l_r|ω|/2 > 1 (no rotation has that curvature).
    """
    s = 0.5 * lr * omega.norm(dim=-1, keepdim=True)
    ok = s[..., 0] <= 1.0
    angle = 2.0 * torch.asin(s.clamp(max=1.0))
    scale = torch.where(s > 1e-12, angle / s.clamp_min(1e-300), torch.ones_like(s))
    return 0.5 * lr * omega * scale, ok


def airbag_lengths(
    robot: Robot,
    configuration: Solution | Tensor,
    geometry: AirbagGeometry | None = None,
    mode: LengthMode | str = LengthMode.GEOMETRIC,
    clip: bool = False,
) -> AirbagLengths:
    """Airbag lengths that realise solved configurations, per section and airbag (Eq. G1).

    Args:
        robot: the robot the configurations belong to (length, n_sections; weight and stiffness
            for the gravity-compensated mode).
        configuration: a :class:`~torchcont.Solution` or node quaternions (B, n+1, 4), n a multiple
            of ``robot.n_sections``.
        geometry: the airbag layout; :class:`AirbagGeometry` defaults when None.
        mode: ``"geometric"``: the lengths of the solved shape itself (Θ = ∫ω ds, the paper's
            reading: the airbags copy the shape). ``"gravity_compensated"``: the lengths of the
            rest shape ω0 = ω − D⁻¹m (:func:`gravity_moments`) that sags under gravity (and the
            contact forces of a Solution, if any) into the solved shape with no tip force. It
            needs a robot stiff enough that ω0 is small: for the default robot (EI ≈ 11.9 N·mm²)
            it is far outside the stroke (docs/actuation.md).
        clip: False (default): lengths outside [min_length, max_length] are returned as they are
            and flagged infeasible. True: they are clipped, flagged infeasible and ``clipped``.

    Returns:
        :class:`AirbagLengths`.

    Raises:
        ValueError: n not a multiple of n_sections, malformed quaternions, unknown mode.

    Example:
        >>> import torchcont as tc
        >>> robot = tc.Robot.paper()
        >>> sol = tc.solve(robot, [[300.0, 0.0, -800.0]])
        >>> out = airbag_lengths(robot, sol)
        >>> out.lengths.shape, bool(out.feasible[0])
        (torch.Size([1, 10, 3]), True)
    """
    g = geometry or AirbagGeometry()
    try:
        mode = LengthMode(mode)
    except ValueError:
        raise ValueError(f"mode must be one of {[m.value for m in LengthMode]}, got {mode!r}") from None
    q = _quaternions(configuration)
    B, n = q.shape[0], q.shape[1] - 1
    b = _elements_per_section(n, robot)
    if mode is LengthMode.GEOMETRIC:
        theta = element_rotations(q)
        reachable = torch.ones(B, n, dtype=torch.bool, device=q.device)
    else:
        lr = robot.length / n
        D = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=q.dtype, device=q.device)
        contact = configuration.contact_forces if isinstance(configuration, Solution) else None
        omega0 = rod.curvature(q, lr) - gravity_moments(robot, q, contact) / D
        theta, reachable = _rotations_from_curvature(omega0, lr)
    bending = theta.reshape(B, robot.n_sections, b, 3).sum(2)
    raw = lengths_from_bending(bending, g)
    # an element rotation that no rest curvature can make is infeasible whatever its lengths say
    sec_ok = reachable.reshape(B, robot.n_sections, b).all(-1)
    mask = (raw >= g.min_length) & (raw <= g.max_length) & sec_ok[..., None]
    if clip:
        lengths = raw.clamp(g.min_length, g.max_length)
        clipped = (lengths != raw).flatten(1).any(1)
    else:
        lengths = raw
        clipped = torch.zeros(B, dtype=torch.bool, device=q.device)
    return AirbagLengths(
        lengths=lengths,
        raw_lengths=raw,
        feasible_mask=mask,
        feasible=mask.flatten(1).all(1),
        clipped=clipped,
        bending=bending,
        mode=mode,
        geometry=g,
    )


# ------------------------------------------------------------------------------------------------
# Lengths → rest curvature
# ------------------------------------------------------------------------------------------------


def rest_curvature(robot: Robot, lengths: Any, n_elements: int = 20, geometry: AirbagGeometry | None = None) -> Tensor:
    """Rest curvature ω0 per element (B, n, 3), 1/mm, for ``tc.equilibrium(robot, rest_curvature=...)``.

    Each section's bending Θ (Eq. G2) is spread evenly over its n/n_sections elements; ω0 is the
    discrete curvature of that element rotation, constant within a section, without torsion. The
    backbone is inextensible: the section keeps its length L/n_sections whatever the mean airbag
    length; that common mode is ignored here (see :func:`section_common_mode`). Lengths outside the
    stroke are accepted (the model can evaluate them; the hardware cannot apply them).

    Args:
        robot: the robot (length, n_sections).
        lengths: (B, n_sections, 3) or (B, 3·n_sections) airbag lengths, mm.
        n_elements: n, a multiple of robot.n_sections.
        geometry: the airbag layout.

    Returns:
        (B, n, 3) rest curvature, 1/mm, body frame.

    Raises:
        ValueError: bad shape, NaN, n not a multiple of n_sections, or a section bent by more than
            π per element (no rod element can turn that far).

    Example:
        >>> import torchcont as tc
        >>> robot = tc.Robot.paper()
        >>> w0 = rest_curvature(robot, torch.full((1, 10, 3), 67.5, dtype=torch.float64), n_elements=20)
        >>> w0.shape, float(w0.abs().max()) < 1e-15
        (torch.Size([1, 20, 3]), True)
    """
    x = _check_lengths(lengths, robot)
    if isinstance(n_elements, bool) or not isinstance(n_elements, int) or n_elements < 1:
        raise ValueError(f"n_elements must be a positive int, got {n_elements!r}")
    b = _elements_per_section(n_elements, robot)
    lr = robot.length / n_elements
    theta = bending_from_lengths(x, geometry) / b  # (B, S, 3) per element
    angle = theta.norm(dim=-1, keepdim=True)
    if (angle > math.pi + 1e-9).any():
        raise ValueError(
            f"lengths bend a section by more than π per element ({float(angle.max()):.2f} rad); use more elements"
        )
    scale = torch.where(angle > 1e-12, torch.sin(0.5 * angle) / (0.5 * angle).clamp_min(1e-300), torch.ones_like(angle))
    omega0 = theta * scale / lr  # (2/l)·sin(θ/2)·axis
    return omega0.repeat_interleave(b, dim=1)


# ------------------------------------------------------------------------------------------------
# Model error e_m
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ModelError:
    """The round trip target → configuration → airbag lengths → forward model → tip.

    Attributes:
        targets: (B, 3) targets, mm.
        inverse: the :func:`~torchcont.solve` solution (held at the target by ``tip_force``).
        lengths: the :class:`AirbagLengths` of the inverse solution.
        forward: the :func:`~torchcont.equilibrium` solution under gravity, with the rest curvature
            of the (possibly clipped) lengths and no tip force.
        error: (B,) e_m = |forward tip − target|, mm; NaN where the lengths bend an element by
            more than π (no rest shape; the forward status is then ``Status.NOT_RUN``).
        relative_error: (B,) e_m / L.
        mode: the length mode.
    """

    targets: Tensor
    inverse: Solution
    lengths: AirbagLengths
    forward: Solution
    error: Tensor
    relative_error: Tensor
    mode: LengthMode

    def summary(self) -> str:
        """One line: median and max e_m (finite samples), feasibility and convergence counts."""
        B = len(self.error)
        finite = torch.isfinite(self.error)
        ok = int((self.inverse.converged & self.forward.converged).sum())
        head = f"mode {self.mode.value}: "
        if not finite.any():
            head += "no sample could be run (lengths beyond any rest shape)"
        else:
            e, r = self.error[finite], self.relative_error[finite]
            head += (
                f"e_m median {float(e.median()):.2f} mm ({100 * float(r.median()):.2f} % of L), "
                f"max {float(e.max()):.2f} mm"
            )
        return f"{head}; feasible {int(self.lengths.feasible.sum())}/{B}, both solves converged {ok}/{B}"


def model_error(
    robot: Robot,
    targets: Any,
    geometry: AirbagGeometry | None = None,
    mode: LengthMode | str = LengthMode.GEOMETRIC,
    n_elements: int = 20,
    clip: bool = False,
    forward_robot: Robot | None = None,
) -> ModelError:
    """The paper's model error e_m in its physical sense: where the tip goes when the airbag lengths
    of the inverse solution are applied and the tip is let go (Sect. 3.1).

    ``tc.solve`` holds the tip at the target with a tip force that the real robot does not have;
    the forward model here has gravity and the airbags' rest curvature only. The forward solve
    starts from the inverse shape (the robot is there when the tip is released), so it finds the
    equilibrium nearest to it. Statuses of both solves are in the result; nothing is hidden.

    Args:
        robot: robot of the inverse model.
        targets: (B, 3) tip targets, mm.
        geometry: airbag layout.
        mode: see :func:`airbag_lengths`.
        n_elements: n, a multiple of robot.n_sections.
        clip: clip infeasible lengths before the forward model (flagged in ``lengths``).
        forward_robot: robot of the forward model (default: ``robot``), e.g. a calibrated one.

    Returns:
        :class:`ModelError`.

    Example:
        >>> import dataclasses, torchcont as tc
        >>> stiff = dataclasses.replace(tc.Robot.paper(), bending_stiffness=1e6, torsional_stiffness=8e5)
        >>> r = model_error(stiff, [[200.0, 0.0, -900.0]], mode="gravity_compensated")
        >>> bool(r.forward.converged[0]), float(r.error[0]) < 20.0
        (True, True)
    """
    fwd_robot = forward_robot or robot
    if fwd_robot.n_sections != robot.n_sections or fwd_robot.length != robot.length:
        raise ValueError("forward_robot must have the same length and n_sections as robot")
    inv = solve(robot, targets, n_elements=n_elements)
    P = inv.positions.new_tensor(targets) if not isinstance(targets, Tensor) else targets.to(inv.positions)
    P = P.reshape(-1, 3)
    al = airbag_lengths(robot, inv, geometry, mode, clip)
    g = al.geometry
    b = _elements_per_section(n_elements, robot)
    # lengths that bend an element by more than π cannot be a rest shape: not run, e_m = NaN
    per_element = bending_from_lengths(al.lengths, g).norm(dim=-1) / b
    bad = (per_element > math.pi).any(-1)
    usable = torch.where(bad[:, None, None], torch.full_like(al.lengths, g.neutral_length), al.lengths)
    omega0 = rest_curvature(robot, usable, n_elements, g)
    fwd = equilibrium(fwd_robot, rest_curvature=omega0, n_elements=n_elements, init=inv)
    fwd.status = torch.where(bad, torch.full_like(fwd.status, int(Status.NOT_RUN)), fwd.status)
    err = (fwd.tip - P).norm(dim=-1)
    err = torch.where(bad, torch.full_like(err, math.nan), err)
    return ModelError(
        targets=P,
        inverse=inv,
        lengths=al,
        forward=fwd,
        error=err,
        relative_error=err / robot.length,
        mode=al.mode,
    )
