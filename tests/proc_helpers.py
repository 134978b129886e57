"""Finding the processes a run started, and the TCP ports they listen on, from /proc."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

_LISTEN = "0A"  # the TCP state LISTEN in /proc/net/tcp


def processes_naming(text: str) -> list[int]:
    """Pids of the processes whose command line holds ``text`` (the rig's children name the run dir)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmdline:
                pids.append(int(entry.name))
    return pids


def listening_ports(pids: list[int]) -> set[int]:
    """TCP ports on which any of ``pids`` holds a listening socket."""
    inodes: set[str] = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue  # gone meanwhile
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            fields = row.split()
            if fields[3] == _LISTEN and fields[9] in inodes:
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def port_is_free(port: int) -> bool:
    """Whether a server could listen on 127.0.0.1:``port`` now (SO_REUSEADDR, as servers bind)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
    return True


def assert_all_gone(pids: dict[str, int], timeout_s: float = 10.0) -> None:
    """Fail (after killing it) if any process of ``pids`` (name -> pid, ones we started) is still
    running ``timeout_s`` from now."""
    deadline = time.monotonic() + timeout_s
    for name, pid in pids.items():
        while True:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            if time.monotonic() > deadline:
                os.kill(pid, 9)
                pytest.fail(f"{name} (pid {pid}) was left running")
            time.sleep(0.05)
