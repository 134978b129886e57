"""Firmware commands a ground station can give: arm/disarm, hold, gains, missions; the waypoint path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.firmware import FirmwareCore, WheelFeedbackSample
from firmware_py.paths import WaypointPath
from runtime.fleet import firmware_config
from runtime.scenario import load_scenario

SCENARIO = load_scenario()


def _cores() -> list[FirmwareCore]:
    return [FirmwareCore(firmware_config(SCENARIO, k)) for k in range(SCENARIO.robot_count)]


def _run(cores: list[FirmwareCore], ticks: int, start: int = 0) -> list[tuple[float, float]]:
    published = {k: c.initial_state() for k, c in enumerate(cores)}
    outs = []
    for tick in range(start, start + ticks):
        fb = WheelFeedbackSample(30 * tick, 30 * tick, 0.2, 0.2)
        outs = [(o.right_v, o.left_v) for o in (c.step(tick, tick * 0.002, fb, published) for c in cores)]
    return outs


def test_disarmed_firmware_outputs_zero_and_restarts_when_armed() -> None:
    cores = _cores()
    _run(cores, 5)
    cores[1].set_armed(False)
    assert _run(cores, 5, 5)[1] == (0.0, 0.0)
    cores[1].set_armed(True)
    assert _run(cores, 2, 10)[1] != (0.0, 0.0)


def test_set_gain_changes_the_controller_and_refuses_bad_values() -> None:
    a, b = _cores(), _cores()
    _run(a, 3)
    _run(b, 3)
    b[1].set_gain("k3", 2.0 * SCENARIO.gains.k3)
    assert b[1].config.gains.k3 == 2.0 * SCENARIO.gains.k3
    assert _run(a, 3, 3)[1] != _run(b, 3, 3)[1]
    with pytest.raises(ValueError, match="k4"):
        b[1].set_gain("k4", -1.0)
    with pytest.raises(ValueError, match="no gain"):
        b[1].set_gain("warp", 1.0)


def test_leader_follows_waypoints_and_hold_freezes_its_reference() -> None:
    leader = _cores()[0]
    path = leader.follow_waypoints([(3.0, 1.0), (2.0, 2.0)], t_s=1.0)
    assert leader.mission is path
    with pytest.raises(ValueError, match="only the leader"):
        _cores()[1].follow_waypoints([(0.0, 0.0)], 0.0)
    leader._last_t_s = 5.0
    leader.set_hold(True)
    frozen = leader._reference(5.0), leader._reference(50.0)
    assert (frozen[0].hx_m, frozen[0].hy_m) == (frozen[1].hx_m, frozen[1].hy_m)
    assert frozen[1].hvx_m_s == 0.0 and frozen[1].hvy_m_s == 0.0


def test_waypoint_path_passes_every_waypoint_and_starts_and_ends_at_rest() -> None:
    waypoints = [(2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.5)]
    path = WaypointPath((0.0, 0.0), waypoints, speed_m_s=0.2, t_start_s=3.0)
    start, end = path.sample(3.0), path.sample(3.0 + path.length_m / 0.2 + 2.5)
    assert (start.hx_m, start.hy_m) == (0.0, 0.0) and math.hypot(start.hvx_m_s, start.hvy_m_s) == 0.0
    assert (end.hx_m, end.hy_m) == pytest.approx(waypoints[-1], abs=1e-9)
    assert math.hypot(end.hvx_m_s, end.hvy_m_s) == 0.0
    times = np.arange(3.0, 3.0 + path.length_m / 0.2 + 3.0, 0.002)
    pts = np.array([(s.hx_m, s.hy_m) for s in map(path.sample, times)])
    for wp in waypoints:
        assert np.min(np.hypot(pts[:, 0] - wp[0], pts[:, 1] - wp[1])) < 1e-3
    speeds = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1])) / 0.002
    assert speeds.max() <= 0.2 * 1.01
    # Velocity matches the motion (the reference's feed-forward is consistent).
    s = path.sample(10.0)
    ahead = path.sample(10.001)
    assert ((ahead.hx_m - s.hx_m) / 0.001, (ahead.hy_m - s.hy_m) / 0.001) == pytest.approx(
        (s.hvx_m_s, s.hvy_m_s), abs=2e-3)


def test_waypoint_path_refuses_bad_input() -> None:
    with pytest.raises(ValueError):
        WaypointPath((0.0, 0.0), [], 0.2, 0.0)
    with pytest.raises(ValueError):
        WaypointPath((0.0, 0.0), [(math.nan, 1.0)], 0.2, 0.0)


def test_a_partner_gone_stale_is_named_and_flagged_in_the_published_state() -> None:
    """Robot 3's parent (robot 1) stops publishing: after the neighbour timeout robot 3 names it
    as lost and flags NEIGHBOUR_STALE and HOLD; when it comes back, both clear. (The compiled
    build once crashed on this path: frozenset minus dict keys is a set at run time.)"""
    import dataclasses

    from protocols.neighbour import NeighbourStatus

    cores = _cores()
    published = {k: c.initial_state() for k, c in enumerate(cores)}
    fb = WheelFeedbackSample(0, 0, 0.0, 0.0)
    stale_at = round(SCENARIO.neighbour_timeout_s / 0.002) + 2  # robot 1's state (stamped 0) is too old
    for tick in range(stale_at):
        cores[3].step(tick, tick * 0.002, fb, {k: st for k, st in published.items() if k != 1})
    assert cores[3].lost_neighbours == (1,)
    status = cores[3].published_state().status
    assert status & NeighbourStatus.NEIGHBOUR_STALE and status & NeighbourStatus.HOLD
    back = {**published, 1: dataclasses.replace(published[1], stamp_ns=stale_at * 2_000_000)}
    cores[3].step(stale_at, stale_at * 0.002, fb, back)
    assert cores[3].lost_neighbours == ()
    status = cores[3].published_state().status
    assert not status & NeighbourStatus.NEIGHBOUR_STALE and not status & NeighbourStatus.HOLD
