"""runtime.canbus's batch paths against python-can's own socketcand client, frame for frame.

``FrameReader`` takes a tick's frames in one read and ``send_frames`` writes a
batch in one ``sendall``; both stand in for python-can's per-frame ``recv`` and
``send`` on the rig's hot paths, so they must give and write exactly what the
stock client does: the same frames in the same order, whatever the reads'
boundaries, error messages included, and the same text on the wire.
"""

from __future__ import annotations

import random
import socket
import threading
import time
from collections.abc import Iterator

import can
import pytest
from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message

from runtime.canbus import FrameReader, quiet_socketcand_client_logs, send_frames, socketcand_send_text


class FakeDaemon:
    """A socketcand server of one connection that writes exactly the bytes a test gives it."""

    def __init__(self) -> None:
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._connections: list[socket.socket] = []
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        conn, _ = self._server.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.sendall(b"< hi >")
        for _ in range(2):  # < open vcan0 >, < rawmode >
            conn.recv(64)
            conn.sendall(b"< ok >")
        self._connections.append(conn)

    def client(self) -> can.BusABC:
        bus = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=self.port, tcp_tune=True)
        deadline = time.monotonic() + 5
        while not self._connections and time.monotonic() < deadline:
            time.sleep(0.001)
        assert self._connections, "the client did not finish the handshake"
        return bus

    def write(self, data: bytes) -> None:
        self._connections[0].sendall(data)

    def close(self) -> None:
        for conn in self._connections:
            conn.close()
        self._server.close()
        self._thread.join(5)


@pytest.fixture
def daemons() -> Iterator[list[FakeDaemon]]:
    quiet_socketcand_client_logs()
    made: list[FakeDaemon] = []
    yield made
    for daemon in made:
        daemon.close()


def random_frame(rng: random.Random) -> tuple[int, bytes, bool]:
    extended = rng.random() < 0.5
    arbitration_id = rng.randrange(0x2000_0000 if extended else 0x800)
    return arbitration_id, bytes(rng.randrange(256) for _ in range(rng.randrange(9))), extended


def frame_text(arbitration_id: int, data: bytes, extended: bool, stamp: float) -> str:
    """How socketcand (and hil.vcan_medium) writes a received frame."""
    ident = f"{arbitration_id:08X}" if extended else f"{arbitration_id:03X}"
    return f"< frame {ident} {stamp:.6f} {data.hex().upper()} >"


def read_all_by_recv(bus: can.BusABC, count: int) -> list[tuple[int, bytes, float]]:
    got: list[tuple[int, bytes, float]] = []
    while len(got) < count:
        msg = bus.recv(timeout=5)
        assert msg is not None, f"python-can's client gave {len(got)} of {count}"
        got.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))
    return got


def test_reader_gives_what_python_can_gives_whatever_the_read_boundaries(daemons: list[FakeDaemon]) -> None:
    """The same text, cut at random places, to a stock client and to a reader: the same frames, in order."""
    rng = random.Random(7)
    daemons.extend([FakeDaemon(), FakeDaemon()])
    stock, mine = daemons[0].client(), daemons[1].client()
    try:
        reader = FrameReader(mine)
        texts = [frame_text(*random_frame(rng), stamp=1_700_000_000 + k * 0.002) for k in range(400)]
        wire = "".join(texts).encode("ascii")
        daemons[0].write(wire)
        expected = read_all_by_recv(stock, len(texts))
        got: list[tuple[int, bytes, float]] = []
        at = 0
        while at < len(wire):
            cut = min(len(wire), at + rng.randrange(1, 300))
            daemons[1].write(wire[at:cut])
            at = cut
            got += reader.wait(0.2)  # at least what has arrived, or empty inside a message
        deadline = time.monotonic() + 5
        while len(got) < len(expected) and time.monotonic() < deadline:
            got += reader.wait(0.2)
        assert got == expected
        assert reader.drain() == [] and reader.wait(0.05) == []  # nothing left, nothing invented
    finally:
        stock.shutdown()
        mine.shutdown()


def test_reader_and_bus_recv_take_turns_on_one_bus(daemons: list[FakeDaemon]) -> None:
    """Frames python-can has buffered come first, and an unfinished message waits for its end."""
    daemons.append(FakeDaemon())
    bus = daemons[0].client()
    try:
        reader = FrameReader(bus)
        frames = [(0x100 + k, bytes([k]), False) for k in range(6)]
        texts = [frame_text(*f, stamp=10.0 + k) for k, f in enumerate(frames)]
        daemons[0].write("".join(texts[:4]).encode() + texts[4][:9].encode())
        first = bus.recv(timeout=5)  # python-can reads everything there, parses four, keeps the rest
        assert first is not None and first.arbitration_id == 0x100
        assert reader.wait(1.0) == [(0x101 + k, bytes([k + 1]), 11.0 + k) for k in range(3)]
        daemons[0].write(texts[4][9:].encode() + texts[5].encode())
        assert reader.wait(5.0) == [(0x104, b"\x04", 14.0), (0x105, b"\x05", 15.0)]
    finally:
        bus.shutdown()


def test_reader_hands_an_error_message_over_as_python_can_does(daemons: list[FakeDaemon]) -> None:
    daemons.extend([FakeDaemon(), FakeDaemon()])
    stock, mine = daemons[0].client(), daemons[1].client()
    try:
        wire = (frame_text(0x12, b"\x01\x02", False, 5.5) + "< error 1F 6.25 >"
                + frame_text(0x1ABCDEF, b"", True, 7.0)).encode()
        for daemon in daemons:
            daemon.write(wire)
        expected = read_all_by_recv(stock, 3)
        got: list[tuple[int, bytes, float]] = []
        deadline = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < deadline:
            got += FrameReader(mine).wait(0.2)
        assert got == expected
        assert got[1] == (0x1F, b"\x00", 6.25)  # python-can's reading of it: one zero byte
    finally:
        stock.shutdown()
        mine.shutdown()


def test_send_text_is_python_cans_own() -> None:
    rng = random.Random(3)
    for _ in range(2000):
        arbitration_id, data, extended = random_frame(rng)
        message = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended)
        assert socketcand_send_text(arbitration_id, data, extended) == convert_can_message_to_ascii_message(message)


def test_virtual_buses_fall_back_to_recv_and_send() -> None:
    a = can.Bus(interface="virtual", channel="frame-reader")
    b = can.Bus(interface="virtual", channel="frame-reader")
    try:
        reader = FrameReader(b)
        assert reader.drain() == [] and reader.wait(0.01) == []
        send_frames(a, [(0x1, b"a", False), (0x1ABCDEF, b"bc", True)])
        got = reader.wait(1.0)
        got += reader.wait(1.0) if len(got) < 2 else []
        assert [(arb, data) for arb, data, _ in got] == [(0x1, b"a"), (0x1ABCDEF, b"bc")]
    finally:
        a.shutdown()
        b.shutdown()
