"""Userspace virtual CAN medium: a socketcand-protocol server with vcan semantics.

Where the kernel has no SocketCAN/vcan, the plant and every firmware open
their buses with python-can's stock ``socketcand`` interface against this
server. One process serves any number of channels (whatever name a client
opens: ``vcan0``, ``vcan1``, ...) on a loopback TCP port.

Protocol (the subset of linux-can/socketcand that python-can speaks)::

    server  < hi >                        on connect
    client  < open vcan0 >      server  < ok >
    client  < rawmode >         server  < ok >
    client  < send 123 2 a 1f >           ID in hex (3 digits standard, 8
                                          extended), DLC 0..8, bytes in hex
    server  < frame 123 1712345678.123456 0A1F >   to every other raw-mode
                                          client on the channel

Also ``< echo >`` (echoed back) and ``< bcmmode >`` (stop receiving frames).
Nothing but ``< hi >`` and the replies is sent before the client is in raw
mode, because python-can's handshake reads each as a separate message.
Unknown or malformed commands get ``< error REASON >`` on that connection
only. Note that python-can's client cannot parse such an error (it reads
``< error ... >`` as a bus error frame and raises); stock clients never send
malformed commands.

Semantics are vcan's: every frame goes to every other raw-mode client on the
channel, in the order the medium received it, never back to its sender, and
nothing is dropped. Each connection's output is buffered without bound
(asyncio's transport buffer); senders are never paused, because a paused
single-threaded sender that is itself not reading would deadlock a rig that
vcan would have kept running. Frames carry the wall-clock time
(``time.time``) at which the medium received them, as socketcand does. Like
vcan, the medium does not pace frames at the bit rate: the load figures say
what the traffic would occupy on a real bus (above 1.0 it would not fit);
they do not throttle it.

Run as a process::

    python -m hil.vcan_medium --host 127.0.0.1 --port 0 \\
        [--ready-file PATH] [--stats-file PATH] [--timing-file PATH] [--log-dir DIR]
        [--rt-priority N [--rt-cpus LIST] [--rt-no-mlock]]

It prints ``VCAN_MEDIUM_READY port=<port>`` once listening, and on SIGTERM or
SIGINT stops and writes ``{channel: {frames, bits, load_fraction,
duration_s}}`` as JSON to ``--stats-file`` and its own CPU time while serving
(``{"cpu_s", "wall_s"}``) to ``--timing-file``. The event loop is uvloop's
where it is installed (about half the CPU per frame of asyncio's own loop,
``python -m tools.bench_vcan``), asyncio's otherwise. Or in-process, see
:class:`VcanMedium`. ``--rt-priority N``: under SCHED_FIFO at priority N, memory
locked, on ``--rt-cpus`` (``runtime.realtime``; ``formation-sil run --rt-policy fifo``).

Bus logs (``--log-dir DIR``, or ``log_dir=``): every frame the medium receives
on channel ``vcanN`` (the frames of that bus, whether or not another client
listens) goes to ``DIR/vcanN.log`` in candump ``-L`` format, the lines
python-can's ``CanutilsLogWriter`` writes (byte for byte, formatted in
batches by the medium itself), with the medium's receive time and the
channel name on each line, in the order the medium forwarded them; the file
is created when the channel is first opened, flushed every second and on
stop, and closed on stop/SIGTERM/SIGINT. Read them back with
:func:`hil.canlog.read_candump`.

Exceptions: :class:`VcanMediumError` and its subclass
:class:`NonLoopbackHostError` (also a ``ValueError``).
"""

from __future__ import annotations

import argparse
import asyncio
import binascii
import concurrent.futures
import ipaddress
import json
import logging
import os
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, cast

from protocols.busload import BusLoadMeter
from runtime.canbus import RAW_HOLD_OFF_S  # a new raw-mode client's frames wait this long (_Client._hold_frames)
from runtime.lifeline import follow_lifeline
from runtime.realtime import RtError, add_rt_arguments, apply_or_exit, rt_settings_from

