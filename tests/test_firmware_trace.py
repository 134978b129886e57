"""The firmware trace format (``protocols.firmware_trace``) and its writer (``runtime.tracelog``)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from firmware_py.firmware import FirmwareCore, FirmwareOutput, WheelFeedbackSample
from protocols.firmware_trace import (
    TICK_FIELDS,
    TickFlags,
    TraceError,
    decode_trace,
    encode_header,
    encode_neighbours,
    encode_published,
    encode_tick,
)
from protocols.neighbour import NeighbourState, NeighbourStatus
from runtime.fleet import firmware_config
from runtime.scenario import load_scenario
from runtime.tracelog import TraceWriter, read_trace, trace_path


def _state(robot: int, tick: int) -> NeighbourState:
    return NeighbourState(robot_id=robot, tick=tick, stamp_ns=tick * 2_000_000, x_m=1.0 + robot, y_m=-0.5,
                          theta_rad=0.25, hx_m=1.1, hy_m=-0.4, hvx_m_s=0.01, hvy_m_s=-0.02, omega_rad_s=0.003,
                          frame_heading_rad=0.0, frame_rate_rad_s=0.0, status=NeighbourStatus.OK)


def test_records_round_trip_bit_for_bit() -> None:
    values = tuple(float(v) for v in range(13))
    data = (encode_header(3, 2_000_000) + encode_neighbours(7, [_state(0, 6), _state(1, 6)])
            + encode_tick(7, 14_000_000, 123, TickFlags.ARMED | TickFlags.LEFT_SATURATED, values)
            + encode_published(7, _state(3, 7)) + encode_tick(8, 16_000_000, 124, 0, (math.nan,) * 13))
    trace = decode_trace(data)
    assert (trace.robot, trace.period_ns, trace.cut_short_bytes) == (3, 2_000_000, 0)
    assert trace.ticks.tolist() == [7, 8] and trace.t_ns.tolist() == [14_000_000, 16_000_000]
    assert trace.wall_ns.tolist() == [123, 124]
    assert trace.values[0].tolist() == list(values) and math.isnan(trace.field("e_l_m")[1])
    assert trace.flags.tolist() == [TickFlags.ARMED | TickFlags.LEFT_SATURATED, 0]
    assert trace.neighbours == [(7, [_state(0, 6), _state(1, 6)])]
    assert trace.published == [(7, _state(3, 7))]
    assert len(TICK_FIELDS) == trace.values.shape[1] == 13


def test_a_cut_short_trace_keeps_its_whole_records_and_bad_bytes_are_refused() -> None:
    data = encode_header(0, 2_000_000) + b"".join(encode_tick(k, k, 0, 0, (0.0,) * 13) for k in range(5))
    for cut in range(1, 128):
        trace = decode_trace(data[:-cut])
        assert len(trace.ticks) == 4 and trace.cut_short_bytes == 128 - cut
    with pytest.raises(TraceError, match="magic"):
        decode_trace(b"X" * 16)
    with pytest.raises(TraceError, match="record type"):
        decode_trace(encode_header(0, 1) + b"Z" * 10)
    with pytest.raises(TraceError, match="shorter"):
        decode_trace(b"FSIL")


def test_writer_records_the_cores_view(tmp_path: Path) -> None:
    s = load_scenario()
    core = FirmwareCore(firmware_config(s, 1))
    neighbours = {j: _state(j, 0) for j in (0, 2, 3, 4)}
    path = trace_path(tmp_path, 1)
    with TraceWriter(path, 1, s.period_ns) as writer:
        for tick in range(3):
            out = core.step(tick, tick * 0.002, WheelFeedbackSample(10 * tick, 12 * tick, 0.1, 0.1), neighbours)
            writer.tick(core, tick, tick * s.period_ns, out, {**neighbours, 1: _state(1, 0)})  # own state: left out
        writer.published(2, core.published_state())
    trace = read_trace(path)
    assert trace.ticks.tolist() == [0, 1, 2]
    assert [(t, [st.robot_id for st in states]) for t, states in trace.neighbours] == [(0, [0, 2, 3, 4])]
    est = core.own.estimate
    assert trace.values[-1, :5].tolist() == [est.x_m, est.y_m, est.theta_rad, est.v_right_rad_s, est.v_left_rad_s]
    assert trace.field("e_l_m")[-1] == core.formation_errors()["e_l"]
    assert trace.voltages[-1].tolist() == [out.right_v, out.left_v]
    assert trace.published == [(2, core.published_state())]
    assert isinstance(out, FirmwareOutput)


def test_a_killed_writer_leaves_every_tick_it_wrote(tmp_path: Path) -> None:
    """SIGKILL while writing: no user-space buffer is lost (one write per tick on an O_APPEND descriptor)."""
    path = tmp_path / "trace" / "robot0.trace"
    ready = tmp_path / "ready"
    script = textwrap.dedent(f"""
        import pathlib, time
        from runtime.tracelog import TraceWriter
        from protocols.neighbour import NeighbourState, NeighbourStatus
        w = TraceWriter(pathlib.Path({str(path)!r}), 0, 2_000_000)
        for k in range(1000):
            w.published(k, NeighbourState(0, k, 2_000_000 * k, *([0.0] * 10), NeighbourStatus.OK))
        pathlib.Path({str(ready)!r}).write_text("1000")
        time.sleep(60)
    """)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env)
    try:
        deadline = time.monotonic() + 60
        while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready.exists()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    trace = read_trace(path)
    assert [t for t, _ in trace.published] == list(range(1000)) and trace.cut_short_bytes == 0
