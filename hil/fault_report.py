"""What a run injected and what its processes detected: ``summary.json``'s ``faults`` and its report section.

Injected: the scenario's ``[[faults]]`` entries, and what the fault layer
did (``runtime.faults``: CAN frames lost, corrupted and delayed per bus and
direction; neighbour states hidden by loss or partition and delayed per
receiver). Detected: what the firmware and drivers saw of it, from their
own counters (frames refused by reason: bad CRC or length, out of
sequence at the firmware, commands refused by the drivers; ticks a firmware
held its estimate for want of a complete feedback sample; ticks with a
partner's state stale; neighbours given up; watchdog trips; driver
over-currents and the firmware's holds for them; restarts).
The objectives during and after each fault are ``hil.metrics.fault_windows``.
"""

from __future__ import annotations

from typing import Any

from runtime.scenario import Scenario


def injected(scenario: Scenario) -> list[dict[str, Any]]:
    """The ``[[faults]]`` entries, each with its one-line description."""
    return [{"fault": f.index, "kind": f.kind, "target": f.target, "start_s": f.start_s, "end_s": f.end_s,
             "rate": f.rate, "delay_s": f.delay_s, "jitter_s": f.jitter_s, "restart": f.restart,
             "description": f.describe()} for f in scenario.faults]


def _sum(per_bus: list[dict[str, dict[str, int]]] | None, what: str, direction: str) -> int:
    return sum(b[what][direction] for b in per_bus or [])


def detected(scenario: Scenario, inprocess: dict[str, Any], timing: dict[str, Any]) -> dict[str, Any]:
    """The fault layer's and the processes' counters, from an in-process run's ``RunRecord.faults`` or
    from a rig run's timing files (``timing``: ``summary.json``'s ``timing``)."""
    n = scenario.robot_count
    if inprocess:
        can, neighbour, firmware = inprocess["can"], inprocess["neighbour"], inprocess["firmware"]
        drivers, restarts = inprocess["drivers"], inprocess["restarts"]
        firmware = [{**f, "over_current_holds": h} for f, h in zip(firmware, inprocess["over_current_holds"],
                                                                   strict=True)]
    else:
        plant = timing.get("plant") or {}
        robots = {r["robot"]: r for r in timing.get("robots") or []}
        can = plant.get("can_faults")
        per = [robots.get(k, {}) for k in range(n)]
        neighbour = [r.get("neighbour_faults") for r in per]
        neighbour = None if all(x is None for x in neighbour) else neighbour
        firmware = [{"bad_frames": r.get("bad_frames", 0), "out_of_sequence_frames": r.get("out_of_sequence_frames", 0),
                     "stale_neighbour_ticks": r.get("stale_neighbour_ticks", 0),
                     "held_feedback_ticks": r.get("held_feedback_ticks", 0),
                     "over_current_holds": r.get("over_current_holds", 0),
                     "neighbours_given_up": r.get("neighbours_given_up", [])} for r in per]
        drivers = [{"rejected_commands": (plant.get("rejected_commands") or [0] * n)[k],
                    "watchdog_trips": (plant.get("watchdog_trips") or [0] * n)[k],
                    "over_current_trips": (plant.get("over_current_trips") or [0] * n)[k]} for k in range(n)]
        restarts = timing.get("restarts") or [0] * n
    return {
        "can_per_bus": can,
        "can_total": None if can is None else {
            what: {d: _sum(can, what, d) for d in ("to_firmware", "to_driver")}
            for what in ("lost", "corrupted", "delayed")},
        "neighbour_per_robot": neighbour,
        "frames_refused": {
            "firmware_bad_crc_or_length": [f["bad_frames"] for f in firmware],
            "firmware_out_of_sequence": [f["out_of_sequence_frames"] for f in firmware],
            "drivers_refused_commands": [d["rejected_commands"] for d in drivers],
        },
        "stale_neighbour_ticks": [f["stale_neighbour_ticks"] for f in firmware],
        "held_feedback_ticks": [f.get("held_feedback_ticks", 0) for f in firmware],
        "neighbours_given_up": [f["neighbours_given_up"] for f in firmware],
        "watchdog_trips": [d["watchdog_trips"] for d in drivers],
        "over_current_trips": [d.get("over_current_trips", 0) for d in drivers],
        "over_current_holds": [f.get("over_current_holds", 0) for f in firmware],
        "restarts": list(restarts),
    }


def _num(value: object, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def report_lines(faults: dict[str, Any]) -> list[str]:
    """The report's "Faults" section of a summary's ``faults``."""
    lines = ["", "## Faults", "", "Injected:", ""]
    lines += [f"- {f['description']}" for f in faults.get("injected") or []]
    d = faults.get("detected") or {}
    total = d.get("can_total")
    if total:
        lines += ["", "CAN frames, to firmware / to drivers: lost {} / {}, corrupted {} / {}, delayed {} / {}.".format(
            *(total[w][x] for w in ("lost", "corrupted", "delayed") for x in ("to_firmware", "to_driver")))]
    neighbour = d.get("neighbour_per_robot")
    if neighbour:
        lines += ["", "Neighbour states per receiving robot, hidden by loss / by a partition / delayed: "
                  + ", ".join(f"{k}: {s['lost']}/{s['partitioned']}/{s['delayed']}"
                              for k, s in enumerate(neighbour) if s) + "."]
    refused = d.get("frames_refused")
    if refused:
        lines += ["", "Detected, per robot: frames refused by the firmware for CRC or length "
                  f"{refused['firmware_bad_crc_or_length']}, out of sequence {refused['firmware_out_of_sequence']}; "
                  f"commands refused by the drivers {refused['drivers_refused_commands']}; ticks holding the "
                  f"estimate for want of a complete feedback sample {d.get('held_feedback_ticks')}; ticks with a "
                  f"partner's state stale {d['stale_neighbour_ticks']}; neighbours given up "
                  f"{d['neighbours_given_up']}; watchdog trips {d['watchdog_trips']}; driver over-currents "
                  f"{d.get('over_current_trips')}, firmware holds for them {d.get('over_current_holds')}; "
                  f"restarts {d['restarts']}."]
    windows = faults.get("windows") or []
    if windows:
        lines += ["", "| fault | window | (i) worst margin [m] | (ii) closest [m] | max e_l [m] | max e_phi [rad] "
                  "| back within (zeta1, zeta2) after |", "|---|---|---|---|---|---|---|"]
        for w in windows:
            for name in ("during", "after"):
                fig = w[name]
                if fig is None:
                    continue
                back = "" if name == "during" else (
                    "never" if w["recovered_after_s"] is None else f"{w['recovered_after_s']:.2f} s")
                lines.append(
                    f"| {w['description']} | {name} | {_num(fig['worst_connectivity_margin_m'], 3)} "
                    f"{'' if fig['i_pass'] else 'FAIL'} | {_num(fig['min_collision_distance_m'], 3)} "
                    f"{'' if fig['ii_pass'] else 'FAIL'} | {fig['max_distance_error_m']:.4f} "
                    f"| {fig['max_bearing_error_rad']:.4f} | {back} |")
    return lines
