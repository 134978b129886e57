"""The VESC profile's parts: the emulated VESC pair, the firmware's frame handler, tachometer odometry."""

from __future__ import annotations

import math

import pytest

from firmware_py.estimator import TachometerOdometry
from firmware_py.firmware import WheelFeedbackSample
from firmware_py.geometry import DriveGeometry
from firmware_py.vesc_frames import VescFirmwareFrames
from plant.vesc import VescConfig, VescFault, VescPair
from protocols.can_codec import Sync, Wheel
from protocols.vesc_codec import SetDuty, VescCanCodec, VescStatus, VescStatus4, VescStatus5
from runtime.driver_profiles import PROFILES, driver_profile
from runtime.scenario import DRIVER_PROFILES, ScenarioError, load_scenario, parse_scenario

CODEC = VescCanCodec.load_file()
MS = 1_000_000


def _pair(**changes: object) -> VescPair:
    settings: dict[str, object] = {"bus_voltage_v": 12.0, "gear_ratio": 20.0, "pole_pairs": 7,
                                   "status_every": 1, "status_4_every": 10, **changes}
    return VescPair(CODEC, VescConfig(**settings))  # type: ignore[arg-type]


def _duty(pair: VescPair, right: float, left: float, now_ns: int) -> None:
    for wheel, duty in ((Wheel.RIGHT, right), (Wheel.LEFT, left)):
        assert pair.receive(*CODEC.encode(SetDuty(wheel, duty)), now_ns)


def test_duty_is_applied_within_the_limit_and_the_timeout_releases_the_motor() -> None:
    pair = _pair()
    assert pair.output(0) == (0.0, 0.0)  # never commanded
    _duty(pair, 0.5, -1.0, 0)
    assert pair.output(0) == (6.0, pytest.approx(-0.95 * 12.0))  # l_max_duty 0.95
    assert pair.output(500 * MS) == (6.0, pytest.approx(-11.4))  # 0.5 s: not yet
    assert pair.output(501 * MS) == (0.0, 0.0) and pair.watchdog_trips == 2  # both VESCs timed out
    _duty(pair, 0.25, 0.25, 600 * MS)
    assert pair.output(600 * MS) == (3.0, 3.0)
    assert not pair.receive(CODEC.ids.set_duty_right, bytes(8), 601 * MS)  # wrong length: refused
    assert not pair.receive(CODEC.ids.status_right, bytes(8), 601 * MS)  # not a command to it
    assert pair.rejected_commands == 1


def test_status_frames_at_their_rates_truncated_to_the_vesc_resolutions() -> None:
    pair = _pair()
    _duty(pair, 0.1234, -0.5, 0)
    pair.output(0)
    speed = 100.0 / (20.0 * 7.0) * 2.0 * math.pi / 60.0 * 1.0099  # 100.99 ERPM
    frames = pair.tick_frames(0, 0, [845, -3], [0.19, -0.19], [speed, -speed])
    decoded = [CODEC.decode(*f) for f in frames]
    assert [type(m) for m in decoded] == [VescStatus, VescStatus5, VescStatus4] * 2
    right, right_5, right_4, left = decoded[0], decoded[1], decoded[2], decoded[3]
    # truncated toward zero, as the VESC's casts do
    assert (right.erpm, right.current_a, right.duty) == (100, pytest.approx(0.1), pytest.approx(0.123))
    assert (left.erpm, left.current_a, left.duty) == (-100, pytest.approx(-0.1), pytest.approx(-0.5))
    assert right_5 == VescStatus5(Wheel.RIGHT, 845, 12.0)
    assert right_4.temp_fet_c == 25.0 and right_4.pid_pos_deg == pytest.approx((845 % 42) * 360 / 42, abs=0.02)
    assert len(pair.tick_frames(1, 2 * MS, [0, 0], [0.0, 0.0], [0.0, 0.0])) == 4  # rate 2 every 10th tick
    slow = _pair(status_every=5)
    assert [len(slow.tick_frames(t, 0, [0, 0], [0.0, 0.0], [0.0, 0.0])) for t in range(6)] == [6, 0, 0, 0, 0, 4]


def test_an_over_current_fault_releases_the_motor_for_the_fault_stop_time() -> None:
    pair = _pair(abs_current_max_a=5.0)
    _duty(pair, 0.5, 0.5, 0)
    pair.tick_frames(0, 0, [0, 0], [6.0, 1.0], [0.0, 0.0])
    assert pair.fault_codes == (VescFault.ABS_OVER_CURRENT, VescFault.NONE)
    assert pair.output(0) == (0.0, 6.0)
    _duty(pair, 0.5, 0.5, 100 * MS)  # ignored while the fault holds (m_fault_stop_time_ms 500)
    assert pair.output(100 * MS) == (0.0, 6.0)
    _duty(pair, 0.5, 0.5, 501 * MS)
    assert pair.output(501 * MS) == (6.0, 6.0) and pair.fault_events == 1


