"""candump logs of every bus, written by the vcan medium (--log-dir) and read back with the DBC."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

import can
import pytest
from can_helpers import recv_n

from hil.canlog import KernelBusRecorder, decode_log, read_candump
from hil.vcan_medium import READY_PREFIX, VcanMedium
from protocols.busload import can_frame_bits
from protocols.can_codec import (
    DriverFault,
    DriverState,
    DriverStatus,
    RobotCanCodec,
    Sync,
    VoltageCommand,
    Wheel,
    WheelFeedback,
)
from runtime.canbus import quiet_socketcand_client_logs

REPO = Path(__file__).resolve().parents[1]
WAIT_S = 10.0
CODEC = RobotCanCodec.load_file()


@pytest.fixture
def medium_process(tmp_path: Path):
    """``python -m hil.vcan_medium --log-dir tmp/can``; the test fails if it is left alive."""
    stderr = open(tmp_path / "medium.stderr", "wb")  # noqa: SIM115 - the child owns it
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.vcan_medium", "--port", "0", "--log-dir", str(tmp_path / "can")],
        cwd=REPO, stdout=subprocess.PIPE, stderr=stderr, stdin=subprocess.DEVNULL)
    stderr.close()
    try:
        yield proc
    finally:
        alive = proc.poll() is None
        if alive:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(WAIT_S)
        assert proc.stdout is not None
        proc.stdout.close()
        if alive:
            pytest.fail(f"the vcan medium (pid {proc.pid}) was left running; killed")


def ready_port(proc: subprocess.Popen) -> int:
    deadline, line = time.monotonic() + WAIT_S, b""
    assert proc.stdout is not None
    while not line.endswith(b"\n"):
        remaining = deadline - time.monotonic()
        assert remaining > 0 and select.select([proc.stdout], [], [], remaining)[0], f"no READY line: {line!r}"
        chunk = os.read(proc.stdout.fileno(), 4096)
        assert chunk, f"the medium exited ({proc.poll()}) before READY"
        line += chunk
    match = re.fullmatch(rf"{READY_PREFIX} port=(\d+)\n", line.decode())
    assert match, line
    return int(match.group(1))


def frame(message) -> can.Message:  # noqa: ANN001 - any typed robot bus message
    arbitration_id, data = CODEC.encode(message)
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def plant_frames(tick: int) -> list[can.Message]:
    return [frame(WheelFeedback(Wheel.RIGHT, 1000 * tick, 0.25, tick % 256)),
            frame(WheelFeedback(Wheel.LEFT, -1000 * tick, -0.5, tick % 256)),
            frame(DriverStatus(Wheel.RIGHT, DriverState.RUNNING, DriverFault(0), 24.0, 0, tick % 256)),
            frame(Sync(tick, 2000 * tick))]


def key(message: can.Message) -> tuple[int, bool, bytes]:
    return message.arbitration_id, message.is_extended_id, bytes(message.data)


def test_medium_logs_every_bus_and_the_logs_decode_with_the_dbc(medium_process, tmp_path: Path) -> None:
    port = ready_port(medium_process)
    quiet_socketcand_client_logs()
    ticks = {"vcan0": 60, "vcan1": 35}
    buses = {channel: [can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel=channel,
                               tcp_tune=True) for _ in range(2)] for channel in ticks}
    sent: dict[str, tuple[list[can.Message], list[can.Message]]] = {}
    received: dict[str, tuple[list[can.Message], list[can.Message]]] = {}
    try:
        for channel, n in ticks.items():
            plant, firmware = buses[channel]
            sent[channel] = ([], [])
            for tick in range(n):  # the two ends send interleaved, as in a run
                for message in plant_frames(tick):
                    plant.send(message)
                    sent[channel][0].append(message)
                command = frame(VoltageCommand(0.001 * tick, -0.002 * tick, tick % 256, tick > 0))
                firmware.send(command)
                sent[channel][1].append(command)
        for channel, (plant, firmware) in buses.items():  # the medium has forwarded everything
            received[channel] = (recv_n(firmware, len(sent[channel][0])), recv_n(plant, len(sent[channel][1])))
            assert [key(m) for m in received[channel][0]] == [key(m) for m in sent[channel][0]]
            assert [key(m) for m in received[channel][1]] == [key(m) for m in sent[channel][1]]
    finally:
        for pair in buses.values():
            for bus in pair:
                bus.shutdown()
    medium_process.send_signal(signal.SIGTERM)
    assert medium_process.wait(WAIT_S) == 0
    assert (tmp_path / "medium.stderr").read_text() == ""
    logs = tmp_path / "can"
    assert sorted(p.name for p in logs.iterdir()) == ["vcan0.log", "vcan1.log"]
    for channel, n in ticks.items():
        path = logs / f"{channel}.log"
        text = path.read_text(encoding="ascii")
        assert text.endswith(" R\n") and text.count("\n") == 5 * n  # flushed whole on SIGTERM
        logged = read_candump(path)
        assert {m.channel for m in logged} == {channel}  # channels separated
        plant_set = {key(m) for m in sent[channel][0]}
        # Each end's frames appear in the order sent, and with the very stamp the receiver got.
        from_plant = [m for m in logged if key(m) in plant_set]
        from_firmware = [m for m in logged if key(m) not in plant_set]
        for got, heard in ((from_plant, received[channel][0]), (from_firmware, received[channel][1])):
            assert [key(m) for m in got] == [key(m) for m in heard]
            assert [round(m.timestamp * 1e6) for m in got] == [round(m.timestamp * 1e6) for m in heard]
        stamps = [m.timestamp for m in logged]
        assert stamps == sorted(stamps) and abs(stamps[-1] - time.time()) < 600
        counts, undecodable = decode_log(path, CODEC)
        assert undecodable == 0
        assert counts == Counter({"WheelFeedbackRight": n, "WheelFeedbackLeft": n, "DriverStatusRight": n,
                                  "Sync": n, "MotorVoltageCmd": n})


def wait_for(condition, what: str) -> None:  # noqa: ANN001
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_lone_senders_bcm_sends_and_bad_frames_are_logged_too(tmp_path: Path) -> None:
    quiet_socketcand_client_logs()
    log_dir = tmp_path / "run" / "can"  # created by the medium
    good = frame(Sync(7, 14_000))
    bad_crc = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    unknown = can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False)
    extended = can.Message(arbitration_id=0x80, data=good.data, is_extended_id=True)
    with VcanMedium(log_dir=log_dir) as medium:
        assert medium.log_dir == str(log_dir)
        config = {"interface": "socketcand", "host": "127.0.0.1", "port": medium.port, "tcp_tune": True}
        with can.Bus(channel="vcan5", **config) as lone, can.Bus(channel="quiet", **config):
            for message in (good, bad_crc, unknown, extended):
                lone.send(message)  # nobody else on vcan5: still on the bus, so still logged
            raw = socket.create_connection(("127.0.0.1", medium.port), timeout=WAIT_S)
            with raw:  # a send outside raw mode takes the medium's other path
                raw.sendall(b"< open vcan6 >< send 080 8 %s >" % " ".join(f"{b:x}" for b in good.data).encode())
                wait_for(lambda: medium.stats().get("vcan6") is not None
                         and medium.stats()["vcan6"].frames == 1, "the bcm-mode send")
            wait_for(lambda: medium.stats()["vcan5"].frames == 4, "vcan5's frames")
    assert sorted(p.name for p in log_dir.iterdir()) == ["quiet.log", "vcan5.log", "vcan6.log"]
    assert read_candump(log_dir / "quiet.log") == []  # a bus with no traffic has an empty log
    logged = read_candump(log_dir / "vcan5.log")
    assert [key(m) for m in logged] == [key(m) for m in (good, bad_crc, unknown, extended)]
    assert decode_log(log_dir / "vcan5.log", CODEC) == (Counter({"Sync": 1}), 3)
    assert [key(m) for m in read_candump(log_dir / "vcan6.log")] == [key(good)]
    assert decode_log(log_dir / "vcan6.log", CODEC).counts == Counter({"Sync": 1})


def test_without_log_dir_nothing_is_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    with VcanMedium() as medium:
        assert medium.log_dir is None
        with can.Bus(interface="socketcand", host="127.0.0.1", port=medium.port, channel="vcan0",
                     tcp_tune=True) as bus:
            bus.send(frame(Sync(1, 2)))
            wait_for(lambda: medium.stats()["vcan0"].frames == 1, "the frame")
    assert list(tmp_path.iterdir()) == []


def test_kernel_bus_recorder_logs_and_meters_each_bus(tmp_path: Path) -> None:
    run = uuid.uuid4().hex[:8]
    channels = [f"rec{run}-{k}" for k in range(2)]  # python-can's virtual interface stands in for socketcan
    sent = {ch: [m for tick in range(10 + 5 * k) for m in plant_frames(tick)] for k, ch in enumerate(channels)}
    with KernelBusRecorder(channels, tmp_path / "can", interface="virtual") as recorder:
        for channel, frames in sent.items():
            with can.Bus(interface="virtual", channel=channel) as bus:
                for message in frames:
                    bus.send(message)
        wait_for(lambda: {ch: s["frames"] for ch, s in recorder.stats().items()} == {
            ch: len(frames) for ch, frames in sent.items()}, "the recorder to hear every frame")
    stats = json.loads((tmp_path / "can" / "bus_stats.json").read_text())
    for channel, frames in sent.items():
        path = tmp_path / "can" / f"{channel}.log"
        logged = read_candump(path)
        assert [key(m) for m in logged] == [key(m) for m in frames] and {m.channel for m in logged} == {channel}
        assert decode_log(path, CODEC).undecodable == 0
        assert stats[channel]["frames"] == len(frames)
        assert stats[channel]["bits"] == sum(can_frame_bits(m.arbitration_id, bytes(m.data)) for m in frames)


def test_the_mediums_log_lines_are_python_cans_writers_byte_for_byte(tmp_path: Path) -> None:
    """The medium formats candump lines itself, in batches; python-can's CanutilsLogWriter, given the
    same frames and time stamps, writes the same bytes (the wall clock going back included)."""
    from can.io.canutils import CanutilsLogWriter

    from hil.vcan_medium import _CanLog

    quiet_socketcand_client_logs()
    frames = [can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False),
              can.Message(arbitration_id=0x001, data=b"", is_extended_id=False),
              can.Message(arbitration_id=0x1FFF_FFFF, data=b"\xab\x0c", is_extended_id=True),
              can.Message(arbitration_id=0x0, data=b"\x00", is_extended_id=True)]
    with VcanMedium(log_dir=tmp_path / "can") as medium:
        kwargs = {"interface": "socketcand", "host": "127.0.0.1", "port": medium.port, "channel": "vcan3",
                  "tcp_tune": True}
        a, b = can.Bus(**kwargs), can.Bus(**kwargs)
        try:
            from runtime.canbus import send_frames

            for _ in range(3):  # one segment: one batch of the hot path
                send_frames(a, [(f.arbitration_id, bytes(f.data), f.is_extended_id) for f in frames])
                recv_n(b, len(frames))
            a.send(frames[0])  # and a single frame
            recv_n(b, 1)
        finally:
            a.shutdown()
            b.shutdown()
    written = (tmp_path / "can" / "vcan3.log").read_bytes()
    logged = read_candump(tmp_path / "can" / "vcan3.log")
    assert len(logged) == 13
    expected = tmp_path / "expected.log"
    writer = CanutilsLogWriter(expected, channel="vcan3")
    for message in logged:
        writer.on_message_received(can.Message(timestamp=message.timestamp, arbitration_id=message.arbitration_id,
                                               is_extended_id=message.is_extended_id, data=message.data,
                                               channel="vcan3", is_rx=True))
    writer.stop()
    assert written == expected.read_bytes()
    # stamps that go back (the wall clock stepped): both keep the last one
    ours, theirs = tmp_path / "ours.log", tmp_path / "theirs.log"
    log = _CanLog(str(ours), "vcan0")
    writer = CanutilsLogWriter(theirs, channel="vcan0")
    for stamp_us in (1_766_230_000_123_456, 1_766_230_000_000_001, 1_766_230_000_999_999):
        log.write(None, [b"123#0A0B", b"1FFFFFFF#"], stamp_us)  # type: ignore[arg-type]
        for arb, data, ext in ((0x123, b"\x0a\x0b", False), (0x1FFF_FFFF, b"", True)):
            writer.on_message_received(can.Message(timestamp=stamp_us / 1e6, arbitration_id=arb, data=data,
                                                   is_extended_id=ext, channel="vcan0", is_rx=True))
    log.close()
    writer.stop()
    assert ours.read_bytes() == theirs.read_bytes()
