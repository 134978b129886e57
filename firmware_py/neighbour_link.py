"""The firmware's Zenoh port: neighbour states, presence and the lockstep start-up barrier.

This is a process-layer module (it does I/O); the pure modules of
``firmware_py`` never import it. Keys and the payload schema come from
:mod:`protocols.neighbour`; nothing here spells a key expression.

Threading. No Zenoh callback does any work: every Python callback used
(states, presence, start-up) hands its sample to a ``queue.SimpleQueue``
and returns, which neither blocks nor calls Zenoh (the zenoh docs warn of
deadlocks otherwise); the owner's thread reads the queue. A
:class:`NeighbourLink` belongs to one thread. One queue serves every
subscription of a link, so :meth:`NeighbourLink.wait` is a plain bounded
``get``. (Measured on the 2-core machine with a codec-free prototype
exchanging a state every tick: a callback into a ``SimpleQueue`` ran 1,030
ticks/s against 1,440 for a blocking channel ``recv()``; at the rig's
exchange rate, one tick in ten, the difference is lost in the noise, and
the queue is what lets one wait cover many subscriptions.)

Spatial subscriptions (scale). A link publishes each state on the key of
the grid cell of its point ``h`` (cells of ``cell_size_m``, the
scenario's ``L_max``). It starts subscribed to the whole fleet (the
start-up states, which the law needs to classify its pairs); then
:meth:`NeighbourLink.watch_area` narrows it to the cells around its own
and to its fixed partners: Zenoh delivers only those states, so the
receive cost grows with neighbours, not with the fleet. Changing the
subscriptions declares the new ones before undeclaring the old ones (one
session's declarations reach the router in order), so a cell watched
before and after never misses a state; a robot that crosses into another
cell publishes that state on both cells' keys, so whoever watched the old
cell sees it leave. Overlapping subscriptions and those double puts
deliver a state twice: a payload equal to one of the last
``_RECENT_PAYLOADS`` accepted from its robot is dropped
(``stats.overlap_duplicates``). The routes are not ordered with each other,
so a robot's states can arrive out of order; the firmware's
``NeighbourTable`` orders them by stamp.

Back-pressure. The queue is unbounded: drain it (``poll`` or ``wait``) at
least once per exchange, or states pile up in memory.

Start-up barrier (lockstep). The plant may send SYNC(0) only once every
publisher reaches every subscriber. Seeing a firmware's token from the
plant's session is not enough: a client routes its puts by what *its own*
session has heard of, so another client can still drop states for a
subscriber the plant already knows about (seen here: 4 of 100 first puts
lost when a third session watched the new subscriber's token, none of 100
when the publishing session did). Hence two phases: each
:class:`NeighbourLink` declares its subscriber and then its ``alive`` token
(in that order, on one link, so whoever sees the token has heard of the
subscriber); :func:`announce_ready` waits until the firmware's own session
sees the ``alive`` token of every robot of the fleet, then declares a
``ready`` liveliness token; the plant's :func:`wait_ready` (history on, so
late subscribers see earlier tokens) returns once every robot's ``ready``
token is present.

Exceptions: :class:`TimeoutError` (built in) from the waits, naming the
missing robots; ``zenoh.ZError`` from a session that is closed or broken.
"""

from __future__ import annotations

import math
import queue
import time
from collections import deque
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass
from types import TracebackType

import zenoh

from protocols.neighbour import (
    Cell,
    NeighbourProtocolError,
    NeighbourState,
    cell_of,
    cell_states_key,
    liveliness_key,
    liveliness_key_all,
    pack_state,
    ready_key,
    ready_key_all,
    robot_id_from_key,
    robot_states_key,
    state_key,
    state_key_all,
    unpack_state,
)

__all__ = [
    "DEFAULT_CELL_SIZE_M",
    "LinkStats",
    "NeighbourLink",
    "PresenceWatcher",
    "announce_ready",
    "wait_ready",
]

DEFAULT_CELL_SIZE_M = 2.0
"""Cell side of the state keys when none is given (the default scenario's ``L_max``)."""

_KEY_CACHE_SIZE = 4096  # state keys whose robot id is remembered (cells x robots seen)
_RECENT_PAYLOADS = 4  # per robot: a state can come by up to three routes, in any order


@dataclass
class LinkStats:
    """Counters of one :class:`NeighbourLink`.

    Attributes
    ----------
    received : int
        Neighbour states accepted (returned by ``poll``/``wait``).
    bad_payloads : int
        Samples dropped because the payload failed ``unpack_state``, the key
        was not a robot state key, the payload named another robot than its
        key, or the sample was a DELETE.
    published : int
        States this link published.
    duplicate_id : int
        States from another session with this robot's own id: two firmwares
        configured with one robot id. Dropped.
    overlap_duplicates : int
        A state received a second time (two subscriptions matching it, or
        the double put of a cell crossing). Dropped.
    """

    received: int = 0
    bad_payloads: int = 0
    published: int = 0
    duplicate_id: int = 0
    overlap_duplicates: int = 0


