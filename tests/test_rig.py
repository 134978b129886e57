"""The rig as separate processes on loopback: determinism, CAN logs, faults, clean-up.

Each test starts the real medium, Zenoh router, plant and five firmware
processes through the launcher, and checks that every process it started
is gone afterwards.
"""

from __future__ import annotations

import threading
from pathlib import Path

import can
import numpy as np
import pytest
from proc_helpers import assert_all_gone

from hil.canlog import decode_log, read_candump
from hil.inprocess import run_inprocess
from hil.launcher import RigPorts, run_rig
from hil.metrics import TruthView
from protocols.can_codec import DriverFault, DriverStatus, RobotCanCodec
from protocols.neighbour import state_key
from runtime.scenario import load_scenario
from runtime.zenoh_setup import load_credential, open_client

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]
CODEC = RobotCanCodec.load_file()


def test_lockstep_matches_inprocess_and_every_frame_decodes(tmp_path) -> None:  # noqa: ANN001
    s = load_scenario().with_overrides(duration_s=1.0)
    outcome = run_rig(s, "lockstep", tmp_path, progress=False)
    assert_all_gone(outcome.children)
    assert outcome.failure is None, outcome.failure
    assert {"plant", "vcan_medium", "robot0", "robot4"} <= set(outcome.children)
    assert len(set(outcome.children.values())) == 7  # seven OS processes
    reference = run_inprocess(s, progress=False)
    assert outcome.record is not None
    assert np.array_equal(outcome.record.truth, reference.truth)  # bit for bit
    # and every voltage the law computed, before the CAN frame quantises it to 1 mV
    assert [r["output_digest"] for r in outcome.record.timing["robots"]] == \
        [f["output_digest"] for f in reference.firmware_stats]
    for k in range(s.robot_count):
        result = decode_log(tmp_path / "can" / f"vcan{k}.log", CODEC)
        assert result.undecodable == 0
        assert result.counts["MotorVoltageCmd"] == s.ticks  # one voltage command per tick
        assert result.counts["Sync"] == s.ticks
        assert result.counts["WheelFeedbackRight"] == result.counts["WheelFeedbackLeft"] == s.ticks
    timing = outcome.record.timing
    assert set(timing["buses"]) == {f"vcan{k}" for k in range(s.robot_count)}
    assert all(r["bad_frames"] == 0 for r in timing["robots"])


def test_killed_follower_is_named_and_its_driver_zeroes_within_the_watchdog(tmp_path) -> None:  # noqa: ANN001
    s = load_scenario().with_overrides(duration_s=3.0)
    outcome = run_rig(s, "lockstep", tmp_path, progress=False, kill_robot_at=(3, 0.6))
    assert_all_gone(outcome.children)
    assert outcome.failure is not None and "robot3" in outcome.failure
    assert str(outcome.children["robot3"]) in outcome.failure
    assert outcome.record is not None
    view = TruthView.of(outcome.record.truth, s.robot_count)
    u3 = view.u[:, 3, :]
    # The last tick robot 3 commanded: its voltage changes up to then, then holds, then zero.
    moving = np.flatnonzero(np.any(np.diff(u3, axis=0) != 0, axis=1))
    zero_from = moving[-1] + 1
    assert np.all(u3[zero_from:] == 0.0) and len(u3) - zero_from > 30
    last_command = np.flatnonzero(np.any(np.diff(u3[:zero_from], axis=0) != 0, axis=1))[-1] + 1
    watchdog_ticks = 0.050 / (s.period_ns * 1e-9)
    assert zero_from - last_command <= watchdog_ticks + 2
    statuses = [CODEC.decode(m.arbitration_id, bytes(m.data)) for m in read_candump(tmp_path / "can" / "vcan3.log")
                if m.arbitration_id in (CODEC.ids.driver_status_right, CODEC.ids.driver_status_left)]
    assert any(isinstance(st, DriverStatus) and st.faults & DriverFault.WATCHDOG_TIMEOUT for st in statuses)
    # The others kept running until the launcher stopped the run: robot 1 is still commanding.
    assert np.any(np.diff(view.u[zero_from:, 1, 0]) != 0)


