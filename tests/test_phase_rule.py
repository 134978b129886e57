"""The phase rule of a real-time firmware: its cycle against the drivers' sampling.

The rule itself (``runtime.clock.PhaseRule``) on a simulated timeline, and
the firmware's use of it (``FirmwareProcess._await_sample``) on a scripted
bus carrying the real frames.
"""

from __future__ import annotations

import types

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_py.can_frames import FirmwareFrames
from firmware_py.process import FirmwareProcess
from protocols.can_codec import RobotCanCodec, Sync, Wheel, WheelFeedback
from runtime.clock import ClockError, FleetSlot, PhaseRule, monotonic_ns
from runtime.driver_profiles import driver_profile
from runtime.scenario import load_scenario
from runtime.timing import LatencyStats

T = 2_000_000  # 500 Hz
CODEC = RobotCanCodec.load_file()


def _cycle_decision(rule: PhaseRule, arrivals: list[int], cycle: int, wake_ns: int) -> tuple[str, int]:
    """What a cycle does under the rule, on a timeline where sample j arrives at ``arrivals[j]``:
    ``("fresh", sample used)`` or ``("rig late", latest sample)``; as ``_await_sample`` decides."""
    anchor = arrivals[0]
    until = rule.feedback_deadline_ns(anchor, cycle)
    latest = max(j for j, a in enumerate(arrivals) if a <= max(wake_ns, min(arrivals[cycle], until)))
    if rule.behind(cycle, latest) == 0:
        return "fresh", latest
    return "rig late", latest


