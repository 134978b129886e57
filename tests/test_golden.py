"""Golden ground truth: the first second of the default scenario, every 10th tick.

Catches unintended changes to the law, the plant or the wiring. After an
intended change, regenerate with::

    python tests/test_golden.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.inprocess import run_inprocess
from hil.rundir import read_truth_csv, write_truth_csv
from plant.simulator import truth_columns
from runtime.scenario import load_scenario

GOLDEN = Path(__file__).with_name("golden") / "default_seed1_first_second.csv"


def _sample() -> np.ndarray:
    s = load_scenario().with_overrides(duration_s=1.0)
    return run_inprocess(s, progress=False).truth[::10]


def test_first_second_of_the_default_scenario_matches_the_golden_truth() -> None:
    columns, golden = read_truth_csv(GOLDEN)  # the run directory's truth.csv format
    assert columns == truth_columns(5)
    sample = _sample()
    assert sample.shape == golden.shape
    # Loose enough for another CPU's last-bit rounding to flip a sensor quantisation step now
    # and then (0.1 mm, 0.1 mA, 0.1 mV), tight enough to catch any change of behaviour.
    assert np.allclose(sample, golden, rtol=1e-6, atol=1e-4), np.abs(sample - golden).max()


if __name__ == "__main__":
    write_truth_csv(GOLDEN, truth_columns(5), _sample())
    print(f"wrote {GOLDEN}")
