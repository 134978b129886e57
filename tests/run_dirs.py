"""Short run directories for the tests that read them (MCAP export, CAN replay), made once per session.

``lockstep_run_dir(factory)`` runs the default scenario for 1 s on the rig in
lockstep (CAN medium or kernel vcan, as ``--can auto`` chooses) and writes
the run directory as ``formation-sil run`` does; ``inprocess_run_dir`` the same
in-process, with the firmware traces as ``formation-sil run --mode inprocess`` writes
them (no ``can/``). Each is made at most once per session, under the
session's ``tmp_path_factory``, whichever test module asks first.
"""

from __future__ import annotations

import dataclasses
import socket
from pathlib import Path

import pytest

from runtime.scenario import load_scenario

_MADE: dict[str, Path] = {}
DURATION_S = 1.0


def _unused_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def lockstep_run_dir(factory: pytest.TempPathFactory) -> Path:
    if "lockstep" not in _MADE:
        from hil.launcher import run_rig
        from hil.rundir import write_run_directory

        out = factory.mktemp("lockstep-run")
        s = load_scenario().with_overrides(duration_s=DURATION_S)
        # MAVLink to a loopback port nobody listens on, not 14550, where another user's ground station
        # might answer (the MCAP tests count what came from the ground: nothing).
        s = s.with_overrides(mavlink=dataclasses.replace(s.mavlink, ground_port=_unused_udp_port()))
        outcome = run_rig(s, "lockstep", out, progress=False)
        assert outcome.failure is None, outcome.failure
        assert outcome.record is not None
        write_run_directory(outcome.record, out, plots=False, truth_written=True)
        _MADE["lockstep"] = out
    return _MADE["lockstep"]


def inprocess_run_dir(factory: pytest.TempPathFactory) -> Path:
    if "inprocess" not in _MADE:
        from hil.inprocess import run_inprocess
        from hil.rundir import write_run_directory

        out = factory.mktemp("inprocess-run")
        scenario = load_scenario().with_overrides(duration_s=DURATION_S)
        write_run_directory(run_inprocess(scenario, progress=False, trace_dir=out), out, plots=False)
        _MADE["inprocess"] = out
    return _MADE["inprocess"]
