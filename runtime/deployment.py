"""A deployment: one fleet spread over several hosts (``formation-sil host --deployment FILE --name HOST``).

A TOML file names the hosts, their addresses and which robots each runs::

    scenario = "fleet.toml"   # optional: the scenario file (relative to this file); default: the embedded one
    seed = 1                  # optional: override the scenario's seed
    duration_s = 60.0         # optional: override its duration [s]
    port = 7447               # optional: the TCP port every host's Zenoh router listens on for the others
    lease_s = 2.0             # optional: the routers' Zenoh lease [s], in [0.5, 60]: a link silent this
                              # long is dropped, and the hosts behind it are seen to leave (default 2 s)

    [[hosts]]
    name = "a"                # [A-Za-z0-9_-], 1..32 characters, unique
    address = "192.168.1.10"  # an IPv4 or IPv6 address of the host, the one the other hosts reach
    robots = [0, 1, 2]        # robot indices of the scenario, each on exactly one host
    coordinator = true        # exactly one host: gathers every host's results into one run directory
    # port = 7448             # optional: this host's router port, instead of the top-level one

    [[hosts]]
    name = "b"
    address = "192.168.1.11"
    robots = [3, 4]

    [tls]                                  # optional: TLS between the routers (tls/ADDRESS:PORT)
    root_ca_certificate = "pki/ca.pem"     # the CA that signed every host's certificate
    mutual = false                         # optional: also the listening router verifies the other's
                                           # certificate (mutual TLS), and refuses it if the CA did not sign it

    [tls.hosts.a]                          # one table per host: its certificate (subject alternative name:
    certificate = "pki/a.pem"              # IP:its address) and private key; only a's are read on host a
    private_key = "pki/a.key"

    [tls.hosts.b]
    certificate = "pki/b.pem"
    private_key = "pki/b.key"

Parsing is pure (:func:`parse_deployment` on a text; :func:`load_deployment` reads the file);
every error is one line naming the key (``hosts[1].robots``), its unit and its range, as the
scenario's are. Whether the robots match a scenario (every robot on exactly one host) is
checked by :meth:`Deployment.check_robots`, once the scenario is known; whether a host's TLS files
are there and usable by :meth:`Deployment.check_tls_files`, on that host.

Exceptions: ``DeploymentError`` (a ``ValueError``).
"""

from __future__ import annotations

import ipaddress
import re
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path

from runtime.zenoh_setup import TlsFiles

DEFAULT_PORT = 7447
DEFAULT_LEASE_S = 2.0  # zenoh's own is 10 s: see Deployment.lease_s
LEASE_RANGE_S = (0.5, 60.0)
_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")
_TOP_KEYS = ("scenario", "seed", "duration_s", "port", "lease_s", "hosts", "tls")
_HOST_KEYS = ("name", "address", "robots", "coordinator", "port")
_TLS_KEYS = ("root_ca_certificate", "mutual", "hosts")
_TLS_HOST_KEYS = ("certificate", "private_key")
_MAX_ROBOT = 255


class DeploymentError(ValueError):
    """A deployment file that cannot be used; the message is one line naming the key."""


@dataclass(frozen=True)
class HostSpec:
    """One host of a deployment.

    Attributes
    ----------
    name : str
    address : str
        Its IP address (as written, normalised), where the other hosts' routers connect.
    robots : tuple[int, ...]
        The robots it runs (plant, drivers, buses, firmware), in increasing order.
    port : int
        The TCP port its Zenoh router listens on at ``address``.
    coordinator : bool
    protocol : str
        ``tcp``, or ``tls`` when the deployment has a ``[tls]`` section.
    """

    name: str
    address: str
    robots: tuple[int, ...]
    port: int
    coordinator: bool = False
    protocol: str = "tcp"

    @property
    def endpoint(self) -> str:
        """Its router's Zenoh locator, ``tcp/ADDRESS:PORT`` or ``tls/...`` (IPv6 in brackets).

        >>> HostSpec("a", "10.0.0.1", (0,), 7447).endpoint
        'tcp/10.0.0.1:7447'
        >>> HostSpec("b", "fd00::2", (1,), 7447, protocol="tls").endpoint
        'tls/[fd00::2]:7447'
        """
        host = f"[{self.address}]" if ":" in self.address else self.address
        return f"{self.protocol}/{host}:{self.port}"


