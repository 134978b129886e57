"""Which neighbour states a firmware holds, which cells it watches, whom it waits for.

Pure bookkeeping (no Zenoh, no clock): the firmware process feeds it the
states its link delivers and asks it what lockstep must wait for and which
states a tick uses. See ``firmware_py.neighbour_link`` for the transport
side of the spatial subscriptions.

The rules (README, "Scale"):

- Until :meth:`NeighbourTable.watch` is first called the firmware hears the
  whole fleet (the start states, from which the law classifies its pairs).
- Then it watches the ``(2 WATCH_RADIUS_CELLS + 1)^2`` cells of ``L_max``
  around its own and its *partners* (parent and the pairs that started
  connected) wherever they are. A state of another robot from outside the
  watched area means that robot left it (a robot crossing into another cell
  publishes that state on the cell it left too) or is a late start state:
  the robot is forgotten, so nobody waits for it.
- Lockstep waits for the partners and for the robots last seen in the 3x3
  cells around its own: everything within ``L_max``. The two-cell margin of
  the watched area keeps such a robot watched while either robot moves a
  cell. A robot entering the 3x3 cells from outside is more than ``L_max``
  away, where its state adds no row to the law, so when it is first taken
  into account changes nothing.
- States of one robot can arrive out of order: each subscription (a cell,
  a partner) is its own route. A state older than the newest one seen of
  its robot is late: it is slotted into the history by its stamp (lockstep
  may need it), or dropped when the robot is no longer held, and never
  decides whether the robot left the area (``late_states`` counts them).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable

from protocols.neighbour import Cell, NeighbourState, cell_of, cells_around

WATCH_RADIUS_CELLS = 2  # watched: the 5x5 cells around the firmware's own
NEAR_RADIUS_CELLS = 1  # waited for: the 3x3 cells (everything within L_max)
HISTORY = 4  # states kept per robot (lockstep picks the one of the required exchange)

Usable = Callable[[int, int, int], bool]
"""``usable(sender, stamp_ns, required_ns)``: whether a faulted receive path may use that state
(``runtime.faults.NeighbourFaults.usable``)."""


class NeighbourTable:
    """The neighbour states of one firmware.

    Parameters
    ----------
    peers : iterable of int
        Every other robot of the fleet.
    cell_size_m : float
        Side of the grid cells [m] (``L_max``).
    history : int
        States kept per robot (more where injected faults make a pick reach further back).
    usable : callable, optional
        Injected faults: which states a pick may use (see ``Usable``); None: every state.
    expected : callable, optional
        Injected crashes: ``expected(robot, required_stamp_ns)``, whether that robot publishes the
        state lockstep would wait for (not while its firmware is down); None: every robot does.
    """

    def __init__(self, peers: Iterable[int], cell_size_m: float, history: int = HISTORY,
                 usable: Usable | None = None, expected: Callable[[int, int], bool] | None = None) -> None:
        self.peers = frozenset(peers)
        self.history = max(HISTORY, int(history))
        self.usable = usable
        self.expected = expected
        self.cell_size_m = float(cell_size_m)
        self.partners: frozenset[int] = frozenset()
        self.own_cell: Cell | None = None
        self.watched_cells: frozenset[Cell] | None = None  # None: the whole fleet (the start)
        self.dead: set[int] = set()
        self._history: dict[int, deque[NeighbourState]] = {}
        self._newest_ns: dict[int, int] = {}  # per robot, the newest stamp ever stored (held or not)
        self._picked_for: int | None = None
        self._picked: dict[int, NeighbourState] = {}
        self.late_states = 0

    @property
    def robots(self) -> list[int]:
        """The robots whose states are held (watched and heard), sorted."""
        return sorted(self._history)

    def _cell(self, state: NeighbourState) -> Cell:
        return cell_of(state.hx_m, state.hy_m, self.cell_size_m)

    def store(self, states: Iterable[NeighbourState]) -> None:
        """Take delivered states, in arrival order (see the rules above)."""
        watched, partners = self.watched_cells, self.partners
        for s in states:
            j = s.robot_id
            if j not in self.peers:
                continue
            newest_ns = self._newest_ns.get(j)
            if newest_ns is not None and s.stamp_ns <= newest_ns:
                self._store_late(s)
                continue
            self._newest_ns[j] = s.stamp_ns
            if watched is not None and j not in partners and self._cell(s) not in watched:
                self._history.pop(j, None)  # it left the watched area
                continue
            history = self._history.get(j)
            if history is None:
                history = self._history[j] = deque(maxlen=self.history)
            history.append(s)

    def _store_late(self, s: NeighbourState) -> None:
        """A state that arrived after a newer one of its robot: keep the history in stamp order."""
        self.late_states += 1
        history = self._history.get(s.robot_id)
        if history is None or any(h.stamp_ns == s.stamp_ns for h in history):
            return  # forgotten robot (a late state must not bring it back), or a repeat
        ordered = sorted([*history, s], key=lambda h: h.stamp_ns)
        history.clear()
        history.extend(ordered[-self.history:])

    def watch(self, own_cell: Cell, partners: Iterable[int]) -> list[Cell]:
        """This firmware is in ``own_cell`` now: the cells to watch; robots outside them are forgotten."""
        self.own_cell = own_cell
        self.partners = frozenset(partners)
        cells = cells_around(own_cell, WATCH_RADIUS_CELLS)
        self.watched_cells = frozenset(cells)
        for j in [j for j, h in self._history.items()
                  if j not in self.partners and self._cell(h[-1]) not in self.watched_cells]:
            del self._history[j]
        return cells

    def awaited(self) -> list[int]:
        """Lockstep: the live robots whose state of the required exchange a tick must hold."""
        if self.watched_cells is None or self.own_cell is None:
            return sorted(self.peers - self.dead)  # the start: the whole fleet
        near = set(cells_around(self.own_cell, NEAR_RADIUS_CELLS))
        wanted = {j for j, h in self._history.items() if self._cell(h[-1]) in near} | self.partners
        return sorted(wanted - self.dead)

    def missing(self, required_stamp_ns: int) -> list[int]:
        """The awaited robots without a state stamped at or after ``required_stamp_ns`` yet."""
        expected = self.expected
        return [j for j in self.awaited()
                if (expected is None or expected(j, required_stamp_ns))
                and not any(s.stamp_ns >= required_stamp_ns for s in self._history.get(j, ()))]

    def pick(self, required_stamp_ns: int) -> dict[int, NeighbourState]:
        """Lockstep: each robot's latest state stamped at or before ``required_stamp_ns``.

        Called once the awaited states are in (``missing`` is empty). The pick is
        kept until the required exchange changes (once per exchange period).
        """
        if required_stamp_ns != self._picked_for:
            table = {}
            usable = self.usable
            for j, h in self._history.items():
                eligible = [s for s in h if s.stamp_ns <= required_stamp_ns
                            and (usable is None or usable(j, s.stamp_ns, required_stamp_ns))]
                if eligible:
                    table[j] = eligible[-1]
            self._picked_for, self._picked = required_stamp_ns, table
        return self._picked

    def picked_for(self, required_stamp_ns: int) -> bool:
        """Whether the pick for ``required_stamp_ns`` is already made (no need to wait or poll)."""
        return required_stamp_ns == self._picked_for

    def latest(self, now_ns: int = 0) -> dict[int, NeighbourState]:
        """Real time: each held robot's newest state (with injected faults: the newest usable at ``now_ns``)."""
        usable = self.usable
        if usable is None:
            return {j: h[-1] for j, h in self._history.items() if h}
        table = {}
        for j, h in self._history.items():
            eligible = [s for s in h if usable(j, s.stamp_ns, now_ns)]
            if eligible:
                table[j] = eligible[-1]
        return table
