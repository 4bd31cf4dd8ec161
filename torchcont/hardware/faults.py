"""Seeded fault injection for the simulated device: lost, corrupted, split, delayed and duplicated frames,
bursts, stalls, resets, faults.

:class:`Faults` is read by both halves of the simulator: the link faults by
:class:`~torchcont.hardware.simulator.SimulatedDevice`, the device events (``reboot_at``,
``fault_at``, ``reboot_on``) by :class:`~torchcont.hardware.firmware.Firmware`.
"""

from __future__ import annotations

import dataclasses

from .codes import MsgType

FAULT_CODE = 200  # the state an injected device fault reports (a firmware-specific code ≥ 0x80)
# what a window does to every frame inside it; crc_rx spares the header, so the device answers NAK BAD_CRC
WINDOW_KINDS = ("drop_rx", "drop_tx", "corrupt_rx", "corrupt_tx", "crc_rx", "stall")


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
        dup_rx, dup_s: deliver a host frame a second time ``dup_s`` wall seconds later, after the
            frames that follow it (a link that duplicates and reorders).
        windows: ``(kind, start_s, end_s)`` triples, wall seconds since the simulator started: inside
            one, every frame meets ``kind``: ``drop_rx``/``drop_tx`` (lost), ``corrupt_rx``/``corrupt_tx``
            (a random byte hit), ``crc_rx`` (the CRC hit, the header spared: the device answers NAK
            BAD_CRC), ``stall`` (replies held until the window ends, then delivered).
        reboot_on: request type names (``"CONFIG"``): the device resets as the first such request
            arrives, before acting on it (each entry once).
        reboot_at: ``(step, elapsed_ms)`` pairs: reset the device when a schedule reaches that point.
        fault_at: ``(step, elapsed_ms)`` pairs: a device fault there (valves closed, state
            :data:`FAULT_CODE`, cleared by a reset).
        mute: never answer (a device that is switched off or on another port).

    Example:
        >>> Faults.parse("drop=0.1,corrupt=0.05,reboot=3:250,seed=7")
        Faults(seed=7, drop_rx=0.1, drop_tx=0.1, corrupt_rx=0.05, corrupt_tx=0.05, split_tx=0.0, delay_tx=0.0, \
delay_s=0.1, dup_rx=0.0, dup_s=0.2, windows=(), reboot_at=((3, 250),), reboot_on=(), fault_at=(), mute=False)
        >>> Faults.parse("window=crc_rx:0.5:1.0,dup=0.2,reboot_on=CONFIG").windows
        (('crc_rx', 0.5, 1.0),)
    """

    seed: int = 0
    drop_rx: float = 0.0
    drop_tx: float = 0.0
    corrupt_rx: float = 0.0
    corrupt_tx: float = 0.0
    split_tx: float = 0.0
    delay_tx: float = 0.0
    delay_s: float = 0.1
    dup_rx: float = 0.0
    dup_s: float = 0.2
    windows: tuple[tuple[str, float, float], ...] = ()
    reboot_at: tuple[tuple[int, int], ...] = ()
    reboot_on: tuple[str, ...] = ()
    fault_at: tuple[tuple[int, int], ...] = ()
    mute: bool = False

    def __post_init__(self) -> None:
        for f in ("drop_rx", "drop_tx", "corrupt_rx", "corrupt_tx", "split_tx", "delay_tx", "dup_rx"):
            v = getattr(self, f)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"fault probability {f} must be in [0, 1], got {v}")
        for f in ("delay_s", "dup_s"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"{f} must be ≥ 0, got {getattr(self, f)}")
        for w in self.windows:
            if len(w) != 3 or w[0] not in WINDOW_KINDS or not 0 <= w[1] <= w[2]:
                raise ValueError(
                    f"a fault window must be (kind, start_s, end_s) with kind in {WINDOW_KINDS} "
                    f"and 0 ≤ start_s ≤ end_s, got {w!r}"
                )
        for name in self.reboot_on:
            if name not in MsgType.__members__ or MsgType[name] >= 0x80:
                raise ValueError(f"reboot_on takes request type names (CONFIG, EXECUTE, ...), got {name!r}")

    def in_window(self, kind: str, t: float) -> bool:
        """Whether a ``kind`` window covers ``t`` (wall seconds since the simulator started)."""
        return any(k == kind and a <= t < b for k, a, b in self.windows)

    def window_end(self, kind: str, t: float) -> float | None:
        """The end of the ``kind`` window that covers ``t`` (None if none does), seconds since the start."""
        ends = [b for k, a, b in self.windows if k == kind and a <= t < b]
        return max(ends) if ends else None

    @classmethod
    def parse(cls, spec: str) -> Faults:
        """From ``key=value`` pairs separated by commas.

        Keys: ``drop``, ``corrupt`` (both directions), ``drop_rx``, ``drop_tx``, ``corrupt_rx``,
        ``corrupt_tx``, ``split``, ``delay``, ``dup`` (probability), ``delay_s``, ``dup_s``,
        ``reboot=STEP:MS`` and ``fault=STEP:MS``, ``window=KIND:START_S:END_S`` and ``reboot_on=TYPE``
        (repeatable), ``seed``, ``mute``.
        """
        kw: dict = {}
        events: dict[str, list[tuple[int, int]]] = {"reboot": [], "fault": []}
        windows: list[tuple[str, float, float]] = []
        reboot_on: list[str] = []
        for item in filter(None, (s.strip() for s in spec.split(","))):
            key, _, value = item.partition("=")
            try:
                if key in ("drop", "corrupt"):
                    kw[f"{key}_rx"] = kw[f"{key}_tx"] = float(value)
                elif key in ("drop_rx", "drop_tx", "corrupt_rx", "corrupt_tx", "delay_s", "dup_s"):
                    kw[key] = float(value)
                elif key in ("split", "delay"):
                    kw[f"{key}_tx"] = float(value)
                elif key == "dup":
                    kw["dup_rx"] = float(value)
                elif key == "window":
                    kind, start, end = value.split(":")
                    windows.append((kind, float(start), float(end)))
                elif key == "reboot_on":
                    reboot_on.append(value.upper())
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
        try:
            return cls(
                reboot_at=tuple(events["reboot"]),
                fault_at=tuple(events["fault"]),
                windows=tuple(windows),
                reboot_on=tuple(reboot_on),
                **kw,
            )
        except ValueError as exc:
            raise ValueError(f"bad fault spec {spec!r}: {exc}") from None
