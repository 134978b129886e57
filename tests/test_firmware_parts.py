"""Firmware parts: odometry, driver emulation (watchdog, bad frames), frame adapter."""

from __future__ import annotations

import math

import pytest

from firmware_py.can_frames import FirmwareFrames
from firmware_py.estimator import TachometerOdometry, WheelOdometry
from firmware_py.firmware import WheelFeedbackSample
from firmware_py.geometry import DriveGeometry
from plant.driver import DriverConfig, DriverPair
from protocols.can_codec import DriverFault, DriverState, RobotCanCodec, wrap_int32

GEOM = DriveGeometry(0.05, 0.15, 0.10)
CPR = 4096 * 20


@pytest.fixture(scope="module")
def codec() -> RobotCanCodec:
    return RobotCanCodec.load_file()


def test_odometry_follows_an_arc_from_counts_across_the_int32_wrap() -> None:
    odo = WheelOdometry(GEOM, CPR, (1.0, 2.0, 0.3), speed_filter_s=0.0)
    w_r, w_l, dt = 6.0, 4.0, 0.002
    start = 2**31 - 500  # counts wrap during the run
    odo.update(wrap_int32(start), wrap_int32(start), dt)
    for k in range(1, 1001):
        phi_r, phi_l = w_r * k * dt, w_l * k * dt
        est = odo.update(wrap_int32(start + math.floor(phi_r * CPR / math.tau)),
                         wrap_int32(start + math.floor(phi_l * CPR / math.tau)), dt)
    speed, omega = GEOM.body_rates(w_r, w_l)
    t = 1000 * dt
    radius = speed / omega
    th = 0.3 + omega * t
    x = 1.0 + radius * (math.sin(th) - math.sin(0.3))
    y = 2.0 - radius * (math.cos(th) - math.cos(0.3))
    assert (est.x_m, est.y_m) == pytest.approx((x, y), abs=2e-4)
    assert est.theta_rad == pytest.approx(th, abs=2e-4)
    assert est.v_right_rad_s == pytest.approx(w_r, abs=0.1)


@pytest.mark.parametrize("kind", [WheelOdometry, TachometerOdometry])
def test_odometry_started_at_sample_0_keeps_the_motion_before_a_late_first_step(kind: type) -> None:
    """A real-time cycle 0 that runs late steps first on a later sample: the counts of sample 0
    (``start``) are where the robot was placed, so the ticks in between are not lost."""
    cpr = 6 * 7 * 20 if kind is TachometerOdometry else CPR
    w_r, w_l, dt = 3.0, 1.0, 0.002  # turning: a lost stretch would leave the heading off

    def sample(k: int) -> WheelFeedbackSample:
        counts = [math.floor(w * k * dt * cpr / math.tau) for w in (w_r, w_l)]
        return WheelFeedbackSample(counts[0], counts[1], 0.0, 0.0, w_r, w_l)

    started, unstarted = (kind(GEOM, cpr, (0.0, 0.0, 0.3), speed_filter_s=0.0) for _ in range(2))
    started.start(sample(0))
    started.start(sample(5))  # a reference is set once: later calls change nothing
    for odo in (started, unstarted):
        odo.update_sample(sample(22), 22 * dt)  # cycle 0, 44 ms late, on sample 22
        for k in range(23, 500):
            odo.update_sample(sample(k), dt)
    _speed, omega = GEOM.body_rates(w_r, w_l)
    step = GEOM.wheel_radius_m * math.tau / cpr / GEOM.half_axle_m  # one count's heading
    heading = 0.3 + omega * 499 * dt
    assert started.estimate.theta_rad == pytest.approx(heading, abs=step)
    assert heading - unstarted.estimate.theta_rad > 0.5 * omega * 22 * dt  # 22 ticks of turning lost


def test_driver_applies_saturates_and_zeroes_on_watchdog(codec: RobotCanCodec) -> None:
    drivers = DriverPair(codec, DriverConfig(bus_voltage_v=12.0, watchdog_timeout_ns=50_000_000))
    fw = FirmwareFrames(codec)
    assert drivers.output(0) == (0.0, 0.0)  # nothing commanded yet
    assert drivers.receive(*fw.voltage_frame(5.0, -20.0), now_ns=0)
    assert drivers.output(1_000_000) == (5.0, -12.0)  # saturated at the bus voltage
    assert drivers.output(50_000_000) == (5.0, -12.0)
    assert drivers.output(50_000_001) == (0.0, 0.0)  # watchdog
    status = [codec.decode(*f) for f in drivers.status_frames(50_000_001)]
    assert all(s.state is DriverState.FAULT and s.faults & DriverFault.WATCHDOG_TIMEOUT for s in status)
    assert drivers.watchdog_trips == 1
    assert drivers.receive(*fw.voltage_frame(1.0, 1.0), now_ns=60_000_000)
    assert drivers.output(60_000_000) == (1.0, 1.0)
    status = [codec.decode(*f) for f in drivers.status_frames(60_000_000)]
    assert all(s.state is DriverState.RUNNING and not s.faults for s in status)


def test_driver_refuses_bad_crc_length_and_counter(codec: RobotCanCodec) -> None:
    drivers = DriverPair(codec, DriverConfig(bus_voltage_v=12.0))
    fw = FirmwareFrames(codec)
    arb, data = fw.voltage_frame(3.0, 3.0)
    assert drivers.receive(arb, data, 0)
    arb, data = fw.voltage_frame(4.0, 4.0)
    corrupt = bytes([data[0] ^ 0x01]) + data[1:]
    assert not drivers.receive(arb, corrupt, 1)
    assert not drivers.receive(arb, data[:7], 2)
    assert drivers.receive(arb, data, 3)
    assert not drivers.receive(arb, data, 4)  # repeated counter (a replay)
    assert drivers.rejected_commands == 3
    assert drivers.output(4) == (4.0, 4.0)
    status = codec.decode(*drivers.status_frames(5)[0])
    assert status.faults & DriverFault.BAD_COMMAND and status.rejected_commands == 3


def test_firmware_frames_count_bad_frames_and_deliver_feedback(codec: RobotCanCodec) -> None:
    drivers = DriverPair(codec, DriverConfig(bus_voltage_v=12.0))
    fw = FirmwareFrames(codec)
    assert fw.feedback() is None
    (ra, rd), (la, ld) = drivers.feedback_frames([10, -20], [0.5, -0.25])
    fw.accept(ra, rd)
    assert fw.feedback() is None  # one wheel only
    fw.accept(la, ld)
    assert fw.feedback() == (10, -20, 0.5, -0.25, 0.0, 0.0)  # no measured speeds on this bus
    assert fw.accept(ra, rd[:-1] + bytes([rd[-1] ^ 0xFF])) is None
    assert fw.accept(0x7FF, bytes(8)) is None
    assert fw.stats.bad_frames == 2
