"""A fleet over two hosts in real time, and over TLS between the routers (``formation-sil host``).

The namespaces, their veth pair and their removal are ``tests/test_multihost.py``'s fixture
(``tools.netns``): everything the test starts is stopped and the namespaces deleted, also when a
test fails, and the test fails if anything was left behind. The parts that need no namespace (the
start instant, the drift's arithmetic, the plant's arguments) are tested here without one.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import test_multihost as multihost

from hil.host import FleetError, check_tls_link, tick_drift, write_fleet_directory, write_partial_summary
from hil.inprocess import run_inprocess
from hil.launcher import RigSetupError, check_rt_policy
from hil.metrics import evaluate
from plant.simulator import truth_columns
from runtime.clock import monotonic_ns, monotonic_of_wall_ns, sleep_until_ns, wall_clock_ns
from runtime.deployment import DeploymentError, HostSpec, parse_deployment
from runtime.fleet_start import START_MARGIN_S, fleet_start
from runtime.realtime import FIFO_PRIORITIES
from runtime.rigargs import RigArgs, parse_rig_args
from runtime.scenario import load_scenario
from runtime.truth_csv import read_truth_csv, write_truth_csv
from runtime.zenoh_setup import TlsFiles, ZenohRouter, free_loopback_port, open_client
from tools.netns import Namespaces

two_hosts = multihost.two_hosts  # the fixture: namespaces a and b, joined, removed afterwards
_deployment = multihost._deployment
needs_netns = pytest.mark.skipif(multihost._WHY_NOT is not None,
                                 reason=f"no network namespaces: {multihost._WHY_NOT}")


def test_every_plant_gets_the_coordinators_start_instant_whenever_it_asks() -> None:
    with ZenohRouter() as router, open_client(router.port) as coordinator, open_client(router.port) as other:
        before = wall_clock_ns()
        instant, token = fleet_start(coordinator, "announce", 5.0)
        assert token is not None
        assert before + START_MARGIN_S * 1e9 <= instant <= wall_clock_ns() + START_MARGIN_S * 1e9
        assert fleet_start(other, "follow", 5.0) == (instant, None)  # declared before it asked: history
        token.undeclare()
    with ZenohRouter() as router, open_client(router.port) as alone:  # no coordinator
        with pytest.raises(TimeoutError, match="no start instant from the coordinator's plant within 0.3 s"):
            fleet_start(alone, "follow", 0.3)
        with pytest.raises(ValueError, match="announce or follow"):
            fleet_start(alone, "lead", 1.0)


def test_an_instant_on_the_wall_clock_moves_onto_the_monotonic_clock() -> None:
    target = wall_clock_ns() + 200_000_000
    deadline = monotonic_of_wall_ns(target)
    assert abs(deadline - (monotonic_ns() + 200_000_000)) < 2_000_000  # the reads here: a ms apart at most
    woke = sleep_until_ns(deadline)
    assert woke >= deadline and abs(wall_clock_ns() - target) < 50_000_000  # reached on the wall clock too


def test_the_plant_is_told_its_role_in_the_fleets_start_on_its_command_line() -> None:
    base = RigArgs(Path("s.toml"), Path("run"), "realtime", 7447, "socketcan", None, "vcan", robots=(3, 4))
    for role in ("announce", "follow"):
        args = RigArgs(**{**base.__dict__, "fleet_start": role})
        assert parse_rig_args(args.to_argv(), "test", needs_robot=False) == args
    assert "--fleet-start" not in base.to_argv()
    lockstep = RigArgs(**{**base.__dict__, "mode": "lockstep", "fleet_start": "follow"})
    with pytest.raises(SystemExit):  # lockstep needs no common clock
        parse_rig_args(lockstep.to_argv(), "test", needs_robot=False)


def test_the_drift_is_each_hosts_tick_against_the_coordinators_on_one_grid() -> None:
    grid = {"start_wall_ns": 5 * 10**18, "period_ns": 2_000_000, "stride": 2}
    a = {**grid, "wall_ns": [5 * 10**18 + 10_000, 5 * 10**18 + 4_000_000 + 30_000, 5 * 10**18 + 8_000_000]}
    b = {**grid, "wall_ns": [5 * 10**18 + 40_000, 5 * 10**18 + 4_000_000 + 10_000]}  # it ended a stamp earlier
    drift = tick_drift({"a": a, "b": b}, "a")
    assert drift["stride"] == 2 and drift["reference"] == "a"
    assert drift["hosts"]["b"] == {"ticks_compared": 2, "p50_us": 25.0, "p99_us": pytest.approx(29.9),
                                   "max_us": 30.0, "mean_us": 5.0, "first_us": 30.0, "last_us": -20.0}
    assert drift["behind_start_us"]["a"]["max_us"] == 30.0 and drift["behind_start_us"]["b"]["max_us"] == 40.0
    with pytest.raises(FleetError, match="host b's tick stamps are not on the coordinator's grid: start_wall_ns"):
        tick_drift({"a": a, "b": {**b, "start_wall_ns": 1}}, "a")
    with pytest.raises(FleetError, match="no tick stamps of the coordinator c"):
        tick_drift({"a": a, "b": b}, "c")


def _start(hosts: Namespaces, host: str, deployment: Path, tmp_path: Path, *extra: str,
           quiet: bool = True) -> subprocess.Popen[bytes]:
    """Host ``host``'s agent in its namespace, its run directory ``tmp_path/host``, its log ``host.log``."""
    return hosts.start(hosts.name(host), ["-m", "hil.cli", "host", "--deployment", str(deployment), "--name", host,
                                          "--out", str(tmp_path / host), *(["--quiet"] if quiet else []),
                                          "--no-plots", *extra],
                       tmp_path / f"{host}.log", env={"FORMATION_SIL_PURE_PYTHON": "1"})


