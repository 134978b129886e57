"""The timing verdict of a real-time rig run: did the rig keep its own deadlines, did the firmware keep its.

Pure code: from the ``timing`` section of ``summary.json`` (what the
processes wrote in ``timing/*.json``) and the control period, no I/O.

A real-time run has two sides, and a miss belongs to one of them:

- **the rig** (the plant, the CAN medium, the scheduling of the machine):
  the plant starts each tick on its deadline and gets the tick's frames out
  in time, and every firmware's feedback is delivered by the deadline the
  phase rule gives it (``runtime.clock.PhaseRule``). A miss here is the
  rig's: the firmware under test was handed late or no input;
- **the firmware** (the code under test, and its process): it wakes on its
  deadlines, does not overrun its period, turns feedback into a voltage
  within half a period, and the plant finds its new command on every tick.

The machine is the rig's side too: on the rig, every robot's firmware,
the plant and the medium share the host's CPUs, where on robots each
controller has a processor of its own. Where the run recorded the CPUs it
had (``timing/launcher.json``, ``cpus``), the rig's check **machine load**
is the CPU time of every rig process per tick (``runtime.timing.cpu_per_tick_us``)
over the period times those CPUs, at most 80 %: above it, as measured on
a 2-core machine, processes wait for a CPU for tens of milliseconds at a
time, all of them at once, and under ``--rt-policy fifo`` the kernel's RT
throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default)
stops the real-time processes for the rest of its period.

Limits scale with the period ``T`` (at 500 Hz: 0.5 ms and 1 ms, the
figures of issue 13): the plant's tick lateness and CAN send p99 and a
firmware's wake-up lateness p99 at most ``T/4``; feedback to voltage p99
at most ``T/2``; late plant ticks and feedback the rig delivered late at
most 0.1 % of ticks or cycles; firmware overruns at most 0.5 % of cycles,
and plant ticks without a new command from a robot at most 1 %.

Told beside the checks, not judged: the machine-wide stalls of the run
(``runtime.timing.machine_stalls``, from the firmware traces), where no
firmware recorded a tick for over two periods (after the first 0.1 s),
the longest with the simulated time they followed, to lay beside a run's
error episodes; with ``--rt-focus K``, whether robot K, the firmware
under test, kept its own checks; and each robot's round trip as the drivers see it (the
plant's ``sync_to_command_us`` at p99: its sample out to its next
command's arrival), against the period: the medium both ways and the
firmware's cycle, with its phase offset, in one figure, so it belongs to
neither side alone.

A figure a run did not record (an older run directory, a process that
died) is ``None`` and its check is not judged (``pass`` None); a side is
kept only if every check it has was judged and passed.

>>> v = timing_verdict({"plant": {"ticks": 1000, "late_ticks": 0, "tick_lateness_us": {"p99_us": 80.0},
...                               "can_send_us": {"p99_us": 300.0}, "missing_commands": [2]},
...                     "robots": [{"robot": 0, "ticks": 1000, "overruns": 9,
...                                 "wake_lateness_us": {"p99_us": 120.0},
...                                 "feedback_to_voltage_us": {"p99_us": 600.0}, "rig_late_feedback_cycles": 0}]},
...                    "realtime", 2_000_000)
>>> v["rig"]["kept"], v["firmware"]["kept"]
(True, False)
>>> [c["name"] for c in v["firmware"]["checks"] if not c["pass"]]
['robot 0 overruns']
"""

from __future__ import annotations

from typing import Any

from runtime.timing import cpu_per_tick_us

__all__ = ["LIMITS", "machine_load", "timing_verdict", "verdict_lines"]

LIMITS = {
    "plant_tick_lateness_p99": 0.25,  # x period
    "plant_can_send_p99": 0.25,  # x period
    "plant_late_ticks": 0.001,  # fraction of ticks
    "rig_late_feedback": 0.001,  # fraction of a firmware's cycles
    "firmware_overruns": 0.005,  # fraction of cycles
    "firmware_wake_lateness_p99": 0.25,  # x period
    "feedback_to_voltage_p99": 0.5,  # x period
    "missing_commands": 0.01,  # fraction of plant ticks
    "machine_load": 0.8,  # fraction of the CPUs' time: every rig process's CPU per tick / (period x CPUs)
}
"""The verdict's limits: fractions of the period, or of the ticks or cycles counted."""


