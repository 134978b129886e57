"""Default gains from the nominal robot: exact on the reference, the loops they set kept elsewhere."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from firmware_py.law import DscGains, current_loop_pole
from protocols.can_codec import RobotCanCodec
from runtime.gain_design import (
    POLE_FRACTION,
    REFERENCE_GAINS,
    REFERENCE_ROBOT,
    REFERENCE_SCALES,
    SENSE_FRACTION,
    LoopScales,
    design_gains,
)
from runtime.scenario import GAIN_KEYS, load_scenario, parse_scenario

SCENARIOS = Path(__file__).parents[1] / "runtime" / "scenarios"


def test_the_reference_is_the_default_robot_and_keeps_its_gains_bit_for_bit() -> None:
    s = load_scenario()
    assert s.nominal == REFERENCE_ROBOT and s.control_rate_hz == 500.0
    assert REFERENCE_SCALES.current_sense_limit_a == RobotCanCodec.load_file().current_sense_limit_a
    assert s.gains == REFERENCE_GAINS == DscGains()  # the golden truth stays as it was


def test_each_loop_is_kept_on_another_robot() -> None:
    big = replace(REFERENCE_ROBOT, mass_kg=40.0, wheel_radius_m=0.15, half_axle_m=0.3, gear_ratio=60.0,
                  resistance_ohm=(0.5, 0.5), inductance_h=(0.003, 0.003), bus_voltage_v=24.0)
    scales = LoopScales.of(big, 250.0, current_sense_limit_a=30.0)
    g, how = design_gains(scales)
    ref, r = REFERENCE_GAINS, REFERENCE_SCALES
    assert g.k1 == ref.k1 and g.k2 == ref.k2
    assert g.k3 / scales.wheel_inertia_kg_m2 == pytest.approx(ref.k3 / r.wheel_inertia_kg_m2)  # speed bandwidth
    assert g.xi_w / scales.wheel_inertia_kg_m2 == pytest.approx(ref.xi_w / r.wheel_inertia_kg_m2)
    assert g.xi_w * g.sigma_w == pytest.approx(ref.xi_w * ref.sigma_w)  # leak rate
    assert g.xi_k / scales.inductance_h == pytest.approx(ref.xi_k / r.inductance_h)
    assert g.xi_k * g.sigma_k == pytest.approx(ref.xi_k * ref.sigma_k)
    a = math.exp(-scales.resistance_ohm * scales.period_s / scales.inductance_h)
    pole = current_loop_pole(g.k4, scales.resistance_ohm, scales.inductance_h, scales.period_s)
    assert pole / a == pytest.approx(POLE_FRACTION) and 0 < pole < 1
    assert g.iota_current_s / scales.period_s == pytest.approx(ref.iota_current_s / r.period_s)
    assert g.wheel_speed_limit_rad_s / scales.no_load_speed_rad_s == pytest.approx(
        ref.wheel_speed_limit_rad_s / r.no_load_speed_rad_s)
    assert g.fuzzy_speed_centres_rad_s[-1] / g.wheel_speed_limit_rad_s == pytest.approx(
        ref.fuzzy_speed_centres_rad_s[-1] / ref.wheel_speed_limit_rad_s)
    assert g.current_limit_a == pytest.approx(min(ref.current_limit_a * scales.stall_current_a / r.stall_current_a,
                                                  SENSE_FRACTION * 30.0))
    assert set(how) >= set(GAIN_KEYS)


def test_a_fast_motor_gets_a_small_positive_current_gain() -> None:
    # An electrical time constant far below the period: a fixed target pole would need k4 < 0.
    fast = LoopScales.of(replace(REFERENCE_ROBOT, inductance_h=(1e-4, 1e-4)), 500.0, 32.767)
    g, _how = design_gains(fast)
    assert 0 < g.k4 < fast.resistance_ohm
    assert abs(current_loop_pole(g.k4, fast.resistance_ohm, fast.inductance_h, fast.period_s)) < 1


def test_gains_keys_override_one_by_one_and_origins_say_so() -> None:
    text = (SCENARIOS / "husky.toml").read_text()
    s = parse_scenario(text.replace("\n[leader_path]", "\n[gains]\nk3 = 50.0\n\n[leader_path]"))
    designed = load_scenario(SCENARIOS / "husky.toml")
    assert s.gains == replace(designed.gains, k3=50.0)
    origins = s.gain_origins()
    assert origins["k3"] == "[gains] (scenario)"
    assert origins["k4"].startswith("derived: sampled current-loop pole")
    assert designed.gains.k3 > 10 * REFERENCE_GAINS.k3  # a heavier robot: far from the reference's numbers
    assert parse_scenario(s.to_toml()) == s  # the resolved file reruns the same gains


def test_scenario_resolved_prints_every_gain_with_where_it_came_from(capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    assert main(["scenario", "--resolved", str(SCENARIOS / "husky.toml")]) == 0
    out = capsys.readouterr().out
    body, gains = out.split("# The gains above, and where each came from", 1)
    assert parse_scenario(body) == load_scenario(SCENARIOS / "husky.toml")
    for name in GAIN_KEYS:
        assert f"#   {name} = " in gains and "derived: " in gains, name
