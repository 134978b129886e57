"""Benchmark: one fleet over two hosts (network namespaces) against the same fleet on one host.

    sudo python -m tools.bench_multihost [--fleet default|chain16|both] [--duration S]

For each fleet (``default``: the embedded scenario, 1 + 4 robots, split 3/2; ``chain16``: 1 + 15
robots in a chain, ``runtime/scenarios/chain16.toml``, split 8/8) it

1. makes two network namespaces joined by a veth pair (10.213.X.1 and .2, addresses that exist only
   inside them; ``lo`` up in each) and runs ``formation-sil host`` in each (lockstep); and
2. makes a third namespace (``lo`` only) and runs ``formation-sil run`` of the same scenario there.

While a run is on, it samples, when the plant's progress line first passes 20 % and then 80 % of the
run's ticks, the veth's byte counters in host a's namespace (``ip -s -j link``: Ethernet frames with
their headers, both directions) and the CPU time of every process in each namespace
(``/proc/PID/stat``, all of them alive then): bytes per tick between the hosts, and CPU per tick per
host, over the same window of ticks. It also prints the bytes over the whole of the two agents' run
(start-up barrier and the coordinator collecting the other host's files included).

Needs root (network namespaces); exits 2 with one line otherwise. Everything it makes it removes,
also on failure (Ctrl-C included): its processes by pid, then the namespaces. Nothing listens or
sends outside them (multicast scouting off, explicit endpoints).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tools.netns import ROOT, Namespaces, NetnsError, ip, namespaces, why_not

SAMPLE_AT = (0.2, 0.8)  # of the run's ticks: the window bytes and CPU are counted over
RUN_TIMEOUT_S = 1800.0
_CLK_TCK = os.sysconf("SC_CLK_TCK")


class BenchError(RuntimeError):
    """The benchmark could not run (a namespace, an agent); the message says which."""


@dataclass(frozen=True)
class Fleet:
    name: str
    scenario_text: str | None  # None: the embedded default
    split: tuple[list[int], list[int]]


FLEETS = {
    "default": Fleet("default (1 + 4 robots)", None, ([0, 1, 2], [3, 4])),
    "chain16": Fleet("chain16 (1 + 15 robots)", (ROOT / "runtime" / "scenarios" / "chain16.toml").read_text(),
                     (list(range(8)), list(range(8, 16)))),
}


def veth_bytes(ns: str, veth: str) -> tuple[int, int]:
    """(tx, rx) bytes of ``veth`` in namespace ``ns``."""
    stats = json.loads(ip("-n", ns, "-s", "-j", "link", "show", veth).stdout)[0]["stats64"]
    return int(stats["tx"]["bytes"]), int(stats["rx"]["bytes"])


def ns_cpu_s(made: Namespaces, ns: str) -> float:
    """CPU time [s] (user + system) of every process now in ``ns``."""
    total = 0
    for pid in made.pids(ns):
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # ended meanwhile
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15 of stat)
    return total / _CLK_TCK


def plant_tick(run_dir: Path) -> int:
    """The tick of the last progress line of the plant whose run directory is ``run_dir`` (-1: none yet)."""
    log = run_dir / "logs" / "plant.log"
    ticks = re.findall(r"^PROGRESS (\d+) ", log.read_text(errors="replace"), re.M) if log.exists() else []
    return int(ticks[-1]) if ticks else -1


@dataclass
class Sample:
    ticks: dict[str, int]  # per namespace key: its plant's tick
    cpu_s: dict[str, float]
    veth: tuple[int, int] | None


def _sample(made: Namespaces, dirs: dict[str, Path], veth_ns: str | None) -> Sample:
    veth = veth_bytes(veth_ns, made.veths[0]) if veth_ns is not None else None
    return Sample({k: plant_tick(d) for k, d in dirs.items()}, {k: ns_cpu_s(made, made.name(k)) for k in dirs},
                  veth)


def _watch(made: Namespaces, children: list[subprocess.Popen[bytes]], dirs: dict[str, Path], ticks: int,
           veth_ns: str | None) -> list[Sample]:
    """Until every child ends: a sample when the first plant's tick passes each of ``SAMPLE_AT``."""
    samples: list[Sample] = []
    lead = next(iter(dirs))
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while any(c.poll() is None for c in children):
        if time.monotonic() > deadline:
            raise BenchError(f"the run took longer than {RUN_TIMEOUT_S:g} s")
        if len(samples) < len(SAMPLE_AT) and plant_tick(dirs[lead]) >= SAMPLE_AT[len(samples)] * ticks:
            samples.append(_sample(made, dirs, veth_ns))
        time.sleep(0.02)
    if len(samples) < len(SAMPLE_AT):
        raise BenchError(f"the run ended before it reached {SAMPLE_AT[len(samples)]:.0%} of its ticks")
    return samples


