"""The plant on its own: emulated motor drivers and physics of a scenario's robots, ``formation-sil plant``.

    formation-sil plant --scenario FILE --can socketcan:vcan [--robots 1,2] \\
        [--router tcp/127.0.0.1:7447] [--out DIR] [--duration S]

The rig's plant (``plant.process.PlantRig``: the same drivers of the scenario's profile, the same
physics, ``truth.csv``), started by hand, running in **real time from the moment it starts**, as
real drivers do: it waits for no firmware (no start barrier), and drivers that hear no command
apply nothing (the reference drivers' 50 ms watchdog, a VESC's command timeout), so its robots
stand at their start poses until their firmware drive them. It still sends the rig's SYNC after
each tick's driver frames; the standalone firmware (``formation-sil firmware``) ignores it and
runs on its own clock, as it must on a bus of real drivers.

- ``--can``: ``socketcan:PREFIX`` or ``socketcand:HOST:PORT:PREFIX``; robot k's bus is
  ``PREFIX`` + k (``vcan`` gives ``vcan0``, ``vcan1``, ...), as in the rig.
- ``--robots``: simulate only these (a comma-separated list): the others are real robots, with
  their own drivers on their own buses; the plant opens no bus for them and leaves their columns
  out of ``truth.csv`` (it cannot know where a real robot is).
- ``--router tcp/127.0.0.1:PORT``: host the fleet's Zenoh router (loopback only, multicast
  scouting off, no authentication) for the firmware to connect to; across machines use a
  ``zenohd`` (README, "Zenoh security").
- Writes ``truth.csv``, ``timing/plant.json`` and the resolved ``scenario.toml`` into ``--out``
  after ``--duration`` (the scenario's ``duration_s`` by default, exit 0) or on SIGINT, SIGTERM,
  SIGHUP (exit ``128 + signal``), and records each of its buses, every frame it sends and
  receives, in ``--out``/``can/<channel>.log`` (candump ``-L``, ``runtime.standalone.RecordedBus``,
  as the firmware command does).

Bad input (an option, the scenario, an unknown driver profile, a robot not in the scenario, a bus
that does not exist, a router that cannot listen): one line, exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import can

from plant.process import PlantRig, _realtime_ticks
from runtime.clock import monotonic_ns
from runtime.rigargs import RigArgs, StopRequest
from runtime.scenario import DRIVER_PROFILES, Scenario, ScenarioError, load_scenario
from runtime.standalone import (
    OneLineParser,
    RecordedBus,
    StandaloneError,
    StopSignals,
    fail,
    open_checked_bus,
    parse_can,
    parse_endpoint,
)
from runtime.zenoh_setup import LOOPBACK_HOST, ZenohRouter, ZenohSetupError

PROG = "formation-sil plant"
REPORT_EVERY_S = 5.0


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description="Run the plant (emulated drivers and physics) alone, in real "
                      "time, for standalone firmware or beside real robots. See README, \"Firmware and plant "
                      "on their own\".")
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the embedded default)")
    p.add_argument("--can", required=True, metavar="SPEC",
                   help="socketcan:PREFIX or socketcand:HOST:PORT:PREFIX; robot k's bus is PREFIX + k")
    p.add_argument("--robots", metavar="LIST", help="simulate only these robots, e.g. 1,2 (default: all)")
    p.add_argument("--router", metavar="ENDPOINT", help="host the Zenoh router on tcp/127.0.0.1:PORT")
    p.add_argument("--drivers", metavar="PROFILE", help=f"override [drivers] profile: {', '.join(DRIVER_PROFILES)}")
    p.add_argument("--duration", type=float, metavar="S", help="override duration_s [s]")
    p.add_argument("--out", type=Path, metavar="DIR", help="truth.csv and timing (default runs/plant-<time>)")
    return p


def _robots(text: str | None, n: int) -> list[int]:
    if text is None:
        return list(range(n))
    try:
        robots = sorted({int(k) for k in text.split(",")})
    except ValueError:
        robots = [-1]
    if not robots or not all(0 <= k < n for k in robots):
        raise StandaloneError(f"--robots {text!r}: expected a comma-separated list of robot indices in 0..{n - 1}")
    return robots


def _scenario(a: argparse.Namespace) -> Scenario:
    scenario = load_scenario(a.scenario)
    drivers, duration = a.drivers, a.duration
    if drivers is not None and drivers not in DRIVER_PROFILES:
        raise StandaloneError(f"--drivers {drivers!r}: unknown driver profile "
                              f"(known: {', '.join(DRIVER_PROFILES)})")
    changes: dict[str, object] = {}
    if drivers is not None:
        changes["driver_profile"] = drivers
    if duration is not None:
        changes["duration_s"] = duration
    return scenario.with_overrides(**changes) if changes else scenario


def _router_port(endpoint: str) -> int:
    host, _, port = endpoint.partition("/")[2].rpartition(":")
    if not endpoint.startswith("tcp/") or host not in (LOOPBACK_HOST, "localhost"):
        raise StandaloneError(f"--router {endpoint}: the plant hosts a router on tcp/127.0.0.1:PORT only; "
                              "across machines run zenohd")
    return int(port)


def run(rig: PlantRig, robots: list[int], out: Path) -> None:
    """Real time from now until the scenario's ticks are done or a stop signal."""
    ticks = rig.scenario.ticks
    start_wall, start_cpu = time.monotonic(), time.process_time()
    report = start_wall + REPORT_EVERY_S
    try:
        for tick in _realtime_ticks(rig, ticks, monotonic_ns()):
            if StopRequest.requested:
                break
            # robot by robot: the commands of the last period act from this tick, its feedback goes out
            rig.send_feedback(tick, latch_commands=True)
            rig.integrate(tick)
            if time.monotonic() > report:
                report += REPORT_EVERY_S
                print(f"plant: t = {rig.done * rig.period_ns * 1e-9:.1f} s", file=sys.stderr, flush=True)
    finally:
        rig.close()
        rig.write(time.monotonic() - start_wall, time.process_time() - start_cpu)  # our robots' columns only
    print(f"plant: {rig.done} ticks ({rig.done * rig.period_ns * 1e-9:.3f} s); truth in {out / 'truth.csv'}",
          file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    StopSignals.install()
    a = build_parser().parse_args(argv)
    buses: list[can.BusABC] = []
    try:
        scenario = _scenario(a)
        robots = _robots(a.robots, scenario.robot_count)
        spec = parse_can(a.can)
        router_port = None if a.router is None else _router_port(parse_endpoint(a.router, "--router"))
        configs = {k: spec.bus_config(str(k)) for k in robots}
        for k in robots:  # a real robot has no bus of ours (nor drivers, nor truth columns)
            buses.append(open_checked_bus(spec, configs[k]))
        router = None if router_port is None else ZenohRouter(router_port).open()
    except (StandaloneError, ScenarioError, ZenohSetupError) as exc:
        for bus in buses:
            bus.shutdown()
        return fail(PROG, exc)
    out = a.out or Path("runs") / f"plant-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(scenario.to_toml())
    # every frame of each bus, both directions, as the firmware command records its own
    buses = [RecordedBus(bus, out / "can" / f"{configs[k].channel}.log", configs[k].channel)
             for k, bus in zip(robots, buses, strict=True)]
    args = RigArgs(scenario=out / "scenario.toml", run_dir=out, mode="realtime", router_port=router_port or 0,
                   can_interface=spec.interface, can_port=spec.port, channel_prefix=spec.channel,
                   robots=tuple(robots))
    try:
        rig = PlantRig(args, buses=buses)
        print(f"plant: robots {robots} on {spec} ({', '.join(c.channel for c in configs.values())}), "
              f"{scenario.drivers.profile} drivers, {scenario.duration_s:g} s in real time"
              + ("" if router is None else f"; Zenoh router on {a.router}"), file=sys.stderr, flush=True)
        run(rig, robots, out)
    finally:
        if router is not None:
            router.close()
    return StopSignals.exit_status()


if __name__ == "__main__":
    sys.exit(main())
