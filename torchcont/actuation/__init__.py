"""Actuation: from solved configurations to airbag lengths, valve timing and schedules (Sect. 3.1)."""

from .schedule import Pulse, Schedule, ScheduleLimits, Step

__all__ = ["Pulse", "Schedule", "ScheduleLimits", "Step"]
