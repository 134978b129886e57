"""One fleet over two or three hosts (``formation-sil host``), each host a network namespace the test makes.

Each test makes two namespaces (``fsil-<pid>-<n>a``, ``...b``) joined by a veth pair with addresses
in 10.213.X.0/24, a subnet that exists only inside them, or three (``a``, ``b``, ``c``) on a bridge
in a fourth (``...sw``, a veth pair to each host, addresses in 10.213.Y.0/24), ``lo`` up in each
(``tools.netns``, which the benchmark uses too); runs one agent per host namespace (``ip netns exec
NS python -m hil.cli host``); and removes everything in its finalizer, also when it fails: the
agents it started (by pid), whatever else still runs inside the namespaces (their descendants, by
pid, from ``ip netns pids``), then the namespaces (which take their veth ends and the bridge with
them). Nothing listens or sends outside them: the routers listen on the namespaces' loopback and
veth addresses only, with multicast scouting off.
"""

from __future__ import annotations

import itertools
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from hil.inprocess import run_inprocess
from hil.metrics import TruthView
from runtime.scenario import load_scenario
from runtime.truth_csv import read_truth_csv
from tools.netns import Namespaces, ip, why_not

_COUNTER = itertools.count()


_WHY_NOT = why_not()
pytestmark = pytest.mark.skipif(_WHY_NOT is not None, reason=f"no network namespaces: {_WHY_NOT}")


@pytest.fixture
def two_hosts() -> Iterator[Namespaces]:
    """Namespaces a and b joined by the veth pair; everything removed afterwards, also on failure, and
    the test fails if anything was left behind."""
    hosts = Namespaces(str(next(_COUNTER)))
    try:
        hosts.link(hosts.add("a"), hosts.add("b"))
        yield hosts
    finally:
        problems = hosts.remove()
    assert not problems, problems


@pytest.fixture
def three_hosts() -> Iterator[tuple[Namespaces, list[str]]]:
    """Namespaces a, b and c on one bridge (in a namespace of its own), and their addresses; everything
    removed afterwards, also on failure, and the test fails if anything was left behind."""
    hosts = Namespaces(str(next(_COUNTER)))
    try:
        ends = hosts.switch([hosts.add(h) for h in "abc"])
        yield hosts, [address for _veth, address in ends]
    finally:
        problems = hosts.remove()
    assert not problems, problems


def _start_agent(hosts: Namespaces, host: str, deployment: Path, out: Path, log: Path) -> subprocess.Popen[bytes]:
    """Host ``host``'s agent (``a`` or ``b``) in its namespace."""
    return hosts.start(hosts.name(host), ["-m", "hil.cli", "host", "--deployment", str(deployment), "--name", host,
                                          "--out", str(out), "--quiet", "--no-plots"], log,
                       env={"FORMATION_SIL_PURE_PYTHON": "1"})


def _deployment(tmp_path: Path, hosts: Namespaces, robots: tuple[list[int], list[int]], duration_s: float) -> Path:
    path = tmp_path / "deployment.toml"
    path.write_text(
        f"duration_s = {duration_s}\nport = 7447\n\n"
        f'[[hosts]]\nname = "a"\naddress = "{hosts.addresses[0]}"\nrobots = {robots[0]}\ncoordinator = true\n\n'
        f'[[hosts]]\nname = "b"\naddress = "{hosts.addresses[1]}"\nrobots = {robots[1]}\n')
    return path


def test_the_default_fleet_split_over_two_hosts_gives_the_in_process_truth_bit_for_bit(
        two_hosts: Namespaces, tmp_path: Path) -> None:
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), 1.0)
    b = _start_agent(two_hosts, "b", deployment, tmp_path / "b", tmp_path / "b.log")
    a = _start_agent(two_hosts, "a", deployment, tmp_path / "a", tmp_path / "a.log")
    codes = {name: agent.wait(timeout=300) for name, agent in (("a", a), ("b", b))}
    logs = {name: (tmp_path / f"{name}.log").read_text(errors="replace") for name in "ab"}
    assert codes == {"a": 0, "b": 0}, logs
    assert "hosts a, b linked" in logs["a"] and "hosts a, b linked" in logs["b"]

    columns, fleet = read_truth_csv(tmp_path / "a" / "truth.csv")
    reference = run_inprocess(load_scenario().with_overrides(duration_s=1.0), progress=False)
    assert columns == reference.columns
    assert fleet.shape == reference.truth.shape == (500, 46)
    assert np.array_equal(fleet, reference.truth)  # bit for bit
    # each host simulated only its robots: its truth has their columns, nothing of the other's
    _, part_b = read_truth_csv(tmp_path / "b" / "truth.csv", robots=(3, 4))
    assert np.array_equal(part_b, reference.truth[:, [0, *range(28, 46)]])
    assert (tmp_path / "a" / "hosts" / "b" / "truth.csv").read_bytes() == (tmp_path / "b" / "truth.csv").read_bytes()
    # one candump log per bus, from whichever host ran it; every robot's timing; the summary
    assert sorted(p.name for p in (tmp_path / "a" / "can").glob("vcan*.log")) == [f"vcan{k}.log" for k in range(5)]
    assert sorted(p.name for p in (tmp_path / "a" / "timing").glob("robot*.json")) == [f"robot{k}.json"
                                                                                     for k in range(5)]
    assert not list((tmp_path / "b").glob("can/vcan[012].log"))
    assert (tmp_path / "a" / "summary.json").exists()


