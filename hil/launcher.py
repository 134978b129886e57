"""The launcher: starts, supervises and stops the rig's processes, and records the run.

``run_rig`` starts the userspace CAN medium (where the kernel has no vcan),
hosts the Zenoh router on loopback, starts the plant and one firmware per
robot, shows progress, and supervises: a process that dies ends the run
with a message naming it (after a short grace period, so the plant's
driver watchdog can be seen acting), everything else is stopped, logs are
kept. Ctrl-C, SIGTERM and SIGHUP stop everything cleanly (the caller turns them into
``Interrupted``: ``runtime.lifeline.interrupt_on_signals``), and every child also ends by itself when
the launcher dies, SIGKILL included (``runtime.lifeline.Lifeline``). The run directory is the same as
in-process, plus ``can/`` (one candump log per bus), ``logs/``,
``timing/``, ``trace/`` (each firmware's trace) and, with MAVLink on,
``mavlink/`` (the router's tlogs).

Zenoh security (on by default, ``zenoh_security``): the router requires a
user and password of every session and enforces access control (each
robot publishes only its own state and liveliness keys, the plant
nothing; ``runtime.zenoh_setup``). The credentials are made per run and
written into a private temporary directory (mode 0700, files 0600), not
into the run directory: users share and archive run directories, and a
password there would outlive the run. The directory is removed when the
run ends; each child is given the path of its own file only
(``--zenoh-credentials``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from hil.inprocess import RunRecord
from hil.mavlink_router import MavlinkRouter
from hil.progress import Progress
from hil.rundir import read_truth_csv
from runtime.canbus import vcan_available
from runtime.faults import CRASH_EXIT_CODE, CrashSchedule
from runtime.lifeline import Interrupted, Lifeline
from runtime.realtime import (
    RtError,
    RtPermissionError,
    RtSettings,
    firmware_settings,
    lower_threads,
    observe,
    probe,
    raise_threads,
    rt_plan,
    zenoh_threads,
)
from runtime.rigargs import COMMAND_TIMEOUT_S, READY_TIMEOUT_S, RigArgs
from runtime.scenario import Scenario
from runtime.timing import machine_stalls
from runtime.tracelog import read_traces
from runtime.zenoh_setup import (
    PLANT_PRINCIPAL,
    CredentialFiles,
    RigCredentials,
    RouterSecurity,
    ZenohRouter,
    robot_principal,
    write_credentials,
)

START_TIMEOUT_S = 30.0
DEATH_GRACE_SIM_S = 0.2  # simulated time the plant runs on after a process died (> 50 ms watchdog)
DEATH_GRACE_WALL_S = 5.0
EXIT_TIMEOUT_S = 15.0


class RigError(RuntimeError):
    """The rig could not run, or a process died; the message names it."""


class RigSetupError(RigError):
    """The rig cannot start as asked (bad input, nothing was started or written)."""


def use_kernel_can(can: str, robot_count: int, robots: Sequence[int] | None = None) -> bool:
    """Whether the buses are the kernel's ``vcanN`` (True) or the userspace medium.

    ``can``: ``auto`` (the kernel's when every ``vcan0..vcanN-1`` exists),
    ``medium`` or ``socketcan``. ``robots``: only these robots' buses (a host of a fleet), by
    default ``0 .. robot_count - 1``.

    Raises
    ------
    RigSetupError
        On ``socketcan`` when the kernel lacks one of the interfaces, or an unknown ``can``.
    """
    if can not in ("auto", "medium", "socketcan"):
        raise RigSetupError(f"--can must be auto, medium or socketcan, got {can!r}")
    if can == "medium":
        return False
    ids = list(range(robot_count)) if robots is None else list(robots)
    present = all(vcan_available(f"vcan{k}") for k in ids)
    if can == "socketcan" and not present:
        names = f"vcan0..vcan{robot_count - 1}" if robots is None else ", ".join(f"vcan{k}" for k in ids)
        raise RigSetupError(f"--can socketcan needs {names} in the kernel "
                            "(see the README for how to create them; --can medium works without)")
    return present


@dataclass
class _Child:
    name: str
    popen: subprocess.Popen[bytes]
    log: IO[bytes]

    @property
    def pid(self) -> int:
        return self.popen.pid


@dataclass
class RigOutcome:
    """How a rig run ended: the record, and what went wrong (None when all went well)."""

    record: RunRecord | None
    failure: str | None = None
    interrupted: int = 0  # the signal that stopped the run (SIGINT, SIGTERM, SIGHUP), 0: none
    children: dict[str, int] = field(default_factory=dict)  # name -> pid
    mavlink_router: dict[str, Any] | None = None  # the router's counters
    restarts: list[int] = field(default_factory=list)  # per robot: firmware restarted after an injected crash
    scheduling: dict[str, Any] | None = None  # --rt-policy: the plan, and each process's as seen while it ran


def _spawn(name: str, argv: list[str], logs: Path, lifeline: Lifeline, stdout_pipe: bool = False) -> _Child:
    log = open(logs / f"{name}.log", "wb")  # noqa: SIM115 - closed by _stop_all
    popen = subprocess.Popen(
        [sys.executable, *argv], stdout=subprocess.PIPE if stdout_pipe else log, stderr=log,
        stdin=subprocess.DEVNULL, start_new_session=True,  # Ctrl-C reaches the launcher only
        env={**os.environ, "PYTHONUNBUFFERED": "1", **lifeline.env()}, pass_fds=(lifeline.read_fd,),
    )
    return _Child(name, popen, log)


def _stop_all(children: list[_Child], timeout_s: float = EXIT_TIMEOUT_S) -> None:
    """SIGTERM each child we started (by pid), wait, then SIGKILL what is left; close logs.

    The plant first, and alone: it finishes its tick and writes truth.csv, which needs its buses;
    stopped together with the CAN medium, it was seen to lose them mid-tick (connection reset)
    and die before writing anything (a SIGHUP'd run on a loaded machine)."""
    deadline = time.monotonic() + timeout_s
    plant = [c for c in children if c.name == "plant"]
    for group in (plant, [c for c in children if c.name != "plant"]):
        for child in group:
            if child.popen.poll() is None:
                child.popen.send_signal(signal.SIGTERM)
        for child in group:
            try:
                child.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.popen.kill()
                child.popen.wait()
    for child in children:
        child.log.close()  # a second call (the outer stop) does nothing


def _start_medium(run_dir: Path, logs: Path, lifeline: Lifeline, rt: RtSettings | None = None) -> tuple[_Child, int]:
    ready = run_dir / "can" / ".medium-port"
    child = _spawn("vcan_medium", ["-m", "hil.vcan_medium", "--host", "127.0.0.1", "--port", "0",
                                   "--ready-file", str(ready), "--stats-file", str(run_dir / "can" / "bus_stats.json"),
                                   "--timing-file", str(run_dir / "timing" / "medium.json"),
                                   "--log-dir", str(run_dir / "can"), *(rt.to_argv() if rt else [])], logs, lifeline)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if child.popen.poll() is not None:
            raise RigError(f"the CAN medium exited at start (code {child.popen.returncode}); see {logs}")
        if ready.exists() and ready.read_text().strip():
            port = int(ready.read_text().strip())
            ready.unlink()
            return child, port
        time.sleep(0.02)
    raise RigError("the CAN medium did not start within 30 s")


def _pump_lines(stream: IO[bytes], into: queue.Queue[str], copy: IO[bytes]) -> None:
    """Thread: hand the plant's stdout lines to the supervisor, copying them to its log."""
    for raw in iter(stream.readline, b""):
        copy.write(raw)
        copy.flush()
        into.put(raw.decode(errors="replace").strip())
    into.put("EOF")


@dataclass(frozen=True)
class RigPorts:
    """Where a running rig can be reached on loopback (for fault injection and tools)."""

    can_port: int | None  # the socketcand medium, None on kernel vcan
    router_port: int  # Zenoh
    mavlink_vehicle_port: int | None = None  # the MAVLink router's vehicle side
    # principal ("plant", "robot0", ..) -> its Zenoh credentials file; None: the router has no security
    zenoh_credentials: Mapping[str, Path] | None = None


def check_rig_faults(scenario: Scenario, mode: str) -> None:
    """Refuse injected faults the mode cannot have: a crash needs lockstep.

    Raises
    ------
    RigSetupError
        Naming the fault's key.
    """
    crash = scenario.faults_of("crash")
    if crash and mode != "lockstep":
        raise RigSetupError(f"scenario key 'faults[{crash[0].index}].kind' = \"crash\" needs --mode lockstep (a "
                            "restarted firmware rejoins at its restart tick; real time has no such tick)")


def _observe_threads(tids: list[int]) -> dict[str, Any]:
    """How this process's threads ``tids`` are scheduled: ``{"threads", "policies", "priorities"}``."""
    seen = []
    for tid in tids:
        try:
            seen.append(observe(tid))
        except (ProcessLookupError, PermissionError):
            continue
    return {"threads": len(seen), "policies": sorted({s["policy"] for s in seen}),
            "priorities": sorted({s["priority"] for s in seen})}


def check_rt_focus(focus: int | None, policy: str, mode: str, robots: Sequence[int]) -> None:
    """``--rt-focus K``: a robot of this run (of this host's), with ``--rt-policy fifo`` in real time."""
    if focus is None:
        return
    if policy != "fifo" or mode != "realtime":
        raise RigSetupError(f"--rt-focus {focus} needs --mode realtime and --rt-policy fifo (it raises that "
                            f"robot's firmware above the others'), got --mode {mode} --rt-policy {policy}")
    if focus not in robots:
        raise RigSetupError(f"--rt-focus {focus}: not a robot of this run (robots {', '.join(map(str, robots))})")


def check_rt_policy(policy: str) -> dict[str, RtSettings | None] | None:
    """The real-time plan of ``--rt-policy`` (``runtime.realtime.rt_plan``), checked in a child
    process like the rig's (same user, capabilities and limits) before anything starts.

    Raises
    ------
    RigSetupError
        One line: the policy is unknown, or not permitted here and why.
    """
    try:
        plan = rt_plan(policy, os.cpu_count())
    except RtError as exc:
        raise RigSetupError(str(exc)) from None
    if plan is None:
        return None
    planned = [s for s in plan.values() if s is not None]
    strictest = max(planned, key=lambda settings: settings.priority)  # the others need no more
    refused = probe(RtSettings(strictest.priority, None, any(s.lock_memory for s in planned)))
    if refused is not None:
        raise RigSetupError(f"--rt-policy {policy} is not permitted here: {refused}")
    return plan


def run_rig(scenario: Scenario, mode: str, out: Path, *, progress: bool = True, can: str = "auto",
            kill_robot_at: tuple[int, float] | None = None,
            on_started: Callable[[RigPorts], None] | None = None,
            ready_timeout_s: float = READY_TIMEOUT_S, command_timeout_s: float = COMMAND_TIMEOUT_S,
            zenoh_security: bool = True, rt_policy: str = "none", robots: Sequence[int] | None = None,
            router: ZenohRouter | None = None, fleet_start: str | None = None,
            on_progress: Callable[[float], None] | None = None, rt_focus: int | None = None) -> RigOutcome:
    """Run ``scenario`` as separate processes in ``mode`` (lockstep or realtime).

    ``can``: ``auto`` (kernel vcan if every ``vcanN`` exists, else the
    userspace medium), ``medium`` or ``socketcan``. ``kill_robot_at`` =
    ``(robot, t_s)`` kills that robot's firmware when the plant reaches
    ``t_s`` (fault injection, for tests and demonstrations). ``on_started``
    is called with the ports once every process has been started.
    ``ready_timeout_s``: how long [s, wall] plant and firmware wait at the
    start-up barrier for every robot (longer on a slow machine: a guest
    under software emulation takes minutes to start the rig);
    ``command_timeout_s``: lockstep, how long [s, wall] the plant waits for
    a robot's command before it marks the robot dead (a guest's first ticks
    took longer than the default 2 s). ``zenoh_security``: the Zenoh router
    authenticates every session and enforces access control (see the module
    docstring); False only to measure what that costs (``tools.bench_rig``).
    ``rt_policy``: ``none`` (the default scheduling), ``fifo`` (``runtime.realtime``: the medium,
    the plant and every firmware under SCHED_FIFO, memory locked, pinned where it helps) or
    ``fifo-rig`` (the medium and the plant only); refused
    before anything starts where it is not permitted (``RigSetupError``). ``rt_focus``, with ``fifo``
    in real time: the robot whose firmware a timing test singles out, run above the other firmware
    (``runtime.realtime.firmware_settings``).

    A host of a fleet spread over several hosts (``hil.host``): ``robots``, the robots it runs (the plant
    of those robots' drivers and buses, their firmware; by default all), and ``router``, the host's
    Zenoh router, opened by the caller (linked to the other hosts' routers) and left open; the
    run's own security is then off (``zenoh_security`` must be False: the caller's router has none).
    ``fleet_start``, such a host in real time: its plant announces (``"announce"``, the coordinator's)
    or follows (``"follow"``) the fleet's start instant (``runtime.fleet_start``); ``on_progress`` is
    called with the plant's simulated time [s] at each of its progress lines (a few a second).
    """
    n = scenario.robot_count
    local = list(range(n)) if robots is None else sorted(robots)
    if not local or not all(0 <= k < n for k in local) or len(set(local)) != len(local):
        raise RigSetupError(f"robots {robots}: distinct robots of the scenario's 0..{n - 1} expected")
    if router is not None and zenoh_security:
        raise RigSetupError("a router of the caller's has no run credentials: zenoh_security=False with router")
    if fleet_start is not None and (mode != "realtime" or fleet_start not in ("announce", "follow")):
        raise RigSetupError(f"fleet_start {fleet_start!r}: announce or follow, in real time only")
    use_kernel = use_kernel_can(can, n, local)  # before anything is written
    if kill_robot_at is not None and not (kill_robot_at[0] in local and kill_robot_at[1] >= 0.0):
        raise RigSetupError(f"kill_robot_at needs a robot of {local} and a time >= 0 s, got {kill_robot_at}")
    check_rig_faults(scenario, mode)
    check_rt_focus(rt_focus, rt_policy, mode, local)
    plan = check_rt_policy(rt_policy)
    crashes = CrashSchedule(scenario)
    outcome_restarts = [0] * n
    for sub in ("can", "logs", "timing"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(scenario.to_toml(), encoding="utf-8")
    logs = out / "logs"
    children: list[_Child] = []
    recorder = None
    mavlink_router: MavlinkRouter | None = None
    launcher_cpu_s: float | None = None
    start = time.monotonic()
    outcome = RigOutcome(record=None)
    lifeline = Lifeline()
    secrets_dir: Path | None = None
    try:
        credential_files: CredentialFiles | None = None
        security: RouterSecurity | None = None
        if zenoh_security:
            # private to this user (mkdtemp makes it 0700), on this machine, removed at the end
            secrets_dir = Path(tempfile.mkdtemp(prefix="formation-sil-zenoh-"))
            credentials = RigCredentials.generate(n)
            credential_files = write_credentials(credentials, secrets_dir)
            security = RouterSecurity.of(credentials, credential_files)
        if use_kernel:
            from hil.canlog import KernelBusRecorder

            recorder = KernelBusRecorder([f"vcan{k}" for k in local], out / "can")
            can_port = None
        else:
            medium, can_port = _start_medium(out, logs, lifeline, plan["medium"] if plan else None)
            children.append(medium)
        if scenario.mavlink.enabled:
            # One router between every vehicle and the ground stations (rig.md, MAVLink routing).
            mavlink_router = MavlinkRouter(ground_port=scenario.mavlink.ground_port,
                                           tlog_dir=out / "mavlink").start()
        with nullcontext(router) if router is not None else ZenohRouter(security=security) as hub:
            router_rt = plan["router"] if plan else None
            try:
                if router_rt is not None:  # the router's threads at the firmware's priority (runtime.realtime)
                    try:
                        raise_threads(zenoh_threads(), router_rt.priority)
                    except RtPermissionError as exc:
                        raise RigSetupError(f"--rt-policy {rt_policy}: the Zenoh router's threads: "
                                            f"{exc.strerror}") from None
                args = RigArgs(scenario=out / "scenario.toml", run_dir=out, mode=mode, router_port=hub.port,
                               can_interface="socketcan" if use_kernel else "socketcand", can_port=can_port,
                               channel_prefix="vcan",
                               mavlink_port=mavlink_router.vehicle_port if mavlink_router else None,
                               ready_timeout_s=ready_timeout_s, command_timeout_s=command_timeout_s)

                def argv_of(principal: str, **changes: object) -> list[str]:
                    own = credential_files.by_principal[principal] if credential_files else None
                    return RigArgs(**{**args.__dict__, **changes, "zenoh_credentials": own}).to_argv()

                plant_rt = plan["plant"] if plan else None
                firmware = {k: _spawn(f"robot{k}", ["-m", "firmware_py.process",
                                                    *argv_of(robot_principal(k), robot=k,
                                                             rt=firmware_settings(plan, k, rt_focus))],
                                      logs, lifeline) for k in local}
                children.extend(firmware.values())
                subset = None if robots is None else tuple(local)
                plant = _spawn("plant", ["-m", "plant.process", *argv_of(PLANT_PRINCIPAL, rt=plant_rt, robots=subset,
                                                                         fleet_start=fleet_start)],
                               logs, lifeline, stdout_pipe=True)
                children.append(plant)
                outcome.children = {c.name: c.pid for c in children}
                if on_started is not None:
                    on_started(RigPorts(can_port, hub.port,
                                        mavlink_router.vehicle_port if mavlink_router else None,
                                        credential_files.by_principal if credential_files else None))
                lines: queue.Queue[str] = queue.Queue()
                assert plant.popen.stdout is not None
                threading.Thread(target=_pump_lines, args=(plant.popen.stdout, lines, plant.log), daemon=True).start()
                cpu_start = time.process_time()
                medium_children = [c for c in children if c.name == "vcan_medium"]

                def restart(k: int) -> _Child:
                    """The launcher's supervision policy "on-failure": start the crashed firmware again."""
                    outcome_restarts[k] += 1
                    child = _spawn(f"robot{k}-restart{outcome_restarts[k]}",
                                   ["-m", "firmware_py.process",
                                    *argv_of(robot_principal(k), robot=k, restart=True,
                                             rt=firmware_settings(plan, k, rt_focus))],
                                   logs, lifeline)
                    children.append(child)
                    outcome.children[child.name] = child.pid
                    return child

                def observe_scheduling() -> None:
                    """Once the rig runs: how each process is scheduled (what --rt-policy did)."""
                    seen: dict[str, Any] = {}
                    for child in list(children):
                        try:
                            seen[child.name] = observe(child.pid)
                        except (ProcessLookupError, PermissionError):
                            seen[child.name] = None  # gone meanwhile
                    if router_rt is not None:  # and the router's threads Zenoh started since (its
                        raise_threads(zenoh_threads(), router_rt.priority)  # runtimes start as links come)
                    outcome.scheduling = {"policy": rt_policy, "focus": rt_focus, "observed": seen,
                                          "zenoh_router_threads": _observe_threads(zenoh_threads()),
                                          "plan": None if plan is None else {
                                              role: None if s is None else dataclasses.asdict(s)
                                              for role, s in plan.items()}}

                outcome.failure = _supervise(scenario, plant, firmware, medium_children, lines, progress,
                                             kill_robot_at, crashes, restart, on_running=observe_scheduling,
                                             on_progress=on_progress)
                # Its routers (Zenoh, MAVLink) and the supervision, while the rig ran.
                launcher_cpu_s = time.process_time() - cpu_start
            finally:
                # Stopped while their router still runs, however the run ended: a process whose
                # router is gone can hang closing its Zenoh session past the stop timeout (the likely
                # cause of a SIGTERMed run on a loaded machine that lost its truth.csv).
                _stop_all(children)
                if router_rt is not None:  # this process as it was (a test's, a benchmark's, an agent's)
                    lower_threads(zenoh_threads())
    except KeyboardInterrupt as exc:
        how = exc if isinstance(exc, Interrupted) else Interrupted(signal.SIGINT)
        outcome.interrupted = how.signum
        outcome.failure = f"interrupted ({'Ctrl-C' if how.signum == signal.SIGINT else how.name}): " \
                          "every process was stopped"
    finally:
        _stop_all(children)
        lifeline.close()
        if recorder is not None:
            recorder.stop()
        if mavlink_router is not None:
            outcome.mavlink_router = mavlink_router.stats().as_dict()
            mavlink_router.stop()
        if secrets_dir is not None:
            shutil.rmtree(secrets_dir, ignore_errors=True)  # every process that read it is stopped
    outcome.restarts = outcome_restarts
    total_wall = time.monotonic() - start
    if launcher_cpu_s is not None:
        (out / "timing").mkdir(exist_ok=True)
        # the CPUs the rig's processes could run on: the machine-load check of the timing verdict
        (out / "timing" / "launcher.json").write_text(
            json.dumps({"cpu_s": launcher_cpu_s, "cpus": len(os.sched_getaffinity(0))}) + "\n")
    if outcome.scheduling is not None:
        (out / "timing").mkdir(exist_ok=True)
        (out / "timing" / "scheduling.json").write_text(json.dumps(outcome.scheduling, indent=2) + "\n")
    truth_path = out / "truth.csv"
    if truth_path.exists():
        columns, truth = read_truth_csv(truth_path, robots=None if robots is None else local)
        timing = collect_timing(out, scenario)
        timing["total_wall_s"] = total_wall  # with start-up and shutdown of every process
        if crashes.crashes:
            timing["restarts"] = outcome_restarts
        plant_timing = timing.get("plant")
        # The run's wall time is the plant's stepping time, from SYNC(0) to its last tick.
        wall = (float(plant_timing["wall_s"]) if isinstance(plant_timing, dict) and plant_timing.get("wall_s")
                else total_wall)
        outcome.record = RunRecord(scenario=scenario, mode=mode, truth=truth, columns=columns, wall_s=wall,
                                   timing=timing)
    elif outcome.failure is None:
        outcome.failure = f"the plant wrote no truth.csv; see {logs}"
    return outcome


def _supervise(scenario: Scenario, plant: _Child, firmware: dict[int, _Child], others: list[_Child],
               lines: queue.Queue[str], show: bool, kill_robot_at: tuple[int, float] | None,
               crashes: CrashSchedule | None = None, restart: Callable[[int], _Child] | None = None,
               on_running: Callable[[], None] | None = None,
               on_progress: Callable[[float], None] | None = None) -> str | None:
    """Follow the plant's progress; end the run when it is done or when a process dies.

    A firmware that exits with ``CRASH_EXIT_CODE`` where the scenario injects its crash is no
    failure: with ``restart = "on-failure"`` it is started again at once (``restart``), with
    ``"never"`` it stays down (its driver's watchdog holds the robot). ``on_running`` is called
    once, at the plant's first progress line (every process past its start)."""
    crashed: set[int] = set()
    stays_down: set[str] = set()  # crashed firmware with restart = "never"
    bar = Progress(f"{scenario.name} [rig]", scenario.duration_s, enabled=show)
    sim_t = 0.0
    started = False  # the plant reported its first tick: every firmware passed the start barrier
    failure: str | None = None
    grace_until_sim: float | None = None
    grace_until_wall = 0.0
    done = False
    while True:
        try:
            line = lines.get(timeout=0.1)
        except queue.Empty:
            line = ""
        if line.startswith("PROGRESS"):
            sim_t = float(line.split()[2])
            if not started and on_running is not None:
                on_running()
            started = True
            bar.update(sim_t)
            if on_progress is not None:
                on_progress(sim_t)
        elif line in ("DONE", "STOPPED"):
            done = True
        elif line == "EOF":
            code = plant.popen.wait()
            if not done and failure is None:
                failure = f"plant (pid {plant.pid}) died with exit code {code}; see logs/plant.log"
            break
        if kill_robot_at is not None and started and sim_t >= kill_robot_at[1]:
            # Never before the start: a robot killed at the barrier would hold every other one there.
            victim = firmware[kill_robot_at[0]]
            victim.popen.send_signal(signal.SIGKILL)
            kill_robot_at = None
        if failure is None:
            for k, child in list(firmware.items()):
                crash = crashes.of(k) if crashes is not None else None
                if crash is None or k in crashed or child.popen.poll() != CRASH_EXIT_CODE:
                    continue
                crashed.add(k)  # at most one injected crash per robot
                if crash.restart_tick is not None and restart is not None:
                    firmware[k] = restart(k)
                else:
                    stays_down.add(child.name)
            for child in [*firmware.values(), *others]:
                if child.name in stays_down:
                    continue
                status = child.popen.poll()
                # A firmware exits 0 after its last tick; the medium runs until we stop it.
                died = status is not None and (status != 0 or (child in others and not done))
                if died:
                    failure = (f"{child.name} (pid {child.pid}) died with exit code {status} at t = {sim_t:.2f} s "
                               f"simulated; see logs/{child.name}.log")
                    grace_until_sim = sim_t + DEATH_GRACE_SIM_S
                    grace_until_wall = time.monotonic() + DEATH_GRACE_WALL_S
                    break
        if grace_until_sim is not None and (sim_t >= grace_until_sim or time.monotonic() > grace_until_wall):
            plant.popen.send_signal(signal.SIGTERM)  # the plant writes what it has, then says STOPPED
            grace_until_sim = float("inf")
    bar.close()
    return failure


def collect_timing(out: Path, scenario: Scenario) -> dict[str, Any]:
    """Merge the processes' timing files and the medium's bus statistics for summary.json."""
    timing: dict[str, Any] = {}
    plant_file = out / "timing" / "plant.json"
    if plant_file.exists():
        timing["plant"] = json.loads(plant_file.read_text())
    robots = []
    for k in range(scenario.robot_count):
        path = out / "timing" / f"robot{k}.json"
        if path.exists():
            robots.append(json.loads(path.read_text()))
    timing["robots"] = robots
    for name in ("medium", "launcher", "scheduling"):  # CPU time while the rig ran (tools.bench_rig); --rt-policy
        path = out / "timing" / f"{name}.json"
        if path.exists():
            timing[name] = json.loads(path.read_text())
    plant = timing.get("plant")
    if isinstance(plant, dict) and plant.get("mode") == "realtime":  # lockstep waits by design
        traces, _unusable = read_traces(out, scenario.robot_count)  # a killed firmware's: what it completed
        if traces:
            timing["machine_stalls"] = machine_stalls([t.wall_ns for t in traces.values()],
                                                      [t.t_ns for t in traces.values()], scenario.period_ns)
    stats_file = out / "can" / "bus_stats.json"
    if stats_file.exists():
        stats = json.loads(stats_file.read_text())
        simulated = scenario.duration_s
        plant_ticks = timing.get("plant", {}).get("ticks") if isinstance(timing.get("plant"), dict) else None
        if plant_ticks:
            simulated = plant_ticks * scenario.period_ns * 1e-9
        timing["buses"] = {
            channel: {**s, "load_at_real_time": s["bits"] / simulated / 1e6 if simulated else None}
            for channel, s in sorted(stats.items())
        }
    return timing
