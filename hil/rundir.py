"""The run directory (rig.md, a contract that tests and tools read).

``summary.json``, ``truth.csv``, ``scenario.toml``, plots and ``report.md``
(the rig modes add ``can/``, ``logs/`` and ``timing/``).

Exceptions: ``RunDirectoryError`` (a ``ValueError``) for a run directory
or ``truth.csv`` that cannot be read back; its message is one line naming
the file and, where known, the line and what is wrong.
"""

from __future__ import annotations

import json
import math
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

import formation_sil_native
from hil import fault_report
from hil.inprocess import RunRecord
from hil.metrics import evaluate
from hil.timing_verdict import timing_verdict, verdict_lines
from runtime.scenario import Scenario, ScenarioError, load_scenario
from runtime.timing import cpu_per_tick_us
from runtime.truth_csv import RunDirectoryError, read_truth_csv, write_truth_csv

_PACKAGES = ("formation-sil", "numpy", "scipy", "python-can", "cantools", "eclipse-zenoh",
             "pymavlink", "matplotlib")

RUN_FILES = ("summary.json", "truth.csv", ".truth.csv.partial", "scenario.toml", "report.md")
PLOT_NAMES = ("trajectories.png", "distances.png", "bearing_errors.png", "wheels.png", "timing.png")
# What the rig writes in its subdirectories (launcher, plant, firmware, CAN medium or recorder).
_RIG_FILES = {"can": ("*.log", "bus_stats.json", "bus_stats.json.tmp*", ".medium-port"),
              "logs": ("*.log",),
              "timing": ("*.json", "*_samples.npz"),
              "trace": ("robot*.trace",),
              "mavlink": ("*.tlog",)}
