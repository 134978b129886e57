"""Checks of ``python -m hil.replay`` shared by ``test_replay.py`` (the medium) and the kernel-vcan tests.

``check_replay_onto_socketcan(run_dir)`` is the SocketCAN case: every ``vcan``
test lives in ``test_kernel_vcan.py`` (the guest runs that file), so that file
calls it with a run directory of its own, marked ``vcan`` there.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import can
from can_helpers import recv_n

from hil.canlog import read_candump

TARGET_S = 1.5  # how long a replay in the tests should take [s of wall time]
# SocketCAN replays run in the kernel-vcan guest, where Python sends under 600 frames/s (seen: 2,700 frames
# took 4.7 s): a pace the replay can keep there, so that the check of the pace means something.
SOCKETCAN_MAX_RATE_HZ = 250.0


def speed_for(frames: list[can.Message], target_s: float = TARGET_S) -> float:
    """The speed that plays ``frames`` in about ``target_s`` (a rig run's log spans its wall time)."""
    return max(0.05, (frames[-1].timestamp - frames[0].timestamp) / target_s)


def start_replay(argv: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "hil.replay", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)


def check_received(received: list[can.Message], frames: list[can.Message], speed: float,
                   keeps_up: bool = True) -> None:
    """Every frame of the log, in order, same ids and data, and the recorded pace kept: never played
    much faster than recorded (the replay waits for each frame's time), and, where ``keeps_up``,
    not much slower either (it keeps up: not asked of an emulated guest, whose wall clock under a
    loaded host says nothing about the replay; seen there: 2.9 times the recorded span)."""
    assert len(received) == len(frames), f"received {len(received)} of the log's {len(frames)} frames"
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in received] == \
        [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in frames]
    recorded = (frames[-1].timestamp - frames[0].timestamp) / speed
    played = received[-1].timestamp - received[0].timestamp
    assert 0.6 * recorded < played, (played, recorded)
    if keeps_up:
        assert played < 1.6 * recorded + 0.3, (played, recorded)


def check_replay_onto_socketcan(run_dir: Path, bus: str = "vcan0") -> None:
    """Replay ``run_dir/can/BUS.log`` onto the kernel's ``bus``; a socket there receives it all, in order."""
    frames = read_candump(run_dir / "can" / f"{bus}.log")
    speed = speed_for(frames, max(TARGET_S, len(frames) / SOCKETCAN_MAX_RATE_HZ))
    with can.Bus(interface="socketcan", channel=bus, receive_own_messages=False) as listener:
        _hold_every_frame(listener, len(frames))
        proc = start_replay([str(run_dir), "--can", "socketcan", "--bus", bus, "--speed", f"{speed:.6f}",
                             "--quiet"])
        try:
            received = recv_n(listener, len(frames), timeout_s=120)
            _, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0, err.decode()
    check_received(received, frames, speed, keeps_up=False)


RECEIVE_BUFFER_BYTES_PER_FRAME = 2048  # a CAN frame's socket buffer (skb) is under 1 kB on x86-64 Linux


def _hold_every_frame(bus: can.BusABC, frames: int) -> None:
    """Make the kernel queue every frame of the replay for ``bus``'s socket: its default receive buffer
    (``net.core.rmem_default``, 208 kB) holds about 250 CAN frames, and the kernel drops what does not
    fit, which a slow reader (Python in an emulated guest) lets happen. SO_RCVBUFFORCE goes past
    ``rmem_max`` (root, as in the guest); without it SO_RCVBUF is capped there."""
    sock = bus.socket  # type: ignore[attr-defined]  # python-can's SocketcanBus
    size = frames * RECEIVE_BUFFER_BYTES_PER_FRAME
    try:
        sock.setsockopt(socket.SOL_SOCKET, 33, size)  # SO_RCVBUFFORCE (not in the socket module)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
