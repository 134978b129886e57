"""Faults of a scenario (``[[faults]]``): schema, pure decisions, determinism, rig = in-process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.inprocess import RunRecord, run_inprocess
from hil.metrics import FAULT_RECOVERY_S, SETTLE_S, formation_after_s
from hil.rundir import build_summary, reevaluate_run_directory, report_text, write_run_directory
from protocols.can_codec import CanCodecError, RobotCanCodec, VoltageCommand, Wheel, WheelFeedback
from runtime.faults import TO_DRIVER, TO_FIRMWARE, CanFaults, NeighbourFaults
from runtime.scenario import Scenario, ScenarioError, load_scenario, parse_scenario

CODEC = RobotCanCodec.load_file()

FAULTS = """
[[faults]]
kind = "can_loss"
start_s = 0.2
duration_s = 0.8
rate = 0.05

[[faults]]
kind = "can_corrupt"
target = 1
start_s = 0.2
duration_s = 0.8
rate = 0.05

[[faults]]
kind = "can_delay"
target = 2
start_s = 0.2
duration_s = 0.8
delay_s = 0.002
jitter_s = 0.004

[[faults]]
kind = "neighbour_delay"
start_s = 0.2
duration_s = 0.8
delay_s = 0.02

[[faults]]
kind = "neighbour_loss"
target = 3
start_s = 0.2
duration_s = 0.8
rate = 0.2

[[faults]]
kind = "partition"
target = 4
start_s = 0.3
duration_s = 0.6

