"""Network namespaces for tests and benchmarks of a fleet over several hosts (``formation-sil host``).

:class:`Namespaces` makes namespaces (``lo`` up in each), joins two of them with a veth pair whose
addresses (10.213.X.1 and .2/24) exist only inside them (:meth:`~Namespaces.link`), or any number of
them on one Ethernet segment, a bridge in a namespace of its own with a veth pair to each
(:meth:`~Namespaces.switch`, addresses 10.213.Y.1, .2, ...), starts processes in them (``ip netns
exec``), and removes everything it made, also on failure: the processes it started (SIGTERM, then
SIGKILL, by pid), whatever else still runs inside its namespaces (their descendants, by pid, from
``ip netns pids``), then the namespaces, which take their veth ends and the bridge with them.
:meth:`remove` says what was left behind, for a test to fail on. Needs root (:func:`why_not`).

Exceptions: :class:`NetnsError` (a ``RuntimeError``): an ``ip`` command failed; the message is it
and its error.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


class NetnsError(RuntimeError):
    """An ``ip`` command failed (the message is the command and its error)."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """``ip ARGS``; with ``check``, a failure raises :class:`NetnsError`."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=False)
    if check and done.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {done.stderr.strip()}")
    return done


def why_not() -> str | None:
    """Why namespaces cannot be made here (None: they can; tried with a namespace made and removed)."""
    if shutil.which("ip") is None:
        return "no ip command (iproute2)"
    if os.geteuid() != 0:
        return "making network namespaces needs root"
    probe = f"fsil-{os.getpid()}-probe"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


class Namespaces:
    """The namespaces (and the one veth pair) of one run, the processes started in them, and their removal.

    Names are unique to this process and ``tag`` (at most 5 characters): namespaces ``fsil-PID-TAGx``,
    veth ends of at most 15 characters.
    """

    def __init__(self, tag: str) -> None:
        if len(tag) > 5:
            raise ValueError(f"tag {tag!r}: at most 5 characters (veth names have at most 15)")
        pid = os.getpid()
        self.tag = tag
        self.names: list[str] = []  # the namespaces made, in order
        self._prefix = f"fs{pid % 100000}{tag}"
        self.veths = (f"{self._prefix}a", f"{self._prefix}b")
        self._subnet = 20 + (pid * 7 + sum(map(ord, tag))) % 200  # inside the namespaces only: any will do
        self.addresses = (f"10.213.{self._subnet}.1", f"10.213.{self._subnet}.2")
        self.made_veths: list[str] = []  # every veth end made, for the check that none is left
        self.started: list[subprocess.Popen[bytes]] = []

    def name(self, which: str) -> str:
        return f"fsil-{os.getpid()}-{self.tag}{which}"

    def add(self, which: str) -> str:
        """Make namespace ``which`` with ``lo`` up; its name."""
        ns = self.name(which)
        ip("netns", "add", ns)
        self.names.append(ns)
        ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def link(self, a: str, b: str) -> None:
        """Join namespaces ``a`` and ``b`` with the veth pair, ``addresses[0]`` in ``a``, ``[1]`` in ``b``."""
        self.made_veths += self.veths
        ip("link", "add", self.veths[0], "type", "veth", "peer", "name", self.veths[1])
        for ns, veth, address in zip((a, b), self.veths, self.addresses, strict=True):
            ip("link", "set", veth, "netns", ns)
            ip("-n", ns, "addr", "add", f"{address}/24", "dev", veth)
            ip("-n", ns, "link", "set", veth, "up")

    def switch(self, hosts: Sequence[str]) -> list[tuple[str, str]]:
        """Join namespaces ``hosts`` on one Ethernet segment: a bridge in a namespace of its own
        (``name("sw")``) and a veth pair from each host to it, made inside the namespaces (nothing
        passes through this one). Host i's end has address 10.213.Y.(i+1)/24, Y another subnet than
        :meth:`link`'s. Returns each host's (veth end, address), in the order of ``hosts``."""
        sw = self.add("sw")
        ip("-n", sw, "link", "add", "br0", "type", "bridge")
        ip("-n", sw, "link", "set", "br0", "up")
        subnet = 20 + (self._subnet - 20 + 100) % 200
        ends = []
        for i, ns in enumerate(hosts):
            ours, theirs = f"{self._prefix}h{i}", f"{self._prefix}s{i}"
            self.made_veths += [ours, theirs]
            ip("-n", ns, "link", "add", ours, "type", "veth", "peer", "name", theirs, "netns", sw)
            ip("-n", sw, "link", "set", theirs, "master", "br0")
            ip("-n", sw, "link", "set", theirs, "up")
            address = f"10.213.{subnet}.{i + 1}"
            ip("-n", ns, "addr", "add", f"{address}/24", "dev", ours)
            ip("-n", ns, "link", "set", ours, "up")
            ends.append((ours, address))
        return ends

    def start(self, ns: str, argv: list[str], log: Path,
              env: Mapping[str, str] | None = None) -> subprocess.Popen[bytes]:
        """``python ARGV`` in namespace ``ns`` from the project's root, this process's environment (and
        ``env``) with the project on PYTHONPATH, output to ``log``. The whole environment goes along:
        without this machine's ``OPENBLAS_CORETYPE`` OpenBLAS picked other kernels in a namespace than
        in this process, and a truth differed in the last bits."""
        environ = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1", **(env or {})}
        with open(log, "wb") as sink:
            child = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], stdout=sink,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT, env=environ)
        self.started.append(child)  # ip netns exec execs: this pid becomes the python's
        return child

    def pids(self, ns: str) -> list[int]:
        listed = ip("netns", "pids", ns, check=False)
        return [int(p) for p in listed.stdout.split()] if listed.returncode == 0 else []

    def pids_inside(self) -> list[int]:
        """Every process now running in any of our namespaces."""
        return [pid for ns in self.names for pid in self.pids(ns)]

    def remove(self) -> list[str]:
        """Stop what we started (by pid), whatever still runs in our namespaces, delete them; what was left."""
        left: list[str] = []
        for child in self.started:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
        for child in self.started:
            try:
                child.wait(timeout=20)
            except subprocess.TimeoutExpired:
                left.append(f"pid {child.pid} ignored SIGTERM")
                child.kill()
                child.wait()
        deadline = time.monotonic() + 10
        while (pids := self.pids_inside()) and time.monotonic() < deadline:
            time.sleep(0.1)  # the agents' children end by their lifeline once the agent is gone
        for pid in pids:
            left.append(f"pid {pid} still ran in a namespace after what we started ended")
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for ns in self.names:
            ip("netns", "del", ns, check=False)
        listed = ip("netns", "list", check=False).stdout
        left += [f"namespace {ns} is still there" for ns in self.names if re.search(rf"^{ns}\b", listed, re.M)]
        links = ip("-o", "link", "show", check=False).stdout
        left += [f"veth {v} is still there" for v in self.made_veths if f" {v}@" in links or f" {v}:" in links]
        return left


@contextmanager
def namespaces(tag: str) -> Iterator[Namespaces]:
    """:class:`Namespaces` removed on leaving, also on failure; what was left is reported on stderr."""
    made = Namespaces(tag)
    try:
        yield made
    finally:
        left = made.remove()
        if left:
            print("netns: left behind and removed: " + "; ".join(left), file=sys.stderr)