def _p99(stats: object) -> float | None:
    value = stats.get("p99_us") if isinstance(stats, dict) else None
    return None if value is None else float(value)


def _fraction(count: object, total: object) -> float | None:
    if not isinstance(count, int | float) or not isinstance(total, int | float) or total <= 0:
        return None
    return float(count) / float(total)


def machine_load(timing: dict[str, Any], period_ns: int) -> float | None:
    """Every rig process's CPU time per tick over the period times the CPUs the run had; None where
    the run recorded no CPU count or no process CPU time.

    >>> machine_load({"plant": {"ticks": 10, "cpu_s": 0.01}, "robots": [{"robot": 0, "cpu_s": 0.02}],
    ...               "launcher": {"cpu_s": 0.0, "cpus": 2}}, 2_000_000)
    0.75
    """
    launcher = timing.get("launcher")
    cpus = launcher.get("cpus") if isinstance(launcher, dict) else None
    per_tick = cpu_per_tick_us(timing)
    if not isinstance(cpus, int) or cpus <= 0 or not per_tick:
        return None
    return sum(us for _, us in per_tick) / (period_ns * 1e-3 * cpus)


def _check(side: str, name: str, figure: float | None, limit: float, unit: str) -> dict[str, Any]:
    return {"side": side, "name": name, "figure": figure, "limit": limit, "unit": unit,
            "pass": None if figure is None else figure <= limit}


def timing_verdict(timing: dict[str, Any], mode: str, period_ns: int) -> dict[str, Any]:
    """The verdict of a run: ``{"applicable", "reason", "rig": {...}, "firmware": {...}, "limits"}``.

    Parameters
    ----------
    timing : dict
        ``summary.json``'s ``timing`` (``plant``, ``robots``).
    mode : str
        The run's mode; only ``realtime`` has deadlines to keep.
    period_ns : int
        Control period [ns].

    Returns
    -------
    dict
        ``rig`` and ``firmware`` each ``{"kept": bool, "checks": [...]}``,
        a check ``{"side", "name", "figure", "limit", "unit", "pass"}``
        (figures in us or as fractions); ``applicable`` False (with
        ``reason``, and no sides) outside real time or without timing.
    """
    plant = timing.get("plant") if isinstance(timing.get("plant"), dict) else None
    robots = [r for r in timing.get("robots") or [] if isinstance(r, dict)]
    if mode != "realtime":
        return {"applicable": False, "reason": f"{mode}: no deadlines (the plant's ticks wait for every robot)"}
    if plant is None or not robots:
        return {"applicable": False, "reason": "no timing recorded (the plant or every firmware wrote none)"}
    quarter_us, half_us = period_ns / 4_000, period_ns / 2_000
    ticks = plant.get("ticks")
    rig = [
        _check("rig", "plant tick lateness p99", _p99(plant.get("tick_lateness_us")), quarter_us, "us"),
        _check("rig", "plant CAN send of a tick p99", _p99(plant.get("can_send_us")), quarter_us, "us"),
        _check("rig", "plant late ticks", _fraction(plant.get("late_ticks"), ticks), LIMITS["plant_late_ticks"],
               "fraction"),
    ]
    load = machine_load(timing, period_ns)
    if load is not None:  # runs from before 2026-12-22 recorded no CPU count
        cpus = timing["launcher"]["cpus"]
        rig.append(_check("rig", f"machine load (every rig process, firmware included, on {cpus} CPUs)", load,
                          LIMITS["machine_load"], "fraction"))
    scheduling = timing.get("scheduling")
    focus = scheduling.get("focus") if isinstance(scheduling, dict) else None
    firmware, focused = [], []  # focused: --rt-focus, the firmware under test's own checks
    missing = plant.get("missing_commands") or []
    for r in robots:
        k, cycles = r.get("robot"), r.get("ticks")
        rig.append(_check("rig", f"robot {k} feedback delivered late",
                          _fraction(r.get("rig_late_feedback_cycles"), cycles), LIMITS["rig_late_feedback"],
                          "fraction"))
        own = [
            _check("firmware", f"robot {k} overruns", _fraction(r.get("overruns"), cycles),
                   LIMITS["firmware_overruns"], "fraction"),
            _check("firmware", f"robot {k} wake-up lateness p99", _p99(r.get("wake_lateness_us")), quarter_us, "us"),
            _check("firmware", f"robot {k} feedback to voltage p99", _p99(r.get("feedback_to_voltage_us")), half_us,
                   "us"),
            _check("firmware", f"robot {k}: plant ticks without a new command",
                   _fraction(missing[k], ticks) if isinstance(k, int) and k < len(missing) else None,
                   LIMITS["missing_commands"], "fraction"),
        ]
        firmware += own
        if isinstance(focus, int) and k == focus:
            focused = own
    stalls = timing.get("machine_stalls")
    trips, ids = plant.get("sync_to_command_us"), plant.get("robots")
    round_trip = []
    if isinstance(trips, list) and isinstance(ids, list) and len(trips) == len(ids):
        round_trip = [{"robot": k, "p99_us": p99} for k, t in zip(ids, trips, strict=True)
                      if (p99 := _p99(t)) is not None]
    return {"applicable": True, "reason": None, "limits": LIMITS,
            # where no firmware ran at all (runtime.timing.machine_stalls): told, not judged
            "machine_stalls": stalls if isinstance(stalls, dict) else None,
            # sample out to the next command in, as the plant saw it: told, not judged
            "round_trip_p99_us": round_trip or None, "period_us": period_ns / 1_000,
            # --rt-focus: the firmware under test's own checks (also among the firmware's)
            "focus": None if not focused else {"robot": focus, "kept": all(c["pass"] is True for c in focused)},
            "rig": {"kept": all(c["pass"] is True for c in rig), "checks": rig},
            "firmware": {"kept": all(c["pass"] is True for c in firmware), "checks": firmware}}


