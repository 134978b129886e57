"""The command line: bad input exits 2 with a message and writes nothing; run writes a run directory."""

from __future__ import annotations

import json
import subprocess
import sys

import tomllib

from hil.cli import main


def test_bad_scenario_exits_2_naming_the_key(tmp_path, capsys) -> None:  # noqa: ANN001
    bad = tmp_path / "bad.toml"
    bad.write_text(subprocess.run([sys.executable, "-m", "hil.cli", "scenario"], capture_output=True,
                                  text=True, check=True).stdout.replace("L_min_m = 0.3", "L_min_m = -1.0"))
    out = tmp_path / "run"
    assert main(["run", "--scenario", str(bad), "--out", str(out), "--quiet"]) == 2
    assert "geometry.L_min_m" in capsys.readouterr().err
    assert not out.exists()


def test_printed_default_scenario_is_valid_toml() -> None:
    text = subprocess.run([sys.executable, "-m", "hil.cli", "scenario"], capture_output=True, text=True,
                          check=True).stdout
    assert tomllib.loads(text)["name"] == "wedge-circle"


def test_run_writes_the_run_directory_and_refuses_to_overwrite(tmp_path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "run"
    assert main(["run", "--duration", "0.5", "--out", str(out), "--quiet", "--no-plots"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["simulated_s"] == 0.5
    assert "run directory" in capsys.readouterr().out
    assert main(["run", "--duration", "0.5", "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err


def test_report_re_evaluates_a_run_directory(tmp_path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "run"
    assert main(["run", "--mode", "inprocess", "--duration", "0.5", "--out", str(out), "--quiet", "--no-plots"]) == 0
    capsys.readouterr()
    assert main(["report", str(out), "--no-plots"]) == 0
    assert "(i) connectivity kept" in capsys.readouterr().out
    assert main(["report", str(tmp_path)]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_bench_passes_its_options_through(monkeypatch) -> None:  # noqa: ANN001
    seen: list[list[str]] = []
    import tools.bench

    monkeypatch.setattr(tools.bench, "main", lambda argv: seen.append(list(argv)) or 0)
    assert main(["bench", "--duration", "5", "--breakdown-s", "1"]) == 0
    assert main(["bench"]) == 0
    assert seen == [["--duration", "5", "--breakdown-s", "1"], []]


def test_bench_prints_every_figure_and_restores_the_firmware_step(capsys) -> None:  # noqa: ANN001
    import tools.bench
    from firmware_py.firmware import FirmwareCore

    step = FirmwareCore.step
    assert tools.bench.main(["--duration", "0.4", "--breakdown-s", "0.2"]) == 0
    out = capsys.readouterr().out
    for line in ("firmware step time", "per-tick breakdown", "in-process real-time factor",
                 "ceiling, the same run with firmware steps that cost nothing"):
        assert line in out
    assert FirmwareCore.step is step  # the instrumented and the free runs put the real step back
