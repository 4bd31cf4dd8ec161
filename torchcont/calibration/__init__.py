"""Calibration of the model to measured poses of a robot (issue #26, docs/calibration.md)."""

from .fitting import DEFAULT_FIT, LOSSES, PARAMETERS, FitResult, fit, tip_errors
from .format import Measurements, load_measurements

__all__ = ["DEFAULT_FIT", "LOSSES", "PARAMETERS", "FitResult", "Measurements", "fit", "load_measurements", "tip_errors"]
