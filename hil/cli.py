"""``formation-sil``: the command-line front of the rig.

    formation-sil run [--scenario FILE] [--mode lockstep|realtime|inprocess] [--out DIR] [--seed N]
    formation-sil compare [--scenario FILE] [--seeds N] [--jobs J]
    formation-sil montecarlo [--scenario FILE] [--seeds N] [--controller K] [--jobs J]
        (run, compare, montecarlo: --drivers reference|vesc overrides the scenario's [drivers] profile)
    formation-sil report DIR          # re-evaluate a run directory from its truth.csv
    formation-sil scenario            # print the embedded default scenario (a template)
    formation-sil bench               # controller step time and real-time factor
    formation-sil mcap DIR            # the run directory as one MCAP file for Foxglove
    formation-sil replay DIR --can K  # a run's candump logs played back onto CAN buses
    formation-sil firmware --robot K --can socketcan:can0 --zenoh tcp/HOST:PORT   # one robot's firmware alone
    formation-sil plant --can socketcan:vcan [--robots LIST] [--router tcp/127.0.0.1:PORT]  # the plant alone
    formation-sil host --deployment FILE --name HOST   # one host of a fleet spread over several

Exit status: 0 on success; 1 when ``--require-pass`` is given and an
objective failed (or could not be evaluated: the run was too short); 2 on
bad input (scenario errors name the key, its unit and its range; nothing
runs); 3 when a rig process died (the message names it); 128 + the signal
when stopped by SIGINT (Ctrl-C: 130), SIGTERM (143) or SIGHUP (129); what ran is kept.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from importlib import resources
from pathlib import Path

from firmware_py.controllers import ControllerKind
from hil.inprocess import RunRecord
from runtime.lifeline import Interrupted, interrupt_on_signals
from runtime.scenario import DRIVER_PROFILES, Scenario, ScenarioError, load_scenario, speed_warnings


class UsageError(ValueError):
    """A command-line option the command cannot take (exit status 2, nothing runs)."""


def _scenario_from(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    changes: dict[str, object] = {}
    if getattr(args, "seed", None) is not None:
        changes["seed"] = args.seed
    if getattr(args, "duration", None) is not None:
        if not 0.1 <= args.duration <= 3600:
            raise ScenarioError(f"--duration must be in [0.1, 3600] s, got {args.duration}")
        changes["duration_s"] = args.duration
    if getattr(args, "controller", None) is not None:
        changes["controller"] = ControllerKind(args.controller)
    if getattr(args, "drivers", None) is not None:
        changes["driver_profile"] = args.drivers
    scenario = scenario.with_overrides(**changes) if changes else scenario
    for warning in speed_warnings(scenario):
        print(f"formation-sil: warning: {warning}", file=sys.stderr)
    return scenario


def _kill_spec(spec: str, scenario: Scenario) -> tuple[int, float]:
    """``--kill-robot K@T``: robot index and simulated time [s], both checked."""
    robot, sep, at = spec.partition("@")
    try:
        k, t_s = int(robot), float(at)
    except ValueError:
        k, t_s = -1, float("nan")
    n = scenario.robot_count
    if not sep or not 0 <= k < n or not 0.0 <= t_s < scenario.duration_s:
        raise UsageError(f"--kill-robot expects K@T, K a robot index in 0..{n - 1} and T the simulated "
                         f"time [s] in [0, {scenario.duration_s:g}), got {spec!r}")
    return k, t_s


def _prepare_out(out: Path, force: bool) -> None:
    """Make the run directory before anything runs; refuse a non-empty one without --force."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise UsageError(f"output directory {out} is not empty (use --force to overwrite)")
        from hil.rundir import clear_run_directory

        clear_run_directory(out)  # an earlier run's artefacts only; other files stay
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the run directory {out}: {exc.strerror or exc}") from None


