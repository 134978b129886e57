"""A robot's MAVLink side in the firmware process: the vehicle logic wired to its UDP port and core.

``GroundLink.service(t_s)`` runs at up to 100 Hz of simulated time, after the
tick's voltage frame went out, and never blocks:
take the datagrams that arrived (non-blocking), let ``MavlinkVehicle``
answer them, turn its accepted actions into firmware commands (arm,
hold/formation/guided, gains, missions), then send the telemetry due in
simulated time and the mission progress.
"""

from __future__ import annotations

import math

from firmware_py.firmware import MISSION_SPEED_M_S, FirmwareCore
from firmware_py.mavlink_port import UdpMavlinkPort
from firmware_py.mavlink_vehicle import (
    Arm,
    GuidedTarget,
    MavlinkConfig,
    MavlinkVehicle,
    MissionUploaded,
    Mode,
    ParamChanged,
    ParameterTable,
    ParamSpec,
    SetMode,
    VehicleState,
)

# MAVLink parameter (16 characters at most) -> DscGains field.
GAIN_PARAMETERS = {
    "FORM_K1": "k1", "FORM_K2": "k2", "FORM_K3": "k3", "FORM_K4": "k4",
    "FORM_IOTA_A": "iota_alpha_s", "FORM_IOTA_I": "iota_current_s",
    "FORM_XI_W": "xi_w", "FORM_XI_K": "xi_k", "FORM_SIGMA_W": "sigma_w", "FORM_SIGMA_K": "sigma_k",
    "FORM_LS_DAMP": "ls_damping", "FORM_WHEEL_LIM": "wheel_speed_limit_rad_s",
    "FORM_CURR_LIM": "current_limit_a", "FORM_K_PASS": "k_pass",
}


def gain_parameters(core: FirmwareCore, ranges: dict[str, tuple[float, float, str]]) -> ParameterTable:
    """The parameter table of the law's gains; ``ranges`` maps a gain to (min, max, unit)."""
    specs = []
    for name, gain in GAIN_PARAMETERS.items():
        low, high, unit = ranges[gain]
        specs.append(ParamSpec(name, float(getattr(core.config.gains, gain)), low, high, f"{gain} [{unit}]"))
    return ParameterTable(specs)


class GroundLink:
    """One robot's MAVLink vehicle, its port to the ground (through the launcher's router) and its core."""

    def __init__(self, core: FirmwareCore, port: UdpMavlinkPort, config: MavlinkConfig,
                 params: ParameterTable) -> None:
        self.core = core
        self.port = port
        self.vehicle = MavlinkVehicle(config, params)
        self.bus_voltage_v = core.config.motor.bus_voltage_v
        self._reached = -1
        self._mission_arcs: list[float] = []
        self.applied: list[str] = []  # what the ground station changed, for the run record
        self.motor_fault = False  # the drivers report a fault that stops the motors (SYS_STATUS health)
        self._texts: list[tuple[str, bool]] = []  # STATUSTEXT to send at the next service

    def announce(self, text: str, critical: bool = False) -> None:
        """Send ``text`` to the ground station as a STATUSTEXT (critical or info) at the next service."""
        self._texts.append((text, critical))

    def service(self, t_s: float) -> None:
        for datagram in self.port.poll():
            for reply in self.vehicle.receive(datagram, t_s):
                self.port.send(reply)
        for action in self.vehicle.take_actions():
            self._apply(action, t_s)
        for text, critical in self._texts:
            self.port.send(self.vehicle.status_text(text, critical))
        self._texts = []
        for message in self.vehicle.telemetry(t_s, self._state(t_s)):
            self.port.send(message)
        self._report_mission(t_s)

    def _apply(self, action: object, t_s: float) -> None:
        core = self.core
        if isinstance(action, Arm):
            core.set_armed(action.armed)
        elif isinstance(action, SetMode):
            core.set_hold(action.mode is Mode.HOLD)
        elif isinstance(action, ParamChanged):
            core.set_gain(GAIN_PARAMETERS[action.name], action.value)
        elif isinstance(action, MissionUploaded):
            if action.waypoints:
                path = core.follow_waypoints(action.waypoints, t_s, MISSION_SPEED_M_S)
                self._mission_arcs = path.waypoint_arc_m[1:]
                self._reached = -1
        elif isinstance(action, GuidedTarget):
            core.follow_waypoints([(action.x_m, action.y_m)], t_s, MISSION_SPEED_M_S)
            self._mission_arcs = []
        self.applied.append(f"t={t_s:.3f} {action!r}")

    def _report_mission(self, t_s: float) -> None:
        mission = self.core.mission
        if mission is None or not self._mission_arcs:
            return
        covered = mission.distance(t_s) + 1e-9
        reached = max((i for i, arc in enumerate(self._mission_arcs) if arc <= covered), default=-1)
        if reached > self._reached:
            for seq in range(self._reached + 1, reached + 1):
                current = min(seq + 1, len(self._mission_arcs) - 1)
                for message in self.vehicle.mission_progress(current, seq, t_s):
                    self.port.send(message)
            self._reached = reached

    def _state(self, t_s: float) -> VehicleState:
        own = self.core.own
        est = own.estimate
        geometry = self.core.config.geometry
        speed, yaw_rate = geometry.body_rates(est.v_right_rad_s, est.v_left_rad_s)
        return VehicleState(t_s, est.x_m, est.y_m, est.theta_rad, speed * math.cos(est.theta_rad),
                            speed * math.sin(est.theta_rad), yaw_rate, self.bus_voltage_v,
                            self.core.formation_errors(), self.motor_fault)
