"""Every command of the README's command table, run once as a user runs it.

Each command runs as its own process through the entry point the install made (so in CI against
the compiled build, which `.ci/run` insists on), on a short scenario, with the options a user takes
by default (`--jobs 2` included) and only what makes it short changed. A command added to the
README's table without a line here fails ``test_every_readme_command_is_covered``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import formation_sil_native

README = Path(__file__).resolve().parents[1] / "README.md"
FORMATION_SIL = str(Path(sys.executable).with_name("formation-sil"))
PYTHON = [sys.executable, "-m"]

# command (as the README's table names it) -> (argv after it, a pattern its stdout must match)
SHORT_RUNS: dict[str, tuple[list[str], str]] = {
    "formation-sil run": (["--duration", "1", "--no-plots", "--quiet"],
                          r"\(i\) connectivity kept[^|]*\| PASS"),
    "formation-sil compare": (["--seeds", "2", "--duration", "3"],
                              r"\| fuzzy_dsc \| 2 \|.*\n\| dsc_nonadaptive \| 2 \|.*\n\| desai_lpsi \| 2 \|"),
    "formation-sil montecarlo": (["--seeds", "4", "--duration", "2"], r"pass rate: \d/4"),
    "formation-sil report": ([], r"\(ii\) no collision"),  # DIR: a run made by the fixture
    "formation-sil scenario": ([], r"name = \"wedge-circle\""),
    "formation-sil mcap": ([], r""),  # DIR and --out added below; the file is read back in tests/test_mcap.py
    "formation-sil replay": (["--can", "medium", "--wait", "0.5", "--quiet"], r""),
    "formation-sil bench": (["--duration", "0.4", "--breakdown-s", "0.2"], r"in-process real-time factor: [0-9.]+x"),
    "tools.bench": (["--duration", "0.4", "--breakdown-s", "0.2"], r"in-process real-time factor: [0-9.]+x"),
    "tools.bench_rig": (["--duration", "0.5", "--floor-ticks", "100"], r"floor, the same lockstep CAN path alone"),
    # the default scheduling and no hog: a real-time run that needs no permission and leaves the machine alone
    "tools.bench_realtime": (["--duration", "1", "--policy", "none", "--hog", "off"], r"\| none \| off \| [0-9.]+ /"),
    "tools.bench_codec": (["--number", "200", "--repeat", "1"], r"mean +[0-9.]+"),
    "tools.fuzz": (["--target", "neighbour", "--inputs", "300"], r"\| neighbour \| 300 \| \d+ \| \d+ \| 0 \(0\) \|"),
    "tools.bench_vcan": (["--pings", "50", "--burst", "200", "--robots", "2", "--ticks", "50"],
                         r"lockstep CAN path, 2 robots x 50 ticks"),
    "tools.bench_zenoh": (["--robots", "2", "--ticks", "50", "--warmup", "10"], r"ticks/s \(slowest robot"),
    "tools.bench_scale": (["--fleets", "2", "--seconds", "0.5"], r"\n +2 +[0-9.]+ / +[0-9.]+"),
    # as root (network namespaces); anyone else: exit 2 with one line, checked below
    "tools.bench_multihost": (["--duration", "0.5"], r"between the hosts: [0-9]+ B/tick .*\n.*one host [0-9.]+ ms"),
    # On a medium started here (and, for the firmware, a router): the plant runs 0.2 s and exits 0; the
    # firmware, with no driver on its bus, sends nothing and gives up after --wait (exit 3, named below).
    "formation-sil plant": (["--duration", "0.2"], r""),
    "formation-sil firmware": (["--robot", "1", "--no-mavlink", "--arm", "--wait", "1"], r""),
    # a deployment of one host on loopback (tests/test_multihost.py runs two in network namespaces)
    "formation-sil host": (["--name", "solo", "--quiet", "--no-plots"], r"\(i\) connectivity kept[^|]*\| PASS"),
}
EXIT_STATUS = {"formation-sil firmware": 3}  # what a command run alone, as here, exits with; 0 if not named


def readme_commands() -> list[str]:
    """The commands named in the first column of the README's command table."""
    section = README.read_text(encoding="utf-8").split("\n## Commands\n", 1)[1].split("\n## ", 1)[0]
    names: list[str] = []
    for row in re.findall(r"^\| (`.+?) \| ", section, re.MULTILINE):
        for span in re.findall(r"`([^`]+)`", row):
            if span.startswith("formation-sil "):
                names.append(" ".join(span.split()[:2]))
            elif span.startswith("python -m tools."):
                names.append(span.split()[2])
            elif re.fullmatch(r"bench_\w+", span):  # "`python -m tools.bench_codec`, `bench_vcan`"
                names.append(f"tools.{span}")
    return names


