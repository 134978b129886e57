"""The timing verdict: which side of a real-time run kept its deadlines, the rig's or the firmware's."""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest

from hil.inprocess import RunRecord, run_inprocess
from hil.rundir import reevaluate_run_directory, write_run_directory
from hil.timing_verdict import timing_verdict, verdict_lines
from runtime.scenario import load_scenario

PERIOD_NS = 2_000_000  # 500 Hz: limits 500 us (T/4) and 1,000 us (T/2)


def _timing(robots: int = 2) -> dict[str, Any]:
    """A real-time run in which both sides kept every deadline."""
    return {
        "plant": {"ticks": 10_000, "late_ticks": 0, "tick_lateness_us": {"p99_us": 60.0},
                  "can_send_us": {"p99_us": 310.0}, "missing_commands": [20] * robots},
        "robots": [{"robot": k, "ticks": 10_000, "overruns": 10, "rig_late_feedback_cycles": 3,
                    "wake_lateness_us": {"p99_us": 240.0}, "feedback_to_voltage_us": {"p99_us": 700.0}}
                   for k in range(robots)],
    }


def _failed(verdict: dict[str, Any], side: str) -> list[str]:
    return [c["name"] for c in verdict[side]["checks"] if c["pass"] is not True]


def test_both_sides_kept_their_deadlines() -> None:
    v = timing_verdict(_timing(), "realtime", PERIOD_NS)
    assert v["applicable"] and v["rig"]["kept"] and v["firmware"]["kept"]
    assert {c["side"] for c in v["rig"]["checks"]} == {"rig"}
    assert len(v["firmware"]["checks"]) == 2 * 4 and len(v["rig"]["checks"]) == 3 + 2


def test_a_late_plant_and_late_feedback_are_the_rigs_misses_not_the_firmwares() -> None:
    timing = _timing()
    timing["plant"]["tick_lateness_us"]["p99_us"] = 501.0  # just over T/4
    timing["robots"][1]["rig_late_feedback_cycles"] = 11  # 0.11 % > 0.1 %
    v = timing_verdict(timing, "realtime", PERIOD_NS)
    assert not v["rig"]["kept"] and v["firmware"]["kept"]
    assert _failed(v, "rig") == ["plant tick lateness p99", "robot 1 feedback delivered late"]
    text = "\n".join(verdict_lines(v))
    assert "The rig (plant, CAN medium, scheduling) **missed**: 2 of 5 checks; its misses are the rig's" in text
    assert "plant tick lateness p99: 501 us (limit 500 us)" in text
    assert "The firmware **kept its deadlines**" in text


def test_firmware_overruns_latency_and_missing_commands_are_the_firmwares() -> None:
    timing = _timing()
    timing["robots"][0]["overruns"] = 51  # 0.51 % > 0.5 %
    timing["robots"][1]["feedback_to_voltage_us"]["p99_us"] = 1_200.0  # > T/2
    timing["plant"]["missing_commands"] = [20, 101]  # robot 1: 1.01 % of plant ticks > 1 %
    v = timing_verdict(timing, "realtime", PERIOD_NS)
    assert v["rig"]["kept"] and not v["firmware"]["kept"]
    assert _failed(v, "firmware") == ["robot 0 overruns", "robot 1 feedback to voltage p99",
                                      "robot 1: plant ticks without a new command"]
    assert "its misses are the firmware's own (the rig kept its side)" in "\n".join(verdict_lines(v))


def test_limits_scale_with_the_period() -> None:
    timing = _timing()
    timing["robots"][0]["wake_lateness_us"]["p99_us"] = 600.0  # over 500 us at 500 Hz, within 1,250 us at 200 Hz
    assert not timing_verdict(timing, "realtime", PERIOD_NS)["firmware"]["kept"]
    assert timing_verdict(timing, "realtime", 5_000_000)["firmware"]["kept"]