__all__ = [
    "READY_PREFIX",
    "ChannelStats",
    "NonLoopbackHostError",
    "VcanMedium",
    "VcanMediumError",
    "check_loopback_host",
    "main",
]

log = logging.getLogger(__name__)

READY_PREFIX = "VCAN_MEDIUM_READY"
DEFAULT_BITRATE = 1_000_000
# The longest valid command, an extended-ID send of 8 bytes written as
# "< send 1FFFFFFF 8 ff ff ff ff ff ff ff ff >", is 44 bytes.
_MAX_COMMAND_BYTES = 512
_STD_ID_MAX = 0x7FF
_EXT_ID_MAX = 0x1FFF_FFFF
_CHANNEL_NAME = re.compile(rb"[A-Za-z0-9_.:-]{1,15}")
_CLOSE_GRACE_S = 1.0

_HI = b"< hi >"
_OK = b"< ok >"
_ECHO = b"< echo >"

_NO_BUS, _BCM, _RAW = 0, 1, 2


class VcanMediumError(Exception):
    """Base of the vcan medium's exceptions."""


class NonLoopbackHostError(VcanMediumError, ValueError):
    """The medium was asked to listen on an address that is not loopback."""


class _ProtocolError(Exception):
    """A client command the medium rejects; its text goes back as ``< error ... >``."""


def check_loopback_host(host: str) -> str:
    """Return ``host`` if it is a loopback address (``localhost`` -> ``127.0.0.1``).

    Raises
    ------
    NonLoopbackHostError
        If ``host`` is not an IPv4 or IPv6 loopback address literal or
        ``localhost``: the medium never listens beyond this machine.
    """
    if host == "localhost":
        return "127.0.0.1"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        address = None
    if address is None or not address.is_loopback:
        raise NonLoopbackHostError(
            f"refusing to listen on {host!r}: the vcan medium serves loopback only "
            "(an address in 127.0.0.0/8, ::1 or 'localhost')"
        )
    return host


@dataclass(frozen=True)
class ChannelStats:
    """Traffic of one channel.

    Attributes
    ----------
    frames : int
        Data frames carried.
    bits : int
        Their on-wire length with bit stuffing [bit] (see :mod:`protocols.busload`).
    load_fraction : float
        ``bits / (bitrate * duration_s)`` [1]; above 1.0 the traffic would
        not fit on a real bus at that bit rate.
    duration_s : float
        From the channel's first frame to now, or to the medium's stop [s].
    """

    frames: int
    bits: int
    load_fraction: float
    duration_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Channel:
    __slots__ = ("name", "meter", "receivers", "first_frame_ns", "log")

    def __init__(self, name: str, bitrate: int) -> None:
        self.name = name
        self.meter = BusLoadMeter(bitrate)
        self.receivers: tuple[_Client, ...] = ()  # raw-mode clients, in join order
        self.first_frame_ns: int | None = None
        self.log: _CanLog | None = None  # with --log-dir only

    def stats(self, now_ns: int) -> ChannelStats:
        if self.first_frame_ns is None:
            duration_s = 0.0
        else:
            duration_s = max(0, now_ns - self.first_frame_ns) * 1e-9
        return ChannelStats(
            frames=self.meter.frames,
            bits=self.meter.bits,
            load_fraction=self.meter.load_fraction(duration_s),
            duration_s=duration_s,
        )


def _error(reason: str) -> bytes:
    text = re.sub(r"[<>\s]+", " ", reason).strip()[:120]
    return b"< error " + text.encode("ascii", "replace") + b" >"


# Lookup tables for the hot path: python-can writes bytes as "%x" and the DLC
# as "%X"; other spellings that socketcand's sscanf accepts take the slow path.
_BYTE_VALUES = {form % value: value for value in range(256) for form in (b"%x", b"%02x", b"%X", b"%02X")}
_DLC_VALUES = {b"%d" % dlc: dlc for dlc in range(9)}
_ID_CACHE: dict[bytes, tuple[bytes, int, bool]] = {}
_ID_CACHE_SIZE = 4096


