"""Scenario parsing: the default is valid; bad input is refused naming key, unit and range."""

from __future__ import annotations

import re
import tomllib

import pytest

from runtime.scenario import (
    _BASELINE,
    _DRIVERS,
    _FIRMWARE,
    _MAVLINK,
    GAIN_KEYS,
    SEED_RANGE,
    ScenarioError,
    check_seed,
    load_scenario,
    parse_scenario,
)


def _default_text() -> str:
    from importlib import resources

    return resources.files("runtime").joinpath("scenarios/default.toml").read_text(encoding="utf-8")


def test_default_scenario_meets_the_issue() -> None:
    s = load_scenario()
    assert s.robot_count == 5 and s.duration_s == 60.0 and s.control_rate_hz == 500.0
    assert (s.bounds.l_min_m, s.bounds.l_max_m, s.bounds.l_p_m) == (0.3, 2.0, 0.6)
    assert all(abs(s.target(f.index).l_d_m - 1.0) < 1e-6 for f in s.followers)
    import math

    pts = s.initial_points()
    starts = [math.dist(pts[i], pts[j]) for i in range(5) for j in range(i + 1, 5)]
    assert any(d >= s.bounds.l_max_m for d in starts)  # some pair starts out of range (objective ii)


def test_resolved_scenario_round_trips() -> None:
    s = load_scenario()
    again = parse_scenario(s.to_toml())
    assert again == s
    assert tomllib.loads(s.to_toml())["gains"]["k4"] == s.gains.k4


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace("L_max_m = 2.0", "L_max_m = 2.0\nL_mux_m = 3.0"),
     "unknown scenario key 'geometry.L_mux_m'"),
    (lambda t: t.replace("duration_s = 60.0", "duration_s = -5.0"),
     r"'duration_s' = -5.0 is out of range \[0.1, 3600.0\] s"),
    (lambda t: t.replace("bus_voltage_v = 12.0", "bus_voltage_v = \"12\""),
     r"'robot.bus_voltage_v' must be a number in range \[1.0, 60.0\] V; got '12'"),
    (lambda t: t.replace('controller = "fuzzy_dsc"', 'controller = "pid"'), "must be one of fuzzy_dsc"),
    (lambda t: t.replace("exchange_rate_hz = 50.0", "exchange_rate_hz = 45.0"), "exchange_rate_hz"),
    (lambda t: t.replace("parent = 1", "parent = 3"), "cycle"),
    (lambda t: t.replace("parent = 2", "parent = 9"), "names no robot"),
    (lambda t: t.replace("initial_pose = [1.912, -0.248, 0.5]", "initial_pose = [-3.0, -0.248, 0.5]"),
     "must start connected"),
    (lambda t: t.replace("slot_m = [-0.70710678, 0.70710678]", "slot_m = [-2.5, 0.70710678]"),
     "outside \\(L_min, L_max\\)"),
    (lambda t: t.replace("initial_pose = [1.912, -0.248, 0.5]", "initial_pose = [1.912, 0.5]"),
     "list of 3 numbers"),
    (lambda t: t.replace("L_p_m = 0.6", "L_p_m = 2.6"),
     r"geometry.L_min_m < geometry.L_p_m < geometry.L_max_m \[m\]; "
     r"got L_min_m = 0.3, L_p_m = 2.6, L_max_m = 2.0"),
    (lambda t: t.split("[[followers]]")[0], "at least one"),
    (lambda t: t.replace("[geometry]", "[geometry"), "not valid TOML"),
    (lambda t: t.replace("mass_kg = 5.0\n", ""), "missing scenario key 'robot.mass_kg' \\(kg\\)"),
])
def test_bad_scenarios_are_refused_with_a_clear_message(edit, message: str) -> None:  # noqa: ANN001
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(edit(_default_text()))


def test_missing_file_is_a_scenario_error(tmp_path) -> None:  # noqa: ANN001
    with pytest.raises(ScenarioError, match="cannot read scenario file"):
        load_scenario(tmp_path / "nope.toml")


def test_non_utf8_file_is_a_scenario_error_and_exit_status_2(tmp_path) -> None:  # noqa: ANN001
    from hil.cli import main

    bad = tmp_path / "b.toml"
    bad.write_bytes(b"\xff\xfe")
    with pytest.raises(ScenarioError, match=r"cannot read scenario file .*b\.toml: not UTF-8 text"):
        load_scenario(bad)
    assert main(["run", "--scenario", str(bad), "--mode", "inprocess", "--out", str(tmp_path / "o")]) == 2


