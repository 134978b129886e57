"""Command-line settings shared by the rig's processes (plant, firmware), one definition.

The launcher builds these arguments; each process parses them with
``parse_rig_args``. Everything on loopback: the CAN medium and the Zenoh
router are addressed by port on 127.0.0.1. A process's Zenoh credentials
travel as the path of its own credentials file (``--zenoh-credentials``),
never on the command line itself (which every user can read in ``ps``).
"""

from __future__ import annotations

import argparse
import signal
from dataclasses import dataclass
from pathlib import Path

from runtime.canbus import BusConfig
from runtime.lifeline import follow_lifeline
from runtime.realtime import RtError, RtSettings, add_rt_arguments, rt_settings_from
from runtime.zenoh_setup import Credential, load_credential

MODES = ("lockstep", "realtime")
READY_TIMEOUT_S = 60.0  # start-up barrier: how long plant and firmware wait for every robot [s, wall]
COMMAND_TIMEOUT_S = 2.0  # lockstep: a robot silent this long [s, wall] is marked dead by the plant


@dataclass(frozen=True)
class RigArgs:
    """How a rig process finds its scenario, its bus and the Zenoh router."""

    scenario: Path
    run_dir: Path
    mode: str
    router_port: int
    can_interface: str
    can_port: int | None
    channel_prefix: str
    robot: int | None = None
    mavlink_port: int | None = None  # the launcher's MAVLink router (vehicle side), None: no MAVLink
    ready_timeout_s: float = READY_TIMEOUT_S  # longer where start-up is slow (an emulated guest: minutes)
    command_timeout_s: float = COMMAND_TIMEOUT_S  # longer where a tick can take seconds (an emulated guest)
    zenoh_credentials: Path | None = None  # this process's credentials file; None: a router without security
    restart: bool = False  # a firmware restarted by the launcher after an injected crash (runtime.faults)
    rt: RtSettings | None = None  # SCHED_FIFO priority, CPUs, memory lock (runtime.realtime); None: the default
    robots: tuple[int, ...] | None = None  # the plant: only these robots' drivers and buses (a host of a fleet)
    # the plant of a host of a fleet in real time: "announce" (the coordinator's) or "follow" the fleet's
    # start instant (runtime.fleet_start); None: t = 0 when this plant sees every robot ready
    fleet_start: str | None = None

    def bus_config(self, robot: int) -> BusConfig:
        """The bus of robot ``robot``: ``vcan{robot}`` on the medium, or a kernel SocketCAN interface."""
        channel = f"{self.channel_prefix}{robot}"
        if self.can_interface == "socketcand":
            return BusConfig("socketcand", channel, host="127.0.0.1", port=self.can_port)
        return BusConfig(self.can_interface, channel)

    def zenoh_credential(self) -> Credential | None:
        """The credential this process opens its Zenoh session with (read from its file), if any.

        Raises
        ------
        runtime.zenoh_setup.CredentialError
            If the file is missing, malformed or readable by others than its owner.
        """
        return None if self.zenoh_credentials is None else load_credential(self.zenoh_credentials)

    def to_argv(self) -> list[str]:
        argv = ["--scenario", str(self.scenario), "--run-dir", str(self.run_dir), "--mode", self.mode,
                "--router-port", str(self.router_port), "--can-interface", self.can_interface,
                "--channel-prefix", self.channel_prefix]
        if self.can_port is not None:
            argv += ["--can-port", str(self.can_port)]
        if self.robot is not None:
            argv += ["--robot", str(self.robot)]
        if self.mavlink_port is not None:
            argv += ["--mavlink-port", str(self.mavlink_port)]
        if self.ready_timeout_s != READY_TIMEOUT_S:
            argv += ["--ready-timeout", repr(self.ready_timeout_s)]
        if self.command_timeout_s != COMMAND_TIMEOUT_S:
            argv += ["--command-timeout", repr(self.command_timeout_s)]
        if self.zenoh_credentials is not None:
            argv += ["--zenoh-credentials", str(self.zenoh_credentials)]
        if self.restart:
            argv.append("--restart")
        if self.rt is not None:
            argv += self.rt.to_argv()
        if self.robots is not None:
            argv += ["--robots", ",".join(str(k) for k in self.robots)]
        if self.fleet_start is not None:
            argv += ["--fleet-start", self.fleet_start]
        return argv