def _parse_id(ident: bytes) -> tuple[bytes, int, bool]:
    """Wire form, value and format of an identifier: 8 hex digits is extended."""
    try:
        can_id = int(ident, 16)
    except ValueError:
        raise _ProtocolError("malformed send: the ID must be hexadecimal") from None
    if len(ident) == 8:
        if not 0 <= can_id <= _EXT_ID_MAX:
            raise _ProtocolError("extended ID out of range 0..1FFFFFFF")
        parsed = (b"%08X" % can_id, can_id, True)
    elif len(ident) > 3 or not 0 <= can_id <= _STD_ID_MAX:
        raise _ProtocolError("standard ID must be up to 3 hex digits in 0..7FF, extended exactly 8")
    else:
        parsed = (b"%03X" % can_id, can_id, False)
    if len(_ID_CACHE) >= _ID_CACHE_SIZE:
        _ID_CACHE.clear()
    _ID_CACHE[ident] = parsed
    return parsed


def _parse_send(args: Sequence[bytes]) -> tuple[bytes, int, bool, bytes]:
    """Parse ``ID DLC B0 ...`` of a send command into (wire ID, ID, extended, data)."""
    if len(args) < 2:
        raise _ProtocolError("send needs an ID and a DLC")
    dlc = _DLC_VALUES.get(args[1])
    if dlc is None or len(args) != dlc + 2:
        raise _ProtocolError(f"malformed send: DLC {args[1]!r} with {len(args) - 2} data bytes")
    try:
        data = bytes(map(_BYTE_VALUES.__getitem__, args[2:]))
    except KeyError:
        try:
            data = bytes(int(token, 16) for token in args[2:])
        except ValueError:
            raise _ProtocolError("malformed send: data bytes must be hex 0..ff") from None
    parsed = _ID_CACHE.get(args[0])
    if parsed is None:
        parsed = _parse_id(args[0])
    return parsed[0], parsed[1], parsed[2], data


def _not_connected(data: bytes) -> None:
    raise VcanMediumError("write before the connection was made")


