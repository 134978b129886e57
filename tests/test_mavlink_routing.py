"""MAVLink routing: three vehicles behind one ground-station port, through hil.mavlink_router.

The ground station is pymavlink's ``udpin`` (and MAVProxy, headless) on an ephemeral port, never 14550.
"Nobody else got it" is checked with a barrier: a broadcast sent after the message under test reaches
every vehicle after anything sent before it (one router thread, in-order loopback UDP), so once every
vehicle holds the barrier, whatever the message under test delivered has arrived too.
"""

from __future__ import annotations

import importlib.util
import os
import re
import selectors
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from firmware_py.mavlink_port import MavlinkPortError, UdpMavlinkPort
from hil.mavlink_router import MavlinkRouter

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
USER_1, USER_2 = mavlink2.MAV_CMD_USER_1, mavlink2.MAV_CMD_USER_2


def wait_until(predicate: Callable[[], object], what: str, timeout_s: float = 5.0) -> None:
    """Wait for a condition (polled every 2 ms), failing the test with ``what`` after ``timeout_s``."""
    deadline, tick = time.monotonic() + timeout_s, threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        tick.wait(0.002)


class FakeVehicle:
    """A MAVLink vehicle: UdpMavlinkPort + an encoder for ``system_id``; records what it receives."""

    def __init__(self, system_id: int, ground_port: int, n_params: int = 3, mavlink1: bool = False) -> None:
        self.system_id, self.mavlink1 = system_id, mavlink1
        self.port = UdpMavlinkPort(ground_port=ground_port)
        self.enc = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.params = [(f"V{system_id}_P{i}", float(10 * system_id + i)) for i in range(n_params)]
        self.received: list[tuple[bytes, object]] = []
        self.answered = 0  # received[:answered] have been served by answer()

    def send(self, msg: mavlink2.MAVLink_message) -> bytes:
        frame = bytes(msg.pack(self.enc, force_mavlink1=self.mavlink1))
        self.port.send(frame)
        return frame

    def heartbeat(self, custom_mode: int = 0) -> bytes:
        return self.send(self.enc.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_GENERIC,
                                                   0, custom_mode, mavlink2.MAV_STATE_STANDBY))

    def collect(self) -> list[tuple[bytes, object]]:
        for datagram in [] if self.port.closed else self.port.poll():
            for msg in self.parser.parse_buffer(datagram) or []:
                self.received.append((datagram, msg))
        return self.received

    def got(self, mtype: str, **fields: object) -> list[object]:
        return [m for _, m in self.collect() if m.get_type() == mtype
                and all(getattr(m, k) == v for k, v in fields.items())]

    def answer(self) -> None:
        """Serve what arrived: parameters (list and by index) and COMMAND_LONG (acknowledged)."""
        start, self.answered = self.answered, len(self.collect())
        for _, msg in self.received[start:self.answered]:
            if getattr(msg, "target_system", 0) not in (0, self.system_id):
                continue
            n = len(self.params)
            if msg.get_type() in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ"):
                wanted = range(n) if msg.get_type() == "PARAM_REQUEST_LIST" else [msg.param_index]
                for i in (i for i in wanted if 0 <= i < n):
                    self.send(self.enc.param_value_encode(self.params[i][0].encode(), self.params[i][1],
                                                          mavlink2.MAV_PARAM_TYPE_REAL32, n, i))
            elif msg.get_type() == "COMMAND_LONG":
                self.send(self.enc.command_ack_encode(msg.command, mavlink2.MAV_RESULT_ACCEPTED))


@pytest.fixture
def gcs(monkeypatch: pytest.MonkeyPatch):
    """A scripted ground station: pymavlink udpin on an ephemeral port, MAVLink 2, system 255."""
    monkeypatch.setenv("MAVLINK20", "1")  # mavutil switches versions through os.environ: keep it scoped
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="common", source_system=255)
    yield conn
    conn.close()


def gcs_port(conn) -> int:
    return conn.port.getsockname()[1]  # udpin bound to port 0: the kernel's pick


@pytest.fixture
def router(gcs):
    with MavlinkRouter(ground_port=gcs_port(gcs)) as r:
        yield r
    assert not r.running


@pytest.fixture
def vehicles(router: MavlinkRouter):
    fleet = [FakeVehicle(1, router.vehicle_port), FakeVehicle(2, router.vehicle_port, n_params=4),
             FakeVehicle(3, router.vehicle_port, mavlink1=True)]
    yield fleet
    for v in fleet:
        v.port.close()


