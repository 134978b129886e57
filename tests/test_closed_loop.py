"""Closed loop in-process: determinism, the run directory contract, and the objectives."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.inprocess import run_inprocess
from hil.metrics import evaluate
from hil.rundir import read_truth_csv, write_run_directory
from plant.simulator import truth_columns
from runtime.scenario import load_scenario, parse_scenario


def test_inprocess_runs_are_deterministic_and_seed_dependent() -> None:
    s = load_scenario().with_overrides(duration_s=1.0)
    a, b = run_inprocess(s, progress=False), run_inprocess(s, progress=False)
    assert np.array_equal(a.truth, b.truth)
    c = run_inprocess(s.with_overrides(seed=2), progress=False)
    assert not np.array_equal(a.truth, c.truth)


def test_run_directory_contract(tmp_path) -> None:  # noqa: ANN001
    s = load_scenario().with_overrides(duration_s=1.0)
    record = run_inprocess(s, progress=False)
    summary = write_run_directory(record, tmp_path, plots=True)
    for name in ("summary.json", "truth.csv", "scenario.toml", "report.md", "trajectories.png",
                 "distances.png", "bearing_errors.png", "wheels.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    columns, truth = read_truth_csv(tmp_path / "truth.csv")
    assert columns == truth_columns(5)
    assert columns[:10] == ["t", "x0", "y0", "theta0", "w0_r", "w0_l", "i0_r", "i0_l", "u0_r", "u0_l"]
    assert truth.shape == (s.ticks, 1 + 9 * 5)
    assert np.array_equal(truth, record.truth)  # written at full precision
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == summary
    assert set(on_disk["geometry"]) == {"L_min_m", "L_max_m", "L_p_m", "offset_d_m", "bus_voltage_v"}
    assert on_disk["mode"] == "inprocess" and on_disk["seed"] == s.seed
    formation = [e for e in on_disk["edges"] if e["kind"] == "formation"]
    assert len(formation) == 4 and all("l_d_m" in e and "phi_d_rad" in e for e in formation)
    assert {e["kind"] for e in on_disk["edges"]} <= {"formation", "connectivity", "collision"}
    assert load_scenario(tmp_path / "scenario.toml") == s


@pytest.mark.slow
def test_default_scenario_meets_the_three_objectives_from_truth() -> None:
    """25 s of the default scenario: (i) and (ii) never violated, (iii) after 20 s within
    0.02 m / 0.02 rad, voltage off its limits after 2 s (all measured from truth)."""
    s = load_scenario().with_overrides(duration_s=25.0)
    record = run_inprocess(s, progress=False)
    result = evaluate(s, record.truth)
    o = result["objectives"]
    assert o["i_connectivity"]["pass"] and o["i_connectivity"]["pairs"] >= 5
    assert o["ii_collision"]["pass"] and o["ii_collision"]["pairs"] >= 1
    assert o["iii_formation"]["max_distance_error_m"] < 0.02
    assert o["iii_formation"]["max_bearing_error_rad"] < 0.02
    assert o["voltage"]["saturated_fraction"] < 0.01 and o["voltage"]["limit_to_limit_flips"] == 0
    assert result["all_pass"]
    assert result["stalls"] == []  # the followers pass their collision pairs without a deadlock


def test_metrics_fail_when_the_truth_violates_a_bound() -> None:
    """The evaluation is not a rubber stamp: push follower 1 onto the leader in the truth."""
    s = load_scenario().with_overrides(duration_s=1.0)
    truth = run_inprocess(s, progress=False).truth.copy()
    truth[-1, 1 + 9 * 1 + 0] = truth[-1, 1 + 0]  # x1 := x0
    truth[-1, 1 + 9 * 1 + 1] = truth[-1, 1 + 1]  # y1 := y0
    truth[-1, 1 + 9 * 1 + 2] = truth[-1, 1 + 2]  # same heading: the offset points coincide
    o = evaluate(s, truth)["objectives"]
    assert not o["i_connectivity"]["pass"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["line", "waypoints", "lemniscate", "husky", "swap", "column_reverse", "crossing"])
def test_each_shipped_scenario_meets_every_objective(name: str) -> None:
    """The shipped scenario of each leader-path kind, the heavier robot, and the three in which
    followers must pass each other or the leader (side-passing), default gains: its first 30 s,
    so (iii) is judged on 20-30 s (the suite's time budget; the whole 60 s runs are measured with
    ``formation-sil run`` / ``montecarlo``, figures in the README)."""
    from pathlib import Path

    shipped = Path(__file__).parents[1] / "runtime" / "scenarios" / f"{name}.toml"
    s = load_scenario(shipped).with_overrides(duration_s=30.0)
    result = evaluate(s, run_inprocess(s, progress=False).truth)
    assert result["all_pass"], {k: v.get("pass") for k, v in result["objectives"].items()}


def _mirrored_wedge() -> str:
    """The default scenario with each follower started on its mirror partner's side, heading as the leader."""
    from importlib import resources

    text = resources.files("runtime").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    for old, new in (("[1.912, -0.248, 0.5]", "[3.707, -0.807, 1.5707963]"),
                     ("[3.642, -1.391, 2.0]", "[2.293, -0.807, 1.5707963]"),
                     ("[1.446, -1.416, -1.0]", "[3.448, -1.773, 1.5707963]"),
                     ("[4.264, -2.393, 1.2]", "[2.552, -1.773, 1.5707963]")):
        assert f"initial_pose = {old}" in text
        text = text.replace(f"initial_pose = {old}", f"initial_pose = {new}")
    return text