def _run_both(hosts: Namespaces, deployment: Path, tmp_path: Path, *extra: str,
              timeout_s: float = 300) -> tuple[dict[str, int], dict[str, str]]:
    b = _start(hosts, "b", deployment, tmp_path, *extra)
    a = _start(hosts, "a", deployment, tmp_path, *extra)
    codes = {name: agent.wait(timeout=timeout_s) for name, agent in (("a", a), ("b", b))}
    return codes, {name: (tmp_path / f"{name}.log").read_text(errors="replace") for name in "ab"}


def _fifo_refused() -> str | None:
    try:
        check_rt_policy("fifo-rig")
    except RigSetupError as exc:
        return str(exc)
    return None


@needs_netns
@pytest.mark.skipif(_fifo_refused() is not None, reason=f"SCHED_FIFO not permitted here: {_fifo_refused()}")
def test_a_real_time_fleet_over_two_hosts_starts_together_and_says_how_far_their_ticks_drifted(
        two_hosts: Namespaces, tmp_path: Path) -> None:
    """Each host's medium and plant under SCHED_FIFO (``--rt-policy fifo-rig``): without, on this 2-core
    machine the plants fell behind the grid by tens to hundreds of ms whenever other work ran, and what
    the drift showed was that load."""
    duration_s = 2.5
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), duration_s)
    codes, logs = _run_both(two_hosts, deployment, tmp_path, "--mode", "realtime", "--rt-policy", "fifo-rig")
    assert codes == {"a": 0, "b": 0}, logs
    assert not two_hosts.pids_inside()
    fleet = tmp_path / "a"
    summary = json.loads((fleet / "summary.json").read_text())
    period_ns = load_scenario().period_ns
    ticks = round(duration_s * 1e9 / period_ns)
    assert summary["mode"] == "realtime" and summary["ended"] == "completed"
    assert summary["simulated_s"] == pytest.approx(duration_s)
    # (i) and (ii) judged over the merged truth of both hosts' robots
    objectives = summary["objectives"]
    for key in ("i_connectivity", "ii_collision"):
        assert objectives[key]["evaluated"] and objectives[key]["pass"], objectives[key]
    assert objectives["i_connectivity"]["pairs"] > 0

    # the raw stamps: the wall time (CLOCK_REALTIME) at which each host's plant started each tick
    raw = {h: json.loads((fleet / "hosts" / h / "timing" / "plant_ticks.json").read_text()) for h in "ab"}
    assert (tmp_path / "b" / "timing" / "plant_ticks.json").read_text() == \
        (fleet / "hosts" / "b" / "timing" / "plant_ticks.json").read_text()
    start = raw["a"]["start_wall_ns"]
    assert raw["b"]["start_wall_ns"] == start and raw["a"]["stride"] == raw["b"]["stride"] == 1
    stamps = {h: np.asarray(raw[h]["wall_ns"], dtype=np.int64) for h in "ab"}
    assert len(stamps["a"]) == len(stamps["b"]) == ticks
    grid = start + np.arange(ticks, dtype=np.int64) * period_ns
    behind = {h: stamps[h] - grid for h in "ab"}  # how late each plant started each tick [ns]
    for h in "ab":
        # Each plant ran on the common grid: never before a tick's instant (5 us of slack for moving the
        # instant onto its monotonic clock), and some tick within a quarter period of it: a plant on
        # another start instant would be off by as much at every tick (ms to s: the ready moments).
        assert -5_000 < behind[h].min() < period_ns / 4, (h, int(behind[h].min()))

    plant = json.loads((fleet / "timing" / "plant.json").read_text())
    drift = plant["drift"]
    assert drift == summary["timing"]["plant"]["drift"]
    assert drift["reference"] == "a" and drift["clock"] == "CLOCK_REALTIME" and set(drift["hosts"]) == {"b"}
    b = drift["hosts"]["b"]
    offset = stamps["b"] - stamps["a"]  # tick k of b against tick k of a [ns]
    p50, p99 = np.percentile(np.abs(offset), [50, 99]) / 1e3
    assert b["ticks_compared"] == ticks
    assert (b["p50_us"], b["p99_us"], b["max_us"]) == pytest.approx((p50, p99, np.abs(offset).max() / 1e3))
    assert (b["first_us"], b["last_us"], b["mean_us"]) == pytest.approx(
        (offset[0] / 1e3, offset[-1] / 1e3, offset.mean() / 1e3))
    # One machine, one clock: the clocks cannot drift apart, and the hosts' ticks are apart only by how
    # late each plant started them: tick k of b is no further from tick k of a than the later of the two
    # was behind the common grid, and at some tick the two started within a quarter period of each other.
    later = np.maximum(behind["a"], behind["b"])
    assert (np.abs(offset) <= later + 5_000).all()
    assert np.abs(offset).min() < period_ns / 4
    # And the bound: each host's plan pins its plant to CPU 0, so on one machine b's plant runs its tick
    # after a's (the same priority), about one plant tick's work later (0.4 ms at the median here, pure
    # Python; on two machines each has its own CPU 0). Half a period leaves room for that, and fails a
    # drift that paired tick k with k +- 1 (2 ms) or a host off the announced instant (ms to s); a drift
    # that mixed the stamps up fails the comparison with the raw stamps above.
    assert b["p50_us"] < period_ns / 2e3, b
    assert drift["behind_start_us"]["a"]["max_us"] == pytest.approx(np.abs(stamps["a"] - grid).max() / 1e3)
    # b's wall clock against a's, compared over the link before and after the run as NTP does: on one
    # clock, 0 to within half the round trip of the fastest exchange (the only error such a comparison has)
    clocks = b["clock_offset_us"]
    assert set(clocks) == {"before", "after"}
    for probe in clocks.values():
        assert probe["exchanges"] == 16 and 0 < probe["round_trip_us"] < 100_000, probe
        assert abs(probe["offset_us"]) <= probe["round_trip_us"] / 2 + 1, probe
    assert b["mean_on_reference_clock_us"] == pytest.approx(
        b["mean_us"] - (clocks["before"]["offset_us"] + clocks["after"]["offset_us"]) / 2)
    report = (fleet / "report.md").read_text()
    assert "Hosts' ticks on the wall clock (CLOCK_REALTIME, every tick) against the coordinator a's" in report
    assert f"| b | {ticks} | {b['p50_us']:.0f}/{b['p99_us']:.0f}/{b['max_us']:.0f} |" in report
    # the verdict of real time judged the fleet's figures (the worst host's for the plant)
    assert summary["timing_verdict"]["applicable"] is True
    assert plant["tick_lateness_us"]["p99_us"] == max(plant["hosts"][h]["tick_lateness_us"]["p99_us"] for h in "ab")


