"""The userspace vcan medium as a real process, with stock python-can socketcand clients."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
import types
import uuid
from dataclasses import dataclass
from pathlib import Path

import can
import pytest
from can_helpers import recv_n

from firmware_py.process import FirmwareProcess
from hil.vcan_medium import READY_PREFIX, NonLoopbackHostError, VcanMedium, check_loopback_host
from protocols.busload import can_frame_bits
from runtime.canbus import (
    RAW_HOLD_OFF_S,
    BusConfig,
    BusConfigError,
    open_bus,
    quiet_socketcand_client_logs,
    vcan_available,
)
from runtime.clock import monotonic_ns

REPO = Path(__file__).resolve().parents[1]
WAIT_S = 10.0


@dataclass
class MediumProcess:
    proc: subprocess.Popen
    port: int
    files: Path  # holds stats.json, ready, medium.stderr

    stats_path = property(lambda self: self.files / "stats.json")
    ready_path = property(lambda self: self.files / "ready")
    stderr_path = property(lambda self: self.files / "medium.stderr")


def spawn_medium(tmp_path: Path, procs: list, *args: str) -> subprocess.Popen:
    stderr = open(tmp_path / "medium.stderr", "wb")  # noqa: SIM115 - the child owns it
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.vcan_medium", *args],
        cwd=REPO, stdout=subprocess.PIPE, stderr=stderr, stdin=subprocess.DEVNULL,
    )
    stderr.close()
    procs.append(proc)
    return proc


def read_line(proc: subprocess.Popen, timeout_s: float = WAIT_S) -> str:
    deadline, buf = time.monotonic() + timeout_s, b""
    while b"\n" not in buf:
        remaining = deadline - time.monotonic()
        assert remaining > 0, f"no line from pid {proc.pid} within {timeout_s} s: {buf!r}"
        if select.select([proc.stdout], [], [], remaining)[0]:
            chunk = os.read(proc.stdout.fileno(), 4096)
            assert chunk, f"pid {proc.pid} closed stdout (exit {proc.poll()}): {buf!r}"
            buf += chunk
    return buf.decode()


def stop_medium(medium: MediumProcess) -> int | None:
    if medium.proc.poll() is None:
        medium.proc.send_signal(signal.SIGTERM)
    try:
        return medium.proc.wait(WAIT_S)
    except subprocess.TimeoutExpired:
        return None  # started_processes kills it and fails the test


@pytest.fixture
def medium(tmp_path: Path, started_processes: list):
    stats, ready = tmp_path / "stats.json", tmp_path / "ready"
    proc = spawn_medium(tmp_path, started_processes, "--host", "127.0.0.1", "--port", "0",
                        "--stats-file", str(stats), "--ready-file", str(ready))
    match = re.fullmatch(rf"{READY_PREFIX} port=(\d+)\n", read_line(proc))
    assert match, "malformed READY line"
    m = MediumProcess(proc, int(match.group(1)), tmp_path)
    yield m
    assert stop_medium(m) == 0
    assert "Traceback" not in m.stderr_path.read_text()


@pytest.fixture
def open_client(medium: MediumProcess):
    quiet_socketcand_client_logs()
    buses: list[can.BusABC] = []

    def open_(channel: str = "vcan0") -> can.BusABC:
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=medium.port,
                      channel=channel, tcp_tune=True)
        buses.append(bus)
        return bus

    yield open_
    for bus in buses:
        bus.shutdown()


def msg(arbitration_id: int, data: bytes = b"", extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended)


def keys(messages: list[can.Message]) -> list[tuple[int, bool, bytes]]:
    return [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in messages]


class RawClient:
    """A bare TCP socket speaking socketcand, to send what stock clients never would."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
        self.buf = b""

    def send(self, text: str) -> None:
        self.sock.sendall(text.encode())

    def read(self) -> str:
        while b">" not in self.buf:
            chunk = self.sock.recv(4096)
            assert chunk, "medium closed the connection"
            self.buf += chunk
        message, _, self.buf = self.buf.partition(b">")
        return (message + b">").decode().strip()

    def handshake(self, channel: str = "vcan0") -> None:
        assert self.read() == "< hi >"
        for command in (f"< open {channel} >", "< rawmode >"):
            self.send(command)
            assert self.read() == "< ok >"


