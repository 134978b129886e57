"""Driver profiles: which motor-driver protocol the robots' buses speak, chosen once at start.

A scenario's ``[drivers] profile`` (``formation-sil run --drivers``) names one
:class:`DriverProfile`; every runner (the plant process, each firmware process,
the in-process mode, the candump decoding) asks :func:`driver_profile` for it
and uses only this interface, so the protocol is one seam:

- ``codec()``: the bus's codec (``decode``, ``encode``, ``is_extended``, ``database``
  for candump and MCAP decoding), compiled from the profile's DBC;
- ``plant_drivers(codec, robot, robots)``: robot ``robot``'s emulated drivers for the plant, their
  status frames in that robot's slot of the fleet (``runtime.clock.FleetSlot``)
  (``receive``, ``output``, ``tick_frames``, ``set_over_current`` (an injected fault),
  ``watchdog_trips``, ``rejected_commands``, ``over_current_trips``);
- ``command_ids(codec)``: the frames a firmware sends each period (lockstep waits for all);
- ``firmware_frames(codec)``: the firmware's frame handler (``accept``, ``feedback``,
  ``synced_sample``, ``command_frames``, ``is_feedback``, ``stats``);
- ``counts_per_wheel_rev``, ``wheel_sensing``, ``voltage_limit_v``: what the plant's
  position sensor resolves, how the firmware's estimator reads it, and the most
  voltage the drivers can apply (the law's limit, and the voltage objective's).

Profiles: ``reference`` (``protocols/robot.dbc``, the project's own driver frames)
and ``vesc`` (``protocols/vesc.dbc``, two VESCs per robot). The rig's lockstep SYNC
is on both buses; it is the rig's, not a driver's.
"""

from __future__ import annotations

import abc
from dataclasses import replace
from typing import Any

from firmware_py.can_frames import FirmwareFrames
from firmware_py.vesc_frames import VescFirmwareFrames
from plant.driver import STATUS_PERIOD_S, DriverConfig, DriverPair
from plant.vesc import VescConfig, VescPair
from protocols.can_codec import RobotCanCodec
from protocols.vesc_codec import VescCanCodec
from runtime.clock import FleetSlot
from runtime.scenario import Scenario

Frame = tuple[int, bytes]


class ReferenceDrivers:
    """The reference driver pair as the plant drives a profile's drivers: per tick both wheels'
    feedback frames, and on the ticks of ``status`` both drivers' status."""

    def __init__(self, codec: RobotCanCodec, config: DriverConfig, status: FleetSlot) -> None:
        self.pair = DriverPair(codec, config)
        self._status = status

    def receive(self, arbitration_id: int, data: bytes, now_ns: int) -> bool:
        return self.pair.receive(arbitration_id, data, now_ns)

    def output(self, now_ns: int) -> tuple[float, float]:
        return self.pair.output(now_ns)

    def set_over_current(self, active: bool) -> None:
        self.pair.set_over_current(active)

    def tick_frames(self, tick: int, now_ns: int, counts: list[int], currents_a: list[float],
                    speeds_rad_s: list[float]) -> list[Frame]:
        frames = list(self.pair.feedback_frames(counts, currents_a))
        if self._status.at(tick):
            frames.extend(self.pair.status_frames(now_ns))
        return frames

    @property
    def watchdog_trips(self) -> int:
        return self.pair.watchdog_trips

    @property
    def rejected_commands(self) -> int:
        return self.pair.rejected_commands

    @property
    def over_current_trips(self) -> int:
        return self.pair.over_current_trips


class DriverProfile(abc.ABC):
    """One motor-driver protocol, bound to a scenario (see the module docstring)."""

    name: str
    dbc: str  # the DBC file inside ``protocols``

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario

    @abc.abstractmethod
    def codec(self) -> Any:
        """A fresh codec of this bus (compiled from the DBC)."""

    @abc.abstractmethod
    def plant_drivers(self, codec: Any, robot: int = 0, robots: int = 1) -> Any:
        """Robot ``robot``'s emulated drivers (of ``robots``: their status in its slot)."""

    @abc.abstractmethod
    def command_ids(self, codec: Any) -> frozenset[int]:
        """The ids a firmware sends each control period."""

    @abc.abstractmethod
    def firmware_frames(self, codec: Any) -> Any:
        """One firmware's frame handler."""

    @property
    @abc.abstractmethod
    def counts_per_wheel_rev(self) -> float:
        """Steps per wheel revolution of the position the drivers report."""

    @property
    @abc.abstractmethod
    def wheel_sensing(self) -> str:
        """``FirmwareConfig.wheel_sensing`` for this profile."""

    @property
    @abc.abstractmethod
    def voltage_limit_v(self) -> float:
        """The largest voltage magnitude [V] the drivers apply (nominal bus)."""