# --------------------------------------------------------------------------- TLS between the routers

def _openssl(directory: Path, *args: str) -> None:
    subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True, timeout=60)


def _make_ca(directory: Path, name: str) -> Path:
    """A CA ``name.pem`` / ``name.key`` in ``directory``, as the README's commands make it."""
    directory.mkdir(parents=True, exist_ok=True)
    _openssl(directory, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    return directory / f"{name}.pem"


def _make_host_certificate(directory: Path, ca: Path, name: str, address: str) -> tuple[Path, Path]:
    """Host ``name``'s certificate (``IP:address`` its subject alternative name, for a router that listens and
    connects) and key (mode 0600), signed by the CA ``ca`` (its key beside it), as the README's commands."""
    (directory / f"{name}.ext").write_text(f"subjectAltName=IP:{address}\nbasicConstraints=CA:FALSE\n"
                                           "keyUsage=critical,digitalSignature\n"
                                           "extendedKeyUsage=serverAuth,clientAuth\n")
    _openssl(directory, "req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
    _openssl(directory, "x509", "-req", "-in", f"{name}.csr", "-CA", str(ca), "-CAkey", str(ca.with_suffix(".key")),
             "-set_serial", str(time.monotonic_ns()), "-days", "2", "-out", f"{name}.pem", "-extfile", f"{name}.ext")
    (directory / f"{name}.key").chmod(0o600)
    return directory / f"{name}.pem", directory / f"{name}.key"


needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None,
                                   reason="needs the openssl command to make the test certificates")


def _tls_section(mutual: bool, names: tuple[str, ...] = ("a", "b")) -> str:
    text = f'\n[tls]\nroot_ca_certificate = "pki/ca.pem"\nmutual = {str(mutual).lower()}\n'
    for name in names:
        text += f'\n[tls.hosts.{name}]\ncertificate = "pki/{name}.pem"\nprivate_key = "pki/{name}.key"\n'
    return text


TLS_GOOD = """
[[hosts]]
name = "a"
address = "10.0.0.1"
robots = [0, 1, 2]
coordinator = true

[[hosts]]
name = "b"
address = "10.0.0.2"
robots = [3, 4]
""" + _tls_section(mutual=True)


def test_a_tls_section_gives_each_host_its_files_and_tls_endpoints(tmp_path: Path) -> None:
    deployment = parse_deployment(TLS_GOOD, "deploy", tmp_path)
    a, b = deployment.hosts
    assert (a.endpoint, b.endpoint) == ("tls/10.0.0.1:7447", "tls/10.0.0.2:7447")
    assert deployment.tls_of("b") == TlsFiles(root_ca_certificate=tmp_path / "pki" / "ca.pem",
                                               certificate=tmp_path / "pki" / "b.pem",
                                               private_key=tmp_path / "pki" / "b.key", mutual=True)
    plain = parse_deployment(TLS_GOOD[:TLS_GOOD.index("\n[tls]")])
    assert plain.tls is None and plain.tls_of("b") is None and plain.hosts[1].endpoint == "tcp/10.0.0.2:7447"
    plain.check_tls_files("b")  # nothing to check


@pytest.mark.parametrize(("change", "message"), [
    (('root_ca_certificate = "pki/ca.pem"\n', ""), r"missing deployment key 'tls.root_ca_certificate'"),
    (('root_ca_certificate = "pki/ca.pem"', "root_ca_certificate = 1"),
     r"'tls.root_ca_certificate' must be a file name; got 1"),
    (("mutual = true", 'mutual = "yes"'), r"'tls.mutual' must be true or false; got 'yes'"),
    (("mutual = true", "mutal = true"), r"unknown deployment key 'tls.mutal' \(known: root_ca_certificate, mutual"),
    (("[tls.hosts.b]", "[tls.hosts.c]"), r"'tls.hosts.c': no host 'c' in 'hosts' \(hosts: a, b\)"),
    (('private_key = "pki/b.key"', 'key = "pki/b.key"'), r"unknown deployment key 'tls.hosts.b.key'"),
    (('certificate = "pki/b.pem"\n', ""), r"missing deployment key 'tls.hosts.b.certificate'"),
    (('private_key = "pki/b.key"', 'private_key = ""'), r"'tls.hosts.b.private_key' must be a file name"),
])
def test_a_bad_tls_section_is_one_line_naming_the_key(change: tuple[str, str], message: str) -> None:
    text = TLS_GOOD.replace(*change, 1)
    assert text != TLS_GOOD
    with pytest.raises(DeploymentError, match=message) as caught:
        parse_deployment(text, "deploy")
    assert "\n" not in str(caught.value)
    with pytest.raises(DeploymentError, match=r"missing deployment key 'tls.hosts.b' \(host b's certificate"):
        parse_deployment(TLS_GOOD[:TLS_GOOD.index("\n[tls.hosts.b]")], "deploy")
    with pytest.raises(DeploymentError, match=r"'tls.hosts' must be a table of one table per host"):
        parse_deployment(TLS_GOOD[:TLS_GOOD.index("\n[tls.hosts.a]")], "deploy")


@needs_openssl
def test_each_hosts_tls_files_are_checked_on_that_host_naming_the_key(tmp_path: Path) -> None:
    pki = tmp_path / "pki"
    ca = _make_ca(pki, "ca")
    _make_host_certificate(pki, ca, "b", "10.0.0.2")
    deployment = parse_deployment(TLS_GOOD, "deploy", tmp_path)
    deployment.check_tls_files("b")  # b's files are all there
    with pytest.raises(DeploymentError, match=r"^deployment key 'tls.hosts.a.certificate': cannot read .*a.pem"):
        deployment.check_tls_files("a")  # a's are on host a only
    (pki / "b.key").chmod(0o644)
    with pytest.raises(DeploymentError, match=r"'tls.hosts.b.private_key': .*b.key is open to others \(mode "
                                              r"0644\); make it readable by its owner only \(chmod 600\)"):
        deployment.check_tls_files("b")
    (pki / "b.key").chmod(0o600)
    (pki / "b.pem").write_text("not a certificate\n")
    with pytest.raises(DeploymentError, match=r"'tls.hosts.b.certificate': .*b.pem holds no PEM certificate"):
        deployment.check_tls_files("b")


def _crosses(tls_a: TlsFiles, tls_b: TlsFiles, wait_s: float) -> bool:
    """Whether a put on router a's loopback reaches a subscriber on router b's within ``wait_s``, b's router
    connecting to a's over TLS on loopback, each with its files."""
    port = free_loopback_port()
    got: list[bytes] = []
    with ZenohRouter(listen_also=[f"tls/127.0.0.1:{port}"], link_tls=tls_a) as a, \
            ZenohRouter(connect=[f"tls/127.0.0.1:{port}"], link_tls=tls_b) as b, \
            open_client(a.port) as sender, open_client(b.port) as receiver:
        subscriber = receiver.declare_subscriber("formation/v1/test/tls", lambda sample: got.append(
            sample.payload.to_bytes()))
        deadline = time.monotonic() + wait_s
        while not got and time.monotonic() < deadline:
            sender.put("formation/v1/test/tls", b"over the TLS link")  # until b's router has linked
            time.sleep(0.1)
        subscriber.undeclare()
    return got[:1] == [b"over the TLS link"]


@needs_openssl
def test_routers_linked_over_tls_on_loopback_exchange_and_a_refused_link_is_told_why(tmp_path: Path) -> None:
    ca, other = _make_ca(tmp_path, "ca"), _make_ca(tmp_path / "other", "other-ca")
    files = {name: _make_host_certificate(tmp_path, ca, name, "127.0.0.1") for name in ("a", "b")}
    stranger = _make_host_certificate(tmp_path / "other", other, "b", "127.0.0.1")
    tls = {name: TlsFiles(ca, *files[name], mutual=True) for name in files}
    assert _crosses(tls["a"], tls["b"], 10.0)  # the control: the CA signed both
    port = free_loopback_port()
    a_spec = HostSpec("a", "127.0.0.1", (0,), port, protocol="tls")
    refused = {  # b's files that do not fit a's, and what b's agent is told before its router links
        "a certificate of another CA, mutual": (TlsFiles(ca, *stranger, mutual=True),
                                                "refused the TLS link and our certificate .*other/b.pem: "),
        "another CA's root, not mutual": (TlsFiles(other, *stranger),
                                          "its certificate does not verify against .*other-ca.pem for the address "
                                          "127.0.0.1: "),
    }
    with ZenohRouter(listen_also=[f"tls/127.0.0.1:{port}"], link_tls=tls["a"]):
        check_tls_link(a_spec, tls["b"], time.monotonic() + 5)  # accepted
        for what, (theirs, message) in refused.items():
            with pytest.raises(FleetError, match=f"^host a \\(tls/127.0.0.1:{port}\\):? {message}") as caught:
                check_tls_link(a_spec, theirs, time.monotonic() + 5)
                pytest.fail(what)
            assert "\n" not in str(caught.value)
    for what, (theirs, _) in refused.items():  # and zenoh refuses the same links itself
        mutual = theirs.mutual
        assert not _crosses(TlsFiles(ca, *files["a"], mutual=mutual), theirs, 3.0), what
    with pytest.raises(ValueError, match="needs the root CA certificate"):
        ZenohRouter(link_tls=TlsFiles(None, *files["a"])).open()


def _pki_for(hosts: Namespaces, directory: Path, ca_name: str = "ca") -> Path:
    """``directory/pki``: a CA (``ca.pem`` whatever ``ca_name`` it is made with) and hosts a's and b's
    certificates for their namespaces' addresses."""
    pki = directory / "pki"
    ca = _make_ca(pki, ca_name)
    if ca.name != "ca.pem":
        ca = ca.rename(pki / "ca.pem")
        ca.with_name(f"{ca_name}.key").rename(pki / "ca.key")
    for name, address in zip("ab", hosts.addresses, strict=True):
        _make_host_certificate(pki, ca, name, address)
    return pki


@needs_netns
@needs_openssl
def test_a_fleet_over_mutual_tls_between_its_routers_gives_the_in_process_truth_bit_for_bit(
        two_hosts: Namespaces, tmp_path: Path) -> None:
    _pki_for(two_hosts, tmp_path)
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), 1.0)
    deployment.write_text(deployment.read_text() + _tls_section(mutual=True))
    counts = tmp_path / "sniffed.json"
    sniffer = _sniff(two_hosts, counts)
    codes, logs = _run_both(two_hosts, deployment, tmp_path)
    assert codes == {"a": 0, "b": 0}, logs
    for name in "ab":
        assert "hosts a, b linked over mutual TLS" in logs[name], logs[name]
    _, fleet = read_truth_csv(tmp_path / "a" / "truth.csv")
    reference = run_inprocess(load_scenario().with_overrides(duration_s=1.0), progress=False)
    assert np.array_equal(fleet, reference.truth)  # bit for bit, as over TCP
    # what crossed the veth: TLS records, and no key expression in the clear (the same count over TCP, run
    # by hand: 86 key expressions in 1 s, no TLS record; zenoh sends a key once, then its number)
    sniffer.terminate()
    assert sniffer.wait(timeout=30) == 0
    seen = json.loads(counts.read_text())
    assert seen["frames"] > 200 and seen["tls_records"] > 100, seen  # 576 and 405 seen here
    assert seen["plaintext_keys"] == 0, seen
    assert not two_hosts.pids_inside()


