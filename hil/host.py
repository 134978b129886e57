"""One host of a fleet spread over several: ``formation-sil host --deployment FILE --name HOST``.

Each host runs an agent (this module) that

1. opens the host's Zenoh router: on ``tcp/127.0.0.1:PORT`` (a free port) for its own processes, on
   ``tcp/ADDRESS:PORT`` of the deployment for the other hosts' routers, connected to the routers of
   the hosts listed before it in the deployment (one link per pair; zenoh retries until the other
   listens); multicast scouting and gossip off, so it talks to exactly those endpoints; with the
   deployment's ``lease_s`` (2 s), so that a cut link drops, with the robots behind it, before a
   firmware gives a silent neighbour up by itself, and a plant that waits past it
   (:func:`host_command_timeout_s`);
2. declares its presence (``protocols.fleet``: a liveliness token carrying the resolved scenario's
   digest) and waits for every host's, refusing to start if one runs another scenario;
3. runs the rig for its robots only (``hil.launcher.run_rig`` with ``robots`` and this router): the CAN
   medium (or kernel vcan where present), the plant of those robots' drivers and buses
   (``plant.process --robots``), their firmware, their MAVLink vehicles behind this host's MAVLink
   router. The fleet's start barrier is the rig's own: each firmware announces ready only once it
   sees every robot's presence, the host's plant sends SYNC(0) only once every robot of the fleet is
   ready, and from then on lockstep needs nothing more across hosts: a firmware waits, at each tick,
   for the neighbour states it needs, wherever they come from. In real time (``--mode realtime``)
   each host's plant runs on its own clock from one start instant on the wall clock, which the
   coordinator's plant announces (``runtime.fleet_start``), and records each tick's wall time;
4. ends: the coordinator (``coordinator = true`` in the deployment) asks every other host for its
   result and its run directory over Zenoh (``protocols.fleet``'s queryables: the one port of the
   router is all that crosses the network) and writes one run directory: ``truth.csv`` merged by tick
   (the same columns, bit for bit, as a single-host run of the same scenario), every bus's candump log
   and every robot's timing and trace, the summary and report, and each host's own directory under
   ``hosts/NAME/``; every other host serves its files until the coordinator has left. In real time
   ``timing/plant.json`` says how far each host's ticks were from the coordinator's on the wall
   clock (:func:`tick_drift`). While the run is on, the coordinator shows the fleet's progress
   (:class:`FleetProgress`); after a host left, it writes what the others ran, flagged partial
   (:func:`write_partial_summary`).

Zenoh security across hosts: with a ``[tls]`` section in the deployment the routers' links are TLS
(``tls/ADDRESS:PORT``): a router verifies the certificate of each router it connects to against the
CA, its name being the address it connects to (zenoh's ``verify_name_on_connect``), and with
``mutual = true`` the listening router verifies the connecting one's too. Before its router links,
the agent makes the same TLS handshake itself with each router it will connect to
(:func:`check_tls_link`), so that a certificate refused either way ends it at once with a message
naming the host and why (zenoh would retry in silence). There is no authentication or access
control of the sessions themselves: any holder of a certificate the CA signed (with ``mutual``; any
client at all without it) may link a router to the fleet and publish any robot's state; and the
loopback endpoint, for the host's own processes, stays plain TCP without credentials (see the
README, "A fleet on several hosts").
"""

from __future__ import annotations

import hashlib
import json
import math
import queue
import shutil
import socket
import ssl
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from firmware_py.process import NEIGHBOUR_WAIT_S
from hil.inprocess import RunRecord
from hil.launcher import RigError, RigOutcome, collect_timing, run_rig
from hil.metrics import TruthView, pair_kinds
from hil.progress import Progress
from plant.simulator import truth_columns
from protocols.fleet import (
    file_path_of,
    host_clock_key,
    host_file_key,
    host_files_key,
    host_present_key,
    host_present_key_all,
    host_progress_key,
    host_progress_key_all,
    host_result_key,
    parse_host_present_key,
    parse_host_progress_key,
)
from runtime.clock import wall_clock_ns
from runtime.deployment import Deployment, DeploymentError, HostSpec
from runtime.rigargs import COMMAND_TIMEOUT_S
from runtime.scenario import Scenario, load_scenario
from runtime.truth_csv import RunDirectoryError, read_truth_csv, write_truth_csv
from runtime.zenoh_setup import TlsFiles, ZenohRouter

HOSTS_TIMEOUT_S = 60.0  # wall: every host's agent up and linked
COLLECT_TIMEOUT_S = 120.0  # wall: every other host's result, after ours
FILE_QUERY_TIMEOUT_S = 60.0
CLOCK_PROBES = 16  # real time: exchanges per comparison of a host's wall clock with the coordinator's
TLS_REFUSAL_WAIT_S = 1.0  # mutual TLS: how long after its handshake a router has to refuse our certificate
_SERVED = ("truth.csv", "scenario.toml", "can", "timing", "trace", "logs", "mavlink")
# per-robot entries of timing/plant.json, in the order of its "robots"
_PLANT_PER_ROBOT = ("missing_commands", "watchdog_trips", "over_current_trips", "rejected_commands",
                    "sync_to_command_us")
# per-host statistics of timing/plant.json ({count, mean_us, p50_us, p99_us, max_us}): the fleet's is the
# worst host's, figure by figure (what the timing verdict checks in real time)
_PLANT_PER_HOST_STATS = ("tick_lateness_us", "can_send_us", "physics_us", "command_wait_us")
MODES = ("lockstep", "realtime")


class FleetError(RuntimeError):
    """The fleet could not start or finish across its hosts; the message names the host."""


