"""Leader paths: each starts at rest, moves smoothly, and its velocity and heading rate match its motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.paths import CirclePath, LemniscatePath, LinePath, PathSample, WaypointPath

PATHS = {
    "circle": CirclePath(0.0, 0.0, 3.0, 0.3, 3.0),
    "line": LinePath(1.0, -2.0, 0.5, 0.3, 3.0),
    "lemniscate": LemniscatePath(0.5, 0.5, 4.0, 0.25, 3.0, rotation_rad=0.3),
    "waypoints": WaypointPath((0.0, 0.0), [(4.0, 1.0), (8.0, 0.0), (12.0, 1.5)], 0.25, 0.0, 3.0),
    "waypoints with stops": WaypointPath((0.0, 0.0), [(4.0, 1.0), (8.0, 0.0), (12.0, 1.5)], 0.25, 0.0, 3.0,
                                         stop_s=3.0),
}
DT = 0.002


def _track(path: object, until_s: float) -> tuple[np.ndarray, list[PathSample]]:
    times = np.arange(0.0, until_s, DT)
    return times, [path.sample(float(t)) for t in times]  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", sorted(PATHS))
def test_a_path_starts_at_rest_and_its_velocity_and_heading_rate_match_its_motion(name: str) -> None:
    path = PATHS[name]
    _times, samples = _track(path, 80.0)
    xy = np.array([(s.hx_m, s.hy_m) for s in samples])
    v = np.array([(s.hvx_m_s, s.hvy_m_s) for s in samples])
    heading = np.unwrap([s.heading_rad for s in samples])
    rate = np.array([s.heading_rate_rad_s for s in samples])
    assert np.hypot(*v[0]) == 0.0  # from rest
    moved = np.diff(xy, axis=0) / DT
    mean_v = 0.5 * (v[1:] + v[:-1])
    assert np.max(np.hypot(*(moved - mean_v).T)) < 5e-3  # the feed-forward is the motion
    speed = np.hypot(*v.T)
    assert speed.max() <= path.speed_m_s * (1 + 1e-9)
    assert np.max(np.abs(np.diff(heading))) < 0.01  # the heading never steps (leader-frame formations)
    moving = speed[1:] > 0.05
    measured_rate = np.diff(heading) / DT
    assert np.max(np.abs(measured_rate - 0.5 * (rate[1:] + rate[:-1]))[moving]) < 0.02


def test_line_and_lemniscate_geometry() -> None:
    line = PATHS["line"].sample(100.0)
    s = 0.3 * (0.5 * 3.0 + 100.0 - 3.0)
    assert (line.hx_m, line.hy_m) == pytest.approx((1.0 + s * math.cos(0.5), -2.0 + s * math.sin(0.5)))
    lem = LemniscatePath(0.0, 0.0, 4.0, 0.25, 3.0)
    start = lem.sample(0.0)
    assert (start.hx_m, start.hy_m) == pytest.approx((0.0, 0.0), abs=1e-12)  # the crossing point
    _times, samples = _track(lem, 2 * (lem.length_m / 0.25 + 1.5))
    xs = [p.hx_m for p in samples]
    assert max(xs) == pytest.approx(4.0, abs=1e-3) and min(xs) == pytest.approx(-4.0, abs=1e-3)
    # The sharpest turn, at the tips, has radius a / 3.
    assert max(abs(p.heading_rate_rad_s) for p in samples) == pytest.approx(0.25 / (4.0 / 3.0), rel=1e-3)
    back = lem.sample(lem.length_m / 0.25 + 1.5)  # one whole loop after the ramp's start
    assert (back.hx_m, back.hy_m) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_waypoint_stops_rest_at_every_waypoint_for_the_stop_time() -> None:
    path = PATHS["waypoints with stops"]
    times, samples = _track(path, 120.0)
    speed = np.array([math.hypot(p.hvx_m_s, p.hvy_m_s) for p in samples])
    for wp in path.waypoints:
        near = np.array([math.dist((p.hx_m, p.hy_m), wp) < 1e-9 for p in samples])
        assert near.any(), wp
        assert np.all(speed[near] < 1e-6)
        at_rest_s = np.sum(near & (speed == 0.0)) * DT
        assert at_rest_s == pytest.approx(3.0, abs=0.01) or wp == path.waypoints[-1]
    assert not np.any(speed[times < 1.0] > path.speed_m_s)


def test_paths_refuse_bad_parameters() -> None:
    with pytest.raises(ValueError):
        LinePath(0.0, 0.0, 0.0, -1.0, 3.0)
    with pytest.raises(ValueError):
        LemniscatePath(0.0, 0.0, 0.0, 0.3, 3.0)
    with pytest.raises(ValueError):
        WaypointPath((0.0, 0.0), [(1.0, 0.0)], 0.3, 0.0, stop_s=-1.0)


def test_a_repeated_waypoint_keeps_the_mission_numbering() -> None:
    # A mission's items are numbered as given: a waypoint that repeats the one before it (or the
    # start) is reached with it, and the last item is still the path's end.
    path = WaypointPath((0.0, 0.0), [(0.0, 0.0), (2.0, 0.0), (2.0, 0.0), (2.0, 2.0)], 0.3, 0.0, stop_s=1.0)
    arcs = path.waypoint_arc_m
    assert len(arcs) == 5 and arcs[1] == 0.0 and arcs[2] == arcs[3] > 0.0 and arcs[4] == path.length_m
    assert path.distance(1e4) == path.length_m


def test_waypoints_far_beyond_the_others_do_not_break_the_spline() -> None:
    # Knots that float64 cannot tell apart (a waypoint 1e17 m away beside 4 m legs): finite samples.
    path = WaypointPath((0.0, 0.0), [(1e17, 1.0), (8.0, 0.0), (12.0, 1.5)], 1.0, 0.0)
    for t in (0.0, 1.0, 10.0):
        assert all(math.isfinite(v) for v in path.sample(t))