class _Client(asyncio.Protocol):
    """One socketcand connection. Callbacks only: no awaits on the hot path."""

    def __init__(self, medium: VcanMedium) -> None:
        self._medium = medium
        self._transport: asyncio.Transport | None = None
        self._state = _NO_BUS
        self._channel: _Channel | None = None
        self._pending = b""
        # The transport's write, bound once connected (one attribute lookup per peer).
        self.write: Callable[[bytes], object] = _not_connected

    # -- asyncio.Protocol -------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # A stream transport: asyncio's, or uvloop's (which is not an asyncio.Transport subclass).
        transport = cast(asyncio.Transport, transport)
        self._transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:  # pragma: no cover - not a TCP socket
                pass
        self.write = transport.write
        self._medium._clients.add(self)
        transport.write(_HI)

    def connection_lost(self, exc: Exception | None) -> None:
        self._leave_raw()
        self._medium._client_gone(self)

    def pause_writing(self) -> None:
        log.debug("client %s is slow to read; buffering its frames", self._peer())

    def resume_writing(self) -> None:
        pass

    def data_received(self, data: bytes) -> None:
        if self._pending:
            data = self._pending + data
        parts = data.split(b">")
        rest = parts.pop()
        if len(rest) > _MAX_COMMAND_BYTES:
            rest = b""
            self.write(_error(f"command longer than {_MAX_COMMAND_BYTES} bytes discarded"))
        self._pending = rest
        if not parts:
            return
        channel = self._channel
        if self._state != _RAW or channel is None:
            for command in parts:
                self._command(command)
            return
        # Raw mode, the hot path: parse the sends, write the batch of frames
        # once per peer, then meter them (after the writes: off the latency path).
        frames: list[bytes] = []
        metered: list[tuple[int, bytes, bool]] = []
        logged: list[bytes] | None = [] if channel.log is not None else None
        stamp, stamp_us = b"", 0
        for index, command in enumerate(parts):
            tokens = command.split()
            if len(tokens) >= 4 and tokens[1] == b"send" and tokens[0] == b"<":
                try:
                    wire_id, can_id, extended, payload = _parse_send(tokens[2:])
                except _ProtocolError as exc:
                    self.write(_error(str(exc)))
                    continue
                if not stamp:
                    stamp_us = time.time_ns() // 1000
                    stamp = b"%d.%06d" % divmod(stamp_us, 1_000_000)
                hexdata = binascii.hexlify(payload).upper()
                frames.append(b"< frame %s %s %s >" % (wire_id, stamp, hexdata))
                metered.append((can_id, payload, extended))
                if logged is not None:
                    logged.append(b"%s#%s" % (wire_id, hexdata))  # the candump line's frame, formatted once
                continue
            if frames:  # deliver what came before, in order, then act on the command
                self._deliver(channel, frames, metered, stamp_us, logged)
                frames, metered = [], []
                logged = [] if channel.log is not None else None
            self._command(command)
            if self._state != _RAW:  # left raw mode: the rest takes the general path
                for later in parts[index + 1 :]:
                    self._command(later)
                return
        if frames:
            self._deliver(channel, frames, metered, stamp_us, logged)

    def _deliver(
        self,
        channel: _Channel,
        frames: list[bytes],
        metered: list[tuple[int, bytes, bool]],
        stamp_us: int,
        logged: list[bytes] | None,
    ) -> None:
        payload = b"".join(frames) if len(frames) > 1 else frames[0]
        for peer in channel.receivers:
            if peer is not self:
                peer.write(payload)
        if channel.first_frame_ns is None:
            channel.first_frame_ns = time.monotonic_ns()
        add = channel.meter.add
        for can_id, data, extended in metered:
            add(can_id, data, extended)
        if channel.log is not None and logged:
            channel.log.write(channel, logged, stamp_us)

    # -- commands ---------------------------------------------------------
    def _command(self, command: bytes) -> None:
        """Handle one command (text before its ``>``) outside the raw-mode fast path."""
        start = command.find(b"<")
        if start < 0:
            if command.strip():
                self.write(_error("expected '<' before a command"))
            return
        if command[:start].strip():
            self.write(_error("discarded bytes before '<'"))
        tokens = command[start + 1 :].split()
        try:
            self._dispatch(tokens)
        except _ProtocolError as exc:
            self.write(_error(str(exc)))
        except Exception:  # a bug must not take the medium down
            log.exception("error handling %r from %s", command[:80], self._peer())
            self.write(_error("internal error"))

    def _dispatch(self, tokens: list[bytes]) -> None:
        if not tokens:
            raise _ProtocolError("empty command")
        verb, args = tokens[0], tokens[1:]
        if verb == b"echo" and not args:
            self.write(_ECHO)
        elif verb == b"open":
            if self._state != _NO_BUS:
                raise _ProtocolError("a bus is already open on this connection")
            if len(args) != 1 or not _CHANNEL_NAME.fullmatch(args[0]) or args[0] in (b".", b".."):
                raise _ProtocolError("open needs a bus name of 1..15 characters A-Z a-z 0-9 _ . : -")
            self._channel = self._medium._channel(args[0].decode("ascii"))
            self._state = _BCM
            self.write(_OK)
        elif self._state == _NO_BUS:
            raise _ProtocolError("unknown command: open a bus first")
        elif verb == b"rawmode" and not args:
            self.write(_OK)
            self._enter_raw()
        elif verb == b"bcmmode" and not args:
            self._leave_raw()
            self._state = _BCM
            self.write(_OK)
        elif verb == b"send":
            assert self._channel is not None
            wire_id, can_id, extended, payload = _parse_send(args)
            self._medium._forward_one(self, self._channel, wire_id, can_id, extended, payload)
        else:
            raise _ProtocolError("unknown command")

    def _enter_raw(self) -> None:
        channel = self._channel
        assert channel is not None
        if self._state != _RAW:
            self._state = _RAW
            channel.receivers = (*channel.receivers, self)
            self._hold_frames()

    def _hold_frames(self) -> None:
        """Queue this client's frames for ``RAW_HOLD_OFF_S`` after its ``< ok >`` to rawmode.

        python-can's socketcand client reads that ``< ok >`` with one recv and
        fails if a frame arrives in the same read; on a busy channel one
        would. The frames are kept, in order, and written when the hold ends.
        """
        transport = self._transport
        if transport is None:
            return
        held: list[bytes] = []
        self.write = held.append

        def release() -> None:
            self.write = transport.write
            if held and not transport.is_closing():
                transport.write(b"".join(held))

        asyncio.get_running_loop().call_later(RAW_HOLD_OFF_S, release)

    def _leave_raw(self) -> None:
        channel = self._channel
        if self._state == _RAW and channel is not None:
            channel.receivers = tuple(c for c in channel.receivers if c is not self)
        if self._state == _RAW:
            self._state = _BCM

    def _peer(self) -> str:
        if self._transport is None:
            return "?"
        return str(self._transport.get_extra_info("peername"))

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()

    def abort(self) -> None:
        if self._transport is not None:
            self._transport.abort()


