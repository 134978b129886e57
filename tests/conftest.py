"""Fixtures shared by the tests that start processes of their own."""

from __future__ import annotations

import os
import signal
import subprocess

import pytest

REAP_S = 10.0


@pytest.fixture
def started_processes():
    """Processes a test starts (append them); at teardown any still running is killed by its pid
    and reaped, every pipe is closed, and the test fails naming what was left running."""
    procs: list[subprocess.Popen] = []
    yield procs
    alive = [p for p in procs if p.poll() is None]
    for p in alive:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(REAP_S)
    for p in procs:
        for stream in (p.stdout, p.stderr):
            if stream is not None:
                stream.close()
    if alive:
        pytest.fail(f"processes left running (killed): {[p.pid for p in alive]}")