@dataclass(frozen=True)
class Deployment:
    """A fleet over several hosts (see the module docstring).

    Attributes
    ----------
    hosts : tuple[HostSpec, ...]
        In the file's order (which decides who connects to whom: :meth:`connects_to`).
    scenario : Path | None
        The scenario file (resolved against the deployment file's directory), None: the embedded default.
    seed : int | None
    duration_s : float | None
    lease_s : float
        The lease [s] every host's router announces on its links (zenoh's ``transport/link/tx/lease``;
        a keep-alive every quarter of it): a link silent this long is dropped and the hosts behind it
        are seen to leave. Zenoh's default, 10 s, is longer than a firmware waits for a neighbour's
        state (5 s) before it gives the neighbour up on its own: a cut link would be seen as robots
        gone silent, not as a host gone. 2 s is seen within 2.5 s, and keep-alives every 0.5 s leave
        room for a loaded host or a lossy link (one lost keep-alive is not a cut).
    tls : dict[str, TlsFiles] | None
        ``[tls]``: each host's TLS files by host name (the CA's, its own certificate and key, mutual or
        not; paths resolved against the deployment file's directory), None: the routers' links are TCP.
    """

    hosts: tuple[HostSpec, ...]
    scenario: Path | None = None
    seed: int | None = None
    duration_s: float | None = None
    lease_s: float = DEFAULT_LEASE_S
    tls: dict[str, TlsFiles] | None = None  # (a dict: a Deployment is not hashable)

    def host(self, name: str) -> HostSpec:
        """The host called ``name``.

        Raises
        ------
        DeploymentError
            If there is none (the message lists the names).
        """
        for h in self.hosts:
            if h.name == name:
                return h
        raise DeploymentError(f"--name {name!r}: no such host in the deployment "
                              f"(hosts: {', '.join(h.name for h in self.hosts)})")

    @property
    def coordinator(self) -> HostSpec:
        return next(h for h in self.hosts if h.coordinator)

    def connects_to(self, name: str) -> tuple[HostSpec, ...]:
        """The hosts whose routers ``name``'s router connects to: those listed before it (one link per
        pair of hosts; zenoh retries a connection until the other router listens)."""
        index = [h.name for h in self.hosts].index(self.host(name).name)
        return self.hosts[:index]

    def host_of(self, robot: int) -> HostSpec:
        """The host that runs ``robot``.

        Raises
        ------
        DeploymentError
            If no host runs it.
        """
        for h in self.hosts:
            if robot in h.robots:
                return h
        raise DeploymentError(f"robot {robot} is on no host of the deployment")

    def tls_of(self, name: str) -> TlsFiles | None:
        """Host ``name``'s TLS files (``[tls]``), None without TLS."""
        return None if self.tls is None else self.tls[self.host(name).name]

    def check_tls_files(self, name: str) -> None:
        """Host ``name``'s TLS files are there and usable: the CA's and its certificate hold PEM
        certificates, its private key a PEM private key readable by its owner only (as ssh asks of a key:
        a key that others can read is as good as theirs). Nothing to check without ``[tls]``.

        Raises
        ------
        DeploymentError
            One line naming the key and the file.
        """
        files = self.tls_of(name)
        if files is None:
            return
        keys = {"tls.root_ca_certificate": (files.root_ca_certificate, "CERTIFICATE"),
                f"tls.hosts.{name}.certificate": (files.certificate, "CERTIFICATE"),
                f"tls.hosts.{name}.private_key": (files.private_key, "PRIVATE KEY")}
        for key, (path, kind) in keys.items():
            assert path is not None  # set by parse_deployment
            try:
                text = path.read_text(encoding="ascii", errors="replace")
                mode = path.stat().st_mode
            except OSError as exc:
                raise DeploymentError(f"deployment key '{key}': cannot read {path}: {exc.strerror}") from None
            if f"-----BEGIN {kind}-----" not in text and not (
                    kind == "PRIVATE KEY" and re.search(r"-----BEGIN [A-Z]+ PRIVATE KEY-----", text)):
                raise DeploymentError(f"deployment key '{key}': {path} holds no PEM {kind.lower()}")
            if kind == "PRIVATE KEY" and mode & (stat.S_IRWXG | stat.S_IRWXO):
                raise DeploymentError(f"deployment key '{key}': {path} is open to others (mode "
                                      f"{stat.S_IMODE(mode):04o}); make it readable by its owner only (chmod 600)")

    def check_robots(self, robot_count: int) -> None:
        """Every robot ``0 .. robot_count - 1`` of the scenario on exactly one host, and no other.

        Raises
        ------
        DeploymentError
            Naming the host key and the robot.
        """
        for i, h in enumerate(self.hosts):
            extra = [k for k in h.robots if k >= robot_count]
            if extra:
                raise DeploymentError(f"deployment key 'hosts[{i}].robots' names robot {extra[0]}, but the "
                                      f"scenario has robots 0..{robot_count - 1}")
        placed = {k for h in self.hosts for k in h.robots}
        missing = [k for k in range(robot_count) if k not in placed]
        if missing:
            raise DeploymentError(f"deployment key 'hosts': robot {missing[0]} of the scenario is on no host "
                                  f"(robots 0..{robot_count - 1}, each on exactly one host)")