@given(st.lists(st.integers(0, T // 2), min_size=3, max_size=40),  # each sample's delivery after its tick
       st.integers(0, 4), st.data())
def test_an_on_time_cycle_never_sees_stale_feedback_from_a_rig_within_its_budget(delays: list[int], robot: int,
                                                                                 data: st.DataObject) -> None:
    rule = PhaseRule.for_robot(T, robot, 5)
    arrivals = [k * T + d for k, d in enumerate(delays)]  # the plant's ticks at k * T
    anchor = arrivals[0]
    for k in range(len(arrivals)):
        # on time: awake at or after the deadline, no later than the feedback deadline
        wake = rule.deadline_ns(anchor, k) + data.draw(st.integers(0, rule.wait_ns))
        outcome, used = _cycle_decision(rule, arrivals, k, wake)
        within_budget = arrivals[k] <= rule.feedback_deadline_ns(anchor, k)
        assert (outcome == "fresh") == within_budget
        if within_budget:
            assert used >= k  # this period's sample (a newer one if the grid runs late), never an older one
        # the budget, the same for every robot: sample k delivered at most T/2 later than sample 0 was
        assert within_budget == (delays[k] - delays[0] <= T // 2)


def test_the_old_rule_lost_cycles_that_the_new_one_keeps() -> None:
    """Samples 0.1 ms late at first and 0.6 ms late later: a cycle a quarter period after sample 0's
    arrival, without waiting, finds the previous sample; under the rule it waits 0.1 ms and runs on time."""
    rule = PhaseRule(T)
    arrivals = [100_000] + [k * T + 700_000 for k in range(1, 10)]
    anchor = arrivals[0]
    for k in range(1, 10):
        deadline = rule.deadline_ns(anchor, k)  # anchor + k T + T/4 = k T + 600 us
        assert max(j for j, a in enumerate(arrivals) if a <= deadline) == k - 1  # stale without waiting
        assert _cycle_decision(rule, arrivals, k, deadline) == ("fresh", k)


def test_a_command_from_a_cycle_started_by_its_feedback_deadline_reaches_the_next_plant_tick() -> None:
    first_delivery, cost = T // 4 - 1, T // 4  # sample 0 within T/4 of its tick; a cycle of at most T/4
    for robots in (1, 2, 5, 16):
        rules = [PhaseRule.for_robot(T, r, robots) for r in range(robots)]
        for rule in rules:
            for k in (0, 1, 1000):
                assert rule.feedback_deadline_ns(first_delivery, k) + cost < (k + 1) * T
        # the fleet's deadlines spread over three eighths of a period, in the robots' order, none at one instant
        offsets = [rule.offset_ns for rule in rules]
        assert offsets == sorted(set(offsets)) and offsets[0] == T // 8 and offsets[-1] < T // 2
    with pytest.raises(ClockError):
        PhaseRule.for_robot(T, 5, 5)


def test_behind_counts_modulo_the_sync_tick_width() -> None:
    assert PhaseRule.behind(5, 5) == 0 and PhaseRule.behind(5, 6) == 0 and PhaseRule.behind(5, 3) == 2
    assert PhaseRule.behind(1 << 32, 0) == 0  # SYNC's tick wrapped: the same sample
    assert PhaseRule.behind((1 << 32) + 1, (1 << 32) - 1) == 2


def test_rule_refuses_a_budget_beyond_the_period() -> None:
    with pytest.raises(ClockError):
        PhaseRule(T, offset_ns=T // 2, wait_ns=T // 2 + 1)
    with pytest.raises(ClockError):
        PhaseRule(0)


# -- the firmware's wait, on a scripted bus ------------------------------------


class ScriptedReader:
    """A FrameReader whose frames arrive one per wait, then times out (returns none) after sleeping nothing."""

    def __init__(self, frames: list[tuple[int, bytes]]) -> None:
        self.frames = list(frames)
        self.timeouts: list[float] = []

    def drain(self) -> list[tuple[int, bytes, float]]:
        return []

    def wait(self, timeout_s: float) -> list[tuple[int, bytes, float]]:
        self.timeouts.append(timeout_s)
        if not self.frames:
            return []
        arb, data = self.frames.pop(0)
        return [(arb, data, 0.0)]


def _sample(tick: int) -> list[tuple[int, bytes]]:
    return [CODEC.encode(WheelFeedback(Wheel.RIGHT, 10 * tick, 0.1, tick % 16)),
            CODEC.encode(WheelFeedback(Wheel.LEFT, 10 * tick, 0.1, tick % 16)), CODEC.encode(Sync(tick, tick * 2000))]


def _firmware(frames: list[tuple[int, bytes]], have: int | None) -> types.SimpleNamespace:
    fw = types.SimpleNamespace(frames=FirmwareFrames(CODEC), reader=ScriptedReader(frames),
                               feedback_wait=LatencyStats(), rig_late_feedback=0, _feedback_rx_ns=0)
    fw._accept = lambda frames: FirmwareProcess._accept(fw, frames)  # type: ignore[arg-type]
    if have is not None:
        for arb, data in _sample(have):
            fw.frames.accept(arb, data)
    return fw


def _await(fw: types.SimpleNamespace, anchor_ns: int, cycle: int) -> None:  # robot 0 of 1: offset and wait T/4
    FirmwareProcess._await_sample(fw, PhaseRule(T), anchor_ns, cycle)  # type: ignore[arg-type]


def test_firmware_runs_at_once_on_the_sample_it_needs() -> None:
    fw = _firmware([], have=7)
    _await(fw, anchor_ns=monotonic_ns(), cycle=7)
    assert fw.reader.timeouts == [] and fw.rig_late_feedback == 0 and fw.feedback_wait.count == 0


def test_firmware_waits_for_a_late_sample_and_uses_it() -> None:
    fw = _firmware(_sample(7), have=6)
    now = monotonic_ns()
    _await(fw, anchor_ns=now - 7 * T - T // 4, cycle=7)  # at its deadline: T/4 left to wait
    assert fw.frames.synced_sample is not None and fw.frames.synced_sample[0] == 7
    assert len(fw.reader.timeouts) == 3 and 0 < fw.reader.timeouts[0] <= T / 4 * 1e-9 + 1e-6
    assert fw.feedback_wait.count == 1 and fw.rig_late_feedback == 0


def test_a_sample_the_rig_did_not_deliver_by_the_feedback_deadline_is_the_rigs_miss() -> None:
    fw = _firmware(_sample(6)[:2], have=6)  # sample 7's wheels never complete with a SYNC
    _await(fw, anchor_ns=monotonic_ns() - 7 * T, cycle=7)
    assert fw.rig_late_feedback == 1 and fw.feedback_wait.count == 0
    # a cycle that itself woke after its feedback deadline: the firmware was late, not the rig
    late = _firmware([], have=6)
    _await(late, anchor_ns=monotonic_ns() - 8 * T, cycle=7)
    assert late.reader.timeouts == [] and late.rig_late_feedback == 0


def test_the_anchor_is_when_sample_0_reached_the_bus_not_when_it_was_read() -> None:
    from runtime.clock import monotonic_of_stamp

    wall, mono = 1_766_230_000_000_000_000, 50_000_000_000
    assert monotonic_of_stamp(wall - 3_000_000, wall, mono) == mono - 3_000_000  # read 3 ms after it arrived
    for bad in (None, 0, wall + 1, wall - 2_000_000_000):  # none, in the future, two seconds old
        assert monotonic_of_stamp(bad, wall, mono) == mono


@given(st.lists(st.integers(0, T // 2), min_size=1, max_size=60), st.integers(1, 20))
def test_the_anchor_is_the_least_delivery_over_the_last_window_of_samples(delays: list[int], window: int) -> None:
    from runtime.clock import SampleAnchor

    anchor = SampleAnchor(T, anchor_ns=delays[0], window=window)
    for k, d in enumerate(delays[1:], start=1):
        got = anchor.observe(k, k * T + d)
        assert got == min(delays[max(0, k - window + 1):k + 1])  # the brute force: samples k-window+1..k


def test_a_slow_first_sample_no_longer_sets_every_later_cycle_late() -> None:
    """Measured on the rig: sample 0 reached robot 4 0.7 ms later than its steady deliveries. Anchored on
    it, robot 4's cycles ran 0.7 ms later against their samples, and one woken 0.6 ms late already found
    the next sample (the cycle after it: stale, no command). Following the floor, the grid comes back."""
    from runtime.clock import SampleAnchor

    rule = PhaseRule.for_robot(T, 4, 5)
    arrivals = [1_150_000] + [k * T + 450_000 for k in range(1, 50)]
    fixed, anchor = arrivals[0], SampleAnchor(T, arrivals[0])
    for k, a in enumerate(arrivals[1:], start=1):
        anchor.observe(k, a)
    k, late = 40, 600_000
    woke = {name: rule.deadline_ns(a, k) + late for name, a in (("sample 0", fixed), ("floor", anchor.anchor_ns))}
    assert woke["sample 0"] >= arrivals[k + 1] and woke["floor"] < arrivals[k + 1]
    assert anchor.anchor_ns == 450_000


def test_the_firmware_moves_its_grid_onto_the_sync_stamps_floor() -> None:
    """``FirmwareProcess._follow_anchor``: each SYNC's receive stamp (wall clock, as python-can gives it)
    moves the anchor onto the monotonic clock; a SYNC is taken once, a tick past 2^32 keeps its index."""
    from runtime.clock import SampleAnchor, wall_clock_ns

    fw = _firmware([], have=None)
    now_mono, now_wall = monotonic_ns(), wall_clock_ns()
    anchor = SampleAnchor(T, anchor_ns=now_mono - 9 * T + 300_000)  # sample 0 arrived late

    def sync_at(tick: int, ago_ns: int) -> None:  # SYNC(tick) on the bus ago_ns before now
        FirmwareProcess._accept(fw, [(*CODEC.encode(Sync(tick, 0)), (now_wall - ago_ns) * 1e-9)])  # type: ignore[arg-type]

    sync_at(9, 0)  # sample 9 arrived now, 0.3 ms earlier against its tick than sample 0 did
    moved = FirmwareProcess._follow_anchor(fw, anchor, 9)  # type: ignore[arg-type]
    assert abs(moved + 300_000) < 50_000 and abs(anchor.anchor_ns - (now_mono - 9 * T)) < 50_000
    assert FirmwareProcess._follow_anchor(fw, anchor, 10) == 0  # type: ignore[arg-type]  # no new SYNC since
    wrapped = SampleAnchor(T, anchor_ns=anchor.anchor_ns)
    sync_at(3, 0)  # cycle 2^32 + 3: the SYNC says 3
    FirmwareProcess._follow_anchor(fw, wrapped, (1 << 32) + 3)  # type: ignore[arg-type]
    assert abs(wrapped.anchor_ns - (now_mono - ((1 << 32) + 3) * T)) < 50_000


def test_a_shifted_loop_keeps_its_cycle_numbers_on_the_moved_grid() -> None:
    from runtime.clock import PeriodicLoop

    now = [0]
    loop = PeriodicLoop(1_000, clock=lambda: now[0], sleeper=lambda d: now.__setitem__(0, max(now[0], d)),
                        start_ns=5_000, max_cycles=4)
    loop.shift(-500)  # before iteration: the start moves
    seen = []
    for index, deadline, _wake in loop:
        seen.append((index, deadline))
        if index == 1:
            loop.shift(-200)  # this cycle's anchor moved: the next deadlines follow
    assert seen == [(0, 4_500), (1, 5_500), (2, 6_300), (3, 7_300)]
    assert loop.overruns == 0


# -- the fleet's turns at its periodic events -----------------------------------


@given(every=st.integers(1, 50), robots=st.integers(1, 40))
def test_fleet_slots_spread_evenly_over_the_period(every: int, robots: int) -> None:
    slots = [FleetSlot.for_robot(every, k, robots).slot for k in range(robots)]
    assert slots == sorted(slots) and all(0 <= s < every for s in slots)
    if robots <= every:  # as many robots as ticks or fewer: no two share a tick, and none waits long
        assert len(set(slots)) == robots
        gaps = [b - a for a, b in zip(slots, [*slots[1:], slots[0] + every], strict=True)]
        assert max(gaps) - min(gaps) <= 1
    else:  # more robots than ticks: every tick has its share
        assert set(slots) == set(range(every))


@given(every=st.integers(1, 20), slot_seed=st.integers(0, 10**6),
       steps=st.lists(st.integers(1, 25), min_size=1, max_size=60))
def test_a_cycle_acts_when_one_of_its_ticks_came_since_the_last_cycle(every: int, slot_seed: int,
                                                                      steps: list[int]) -> None:
    fleet_slot = FleetSlot(every, slot_seed % every)
    cycles = [0]
    for step in steps:  # a step above 1: cycles skipped
        cycles.append(cycles[-1] + step)
    acted = [fleet_slot.due(t, last) for last, t in zip([-1, *cycles[:-1]], cycles, strict=True)]
    assert acted[0]  # the first cycle acts
    for last, t, did in zip(cycles[:-1], cycles[1:], acted[1:], strict=True):
        assert did == any(fleet_slot.at(u) for u in range(last + 1, t + 1))


def test_fleet_slot_refuses_what_is_not_a_slot() -> None:
    for every, slot in ((0, 0), (10, 10), (10, -1)):
        with pytest.raises(ClockError):
            FleetSlot(every, slot)
    with pytest.raises(ClockError):
        FleetSlot.for_robot(10, 5, 5)


@pytest.mark.parametrize("profile", ["reference", "vesc"])
def test_each_robots_drivers_send_their_status_in_its_own_slot(profile: str) -> None:
    scenario = load_scenario().with_overrides(driver_profile=profile)
    driver_profile_ = driver_profile(scenario)
    codec = driver_profile_.codec()
    status_ids = {codec.ids.driver_status_right, codec.ids.driver_status_left} if profile == "reference" else None

    def status_ticks(robot: int) -> list[int]:
        drivers = driver_profile_.plant_drivers(codec, robot, 5)
        ticks = []
        for tick in range(40):
            frames = drivers.tick_frames(tick, tick * T, [0, 0], [0.0, 0.0], [0.0, 0.0])
            ids = {arb for arb, _data in frames}
            # reference: the status frames; vesc: STATUS_4, the rate-2 frame (rate 1 is every tick)
            if (status_ids & ids) if status_ids is not None else len(frames) > 4:
                ticks.append(tick)
        return ticks

    every = 10  # 50 Hz status (reference) and 50 Hz STATUS_4 (vesc) at 500 Hz
    for robot in range(5):
        slot = FleetSlot.for_robot(every, robot, 5).slot
        assert status_ticks(robot) == [slot, slot + every, slot + 2 * every, slot + 3 * every], robot
