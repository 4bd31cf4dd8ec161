"""Seeded fault injection for the simulated device: lost, corrupted, split and delayed frames, resets, faults.

:class:`Faults` is read by both halves of the simulator: the link faults by
:class:`~torchcont.hardware.simulator.SimulatedDevice`, the device events (``reboot_at``,
``fault_at``) by :class:`~torchcont.hardware.firmware.Firmware`.
"""

from __future__ import annotations

import dataclasses

FAULT_CODE = 200  # the state an injected device fault reports (a firmware-specific code ≥ 0x80)


@dataclasses.dataclass(frozen=True)
class Faults:
    """Seeded fault injection on the simulated link and device.

    Probabilities are per frame. ``rx`` faults act on host → device frames, ``tx`` on replies.

    Attributes:
        seed: seed of the fault generator (same seed, same sequence of decisions).
        drop_rx, drop_tx: lose a whole frame.
        corrupt_rx, corrupt_tx: XOR one byte of the encoded frame with a random non-zero value.
        split_tx: send a reply in 2–3 pieces a few ms apart.
        delay_tx, delay_s: hold a reply (and everything after it) for ``delay_s`` wall seconds.
        reboot_at: ``(step, elapsed_ms)`` pairs: reset the device when a schedule reaches that point.
        fault_at: ``(step, elapsed_ms)`` pairs: a device fault there (valves closed, state
            :data:`FAULT_CODE`, cleared by a reset).
        mute: never answer (a device that is switched off or on another port).

    Example:
        >>> Faults.parse("drop=0.1,corrupt=0.05,reboot=3:250,seed=7")
        Faults(seed=7, drop_rx=0.1, drop_tx=0.1, corrupt_rx=0.05, corrupt_tx=0.05, split_tx=0.0, delay_tx=0.0, \
delay_s=0.1, reboot_at=((3, 250),), fault_at=(), mute=False)
    """

    seed: int = 0
    drop_rx: float = 0.0
    drop_tx: float = 0.0
    corrupt_rx: float = 0.0
    corrupt_tx: float = 0.0
    split_tx: float = 0.0
    delay_tx: float = 0.0
    delay_s: float = 0.1
    reboot_at: tuple[tuple[int, int], ...] = ()
    fault_at: tuple[tuple[int, int], ...] = ()
    mute: bool = False

    def __post_init__(self) -> None:
        for f in ("drop_rx", "drop_tx", "corrupt_rx", "corrupt_tx", "split_tx", "delay_tx"):
            v = getattr(self, f)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"fault probability {f} must be in [0, 1], got {v}")
        if self.delay_s < 0:
            raise ValueError(f"delay_s must be ≥ 0, got {self.delay_s}")

    @classmethod
    def parse(cls, spec: str) -> Faults:
        """From ``key=value`` pairs separated by commas.

        Keys: ``drop``, ``corrupt`` (both directions), ``drop_rx``, ``drop_tx``, ``corrupt_rx``,
        ``corrupt_tx``, ``split``, ``delay`` (probability), ``delay_s``, ``reboot=STEP:MS`` and
        ``fault=STEP:MS`` (repeatable), ``seed``, ``mute``.
        """
        kw: dict = {}
        events: dict[str, list[tuple[int, int]]] = {"reboot": [], "fault": []}
        for item in filter(None, (s.strip() for s in spec.split(","))):
            key, _, value = item.partition("=")
            try:
                if key in ("drop", "corrupt"):
                    kw[f"{key}_rx"] = kw[f"{key}_tx"] = float(value)
                elif key in ("drop_rx", "drop_tx", "corrupt_rx", "corrupt_tx", "delay_s"):
                    kw[key] = float(value)
                elif key in ("split", "delay"):
                    kw[f"{key}_tx"] = float(value)
                elif key in events:
                    step, _, ms = value.partition(":")
                    events[key].append((int(step), int(ms or 0)))
                elif key == "seed":
                    kw["seed"] = int(value)
                elif key == "mute":
                    kw["mute"] = value.lower() not in ("0", "false", "no")
                else:
                    raise ValueError(f"unknown fault {key!r}")
            except ValueError as exc:
                raise ValueError(f"bad fault spec {item!r}: {exc}") from None
        return cls(reboot_at=tuple(events["reboot"]), fault_at=tuple(events["fault"]), **kw)
