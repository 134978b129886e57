"""CAN bus configuration: one typed description of a bus for every CAN endpoint.

Every CAN endpoint of the rig (plant, firmware, recorder) opens its bus as
``open_bus(config)``, a stock python-can ``can.Bus(**config.to_kwargs())``, so
the same code runs on

- ``socketcand``: the userspace vcan medium of :mod:`hil.vcan_medium` (or a
  real socketcand daemon), the default where the kernel has no SocketCAN;
- ``socketcan``: ``vcanN`` where the kernel has the vcan module, ``canN`` with
  real drivers (see :func:`vcan_available`);
- ``virtual``: python-can's in-process bus, for single-process tests.

All three give vcan semantics: a frame goes to every other endpoint on the
channel and never back to its sender (``receive_own_messages`` is off).

>>> BusConfig("socketcand", "vcan0", host="127.0.0.1", port=29536).to_kwargs()["tcp_tune"]
True
"""

from __future__ import annotations

import logging
import os
import re
import select
import socket
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import can

__all__ = [
    "INTERFACES",
    "RAW_HOLD_OFF_S",
    "BusConfig",
    "BusConfigError",
    "Frame",
    "FrameReader",
    "open_bus",
    "quiet_socketcand_client_logs",
    "send_frames",
    "socketcand_send_text",
    "vcan_available",
]

INTERFACES = ("socketcand", "socketcan", "virtual")
RAW_HOLD_OFF_S = 0.05
"""How long the userspace medium (``hil.vcan_medium``) holds a new raw-mode client's frames [s]:
python-can's socketcand client fails if a frame arrives in the same read as the reply to
``< rawmode >``. An endpoint that must not miss its first frames waits this long after opening
its bus before it announces itself ready."""
_IFNAME = re.compile(r"[A-Za-z0-9_.:-]{1,15}")  # Linux IFNAMSIZ is 16 with the NUL
_ARPHRD_CAN = 280  # /sys/class/net/<if>/type of a SocketCAN interface


class BusConfigError(ValueError):
    """A bus configuration value is missing, unknown or out of range."""


@dataclass(frozen=True)
class BusConfig:
    """How to open one CAN bus.

    Parameters
    ----------
    interface : str
        ``"socketcand"``, ``"socketcan"`` or ``"virtual"``.
    channel : str
        Bus name: ``vcan0``, ``can1``, ... (a Linux interface name, at most 15
        characters, for ``socketcand`` and ``socketcan``); any non-empty name
        for ``virtual``.
    host : str or None
        socketcand server address; required for ``socketcand``, must be
        ``None`` otherwise.
    port : int or None
        socketcand server TCP port, 1..65535; required for ``socketcand``,
        must be ``None`` otherwise.
    tcp_tune : bool
        TCP_NODELAY and TCP_QUICKACK on the socketcand client socket; without
        it Nagle's algorithm adds tens of milliseconds. Used by ``socketcand``
        only.
    bitrate : int or None
        Nominal bit rate [bit/s], 1..1_000_000 for classic CAN; informative
        (bus-load figures) for the virtual media, passed on to python-can.

    Raises
    ------
    BusConfigError
        On an unknown interface or a missing, superfluous or out-of-range
        value; the message names the field.
    """

    interface: str
    channel: str
    host: str | None = None
    port: int | None = None
    tcp_tune: bool = True
    bitrate: int | None = None

    def __post_init__(self) -> None:
        if self.interface not in INTERFACES:
            raise BusConfigError(
                f"interface: {self.interface!r} is not one of {', '.join(INTERFACES)}"
            )
        if not isinstance(self.channel, str) or not self.channel:
            raise BusConfigError(f"channel: expected a non-empty name, got {self.channel!r}")
        if self.interface != "virtual" and not _is_ifname(self.channel):
            raise BusConfigError(
                f"channel: {self.channel!r} is not a Linux interface name "
                "(1..15 characters of A-Z a-z 0-9 _ . : -)"
            )
        if self.interface == "socketcand":
            if not isinstance(self.host, str) or not self.host:
                raise BusConfigError("host: socketcand needs the server address, e.g. '127.0.0.1'")
            if isinstance(self.port, bool) or not isinstance(self.port, int) or not (
                1 <= self.port <= 65535
            ):
                raise BusConfigError(f"port: socketcand needs a TCP port in 1..65535, got {self.port!r}")
        else:
            for name in ("host", "port"):
                if getattr(self, name) is not None:
                    raise BusConfigError(f"{name}: only used by socketcand, not {self.interface}")
        if not isinstance(self.tcp_tune, bool):
            raise BusConfigError(f"tcp_tune: expected true or false, got {self.tcp_tune!r}")
        if self.bitrate is not None and (
            isinstance(self.bitrate, bool)
            or not isinstance(self.bitrate, int)
            or not 1 <= self.bitrate <= 1_000_000
        ):
            raise BusConfigError(
                f"bitrate: expected an integer in 1..1000000 [bit/s], got {self.bitrate!r}"
            )

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> BusConfig:
        """Build from a parsed TOML table; unknown keys are errors.

        Raises
        ------
        BusConfigError
            On an unknown or missing key, or any value :class:`BusConfig` rejects.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise BusConfigError(f"{unknown[0]}: unknown bus setting (known: {', '.join(sorted(known))})")
        for name in ("interface", "channel"):
            if name not in values:
                raise BusConfigError(f"{name}: missing")
        return cls(**values)

    def to_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus(**kwargs)``."""
        kwargs: dict[str, Any] = {
            "interface": self.interface,
            "channel": self.channel,
            "receive_own_messages": False,
        }
        if self.interface == "socketcand":
            kwargs.update(host=self.host, port=self.port, tcp_tune=self.tcp_tune)
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        return kwargs


