"""The run directory read back: windows without ticks, how a run ended, broken files, --force, report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.inprocess import RunRecord, run_inprocess
from hil.metrics import SATURATION_GRACE_S, SETTLE_S
from hil.rundir import (
    RunDirectoryError,
    clear_run_directory,
    read_truth_csv,
    reevaluate_run_directory,
    write_run_directory,
    write_truth_csv,
)
from runtime.scenario import load_scenario


@pytest.fixture(scope="module")
def short_record() -> RunRecord:
    """1 s of the default scenario: shorter than both judged windows (20 s and 2 s)."""
    return run_inprocess(load_scenario().with_overrides(duration_s=1.0), progress=False)


def test_a_run_shorter_than_the_windows_is_not_evaluated_there_and_does_not_pass(tmp_path, short_record) -> None:  # noqa: ANN001
    summary = write_run_directory(short_record, tmp_path, plots=False)
    o = summary["objectives"]
    for name, after in (("iii_formation", SETTLE_S), ("voltage", SATURATION_GRACE_S)):
        assert o[name]["evaluated"] is False and o[name]["pass"] is None, name
        assert o[name]["window_ticks"] == 0 and f"no tick at or after {after:g} s" in o[name]["reason"]
    assert o["iii_formation"]["max_distance_error_m"] is None
    assert o["voltage"]["saturated_fraction"] is None
    for name in ("i_connectivity", "ii_collision"):  # judged on every tick
        assert o[name]["evaluated"] is True and o[name]["pass"] is True, name
    assert summary["all_pass"] is False
    assert all(e["steady_max_distance_error_m"] is None for e in summary["edges"] if e["kind"] == "formation")
    report = (tmp_path / "report.md").read_text()
    assert "not evaluated (no tick at or after 20 s" in report
    assert "Plots: none written." in report
    assert summary["ended"] == "completed" and "did not complete" not in report


def test_a_stopped_run_says_how_it_ended_and_never_passes(tmp_path, short_record) -> None:  # noqa: ANN001
    summary = write_run_directory(short_record, tmp_path, plots=False, ended="stopped: robot3 died")
    assert summary["ended"] == "stopped: robot3 died" and summary["all_pass"] is False
    report = (tmp_path / "report.md").read_text()
    assert report.splitlines()[2].startswith("**The run did not complete (stopped: robot3 died)")
    with pytest.raises(ValueError, match="ended must say"):
        write_run_directory(short_record, tmp_path, plots=False, ended=" ")


def test_plots_listed_are_the_plots_written(tmp_path, short_record) -> None:  # noqa: ANN001
    summary = write_run_directory(short_record, tmp_path, plots=True)
    assert summary["plots"] == ["trajectories.png", "distances.png", "bearing_errors.png", "wheels.png"]
    assert all((tmp_path / name).stat().st_size > 0 for name in summary["plots"])
    assert "Plots: trajectories.png, distances.png, bearing_errors.png, wheels.png." in (
        tmp_path / "report.md").read_text()
    assert json.loads((tmp_path / "summary.json").read_text())["plots"] == summary["plots"]


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


@pytest.mark.parametrize(("damage", "message"), [
    (lambda ls: "".join(ls)[:-5], r"truth.csv line 12: cut short \(no end of line\); the file is truncated"),
    (lambda ls: "", r"truth.csv: empty \(not even a header\)"),
    (lambda ls: "a,b,c\n1,2,3\n", r"truth.csv line 1: not a truth.csv header"),
    (lambda ls: ls[0] + ls[1] + "1,2,3\n", r"truth.csv line 3: 3 fields, expected 46 \(the header's\)"),
    (lambda ls: ls[0] + ls[1] + "\n", r"truth.csv line 3: an empty line, expected 46"),
    (lambda ls: ls[0] + "oops" + ls[1][ls[1].index(","):], r"line 2: 'oops' is not a number \(column 1\)"),
    (lambda ls: ls[0] + ls[2] + ls[1], r"line 3: t = 0.0 s does not follow t = 0.002 s"),
])
def test_a_damaged_truth_csv_names_the_file_and_the_line(tmp_path, short_record, damage, message) -> None:  # noqa: ANN001
    write_run_directory(short_record, tmp_path, plots=False)
    path = tmp_path / "truth.csv"
    lines = _lines(path)[:12]
    path.write_text(damage(lines))
    with pytest.raises(RunDirectoryError, match=message):
        read_truth_csv(path)


def test_a_header_only_truth_csv_reads_as_no_ticks_but_cannot_be_reported(tmp_path, short_record) -> None:  # noqa: ANN001
    write_run_directory(short_record, tmp_path, plots=False)
    (tmp_path / "truth.csv").write_text(_lines(tmp_path / "truth.csv")[0])
    columns, truth = read_truth_csv(tmp_path / "truth.csv")
    assert truth.shape == (0, len(columns)) == (0, 46)
    with pytest.raises(RunDirectoryError, match="a header only, no tick"):
        reevaluate_run_directory(tmp_path, plots=False)


def test_report_refuses_what_is_not_a_run_directory(tmp_path, short_record) -> None:  # noqa: ANN001
    with pytest.raises(RunDirectoryError, match=r"is not a run directory \(no truth.csv\)"):
        reevaluate_run_directory(tmp_path, plots=False)
    write_run_directory(short_record, tmp_path, plots=False)
    (tmp_path / "summary.json").write_text("{ not json")
    with pytest.raises(RunDirectoryError, match=r"summary.json line 1: not valid JSON"):
        reevaluate_run_directory(tmp_path, plots=False)
    (tmp_path / "summary.json").write_text("[]")
    with pytest.raises(RunDirectoryError, match="not a JSON object"):
        reevaluate_run_directory(tmp_path, plots=False)


def test_report_re_evaluates_and_rewrites_summary_json(tmp_path, short_record) -> None:  # noqa: ANN001
    from hil.cli import main

    written = write_run_directory(short_record, tmp_path, plots=False)
    # Push follower 1 onto the leader at the last tick: the re-evaluation must see it.
    columns, truth = read_truth_csv(tmp_path / "truth.csv")
    truth[-1, 10:13] = truth[-1, 1:4]
    write_truth_csv(tmp_path / "truth.csv", columns, truth)
    assert main(["report", str(tmp_path), "--no-plots", "--require-pass"]) == 1
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert written["objectives"]["i_connectivity"]["pass"] is True  # 1-0 is a formation edge
    assert on_disk["objectives"]["i_connectivity"]["pass"] is False and on_disk["all_pass"] is False
    assert on_disk["wall_s"] == written["wall_s"] and on_disk["ended"] == "completed"  # the rest is kept
    assert "| (i) connectivity kept (5 pairs) | FAIL |" in (tmp_path / "report.md").read_text()
    assert main(["report", str(tmp_path / "nowhere")]) == 2


def test_clear_run_directory_removes_only_run_artefacts(tmp_path) -> None:  # noqa: ANN001
    for name in ("summary.json", "truth.csv", "scenario.toml", "report.md", "wheels.png", "timing.png",
                 "can/vcan0.log", "can/bus_stats.json", "logs/plant.log", "timing/robot1.json",
                 "timing/robot1_samples.npz", "mine.txt", "logs/notes.md", "photo.png"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text("x")
    elsewhere = tmp_path.parent / f"{tmp_path.name}-target.txt"
    elsewhere.write_text("not mine to remove")
    (tmp_path / "report.md").unlink()
    (tmp_path / "report.md").symlink_to(elsewhere)  # removed as a link, never followed
    clear_run_directory(tmp_path)
    left = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert left == ["logs", "logs/notes.md", "mine.txt", "photo.png"]
    assert elsewhere.read_text() == "not mine to remove"