def test_frame_reaches_every_other_client_and_never_its_sender(open_client) -> None:
    a, b, c = open_client(), open_client(), open_client()
    sent = [msg(0x123, bytes(range(n))) for n in range(9)] + [
        msg(0x1ABC_DEF0, b"\x01\x02", True), msg(0x000, b"", True), msg(0x7FF, b"\xff" * 8)]
    for m in sent:
        a.send(m)
    for receiver in (b, c):
        got = recv_n(receiver, len(sent))
        assert keys(got) == keys(sent)
        assert all(g.dlc == len(g.data) and g.timestamp > 1e9 for g in got)
    # A's frames were written before anything sent later: if A had its own
    # frames back, they would come before B's marker.
    b.send(msg(0x42, b"mark"))
    assert keys(recv_n(a, 1)) == keys(recv_n(c, 1)) == keys([msg(0x42, b"mark")])


def test_burst_of_2000_arrives_whole_and_in_order(open_client) -> None:
    a, b, c = open_client(), open_client(), open_client()
    for i in range(2000):
        a.send(msg(0x100 + i % 8, i.to_bytes(2, "big") + bytes(i % 7)))
    for receiver in (b, c):
        got = recv_n(receiver, 2000)
        assert [int.from_bytes(m.data[:2], "big") for m in got] == list(range(2000))
        assert [m.arbitration_id for m in got] == [0x100 + i % 8 for i in range(2000)]


def test_channels_are_isolated(open_client) -> None:
    a, b = open_client("vcan0"), open_client("vcan0")
    x, y = open_client("vcan1"), open_client("vcan1")
    for round_ in (b"0", b"1"):
        # After round 0 both first frames have been forwarded, so a copy
        # delivered across channels would come before the round-1 frame.
        a.send(msg(0x10, b"a" + round_))
        x.send(msg(0x20, b"x" + round_))
        assert keys(recv_n(b, 1)) == keys([msg(0x10, b"a" + round_)])
        assert keys(recv_n(y, 1)) == keys([msg(0x20, b"x" + round_)])


def test_bad_clients_get_errors_and_nobody_else_notices(medium, open_client) -> None:
    a, b = open_client(), open_client()
    open_client().shutdown()  # a stock client that leaves
    raw = RawClient(medium.port)
    raw.handshake()
    for bad in ("< bogus >", "< send 12 9 >", "< send XYZ 1 00 >", "< send 123 2 01 >",
                "< send 800 0 >", "< send 1234 0 >", "< send 123 1 1ff >", "< open vcan1 >",
                "no bracket >", "< >", "x" * 600):
        raw.send(bad)
        assert raw.read().startswith("< error "), bad
    raw.send("< echo >")
    assert raw.read() == "< echo >"
    early = RawClient(medium.port)  # commands before open are errors too
    assert early.read() == "< hi >"
    early.send("< rawmode >")
    assert early.read().startswith("< error ")
    cut = RawClient(medium.port)  # a client that vanishes mid-command
    cut.send("< open vcan0 >< rawmode >< send 12")
    cut.sock.close()
    a.send(msg(0x123, b"\x0a\x1f"))
    for i in range(500):
        a.send(msg(0x124, i.to_bytes(2, "big") if i else b""))
    assert keys(recv_n(b, 501)) == keys([msg(0x123, b"\x0a\x1f"), msg(0x124)] + [
        msg(0x124, i.to_bytes(2, "big")) for i in range(1, 500)])
    assert re.fullmatch(r"< frame 123 \d+\.\d{6} 0A1F >", raw.read())
    assert re.fullmatch(r"< frame 124 \d+\.\d{6}  >", raw.read())
    raw.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    for byte in b"< send 1FFFFFFF 3 1 a ff >< send 7ff 0  >":  # one segment per byte
        raw.sock.sendall(bytes([byte]))
    for receiver in (a, b):
        assert keys(recv_n(receiver, 2)) == keys([msg(0x1FFF_FFFF, b"\x01\x0a\xff", True), msg(0x7FF)])
    for client in (raw, early):
        client.sock.close()
    assert medium.proc.poll() is None and medium.stderr_path.read_text() == ""


def test_sigterm_writes_stats(medium, open_client) -> None:
    assert medium.ready_path.read_text().strip() == str(medium.port)
    traffic = {"vcan0": [msg(0x100 + i, bytes([i]) * (i % 9)) for i in range(50)],
               "vcan2": [msg(0x1800_0000 + i, bytes(i), True) for i in range(7)]}
    for channel, frames in traffic.items():
        tx, rx = open_client(channel), open_client(channel)
        for m in frames:
            tx.send(m)
        assert len(recv_n(rx, len(frames))) == len(frames)  # the medium has them all
    assert stop_medium(medium) == 0
    stats = json.loads(medium.stats_path.read_text())
    assert set(stats) == set(traffic)
    for channel, frames in traffic.items():
        s = stats[channel]
        assert s["frames"] == len(frames)
        assert s["bits"] == sum(can_frame_bits(m.arbitration_id, bytes(m.data), m.is_extended_id)
                                for m in frames)
        assert s["duration_s"] > 0
        assert s["load_fraction"] == pytest.approx(s["bits"] / (1e6 * s["duration_s"]))


