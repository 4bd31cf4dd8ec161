"""The result of :func:`torchcont.solve` and :func:`torchcont.equilibrium`, in mm and N."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor

from .status import Status


@dataclasses.dataclass
class Solution:
    """Result of :func:`solve` or :func:`equilibrium`; every tensor keeps the batch dimension B.

    Attributes:
        positions: (B, n+1, 3) node positions r_0..r_n, mm, world frame.
        quaternions: (B, n+1, 4) node orientations (unit, scalar first); q_0 is the base.
        tip_force: (B, 3) external force on the tip, N, world frame. For :func:`solve` (kkt) it is
            the force that holds the tip at the target (−μ, seed note 3); for :func:`equilibrium`
            the given force. The ``paper`` formulation has no tip force: zeros.
        contact_forces: (B, n+1, 3) contact force per node, N, world frame (zero without obstacles).
            A contact inside a segment shares its force with the segment's end nodes.
        status: (B,) int64, values of :class:`Status`.
        iterations: (B,) LM iterations.
        residual: (B,) ∞-norm of the scaled residual at the end (non-dimensional: forces in
            units of EI/L² + wL, lengths in L).
        tip_error: (B,) |r_n − P_des|, mm (the paper's model error e_m); zeros for equilibrium.
        curvature: (B, n, 3) body-frame curvature per element, 1/mm (ω_x, ω_y bending, ω_z torsion).
        formulation: "kkt", "paper" or "forward".
        seconds: wall-clock time of the solve.
        contacts: (B, n+1, K) bool: node j carries contact force from obstacle k (K = 0 without
            obstacles).
        penetration: (B,) largest depth of any node or segment inside an (inflated) obstacle, mm.
        outer_iterations: (B,) outer iterations of the contact solve (Table 2's loop, plus the
            active-set finish's solves where it ran; so it can exceed ``max_outer``); 0 without contact.
        contact_multipliers: (B, K, 2n) augmented-Lagrangian multiplier of every contact
            candidate (nodes 1..n, then the interior points of segments 0..n−1), N. A Solution
            passed as ``init=`` hands them on, so that a nearby solve starts in contact.
    """

    positions: Tensor
    quaternions: Tensor
    tip_force: Tensor
    contact_forces: Tensor
    status: Tensor
    iterations: Tensor
    residual: Tensor
    tip_error: Tensor
    curvature: Tensor
    formulation: str
    seconds: float
    contacts: Tensor
    penetration: Tensor
    outer_iterations: Tensor
    contact_multipliers: Tensor

    @property
    def converged(self) -> Tensor:
        """(B,) bool."""
        return self.status == int(Status.CONVERGED)

    @property
    def tip(self) -> Tensor:
        """(B, 3) tip position r_n, mm."""
        return self.positions[:, -1]

    def __len__(self) -> int:
        return self.positions.shape[0]

    def index(self, idx) -> Solution:
        """The samples ``idx`` (a slice, index tensor or bool mask) as a new Solution."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, v in kw.items():
            if isinstance(v, Tensor):
                kw[name] = v[idx]
        return Solution(**kw)

    @staticmethod
    def cat(parts: Sequence[Solution]) -> Solution:
        """Concatenate solutions along the batch dimension (seconds add up)."""
        kw = {}
        for f in dataclasses.fields(Solution):
            vals = [getattr(p, f.name) for p in parts]
            if isinstance(vals[0], Tensor):
                kw[f.name] = torch.cat(vals, dim=0)
            elif f.name == "seconds":
                kw[f.name] = float(sum(vals))
            else:
                kw[f.name] = vals[0]
        return Solution(**kw)