_SNIFFER = """
import json, signal, socket, sys
veth, out = sys.argv[1], sys.argv[2]
counts = {"frames": 0, "bytes": 0, "tls_records": 0, "plaintext_keys": 0}
def stop(*_):
    open(out, "w").write(json.dumps(counts))
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(3))  # ETH_P_ALL, this veth only
sock.bind((veth, 0))
print("sniffing", flush=True)
while True:
    frame = sock.recv(65536)
    counts["frames"] += 1
    counts["bytes"] += len(frame)
    counts["tls_records"] += frame.count(bytes([0x17, 0x03, 0x03]))  # TLS application data records
    counts["plaintext_keys"] += frame.count(b"formation/v1")
"""


def _sniff(hosts: Namespaces, out: Path) -> subprocess.Popen[bytes]:
    """A packet counter on host a's veth end, in its namespace (stopped by SIGTERM, or with the namespaces)."""
    script = out.with_suffix(".py")
    script.write_text(_SNIFFER)
    log = out.with_suffix(".log")
    sniffer = hosts.start(hosts.names[0], [str(script), hosts.veths[0], str(out)], log)
    deadline = time.monotonic() + 20
    while "sniffing" not in log.read_text():
        assert sniffer.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)
    return sniffer


@needs_netns
@needs_openssl
@pytest.mark.parametrize("case", ["a certificate of another CA, mutual", "another CA's root, not mutual"])
def test_a_host_whose_certificate_does_not_fit_is_refused_and_its_agent_says_why(
        two_hosts: Namespaces, tmp_path: Path, case: str) -> None:
    """Each host has its own copy of the deployment and its own pki/ beside it, as on real machines; b's
    certificate (and, in the second case, the CA it trusts) are another CA's."""
    mutual = case.endswith(", mutual")
    for host in "ab":
        (tmp_path / host).mkdir()
        _deployment(tmp_path / host, two_hosts, ([0, 1, 2], [3, 4]), 1.0)
    _pki_for(two_hosts, tmp_path / "a")
    good_ca = tmp_path / "a" / "pki" / "ca.pem"
    _pki_for(two_hosts, tmp_path / "b", "other-ca")
    if mutual:
        shutil.copy(good_ca, tmp_path / "b" / "pki" / "ca.pem")  # b trusts the right CA; its certificate is not its
    for host in "ab":
        deployment = tmp_path / host / "deployment.toml"
        deployment.write_text(deployment.read_text() + _tls_section(mutual=mutual))
    a = _start(two_hosts, "a", tmp_path / "a" / "deployment.toml", tmp_path / "a")
    b = _start(two_hosts, "b", tmp_path / "b" / "deployment.toml", tmp_path / "b")
    code_b = b.wait(timeout=120)
    log_b = (tmp_path / "b" / "b.log").read_text(errors="replace")
    address_a = two_hosts.addresses[0]
    expected = (f" refused the TLS link and our certificate {tmp_path / 'b' / 'pki' / 'b.pem'}: TLSV1_ALERT_UNKNOWN_CA"
                if mutual else
                f": its certificate does not verify against {tmp_path / 'b' / 'pki' / 'ca.pem'} for the address "
                f"{address_a}: unable to get local issuer certificate")
    assert code_b == 3, log_b
    assert f"formation-sil host b: host a (tls/{address_a}:7447){expected}" in log_b, log_b
    assert not two_hosts.pids(two_hosts.names[1])  # nothing of b's left: it started nothing
    assert not (tmp_path / "b" / "b" / "truth.csv").exists()
    # a never heard of b (its router refused the link, or b never made one): it waits for b, and is stopped
    assert a.poll() is None
    a.terminate()
    assert a.wait(timeout=30) == 128 + 15
    assert "linked" not in (tmp_path / "a" / "a.log").read_text(errors="replace")
    assert not two_hosts.pids_inside()


