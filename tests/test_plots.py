"""The timing plot of a rig run, from summary timing and the firmware's sample files."""

from __future__ import annotations

import numpy as np

from hil.plots import write_timing_plot


def _timing(tmp_path, robots: int, mode: str) -> dict:  # noqa: ANN001
    (tmp_path / "timing").mkdir()
    rng = np.random.default_rng(3)
    for k in range(robots):
        np.savez_compressed(tmp_path / "timing" / f"robot{k}_samples.npz",
                            compute=rng.integers(50_000, 400_000, 2000),
                            feedback_to_voltage=rng.integers(100_000, 2_000_000, 2000),
                            wake_lateness=rng.integers(1_000, 900_000, 2000) if mode == "realtime"
                            else np.empty(0, dtype=np.int64))
    return {"plant": {"ticks": 2000, "cpu_s": 1.6},
            "robots": [{"robot": k, "mode": mode, "cpu_s": 0.8} for k in range(robots)],
            "medium": {"cpu_s": 1.2}, "launcher": {"cpu_s": 0.2}}


def test_a_rig_run_gets_a_timing_plot(tmp_path) -> None:  # noqa: ANN001
    path = write_timing_plot(_timing(tmp_path, 3, "realtime"), tmp_path)
    assert path == tmp_path / "timing.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000


def test_lockstep_without_wake_samples_and_missing_sample_files_still_plot(tmp_path) -> None:  # noqa: ANN001
    timing = _timing(tmp_path, 2, "lockstep")
    (tmp_path / "timing" / "robot1_samples.npz").unlink()  # e.g. a firmware that was killed
    assert write_timing_plot(timing, tmp_path) == tmp_path / "timing.png"


def test_an_in_process_run_has_no_timing_plot(tmp_path) -> None:  # noqa: ANN001
    assert write_timing_plot({}, tmp_path) is None
    assert not (tmp_path / "timing.png").exists()
