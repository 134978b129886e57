"""The firmware's side of a VESC bus: status frames in, typed samples out, duty commands back.

The VESC profile's counterpart of :mod:`firmware_py.can_frames`, with the same
interface (``accept``, ``is_feedback``, ``feedback``, ``synced_sample``,
``command_frames``, ``stats``). A wheel's feedback is its VESC's tachometer (``CAN_PACKET_STATUS_5``,
6 steps per electrical revolution) and ERPM and motor current
(``CAN_PACKET_STATUS``); the command to each wheel is ``CAN_PACKET_SET_DUTY`` with
duty = voltage / input voltage (the last ``STATUS_5`` input voltage; the nominal
bus voltage until one arrives). The VESC protocol has no CRC or counter: a frame
is refused only for its length, id or range. Protocol state only; no sockets.
"""

from __future__ import annotations

import math

from firmware_py.can_frames import FrameStats
from firmware_py.firmware import WheelFeedbackSample
from protocols.can_codec import Sync, Wheel
from protocols.can_layout import CanCodecError
from protocols.vesc_codec import SetDuty, VescCanCodec, VescStatus, VescStatus4, VescStatus5

Frame = tuple[int, bytes]

_RAD_S_PER_RPM = 2.0 * math.pi / 60.0


class VescFirmwareFrames:
    """Decode both VESCs' status, encode their duty commands.

    Parameters
    ----------
    codec : VescCanCodec
    gear_ratio : float
        Motor turns per wheel turn.
    pole_pairs : int
        The motor's pole pairs (ERPM = motor rpm x pole pairs).
    nominal_bus_voltage_v : float
        Input voltage [V] assumed until a STATUS_5 reports one.
    max_duty : float
        The VESCs' duty limit; commands are held within it.
    """


    def __init__(self, codec: VescCanCodec, gear_ratio: float, pole_pairs: int,
                 nominal_bus_voltage_v: float, max_duty: float) -> None:
        self._codec = codec
        ids = codec.ids
        self._commands = ids.commands
        self._rad_s_per_erpm = _RAD_S_PER_RPM / (gear_ratio * pole_pairs)
        self._max_duty = max_duty
        self._v_in = nominal_bus_voltage_v
        self._status: list[VescStatus | None] = [None, None]
        self._status_5: list[VescStatus5 | None] = [None, None]
        self.status_4: list[VescStatus4 | None] = [None, None]
        self.stats = FrameStats()
        self.synced_sample: tuple[int, WheelFeedbackSample | None] | None = None  # (tick, feedback) at SYNC

    @staticmethod
    def is_feedback(message: object) -> bool:
        """Whether a message ``accept`` returned carries a wheel's feedback."""
        return isinstance(message, (VescStatus, VescStatus5))

    def accept(self, arbitration_id: int, data: bytes) -> object | None:
        """Take one received frame; returns the decoded message, or None if refused."""
        if arbitration_id in self._commands:
            return None  # our own command echoed by a medium: not feedback
        try:
            message = self._codec.decode(arbitration_id, data)
        except CanCodecError:
            self.stats.bad_frames += 1
            return None
        if isinstance(message, VescStatus):
            self._status[0 if message.wheel is Wheel.RIGHT else 1] = message
        elif isinstance(message, VescStatus5):
            self._status_5[0 if message.wheel is Wheel.RIGHT else 1] = message
            if message.input_voltage_v > 0.0:
                self._v_in = message.input_voltage_v
            self.stats.bus_voltage_v = message.input_voltage_v
        elif isinstance(message, VescStatus4):
            self.status_4[0 if message.wheel is Wheel.RIGHT else 1] = message
            self.stats.status_frames += 1
        elif isinstance(message, Sync):
            # The plant sends a tick's status before its SYNC: snapshot them together.
            self.synced_sample = (message.tick, self.feedback())
        self.stats.accepted += 1
        return message

    def feedback(self) -> WheelFeedbackSample | None:
        """Both wheels' latest tachometer, current and speed, or None until each has arrived."""
        right, left = self._status
        right_5, left_5 = self._status_5
        if right is None or left is None or right_5 is None or left_5 is None:
            return None
        scale = self._rad_s_per_erpm
        return WheelFeedbackSample(right_5.tachometer, left_5.tachometer, right.current_a, left.current_a,
                                   right.erpm * scale, left.erpm * scale)

    def command_frames(self, right_v: float, left_v: float, enable: bool = True) -> list[Frame]:
        """This period's SET_DUTY to each VESC: duty = voltage / input voltage within the duty
        limit (zero when disabled)."""
        limit, v_in = self._max_duty, self._v_in
        right = max(-limit, min(limit, right_v / v_in)) if enable else 0.0
        left = max(-limit, min(limit, left_v / v_in)) if enable else 0.0
        encode = self._codec.encode
        return [encode(SetDuty(Wheel.RIGHT, right)), encode(SetDuty(Wheel.LEFT, left))]