CHAIN16 = Path(__file__).parents[1] / "runtime" / "scenarios" / "chain16.toml"
THREE_WAY = {"a": list(range(6)), "b": list(range(6, 11)), "c": list(range(11, 16))}  # 6/5/5 of the chain


def test_sixteen_robots_over_three_hosts_give_the_in_process_truth_bit_for_bit(
        three_hosts: tuple[Namespaces, list[str]], tmp_path: Path) -> None:
    """The chain of 1 + 15 robots (``tools.bench_multihost``'s chain16) split 6/5/5 over three hosts on
    one Ethernet segment, each router linked to the two others: 1 s of lockstep, the coordinator's
    merged truth equals in-process bit for bit, and each host's own part is its columns of it."""
    hosts, addresses = three_hosts
    duration_s = 1.0
    shutil.copy(CHAIN16, tmp_path / "chain16.toml")
    deployment = tmp_path / "deployment.toml"
    deployment.write_text(f'scenario = "chain16.toml"\nduration_s = {duration_s}\nport = 7447\n' + "".join(
        f'\n[[hosts]]\nname = "{name}"\naddress = "{address}"\nrobots = {robots}\n'
        + ("coordinator = true\n" if name == "a" else "")
        for (name, robots), address in zip(THREE_WAY.items(), addresses, strict=True)))
    agents = {name: _start_agent(hosts, name, deployment, tmp_path / name, tmp_path / f"{name}.log")
              for name in "cba"}
    codes = {name: agent.wait(timeout=300) for name, agent in agents.items()}
    logs = {name: (tmp_path / f"{name}.log").read_text(errors="replace") for name in "abc"}
    assert codes == {"a": 0, "b": 0, "c": 0}, logs
    assert all("hosts a, b, c linked" in log for log in logs.values()), logs

    columns, fleet = read_truth_csv(tmp_path / "a" / "truth.csv")
    reference = run_inprocess(load_scenario(CHAIN16).with_overrides(duration_s=duration_s), progress=False)
    assert columns == reference.columns
    assert fleet.shape == reference.truth.shape == (500, 1 + 9 * 16)
    assert np.array_equal(fleet, reference.truth)  # bit for bit
    for name in "bc":  # each host simulated only its robots: its truth has their columns of the fleet's
        robots = tuple(THREE_WAY[name])
        _, part = read_truth_csv(tmp_path / name / "truth.csv", robots=robots)
        assert np.array_equal(part, reference.truth[:, [0, *(1 + 9 * k + c for k in robots for c in range(9))]])
        assert (tmp_path / "a" / "hosts" / name / "truth.csv").read_bytes() == \
            (tmp_path / name / "truth.csv").read_bytes()
    assert sorted(p.name for p in (tmp_path / "a" / "can").glob("vcan*.log")) == sorted(
        f"vcan{k}.log" for k in range(16))
    assert sorted(p.name for p in (tmp_path / "a" / "timing").glob("robot*.json")) == sorted(
        f"robot{k}.json" for k in range(16))
    assert not hosts.pids_inside()


def _wait_for(condition, timeout_s: float, what: str) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what}"
        time.sleep(0.05)


def _plant_past(run_dir: Path, t_s: float) -> bool:
    """Whether the plant of the host whose run directory is ``run_dir`` reported simulated time >= ``t_s``."""
    plant_log = run_dir / "logs" / "plant.log"
    words = plant_log.read_text().split() if plant_log.exists() else []
    return any(w == "PROGRESS" and float(words[i + 2]) >= t_s for i, w in enumerate(words[:-2]))


