"""``--rt-policy fifo``: the rig's processes under SCHED_FIFO, memory locked; refused where not permitted.

The refusals run the real command in a child that lacks the capability:
``setpriv --bounding-set=-sys_nice`` (root without CAP_SYS_NICE, and
RLIMIT_RTPRIO 0 here: SCHED_FIFO is EPERM) and ``-ipc_lock`` (mlockall
beyond RLIMIT_MEMLOCK is refused). The permitted run needs this process to
hold both (the sandbox runs as root), and is skipped where it does not.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import pytest
from proc_helpers import assert_all_gone, processes_naming

from firmware_py.process import CYCLE_SECTIONS
from hil.launcher import RigSetupError, check_rt_policy, run_rig
from hil.rundir import read_truth_csv
from hil.timing_verdict import timing_verdict
from plant.process import TICK_SECTIONS
from runtime.clock import FleetSlot
from runtime.realtime import FIFO_PRIORITIES, RtError, RtSettings, firmware_settings, probe, rt_plan, zenoh_threads
from runtime.rigargs import RigArgs, parse_rig_args
from runtime.scenario import load_scenario
from runtime.tracelog import read_trace, trace_path
from tools.bench_realtime import figures, robot_figures, start_hogs, stop_hogs

ROOT = Path(__file__).resolve().parents[1]


def _permitted() -> bool:
    return probe(RtSettings(max(FIFO_PRIORITIES.values()))) is None


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def _without(capability: str, argv: list[str]) -> subprocess.CompletedProcess[str]:
    """``argv`` in a child whose capability bounding set lacks ``capability`` (so does everything it starts)."""
    return subprocess.run(["setpriv", f"--bounding-set=-{capability}", *argv], capture_output=True, text=True,
                          env=_env(), timeout=120, stdin=subprocess.DEVNULL, check=False)


needs_setpriv = pytest.mark.skipif(shutil.which("setpriv") is None or not _permitted(),
                                   reason="needs setpriv and a process that may use SCHED_FIFO to drop it from")


def test_plan_puts_the_medium_and_plant_above_the_firmware_and_each_on_its_own_cpu() -> None:
    assert rt_plan("none", 2) is None
    plan = rt_plan("fifo", 2)
    assert plan is not None
    assert plan["medium"].priority > plan["plant"].priority > plan["firmware"].priority >= 1
    assert plan["router"].priority == plan["firmware"].priority  # in the firmware's class, never preempting it
    assert max(s.priority for s in plan.values()) < 50  # below the kernel's threaded interrupts
    assert plan["medium"].cpus == (1,) and plan["plant"].cpus == (0,) and plan["firmware"].cpus is None
    assert all(s.lock_memory for role, s in plan.items() if role != "router")  # the router: threads of the launcher
    assert plan["router"].cpus is None and not plan["router"].lock_memory
    single = rt_plan("fifo", 1)
    assert single is not None and all(s.cpus is None for s in single.values())  # nothing to pin apart
    rig_only = rt_plan("fifo-rig", 2)
    assert rig_only is not None and rig_only["firmware"] is None  # the code under test keeps the default
    assert rig_only["router"] is None  # as the firmware's own Zenoh threads then
    assert rig_only["medium"] == plan["medium"] and rig_only["plant"] == plan["plant"]
    with pytest.raises(RtError, match="--rt-policy"):
        rt_plan("rr", 2)
    with pytest.raises(RtError, match="1..99"):
        RtSettings(0)


@pytest.mark.skipif(not _permitted(), reason="SCHED_FIFO is not permitted to this process")
def test_zenoh_threads_are_found_raised_and_put_back() -> None:
    from runtime.realtime import lower_threads, raise_threads
    from runtime.zenoh_setup import ZenohRouter

    with ZenohRouter():
        tids = zenoh_threads()
        assert len(tids) >= 2 and threading.get_native_id() not in tids  # the workers, not this thread
        try:
            assert raise_threads(tids, 40) == tids
            assert {os.sched_getscheduler(t) for t in tids} == {os.SCHED_FIFO}
            assert {os.sched_getparam(t).sched_priority for t in tids} == {40}
            assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the calling thread is left as it was
        finally:
            lower_threads(zenoh_threads())
        assert {os.sched_getscheduler(t) for t in zenoh_threads()} == {os.SCHED_OTHER}


def test_settings_travel_on_the_rig_processes_command_line() -> None:
    base = RigArgs(Path("s.toml"), Path("run"), "realtime", 7447, "socketcan", None, "vcan", 2)
    assert "--rt-priority" not in base.to_argv()
    for rt in (RtSettings(40), RtSettings(44, (0,)), RtSettings(45, (1, 0), lock_memory=False)):
        args = RigArgs(**{**base.__dict__, "rt": rt})
        assert parse_rig_args(args.to_argv(), "test", needs_robot=True) == args
    with pytest.raises(SystemExit):  # CPUs without a priority
        parse_rig_args([*base.to_argv(), "--rt-cpus", "0"], "test", needs_robot=True)


@needs_setpriv
def test_refused_policy_is_one_line_exit_2_and_nothing_runs_or_is_written(tmp_path) -> None:  # noqa: ANN001
    for capability, what in (("sys_nice", "SCHED_FIFO"), ("ipc_lock", "mlockall")):
        out = tmp_path / f"run-{capability}"
        done = _without(capability, [sys.executable, "-m", "hil.cli", "run", "--mode", "realtime", "--rt-policy",
                                     "fifo", "--duration", "1", "--out", str(out), "--quiet", "--no-plots"])
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("formation-sil: --rt-policy fifo is not permitted here")
        assert what in lines[0]
        assert not out.exists()  # nothing written
        assert processes_naming(str(out)) == []  # nothing started
    # the default scheduling needs no permission: the same child runs the rig (lockstep, briefly)
    out = tmp_path / "run-default"
    done = _without("sys_nice", [sys.executable, "-m", "hil.cli", "run", "--duration", "0.2", "--out", str(out),
                                 "--quiet", "--no-plots"])
    assert done.returncode == 0, done.stderr
    assert (out / "truth.csv").is_file()


@needs_setpriv
def test_a_rig_process_refused_at_its_own_start_says_so_in_one_line_and_exits_2(tmp_path) -> None:  # noqa: ANN001
    argv = RigArgs(tmp_path / "absent.toml", tmp_path, "realtime", 1, "socketcan", None, "vcan", None,
                   rt=RtSettings(FIFO_PRIORITIES["plant"], (0,))).to_argv()
    done = _without("sys_nice", [sys.executable, "-m", "plant.process", *argv])
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"plant: SCHED_FIFO at priority {FIFO_PRIORITIES['plant']} refused (EPERM): needs CAP_SYS_NICE or "
        f"RLIMIT_RTPRIO >= {FIFO_PRIORITIES['plant']} (ulimit -r; now 0)"]


def test_launcher_refuses_an_unknown_policy_before_anything_runs(tmp_path) -> None:  # noqa: ANN001
    with pytest.raises(RigSetupError, match="--rt-policy"):
        run_rig(load_scenario().with_overrides(duration_s=0.2), "realtime", tmp_path / "run", rt_policy="deadline")
    assert not (tmp_path / "run").exists()


def test_the_firmware_under_test_needs_fifo_in_real_time_and_a_robot_of_the_run(tmp_path) -> None:  # noqa: ANN001
    scenario = load_scenario().with_overrides(duration_s=0.2)
    for mode, policy, focus, why in (("realtime", "none", 1, "needs --mode realtime and --rt-policy fifo"),
                                     ("lockstep", "fifo", 1, "needs --mode realtime and --rt-policy fifo"),
                                     ("realtime", "fifo", 5, "not a robot of this run")):
        with pytest.raises(RigSetupError, match=why):
            run_rig(scenario, mode, tmp_path / "run", rt_policy=policy, rt_focus=focus)
        assert not (tmp_path / "run").exists()  # refused before anything is written
    out = tmp_path / "cli"
    done = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--mode", "realtime", "--rt-focus", "2",
                           "--duration", "1", "--out", str(out), "--quiet"], capture_output=True, text=True,
                          timeout=60, check=False)
    assert done.returncode == 2 and not out.exists()
    assert done.stderr.strip().splitlines() == [
        "formation-sil: --rt-focus 2 needs --mode realtime and --rt-policy fifo (it raises that robot's firmware "
        "above the others'), got --mode realtime --rt-policy none"]
    plan = rt_plan("fifo", 2)
    assert plan is not None and plan["firmware"] is not None
    focused = firmware_settings(plan, 3, focus=3)
    assert focused is not None and FIFO_PRIORITIES["plant"] > focused.priority > plan["router"].priority  # type: ignore[union-attr]
    assert focused.cpus == plan["firmware"].cpus and firmware_settings(plan, 2, focus=3) == plan["firmware"]


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.skipif(not _permitted(), reason="SCHED_FIFO and mlockall are not permitted to this process")
def test_the_firmware_under_test_runs_above_the_others(tmp_path) -> None:  # noqa: ANN001
    outcome = run_rig(load_scenario().with_overrides(duration_s=1.0), "realtime", tmp_path, progress=False,
                      rt_policy="fifo", rt_focus=1)
    assert_all_gone(outcome.children)
    assert outcome.failure is None, outcome.failure
    assert outcome.scheduling is not None and outcome.scheduling["focus"] == 1
    seen = outcome.scheduling["observed"]
    assert {k: seen[f"robot{k}"]["priority"] for k in range(5)} == {
        0: FIFO_PRIORITIES["firmware"], 1: FIFO_PRIORITIES["focus"], 2: FIFO_PRIORITIES["firmware"],
        3: FIFO_PRIORITIES["firmware"], 4: FIFO_PRIORITIES["firmware"]}
    assert seen["plant"]["priority"] > seen["robot1"]["priority"] and seen["robot1"]["policy"] == "SCHED_FIFO"


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.skipif(not _permitted(), reason="SCHED_FIFO and mlockall are not permitted to this process")
@pytest.mark.parametrize("policy", ["fifo", "fifo-rig"])
def test_fifo_policy_runs_every_rig_process_as_planned(policy: str, tmp_path) -> None:  # noqa: ANN001
    plan = check_rt_policy(policy)
    assert plan is not None
    outcome = run_rig(load_scenario().with_overrides(duration_s=1.5), "realtime", tmp_path, progress=False,
                      rt_policy=policy)
    assert_all_gone(outcome.children)
    assert outcome.failure is None, outcome.failure
    assert outcome.scheduling is not None and outcome.scheduling["policy"] == policy
    seen = outcome.scheduling["observed"]
    roles = {"vcan_medium": "medium", "plant": "plant", **{f"robot{k}": "firmware" for k in range(5)}}
    assert set(seen) == set(roles)
    for name, role in roles.items():
        settings = plan[role]
        if settings is None:  # fifo-rig: the firmware keeps the default scheduling, its memory not locked
            assert seen[name]["policy"] == "SCHED_OTHER" and seen[name]["locked_kb"] < 1024, (name, seen[name])
            continue
        assert seen[name]["policy"] == "SCHED_FIFO", (name, seen[name])
        assert seen[name]["priority"] == settings.priority
        if settings.cpus is not None:
            assert seen[name]["cpus"] == sorted(settings.cpus)
        assert seen[name]["locked_kb"] > 50_000  # mlockall took: every mapping (a Python process maps 100s of MB)
    # the launcher's Zenoh router threads: the firmware's priority with fifo, the default with fifo-rig
    router = outcome.scheduling["zenoh_router_threads"]
    assert router["threads"] >= 2  # zenoh's runtime workers, found by name
    if policy == "fifo":
        assert router["policies"] == ["SCHED_FIFO"] and router["priorities"] == [plan["router"].priority]
        assert plan["router"].priority == plan["firmware"].priority and not plan["router"].lock_memory
    else:
        assert plan["router"] is None and router["policies"] == ["SCHED_OTHER"]
    assert {os.sched_getscheduler(tid) for tid in zenoh_threads()} == {os.SCHED_OTHER}  # put back after the run
    assert outcome.record is not None
    assert outcome.record.timing["scheduling"]["observed"] == seen  # into summary.json's timing
    for robot in outcome.record.timing["robots"]:  # where a cycle's CPU went, section by section
        sections = robot["cpu_per_cycle_us"]
        assert set(sections) == set(CYCLE_SECTIONS) and sections["law"] > 0 and sections["can_in"] > 0
        # the main thread's sections fit in the whole process's CPU over the loop (its other threads too)
        assert 0 < robot["cycles"] <= outcome.record.timing["plant"]["ticks"]
        assert 0 < sum(sections.values()) * robot["cycles"] * 1e-6 <= robot["cpu_s"] * 1.01
    plant = outcome.record.timing["plant"]
    assert set(plant["cpu_per_tick_us"]) == set(TICK_SECTIONS) and min(plant["cpu_per_tick_us"].values()) > 0
    assert sum(plant["cpu_per_tick_us"].values()) * plant["ticks"] * 1e-6 <= plant["cpu_s"] * 1.01
    # the launcher's own thread (its supervision) kept the default scheduling
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    # the CPUs the run had, and the verdict's machine load on them: every process's CPU over period x CPUs
    timing = outcome.record.timing
    assert timing["launcher"]["cpus"] == len(os.sched_getaffinity(0))
    verdict = timing_verdict(timing, "realtime", outcome.record.scenario.period_ns)
    load = next(c for c in verdict["rig"]["checks"] if c["name"].startswith("machine load"))
    total_s = sum(p["cpu_s"] for p in [timing["medium"], plant, timing["launcher"], *timing["robots"]])
    assert load["figure"] == pytest.approx(total_s / (plant["ticks"] * 2e-3 * timing["launcher"]["cpus"]))
    assert 0.0 < load["figure"] < 1.5
    # the machine-wide stalls, from every firmware's trace: the gaps in which none recorded a tick
    traces = [read_trace(trace_path(tmp_path, k)) for k in range(5)]
    stamps = sorted((w, t) for tr in traces for w, t in zip(tr.wall_ns.tolist(), tr.t_ns.tolist(), strict=True))
    gaps = [(b[0] - a[0], a[1]) for a, b in zip(stamps[:-1], stamps[1:], strict=True)]
    stalls = timing["machine_stalls"]  # after the start-up's first 0.1 s
    assert stalls["threshold_us"] == 4000.0
    assert stalls["count"] == sum(gap > 4_000_000 and after >= 100_000_000 for gap, after in gaps)
    assert len(stamps) >= 5 * 100  # every robot's trace read
    # each robot's dead reckoning is where the plant has it, however late its cycle 0 ran (it integrates
    # from sample 0's counts, FirmwareCore.start): within a millimetre at its last tick
    columns, truth = read_truth_csv(tmp_path / "truth.csv")
    for k, trace in enumerate(traces):
        tick = int(trace.ticks[-1])
        x, y = float(trace.field("x_m")[-1]), float(trace.field("y_m")[-1])
        assert math.hypot(x - truth[tick, columns.index(f"x{k}")], y - truth[tick, columns.index(f"y{k}")]) < 1e-3, k
    # the fleet takes turns at the neighbour exchange (runtime.clock.FleetSlot): robot k publishes on its
    # own ticks (after a skipped cycle, on the first cycle after them), once per exchange period
    every = outcome.record.scenario.exchange_every
    for k, trace in enumerate(traces):
        slot = FleetSlot.for_robot(every, k, 5).slot
        ticks = [tick for tick, _state in trace.published][1:]  # after the start state
        assert len(ticks) > 10
        periods = [(tick - slot) // every for tick in ticks]
        assert periods == sorted(set(periods)), k  # one publication per period of its own
        offsets = Counter((tick - slot) % every for tick in ticks)  # 0: on its own tick
        assert offsets.most_common(1)[0][0] == 0, (k, offsets)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_default_policy_is_recorded_as_the_kernels_default(tmp_path) -> None:  # noqa: ANN001
    outcome = run_rig(load_scenario().with_overrides(duration_s=0.5), "lockstep", tmp_path, progress=False)
    assert_all_gone(outcome.children)
    assert outcome.failure is None, outcome.failure
    assert outcome.scheduling is not None and outcome.scheduling["plan"] is None
    assert {s["policy"] for s in outcome.scheduling["observed"].values() if s} == {"SCHED_OTHER"}


def test_the_benchmarks_cpu_hogs_end_by_themselves() -> None:
    hogs = start_hogs(0.3)
    try:
        assert len(hogs) == os.cpu_count()
        assert all(h.wait(timeout=30) == 0 for h in hogs)  # bounded: each ended on its own
    finally:
        stop_hogs(hogs)


def test_the_benchmark_reports_the_worst_robot_and_each_sides_verdict() -> None:
    timing = {"plant": {"ticks": 1000, "late_ticks": 2, "tick_lateness_us": {"p99_us": 90.0},
                        "can_send_us": {"p99_us": 400.0}, "missing_commands": [3, 30]},
              "robots": [{"robot": k, "ticks": 1000, "overruns": 4 * k, "rig_late_feedback_cycles": 0,
                          "wake_lateness_us": {"p99_us": 100.0 + k}, "feedback_to_voltage_us": {"p99_us": 500.0}}
                         for k in range(2)]}
    f = figures(timing, 2_000_000)
    assert (f["missing"], f["overruns"], f["wake_p99"], f["plant_late"]) == (3.0, 0.4, 101.0, 0.2)
    assert f["neighbour_lost"] == 0.0 and f["machine_load"] is None  # no partner lost; no CPU count recorded
    timing["robots"][1]["stale_neighbour_ticks"] = 25
    timing["plant"]["cpu_s"], timing["launcher"] = 1.5, {"cpu_s": 0.5, "cpus": 2}  # 2 ms per 2 ms tick, 2 CPUs
    f = figures(timing, 2_000_000)
    assert f["neighbour_lost"] == 2.5 and f["machine_load"] == pytest.approx(50.0)
    assert f["rig_kept"] is False and f["firmware_kept"] is False  # 0.2 % late ticks; robot 1 missing 3 %
    assert f["round_trip_p99"] != f["round_trip_p99"]  # NaN: no round trip recorded
    timing["plant"]["robots"] = [0, 1]  # --rt-focus: one robot's own figures, not the worst
    assert robot_figures(timing, 0) == {"missing": 0.3, "overruns": 0.0, "wake_p99": 100.0, "f2v_p99": 500.0}