@pytest.mark.parametrize(("old", "new", "message"), [
    # The leader starts on its path (h at (3, 0)); follower 3's h lands at (2.9, 0).
    ("initial_pose = [1.446, -1.416, -1.0]", "initial_pose = [2.8, 0.0, 0.0]",
     r"^followers\[2\] \(robot 3\) and the leader \(robot 0\) start 0.10 m apart \(offset points h\), "
     r"at or below geometry.L_min_m = 0.3 m"),
    # Follower 4's h 0.2 m from follower 2's (h2 = 3.642 + 0.1 cos 2, -1.391 + 0.1 sin 2).
    ("initial_pose = [4.264, -2.393, 1.2]", "initial_pose = [3.3004, -1.3001, 0.0]",
     r"^followers\[3\] \(robot 4\) and followers\[1\] \(robot 2\) start 0.20 m apart"),
])
def test_robots_starting_at_or_below_l_min_are_refused(old: str, new: str, message: str) -> None:
    text = _default_text()
    assert old in text
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(text.replace(old, new))


def test_start_separation_is_measured_on_offset_points() -> None:
    # Axle centres 0.35 m apart (> L_min) but facing each other: h points 0.15 m apart.
    text = _default_text().replace("initial_pose = [1.446, -1.416, -1.0]",
                                   "initial_pose = [3.0, 0.25, -1.5707963]")
    with pytest.raises(ScenarioError, match=r"robot 3\) and the leader \(robot 0\) start 0.15 m apart"):
        parse_scenario(text)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace("seed = 1\n", "seed = 1\nsped = 2\n"),
     r"^unknown scenario key 'sped' \(known keys: bearing_frame, .*\); did you mean 'seed'\?$"),
    (lambda t: t.replace("[geometry]", "[geometyr]"),
     r"^unknown scenario key 'geometyr' \(known keys: .*; known sections: \[geometry\], \[robot\], .*"
     r"\[\[followers\]\], \[\[faults\]\]\); did you mean 'geometry'\?$"),
    (lambda t: t.replace("steps = 2", "steps = 1.5"),
     r"^scenario key 'disturbance.steps' must be an integer in range \[0, 100\]; got 1.5$"),
    (lambda t: t.replace("centre_m = [0.0, 0.0]", "centre_m = [0.0, \"x\"]"),
     r"^scenario key 'leader_path.centre_m' must be a list of 2 numbers in range "
     r"\[-1000000.0, 1000000.0\] m; got \[0.0, 'x'\]$"),
    (lambda t: t.replace("centre_m = [0.0, 0.0]", "centre_m = [0.0, nan]"),
     r"^scenario key 'leader_path.centre_m' entries must be finite numbers in range "
     r"\[-1000000.0, 1000000.0\] m; got \[0.0, nan\]$"),
    (lambda t: t.replace("seed = 1\n", "seed = 99999999999\n"),
     r"^scenario key 'seed' = 99999999999 is out of range \[0, 4294967295\]$"),
])
def test_messages_are_one_clean_line(edit, message: str) -> None:  # noqa: ANN001
    with pytest.raises(ScenarioError, match=message) as caught:
        parse_scenario(edit(_default_text()))
    text = str(caught.value)
    assert "\n" not in text and "None" not in text and "'." not in text and " , " not in text


@pytest.mark.parametrize("seed", [-1, 99999999999, SEED_RANGE[1] + 1, 1.5, True])
def test_seed_override_is_checked_against_the_scenario_range(seed: object) -> None:
    with pytest.raises(ScenarioError, match=r"--seed.*'seed'.*\[0, 4294967295\]"):
        load_scenario().with_overrides(seed=seed)


def test_seed_range_is_the_one_the_scenario_key_accepts() -> None:
    s = load_scenario().with_overrides(seed=SEED_RANGE[1])
    assert parse_scenario(s.to_toml()).seed == SEED_RANGE[1]  # what the run directory writes reloads
    assert load_scenario().with_overrides(seed=SEED_RANGE[0]).seed == 0
    with pytest.raises(ScenarioError, match="out of range"):
        parse_scenario(s.to_toml().replace(f"seed = {SEED_RANGE[1]}", f"seed = {SEED_RANGE[1] + 1}"))
    assert check_seed(7, "--start-seed") == 7
    with pytest.raises(ScenarioError, match=r"^--start-seed must be an integer in range \[0, 4294967295\]; got -3$"):
        check_seed(-3, "--start-seed")


def test_cli_seed_override_out_of_range_exits_2(tmp_path) -> None:  # noqa: ANN001
    from hil.cli import main

    assert main(["run", "--seed", "-1", "--mode", "inprocess", "--out", str(tmp_path / "o")]) == 2


def test_template_lists_the_optional_sections_with_their_defaults() -> None:
    text = _default_text()
    line = re.compile(r"^# (\[\w+\](\s+#.*)?|\w+ = .*)$")
    uncommented = "\n".join(ln[2:] if line.match(ln) else ln for ln in text.splitlines())
    raw = tomllib.loads(uncommented)
    assert tomllib.loads(text).keys().isdisjoint({"gains", "firmware", "baseline", "mavlink", "drivers"})
    for section, spec in (("gains", GAIN_KEYS), ("firmware", _FIRMWARE), ("baseline", _BASELINE),
                          ("mavlink", _MAVLINK), ("drivers", _DRIVERS)):
        assert set(raw[section]) == set(spec) - {"signing_key_hex"}, section
    assert "signing_key_hex" in text
    assert parse_scenario(uncommented) == load_scenario()  # the listed values are the defaults