def quiet_socketcand_client_logs() -> None:
    """Set the ``can.interfaces.socketcand`` logger to ERROR.

    python-can's socketcand client logs a warning each time a TCP read ends
    inside a frame, which is routine under bursts; real failures are still
    raised as :class:`can.CanError` and logged at ERROR.
    """
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)


def open_bus(config: BusConfig) -> can.BusABC:
    """Open the bus ``config`` describes (the caller shuts it down).

    For ``socketcand`` this also calls :func:`quiet_socketcand_client_logs`.

    Raises
    ------
    can.CanError
        If python-can cannot open the bus (no server, no interface, ...).
    """
    if config.interface == "socketcand":
        quiet_socketcand_client_logs()
    return can.Bus(**config.to_kwargs())


def _is_ifname(name: str) -> bool:
    return bool(_IFNAME.fullmatch(name)) and name not in (".", "..")


def vcan_available(channel: str = "vcan0") -> bool:
    """Whether the kernel has a SocketCAN interface called ``channel``.

    True only if ``/sys/class/net/<channel>`` exists with the CAN link type
    and an ``AF_CAN`` raw socket can be created. Never raises.
    """
    if not isinstance(channel, str) or not _is_ifname(channel):
        return False
    try:
        with open(os.path.join("/sys/class/net", channel, "type"), encoding="ascii") as f:
            if int(f.read().strip()) != _ARPHRD_CAN:
                return False
    except (OSError, ValueError):
        return False
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    return True


Frame = tuple[int, bytes, float]
"""A received frame as the rig's hot paths take it: arbitration ID, data, receive time [s]."""


def send_frames(bus: can.BusABC, frames: Sequence[tuple[int, bytes, bool]]) -> None:
    """Send ``(arbitration_id, data, is_extended)`` frames in order, as one write on a socketcand bus.

    python-can's socketcand client writes every frame with its own
    ``sendall`` and, with ``tcp_tune``, a ``setsockopt(TCP_QUICKACK)`` after
    it: two system calls per frame, and with TCP_NODELAY one segment per
    frame (one wake-up of the medium and of every receiver per frame). Here
    the batch goes out with one ``sendall``: one segment and one system call
    per batch. No ``TCP_QUICKACK``: with TCP_NODELAY on both ends (the
    client's ``tcp_tune``, the medium's own) a delayed ACK holds back no
    data, and left delayed it rides on the next frames sent the other way
    (the command after the feedback) instead of costing a system call and a
    segment of its own. Each
    frame is written as :func:`socketcand_send_text`, the text python-can's
    own ``send`` writes, character for character (tested against it), made
    without a ``can.Message`` per frame. Other interfaces (and a client
    without those attributes, should python-can rename them) send frame by
    frame through ``bus.send``.
    """
    sock = _socketcand_socket(bus)
    if sock is None:
        for arbitration_id, data, extended in frames:
            bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended))
        return
    sock.sendall("".join([socketcand_send_text(*frame) for frame in frames]).encode("ascii"))


def socketcand_send_text(arbitration_id: int, data: bytes, extended: bool) -> str:
    """``< send ID DLC B0 ... >`` as python-can 4's socketcand client writes it (bytes in ``%x``)."""
    ident = f"{arbitration_id & 0x1FFFFFFF:08X}" if extended else f"{arbitration_id & 0x7FF:03X}"
    return f"< send {ident} {len(data):X} {' '.join([_HEX[b] for b in data])} >"


