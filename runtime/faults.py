"""Faults of a scenario's ``[[faults]]`` list, applied where they happen: pure decisions.

Every decision is a hash of the scenario's seed and of *what* is hit, never
of when a process got to it, so a lockstep run with faults is as
deterministic as one without, and an in-process run applies the same
faults to the same frames and states (the same ``truth.csv``, tested):

- CAN (``can_loss``, ``can_corrupt``, ``can_delay``): :class:`CanFaults`, one
  per bus, on the plant's side of it (what the drivers send to the firmware
  and what they receive from it), decided by (seed, fault, bus, direction,
  tick, frame id). A corrupted frame has one bit flipped (which one: the
  hash), so the CRC-8 that every robot frame carries refuses it; a delay
  (plus a uniform jitter) is rounded to whole control ticks, so a jittered
  command can overtake its predecessor and be refused by the rolling
  counter. SYNC is exempt: it is the simulator's clock (absent on a real
  robot, the DBC says), and losing it would fault the simulation, not the
  robot.
- Firmware crash (``crash``, rig only): :class:`CrashSchedule`. The firmware
  itself aborts on SYNC of the crash tick, before its command (a hard fault:
  exit ``CRASH_EXIT_CODE``, no clean-up); with ``restart = "on-failure"``
  the launcher starts it again at once and the plant, at the restart tick
  (``start_s + duration_s``), waits for the new process's ready token
  before sending that tick's frames, so the rejoin happens at the same tick
  in every run. In between, the plant does not wait for the robot's
  command (its driver's watchdog zeroes the voltage) and no other firmware
  waits for its states; they go stale and the law treats it as lost. The
  restarted firmware resumes from the checkpoint it wrote at its last
  exchange tick (pose estimate, encoder counts and the adaptive law's
  weights: a robot's non-volatile memory) and integrates the motion of the
  gap from the counts.
- Driver over-current (``driver_overcurrent``): :class:`DriverFaultSchedule`;
  the plant sets the robot's drivers in over-current for the interval
  (``DriverPair.set_over_current``: output off, the fault bit and state in
  their status frames); the firmware holds while its drivers report it
  (``firmware_py.driver_watch``) and says so over MAVLink.
- Neighbour states (``neighbour_loss``, ``neighbour_delay``, ``partition``):
  :class:`NeighbourFaults`, one per receiving robot, decided by (seed,
  fault, receiver, sender, stamp). The transport still carries every state
  (lockstep waits for it as before: a state that never came would stall the
  fleet for ``NEIGHBOUR_WAIT_S``); what a faulted receiver may *use* at a
  tick is filtered when it picks its states (``NeighbourTable.pick``). A
  partition of robot p hides every state p receives and every state of p,
  stamped within the interval; liveliness is left alone, so p rejoins when
  the interval ends (its states are lost, then stale, then fresh again).

No I/O here (house style 1).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from runtime.scenario import Scenario

Frame = tuple[int, bytes]

CRASH_EXIT_CODE = 70  # how an injected firmware crash exits (EX_SOFTWARE): the launcher tells it from a real death
CAN_KINDS = ("can_loss", "can_corrupt", "can_delay")
NEIGHBOUR_KINDS = ("neighbour_loss", "neighbour_delay", "partition")
TO_FIRMWARE, TO_DRIVER = 0, 1  # the two directions of a robot's bus, as the plant sees them
_MASK = (1 << 64) - 1
_KIND_SALT = {kind: n + 1 for n, kind in enumerate(
    ("can_loss", "can_corrupt", "can_delay", "neighbour_loss", "neighbour_delay", "partition"))}


def _mix(*values: int) -> int:
    """A 64-bit hash of integers (splitmix64 over each in turn): the same in every process."""
    h = 0x9E3779B97F4A7C15
    for v in values:
        h = (h ^ (v & _MASK)) * 0xBF58476D1CE4E5B9 & _MASK
        h = (h ^ (h >> 27)) * 0x94D049BB133111EB & _MASK
        h ^= h >> 31
    return h


def _unit(*values: int) -> float:
    """A number in [0, 1) from ``_mix``."""
    return (_mix(*values) >> 11) * (1.0 / (1 << 53))


@dataclass
class CanFaultStats:
    """What :class:`CanFaults` did to one bus, per direction (``[to firmware, to driver]``)."""

    lost: list[int] = field(default_factory=lambda: [0, 0])
    corrupted: list[int] = field(default_factory=lambda: [0, 0])
    delayed: list[int] = field(default_factory=lambda: [0, 0])

    def as_dict(self) -> dict[str, dict[str, int]]:
        return {name: {"to_firmware": v[TO_FIRMWARE], "to_driver": v[TO_DRIVER]}
                for name, v in (("lost", self.lost), ("corrupted", self.corrupted), ("delayed", self.delayed))}


class CanFaults:
    """The CAN faults of one robot's bus, applied on the plant's side of it.

    Parameters
    ----------
    scenario : Scenario
        Its ``faults`` of the ``can_*`` kinds that hit ``bus`` are applied.
    bus : int
        The robot whose bus this is.
    """

    def __init__(self, scenario: Scenario, bus: int) -> None:
        self.bus = bus
        self.seed = scenario.seed
        self.period_s = scenario.period_ns * 1e-9
        rate = scenario.control_rate_hz
        self._faults = [(f, *f.ticks(rate)) for f in scenario.faults_of(*CAN_KINDS) if f.hits(bus)]
        self._pending: tuple[dict[int, list[Frame]], dict[int, list[Frame]]] = ({}, {})
        self.stats = CanFaultStats()

    @staticmethod
    def for_scenario(scenario: Scenario) -> list[CanFaults] | None:
        """One per bus, or None when the scenario has no CAN fault (nothing to apply, nothing to cost)."""
        if not scenario.faults_of(*CAN_KINDS):
            return None
        return [CanFaults(scenario, k) for k in range(scenario.robot_count)]

    def to_firmware(self, tick: int, frames: Iterable[Frame]) -> list[Frame]:
        """The frames the firmware receives at ``tick`` in place of ``frames`` (feedback, status; no SYNC)."""
        return self._apply(TO_FIRMWARE, tick, frames)

    def to_driver(self, tick: int, frames: Iterable[Frame]) -> list[Frame]:
        """The frames the drivers receive at ``tick`` in place of ``frames`` (voltage commands)."""
        return self._apply(TO_DRIVER, tick, frames)

    def _apply(self, direction: int, tick: int, frames: Iterable[Frame]) -> list[Frame]:
        pending = self._pending[direction]
        out = pending.pop(tick, [])
        for arb, data in frames:
            frame: Frame | None = (arb, data)
            due = tick
            for fault, first, end in self._faults:
                if not first <= tick < end:
                    continue
                u = _unit(self.seed, _KIND_SALT[fault.kind], fault.index, self.bus, direction, tick, arb)
                if fault.kind == "can_loss":
                    if u < fault.rate:
                        self.stats.lost[direction] += 1
                        frame = None
                        break
                elif fault.kind == "can_corrupt":
                    if u < fault.rate and data:
                        bit = _mix(self.seed, fault.index, self.bus, direction, tick, arb, 1) % (8 * len(data))
                        flipped = bytearray(data)
                        flipped[bit // 8] ^= 1 << (bit % 8)
                        data = bytes(flipped)
                        frame = (arb, data)
                        self.stats.corrupted[direction] += 1
                else:  # can_delay
                    ticks = round((fault.delay_s + fault.jitter_s * u) / self.period_s)
                    if ticks > 0:
                        due += ticks
                        self.stats.delayed[direction] += 1
            if frame is None:
                continue
            if due == tick:
                out.append(frame)
            else:
                pending.setdefault(due, []).append(frame)
        return out


@dataclass(frozen=True)
class Crash:
    """Robot ``robot``'s firmware aborts at ``tick``; restarted at ``restart_tick`` (None: never)."""

    robot: int
    tick: int
    restart_tick: int | None


