"""Emulation of one robot's two VESC motor controllers, speaking the VESC CAN protocol.

What each emulated VESC does, after the VESC firmware (github.com/vedderb/bldc):

- ``CAN_PACKET_SET_DUTY`` to its controller id sets the duty cycle, truncated to
  ``[-max_duty, max_duty]`` (``l_max_duty``, 0.95 by default) and resets its command
  timeout (``comm/comm_can.c`` ``decode_msg``, ``timeout_reset``); the motor sees
  ``duty * input voltage``. A frame that does not decode (wrong length, a duty beyond
  [-1, 1]) is refused and counted (the real one reads whatever bytes it got).
- No command for ``timeout_ns`` (``App Settings -> General -> Timeout``, 0.5 s as
  ``documentation/comm_can.md`` says it ships; ``appconf_default.h`` has 1000 ms): the
  motor is released (``timeout.c``: ``mc_interface_release_motor_override``, brake
  current 0) until a command comes. Not a fault code: the VESC has none for it.
- Faults (``datatypes.h`` ``mc_fault_code``): input voltage outside
  [``l_min_vin``, ``l_max_vin``] (8 V, 57 V) gives ``UNDER_VOLTAGE`` / ``OVER_VOLTAGE``,
  a motor current beyond ``l_abs_current_max`` (130 A) ``ABS_OVER_CURRENT``; the
  motor is released and commands are ignored for ``m_fault_stop_time_ms`` (500 ms).
- Status messages (``comm_can_send_status1/4/5``) at the configured rates, as
  ticks of the plant: rate 1 sends ``CAN_PACKET_STATUS`` (ERPM, motor current, duty)
  and ``CAN_PACKET_STATUS_5`` (tachometer, input voltage), rate 2
  ``CAN_PACKET_STATUS_4`` (temperatures, input current, PID position). Each value is
  truncated toward zero to the frame's resolution, as the VESC's ``(int32_t)`` /
  ``(int16_t)`` casts do: ERPM = motor rpm x pole pairs (1 ERPM), current 0.1 A,
  duty 0.001, input voltage 0.1 V; the tachometer counts 6 steps per electrical
  revolution (the plant's encoder model is set to that resolution).

A released motor is emulated as 0 V at its terminals (what the plant's motor model
can apply), where a real one floats and freewheels. Pure protocol state: frames in
and out as ``(arbitration_id, data)``, time as an argument.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from protocols.can_codec import Wheel, wrap_int32
from protocols.can_layout import CanCodecError
from protocols.vesc_codec import SetDuty, VescCanCodec, VescStatus, VescStatus4, VescStatus5

Frame = tuple[int, bytes]

_RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
_INT16_LIMIT_TENTHS = 3276.7  # an int16 * 10 field's largest magnitude


class VescFault(enum.IntEnum):
    """The ``mc_fault_code`` values emulated (bldc ``datatypes.h``)."""

    NONE = 0
    OVER_VOLTAGE = 1
    UNDER_VOLTAGE = 2
    ABS_OVER_CURRENT = 4


@dataclass(frozen=True, slots=True)
class VescConfig:
    """One robot's VESC settings (both wheels alike).

    ``bus_voltage_v`` [V] input voltage; ``gear_ratio`` motor turns per wheel turn;
    ``pole_pairs`` of the motor; ``status_every`` / ``status_4_every`` plant ticks between
    status rate 1 (STATUS, STATUS_5) and rate 2 (STATUS_4) sends, at the ticks ``status_slot``
    / ``status_4_slot`` modulo those (each robot's own: ``runtime.clock.FleetSlot``); ``timeout_ns`` command
    timeout; ``max_duty`` duty limit; ``abs_current_max_a`` [A] over-current fault limit;
    ``min_vin_v`` / ``max_vin_v`` [V] input voltage fault limits; ``fault_stop_ns`` how long
    a fault ignores commands; ``temperature_c`` [degC] what STATUS_4 reports (not modelled).
    """

    bus_voltage_v: float
    gear_ratio: float
    pole_pairs: int = 7
    status_every: int = 1
    status_4_every: int = 10
    status_slot: int = 0
    status_4_slot: int = 0
    timeout_ns: int = 500_000_000
    max_duty: float = 0.95
    abs_current_max_a: float = 130.0
    min_vin_v: float = 8.0
    max_vin_v: float = 57.0
    fault_stop_ns: int = 500_000_000
    temperature_c: float = 25.0

    def __post_init__(self) -> None:
        if not (self.bus_voltage_v > 0 and self.gear_ratio > 0 and self.pole_pairs > 0 and self.status_every > 0
                and self.status_4_every > 0 and self.timeout_ns > 0 and 0 < self.max_duty <= 1
                and self.abs_current_max_a > 0):
            raise ValueError("VESC settings must be positive (max_duty in (0, 1])")
        if not (0 <= self.status_slot < self.status_every and 0 <= self.status_4_slot < self.status_4_every):
            raise ValueError("VESC status slots must be in 0..status_every - 1 (0..status_4_every - 1)")

    @property
    def steps_per_wheel_rev(self) -> float:
        """Tachometer steps per wheel revolution: 6 per electrical revolution."""
        return 6.0 * self.pole_pairs * self.gear_ratio


class _Vesc:
    """One controller's state."""

    def __init__(self) -> None:
        self.duty_set = 0.0
        self.last_valid_ns: int | None = None
        self.timed_out = False
        self.fault = VescFault.NONE
        self.fault_until_ns = 0
        self.duty_now = 0.0


class VescPair:
    """The right and left VESCs of one robot (one CAN bus), with the interface of a plant driver."""

    def __init__(self, codec: VescCanCodec, config: VescConfig) -> None:
        self._codec = codec
        self._config = config
        ids = codec.ids
        self._by_id = {ids.set_duty_right: 0, ids.set_duty_left: 1}
        self._vescs = (_Vesc(), _Vesc())
        self._erpm_per_rad_s = config.gear_ratio * config.pole_pairs * _RPM_PER_RAD_S
        self._deg_per_step = 360.0 / (6.0 * config.pole_pairs)  # rotor angle per tachometer step
        self.rejected_commands = 0
        self.watchdog_trips = 0  # command timeouts
        self.fault_events = 0
        self.over_current_trips = 0  # injected over-currents (runtime.faults)
        self._forced_over_current = False

    @property
    def fault_codes(self) -> tuple[VescFault, VescFault]:
        return self._vescs[0].fault, self._vescs[1].fault

    def receive(self, arbitration_id: int, data: bytes, now_ns: int) -> bool:
        """Take one frame from the bus; True if it was a valid SET_DUTY to one of the two."""
        index = self._by_id.get(arbitration_id)
        if index is None:
            return False  # another node's frame (status, SYNC): not a command to these VESCs
        try:
            message = self._codec.decode(arbitration_id, data)
        except CanCodecError:
            self.rejected_commands = min(self.rejected_commands + 1, 0xFFFF)
            return False
        assert isinstance(message, SetDuty)
        vesc = self._vescs[index]
        vesc.last_valid_ns = now_ns
        if vesc.fault is not VescFault.NONE and now_ns < vesc.fault_until_ns:
            return True  # m_fault_stop_time_ms: commands ignored (but the timeout is reset)
        limit = self._config.max_duty
        vesc.duty_set = max(-limit, min(limit, message.duty))
        return True

    def _active(self, vesc: _Vesc, now_ns: int) -> bool:
        """Whether the motor is driven now (commanded, not timed out, no fault holding it)."""
        if vesc.last_valid_ns is None:
            return False
        timed_out = now_ns - vesc.last_valid_ns > self._config.timeout_ns
        if timed_out and not vesc.timed_out:
            self.watchdog_trips += 1
        vesc.timed_out = timed_out
        if vesc.fault is not VescFault.NONE and now_ns < vesc.fault_until_ns:
            return False
        return not timed_out

    def output(self, now_ns: int) -> tuple[float, float]:
        """Voltages [V] the motors see now: duty x input voltage, or 0 V when released."""
        v_bus = self._config.bus_voltage_v
        out = [0.0, 0.0]
        for index, vesc in enumerate(self._vescs):
            vesc.duty_now = vesc.duty_set if self._active(vesc, now_ns) else 0.0
            out[index] = vesc.duty_now * v_bus
        return out[0], out[1]

    def set_over_current(self, active: bool) -> None:
        """An injected over-current (``runtime.faults``): while active both VESCs see their current beyond
        ``l_abs_current_max`` and fault (``ABS_OVER_CURRENT``, motor released, commands ignored for the
        fault stop time after it ends)."""
        if active and not self._forced_over_current:
            self.over_current_trips += 1
        self._forced_over_current = active

    def _check_faults(self, currents_a: list[float], now_ns: int) -> None:
        cfg = self._config
        v_in = cfg.bus_voltage_v
        for index, vesc in enumerate(self._vescs):
            fault = VescFault.NONE
            if v_in < cfg.min_vin_v:
                fault = VescFault.UNDER_VOLTAGE
            elif v_in > cfg.max_vin_v:
                fault = VescFault.OVER_VOLTAGE
            elif self._forced_over_current or abs(currents_a[index]) > cfg.abs_current_max_a:
                fault = VescFault.ABS_OVER_CURRENT
            if fault is not VescFault.NONE:
                if vesc.fault is VescFault.NONE or now_ns >= vesc.fault_until_ns:
                    self.fault_events += 1
                vesc.fault, vesc.fault_until_ns = fault, now_ns + cfg.fault_stop_ns
                vesc.duty_set = 0.0

    def tick_frames(self, tick: int, now_ns: int, counts: list[int], currents_a: list[float],
                    speeds_rad_s: list[float]) -> list[Frame]:
        """The status frames due at plant tick ``tick``: per wheel, right first, at rate 1
        STATUS then STATUS_5, at rate 2 STATUS_4.

        ``counts`` are tachometer steps (the plant's encoder at this resolution), ``currents_a``
        the sensed motor currents [A], ``speeds_rad_s`` the wheel speeds [rad/s].
        """
        self._check_faults(currents_a, now_ns)
        cfg = self._config
        rate_1 = (tick - cfg.status_slot) % cfg.status_every == 0
        rate_2 = (tick - cfg.status_4_slot) % cfg.status_4_every == 0
        frames: list[Frame] = []
        if not (rate_1 or rate_2):
            return frames
        encode = self._codec.encode
        v_in = math.trunc(cfg.bus_voltage_v * 10.0) / 10.0
        for index, wheel in enumerate((Wheel.RIGHT, Wheel.LEFT)):
            vesc = self._vescs[index]
            current = _tenths(currents_a[index])
            if rate_1:
                erpm = math.trunc(speeds_rad_s[index] * self._erpm_per_rad_s)
                frames.append(encode(VescStatus(wheel, erpm, current, math.trunc(vesc.duty_now * 1000.0) / 1000.0)))
                frames.append(encode(VescStatus5(wheel, wrap_int32(counts[index]), v_in)))
            if rate_2:
                pid_pos = (counts[index] % (6 * cfg.pole_pairs)) * self._deg_per_step  # rotor angle [deg]
                frames.append(encode(VescStatus4(wheel, cfg.temperature_c, cfg.temperature_c,
                                                 _tenths(currents_a[index] * vesc.duty_now),
                                                 math.trunc(pid_pos * 50.0) / 50.0)))
        return frames


def _tenths(value: float) -> float:
    """``(int16_t)(value * 10) / 10``: truncated toward zero, held within the int16 field."""
    return max(-_INT16_LIMIT_TENTHS, min(_INT16_LIMIT_TENTHS, math.trunc(value * 10.0) / 10.0))
