"""Time RobotCanCodec against cantools on the same frames, in the same run.

Run ``python -m tools.bench_codec [--number N] [--repeat R]``. For every
frame of ``protocols/robot.dbc`` it prints microseconds per call of:

- ``ours enc``: ``RobotCanCodec.encode`` (typed message in; range checks,
  quantisation, CRC computed);
- ``ours dec``: ``RobotCanCodec.decode`` (length and CRC checked, typed
  message out);
- ``cantools enc`` / ``cantools dec``: ``Database.encode_message`` (strict,
  CRC value handed in precomputed) and ``Database.decode_message`` (no CRC
  check) with the same signal values;

and the ratios cantools/ours. The best of ``--repeat`` runs is reported.
Before timing, it checks that both give the same bytes.

Then the bus-load meter's bit count (``protocols.busload.can_frame_bits``,
what the vcan medium runs on every frame) on the same frames, as this
process imports it (compiled where the build is) and from its ``.py``
source, after checking that both count the same bits.
"""

from __future__ import annotations

import argparse
import importlib.util
import platform
import timeit
from collections.abc import Callable
from functools import partial

import cantools

import formation_sil_native
import protocols.busload
from protocols.can_codec import (
    CanMessage,
    DriverFault,
    DriverState,
    DriverStatus,
    RobotCanCodec,
    Sync,
    VoltageCommand,
    Wheel,
    WheelFeedback,
)


def sample_frames() -> list[tuple[str, CanMessage, dict[str, float]]]:
    """One typed message per DBC frame, with the same values as cantools signals."""
    faults = DriverFault.OVER_CURRENT | DriverFault.BAD_COMMAND
    status = {"state": 1, "fault_watchdog_timeout": 0, "fault_over_current": 1,
              "fault_under_voltage": 0, "fault_bad_command": 1, "bus_voltage": 24.37,
              "rejected_commands": 3, "counter": 9}
    return [
        ("Sync", Sync(123_456, 246_912_000), {"tick": 123_456, "sim_time_us": 246_912_000}),
        ("MotorVoltageCmd", VoltageCommand(3.217, -11.5, 17, True),
         {"voltage_right": 3.217, "voltage_left": -11.5, "counter": 17, "enable": 1}),
        ("WheelFeedbackRight", WheelFeedback(Wheel.RIGHT, -1_234_567, 1.25, 200),
         {"encoder_counts": -1_234_567, "current": 1.25, "counter": 200}),
        ("WheelFeedbackLeft", WheelFeedback(Wheel.LEFT, 7_654_321, -0.732, 201),
         {"encoder_counts": 7_654_321, "current": -0.732, "counter": 201}),
        ("DriverStatusRight", DriverStatus(Wheel.RIGHT, DriverState.RUNNING, faults, 24.37, 3, 9),
         status),
        ("DriverStatusLeft", DriverStatus(Wheel.LEFT, DriverState.RUNNING, faults, 24.37, 3, 9),
         status),
    ]


def best_us(call: Callable[[], object], number: int, repeat: int) -> float:
    """Best time of one call over ``repeat`` runs of ``number`` calls [us]."""
    return min(timeit.repeat(call, number=number, repeat=repeat)) / number * 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=20_000, help="calls per run")
    parser.add_argument("--repeat", type=int, default=5, help="runs; the best is reported")
    args = parser.parse_args(argv)

    codec = RobotCanCodec.load_file()
    db = codec.database
    print(f"Python {platform.python_version()}, cantools {cantools.__version__}; "
          f"best of {args.repeat} x {args.number} calls, us per call")
    header = ("frame", "ours enc", "ours dec", "cantools enc", "cantools dec", "enc x", "dec x")
    print(f"{header[0]:<20}" + "".join(f"{title:>14}" for title in header[1:]))
    totals = [0.0, 0.0, 0.0, 0.0]
    for name, message, signals in sample_frames():
        frame_id, data = codec.encode(message)
        if name != "Sync":
            signals = {**signals, "crc": data[-1]}
        if bytes(db.encode_message(frame_id, signals)) != data:
            raise SystemExit(f"{name}: codec and cantools disagree on the bytes")
        figures = [
            best_us(partial(codec.encode, message), args.number, args.repeat),
            best_us(partial(codec.decode, frame_id, data), args.number, args.repeat),
            best_us(partial(db.encode_message, frame_id, signals), args.number, args.repeat),
            best_us(partial(db.decode_message, frame_id, data), args.number, args.repeat),
        ]
        totals = [total + figure for total, figure in zip(totals, figures, strict=True)]
        print(f"{name:<20}" + "".join(f"{figure:>14.2f}" for figure in figures)
              + f"{figures[2] / figures[0]:>13.1f}x{figures[3] / figures[1]:>13.1f}x")
    count = len(sample_frames())
    means = [total / count for total in totals]
    print(f"{'mean':<20}" + "".join(f"{figure:>14.2f}" for figure in means)
          + f"{means[2] / means[0]:>13.1f}x{means[3] / means[1]:>13.1f}x")
    frames = [codec.encode(message) for _, message, _ in sample_frames()]
    bench_bit_count([(frame_id, data, codec.is_extended(frame_id)) for frame_id, data in frames],
                    args.number, args.repeat)


def _busload_from_source() -> object:
    """``protocols.busload`` loaded from its ``.py`` file under another name (never the extension)."""
    path = formation_sil_native.source_path("protocols.busload")
    spec = importlib.util.spec_from_file_location("_busload_source", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench_bit_count(frames: list[tuple[int, bytes, bool]], number: int, repeat: int) -> None:
    """us per frame of the bus-load bit count, as imported and from the source."""
    source = _busload_from_source()
    imported = protocols.busload.can_frame_bits
    from_source = source.can_frame_bits  # type: ignore[attr-defined]
    if [imported(*f) for f in frames] != [from_source(*f) for f in frames]:
        raise SystemExit("protocols.busload: the imported and the source bit counts disagree")

    def count(function: Callable[[int, bytes, bool], int]) -> Callable[[], object]:
        return lambda: [function(*f) for f in frames]

    figures = [best_us(count(f), number // 10 or 1, repeat) / len(frames) for f in (imported, from_source)]
    print(f"\nbus-load bit count (protocols.busload.can_frame_bits), us per frame over these {len(frames)} frames: "
          f"as imported ({formation_sil_native.status()}) {figures[0]:.2f}, from the source {figures[1]:.2f} "
          f"({figures[1] / figures[0]:.1f}x)")


if __name__ == "__main__":
    main()