def heard(conn, mtype: str, predicate: Callable[[object], bool], timeout_s: float = 5.0) -> object:
    """The first ``mtype`` message the GCS receives that satisfies ``predicate``."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(type=mtype, blocking=True, timeout=left)
        if msg is not None and predicate(msg):
            return msg
    pytest.fail(f"the GCS did not receive the expected {mtype} within {timeout_s} s")


def connect(gcs, fleet: list[FakeVehicle]) -> None:
    """Every vehicle says HEARTBEAT until the GCS has heard each; vehicle 3 speaks last."""
    for v in fleet:
        v.heartbeat(custom_mode=v.system_id)
        heard(gcs, "HEARTBEAT", lambda m, v=v: m.get_srcSystem() == v.system_id)


def barrier(gcs, fleet: list[FakeVehicle], marker: float) -> None:
    gcs.mav.command_long_send(0, 0, USER_2, 0, marker, 0, 0, 0, 0, 0, 0)
    for v in fleet:
        wait_until(lambda v=v: v.got("COMMAND_LONG", command=USER_2, param1=marker), f"barrier at {v.system_id}")


def test_gcs_sees_every_vehicle_and_the_router_learns_their_addresses(gcs, router, vehicles) -> None:
    connect(gcs, vehicles)
    assert router.known_systems() == {v.system_id: ("127.0.0.1", v.port.local_port) for v in vehicles}
    # the router counts a frame sent once sendto returns, which may be after the GCS already has it
    wait_until(lambda: router.stats().frames_to_ground >= 3, "the router's count of the third frame sent")
    stats = router.stats()
    assert stats.frames_from_vehicles == stats.frames_to_ground == 3 and stats.garbage_chunks == 0


def test_command_reaches_only_its_target_even_when_another_vehicle_spoke_last(gcs, router, vehicles) -> None:
    connect(gcs, vehicles)  # vehicle 3 was the last the GCS heard from: plain udpin's reply address
    gcs.mav.command_long_send(2, 1, USER_1, 0, 42.0, 0, 0, 0, 0, 0, 0)
    barrier(gcs, vehicles, 1.0)
    assert [len(v.got("COMMAND_LONG", command=USER_1)) for v in vehicles] == [0, 1, 0]


def test_broadcast_and_untargeted_messages_reach_every_vehicle(gcs, router, vehicles) -> None:
    connect(gcs, vehicles)
    gcs.mav.command_long_send(0, 0, USER_1, 0, 7.0, 0, 0, 0, 0, 0, 0)
    gcs.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # no target field
    for v in vehicles:
        wait_until(lambda v=v: v.got("COMMAND_LONG", command=USER_1) and v.got("HEARTBEAT"), f"broadcast at {v}")


def test_param_request_list_to_system_1_reaches_only_system_1(gcs, router, vehicles) -> None:
    connect(gcs, vehicles)
    gcs.mav.param_request_list_send(1, 0)
    wait_until(lambda: vehicles[0].got("PARAM_REQUEST_LIST"), "PARAM_REQUEST_LIST at vehicle 1")
    vehicles[0].answer()
    values = [heard(gcs, "PARAM_VALUE", lambda m: m.get_srcSystem() == 1) for _ in vehicles[0].params]
    assert [m.param_id for m in values] == [name for name, _ in vehicles[0].params]
    gcs.mav.command_long_send(9, 1, USER_1, 0, 0, 0, 0, 0, 0, 0, 0)  # nobody is system 9
    barrier(gcs, vehicles, 2.0)
    assert [len(v.got("PARAM_REQUEST_LIST")) for v in vehicles] == [1, 0, 0]
    assert not any(v.got("COMMAND_LONG", command=USER_1) for v in vehicles)
    assert router.stats().unknown_system_dropped == 1


def test_garbage_is_dropped_and_counted_and_good_frames_around_it_pass(gcs, router, vehicles) -> None:
    connect(gcs, vehicles)
    enc = vehicles[0].enc
    good = bytes(enc.heartbeat_encode(10, 0, 0, 99, 0).pack(enc))
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    for datagram in (b"not mavlink at all", b"\x00\x01junk" + good + good[:5], bad_crc):  # 18; 6+5; 21 bytes
        vehicles[0].port.send(datagram)
    heard(gcs, "HEARTBEAT", lambda m: m.custom_mode == 99)
    gcs.write(b"\xfe\x09garbage from the ground")  # looks like a v1 frame of unknown id 98 (17 bytes), then 8
    barrier(gcs, vehicles, 3.0)
    stats = router.stats()
    assert (stats.garbage_chunks, stats.garbage_bytes) == (5, 18 + 11 + 21 + 8)
    assert stats.unknown_msgid_dropped == 1 and not any(v.got("UNKNOWN_98") for v in vehicles)
    assert stats.internal_errors == 0 and router.known_systems().keys() == {1, 2, 3}


def test_signed_frames_pass_through_byte_identical(gcs, router, vehicles) -> None:
    connect(gcs, vehicles)
    signer = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(range(32)), True
    signer.signing.timestamp, signer.signing.link_id = 1_000_000, 1
    command = bytes(signer.command_long_encode(2, 1, USER_1, 0, 5.0, 0, 0, 0, 0, 0, 0).pack(signer))
    assert command[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    gcs.write(command)
    wait_until(lambda: vehicles[1].got("COMMAND_LONG", command=USER_1), "the signed command at vehicle 2")
    assert [raw for raw, m in vehicles[1].received if m.get_type() == "COMMAND_LONG"] == [command]
    vehicles[1].enc.signing.secret_key, vehicles[1].enc.signing.sign_outgoing = bytes(range(32)), True
    sent = vehicles[1].heartbeat(custom_mode=77)
    got = heard(gcs, "HEARTBEAT", lambda m: m.custom_mode == 77)
    assert bytes(got.get_msgbuf()) == sent and len(sent) == 10 + 9 + 2 + 13  # header, payload, CRC, signature


def test_plain_udpin_misroutes_without_the_router(gcs) -> None:
    """The failure mode the router exists for: vehicles sending straight to one udpin port."""
    fleet = [FakeVehicle(k, gcs_port(gcs)) for k in (1, 2, 3)]
    try:
        connect(gcs, fleet)
        gcs.mav.command_long_send(2, 1, USER_1, 0, 0, 0, 0, 0, 0, 0, 0)
        # pymavlink >= 2.4.18 sends to every client it heard; older releases to the last one (vehicle 3)
        wait_until(lambda: fleet[2].got("COMMAND_LONG"), "the command for system 2 at vehicle 3")
    finally:
        for v in fleet:
            v.port.close()


def test_port_refuses_other_hosts_and_never_blocks() -> None:
    for host in ("10.0.0.1", "0.0.0.0", "255.255.255.255", "224.0.0.1", "example.org"):
        with pytest.raises(MavlinkPortError, match="127.0.0.1"):
            UdpMavlinkPort(ground_host=host)
    with UdpMavlinkPort(ground_port=9) as port:  # nobody listens there: sends never raise or block
        assert all(port.send(b"x") in (True, False) for _ in range(100))
        assert port.poll() == []
    with pytest.raises(MavlinkPortError):
        port.send(b"x")


def test_cli_prints_ready_routes_and_stops_on_sigterm(gcs) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "hil.mavlink_router", "--ground-port", str(gcs_port(gcs))],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        match = re.fullmatch(r"MAVLINK_ROUTER_READY vehicle_port=(\d+)\n", proc.stdout.readline())
        assert match, proc.stderr.read()
        vehicle = FakeVehicle(4, int(match.group(1)))
        vehicle.heartbeat(custom_mode=4)
        heard(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 4)
        vehicle.port.close()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0 and '"frames_to_ground": 1' in out


# -- MAVProxy as a real client ---------------------------------------------------------------------------

def serve(fleet: list[FakeVehicle], stop: threading.Event, period_s: float = 0.1) -> None:
    """Heartbeats every ``period_s`` on absolute deadlines; answers requests as they arrive."""
    with selectors.DefaultSelector() as selector:
        for v in fleet:
            selector.register(v.port, selectors.EVENT_READ, v)
        next_beat = time.monotonic()
        while not stop.is_set():
            if time.monotonic() >= next_beat:
                for v in fleet:
                    v.heartbeat()
                next_beat += period_s
            for key, _ in selector.select(timeout=max(0.0, min(next_beat - time.monotonic(), 0.05))):
                key.data.answer()


@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed")
def test_mavproxy_headless_sees_every_vehicle_and_commands_reach_the_right_one(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # an ephemeral port for MAVProxy's udpin
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    log_path = tmp_path / "mavproxy.log"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MAVLINK20", "MAVLINK_DIALECT")}
    env.update(HOME=str(tmp_path), PYTHONUNBUFFERED="1")
    command = [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}", "--no-state",
               "--default-modules=param,cmdlong", "--cmd=set param_ftp false", "--source-system=255"]
    with MavlinkRouter(ground_port=port) as router, open(log_path, "w") as log:
        fleet = [FakeVehicle(k, router.vehicle_port, n_params=3 + k) for k in (1, 2, 3)]  # 4, 5, 6 parameters
        proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
                                cwd=tmp_path, env=env, text=True)
        stop = threading.Event()
        server = threading.Thread(target=serve, args=(fleet, stop), daemon=True)
        server.start()
        try:
            def expect(pattern: str, timeout_s: float = 30.0) -> None:
                wait_until(lambda: re.search(pattern, log_path.read_text()) or proc.poll() is not None,
                           f"MAVProxy to print {pattern!r}", timeout_s)
                assert re.search(pattern, log_path.read_text()), log_path.read_text()

            for k in (1, 2, 3):
                expect(rf"Detected vehicle {k}:1 on link 0")
            steps = [(f"vehicle {k}", rf"Set vehicle {k} ", rf"Received {3 + k} parameters") for k in (1, 2, 3)]
            for line, *patterns in [*steps, (f"long {USER_1} 8", r"Got COMMAND_ACK: USER_1: ACCEPTED")]:
                proc.stdin.write(line + "\n")  # MAVProxy fetches its target's parameters; long goes to vehicle 3
                proc.stdin.flush()
                for pattern in patterns:
                    expect(pattern)
        finally:
            stop.set()
            server.join(10)
            proc.stdin.close()  # end of input: MAVProxy shuts down by itself
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
                pytest.fail("MAVProxy did not exit at the end of its input; killed by pid")
            for v in fleet:
                v.port.close()
    assert proc.poll() is not None, f"MAVProxy (pid {proc.pid}) is still running"
    for v in fleet:  # no vehicle ever got a message targeted at another system
        targets = {getattr(m, "target_system", 0) for _, m in v.received}
        assert targets <= {0, v.system_id}, (v.system_id, targets)
        assert any(m.get_type() == "PARAM_REQUEST_LIST" for _, m in v.received)
    assert [len(v.got("COMMAND_LONG", command=USER_1)) for v in fleet] == [0, 0, 1]
    assert router.stats().internal_errors == 0


def _tlog_messages(path: Path) -> list[tuple[float, bytes, object]]:
    """(timestamp [s], raw frame, message) of every packet of a tlog, read with mavutil (the reference)."""
    log = mavutil.mavlink_connection(str(path), dialect="common")
    try:
        found = []
        while (msg := log.recv_match()) is not None:
            found.append((msg._timestamp, bytes(msg.get_msgbuf()), msg))
        return found
    finally:
        log.close()


def test_router_records_every_accepted_frame_of_each_direction_as_a_tlog(gcs, tmp_path: Path) -> None:
    from hil.mavlink_router import TLOG_FROM_GROUND, TLOG_FROM_VEHICLES

    start_s = time.time()
    with MavlinkRouter(ground_port=gcs_port(gcs), tlog_dir=tmp_path / "mavlink") as router:
        fleet = [FakeVehicle(1, router.vehicle_port), FakeVehicle(2, router.vehicle_port, mavlink1=True)]
        try:
            connect(gcs, fleet)
            sent = [fleet[0].heartbeat(custom_mode=5), fleet[1].heartbeat(custom_mode=6)]
            fleet[0].port.send(b"not mavlink at all")  # garbage: dropped, not recorded
            heard(gcs, "HEARTBEAT", lambda m: m.custom_mode == 6)
            gcs.mav.command_long_send(2, 1, USER_1, 0, 42.0, 0, 0, 0, 0, 0, 0)
            barrier(gcs, fleet, 1.0)
        finally:
            for v in fleet:
                v.port.close()
        stats = router.stats()
    end_s = time.time()
    out = _tlog_messages(tmp_path / "mavlink" / TLOG_FROM_VEHICLES)
    into = _tlog_messages(tmp_path / "mavlink" / TLOG_FROM_GROUND)
    assert len(out) == stats.frames_from_vehicles == 4 and len(into) == stats.frames_from_ground == 2
    assert [raw for _, raw, _ in out[2:]] == sent  # byte for byte, MAVLink 1 included
    assert [m.get_srcSystem() for _, _, m in out] == [1, 2, 1, 2]
    assert [(m.get_type(), m.target_system) for _, _, m in into] == [("COMMAND_LONG", 2), ("COMMAND_LONG", 0)]
    stamps = [t for t, _, _ in out + into]
    assert all(start_s - 1e-3 <= t <= end_s + 1e-3 for t in stamps)
    assert [t for t, _, _ in out] == sorted(t for t, _, _ in out)
