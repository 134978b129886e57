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
import socket
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import can

__all__ = [
    "INTERFACES",
    "BusConfig",
    "BusConfigError",
    "open_bus",
    "quiet_socketcand_client_logs",
    "send_batch",
    "vcan_available",
]

INTERFACES = ("socketcand", "socketcan", "virtual")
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


def send_batch(bus: can.BusABC, messages: list[can.Message]) -> None:
    """Send ``messages`` in order, as one write on a socketcand bus.

    python-can's socketcand client writes every frame with its own
    ``sendall`` and, with ``tcp_tune``, a ``setsockopt(TCP_QUICKACK)`` after
    it: two system calls per frame, and with TCP_NODELAY one segment per
    frame (one wake-up of the medium and of every receiver per frame). Here
    each frame is formatted by python-can's own
    ``convert_can_message_to_ascii_message`` (the same text its ``send``
    writes) and the batch goes out with one ``sendall``, then one
    ``TCP_QUICKACK`` as its ``tcp_tune`` does: one segment and two system
    calls per batch. (Before, the batch was corked around python-can's
    ``send`` of each frame: one segment too, but ``2 + 2 n`` system calls.)
    The frames and their order are unchanged. Other interfaces (and a
    client without those attributes, should python-can rename them) send
    frame by frame.
    """
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None) if _TO_ASCII is not None else None
    if sock is None or len(messages) < 2:
        for message in messages:
            bus.send(message)
        return
    assert _TO_ASCII is not None
    sock.sendall("".join(map(_TO_ASCII, messages)).encode("ascii"))
    if _QUICKACK is not None and getattr(bus, "_SocketCanDaemonBus__tcp_tune", False):
        sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)


def _socketcand_formatter() -> Callable[[can.Message], str] | None:
    try:
        from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message
    except ImportError:  # pragma: no cover - python-can moved it: frame by frame
        return None
    return convert_can_message_to_ascii_message  # type: ignore[no-any-return]


_TO_ASCII = _socketcand_formatter()
_QUICKACK: int | None = getattr(socket, "TCP_QUICKACK", None)
