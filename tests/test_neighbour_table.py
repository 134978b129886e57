"""The firmware's neighbour bookkeeping: what it holds, watches and waits for (spatial subscriptions)."""

from __future__ import annotations

from firmware_py.neighbour_table import NeighbourTable
from protocols.neighbour import NeighbourState, cell_of


def state(robot_id: int, tick: int, x_m: float, y_m: float = 0.5) -> NeighbourState:
    return NeighbourState(robot_id, tick, tick * 2_000_000, x_m, y_m, 0.0, x_m, y_m, 0.0, 0.0, 0.0, 0.0, 0.0)


def table_at(x_m: float, partners: tuple[int, ...] = ()) -> NeighbourTable:
    """Robot 0's table (cells of 2 m), narrowed with robot 0 at ``x_m``."""
    t = NeighbourTable(peers=range(1, 8), cell_size_m=2.0)
    t.watch(cell_of(x_m, 0.5, 2.0), partners)
    return t


def test_the_start_waits_for_the_whole_fleet() -> None:
    t = NeighbourTable(peers=(1, 2, 3), cell_size_m=2.0)
    assert t.awaited() == [1, 2, 3]
    t.store([state(1, 0, 100.0), state(2, 0, 1.0), state(3, 0, -50.0)])  # before narrowing: all kept
    assert t.robots == [1, 2, 3] and t.missing(0) == []


def test_after_narrowing_it_waits_for_partners_and_robots_within_one_cell() -> None:
    t = NeighbourTable(peers=range(1, 6), cell_size_m=2.0)
    t.store([state(1, 0, 0.5), state(2, 0, 3.0), state(3, 0, 5.0), state(4, 0, 9.0), state(5, 0, 40.0)])
    cells = t.watch(cell_of(0.5, 0.5, 2.0), partners=[5])  # own cell (0, 0)
    assert len(cells) == 25 and (2, 2) in cells and (3, 0) not in cells
    # 1 in (0, 0), 2 in (1, 0): near; 3 in (2, 0): watched, not near; 4 in (4, 0): forgotten;
    # 5 far away, but a partner.
    assert t.robots == [1, 2, 3, 5]
    assert t.awaited() == [1, 2, 5]
    t.dead.add(2)
    assert t.awaited() == [1, 5]


def test_a_robot_that_leaves_the_watched_area_is_forgotten_and_never_waited_for() -> None:
    """The deadlock this guards against: a robot's last state inside the area was kept after it
    left, and once this firmware moved near that stale position it waited for ever."""
    t = table_at(0.5)
    t.store([state(1, 10, 4.5)])  # cell (2, 0): watched
    assert t.robots == [1]
    t.store([state(1, 20, 6.5)])  # its crossing into cell (3, 0), put on the cell it left
    assert t.robots == []
    t.watch(cell_of(2.5, 0.5, 2.0), partners=())  # this robot moves to cell (1, 0): (2, 0) is near now
    assert 1 not in t.awaited()
    t.store([state(1, 30, 5.5)])  # it comes back into the watched area
    assert t.awaited() == [1]


def test_partners_are_kept_wherever_they_are_and_awaited_before_they_are_heard() -> None:
    t = table_at(0.5, partners=(6,))
    assert t.awaited() == [6] and t.missing(0) == [6]
    t.store([state(6, 0, 1000.0)])
    assert t.robots == [6] and t.missing(0) == []


def test_the_pick_is_the_latest_state_at_or_before_the_required_exchange_and_is_kept() -> None:
    t = table_at(0.5, partners=(1,))
    t.store([state(1, 0, 0.5), state(1, 10, 0.6)])
    assert t.missing(20 * 2_000_000) == [1]
    t.store([state(1, 20, 0.7), state(1, 30, 0.8)])
    assert t.missing(20 * 2_000_000) == []
    assert t.pick(20 * 2_000_000)[1].tick == 20
    assert t.picked_for(20 * 2_000_000)
    t.store([state(1, 40, 0.9)])
    assert t.pick(20 * 2_000_000)[1].tick == 20  # the same exchange: the same pick
    assert t.pick(40 * 2_000_000)[1].tick == 40
    assert t.latest()[1].tick == 40


def test_states_of_unknown_robots_are_ignored() -> None:
    t = table_at(0.5)
    t.store([state(9, 0, 0.5)])  # not a peer (e.g. a stray id)
    assert t.robots == []


def test_a_state_that_arrives_after_a_newer_one_is_ordered_by_its_stamp() -> None:
    """Two routes (cell keys, partner key) are not ordered with each other."""
    t = table_at(0.5)
    t.store([state(1, 0, 1.0), state(1, 10, 1.2), state(1, 5, 1.1), state(1, 10, 1.2)])
    assert t.late_states == 2  # tick 5 after 10, and 10 again
    assert t.latest()[1].tick == 10  # real time uses the newest, not the last to arrive
    assert t.pick(7 * 2_000_000)[1].tick == 5  # lockstep still finds the state it needs
    assert t.missing(10 * 2_000_000) == []


def test_a_late_state_does_not_bring_back_a_robot_that_left() -> None:
    t = table_at(0.5)
    t.store([state(1, 0, 1.0), state(1, 10, 30.0)])  # robot 1 left the watched area at tick 10
    assert t.robots == []
    t.store([state(1, 5, 1.5)])  # its tick-5 state, from inside the area, comes in late
    assert t.robots == [] and t.awaited() == [] and t.late_states == 1