# -- candump logs of every channel (--log-dir) -------------------------------

_LOG_FLUSH_S = 1.0


class _CanLog:
    """The candump ``-L`` log of one channel, in the lines python-can's ``CanutilsLogWriter`` writes.

    Byte for byte what that writer writes for a received frame (tested against
    it): ``(SECONDS.USECONDS) CHANNEL ID#DATA R``, the ID as ``%03X`` or
    ``%08X`` and the data as upper-case hex, a time stamp never earlier than
    the previous line's; but formatted from the text the medium already made
    for the frame it forwards, one ``write`` per batch of frames, into a
    buffered binary file, rather than through a ``can.Message`` and a
    ``write`` per frame (about half the medium's logging CPU, see
    ``tools.bench_rig --baseline-ref``). Written on the event-loop thread
    after the frames went to the peers (off the latency path).
    """

    __slots__ = ("path", "_file", "_name", "_last_us", "_last_stamp")

    def __init__(self, path: str, channel_name: str, *, append: bool = False) -> None:
        self.path = path
        self._file = open(path, "ab" if append else "wb", buffering=1 << 16)  # noqa: SIM115 - closed by close()
        self._name = channel_name.encode("ascii")
        self._last_us = -1
        self._last_stamp = b""

    def write(self, channel: _Channel, frames: Sequence[bytes], stamp_us: int) -> None:
        """Log frames (each ``ID#DATA`` as the line writes it) received at ``stamp_us`` [us since the epoch]."""
        if stamp_us > self._last_us:  # the wall clock went back: keep the last stamp, as the writer does
            self._last_us = stamp_us
            self._last_stamp = b"%d.%06d" % divmod(stamp_us, 1_000_000)
        prefix = b"(%s) %s " % (self._last_stamp, self._name)
        try:
            self._file.write(prefix + (b" R\n" + prefix).join(frames) + b" R\n")
        except (OSError, ValueError) as exc:  # disk full, or closed: stop logging, keep forwarding
            log.error("stopped logging %s to %s: %s", channel.name, self.path, exc)
            channel.log = None
            self.close()

    def flush(self) -> None:
        try:
            self._file.flush()
        except (OSError, ValueError) as exc:
            log.error("cannot flush %s: %s", self.path, exc)

    def close(self) -> None:
        try:
            self._file.close()  # flushes
        except (OSError, ValueError) as exc:
            log.error("cannot close %s: %s", self.path, exc)