[[faults]]
kind = "driver_overcurrent"
target = 1
start_s = 0.4
duration_s = 0.2
"""


def _default_text() -> str:
    from importlib import resources

    return resources.files("runtime").joinpath("scenarios/default.toml").read_text(encoding="utf-8")


def _faulted(extra: str = FAULTS, duration_s: float = 1.2) -> Scenario:
    return parse_scenario(_default_text() + extra).with_overrides(duration_s=duration_s)


# ----- schema -----

def test_faults_parse_and_are_written_back() -> None:
    s = _faulted()
    assert [f.kind for f in s.faults] == ["can_loss", "can_corrupt", "can_delay", "neighbour_delay",
                                          "neighbour_loss", "partition", "driver_overcurrent"]
    assert s.faults[0].target is None and s.faults[1].target == 1 and s.faults[2].jitter_s == 0.004
    assert parse_scenario(s.to_toml()) == s  # a run directory's scenario.toml reproduces the run
    assert "faults" not in load_scenario().to_toml()  # a fault-free scenario writes no [[faults]]
    assert s.faults[5].describe() == "partition on robot 4, 0.3-0.9 s"


@pytest.mark.parametrize(("entry", "message"), [
    ('kind = "can_loss"\nstart_s = 1.0\nduration_s = 1.0\nrate = 1.5',
     r"'faults\[0\].rate' = 1.5 is out of range \[0.0, 1.0\] fraction of frames or states"),
    ('kind = "can_loss"\nstart_s = 1.0\nduration_s = 1.0', r"missing scenario key 'faults\[0\].rate'"),
    ('kind = "can_loss"\nstart_s = 1.0\nduration_s = 1.0\nrate = 0.1\ndelay_s = 0.1',
     r"unknown scenario key 'faults\[0\].delay_s'"),
    ('kind = "partition"\nstart_s = 1.0\nduration_s = 1.0', r"'faults\[0\].target' \(robot index\) is required"),
    ('kind = "partition"\ntarget = 7\nstart_s = 1.0\nduration_s = 1.0', r"'faults\[0\].target' = 7 names no robot"),
    ('kind = "meteor"\nstart_s = 1.0\nduration_s = 1.0', r"'faults\[0\].kind' must be one of can_loss"),
    ('kind = "can_delay"\nstart_s = -1.0\nduration_s = 1.0\ndelay_s = 0.01',
     r"'faults\[0\].start_s' = -1.0 is out of range \[0.0, 3600.0\] s"),
    ('kind = "crash"\ntarget = 2\nstart_s = 1.0\nduration_s = 1.0\nrestart = "always"',
     r"'faults\[0\].restart' must be one of never, on-failure"),
])
def test_bad_faults_are_refused_naming_key_unit_and_range(entry: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(_default_text() + "\n[[faults]]\n" + entry + "\n")


def test_inprocess_refuses_a_crash() -> None:
    s = _faulted('\n[[faults]]\nkind = "crash"\ntarget = 2\nstart_s = 0.5\nduration_s = 1.0\n')
    with pytest.raises(ScenarioError, match=r"'faults\[0\].kind' = \"crash\" needs the rig"):
        run_inprocess(s, progress=False)


# ----- pure decisions -----

def _feedback(tick: int) -> list[tuple[int, bytes]]:
    return [CODEC.encode(WheelFeedback(wheel, tick, 0.5, tick % 256)) for wheel in (Wheel.RIGHT, Wheel.LEFT)]


def test_can_loss_and_corruption_hit_their_rate_and_the_crc_refuses_every_corrupted_frame() -> None:
    s = _faulted('\n[[faults]]\nkind = "can_loss"\ntarget = 0\nstart_s = 0.0\nduration_s = 100.0\nrate = 0.05\n'
                 '\n[[faults]]\nkind = "can_corrupt"\ntarget = 0\nstart_s = 0.0\nduration_s = 100.0\nrate = 0.1\n')
    bus, other = CanFaults(s, 0), CanFaults(s, 1)
    sent = delivered = refused = 0
    for tick in range(5000):
        frames = _feedback(tick)
        sent += len(frames)
        out = bus.to_firmware(tick, frames)
        assert other.to_firmware(tick, frames) == frames  # another bus: untouched
        delivered += len(out)
        for arb, data in out:
            try:
                CODEC.decode(arb, data)
            except CanCodecError:
                refused += 1
    assert bus.stats.lost[TO_FIRMWARE] == sent - delivered
    assert 0.04 < bus.stats.lost[TO_FIRMWARE] / sent < 0.06
    assert refused == bus.stats.corrupted[TO_FIRMWARE] and 0.08 < refused / delivered < 0.12
    again = CanFaults(s, 0)  # the same seed, the same decisions
    assert [again.to_firmware(t, _feedback(t)) for t in range(100)] == \
        [CanFaults(s, 0).to_firmware(t, _feedback(t)) for t in range(100)]


def test_can_delay_holds_frames_whole_ticks_and_jitter_reorders_them() -> None:
    s = _faulted('\n[[faults]]\nkind = "can_delay"\nstart_s = 0.0\nduration_s = 0.2\ndelay_s = 0.004\n'
                 'jitter_s = 0.004\n')
    bus = CanFaults(s, 3)
    commands = [CODEC.encode(VoltageCommand(0.0, 0.0, t % 256, True)) for t in range(200)]
    received = [frame for t in range(200) for frame in bus.to_driver(t, [commands[t]])]
    assert bus.to_driver(100, []) == [] and bus.stats.delayed[TO_DRIVER] == 100  # ticks 0-99 (0.2 s) delayed
    received += [frame for t in range(200, 210) for frame in bus.to_driver(t, [])]
    assert sorted(received) == sorted(commands)  # nothing lost
    assert received != commands  # 2-4 ticks of delay: some overtake their predecessors


def test_neighbour_faults_decide_by_receiver_sender_and_stamp() -> None:
    s = _faulted()
    period = s.period_ns * s.exchange_every
    partitioned, delayed_robot = NeighbourFaults(s, 4), NeighbourFaults(s, 0)
    assert NeighbourFaults.for_robot(load_scenario(), 0) is None
    stamp = 25 * period  # 0.5 s: inside the partition and the delay
    assert not partitioned.usable(1, stamp, 10**12)  # robot 4 hears nobody
    assert not delayed_robot.usable(4, stamp, 10**12)  # and nobody hears robot 4
    assert delayed_robot.usable(1, stamp, stamp + period) and not delayed_robot.usable(1, stamp, stamp)  # 20 ms late
    assert delayed_robot.usable(1, -s.period_ns, -s.period_ns)  # the start states are never faulted
    assert delayed_robot.usable(4, 60 * period, 60 * period)  # after the faults: as sent
    lossy = NeighbourFaults(s, 3)
    lost = sum(not lossy.usable(j, k * period, 10**12) for j in (0, 1, 2) for k in range(11, 50))
    assert 0.1 < lost / (3 * 39) < 0.3  # rate 0.2 from 0.2 s to 1.0 s


# ----- closed loop -----

@pytest.fixture(scope="module")
def faulted_run() -> RunRecord:
    return run_inprocess(_faulted(duration_s=0.8), progress=False)


def test_faults_are_deterministic_and_change_nothing_before_they_start(faulted_run: RunRecord) -> None:
    s = faulted_run.scenario
    first, second = faulted_run, run_inprocess(s, progress=False)
    assert np.array_equal(first.truth, second.truth)
    assert first.faults == second.faults
    clean = run_inprocess(s.with_overrides(faults=()), progress=False)
    start = round(0.2 * s.control_rate_hz)
    assert np.array_equal(first.truth[:start], clean.truth[:start])  # the ticks before the first fault
    assert not np.array_equal(first.truth, clean.truth)
    can = first.faults["can"]
    assert can[1]["corrupted"]["to_firmware"] > 0 and first.faults["firmware"][1]["bad_frames"] > 0
    assert first.faults["drivers"][1]["rejected_commands"] > 0  # corrupted commands: refused by the CRC
    assert first.faults["neighbour"][4]["partitioned"] == 4 * 25  # 0.3-0.8 s: 25 exchanges from 4 robots
    assert first.faults["firmware"][4]["stale_neighbour_ticks"] > 0  # its parent's state went stale


def test_summary_and_report_say_what_was_injected_and_detected(faulted_run: RunRecord, tmp_path) -> None:  # noqa: ANN001
    s = faulted_run.scenario
    assert formation_after_s(load_scenario()) == SETTLE_S
    assert formation_after_s(s.with_overrides(duration_s=60.0)) == max(SETTLE_S, 1.0 + FAULT_RECOVERY_S)
    summary = build_summary(faulted_run)
    faults = summary["faults"]
    assert [f["kind"] for f in faults["injected"]] == [f.kind for f in s.faults]
    detected = faults["detected"]
    assert detected["can_total"]["lost"]["to_firmware"] == sum(b["lost"]["to_firmware"]
                                                               for b in faulted_run.faults["can"])
    assert detected["frames_refused"]["firmware_bad_crc_or_length"][1] > 0
    assert detected["frames_refused"]["drivers_refused_commands"][1] > 0
    assert detected["stale_neighbour_ticks"][4] > 0 and detected["restarts"] == [0] * 5
    assert detected["over_current_trips"] == detected["over_current_holds"] == [0, 1, 0, 0, 0]
    partition = faults["windows"][5]  # during: 0.3-0.8 s
    assert partition["kind"] == "partition" and partition["during"]["ticks"] == round(0.5 * s.control_rate_hz)
    assert partition["during"]["i_pass"] and partition["during"]["ii_pass"]
    assert partition["after"] is None and partition["recovered_after_s"] is None  # the run ends at 0.8 s
    text = report_text(summary)
    assert "## Faults" in text and "partition on robot 4, 0.3-0.9 s" in text
    assert "frames refused by the firmware for CRC or length" in text
    write_run_directory(faulted_run, tmp_path, plots=False)
    again = reevaluate_run_directory(tmp_path, plots=False)  # formation-sil report: windows judged again
    assert again["faults"]["detected"] == detected and again["faults"]["windows"] == faults["windows"]


def test_faults_that_never_fire_leave_the_truth_bit_for_bit() -> None:
    s = load_scenario().with_overrides(duration_s=0.5)
    idle = parse_scenario(_default_text() + FAULTS.replace("start_s = 0.", "start_s = 10.")
                          .replace("start_s = 0.3", "start_s = 10.3")).with_overrides(duration_s=0.5)
    assert all(f.start_s >= 10.0 for f in idle.faults)
    assert np.array_equal(run_inprocess(idle, progress=False).truth, run_inprocess(s, progress=False).truth)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_lockstep_rig_with_faults_matches_inprocess_bit_for_bit(tmp_path) -> None:  # noqa: ANN001
    from hil.launcher import run_rig

    s = _faulted(duration_s=1.0)
    outcome = run_rig(s, "lockstep", tmp_path, progress=False)
    assert outcome.failure is None, outcome.failure
    assert outcome.record is not None
    reference = run_inprocess(s, progress=False)
    assert np.array_equal(outcome.record.truth, reference.truth)  # faults in lockstep: deterministic
    plant = json.loads((tmp_path / "timing" / "plant.json").read_text())
    assert plant["can_faults"][2]["delayed"]["to_driver"] == reference.faults["can"][2]["delayed"]["to_driver"]
    robot4 = json.loads((tmp_path / "timing" / "robot4.json").read_text())
    assert robot4["neighbour_faults"]["partitioned"] > 0 and robot4["stale_neighbour_ticks"] > 0
    assert plant["over_current_trips"] == [0, 1, 0, 0, 0]  # and robot 1's firmware held, as in-process
    assert json.loads((tmp_path / "timing" / "robot1.json").read_text())["over_current_holds"] == 1


CRASH = '\n[[faults]]\nkind = "crash"\ntarget = 4\nstart_s = 0.3\nduration_s = 0.3\nrestart = "on-failure"\n'


def test_crash_schedule_in_ticks() -> None:
    from runtime.faults import CrashSchedule

    restarted = CrashSchedule(_faulted(CRASH))
    assert restarted.of(4) is not None and restarted.of(3) is None
    assert [restarted.down(4, t) for t in (149, 150, 299, 300)] == [False, True, True, False]
    period = restarted.period_ns
    assert restarted.publishes(4, -period) and not restarted.publishes(4, 150 * period)
    never = CrashSchedule(_faulted(CRASH.replace('"on-failure"', '"never"')))
    assert never.down(4, 10**6) and not never.publishes(4, 300 * period)  # down for good


def test_a_crash_needs_lockstep() -> None:
    from hil.launcher import RigSetupError, check_rig_faults

    with pytest.raises(RigSetupError, match=r"'faults\[0\].kind' = \"crash\" needs --mode lockstep"):
        check_rig_faults(_faulted(CRASH), "realtime")


@pytest.fixture(scope="module")
def crash_runs(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """The crash-and-restart scenario run twice in the lockstep rig (the same seed)."""
    from hil.launcher import run_rig

    s = _faulted(CRASH, duration_s=1.0)
    return [(run_rig(s, "lockstep", out, progress=False), out)
            for out in (tmp_path_factory.mktemp("crash_a"), tmp_path_factory.mktemp("crash_b"))]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_crash_and_restart_is_deterministic_in_lockstep(crash_runs) -> None:  # noqa: ANN001
    (first, first_dir), (second, second_dir) = crash_runs
    assert first.failure is None and second.failure is None, (first.failure, second.failure)
    assert np.array_equal(first.record.truth, second.record.truth)
    assert (first_dir / "truth.csv").read_bytes() == (second_dir / "truth.csv").read_bytes()
    plants = [json.loads((d / "timing" / "plant.json").read_text()) for d in (first_dir, second_dir)]
    for key in ("rejoined_at_ticks", "missing_commands", "watchdog_trips"):
        assert plants[0][key] == plants[1][key], key


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_crashed_firmware_is_restarted_and_rejoins_at_its_restart_tick(crash_runs) -> None:  # noqa: ANN001
    from hil.metrics import TruthView
    from hil.rundir import build_summary

    outcome, tmp_path = crash_runs[0]
    s = outcome.record.scenario
    assert outcome.failure is None, outcome.failure
    assert outcome.restarts == [0, 0, 0, 0, 1] and "robot4-restart1" in outcome.children
    for pid in outcome.children.values():  # every process it started is gone, the restarted one too
        with pytest.raises(ProcessLookupError):
            __import__("os").kill(pid, 0)
    plant = json.loads((tmp_path / "timing" / "plant.json").read_text())
    assert plant["rejoined_at_ticks"] == [300]  # the restart tick, 0.6 s: the same in every run
    assert plant["missing_commands"] == [0, 0, 0, 0, 150]  # ticks 150-299: down
    assert plant["watchdog_trips"] == [0, 0, 0, 0, 1]  # its driver covered the gap
    view = TruthView.of(outcome.record.truth, s.robot_count)
    assert np.all(view.u[175:300, 4] == 0.0)  # zero volts from 50 ms after its last command until it is back
    assert np.all(view.u[302:, 4] != 0.0)  # it drives again
    assert np.all(view.u[10:, :4] != 0.0)  # and the others never stopped
    robot4 = json.loads((tmp_path / "timing" / "robot4.json").read_text())
    assert robot4["restarted_at_tick"] == 300 and robot4["ticks"] == 500
    assert json.loads((tmp_path / "timing" / "robot4_crashed.json").read_text())["ticks"] == 150
    # Its pose estimate resumed from the checkpoint, the gap integrated from the counts: still where it is.
    est = json.loads((tmp_path / "state" / "robot4.json").read_text())  # the first life's last checkpoint
    assert est["tick"] == 140 and abs(est["pose"][0] - view.x[140, 4]) < 0.01
    detected = build_summary(outcome.record)["faults"]["detected"]
    assert detected["restarts"] == [0, 0, 0, 0, 1] and detected["watchdog_trips"][4] == 1


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_crashed_firmware_with_restart_never_stays_down_and_the_run_completes(tmp_path, crash_runs) -> None:  # noqa: ANN001
    """restart = "never": the launcher leaves the crashed firmware down, its driver's watchdog holds
    the robot at zero volts to the end, the others drive on, and the run completes (no failure).
    Up to the restart tick it is the same run as the restarted one, bit for bit."""
    from hil.launcher import run_rig
    from hil.metrics import TruthView

    s = _faulted(CRASH.replace('"on-failure"', '"never"'), duration_s=1.0)
    outcome = run_rig(s, "lockstep", tmp_path, progress=False)
    assert outcome.failure is None, outcome.failure
    assert outcome.restarts == [0, 0, 0, 0, 0] and not any("restart" in name for name in outcome.children)
    for pid in outcome.children.values():
        with pytest.raises(ProcessLookupError):
            __import__("os").kill(pid, 0)
    plant = json.loads((tmp_path / "timing" / "plant.json").read_text())
    assert plant["missing_commands"] == [0, 0, 0, 0, 350]  # ticks 150-499: down to the end
    assert plant["watchdog_trips"] == [0, 0, 0, 0, 1] and plant["rejoined_at_ticks"] == []
    view = TruthView.of(outcome.record.truth, s.robot_count)
    assert np.all(view.u[175:, 4] == 0.0)  # zero volts from 50 ms after its last command, to the end
    assert np.all(view.u[10:, :4] != 0.0)
    assert not (tmp_path / "timing" / "robot4.json").exists()
    assert json.loads((tmp_path / "timing" / "robot4_crashed.json").read_text())["ticks"] == 150
    restarted, _ = crash_runs[0]
    assert np.array_equal(outcome.record.truth[:300], restarted.record.truth[:300])


@pytest.mark.slow
def test_the_shipped_faults_scenario_compressed_keeps_i_and_ii_throughout_and_iii_after() -> None:
    """runtime/scenarios/faults.toml's CAN loss, neighbour delay and partition, moved to 8-14 s (the
    partition 8-10 s) of a 30 s in-process run; its crash needs the rig (the restart test above)."""
    from dataclasses import replace

    from hil.metrics import evaluate

    shipped = load_scenario(Path(__file__).parents[1] / "runtime" / "scenarios" / "faults.toml")
    assert [f.kind for f in shipped.faults] == ["can_loss", "neighbour_delay", "partition", "crash"]
    loss, delay, partition, _crash = shipped.faults
    s = shipped.with_overrides(duration_s=30.0, faults=(
        replace(loss, start_s=8.0, duration_s=6.0), replace(delay, start_s=8.0, duration_s=6.0),
        replace(partition, start_s=8.0, duration_s=2.0)))
    result = evaluate(s, run_inprocess(s, progress=False).truth)
    o = result["objectives"]
    assert o["i_connectivity"]["pass"] and o["ii_collision"]["pass"]  # throughout
    assert o["iii_formation"]["pass"] and o["iii_formation"]["after_s"] == 20.0  # after the faults
    assert o["voltage"]["pass"]
    assert all(w["during"]["i_pass"] and w["during"]["ii_pass"] for w in result["fault_windows"])
    assert all(w["recovered_after_s"] is not None for w in result["fault_windows"])


def test_driver_over_current_turns_the_drivers_off_and_the_firmware_holds_until_it_clears() -> None:
    s = _faulted('\n[[faults]]\nkind = "driver_overcurrent"\ntarget = 2\nstart_s = 0.3\nduration_s = 0.3\n',
                 duration_s=1.0)
    from hil.metrics import TruthView

    record = run_inprocess(s, progress=False)
    view = TruthView.of(record.truth, s.robot_count)
    clean = run_inprocess(s.with_overrides(faults=()), progress=False)
    assert np.array_equal(record.truth[:150], clean.truth[:150])  # nothing before 0.3 s
    assert np.all(view.u[150:300, 2] == 0.0)  # the drivers are off for the fault
    assert np.all(view.u[320:, 2] != 0.0)  # and drive again once it cleared (the next status frame, 20 ms)
    assert record.faults["drivers"][2]["over_current_trips"] == 1
    assert record.faults["over_current_holds"] == [0, 0, 1, 0, 0]  # the firmware saw it once and held