# --------------------------------------------------------------------------- the fleet's progress, a partial fleet

def _part(truth: np.ndarray, robots: tuple[int, ...]) -> np.ndarray:
    return truth[:, [0, *(1 + 9 * k + c for k in robots for c in range(9))]]


def test_after_a_host_left_the_coordinator_writes_what_the_others_ran_flagged_partial(tmp_path: Path) -> None:
    """From host directories as the coordinator collects them (here of an in-process run, split)."""
    scenario = load_scenario().with_overrides(duration_s=0.5)
    reference = run_inprocess(scenario, progress=False)
    text = (TLS_GOOD[:TLS_GOOD.index("\n[tls]")] + '\n[[hosts]]\nname = "c"\naddress = "10.0.0.3"\nrobots = [4]\n'
            ).replace("robots = [3, 4]", "robots = [3]")
    deployment = parse_deployment(f"duration_s = 0.5\n{text}")
    for host in ("a", "c"):  # b left: its part never came
        robots = deployment.host(host).robots
        (tmp_path / "hosts" / host).mkdir(parents=True)
        write_truth_csv(tmp_path / "hosts" / host / "truth.csv", _part_columns(robots), _part(reference.truth, robots))
    record = write_fleet_directory(deployment, scenario, tmp_path, "lockstep", hosts=["a", "c"])
    columns, truth = read_truth_csv(tmp_path / "truth.csv", robots=(0, 1, 2, 4))
    assert columns == _part_columns((0, 1, 2, 4))
    assert np.array_equal(truth, _part(reference.truth, (0, 1, 2, 4)))
    summary = write_partial_summary(record, deployment, tmp_path, ["a", "c"], "host(s) b (tcp/10.0.0.2:7447) left")
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert summary["ended"] == "failed: host(s) b (tcp/10.0.0.2:7447) left" and summary["all_pass"] is False
    assert summary["partial"]["hosts"] == ["a", "c"] and summary["partial"]["robots"] == [0, 1, 2, 4]
    assert summary["partial"]["missing_hosts"] == {"b": {"endpoint": "tcp/10.0.0.2:7447", "robots": [3]}}
    conn, coll = summary["objectives"]["i_connectivity"], summary["objectives"]["ii_collision"]
    assert conn["pass"] is True and coll["pass"] is True
    # the same figures as the whole fleet's evaluation over the pairs of these robots
    whole = {(e["i"], e["j"]): e for e in evaluate(scenario, reference.truth)["edges"]}
    ours = [e for pair, e in whole.items() if 3 not in pair]
    assert conn["pairs"] + coll["pairs"] == len(ours) == 6
    assert coll["min_distance_m"] == pytest.approx(min(e["min_distance_m"] for e in ours if e["kind"] == "collision"))
    assert summary["objectives"]["iii_formation"]["evaluated"] is False
    report = (tmp_path / "report.md").read_text()
    assert "**The run failed (host(s) b (tcp/10.0.0.2:7447) left).**" in report
    assert "missing host b (tcp/10.0.0.2:7447, robots 3)" in report


