"""What the standalone firmware and plant commands share: their bus and router arguments, their
one-line refusals, their stop signals and the firmware's bus recording.

``formation-sil firmware`` (:mod:`firmware_py.standalone`) runs one robot's firmware against
whatever is on its CAN bus; ``formation-sil plant`` (:mod:`plant.standalone`) runs the plant's
emulated drivers and physics alone. Neither is started by the launcher, so neither imports
``hil``; both stand on this module.

- ``--can``: ``socketcan:CHANNEL`` (a kernel SocketCAN interface: ``can0`` with real drivers,
  ``vcanN``) or ``socketcand:HOST:PORT:CHANNEL`` (a socketcand server, e.g. the rig's userspace
  medium, ``hil/vcan_medium.py``): :func:`parse_can`, a :class:`CanSpec`.
- ``--zenoh``: an explicit router endpoint, ``tcp/HOST:PORT`` (or ``tls/HOST:PORT``):
  :func:`parse_endpoint`. Multicast scouting is always off (``runtime.zenoh_setup``).
- Bad input: one line and exit status 2 (:class:`StandaloneError`, :class:`OneLineParser`).
- Stopping: :class:`StopSignals` records which of SIGINT, SIGTERM, SIGHUP asked, so the
  command can stop its motors, write what it has and exit ``128 + signal``.
- Recording: :class:`RecordedBus` logs every frame a process sends and receives on a bus as a
  candump log (python-can's ``CanutilsLogWriter``, the format of the rig's ``can/`` logs).

Exceptions: :class:`StandaloneError` (a ``ValueError``): an argument, a bus or a router the
command cannot use; its message is the one line the command prints.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import NoReturn

import can

from runtime.canbus import BusConfig, BusConfigError, open_bus, quiet_socketcand_client_logs
from runtime.clock import wall_clock_ns
from runtime.rigargs import StopRequest

__all__ = ["CanSpec", "OneLineParser", "RecordedBus", "StandaloneError", "StopSignals", "open_checked_bus",
           "parse_can", "parse_endpoint"]

_ENDPOINT = re.compile(r"(tcp|tls)/([A-Za-z0-9_.-]+|\[[0-9A-Fa-f:]+\]):(\d{1,5})")


class StandaloneError(ValueError):
    """An argument, bus or router a standalone command cannot use (one line, exit status 2)."""


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose refusals are one line (``prog: error``) and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message}\n")


@dataclass(frozen=True)
class CanSpec:
    """A ``--can`` value: how to reach a bus (or, for the plant, a family of buses).

    ``channel`` is the interface name (``can0``, ``vcan2``); the plant takes it as a prefix
    and opens ``channel + str(k)`` for robot ``k``.

    >>> parse_can("socketcand:127.0.0.1:29536:vcan0").bus_config()
    BusConfig(interface='socketcand', channel='vcan0', host='127.0.0.1', port=29536, tcp_tune=True, bitrate=None)
    >>> parse_can("socketcan:vcan").bus_config("1").channel
    'vcan1'
    """

    interface: str
    channel: str
    host: str | None = None
    port: int | None = None

    def bus_config(self, suffix: str = "") -> BusConfig:
        """The bus ``channel + suffix``.

        Raises
        ------
        StandaloneError
            If that is no interface name.
        """
        try:
            return BusConfig(self.interface, self.channel + suffix, host=self.host, port=self.port)
        except BusConfigError as exc:
            raise StandaloneError(f"--can: {exc}") from None

    def __str__(self) -> str:
        if self.interface == "socketcand":
            return f"socketcand:{self.host}:{self.port}:{self.channel}"
        return f"{self.interface}:{self.channel}"


def parse_can(text: str) -> CanSpec:
    """``socketcan:CHANNEL`` or ``socketcand:HOST:PORT:CHANNEL`` as a :class:`CanSpec`.

    Raises
    ------
    StandaloneError
        On any other form, a port outside 1..65535, or a channel that is no interface name.
    """
    kind, _, rest = text.partition(":")
    if kind == "socketcan" and rest:
        spec = CanSpec("socketcan", rest)
    elif kind == "socketcand" and rest.count(":") >= 2:
        host, port, channel = rest.rsplit(":", 2)
        if not port.isdigit() or not 1 <= int(port) <= 65535 or not host:
            raise StandaloneError(f"--can {text!r}: expected socketcand:HOST:PORT:CHANNEL, PORT in 1..65535")
        spec = CanSpec("socketcand", channel, host.strip("[]"), int(port))
    else:
        raise StandaloneError(f"--can {text!r}: expected socketcan:CHANNEL (e.g. socketcan:can0) or "
                              "socketcand:HOST:PORT:CHANNEL")
    spec.bus_config("0")  # the name (with a robot's digit, for the plant) must be an interface name
    return spec


def parse_endpoint(text: str, option: str = "--zenoh") -> str:
    """A Zenoh endpoint ``tcp/HOST:PORT`` or ``tls/HOST:PORT``, checked (returned as given).

    >>> parse_endpoint("tcp/127.0.0.1:7447")
    'tcp/127.0.0.1:7447'

    Raises
    ------
    StandaloneError
        On any other form or a port outside 1..65535.
    """
    match = _ENDPOINT.fullmatch(text)
    if match is None or not 1 <= int(match.group(3)) <= 65535:
        raise StandaloneError(f"{option} {text!r}: expected tcp/HOST:PORT (e.g. tcp/127.0.0.1:7447), "
                              "PORT in 1..65535")
    return text


def open_checked_bus(spec: CanSpec, config: BusConfig) -> can.BusABC:
    """Open ``config``; a bus that does not exist (or a server that does not answer) is a
    :class:`StandaloneError` naming it, not a traceback.

    Raises
    ------
    StandaloneError
        If python-can cannot open it (``OSError`` for a missing SocketCAN interface or a refused
        connection, ``can.CanError`` for the rest).
    """
    quiet_socketcand_client_logs()
    try:
        return open_bus(config)
    except (OSError, can.CanError, ValueError) as exc:
        where = f"{config.interface}:{config.channel}" if config.host is None else (
            f"socketcand:{config.host}:{config.port}:{config.channel}")
        raise StandaloneError(f"--can {spec}: cannot open the bus {where}: {exc}") from None


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP ask the command to stop: the first one is remembered
    (:attr:`signum`) and sets ``runtime.rigargs.StopRequest.requested``, which the rig's process
    loops already watch; the command then stops its motors and exits with :attr:`exit_status`."""

    signum: int | None = None

    @classmethod
    def install(cls) -> None:
        def handler(signum: int, _frame: FrameType | None) -> None:
            if cls.signum is None:
                cls.signum = signum
            StopRequest.requested = True

        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, handler)

    @classmethod
    def requested(cls) -> bool:
        return StopRequest.requested

    @classmethod
    def exit_status(cls) -> int:
        """``128 + signal`` when a signal stopped the command (130 Ctrl-C, 143 SIGTERM), else 0."""
        return 0 if cls.signum is None else 128 + cls.signum