class VcanMedium:
    """The medium as an object: an async context or a background thread.

    Parameters
    ----------
    host : str
        Loopback address to listen on.
    port : int
        TCP port; 0 picks a free one (read :attr:`port` once started).
    bitrate : int
        Nominal bit rate of every channel for the load figures [bit/s].
    log_dir : str or os.PathLike, optional
        Write every frame of channel ``NAME`` to ``log_dir/NAME.log``
        (candump format, python-can's ``CanutilsLogWriter``'s lines); the directory
        is created on start. Default: no logs.

    Raises
    ------
    NonLoopbackHostError
        If ``host`` is not a loopback address.

    Examples
    --------
    In a thread (tests, launcher)::

        with VcanMedium() as medium:
            bus = can.Bus(interface="socketcand", host="127.0.0.1",
                          port=medium.port, channel="vcan0", tcp_tune=True)

    In a running event loop::

        async with VcanMedium() as medium:
            ...
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        bitrate: int = DEFAULT_BITRATE,
        log_dir: str | os.PathLike[str] | None = None,
    ):
        self._host = check_loopback_host(host)
        if not 0 <= port <= 65535:
            raise VcanMediumError(f"port must be in 0..65535, got {port}")
        if bitrate <= 0:
            raise VcanMediumError(f"bitrate must be positive [bit/s], got {bitrate}")
        self._requested_port = port
        self._bitrate = bitrate
        self._channels: dict[str, _Channel] = {}
        self._clients: set[_Client] = set()
        self._server: asyncio.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._port: int | None = None
        self._stopped_ns: int | None = None
        self._all_gone: asyncio.Event | None = None
        # background-thread mode
        self._thread: threading.Thread | None = None
        self._thread_stop: asyncio.Event | None = None
        # candump logs
        self._log_dir = None if log_dir is None else os.fspath(log_dir)
        self._log_flush: asyncio.TimerHandle | None = None

    # -- serving in the current event loop --------------------------------
    async def start_serving(self) -> None:
        """Listen on the running event loop (returns once listening)."""
        if self._server is not None:
            raise VcanMediumError("the medium is already serving")
        self._loop = asyncio.get_running_loop()
        self._stopped_ns = None
        if self._log_dir is not None:
            os.makedirs(self._log_dir, exist_ok=True)
        self._server = await self._loop.create_server(
            lambda: _Client(self), self._host, self._requested_port, reuse_address=True
        )
        self._open_logs()
        self._port = self._server.sockets[0].getsockname()[1]
        log.info("vcan medium listening on %s:%d", self._host, self._port)

    async def aclose(self) -> None:
        """Stop listening and close every connection (flushing what is buffered)."""
        if self._server is None:
            return
        self._server.close()
        self._stopped_ns = time.monotonic_ns()
        clients = list(self._clients)
        if clients:
            self._all_gone = asyncio.Event()
            for client in clients:
                client.close()
            try:
                await asyncio.wait_for(self._all_gone.wait(), _CLOSE_GRACE_S)
            except TimeoutError:
                for client in list(self._clients):
                    client.abort()
        await self._server.wait_closed()
        self._server = None
        self._close_logs()

    async def __aenter__(self) -> VcanMedium:
        await self.start_serving()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    # -- serving in a background thread -----------------------------------
    def start(self, timeout_s: float = 5.0) -> VcanMedium:
        """Serve from a daemon thread with its own event loop; returns once listening.

        Raises
        ------
        VcanMediumError
            If already started or not listening within ``timeout_s``.
        OSError
            If the port cannot be bound.
        """
        if self._thread is not None or self._server is not None:
            raise VcanMediumError("the medium is already serving")
        started: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._thread = threading.Thread(
            target=self._thread_main, args=(started,), name="vcan-medium", daemon=True
        )
        self._thread.start()
        try:
            started.result(timeout_s)
        except concurrent.futures.TimeoutError:
            raise VcanMediumError(f"the medium did not start within {timeout_s} s") from None
        except BaseException:
            self._thread.join()
            self._thread = None
            raise
        return self

    def _thread_main(self, started: concurrent.futures.Future[None]) -> None:
        async def run() -> None:
            self._thread_stop = asyncio.Event()
            try:
                await self.start_serving()
            except BaseException as exc:
                started.set_exception(exc)
                return
            started.set_result(None)
            await self._thread_stop.wait()
            await self.aclose()

        asyncio.run(run())

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop a medium started with :meth:`start` (idempotent)."""
        thread = self._thread
        if thread is None:
            return
        loop, stop_event = self._loop, self._thread_stop
        if loop is not None and stop_event is not None and thread.is_alive():
            try:
                loop.call_soon_threadsafe(stop_event.set)
            except RuntimeError:  # loop already closed
                pass
        thread.join(timeout_s)
        if thread.is_alive():
            raise VcanMediumError(f"the medium thread did not stop within {timeout_s} s")
        self._thread = None

    def __enter__(self) -> VcanMedium:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- queries ----------------------------------------------------------
    @property
    def host(self) -> str:
        return self._host

    @property
    def port(self) -> int:
        """The TCP port listened on.

        Raises
        ------
        VcanMediumError
            Before the medium has started.
        """
        if self._port is None:
            raise VcanMediumError("the medium has not started")
        return self._port

    def stats(self) -> dict[str, ChannelStats]:
        """Per-channel statistics, by channel name. Safe from any thread."""
        loop = self._loop
        in_other_thread = (
            self._thread is not None
            and self._thread.is_alive()
            and threading.current_thread() is not self._thread
            and loop is not None
            and loop.is_running()
        )
        if not in_other_thread:
            return self._snapshot()
        assert loop is not None
        result: concurrent.futures.Future[dict[str, ChannelStats]] = concurrent.futures.Future()

        def snap() -> None:
            try:
                result.set_result(self._snapshot())
            except BaseException as exc:  # pragma: no cover - defensive
                result.set_exception(exc)

        loop.call_soon_threadsafe(snap)
        return result.result(5.0)

    def _snapshot(self) -> dict[str, ChannelStats]:
        now_ns = self._stopped_ns if self._stopped_ns is not None else time.monotonic_ns()
        return {name: ch.stats(now_ns) for name, ch in sorted(self._channels.items())}

    # -- called by the connections (event-loop thread) -------------------
    def _channel(self, name: str) -> _Channel:
        channel = self._channels.get(name)
        if channel is None:
            channel = self._channels[name] = _Channel(name, self._bitrate)
            if self._log_dir is not None:
                self._open_log(channel, append=False)
        return channel

    # -- candump logs (event-loop thread) ---------------------------------
    @property
    def log_dir(self) -> str | None:
        """Directory of the candump logs, None without logging."""
        return self._log_dir

    def _open_logs(self) -> None:
        """On start: reopen (append) the logs of channels known from an earlier run."""
        if self._log_dir is None:
            return
        for channel in self._channels.values():
            self._open_log(channel, append=True)
        self._schedule_log_flush()

    def _open_log(self, channel: _Channel, *, append: bool) -> None:
        assert self._log_dir is not None
        path = os.path.join(self._log_dir, f"{channel.name}.log")
        try:
            channel.log = _CanLog(path, channel.name, append=append)
        except OSError as exc:  # the channel still works, unlogged
            log.error("cannot log channel %s to %s: %s", channel.name, path, exc)

    def _schedule_log_flush(self) -> None:
        assert self._loop is not None
        self._log_flush = self._loop.call_later(_LOG_FLUSH_S, self._flush_logs)

    def _flush_logs(self) -> None:
        for channel in self._channels.values():
            if channel.log is not None:
                channel.log.flush()
        self._schedule_log_flush()

    def _close_logs(self) -> None:
        """On stop, after every connection is gone: flush and close every log."""
        if self._log_flush is not None:
            self._log_flush.cancel()
            self._log_flush = None
        for channel in self._channels.values():
            if channel.log is not None:
                channel.log.close()
                channel.log = None

    def _client_gone(self, client: _Client) -> None:
        self._clients.discard(client)
        if not self._clients and self._all_gone is not None:
            self._all_gone.set()

    def _forward_one(
        self,
        sender: _Client,
        channel: _Channel,
        wire_id: bytes,
        can_id: int,
        extended: bool,
        payload: bytes,
    ) -> None:
        stamp_us = time.time_ns() // 1000
        frame = b"< frame %s %d.%06d %s >" % (
            wire_id,
            *divmod(stamp_us, 1_000_000),
            binascii.hexlify(payload).upper(),
        )
        for peer in channel.receivers:
            if peer is not sender:
                peer.write(frame)
        if channel.first_frame_ns is None:
            channel.first_frame_ns = time.monotonic_ns()
        channel.meter.add(can_id, payload, extended)
        if channel.log is not None:
            channel.log.write(channel, [b"%s#%s" % (wire_id, binascii.hexlify(payload).upper())], stamp_us)