def _part_columns(robots: tuple[int, ...]) -> list[str]:
    columns = truth_columns(load_scenario().robot_count)
    return [columns[0], *(columns[1 + 9 * k + c] for k in robots for c in range(9))]


@needs_netns
def test_a_killed_host_leaves_a_partial_fleet_directory_and_the_coordinator_showed_the_fleets_progress(
        two_hosts: Namespaces, tmp_path: Path) -> None:
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), 2.0)
    b = _start(two_hosts, "b", deployment, tmp_path)
    a = _start(two_hosts, "a", deployment, tmp_path, quiet=False)
    multihost._wait_for(lambda: multihost._plant_past(tmp_path / "b", 0.2), 120, "host b's plant past 0.2 s")
    b.send_signal(signal.SIGKILL)
    assert b.wait(timeout=30) == -signal.SIGKILL
    code = a.wait(timeout=120)
    log = (tmp_path / "a.log").read_text(errors="replace")
    assert code == 3, log
    assert f"partial run directory (hosts a): {tmp_path / 'a'}" in log
    fleet = tmp_path / "a"
    summary = json.loads((fleet / "summary.json").read_text())
    assert summary["partial"]["hosts"] == ["a"] and list(summary["partial"]["missing_hosts"]) == ["b"]
    assert summary["ended"].startswith("failed: host(s) b (tcp/")
    columns, truth = read_truth_csv(fleet / "truth.csv", robots=(0, 1, 2))
    _, own = read_truth_csv(fleet / "hosts" / "a" / "truth.csv", robots=(0, 1, 2))
    assert np.array_equal(truth, own) and len(truth) == 1000  # a ran its robots to the end
    assert summary["objectives"]["i_connectivity"]["pass"] and summary["objectives"]["ii_collision"]["pass"]
    # the coordinator's progress line is the fleet's: every host's simulated time (b's, from b's agent over
    # the link, frozen once it left), the bar at the slowest host still running
    lines = [line for line in log.replace("\r", "\n").splitlines() if "wedge-circle [fleet]" in line]
    assert lines, log
    assert re.search(r"100\.0%  2\.0/2\.0 s simulated .*  a 2\.0, b 0\.[2-9] left$", lines[-1]), lines
    assert not two_hosts.pids_inside()


