"""Plant: exact-step integration against a fine reference, steady state, parameter draws, sensors."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant.disturbance import DisturbanceBounds, FleetDisturbances
from plant.dynamics import FleetDynamics
from plant.model import RobotParams, draw_params
from plant.sensors import CurrentSensorModel, EncoderModel
from runtime.scenario import load_scenario

NOMINAL = load_scenario().nominal


def _reference_rhs(p: RobotParams, u: np.ndarray, torque: np.ndarray, vdist: np.ndarray):  # noqa: ANN202
    """The continuous model (1) written out directly, as an independent check of the step."""
    m_inv = np.linalg.inv(p.mass_matrix)
    n = p.gear_ratio

    def rhs(_t: float, s: np.ndarray) -> np.ndarray:
        x, y, th, _pr, _pl, wr, wl, ir, il = s
        w, i = np.array([wr, wl]), np.array([ir, il])
        omega = p.wheel_radius_m * (wr - wl) / (2 * p.half_axle_m)
        coriolis = p.coriolis_coefficient * omega * np.array([wl, -wr])
        torque_motor = n * np.array(p.torque_constant_nm_a) * i
        dw = m_inv @ (torque_motor - coriolis - p.viscous_friction_nms * w - torque)
        di = (u - np.array(p.resistance_ohm) * i - n * np.array(p.back_emf_v_s_rad) * w - vdist) / np.array(
            p.inductance_h)
        v = p.wheel_radius_m * (wr + wl) / 2
        return np.array([v * math.cos(th), v * math.sin(th), omega, wr, wl, *dw, *di])

    return rhs


def test_exact_step_matches_a_fine_reference_integration() -> None:
    # Drawn parameters, with a larger centre-of-mass offset so the Coriolis term counts.
    params = replace(draw_params(NOMINAL, 0.3, np.random.default_rng(3)), com_offset_m=0.05)
    period = 0.002
    dyn = FleetDynamics([params], period)
    u = np.array([[6.0, 3.0]])
    torque, vdist = np.array([[0.05, -0.02]]), np.array([[0.1, -0.2]])
    pose, z = np.array([[0.5, -0.2, 0.3]]), np.zeros((1, 6))
    steps = 250
    for _ in range(steps):
        pose, z = dyn.step(pose, z, u, torque, vdist)
    sol = solve_ivp(_reference_rhs(params, u[0], torque[0], vdist[0]), (0, steps * period),
                    [0.5, -0.2, 0.3, 0, 0, 0, 0, 0, 0], rtol=1e-11, atol=1e-12, method="DOP853")
    ref = sol.y[:, -1]
    assert pose[0] == pytest.approx(ref[:3], abs=2e-6)
    assert z[0, :2] == pytest.approx(ref[3:5], abs=1e-5)  # wheel angles
    assert z[0, 2:4] == pytest.approx(ref[5:7], rel=1e-4)  # wheel speeds
    assert z[0, 4:6] == pytest.approx(ref[7:9], rel=1e-3, abs=1e-4)  # currents


def test_straight_line_steady_state_matches_the_analytic_speed() -> None:
    dyn = FleetDynamics([NOMINAL], 0.002)
    pose, z = np.zeros((1, 3)), np.zeros((1, 6))
    u = np.array([[6.0, 6.0]])
    zero = np.zeros((1, 2))
    for _ in range(2000):
        pose, z = dyn.step(pose, z, u, zero, zero)
    n, kt, ke, ra = NOMINAL.gear_ratio, NOMINAL.torque_constant_nm_a[0], NOMINAL.back_emf_v_s_rad[0], \
        NOMINAL.resistance_ohm[0]
    w_ss = n * kt * 6.0 / (ra * NOMINAL.viscous_friction_nms + n * n * kt * ke)
    assert z[0, 2] == pytest.approx(w_ss, rel=1e-6)
    assert pose[0, 1] == pytest.approx(0.0, abs=1e-12) and pose[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_parameter_draws_stay_within_the_spread_and_are_seeded() -> None:
    a = [draw_params(NOMINAL, 0.3, np.random.default_rng(7)) for _ in range(2)]
    assert a[0] == a[1]
    for k in range(200):
        p = draw_params(NOMINAL, 0.3, np.random.default_rng(k))
        assert 0.7 * NOMINAL.mass_kg <= p.mass_kg <= 1.3 * NOMINAL.mass_kg
        assert all(0.7 * 2.0 <= r <= 1.3 * 2.0 for r in p.resistance_ohm)
        assert p.wheel_radius_m == NOMINAL.wheel_radius_m  # known to the controller
    with pytest.raises(ValueError):
        draw_params(NOMINAL, 1.2, np.random.default_rng(0))


def test_mass_matrix_is_symmetric_positive_definite() -> None:
    for k in range(50):
        m = draw_params(NOMINAL, 0.3, np.random.default_rng(k)).mass_matrix
        assert np.allclose(m, m.T) and np.all(np.linalg.eigvalsh(m) > 0)


def test_disturbances_are_bounded_smooth_and_seeded() -> None:
    bounds = DisturbanceBounds(0.05, 0.05, 0.2, 0.2, 3, 0.5)
    d1 = FleetDisturbances(4, bounds, 60.0, np.random.default_rng(1))
    d2 = FleetDisturbances(4, bounds, 60.0, np.random.default_rng(1))
    t = np.linspace(0, 60, 30001)
    torque = d1.torque(t)
    assert torque.shape == (30001, 4, 2)
    assert np.array_equal(torque, d2.torque(t))
    assert np.abs(torque).max() <= 0.05 + 0.05 * 1.01
    assert np.abs(np.diff(torque, axis=0)).max() < 0.01  # no jumps at 500 Hz sampling
    assert d1.voltage(1.5).shape == (4, 2)


def test_encoders_quantise_and_current_sensor_uses_its_own_generator() -> None:
    enc = EncoderModel(4096 * 20)
    assert enc.counts(np.array([[0.0, 2 * math.pi]])).tolist() == [[0, 81920]]
    assert enc.counts(np.array([[-1e-9, 1e-9]])).tolist() == [[-1, 0]]
    s1 = CurrentSensorModel(0.01, 0.005, np.random.default_rng(5))
    s2 = CurrentSensorModel(0.01, 0.005, np.random.default_rng(5))
    x = np.full((3, 2), 0.123)
    m1 = s1.measure(x)
    assert np.array_equal(m1, s2.measure(x))
    assert np.allclose(np.round(m1 / 0.01) * 0.01, m1)


def test_current_noise_drawn_in_blocks_is_the_one_draw_per_measurement_sequence() -> None:
    """Block draws are an optimisation only: every measurement gets the values a draw of
    its own would have given, across block boundaries and whatever the shapes."""
    sensor = CurrentSensorModel(0.001, 0.02, np.random.default_rng(11))
    reference = np.random.default_rng(11)
    currents = np.linspace(-1.0, 1.0, 10).reshape(5, 2)
    for k in range(CurrentSensorModel._NOISE_BLOCK // 7 + 3):
        shape = (5, 2) if k % 3 else (1, 3)
        x = currents.ravel()[: math.prod(shape)].reshape(shape)
        expected = np.round((x + 0.02 * reference.standard_normal(shape)) / 0.001) * 0.001
        assert np.array_equal(sensor.measure(x), expected), k


# Subsets of a fleet a host's plant may have: single robots, neighbours, every other one, out of order.
SUBSETS = {
    5: [(0,), (4,), (1, 3), (3, 1), (0, 2, 4), (1, 2, 3, 4)],
    16: [(0,), (15,), (7, 8), tuple(range(8)), tuple(range(8, 16)), tuple(range(0, 16, 3)),
         tuple(range(15, -1, -2)), tuple(range(1, 16))],
}
CHAIN16 = Path(__file__).parents[1] / "runtime" / "scenarios" / "chain16.toml"


@pytest.mark.parametrize("n", sorted(SUBSETS))
def test_a_robots_step_does_not_depend_on_the_robots_stepped_with_it(n: int) -> None:
    """The root of a host's plant giving its robots' truth bit for bit: a robot's step is computed from
    its own numbers only, in the same order whichever robots, and how many, are stepped with it."""
    rng = np.random.default_rng(n)
    params = [replace(draw_params(NOMINAL, 0.3, rng), com_offset_m=0.05) for _ in range(n)]  # Coriolis counts
    whole = FleetDynamics(params, 0.002)
    parts = {s: FleetDynamics([params[k] for k in s], 0.002) for s in SUBSETS[n]}
    pose = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)])
    z = np.zeros((n, 6))
    states = {s: (pose[list(s)], z[list(s)]) for s in parts}
    start, held = pose.copy(), rng.uniform(-12.0, 12.0, (n, 2))
    for step in range(300):
        u = held + rng.normal(0.0, 1.0, (n, 2))
        torque, vdist = rng.normal(0.0, 0.05, (n, 2)), rng.normal(0.0, 0.2, (n, 2))
        u[0] = torque[0] = vdist[0] = 0.0  # robot 0 at rest: no turn, the exact arc's limit
        pose, z = whole.step(pose, z, u, torque if step % 2 else 0.0 * torque, vdist)
        for s, dyn in parts.items():
            i = list(s)
            states[s] = dyn.step(*states[s], u[i], torque[i] if step % 2 else 0.0 * torque[i], vdist[i])
            assert np.array_equal(states[s][0], pose[i]) and np.array_equal(states[s][1], z[i]), (s, step)
    turned = np.abs(np.remainder(pose[:, 2] - start[:, 2] + np.pi, 2 * np.pi) - np.pi)
    assert np.abs(z[:, 2:4]).max() > 10.0 and turned.max() > 0.5  # the robots moved and turned


def test_disturbances_and_current_noise_of_some_robots_are_the_whole_fleets_bit_for_bit() -> None:
    bounds = DisturbanceBounds(0.05, 0.05, 0.2, 0.2, 3, 0.5)
    whole = FleetDisturbances(16, bounds, 60.0, np.random.default_rng(1))
    t = np.linspace(0.0, 60.0, 3001)
    torque, voltage = whole.torque(t), whole.voltage(t)
    fleet = CurrentSensorModel(0.001, 0.02, np.random.default_rng(11))
    sensors = {s: CurrentSensorModel(0.001, 0.02, np.random.default_rng(11), robots=s, fleet_size=16)
               for s in SUBSETS[16]}
    for s in SUBSETS[16]:
        part = whole.of(s)
        assert np.array_equal(part.torque(t), torque[:, list(s)])
        assert np.array_equal(part.voltage(t), voltage[:, list(s)])
        assert np.array_equal(part.torque(1.5), torque[75, list(s)])
    currents = np.linspace(-1.0, 1.0, 32).reshape(16, 2)
    for k in range(CurrentSensorModel._NOISE_BLOCK // 32 + 3):  # across block boundaries
        measured = fleet.measure(currents)
        for s, sensor in sensors.items():
            assert np.array_equal(sensor.measure(currents[list(s)]), measured[list(s)]), (s, k)
    with pytest.raises(ValueError, match="currents of 2 robots for sensors of 1"):
        sensors[(0,)].measure(currents[:2])


def _plant_of(scenario_path: Path | None, robots: tuple[int, ...] | None, tmp_path: Path, run: str):  # noqa: ANN202
    import can

    from plant.process import PlantRig
    from runtime.rigargs import RigArgs

    scenario = load_scenario(scenario_path).with_overrides(duration_s=0.2, seed=3)
    (tmp_path / run).mkdir()
    (tmp_path / run / "scenario.toml").write_text(scenario.to_toml())
    args = RigArgs(tmp_path / run / "scenario.toml", tmp_path / run, "lockstep", 1, "socketcand", 1, "vcan",
                   robots=robots)
    ids = list(range(scenario.robot_count)) if robots is None else list(robots)
    buses = [can.Bus(interface="virtual", channel=f"plant-subset-{run}-{k}") for k in ids]
    rig = PlantRig(args, buses=buses)
    for k, driver in zip(ids, rig.drivers, strict=True):  # each robot's drivers apply a voltage of its own
        driver.output = lambda now_ns, k=k: (6.0 * math.sin(1e-8 * now_ns * (k + 1)), 4.0 - 0.5 * k)  # type: ignore[method-assign]
    for tick in range(scenario.ticks):
        rig.send_feedback(tick)  # draws the current-sensor noise as the rig does
        rig.integrate(tick)
    rig.close()
    return rig


@pytest.mark.parametrize("scenario_path", [None, CHAIN16], ids=["default", "chain16"])
def test_a_plant_of_some_robots_gives_their_columns_of_the_whole_plant_bit_for_bit(
        scenario_path: Path | None, tmp_path: Path) -> None:
    """A host's plant (``--robots``) steps only its robots, and their truth columns are the single-host
    plant's, bit for bit, whatever the other robots do (they belong to another host's plant)."""
    from hil.rundir import read_truth_csv
    from plant.simulator import truth_columns

    whole = _plant_of(scenario_path, None, tmp_path, "all")
    n = whole.n
    assert whole.truth[:, 1:].any(axis=0).sum() > 8 * n  # every robot driven, moved, turned
    for s in SUBSETS[n]:
        some = _plant_of(scenario_path, s, tmp_path, "some" + "-".join(map(str, s)))
        assert some.plant.count == len(s)  # the physics of ours only
        assert some.columns == [0, *(1 + 9 * k + c for k in s for c in range(9))]
        assert np.array_equal(some.truth, whole.truth[:, some.columns]), s
    some.write(1.0, 1.0)
    columns, truth = read_truth_csv(tmp_path / f"some{'-'.join(map(str, s))}" / "truth.csv", robots=s)
    assert columns == [truth_columns(n)[c] for c in some.columns] and columns[1] == f"x{s[0]}"
    assert np.array_equal(truth, some.truth)


def test_the_real_time_plant_latches_each_robots_commands_when_it_serves_that_robot(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Robot by robot, the commands are taken just before that robot's frames go out: a command that
    arrives while the plant is still sending an earlier robot's feedback acts from this tick, so each
    robot has a whole period from its sample to its command's latch, wherever it is in the plant's order."""
    import can

    import plant.process
    from firmware_py.can_frames import FirmwareFrames
    from plant.process import PlantRig
    from protocols.can_codec import RobotCanCodec
    from runtime.rigargs import RigArgs

    scenario = load_scenario().with_overrides(duration_s=0.2, seed=3)
    (tmp_path / "scenario.toml").write_text(scenario.to_toml())
    args = RigArgs(tmp_path / "scenario.toml", tmp_path, "realtime", 1, "socketcand", 1, "vcan")
    n = scenario.robot_count
    plant_buses = [can.Bus(interface="virtual", channel=f"latch-{k}") for k in range(n)]
    firmware_buses = [can.Bus(interface="virtual", channel=f"latch-{k}") for k in range(n)]
    codec = RobotCanCodec.load_file()
    frames = [FirmwareFrames(codec) for _ in range(n)]  # each robot's own (its command counter)
    sent = plant.process.send_frames

    def send_then_next_robot_commands(bus: can.BusABC, batch: list[tuple[int, bytes, bool]]) -> None:
        sent(bus, batch)
        k = plant_buses.index(bus)
        if k + 1 < n:  # robot k+1's command arrives while robot k is being served
            for arb, data in frames[k + 1].command_frames(1.0 + k, -1.0 - k):
                firmware_buses[k + 1].send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    monkeypatch.setattr(plant.process, "send_frames", send_then_next_robot_commands)
    rig = PlantRig(args, buses=plant_buses)
    try:
        rig.send_feedback(0, latch_commands=True)
        assert rig.missing == [1] + [0] * (n - 1)  # robot 0 was served first: nothing had come yet
        outputs = [driver.output(0) for driver in rig.drivers]
        assert [round(v[0], 3) for v in outputs[1:]] == [1.0 + k for k in range(n - 1)]
        rig.send_feedback(1, latch_commands=True)  # robot 0's command of tick 0 was never sent
        assert rig.missing == [2] + [0] * (n - 1)
        # the round trip, from a robot's sample of tick 0 out to its next command's arrival (its stamp)
        assert [s.count for s in rig.latency] == [0] + [1] * (n - 1)
        assert all(0 < s.summary()["max_us"] < 1e5 for s in rig.latency[1:])
    finally:
        rig.close()
        for bus in firmware_buses:
            bus.shutdown()