def _cmd_run(args: argparse.Namespace) -> int:
    from hil.rundir import report_text, write_run_directory

    scenario = _scenario_from(args)
    out = Path(args.out) if args.out else Path("runs") / (
        f"{scenario.name}-{args.mode}-{time.strftime('%Y%m%d-%H%M%S')}")
    kill = _kill_spec(args.kill_robot, scenario) if args.kill_robot is not None else None
    record: RunRecord | None
    if args.mode == "inprocess":
        if kill is not None or args.can != "auto" or args.rt_policy != "none" or args.rt_focus is not None:
            raise UsageError("--kill-robot, --can, --rt-policy and --rt-focus need a rig mode "
                             "(--mode lockstep or realtime)")
        from hil.inprocess import check_inprocess, run_inprocess

        check_inprocess(scenario)  # before anything is written
        _prepare_out(out, args.force)

        record, failure, written = run_inprocess(scenario, progress=not args.quiet, trace_dir=out), None, False
        interrupted = 0
    else:
        from hil.launcher import (
            RigError,
            RigSetupError,
            check_rig_faults,
            check_rt_focus,
            check_rt_policy,
            run_rig,
            use_kernel_can,
        )

        try:
            check_rig_faults(scenario, args.mode)
            use_kernel_can(args.can, scenario.robot_count)
            check_rt_focus(args.rt_focus, args.rt_policy, args.mode, range(scenario.robot_count))
            check_rt_policy(args.rt_policy)  # refused: one line, exit 2, nothing started or written
        except RigSetupError as exc:
            raise UsageError(str(exc)) from None
        _prepare_out(out, args.force)
        try:
            outcome = run_rig(scenario, args.mode, out, progress=not args.quiet, can=args.can,
                              kill_robot_at=kill, rt_policy=args.rt_policy, rt_focus=args.rt_focus)
        except RigError as exc:
            print(f"formation-sil: {exc}", file=sys.stderr)
            return 3
        record, failure, written = outcome.record, outcome.failure, True
        interrupted = outcome.interrupted
    ended = "interrupted" if interrupted else ("completed" if failure is None else f"stopped: {failure}")
    summary: dict[str, object] = {"all_pass": False}  # nothing ran: nothing passed
    if record is not None and len(record.truth):
        summary = write_run_directory(record, out, plots=not args.no_plots, truth_written=written, ended=ended)
        print(report_text(summary))
        if args.mcap:
            from hil.mcap_export import write_mcap

            print(f"MCAP for Foxglove: {write_mcap(out)}")
    print(f"run directory: {out}")
    if interrupted:
        print(f"formation-sil: {failure}; what ran is in {out}, logs in {out / 'logs'}", file=sys.stderr)
        return 128 + interrupted
    if failure is not None:
        print(f"formation-sil: run failed: {failure}", file=sys.stderr)
        return 3
    return 1 if args.require_pass and not summary["all_pass"] else 0