def fleet_scenario(deployment: Deployment) -> Scenario:
    """The scenario of a deployment: its file (or the embedded default) with its ``seed`` and
    ``duration_s``, checked against the hosts' robots.

    Raises
    ------
    runtime.scenario.ScenarioError, DeploymentError
    """
    scenario = load_scenario(deployment.scenario)
    changes: dict[str, object] = {}
    if deployment.seed is not None:
        changes["seed"] = deployment.seed
    if deployment.duration_s is not None:
        changes["duration_s"] = deployment.duration_s
    scenario = scenario.with_overrides(**changes) if changes else scenario
    deployment.check_robots(scenario.robot_count)
    return scenario


def host_command_timeout_s(lease_s: float) -> float:
    """How long [s, wall] a host's plant waits for a robot's command in one lockstep tick before it marks
    the robot dead: the rig's own timeout plus what a firmware may wait, in that tick, for a neighbour
    behind a cut link: until the router drops the link (the lease, plus up to a quarter of it before the
    next check) or until it gives the neighbour up on its own (``NEIGHBOUR_WAIT_S``), whichever comes
    first. Without it, host a's plant would mark host a's own robots dead while they wait to learn that
    host b is gone.

    >>> host_command_timeout_s(2.0)
    4.5
    >>> host_command_timeout_s(60.0)
    7.0
    """
    return COMMAND_TIMEOUT_S + min(1.25 * lease_s, NEIGHBOUR_WAIT_S)


def scenario_digest(scenario: Scenario, mode: str = "lockstep") -> str:
    """The first 16 hex digits of the SHA-256 of the mode and the resolved scenario (what every host must
    agree on)."""
    return hashlib.sha256(f"mode = {mode!r}\n{scenario.to_toml()}".encode()).hexdigest()[:16]


def merge_truth(parts: Sequence[tuple[Sequence[int], np.ndarray]], robot_count: int,
                robots: Sequence[int] | None = None) -> tuple[list[str], np.ndarray]:
    """One fleet's truth from its hosts': each part is ``(robots, table)``, the table's columns ``t`` then
    those robots' nine (``runtime.truth_csv.subset_truth_columns``). Rows are ticks: the merged table
    has the ticks every host reached; the hosts' time columns must agree there, bit for bit.
    ``robots``: the fleet's robots the parts hold (a partial fleet, some host's part missing), in the
    merged table's column order, ``t`` then each one's nine; by default all ``0 .. robot_count - 1``.

    Raises
    ------
    FleetError
        If a robot is in no part or in two, or the time columns disagree.

    >>> a = np.array([[0.0, *range(9)], [0.002, *range(9)]])
    >>> b = np.array([[0.0, *range(9, 18)]])
    >>> cols, t = merge_truth([((1,), a), ((0,), b)], 2)
    >>> cols[:3], t.shape, float(t[0, 1]), float(t[0, 10])
    (['t', 'x0', 'y0'], (1, 19), 9.0, 0.0)
    """
    fleet = list(range(robot_count)) if robots is None else sorted(robots)
    placed = [k for held, _ in parts for k in held]
    if sorted(placed) != fleet:
        raise FleetError(f"the hosts' truths hold robots {sorted(placed)}, not {fleet} once each")
    ticks = min(len(table) for _, table in parts)
    merged = np.empty((ticks, 1 + 9 * len(fleet)))
    merged[:, 0] = parts[0][1][:ticks, 0]
    for held, table in parts:
        if not np.array_equal(table[:ticks, 0], merged[:, 0]):
            raise FleetError(f"the time column of robots {list(held)}'s truth differs from the others'")
        for i, k in enumerate(held):
            at = fleet.index(k)
            merged[:, 1 + 9 * at:10 + 9 * at] = table[:ticks, 1 + 9 * i:10 + 9 * i]
    columns = truth_columns(robot_count)
    return [columns[0], *(c for k in fleet for c in columns[1 + 9 * k:10 + 9 * k])], merged


def merge_plant_timing(per_host: dict[str, dict[str, Any]], robot_count: int) -> dict[str, Any]:
    """The fleet's ``timing/plant.json`` from each host's: per-robot lists by robot index, the ticks
    all reached, the longest wall time, the CPU summed; each host's own under ``hosts``."""
    merged: dict[str, Any] = {key: [None] * robot_count for key in _PLANT_PER_ROBOT}
    for plant in per_host.values():
        for i, k in enumerate(plant.get("robots", [])):
            for key in _PLANT_PER_ROBOT:
                if key in plant:
                    merged[key][k] = plant[key][i]
    merged["robots"] = list(range(robot_count))
    merged["ticks"] = min(int(p["ticks"]) for p in per_host.values())
    merged["wall_s"] = max(float(p["wall_s"]) for p in per_host.values())
    merged["cpu_s"] = sum(float(p["cpu_s"]) for p in per_host.values())
    merged["late_ticks"] = sum(int(p.get("late_ticks", 0)) for p in per_host.values())
    merged["mode"] = next(iter(per_host.values())).get("mode")
    for key in _PLANT_PER_HOST_STATS:
        stats = [p[key] for p in per_host.values() if isinstance(p.get(key), dict)]
        if stats:
            merged[key] = {figure: _worst([st.get(figure) for st in stats])
                           for figure in ("count", "mean_us", "p50_us", "p99_us", "max_us")}
    merged["hosts"] = per_host
    return merged


def _worst(values: Sequence[Any]) -> float | None:
    numbers = [float(v) for v in values if isinstance(v, int | float)]
    return max(numbers) if numbers else None