def test_refuses_non_loopback_hosts(tmp_path: Path, started_processes: list) -> None:
    for host in ("0.0.0.0", "::", "10.1.2.3", "192.0.2.1", "example.com", ""):
        with pytest.raises(NonLoopbackHostError, match="loopback"):
            check_loopback_host(host)
        with pytest.raises(ValueError):
            VcanMedium(host=host)
    assert [check_loopback_host(h) for h in ("127.0.0.1", "::1", "localhost")] == [
        "127.0.0.1", "::1", "127.0.0.1"]
    proc = spawn_medium(tmp_path, started_processes, "--host", "192.0.2.1", "--port", "0")
    assert proc.wait(WAIT_S) == 2
    assert "loopback" in (tmp_path / "medium.stderr").read_text()


def test_in_process_medium_in_a_thread() -> None:
    quiet_socketcand_client_logs()
    with VcanMedium() as medium:
        config = BusConfig("socketcand", "vcan3", host="127.0.0.1", port=medium.port)
        with open_bus(config) as a, open_bus(config) as b:
            for i in range(100):
                a.send(msg(0x7, bytes([i])))
            assert [m.data[0] for m in recv_n(b, 100)] == list(range(100))
            stats = medium.stats()["vcan3"]
            bits = sum(can_frame_bits(0x7, bytes([i])) for i in range(100))
            assert (stats.frames, stats.bits) == (100, bits)
        port = medium.port
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_in_process_medium_as_async_context() -> None:
    async def scenario() -> list[bytes]:
        async with VcanMedium() as medium:
            pairs = [await asyncio.open_connection("127.0.0.1", medium.port) for _ in range(2)]
            for reader, writer in pairs:
                assert await reader.readuntil(b">") == b"< hi >"
                for command in (b"< open vcan0 >", b"< rawmode >"):
                    writer.write(command)
                    assert await reader.readuntil(b">") == b"< ok >"
            pairs[0][1].write(b"< send 001 1 ff >< send 12345678 0  >")
            got = [await pairs[1][0].readuntil(b">") for _ in range(2)]
            assert medium.stats()["vcan0"].frames == 2
            for _, writer in pairs:
                writer.close()
            return got

    first, second = asyncio.run(scenario())
    assert re.fullmatch(rb"< frame 001 \d+\.\d{6} FF >", first)
    assert re.fullmatch(rb"< frame 12345678 \d+\.\d{6}  >", second)


def test_bus_config_kwargs_and_validation() -> None:
    cand = BusConfig("socketcand", "vcan0", host="127.0.0.1", port=29536)
    assert cand.to_kwargs() == {"interface": "socketcand", "channel": "vcan0", "host": "127.0.0.1",
                                "port": 29536, "tcp_tune": True, "receive_own_messages": False}
    assert BusConfig("socketcan", "can1", bitrate=500_000).to_kwargs() == {
        "interface": "socketcan", "channel": "can1", "receive_own_messages": False,
        "bitrate": 500_000}
    assert BusConfig.from_mapping({"interface": "virtual", "channel": "x y"}).channel == "x y"
    for bad in ({"interface": "udp_multicast", "channel": "vcan0"},
                {"interface": "socketcand", "channel": "vcan0", "host": "127.0.0.1"},
                {"interface": "socketcand", "channel": "vcan0", "host": "127.0.0.1", "port": 0},
                {"interface": "socketcan", "channel": "vcan0", "port": 1},
                {"interface": "socketcan", "channel": "a/b"},
                {"interface": "virtual", "channel": "v", "bitrate": 2_000_000},
                {"interface": "virtual", "channel": "v", "speed": 1},
                {"interface": "virtual"}):
        with pytest.raises(BusConfigError):
            BusConfig.from_mapping(bad)
    quiet_socketcand_client_logs()
    assert logging.getLogger("can.interfaces.socketcand").level == logging.ERROR


def test_open_virtual_bus_has_vcan_semantics() -> None:
    config = BusConfig("virtual", f"test-{uuid.uuid4()}")
    with open_bus(config) as a, open_bus(config) as b:
        a.send(msg(0x1, b"\x01"))
        assert keys([b.recv(WAIT_S)]) == keys([msg(0x1, b"\x01")])
        b.send(msg(0x2))
        assert keys([a.recv(WAIT_S)]) == keys([msg(0x2)])  # a's own frame did not come back