def _check_timeout(timeout_s: float) -> float:
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) \
            or not math.isfinite(timeout_s) or timeout_s < 0:
        raise ValueError(f"timeout_s must be a finite number of seconds >= 0, got {timeout_s!r}")
    return float(timeout_s)


class NeighbourLink:
    """One robot's neighbour-state link over a caller-owned Zenoh session.

    Declares a fleet-wide state subscriber (until :meth:`watch_area`) and
    then a liveliness token on ``liveliness_key(robot_id)``, in this order
    (see the start-up barrier above). States go out on the key of their
    cell (express, reliable, remote destinations only: they never loop back).

    Parameters
    ----------
    session : zenoh.Session
        Open session (a client of the rig's router); the caller closes it.
    robot_id : int
        This robot, 0 (leader) .. 255.
    reliable : bool
        Lockstep (``True``): congestion control BLOCK, a publish waits
        rather than drop a state (a dropped state deadlocks the fleet).
        Real time (``False``): DROP, a publish never stalls the loop.
    cell_size_m : float
        Side of the grid cells of the state keys [m]; the rig uses ``L_max``.

    Raises
    ------
    protocols.neighbour.KeyExpressionError
        If ``robot_id`` is not in [0, 255].
    ValueError
        If ``cell_size_m`` is not positive.
    zenoh.ZError
        If the session is closed.
    """

    def __init__(self, session: zenoh.Session, robot_id: int, *, reliable: bool,
                 cell_size_m: float = DEFAULT_CELL_SIZE_M) -> None:
        liveliness = liveliness_key(robot_id)  # validates robot_id
        cell_of(0.0, 0.0, cell_size_m)  # validates the size
        self.robot_id = robot_id
        self.reliable = bool(reliable)
        self.cell_size_m = float(cell_size_m)
        self.stats = LinkStats()
        self.cell: Cell | None = None  # the cell of the last state published
        self._session = session
        self._congestion = zenoh.CongestionControl.BLOCK if self.reliable else zenoh.CongestionControl.DROP
        self._publishers: dict[Cell, zenoh.Publisher] = {}
        self._inbox: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        self._recent_payloads: dict[int, deque[bytes]] = {}
        self._key_ids: dict[str, int] = {}
        self._ready_token: zenoh.LivelinessToken | None = None
        self._closed = False
        # Subscriptions by what they select: "all", ("cell", cell) or ("robot", id).
        self._subscribers: dict[object, zenoh.Subscriber] = {"all": self._subscribe(state_key_all())}
        self._token = session.liveliness().declare_token(liveliness)

    # ------------------------------------------------------------------ I/O

    def publish(self, state: NeighbourState) -> None:
        """Publish this robot's state on its cell's key (and on the previous cell's, on a crossing).

        Raises
        ------
        ValueError
            If ``state.robot_id`` is not this link's robot.
        RuntimeError
            If the link is closed.
        protocols.neighbour.PayloadError
            If the state cannot be packed (non-finite float, out-of-range field).
        """
        self._check_open()
        if state.robot_id != self.robot_id:
            raise ValueError(f"link of robot {self.robot_id} cannot publish a state of robot {state.robot_id}")
        payload = pack_state(state)
        cell = cell_of(state.hx_m, state.hy_m, self.cell_size_m)
        if self.cell is not None and cell != self.cell:
            self._publisher(self.cell).put(payload)  # the watchers of the old cell see it leave
            stale = [c for c in self._publishers if c not in (cell, self.cell)]
            for old in stale:
                self._publishers.pop(old).undeclare()
        self._publisher(cell).put(payload)
        self.cell = cell
        self.stats.published += 1

    def watch_area(self, cells: Iterable[Cell], partners: Iterable[int]) -> None:
        """Receive only the states of robots in ``cells`` and of ``partners`` (wherever they are).

        The first call ends the fleet-wide subscription. New subscriptions
        are declared before the ones no longer wanted are undeclared.

        Raises
        ------
        RuntimeError
            If the link is closed.
        """
        self._check_open()
        wanted: dict[object, str] = {("cell", c): cell_states_key(c) for c in cells}
        wanted.update({("robot", j): robot_states_key(j) for j in partners if j != self.robot_id})
        for selector, key in wanted.items():
            if selector not in self._subscribers:
                self._subscribers[selector] = self._subscribe(key)
        for selector in [sel for sel in self._subscribers if sel not in wanted]:
            self._subscribers.pop(selector).undeclare()

    @property
    def watching_all(self) -> bool:
        """Whether the link still receives the whole fleet (no :meth:`watch_area` yet)."""
        return "all" in self._subscribers

    def poll(self) -> list[NeighbourState]:
        """Every neighbour state received so far, in arrival order, without blocking.

        States of this robot are skipped; a bad sample is counted in
        ``stats.bad_payloads`` and dropped. Never raises for a bad payload
        (``RuntimeError`` if the link is closed).
        """
        self._check_open()
        states: list[NeighbourState] = []
        get = self._inbox.get_nowait
        try:
            while True:
                self._take(get(), states)
        except queue.Empty:
            pass
        return states

    def wait(self, timeout_s: float) -> list[NeighbourState]:
        """Block up to ``timeout_s`` [s] for at least one neighbour state, then drain.

        Returns an empty list on timeout (the caller decides whether a
        missing state is a fault).

        Raises
        ------
        ValueError
            If ``timeout_s`` is negative or not finite.
        RuntimeError
            If the link is closed.
        """
        deadline_s = time.monotonic() + _check_timeout(timeout_s)
        states = self.poll()
        while not states:
            remaining = deadline_s - time.monotonic()
            if remaining <= 0:
                break
            try:
                self._take(self._inbox.get(timeout=remaining), states)
            except queue.Empty:
                break
        states.extend(self.poll())
        return states

    def announce_ready(self, fleet: Collection[int], timeout_s: float) -> None:
        """Start-up barrier, firmware side: see :func:`announce_ready`; the token lives as long as the link."""
        if self._ready_token is None:
            self._ready_token = announce_ready(self._session, self.robot_id, fleet=fleet, timeout_s=timeout_s)

    # ------------------------------------------------------------ internals

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"the neighbour link of robot {self.robot_id} is closed")

    def _subscribe(self, key: str) -> zenoh.Subscriber:
        # hand-off only: SimpleQueue.put neither blocks nor calls Zenoh
        return self._session.declare_subscriber(key, (self._inbox.put, self._inbox))

    def _publisher(self, cell: Cell) -> zenoh.Publisher:
        publisher = self._publishers.get(cell)
        if publisher is None:
            publisher = self._publishers[cell] = self._session.declare_publisher(
                state_key(self.robot_id, cell), congestion_control=self._congestion, express=True,
                reliability=zenoh.Reliability.RELIABLE, allowed_destination=zenoh.Locality.REMOTE)
        return publisher

    def _take(self, sample: zenoh.Sample, out: list[NeighbourState]) -> None:
        key = str(sample.key_expr)
        try:
            robot_id = self._key_ids.get(key)
            if robot_id is None:
                robot_id = robot_id_from_key(key)
                if len(self._key_ids) < _KEY_CACHE_SIZE:
                    self._key_ids[key] = robot_id
            if sample.kind != zenoh.SampleKind.PUT:
                raise NeighbourProtocolError(f"{sample.kind} on {key}")
            payload = sample.payload.to_bytes()
            if robot_id == self.robot_id:  # a second robot with our id
                self.stats.duplicate_id += 1
                return
            recent = self._recent_payloads.get(robot_id)
            if recent is not None and payload in recent:
                self.stats.overlap_duplicates += 1  # the same state through a second route
                return
            state = unpack_state(payload, expected_robot_id=robot_id)
        except NeighbourProtocolError:
            self.stats.bad_payloads += 1
            return
        if recent is None:
            recent = self._recent_payloads[robot_id] = deque(maxlen=_RECENT_PAYLOADS)
        recent.append(payload)
        self.stats.received += 1
        out.append(state)

    # ------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Undeclare the token(s), the subscribers and the publishers (idempotent); the session stays open."""
        if self._closed:
            return
        self._closed = True
        entities: list[zenoh.LivelinessToken | zenoh.Subscriber | zenoh.Publisher | None] = [
            self._ready_token, self._token, *self._subscribers.values(), *self._publishers.values()]
        for entity in entities:
            if entity is not None:
                entity.undeclare()  # a no-op once the session is closed

    def __enter__(self) -> NeighbourLink:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class PresenceWatcher:
    """Which robots hold a liveliness token on a key expression (``liveliness_key_all()`` by default).

    History is on: tokens declared before the watcher are reported too.
    Tokens on keys that are not per-robot keys of the rig are ignored.

    Parameters
    ----------
    session : zenoh.Session
        Open session; the caller closes it.
    key_expr : str, optional
        A per-robot liveliness key expression from :mod:`protocols.neighbour`
        (``liveliness_key_all()`` or ``ready_key_all()``).
    """

    def __init__(self, session: zenoh.Session, key_expr: str | None = None) -> None:
        self._events: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        self._alive: set[int] = set()
        self._appeared: set[int] = set()
        self._disappeared: set[int] = set()
        # hand-off only: SimpleQueue.put neither blocks nor calls Zenoh
        self._subscriber = session.liveliness().declare_subscriber(
            liveliness_key_all() if key_expr is None else key_expr, (self._events.put, self._events),
            history=True)

    def alive(self) -> set[int]:
        """Robot ids holding a token now (as far as this session has heard)."""
        self._drain(None)
        return set(self._alive)

    def poll(self) -> tuple[set[int], set[int]]:
        """``(appeared, disappeared)`` since the last ``poll``.

        An id that came and went (or went and came back) in between is in
        both; :meth:`alive` says where it ended.
        """
        self._drain(None)
        changes = (self._appeared, self._disappeared)
        self._appeared, self._disappeared = set(), set()
        return changes

    def wait_until_alive(self, robot_ids: Iterable[int], timeout_s: float) -> set[int]:
        """Block until every id in ``robot_ids`` holds a token; returns :meth:`alive`.

        Raises
        ------
        TimeoutError
            After ``timeout_s`` [s], naming the missing ids.
        """
        wanted = set(robot_ids)
        self._wait(lambda: wanted <= self._alive, timeout_s,
                   lambda: f"robots {sorted(wanted - self._alive)} have no token after {timeout_s} s")
        return set(self._alive)

    def wait_until_gone(self, robot_ids: Iterable[int], timeout_s: float) -> set[int]:
        """Block until no id in ``robot_ids`` holds a token; returns :meth:`alive`.

        Raises
        ------
        TimeoutError
            After ``timeout_s`` [s], naming the ids still present.
        """
        wanted = set(robot_ids)
        self._wait(lambda: not wanted & self._alive, timeout_s,
                   lambda: f"robots {sorted(wanted & self._alive)} still hold a token after {timeout_s} s")
        return set(self._alive)

    def close(self) -> None:
        """Undeclare the liveliness subscriber (idempotent)."""
        self._subscriber.undeclare()

    def __enter__(self) -> PresenceWatcher:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _wait(self, done: Callable[[], bool], timeout_s: float, message: Callable[[], str]) -> None:
        deadline_s = time.monotonic() + _check_timeout(timeout_s)
        self._drain(None)
        while not done():
            remaining = deadline_s - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(message())
            self._drain(remaining)

    def _drain(self, block_s: float | None) -> None:
        """Apply every queued event; with ``block_s``, first wait up to that long for one."""
        try:
            sample = self._events.get(timeout=block_s) if block_s is not None else self._events.get_nowait()
            while True:
                self._apply(sample)
                sample = self._events.get_nowait()
        except queue.Empty:
            pass

    def _apply(self, sample: zenoh.Sample) -> None:
        try:
            robot_id = robot_id_from_key(str(sample.key_expr))
        except NeighbourProtocolError:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            if robot_id not in self._alive:
                self._alive.add(robot_id)
                self._appeared.add(robot_id)
        elif robot_id in self._alive:
            self._alive.discard(robot_id)
            self._disappeared.add(robot_id)