def test_every_readme_command_is_covered() -> None:
    named = readme_commands()
    assert len(named) >= 10, named  # the table was found and read
    assert sorted(set(named)) == sorted(SHORT_RUNS)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("readme") / "run"  # lockstep: with CAN logs, for mcap and replay
    subprocess.run([FORMATION_SIL, "run", "--duration", "1", "--out", str(out), "--quiet", "--no-plots"],
                   check=True, capture_output=True, timeout=180)
    return out


@pytest.mark.parametrize("command", sorted(SHORT_RUNS))
def test_readme_command_runs(command: str, run_dir: Path, tmp_path: Path) -> None:
    args, expected = SHORT_RUNS[command]
    head = PYTHON + [command] if command.startswith("tools.") else [FORMATION_SIL, command.split()[1]]
    if command in ("formation-sil report", "formation-sil replay"):
        args = [str(run_dir), *args]
    elif command == "formation-sil mcap":
        args = [str(run_dir), "--out", str(tmp_path / "run.mcap")]
    elif command == "formation-sil run":
        args = [*args, "--out", str(tmp_path / "run")]
    elif command == "formation-sil host":
        from runtime.zenoh_setup import free_loopback_port

        (tmp_path / "deploy.toml").write_text(f'duration_s = 1.0\n[[hosts]]\nname = "solo"\naddress = "127.0.0.1"\n'
                                              f"port = {free_loopback_port()}\nrobots = [0, 1, 2, 3, 4]\n"
                                              "coordinator = true\n")
        args = ["--deployment", str(tmp_path / "deploy.toml"), *args, "--out", str(tmp_path / "fleet")]
    with contextlib.ExitStack() as stack:
        if command in ("formation-sil plant", "formation-sil firmware"):
            from hil.vcan_medium import VcanMedium
            from runtime.zenoh_setup import ZenohRouter

            medium = stack.enter_context(VcanMedium())
            can = f"socketcand:127.0.0.1:{medium.port}:vcan"
            if command == "formation-sil plant":
                args = [*args, "--can", can, "--out", str(tmp_path / "plant")]
            else:
                router = stack.enter_context(ZenohRouter())
                args = [*args, "--can", f"{can}1", "--zenoh", router.endpoint, "--out", str(tmp_path / "fw")]
        done = subprocess.run(head + args, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    status = EXIT_STATUS.get(command, 0)
    if command == "tools.bench_multihost" and os.geteuid() != 0:
        assert (done.returncode, done.stderr) == (2, "bench_multihost: cannot run here: making network namespaces "
                                                     "needs root\n")
        return
    assert done.returncode == status, f"{' '.join(head + args)} exited {done.returncode}:\n{done.stderr[-3000:]}"
    assert re.search(expected, done.stdout), f"{command}: {expected!r} not in its output:\n{done.stdout[-3000:]}"
    if command == "formation-sil mcap":
        assert (tmp_path / "run.mcap").stat().st_size > 0
    if command == "formation-sil plant":
        assert (tmp_path / "plant" / "truth.csv").read_text().count("\n") > 50  # 0.2 s at 500 Hz, and the header
    if command == "formation-sil firmware":
        assert "no frame from the right driver, the left driver in 1 s" in done.stderr
    if command == "formation-sil run":  # the build the install made is the one that ran
        summary = json.loads((tmp_path / "run" / "summary.json").read_text())
        assert summary["build"] == formation_sil_native.status()
