"""The common start of a fleet over several hosts in real time (``formation-sil host --mode realtime``).

In lockstep the hosts need no clock: each tick waits for what it needs. In real time each host's
plant runs its ticks on its own monotonic clock, and the hosts' ticks line up only if the plants
start at one instant. Monotonic clocks have a different origin on every machine; the one clock that
hosts share is the wall clock (CLOCK_REALTIME), kept within microseconds to a millisecond of each
other by NTP, or better by PTP, on real machines (on one machine, as in the tests' network
namespaces, it is the same clock). So, once every robot of the fleet is ready:

- the coordinator's plant (``announce``) picks an instant ``START_MARGIN_S`` ahead on its wall clock
  and holds the liveliness token ``protocols.fleet.fleet_start_key(instant)`` for the whole run;
- every other host's plant (``follow``) waits for that token;
- each moves the instant onto its own monotonic clock (``runtime.clock.monotonic_of_wall_ns``) and
  runs tick ``k`` at ``instant + k * T`` on it from then on: a wall clock stepped during the run
  (NTP) moves no tick; two machines' clocks running at slightly different rates do, which is what
  the plants' tick stamps show (``hil.host.tick_drift``).

Exceptions: ``TimeoutError`` (no start instant within the barrier's timeout), ``ValueError`` (an
unknown role).
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable

import zenoh

from protocols.fleet import fleet_start_key, fleet_start_key_all, parse_fleet_start_key
from runtime.clock import wall_clock_ns

START_MARGIN_S = 1.0
"""How far ahead [s] of the moment every robot is ready the coordinator puts the fleet's tick 0: the
token reaches every host in milliseconds, and a second leaves room for a loaded host."""
ROLES = ("announce", "follow")


def fleet_start(session: zenoh.Session, role: str, timeout_s: float,
                stopping: Callable[[], bool] = lambda: False) -> tuple[int, zenoh.LivelinessToken | None]:
    """The fleet's start instant [ns since the epoch, CLOCK_REALTIME] and, for ``announce``, the token
    to hold until the run ends (undeclare it, or close the session).

    Raises
    ------
    ValueError
        If ``role`` is not ``announce`` or ``follow``.
    TimeoutError
        ``follow``: no start instant within ``timeout_s`` [s, wall], or ``stopping()`` became true.
    """
    if role not in ROLES:
        raise ValueError(f"a fleet start role is announce or follow, got {role!r}")
    if role == "announce":
        instant = wall_clock_ns() + round(START_MARGIN_S * 1e9)
        return instant, session.liveliness().declare_token(fleet_start_key(instant))
    events: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
    # hand-off only: SimpleQueue.put neither blocks nor calls Zenoh
    subscriber = session.liveliness().declare_subscriber(fleet_start_key_all(), (events.put, events), history=True)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline and not stopping():
            try:
                sample = events.get(timeout=0.05)
            except queue.Empty:
                continue
            announced = parse_fleet_start_key(str(sample.key_expr))
            if sample.kind == zenoh.SampleKind.PUT and announced is not None:
                return announced, None
    finally:
        subscriber.undeclare()
    raise TimeoutError(f"no start instant from the coordinator's plant within {timeout_s:g} s")