def test_an_unrecorded_figure_is_not_judged_and_keeps_nothing() -> None:
    timing = copy.deepcopy(_timing())
    del timing["plant"]["tick_lateness_us"]  # a run directory from before the plant recorded it
    v = timing_verdict(timing, "realtime", PERIOD_NS)
    check = next(c for c in v["rig"]["checks"] if c["name"] == "plant tick lateness p99")
    assert check["figure"] is None and check["pass"] is None
    assert not v["rig"]["kept"] and v["firmware"]["kept"]
    assert "plant tick lateness p99: not recorded" in "\n".join(verdict_lines(v))


def _with_cpu(timing: dict[str, Any], cpu_us_per_tick: float, cpus: int) -> dict[str, Any]:
    """Every process's CPU time: the total per tick split evenly over the medium, the plant, the
    firmware and the launcher (which records the CPUs the run had)."""
    ticks = timing["plant"]["ticks"]
    each_s = cpu_us_per_tick * 1e-6 * ticks / (3 + len(timing["robots"]))
    timing["plant"]["cpu_s"] = each_s
    timing["medium"] = {"cpu_s": each_s}
    timing["launcher"] = {"cpu_s": each_s, "cpus": cpus}
    for r in timing["robots"]:
        r["cpu_s"] = each_s
    return timing


def test_a_saturated_machine_is_the_rigs_miss() -> None:
    # 3,300 us of CPU per 2 ms tick on 2 CPUs: 82.5 % of the machine, over 80 %
    v = timing_verdict(_with_cpu(_timing(), 3_300.0, cpus=2), "realtime", PERIOD_NS)
    assert not v["rig"]["kept"] and v["firmware"]["kept"]
    assert _failed(v, "rig") == ["machine load (every rig process, firmware included, on 2 CPUs)"]
    check = next(c for c in v["rig"]["checks"] if c["name"].startswith("machine load"))
    assert check["figure"] == pytest.approx(0.825) and check["limit"] == 0.8
    assert "machine load (every rig process, firmware included, on 2 CPUs): 82.50 % (limit 80.0 %)" \
        in "\n".join(verdict_lines(v))
    # the same processes on 4 CPUs: 41 %, kept; at 200 Hz on 2 CPUs: 33 %, kept
    assert timing_verdict(_with_cpu(_timing(), 3_300.0, cpus=4), "realtime", PERIOD_NS)["rig"]["kept"]
    assert timing_verdict(_with_cpu(_timing(), 3_300.0, cpus=2), "realtime", 5_000_000)["rig"]["kept"]


def test_machine_wide_stalls_are_told_beside_the_checks_not_judged() -> None:
    timing = _timing()
    timing["machine_stalls"] = {"threshold_us": 4000.0, "count": 2, "longest_us": 16_700.0, "total_us": 29_600.0,
                                "worst": [{"gap_us": 16_700.0, "after_t_s": 36.408},
                                          {"gap_us": 12_900.0, "after_t_s": 36.312}]}
    v = timing_verdict(timing, "realtime", PERIOD_NS)
    assert v["rig"]["kept"] and v["firmware"]["kept"] and v["machine_stalls"] == timing["machine_stalls"]
    text = "\n".join(verdict_lines(v))
    assert ("- Machine-wide stalls (no firmware recorded a tick for over 4 ms): 2, 30 ms in all; the longest "
            "16.7 ms after t = 36.408 s, 12.9 ms after t = 36.312 s.") in text
    timing["machine_stalls"] = {**timing["machine_stalls"], "count": 0, "longest_us": None, "total_us": 0.0,
                                "worst": []}
    assert "- Machine-wide stalls (no firmware recorded a tick for over 4 ms): none." in \
        "\n".join(verdict_lines(timing_verdict(timing, "realtime", PERIOD_NS)))
    assert timing_verdict(_timing(), "realtime", PERIOD_NS)["machine_stalls"] is None  # not recorded: not told
    assert "Machine-wide" not in "\n".join(verdict_lines(timing_verdict(_timing(), "realtime", PERIOD_NS)))