# -- process entry point ---------------------------------------------------


def _write_atomic(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


async def _serve_until_signalled(args: argparse.Namespace) -> int:
    medium = VcanMedium(args.host, args.port, bitrate=args.bitrate, log_dir=args.log_dir)
    await medium.start_serving()
    start_cpu, start_wall = time.process_time(), time.monotonic()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    if args.ready_file:
        _write_atomic(args.ready_file, f"{medium.port}\n")
    print(f"{READY_PREFIX} port={medium.port}", flush=True)
    await stop.wait()
    await medium.aclose()
    stats = {name: s.to_dict() for name, s in medium.stats().items()}
    if args.stats_file:
        _write_atomic(args.stats_file, json.dumps(stats, indent=2, sort_keys=True) + "\n")
    if args.timing_file:
        _write_atomic(args.timing_file, json.dumps({"cpu_s": time.process_time() - start_cpu,
                                                    "wall_s": time.monotonic() - start_wall}) + "\n")
    log.info("vcan medium stopped: %s", stats)
    return 0


def _event_loop_runner() -> Callable[[Any], int]:
    """uvloop's ``run`` where uvloop is installed (a lighter loop on the hot path), else asyncio's."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run
    return uvloop.run


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m hil.vcan_medium",
        description="Userspace vcan medium speaking the socketcand protocol on loopback.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="loopback address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=0, help="TCP port, 0 = a free one (default 0)")
    parser.add_argument("--ready-file", help="write the port here once listening")
    parser.add_argument("--stats-file", help="write per-channel statistics (JSON) here on exit")
    parser.add_argument("--timing-file", help="write the medium's CPU and wall time while serving (JSON) here on exit")
    parser.add_argument("--log-dir", help="write a candump log of each channel to DIR/CHANNEL.log")
    add_rt_arguments(parser)
    parser.add_argument(
        "--bitrate", type=int, default=DEFAULT_BITRATE, help="bit rate for the load figures [bit/s]"
    )
    parser.add_argument(
        "--log-level", default="WARNING", type=str.upper,
        choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level on stderr",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the medium until SIGTERM/SIGINT; return the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        args.host = check_loopback_host(args.host)
    except NonLoopbackHostError as exc:
        parser.error(str(exc))
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {args.port}")
    if args.bitrate <= 0:
        parser.error(f"--bitrate must be positive [bit/s], got {args.bitrate}")
    if args.log_dir is not None:
        try:
            os.makedirs(args.log_dir, exist_ok=True)
        except OSError as exc:
            parser.error(f"--log-dir {args.log_dir}: {exc}")
    try:
        rt = rt_settings_from(args)
    except RtError as exc:
        parser.error(str(exc))
    apply_or_exit(rt, "vcan_medium")  # before the event loop and its threads start
    logging.basicConfig(
        level=args.log_level, stream=sys.stderr, format="vcan_medium %(levelname)s %(message)s"
    )
    follow_lifeline()  # started by a launcher: end with it, however it ends
    try:
        return _event_loop_runner()(_serve_until_signalled(args))
    except OSError as exc:
        print(f"vcan_medium: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
