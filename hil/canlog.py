"""Read back the candump logs of a run (``<run>/can/*.log``) and check them against the DBC.

The vcan medium writes one candump ``-L`` log per bus with python-can's
``CanutilsLogWriter`` (``hil.vcan_medium --log-dir``); a SocketCAN run can
record the same format with ``candump -L`` or ``can.Logger``. Lines look like
``(1712345678.123456) vcan0 100#DC0506FF07010035 R``.

- :func:`read_candump`: the frames of one log as ``can.Message`` objects,
  through python-can's ``LogReader`` (so any format it knows by suffix).
- :func:`decode_log`: how many frames of each DBC message a log holds, and
  how many do not decode with the run's codec (unknown id, wrong id format,
  remote or error frame, wrong length, bad CRC, value out of range).
- :class:`KernelBusRecorder`: where the buses are kernel SocketCAN
  interfaces (``vcanN``, ``canN``) and there is no medium to log them, a
  listening python-can bus per channel writes the same logs (``can.Logger``,
  so ``CanutilsLogWriter`` for ``.log``) and the same ``bus_stats.json``.

>>> from protocols.can_codec import RobotCanCodec
>>> result = decode_log("run/can/vcan0.log", RobotCanCodec.load_file())  # doctest: +SKIP
>>> result.counts["MotorVoltageCmd"], result.undecodable                 # doctest: +SKIP
(5000, 0)
"""

from __future__ import annotations

import json
import os
import threading
from collections import Counter
from collections.abc import Iterable
from typing import Any, NamedTuple

import can

from protocols.busload import BusLoadMeter
from protocols.can_codec import CanCodecError, RobotCanCodec
from protocols.vesc_codec import VescCanCodec
from runtime.clock import monotonic_ns

__all__ = ["KernelBusRecorder", "LogDecodeResult", "decode_log", "read_candump"]


def read_candump(path: str | os.PathLike[str]) -> list[can.Message]:
    """Every frame of the log at ``path``, in file order.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.log`` (candump ``-L``) file; any other suffix python-can's
        ``LogReader`` knows works too.

    Returns
    -------
    list of can.Message
        With the logged ``timestamp`` [s since the epoch], ``channel`` (the
        name on each line, e.g. ``"vcan0"``), id, format and data.

    Raises
    ------
    OSError
        If the file cannot be read.
    ValueError
        If python-can does not know the suffix, or a line is malformed.
    """
    with can.LogReader(path) as reader:
        return list(reader)


class LogDecodeResult(NamedTuple):
    """What a log holds, judged by the DBC.

    Attributes
    ----------
    counts : collections.Counter of str to int
        Frames that decoded, by DBC message name (``"Sync"``, ``"MotorVoltageCmd"``, ...).
    undecodable : int
        Frames that did not decode.
    """

    counts: Counter[str]
    undecodable: int


def decode_log(path: str | os.PathLike[str], codec: RobotCanCodec | VescCanCodec) -> LogDecodeResult:
    """Decode every frame of a log with ``codec``; count them by DBC message name.

    ``codec`` is the run's driver profile's (``runtime.driver_profiles``: ``robot.dbc``,
    ``vesc.dbc``). Decoding is the codec's strict one (length, CRC and range checked,
    and the id's format: 29-bit where the DBC says so, else 11-bit), so a frame counts
    as decodable only if the firmware would accept it. Unpack
    as ``counts, undecodable = decode_log(path, codec)``.

    Raises
    ------
    OSError, ValueError
        As :func:`read_candump`.
    """
    names = {message.frame_id: message.name for message in codec.database.messages}
    counts: Counter[str] = Counter()
    undecodable = 0
    for message in read_candump(path):
        if (message.is_extended_id != codec.is_extended(message.arbitration_id) or message.is_remote_frame
                or message.is_error_frame or message.is_fd):
            undecodable += 1
            continue
        try:
            codec.decode(message.arbitration_id, bytes(message.data))
        except CanCodecError:
            undecodable += 1
            continue
        counts[names[message.arbitration_id]] += 1
    return LogDecodeResult(counts, undecodable)