def _kept_i_and_ii(part: np.ndarray, robots: tuple[int, ...]) -> tuple[bool, bool]:
    """(i) and (ii) among ``robots`` over a host's truth ``part`` (columns t, then those robots' nine):
    every pair connected at the start (within L_max) stays within L_max, every pair stays beyond L_min,
    at every tick. (i) holds trivially for robots of which no two start connected (3 and 4: 2.9 m)."""
    scenario = load_scenario()
    full = np.zeros((len(part), 1 + 9 * scenario.robot_count))
    full[:, 0] = part[:, 0]
    for i, k in enumerate(robots):
        full[:, 1 + 9 * k:10 + 9 * k] = part[:, 1 + 9 * i:10 + 9 * i]
    hx, hy = TruthView.of(full, scenario.robot_count).points(scenario.offset_m)
    distance = [np.hypot(hx[:, i] - hx[:, j], hy[:, i] - hy[:, j]) for i, j in itertools.combinations(robots, 2)]
    connected = [d for d in distance if d[0] < scenario.bounds.l_max_m]
    return (all(float(d.max()) < scenario.bounds.l_max_m for d in connected),
            min(float(d.min()) for d in distance) > scenario.bounds.l_min_m)


def test_a_cut_link_is_seen_by_the_lease_and_each_host_runs_its_robots_to_the_end_naming_the_other(
        two_hosts: Namespaces, tmp_path: Path) -> None:
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), 3.0)
    b = _start_agent(two_hosts, "b", deployment, tmp_path / "b", tmp_path / "b.log")
    a = _start_agent(two_hosts, "a", deployment, tmp_path / "a", tmp_path / "a.log")
    _wait_for(lambda: _plant_past(tmp_path / "b", 0.2), 120, "host b's plant past 0.2 s")
    ip("-n", two_hosts.names[0], "link", "set", two_hosts.veths[0], "down")  # the cable out of host a
    codes = {"a": a.wait(timeout=120), "b": b.wait(timeout=120)}
    logs = {name: (tmp_path / f"{name}.log").read_text(errors="replace") for name in "ab"}
    assert codes == {"a": 3, "b": 3}, logs
    address_a, address_b = two_hosts.addresses
    assert f"host b (tcp/{address_b}:7447, robots 3, 4) left: its agent or the link to it is gone" in logs["a"]
    assert f"run failed: host(s) b (tcp/{address_b}:7447) left during the run" in logs["a"]
    assert f"host a (tcp/{address_a}:7447, robots 0, 1, 2) left" in logs["b"]
    assert f"run failed: host(s) a (tcp/{address_a}:7447) left during the run" in logs["b"]
    for host, run_dir, ours, theirs in (("a", tmp_path / "a" / "hosts" / "a", (0, 1, 2), (3, 4)),
                                        ("b", tmp_path / "b", (3, 4), (0, 1, 2))):
        # the other host's robots went with their liveliness (the lease, 2 s), before a firmware's own
        # 5 s give-up, and before the plant's command timeout could mark one of ours dead
        robot_logs = {k: (run_dir / "logs" / f"robot{k}.log").read_text() for k in ours}
        for k, text in robot_logs.items():
            assert any(f"neighbour {j} left (liveliness lost)" in text for j in theirs), (host, k, text)
            assert "treating them as lost" not in text, (host, k, text)
        assert "no voltage command" not in (run_dir / "logs" / "plant.log").read_text(), host
        _, part = read_truth_csv(run_dir / "truth.csv", robots=ours)
        assert len(part) == 1500, host  # to the end
        assert _kept_i_and_ii(part, ours) == (True, True), host
    assert not two_hosts.pids_inside()


def test_a_killed_agent_ends_the_run_on_the_other_host_naming_it_and_leaves_nothing_running(
        two_hosts: Namespaces, tmp_path: Path) -> None:
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), 3.0)
    b = _start_agent(two_hosts, "b", deployment, tmp_path / "b", tmp_path / "b.log")
    a = _start_agent(two_hosts, "a", deployment, tmp_path / "a", tmp_path / "a.log")
    _wait_for(lambda: _plant_past(tmp_path / "b", 0.2), 120, "host b's plant past 0.2 s")
    b.send_signal(signal.SIGKILL)  # the agent outright: no handler runs; its children follow their lifeline
    assert b.wait(timeout=30) == -signal.SIGKILL
    _wait_for(lambda: not two_hosts.pids(two_hosts.names[1]), 20,
              "every process of host b gone")
    code = a.wait(timeout=120)
    log = (tmp_path / "a.log").read_text(errors="replace")
    assert code == 3, log
    assert f"host b (tcp/{two_hosts.addresses[1]}:7447, robots 3, 4) left" in log
    assert f"run failed: host(s) b (tcp/{two_hosts.addresses[1]}:7447) left during the run" in log
    # host a ran to the end with its own robots, and they kept (i) and (ii) among themselves
    _, part_a = read_truth_csv(tmp_path / "a" / "hosts" / "a" / "truth.csv", robots=(0, 1, 2))
    assert len(part_a) == 1500
    assert _kept_i_and_ii(part_a, (0, 1, 2)) == (True, True)  # (i): all three started connected
    assert not two_hosts.pids_inside()