class CrashSchedule:
    """The scenario's ``crash`` faults, as ticks (at most the first per robot)."""

    def __init__(self, scenario: Scenario) -> None:
        rate = scenario.control_rate_hz
        self.crashes: dict[int, Crash] = {}
        for f in scenario.faults_of("crash"):
            assert f.target is not None  # the scenario requires it
            first, end = f.ticks(rate)
            self.crashes.setdefault(f.target, Crash(f.target, first, end if f.restart == "on-failure" else None))
        self.period_ns = scenario.period_ns

    def of(self, robot: int) -> Crash | None:
        return self.crashes.get(robot)

    def down(self, robot: int, tick: int) -> bool:
        """Whether ``robot``'s firmware is down (crashed, not yet restarted) at ``tick``."""
        crash = self.crashes.get(robot)
        return crash is not None and crash.tick <= tick and (crash.restart_tick is None or tick < crash.restart_tick)

    def publishes(self, robot: int, stamp_ns: int) -> bool:
        """Whether ``robot`` publishes a state stamped ``stamp_ns`` (not while it is down)."""
        return stamp_ns < 0 or not self.down(robot, stamp_ns // self.period_ns)


class DriverFaultSchedule:
    """The scenario's ``driver_overcurrent`` faults: which robots' drivers are in over-current at a tick."""

    def __init__(self, scenario: Scenario) -> None:
        rate = scenario.control_rate_hz
        self._windows = [(f.target, *f.ticks(rate)) for f in scenario.faults_of("driver_overcurrent")]

    def __bool__(self) -> bool:
        return bool(self._windows)

    def over_current(self, robot: int, tick: int) -> bool:
        return any(target == robot and first <= tick < end for target, first, end in self._windows)


@dataclass
class NeighbourFaultStats:
    """States of other robots that one receiver could not use as sent."""

    lost: int = 0  # neighbour_loss
    partitioned: int = 0  # partition (of the receiver, or of the sender)
    delayed: int = 0  # neighbour_delay


class NeighbourFaults:
    """The neighbour-state faults of one receiving robot: which states it may use, and when.

    Parameters
    ----------
    scenario : Scenario
        Its ``neighbour_loss`` and ``neighbour_delay`` faults that hit
        ``receiver``, and every ``partition`` (of the receiver or of a
        sender), are applied.
    receiver : int
        The robot whose receive path this is.
    """

    def __init__(self, scenario: Scenario, receiver: int) -> None:
        self.receiver = receiver
        self.seed = scenario.seed
        self._loss = [f for f in scenario.faults_of("neighbour_loss") if f.hits(receiver)]
        self._delay = [f for f in scenario.faults_of("neighbour_delay") if f.hits(receiver)]
        self._partitions = list(scenario.faults_of("partition"))
        self.stats = NeighbourFaultStats()
        self.max_delay_ns = round(max((f.delay_s for f in self._delay), default=0.0) * 1e9)

    @staticmethod
    def for_robot(scenario: Scenario, receiver: int) -> NeighbourFaults | None:
        """The receiver's faults, or None when the scenario has no neighbour fault."""
        if not scenario.faults_of(*NEIGHBOUR_KINDS):
            return None
        return NeighbourFaults(scenario, receiver)

    @staticmethod
    def history_needed(scenario: Scenario) -> int:
        """States to keep per robot so that a pick can reach back over the staleness limit and every delay."""
        period_s = scenario.exchange_every * scenario.period_ns * 1e-9
        delay_s = max((f.delay_s for f in scenario.faults_of("neighbour_delay")), default=0.0)
        return 4 + int((scenario.neighbour_timeout_s + delay_s) / period_s + 1.0)

    def _hidden(self, sender: int, stamp_ns: int) -> str | None:
        """Why the state of ``sender`` stamped ``stamp_ns`` never reaches this receiver, or None."""
        if stamp_ns < 0:
            return None  # the start states (the barrier) are never faulted
        t_s = stamp_ns * 1e-9
        for f in self._partitions:
            if f.start_s <= t_s < f.end_s and f.target in (self.receiver, sender):
                return "partitioned"
        for f in self._loss:
            if f.start_s <= t_s < f.end_s and _unit(self.seed, _KIND_SALT[f.kind], f.index, self.receiver,
                                                     sender, stamp_ns) < f.rate:
                return "lost"
        return None

    def delay_ns(self, stamp_ns: int) -> int:
        """How long after its stamp a state reaches this receiver [ns] (the active delays, summed)."""
        if stamp_ns < 0:
            return 0
        t_s = stamp_ns * 1e-9
        return round(sum(f.delay_s for f in self._delay if f.start_s <= t_s < f.end_s) * 1e9)

    def usable(self, sender: int, stamp_ns: int, required_ns: int) -> bool:
        """Whether the state of ``sender`` stamped ``stamp_ns`` may be used by a pick for ``required_ns``.

        Without faults a pick takes the latest state stamped at or before
        ``required_ns``; a delayed state counts as stamped ``delay_ns`` later.
        """
        return self._hidden(sender, stamp_ns) is None and stamp_ns + self.delay_ns(stamp_ns) <= required_ns

    def count(self, sender: int, stamp_ns: int) -> None:
        """Count one state received from ``sender`` (once per state) in ``stats``."""
        reason = self._hidden(sender, stamp_ns)
        if reason == "lost":
            self.stats.lost += 1
        elif reason == "partitioned":
            self.stats.partitioned += 1
        elif self.delay_ns(stamp_ns) > 0:
            self.stats.delayed += 1