class _MeterListener(can.Listener):
    """Bus load of one channel, as the vcan medium meters it (data frames only)."""

    def __init__(self, bitrate: int) -> None:
        self.meter = BusLoadMeter(bitrate)
        self.first_frame_ns: int | None = None
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            return
        with self._lock:
            if self.first_frame_ns is None:
                self.first_frame_ns = monotonic_ns()
            self.meter.add(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)

    def stats(self, now_ns: int) -> dict[str, Any]:
        with self._lock:
            duration_s = 0.0 if self.first_frame_ns is None else max(0, now_ns - self.first_frame_ns) * 1e-9
            return {"frames": self.meter.frames, "bits": self.meter.bits,
                    "load_fraction": self.meter.load_fraction(duration_s), "duration_s": duration_s}


class KernelBusRecorder:
    """Log kernel SocketCAN buses to ``out_dir/CHANNEL.log`` and meter their load.

    One listening python-can bus, ``can.Notifier`` and ``can.Logger`` per
    channel, started on construction. A SocketCAN socket receives every
    frame the other sockets of the interface send, so the log holds all the
    bus's traffic with the kernel's receive time. On :meth:`stop` the logs
    are flushed and closed and ``bus_stats.json`` is written in the medium's
    format (``{channel: {frames, bits, load_fraction, duration_s}}``).

    Parameters
    ----------
    channels : iterable of str
        Interface names (``vcan0``, ...).
    out_dir : str or os.PathLike
        Directory of the logs (created if missing).
    interface : str
        python-can interface, ``socketcan`` (``virtual`` in tests).
    bitrate : int
        Nominal bit rate for the load figures [bit/s].
    stats_path : str or os.PathLike, optional
        Where to write the statistics; default ``out_dir/bus_stats.json``.

    Raises
    ------
    can.CanError, OSError
        If a bus or a log cannot be opened (whatever was opened is closed).
    """

    def __init__(
        self,
        channels: Iterable[str],
        out_dir: str | os.PathLike[str],
        *,
        interface: str = "socketcan",
        bitrate: int = 1_000_000,
        stats_path: str | os.PathLike[str] | None = None,
    ) -> None:
        os.makedirs(out_dir, exist_ok=True)
        self._stats_path = os.fspath(stats_path or os.path.join(out_dir, "bus_stats.json"))
        self._channels: list[tuple[str, can.BusABC, can.Notifier, _MeterListener]] = []
        self._stopped_ns: int | None = None
        try:
            for channel in channels:
                bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
                try:
                    meter = _MeterListener(bitrate)
                    logger = can.Logger(os.path.join(out_dir, f"{channel}.log"))
                except BaseException:
                    bus.shutdown()
                    raise
                notifier = can.Notifier(bus, [logger, meter], timeout=0.1)
                self._channels.append((channel, bus, notifier, meter))
        except BaseException:
            self.stop(write_stats=False)
            raise

    def stats(self) -> dict[str, dict[str, Any]]:
        """``{channel: {frames, bits, load_fraction, duration_s}}`` so far (or at stop)."""
        now_ns = self._stopped_ns if self._stopped_ns is not None else monotonic_ns()
        return {channel: meter.stats(now_ns) for channel, _, _, meter in sorted(self._channels, key=lambda c: c[0])}

    def stop(self, *, write_stats: bool = True) -> None:
        """Stop listening, close the logs and buses, write the statistics (idempotent)."""
        if self._stopped_ns is not None:
            return
        self._stopped_ns = monotonic_ns()
        for _, bus, notifier, _ in self._channels:
            notifier.stop()  # joins the reader, then stops the Logger: flushed and closed
            bus.shutdown()
        if write_stats:
            tmp = f"{self._stats_path}.tmp{os.getpid()}"
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(json.dumps(self.stats(), indent=2, sort_keys=True) + "\n")
            os.replace(tmp, self._stats_path)

    def __enter__(self) -> KernelBusRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
