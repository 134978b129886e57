"""What the benchmarks that start robot processes share: ending them, and this process's CPU time."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from collections.abc import Iterable, Sequence


def process_cpu_s() -> float:
    """User + system CPU time of this process (all its threads) so far [s]."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def start_robot_processes(module: str, robots: int, router_port: int,
                          extra: Sequence[str]) -> list[subprocess.Popen[str]]:
    """``python -m module --child --port P --robot-id K --robots N *extra`` for K in 0..N-1,
    each with piped stdin (closed to end it) and stdout (its result line)."""
    return [subprocess.Popen([sys.executable, "-m", module, "--child", "--port", str(router_port),
                              "--robot-id", str(k), "--robots", str(robots), *extra],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            for k in range(robots)]


def end_children(procs: Iterable[subprocess.Popen[str]]) -> None:
    """Kill (by pid) every child still running, reap it, and close its pipes: nothing is left behind."""
    for proc in procs:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        for stream in (proc.stdin, proc.stdout):
            if stream is not None:
                stream.close()