def test_the_round_trip_the_drivers_saw_is_told_per_robot_not_judged() -> None:
    timing = _timing()
    timing["plant"]["robots"] = [0, 1]
    timing["plant"]["sync_to_command_us"] = [{"count": 9_980, "p99_us": 1_196.6}, {"count": 9_980, "p99_us": 2_400.0}]
    v = timing_verdict(timing, "realtime", PERIOD_NS)
    assert v["rig"]["kept"] and v["firmware"]["kept"]  # even beyond the period: not a check of either side
    assert v["round_trip_p99_us"] == [{"robot": 0, "p99_us": 1_196.6}, {"robot": 1, "p99_us": 2_400.0}]
    assert ("- The round trip the drivers saw (a robot's sample out to its next command's arrival), p99: "
            "robot 0 1197 us, robot 1 2400 us, of a 2000 us period.") in "\n".join(verdict_lines(v))
    timing["plant"]["sync_to_command_us"] = [{"count": 0, "p99_us": None}] * 2  # recorded none (older runs)
    assert timing_verdict(timing, "realtime", PERIOD_NS)["round_trip_p99_us"] is None
    assert "round trip" not in "\n".join(verdict_lines(timing_verdict(_timing(), "realtime", PERIOD_NS)))


def test_the_firmware_under_test_is_told_apart() -> None:
    timing = _timing()
    timing["robots"][0]["overruns"] = 900  # robot 0 missed; robot 1, the one under test, kept its checks
    timing["scheduling"] = {"policy": "fifo", "focus": 1}
    v = timing_verdict(timing, "realtime", PERIOD_NS)
    assert v["focus"] == {"robot": 1, "kept": True} and not v["firmware"]["kept"]
    assert "- Robot 1, the firmware under test (`--rt-focus`): **kept** every check of its own." in \
        "\n".join(verdict_lines(v))
    timing["scheduling"]["focus"] = 0
    assert timing_verdict(timing, "realtime", PERIOD_NS)["focus"] == {"robot": 0, "kept": False}
    assert timing_verdict(_timing(), "realtime", PERIOD_NS)["focus"] is None  # no --rt-focus: not told


def test_a_run_that_recorded_no_cpu_count_has_no_machine_load_check() -> None:
    timing = _with_cpu(_timing(), 3_900.0, cpus=2)
    del timing["launcher"]["cpus"]  # a run directory from before 2026-12-22
    v = timing_verdict(timing, "realtime", PERIOD_NS)
    assert v["rig"]["kept"] and not any(c["name"].startswith("machine load") for c in v["rig"]["checks"])


@pytest.mark.parametrize("mode", ["lockstep", "inprocess"])
def test_modes_without_deadlines_have_no_verdict(mode: str) -> None:
    v = timing_verdict(_timing(), mode, PERIOD_NS)
    assert v["applicable"] is False and "no deadlines" in v["reason"]
    assert timing_verdict({}, "realtime", PERIOD_NS)["applicable"] is False


def test_the_verdict_is_in_summary_json_and_report_md_and_survives_report(tmp_path) -> None:  # noqa: ANN001
    s = load_scenario().with_overrides(duration_s=0.2)
    ran = run_inprocess(s, progress=False)
    timing = _timing(s.robot_count)
    timing["plant"]["late_ticks"] = 30  # 0.3 % of ticks: the rig missed
    record = RunRecord(scenario=s, mode="realtime", truth=ran.truth, columns=ran.columns, wall_s=0.2, timing=timing)
    summary = write_run_directory(record, tmp_path, plots=False)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["timing_verdict"] == summary["timing_verdict"]
    assert written["timing_verdict"]["rig"]["kept"] is False and written["timing_verdict"]["firmware"]["kept"]
    report = (tmp_path / "report.md").read_text()
    assert "## Timing verdict" in report and "plant late ticks: 0.30 % (limit 0.1 %)" in report
    # formation-sil report judges it again from the timing the run recorded
    written["timing"]["plant"]["late_ticks"] = 0
    written.pop("timing_verdict")
    (tmp_path / "summary.json").write_text(json.dumps(written))
    again = reevaluate_run_directory(tmp_path, plots=False)
    assert again["timing_verdict"]["rig"]["kept"] is True
    assert "The rig (plant, CAN medium, scheduling) **kept its deadlines**" in (tmp_path / "report.md").read_text()
