"""The firmware's Zenoh link over real sessions: a router and its clients on loopback."""

from __future__ import annotations

import contextlib
import json
import os
import random
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from firmware_py.neighbour_link import NeighbourLink, PresenceWatcher, announce_ready, wait_ready
from protocols.neighbour import NeighbourState, NeighbourStatus, cells_around, pack_state, state_key
from runtime.zenoh_setup import ZenohRouter, client_config, open_client, router_config

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]
WAIT_S = 10.0


@pytest.fixture
def router():
    with ZenohRouter() as r:
        yield r


@pytest.fixture
def client(router):
    """Factory of client sessions of ``router``; every one is closed at teardown."""
    sessions: list[zenoh.Session] = []

    def open_one() -> zenoh.Session:
        sessions.append(open_client(router.port))
        return sessions[-1]

    yield open_one
    for s in sessions:
        s.close()
    assert all(s.is_closed() for s in sessions)


@pytest.fixture
def fleet(client):
    """Three robots, each a link on its own client session, past the start-up barrier."""
    links = [NeighbourLink(client(), robot_id, reliable=True) for robot_id in (0, 1, 2)]
    for link in links:
        link.announce_ready((0, 1, 2), WAIT_S)
    assert wait_ready(client(), (0, 1, 2), WAIT_S) >= {0, 1, 2}
    yield links
    for link in links:
        link.close()


def random_state(rng: random.Random, robot_id: int, tick: int) -> NeighbourState:
    """A state whose floats are random finite bit patterns (subnormals, -0.0 and all)."""
    floats: list[float] = []
    while len(floats) < 10:
        (value,) = struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))
        if value == value and abs(value) != float("inf"):
            floats.append(rng.choice((value, -0.0, 5e-324, value)))
    return NeighbourState(robot_id, tick, rng.randrange(-(2**63), 2**63), *floats,
                          status=NeighbourStatus(rng.randrange(32)))


def collect(link: NeighbourLink, count: int, timeout_s: float = WAIT_S) -> list[NeighbourState]:
    deadline, states = time.monotonic() + timeout_s, []
    while len(states) < count and (remaining := deadline - time.monotonic()) > 0:
        states += link.wait(remaining)
    return states


def test_configs_are_loopback_only():
    router = json.loads(router_config(7447).get_json("listen/endpoints"))
    assert router == ["tcp/127.0.0.1:7447"]
    client = client_config(7447)
    assert json.loads(client.get_json("listen/endpoints")) == []
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    for config, mode in ((router_config(7447), "router"), (client, "client")):
        assert json.loads(config.get_json("mode")) == mode
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        assert json.loads(config.get_json("scouting/gossip/enabled")) is False


def _own_listeners() -> list[tuple[str, str]]:
    """(table, local address) of every listening TCP socket this process holds, from /proc."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6"):
        with open(f"/proc/net/{table}", encoding="ascii") as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[3] == "0A" and fields[9] in inodes:  # 0A = LISTEN
                    found.append((table, fields[1]))
    return found


@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="needs Linux /proc")
def test_only_the_router_listens_and_only_on_127_0_0_1():
    before = set(_own_listeners())
    with ZenohRouter() as router, contextlib.ExitStack() as stack:
        for robot_id in range(3):
            session = stack.enter_context(open_client(router.port))
            stack.enter_context(NeighbourLink(session, robot_id, reliable=True))
        opened, port = set(_own_listeners()) - before, router.port
    assert opened == {("tcp", f"0100007F:{port:04X}")}  # 127.0.0.1 only, no tcp6, the clients none


def test_states_reach_every_other_robot_in_order_bit_exact(fleet):
    rng = random.Random(1)
    sent = {link.robot_id: [random_state(rng, link.robot_id, k) for k in range(300)] for link in fleet}
    for k in range(300):
        for link in fleet:
            link.publish(sent[link.robot_id][k])
    for link in fleet:
        got = collect(link, 600)
        assert link.stats.received == 600 and link.stats.bad_payloads == 0
        for other in fleet:
            from_other = [s for s in got if s.robot_id == other.robot_id]
            if other is link:
                assert from_other == []
            else:
                assert [pack_state(s) for s in from_other] == [pack_state(s) for s in sent[other.robot_id]]
        assert link.poll() == []
    assert [link.stats.published for link in fleet] == [300, 300, 300]


def test_burst_of_2000_states_arrives_whole(fleet):
    rng = random.Random(2)
    burst = [random_state(rng, 0, k) for k in range(2000)]
    for state in burst:
        fleet[0].publish(state)
    for link in fleet[1:]:
        assert [s.tick for s in collect(link, 2000)] == list(range(2000))
        assert link.stats.received == 2000


def test_garbage_is_counted_and_dropped(client, fleet):
    rng = random.Random(3)
    rogue = client()
    put = {"congestion_control": zenoh.CongestionControl.BLOCK}
    key = state_key(1, (0, 0))
    rogue.put(key, b"garbage", **put)
    rogue.put(key, pack_state(random_state(rng, 2, 0)), **put)  # robot 2's state on robot 1's key
    rogue.put("formation/v1/cell/0/0/robot/007/state", pack_state(random_state(rng, 7, 0)), **put)
    rogue.delete(key, **put)
    bad = bytearray(pack_state(random_state(rng, 1, 0)))
    bad[0] = 99  # unknown schema version
    rogue.put(key, bytes(bad), **put)
    good = random_state(rng, 1, 5)
    rogue.put(key, pack_state(good), **put)  # same session, so it arrives after the bad ones
    for link in (fleet[0], fleet[2]):
        assert [pack_state(s) for s in collect(link, 1)] == [pack_state(good)]
        assert link.stats.bad_payloads == 5 and link.stats.received == 1
    fleet[1].publish(random_state(rng, 1, 6))  # the link still works
    assert [s.tick for s in collect(fleet[0], 1)] == [6]


def test_state_on_own_key_from_another_session_counts_as_duplicate_id(client, fleet):
    client().put(state_key(0, (3, -2)), pack_state(random_state(random.Random(4), 0, 0)))
    fleet[1].publish(random_state(random.Random(5), 1, 1))
    assert [s.robot_id for s in collect(fleet[0], 1)] == [1]
    assert fleet[0].stats.duplicate_id == 1 and fleet[0].stats.received == 1


def test_wait_returns_empty_after_its_timeout_and_rejects_bad_timeouts(fleet):
    for timeout_s in (0.2, 0.05, 0.0):
        start = time.monotonic()
        assert fleet[0].wait(timeout_s) == []
        assert timeout_s <= time.monotonic() - start < timeout_s + 2.0
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            fleet[0].wait(bad)


def test_presence_follows_sessions(client):
    with PresenceWatcher(client()) as watcher:
        session = client()
        link = NeighbourLink(session, 5, reliable=False)
        assert watcher.wait_until_alive({5}, WAIT_S) == {5}
        assert watcher.poll() == ({5}, set())
        session.close()  # no undeclare: the session going away must be enough
        assert watcher.wait_until_gone({5}, WAIT_S) == set()
        assert watcher.poll() == (set(), {5}) and watcher.alive() == set()
        link.close()  # after its session closed: a no-op
        with pytest.raises(RuntimeError, match="closed"):
            link.poll()


def test_ready_barrier_times_out_naming_the_missing_robot(client, fleet):
    plant = client()
    with pytest.raises(TimeoutError, match=r"\[3\]"):
        wait_ready(plant, (0, 1, 2, 3), 0.3)
    with pytest.raises(TimeoutError, match=r"\[4\]"):
        announce_ready(plant, 9, fleet=(0, 4), timeout_s=0.3)
    late = NeighbourLink(client(), 3, reliable=True)
    late.announce_ready((0, 1, 2, 3), WAIT_S)
    assert wait_ready(plant, (0, 1, 2, 3), WAIT_S) == {0, 1, 2, 3}
    late.close()


CHILD = """
import sys
from dataclasses import replace
from firmware_py.neighbour_link import NeighbourLink
from runtime.zenoh_setup import open_client
with open_client(int(sys.argv[1])) as session, NeighbourLink(session, 9, reliable=True) as link:
    link.announce_ready((0, 9), 10.0)
    echoed = 0
    while echoed < int(sys.argv[2]):
        states = link.wait(10.0)
        if not states:
            sys.exit(f"no state for 10 s after {echoed} echoes")
        for state in states:
            link.publish(replace(state, robot_id=9))
            echoed += 1
    print("done", link.stats.received, link.stats.bad_payloads, flush=True)
    sys.stdin.readline()  # the parent has every echo: closing the session sooner could drop the last puts
