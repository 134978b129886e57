"""The rig on kernel SocketCAN: python-can's ``socketcan`` interface on ``vcan0..vcan4``.

Every test here is marked ``vcan``. Where this kernel has the interfaces they
run here; elsewhere ``tests/test_vcan_guest.py`` runs this file in a Linux
guest that has them (see ``tests/vcan_policy.py``). A guest runs the rig
about 70x slower than the host (most of it Python start-up and imports in
each of the rig's processes), so every rig test reads one module-scoped
run: lockstep with ``can="auto"``, a follower killed early, and its
in-process reference for the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from can import Message
from can_helpers import recv_n
from replay_checks import check_replay_onto_socketcan

import hil.launcher
from hil.canlog import decode_log, read_candump
from hil.inprocess import RunRecord, run_inprocess
from hil.launcher import RigOutcome, run_rig, use_kernel_can
from hil.metrics import TruthView
from hil.rundir import read_truth_csv
from protocols.can_codec import DriverFault, DriverStatus, RobotCanCodec
from protocols.vesc_codec import VescCanCodec
from runtime.canbus import BusConfig, open_bus
from runtime.scenario import Scenario, load_scenario
from runtime.tracelog import read_trace, trace_path

# Generous: in a guest one rig run, started by the first test that needs it, takes minutes.
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(600)]
CODEC = RobotCanCodec.load_file()
VESC_CODEC = VescCanCodec.load_file()
# Three robots (the shipped swap scenario: a leader, two followers) and an early kill: in a guest
# each process of the rig takes tens of seconds to start and each tick about half a second.
SCENARIO_FILE = Path(__file__).resolve().parents[1] / "runtime" / "scenarios" / "swap.toml"
ROBOTS = 3
KILLED, KILL_AT_S = 2, 0.2
READY_TIMEOUT_S = 900.0  # the rig's start-up barrier
COMMAND_TIMEOUT_S = 30.0  # the lockstep plant's wait for a robot's command


def _key(message) -> tuple[int, bytes]:  # noqa: ANN001
    return message.arbitration_id, bytes(message.data)


def test_socketcan_gives_every_frame_to_every_other_socket_in_order() -> None:
    """Three sockets on vcan0 send in turn: each receives the others' frames, in order, never its own,
    and a socket on vcan1 receives none of them."""
    config = BusConfig("socketcan", "vcan0")
    with open_bus(config) as a, open_bus(config) as b, open_bus(config) as c, \
            open_bus(BusConfig("socketcan", "vcan1")) as other:
        buses = (a, b, c)
        sent: list[list[tuple[int, bytes]]] = [[], [], []]
        # 3 x 40 frames: well within a socket's default receive buffer, so the kernel drops none.
        for k in range(40):
            for s, bus in enumerate(buses):
                message = Message(arbitration_id=0x100 + s, data=bytes([s, k, 0xA5]), is_extended_id=False)
                bus.send(message)
                sent[s].append(_key(message))
        for r, bus in enumerate(buses):
            received = [_key(m) for m in recv_n(bus, 80)]
            expected = [frame for k in range(40) for s in range(3) if s != r for frame in [sent[s][k]]]
            assert received == expected, f"socket {r}"
            assert bus.recv(timeout=0.2) is None  # nothing more: its own frames did not come back
        assert other.recv(timeout=0.2) is None


@dataclass(frozen=True)
class RigRun:
    scenario: Scenario
    out: Path
    outcome: RigOutcome
    truth: np.ndarray  # truth.csv as written
    reference: RunRecord  # --mode inprocess, same seed, same machine


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> RigRun:
    """A leader and two followers in lockstep with ``can="auto"``, robot 2 killed at 0.2 s
    (one rig run for every test below: in a guest a rig run takes minutes), and the same in process."""
    # 1.5 s: room after the kill for the grace, wherever the kill lands (the launcher kills when the
    # plant's progress, printed every 0.25 s of wall time, reaches 0.2 s); a guest stops near 0.4 s.
    s = load_scenario(SCENARIO_FILE).with_overrides(duration_s=1.5)
    out = tmp_path_factory.mktemp("rig")
    with pytest.MonkeyPatch.context() as patch:
        # After a death the plant runs on for DEATH_GRACE_SIM_S (0.2 s simulated, past the 50 ms
        # watchdog) or DEATH_GRACE_WALL_S (5 s), whichever ends first; a guest steps a few
        # milliseconds of simulated time in 5 s, so here only the simulated bound may end it.
        patch.setattr(hil.launcher, "DEATH_GRACE_WALL_S", 300.0)
        # can="auto"; a guest takes minutes to start the rig's six processes, each at its own pace.
        # And a tick can take seconds there (seen: the first ones, over the default 2 s, so the plant
        # marked robots 0 and 1 dead at ticks 0 and 1): then the killed robot is marked dead after 30 s.
        outcome = run_rig(s, "lockstep", out, progress=False, kill_robot_at=(KILLED, KILL_AT_S),
                          ready_timeout_s=READY_TIMEOUT_S, command_timeout_s=COMMAND_TIMEOUT_S)
    _, truth = read_truth_csv(out / "truth.csv")
    # In the same machine: a guest's CPU differs from the host's, and numpy may pick other kernels.
    return RigRun(s, out, outcome, truth, run_inprocess(s, progress=False))


@pytest.mark.slow
def test_auto_picks_kernel_vcan_without_a_medium(rig: RigRun) -> None:
    assert use_kernel_can("auto", ROBOTS) is True
    assert use_kernel_can("socketcan", ROBOTS) is True  # --can socketcan is accepted: no RigSetupError
    assert set(rig.outcome.children) == {"plant", *(f"robot{k}" for k in range(ROBOTS))}  # no vcan_medium
    assert rig.outcome.record is not None
    assert set(rig.outcome.record.timing["buses"]) == {f"vcan{k}" for k in range(ROBOTS)}


@pytest.mark.slow
def test_lockstep_on_kernel_vcan_matches_inprocess_bit_for_bit_until_the_kill(rig: RigRun) -> None:
    kill_tick = round(KILL_AT_S / (rig.scenario.period_ns * 1e-9))
    assert read_truth_csv(rig.out / "truth.csv")[0] == rig.reference.columns
    assert kill_tick < len(rig.truth) < rig.scenario.ticks
    # Until the follower was killed every robot commanded every tick: the same ground truth, bit for bit.
    assert np.array_equal(rig.truth[:kill_tick], rig.reference.truth[:kill_tick])
    assert not np.array_equal(rig.truth, rig.reference.truth[: len(rig.truth)])  # and then it was not


@pytest.mark.slow
def test_kernel_vcan_candump_logs_decode_with_the_dbc(rig: RigRun) -> None:
    ticks = len(rig.truth)
    assert sorted(p.name for p in (rig.out / "can").glob("*.log")) == [f"vcan{k}.log" for k in range(ROBOTS)]
    for k in range(ROBOTS):
        log = rig.out / "can" / f"vcan{k}.log"
        counts, undecodable = decode_log(log, CODEC)
        assert undecodable == 0, log
        assert counts["Sync"] == counts["WheelFeedbackRight"] == counts["WheelFeedbackLeft"] == ticks, (log, counts)
        assert counts["DriverStatusRight"] == counts["DriverStatusLeft"] > 0, (log, counts)
        if k == KILLED:
            assert 0 < counts["MotorVoltageCmd"] < ticks, (log, counts)
        else:
            assert counts["MotorVoltageCmd"] == ticks, (log, counts)  # one voltage command per tick
        assert {m.channel for m in read_candump(log)} == {f"vcan{k}"}


@pytest.mark.slow
def test_killed_follower_is_named_with_its_pid(rig: RigRun) -> None:
    failure = rig.outcome.failure
    assert failure is not None and f"robot{KILLED}" in failure, failure
    assert str(rig.outcome.children[f"robot{KILLED}"]) in failure


@pytest.mark.slow
def test_killed_followers_driver_zeroes_within_the_watchdog_and_says_so(rig: RigRun) -> None:
    s = rig.scenario
    view = TruthView.of(rig.truth, s.robot_count)
    u = view.u[:, KILLED, :]
    # Its voltage changes up to its last command, then holds, then drops to zero and stays there.
    moving = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1))
    zero_from = int(moving[-1]) + 1
    assert np.all(u[zero_from:] == 0.0) and len(u) - zero_from > 30, (zero_from, len(u))
    last_command = int(np.flatnonzero(np.any(np.diff(u[:zero_from], axis=0) != 0, axis=1))[-1]) + 1
    watchdog_ticks = 0.050 / (s.period_ns * 1e-9)
    assert zero_from - last_command <= watchdog_ticks + 2
    # Killed once the plant had done the ticks up to KILL_AT_S: it commanded every one of them.
    assert last_command + 1 >= round(KILL_AT_S / (s.period_ns * 1e-9)), last_command
    # Its status frames, decoded from the candump log of its bus: no fault while it commanded,
    # the watchdog fault once it was silent, never cleared (no command came back).
    statuses = [CODEC.decode(m.arbitration_id, bytes(m.data))
                for m in read_candump(rig.out / "can" / f"vcan{KILLED}.log")
                if m.arbitration_id in (CODEC.ids.driver_status_right, CODEC.ids.driver_status_left)]
    assert statuses and all(isinstance(st, DriverStatus) for st in statuses)
    flags = [bool(st.faults & DriverFault.WATCHDOG_TIMEOUT) for st in statuses]
    assert not flags[0] and flags[-1] and flags == sorted(flags), flags
    # The others kept running until the launcher stopped the run: in the last 20 ticks robot 1's
    # voltage still changes and is not the watchdog's zero (a firmware that stopped would show either).
    tail = view.u[-20:, 1, :]
    assert np.any(np.diff(tail, axis=0) != 0) and np.all(np.any(tail != 0.0, axis=1)), tail


@pytest.mark.slow
def test_killed_firmware_keeps_the_trace_of_every_tick_it_completed(rig: RigRun) -> None:
    """SIGKILLed mid-run, robot 2 leaves a trace of every tick up to its last command (it records a tick
    right after sending the tick's command frame: the kill may fall between the two)."""
    commands = decode_log(rig.out / "can" / f"vcan{KILLED}.log", CODEC).counts["MotorVoltageCmd"]
    trace = read_trace(trace_path(rig.out, KILLED))
    assert trace.ticks.tolist() == list(range(len(trace.ticks)))
    assert commands - 1 <= len(trace.ticks) <= commands, (commands, len(trace.ticks))
    assert len(trace.ticks) >= round(KILL_AT_S / (rig.scenario.period_ns * 1e-9))
    alive = read_trace(trace_path(rig.out, 1))
    assert len(alive.ticks) == len(rig.truth) and alive.cut_short_bytes == 0


@pytest.mark.slow
def test_replay_of_the_rigs_candump_log_onto_kernel_vcan(rig: RigRun) -> None:
    """``formation-sil replay --can socketcan`` plays the rig's vcan0 log onto the kernel's vcan0: a socket
    there receives every frame, in order, at about the recorded pace (``replay_checks``)."""
    check_replay_onto_socketcan(rig.out, "vcan0")


@pytest.mark.slow
def test_vesc_profile_on_kernel_vcan_matches_inprocess_and_decodes_with_the_vesc_dbc(tmp_path: Path) -> None:
    """The VESC profile on socketcan: 29-bit duty commands and status frames on the kernel's vcan,
    lockstep equal to in-process bit for bit, every frame of the candump logs decoded by vesc.dbc.
    Short (0.1 s simulated, three robots): in a guest each tick takes a good part of a second."""
    s = load_scenario(SCENARIO_FILE).with_overrides(duration_s=0.1, driver_profile="vesc")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(hil.launcher, "DEATH_GRACE_WALL_S", 300.0)
        outcome = run_rig(s, "lockstep", tmp_path, progress=False, can="socketcan",
                          ready_timeout_s=READY_TIMEOUT_S, command_timeout_s=COMMAND_TIMEOUT_S)
    assert outcome.failure is None, outcome.failure
    assert set(outcome.children) == {"plant", *(f"robot{k}" for k in range(ROBOTS))}  # no medium
    assert outcome.record is not None
    assert np.array_equal(outcome.record.truth, run_inprocess(s, progress=False).truth)
    for k in range(ROBOTS):
        log = tmp_path / "can" / f"vcan{k}.log"
        result = decode_log(log, VESC_CODEC)
        assert result.undecodable == 0, log
        assert result.counts["VescSetDutyRight"] == result.counts["VescSetDutyLeft"] == s.ticks, result.counts
        assert result.counts["VescStatusRight"] == result.counts["VescStatus5Left"] == s.ticks, result.counts
        assert all(m.is_extended_id for m in read_candump(log) if m.arbitration_id != VESC_CODEC.ids.sync)


@pytest.mark.slow
def test_standalone_plant_and_firmware_commands_on_kernel_vcan_meet_i_and_ii(tmp_path: Path) -> None:
    """``formation-sil plant`` (hosting the router) and three ``formation-sil firmware``, started here
    rather than by the launcher, on ``vcan0..2`` with python-can's ``socketcan``: each firmware runs
    1.5 s on its own clock and stops by itself (exit 0), the plant stops on SIGTERM (143); its
    truth.csv shows the drivers driven and meets (i) connectivity and (ii) no collision."""
    import os
    import signal
    import subprocess
    import sys

    from hil.metrics import evaluate
    from runtime.zenoh_setup import free_loopback_port

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(Path(__file__).resolve().parents[1]), *filter(None, [os.environ.get("PYTHONPATH")])])}
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    procs: list[subprocess.Popen[bytes]] = []

    def start(name: str, *argv: str | Path) -> subprocess.Popen[bytes]:
        with open(tmp_path / f"{name}.log", "wb") as log:
            procs.append(subprocess.Popen([sys.executable, "-m", "hil.cli", *map(str, argv)], stdout=log,
                                          stderr=log, env=env))
        return procs[-1]

    try:
        plant = start("plant", "plant", "--scenario", SCENARIO_FILE, "--can", "socketcan:vcan", "--router", endpoint,
                      "--out", tmp_path / "plant", "--duration", "600")
        # A guest is slow and its two CPUs are busy with four processes: a driver is silent only after 2 s.
        firmware = [start(f"fw{k}", "firmware", "--robot", str(k), "--scenario", SCENARIO_FILE, "--can",
                          f"socketcan:vcan{k}", "--zenoh", endpoint, "--arm", "--no-mavlink", "--duration", "1.5",
                          "--driver-silence", "2", "--wait", "400", "--out", tmp_path / f"fw{k}")
                    for k in range(ROBOTS)]
        codes = [p.wait(500) for p in firmware]
        assert codes == [0] * ROBOTS, [(tmp_path / f"fw{k}.log").read_text() for k in range(ROBOTS)]
        plant.send_signal(signal.SIGTERM)
        assert plant.wait(120) == 143, (tmp_path / "plant.log").read_text()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    columns, truth = read_truth_csv(tmp_path / "plant" / "truth.csv")
    voltages = truth[:, [c for c, name in enumerate(columns) if name.startswith("u")]]
    assert abs(voltages).max() > 1.0  # the firmware drove the plant's drivers
    objectives = evaluate(load_scenario(SCENARIO_FILE), truth)["objectives"]
    assert objectives["i_connectivity"]["pass"], objectives["i_connectivity"]
    assert objectives["ii_collision"]["pass"], objectives["ii_collision"]
    for k in range(ROBOTS):
        log = read_candump(tmp_path / f"fw{k}" / "can" / f"vcan{k}.log")
        assert {m.is_rx for m in log} == {True, False}  # what it heard and what it sent
