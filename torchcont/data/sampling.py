"""Targets over the reachable workspace of a robot, and how well a set of targets covers it.

For the kkt inverse model (seed note 3) every point with |P − base| < L is reachable: an
inextensible backbone of length L clamped at the base can put its tip anywhere strictly inside the
ball of radius L (the solver marks |P − base| > L as ``INFEASIBLE``). The workspace is therefore the
whole ball, including the points above a hanging robot's base, not a neighbourhood of the rest
pose. Targets are drawn uniformly by volume in the ball of radius (1 − margin)·L: the last few per
cent of the radius are nearly taut shapes (|P| → L) where LM needs many iterations and, above the
base, often stalls (measured: failures of the default start concentrate at |P| > 0.96 L, z > 0).

Every chunk of a dataset draws its targets from its own generator, seeded by (seed, chunk index)
through :class:`numpy.random.SeedSequence`, so that any chunk can be regenerated on its own, in any
order, by any process (resume, ``--shard i/N``, torchrun ranks) with the same bytes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import Tensor

from ..model.robot import Robot


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """How targets are drawn.

    Attributes:
        kind: "ball": uniform by volume in the ball |P − base| ≤ (1 − margin)·L (the only kind
            so far; obstacle parameters will be drawn by a later kind or an extra field).
        margin: share of L left out at the rim, in [0, 1).
        min_radius: share of L left out around the base, in [0, 1 − margin).
    """

    kind: str = "ball"
    margin: float = 0.05
    min_radius: float = 0.0

    def __post_init__(self) -> None:
        if self.kind != "ball":
            raise ValueError(f"SamplingConfig.kind must be 'ball', got {self.kind!r}")
        if not (0.0 <= self.margin < 1.0):
            raise ValueError(f"SamplingConfig.margin must be in [0, 1), got {self.margin!r}")
        if not (0.0 <= self.min_radius < 1.0 - self.margin):
            raise ValueError(
                f"SamplingConfig.min_radius must be in [0, 1 - margin) = [0, {1 - self.margin}), "
                f"got {self.min_radius!r}"
            )

    @property
    def radii(self) -> tuple[float, float]:
        """(r_min, r_max) as shares of L."""
        return self.min_radius, 1.0 - self.margin


def chunk_generator(seed: int, chunk: int, stream: int = 0) -> torch.Generator:
    """A CPU generator for chunk ``chunk`` of a dataset with seed ``seed``.

    The state depends only on (seed, chunk, stream), never on what was drawn before. Stream 0 draws
    the targets (the free-space datasets' only stream, seeded by (seed, chunk) as before); stream 1
    draws the obstacles of the chunk, stream 2 the fixed obstacle scenes.

    Example:
        >>> a = torch.rand(2, generator=chunk_generator(0, 3))
        >>> bool((a == torch.rand(2, generator=chunk_generator(0, 3))).all())
        True
    """
    if seed < 0 or chunk < 0 or stream < 0:
        raise ValueError(f"seed, chunk and stream must be ≥ 0, got seed={seed}, chunk={chunk}, stream={stream}")
    entropy = [int(seed), int(chunk)] if stream == 0 else [int(seed), int(chunk), int(stream)]
    state = np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint64)[0]
    return torch.Generator().manual_seed(int(state) & ((1 << 63) - 1))


def sample_targets(
    robot: Robot, count: int, generator: torch.Generator, config: SamplingConfig | None = None
) -> Tensor:
    """Targets uniform by volume in the shell r_min·L ≤ |P − base| ≤ r_max·L.

    Args:
        robot: robot (its length and base position).
        count: number of targets.
        generator: CPU generator (e.g. :func:`chunk_generator`).
        config: :class:`SamplingConfig`; the default when None.

    Returns:
        (count, 3) float64 targets, mm, world frame.

    Example:
        >>> import torchcont as tc
        >>> P = sample_targets(tc.Robot.paper(), 1000, chunk_generator(0, 0))
        >>> P.shape, bool((P.norm(dim=1) <= 950.0).all())
        (torch.Size([1000, 3]), True)
    """
    config = config or SamplingConfig()
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise ValueError(f"count must be an integer ≥ 0, got {count!r}")
    d = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-300)
    u = torch.rand(count, 1, generator=generator, dtype=torch.float64)
    lo, hi = config.radii
    r = (lo**3 + (hi**3 - lo**3) * u) ** (1.0 / 3.0)  # inverse CDF of r² dr on [lo, hi]
    base = torch.tensor(robot.base_position, dtype=torch.float64)
    return base + d * r * robot.length


@dataclasses.dataclass
class Coverage:
    """How a set of targets covers the sampled ball, and where the failures are.

    Radial bins are shells of equal width in r/L over [0, 1]; polar bins are equal widths of
    cos θ = (P − base)·(−g)/|P − base| (θ from straight up, so equal expected counts for a uniform
    ball); azimuth bins are equal angles about the gravity axis.

    Attributes:
        total: number of targets attempted.
        failed: number that did not converge.
        radial_edges: (R+1,) bin edges, share of L.
        radial_counts: (R,) attempted targets per shell.
        radial_failed: (R,) failures per shell.
        radial_expected: (R,) expected counts for a uniform ball of radius r_max.
        polar_counts, polar_failed: (A,) per bin of cos θ from −1 (below) to 1 (above).
        azimuth_counts: (A,) per azimuth bin.
    """

    total: int
    failed: int
    radial_edges: list[float]
    radial_counts: list[int]
    radial_failed: list[int]
    radial_expected: list[float]
    polar_counts: list[int]
    polar_failed: list[int]
    azimuth_counts: list[int]

    @property
    def failed_share(self) -> float:
        return self.failed / self.total if self.total else 0.0

    def max_deviation(self) -> float:
        """Largest |count − expected|/expected over radial bins expecting ≥ 100 targets (0 if none);
        smaller bins are left out because their sampling noise alone exceeds 10 %."""
        devs = [abs(c - e) / e for c, e in zip(self.radial_counts, self.radial_expected, strict=True) if e >= 100]
        return max(devs, default=0.0)

    def text(self) -> str:
        """A short multi-line table for the terminal."""

        def row(vals):
            return " ".join(f"{v:6d}" for v in vals)

        lines = [
            f"targets {self.total}, failed {self.failed} ({100 * self.failed_share:.2f}%)",
            "r/L    " + " ".join(f"{e:6.2f}" for e in self.radial_edges[1:]),
            "count  " + row(self.radial_counts),
            "failed " + row(self.radial_failed),
            "cos θ (−1 below … +1 above): count " + row(self.polar_counts),
            "                             failed " + row(self.polar_failed),
            "azimuth count " + row(self.azimuth_counts),
        ]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["failed_share"] = self.failed_share
        return d

    @staticmethod
    def merge(parts: list[Coverage]) -> Coverage:
        """Sum of coverages computed with the same bins."""
        if not parts:
            raise ValueError("need at least one Coverage to merge")

        def add(name):
            return [sum(v) for v in zip(*(getattr(p, name) for p in parts), strict=True)]

        return Coverage(
            total=sum(p.total for p in parts),
            failed=sum(p.failed for p in parts),
            radial_edges=parts[0].radial_edges,
            radial_counts=add("radial_counts"),
            radial_failed=add("radial_failed"),
            radial_expected=add("radial_expected"),
            polar_counts=add("polar_counts"),
            polar_failed=add("polar_failed"),
            azimuth_counts=add("azimuth_counts"),
        )


def coverage(
    robot: Robot,
    targets: Tensor,
    failed: Tensor | None = None,
    config: SamplingConfig | None = None,
    radial_bins: int = 10,
    angular_bins: int = 8,
) -> Coverage:
    """Histograms of ``targets`` over the workspace ball, and of the failed ones.

    Args:
        robot: robot (length, base, gravity).
        targets: (B, 3) targets, mm.
        failed: (B,) bool, True where the solve failed; none failed when None.
        config: sampling config that drew the targets (for the expected radial counts).
        radial_bins, angular_bins: numbers of bins.

    Returns:
        :class:`Coverage`.

    Example:
        >>> import torchcont as tc
        >>> robot = tc.Robot.paper()
        >>> c = coverage(robot, sample_targets(robot, 20000, chunk_generator(1, 0)))
        >>> c.max_deviation() < 0.1
        True
    """
    config = config or SamplingConfig()
    if targets.dim() != 2 or targets.shape[1] != 3:
        raise ValueError(f"targets must have shape (B, 3), got {tuple(targets.shape)}")
    B = targets.shape[0]
    if failed is None:
        failed = torch.zeros(B, dtype=torch.bool)
    if failed.shape != (B,):
        raise ValueError(f"failed must have shape ({B},), got {tuple(failed.shape)}")
    P = targets.detach().to("cpu", torch.float64)
    failed = failed.detach().to("cpu", torch.bool)
    base = torch.tensor(robot.base_position, dtype=torch.float64)
    up = -torch.tensor(robot.gravity, dtype=torch.float64)
    v = P - base
    r = v.norm(dim=1) / robot.length
    cos = (v @ up) / v.norm(dim=1).clamp_min(1e-300)
    # an orthonormal horizontal pair (e1, e2) for the azimuth
    seed = torch.eye(3, dtype=torch.float64)[up.abs().argmin()]
    e1 = seed - (seed @ up) * up
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(up, e1)
    az = torch.atan2(v @ e2, v @ e1)

    def hist(x, lo, hi, bins, mask=None):
        x = x if mask is None else x[mask]
        idx = ((x - lo) / (hi - lo) * bins).floor().clamp(0, bins - 1).long()
        return torch.bincount(idx, minlength=bins).tolist()

    edges = [k / radial_bins for k in range(radial_bins + 1)]
    lo, hi = config.radii
    expected = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        a, b = max(a, lo), min(b, hi)
        share = max(0.0, b**3 - a**3) / (hi**3 - lo**3)
        expected.append(B * share)
    return Coverage(
        total=B,
        failed=int(failed.sum()),
        radial_edges=edges,
        radial_counts=hist(r, 0.0, 1.0, radial_bins),
        radial_failed=hist(r, 0.0, 1.0, radial_bins, failed),
        radial_expected=expected,
        polar_counts=hist(cos, -1.0, 1.0, angular_bins),
        polar_failed=hist(cos, -1.0, 1.0, angular_bins, failed),
        azimuth_counts=hist(az, -math.pi, math.pi, angular_bins),
    )
