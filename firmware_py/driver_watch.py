"""What a firmware does about its drivers' reported faults: hold while they report an over-current.

Pure bookkeeping (no I/O): fed the fault bits of the latest driver status
frame (``FrameStats.driver_faults``), it says when an over-current starts
and ends; the caller puts the law on hold (``FirmwareCore.set_hold``) and
tells the ground station (STATUSTEXT, SYS_STATUS). The rig's firmware and
the in-process runner use it alike, so both hold at the same tick.
"""

from __future__ import annotations

from protocols.can_codec import DriverFault


class DriverWatch:
    """Over-current reported by the drivers: ``update`` returns True when it starts, False when it ends."""

    def __init__(self) -> None:
        self.over_current = False
        self.episodes = 0  # over-currents seen

    def update(self, faults: DriverFault) -> bool | None:
        """The drivers' latest fault bits; None when nothing changed."""
        now = bool(faults & DriverFault.OVER_CURRENT)
        if now == self.over_current:
            return None
        self.over_current = now
        self.episodes += int(now)
        return now
