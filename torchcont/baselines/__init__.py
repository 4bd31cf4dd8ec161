"""Baseline models of the paper's comparison (Sect. 3): piecewise constant curvature (model 2)
and the Cosserat rod (model 3), behind the same result type as :func:`torchcont.solve`."""

from . import cosserat, pcc

__all__ = ["cosserat", "pcc"]