def test_firmware_frames_turn_status_into_feedback_and_voltage_into_duty() -> None:
    fw = VescFirmwareFrames(CODEC, gear_ratio=20.0, pole_pairs=7, nominal_bus_voltage_v=12.0, max_duty=0.95)
    duty = [CODEC.decode(*f) for f in fw.command_frames(6.0, -12.0)]
    assert [d.wheel for d in duty] == [Wheel.RIGHT, Wheel.LEFT]
    assert [d.duty for d in duty] == pytest.approx([0.5, -0.95], abs=1e-12)  # nominal bus until STATUS_5
    for message in (VescStatus(Wheel.RIGHT, 1400, 0.5, 0.5), VescStatus(Wheel.LEFT, -700, -0.2, -0.25),
                    VescStatus5(Wheel.RIGHT, 12, 10.0)):
        assert fw.accept(*CODEC.encode(message)) == message
    assert fw.feedback() is None  # the left STATUS_5 is missing
    fw.accept(*CODEC.encode(VescStatus5(Wheel.LEFT, -4, 10.0)))
    rad_s = 2.0 * math.pi / 60.0 / 140.0
    assert fw.feedback() == WheelFeedbackSample(12, -4, 0.5, -0.2, 1400 * rad_s, -700 * rad_s)
    assert [CODEC.decode(*f).duty for f in fw.command_frames(5.0, 0.0)] == pytest.approx([0.5, 0.0])  # 10 V reported
    assert [CODEC.decode(*f).duty for f in fw.command_frames(5.0, 1.0, enable=False)] == [0.0, 0.0]
    assert fw.accept(*CODEC.encode(SetDuty(Wheel.RIGHT, 0.1))) is None  # its own command, echoed
    fw.accept(*CODEC.encode(Sync(7, 14_000)))
    assert fw.synced_sample == (7, fw.feedback())
    assert fw.accept(CODEC.ids.status_5_left, bytes(6)) is None and fw.stats.bad_frames == 1


def test_tachometer_odometry_stays_within_a_step_of_the_truth_and_moves_smoothly() -> None:
    geometry = DriveGeometry(0.05, 0.15, 0.1)
    steps = 6 * 7 * 20.0
    odometry = TachometerOdometry(geometry, steps, (0.0, 0.0, 0.0), 0.002)
    dt, w = 0.002, 4.0  # rad/s on both wheels: straight ahead
    xs = []
    for k in range(1001):
        angle = w * k * dt
        tach = math.floor(angle * steps / (2 * math.pi))
        est = odometry.update_sample(WheelFeedbackSample(tach, tach, 0.0, 0.0, w, w), dt)
        xs.append(est.x_m)
        assert abs(est.x_m - 0.05 * angle) <= 0.05 * 2 * math.pi / steps + 1e-12
    assert est.v_right_rad_s == pytest.approx(w)
    assert min(b - a for a, b in zip(xs[1:], xs[2:], strict=False)) > 0.5 * 0.05 * w * dt  # no steps of a tachometer


def test_profiles_are_the_scenarios_and_overrides_are_checked() -> None:
    assert set(PROFILES) == set(DRIVER_PROFILES)
    s = load_scenario().with_overrides(driver_profile="vesc")
    assert driver_profile(s).name == "vesc" and driver_profile(load_scenario()).name == "reference"
    assert parse_scenario(s.to_toml()) == s
    assert driver_profile(s).voltage_limit_v == pytest.approx(11.4)
    assert driver_profile(s).counts_per_wheel_rev == 6 * 7 * 20
    with pytest.raises(ScenarioError, match="drivers.profile"):
        load_scenario().with_overrides(driver_profile="odrive")
    text = s.to_toml().replace("vesc_status_rate_hz = 500.0", "vesc_status_rate_hz = 300.0")
    with pytest.raises(ScenarioError, match="vesc_status_rate_hz' must divide"):
        parse_scenario(text)


def test_drivers_option_on_run_compare_and_montecarlo() -> None:
    from hil.cli import _scenario_from, build_parser

    for command in ("run", "compare", "montecarlo"):
        args = build_parser().parse_args([command, "--drivers", "vesc", "--duration", "1"])
        s = _scenario_from(args)
        assert s.drivers.profile == "vesc"
        assert parse_scenario(s.to_toml()).drivers == s.drivers  # what compare's workers are handed
    design = load_scenario().gains
    vesc = load_scenario().with_overrides(driver_profile="vesc").gains
    assert vesc.wheel_speed_limit_rad_s == pytest.approx(0.95 * design.wheel_speed_limit_rad_s)