COMPLETED = "completed"


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _finite(obj: object) -> object:
    """JSON has no inf/nan: write them as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


def build_summary(record: RunRecord, ended: str = COMPLETED) -> dict[str, Any]:
    """The ``summary.json`` of a run (JSON-ready: no inf or nan).

    ``ended``: ``"completed"``, ``"interrupted"`` or ``"stopped: <why>"``
    (free text), stored as ``ended``. ``all_pass`` is true only for a
    completed run whose every objective was evaluated and passed.
    ``plots`` lists the plot files written (none here; see
    ``write_run_directory``).

    Raises
    ------
    ValueError
        If ``ended`` is empty.
    """
    if not ended.strip():
        raise ValueError("ended must say how the run ended ('completed', 'interrupted', 'stopped: <why>')")
    s = record.scenario
    result = evaluate(s, record.truth)
    simulated_s = len(record.truth) * s.period_ns * 1e-9  # what ran (a stopped run is shorter)
    summary: dict[str, Any] = _finite({  # type: ignore[assignment]
        "scenario": s.name,
        "seed": s.seed,
        "mode": record.mode,
        "ended": ended,
        "controller": s.controller.value,
        "bearing_frame": s.bearing_frame,
        "robots": s.robot_count,
        "control_rate_hz": s.control_rate_hz,
        "exchange_rate_hz": s.exchange_rate_hz,
        "duration_s": s.duration_s,
        "simulated_s": simulated_s,
        "wall_s": record.wall_s,
        "real_time_factor": simulated_s / record.wall_s if record.wall_s > 0 else None,
        "build": formation_sil_native.status(),  # compiled or pure Python: what wall_s was measured with
        "geometry": _geometry(s),
        "all_pass": bool(result["all_pass"]) and ended == COMPLETED,
        "objectives": result["objectives"],
        "edges": result["edges"],
        "stalls": result["stalls"],
        "plots": [],
        "timing": record.timing,
        # real time: whether the rig kept its own deadlines, apart from the firmware's (hil.timing_verdict)
        "timing_verdict": timing_verdict(record.timing, record.mode, s.period_ns),
        "firmware": record.firmware_stats,
        "versions": package_versions(),
        **({"faults": {"injected": fault_report.injected(s),
                       "detected": fault_report.detected(s, record.faults, record.timing),
                       "windows": result["fault_windows"]}} if s.faults else {}),
    })
    return summary


def _geometry(s: Scenario) -> dict[str, float]:
    return {"L_min_m": s.bounds.l_min_m, "L_max_m": s.bounds.l_max_m, "L_p_m": s.bounds.l_p_m,
            "offset_d_m": s.offset_m, "bus_voltage_v": s.nominal.bus_voltage_v}


def write_run_directory(record: RunRecord, out: Path, plots: bool = True,
                        truth_written: bool = False, ended: str = COMPLETED) -> dict[str, Any]:
    """Write the whole run directory; returns the summary.

    ``truth_written``: the plant process already wrote ``truth.csv``.
    ``ended``: how the run ended (see ``build_summary``). Files of an
    earlier run are not removed here (see ``clear_run_directory``).
    """
    out.mkdir(parents=True, exist_ok=True)
    summary = build_summary(record, ended)
    if not truth_written:
        write_truth_csv(out / "truth.csv", record.columns, record.truth)
    (out / "scenario.toml").write_text(record.scenario.to_toml(), encoding="utf-8")
    _write_summary(out, summary)  # before the plots: a plot that fails leaves a readable directory
    if plots:
        summary["plots"] = _draw_plots(record.scenario, record.truth, record.timing, out)
        _write_summary(out, summary)
    (out / "report.md").write_text(report_text(summary), encoding="utf-8")
    return summary


def _write_summary(out: Path, summary: dict[str, Any]) -> None:
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")


def _draw_plots(scenario: Scenario, truth: np.ndarray, timing: dict[str, Any], out: Path) -> list[str]:
    """Write the plots; return the names of those written."""
    from hil.plots import write_plots, write_timing_plot  # matplotlib only where plots are wanted

    written = [path.name for path in write_plots(scenario, truth, out)]
    timing_plot = write_timing_plot(timing, out)
    if timing_plot is not None:
        written.append(timing_plot.name)
    return written


def clear_run_directory(out: Path) -> None:
    """Remove an earlier run's artefacts from ``out``, and nothing else.

    Removed: ``summary.json``, ``truth.csv``, ``scenario.toml``,
    ``report.md``, the plots (``PLOT_NAMES``) and, in ``can/``, ``logs/``,
    ``timing/``, ``trace/`` and ``mavlink/``, the files the runs write there
    (candump logs, bus statistics, process logs, timing JSON and sample
    files, firmware traces, MAVLink tlogs); each of these
    subdirectories goes too once empty. Any other file or directory stays,
    and a symbolic link is removed, never followed. A missing ``out`` is
    left alone.

    Raises
    ------
    OSError
        If an artefact cannot be removed (permissions).
    """
    for name in (*RUN_FILES, *PLOT_NAMES):
        _remove_file(out / name)
    for sub, patterns in _RIG_FILES.items():
        folder = out / sub
        if folder.is_symlink() or not folder.is_dir():
            continue
        for pattern in patterns:
            for path in folder.glob(pattern):
                _remove_file(path)
        if not any(folder.iterdir()):
            folder.rmdir()


def _remove_file(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink()


def read_summary(path: Path) -> dict[str, Any]:
    """Read ``summary.json`` back.

    Raises
    ------
    RunDirectoryError
        If it is missing, not valid JSON, not an object, or lacks a key the report needs.
    """
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunDirectoryError(f"{path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise RunDirectoryError(f"{path} line {exc.lineno}: not valid JSON ({exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RunDirectoryError(f"{path}: cannot be read: {exc}") from None
    if not isinstance(summary, dict):
        raise RunDirectoryError(f"{path}: not a JSON object")
    for key in ("scenario", "seed", "mode", "controller", "robots", "control_rate_hz", "exchange_rate_hz",
                "simulated_s", "wall_s"):
        if key not in summary:
            raise RunDirectoryError(f"{path}: no {key!r} (not a run summary)")
    return summary


def read_run_directory(run: Path) -> tuple[Scenario, np.ndarray, dict[str, Any]]:
    """The scenario, the truth table and the summary of a run directory, each checked.

    Raises
    ------
    RunDirectoryError
        If ``run`` is not a run directory (no ``truth.csv``, ``scenario.toml`` or
        ``summary.json``), or one of them is invalid: a truncated or malformed ``truth.csv``,
        one without ticks or whose columns do not match the scenario's robot count, an invalid
        scenario or ``summary.json``.
    """
    if not run.is_dir():
        raise RunDirectoryError(f"{run}: no such directory" if not run.exists() else f"{run}: not a directory")
    for name in ("truth.csv", "scenario.toml", "summary.json"):
        if not (run / name).is_file():
            raise RunDirectoryError(f"{run} is not a run directory (no {name})")
    try:
        scenario = load_scenario(run / "scenario.toml")
    except ScenarioError as exc:
        text = str(exc)
        raise RunDirectoryError(text if str(run) in text else f"{run / 'scenario.toml'}: {text}") from None
    columns, truth = read_truth_csv(run / "truth.csv")
    if len(truth) == 0:
        raise RunDirectoryError(f"{run / 'truth.csv'}: a header only, no tick")
    robots = (len(columns) - 1) // 9
    if robots != scenario.robot_count:
        raise RunDirectoryError(f"{run / 'truth.csv'}: columns for {robots} robots, but "
                                f"{run / 'scenario.toml'} has {scenario.robot_count}")
    return scenario, truth, read_summary(run / "summary.json")


def reevaluate_run_directory(run: Path, plots: bool) -> dict[str, Any]:
    """Re-evaluate a run directory from its own ``truth.csv`` and ``scenario.toml``.

    Rewrites ``summary.json`` (``objectives``, ``edges``, ``all_pass``, ``timing_verdict``,
    ``geometry`` and ``plots``; timing and the rest are kept), ``report.md``
    and, with ``plots``, the plots. Without ``plots`` the plots already in
    the directory stay, as drawn before. Returns the summary.

    Raises
    ------
    RunDirectoryError
        If ``run`` is not a run directory (no ``truth.csv``,
        ``scenario.toml`` or ``summary.json``), or one of them is invalid:
        a truncated or malformed ``truth.csv``, one without ticks or whose
        columns do not match the scenario's robot count, an invalid
        scenario or ``summary.json``.
    """
    scenario, truth, summary = read_run_directory(run)
    result = evaluate(scenario, truth)
    if "ended" not in summary:  # written before summaries said how a run ended
        summary["ended"] = (COMPLETED if len(truth) == scenario.ticks
                            else f"stopped: truth.csv holds {len(truth)} of {scenario.ticks} ticks")
    if "duration_s" not in summary:
        summary["duration_s"] = scenario.duration_s
    fresh: dict[str, Any] = _finite({  # type: ignore[assignment]
        "geometry": _geometry(scenario),
        "all_pass": bool(result["all_pass"]) and summary["ended"] == COMPLETED,
        "objectives": result["objectives"],
        "edges": result["edges"],
        "stalls": result["stalls"],
    })
    timing = summary.get("timing")
    fresh["timing_verdict"] = _finite(timing_verdict(timing if isinstance(timing, dict) else {}, str(summary["mode"]),
                                                     scenario.period_ns))
    summary.update(fresh)
    if scenario.faults:  # what was detected stays as the run recorded it; the windows are judged again
        recorded = summary.get("faults")
        faults: dict[str, Any] = recorded if isinstance(recorded, dict) else {}
        summary["faults"] = {**faults, "injected": fault_report.injected(scenario),
                             "windows": _finite(result["fault_windows"])}
    else:
        summary.pop("faults", None)
    if plots:
        timing = summary.get("timing")
        summary["plots"] = _draw_plots(scenario, truth, timing if isinstance(timing, dict) else {}, run)
    else:
        summary["plots"] = [name for name in PLOT_NAMES if (run / name).is_file()]
    _write_summary(run, summary)
    (run / "report.md").write_text(report_text(summary), encoding="utf-8")
    return summary


def _verdict(objective: dict[str, Any]) -> str:
    if not objective["evaluated"]:
        return f"not evaluated ({objective['reason']})"
    return "PASS" if objective["pass"] else "FAIL"


def report_text(summary: dict[str, Any]) -> str:
    """A short human-readable report of a summary."""
    o = summary["objectives"]
    conn, coll, form, volt = o["i_connectivity"], o["ii_collision"], o["iii_formation"], o["voltage"]
    lines = [
        f"# Run report: {summary['scenario']} ({summary['mode']}, {summary['controller']}, "
        f"seed {summary['seed']})",
        "",
    ]
    ended = " ".join(str(summary["ended"]).split())
    if ended != COMPLETED:
        lines += [f"**The run did not complete ({ended}): it ended at {summary['simulated_s']:.3f} s simulated "
                  f"of the scenario's {summary['duration_s']:g} s.** The objectives judge only what ran.", ""]
    form_figure = volt_figure = "-"
    if form["evaluated"]:
        form_figure = (f"max distance error {form['max_distance_error_m']:.4f} m, max bearing error "
                       f"{form['max_bearing_error_rad']:.4f} rad, over {form['window_ticks']} ticks")
    if volt["evaluated"]:
        volt_figure = (f"{100 * volt['saturated_fraction']:.2f} % ticks at the limit, "
                       f"{volt['limit_to_limit_flips']} limit-to-limit flips, p99 step "
                       f"{volt['step_p99_v']:.3f} V, over {volt['window_ticks']} ticks")
    lines += [
        f"Simulated {summary['simulated_s']:.1f} s in {summary['wall_s']:.1f} s wall "
        f"({_fmt(summary['real_time_factor'], 2)}x real time), {summary['robots']} robots, "
        f"{summary['control_rate_hz']:.0f} Hz control, {summary['exchange_rate_hz']:.0f} Hz exchange"
        + (f"; firmware and drivers {summary['build']}." if "build" in summary else "."),
        "",
        "| objective | result | figure |",
        "|---|---|---|",
        f"| (i) connectivity kept ({conn['pairs']} pairs) | {_verdict(conn)} | worst margin to L_min/L_max "
        f"{_fmt(conn['worst_margin_m'])} m |",
        f"| (ii) no collision ({coll['pairs']} pairs) | {_verdict(coll)} | "
        f"closest approach {_fmt(coll['min_distance_m'])} m |",
        f"| (iii) formation after {form['after_s']:g} s | {_verdict(form)} | {form_figure} |",
        f"| voltage after {volt['after_s']:g} s | {_verdict(volt)} | {volt_figure} |",
        "",
        f"| edge | kind | min l [m] | max l [m] | max e_l after {form['after_s']:g} s [m] "
        f"| max e_phi after {form['after_s']:g} s [rad] |",
        "|---|---|---|---|---|---|",
    ]
    for e in summary["edges"]:
        lines.append(
            f"| {e['i']}-{e['j']} | {e['kind']} | {e['min_distance_m']:.3f} | {e['max_distance_m']:.3f} | "
            f"{_fmt(e.get('steady_max_distance_error_m'), 4)} | {_fmt(e.get('steady_max_bearing_error_rad'), 4)} |"
        )
    stalled = summary.get("stalls") or []
    if stalled:
        lines += ["", "Stalls (a follower's formation error not shrinking while a collision term holds it off, "
                  "the deadlock of barrier methods):", ""]
        lines += [f"- robot {st['robot']} from {st['from_s']:.1f} s to {st['to_s']:.1f} s, formation error "
                  f"{st['error_m']:.3f} m, held off by robot {', '.join(map(str, st['held_off_by']))}"
                  for st in stalled]
    if summary.get("faults"):
        lines += fault_report.report_lines(summary["faults"])
    lines += _timing_lines(summary.get("timing") or {})
    lines += verdict_lines(summary.get("timing_verdict"))
    plots = summary.get("plots") or []
    lines += ["", f"Plots: {', '.join(plots)}." if plots else "Plots: none written.", ""]
    return "\n".join(lines)


def _us(stats: dict[str, Any] | None, key: str) -> str:
    value = (stats or {}).get(key)
    return "-" if value is None else f"{value:.0f}"


def _timing_lines(timing: dict[str, Any]) -> list[str]:
    """The rig's timing figures as tables (empty for in-process runs)."""
    robots = timing.get("robots") or []
    if not robots:
        return []
    plant = timing.get("plant") or {}
    lines = ["", "## Timing", "",
             "| robot | ticks | overruns | skipped | wake lateness p50/p99/max [us] | control step p50/p99 [us] "
             "| feedback->voltage p50/p99 [us] | refused frames / payloads |",
             "|---|---|---|---|---|---|---|---|"]
    for r in robots:
        wake, comp, lat = r.get("wake_lateness_us"), r.get("compute_us"), r.get("feedback_to_voltage_us")
        lines.append(
            f"| {r['robot']} | {r['ticks']} | {r.get('overruns', 0)} | {r.get('skipped_cycles', 0)} "
            f"| {_us(wake, 'p50_us')}/{_us(wake, 'p99_us')}/{_us(wake, 'max_us')} "
            f"| {_us(comp, 'p50_us')}/{_us(comp, 'p99_us')} | {_us(lat, 'p50_us')}/{_us(lat, 'p99_us')} "
            f"| {r.get('bad_frames', 0) + r.get('out_of_sequence_frames', 0)} / {r.get('bad_payloads', 0)} |")
    if plant:
        lines += ["", f"Plant: {plant.get('ticks')} ticks, {plant.get('late_ticks', 0)} late, missing commands "
                      f"{plant.get('missing_commands')}, watchdog trips {plant.get('watchdog_trips')}."]
    lines += _drift_lines(plant.get("drift"))
    cpu = cpu_per_tick_us(timing)
    if cpu:
        lines += ["", f"CPU per tick (all threads, while the rig ran): {sum(us for _, us in cpu):.0f} us in all; "
                      + ", ".join(f"{label} {us:.0f}" for label, us in cpu) + "."]
    buses = timing.get("buses") or {}
    if buses:
        loads = ", ".join(f"{name} {100 * b['load_at_real_time']:.1f} %" for name, b in buses.items()
                          if b.get("load_at_real_time") is not None)
        lines += ["", f"Bus load at real time (1 Mbit/s): {loads}."]
    return lines


