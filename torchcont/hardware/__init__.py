"""Hardware: the serial protocol to the STM32 lower computer, its driver and a simulated device (Sect. 3.1).

``protocol`` is pure Python; ``driver`` needs pyserial (``pip install pyserial``; in a checkout
``pip install -e ".[hardware]"``), imported only when a port is opened; ``simulator`` serves a
simulated STM32 on a TCP socket or a pty.
"""

from .driver import (
    AckRecord,
    Device,
    DeviceError,
    DeviceFault,
    DeviceReset,
    LowerComputer,
    NakError,
    NoAnswer,
    NotOwner,
    PortError,
    ResyncError,
    RunResult,
    WatchdogTripped,
    dry_run,
)
from .simulator import AirbagModel, DeviceConfig, Faults, Firmware, SimulatedDevice, plan_lengths

__all__ = [
    "AckRecord",
    "AirbagModel",
    "Device",
    "DeviceConfig",
    "DeviceError",
    "DeviceFault",
    "DeviceReset",
    "Faults",
    "Firmware",
    "LowerComputer",
    "NakError",
    "NoAnswer",
    "NotOwner",
    "PortError",
    "ResyncError",
    "RunResult",
    "SimulatedDevice",
    "WatchdogTripped",
    "dry_run",
    "plan_lengths",
]
