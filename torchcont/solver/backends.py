"""The loops a solve runs, chosen once per call by the entry point: torch (any device) or compiled (CPU)."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import torch
from torch import Tensor

from ..compiled import bridge
from ..model import rod
from . import active_set, banded, contact, descent, lm
from .residuals import RodProblem, State

BACKENDS = ("auto", "torch", "compiled")


@dataclasses.dataclass(frozen=True)
class Backend:
    """The LM loop, the contact loop and the saddle check's positive-definiteness test of one backend.

    Attributes:
        name: "torch" or "compiled".
        levenberg_marquardt: as :func:`torchcont.solver.lm.levenberg_marquardt`.
        solve_contact: as :func:`torchcont.solver.active_set.solve_contact` (Table 2's loop or the active-set finish).
        positive_definite: (problem, state) → (B,) bool, the problem's (symmetric) Jacobian is positive definite.
        positions: as :func:`torchcont.model.rod.positions` (the answer's node positions).
        jacobian: (problem, state) → the banded Jacobian of a problem without contacts at ``state``
            (implicit gradients, :mod:`torchcont.solver.implicit`).
        adjoint: (J, g (B, N)) → (λ (B, N) with Jᵀλ = g, ok (B,) bool) for a J from ``jacobian``;
            λ = 0 where ok is False (a singular J).
        penalty_descent: (problem, q, cyl, shifted=False) → :class:`~torchcont.solver.descent.Descent`, as
            :func:`torchcont.solver.descent.penalty_descent` (the forward energy descent in contact).
        inverse_descent: (problem, q, cyl, multiplier, shifted=False) → Descent, as
            :func:`torchcont.solver.descent.inverse_descent` (the tip held at the target).
    """

    name: str
    levenberg_marquardt: Callable[..., lm.LMResult]
    solve_contact: Callable[..., contact.ContactResult]
    positive_definite: Callable[[RodProblem, State], Tensor]
    positions: Callable[[Tensor, float, Tensor], Tensor]
    jacobian: Callable[[RodProblem, State], banded.BandedJacobian]
    adjoint: Callable[[banded.BandedJacobian, Tensor], tuple[Tensor, Tensor]]
    penalty_descent: Callable[..., descent.Descent]
    inverse_descent: Callable[..., descent.Descent]


def _positive_definite(problem: RodProblem, state: State) -> Tensor:
    _, _, J = problem.evaluate(state)
    _, failed = banded.block_tridiagonal_solve(J.Jd, J.Ju, J.Jd.new_zeros(*J.Jd.shape[:3], 1), require_pd=True)
    return ~failed


def _torch_jacobian(problem: RodProblem, state: State) -> banded.BandedJacobian:
    return problem.evaluate(state)[2]


def dense_adjoint(J: banded.BandedJacobian | Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
    """(λ, ok) with Jᵀλ = g by a pivoted dense LU of J (B, N, N) or of a banded J."""
    A = banded.to_dense(J) if isinstance(J, banded.BandedJacobian) else J
    lam, info = banded.solve_ex(A.mT, g.to(A.dtype)[..., None])
    lam = lam[..., 0].to(g.dtype)
    ok = (info == 0) & torch.isfinite(lam).all(-1)
    return torch.where(ok[:, None], lam, torch.zeros_like(lam)), ok


def _compiled_adjoint(J: banded.BandedJacobian, g: Tensor) -> tuple[Tensor, Tensor]:
    """The O(n) symmetric solve of the kernels; a sample it fails on gets the pivoted dense solve."""
    lam, ok = bridge.symmetric_adjoint(J, g)
    if not bool(ok.all()):
        bad = (~ok).nonzero().squeeze(1)
        lam[bad], ok[bad] = dense_adjoint(J.index(bad), g[bad])
    return lam, ok


def _contact(table2: Callable[..., contact.ContactResult], finish: Callable[..., contact.ContactResult]):
    """The contact solve of ``ContactConfig.method`` on one backend's loop and finish."""
    return functools.partial(active_set.solve_contact, table2=table2, finish=finish)


TORCH = Backend(
    "torch", lm.levenberg_marquardt, _contact(contact.solve_contact, active_set.finish), _positive_definite,
    rod.positions, _torch_jacobian, dense_adjoint, descent.penalty_descent, descent.inverse_descent,
)  # fmt: skip
COMPILED = Backend(
    "compiled", bridge.levenberg_marquardt, _contact(bridge.solve_contact, bridge.finish_contact),
    bridge.positive_definite, bridge.positions, bridge.jacobian, _compiled_adjoint, bridge.penalty_descent,
    bridge.inverse_descent,
)  # fmt: skip


def select(
    name: str, device: torch.device, dtype: torch.dtype, formulation: str, n: int, tip_moment: Tensor | None = None
) -> Backend:
    """The backend of one solve: ``name`` "torch", "compiled", or "auto" (compiled where it covers
    the solve, :func:`torchcont.compiled.bridge.covers`: on the CPU; torch otherwise).

    Raises:
        ValueError: an unknown name, or "compiled" for a solve it does not cover.
    """
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    covered = bridge.covers(device, dtype, formulation, n, tip_moment)
    if name == "compiled" and not covered:
        raise ValueError(
            "backend='compiled' runs on the CPU, n_elements ≥ 2, the kkt formulation and the forward model "
            f"without a tip moment; got device {device.type}, n_elements={n}, formulation {formulation!r}"
            + (", a tip moment" if tip_moment is not None and bool(tip_moment.any()) else "")
        )
    return COMPILED if name == "compiled" or (name == "auto" and covered) else TORCH
