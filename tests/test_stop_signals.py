"""The rig stops cleanly whatever stops it, and leaves nothing running and no port bound.

SIGINT (Ctrl-C), SIGTERM (kill, systemd, a CI timeout) and SIGHUP (a closed terminal) of the
launcher: a clean stop, what ran kept, exit 128 + the signal. SIGKILL of the launcher: no handler
runs, and every child ends by itself (the lifeline, ``runtime/lifeline.py``). SIGKILL of the plant or of
the CAN medium: the launcher names it, stops the rest and exits 3.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from proc_helpers import listening_ports, port_is_free, processes_naming

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]
GONE_WITHIN_S = 5.0  # generous on a loaded 2-core machine; the measured figure is in the README


def _start_rig(out: Path, started: list[subprocess.Popen]) -> tuple[subprocess.Popen, list[int], set[int]]:
    """A 60 s lockstep rig, once its plant has ticked: the launcher, its children's pids, their ports."""
    launcher = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--duration", "60", "--out", str(out),
                                 "--quiet", "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started.append(launcher)
    plant_log = out / "logs" / "plant.log"
    deadline = time.monotonic() + 90
    while not (plant_log.exists() and plant_log.read_text().count("PROGRESS") >= 2):
        assert launcher.poll() is None and time.monotonic() < deadline, "the rig did not start"
        time.sleep(0.2)
    children = [pid for pid in processes_naming(str(out)) if pid != launcher.pid]
    assert len(children) == 7  # the CAN medium, the plant and five firmware
    ports = listening_ports([launcher.pid, *children])
    assert len(ports) >= 2  # at least the medium's and the Zenoh router's
    return launcher, children, ports


def _wait_all_gone(out: Path, within_s: float) -> list[int]:
    deadline = time.monotonic() + within_s
    while (left := processes_naming(str(out))) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_stop_signal_stops_every_process_keeps_what_ran_and_exits_128_plus_it(
        signum: int, tmp_path: Path, started_processes: list[subprocess.Popen]) -> None:
    out = tmp_path / "run"
    launcher, _children, ports = _start_rig(out, started_processes)
    launcher.send_signal(signum)
    _stdout, err = launcher.communicate(timeout=60)
    assert launcher.returncode == 128 + signum, err
    assert f"interrupted ({'Ctrl-C' if signum == signal.SIGINT else signal.Signals(signum).name})" in err
    assert processes_naming(str(out)) == []  # every process the launcher started is gone
    assert all(port_is_free(p) for p in ports), ports
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"] == "interrupted" and summary["all_pass"] is False
    assert 0 < summary["simulated_s"] < 60
    assert "did not complete (interrupted)" in (out / "report.md").read_text()
    assert not (out / ".truth.csv.partial").exists()


def test_children_end_by_themselves_when_the_launcher_is_killed(
        tmp_path: Path, started_processes: list[subprocess.Popen]) -> None:
    out = tmp_path / "run"
    launcher, children, ports = _start_rig(out, started_processes)
    launcher.kill()  # SIGKILL: no handler of the launcher runs
    launcher.wait(10)
    assert _wait_all_gone(out, GONE_WITHIN_S) == [], "children outlived the launcher"
    assert all(port_is_free(p) for p in ports), ports
    said = [(out / "logs" / f"{name}.log").read_text() for name in ("plant", "vcan_medium", "robot1")]
    assert all("launcher gone: stopping" in text for text in said)


@pytest.mark.parametrize("victim", ["plant", "vcan_medium"])
def test_a_killed_plant_or_medium_ends_the_run_with_3_naming_it(
        victim: str, tmp_path: Path, started_processes: list[subprocess.Popen]) -> None:
    out = tmp_path / "run"
    launcher, children, ports = _start_rig(out, started_processes)
    script = "plant.process" if victim == "plant" else "hil.vcan_medium"
    [pid] = [p for p in children if script in Path(f"/proc/{p}/cmdline").read_text()]
    os.kill(pid, signal.SIGKILL)
    _stdout, err = launcher.communicate(timeout=90)
    assert launcher.returncode == 3, err
    assert f"{victim} (pid {pid}) died" in err
    assert processes_naming(str(out)) == []
    assert all(port_is_free(p) for p in ports), ports


def test_sigterm_stops_compare_and_its_workers_at_once(started_processes: list[subprocess.Popen]) -> None:
    compare = subprocess.Popen([sys.executable, "-m", "hil.cli", "compare", "--seeds", "6", "--duration", "20"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started_processes.append(compare)
    deadline = time.monotonic() + 60
    while len(workers := _children_of(compare.pid)) < 2:  # both workers spawned (the 18 runs take minutes)
        assert compare.poll() is None and time.monotonic() < deadline, "compare did not start its workers"
        time.sleep(0.1)
    compare.send_signal(signal.SIGTERM)
    _stdout, err = compare.communicate(timeout=30)  # not after the queued runs
    assert compare.returncode == 128 + signal.SIGTERM, err
    assert "interrupted (SIGTERM)" in err
    deadline = time.monotonic() + GONE_WITHIN_S  # multiprocessing's resource tracker ends on its own
    while (left := [pid for pid in workers if Path(f"/proc/{pid}").exists()]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert left == []


def _children_of(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []
