"""A fleet over two hosts in real time, and over TLS between the routers (``formation-sil host``).

The namespaces, their veth pair and their removal are ``tests/test_multihost.py``'s fixture
(``tools.netns``): everything the test starts is stopped and the namespaces deleted, also when a
test fails, and the test fails if anything was left behind. The parts that need no namespace (the
start instant, the drift's arithmetic, the plant's arguments) are tested here without one.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import test_multihost as multihost

from hil.host import FleetError, tick_drift
from runtime.clock import monotonic_ns, monotonic_of_wall_ns, sleep_until_ns, wall_clock_ns
from runtime.fleet_start import START_MARGIN_S, fleet_start
from runtime.rigargs import RigArgs, parse_rig_args
from runtime.scenario import load_scenario
from runtime.zenoh_setup import ZenohRouter, open_client
from tools.netns import Namespaces

two_hosts = multihost.two_hosts  # the fixture: namespaces a and b, joined, removed afterwards
_deployment = multihost._deployment
needs_netns = pytest.mark.skipif(multihost._WHY_NOT is not None,
                                 reason=f"no network namespaces: {multihost._WHY_NOT}")


def test_every_plant_gets_the_coordinators_start_instant_whenever_it_asks() -> None:
    with ZenohRouter() as router, open_client(router.port) as coordinator, open_client(router.port) as other:
        before = wall_clock_ns()
        instant, token = fleet_start(coordinator, "announce", 5.0)
        assert token is not None
        assert before + START_MARGIN_S * 1e9 <= instant <= wall_clock_ns() + START_MARGIN_S * 1e9
        assert fleet_start(other, "follow", 5.0) == (instant, None)  # declared before it asked: history
        token.undeclare()
        with pytest.raises(TimeoutError, match="no start instant"):
            fleet_start(other, "follow", 0.3)
    with pytest.raises(ValueError, match="announce or follow"):
        fleet_start(coordinator, "lead", 1.0)


def test_an_instant_on_the_wall_clock_moves_onto_the_monotonic_clock() -> None:
    target = wall_clock_ns() + 200_000_000
    deadline = monotonic_of_wall_ns(target)
    assert abs(deadline - (monotonic_ns() + 200_000_000)) < 2_000_000  # the reads here: a ms apart at most
    woke = sleep_until_ns(deadline)
    assert woke >= deadline and abs(wall_clock_ns() - target) < 50_000_000  # reached on the wall clock too


def test_the_plant_is_told_its_role_in_the_fleets_start_on_its_command_line() -> None:
    base = RigArgs(Path("s.toml"), Path("run"), "realtime", 7447, "socketcan", None, "vcan", robots=(3, 4))
    for role in ("announce", "follow"):
        args = RigArgs(**{**base.__dict__, "fleet_start": role})
        assert parse_rig_args(args.to_argv(), "test", needs_robot=False) == args
    assert "--fleet-start" not in base.to_argv()
    lockstep = RigArgs(**{**base.__dict__, "mode": "lockstep", "fleet_start": "follow"})
    with pytest.raises(SystemExit):  # lockstep needs no common clock
        parse_rig_args(lockstep.to_argv(), "test", needs_robot=False)


def test_the_drift_is_each_hosts_tick_against_the_coordinators_on_one_grid() -> None:
    grid = {"start_wall_ns": 5 * 10**18, "period_ns": 2_000_000, "stride": 2}
    a = {**grid, "wall_ns": [5 * 10**18 + 10_000, 5 * 10**18 + 4_000_000 + 30_000, 5 * 10**18 + 8_000_000]}
    b = {**grid, "wall_ns": [5 * 10**18 + 40_000, 5 * 10**18 + 4_000_000 + 10_000]}  # it ended a stamp earlier
    drift = tick_drift({"a": a, "b": b}, "a")
    assert drift["stride"] == 2 and drift["reference"] == "a"
    assert drift["hosts"]["b"] == {"ticks_compared": 2, "p50_us": 25.0, "p99_us": pytest.approx(29.9),
                                   "max_us": 30.0, "mean_us": 5.0, "first_us": 30.0, "last_us": -20.0}
    assert drift["behind_start_us"]["a"]["max_us"] == 30.0 and drift["behind_start_us"]["b"]["max_us"] == 40.0
    with pytest.raises(FleetError, match="host b's tick stamps are not on the coordinator's grid: start_wall_ns"):
        tick_drift({"a": a, "b": {**b, "start_wall_ns": 1}}, "a")
    with pytest.raises(FleetError, match="no tick stamps of the coordinator c"):
        tick_drift({"a": a, "b": b}, "c")


def _start(hosts: Namespaces, host: str, deployment: Path, tmp_path: Path, *extra: str) -> subprocess.Popen[bytes]:
    """Host ``host``'s agent in its namespace, its run directory ``tmp_path/host``, its log ``host.log``."""
    return hosts.start(hosts.name(host), ["-m", "hil.cli", "host", "--deployment", str(deployment), "--name", host,
                                          "--out", str(tmp_path / host), "--quiet", "--no-plots", *extra],
                       tmp_path / f"{host}.log", env={"FORMATION_SIL_PURE_PYTHON": "1"})


def _run_both(hosts: Namespaces, deployment: Path, tmp_path: Path, *extra: str,
              timeout_s: float = 300) -> tuple[dict[str, int], dict[str, str]]:
    b = _start(hosts, "b", deployment, tmp_path, *extra)
    a = _start(hosts, "a", deployment, tmp_path, *extra)
    codes = {name: agent.wait(timeout=timeout_s) for name, agent in (("a", a), ("b", b))}
    return codes, {name: (tmp_path / f"{name}.log").read_text(errors="replace") for name in "ab"}


@needs_netns
def test_a_real_time_fleet_over_two_hosts_starts_together_and_says_how_far_their_ticks_drifted(
        two_hosts: Namespaces, tmp_path: Path) -> None:
    duration_s = 2.5
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), duration_s)
    codes, logs = _run_both(two_hosts, deployment, tmp_path, "--mode", "realtime")
    assert codes == {"a": 0, "b": 0}, logs
    assert not two_hosts.pids_inside()
    fleet = tmp_path / "a"
    summary = json.loads((fleet / "summary.json").read_text())
    period_ns = load_scenario().period_ns
    ticks = round(duration_s * 1e9 / period_ns)
    assert summary["mode"] == "realtime" and summary["ended"] == "completed"
    assert summary["simulated_s"] == pytest.approx(duration_s)
    # (i) and (ii) judged over the merged truth of both hosts' robots
    objectives = summary["objectives"]
    for key in ("i_connectivity", "ii_collision"):
        assert objectives[key]["evaluated"] and objectives[key]["pass"], objectives[key]
    assert objectives["i_connectivity"]["pairs"] > 0

    # the raw stamps: the wall time (CLOCK_REALTIME) at which each host's plant started each tick
    raw = {h: json.loads((fleet / "hosts" / h / "timing" / "plant_ticks.json").read_text()) for h in "ab"}
    assert (tmp_path / "b" / "timing" / "plant_ticks.json").read_text() == \
        (fleet / "hosts" / "b" / "timing" / "plant_ticks.json").read_text()
    start = raw["a"]["start_wall_ns"]
    assert raw["b"]["start_wall_ns"] == start and raw["a"]["stride"] == raw["b"]["stride"] == 1
    stamps = {h: np.asarray(raw[h]["wall_ns"], dtype=np.int64) for h in "ab"}
    assert len(stamps["a"]) == len(stamps["b"]) == ticks
    grid = start + np.arange(ticks, dtype=np.int64) * period_ns
    behind = {h: stamps[h] - grid for h in "ab"}  # how late each plant started each tick [ns]
    for h in "ab":
        # Each plant ran on the common grid: never before a tick's instant (5 us of slack for moving the
        # instant onto its monotonic clock), and some tick within a quarter period of it: a plant on
        # another start instant would be off by as much at every tick (ms to s: the ready moments).
        assert -5_000 < behind[h].min() < period_ns / 4, (h, int(behind[h].min()))

    plant = json.loads((fleet / "timing" / "plant.json").read_text())
    drift = plant["drift"]
    assert drift == summary["timing"]["plant"]["drift"]
    assert drift["reference"] == "a" and drift["clock"] == "CLOCK_REALTIME" and set(drift["hosts"]) == {"b"}
    b = drift["hosts"]["b"]
    offset = stamps["b"] - stamps["a"]  # tick k of b against tick k of a [ns]
    p50, p99 = np.percentile(np.abs(offset), [50, 99]) / 1e3
    assert b["ticks_compared"] == ticks
    assert (b["p50_us"], b["p99_us"], b["max_us"]) == pytest.approx((p50, p99, np.abs(offset).max() / 1e3))
    assert (b["first_us"], b["last_us"], b["mean_us"]) == pytest.approx(
        (offset[0] / 1e3, offset[-1] / 1e3, offset.mean() / 1e3))
    # One machine, one clock: the clocks cannot drift apart, and the hosts' ticks are apart only by how
    # late each plant started them, which on this 2-core machine is load (the rig's own: two plants and
    # five firmware in pure Python want about 1.6 cores; and the other work on the machine). So the
    # bound is the plants' own lateness, tick by tick: tick k of b is no further from tick k of a
    # than the later of the two was behind the common grid; and at some tick the two started within a
    # quarter period of each other. A drift that paired tick k with k +- 1 (or mixed up the hosts'
    # stamps) fails the comparison with the raw stamps above; a host off the announced instant, these.
    later = np.maximum(behind["a"], behind["b"])
    assert (np.abs(offset) <= later + 5_000).all()
    assert b["p50_us"] <= np.percentile(later, 50) / 1e3 + 5
    assert np.abs(offset).min() < period_ns / 4
    assert drift["behind_start_us"]["a"]["max_us"] == pytest.approx(np.abs(stamps["a"] - grid).max() / 1e3)
    report = (fleet / "report.md").read_text()
    assert "Hosts' ticks on the wall clock (CLOCK_REALTIME, every tick) against the coordinator a's" in report
    assert f"| b | {ticks} | {b['p50_us']:.0f}/{b['p99_us']:.0f}/{b['max_us']:.0f} |" in report
    # the verdict of real time judged the fleet's figures (the worst host's for the plant)
    assert summary["timing_verdict"]["applicable"] is True
    assert plant["tick_lateness_us"]["p99_us"] == max(plant["hosts"][h]["tick_lateness_us"]["p99_us"] for h in "ab")