"""


def test_states_cross_processes(router, client, started_processes):
    count = 500
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(router.port), str(count)], cwd=REPO,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started_processes.append(child)
    session = client()
    with NeighbourLink(session, 0, reliable=True) as link:
        link.announce_ready((0, 9), WAIT_S)
        assert wait_ready(session, (0, 9), WAIT_S) == {0, 9}
        rng = random.Random(6)
        sent = [random_state(rng, 0, k) for k in range(count)]
        for state in sent:
            link.publish(state)
        echoes = collect(link, count)
        assert [pack_state(s)[2:] for s in echoes] == [pack_state(s)[2:] for s in sent]  # all but the id
        assert {s.robot_id for s in echoes} == {9}
        out, err = child.communicate("bye\n", timeout=WAIT_S)
    assert child.returncode == 0, err
    assert out.split() == ["done", str(count), "0"]


def _at(robot_id: int, tick: int, x_m: float) -> NeighbourState:
    return NeighbourState(robot_id, tick, tick, x_m, 0.5, 0.0, x_m, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_watch_area_delivers_the_cells_around_and_the_partners_only(fleet):
    """Cells of 2 m: robot 0 in cell (0, 0) watches cells x -2..2 and its partner 2 anywhere."""
    watcher, mover, partner = fleet
    watcher.publish(_at(0, 0, 1.0))
    watcher.watch_area(cells_around(watcher.cell, 2), partners=[2])
    assert not watcher.watching_all
    time.sleep(0.5)  # the narrowing reaches the other sessions (declarations propagate asynchronously)
    watcher.poll()
    mover.publish(_at(1, 1, 10.5))  # cell 5: not watched
    partner.publish(_at(2, 1, 40.5))  # cell 20: not in the area, but a partner
    mover.publish(_at(1, 2, 4.5))  # cell 2, watched (the crossing is also put on cell 5's key)
    mover.publish(_at(1, 3, 5.5))  # still cell 2
    mover.publish(_at(1, 4, 6.5))  # crosses into cell 3: put on cell 2's key too, so robot 0 sees it leave
    mover.publish(_at(1, 5, 7.5))  # cell 3: not watched
    partner.publish(_at(2, 6, 0.5))  # crosses from cell 20 into the area: three deliveries, one kept
    got = collect(watcher, 5)
    time.sleep(0.3)
    got += watcher.poll()
    assert [(s.robot_id, s.tick) for s in got if s.robot_id == 1] == [(1, 2), (1, 3), (1, 4)]
    # Robot 2 comes by two routes (its partner key, the cells' keys), not ordered with each other.
    assert sorted((s.robot_id, s.tick) for s in got if s.robot_id == 2) == [(2, 1), (2, 6)]
    assert watcher.stats.overlap_duplicates == 2  # (old cell's key; new cell's key by partner and by cell)