@needs_netns
@pytest.mark.skipif(_fifo_refused() is not None, reason=f"SCHED_FIFO not permitted here: {_fifo_refused()}")
def test_each_host_raises_its_own_firmware_under_test(two_hosts: Namespaces, tmp_path: Path) -> None:
    """``formation-sil host --rt-policy fifo --rt-focus K``: robot K, one of that host's, runs above the
    host's other firmware, as ``formation-sil run --rt-focus`` has it on one machine."""
    deployment = _deployment(tmp_path, two_hosts, ([0, 1, 2], [3, 4]), 1.5)
    realtime = ("--mode", "realtime", "--rt-policy", "fifo")
    b = _start(two_hosts, "b", deployment, tmp_path, *realtime, "--rt-focus", "3")
    a = _start(two_hosts, "a", deployment, tmp_path, *realtime, "--rt-focus", "0")
    codes = {name: agent.wait(timeout=300) for name, agent in (("a", a), ("b", b))}
    assert codes == {"a": 0, "b": 0}, {h: (tmp_path / f"{h}.log").read_text(errors="replace") for h in "ab"}
    assert not two_hosts.pids_inside()
    for host, robots, focus in (("a", (0, 1, 2), 0), ("b", (3, 4), 3)):
        scheduling = json.loads((tmp_path / "a" / "hosts" / host / "timing" / "scheduling.json").read_text())
        assert scheduling["policy"] == "fifo" and scheduling["focus"] == focus
        for k in robots:
            seen = scheduling["observed"][f"robot{k}"]
            expected = FIFO_PRIORITIES["focus"] if k == focus else FIFO_PRIORITIES["firmware"]
            assert (seen["policy"], seen["priority"]) == ("SCHED_FIFO", expected), (host, k, seen)


