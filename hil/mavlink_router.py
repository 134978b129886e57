"""The launcher's MAVLink router: many vehicle processes behind one ground-station port.

A ground station listening with ``udpin`` (pymavlink, MAVProxy, QGroundControl)
cannot address one of several vehicle processes that send to its port:
older pymavlink replies to the address it heard from last, pymavlink >= 2.4.18
(and so MAVProxy) sends every message to every address it ever heard from. A
command for robot 2 then reaches robot 3's process, or every process. This
router sits between them and follows the MAVLink routing rules
(mavlink.io, "Routing"):

- **vehicle side**: one UDP socket on ``127.0.0.1:vehicle_port`` to which every
  firmware's :class:`firmware_py.mavlink_port.UdpMavlinkPort` sends. The router
  learns ``system id -> vehicle address`` from the source system of each frame
  it receives there.
- **ground side**: one UDP socket on ``127.0.0.1:<ephemeral>`` that sends every
  vehicle frame to each ground endpoint (default ``127.0.0.1:14550``, where a
  ground station listens with ``udpin``) and receives the ground station's
  replies, which it hears from that socket only.
- **ground -> vehicles** by the frame's ``target_system``: 0, or no target field
  (HEARTBEAT, ...): to every known vehicle (broadcast); a known system: to that
  vehicle only; an unknown system: dropped and counted.
- **vehicle -> ground**: to every ground endpoint; a vehicle's frame goes to
  another vehicle only if it targets that vehicle's system (never back to the
  sender, never as a broadcast among vehicles).

Every datagram is framed and checked (CRC) with pymavlink's parser of the
``common`` dialect, MAVLink 1 and 2; the raw bytes of each frame are forwarded
as they came (one datagram per frame), never re-encoded, so signed frames keep
their signature and sequence numbers stay the sender's. Bytes that do not
frame (garbage, a CRC mismatch, a truncated frame at the end of a datagram)
are dropped and counted; a datagram never carries parser state into the next.
A frame whose message id the common dialect does not know cannot be checked
(its CRC seed is unknown: random bytes starting with 0xFE or 0xFD often look
like one), so it is dropped and counted unless ``forward_unknown_msgids=True``
(then: vehicle -> every ground endpoint, ground -> every vehicle, its target
field being unreadable).
**Recording** (``tlog_dir``, which the launcher sets to ``RUN_DIR/mavlink``):
every frame accepted from each side (routed or not) is appended to
a standard ``.tlog`` (what ground stations write: before each raw MAVLink
frame, the wall-clock time it arrived as 8 bytes big-endian, microseconds
since the Unix epoch; ``mavutil.mavlink_connection(path)`` reads it), one
file per direction: ``from_vehicles.tlog`` (what the vehicles sent) and
``from_ground.tlog`` (what ground stations sent). One ``write`` per
datagram, no user-space buffer: a launcher that is killed keeps what was
routed. Bytes that do not frame (garbage) are not recorded.
Only datagrams from 127.0.0.1 (vehicle side) and from the configured endpoints
(ground side) are accepted; both sockets are non-blocking and a send that the
kernel cannot queue is dropped and counted, so nothing here waits on a peer.

The router runs in one daemon thread (a selector over both sockets and a wake-up
pipe); :meth:`MavlinkRouter.stop` ends it at once. Manual use::

    python -m hil.mavlink_router --ground-port 14550
    # MAVLINK_ROUTER_READY vehicle_port=40123   (then point each firmware at it)

Exceptions: :class:`MavlinkRouterError` (lifecycle misuse: start twice, start
after stop); :class:`firmware_py.mavlink_port.MavlinkPortError` (a ``ValueError``)
for a non-loopback host or a port out of range.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import selectors
import signal
import socket
import struct
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from firmware_py.mavlink_port import (
    LOOPBACK,
    MAX_DATAGRAM_BYTES,
    MavlinkPortError,
    require_loopback_host,
    require_udp_port,
)
from runtime.clock import monotonic_ns, wall_clock_ns

__all__ = ["DEFAULT_GROUND_PORT", "TLOG_FROM_GROUND", "TLOG_FROM_VEHICLES", "MavlinkRouter", "MavlinkRouterError",
           "RouterStats", "main"]

log = logging.getLogger(__name__)

DEFAULT_GROUND_PORT = 14550
"""The usual ground-station UDP port (QGroundControl, MAVProxy ``udpin``)."""

TLOG_FROM_VEHICLES = "from_vehicles.tlog"
"""The tlog of every frame the vehicles sent (in ``tlog_dir``)."""
TLOG_FROM_GROUND = "from_ground.tlog"
"""The tlog of every frame the ground stations sent (in ``tlog_dir``)."""
_TLOG_STAMP = struct.Struct(">Q")  # microseconds since the Unix epoch, before each frame

_MARKER_V2 = 0xFD
_DRAIN_PER_WAKE = 256  # datagrams read from one socket before looking at the other (fairness)
Address = tuple[str, int]
Handler = Callable[[bytes, Address], None]


class MavlinkRouterError(RuntimeError):
    """The router was used out of order (started twice, started after stop)."""


@dataclass(frozen=True)
class RouterStats:
    """Counters of one :class:`MavlinkRouter` since it opened (a snapshot; all integers).

    Attributes
    ----------
    vehicle_datagrams, ground_datagrams:
        Datagrams accepted on the vehicle side and on the ground side.
    frames_from_vehicles, frames_from_ground:
        MAVLink frames accepted from them: CRC checked (message id in the common dialect), and the frames
        of unknown message ids when ``forward_unknown_msgids`` is set.
    unknown_msgid_dropped, unknown_msgid_forwarded:
        Frames whose message id the common dialect does not know (CRC unchecked), dropped, or forwarded
        with ``forward_unknown_msgids=True``.
    frames_to_ground, frames_to_vehicles:
        Frames sent (one datagram each, counted per destination).
    vehicle_to_vehicle:
        Of ``frames_to_vehicles``, frames a vehicle addressed to another vehicle.
    unknown_system_dropped:
        Frames targeted at a system no vehicle has spoken as, dropped.
    garbage_chunks, garbage_bytes:
        Runs of bytes that did not frame (bad prefix, CRC, length, truncated tail), dropped.
    foreign_dropped:
        Datagrams from a source other than 127.0.0.1 (vehicle side) or a ground endpoint (ground side).
    send_dropped:
        Sends the kernel refused (buffer full, ICMP refused), dropped.
    receive_errors:
        Errors the kernel reported on a receive, ignored.
    system_moves:
        Times a system id was heard from a new vehicle address (a restarted firmware) and re-learned.
    internal_errors:
        Datagrams whose handling raised unexpectedly (logged; the router keeps running).
    busy_ns:
        Time spent handling datagrams [ns, monotonic]; ``busy_ns / (vehicle_datagrams + ground_datagrams)``
        is the cost per datagram.
    """

    vehicle_datagrams: int = 0
    ground_datagrams: int = 0
    frames_from_vehicles: int = 0
    frames_from_ground: int = 0
    unknown_msgid_dropped: int = 0
    unknown_msgid_forwarded: int = 0
    frames_to_ground: int = 0
    frames_to_vehicles: int = 0
    vehicle_to_vehicle: int = 0
    unknown_system_dropped: int = 0
    garbage_chunks: int = 0
    garbage_bytes: int = 0
    foreign_dropped: int = 0
    send_dropped: int = 0
    receive_errors: int = 0
    system_moves: int = 0
    internal_errors: int = 0
    busy_ns: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (JSON-ready)."""
        return asdict(self)


