"""The run directory (rig.md, a contract that tests and tools read).

``summary.json``, ``truth.csv``, ``scenario.toml``, plots and ``report.md``.
"""

from __future__ import annotations

import json
import math
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from hil.inprocess import RunRecord
from hil.metrics import evaluate
from hil.timing import cpu_per_tick_us

_PACKAGES = ("formation-sil", "numpy", "scipy", "python-can", "cantools", "eclipse-zenoh",
             "pymavlink", "matplotlib")


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def write_truth_csv(path: Path, columns: list[str], truth: np.ndarray) -> None:
    """``truth.csv``: a header, then one row per plant tick, full double precision."""
    header = ",".join(columns)
    np.savetxt(path, truth, delimiter=",", header=header, comments="", fmt="%.17g")


def read_truth_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, encoding="utf-8") as f:
        columns = f.readline().strip().split(",")
    return columns, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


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


def build_summary(record: RunRecord) -> dict[str, Any]:
    """The ``summary.json`` of a run (JSON-ready: no inf or nan)."""
    s = record.scenario
    result = evaluate(s, record.truth)
    summary: dict[str, Any] = _finite({  # type: ignore[assignment]
        "scenario": s.name,
        "seed": s.seed,
        "mode": record.mode,
        "controller": s.controller.value,
        "bearing_frame": s.bearing_frame,
        "robots": s.robot_count,
        "control_rate_hz": s.control_rate_hz,
        "exchange_rate_hz": s.exchange_rate_hz,
        "simulated_s": len(record.truth) * s.period_ns * 1e-9,  # what ran (a stopped run is shorter)
        "wall_s": record.wall_s,
        "real_time_factor": len(record.truth) * s.period_ns * 1e-9 / record.wall_s if record.wall_s > 0 else None,
        "geometry": {"L_min_m": s.bounds.l_min_m, "L_max_m": s.bounds.l_max_m, "L_p_m": s.bounds.l_p_m,
                     "offset_d_m": s.offset_m, "bus_voltage_v": s.nominal.bus_voltage_v},
        "all_pass": result["all_pass"],
        "objectives": result["objectives"],
        "edges": result["edges"],
        "timing": record.timing,
        "firmware": record.firmware_stats,
        "versions": package_versions(),
    })
    return summary


def write_run_directory(record: RunRecord, out: Path, plots: bool = True,
                        truth_written: bool = False) -> dict[str, Any]:
    """Write the whole run directory; returns the summary.

    ``truth_written``: the plant process already wrote ``truth.csv``.
    """
    out.mkdir(parents=True, exist_ok=True)
    summary = build_summary(record)
    if not truth_written:
        write_truth_csv(out / "truth.csv", record.columns, record.truth)
    (out / "scenario.toml").write_text(record.scenario.to_toml(), encoding="utf-8")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if plots:
        from hil.plots import write_plots, write_timing_plot  # matplotlib only where plots are wanted

        write_plots(record.scenario, record.truth, out)
        write_timing_plot(record.timing, out)
    (out / "report.md").write_text(report_text(summary), encoding="utf-8")
    return summary


def report_text(summary: dict[str, Any]) -> str:
    """A short human-readable report of a summary."""
    o = summary["objectives"]  # type: ignore[index]
    mark = {True: "PASS", False: "FAIL"}
    lines = [
        f"# Run report: {summary['scenario']} ({summary['mode']}, {summary['controller']}, "
        f"seed {summary['seed']})",
        "",
        f"Simulated {summary['simulated_s']:.1f} s in {summary['wall_s']:.1f} s wall "
        f"({summary['real_time_factor']:.2f}x real time), {summary['robots']} robots, "
        f"{summary['control_rate_hz']:.0f} Hz control, {summary['exchange_rate_hz']:.0f} Hz exchange.",
        "",
        "| objective | result | figure |",
        "|---|---|---|",
        f"| (i) connectivity kept ({o['i_connectivity']['pairs']} pairs) | "
        f"{mark[o['i_connectivity']['pass']]} | worst margin to L_min/L_max "
        f"{o['i_connectivity']['worst_margin_m']:.3f} m |",
        f"| (ii) no collision ({o['ii_collision']['pairs']} pairs) | {mark[o['ii_collision']['pass']]} | "
        f"closest approach {_fmt(o['ii_collision']['min_distance_m'])} m |",
        f"| (iii) formation after {o['iii_formation']['after_s']:.0f} s | "
        f"{mark[o['iii_formation']['pass']]} | max distance error "
        f"{o['iii_formation']['max_distance_error_m']:.4f} m, max bearing error "
        f"{o['iii_formation']['max_bearing_error_rad']:.4f} rad |",
        f"| voltage after {o['voltage']['after_s']:.0f} s | {mark[o['voltage']['pass']]} | "
        f"{100 * o['voltage']['saturated_fraction']:.2f} % ticks at the limit, "
        f"{o['voltage']['limit_to_limit_flips']} limit-to-limit flips, p99 step "
        f"{o['voltage']['step_p99_v']:.3f} V |",
        "",
        "| edge | kind | min l [m] | max l [m] | steady max e_l [m] | steady max e_phi [rad] |",
        "|---|---|---|---|---|---|",
    ]
    for e in summary["edges"]:  # type: ignore[union-attr]
        lines.append(
            f"| {e['i']}-{e['j']} | {e['kind']} | {e['min_distance_m']:.3f} | {e['max_distance_m']:.3f} | "
            f"{_fmt(e.get('steady_max_distance_error_m'), 4)} | {_fmt(e.get('steady_max_bearing_error_rad'), 4)} |"
        )
    lines += _timing_lines(summary.get("timing") or {})
    lines += ["", "Plots: trajectories.png, distances.png, bearing_errors.png, wheels.png.", ""]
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


def _fmt(value: object, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
