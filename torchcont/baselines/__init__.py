"""Baseline models of the paper's comparison (Sect. 3): piecewise constant curvature (model 2)
and the Cosserat rod (model 3), behind the same result type as :func:`torchcont.solve`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ..solver.api import register_baseline, solve
from . import cosserat, pcc


def _pcc(robot: Any, targets: Any, n_elements: int, init: Any):
    return pcc.solve(robot, targets, n_elements, init=init)


def _cosserat(robot: Any, targets: Any, n_elements: int, init: Any):
    return cosserat.solve(robot, targets, n_elements, init="vc" if init is None else init)


register_baseline("pcc", _pcc)  # solve(model="pcc")
register_baseline("cosserat", _cosserat)


def compare(robot: Any, targets: Any, n_elements: int = 20, models: Sequence[str] = ("vc", "pcc", "cosserat")) -> dict:
    """All models on the same targets in one call: ``{name: Solution}``, each with its own
    ``seconds`` (wall clock of that model's solve) and per-sample status.

    Args:
        robot: a :class:`torchcont.Robot`.
        targets: (B, 3) tip targets, mm.
        n_elements: n; every model's positions are sampled at s_i = i·L/n.
        models: any of "vc", "pcc", "cosserat".

    Example:
        >>> import torchcont as tc
        >>> from torchcont.baselines import compare
        >>> out = compare(tc.Robot.paper(), [[300.0, 0.0, -800.0]], models=("vc", "pcc"))
        >>> sorted(out), bool(out["pcc"].converged.all())
        (['pcc', 'vc'], True)
    """
    return {m: solve(robot, targets, n_elements, model=m) for m in models}


__all__ = ["compare", "cosserat", "pcc"]
