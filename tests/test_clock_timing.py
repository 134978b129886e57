"""Fixed-rate loops on absolute deadlines (runtime.clock) and timing statistics (runtime.timing).

Logic only, on a fake clock: nothing here asserts how precisely this machine sleeps.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from runtime.clock import (
    ClockError,
    CycleDecision,
    PeriodicLoop,
    PeriodicSchedule,
    monotonic_ns,
    sleep_until_ns,
)
from runtime.timing import JitterRecorder, LatencyStats, TimingError, machine_stalls, period_jitter

P = 2_000_000  # 500 Hz [ns]


class FakeClock:
    """A clock that moves only when told; its sleeper wakes ``wake_latency_ns`` after the deadline."""

    def __init__(self, now_ns: int = 0, wake_latency_ns: int = 0) -> None:
        self.now_ns, self.wake_latency_ns, self.deadlines = now_ns, wake_latency_ns, []

    def __call__(self) -> int:
        return self.now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        self.deadlines.append(deadline_ns)
        self.now_ns = max(self.now_ns, deadline_ns + self.wake_latency_ns)


# -- PeriodicSchedule -------------------------------------------------------


def test_on_time_cycles_never_overrun() -> None:
    start = 10**15
    s = PeriodicSchedule(P, start)
    assert (s.next_index, s.next_deadline_ns) == (0, start)
    for k in range(100):
        end = start + k * P + (P if k % 10 == 0 else P // 3)  # ending exactly on the next deadline is on time
        assert s.after_cycle(end) == CycleDecision(start + (k + 1) * P, 0)
    assert (s.cycles, s.overruns, s.skipped, s.next_index) == (100, 0, 0, 100)


def test_a_cycle_of_3_5_periods_is_one_overrun_and_skips_3_cycles() -> None:
    start = 123_456_789
    s = PeriodicSchedule(P, start)
    s.after_cycle(start + P // 2)  # cycle 0 on time
    decision = s.after_cycle(start + P + 7 * P // 2)  # cycle 1 runs 3.5 periods
    assert decision == CycleDecision(next_deadline_ns=start + 5 * P, missed_cycles=3)
    assert (s.next_index, s.overruns, s.skipped, s.cycles) == (5, 1, 3, 2)
    assert (decision.next_deadline_ns - start) % P == 0  # on the grid, no burst of catch-up cycles
    assert s.after_cycle(start + 5 * P + 1) == CycleDecision(start + 6 * P, 0)
    assert (s.overruns, s.skipped, s.cycles) == (1, 3, 3)


def test_ending_exactly_on_a_later_grid_point_runs_it_now() -> None:
    s = PeriodicSchedule(P, 0)
    assert s.after_cycle(3 * P) == CycleDecision(3 * P, 2)  # deadlines P and 2P missed, 3P is now
    assert (s.overruns, s.skipped) == (1, 2)


def test_deadlines_do_not_drift_over_a_million_cycles() -> None:
    period, start = 1_000_003, 987_654_321_012  # a period no float adds up exactly
    s = PeriodicSchedule(period, start)
    for k in range(1, 1_000_001):
        deadline = s.after_cycle(s.next_deadline_ns + 999_000).next_deadline_ns
        if deadline != start + k * period:
            pytest.fail(f"cycle {k}: deadline {deadline} != start + k * period")
    assert (s.cycles, s.overruns) == (1_000_000, 0)


@given(st.integers(1, 10**7), st.integers(-(10**12), 10**12),
       st.lists(st.integers(0, 5 * 10**7), min_size=1, max_size=60))
def test_schedule_invariants(period: int, start: int, durations: list[int]) -> None:
    s = PeriodicSchedule(period, start)
    overruns = skipped = 0
    for duration in durations:
        index, wake = s.next_index, s.next_deadline_ns
        end = wake + duration
        decision = s.after_cycle(end)
        assert decision.next_deadline_ns == s.next_deadline_ns == start + s.next_index * period
        assert s.next_index == index + 1 + decision.missed_cycles
        if end <= wake + period:
            assert decision.missed_cycles == 0 and decision.next_deadline_ns == wake + period
        else:  # late: the first grid point not in the past
            overruns += 1
            assert end <= decision.next_deadline_ns < end + period
        skipped += decision.missed_cycles
    assert (s.cycles, s.overruns, s.skipped) == (len(durations), overruns, skipped)


def test_schedule_rejects_bad_periods() -> None:
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ClockError, match="period_ns"):
            PeriodicSchedule(bad, 0)  # type: ignore[arg-type]


# -- PeriodicLoop on a fake clock ---------------------------------------------


def test_loop_sleeps_to_grid_deadlines_records_lateness_and_skips_after_an_overrun() -> None:
    clock = FakeClock(now_ns=5_000, wake_latency_ns=7_000)
    loop = PeriodicLoop(P, clock, clock.sleep_until, max_cycles=6)
    seen = []
    for index, deadline, wake in loop:
        seen.append((index, deadline, wake))
        clock.now_ns += 7 * P // 2 if index == 1 else P // 4  # cycle 1 runs 3.5 periods
    start = 5_000
    assert [i for i, _, _ in seen] == [0, 1, 5, 6, 7, 8]
    assert all(d == start + i * P and w == d + 7_000 for i, d, w in seen)
    assert clock.deadlines == [d for _, d, _ in seen]
    assert loop.schedule is not None
    assert (loop.schedule.cycles, loop.schedule.overruns, loop.schedule.skipped) == (6, 1, 3)
    assert (loop.cycles, loop.overruns, loop.skipped) == (6, 1, 3)
    assert loop.jitter.lateness.samples().tolist() == [7_000] * 6
    assert loop.jitter.period_jitter.samples().tolist() == [0] * 5  # skipped cycles are not jitter
    summary = loop.summary()
    assert (summary["cycles"], summary["overruns"], summary["skipped"], summary["period_us"]) == (6, 1, 3, 2000.0)
    assert summary["lateness"]["p99_us"] == summary["lateness"]["max_us"] == 7.0


def test_stop_ends_the_loop_after_the_current_cycle() -> None:
    clock = FakeClock()
    loop = PeriodicLoop(P, clock, clock.sleep_until, start_ns=10 * P)
    for index, deadline, _ in loop:
        assert deadline == (10 + index) * P
        if index == 4:
            loop.stop()
    assert loop.schedule is not None and (loop.schedule.cycles, loop.schedule.next_index) == (5, 5)
    with pytest.raises(ClockError, match="once"):
        iter(loop).__next__()
    assert PeriodicLoop(P).summary()["cycles"] == PeriodicLoop(P).overruns == 0


def test_sleep_until_sleeps_the_remaining_time_then_spins() -> None:
    clock, sleeps = FakeClock(now_ns=1_000), []

    def fake_sleep(seconds: float) -> None:
        sleeps.append(seconds)
        clock.now_ns += round(seconds * 1e9)

    assert sleep_until_ns(3_001_000, clock, sleep=fake_sleep) == 3_001_000
    assert sleeps == [pytest.approx(3e-3)]
    sleeps.clear()
    clock.now_ns, reads = 0, []

    def ticking_clock() -> int:  # each read moves 10 us, as a spinning loop would see
        reads.append(clock.now_ns)
        clock.now_ns += 10_000
        return reads[-1]

    assert sleep_until_ns(350_000, ticking_clock, spin_ns=100_000, sleep=fake_sleep) >= 350_000
    assert sleeps == [pytest.approx(250e-6)] and len(reads) > 5  # slept to 100 us before, spun the rest
    assert sleep_until_ns(0, clock, sleep=fake_sleep) == clock.now_ns and sleeps == [pytest.approx(250e-6)]
    for bad in (-1, 200_001):
        with pytest.raises(ClockError, match="spin_ns"):
            sleep_until_ns(0, spin_ns=bad)
    deadline = monotonic_ns() + 1_000_000  # the real clock: only that it is not early
    assert sleep_until_ns(deadline) >= deadline


# -- statistics -----------------------------------------------------------------


def test_summary_matches_numpy_on_known_data() -> None:
    data = np.random.default_rng(7).integers(-50_000, 3_000_000, size=10_001)
    stats = LatencyStats()
    stats.extend(data.tolist())
    s = stats.summary()
    assert s["count"] == 10_001
    assert s["p50_us"] == pytest.approx(np.percentile(data, 50) / 1e3, rel=1e-12)
    assert s["p99_us"] == pytest.approx(np.percentile(data, 99) / 1e3, rel=1e-12)
    assert s["max_us"] == data.max() / 1e3 and s["mean_us"] == pytest.approx(data.mean() / 1e3, rel=1e-12)
    small = LatencyStats()
    small.extend([1_000, 2_000, 3_000, 4_000])
    assert small.summary() == {"count": 4, "mean_us": 2.5, "p50_us": 2.5, "p99_us": pytest.approx(3.97),
                               "max_us": 4.0}
    assert LatencyStats().summary() == {"count": 0, "mean_us": None, "p50_us": None, "p99_us": None,
                                        "max_us": None}


def test_memory_is_bounded_and_the_ring_keeps_the_latest_samples() -> None:
    stats = LatencyStats(capacity=1_000)
    stats.extend(range(10_000, 0, -1))  # the maximum falls out of the ring early
    assert stats.count == 10_000 and stats.retained == 1_000
    assert stats.samples().tolist() == list(range(1_000, 0, -1))
    assert stats._buffer.nbytes <= 8 * 1_000  # noqa: SLF001 - the bound is the point
    s = stats.summary()
    assert s["max_us"] == 10.0 and stats.min_ns == 1 and s["mean_us"] == pytest.approx(5_000.5 / 1e3)
    assert s["p50_us"] == pytest.approx(500.5 / 1e3)  # percentiles over the retained window
    big = LatencyStats()
    big.extend(range(5_000))
    assert big._buffer.size < 10_000  # noqa: SLF001 - grows on demand, not 1e6 up front
    for bad in (0, -5, 2.0):
        with pytest.raises(TimingError, match="capacity"):
            LatencyStats(bad)  # type: ignore[arg-type]


def test_period_jitter_and_recorder() -> None:
    assert period_jitter([0, 1_000, 2_100, 2_950], 1_000).tolist() == [0, 100, -150]
    assert period_jitter([0, 1_010, 4_000], 1_000, cycle_indices=[0, 1, 4]).tolist() == [10, -10]
    assert period_jitter([5], 1_000).tolist() == []
    with pytest.raises(TimingError):
        period_jitter([0, 1], 0)
    with pytest.raises(TimingError):
        period_jitter([0, 1, 2], 1, cycle_indices=[0, 1])
    recorder = JitterRecorder(1_000)
    for index, wake in ((0, 50), (1, 1_060), (2, 1_990), (6, 6_000)):
        recorder.record(index, index * 1_000, wake)
    assert recorder.lateness.samples().tolist() == [50, 60, -10, 0]
    assert recorder.period_jitter.samples().tolist() == [10, 70, 10]  # |deviation|, skips accounted for
    assert set(recorder.summary()) == {"lateness", "period_jitter"}


def test_timing_is_pure() -> None:
    tree = ast.parse((Path(__file__).resolve().parents[1] / "runtime" / "timing.py").read_text(encoding="utf-8"))
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module}
    assert imported <= {"__future__", "collections", "typing", "numpy"}, imported


def test_cpu_per_tick_lists_the_processes_that_reported_a_figure() -> None:
    from runtime.timing import cpu_per_tick_us

    timing = {"plant": {"ticks": 1000, "cpu_s": 0.8}, "medium": {"cpu_s": 0.5},
              "robots": [{"robot": 0, "cpu_s": 0.4}, {"robot": 1}], "launcher": {"cpu_s": 0.1}}
    assert cpu_per_tick_us(timing) == [("CAN medium", 500.0), ("plant", 800.0), ("firmware robot 0", 400.0),
                                       ("launcher (Zenoh + MAVLink routers)", 100.0)]
    assert cpu_per_tick_us({}) == [] and cpu_per_tick_us({"plant": {"ticks": 0}}) == []


def test_cpu_sections_charge_each_mark_the_time_since_the_one_before() -> None:
    from runtime.timing import CpuSections

    now = [1_000]
    sections = CpuSections(("a", "b"), clock=lambda: now[0])
    for step_a, step_b in ((5_000, 2_000), (7_000, 0), (3_000, 4_000)):
        now[0] += step_a
        sections.mark("a")
        now[0] += step_b
        sections.mark("b")
    now[0] += 50_000
    sections.restart()  # a wait that is nobody's
    now[0] += 1_000
    sections.mark("b")
    assert sections.totals_ns == {"a": 15_000, "b": 7_000}
    assert sections.summary(3) == {"a": 5.0, "b": 2.33} and sections.summary(0) == {"a": 0.0, "b": 0.0}


def test_machine_stalls_are_the_gaps_in_which_no_firmware_recorded_a_tick() -> None:
    period, ms = 2_000_000, 1_000_000
    # robot 0 is held off alone from 6 ms to 16 ms (robot 1 goes on: not a machine-wide stall), then
    # both are from 22 ms (robot 0's tick 7) to 32 ms
    wall0 = np.array([0, 2, 4, 6, 16, 18, 20, 22, 32, 34]) * ms
    wall1 = np.array([1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 33]) * ms
    t0, t1 = np.arange(len(wall0)) * period, np.arange(len(wall1)) * period
    r = machine_stalls([wall0, wall1], [t0, t1], period, from_t_s=0.0)
    assert r["threshold_us"] == 4000.0 and r["count"] == 1
    assert r["worst"] == [{"gap_us": 10_000.0, "after_t_s": pytest.approx(0.014)}]
    assert r["longest_us"] == 10_000.0 and r["total_us"] == 10_000.0
    # a higher threshold sees none; the longest come first, at most `worst` of them
    assert machine_stalls([wall0, wall1], [t0, t1], period, threshold_periods=6.0, from_t_s=0.0)["count"] == 0
    # the start-up is left out: by default the first 0.1 s of sample time (here tick 7 is at 14 ms)
    assert machine_stalls([wall0, wall1], [t0, t1], period)["count"] == 0
    assert machine_stalls([wall0, wall1], [t0 + 100 * ms, t1 + 100 * ms], period)["count"] == 1
    one = np.array([0, 10, 30, 31, 61]) * ms
    r = machine_stalls([one], [np.arange(5) * period], period, worst=2, from_t_s=0.0)
    assert r["count"] == 3 and [w["gap_us"] for w in r["worst"]] == [30_000.0, 20_000.0]
    empty = machine_stalls([], [], period)
    assert empty["count"] == 0 and empty["longest_us"] is None and empty["worst"] == []
