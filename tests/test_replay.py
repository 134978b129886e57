"""Replaying a run's candump logs onto CAN buses (``python -m hil.replay``).

A 1 s lockstep run's logs (``run_dirs``, made once per session) are played
onto a medium the test starts; a stock python-can client on the channel
must receive every frame of the log, in order, with its id and data, at
about the recorded pace. The SocketCAN case is
``replay_checks.check_replay_onto_socketcan``, for ``test_kernel_vcan.py``
(where every ``vcan`` test lives).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from can_helpers import recv_n
from proc_helpers import port_is_free
from replay_checks import check_received, speed_for, start_replay
from run_dirs import lockstep_run_dir

from hil.canlog import read_candump
from hil.replay import ReplayError, bus_configs, find_logs, main
from hil.vcan_medium import VcanMedium
from runtime.canbus import BusConfig, open_bus, vcan_available

pytestmark = [pytest.mark.timeout(180)]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return lockstep_run_dir(tmp_path_factory)


def test_replay_onto_a_running_medium_delivers_every_frame_in_order(run: Path) -> None:
    log = run / "can" / "vcan1.log"
    frames = read_candump(log)
    speed = speed_for(frames)
    with VcanMedium() as medium:
        config = BusConfig("socketcand", "vcan1", host="127.0.0.1", port=medium.port)
        with open_bus(config) as listener, open_bus(BusConfig("socketcand", "vcan2", host="127.0.0.1",
                                                                port=medium.port)) as other:
            proc = start_replay([str(run), "--can", "medium", "--can-port", str(medium.port), "--speed", f"{speed:.6f}",
                            "--bus", "vcan1", "--bus", "vcan2"])
            try:
                received = recv_n(listener, len(frames), timeout_s=60)
                on_other = recv_n(other, len(read_candump(run / "can" / "vcan2.log")), timeout_s=10)
                _, err = proc.communicate(timeout=60)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            assert proc.returncode == 0, err.decode()
            assert listener.recv(timeout=0.2) is None  # nothing more, nothing from another bus
    check_received(received, frames, speed)
    assert [bytes(m.data) for m in on_other] == [bytes(m.data) for m in read_candump(run / "can" / "vcan2.log")]
    assert "replay: sent" in err.decode()


def test_replay_in_process_with_a_medium_it_starts(run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Without --can-port it starts its own medium, says where, and stops it after.
    frames = read_candump(run / "can" / "vcan0.log")
    assert main([str(run), "--can", "medium", "--bus", "vcan0", "--wait", "0", "--quiet",
                 "--speed", f"{speed_for(frames) * 4:.6f}"]) == 0
    err = capsys.readouterr().err
    assert "CAN medium listening on 127.0.0.1:" in err
    port = int(err.split("127.0.0.1:")[1].split()[0])
    assert port_is_free(port)  # the medium it started is gone


def test_bad_input_is_one_line_and_exit_2(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cases = [
        ([str(tmp_path / "none"), "--can", "medium"], "no such run directory"),
        ([str(tmp_path), "--can", "medium"], "no candump logs"),
        ([str(run), "--can", "medium", "--bus", "vcan7"], "--bus vcan7: no log"),
    ]
    if not vcan_available("vcan0"):
        cases.append(([str(run), "--can", "socketcan", "--bus", "vcan0"], "no SocketCAN interface vcan0"))
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("replay: ") and err.count("\n") == 1 and message in err, err
    with pytest.raises(SystemExit) as exit_info:
        main([str(run), "--can", "medium", "--speed", "0"])
    assert exit_info.value.code == 2
    with pytest.raises(ReplayError, match="no SocketCAN interface nope0"):
        bus_configs(["nope0"], "socketcan")
    assert list(find_logs(run)) == [f"vcan{k}" for k in range(5)]


def test_ctrl_c_stops_the_replay_and_its_medium(run: Path) -> None:
    proc = start_replay([str(run), "--can", "medium", "--bus", "vcan0", "--wait", "30"])
    try:
        deadline = time.monotonic() + 30
        line = b""
        assert proc.stderr is not None
        while b"listening" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
        assert b"listening" in line
        port = int(line.split(b"127.0.0.1:")[1].split()[0])
        proc.send_signal(2)
        assert proc.wait(timeout=30) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert port_is_free(port)  # the medium it started is gone