def _drift_lines(drift: object) -> list[str]:
    """A fleet over several hosts in real time (``hil.host.tick_drift``): how far each host's ticks were
    from the coordinator's on the wall clock, and each host's behind the common start grid."""
    if not isinstance(drift, dict):
        return []
    stride = drift.get("stride")
    which = "every tick" if stride == 1 else f"one tick in {stride}"
    lines = ["", f"Hosts' ticks on the wall clock ({drift.get('clock')}, {which}) against the coordinator "
                 f"{drift.get('reference')}'s:", "",
             "| host | ticks compared | offset p50/p99/max [us] | mean / first / last [us] "
             "| its wall clock ahead by, before / after [us] (round trip) | mean on the coordinator's clock [us] |",
             "|---|---|---|---|---|---|"]
    for name, d in (drift.get("hosts") or {}).items():
        lines.append(f"| {name} | {d.get('ticks_compared')} | {_us(d, 'p50_us')}/{_us(d, 'p99_us')}/"
                     f"{_us(d, 'max_us')} | {_signed(d.get('mean_us'))} / {_signed(d.get('first_us'))} / "
                     f"{_signed(d.get('last_us'))} | {_clock(d.get('clock_offset_us'))} "
                     f"| {_signed(d.get('mean_on_reference_clock_us'))} |")
    behind = drift.get("behind_start_us") or {}
    if behind:
        lines += ["", "Behind the common start grid (start + k T) p50/p99/max [us]: " + "; ".join(
            f"{name} {_us(b, 'p50_us')}/{_us(b, 'p99_us')}/{_us(b, 'max_us')}" for name, b in behind.items()) + "."]
    return lines


def _clock(probes: object) -> str:
    """``before / after (round trip)`` of a host's clock comparisons (``hil.host.clock_offset``)."""
    if not isinstance(probes, dict):
        return "-"
    done = [p for p in (probes.get("before"), probes.get("after")) if isinstance(p, dict)]
    offsets = " / ".join(_signed(p.get("offset_us")) if isinstance(p, dict) else "-"
                         for p in (probes.get("before"), probes.get("after")))
    trip = max((float(p["round_trip_us"]) for p in done), default=None)
    return offsets + ("" if trip is None else f" ({trip:.0f})")


def _signed(value: object) -> str:
    return f"{value:+.0f}" if isinstance(value, int | float) else "-"


def _fmt(value: object, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