def run_split(fleet: Fleet, duration_s: float, work: Path) -> dict[str, float]:
    """The fleet over two hosts: bytes per tick between them, CPU per tick on each."""
    deployment = work / "deploy.toml"
    scenario_line = ""
    if fleet.scenario_text is not None:
        (work / "fleet.toml").write_text(fleet.scenario_text)
        scenario_line = 'scenario = "fleet.toml"\n'
    with namespaces("s") as made:
        ns_a, ns_b = made.add("a"), made.add("b")
        made.link(ns_a, ns_b)
        a_addr, b_addr = made.addresses
        deployment.write_text(
            f"{scenario_line}duration_s = {duration_s}\nport = 7447\n\n"
            f'[[hosts]]\nname = "a"\naddress = "{a_addr}"\nrobots = {fleet.split[0]}\ncoordinator = true\n\n'
            f'[[hosts]]\nname = "b"\naddress = "{b_addr}"\nrobots = {fleet.split[1]}\n')
        before = veth_bytes(ns_a, made.veths[0])
        agents = [made.start(ns, ["-m", "hil.cli", "host", "--deployment", str(deployment), "--name", host,
                                  "--out", str(work / host), "--quiet", "--no-plots"], work / f"{host}.log")
                  for host, ns in (("b", ns_b), ("a", ns_a))]
        dirs = {"a": work / "a" / "hosts" / "a", "b": work / "b"}
        samples = _watch(made, agents, dirs, round(duration_s * 500), ns_a)
        after = veth_bytes(ns_a, made.veths[0])
        for host, agent in zip("ba", agents, strict=True):
            if agent.returncode != 0:
                raise BenchError(f"host {host}'s agent exited {agent.returncode}; see {work / (host + '.log')}")
    first, last = samples
    assert first.veth is not None and last.veth is not None
    window = last.ticks["a"] - first.ticks["a"]
    if window <= 0:
        raise BenchError(f"no progress line of host a's plant between {SAMPLE_AT[0]:.0%} and {SAMPLE_AT[1]:.0%} "
                         "of its ticks: the run is too short to measure; give a longer --duration")
    ticks = _ticks_of(work / "a" / "truth.csv")
    return {"window_ticks": window, "ticks": ticks,
            "a_to_b_per_tick": (last.veth[0] - first.veth[0]) / window,
            "b_to_a_per_tick": (last.veth[1] - first.veth[1]) / window,
            "whole_run_bytes": float(after[0] - before[0] + after[1] - before[1]),
            # over the lead's window for both hosts: their plants run in step (lockstep), and a plant's
            # progress line comes every 0.25 s of wall time, too coarse for the other host's window
            # in a short run (both samples could read the same line: no ticks between them)
            **{f"cpu_{h}_per_tick": (last.cpu_s[h] - first.cpu_s[h]) / window for h in "ab"}}


def run_single(fleet: Fleet, duration_s: float, work: Path) -> dict[str, float]:
    """The same fleet on one host (its own namespace, loopback only): CPU per tick."""
    argv = ["-m", "hil.cli", "run", "--mode", "lockstep", "--duration", str(duration_s), "--out", str(work / "one"),
            "--quiet", "--no-plots"]
    if fleet.scenario_text is not None:
        (work / "fleet.toml").write_text(fleet.scenario_text)
        argv += ["--scenario", str(work / "fleet.toml")]
    with namespaces("o") as made:
        ns = made.add("o")
        run = made.start(ns, argv, work / "one.log")
        first, last = _watch(made, [run], {"o": work / "one"}, round(duration_s * 500), None)
        if run.returncode != 0:
            raise BenchError(f"the single-host run exited {run.returncode}; see {work / 'one.log'}")
    return {"cpu_per_tick": (last.cpu_s["o"] - first.cpu_s["o"]) / (last.ticks["o"] - first.ticks["o"])}


def _ticks_of(truth: Path) -> int:
    with open(truth) as f:
        return sum(1 for _ in f) - 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench_multihost", description=__doc__.split("\n")[0])
    parser.add_argument("--fleet", choices=[*FLEETS, "both"], default="default")
    parser.add_argument("--duration", type=float, default=4.0, metavar="S", help="simulated seconds per run")
    parser.add_argument("--keep", metavar="DIR", help="keep the run directories in DIR")
    args = parser.parse_args(argv)
    reason = why_not()
    if reason is not None:
        print(f"bench_multihost: cannot run here: {reason}", file=sys.stderr)
        return 2
    if not 0.5 <= args.duration <= 600:
        parser.error("--duration must be in [0.5, 600] s")
    load = os.getloadavg()
    print(f"bench_multihost: lockstep, {args.duration:g} s simulated per run, {os.cpu_count()} CPUs, load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; window {SAMPLE_AT[0]:.0%}..{SAMPLE_AT[1]:.0%} of the ticks",
          flush=True)
    for key in (FLEETS if args.fleet == "both" else [args.fleet]):
        fleet = FLEETS[key]
        base = Path(args.keep) / key if args.keep else None
        with tempfile.TemporaryDirectory(prefix="bench-multihost-") as tmp:
            work = base or Path(tmp)
            (work / "split").mkdir(parents=True, exist_ok=True)
            (work / "single").mkdir(parents=True, exist_ok=True)
            try:
                split = run_split(fleet, args.duration, work / "split")
                single = run_single(fleet, args.duration, work / "single")
            except (BenchError, NetnsError) as exc:
                print(f"bench_multihost: {fleet.name}: {exc}", file=sys.stderr)
                return 1
        a, b = fleet.split
        cross = split["a_to_b_per_tick"] + split["b_to_a_per_tick"]
        cpu_sum = split["cpu_a_per_tick"] + split["cpu_b_per_tick"]
        print(f"{fleet.name}, split {len(a)}/{len(b)}:\n"
              f"  between the hosts: {cross:.0f} B/tick ({split['a_to_b_per_tick']:.0f} a->b, "
              f"{split['b_to_a_per_tick']:.0f} b->a; over {split['window_ticks']} ticks), "
              f"{split['whole_run_bytes'] / 1e3:.0f} kB over the whole run ({split['ticks']} ticks, start-up and "
              "collection included)\n"
              f"  CPU per tick: host a {split['cpu_a_per_tick'] * 1e3:.2f} ms, host b "
              f"{split['cpu_b_per_tick'] * 1e3:.2f} ms (sum {cpu_sum * 1e3:.2f} ms); "
              f"one host {single['cpu_per_tick'] * 1e3:.2f} ms", flush=True)
    load = os.getloadavg()
    print(f"bench_multihost: load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