def parse_rig_args(argv: list[str] | None, prog: str, needs_robot: bool) -> RigArgs:
    parser = argparse.ArgumentParser(prog=prog, description="A process of the formation rig "
                                     "(started by `formation-sil run`).")
    parser.add_argument("--scenario", type=Path, required=True, help="resolved scenario.toml")
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--mode", choices=MODES, required=True)
    parser.add_argument("--router-port", type=int, required=True, help="Zenoh router on tcp/127.0.0.1:PORT")
    parser.add_argument("--can-interface", choices=("socketcand", "socketcan"), default="socketcand")
    parser.add_argument("--can-port", type=int, help="socketcand medium port on 127.0.0.1")
    parser.add_argument("--channel-prefix", default="vcan")
    parser.add_argument("--robot", type=int, required=needs_robot)
    parser.add_argument("--mavlink-port", type=int, help="MAVLink router's vehicle port on 127.0.0.1")
    parser.add_argument("--ready-timeout", type=float, default=READY_TIMEOUT_S, metavar="S",
                        help="start-up barrier: wait at most S s (wall) for every robot")
    parser.add_argument("--command-timeout", type=float, default=COMMAND_TIMEOUT_S, metavar="S",
                        help="lockstep plant: a robot silent for S s (wall) is marked dead")
    parser.add_argument("--zenoh-credentials", type=Path, metavar="FILE",
                        help="this process's Zenoh user and password (a JSON file of mode 0600)")
    parser.add_argument("--restart", action="store_true",
                        help="firmware restarted after an injected crash: resume from its checkpoint")
    parser.add_argument("--robots", metavar="LIST",
                        help="the plant: only these robots' drivers, buses and truth (comma-separated)")
    parser.add_argument("--fleet-start", choices=("announce", "follow"),
                        help="the real-time plant of a host of a fleet: announce the fleet's start instant (the "
                             "coordinator's) or follow it (runtime.fleet_start)")
    add_rt_arguments(parser)
    a = parser.parse_args(argv)
    try:
        rt = rt_settings_from(a)
    except RtError as exc:
        parser.error(str(exc))
    if a.can_interface == "socketcand" and a.can_port is None:
        parser.error("--can-port is required with --can-interface socketcand")
    for name in ("ready_timeout", "command_timeout"):
        if not getattr(a, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be a positive number of seconds, got {getattr(a, name)}")
    if a.fleet_start is not None and a.mode != "realtime":
        parser.error("--fleet-start needs --mode realtime (lockstep needs no common clock)")
    robots = None
    if a.robots is not None:
        try:
            robots = tuple(int(k) for k in a.robots.split(","))
        except ValueError:
            parser.error(f"--robots must be a comma-separated list of robot indices, got {a.robots!r}")
        if not robots or len(set(robots)) != len(robots) or min(robots) < 0:
            parser.error(f"--robots must list distinct robot indices >= 0, got {a.robots!r}")
    return RigArgs(a.scenario, a.run_dir, a.mode, a.router_port, a.can_interface, a.can_port,
                   a.channel_prefix, a.robot, a.mavlink_port, a.ready_timeout, a.command_timeout,
                   a.zenoh_credentials, a.restart, rt, robots, a.fleet_start)


class StopRequest:
    """SIGTERM/SIGINT ask a rig process's loop to finish its tick and write what it has; so does the
    launcher's death (``runtime.lifeline``: the process sends itself SIGTERM, and exits hard if that
    does not end it in time)."""

    requested = False

    @classmethod
    def install(cls) -> None:
        def handler(_signum: int, _frame: object) -> None:
            cls.requested = True

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        follow_lifeline()
