"""Plots of a run (PNG, matplotlib's non-interactive backend): from ground truth, and for
the rig's runs the timing (``timing.png``, from ``summary.json``'s timing and the samples
the firmware processes leave in ``timing/``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil.metrics import SETTLE_S, TruthView, _wrap, frame_heading, pair_kinds  # noqa: E402
from runtime.driver_profiles import driver_profile  # noqa: E402
from runtime.scenario import Scenario  # noqa: E402
from runtime.timing import cpu_per_tick_us  # noqa: E402

_SNAPSHOTS = 6


def write_plots(scenario: Scenario, truth: np.ndarray, out: Path) -> list[Path]:
    """Write trajectories, distances, bearing errors and wheel signals; return the paths."""
    view = TruthView.of(truth, scenario.robot_count)
    hx, hy = view.points(scenario.offset_m)
    kinds = pair_kinds(scenario, hx[0], hy[0])
    paths = [
        _trajectories(scenario, view, hx, hy, out / "trajectories.png"),
        _distances(scenario, view, hx, hy, kinds, out / "distances.png"),
        _formation_errors(scenario, view, hx, hy, out / "bearing_errors.png"),
        _wheels(scenario, view, out / "wheels.png"),
    ]
    plt.close("all")
    return paths


def _trajectories(s: Scenario, v: TruthView, hx: np.ndarray, hy: np.ndarray, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 7))
    colours = plt.cm.tab10(np.arange(s.robot_count))
    for k in range(s.robot_count):
        ax.plot(hx[:, k], hy[:, k], lw=0.8, color=colours[k], label="leader" if k == 0 else f"follower {k}")
    for idx in np.linspace(0, len(v.t) - 1, _SNAPSHOTS).astype(int):
        for f in s.followers:
            ax.plot([hx[idx, f.index], hx[idx, f.parent]], [hy[idx, f.index], hy[idx, f.parent]],
                    color="0.3", lw=0.8)
        ax.scatter(hx[idx], hy[idx], c=colours, s=18, zorder=3)
        ax.annotate(f"{v.t[idx]:.0f} s", (hx[idx, 0], hy[idx, 0]), fontsize=7,
                    xytext=(4, 4), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{s.name}: offset-point trajectories, formation snapshots")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _distances(s: Scenario, v: TruthView, hx: np.ndarray, hy: np.ndarray,
               kinds: dict[tuple[int, int], str], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(9, 5))
    styles = {"formation": "-", "connectivity": "--", "collision": ":"}
    for (i, j), kind in kinds.items():
        ax.plot(v.t, np.hypot(hx[:, j] - hx[:, i], hy[:, j] - hy[:, i]), styles[kind], lw=0.9,
                label=f"{i}-{j} {kind}")
    b = s.bounds
    for value, name, colour in ((b.l_min_m, "L_min", "red"), (b.l_max_m, "L_max", "red"),
                                (b.l_p_m, "L_p", "orange")):
        ax.axhline(value, color=colour, lw=1.2, ls="-.", label=name)
    for l_d in sorted({round(s.target(f.index).l_d_m, 6) for f in s.followers}):
        ax.axhline(l_d, color="green", lw=0.8, ls="-.", label=f"l_d = {l_d:.2f} m")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance between offset points [m]")
    ax.set_title("Pair distances against the bounds")
    ax.legend(fontsize=7, ncol=3, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _formation_errors(s: Scenario, v: TruthView, hx: np.ndarray, hy: np.ndarray, path: Path) -> Path:
    fig, (ax_l, ax_p) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    heading = frame_heading(s, v.t)
    for f in s.followers:
        target = s.target(f.index)
        dx, dy = hx[:, f.parent] - hx[:, f.index], hy[:, f.parent] - hy[:, f.index]
        ax_l.plot(v.t, np.abs(np.hypot(dx, dy) - target.l_d_m), lw=0.8, label=f"{f.index} -> {f.parent}")
        ax_p.plot(v.t, np.abs(_wrap(np.arctan2(dy, dx) - target.bearing_rad - heading)), lw=0.8,
                  label=f"{f.index} -> {f.parent}")
    for ax, zeta, unit in ((ax_l, 0.02, "m"), (ax_p, 0.02, "rad")):
        ax.set_yscale("log")
        ax.axhline(zeta, color="red", ls="-.", lw=1, label=f"zeta = {zeta} {unit}")
        ax.axvline(SETTLE_S, color="0.5", ls=":", lw=1)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, ncol=3)
    ax_l.set_ylabel("|l - l_d| [m]")
    ax_p.set_ylabel("|phi - phi_d| [rad]")
    ax_p.set_xlabel("t [s]")
    ax_l.set_title("Formation errors of each follower to its parent")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _wheels(s: Scenario, v: TruthView, path: Path) -> Path:
    n = s.robot_count
    fig, axes = plt.subplots(n, 2, figsize=(11, 1.8 * n + 1), sharex=True, squeeze=False)
    limit = driver_profile(s).voltage_limit_v
    for k in range(n):
        ax_u, ax_i = axes[k]
        ax_u.plot(v.t, v.u[:, k, 0], lw=0.5, label="right")
        ax_u.plot(v.t, v.u[:, k, 1], lw=0.5, label="left")
        ax_u.axhline(limit, color="red", lw=0.8, ls="-.")
        ax_u.axhline(-limit, color="red", lw=0.8, ls="-.")
        ax_u.set_ylabel(f"robot {k}\nu [V]")
        ax_i.plot(v.t, v.i[:, k, 0], lw=0.5, label="right")
        ax_i.plot(v.t, v.i[:, k, 1], lw=0.5, label="left")
        ax_i.set_ylabel("i [A]")
        for ax in (ax_u, ax_i):
            ax.grid(alpha=0.3)
    axes[0, 0].set_title("Applied wheel voltages (after saturation)")
    axes[0, 1].set_title("Motor currents")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


_TIMING_SERIES = (("feedback_to_voltage", "feedback -> voltage frame latency"),
                  ("compute", "control step"), ("wake_lateness", "wake-up lateness (real time)"))


def write_timing_plot(timing: dict[str, Any], run_dir: Path) -> Path | None:
    """``timing.png`` of a rig run: per robot, the distribution tails of the feedback-to-voltage
    latency, the control step and (real time) the wake-up lateness, as exceedance curves
    (the fraction of cycles above a value: p99 is where a curve crosses 0.01); and the CPU
    time per tick of every process. None for an in-process run (no timing)."""
    robots = timing.get("robots") or []
    if not robots:
        return None
    samples: dict[int, dict[str, np.ndarray]] = {}
    for r in robots:
        path = run_dir / "timing" / f"robot{r['robot']}_samples.npz"
        if path.exists():
            with np.load(path) as data:
                samples[int(r["robot"])] = {name: data[name] for name in data.files}
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    colours = plt.cm.tab10(np.arange(max(len(robots), 1)))
    for ax, (name, title) in zip(axes.flat[:3], _TIMING_SERIES, strict=True):
        drawn = False
        for k, series in sorted(samples.items()):
            values_us = np.sort(series.get(name, np.empty(0))) / 1e3
            values_us = values_us[values_us > 0]
            if len(values_us) < 2:
                continue
            above = 1.0 - np.arange(len(values_us)) / len(values_us)
            ax.step(values_us, above, where="post", lw=0.9, color=colours[k % len(colours)],
                    label="leader" if k == 0 else f"robot {k}")
            drawn = True
        ax.set_title(title, fontsize=10)
        if drawn:
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.axhline(0.01, color="0.5", lw=0.6, ls="--")
            ax.set_xlabel("[µs]")
            ax.set_ylabel("fraction of cycles above")
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3, which="both")
        else:
            ax.text(0.5, 0.5, "no samples (lockstep runs have no wall-clock deadline)"
                    if name == "wake_lateness" else "no samples", ha="center", va="center",
                    transform=ax.transAxes, fontsize=9)
            ax.set_axis_off()
    _cpu_bars(axes.flat[3], timing)
    fig.suptitle(f"rig timing ({robots[0].get('mode', '?')}): per robot, and CPU per tick", fontsize=11)
    fig.tight_layout()
    path = run_dir / "timing.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _cpu_bars(ax: Any, timing: dict[str, Any]) -> None:
    known = cpu_per_tick_us(timing)
    if not known:
        ax.text(0.5, 0.5, "no CPU figures", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return
    labels = [label for label, _ in known]
    values = [us for _, us in known]
    ax.barh(range(len(values)), values, color="tab:gray")
    ax.set_yticks(range(len(values)), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("CPU time per tick [µs] (all threads)")
    ax.set_title(f"CPU per tick: {sum(values):.0f} µs in all", fontsize=10)
    ax.grid(alpha=0.3, axis="x")
