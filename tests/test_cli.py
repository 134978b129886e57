"""The command line: bad input exits 2 with a message and writes nothing; run writes a run directory."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib

import formation_sil_native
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
    build = re.search(r"; build: (.+)$", out, re.MULTILINE).group(1)
    assert build == formation_sil_native.status()
    if build.startswith("compiled"):  # then the pure-Python sources are the baseline of the same run
        factor = re.search(r"pure-Python sources \(child process\): ([0-9.]+)x", out).group(1)
        assert float(factor) > 0.0
    for kind in ("fuzzy_dsc", "dsc_nonadaptive", "desai_lpsi"):  # each timed in its own closed loop
        leader, follower = re.search(rf"{kind} +leader +([0-9.]+) us +follower +([0-9.]+) us", out).groups()
        assert float(leader) > 0.0 and float(follower) > 0.0
    assert FirmwareCore.step is step  # the instrumented and the free runs put the real step back


def test_bad_options_exit_2_before_anything_runs_or_is_written(tmp_path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "run"
    for kill in ("x@1", "1@abc", "1", "9@1", "1@-1", "1@30"):
        assert main(["run", "--duration", "2", "--kill-robot", kill, "--out", str(out), "--quiet"]) == 2, kill
        assert "--kill-robot expects K@T" in capsys.readouterr().err
    assert main(["run", "--mode", "inprocess", "--kill-robot", "1@1", "--out", str(out), "--quiet"]) == 2
    assert "need a rig mode" in capsys.readouterr().err
    a_file = tmp_path / "afile"
    a_file.write_text("mine")
    for target in (a_file, a_file / "sub"):
        assert main(["run", "--mode", "inprocess", "--duration", "0.5", "--out", str(target), "--quiet"]) == 2
        assert str(a_file) in capsys.readouterr().err
    assert a_file.read_text() == "mine"
    assert not out.exists()


def test_socketcan_without_kernel_vcan_is_bad_input_and_writes_nothing(tmp_path, capsys) -> None:  # noqa: ANN001
    import pytest

    from runtime.canbus import vcan_available

    if all(vcan_available(f"vcan{k}") for k in range(5)):
        pytest.skip("this kernel has vcan0..vcan4")
    out = tmp_path / "run"
    assert main(["run", "--duration", "1", "--can", "socketcan", "--out", str(out), "--quiet"]) == 2
    assert "needs vcan0..vcan4" in capsys.readouterr().err
    assert not out.exists()


def test_force_replaces_an_earlier_run_but_keeps_other_files(tmp_path) -> None:  # noqa: ANN001
    out = tmp_path / "run"
    (out / "can").mkdir(parents=True)
    (out / "can" / "vcan0.log").write_text("stale")
    (out / "timing.png").write_bytes(b"stale")
    (out / "my-notes.txt").write_text("keep me")
    for stale in (out / "mavlink" / "from_ground.tlog", out / "trace" / "robot9.trace"):
        stale.parent.mkdir(exist_ok=True)
        stale.write_bytes(b"stale")
    assert main(["run", "--mode", "inprocess", "--duration", "0.5", "--out", str(out), "--quiet",
                 "--no-plots"]) == 2  # not empty
    assert main(["run", "--mode", "inprocess", "--duration", "0.5", "--out", str(out), "--quiet",
                 "--no-plots", "--force"]) == 0
    assert not (out / "can").exists() and not (out / "timing.png").exists()
    assert not (out / "mavlink").exists() and not (out / "trace" / "robot9.trace").exists()
    assert sorted(p.name for p in (out / "trace").iterdir()) == [f"robot{k}.trace" for k in range(5)]
    assert (out / "my-notes.txt").read_text() == "keep me"
    assert json.loads((out / "summary.json").read_text())["mode"] == "inprocess"


def test_compare_require_pass_fails_when_a_run_fails(capsys) -> None:  # noqa: ANN001
    import pytest

    # 0.5 s is too short to judge the formation objective: no run passes.
    args = ["compare", "--seeds", "1", "--duration", "0.5", "--jobs", "1"]
    assert main(args) == 0
    assert "-: not evaluated, the runs ended before the window" in capsys.readouterr().out
    assert main([*args, "--require-pass"]) == 1
    capsys.readouterr()
    with pytest.raises(SystemExit) as refused:  # compare runs every controller: no --controller
        main([*args, "--controller", "fuzzy_dsc"])
    assert refused.value.code == 2


def test_killed_robot_ends_the_run_with_3_and_the_run_directory_says_so(tmp_path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "run"
    # Killed at t = 0: after the start barrier, not before it (which once held the rig for 60 s).
    assert main(["run", "--duration", "1.5", "--kill-robot", "3@0", "--out", str(out), "--quiet",
                 "--no-plots"]) == 3
    assert "robot3" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"].startswith("stopped: robot3")
    assert "robot3" in (out / "report.md").read_text()


def test_many_seed_commands_check_their_seeds_before_running(capsys) -> None:  # noqa: ANN001
    for args in (["--start-seed", "-1"], ["--start-seed", "4294967295", "--seeds", "2"], ["--seeds", "0"],
                 ["--jobs", "0"]):
        for command in ("compare", "montecarlo"):
            assert main([command, "--duration", "0.5", *args]) == 2, (command, args)
            err = capsys.readouterr().err
            assert err.startswith("formation-sil: ") and "\n" == err[-1] and err.count("\n") == 1, err
            assert ("seed" in err) or ("--jobs" in err), err


def test_bench_rig_can_both_needs_one_security_setting_and_kernel_vcan(capsys) -> None:  # noqa: ANN001
    """``--can both`` compares kernel vcan with the medium: with both security settings it is a usage
    error (2), and where the kernel has no vcan0..N-1 it says so and exits 2 before starting anything."""
    import pytest

    from hil.launcher import use_kernel_can
    from tools.bench_rig import main as bench_rig

    with pytest.raises(SystemExit) as usage:
        bench_rig(["--can", "both", "--duration", "0.1"])
    assert usage.value.code == 2 and "give --zenoh-security on or off" in capsys.readouterr().err
    try:
        use_kernel_can("socketcan", 5)
    except Exception:  # noqa: BLE001 - this kernel has no vcan: the refusal is what is tested
        assert bench_rig(["--can", "both", "--zenoh-security", "on", "--duration", "0.1"]) == 2
        assert "needs vcan0..vcan4" in capsys.readouterr().err
    else:
        pytest.skip("this kernel has vcan0..vcan4: the comparison itself would run")
