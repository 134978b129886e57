"""From a scenario to the things that run: the plant and one firmware config per robot.

One place decides how the seed is split, so every mode (in-process,
lockstep, real time) builds the same plant and the same firmware.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from firmware_py.baselines import PiGains
from firmware_py.firmware import FirmwareConfig
from plant.disturbance import FleetDisturbances
from plant.driver import DriverConfig
from plant.model import RobotParams, draw_params
from plant.sensors import CurrentSensorModel, EncoderModel
from plant.simulator import PlantSimulator
from runtime.driver_profiles import driver_profile
from runtime.scenario import Scenario


def true_params(scenario: Scenario) -> list[RobotParams]:
    """Every robot's true parameters, drawn from the scenario seed."""
    rng = np.random.default_rng(np.random.SeedSequence(scenario.seed).spawn(3)[0])
    return [draw_params(scenario.nominal, scenario.parameter_spread, rng) for _ in range(scenario.robot_count)]


def build_plant(scenario: Scenario, robots: Sequence[int] | None = None) -> PlantSimulator:
    """The plant of a scenario: true parameters, disturbances and sensor noise from its seed; its
    position sensor resolves what the scenario's drivers report (encoder counts, a VESC's tachometer).

    ``robots``: the plant of these robots only (indices, in this order; a host's share of the fleet):
    the same draws as the whole fleet's, each robot keeping its own, so its physics and sensors are
    bit for bit the whole fleet's plant's for that robot (``plant.dynamics``), at the cost of its share.
    """
    n = scenario.robot_count
    ours = list(range(n)) if robots is None else list(robots)
    if not all(0 <= k < n for k in ours):
        raise ValueError(f"robots {ours}: the scenario has robots 0..{n - 1}")
    whole = ours == list(range(n))
    seeds = np.random.SeedSequence(scenario.seed).spawn(3)
    disturbances = FleetDisturbances(n, scenario.disturbance, scenario.duration_s, np.random.default_rng(seeds[1]))
    sensor = CurrentSensorModel(scenario.current_resolution_a, scenario.current_noise_a,
                                np.random.default_rng(seeds[2]),
                                robots=None if whole else ours, fleet_size=None if whole else n)
    params = true_params(scenario)
    return PlantSimulator([params[k] for k in ours], np.array(scenario.initial_poses())[ours],
                          disturbances if whole else disturbances.of(ours),
                          EncoderModel(driver_profile(scenario).counts_per_wheel_rev), sensor,
                          scenario.period_ns * 1e-9)


def driver_config(scenario: Scenario) -> DriverConfig:
    return DriverConfig(bus_voltage_v=scenario.nominal.bus_voltage_v)


def pi_gains(scenario: Scenario) -> PiGains:
    """Baseline PI gains by loop shaping on the nominal robot (baselines.md)."""
    base = scenario.baseline
    gains = PiGains.loop_shaped(
        scenario.motor_nominal, float(scenario.nominal.mass_matrix[0, 0]),
        scenario.nominal.viscous_friction_nms, base["current_bandwidth_rad_s"],
        base["speed_bandwidth_rad_s"], scenario.gains.current_limit_a,
    )
    return PiGains(gains.speed_kp, gains.speed_ki, gains.current_kp, gains.current_ki,
                   gains.current_limit_a, base["lpsi_a1"], base["lpsi_a2"])


def firmware_config(scenario: Scenario, robot_id: int) -> FirmwareConfig:
    """What robot ``robot_id``'s firmware is configured with (nominal constants only; the voltage
    limit and the wheel sensing those of the scenario's drivers)."""
    peers = tuple(j for j in range(scenario.robot_count) if j != robot_id)
    drivers = driver_profile(scenario)
    return FirmwareConfig(
        robot_id=robot_id, peer_ids=peers, controller=scenario.controller,
        geometry=scenario.geometry, motor=replace(scenario.motor_nominal, bus_voltage_v=drivers.voltage_limit_v),
        gains=scenario.gains,
        pi_gains=pi_gains(scenario), bounds=scenario.bounds,
        counts_per_wheel_rev=drivers.counts_per_wheel_rev, speed_filter_s=scenario.speed_filter_s,
        initial_pose=scenario.initial_poses()[robot_id], period_ns=scenario.period_ns,
        target=None if robot_id == 0 else scenario.target(robot_id),
        path=scenario.path if robot_id == 0 else None,
        bearing_frame=scenario.bearing_frame, formation_heading_rad=scenario.formation_heading_rad,
        neighbour_timeout_s=scenario.neighbour_timeout_s, wheel_sensing=drivers.wheel_sensing,
    )