def announce_ready(session: zenoh.Session, robot_id: int, *, fleet: Collection[int] = (),
                   timeout_s: float = 10.0) -> zenoh.LivelinessToken:
    """Start-up barrier, firmware side: declare the ``ready_key(robot_id)`` liveliness token.

    Call it after the robot's :class:`NeighbourLink` exists. It first waits
    until this session sees the ``alive`` token of every robot in ``fleet``
    (pass the whole fleet): only then do this robot's publications reach
    their subscribers. Keep the returned token (undeclare it, or close the
    session, to withdraw).

    Raises
    ------
    TimeoutError
        If some robot of ``fleet`` shows no ``alive`` token within ``timeout_s`` [s] (named).
    protocols.neighbour.KeyExpressionError
        If ``robot_id`` is not in [0, 255].
    """
    key = ready_key(robot_id)  # validates before waiting
    if fleet:
        with PresenceWatcher(session, liveliness_key_all()) as watcher:
            watcher.wait_until_alive(fleet, timeout_s)
    return session.liveliness().declare_token(key)


def wait_ready(session: zenoh.Session, robot_ids: Iterable[int], timeout_s: float) -> set[int]:
    """Start-up barrier, plant side: block until every robot in ``robot_ids`` has announced ready.

    Returns the set of robots holding a ready token (at least ``robot_ids``).

    Raises
    ------
    TimeoutError
        After ``timeout_s`` [s], naming the robots that are not ready.
    """
    with PresenceWatcher(session, ready_key_all()) as watcher:
        return watcher.wait_until_alive(robot_ids, timeout_s)