@pytest.mark.parametrize(("old", "new", "message"), [
    # Followers 1 and 2 start connected (1.94 m apart); slots 1.95 m apart is beyond L_max - margin = 1.9 m.
    ("slot_m = [-0.70710678, -0.70710678]", "slot_m = [-0.70710678, -1.24289322]",
     r"^followers\[1\] \(robot 2\) and followers\[0\] \(robot 1\) start connected \(1.942 m apart\) but their "
     r"slots are 1.950 m apart, outside \(L_min \+ margin, L_max - margin\) = \(0.4, 1.9\) m"),
    # Followers 3 and 4 start 2.91 m apart (out of range); slots 0.5 m apart is at or below L_p = 0.6 m.
    ("slot_m = [-1.67303261, -0.44828773]", "slot_m = [-1.67303261, -0.05171227]",
     r"^followers\[3\] \(robot 4\) and followers\[2\] \(robot 3\) start out of range \(2.912 m apart\) but their "
     r"slots are 0.500 m apart, at or below geometry.L_p_m = 0.6 m"),
    ("slot_m = [-1.67303261, -0.44828773]", "slot_m = [-1.67303261, 0.24828773]",
     r"^followers\[3\] \(robot 4\) and followers\[2\] \(robot 3\): their slots are 0.200 m apart, at or below "
     r"geometry.L_min_m = 0.3 m"),
])
def test_formations_that_contradict_their_constraints_are_refused(old: str, new: str, message: str) -> None:
    text = _default_text()
    assert text.count(old) == 1
    with pytest.raises(ScenarioError, match=message) as caught:
        parse_scenario(text.replace(old, new))
    assert "\n" not in str(caught.value)


def test_shipped_scenarios_load_and_every_leader_path_kind_round_trips() -> None:
    from pathlib import Path

    from runtime.scenario import speed_warnings

    kinds = set()
    for path in sorted((Path(__file__).parents[1] / "runtime" / "scenarios").glob("*.toml")):
        s = load_scenario(path)
        kinds.add(tomllib.loads(s.to_toml())["leader_path"]["kind"])
        assert parse_scenario(s.to_toml()) == s, path.name
        assert speed_warnings(s) == [], path.name  # shipped scenarios ask no follower for the impossible
    assert kinds == {"circle", "line", "waypoints", "lemniscate"}


@pytest.mark.parametrize(("section", "message"), [
    ('kind = "spiral"', r"^scenario key 'leader_path.kind' must be one of circle, line, waypoints, lemniscate"),
    ('kind = "line"\nstart_m = [0.0, 0.0]\nheading_rad = 0.0\nspeed_m_s = 0.3\nramp_s = 3.0\nradius_m = 3.0',
     r"^unknown scenario key 'leader_path.radius_m' \(known keys: heading_rad, kind, ramp_s, speed_m_s, start_m\)"),
    ('kind = "waypoints"\nstart_m = [0.0, 0.0]\nwaypoints_m = [[1.0, 0.0], [2.0]]\nspeed_m_s = 0.3\nramp_s = 3.0',
     r"^scenario key 'leader_path.waypoints_m\[1\]' must be a list of 2 numbers in range \[-1000000.0, 1000000.0\] m"),
    ('kind = "waypoints"\nstart_m = [0.0, 0.0]\nwaypoints_m = []\nspeed_m_s = 0.3\nramp_s = 3.0',
     r"^scenario key 'leader_path.waypoints_m' must be a non-empty list of \[x, y\] points"),
    ('kind = "lemniscate"\ncentre_m = [0.0, 0.0]\nspeed_m_s = 0.3\nramp_s = 3.0',
     r"^missing scenario key 'leader_path.half_width_m' \(m\)$"),
])
def test_leader_path_keys_are_those_of_its_kind(section: str, message: str) -> None:
    text = _default_text()
    old = text[text.index("[leader_path]"):text.index("# Followers 1..4")]
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(text.replace(old, f"[leader_path]\n{section}\n\n"))


def test_a_follower_asked_to_outrun_its_wheels_is_warned_about() -> None:
    from runtime.scenario import speed_warnings

    fast = _default_text().replace("speed_m_s = 0.3", "speed_m_s = 0.6")
    warnings = speed_warnings(parse_scenario(fast).with_overrides(bearing_frame="leader"))
    # Twice the speed in leader mode: the followers outside the turn need more than their wheels give.
    assert warnings and all(re.match(r"^follower [1-4] needs [0-9.]+ rad/s at a wheel \(slot speed [0-9.]+ m/s\) "
                                     r"at t = [0-9.]+ s near \(-?[0-9.]+, -?[0-9.]+\) m, above "
                                     r"gains.wheel_speed_limit_rad_s = 9 rad/s", w) for w in warnings), warnings
    assert speed_warnings(load_scenario()) == []