def _cmd_host(args: argparse.Namespace) -> int:
    from hil.host import fleet_scenario, main_host
    from hil.launcher import RigSetupError, check_rt_focus, check_rt_policy, use_kernel_can
    from runtime.deployment import DeploymentError, load_deployment

    try:
        deployment = load_deployment(args.deployment)
        spec = deployment.host(args.name)
        scenario = fleet_scenario(deployment)
        deployment.check_tls_files(spec.name)
        use_kernel_can(args.can, scenario.robot_count, spec.robots)
        check_rt_focus(args.rt_focus, args.rt_policy, args.mode, spec.robots)  # one of this host's robots
        check_rt_policy(args.rt_policy)  # refused: one line, exit 2, nothing started
    except (DeploymentError, RigSetupError) as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out) if args.out else Path("runs") / (
        f"{scenario.name}-fleet-{spec.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    _prepare_out(out, args.force)
    return main_host(deployment, spec.name, out, progress=not args.quiet, can=args.can, no_plots=args.no_plots,
                     mode=args.mode, rt_policy=args.rt_policy, rt_focus=args.rt_focus)


def _seeded(scenario: Scenario, start: int, count: int, kinds: list[ControllerKind]) -> list[Scenario]:
    return [scenario.with_overrides(seed=start + k, controller=kind) for kind in kinds for k in range(count)]


def _first_seed(scenario: Scenario, args: argparse.Namespace) -> int:
    """The first seed of a many-seed command; every seed it runs checked against the scenario's range."""
    from runtime.scenario import check_seed

    if args.seeds < 1 or args.jobs < 1:
        raise UsageError(f"--seeds and --jobs must be at least 1, got --seeds {args.seeds} --jobs {args.jobs}")
    start = scenario.seed if args.start_seed is None else check_seed(args.start_seed, "--start-seed")
    check_seed(start + args.seeds - 1, f"the last seed (--start-seed {start} + --seeds {args.seeds} - 1)")
    return start


def _cmd_compare(args: argparse.Namespace) -> int:
    from hil.compare import comparison_table, run_many

    scenario = _scenario_from(args)
    start = _first_seed(scenario, args)
    results = run_many(_seeded(scenario, start, args.seeds, list(ControllerKind)), args.jobs, "compare")
    print(f"scenario {scenario.name}, seeds {start}..{start + args.seeds - 1}, "
          f"{scenario.duration_s:g} s each, parameters +-{100 * scenario.parameter_spread:.0f} %")
    print(comparison_table(results))
    return 1 if args.require_pass and not all(r.all_pass for r in results) else 0


def _cmd_montecarlo(args: argparse.Namespace) -> int:
    from hil.compare import distribution_text, run_many

    scenario = _scenario_from(args)
    start = _first_seed(scenario, args)
    results = run_many(_seeded(scenario, start, args.seeds, [scenario.controller]), args.jobs, "montecarlo")
    print(f"scenario {scenario.name}, controller {scenario.controller.value}, seeds "
          f"{start}..{start + args.seeds - 1}, parameters +-{100 * scenario.parameter_spread:.0f} %")
    print(distribution_text(results))
    return 1 if args.require_pass and not all(r.all_pass for r in results) else 0


def _cmd_report(args: argparse.Namespace) -> int:
    """Re-evaluate a run directory from its own truth.csv and scenario.toml; rewrite
    summary.json's objectives, the plots and the report."""
    from hil.rundir import RunDirectoryError, reevaluate_run_directory, report_text

    try:
        summary = reevaluate_run_directory(Path(args.run_dir), plots=not args.no_plots)
    except RunDirectoryError as exc:
        raise UsageError(str(exc)) from None
    print(report_text(summary))
    return 1 if args.require_pass and not summary["all_pass"] else 0


def _cmd_scenario(args: argparse.Namespace) -> int:
    if args.resolved is None:
        print(resources.files("runtime").joinpath("scenarios/default.toml").read_text(encoding="utf-8"), end="")
        return 0
    scenario = load_scenario(args.resolved or None)  # "" (no FILE): the default
    print(scenario.to_toml(), end="")
    print("\n# The gains above, and where each came from (README, \"Gains from the robot\"):")
    for name, origin in scenario.gain_origins().items():
        print(f"#   {name} = {getattr(scenario.gains, name)!r}: {origin}")
    for warning in speed_warnings(scenario):
        print(f"# warning: {warning}")
    return 0


# Commands that are another module's own command line, its options passed untouched (argparse's
# REMAINDER would drop a leading --option): name -> (module with main(argv), help).
FORWARDED = {
    "bench": ("tools.bench", "controller step time and in-process real-time factor"),
    "mcap": ("hil.mcap_export", "write a run directory as one MCAP file for Foxglove (DIR [--out FILE] [--no-can])"),
    "replay": ("hil.replay", "play a run's candump logs back onto CAN buses (DIR --can medium|socketcan)"),
    "firmware": ("firmware_py.standalone", "one robot's firmware alone against the drivers on its bus "
                 "(--robot K --can socketcan:can0 --zenoh tcp/HOST:PORT [--arm])"),
    "plant": ("plant.standalone", "the plant alone, in real time, for standalone firmware "
              "(--can socketcan:vcan [--robots 1,2] [--router tcp/127.0.0.1:PORT])"),
}


def _cmd_forwarded(args: argparse.Namespace) -> int:
    import importlib

    return int(importlib.import_module(FORWARDED[args.command][0]).main(args.forwarded))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="formation-sil", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser, controller: bool = True) -> None:
        p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the embedded default)")
        p.add_argument("--duration", type=float, metavar="S", help="override duration_s [s]")
        if controller:  # compare runs every controller
            p.add_argument("--controller", choices=[k.value for k in ControllerKind],
                           help="override the scenario's controller")
        p.add_argument("--drivers", choices=DRIVER_PROFILES,
                       help="override the scenario's [drivers] profile: reference (robot.dbc) or vesc (vesc.dbc)")

    run = sub.add_parser("run", help="run one scenario and write its run directory")
    common(run)
    run.add_argument("--mode", choices=["lockstep", "realtime", "inprocess"], default="lockstep",
                     help="lockstep (default): separate processes, deterministic, driven by the plant; "
                          "realtime: separate processes on the wall clock; inprocess: one process")
    run.add_argument("--can", choices=["auto", "medium", "socketcan"], default="auto",
                     help="CAN buses: kernel vcanN if present (auto), the userspace medium, or socketcan")
    run.add_argument("--kill-robot", metavar="K@T",
                     help="fault injection (rig modes): kill robot K's firmware at simulated time T s, "
                          "0 <= T < duration")
    run.add_argument("--rt-policy", choices=["none", "fifo", "fifo-rig"], default="none",
                     help="rig modes: fifo runs the CAN medium, the plant and every firmware under SCHED_FIFO "
                          "(medium and plant above the firmware, the launcher's Zenoh router threads at the "
                          "firmware's priority), memory locked, medium and plant each on a CPU "
                          "of its own; fifo-rig the medium and the plant only (the firmware keeps the default); "
                          "exits 2 where that is not permitted (needs CAP_SYS_NICE or ulimit -r, "
                          "CAP_IPC_LOCK or ulimit -l). Default none: the kernel's default scheduling")
    run.add_argument("--rt-focus", type=int, metavar="K",
                     help="with --mode realtime --rt-policy fifo: robot K's firmware, the one under test, runs "
                          "above the other firmware and the Zenoh router (below the plant and the medium), so "
                          "that its timing figures are its own and not the queueing of the fleet's")
    run.add_argument("--seed", type=int, help="override the scenario seed")
    run.add_argument("--out", metavar="DIR", help="run directory (default runs/<name>-<mode>-<time>)")
    run.add_argument("--force", action="store_true", help="write into a non-empty --out")
    run.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    run.add_argument("--mcap", action="store_true",
                     help="also write run.mcap (every channel, CAN included) for Foxglove: formation-sil mcap DIR")
    run.add_argument("--quiet", action="store_true", help="no progress line")
    run.add_argument("--require-pass", action="store_true", help="exit 1 if an objective fails")
    run.set_defaults(func=_cmd_run)

    host = sub.add_parser("host", help="one host of a fleet spread over several: its Zenoh router, "
                          "its robots' plant and firmware; the coordinator writes the fleet's run directory")
    host.add_argument("--deployment", required=True, metavar="FILE",
                      help="the deployment: hosts, their addresses and robots (see README, \"A fleet on several "
                           "hosts\")")
    host.add_argument("--name", required=True, metavar="HOST", help="which host of the deployment this is")
    host.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep",
                      help="lockstep (deterministic, the default) or realtime (each host's plant on its own clock "
                           "from one start instant on the wall clock: the hosts' clocks must be synchronised, NTP "
                           "or PTP); the same on every host")
    host.add_argument("--rt-policy", choices=["none", "fifo", "fifo-rig"], default="none",
                      help="this host's scheduling, as formation-sil run's (fifo-rig: its CAN medium and plant "
                           "under SCHED_FIFO, each on a CPU of its own; fifo: its firmware too); exits 2 where not "
                           "permitted. Default none")
    host.add_argument("--rt-focus", type=int, metavar="K",
                      help="with --mode realtime --rt-policy fifo: robot K, one of this host's, is the firmware "
                           "under test, above the host's other firmware and its Zenoh router (as formation-sil "
                           "run's)")
    host.add_argument("--can", choices=["auto", "medium", "socketcan"], default="auto",
                      help="this host's CAN buses: kernel vcanK of its robots if present (auto), the medium, or "
                           "socketcan")
    host.add_argument("--out", metavar="DIR", help="run directory (default runs/<name>-fleet-<host>-<time>); the "
                      "coordinator's is the fleet's, with each host's part in hosts/<host>/")
    host.add_argument("--force", action="store_true", help="write into a non-empty --out")
    host.add_argument("--no-plots", action="store_true", help="skip the PNG plots (coordinator)")
    host.add_argument("--quiet", action="store_true", help="no progress line")
    host.set_defaults(func=_cmd_host)

    for name, func, help_text in (
        ("compare", _cmd_compare, "the paper's law and both baselines on the same seeds, as a table"),
        ("montecarlo", _cmd_montecarlo, "one controller over many seeds: pass rate and error spread"),
    ):
        p = sub.add_parser(name, help=help_text)
        common(p, controller=name == "montecarlo")
        p.add_argument("--seeds", type=int, default=20 if name == "montecarlo" else 5,
                       help="number of seeds (default %(default)s)")
        p.add_argument("--start-seed", type=int, help="first seed (default: the scenario's)")
        p.add_argument("--jobs", type=int, default=2, help="worker processes (default %(default)s)")
        p.add_argument("--require-pass", action="store_true", help="exit 1 if any run fails")
        p.set_defaults(func=func)

    rep = sub.add_parser("report", help="re-evaluate a run directory from its truth.csv; rewrite plots and report")
    rep.add_argument("run_dir", metavar="DIR")
    rep.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    rep.add_argument("--require-pass", action="store_true", help="exit 1 if an objective fails")
    rep.set_defaults(func=_cmd_report)

    sc = sub.add_parser("scenario", help="print the embedded default scenario (copy it to start your own)")
    sc.add_argument("--resolved", nargs="?", const="", metavar="FILE",
                    help="print FILE (default: the embedded default) fully resolved, every key explicit, "
                         "with the gains it resolves to and where each came from")
    sc.set_defaults(func=_cmd_scenario)
    for name, (module, text) in FORWARDED.items():  # listed for --help; main() hands them their argv
        forwarded = sub.add_parser(name, help=text)
        forwarded.add_argument("forwarded", nargs=argparse.REMAINDER, help=f"arguments for python -m {module}")
        forwarded.set_defaults(func=_cmd_forwarded)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] and argv[0] in FORWARDED:  # formation-sil bench --duration S ...: all of it is tools.bench's
        args = argparse.Namespace(func=_cmd_forwarded, command=argv[0], forwarded=argv[1:])
    else:
        args = build_parser().parse_args(argv)
    if getattr(args, "seeds", 1) < 1 or getattr(args, "jobs", 1) < 1:
        print("formation-sil: --seeds and --jobs must be at least 1", file=sys.stderr)
        return 2
    try:
        with interrupt_on_signals():
            return int(args.func(args))
    except (ScenarioError, UsageError) as exc:
        print(f"formation-sil: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        how = exc if isinstance(exc, Interrupted) else Interrupted(signal.SIGINT)
        print(f"\nformation-sil: interrupted ({how.name})", file=sys.stderr)
        return how.exit_status


if __name__ == "__main__":
    raise SystemExit(main())
