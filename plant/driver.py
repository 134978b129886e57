"""Emulation of one robot's two motor drivers, speaking the robot bus frames.

Like a real driver (ODrive, VESC, CANopen drives): it applies the last
valid voltage command, saturated at the bus voltage; a command that fails
its length, CRC or rolling-counter check is refused and counted; with no
valid command for ``watchdog_timeout_ns`` it outputs zero and raises the
watchdog fault in its status frame until commands resume. Pure protocol
state: frames in and out as ``(arbitration_id, data)``, time as an argument.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocols.can_codec import (
    CanCodecError,
    CounterCheck,
    DriverFault,
    DriverState,
    DriverStatus,
    RobotCanCodec,
    RollingCounter,
    VoltageCommand,
    Wheel,
    WheelFeedback,
    wrap_int32,
)

Frame = tuple[int, bytes]

STATUS_PERIOD_S = 0.02  # driver heartbeat at 50 Hz of simulated time (well inside the 50 ms watchdog)


@dataclass(frozen=True, slots=True)
class DriverConfig:
    """Driver settings: watchdog [ns] and bus voltage [V] (its PWM limit)."""

    bus_voltage_v: float
    watchdog_timeout_ns: int = 50_000_000

    def __post_init__(self) -> None:
        if not self.bus_voltage_v > 0 or not self.watchdog_timeout_ns > 0:
            raise ValueError("bus_voltage_v and watchdog_timeout_ns must be positive")


class DriverPair:
    """The right and left motor drivers of one robot (one CAN bus)."""

    def __init__(self, codec: RobotCanCodec, config: DriverConfig) -> None:
        self._codec = codec
        self._current_sense_limit_a = codec.current_sense_limit_a
        self._config = config
        self._command = (0.0, 0.0)
        self._enabled = False
        self._last_valid_ns: int | None = None
        self._counter_check = CounterCheck()
        self._feedback_right, self._feedback_left = RollingCounter(), RollingCounter()
        self._status_right, self._status_left = RollingCounter(), RollingCounter()
        self.rejected_commands = 0
        self.watchdog_trips = 0
        self._bad_command_pending = False
        self._watchdog_active = False
        self._over_current = False
        self.over_current_trips = 0

    def receive(self, arbitration_id: int, data: bytes, now_ns: int) -> bool:
        """Take one frame from the bus; True if it was a valid voltage command."""
        if arbitration_id != self._codec.ids.motor_voltage_cmd:
            return False  # another node's frame (feedback, status, SYNC): not for the drivers
        try:
            message = self._codec.decode(arbitration_id, data)
        except CanCodecError:
            self._refuse()
            return False
        assert isinstance(message, VoltageCommand)
        if not self._counter_check.check(message.counter):
            self._refuse()
            return False
        self._command = (message.right_v, message.left_v)
        self._enabled = message.enable
        self._last_valid_ns = now_ns
        return True

    def _refuse(self) -> None:
        self.rejected_commands = min(self.rejected_commands + 1, 0xFFFF)
        self._bad_command_pending = True

    def set_over_current(self, active: bool) -> None:
        """An over-current fault (injected: ``runtime.faults``): while active the drivers are off (zero
        volts) and say so in their status (fault bit, state fault); it clears when the cause does."""
        if active and not self._over_current:
            self.over_current_trips += 1
        self._over_current = active

    def watchdog_expired(self, now_ns: int) -> bool:
        return self._last_valid_ns is None or now_ns - self._last_valid_ns > self._config.watchdog_timeout_ns

    def output(self, now_ns: int) -> tuple[float, float]:
        """Voltages [V] the drivers apply now: the command saturated, or zero."""
        expired = self.watchdog_expired(now_ns)
        if expired and self._last_valid_ns is not None and not self._watchdog_active:
            self.watchdog_trips += 1
        self._watchdog_active = expired and self._last_valid_ns is not None
        if expired or not self._enabled or self._over_current:
            return 0.0, 0.0
        limit = self._config.bus_voltage_v
        right, left = self._command
        return max(-limit, min(limit, right)), max(-limit, min(limit, left))

    def feedback_frames(self, counts: list[int], currents_a: list[float]) -> tuple[Frame, Frame]:
        """Encoder and current frames of both wheels (counts wrap to int32 on the wire; the sensed
        currents saturate at what the frame carries, as a real driver's current sensing does)."""
        encode = self._codec.encode
        sense = self._current_sense_limit_a
        currents_a = [max(-sense, min(sense, currents_a[0])), max(-sense, min(sense, currents_a[1]))]
        return (
            encode(WheelFeedback(Wheel.RIGHT, wrap_int32(counts[0]), currents_a[0], self._feedback_right.next())),
            encode(WheelFeedback(Wheel.LEFT, wrap_int32(counts[1]), currents_a[1], self._feedback_left.next())),
        )

    def status_frames(self, now_ns: int) -> list[Frame]:
        """Heartbeat / status of both drivers; reports and clears a pending bad-command fault."""
        faults = DriverFault(0)
        if self._watchdog_active or (self._last_valid_ns is not None and self.watchdog_expired(now_ns)):
            faults |= DriverFault.WATCHDOG_TIMEOUT
        if self._bad_command_pending:
            faults |= DriverFault.BAD_COMMAND
            self._bad_command_pending = False
        if self._over_current:
            faults |= DriverFault.OVER_CURRENT
        if faults & (DriverFault.WATCHDOG_TIMEOUT | DriverFault.OVER_CURRENT):
            state = DriverState.FAULT
        elif self._enabled and self._last_valid_ns is not None:
            state = DriverState.RUNNING
        else:
            state = DriverState.IDLE
        return [self._codec.encode(DriverStatus(wheel, state, faults, self._config.bus_voltage_v,
                                                self.rejected_commands, counter.next()))
                for wheel, counter in ((Wheel.RIGHT, self._status_right), (Wheel.LEFT, self._status_left))]
