"""Monotonic time, sleeping to absolute deadlines, and fixed-rate loops.

Pure code never reads the clock (house style 2): it receives ``t``/``dt``.
The process layers time their loops with :func:`monotonic_ns` or the
``wake_ns`` that :class:`PeriodicLoop` hands them (their time-outs read
``time.monotonic()`` directly). Never ``time.time()`` for intervals, never
``sleep(period)`` in a loop; the wall clock is read only for MAVLink
signing timestamps (:func:`mavlink_signing_epoch_10us`) and for the
recordings' time stamps (:func:`wall_clock_ns`: firmware traces, the
MAVLink router's tlogs), which are set beside the candump logs' wall clock,
and across the hosts of a fleet in real time, the one clock they share: the
fleet's start instant (:func:`monotonic_of_wall_ns` puts it on this host's
monotonic clock) and the wall time of each plant tick, to say how far the
hosts' ticks drifted apart.

- :func:`monotonic_ns`: ``time.monotonic_ns()`` (CLOCK_MONOTONIC on Linux); :func:`thread_cpu_ns`:
  the calling thread's CPU time, for what a piece of work costs.
- :func:`sleep_until_ns`: sleep until an absolute monotonic deadline.
- :class:`PeriodicSchedule`: the pure logic of a fixed-rate loop, as
  ros2_control's periodic policy and python-can's cyclic sender do it:
  ``next += period``; a cycle that ends after the next deadline counts one
  overrun and skips the missed cycles, so the next deadline is the first
  grid point ``start + k * period`` not in the past (never a burst of
  catch-up cycles).
- :class:`PeriodicLoop`: an iterator over cycles built on both, with an
  injectable clock and sleeper (tests use a fake clock) and a
  :class:`runtime.timing.JitterRecorder` of wake-up lateness and period jitter.
- :class:`PhaseRule`: where a real-time firmware's cycles sit against the
  drivers' sampling, and how long a cycle waits for the sample it needs.

A typical firmware run loop::

    loop = PeriodicLoop(period_ns=2_000_000)          # 500 Hz
    for cycle, deadline_ns, wake_ns in loop:
        ...                                           # read, compute, send
        if stopping:
            loop.stop()
    summary["timing"] = loop.summary()

Sleep precision, measured here (2-core machine shared with other work, load
average about 2.5, Python 3.11, a 500 Hz :class:`PeriodicLoop` of 2,500
empty cycles with ``sleeper=lambda d: sleep_until_ns(d, spin_ns=...)``): with
``time.sleep`` alone the wake-up is 73 us late at the median (Linux timer
slack is 50 us), 90-120 us at p99, a few ms at worst (preemption), at 1.8 %
of a core. A final busy spin of 200 us (``spin_ns=200_000``) brings the
median to 1 us and p99 to 1-2 us, but costs 8.3 % of a core per loop and
leaves the worst case (a few ms) unchanged; the period jitter (interval
deviation) p99 was 20-260 us with or without it, dominated by load. A
constant lateness does not move the period, so the default is no spin.

Exceptions: :class:`ClockError` (also a ``ValueError``).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

from runtime.timing import DEFAULT_CAPACITY, JitterRecorder

__all__ = [
    "MAX_SPIN_NS",
    "ClockError",
    "CycleDecision",
    "FleetSlot",
    "PeriodicLoop",
    "PeriodicSchedule",
    "PhaseRule",
    "SampleAnchor",
    "monotonic_ns",
    "monotonic_of_stamp",
    "monotonic_of_wall_ns",
    "sleep_until_ns",
    "thread_cpu_ns",
    "wall_clock_ns",
]

MAX_SPIN_NS = 200_000
"""Longest final busy spin :func:`sleep_until_ns` accepts [ns]."""

Clock = Callable[[], int]
"""A monotonic clock returning integer nanoseconds."""


class ClockError(ValueError):
    """Invalid argument to a clock helper (period, spin)."""


def monotonic_ns() -> int:
    """Monotonic time [ns] (``time.monotonic_ns``; arbitrary origin, never goes back)."""
    return time.monotonic_ns()


def sleep_until_ns(
    deadline_ns: int,
    clock: Clock = monotonic_ns,
    *,
    spin_ns: int = 0,
    sleep: Callable[[float], object] = time.sleep,
) -> int:
    """Sleep until ``clock() >= deadline_ns``; return the clock at wake-up [ns].

    Parameters
    ----------
    deadline_ns : int
        Absolute deadline on ``clock`` [ns]; in the past: returns at once.
    clock : callable returning int
        The clock the deadline is on [ns]; :func:`monotonic_ns` by default.
    spin_ns : int
        Sleep until ``spin_ns`` before the deadline, then busy-wait on
        ``clock`` for the rest [ns], 0..:data:`MAX_SPIN_NS`. Default 0: the
        spin trades CPU for precision (see the module notes) and is not
        worth it on a loaded two-core machine.
    sleep : callable taking seconds
        ``time.sleep`` by default (it restarts itself after signals).

    Returns
    -------
    int
        ``clock()`` when the wait ended [ns], ``>= deadline_ns``.

    Raises
    ------
    ClockError
        If ``spin_ns`` is outside 0..MAX_SPIN_NS.
    """
    if not 0 <= spin_ns <= MAX_SPIN_NS:
        raise ClockError(f"spin_ns must be in 0..{MAX_SPIN_NS} ns, got {spin_ns}")
    now = clock()
    # time.sleep may wake a little early on some platforms: loop until due.
    while (remaining := deadline_ns - now) > spin_ns:
        sleep((remaining - spin_ns) * 1e-9)
        now = clock()
    while now < deadline_ns:
        now = clock()
    return now


class CycleDecision(NamedTuple):
    """What a periodic loop does after a cycle.

    Attributes
    ----------
    next_deadline_ns : int
        Absolute deadline of the next cycle [ns], on the grid ``start + k * period``.
    missed_cycles : int
        Cycles skipped because this one ended after their deadline (0 when on time).
    """

    next_deadline_ns: int
    missed_cycles: int


class PeriodicSchedule:
    """Deadlines of a fixed-rate loop: ``start + k * period``, skipping missed cycles.

    Pure logic, no clock: the caller says when each cycle ended.

    Parameters
    ----------
    period_ns : int
        Period [ns], positive.
    start_ns : int
        Deadline of cycle 0 [ns] on the caller's clock.

    Attributes
    ----------
    next_index : int
        Index ``k`` of the next cycle to run (0 before the first ``after_cycle``).
    next_deadline_ns : int
        Its deadline, ``start_ns + next_index * period_ns`` [ns].
    cycles : int
        Cycles reported done through :meth:`after_cycle`.
    overruns : int
        Cycles that ended after the next cycle's deadline.
    skipped : int
        Cycles skipped in total because of overruns.

    Raises
    ------
    ClockError
        If ``period_ns`` is not a positive integer.

    >>> s = PeriodicSchedule(period_ns=1_000, start_ns=0)
    >>> s.after_cycle(now_ns=400)      # cycle 0 ended on time
    CycleDecision(next_deadline_ns=1000, missed_cycles=0)
    >>> s.after_cycle(now_ns=4_500)    # cycle 1 ran 3.5 periods: cycles 2, 3, 4 skipped
    CycleDecision(next_deadline_ns=5000, missed_cycles=3)
    >>> s.cycles, s.overruns, s.skipped
    (2, 1, 3)
    """

    __slots__ = ("period_ns", "start_ns", "next_index", "next_deadline_ns", "cycles", "overruns", "skipped")

    def __init__(self, period_ns: int, start_ns: int) -> None:
        if not isinstance(period_ns, int) or isinstance(period_ns, bool) or period_ns <= 0:
            raise ClockError(f"period_ns must be a positive integer [ns], got {period_ns!r}")
        self.period_ns = period_ns
        self.start_ns = int(start_ns)
        self.next_index = 0
        self.next_deadline_ns = self.start_ns
        self.cycles = 0
        self.overruns = 0
        self.skipped = 0

    def after_cycle(self, now_ns: int) -> CycleDecision:
        """Report that the current cycle ended at ``now_ns`` [ns]; return the next deadline.

        If ``now_ns`` is at or before the following deadline, that is the
        next one. Otherwise one overrun is counted and every cycle whose
        deadline has passed is skipped: the next deadline is the first grid
        point at or after ``now_ns``.
        """
        self.cycles += 1
        index = self.next_index + 1
        deadline = self.start_ns + index * self.period_ns
        missed = 0
        if now_ns > deadline:
            due = -(-(now_ns - self.start_ns) // self.period_ns)  # ceil: first grid point >= now
            missed = due - index
            index, deadline = due, self.start_ns + due * self.period_ns
            self.overruns += 1
            self.skipped += missed
        self.next_index, self.next_deadline_ns = index, deadline
        return CycleDecision(deadline, missed)

    def shift(self, delta_ns: int) -> None:
        """Move the whole grid by ``delta_ns`` [ns] (a re-phased loop: see :class:`SampleAnchor`);
        the cycle indices stay.

        >>> s = PeriodicSchedule(period_ns=1_000, start_ns=0)
        >>> s.shift(-200); s.after_cycle(now_ns=300)
        CycleDecision(next_deadline_ns=800, missed_cycles=0)
        """
        self.start_ns += delta_ns
        self.next_deadline_ns += delta_ns


class PeriodicLoop:
    """Iterate over the cycles of a fixed-rate loop on absolute deadlines.

    Each step sleeps until the next deadline and yields
    ``(cycle_index, deadline_ns, wake_ns)``; when the body asks for the next
    step, the cycle is reported done at ``clock()`` (see
    :class:`PeriodicSchedule`: overruns counted, missed cycles skipped,
    never a burst). Wake-up lateness and period jitter go to :attr:`jitter`.

    Parameters
    ----------
    period_ns : int
        Period [ns], positive.
    clock : callable returning int
        Monotonic clock [ns]; :func:`monotonic_ns` by default.
    sleeper : callable taking a deadline [ns], optional
        Blocks until ``clock()`` reaches the deadline; by default
        :func:`sleep_until_ns` on ``clock``. A fake clock brings its own.
    start_ns : int, optional
        Deadline of cycle 0 [ns]; default: ``clock()`` when iteration starts.
    max_cycles : int, optional
        Stop after this many cycles have run.
    capacity : int
        Samples kept per timing statistic (see :class:`runtime.timing.LatencyStats`).

    Attributes
    ----------
    schedule : PeriodicSchedule or None
        The deadlines and counters, once iteration has started.
    jitter : JitterRecorder
        Lateness (``wake - deadline``) and period jitter of every cycle run.

    Notes
    -----
    A cycle left with ``break`` is not reported done (it has no end time);
    call :meth:`stop` instead to end the loop after the current cycle.
    """

    def __init__(
        self,
        period_ns: int,
        clock: Clock = monotonic_ns,
        sleeper: Callable[[int], object] | None = None,
        *,
        start_ns: int | None = None,
        max_cycles: int | None = None,
        capacity: int = DEFAULT_CAPACITY,
    ) -> None:
        if not isinstance(period_ns, int) or isinstance(period_ns, bool) or period_ns <= 0:
            raise ClockError(f"period_ns must be a positive integer [ns], got {period_ns!r}")
        if max_cycles is not None and max_cycles < 0:
            raise ClockError(f"max_cycles must be >= 0, got {max_cycles}")
        self.period_ns = period_ns
        self._clock = clock
        self._sleeper: Callable[[int], object] = sleeper or (lambda deadline: sleep_until_ns(deadline, clock))
        self._start_ns = start_ns
        self._max_cycles = max_cycles
        self._stopping = False
        self.schedule: PeriodicSchedule | None = None
        self.jitter = JitterRecorder(period_ns, capacity)

    def stop(self) -> None:
        """End the iteration once the current cycle is done (it is still counted)."""
        self._stopping = True

    @property
    def cycles(self) -> int:
        """Cycles reported done (see :attr:`PeriodicSchedule.cycles`)."""
        return self.schedule.cycles if self.schedule else 0

    @property
    def overruns(self) -> int:
        """Cycles that ended after the next deadline."""
        return self.schedule.overruns if self.schedule else 0

    @property
    def skipped(self) -> int:
        """Cycles skipped because of overruns."""
        return self.schedule.skipped if self.schedule else 0

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        if self.schedule is not None:
            raise ClockError("a PeriodicLoop can be iterated only once")
        start = self._clock() if self._start_ns is None else self._start_ns
        schedule = self.schedule = PeriodicSchedule(self.period_ns, start)
        clock, sleeper, record = self._clock, self._sleeper, self.jitter.record
        ran = 0
        while not self._stopping and (self._max_cycles is None or ran < self._max_cycles):
            index, deadline = schedule.next_index, schedule.next_deadline_ns
            sleeper(deadline)
            wake = clock()
            record(index, deadline, wake)
            yield index, deadline, wake
            ran += 1
            schedule.after_cycle(clock())

    def shift(self, delta_ns: int) -> None:
        """Move the deadlines of this and every later cycle by ``delta_ns`` [ns] (see
        :meth:`PeriodicSchedule.shift`); before iteration, the start."""
        if self.schedule is None:
            self._start_ns = (self._clock() if self._start_ns is None else self._start_ns) + delta_ns
        else:
            self.schedule.shift(delta_ns)

    def summary(self) -> dict[str, Any]:
        """Timing figures for ``summary.json``: period, cycles, overruns, skipped, lateness, jitter [us]."""
        return {
            "period_us": self.period_ns / 1_000,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "skipped": self.skipped,
            **self.jitter.summary(),
        }


TICK_MODULUS = 1 << 32  # SYNC carries the plant's tick modulo 2^32


def monotonic_of_stamp(stamp_ns: int | None, wall_now_ns: int, monotonic_now_ns: int,
                       max_age_ns: int = 1_000_000_000) -> int:
    """A receive time stamp on the wall clock, moved onto the monotonic clock [ns] (pure).

    A CAN controller stamps a frame when it arrives; python-can hands that
    stamp on (``Message.timestamp``: the kernel's on SocketCAN, the
    medium's receipt on socketcand), on the wall clock. Read long after the
    frame arrived (the process was busy, the frame waited in the socket),
    the stamp still says when it arrived: ``monotonic_now - (wall_now -
    stamp)``. A missing stamp, one in the future or older than
    ``max_age_ns`` (a clock step, a stamp of another origin) gives
    ``monotonic_now_ns``.

    >>> monotonic_of_stamp(1_000_000_900_000, 1_000_001_000_000, 5_000_000)   # arrived 100 us ago
    4900000
    >>> monotonic_of_stamp(None, 1, 5_000_000), monotonic_of_stamp(2, 1, 5_000_000)
    (5000000, 5000000)
    """
    if not stamp_ns:
        return monotonic_now_ns
    age = wall_now_ns - stamp_ns
    return monotonic_now_ns - age if 0 <= age <= max_age_ns else monotonic_now_ns


class PhaseRule:
    """Where a real-time firmware's cycle sits against the drivers' sampling (pure: no clock).

    The drivers sample at the plant's ticks ``P_k = P_0 + k * T`` and send
    sample ``k`` (both wheels' feedback, then SYNC(k)). A firmware anchors
    its grid where sample 0 arrived (``anchor_ns``, which is ``P_0`` plus
    the delivery: the floor of the recent deliveries, :class:`SampleAnchor`,
    from the SYNCs' receive time stamps, not from when the firmware got
    round to reading them: see :func:`monotonic_of_stamp`) and, as a real
    controller is placed after its sensors' sampling, runs cycle ``k`` on
    the sample ``k`` that the drivers took at the start of the same period:

    - its deadline is ``anchor + k * T + offset`` (``offset`` T/4 by
      default: by then the sample has usually arrived, so the cycle needs
      one wake-up, not one per frame);
    - a cycle that finds sample ``k`` not yet complete waits for it (never
      runs on the sample it already used, never skips because the rig was
      a little slow) until its feedback deadline ``anchor + k * T +
      offset + wait``, ``wait`` T/4 by default: a cycle started by then and
      costing at most T/4 gets its command to the plant before ``P_{k+1}``
      while sample 0's own delivery took less than T/4;
    - a sample not delivered by the feedback deadline is the rig's miss
      (plant late, medium late, the machine's scheduling), counted apart
      from the firmware's own overruns and skipped cycles.

    So a cycle that is on time (awake before its feedback deadline) never
    runs on stale feedback because of the rig: either the sample is there
    in time, or the miss is the rig's and is counted as such.

    :meth:`for_robot` spreads a fleet's offsets over T/8..T/2 (the
    feedback deadline stays T/2 after the sample is due for all), in
    the order the plant sends the robots' samples (robot k's k-th): on the
    robots each firmware has a CPU of its own, on the rig five share two,
    and five cycles due at one instant would queue behind each other, which
    the figures would show as the firmware's wake-up lateness.

    Parameters
    ----------
    period_ns : int
        Control period ``T`` [ns], positive.
    offset_ns : int, optional
        Deadline of cycle ``k`` after ``anchor + k * T`` [ns]; default ``T // 4``.
    wait_ns : int, optional
        How long past its deadline a cycle waits for its sample [ns]; default ``T // 4``.

    Raises
    ------
    ClockError
        If the period is not positive, or ``offset + wait`` is not within ``0..T``.

    >>> rule = PhaseRule(2_000_000)
    >>> rule.deadline_ns(anchor_ns=10_000_000, cycle=3), rule.feedback_deadline_ns(10_000_000, 3)
    (16500000, 17000000)
    >>> rule.behind(cycle=3, sample_tick=2), rule.behind(3, 3), rule.behind(3, 5)
    (1, 0, 0)
    """

    __slots__ = ("period_ns", "offset_ns", "wait_ns")

    def __init__(self, period_ns: int, offset_ns: int | None = None, wait_ns: int | None = None) -> None:
        if not isinstance(period_ns, int) or isinstance(period_ns, bool) or period_ns <= 0:
            raise ClockError(f"period_ns must be a positive integer [ns], got {period_ns!r}")
        self.period_ns = period_ns
        self.offset_ns = period_ns // 4 if offset_ns is None else int(offset_ns)
        self.wait_ns = period_ns // 4 if wait_ns is None else int(wait_ns)
        if self.offset_ns < 0 or self.wait_ns < 0 or self.offset_ns + self.wait_ns > period_ns:
            raise ClockError(f"offset ({self.offset_ns} ns) and wait ({self.wait_ns} ns) must be >= 0 and "
                             f"together at most the period ({period_ns} ns)")

    @classmethod
    def for_robot(cls, period_ns: int, robot: int, robots: int) -> PhaseRule:
        """The rule of robot ``robot`` of ``robots``: offset ``T/8 + robot * 3T / (8 robots)``, and a wait
        up to the same feedback deadline ``T/2`` after the sample is due for every robot (the rig's
        budget is the same for all; only the cycles' nominal starts are spread).

        Three eighths, not a quarter: five cycles of about 0.35 ms of CPU on two CPUs are served one
        every 0.17 ms or so, and starts 0.1 ms apart (a quarter period from T/4 on) queued the later
        robots behind the earlier ones. Measured in five interleaved pairs of 30 s runs
        (``tools.bench_realtime --policy fifo --hog off``), plant ticks without a new command 2.7-10.7 %
        against 6.8-15.8 %, lower in four pairs of five (the fifth ran on a machine twice as slow).

        >>> rules = [PhaseRule.for_robot(2_000_000, k, 5) for k in range(5)]
        >>> [r.offset_ns for r in rules], {r.offset_ns + r.wait_ns for r in rules}
        ([250000, 400000, 550000, 700000, 850000], {1000000})
        """
        if not 0 <= robot < robots:
            raise ClockError(f"robot must be in 0..{robots - 1}, got {robot}")
        eighth = period_ns // 8
        offset = eighth + robot * 3 * eighth // robots
        return cls(period_ns, offset, 2 * (period_ns // 4) - offset)

    def deadline_ns(self, anchor_ns: int, cycle: int) -> int:
        """Deadline of cycle ``cycle`` [ns], on the clock of ``anchor_ns`` (sample 0's arrival)."""
        return anchor_ns + cycle * self.period_ns + self.offset_ns

    def feedback_deadline_ns(self, anchor_ns: int, cycle: int) -> int:
        """Until when cycle ``cycle`` waits for its sample [ns]; after it, the sample is the rig's miss."""
        return self.deadline_ns(anchor_ns, cycle) + self.wait_ns

    @staticmethod
    def behind(cycle: int, sample_tick: int) -> int:
        """Samples the latest complete one (plant tick ``sample_tick``, modulo 2^32) is behind what
        cycle ``cycle`` needs (sample ``cycle``): 0 when it is that sample or a newer one."""
        lag = (cycle - sample_tick) % TICK_MODULUS
        return 0 if lag >= TICK_MODULUS // 2 else lag


class FleetSlot:
    """A robot's turn at a fleet's periodic event: the ticks ``slot + m * every`` (pure: no clock).

    Events of every robot of a fleet that recur every ``every`` ticks (the neighbour exchange, the
    drivers' status frames, the ground link's service) could all fall on the same ticks, the
    multiples of ``every``. On the rig, where the fleet shares two CPUs, that puts every robot's
    extra work on one tick. Measured here (``tools.bench_realtime --policy fifo``, 30 s, every
    robot's exchange and drivers' status on the tenth ticks, its ground link on the fifth): the
    exchange tick and the three after it held 47-83 % of each robot's cycles that did not run
    (40 % if they fell evenly), and the worst robot's cycles ended 1.2-1.5 ms late at the 90th
    percentile on them against 0.2-0.3 ms on the other ticks. Real robots do not line up either:
    on one radio channel they take turns (time slots); each robot's drivers keep their own clock.
    So robot ``k`` of ``n`` takes slot ``k * every // n``, the slots spread evenly over the period
    (:meth:`for_robot`). In three interleaved pairs of runs, plant ticks without a new command
    fell from 5.6-16.6 % to 0.4-1.6 %, wake-up lateness p99 from 1.6-2.2 ms to 0.4-0.7 ms.

    >>> [FleetSlot.for_robot(10, k, 5).slot for k in range(5)]
    [0, 2, 4, 6, 8]
    >>> s = FleetSlot(every=10, slot=4)
    >>> [t for t in range(30) if s.at(t)]
    [4, 14, 24]
    >>> [t for t in range(30) if s.due(t, t - 1)]   # the first cycle too
    [0, 4, 14, 24]
    >>> s.due(7, 2), s.due(17, 12), s.due(13, 5)     # a slot passed while cycles were skipped
    (True, True, False)
    """

    __slots__ = ("every", "slot")

    def __init__(self, every: int, slot: int = 0) -> None:
        if every < 1:
            raise ClockError(f"every must be at least 1 tick, got {every}")
        if not 0 <= slot < every:
            raise ClockError(f"slot must be in 0..{every - 1}, got {slot}")
        self.every = every
        self.slot = slot

    @classmethod
    def for_robot(cls, every: int, robot: int, robots: int) -> FleetSlot:
        """Robot ``robot`` of ``robots``: slot ``robot * every // robots`` (the slots spread evenly)."""
        if not 0 <= robot < robots:
            raise ClockError(f"robot must be in 0..{robots - 1}, got {robot}")
        return cls(every, robot * every // robots)

    def at(self, tick: int) -> bool:
        """Whether ``tick`` is one of this robot's ticks (an event taken on every tick)."""
        return (tick - self.slot) % self.every == 0

    def due(self, tick: int, last_tick: int) -> bool:
        """Whether the cycle of ``tick`` acts, the last cycle that ran being ``last_tick`` (-1: none
        yet, and the first cycle acts): one of this robot's ticks came since, skipped cycles included."""
        return last_tick < 0 or (tick - self.slot) // self.every != (last_tick - self.slot) // self.every


class SampleAnchor:
    """Where the drivers' sample 0 arrived, as the tightest recent delivery says (pure: no clock).

    A firmware places its cycles on ``anchor + k * T`` (:class:`PhaseRule`).
    Sample 0's own arrival is a poor anchor: the first tick of a run is the
    slowest (cold caches, first sends), and measured here it came 0.15-0.7 ms
    later than the steady deliveries (more for the robots the plant serves
    last), which put every later cycle as late against its sample, so that
    a cycle woken a little late already found the next sample and the one
    after it had none (a stale cycle, no command). The anchor is therefore
    the least of ``arrival_k - k * T`` over the last ``window`` samples: as
    a clock filter takes the least-delayed exchange, it tracks the
    delivery's floor, not one sample's queueing, and a drift of the
    drivers' clock against the firmware's (real drivers) within a window.

    ``observe`` takes each sample's arrival (full index, not modulo 2^32);
    indices must not decrease.

    >>> a = SampleAnchor(period_ns=1_000, anchor_ns=700, window=3)
    >>> [a.observe(k, t) for k, t in ((1, 1_300), (2, 2_400), (3, 3_500), (4, 4_350), (5, 5_600))]
    [300, 300, 300, 350, 350]
    >>> a.observe(8, 8_500)   # the 350 of sample 4 is out of the window of samples 6..8
    500
    """

    __slots__ = ("period_ns", "window", "anchor_ns", "_floor")

    def __init__(self, period_ns: int, anchor_ns: int, window: int = 500) -> None:
        if window < 1:
            raise ClockError(f"window must be at least 1 sample, got {window}")
        self.period_ns = period_ns
        self.window = window
        self.anchor_ns = anchor_ns
        self._floor: deque[tuple[int, int]] = deque([(0, anchor_ns)])  # (index, candidate), rising candidates

    def observe(self, index: int, arrival_ns: int) -> int:
        """Sample ``index`` arrived at ``arrival_ns`` [ns]; returns the anchor [ns] now."""
        candidate = arrival_ns - index * self.period_ns
        floor = self._floor
        while floor and floor[-1][1] >= candidate:
            floor.pop()
        floor.append((index, candidate))
        while floor[0][0] <= index - self.window:
            floor.popleft()
        self.anchor_ns = floor[0][1]
        return self.anchor_ns


MAVLINK_SIGNING_EPOCH_S = 1_420_070_400  # 2015-01-01T00:00:00Z, the epoch of MAVLink 2 signing timestamps


def thread_cpu_ns() -> int:
    """CPU time of the calling thread [ns] (``time.thread_time_ns``): what a piece of work costs,
    without the time the thread spent waiting for a core."""
    return time.thread_time_ns()


def wall_clock_ns() -> int:
    """Now on the wall clock [ns since the Unix epoch] (``time.time_ns``, CLOCK_REALTIME): the clock of
    the candump logs, for records that are set beside them; never for intervals."""
    return time.time_ns()


def monotonic_of_wall_ns(wall_ns: int, clock: Clock = monotonic_ns, wall: Clock = wall_clock_ns,
                         samples: int = 5) -> int:
    """An instant on the wall clock (CLOCK_REALTIME) [ns since the epoch], moved onto ``clock`` [ns].

    Reads the two clocks ``samples`` times, each wall reading between two monotonic ones, and uses
    the tightest pair (its midpoint): the error is at most half that pair's window, about a
    microsecond, unless the wall clock is stepped while it reads. Afterwards the instant is kept on
    the monotonic clock: a later step of the wall clock (NTP) does not move it.

    >>> ticks = iter(range(0, 100, 2))
    >>> monotonic_of_wall_ns(1_000_500, clock=lambda: next(ticks), wall=lambda: 1_000_000, samples=1)
    501
    """
    best: tuple[int, int, int] | None = None
    for _ in range(max(1, samples)):
        before = clock()
        now_wall = wall()
        after = clock()
        if best is None or after - before < best[0]:
            best = (after - before, (before + after) // 2, now_wall)
    assert best is not None
    _, now_mono, now_wall = best
    return now_mono + (wall_ns - now_wall)


def mavlink_signing_epoch_10us() -> int:
    """Now on the wall clock, in MAVLink signing units (10 us since 2015-01-01 UTC).

    Signed MAVLink streams carry wall-clock timestamps that ground stations
    check against their own clock; this is the one place that reads it.
    """
    return int((time.time() - MAVLINK_SIGNING_EPOCH_S) * 100_000)