class ReferenceProfile(DriverProfile):
    """The project's own driver frames: ``protocols/robot.dbc``."""

    name = "reference"
    dbc = "robot.dbc"

    def codec(self) -> RobotCanCodec:
        return RobotCanCodec.load_file()

    def plant_drivers(self, codec: RobotCanCodec, robot: int = 0, robots: int = 1) -> ReferenceDrivers:
        s = self.scenario
        status_every = max(1, round(STATUS_PERIOD_S / (s.period_ns * 1e-9)))
        return ReferenceDrivers(codec, DriverConfig(bus_voltage_v=s.nominal.bus_voltage_v),
                                FleetSlot.for_robot(status_every, robot, robots))

    def command_ids(self, codec: RobotCanCodec) -> frozenset[int]:
        return frozenset((codec.ids.motor_voltage_cmd,))

    def firmware_frames(self, codec: RobotCanCodec) -> FirmwareFrames:
        return FirmwareFrames(codec)

    @property
    def counts_per_wheel_rev(self) -> float:
        return self.scenario.counts_per_wheel_rev

    @property
    def wheel_sensing(self) -> str:
        return "encoder"

    @property
    def voltage_limit_v(self) -> float:
        return self.scenario.nominal.bus_voltage_v


class VescProfile(DriverProfile):
    """Two VESCs per robot: ``protocols/vesc.dbc``, emulated by ``plant/vesc.py``."""

    name = "vesc"
    dbc = "vesc.dbc"

    def codec(self) -> VescCanCodec:
        return VescCanCodec.load_file()

    def vesc_config(self) -> VescConfig:
        s, d = self.scenario, self.scenario.drivers
        return VescConfig(
            bus_voltage_v=s.nominal.bus_voltage_v, gear_ratio=s.nominal.gear_ratio, pole_pairs=d.vesc_pole_pairs,
            status_every=round(s.control_rate_hz / d.vesc_status_rate_hz),
            status_4_every=round(s.control_rate_hz / d.vesc_status_4_rate_hz),
            timeout_ns=round(d.vesc_timeout_s * 1e9), max_duty=d.vesc_max_duty,
            abs_current_max_a=d.vesc_abs_current_max_a,
        )

    def plant_drivers(self, codec: VescCanCodec, robot: int = 0, robots: int = 1) -> VescPair:
        config = self.vesc_config()
        return VescPair(codec, replace(
            config, status_slot=FleetSlot.for_robot(config.status_every, robot, robots).slot,
            status_4_slot=FleetSlot.for_robot(config.status_4_every, robot, robots).slot))

    def command_ids(self, codec: VescCanCodec) -> frozenset[int]:
        return codec.ids.commands

    def firmware_frames(self, codec: VescCanCodec) -> VescFirmwareFrames:
        s = self.scenario
        return VescFirmwareFrames(codec, s.nominal.gear_ratio, s.drivers.vesc_pole_pairs, s.nominal.bus_voltage_v,
                                  s.drivers.vesc_max_duty)

    @property
    def counts_per_wheel_rev(self) -> float:
        return self.vesc_config().steps_per_wheel_rev

    @property
    def wheel_sensing(self) -> str:
        return "tachometer"

    @property
    def voltage_limit_v(self) -> float:
        return self.scenario.drivers.voltage_limit_v(self.scenario.nominal.bus_voltage_v)


PROFILES: dict[str, type[DriverProfile]] = {"reference": ReferenceProfile, "vesc": VescProfile}
"""Every driver profile by its ``[drivers] profile`` name."""


def driver_profile(scenario: Scenario) -> DriverProfile:
    """The driver profile the scenario names (``[drivers] profile``)."""
    return PROFILES[scenario.drivers.profile](scenario)