def tick_drift(stamps: dict[str, dict[str, Any]], reference: str,
               clocks: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """How far each host's ticks were from ``reference``'s (the coordinator's), from each host's
    ``timing/plant_ticks.json`` (``{"start_wall_ns", "period_ns", "stride", "wall_ns": [...]}``: the wall
    time, CLOCK_REALTIME, at which its plant started every ``stride``-th tick).

    Per host, over the ticks both stamped: the offset of its tick k's wall time from the reference's
    tick k [us] (positive: later), as ``p50_us``, ``p99_us`` and ``max_us`` of its magnitude, its
    signed ``mean_us``, ``first_us`` and ``last_us`` (the offset at the start and at the end: a trend
    between them is the clocks' rates drifting apart), ``ticks_compared`` (stamped ticks that both
    hosts ran); and for every host, the
    reference included, ``behind_start_us``: how late its ticks were against the common grid
    ``start + k * period`` (``p50_us``, ``p99_us``, ``max_us``). On one machine the clocks are the
    same and what remains is each plant's wake-up lateness; between machines, the offset of their
    synchronised wall clocks adds to it (NTP: tens of microseconds to milliseconds; PTP: below a
    microsecond), which the stamps cannot show (each host is on time on its own clock). ``clocks``
    (:func:`clock_offset` of each host against the reference, ``{"before": ..., "after": ...}`` the run)
    shows it: each host's ``clock_offset_us`` (``before``, ``after``) and ``mean_on_reference_clock_us``,
    the mean offset of its ticks as the reference's clock sees them (``mean_us`` less the clock offset,
    the mean of before and after), within half the exchanges' round trip.

    Raises
    ------
    FleetError
        If the hosts' stamps do not share the start instant, period and stride (they did not start
        together), or the reference has none.

    >>> a = {"start_wall_ns": 10**9, "period_ns": 2_000_000, "stride": 1, "wall_ns": [1_000_050_000, 1_002_060_000]}
    >>> b = {**a, "wall_ns": [1_000_080_000, 1_002_040_000]}
    >>> d = tick_drift({"a": a, "b": b}, "a")
    >>> d["hosts"]["b"]["first_us"], d["hosts"]["b"]["last_us"], d["hosts"]["b"]["max_us"]
    (30.0, -20.0, 30.0)
    >>> d["behind_start_us"]["a"]["max_us"]
    60.0
    """
    if reference not in stamps:
        raise FleetError(f"no tick stamps of the coordinator {reference} (timing/plant_ticks.json)")
    ref = stamps[reference]
    common = ("start_wall_ns", "period_ns", "stride")
    for name, theirs in stamps.items():
        if any(theirs.get(key) != ref.get(key) for key in common):
            raise FleetError(f"host {name}'s tick stamps are not on the coordinator's grid: "
                             + ", ".join(f"{key} {theirs.get(key)} against {ref.get(key)}" for key in common))
    period, stride, start = int(ref["period_ns"]), int(ref["stride"]), int(ref["start_wall_ns"])
    ref_ns = np.asarray(ref["wall_ns"], dtype=np.int64)
    hosts: dict[str, Any] = {}
    behind: dict[str, Any] = {}
    for name, theirs in stamps.items():
        wall = np.asarray(theirs["wall_ns"], dtype=np.int64)
        grid = start + np.arange(len(wall), dtype=np.int64) * (stride * period)
        behind[name] = _magnitudes_us(wall - grid)
        if name == reference:
            continue
        n = min(len(wall), len(ref_ns))
        offset = wall[:n] - ref_ns[:n]
        hosts[name] = {"ticks_compared": int(n), **_magnitudes_us(offset),
                       "mean_us": float(offset.mean()) / 1e3 if n else None,
                       "first_us": float(offset[0]) / 1e3 if n else None,
                       "last_us": float(offset[-1]) / 1e3 if n else None}
        probes = (clocks or {}).get(name)
        if probes is not None:
            offsets = [float(p["offset_us"]) for p in probes.values() if p is not None]
            hosts[name]["clock_offset_us"] = probes
            hosts[name]["mean_on_reference_clock_us"] = (
                hosts[name]["mean_us"] - sum(offsets) / len(offsets) if offsets and n else None)
    return {"clock": "CLOCK_REALTIME", "reference": reference, "stride": stride, "hosts": hosts,
            "behind_start_us": behind}


def clock_offset(exchanges: Sequence[tuple[int, int, int]]) -> dict[str, float]:
    """Another host's wall clock against ours, as NTP compares them, from exchanges ``(sent_ns, theirs_ns,
    received_ns)``: our clock when we asked, theirs when it answered, ours when the answer came [ns since
    the epoch]. The exchange with the shortest round trip gives ``offset_us`` (theirs minus ours,
    positive: theirs ahead), wrong by at most half its ``round_trip_us`` (if one way took all of it).

    >>> clock_offset([(0, 1_500, 1_000), (10_000, 10_700, 10_400)])
    {'offset_us': 0.5, 'round_trip_us': 0.4, 'exchanges': 2}
    """
    sent, theirs, received = min(exchanges, key=lambda e: e[2] - e[0])
    return {"offset_us": (theirs - (sent + received) / 2) / 1e3, "round_trip_us": (received - sent) / 1e3,
            "exchanges": len(exchanges)}


def probe_clock(session: zenoh.Session, name: str, exchanges: int = CLOCK_PROBES) -> dict[str, float] | None:
    """Host ``name``'s wall clock against ours (:func:`clock_offset`) over its agent's clock queryable;
    None if it never answered."""
    done: list[tuple[int, int, int]] = []
    for _ in range(exchanges):
        sent = wall_clock_ns()
        for reply in session.get(host_clock_key(name), timeout=2.0):
            received = wall_clock_ns()
            if reply.ok is not None:
                done.append((sent, int(reply.ok.payload.to_bytes()), received))
                break
    return clock_offset(done) if done else None


def _answer_clock(query: zenoh.Query) -> None:
    """The clock queryable's callback: one reply, our wall clock now (a reply does not block)."""
    query.reply(query.key_expr, str(wall_clock_ns()).encode())
    query.drop()


def _magnitudes_us(offset_ns: np.ndarray) -> dict[str, float | None]:
    """``p50_us``, ``p99_us``, ``max_us`` of ``|offset_ns|`` [us]; None for no sample."""
    if len(offset_ns) == 0:
        return {"p50_us": None, "p99_us": None, "max_us": None}
    magnitude = np.abs(offset_ns).astype(np.float64)
    p50, p99 = np.percentile(magnitude, [50.0, 99.0])
    return {"p50_us": float(p50) / 1e3, "p99_us": float(p99) / 1e3, "max_us": float(magnitude.max()) / 1e3}


class HostPresence:
    """Which hosts' agents hold their presence token, with the scenario digest each runs.

    A liveliness subscriber with history, its samples handed off to a queue (no Zenoh call in the
    callback); :meth:`poll` takes them in."""

    def __init__(self, session: zenoh.Session) -> None:
        self._events: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        self.digests: dict[str, str] = {}
        self.left: list[str] = []  # hosts whose token went away, in order
        self._subscriber = session.liveliness().declare_subscriber(
            host_present_key_all(), (self._events.put, self._events), history=True)

    def poll(self) -> None:
        while True:
            try:
                sample = self._events.get_nowait()
            except queue.Empty:
                return
            parsed = parse_host_present_key(str(sample.key_expr))
            if parsed is None:
                continue
            name, digest = parsed
            if sample.kind == zenoh.SampleKind.PUT:
                self.digests[name] = digest
            elif self.digests.pop(name, None) is not None:
                self.left.append(name)

    def close(self) -> None:
        self._subscriber.undeclare()


class FleetProgress:
    """The coordinator's progress line over the whole fleet: ``NAME [fleet] 42.0% 1.3/3.0 s simulated ..
    a 1.3, b 1.2``, the bar at the slowest host still in the run (a host that left stays at its last
    time, marked ``left``). Its own plant's time comes from :meth:`own`; the others' from their agents'
    progress puts (a subscriber whose callback only stores the figure)."""

    def __init__(self, session: zenoh.Session, deployment: Deployment, scenario: Scenario, own: str,
                 left: Sequence[str], enabled: bool) -> None:
        self.times: dict[str, float] = {}
        self._names = [h.name for h in deployment.hosts]
        self._own, self._left = own, left
        self._bar = Progress(f"{scenario.name} [fleet]", scenario.duration_s, enabled=enabled)
        self._subscriber = session.declare_subscriber(host_progress_key_all(), self._take)

    def _take(self, sample: zenoh.Sample) -> None:
        name = parse_host_progress_key(str(sample.key_expr))
        try:
            if name is not None and name != self._own:
                self.times[name] = float(sample.payload.to_bytes())
        except ValueError:
            pass

    def own(self, sim_t: float) -> None:
        """Our plant is at ``sim_t`` [s]: show the fleet."""
        self.times[self._own] = sim_t
        running = [n for n in self._names if n not in self._left]
        slowest = min((self.times.get(n, 0.0) for n in running), default=sim_t)
        self._bar.update(slowest, ", ".join(
            f"{n} {self.times[n]:.1f}" + (" left" if n in self._left else "") if n in self.times else f"{n} -"
            for n in self._names))

    def close(self) -> None:
        self._bar.close()
        self._subscriber.undeclare()


@dataclass
class HostOutcome:
    """How a host's part of the run ended."""

    rig: RigOutcome | None
    failure: str | None = None
    lost_hosts: list[str] = field(default_factory=list)  # hosts that left while the run was on
    run_dir: Path | None = None
    # the coordinator in real time: each other host's wall clock against its own (clock_offset), before
    # and after the run
    clocks: dict[str, dict[str, Any]] = field(default_factory=dict)
    # the coordinator, after a host left: the hosts whose parts it collected (a partial fleet directory)
    partial_hosts: list[str] = field(default_factory=list)


def _wait_for_hosts(presence: HostPresence, deployment: Deployment, digest: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    names = [h.name for h in deployment.hosts]
    while True:
        presence.poll()
        for name, theirs in presence.digests.items():
            if name in names and theirs != digest:
                host = deployment.host(name)
                raise FleetError(f"host {name} ({host.endpoint}) runs another scenario or mode (digest {theirs}, "
                                 f"ours {digest}): give every host the same scenario file, deployment and --mode")
        missing = [n for n in names if n not in presence.digests]
        if not missing:
            return
        if time.monotonic() > deadline:
            tls = (", and with TLS does its certificate verify, and ours on its side? A host that connects to "
                   "another checks it and says why" if deployment.tls is not None else "")
            raise FleetError("hosts not reached within {:g} s: {} (is each agent started, and can this host "
                             "reach its address{}?)".format(timeout_s, ", ".join(
                                 f"{n} ({deployment.host(n).endpoint})" for n in missing), tls))
        time.sleep(0.05)


def check_tls_link(host: HostSpec, files: TlsFiles, deadline: float) -> None:
    """Make the TLS handshake that our router will make with ``host``'s, with Python's ``ssl``, and say
    why it fails, where zenoh retries a refused link in silence: ``host``'s certificate must verify
    against our CA with its address as a subject alternative name; with mutual TLS it must accept
    ours (a refusal comes as an alert after the handshake: :data:`TLS_REFUSAL_WAIT_S`). Until
    ``deadline`` (``time.monotonic()``) a router not listening yet is waited for.

    Raises
    ------
    FleetError
        Its certificate does not verify, or it refused ours; naming the host, its endpoint and the
        file (not raised if it never listened: then zenoh's own wait for the hosts says so).
    """
    assert files.root_ca_certificate is not None
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)  # verifies the chain and the name
    context.load_verify_locations(cafile=str(files.root_ca_certificate))
    if files.mutual and files.certificate is not None and files.private_key is not None:
        context.load_cert_chain(str(files.certificate), str(files.private_key))
    where = f"host {host.name} ({host.endpoint})"
    while True:
        try:
            raw = socket.create_connection((host.address, host.port), timeout=2.0)
        except OSError:  # not listening yet, or not reachable yet
            if time.monotonic() > deadline:
                return
            time.sleep(0.2)
            continue
        ours = f" and our certificate {files.certificate}" if files.mutual else ""
        try:
            with raw, context.wrap_socket(raw, server_hostname=host.address) as link:
                if files.mutual:
                    link.settimeout(TLS_REFUSAL_WAIT_S)
                    try:  # a router says nothing first: what comes is its refusal of our certificate
                        if link.recv(1) == b"":
                            raise FleetError(f"{where} closed the TLS link at once: it refused the link{ours}")
                    except TimeoutError:
                        pass
                return
        except ssl.SSLCertVerificationError as exc:
            raise FleetError(f"{where}: its certificate does not verify against {files.root_ca_certificate} for "
                             f"the address {host.address}: {exc.verify_message}") from None
        except ssl.SSLError as exc:
            raise FleetError(f"{where} refused the TLS link{ours}: {exc.reason or exc}") from None
        except OSError as exc:  # reset in the handshake or right after it
            raise FleetError(f"{where} cut the TLS link in its handshake ({exc.strerror or exc}): it refused the "
                             f"link{ours}") from None


def _watch_hosts(presence: HostPresence, stop: threading.Event, deployment: Deployment) -> None:
    """Thread, while the rig runs: say when a host leaves (its agent or the link to it is gone)."""
    seen = 0
    while not stop.wait(0.2):
        presence.poll()
        for name in presence.left[seen:]:
            host = deployment.host(name)
            print(f"formation-sil host: host {name} ({host.endpoint}, robots "
                  f"{', '.join(map(str, host.robots))}) left: its agent or the link to it is gone; its robots "
                  "are given up by ours", file=sys.stderr, flush=True)
        seen = len(presence.left)


def _files_of(run_dir: Path) -> list[Path]:
    files: list[Path] = []
    for name in _SERVED:
        path = run_dir / name
        if path.is_file():
            files.append(path)
        elif path.is_dir():
            files.extend(p for p in sorted(path.rglob("*")) if p.is_file() and not p.name.startswith("."))
    return files


def _serve(session: zenoh.Session, spec: HostSpec, run_dir: Path, result: dict[str, Any],
           until: Any, timeout_s: float) -> bool:
    """Answer the coordinator's queries for our result and files until ``until()`` is true (the coordinator
    left) or ``timeout_s``; True if it was ``until``."""
    results = session.declare_queryable(host_result_key(spec.name))
    files = session.declare_queryable(host_files_key(spec.name))
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if until():
                return True
            served = False
            while (query := results.try_recv()) is not None:
                query.reply(host_result_key(spec.name), json.dumps(result).encode())
                query.drop()
                served = True
            while (query := files.try_recv()) is not None:
                for path in _files_of(run_dir):
                    rel = path.relative_to(run_dir).as_posix()
                    query.reply(host_file_key(spec.name, rel), path.read_bytes())
                query.drop()
                served = True
            if not served:
                time.sleep(0.05)
        return False
    finally:
        results.undeclare()
        files.undeclare()


def _ask(session: zenoh.Session, key: str, timeout_s: float) -> list[zenoh.Sample]:
    samples = []
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            samples.append(reply.ok)
    return samples


def _collect(session: zenoh.Session, presence: HostPresence, deployment: Deployment, spec: HostSpec,
             out: Path, timeout_s: float, skip: Sequence[str] = ()) -> dict[str, dict[str, Any]]:
    """The coordinator: every other host's result (but those of ``skip``), then its files into
    ``out/hosts/NAME/``."""
    results: dict[str, dict[str, Any]] = {}
    others = [h for h in deployment.hosts if h.name != spec.name and h.name not in skip]
    deadline = time.monotonic() + timeout_s
    while len(results) < len(others):
        presence.poll()
        for host in others:
            if host.name in results:
                continue
            if host.name not in presence.digests:
                raise FleetError(f"host {host.name} ({host.endpoint}) left before its results were collected")
            replies = _ask(session, host_result_key(host.name), 2.0)
            if replies:
                results[host.name] = json.loads(replies[0].payload.to_bytes())
        if time.monotonic() > deadline:
            waiting = [h.name for h in others if h.name not in results]
            raise FleetError(f"no result from host(s) {', '.join(waiting)} within {timeout_s:g} s of ours")
        if len(results) < len(others):
            time.sleep(0.1)
    for host in others:
        into = out / "hosts" / host.name
        into.mkdir(parents=True, exist_ok=True)
        count = 0
        for sample in _ask(session, host_files_key(host.name), FILE_QUERY_TIMEOUT_S):
            rel = file_path_of(host.name, str(sample.key_expr))
            if rel is None:
                continue
            (into / rel).parent.mkdir(parents=True, exist_ok=True)
            (into / rel).write_bytes(sample.payload.to_bytes())
            count += 1
        if not (into / "truth.csv").exists():
            raise FleetError(f"host {host.name} ({host.endpoint}) sent {count} files but no truth.csv")
    return results


def write_fleet_directory(deployment: Deployment, scenario: Scenario, out: Path,
                          mode: str = "lockstep", clocks: dict[str, dict[str, Any]] | None = None,
                          hosts: Sequence[str] | None = None) -> RunRecord:
    """From ``out/hosts/NAME/`` (each host's run directory), the fleet's: ``truth.csv`` merged by tick,
    ``can/`` (every bus's log; the buses' statistics merged), ``timing/`` (every robot's, the plant's
    merged, ``hosts/NAME/plant.json``; in real time with the hosts' tick drift, :func:`tick_drift`, and
    ``clocks``, each host's wall clock against the coordinator's), ``trace/``, ``mavlink/NAME/``.
    ``hosts``: only these hosts' parts (a partial fleet: ``truth.csv`` holds their robots' columns only,
    see :func:`merge_truth`); by default every host's. Returns the run's record.

    Raises
    ------
    FleetError, runtime.truth_csv.RunDirectoryError
    """
    parts = []
    plants: dict[str, dict[str, Any]] = {}
    stamps: dict[str, dict[str, Any]] = {}
    bus_stats: dict[str, Any] = {}
    included = [h for h in deployment.hosts if hosts is None or h.name in hosts]
    for host in included:
        src = out / "hosts" / host.name
        _, table = read_truth_csv(src / "truth.csv", robots=host.robots)
        parts.append((host.robots, table))
        plant_file = src / "timing" / "plant.json"
        if plant_file.exists():
            plants[host.name] = json.loads(plant_file.read_text())
        stamp_file = src / "timing" / "plant_ticks.json"
        if stamp_file.exists():
            stamps[host.name] = json.loads(stamp_file.read_text())
        for sub, dest in (("can", "can"), ("trace", "trace"), ("mavlink", f"mavlink/{host.name}")):
            for path in sorted((src / sub).glob("*")) if (src / sub).is_dir() else []:
                if path.name == "bus_stats.json":
                    bus_stats.update(json.loads(path.read_text()))
                elif path.is_file():
                    (out / dest).mkdir(parents=True, exist_ok=True)
                    shutil.copy2(path, out / dest / path.name)
        for k in host.robots:
            robot_timing = src / "timing" / f"robot{k}.json"
            if robot_timing.exists():
                (out / "timing").mkdir(parents=True, exist_ok=True)
                shutil.copy2(robot_timing, out / "timing" / robot_timing.name)
    columns, truth = merge_truth(parts, scenario.robot_count,
                                 None if hosts is None else [k for h in included for k in h.robots])
    write_truth_csv(out / "truth.csv", columns, truth)
    if bus_stats:
        (out / "can").mkdir(parents=True, exist_ok=True)
        (out / "can" / "bus_stats.json").write_text(json.dumps(bus_stats, indent=2) + "\n")
    (out / "timing").mkdir(parents=True, exist_ok=True)
    if plants:
        merged = merge_plant_timing(plants, scenario.robot_count)
        if mode == "realtime":
            missing = [h.name for h in included if h.name not in stamps]
            if missing:
                raise FleetError(f"host(s) {', '.join(missing)} recorded no tick stamps (timing/plant_ticks.json)")
            merged["drift"] = tick_drift(stamps, deployment.coordinator.name, clocks)
        (out / "timing" / "plant.json").write_text(json.dumps(merged, indent=2) + "\n")
    timing = collect_timing(out, scenario)
    timing["hosts"] = {h.name: {"address": h.address, "robots": list(h.robots)} for h in included}
    wall = float(timing["plant"]["wall_s"]) if isinstance(timing.get("plant"), dict) else 0.0
    return RunRecord(scenario=scenario, mode=mode, truth=truth, columns=columns, wall_s=wall, timing=timing)


def partial_objectives(scenario: Scenario, robots: Sequence[int], truth: np.ndarray) -> dict[str, Any]:
    """(i) and (ii) among ``robots`` only, over a partial fleet's truth (columns ``t`` then those robots'
    nine), by ``hil.metrics``'s definitions: the pairs of those robots that are formation edges or start
    within ``L_max`` stay within ``(L_min, L_max)``; the others stay beyond ``L_min``. (iii) and the
    voltage figures are not evaluated (they are the whole fleet's).

    >>> s = load_scenario()
    >>> row = [0.0] + [0.0] * 9 + [1.0, 0.0] + [0.0] * 7  # robots 0 and 1, 1 m apart, heading 0
    >>> o = partial_objectives(s, (0, 1), np.array([row]))
    >>> o["i_connectivity"]["pass"], round(o["i_connectivity"]["worst_margin_m"], 3), o["ii_collision"]["pairs"]
    (True, 0.7, 0)
    """
    fleet = sorted(robots)
    full = np.zeros((len(truth), 1 + 9 * scenario.robot_count))
    full[:, 0] = truth[:, 0]
    for i, k in enumerate(fleet):
        full[:, 1 + 9 * k:10 + 9 * k] = truth[:, 1 + 9 * i:10 + 9 * i]
    hx, hy = TruthView.of(full, scenario.robot_count).points(scenario.offset_m)
    kinds = {pair: kind for pair, kind in pair_kinds(scenario, hx[0], hy[0]).items()
             if pair[0] in fleet and pair[1] in fleet}
    margin, closest = math.inf, math.inf
    bounds = scenario.bounds
    for (i, j), kind in kinds.items():
        dist = np.hypot(hx[:, j] - hx[:, i], hy[:, j] - hy[:, i])
        if kind == "collision":
            closest = min(closest, float(dist.min()))
        else:
            margin = min(margin, float(np.minimum(dist - bounds.l_min_m, bounds.l_max_m - dist).min()))
    among = f"among robots {', '.join(map(str, fleet))} only (a partial fleet)"
    connected = sum(k != "collision" for k in kinds.values())
    return {
        "i_connectivity": {"pass": margin > 0.0, "evaluated": True, "reason": among,
                           "worst_margin_m": None if math.isinf(margin) else margin, "pairs": connected},
        "ii_collision": {"pass": closest > bounds.l_min_m, "evaluated": True, "reason": among,
                         "min_distance_m": None if math.isinf(closest) else closest,
                         "pairs": len(kinds) - connected},
        **{key: {"pass": None, "evaluated": False, "reason": f"not evaluated: {among}"}
           for key in ("iii_formation", "voltage")},
    }


def write_partial_summary(record: RunRecord, deployment: Deployment, out: Path, hosts: Sequence[str],
                          failure: str) -> dict[str, Any]:
    """``summary.json`` and ``report.md`` of a partial fleet directory (:func:`write_fleet_directory` over
    ``hosts``, the others' parts missing: a host that left), flagged ``"partial"``; returns the summary."""
    from hil.rundir import package_versions

    scenario = record.scenario
    robots = [k for h in deployment.hosts if h.name in hosts for k in h.robots]
    missing = {h.name: {"endpoint": h.endpoint, "robots": list(h.robots)} for h in deployment.hosts
               if h.name not in hosts}
    simulated_s = len(record.truth) * scenario.period_ns * 1e-9
    objectives = partial_objectives(scenario, robots, record.truth)
    summary = {
        "scenario": scenario.name, "seed": scenario.seed, "mode": record.mode, "ended": f"failed: {failure}",
        "partial": {"hosts": list(hosts), "robots": robots, "missing_hosts": missing,
                    "truth_columns": "t, then the nine of each robot of 'robots' (not every robot's)"},
        "robots": scenario.robot_count, "duration_s": scenario.duration_s, "simulated_s": simulated_s,
        "wall_s": record.wall_s, "all_pass": False, "objectives": objectives, "timing": record.timing,
        "versions": package_versions(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    (out / "scenario.toml").write_text(scenario.to_toml(), encoding="utf-8")
    conn, coll = objectives["i_connectivity"], objectives["ii_collision"]
    verdict = {True: "PASS", False: "FAIL"}
    lines = [f"# Partial run report: {scenario.name} ({record.mode}, seed {scenario.seed})", "",
             f"**The run failed ({failure}).** This directory holds what host{'s' if len(hosts) > 1 else ''} "
             f"{', '.join(hosts)} ran: robots "
             f"{', '.join(map(str, robots))}, {simulated_s:.3f} s simulated of {scenario.duration_s:g} s; missing "
             + "; ".join(f"host {n} ({m['endpoint']}, robots {', '.join(map(str, m['robots']))})"
                         for n, m in missing.items()) + ".", "",
             "| objective, among these robots | result | figure |", "|---|---|---|",
             f"| (i) connectivity kept ({conn['pairs']} pairs) | {verdict[conn['pass']]} | worst margin to "
             f"L_min/L_max {_metres(conn['worst_margin_m'])} |",
             f"| (ii) no collision ({coll['pairs']} pairs) | {verdict[coll['pass']]} | closest approach "
             f"{_metres(coll['min_distance_m'])} |",
             "", "(iii) and the voltage figures are the whole fleet's: not evaluated.", ""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")
    return summary


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


def run_host(deployment: Deployment, name: str, out: Path, *, mode: str = "lockstep", progress: bool = True,
             can: str = "auto", hosts_timeout_s: float = HOSTS_TIMEOUT_S,
             collect_timeout_s: float = COLLECT_TIMEOUT_S, rt_policy: str = "none",
             rt_focus: int | None = None) -> HostOutcome:
    """Host ``name``'s part of a fleet run in ``mode`` (``lockstep`` or ``realtime``; see the module
    docstring). ``out``: this host's run directory; on the coordinator the fleet's, with this host's
    own in ``out/hosts/NAME``. ``rt_policy``, ``rt_focus`` (one of this host's robots): this host's
    scheduling, as ``run_rig``'s.

    Raises
    ------
    DeploymentError, runtime.scenario.ScenarioError
        Bad input: nothing was started.
    FleetError
        The hosts could not start together (one missing, another scenario), or the coordinator could
        not collect a host's results; names the host.
    hil.launcher.RigError
        As ``run_rig``.
    """
    if mode not in MODES:
        raise DeploymentError(f"--mode must be lockstep or realtime, got {mode!r}")
    spec = deployment.host(name)
    scenario = fleet_scenario(deployment)
    deployment.check_tls_files(name)
    digest = scenario_digest(scenario, mode)
    others = deployment.connects_to(name)
    tls = deployment.tls_of(name)
    if tls is not None:
        deadline = time.monotonic() + hosts_timeout_s
        for other in others:
            check_tls_link(other, tls, deadline)
    host_dir = out / "hosts" / name if spec.coordinator else out
    host_dir.mkdir(parents=True, exist_ok=True)
    router = ZenohRouter(listen_also=[spec.endpoint], connect=[h.endpoint for h in others],
                         lease_s=deployment.lease_s, link_tls=tls)
    with router:
        session = router.session
        clock = session.declare_queryable(host_clock_key(name), _answer_clock)  # before our presence
        token = session.liveliness().declare_token(host_present_key(name, digest))
        presence = HostPresence(session)
        clocks: dict[str, dict[str, Any]] = {}
        try:
            _wait_for_hosts(presence, deployment, digest, hosts_timeout_s)
            over = "TCP" if tls is None else "mutual TLS" if tls.mutual else "TLS"
            print(f"formation-sil host {name}: hosts {', '.join(h.name for h in deployment.hosts)} linked over "
                  f"{over}; robots {', '.join(map(str, spec.robots))} here", file=sys.stderr, flush=True)
            if spec.coordinator and mode == "realtime":
                _probe_clocks(session, deployment, spec, clocks, "before")
            stop = threading.Event()
            watcher = threading.Thread(target=_watch_hosts, args=(presence, stop, deployment), daemon=True)
            watcher.start()
            # the coordinator shows the fleet's progress; every other host its own, and tells the coordinator
            fleet_progress = (FleetProgress(session, deployment, scenario, name, presence.left, progress)
                              if spec.coordinator else None)
            publisher = None if spec.coordinator else session.declare_publisher(host_progress_key(name))

            def on_progress(sim_t: float) -> None:
                if fleet_progress is not None:
                    fleet_progress.own(sim_t)
                elif publisher is not None:
                    publisher.put(f"{sim_t:.3f}".encode())

            try:
                rig = run_rig(scenario, mode, host_dir, progress=progress and not spec.coordinator, can=can,
                              robots=spec.robots, router=router, zenoh_security=False,
                              command_timeout_s=host_command_timeout_s(deployment.lease_s),
                              fleet_start=None if mode == "lockstep" else
                              "announce" if spec.coordinator else "follow", rt_policy=rt_policy,
                              rt_focus=rt_focus, on_progress=on_progress)
            finally:
                stop.set()
                watcher.join()
                if fleet_progress is not None:
                    fleet_progress.close()
                if publisher is not None:
                    publisher.undeclare()
            if spec.coordinator and mode == "realtime":
                _probe_clocks(session, deployment, spec, clocks, "after", skip=presence.left)
            outcome = HostOutcome(rig, rig.failure, lost_hosts=list(presence.left), run_dir=host_dir, clocks=clocks)
            if outcome.lost_hosts and outcome.failure is None:
                outcome.failure = "host(s) {} left during the run".format(", ".join(
                    f"{n} ({deployment.host(n).endpoint})" for n in outcome.lost_hosts))
            ticks = None if rig.record is None else len(rig.record.truth)
            result = {"ended": "completed" if outcome.failure is None else "failed", "failure": outcome.failure,
                      "ticks": ticks, "interrupted": rig.interrupted}
            if spec.coordinator:
                if outcome.failure is None:
                    results = _collect(session, presence, deployment, spec, out, collect_timeout_s)
                    failed = {n: r["failure"] for n, r in results.items() if r.get("failure")}
                    if failed:
                        outcome.failure = "; ".join(f"host {n}: {why}" for n, why in failed.items())
                elif outcome.lost_hosts and rig.record is not None and not rig.interrupted:
                    # what the hosts still here ran, for a partial fleet directory
                    try:
                        _collect(session, presence, deployment, spec, out, collect_timeout_s, skip=outcome.lost_hosts)
                        outcome.partial_hosts = [h.name for h in deployment.hosts if h.name not in outcome.lost_hosts]
                    except FleetError as exc:
                        print(f"formation-sil host {name}: no partial fleet directory: {exc}", file=sys.stderr,
                              flush=True)
                outcome.run_dir = out
            else:
                coordinator = deployment.coordinator.name

                def coordinator_left() -> bool:
                    presence.poll()
                    return coordinator not in presence.digests

                if not _serve(session, spec, host_dir, result, coordinator_left, collect_timeout_s):
                    print(f"formation-sil host {name}: the coordinator did not collect our results within "
                          f"{collect_timeout_s:g} s; they stay in {host_dir}", file=sys.stderr, flush=True)
            return outcome
        finally:
            presence.close()
            token.undeclare()
            clock.undeclare()


def _probe_clocks(session: zenoh.Session, deployment: Deployment, spec: HostSpec, into: dict[str, dict[str, Any]],
                  when: str, skip: Sequence[str] = ()) -> None:
    """The coordinator: each other host's wall clock against ours, into ``into[NAME][when]``."""
    for host in deployment.hosts:
        if host.name != spec.name and host.name not in skip:
            into.setdefault(host.name, {})[when] = probe_clock(session, host.name)


def main_host(deployment: Deployment, name: str, out: Path, *, progress: bool, can: str,
              no_plots: bool, mode: str = "lockstep", rt_policy: str = "none", rt_focus: int | None = None) -> int:
    """``formation-sil host``: run, then on the coordinator write the fleet's run directory; the exit
    status (0, 3 a failure naming the host or process; 128 + signal)."""
    from hil.rundir import report_text, write_run_directory

    try:
        outcome = run_host(deployment, name, out, mode=mode, progress=progress, can=can, rt_policy=rt_policy,
                           rt_focus=rt_focus)
    except (FleetError, RigError) as exc:
        print(f"formation-sil host {name}: {exc}", file=sys.stderr)
        return 3
    rig = outcome.rig
    if rig is not None and rig.interrupted:
        print(f"formation-sil host {name}: {rig.failure}; what ran is in {outcome.run_dir}", file=sys.stderr)
        return 128 + rig.interrupted
    spec = deployment.host(name)
    if spec.coordinator and outcome.failure is None:
        try:
            record = write_fleet_directory(deployment, fleet_scenario(deployment), out, mode, outcome.clocks)
        except (FleetError, RunDirectoryError, DeploymentError) as exc:
            print(f"formation-sil host {name}: the hosts' results do not merge: {exc}", file=sys.stderr)
            return 3
        summary = write_run_directory(record, out, plots=not no_plots, truth_written=True)
        print(report_text(summary))
        print(f"run directory: {out}")
    elif spec.coordinator and outcome.failure is not None and outcome.partial_hosts:
        try:
            record = write_fleet_directory(deployment, fleet_scenario(deployment), out, mode, outcome.clocks,
                                           hosts=outcome.partial_hosts)
            write_partial_summary(record, deployment, out, outcome.partial_hosts, outcome.failure)
            print((out / "report.md").read_text())
            print(f"partial run directory (hosts {', '.join(outcome.partial_hosts)}): {out}")
        except (FleetError, RunDirectoryError, DeploymentError) as exc:
            print(f"formation-sil host {name}: no partial fleet directory: the hosts' results do not merge: {exc}",
                  file=sys.stderr)
    if outcome.failure is not None:
        print(f"formation-sil host {name}: run failed: {outcome.failure}; this host's part is in "
              f"{outcome.run_dir}", file=sys.stderr)
        return 3
    if not spec.coordinator:
        print(f"formation-sil host {name}: done; this host's part is in {outcome.run_dir} (the coordinator, "
              f"{deployment.coordinator.name}, has the fleet's run directory)", file=sys.stderr)
    return 0