def test_vcan_available_is_false_without_raising() -> None:
    for name in ("lo", "../../etc", "", "a" * 16, "no-such-if0"):
        assert vcan_available(name) is False
    assert isinstance(vcan_available(), bool)


def test_a_client_can_join_a_busy_channel(open_client) -> None:
    """The rawmode ``< ok >`` reaches a new stock client alone even while frames flow."""
    import threading

    sender = open_client()
    stop = threading.Event()

    def flood() -> None:
        while not stop.is_set():
            sender.send(msg(0x110, bytes(8)))
            stop.wait(0.0005)

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        for _ in range(5):
            late = open_client()  # would fail with "Expected '< ok >'" if a frame shared the read
            assert recv_n(late, 3)
    finally:
        stop.set()
        thread.join(5)


def test_send_frames_delivers_whole_and_in_order_in_one_write_on_the_socketcand_socket(open_client,  # noqa: ANN001
                                                                                         monkeypatch) -> None:
    from runtime.canbus import send_frames

    def send_batch(bus: can.BusABC, batch: list[can.Message]) -> None:
        send_frames(bus, [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in batch])

    a, b = open_client(), open_client()
    # send_frames writes python-can's own socket: it must still be where send_frames looks for it.
    sock = getattr(a, "_SocketCanDaemonBus__socket", None)
    assert isinstance(sock, socket.socket) and getattr(a, "_SocketCanDaemonBus__tcp_tune", None) is True
    writes: list[bytes] = []

    class Counting:  # the real socket, its sendall counted
        def __getattr__(self, name: str) -> object:
            return getattr(sock, name)

        def sendall(self, data: bytes) -> None:
            writes.append(data)
            sock.sendall(data)

    monkeypatch.setattr(a, "_SocketCanDaemonBus__socket", Counting())
    for round_ in range(50):
        batch = [msg(0x110 + k % 2, bytes([round_, k])) for k in range(4)]
        send_batch(a, batch)
        assert keys(recv_n(b, 4)) == keys(batch)
    assert len(writes) == 50  # one write per batch
    assert writes[1] == b"< send 110 2 1 0 >< send 111 2 1 1 >< send 110 2 1 2 >< send 111 2 1 3 >"
    virtual = [can.Bus(interface="virtual", channel="batch"), can.Bus(interface="virtual", channel="batch")]
    try:
        send_batch(virtual[0], [msg(0x1, b"a"), msg(0x2, b"b")])  # not socketcand: frame by frame
        assert keys(recv_n(virtual[1], 2)) == keys([msg(0x1, b"a"), msg(0x2, b"b")])
    finally:
        for bus in virtual:
            bus.shutdown()


def test_a_new_clients_frames_wait_out_the_hold_off_and_a_settled_firmware_misses_none() -> None:
    """The medium holds a new raw-mode client's frames ``RAW_HOLD_OFF_S`` (so that python-can reads its
    ``< ok >`` alone); a firmware waits that out after opening its bus (``FirmwareProcess.settle_bus``)
    before it announces itself ready, so that SYNC(0) is not among the frames held."""
    quiet_socketcand_client_logs()
    with VcanMedium() as medium:
        config = BusConfig("socketcand", "vcan5", host="127.0.0.1", port=medium.port)
        with open_bus(config) as sender, open_bus(config) as fresh:
            opened = time.monotonic()
            sender.send(msg(0x80, bytes(8)))  # at once: held for the new client
            assert recv_n(fresh, 1) and time.monotonic() - opened >= 0.5 * RAW_HOLD_OFF_S
    # the firmware's wait: on the medium until its bus has been open RAW_HOLD_OFF_S, elsewhere none
    for interface, waits in (("socketcand", True), ("virtual", False)):
        args = types.SimpleNamespace(bus_config=lambda _k, i=interface: types.SimpleNamespace(interface=i))
        start = monotonic_ns()
        fw = types.SimpleNamespace(args=args, robot=0, _bus_opened_ns=start - 10_000_000)  # open 10 ms ago
        FirmwareProcess.settle_bus(fw)  # type: ignore[arg-type]
        waited_ns = monotonic_ns() - start
        if waits:
            assert waited_ns >= round(RAW_HOLD_OFF_S * 1e9) - 10_000_000
        else:
            assert waited_ns < round(RAW_HOLD_OFF_S * 1e9) - 10_000_000
