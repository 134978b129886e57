"""Real-time scheduling of the rig's processes: SCHED_FIFO priorities, locked memory, CPU affinity.

``formation-sil run --rt-policy fifo`` runs the CAN medium, the plant and
every firmware under Linux's ``SCHED_FIFO`` with the priorities of
:data:`FIFO_PRIORITIES`, their memory locked (``mlockall``), and the
medium and the plant each on a CPU of its own where there are two or more
(:func:`rt_plan`). Each process applies its own settings first thing in
``main`` (:func:`apply_rt_settings`), before it opens a bus or a Zenoh
session, so every thread it starts later (Zenoh's runtime, python-can's)
inherits the policy. The launcher itself (the MAVLink router, the
supervision) stays ``SCHED_OTHER``, but with ``fifo`` the threads of its
Zenoh router (Zenoh's runtime workers, :func:`zenoh_threads`) run under
``SCHED_FIFO`` at :data:`FIFO_PRIORITIES` ``["router"]``, the firmware's,
for the run (:func:`raise_threads`, :func:`lower_threads`): the router is
the network between the robots, and below a saturating set of real-time
processes it ran only when the kernel's RT throttling let ordinary work
run, up to most of a second later. Measured here (30 s, ``--rt-policy
fifo``, the router at the default policy, 2026-12-22): no neighbour state
reached robots 1-3 for 0.7 s, their states were flagged lost for about
100 ticks, and the formation error after 20 s peaked at 6.9 cm against the
2 cm of objective (iii). At the firmware's priority, not above it: in the
firmware's class it waits at most for the cycles queued before it, and it
never preempts a firmware mid-cycle (each preemption costs the preempted
cycle its caches): three interleaved pairs of runs gave overruns of
0.9-3.2 % at 40 against 5.0-6.8 % at 41, both without a lost state (README,
"Real-time runs").

Why this order (:data:`FIFO_PRIORITIES`): the medium is the bus and the
plant is the motor drivers, encoders and physics; on a robot they are
hardware and never wait for the firmware's CPU. Above the firmware, a late
frame or a late plant tick is never the firmware's doing, so the
firmware's timing figures measure the firmware. The medium above the
plant: a frame the plant sends moves on at once (the medium's work per
frame is short) instead of waiting for the plant's tick to end. All stay
below 50, the priority of the kernel's threaded interrupt handlers on a
PREEMPT_RT kernel, so the rig never holds off the kernel's own work; and
``/proc/sys/kernel/sched_rt_runtime_us`` (950000 of each second by
default) keeps 5 % of every CPU for ``SCHED_OTHER`` work (a shell, the
launcher) even if a process of the rig spun.

Memory: ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``: nothing the
process has touched is paged out (the interpreter's code pages included,
which page reclaim can drop and a later tick would then fault in from
disk). ``MCL_ONFAULT`` (Linux 4.4) locks pages as they are first touched
instead of faulting in every mapping at once: measured here, a Python
process with a Zenoh session went from 63 MB to 184 MB resident without it
(each thread's 8 MB stack prefaulted), 1.3 GB for the rig's seven
processes; the working set of a tick is touched during the start-up
barrier, seconds before the first tick.

Permission: ``SCHED_FIFO`` needs ``CAP_SYS_NICE`` or ``RLIMIT_RTPRIO`` at
least the priority (``ulimit -r``); ``mlockall`` needs ``CAP_IPC_LOCK`` or
an ``RLIMIT_MEMLOCK`` above what the process maps. :func:`probe` checks in
a child process (the same interpreter, user, capabilities and limits the
rig's processes will have) before anything is started, and the refusal is
one line (:class:`RtPermissionError`).

Exceptions: :class:`RtError` (a ``ValueError``: bad settings) and
:class:`RtPermissionError` (an ``OSError``: not permitted here).
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import errno
import os
import re
import resource
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

__all__ = [
    "FIFO_PRIORITIES",
    "POLICIES",
    "RtError",
    "RtPermissionError",
    "RtSettings",
    "add_rt_arguments",
    "apply_or_exit",
    "apply_rt_settings",
    "lower_threads",
    "observe",
    "probe",
    "raise_threads",
    "rt_plan",
    "rt_settings_from",
    "zenoh_threads",
]

POLICIES = ("none", "fifo", "fifo-rig")
"""``--rt-policy`` values: ``none`` (the kernel's default, SCHED_OTHER), ``fifo`` (the medium, the plant
and every firmware) or ``fifo-rig`` (the medium and the plant only: the firmware, the code under test,
keeps the default scheduling and competes with the machine's other work as it would with nothing done)."""

FIFO_PRIORITIES = {"medium": 45, "plant": 44, "focus": 42, "router": 40, "firmware": 40}
"""SCHED_FIFO priority of each kind of rig process (1..99, higher runs first); see the module notes.
``focus``: the one firmware a timing test singles out (``--rt-focus``, :func:`firmware_settings`)."""

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4  # <sys/mman.h>


class RtError(ValueError):
    """Invalid real-time settings (a priority out of range, a CPU that does not exist)."""


class RtPermissionError(OSError):
    """The real-time policy is not permitted to this process (EPERM, or a memory-lock limit)."""


@dataclass(frozen=True)
class RtSettings:
    """What one process applies to itself.

    Attributes
    ----------
    priority : int
        SCHED_FIFO priority, 1..99.
    cpus : tuple of int, optional
        CPUs it may run on (``sched_setaffinity``); None: every CPU.
    lock_memory : bool
        ``mlockall`` (see the module notes).
    """

    priority: int
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.priority <= 99:
            raise RtError(f"SCHED_FIFO priority must be in 1..99, got {self.priority}")
        if self.cpus is not None and (not self.cpus or min(self.cpus) < 0):
            raise RtError(f"CPUs must be a non-empty list of CPU numbers >= 0, got {self.cpus}")

    def to_argv(self) -> list[str]:
        """The process arguments that carry these settings (read back by :func:`rt_settings_from`)."""
        argv = ["--rt-priority", str(self.priority)]
        if self.cpus is not None:
            argv += ["--rt-cpus", ",".join(map(str, self.cpus))]
        if not self.lock_memory:
            argv.append("--rt-no-mlock")
        return argv


def rt_plan(policy: str, cpu_count: int | None) -> dict[str, RtSettings | None] | None:
    """Settings per kind of process (``medium``, ``plant``, ``firmware``) and for the launcher's Zenoh
    router threads (``router``) for ``policy``; None for ``none`` (and for the firmware and the router
    with ``fifo-rig``: the default scheduling, as the firmware's own Zenoh threads have then).

    With two or more CPUs the medium runs on the last CPU and the plant on
    the first, each never beside the other: the plant's frames go out on one
    CPU while the medium forwards them on the other, and neither preempts
    the other's tick. The firmware may run on every CPU (five of them on
    two CPUs, they take whichever is free).

    Raises
    ------
    RtError
        For an unknown policy.
    """
    if policy not in POLICIES:
        raise RtError(f"--rt-policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    if policy == "none":
        return None
    n = cpu_count or 1
    pinned = n >= 2
    return {
        "medium": RtSettings(FIFO_PRIORITIES["medium"], (n - 1,) if pinned else None),
        "plant": RtSettings(FIFO_PRIORITIES["plant"], (0,) if pinned else None),
        "firmware": RtSettings(FIFO_PRIORITIES["firmware"], None) if policy == "fifo" else None,
        # threads of the launcher's process: no memory lock (that would be the whole launcher's)
        "router": RtSettings(FIFO_PRIORITIES["router"], None, lock_memory=False) if policy == "fifo" else None,
    }


def firmware_settings(plan: dict[str, RtSettings | None] | None, robot: int, focus: int | None) -> RtSettings | None:
    """Robot ``robot``'s firmware settings under ``plan``: the plan's, or for the firmware under test
    (``focus``, ``--rt-focus``) the same at :data:`FIFO_PRIORITIES` ``["focus"]``, above the other
    firmware and the router, below the plant and the medium.

    Why: the rig's processes want about 70-80 % of two CPUs at 500 Hz, and at one priority the five
    firmware share the queueing (measured: every robot misses the targets of issue 13). Ranked, the
    higher ones keep their deadlines and the lowest starve (priorities 39-43 by robot: robots 3 and
    4 met every target, robot 0 had a third of its ticks without a command). A timing test of one
    firmware raises that one; the others still close the formation around it.

    >>> plan = rt_plan("fifo", 2)
    >>> firmware_settings(plan, 1, focus=1).priority, firmware_settings(plan, 0, focus=1).priority
    (42, 40)
    >>> firmware_settings(None, 1, focus=None) is None
    True
    """
    settings = None if plan is None else plan["firmware"]
    if settings is None or robot != focus:
        return settings
    return dataclasses.replace(settings, priority=FIFO_PRIORITIES["focus"])


_ZENOH_THREAD = re.compile(r"(app|acc|tx|rx|net)-[0-9]+")
"""Zenoh's runtime workers, one tokio runtime per role (application, accept, transmit, receive, network),
as zenoh 1.x names their threads."""


def zenoh_threads() -> list[int]:
    """Thread ids of this process's Zenoh runtime workers (by thread name, ``/proc/self/task``); empty
    before the first Zenoh session of the process opened them."""
    tids = []
    for entry in os.scandir("/proc/self/task"):
        try:
            with open(f"{entry.path}/comm", encoding="utf-8", errors="replace") as comm:
                name = comm.read().strip()
        except OSError:  # ended meanwhile
            continue
        if _ZENOH_THREAD.fullmatch(name):
            tids.append(int(entry.name))
    return sorted(tids)


def raise_threads(tids: list[int], priority: int) -> list[int]:
    """Put threads ``tids`` of this process under SCHED_FIFO at ``priority``; returns those changed (a
    thread that ended meanwhile is skipped). Threads they start later inherit it.

    Raises
    ------
    RtPermissionError
        If SCHED_FIFO is not permitted (nothing is left changed).
    """
    changed: list[int] = []
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            continue
        except PermissionError as exc:
            lower_threads(changed)
            raise _fifo_refused(priority, exc.errno) from None
        changed.append(tid)
    return changed


def lower_threads(tids: list[int]) -> None:
    """Threads ``tids`` of this process back to the default scheduling (SCHED_OTHER), those still there."""
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except ProcessLookupError:
            continue


def _cpu_list(text: str) -> tuple[int, ...]:
    try:
        cpus = tuple(int(c) for c in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected CPU numbers separated by commas, got {text!r}") from None
    return cpus


def add_rt_arguments(parser: argparse.ArgumentParser) -> None:
    """``--rt-priority N [--rt-cpus 0,1] [--rt-no-mlock]`` on a rig process's command line."""
    parser.add_argument("--rt-priority", type=int, metavar="N",
                        help="run under SCHED_FIFO at priority N (1..99), memory locked")
    parser.add_argument("--rt-cpus", type=_cpu_list, metavar="LIST", help="with --rt-priority: CPUs to run on")
    parser.add_argument("--rt-no-mlock", action="store_true", help="with --rt-priority: do not lock memory")


def rt_settings_from(namespace: argparse.Namespace) -> RtSettings | None:
    """The settings :func:`add_rt_arguments` parsed; None without ``--rt-priority``.

    Raises
    ------
    RtError
        If they are invalid, or ``--rt-cpus``/``--rt-no-mlock`` come without ``--rt-priority``.
    """
    if namespace.rt_priority is None:
        if namespace.rt_cpus is not None or namespace.rt_no_mlock:
            raise RtError("--rt-cpus and --rt-no-mlock need --rt-priority")
        return None
    return RtSettings(namespace.rt_priority, namespace.rt_cpus, not namespace.rt_no_mlock)


def _rtprio_limit() -> str:
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)


def _fifo_refused(priority: int, code: int | None) -> RtPermissionError:
    """The one line for a refused SCHED_FIFO: what was refused and what would permit it."""
    return RtPermissionError(code or errno.EPERM,
                             f"SCHED_FIFO at priority {priority} refused (EPERM): needs CAP_SYS_NICE or "
                             f"RLIMIT_RTPRIO >= {priority} (ulimit -r; now {_rtprio_limit()})")


def apply_rt_settings(settings: RtSettings | None) -> None:
    """Apply ``settings`` to the calling process (its main thread, and every thread it starts later).

    Order: the CPUs, the memory lock, then the policy (a process that cannot
    have all of them gets none of the scheduling).

    Raises
    ------
    RtPermissionError
        One line saying what was refused and what would permit it.
    RtError
        If a CPU does not exist.
    """
    if settings is None:
        return
    if settings.cpus is not None:
        missing = set(settings.cpus) - os.sched_getaffinity(0)
        if missing:
            raise RtError(f"CPU {sorted(missing)} is not available to this process "
                          f"(it may run on {sorted(os.sched_getaffinity(0))})")
        os.sched_setaffinity(0, settings.cpus)
    if settings.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
            code = ctypes.get_errno()
            soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
            limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft // 1024} KiB"
            raise RtPermissionError(code, f"mlockall refused ({errno.errorcode.get(code, code)}): needs "
                                          f"CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK (ulimit -l; now {limit})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
    except PermissionError as exc:
        raise _fifo_refused(settings.priority, exc.errno) from None


def probe(settings: RtSettings, timeout_s: float = 30.0) -> str | None:
    """Whether a process started like the rig's may apply ``settings``: None if so, else why not (one line).

    Runs ``python -m runtime.realtime --rt-priority N ...`` with this
    interpreter and environment, which applies them and exits.
    """
    done = subprocess.run([sys.executable, "-m", "runtime.realtime", *settings.to_argv()], capture_output=True,
                          text=True, timeout=timeout_s, stdin=subprocess.DEVNULL, check=False)
    if done.returncode == 0:
        return None
    lines = [line for line in (done.stderr or done.stdout).splitlines() if line.strip()]
    return lines[-1] if lines else f"the probe exited with code {done.returncode}"


def observe(pid: int) -> dict[str, Any]:
    """How process ``pid`` is scheduled now: ``{"policy", "priority", "cpus", "locked_kb", "resident_kb"}``.

    ``policy`` is ``SCHED_FIFO``, ``SCHED_OTHER``, ...; ``locked_kb`` its
    ``VmLck`` (the size of its locked mappings, kB: with ``MCL_ONFAULT``
    more than is resident) and ``resident_kb`` its ``VmRSS``. Raises
    ``ProcessLookupError`` if it is gone.
    """
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}
    policy = os.sched_getscheduler(pid)
    memory: dict[str, int | None] = {"VmLck:": None, "VmRSS:": None}
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as status:
            for line in status:
                if line.split(maxsplit=1)[0] in memory:
                    memory[line.split(maxsplit=1)[0]] = int(line.split()[1])
    except OSError:
        pass
    return {"policy": names.get(policy, str(policy)), "priority": os.sched_getparam(pid).sched_priority,
            "cpus": sorted(os.sched_getaffinity(pid)), "locked_kb": memory["VmLck:"],
            "resident_kb": memory["VmRSS:"]}


def apply_or_exit(settings: RtSettings | None, who: str) -> None:
    """:func:`apply_rt_settings` at a process's start; refused: one line naming ``who`` on stderr, exit 2."""
    try:
        apply_rt_settings(settings)
    except (RtError, RtPermissionError) as exc:
        print(f"{who}: {_reason(exc)}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def _reason(exc: Exception) -> str:
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)


def main(argv: list[str] | None = None) -> int:
    """The probe: apply the settings given to this process, then exit 0; refused: one line, exit 2."""
    parser = argparse.ArgumentParser(prog="python -m runtime.realtime",
                                     description="Check that this process may run under the rig's real-time "
                                                 "settings (applies them, then exits).")
    add_rt_arguments(parser)
    try:
        settings = rt_settings_from(parser.parse_args(argv))
        apply_rt_settings(settings)
    except (RtError, RtPermissionError) as exc:
        print(_reason(exc), file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