def test_bad_frames_and_payloads_are_counted_and_change_nothing(tmp_path) -> None:  # noqa: ANN001
    s = load_scenario().with_overrides(duration_s=2.0)
    injected = threading.Event()
    stop = threading.Event()

    def inject(ports: RigPorts) -> None:
        def run() -> None:
            bus = can.Bus(interface="socketcand", host="127.0.0.1", port=ports.can_port, channel="vcan1",
                          tcp_tune=True)
            # as a faulty robot 2: the router lets only robot 2's credentials publish its state
            assert ports.zenoh_credentials is not None
            session = open_client(ports.router_port, credential=load_credential(ports.zenoh_credentials["robot2"]))
            try:
                arb, data = _good_feedback()
                k = 0
                while not stop.is_set():  # until the run is over (the firmware starts late)
                    k += 1
                    if k > 10 and not _medium_alive(bus):
                        break
                    bus.send(can.Message(arbitration_id=arb, data=data[:-1] + bytes([data[-1] ^ 0x5A]),
                                         is_extended_id=False))  # bad CRC
                    bus.send(can.Message(arbitration_id=arb, data=data[:5], is_extended_id=False))  # short
                    session.put(state_key(2, (0, 0)), b"not a state" + bytes(k % 50))  # for its partners
                    stop.wait(0.02)
            except (OSError, can.CanError):
                pass  # the run ended and the medium went away
            finally:
                session.close()
                bus.shutdown()
                injected.set()
        threading.Thread(target=run, daemon=True).start()

    outcome = run_rig(s, "lockstep", tmp_path, progress=False, on_started=inject)
    stop.set()
    assert_all_gone(outcome.children)
    assert injected.wait(30)
    assert outcome.failure is None, outcome.failure
    assert outcome.record is not None
    robots = outcome.record.timing["robots"]
    assert robots[1]["bad_frames"] > 0
    assert sum(r["bad_payloads"] for r in robots) > 0
    assert all(r["non_finite_outputs"] == 0 for r in robots)
    assert np.array_equal(outcome.record.truth, run_inprocess(s, progress=False).truth)


def _medium_alive(bus: can.BusABC) -> bool:
    try:
        bus.send(can.Message(arbitration_id=0x7F0, data=b"", is_extended_id=False))  # an unknown id
        return True
    except (OSError, can.CanError):
        return False


def _good_feedback() -> tuple[int, bytes]:
    from protocols.can_codec import Wheel, WheelFeedback

    return CODEC.encode(WheelFeedback(Wheel.RIGHT, 123, 0.1, 0))


def test_spatial_subscriptions_receive_only_neighbours_and_stay_exact(tmp_path) -> None:  # noqa: ANN001
    """Eight robots in a 12.6 m chain: each firmware receives only the states of robots within
    its 5x5 cells of L_max (and of its partners), and lockstep still equals in-process bit for bit."""
    chain8 = Path(__file__).parents[1] / "runtime" / "scenarios" / "chain8.toml"
    s = load_scenario(chain8).with_overrides(duration_s=1.5)
    assert s.robot_count == 8 and s.bounds.l_max_m == 2.0
    outcome = run_rig(s, "lockstep", tmp_path, progress=False)
    assert_all_gone(outcome.children)
    assert outcome.failure is None, outcome.failure
    assert outcome.record is not None
    reference = run_inprocess(s, progress=False)
    assert np.array_equal(outcome.record.truth, reference.truth)  # bit for bit
    robots = {r["robot"]: r for r in outcome.record.timing["robots"]}
    assert [robots[k]["output_digest"] for k in range(8)] == [f["output_digest"] for f in reference.firmware_stats]
    # Follower k's point is near y = -1.8 k + 0.05, in cell row floor(y / 2): rows 0 (the leader,
    # once it has moved), -1, -2, -3, -4, -5, -6, -7. A firmware watches the rows within two
    # of its own, plus its partners (parent and children here).
    assert robots[0]["robots_watched_at_end"] == [1, 2]
    assert robots[4]["robots_watched_at_end"] == [2, 3, 5, 6]
    assert robots[7]["robots_watched_at_end"] == [5, 6]
    exchanges = s.ticks // s.exchange_every
    # Fleet-wide, each would receive 7 states per exchange; robot 7 watched two robots all along
    # (plus the start states and what was in flight when it narrowed), the leader two or three.
    received = {k: r["neighbour_link"]["received"] for k, r in robots.items()}
    print("states received per robot:", received, "over", exchanges, "exchanges")
    assert received[7] <= 2 * exchanges + 2 * 7
    assert received[0] <= 3 * exchanges + 2 * 7
    assert all(r["neighbours_given_up"] == [] for r in robots.values())
