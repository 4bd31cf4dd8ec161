"""Hardware: the serial protocol to the STM32 lower computer, its driver and a simulated device (Sect. 3.1).

``protocol`` is pure Python; ``driver`` needs pyserial (``pip install "torchcont[hardware]"``), imported
only when a port is opened; ``simulator`` serves a simulated STM32 on a TCP socket or a pty.
"""

from .driver import (
    AckRecord,
    Device,
    DeviceError,
    DeviceReset,
    LowerComputer,
    NakError,
    NoAnswer,
    PortError,
    ResyncError,
    RunResult,
    dry_run,
)
from .simulator import AirbagModel, DeviceConfig, Faults, Firmware, SimulatedDevice, plan_lengths

__all__ = [
    "AckRecord",
    "AirbagModel",
    "Device",
    "DeviceConfig",
    "DeviceError",
    "DeviceReset",
    "Faults",
    "Firmware",
    "LowerComputer",
    "NakError",
    "NoAnswer",
    "PortError",
    "ResyncError",
    "RunResult",
    "SimulatedDevice",
    "dry_run",
    "plan_lengths",
]
