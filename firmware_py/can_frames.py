"""The firmware's side of its CAN bus: frames in, typed samples out, and back.

Protocol state only (rolling counters, validity checks, counts of refused
frames); no sockets. The firmware process feeds it frames from python-can,
the in-process runner straight from the driver emulation.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.firmware import WheelFeedbackSample
from protocols.can_codec import (
    CanCodecError,
    CounterCheck,
    DriverFault,
    DriverStatus,
    RobotCanCodec,
    RollingCounter,
    Sync,
    VoltageCommand,
    Wheel,
    WheelFeedback,
)

Frame = tuple[int, bytes]


@dataclass
class FrameStats:
    """Counts of what the firmware received and refused."""

    accepted: int = 0
    bad_frames: int = 0  # wrong length, CRC or unknown id
    out_of_sequence: int = 0  # rolling counter not the successor
    driver_faults: DriverFault = DriverFault(0)
    bus_voltage_v: float | None = None  # as the drivers last reported it
    status_frames: int = 0


class FirmwareFrames:
    """Decode driver feedback, encode voltage commands with a rolling counter."""


    def __init__(self, codec: RobotCanCodec) -> None:
        self._codec = codec
        self._ids = codec.ids
        self._counter = RollingCounter()
        self._check_right, self._check_left = CounterCheck(), CounterCheck()
        self._right: WheelFeedback | None = None
        self._left: WheelFeedback | None = None
        self.stats = FrameStats()
        self.synced_sample: tuple[int, WheelFeedbackSample | None] | None = None  # (tick, feedback) at SYNC

    @staticmethod
    def is_feedback(message: object) -> bool:
        """Whether a message ``accept`` returned carries a wheel's feedback."""
        return isinstance(message, WheelFeedback)

    def accept(self, arbitration_id: int, data: bytes) -> object | None:
        """Take one received frame; returns the decoded message, or None if refused."""
        if arbitration_id == self._ids.motor_voltage_cmd:
            return None  # our own command echoed by a medium: not feedback
        try:
            message = self._codec.decode(arbitration_id, data)
        except CanCodecError:
            self.stats.bad_frames += 1
            return None
        if isinstance(message, WheelFeedback):
            right = message.wheel is Wheel.RIGHT
            if not (self._check_right if right else self._check_left).check(message.counter):
                self.stats.out_of_sequence += 1
            # A frame out of sequence still carries the newest measurement: use it.
            if right:
                self._right = message
            else:
                self._left = message
        elif isinstance(message, DriverStatus):
            self.stats.status_frames += 1
            self.stats.driver_faults = message.faults
            self.stats.bus_voltage_v = message.bus_voltage_v
        elif isinstance(message, Sync):
            # The plant sends a tick's feedback before its SYNC: snapshot them together.
            self.synced_sample = (message.tick, self.feedback())
        self.stats.accepted += 1
        return message

    def feedback(self) -> WheelFeedbackSample | None:
        """The latest feedback of both wheels, or None until both have arrived."""
        right, left = self._right, self._left
        if right is None or left is None:
            return None
        return WheelFeedbackSample(right.encoder_counts, left.encoder_counts, right.current_a, left.current_a)

    def voltage_frame(self, right_v: float, left_v: float, enable: bool = True) -> Frame:
        """The voltage command frame for this tick (voltages already within the bus limit)."""
        return self._codec.encode(VoltageCommand(right_v, left_v, self._counter.next(), enable))

    def command_frames(self, right_v: float, left_v: float, enable: bool = True) -> list[Frame]:
        """This period's command frames (one: the voltage command of both wheels)."""
        return [self.voltage_frame(right_v, left_v, enable)]