def _figure(check: dict[str, Any]) -> str:
    value = check["figure"]
    if value is None:
        return "not recorded"
    return f"{100 * value:.2f} %" if check["unit"] == "fraction" else f"{value:.0f} us"


def _limit(check: dict[str, Any]) -> str:
    return f"{100 * check['limit']:.1f} %" if check["unit"] == "fraction" else f"{check['limit']:.0f} us"


def verdict_lines(verdict: dict[str, Any] | None) -> list[str]:
    """The verdict as report lines: one sentence per side, then the checks that failed or were not judged."""
    if not verdict:
        return []
    if not verdict.get("applicable"):
        return ["", f"Timing verdict: not applicable ({verdict.get('reason')})."]
    lines = ["", "## Timing verdict", ""]
    for side, label, meaning in (
            ("rig", "The rig (plant, CAN medium, scheduling)", "its misses are the rig's, not the firmware's"),
            ("firmware", "The firmware", "its misses are the firmware's own (the rig kept its side)"
             if verdict["rig"]["kept"] else "read its figures with the rig's misses above in mind")):
        part = verdict[side]
        checks = part["checks"]
        bad = [c for c in checks if c["pass"] is not True]
        if part["kept"]:
            lines.append(f"- {label} **kept its deadlines**: all {len(checks)} checks within their limits.")
        else:
            lines.append(f"- {label} **missed**: {len(bad)} of {len(checks)} checks; {meaning}.")
        lines += [f"  - {c['name']}: {_figure(c)} (limit {_limit(c)})" for c in bad]
    focus = verdict.get("focus")
    if focus:
        lines.append(f"- Robot {focus['robot']}, the firmware under test (`--rt-focus`): "
                     + ("**kept** every check of its own." if focus["kept"] else "**missed** (its checks above)."))
    stalls = verdict.get("machine_stalls")
    if stalls:
        over = f"no firmware recorded a tick for over {stalls['threshold_us'] / 1000:.0f} ms"
        if not stalls["count"]:
            lines.append(f"- Machine-wide stalls ({over}): none.")
        else:
            worst = ", ".join(f"{w['gap_us'] / 1000:.1f} ms after t = {w['after_t_s']:.3f} s"
                              for w in stalls["worst"])
            lines.append(f"- Machine-wide stalls ({over}): {stalls['count']}, "
                         f"{stalls['total_us'] / 1000:.0f} ms in all; the longest {worst}.")
    trips = verdict.get("round_trip_p99_us")
    if trips:
        lines.append("- The round trip the drivers saw (a robot's sample out to its next command's arrival), "
                     "p99: " + ", ".join(f"robot {t['robot']} {t['p99_us']:.0f} us" for t in trips)
                     + f", of a {verdict['period_us']:.0f} us period.")
    return lines