class RecordedBus(can.BusABC):
    """A python-can bus that writes every frame it receives and sends to a candump log.

    Wraps an open bus (``inner``, owned from now on: :meth:`shutdown` closes both). Received
    frames keep the time stamp the interface gave them; sent frames are stamped with the wall
    clock when sent (the candump logs' clock) and marked ``T`` (transmitted) in the log, received
    ones ``R``: the direction is this process's (python-can's ``socketcan`` marks every frame on a
    vcan ``is_rx=False``, the kernel flagging frames from any local socket as locally sent).

    Parameters
    ----------
    inner : can.BusABC
        The bus to read and write.
    log_path : Path
        The ``.log`` file (candump ``-L`` format); its directory is created.
    channel : str
        The channel name written on each line (``can0``, ``vcan1``).
    """

    def __init__(self, inner: can.BusABC, log_path: Path, channel: str) -> None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._inner = inner
        self._log = can.CanutilsLogWriter(log_path, channel=channel)
        self.channel_info = f"{getattr(inner, 'channel_info', channel)} (recorded to {log_path})"
        super().__init__(channel=channel)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(timeout=timeout)
        if msg is not None:
            msg.is_rx = True  # received by this process, whatever the interface says (see the class notes)
            self._log.on_message_received(msg)
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        stamped = can.Message(timestamp=wall_clock_ns() * 1e-9, arbitration_id=msg.arbitration_id, data=msg.data,
                              is_extended_id=msg.is_extended_id, is_rx=False)
        self._log.on_message_received(stamped)

    def shutdown(self) -> None:
        try:
            self._inner.shutdown()
        finally:
            self._log.stop()
            super().shutdown()


def fail(prog: str, exc: Exception) -> int:
    """Print ``prog: message`` (one line) and return exit status 2."""
    print(f"{prog}: {exc}", file=sys.stderr)
    return 2