def test_a_hosts_firmware_under_test_must_be_one_of_its_robots_in_real_time_fifo(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    """``formation-sil host --rt-focus K``: refused with one line and exit 2 before anything starts
    (no run directory) where K is another host's robot or the run is not real time under fifo."""
    from hil.cli import main

    deployment = tmp_path / "deployment.toml"
    deployment.write_text('duration_s = 1.0\nport = 7447\n\n[[hosts]]\nname = "a"\naddress = "127.0.0.1"\n'
                          'robots = [0, 1, 2]\ncoordinator = true\n\n[[hosts]]\nname = "b"\n'
                          'address = "127.0.0.2"\nrobots = [3, 4]\n')
    cases = [("realtime fifo 3", "not a robot of this run (robots 0, 1, 2)"),  # robot 3 is host b's
             ("lockstep fifo 1", "needs --mode realtime and --rt-policy fifo"),
             ("realtime fifo-rig 1", "needs --mode realtime and --rt-policy fifo")]
    for case, reason in cases:
        mode, policy, focus = case.split()
        out = tmp_path / "out"
        options = ["--mode", mode, "--rt-policy", policy, "--rt-focus", focus]
        code = main(["host", "--deployment", str(deployment), "--name", "a", "--out", str(out), *options])
        err = capsys.readouterr().err.strip()
        assert code == 2 and reason in err and len(err.splitlines()) == 1, (options, err)
        assert not out.exists()
