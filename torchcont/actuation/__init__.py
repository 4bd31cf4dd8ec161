"""Actuation: from solved configurations to airbag lengths, valve timing and schedules (Sect. 3.1)."""

from .geometry import AirbagGeometry, AirbagLengths, LengthMode, ModelError, airbag_lengths, model_error, rest_curvature
from .planning import build_schedule, schedule_for_targets
from .schedule import Pulse, Schedule, ScheduleLimits, Step
from .timing import TimingModel, calibrate

__all__ = ["Pulse", "Schedule", "ScheduleLimits", "Step"]
__all__ += ["AirbagGeometry", "AirbagLengths", "LengthMode", "ModelError", "airbag_lengths", "model_error"]
__all__ += ["rest_curvature", "TimingModel", "calibrate", "build_schedule", "schedule_for_targets"]