_HEX = tuple(f"{value:x}" for value in range(256))

# "< frame ID SECONDS.MICROS DATA " (the ">" split off), as socketcand and the medium write it.
_FRAME_TEXT = re.compile(r"\s*< frame ([0-9A-Fa-f]{1,8}) ([0-9.]+) ([0-9A-Fa-f]*) ")
_INCOMPLETE_MAX = 200  # python-can's client drops an unfinished message longer than this


class FrameReader:
    """Every frame waiting on a bus, taken in one go.

    python-can's socketcand client returns one frame per ``recv`` and, when
    its buffer is empty, calls ``select`` first and ``setsockopt`` after the
    read: with a tick's four or five frames and the final empty check, about
    a dozen system calls and five ``can.Message`` objects per tick. Here one
    non-blocking ``recv`` (no ``TCP_QUICKACK`` after it, as in
    :func:`send_frames`) takes whatever has arrived and one regular
    expression parses every frame of it; what python-can's client had
    already buffered comes first, and an unfinished message goes back into
    its buffer, so ``bus.recv`` and a reader can take turns on one bus.
    Anything that is not a data frame (an ``< error >`` message) goes
    through python-can's own parser, as ``bus.recv`` would have it. Other
    interfaces are read with ``bus.recv``, frame by frame.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._sock = _socketcand_socket(bus)

    def drain(self) -> list[Frame]:
        """Every frame that has arrived, in order; empty if none (never blocks)."""
        if self._sock is None:
            frames = []
            while (msg := self.bus.recv(timeout=0.0)) is not None:
                frames.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))
            return frames
        return self._take(self._read())

    def wait(self, timeout_s: float) -> list[Frame]:
        """The frames that have arrived, waiting up to ``timeout_s`` for the first if there are none."""
        frames = self.drain()
        if frames or timeout_s <= 0:
            return frames
        if self._sock is None:
            msg = self.bus.recv(timeout=timeout_s)
            return [] if msg is None else [(msg.arbitration_id, bytes(msg.data), msg.timestamp), *self.drain()]
        ready, _, _ = select.select([self._sock], [], [], timeout_s)
        return self.drain() if ready else []

    def _read(self) -> str:
        assert self._sock is not None
        try:
            data = self._sock.recv(65536, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return ""
        except OSError as exc:
            raise can.CanOperationError(f"Failed to receive: {exc}") from exc
        if not data:
            raise can.CanOperationError("Failed to receive: the socketcand server closed the connection")
        return data.decode("ascii")

    def _take(self, text: str) -> list[Frame]:
        bus = self.bus
        frames: list[Frame] = []
        queued = bus._SocketCanDaemonBus__message_buffer  # type: ignore[attr-defined]
        while queued:  # parsed by an earlier bus.recv and not taken yet
            msg = queued.popleft()
            frames.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))
        text = bus._SocketCanDaemonBus__receive_buffer + text  # type: ignore[attr-defined]
        if not text:
            return frames
        pieces = text.split(">")
        rest = pieces.pop()
        bus._SocketCanDaemonBus__receive_buffer = rest if len(rest) <= _INCOMPLETE_MAX else ""  # type: ignore[attr-defined]
        match = _FRAME_TEXT.fullmatch
        for piece in pieces:
            found = match(piece)
            if found is not None:
                frames.append((int(found[1], 16), bytes.fromhex(found[3]), float(found[2])))
                continue
            start = piece.find("<")
            msg = None if start < 0 or _FROM_ASCII is None else _FROM_ASCII(piece[start:] + ">")
            if msg is not None:
                frames.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))
        return frames


def _socketcand_socket(bus: can.BusABC) -> socket.socket | None:
    """The TCP socket of python-can's socketcand client, where the attributes relied on are there."""
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
    if sock is None or _FROM_ASCII is None:
        return None
    buffers = ("_SocketCanDaemonBus__message_buffer", "_SocketCanDaemonBus__receive_buffer")
    return sock if all(hasattr(bus, name) for name in buffers) else None


def _socketcand_parser() -> Callable[[str], can.Message | None] | None:
    try:
        from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message
    except ImportError:  # pragma: no cover - python-can moved it: frame by frame through bus.recv
        return None
    return convert_ascii_message_to_can_message  # type: ignore[no-any-return]


_FROM_ASCII = _socketcand_parser()