def _port(value: object, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
        raise DeploymentError(f"deployment key '{where}' must be a TCP port, an integer in [1, 65535]; "
                              f"got {value!r}")
    return value


def _unknown(table: dict[str, object], known: tuple[str, ...], where: str) -> None:
    for key in table:
        if key not in known:
            raise DeploymentError(f"unknown deployment key '{where}{key}' (known: {', '.join(known)})")


def _path(value: object, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise DeploymentError(f"deployment key '{where}' must be a file name; got {value!r}")
    return value


def _tls(raw: object, hosts: tuple[HostSpec, ...], base: Path) -> dict[str, TlsFiles]:
    """The ``[tls]`` section: each host's TLS files."""
    if not isinstance(raw, dict):
        raise DeploymentError("deployment key 'tls' must be a table ([tls])")
    _unknown(raw, _TLS_KEYS, "tls.")
    if "root_ca_certificate" not in raw:
        raise DeploymentError("missing deployment key 'tls.root_ca_certificate' (the CA that signed every host's "
                              "certificate)")
    ca = base / _path(raw["root_ca_certificate"], "tls.root_ca_certificate")
    mutual = raw.get("mutual", False)
    if not isinstance(mutual, bool):
        raise DeploymentError(f"deployment key 'tls.mutual' must be true or false; got {mutual!r}")
    per_host = raw.get("hosts")
    if not isinstance(per_host, dict):
        raise DeploymentError("deployment key 'tls.hosts' must be a table of one table per host ([tls.hosts.NAME] "
                              "with certificate and private_key)")
    names = [h.name for h in hosts]
    for name in per_host:
        if name not in names:
            raise DeploymentError(f"deployment key 'tls.hosts.{name}': no host {name!r} in 'hosts' "
                                  f"(hosts: {', '.join(names)})")
    files: dict[str, TlsFiles] = {}
    for name in names:
        where = f"tls.hosts.{name}"
        own = per_host.get(name)
        if own is None:
            raise DeploymentError(f"missing deployment key '{where}' (host {name}'s certificate and private_key)")
        if not isinstance(own, dict):
            raise DeploymentError(f"deployment key '{where}' must be a table ([{where}])")
        _unknown(own, _TLS_HOST_KEYS, f"{where}.")
        for key in _TLS_HOST_KEYS:
            if key not in own:
                raise DeploymentError(f"missing deployment key '{where}.{key}'")
        certificate = base / _path(own["certificate"], f"{where}.certificate")
        private_key = base / _path(own["private_key"], f"{where}.private_key")
        files[name] = TlsFiles(root_ca_certificate=ca, certificate=certificate, private_key=private_key, mutual=mutual)
    return files


def _host(raw: object, i: int, default_port: int) -> HostSpec:
    where = f"hosts[{i}]"
    if not isinstance(raw, dict):
        raise DeploymentError(f"deployment key '{where}' must be a table ([[hosts]])")
    _unknown(raw, _HOST_KEYS, f"{where}.")
    for key in ("name", "address", "robots"):
        if key not in raw:
            raise DeploymentError(f"missing deployment key '{where}.{key}'")
    name = raw["name"]
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise DeploymentError(f"deployment key '{where}.name' must be 1..32 characters of A-Z, a-z, 0-9, '_' "
                              f"or '-'; got {name!r}")
    address = raw["address"]
    try:
        if not isinstance(address, str):
            raise ValueError
        parsed = ipaddress.ip_address(address)
    except ValueError:
        raise DeploymentError(f"deployment key '{where}.address' must be an IPv4 or IPv6 address (no host "
                              f"names: nothing is resolved); got {address!r}") from None
    if parsed.is_multicast or parsed.is_unspecified:
        raise DeploymentError(f"deployment key '{where}.address' must be one host's own address, not "
                              f"{'a multicast' if parsed.is_multicast else 'the unspecified'} address {address}")
    robots = raw["robots"]
    if (not isinstance(robots, list) or not robots
            or not all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= _MAX_ROBOT for k in robots)):
        raise DeploymentError(f"deployment key '{where}.robots' must be a non-empty list of robot indices in "
                              f"[0, {_MAX_ROBOT}]; got {robots!r}")
    if len(set(robots)) != len(robots):
        raise DeploymentError(f"deployment key '{where}.robots' lists a robot twice: {robots!r}")
    coordinator = raw.get("coordinator", False)
    if not isinstance(coordinator, bool):
        raise DeploymentError(f"deployment key '{where}.coordinator' must be true or false; got {coordinator!r}")
    port = _port(raw["port"], f"{where}.port") if "port" in raw else default_port
    return HostSpec(name, str(parsed), tuple(sorted(robots)), port, coordinator)


def parse_deployment(text: str, source: str = "deployment", base: Path | None = None) -> Deployment:
    """Parse a deployment's TOML text (``source`` names it in messages; ``base``: the directory a
    relative ``scenario`` path is resolved against, by default the working directory).

    Raises
    ------
    DeploymentError
        One line naming the key (or the TOML error's line), for anything that is not a valid deployment.
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DeploymentError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise DeploymentError(f"{source}: not valid TOML: nested too deeply") from None
    _unknown(raw, _TOP_KEYS, "")
    default_port = _port(raw["port"], "port") if "port" in raw else DEFAULT_PORT
    hosts_raw = raw.get("hosts")
    if not isinstance(hosts_raw, list) or not hosts_raw:
        raise DeploymentError("deployment key 'hosts' must be a non-empty list of [[hosts]] tables")
    hosts = tuple(_host(h, i, default_port) for i, h in enumerate(hosts_raw))
    for i, h in enumerate(hosts):
        for j in range(i):
            other = hosts[j]
            if other.name == h.name:
                raise DeploymentError(f"deployment key 'hosts[{i}].name': {h.name!r} is also hosts[{j}]'s name")
            if (other.address, other.port) == (h.address, h.port):
                raise DeploymentError(f"deployment key 'hosts[{i}].address': {h.endpoint} is also hosts[{j}]'s "
                                      "router (give each host its own address or port)")
            shared = sorted(set(other.robots) & set(h.robots))
            if shared:
                raise DeploymentError(f"deployment key 'hosts[{i}].robots': robot {shared[0]} is also on "
                                      f"hosts[{j}] ({other.name!r}); each robot runs on exactly one host")
    coordinators = [i for i, h in enumerate(hosts) if h.coordinator]
    if len(coordinators) != 1:
        raise DeploymentError("deployment key 'hosts[*].coordinator' must be true on exactly one host; "
                              + (f"it is on hosts {coordinators}" if coordinators else "it is on none"))
    scenario = raw.get("scenario")
    if scenario is not None and (not isinstance(scenario, str) or not scenario):
        raise DeploymentError(f"deployment key 'scenario' must be a file name; got {scenario!r}")
    seed = raw.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63):
        raise DeploymentError(f"deployment key 'seed' must be an integer in [0, 2^63); got {seed!r}")
    duration = raw.get("duration_s")
    if duration is not None and (isinstance(duration, bool) or not isinstance(duration, int | float)
                                 or not 0.1 <= duration <= 3600):
        raise DeploymentError(f"deployment key 'duration_s' must be in [0.1, 3600] s; got {duration!r}")
    lease = raw.get("lease_s", DEFAULT_LEASE_S)
    low, high = LEASE_RANGE_S
    if isinstance(lease, bool) or not isinstance(lease, int | float) or not low <= lease <= high:
        raise DeploymentError(f"deployment key 'lease_s' must be in [{low:g}, {high:g}] s; got {lease!r}")
    path = None if scenario is None else (base or Path()) / scenario
    tls = None
    if "tls" in raw:
        tls = _tls(raw["tls"], hosts, base or Path())
        hosts = tuple(HostSpec(h.name, h.address, h.robots, h.port, h.coordinator, "tls") for h in hosts)
    return Deployment(hosts, path, seed, None if duration is None else float(duration), float(lease), tls)


def load_deployment(path: str | Path) -> Deployment:
    """Read and parse a deployment file (its ``scenario`` relative to the file's directory).

    Raises
    ------
    DeploymentError
        If the file cannot be read, or as :func:`parse_deployment`.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DeploymentError(f"cannot read deployment file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise DeploymentError(f"cannot read deployment file {path}: not UTF-8 text") from None
    return parse_deployment(text, str(path), path.parent)