@pytest.mark.slow
def test_followers_that_must_pass_each_other_head_on_stall_without_side_passing_and_it_is_reported() -> None:
    """The wedge with each follower started on its mirror partner's side, heading as the leader,
    side-passing off (k_pass = 0): followers 1 and 2 meet head-on and their barriers balance (the
    deadlock of barrier methods); the run says so. With the rule on, they pass (next test)."""
    s = parse_scenario(_mirrored_wedge() + "\n[gains]\nk_pass = 0.0\n").with_overrides(duration_s=12.0)
    result = evaluate(s, run_inprocess(s, progress=False).truth)
    stalled = {st["robot"]: st for st in result["stalls"]}
    assert set(stalled) >= {1, 2}, result["stalls"]
    assert stalled[1]["held_off_by"] == [2] and stalled[2]["held_off_by"] == [1]
    assert stalled[1]["error_m"] > 0.5 and stalled[1]["to_s"] - stalled[1]["from_s"] >= 5.0


@pytest.mark.slow
def test_with_side_passing_the_mirrored_wedge_reaches_its_slots() -> None:
    """The same start with the rule on (the default k_pass): every pair passes, (i) and (ii) hold
    throughout, and by 40 s every follower is within 2 cm (distance plus bearing arc) of its slot.
    Measured: robots 1 and 2 pass by 8 s; 3 and 4, which must pass each other while their parents
    swap, by about 30 s (flagged as a stall while they do)."""
    from hil.metrics import TruthView, frame_heading

    s = parse_scenario(_mirrored_wedge()).with_overrides(duration_s=40.0)
    truth = run_inprocess(s, progress=False).truth
    result = evaluate(s, truth)
    assert result["objectives"]["i_connectivity"]["pass"] and result["objectives"]["ii_collision"]["pass"]
    view = TruthView.of(truth, s.robot_count)
    hx, hy = view.points(s.offset_m)
    heading = frame_heading(s, view.t[-1:])[0]
    for f in s.followers:
        target = s.target(f.index)
        dx, dy = hx[-1, f.parent] - hx[-1, f.index], hy[-1, f.parent] - hy[-1, f.index]
        bearing = math.remainder(math.atan2(dy, dx) - target.bearing_rad - heading, math.tau)
        assert abs(math.hypot(dx, dy) - target.l_d_m) + target.l_d_m * abs(bearing) < 0.02, f.index