_STAT_NAMES = tuple(f.name for f in fields(RouterStats))


class _Framer:
    """pymavlink's parser used one datagram at a time: frames out, garbage counted, no state carried over."""

    def __init__(self) -> None:
        self._mav = mavlink2.MAVLink(None)  # dialect chosen explicitly: never via MAVLINK_DIALECT / mavutil
        self._mav.robust_parsing = True     # bad bytes come back as MAVLink_bad_data instead of raising

    def frames(self, datagram: bytes) -> tuple[list[tuple[bytearray, object]], int, int]:
        """``(frames, garbage_chunks, garbage_bytes)`` of one datagram; ``frames`` holds ``(raw_bytes, message)``."""
        mav = self._mav
        out: list[tuple[bytearray, object]] = []
        chunks = garbage = 0
        try:
            msg = mav.parse_char(datagram)
            while msg is not None:
                if isinstance(msg, mavlink2.MAVLink_bad_data):
                    chunks += 1
                    garbage += len(msg.data)
                else:
                    out.append((msg.get_msgbuf(), msg))
                msg = mav.parse_char(b"")
        except mavlink2.MAVError:  # robust parsing should not raise; if it does, drop the rest
            chunks += 1
        leftover = mav.buf_len()
        if leftover > 0:  # a frame cut short by the end of the datagram: UDP will not bring the rest
            chunks += 1
            garbage += leftover
        self._reset()
        return out, chunks, garbage

    def _reset(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False


def _source_system(frame: bytearray) -> int:
    """The source system id from a frame's header (MAVLink 2: byte 5; MAVLink 1: byte 3)."""
    return frame[5] if frame[0] == _MARKER_V2 else frame[3]


def _target_system(msg: object) -> int | None:
    """The message's ``target_system`` field, or None if it has none (or its id is not in the dialect)."""
    return getattr(msg, "target_system", None)


class MavlinkRouter:
    """Routes MAVLink between vehicle processes and ground stations on 127.0.0.1 (see the module doc).

    Parameters
    ----------
    ground_port:
        The ground station's UDP port on ``host`` (default 14550); ignored if ``ground_endpoints`` is given.
    host:
        127.0.0.1 (the only host accepted): where both sockets bind and where the ground station listens.
    ground_endpoints:
        Every ``(host, port)`` a ground station listens on with ``udpin``; default ``[(host, ground_port)]``.
    vehicle_port:
        Port of the vehicle-side socket; 0 (default) picks an ephemeral one (see :attr:`vehicle_port`).
    forward_unknown_msgids:
        Forward frames whose message id is not in the common dialect (unverifiable) instead of dropping them.
    tlog_dir:
        Record every accepted frame of each direction in ``tlog_dir`` (``TLOG_FROM_VEHICLES``,
        ``TLOG_FROM_GROUND``; see the module docstring); created if missing, earlier files replaced.

    Raises
    ------
    firmware_py.mavlink_port.MavlinkPortError
        A host other than 127.0.0.1, a port out of range, or no ground endpoint.
    OSError
        A socket cannot be opened or bound (e.g. ``vehicle_port`` in use), or a tlog cannot be created.
    """

    def __init__(self, ground_port: int = DEFAULT_GROUND_PORT, host: str = LOOPBACK, *,
                 ground_endpoints: Iterable[Address] | None = None, vehicle_port: int = 0,
                 forward_unknown_msgids: bool = False, tlog_dir: Path | None = None) -> None:
        self._host = require_loopback_host(host, "host")
        if ground_endpoints is None:
            ground_endpoints = [(self._host, ground_port)]
        self._ground_endpoints: tuple[Address, ...] = tuple(
            (require_loopback_host(h, "ground endpoint host"), require_udp_port(p, "ground endpoint port"))
            for h, p in ground_endpoints)
        if not self._ground_endpoints:
            raise MavlinkPortError("at least one ground endpoint is needed")
        self._ground_set = frozenset(self._ground_endpoints)
        self._forward_unknown = bool(forward_unknown_msgids)
        require_udp_port(vehicle_port, "vehicle_port", allow_zero=True)

        self._vehicle_sock = self._bound_socket(vehicle_port)
        self._tlogs: dict[str, int] = {}
        try:
            self._ground_sock = self._bound_socket(0)
            if tlog_dir is not None:
                Path(tlog_dir).mkdir(parents=True, exist_ok=True)
                for name in (TLOG_FROM_VEHICLES, TLOG_FROM_GROUND):
                    self._tlogs[name] = os.open(Path(tlog_dir) / name,
                                                os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        except OSError:
            self._vehicle_sock.close()
            if hasattr(self, "_ground_sock"):
                self._ground_sock.close()
            for fd in self._tlogs.values():
                os.close(fd)
            raise
        self._vehicle_port: int = self._vehicle_sock.getsockname()[1]
        self._ground_local_port: int = self._ground_sock.getsockname()[1]
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)

        self._buffer = bytearray(MAX_DATAGRAM_BYTES)
        self._view = memoryview(self._buffer)
        self._vehicle_framer = _Framer()
        self._ground_framer = _Framer()
        self._systems: dict[int, Address] = {}
        self._vehicle_addresses: tuple[Address, ...] = ()  # distinct, in order of first appearance
        self._systems_lock = threading.Lock()
        self._stats = dict.fromkeys(_STAT_NAMES, 0)
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._closed = False

    def _bound_socket(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind((self._host, port))
        except OSError:
            sock.close()
            raise
        return sock

    # -- public API ------------------------------------------------------------------------------------

    @property
    def vehicle_port(self) -> int:
        """The vehicle-side UDP port on 127.0.0.1: every firmware's ``ground_port``."""
        return self._vehicle_port

    @property
    def ground_local_port(self) -> int:
        """The ground-side socket's own port on 127.0.0.1 (what the ground station hears from)."""
        return self._ground_local_port

    @property
    def ground_endpoints(self) -> tuple[Address, ...]:
        """Every ``(host, port)`` vehicle traffic is sent to."""
        return self._ground_endpoints

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return self._thread is not None and self._thread.is_alive()

    def known_systems(self) -> dict[int, Address]:
        """``{system_id: (host, port)}`` of every vehicle heard from, latest address of each."""
        with self._systems_lock:
            return dict(self._systems)

    def stats(self) -> RouterStats:
        """A snapshot of the counters (see :class:`RouterStats`)."""
        return RouterStats(**dict(self._stats))

    def start(self) -> MavlinkRouter:
        """Start the routing thread; returns self.

        Raises
        ------
        MavlinkRouterError
            Already started, or stopped (a router is not restarted: make a new one).
        """
        if self._closed:
            raise MavlinkRouterError("this MavlinkRouter was stopped; create a new one")
        if self._thread is not None:
            raise MavlinkRouterError("this MavlinkRouter is already running")
        self._thread = threading.Thread(target=self._run, name=f"mavlink-router:{self._vehicle_port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close both sockets (idempotent).

        Raises
        ------
        MavlinkRouterError
            The thread did not end within ``timeout_s`` (sockets are left open then).
        """
        if self._closed:
            return
        self._stopping.set()
        try:
            os.write(self._wake_w, b"x")
        except BlockingIOError:  # the pipe already holds a wake-up
            pass
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise MavlinkRouterError(f"the routing thread did not stop within {timeout_s} s")
        self._closed = True
        for sock in (self._vehicle_sock, self._ground_sock):
            sock.close()
        for fd in (self._wake_r, self._wake_w, *self._tlogs.values()):
            os.close(fd)

    def __enter__(self) -> MavlinkRouter:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        grounds = ", ".join(f"{h}:{p}" for h, p in self._ground_endpoints)
        return f"MavlinkRouter(vehicles -> 127.0.0.1:{self._vehicle_port}, ground -> {grounds})"

    # -- the routing thread ----------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._serve()
        except Exception:  # a broken selector or socket: say so, the launcher sees running == False
            log.exception("MAVLink router on 127.0.0.1:%s stopped", self._vehicle_port)

    def _serve(self) -> None:
        with selectors.DefaultSelector() as selector:
            selector.register(self._vehicle_sock, selectors.EVENT_READ, self._from_vehicle)
            selector.register(self._ground_sock, selectors.EVENT_READ, self._from_ground)
            selector.register(self._wake_r, selectors.EVENT_READ, None)
            while not self._stopping.is_set():
                for key, _ in selector.select():
                    if key.data is None:
                        self._stopping.set()
                        break
                    self._drain(key.fileobj, key.data)  # type: ignore[arg-type]

    def _drain(self, sock: socket.socket, handler: Handler) -> None:
        stats = self._stats
        for _ in range(_DRAIN_PER_WAKE):
            try:
                size, source = sock.recvfrom_into(self._buffer)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an error queued on the socket (e.g. ICMP for an earlier send): count, keep going
                stats["receive_errors"] += 1
                continue
            start_ns = monotonic_ns()
            try:
                handler(bytes(self._view[:size]), source)
            except Exception:  # never let one datagram end the router
                stats["internal_errors"] += 1
                log.exception("MAVLink router: datagram from %s:%s not handled", *source)
            stats["busy_ns"] += monotonic_ns() - start_ns

    def _send(self, sock: socket.socket, frame: bytearray, address: Address, counter: str) -> bool:
        try:
            sock.sendto(frame, address)
        except OSError:  # buffer full (EAGAIN/ENOBUFS) or ECONNREFUSED: drop, never wait
            self._stats["send_dropped"] += 1
            return False
        self._stats[counter] += 1
        return True

    def _learn(self, system_id: int, address: Address) -> None:
        if system_id == 0 or self._systems.get(system_id) == address:  # 0 is not a valid source system
            return
        with self._systems_lock:
            if system_id in self._systems:
                self._stats["system_moves"] += 1
            self._systems[system_id] = address
            self._vehicle_addresses = tuple(dict.fromkeys(self._systems.values()))

    def _admit_unknown(self) -> bool:
        """Count a frame with a message id outside the dialect; True if it is to be forwarded."""
        if self._forward_unknown:
            self._stats["unknown_msgid_forwarded"] += 1
            return True
        self._stats["unknown_msgid_dropped"] += 1
        return False

    def _record(self, tlog: str, frames: list[bytearray]) -> None:
        """Append the accepted frames of one datagram to a tlog, in one write."""
        fd = self._tlogs.get(tlog)
        if fd is None or not frames:
            return
        stamp = _TLOG_STAMP.pack(wall_clock_ns() // 1000)
        os.write(fd, b"".join(stamp + frame for frame in frames))

    def _from_vehicle(self, datagram: bytes, source: Address) -> None:
        stats = self._stats
        if source[0] != self._host:
            stats["foreign_dropped"] += 1
            return
        stats["vehicle_datagrams"] += 1
        frames, chunks, garbage = self._vehicle_framer.frames(datagram)
        stats["garbage_chunks"] += chunks
        stats["garbage_bytes"] += garbage
        ground_sock = self._ground_sock
        accepted = []
        for frame, msg in frames:
            if isinstance(msg, mavlink2.MAVLink_unknown) and not self._admit_unknown():
                continue
            accepted.append(frame)
            stats["frames_from_vehicles"] += 1
            self._learn(_source_system(frame), source)
            for endpoint in self._ground_endpoints:
                self._send(ground_sock, frame, endpoint, "frames_to_ground")
            target = _target_system(msg)
            if target:  # addressed to another vehicle? (vehicle-to-vehicle broadcast is not forwarded)
                address = self._systems.get(target)
                if address is not None and address != source and self._send(
                        self._vehicle_sock, frame, address, "frames_to_vehicles"):
                    stats["vehicle_to_vehicle"] += 1
        self._record(TLOG_FROM_VEHICLES, accepted)

    def _from_ground(self, datagram: bytes, source: Address) -> None:
        stats = self._stats
        if source not in self._ground_set:
            stats["foreign_dropped"] += 1
            return
        stats["ground_datagrams"] += 1
        frames, chunks, garbage = self._ground_framer.frames(datagram)
        stats["garbage_chunks"] += chunks
        stats["garbage_bytes"] += garbage
        vehicle_sock = self._vehicle_sock
        accepted = []
        for frame, msg in frames:
            if isinstance(msg, mavlink2.MAVLink_unknown) and not self._admit_unknown():
                continue
            accepted.append(frame)
            stats["frames_from_ground"] += 1
            target = _target_system(msg)
            if not target:  # no target field, or 0: broadcast to every vehicle
                for each in self._vehicle_addresses:
                    self._send(vehicle_sock, frame, each, "frames_to_vehicles")
                continue
            address = self._systems.get(target)
            if address is None:
                stats["unknown_system_dropped"] += 1
            else:
                self._send(vehicle_sock, frame, address, "frames_to_vehicles")
        self._record(TLOG_FROM_GROUND, accepted)


# -- command line ------------------------------------------------------------------------------------------


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m hil.mavlink_router",
        description="Route MAVLink between vehicle processes and ground stations on 127.0.0.1 "
                    "(by target system; broadcast what has no target).")
    parser.add_argument("--ground-port", type=int, action="append", metavar="PORT",
                        help=f"a ground station's udpin port on 127.0.0.1 (repeatable; default {DEFAULT_GROUND_PORT})")
    parser.add_argument("--vehicle-port", type=int, default=0, metavar="PORT",
                        help="the vehicle-side port firmware send to (default 0: ephemeral, printed)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run a router until SIGINT or SIGTERM; print ``MAVLINK_ROUTER_READY vehicle_port=<p>`` once routing.

    Exit status: 0 after a signal (the final stats are printed as ``MAVLINK_ROUTER_STATS {json}``),
    2 for a bad argument or a port that cannot be bound.
    """
    args = _parse_args(argv)
    ground_ports = args.ground_port or [DEFAULT_GROUND_PORT]
    try:
        router = MavlinkRouter(ground_endpoints=[(LOOPBACK, p) for p in ground_ports], vehicle_port=args.vehicle_port)
    except (ValueError, OSError) as exc:
        print(f"mavlink_router: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()

    def _on_signal(signum: int, frame: object) -> None:
        done.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with router:
            grounds = " ".join(f"{h}:{p}" for h, p in router.ground_endpoints)
            print(f"mavlink_router: vehicles -> 127.0.0.1:{router.vehicle_port}, ground -> {grounds}",
                  file=sys.stderr, flush=True)
            print(f"MAVLINK_ROUTER_READY vehicle_port={router.vehicle_port}", flush=True)
            while not done.wait(1.0):
                pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"MAVLINK_ROUTER_STATS {json.dumps(router.stats().as_dict())}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
