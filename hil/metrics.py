"""The paper's three objectives and the run's figures, measured from ground truth.

Pure numpy on the ``truth.csv`` table; never the controllers' estimates.

An objective judged on a window (iii after ``SETTLE_S``, voltage after
``SATURATION_GRACE_S``) whose window holds no tick is not evaluated:
``"pass": None, "evaluated": False`` and a ``reason``; ``all_pass`` is true
only when every objective was evaluated and passed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.driver_profiles import driver_profile
from runtime.scenario import Scenario

SETTLE_S = 20.0  # objective (iii) is judged after this time
ZETA_DISTANCE_M = 0.02
ZETA_BEARING_RAD = 0.02
SATURATION_GRACE_S = 2.0  # voltage saturation is judged after this time
SATURATION_LIMIT_FRACTION = 0.01
FAULT_RECOVERY_S = 5.0  # with injected faults, (iii) is judged from this long after the last one ends


@dataclass(frozen=True)
class TruthView:
    """Named views into a truth table: time (ticks,), pose/wheel arrays (ticks, n)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    w: np.ndarray  # (ticks, n, 2)
    i: np.ndarray  # (ticks, n, 2)
    u: np.ndarray  # (ticks, n, 2)

    @classmethod
    def of(cls, truth: np.ndarray, robot_count: int) -> TruthView:
        """Views of a (ticks, 1 + 9 n) truth table.

        Raises
        ------
        ValueError
            If the table is not two-dimensional with ``1 + 9 * robot_count`` columns.
        """
        expected = 1 + 9 * robot_count
        if truth.ndim != 2 or truth.shape[1] != expected:
            raise ValueError(f"truth has shape {truth.shape}, expected (ticks, {expected}) for {robot_count} robots")
        per = truth[:, 1:].reshape(truth.shape[0], robot_count, 9)
        return cls(t=truth[:, 0], x=per[:, :, 0], y=per[:, :, 1], theta=per[:, :, 2],
                   w=per[:, :, 3:5], i=per[:, :, 5:7], u=per[:, :, 7:9])

    def points(self, offset_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Offset points ``h`` of every robot, (ticks, n) each."""
        return self.x + offset_m * np.cos(self.theta), self.y + offset_m * np.sin(self.theta)


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + np.pi, 2 * np.pi) - np.pi


def frame_heading(scenario: Scenario, t: np.ndarray) -> np.ndarray:
    """The formation frame's heading over time (constant in world mode)."""
    if scenario.bearing_frame == "world":
        return np.full_like(t, scenario.formation_heading_rad)
    return np.array([scenario.path.sample(float(tt)).heading_rad for tt in t])


def pair_kinds(scenario: Scenario, hx0: np.ndarray, hy0: np.ndarray) -> dict[tuple[int, int], str]:
    """Every pair's kind: "formation" (a follower and its parent), else by the start distance:
    "connectivity" (started connected) or "collision" (started at or beyond ``L_max``)."""
    kinds = {}
    parents = {f.index: f.parent for f in scenario.followers}
    for i in range(scenario.robot_count):
        for j in range(i + 1, scenario.robot_count):
            if parents.get(j) == i or parents.get(i) == j:
                kinds[(i, j)] = "formation"
            else:
                l0 = math.hypot(hx0[j] - hx0[i], hy0[j] - hy0[i])
                kinds[(i, j)] = "connectivity" if l0 < scenario.bounds.l_max_m else "collision"
    return kinds


def _not_evaluated(after_s: float, t: np.ndarray) -> str:
    """Why a window starting at ``after_s`` holds no tick."""
    return f"no tick at or after {after_s:g} s; the last is at {float(t[-1]):.3f} s"


def formation_after_s(scenario: Scenario) -> float:
    """Where the window of (iii) starts [s]: ``SETTLE_S``; with injected faults, not before
    ``FAULT_RECOVERY_S`` after the last one ends ((i) and (ii) are judged throughout)."""
    if not scenario.faults:
        return SETTLE_S
    return max(SETTLE_S, max(f.end_s for f in scenario.faults) + FAULT_RECOVERY_S)


def evaluate(scenario: Scenario, truth: np.ndarray) -> dict[str, Any]:
    """Objectives, per-edge metrics and voltage figures of one run (JSON-ready but for inf).

    ``truth``: (ticks, 1 + 9 n), the ``truth.csv`` table. Every objective has
    ``pass`` (bool, or None when not evaluated), ``evaluated``, ``reason``
    (None, or why it was not evaluated) and its figures (None when not
    evaluated). The windowed ones have ``after_s`` (the window's start [s])
    and ``window_ticks``.

    Raises
    ------
    ValueError
        If ``truth`` has no tick or its columns do not match the scenario's robot count.
    """
    view = TruthView.of(truth, scenario.robot_count)
    if len(view.t) == 0:
        raise ValueError("truth has no tick")
    hx, hy = view.points(scenario.offset_m)
    b = scenario.bounds
    kinds = pair_kinds(scenario, hx[0], hy[0])
    after_s = formation_after_s(scenario)
    settle = view.t >= after_s
    settled = bool(settle.any())
    ticks = len(view.t)
    # Per tick, over the pairs: the worst connectivity margin, the closest collision pair, the largest
    # formation errors (what the fault windows are judged on).
    margin_t, closest_t = np.full(ticks, math.inf), np.full(ticks, math.inf)
    err_l_t, err_phi_t = np.zeros(ticks), np.zeros(ticks)
    heading = frame_heading(scenario, view.t)
    edges = []
    connected_margin = math.inf
    collision_min = math.inf
    worst_l = worst_phi = 0.0
    for (i, j), kind in kinds.items():
        dist = np.hypot(hx[:, j] - hx[:, i], hy[:, j] - hy[:, i])
        edge: dict[str, Any] = {"i": i, "j": j, "kind": kind, "min_distance_m": float(dist.min()),
                                   "max_distance_m": float(dist.max())}
        if kind in ("formation", "connectivity"):
            margin = np.minimum(dist - b.l_min_m, b.l_max_m - dist)
            connected_margin = min(connected_margin, float(np.min(margin)))
            np.minimum(margin_t, margin, out=margin_t)
        else:
            collision_min = min(collision_min, float(dist.min()))
            np.minimum(closest_t, dist, out=closest_t)
        if kind == "formation":
            child, parent = (j, i) if scenario.followers[j - 1].parent == i else (i, j)
            target = scenario.target(child)
            # Bearing from the follower (child) to its parent, as the law defines it.
            phi = np.arctan2(hy[:, parent] - hy[:, child], hx[:, parent] - hx[:, child])
            e_l = dist - target.l_d_m
            e_phi = _wrap(phi - target.bearing_rad - heading)
            np.maximum(err_l_t, np.abs(e_l), out=err_l_t)
            np.maximum(err_phi_t, np.abs(e_phi), out=err_phi_t)
            steady: dict[str, float | None] = dict.fromkeys(
                ("steady_max_distance_error_m", "steady_max_bearing_error_rad", "steady_rms_distance_error_m"))
            if settled:
                max_l, max_phi = float(np.abs(e_l[settle]).max()), float(np.abs(e_phi[settle]).max())
                steady = {"steady_max_distance_error_m": max_l, "steady_max_bearing_error_rad": max_phi,
                          "steady_rms_distance_error_m": float(np.sqrt(np.mean(e_l[settle] ** 2)))}
                worst_l, worst_phi = max(worst_l, max_l), max(worst_phi, max_phi)
            edge.update({
                "i": child, "j": parent, "l_d_m": target.l_d_m,
                "phi_d_rad": float(_wrap(np.array(target.bearing_rad + scenario.formation_heading_rad))),
                **steady,
                "final_distance_error_m": float(e_l[-1]), "final_bearing_error_rad": float(e_phi[-1]),
            })
        edges.append(edge)
    formation: dict[str, Any] = {
        "pass": worst_l <= ZETA_DISTANCE_M and worst_phi <= ZETA_BEARING_RAD, "evaluated": True, "reason": None,
        "after_s": after_s, "window_ticks": int(settle.sum()), "max_distance_error_m": worst_l,
        "max_bearing_error_rad": worst_phi, "zeta1_m": ZETA_DISTANCE_M, "zeta2_rad": ZETA_BEARING_RAD}
    if not settled:
        formation.update({"pass": None, "evaluated": False, "reason": _not_evaluated(after_s, view.t),
                          "max_distance_error_m": None, "max_bearing_error_rad": None})
    voltage: dict[str, Any] = voltage_figures(scenario, view)
    if voltage["window_ticks"]:
        voltage = {"pass": voltage["saturated_fraction"] < SATURATION_LIMIT_FRACTION
                   and voltage["limit_to_limit_flips"] == 0, "evaluated": True, "reason": None, **voltage}
    else:
        voltage = {"pass": None, "evaluated": False, "reason": _not_evaluated(SATURATION_GRACE_S, view.t),
                   **voltage}
    objectives: dict[str, dict[str, Any]] = {
        "i_connectivity": {"pass": connected_margin > 0.0, "evaluated": True, "reason": None,
                           "worst_margin_m": connected_margin,
                           "pairs": sum(k != "collision" for k in kinds.values())},
        "ii_collision": {"pass": collision_min > b.l_min_m, "evaluated": True, "reason": None,
                         "min_distance_m": collision_min,
                         "pairs": sum(k == "collision" for k in kinds.values())},
        "iii_formation": formation,
        "voltage": voltage,
    }
    if not math.isfinite(collision_min):
        objectives["ii_collision"]["min_distance_m"] = None
        objectives["ii_collision"]["pass"] = True  # no pair started out of range: nothing can collide
    result = {"objectives": objectives, "edges": edges, "all_pass": all_passed(objectives),
              "stalls": stalls(scenario, view)}
    if scenario.faults:
        result["fault_windows"] = fault_windows(scenario, view.t, margin_t, closest_t, err_l_t, err_phi_t)
    return result


def _window(mask: np.ndarray, margin_t: np.ndarray, closest_t: np.ndarray, err_l_t: np.ndarray,
            err_phi_t: np.ndarray, l_min_m: float) -> dict[str, Any] | None:
    """The objectives' figures over the ticks of ``mask`` (None if it holds none)."""
    if not mask.any():
        return None
    margin, closest = float(margin_t[mask].min()), float(closest_t[mask].min())
    max_l, max_phi = float(err_l_t[mask].max()), float(err_phi_t[mask].max())
    return {"ticks": int(mask.sum()), "worst_connectivity_margin_m": margin, "i_pass": margin > 0.0,
            "min_collision_distance_m": closest, "ii_pass": closest > l_min_m,
            "max_distance_error_m": max_l, "max_bearing_error_rad": max_phi,
            "iii_within_bounds": max_l <= ZETA_DISTANCE_M and max_phi <= ZETA_BEARING_RAD}


def fault_windows(scenario: Scenario, t: np.ndarray, margin_t: np.ndarray, closest_t: np.ndarray,
                  err_l_t: np.ndarray, err_phi_t: np.ndarray) -> list[dict[str, Any]]:
    """Per injected fault: the objectives during it and after it, and how long the formation took to
    come back within (zeta1, zeta2) for good after it ended (``recovered_after_s``, None: never).

    ``*_t``: per tick (t,) the worst connectivity margin [m], the closest collision pair [m] (inf:
    none), the largest distance [m] and bearing [rad] errors over the formation edges.
    """
    l_min = scenario.bounds.l_min_m
    outside = (err_l_t > ZETA_DISTANCE_M) | (err_phi_t > ZETA_BEARING_RAD)
    windows = []
    for f in scenario.faults:
        during, after = (t >= f.start_s) & (t < f.end_s), t >= f.end_s
        recovered: float | None = None
        if after.any():
            first = int(np.argmax(after))
            bad = np.flatnonzero(outside[first:])
            if not len(bad):
                recovered = 0.0
            elif first + int(bad[-1]) + 1 < len(t):
                recovered = float(t[first + int(bad[-1]) + 1]) - f.end_s
        windows.append({"fault": f.index, "kind": f.kind, "target": f.target, "start_s": f.start_s,
                        "end_s": f.end_s, "description": f.describe(),
                        "during": _window(during, margin_t, closest_t, err_l_t, err_phi_t, l_min),
                        "after": _window(after, margin_t, closest_t, err_l_t, err_phi_t, l_min),
                        "recovered_after_s": recovered})
    return windows


STALL_WINDOW_S = 5.0  # a formation error that has not shrunk by STALL_PROGRESS over this long ...
STALL_PROGRESS = 0.1
STALL_STEP_S = 0.5  # ... checked every this often


def stalls(scenario: Scenario, view: TruthView) -> list[dict[str, Any]]:
    """Followers stuck off their slots by a collision term: the known deadlock of barrier methods.

    A follower stalls where, for at least ``STALL_WINDOW_S``, its formation error (distance error
    plus the bearing error as an arc, ``|e_l| + l_d |e_phi|``) stays above the formation bound and
    shrinks by less than ``STALL_PROGRESS`` of itself, while another pair of it has its barrier
    acting all that time: a pair that started out of range closer than ``L_p`` (its collision
    term), or one that started connected closer than ``L_min + margin`` (the low side of its
    connectivity barrier). Overlapping windows are merged; each stall names the robots that held
    the follower off.
    """
    hx, hy = view.points(scenario.offset_m)
    kinds = pair_kinds(scenario, hx[0], hy[0])
    heading = frame_heading(scenario, view.t)
    period = scenario.period_ns * 1e-9
    window, step = round(STALL_WINDOW_S / period), max(1, round(STALL_STEP_S / period))
    found: list[dict[str, Any]] = []
    if len(view.t) <= window:
        return found
    for f in scenario.followers:
        k, target = f.index, scenario.target(f.index)
        dx, dy = hx[:, f.parent] - hx[:, k], hy[:, f.parent] - hy[:, k]
        error = (np.abs(np.hypot(dx, dy) - target.l_d_m)
                 + target.l_d_m * np.abs(_wrap(np.arctan2(dy, dx) - target.bearing_rad - heading)))
        b = scenario.bounds
        acts_below = {(j if i == k else i): (b.l_p_m if kind == "collision" else b.l_min_m + b.connectivity_margin_m)
                      for (i, j), kind in kinds.items() if kind != "formation" and k in (i, j)}
        others = sorted(acts_below)
        if not others:
            continue
        near = np.stack([np.hypot(hx[:, m] - hx[:, k], hy[:, m] - hy[:, k]) < acts_below[m] for m in others])
        blocked = np.asarray(near.any(axis=0))
        current: dict[str, Any] | None = None
        for start in range(0, len(view.t) - window, step):
            end = start + window
            stuck = (bool(blocked[start:end + 1].all()) and error[start] > ZETA_DISTANCE_M
                     and error[end] > (1.0 - STALL_PROGRESS) * error[start])
            if stuck and current is not None and start <= current["_end"]:
                current["_end"] = end
            elif stuck:
                current = {"robot": k, "_start": start, "_end": end}
                found.append(current)
        for stall in found:
            if stall["robot"] == k and "_start" in stall:
                a, z = stall.pop("_start"), stall.pop("_end")
                stall.update({"from_s": float(view.t[a]), "to_s": float(view.t[z]), "error_m": float(error[z]),
                              "held_off_by": [m for m, row in zip(others, near, strict=True) if row[a:z + 1].any()]})
    return found


def all_passed(objectives: dict[str, dict[str, Any]]) -> bool:
    """True only when every objective was evaluated and passed."""
    return all(bool(o["evaluated"] and o["pass"]) for o in objectives.values())


def voltage_figures(scenario: Scenario, view: TruthView) -> dict[str, Any]:
    """Saturation after the grace period and the voltage's tick-to-tick variation.

    The figures are None when no tick lies in the window (``window_ticks`` 0). The limit is
    the most the scenario's drivers apply: the bus voltage, a VESC's duty limit times it.
    """
    limit = driver_profile(scenario).voltage_limit_v
    late = view.t >= SATURATION_GRACE_S
    u = view.u[late]
    if not u.size:
        return {"after_s": SATURATION_GRACE_S, "window_ticks": 0, "saturated_fraction": None,
                "limit_to_limit_flips": None, "step_p99_v": None, "step_max_v": None}
    at_limit = np.abs(u) >= limit * (1 - 1e-9)
    du = np.abs(np.diff(u, axis=0))
    flips = (at_limit[1:] & at_limit[:-1] & (np.sign(u[1:]) != np.sign(u[:-1])))
    return {
        "after_s": SATURATION_GRACE_S,
        "window_ticks": int(late.sum()),
        "saturated_fraction": float(np.mean(np.any(at_limit, axis=(1, 2)))),
        "limit_to_limit_flips": int(flips.sum()),
        "step_p99_v": float(np.percentile(du, 99)) if du.size else 0.0,
        "step_max_v": float(du.max()) if du.size else 0.0,
    }
