"""Authentication, access control and TLS of the rig's Zenoh router, against the real library.

A setting zenoh ignored would pass a test of the happy path alone, so:
every refusal has its control (the same session with the right
credential opens; the same forgery is delivered by a router without
security); every element of the access-control policy is removed in turn
and exactly the capability it grants must break; and the rig runs bit
for bit as without an intruder that forges a robot's states with another
robot's credentials, while without security the same intruder changes
the run.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import queue
import shutil
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from firmware_py.neighbour_link import NeighbourLink, PresenceWatcher, wait_ready
from hil.launcher import RigPorts, run_rig
from hil.rundir import read_truth_csv
from protocols.neighbour import (
    NeighbourState,
    liveliness_key,
    liveliness_key_all,
    ready_key,
    ready_key_all,
    robot_id_from_key,
    state_key,
    state_key_all,
)
from runtime.scenario import load_scenario
from runtime.zenoh_setup import (
    DICTIONARY_FILE_NAME,
    Credential,
    CredentialError,
    RigCredentials,
    RouterSecurity,
    TlsFiles,
    ZenohRouter,
    load_credential,
    open_client,
    rig_access_control,
    router_config,
    write_credentials,
)

pytestmark = pytest.mark.timeout(120)
REPO = Path(__file__).resolve().parents[1]
WAIT_S = 10.0  # for what must happen
REFUSED_S = 1.0  # for what must not: how long a capability that the policy denies is given
STREAM = 5  # states a robot must hear of another to count as an exchange


# --------------------------------------------------------------------------- helpers


def _wait_until(done: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@contextlib.contextmanager
def _secured_router(tmp_path: Path, robot_count: int,
                    access_control: dict[str, Any] | None = None) -> Iterator[tuple[ZenohRouter, RigCredentials]]:
    """A router as the launcher makes it (or with ``access_control`` instead of the rig's policy)."""
    credentials = RigCredentials.generate(robot_count)
    files = write_credentials(credentials, tmp_path / f"secrets-{time.monotonic_ns()}")
    acl = credentials.access_control() if access_control is None else access_control
    with ZenohRouter(security=RouterSecurity(files.dictionary_file, acl)) as router:
        yield router, credentials


class _Sessions:
    """Client sessions of one router, as principals (or anonymous on an unsecured router); all closed at exit."""

    def __init__(self, router: ZenohRouter, credentials: RigCredentials | None, stack: contextlib.ExitStack,
                 tls: TlsFiles | None = None) -> None:
        self.router, self.credentials, self.stack, self.tls = router, credentials, stack, tls
        self.held: list[object] = []  # subscribers and tokens: a dropped one is undeclared

    def __call__(self, principal: str) -> zenoh.Session:
        credential = None if self.credentials is None else self.credentials.credential(principal)
        return self.stack.enter_context(open_client(self.router.port, credential=credential, tls=self.tls))

    def subscribe(self, session: zenoh.Session, key_expr: str) -> queue.SimpleQueue[zenoh.Sample]:
        samples: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        self.held.append(session.declare_subscriber(key_expr, (samples.put, samples)))  # hand-off only
        return samples

    def token(self, session: zenoh.Session, key_expr: str) -> None:
        self.held.append(session.liveliness().declare_token(key_expr))


@pytest.fixture
def sessions(tmp_path: Path) -> Iterator[Callable[[bool], _Sessions]]:
    """``sessions(secured)``: sessions of a fresh five-robot router, with (the rig's) or without security."""
    with contextlib.ExitStack() as stack:
        def make(secured: bool) -> _Sessions:
            if secured:
                router, credentials = stack.enter_context(_secured_router(tmp_path, 5))
                return _Sessions(router, credentials, stack)
            return _Sessions(stack.enter_context(ZenohRouter()), None, stack)
        yield make


def _drain(samples: queue.SimpleQueue[zenoh.Sample], into: list[zenoh.Sample]) -> list[zenoh.Sample]:
    with contextlib.suppress(queue.Empty):
        while True:
            into.append(samples.get_nowait())
    return into


def _state(robot_id: int, tick: int) -> NeighbourState:
    return NeighbourState(robot_id, tick, tick * 2_000_000, 1.0, 2.0, 0.1, 1.1, 2.0, 0.3, 0.0, 0.0, 0.0, 0.0)


# --------------------------------------------------------------------------- credentials


def test_credentials_are_random_per_run_and_written_private(tmp_path: Path) -> None:
    credentials = RigCredentials.generate(3)
    assert credentials.principals == ("plant", "robot0", "robot1", "robot2")
    passwords = [c.password for c in credentials.by_principal.values()]
    assert len(set(passwords)) == 4 and all(len(p) >= 40 for p in passwords)  # 256 bits, urlsafe
    assert not set(passwords) & {c.password for c in RigCredentials.generate(3).by_principal.values()}
    assert credentials.credential("robot1").password not in repr(credentials)
    files = write_credentials(credentials, tmp_path / "secrets")
    assert stat.S_IMODE(files.directory.stat().st_mode) == 0o700
    assert sorted(p.name for p in files.directory.iterdir()) == sorted(
        [DICTIONARY_FILE_NAME, "plant.json", "robot0.json", "robot1.json", "robot2.json"])
    for path in files.directory.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert files.dictionary_file.read_text().splitlines() == [f"{c.user}:{c.password}"
                                                              for c in credentials.by_principal.values()]
    for principal, path in files.by_principal.items():
        assert load_credential(path) == credentials.credential(principal)
    with pytest.raises(CredentialError, match="exists already"):  # never into an earlier run's files
        write_credentials(RigCredentials.generate(3), files.directory)
    os.chmod(files.by_principal["robot1"], 0o644)
    with pytest.raises(CredentialError, match="0644"):
        load_credential(files.by_principal["robot1"])
    with pytest.raises(CredentialError, match="cannot read"):
        load_credential(tmp_path / "missing.json")
    with pytest.raises(CredentialError):
        Credential("robot1", "pass:word")  # would not survive zenoh's user:password dictionary


def _without_nulls(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_nulls(v) for k, v in value.items() if v is not None}
    return [_without_nulls(v) for v in value] if isinstance(value, list) else value


def test_the_router_config_holds_authentication_and_access_control(tmp_path: Path) -> None:
    """zenoh's own config holds both sections as given, and checks their schema: a misspelt key,
    field or message type is an error, never silently ignored."""
    acl = rig_access_control(2)
    config = router_config(7447, security=RouterSecurity(tmp_path / "users.txt", acl))
    assert _without_nulls(json.loads(config.get_json("access_control"))) == acl  # zenoh adds its unset fields
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == str(tmp_path / "users.txt")
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(zenoh.ZError, match="unknown key"):
        config.insert_json5("access_control/default_permision", '"allow"')
    misspelt = copy.deepcopy(acl)
    misspelt["rules"][0]["flow"] = misspelt["rules"][0].pop("flows")
    with pytest.raises(zenoh.ZError, match="unknown field `flow`"):
        config.insert_json5("access_control", json.dumps(misspelt))
    misspelt = copy.deepcopy(acl)
    misspelt["rules"][0]["messages"] = ["puts"]
    with pytest.raises(zenoh.ZError, match="unknown variant `puts`"):
        config.insert_json5("access_control", json.dumps(misspelt))


# --------------------------------------------------------------------------- authentication


def test_a_session_without_the_right_credentials_is_refused(tmp_path: Path) -> None:
    with _secured_router(tmp_path, 3) as (router, credentials):
        robot1 = credentials.credential("robot1")
        refused = {
            "no credentials": None,
            "wrong password": Credential("robot1", credentials.credential("robot2").password),
            "unknown user": Credential("intruder", robot1.password),
            "another run's": RigCredentials.generate(3).credential("robot1"),
        }
        for what, credential in refused.items():
            with pytest.raises(zenoh.ZError):
                open_client(router.port, credential=credential).close()
                pytest.fail(f"a session with {what} credentials was opened")
        with open_client(router.port, credential=robot1) as session:  # the control
            assert not session.is_closed()


# --------------------------------------------------------------------------- access control


@pytest.mark.parametrize("secured", [True, False], ids=["secured", "control-without-security"])
def test_a_robot_publishes_only_its_own_state(sessions: Callable[[bool], _Sessions], secured: bool) -> None:
    """Robot 1's forged state of robot 2 (and its delete of its own) never reach robot 0, its own
    state does. One session's messages keep their order through the router, so once robot 1's own
    state has arrived, anything it sent before that was refused, not late."""
    s = sessions(secured)
    received = s.subscribe(s("robot0"), state_key_all())
    attacker = s("robot1")
    got: list[zenoh.Sample] = []
    own = state_key(1, (0, 0))

    def sentinel_arrived() -> bool:
        return any(str(x.key_expr) == own and x.kind == zenoh.SampleKind.PUT for x in _drain(received, got))

    def attack() -> bool:  # subscriptions reach the router asynchronously: repeat until robot 1's own arrives
        attacker.put(state_key(2, (0, 0)), b"forged")
        attacker.put(state_key(2, (-3, 7)), b"forged")
        attacker.delete(own)
        attacker.put(own, b"own")
        return sentinel_arrived()

    assert _wait_until(attack, WAIT_S)
    forged = sorted({str(x.key_expr) for x in got if robot_id_from_key(str(x.key_expr)) == 2})
    deletes = [x for x in got if x.kind == zenoh.SampleKind.DELETE]
    if secured:
        assert forged == [] and deletes == []
    else:  # the same forgery gets through a router without access control
        assert forged == [state_key(2, (-3, 7)), state_key(2, (0, 0))] and deletes


@pytest.mark.parametrize("secured", [True, False], ids=["secured", "control-without-security"])
def test_a_robot_declares_only_its_own_liveliness_tokens(sessions: Callable[[bool], _Sessions],
                                                         secured: bool) -> None:
    """Robot 1 declares robot 2's alive and ready tokens, then its own: robot 0 and the plant see its own only."""
    s = sessions(secured)
    alive_watcher = PresenceWatcher(s("robot0"), liveliness_key_all())
    ready_watcher = PresenceWatcher(s("plant"), ready_key_all())
    attacker = s("robot1")
    for key in (liveliness_key(2), ready_key(2), liveliness_key(1), ready_key(1)):  # forged first
        s.token(attacker, key)
    assert alive_watcher.wait_until_alive({1}, WAIT_S) == ({1} if secured else {1, 2})
    assert ready_watcher.wait_until_alive({1}, WAIT_S) == ({1} if secured else {1, 2})


@pytest.mark.parametrize("secured", [True, False], ids=["secured", "control-without-security"])
def test_the_plant_publishes_nothing(sessions: Callable[[bool], _Sessions], secured: bool) -> None:
    """The plant has no key of its own: its forged robot state and tokens reach nobody. (No message of
    the plant's session can follow them to a robot, so this one waits a bounded time after
    robot 1's state, sent later from another session, arrived.)"""
    s = sessions(secured)
    robot0 = s("robot0")
    received = s.subscribe(robot0, state_key_all())
    alive_watcher = PresenceWatcher(robot0, liveliness_key_all())
    plant, robot1 = s("plant"), s("robot1")
    got: list[zenoh.Sample] = []

    def robot1_heard() -> bool:
        plant.put(state_key(3, (0, 0)), b"forged by the plant")
        robot1.put(state_key(1, (0, 0)), b"own")
        return any(robot_id_from_key(str(x.key_expr)) == 1 for x in _drain(received, got))

    s.token(plant, liveliness_key(3))
    assert _wait_until(robot1_heard, WAIT_S)
    s.token(robot1, liveliness_key(1))
    alive_watcher.wait_until_alive({1}, WAIT_S)
    time.sleep(REFUSED_S)  # the bounded wait for what must not arrive
    robots_heard = {robot_id_from_key(str(x.key_expr)) for x in _drain(received, got)}
    assert (robots_heard, alive_watcher.alive()) == (({1}, {1}) if secured else ({1, 3}, {1, 3}))


# ----- every element of the policy is needed, and grants what it is meant to

def _policy_variants(acl: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Variant id -> the policy with one element removed: one message type, flow or key expression
    of one rule (the whole rule, and its mentions in the policies, when it was the last)."""
    variants: dict[str, dict[str, Any]] = {}
    for index, rule in enumerate(acl["rules"]):
        for field in ("messages", "flows", "key_exprs"):
            for value in rule[field]:
                variant = copy.deepcopy(acl)
                target = variant["rules"][index]
                target[field].remove(value)
                if not target[field]:
                    del variant["rules"][index]
                    for policy in variant["policies"]:
                        policy["rules"] = [r for r in policy["rules"] if r != rule["id"]]
                    variants[f"without {rule['id']}"] = variant
                else:
                    variants[f"without {rule['id']} {field} {value}"] = variant
    return variants


ACL = rig_access_control(2)
VARIANTS = _policy_variants(ACL)
# what the rig can no longer do without each element (every rule here is one message, one flow)
BREAKS: dict[str, set[str]] = {
    "without robots-declare-state-subscribers": {"states"},
    "without robots-hear-of-state-subscribers": {"states"},
    "without robots-receive-states": {"states"},
    "without robots-watch-alive": {"alive", "ready"},  # ready waits until every robot is seen alive
    "without robots-receive-alive": {"alive", "ready"},
    "without plant-watch-ready": {"ready"},
    "without plant-receive-ready": {"ready"},
    **{f"without robot{k}-publish-state": {"states"} for k in (0, 1)},
    **{f"without robot{k}-declare-presence": {"alive", "ready"} for k in (0, 1)},
    **{f"without robot{k}-declare-presence key_exprs {liveliness_key(k)}": {"alive", "ready"} for k in (0, 1)},
    **{f"without robot{k}-declare-presence key_exprs {ready_key(k)}": {"ready"} for k in (0, 1)},
}


def test_the_variants_cover_every_element_of_the_policy() -> None:
    assert sorted(VARIANTS) == sorted(BREAKS)
    assert len(VARIANTS) == sum(1 + (len(r["key_exprs"]) if len(r["key_exprs"]) > 1 else 0) for r in ACL["rules"])
    assert all(len(r["messages"]) == len(r["flows"]) == 1 for r in ACL["rules"])


def _capabilities(sessions: _Sessions, expected_to_fail: set[str]) -> dict[str, bool]:
    """What the rig needs of Zenoh, through the firmware's own link code, for two robots and the plant:
    ``alive`` (each robot sees the other's token, declared before it looked), ``ready`` (both pass
    the start-up barrier and the plant sees them), ``states`` (each robot hears a stream of the
    other's states).

    A stream, not one state: a new publisher sends its first put to the router before it has
    heard which subscribers match (zenoh's writer-side filtering), so that one gets through even
    when the router never tells the client of a subscriber; the ones after it do not.
    """
    def timeout(capability: str) -> float:
        return REFUSED_S if capability in expected_to_fail else WAIT_S

    plant = sessions("plant")
    robots = [sessions(f"robot{k}") for k in (0, 1)]
    links = [sessions.stack.enter_context(NeighbourLink(robots[k], k, reliable=True)) for k in (0, 1)]
    alive = []
    for k, session in enumerate(robots):
        with PresenceWatcher(session) as watcher:
            try:
                alive.append(1 - k in watcher.wait_until_alive({1 - k}, timeout("alive")))
            except TimeoutError:
                alive.append(False)
    found = {"alive": all(alive), "ready": False}
    if found["alive"]:  # announce_ready waits for every robot's alive token
        try:
            for link in links:
                link.announce_ready((0, 1), WAIT_S)
            found["ready"] = wait_ready(plant, (0, 1), timeout("ready")) >= {0, 1}
        except TimeoutError:
            pass
    heard: list[set[tuple[int, int]]] = [set(), set()]  # (robot, tick) of the states each robot received
    tick = 0

    def exchange() -> bool:
        nonlocal tick
        tick += 1
        for k, link in enumerate(links):
            link.publish(_state(k, tick))
            heard[k] |= {(state.robot_id, state.tick) for state in link.poll()}
        return all(len(h) >= STREAM and {j for j, _ in h} == {1 - k} for k, h in enumerate(heard))

    found["states"] = _wait_until(exchange, timeout("states"))
    return found


@pytest.mark.parametrize("variant", ["the rig's policy", *VARIANTS])
def test_every_element_of_the_policy_grants_exactly_its_capability(tmp_path: Path, variant: str) -> None:
    acl = ACL if variant == "the rig's policy" else VARIANTS[variant]
    breaks = BREAKS.get(variant, set())
    with _secured_router(tmp_path, 2, access_control=acl) as (router, credentials), \
            contextlib.ExitStack() as stack:
        found = _capabilities(_Sessions(router, credentials, stack), breaks)
    assert found == {c: c not in breaks for c in ("alive", "ready", "states")}


# --------------------------------------------------------------------------- the rig, attacked

INTRUDER = r"""
import dataclasses, select, sys
from pathlib import Path
from firmware_py.firmware import FirmwareCore
from runtime.fleet import firmware_config
from runtime.scenario import load_scenario
from runtime.zenoh_setup import load_credential, open_client
from protocols.neighbour import cell_of, cells_around, liveliness_key, pack_state, ready_key, state_key

port, credentials, scenario_path, tokens = int(sys.argv[1]), sys.argv[2], Path(sys.argv[3]), sys.argv[4] == "tokens"
scenario = load_scenario(scenario_path)
start = FirmwareCore(firmware_config(scenario, 2)).initial_state()  # robot 2's true start state
forged = dataclasses.replace(start, x_m=start.x_m + 0.25, hx_m=start.hx_m + 0.25)  # 0.25 m off
# Robot 2 standing there at every exchange tick of the run, not only at the start: whether the
# first forgery beats robot 2's own start state is a race with the rig's start-up, but each later
# one is out long before robot 2 reaches its tick (a robot keeps the first state of each stamp).
every = scenario.exchange_every
payloads = [pack_state(dataclasses.replace(forged, tick=t, stamp_ns=t * scenario.period_ns))
            for t in range(0, scenario.ticks + 1, every)]
cell = cell_of(forged.hx_m, forged.hy_m, scenario.bounds.l_max_m)
keys = [state_key(2, c) for c in cells_around(cell, 1)]  # its cell and the eight around
credential = None if credentials == "-" else load_credential(Path(credentials))
puts = 0
with open_client(port, credential=credential) as session:
    held = [session.liveliness().declare_token(k) for k in (liveliness_key(2), ready_key(2))] if tokens else []
    print("connected", flush=True)
    while not select.select([sys.stdin], [], [], 0.005)[0]:  # every 5 ms, until the test closes stdin
        for key in keys:
            for payload in payloads:
                session.put(key, payload)
                puts += 1
print("puts", puts, flush=True)
"""


def _run_attacked(out: Path, secured: bool, started: list[subprocess.Popen[str]]) -> tuple[np.ndarray, int]:
    """A 0.5 s lockstep run of the default scenario with the intruder publishing forged states of
    robot 2 (standing 0.25 m off its start, stamped for every exchange tick of the run; a robot keeps
    the first state of each stamp it gets) every 5 ms from before the start: as robot 1 (its
    credentials) on the secured router, anonymously on the unsecured one. Returns the run's
    truth.csv and how many puts the intruder made."""
    scenario = load_scenario().with_overrides(duration_s=0.5)
    ports_seen: list[RigPorts] = []

    def start_intruder(ports: RigPorts) -> None:
        ports_seen.append(ports)
        credentials = "-" if ports.zenoh_credentials is None else str(ports.zenoh_credentials["robot1"])
        proc = subprocess.Popen(
            [sys.executable, "-c", INTRUDER, str(ports.router_port), credentials, str(out / "scenario.toml"),
             "tokens" if secured else "states"],  # forged tokens would hold the unsecured start: states only
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=REPO)
        started.append(proc)
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "connected"  # publishing before the run starts

    outcome = run_rig(scenario, "lockstep", out, progress=False, on_started=start_intruder,
                      zenoh_security=secured)
    intruder = started[-1]
    stdout, _ = intruder.communicate(input="", timeout=30)
    assert intruder.returncode == 0, stdout
    assert outcome.failure is None, outcome.failure
    if secured:  # the run's secrets went with it
        credentials = ports_seen[0].zenoh_credentials
        assert credentials is not None and not credentials["robot1"].parent.exists()
    return read_truth_csv(out / "truth.csv")[1], int(stdout.split()[-1])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_intruder_with_robot_1s_credentials_changes_nothing(tmp_path: Path, started_processes) -> None:  # noqa: ANN001
    reference = run_rig(load_scenario().with_overrides(duration_s=0.5), "lockstep", tmp_path / "reference",
                        progress=False)
    assert reference.failure is None, reference.failure
    truth = read_truth_csv(tmp_path / "reference" / "truth.csv")[1]
    attacked, puts = _run_attacked(tmp_path / "attacked", True, started_processes)
    assert puts > 500
    assert np.array_equal(attacked, truth)  # bit for bit
    # The control: the same forgery, on a router without security, does change the run.
    forged, puts = _run_attacked(tmp_path / "unsecured", False, started_processes)
    assert puts > 500
    assert forged.shape == truth.shape and not np.array_equal(forged, truth)


# --------------------------------------------------------------------------- TLS

def _openssl(directory: Path, *args: str) -> None:
    subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True, timeout=60)


def _authority(directory: Path, name: str) -> Path:
    _openssl(directory, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    return directory / f"{name}.pem"


def _certificate(directory: Path, authority: str, name: str, alt_name: str, usage: str) -> tuple[Path, Path]:
    """Certificate ``name.pem`` (key ``name.key``) signed by ``authority`` for ``alt_name`` (``IP:..``, ``DNS:..``)."""
    (directory / f"{name}.ext").write_text(f"subjectAltName={alt_name}\nbasicConstraints=CA:FALSE\n"
                                           f"keyUsage=critical,digitalSignature\nextendedKeyUsage={usage}\n")
    _openssl(directory, "req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
    _openssl(directory, "x509", "-req", "-in", f"{name}.csr", "-CA", f"{authority}.pem", "-CAkey",
             f"{authority}.key", "-set_serial", str(time.monotonic_ns()), "-days", "2", "-out", f"{name}.pem",
             "-extfile", f"{name}.ext")
    return directory / f"{name}.pem", directory / f"{name}.key"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A test CA, a server certificate for 127.0.0.1 and a client certificate from it, another CA,
    and a certificate of the test CA for another host."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make the test certificates")
    d = tmp_path_factory.mktemp("pki")
    files = {"ca": _authority(d, "rig-test-ca"), "other_ca": _authority(d, "other-ca")}
    files["server"], files["server_key"] = _certificate(d, "rig-test-ca", "router", "IP:127.0.0.1", "serverAuth")
    files["elsewhere"], files["elsewhere_key"] = _certificate(d, "rig-test-ca", "elsewhere",
                                                              "DNS:router.elsewhere.example", "serverAuth")
    files["client"], files["client_key"] = _certificate(d, "rig-test-ca", "robot1", "DNS:robot1", "clientAuth")
    return files


def test_tls_with_the_rigs_authentication_on_loopback(tmp_path: Path, pki: dict[str, Path]) -> None:
    credentials = RigCredentials.generate(2)
    files = write_credentials(credentials, tmp_path / "secrets")
    trusted = TlsFiles(root_ca_certificate=pki["ca"])
    with ZenohRouter(security=RouterSecurity.of(credentials, files),
                     tls=TlsFiles(certificate=pki["server"], private_key=pki["server_key"])) as router, \
            contextlib.ExitStack() as stack:
        assert router.endpoint == f"tls/127.0.0.1:{router.port}"
        s = _Sessions(router, credentials, stack, tls=trusted)
        received = s.subscribe(s("robot0"), state_key_all())
        robot1 = s("robot1")
        got: list[zenoh.Sample] = []

        def delivered() -> bool:
            robot1.put(state_key(1, (0, 0)), b"over TLS")
            return bool(_drain(received, got))

        assert _wait_until(delivered, WAIT_S)
        robot1_credential = credentials.credential("robot1")
        refused = {"another CA": (TlsFiles(root_ca_certificate=pki["other_ca"]), robot1_credential),
                   "no credentials": (trusted, None)}
        for what, (tls, credential) in refused.items():
            with pytest.raises(zenoh.ZError):
                open_client(router.port, credential=credential, tls=tls).close()
                pytest.fail(f"a TLS session with {what} was opened")
        with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
            open_client(router.port, credential=robot1_credential).close()


def test_a_router_certificate_for_another_host_is_refused(pki: dict[str, Path]) -> None:
    """zenoh checks the router's name (verify_name_on_connect), not only its CA."""
    trusted = TlsFiles(root_ca_certificate=pki["ca"])
    for certificate, key, opens in ((pki["elsewhere"], pki["elsewhere_key"], False),
                                    (pki["server"], pki["server_key"], True)):  # the control
        with ZenohRouter(tls=TlsFiles(certificate=certificate, private_key=key)) as router:
            try:
                open_client(router.port, tls=trusted).close()
                opened = True
            except zenoh.ZError:
                opened = False
        assert opened is opens, certificate.name


def test_mutual_tls_refuses_a_client_without_a_certificate(pki: dict[str, Path]) -> None:
    with ZenohRouter(tls=TlsFiles(root_ca_certificate=pki["ca"], certificate=pki["server"],
                                  private_key=pki["server_key"], mutual=True)) as router:
        with pytest.raises(zenoh.ZError):
            open_client(router.port, tls=TlsFiles(root_ca_certificate=pki["ca"])).close()
        with open_client(router.port, tls=TlsFiles(root_ca_certificate=pki["ca"], certificate=pki["client"],
                                                   private_key=pki["client_key"])) as session:
            assert not session.is_closed()
