"""The VESC driver profile on the rig: lockstep equals in-process bit for bit, candump logs decode with vesc.dbc."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from mcap.reader import SeekingReader
from mcap_protobuf.decoder import DecoderFactory
from proc_helpers import assert_all_gone

from hil.canlog import decode_log, read_candump
from hil.inprocess import run_inprocess
from hil.launcher import run_rig
from hil.mcap_export import write_mcap
from hil.rundir import write_run_directory
from protocols.vesc_codec import VescCanCodec
from runtime.scenario import load_scenario

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]
CODEC = VescCanCodec.load_file()


def test_vesc_lockstep_matches_inprocess_and_its_candump_logs_decode_with_the_vesc_dbc(tmp_path) -> None:  # noqa: ANN001
    s = load_scenario().with_overrides(duration_s=0.6, driver_profile="vesc")
    outcome = run_rig(s, "lockstep", tmp_path, progress=False)
    assert_all_gone(outcome.children)
    assert outcome.failure is None, outcome.failure
    reference = run_inprocess(s, progress=False)
    assert outcome.record is not None
    assert np.array_equal(outcome.record.truth, reference.truth)  # bit for bit
    assert [r["output_digest"] for r in outcome.record.timing["robots"]] == \
        [f["output_digest"] for f in reference.firmware_stats]
    assert all(r["bad_frames"] == 0 for r in outcome.record.timing["robots"])
    status_4_ticks = len(range(0, s.ticks, 10))  # STATUS_4 at 50 Hz of the 500 Hz ticks
    for k in range(s.robot_count):
        log = tmp_path / "can" / f"vcan{k}.log"
        result = decode_log(log, CODEC)
        assert result.undecodable == 0
        for side in ("Right", "Left"):
            assert result.counts[f"VescSetDuty{side}"] == s.ticks  # one duty command per wheel per tick
            assert result.counts[f"VescStatus{side}"] == result.counts[f"VescStatus5{side}"] == s.ticks
            assert result.counts[f"VescStatus4{side}"] == status_4_ticks
        assert result.counts["Sync"] == s.ticks
        frames = read_candump(log)
        assert all(m.is_extended_id == (m.arbitration_id != CODEC.ids.sync) for m in frames)
    # The MCAP export decodes the VESC frames with vesc.dbc too, each on the simulated axis.
    write_run_directory(outcome.record, tmp_path, plots=False, truth_written=True)
    topics: Counter[str] = Counter()
    with open(write_mcap(tmp_path), "rb") as f:
        reader = SeekingReader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, decoded in reader.iter_decoded_messages():
            topics[channel.topic] += 1
            if channel.topic == "/can/vcan1/raw":
                assert decoded.decode_error == "", decoded
    assert topics["/can/vcan1/VescStatusRight"] == topics["/can/vcan1/VescSetDutyLeft"] == s.ticks
    assert topics["/can/vcan1/VescStatus4Left"] == status_4_ticks


def test_vesc_real_time_run_sends_and_decodes(tmp_path) -> None:  # noqa: ANN001
    s = load_scenario().with_overrides(duration_s=1.0, driver_profile="vesc")
    outcome = run_rig(s, "realtime", tmp_path, progress=False)
    assert_all_gone(outcome.children)
    assert outcome.failure is None, outcome.failure
    assert outcome.record is not None
    assert all(r["bad_frames"] == 0 and r["non_finite_outputs"] == 0 for r in outcome.record.timing["robots"])
    for k in range(s.robot_count):
        result = decode_log(tmp_path / "can" / f"vcan{k}.log", CODEC)
        assert result.undecodable == 0
        assert result.counts["Sync"] == result.counts["VescStatus5Left"] == s.ticks  # the plant never skips a tick
        # The firmware sends both wheels' duty in every cycle it runs (a loaded machine skips some).
        assert result.counts["VescSetDutyRight"] == result.counts["VescSetDutyLeft"] > 0
