"""Zenoh sessions of the rig on one machine: a routing session and its clients, loopback only.

Topology. The launcher hosts one *router* session in-process
(:class:`ZenohRouter`), listening on exactly ``tcp/127.0.0.1:PORT``; the
plant, every firmware and the recorder open *client* sessions
(:func:`open_client`) connected to that one endpoint. Clients of one router
is the simplest topology that delivers: since zenoh 1.9 a router no longer
relays between peers that are not connected to each other, so a set of
peers attached to a router would need a full mesh of their own (and peers
listen on every interface unless told otherwise). A client never listens
and only ever talks to its router. Across machines, point the clients at a
``zenohd`` router instead (not done here; the README says how, with TLS).

Confinement. Every configuration built here sets

- ``scouting/multicast/enabled = false`` (no multicast scouting, nothing
  leaves loopback);
- ``scouting/gossip/enabled = false`` (nothing is learned about, or
  connected to, beyond the configured endpoints);
- ``listen/endpoints`` to exactly ``["tcp/127.0.0.1:PORT"]`` on the router
  and to ``[]`` on a client (zenoh's defaults would listen on
  ``tcp/[::]:7447`` (router) or ``tcp/[::]:0`` (peer): every interface);
  ``tls/127.0.0.1:PORT`` instead of ``tcp/...`` with :class:`TlsFiles`;
- ``connect/endpoints`` to ``[]`` on the router and to exactly the router's
  endpoint on a client;
- on the router, ``scouting/delay = 0``: with nothing to scout for, the
  default 500 ms that ``zenoh.open`` spends looking for peers is dead time.

Authentication and access control (the launcher's router). Each run has
its own :class:`RigCredentials`: one principal per robot (``robot0`` ..)
and one for the plant (``plant``), each a zenoh user name (the principal's
name) with a random 256-bit password (``secrets``). The router
(:class:`RouterSecurity`) reads the ``user:password`` dictionary
(``transport/auth/usrpwd/dictionary_file``) and refuses a session without
a known user and its password; each client gives its own
(``transport/auth/usrpwd/user``, ``password``). The router then enforces
zenoh's access control (``access_control``, :func:`rig_access_control`),
deny by default, so that a principal may do exactly what its process
does:

- robot k: publish (``put``) its own state keys
  (``robot_states_key(k)``: any cell) and declare its own ``alive`` and
  ``ready`` liveliness tokens; subscribe to states and receive them;
  watch ``alive`` tokens and receive them; be told of the state
  subscribers (a client routes its puts by what it has heard of);
- the plant: watch ``ready`` tokens and receive them (it publishes
  nothing: the truth goes to ``truth.csv``);
- nothing else: no deletes, queries, queryables or liveliness queries,
  nobody publishes another's keys, and nobody outside the dictionary
  gets a session at all.

Pure building and writing are apart: :class:`RigCredentials` and
:func:`rig_access_control` build values; :func:`write_credentials` writes
the router's dictionary and one credentials file per principal (mode
0600, in a directory of mode 0700); :func:`load_credential` reads one back
and refuses a file that others could read.

Sessions must be closed (context manager or ``close()``), or an interpreter
can hang at exit. Zenoh's runtime does not survive ``fork``: start the
processes that open sessions with ``subprocess`` or the ``spawn`` start
method.

Exceptions::

    ZenohSetupError(RuntimeError)   the router could not be started
    +-- CredentialError             credentials that cannot be written or read back (a file missing,
                                    malformed or open to others), or a user or password zenoh cannot take
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any

import zenoh

from protocols.neighbour import (
    liveliness_key,
    liveliness_key_all,
    ready_key,
    ready_key_all,
    robot_states_key,
    state_key_all,
)

__all__ = [
    "LOOPBACK_HOST",
    "PLANT_PRINCIPAL",
    "Credential",
    "CredentialError",
    "CredentialFiles",
    "RigCredentials",
    "RouterSecurity",
    "TlsFiles",
    "ZenohRouter",
    "ZenohSetupError",
    "client_config",
    "free_loopback_port",
    "open_client_at",
    "load_credential",
    "loopback_endpoint",
    "open_client",
    "rig_access_control",
    "robot_principal",
    "router_config",
    "write_credentials",
]

LOOPBACK_HOST = "127.0.0.1"
"""The only address any session of the rig listens on or connects to."""

PLANT_PRINCIPAL = "plant"
"""Principal (zenoh user name) of the plant process."""

DICTIONARY_FILE_NAME = "zenoh-users.txt"
"""The router's ``user:password`` dictionary, in the directory :func:`write_credentials` is given."""

_MAX_PORT = 65535
_PROTOCOLS = ("tcp", "tls")
_PASSWORD_BYTES = 32  # 256 bits from the OS's CSPRNG
_PRIVATE_DIR_MODE = 0o700
_PRIVATE_FILE_MODE = 0o600


class ZenohSetupError(RuntimeError):
    """The routing session could not be opened on a loopback port."""


class CredentialError(ZenohSetupError):
    """Credentials that cannot be written or read back (a file missing, malformed, or open to others than
    its owner), or a user name or password that zenoh's dictionary cannot hold."""


def loopback_endpoint(port: int, protocol: str = "tcp") -> str:
    """Zenoh locator of a TCP (or TLS over TCP) port on loopback.

    >>> loopback_endpoint(7447)
    'tcp/127.0.0.1:7447'
    >>> loopback_endpoint(7447, "tls")
    'tls/127.0.0.1:7447'

    Raises
    ------
    ValueError
        If ``port`` is not an int in [1, 65535], or ``protocol`` is not ``tcp`` or ``tls``.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= _MAX_PORT:
        raise ValueError(f"port must be an int in [1, {_MAX_PORT}], got {port!r}")
    if protocol not in _PROTOCOLS:
        raise ValueError(f"protocol must be one of {_PROTOCOLS}, got {protocol!r}")
    return f"{protocol}/{LOOPBACK_HOST}:{port}"


# --------------------------------------------------------------------------
# Principals, credentials and the access-control policy (pure)


def robot_principal(robot_id: int) -> str:
    """Principal (zenoh user name) of robot ``robot_id``'s firmware.

    >>> robot_principal(3)
    'robot3'
    """
    liveliness_key(robot_id)  # validates the id (0..255)
    return f"robot{robot_id}"


@dataclass(frozen=True)
class Credential:
    """A zenoh user name and its password (the password is never shown by ``repr``)."""

    user: str
    password: str = field(repr=False)

    def __post_init__(self) -> None:
        # zenoh's dictionary is "user:password" per line, both trimmed: keep to what survives that
        for name, value in (("user", self.user), ("password", self.password)):
            if not isinstance(value, str) or not value or value != value.strip() or any(
                    c in value for c in ":\n\r") or not value.isprintable():
                raise CredentialError(f"a zenoh {name} must be a non-empty printable string without ':', "
                                      "line breaks or surrounding blanks")


def _random_password() -> str:
    return secrets.token_urlsafe(_PASSWORD_BYTES)


@dataclass(frozen=True)
class RigCredentials:
    """The credentials of one run: a password for each principal (the plant, every robot).

    Build with :meth:`generate`; the user names are the principals' names
    (``plant``, ``robot0`` ..), which the access-control policy
    (:func:`rig_access_control`) names; the passwords are the secret.

    Attributes
    ----------
    robot_count : int
        Robots of the fleet (principals ``robot0`` .. ``robot{robot_count - 1}``).
    by_principal : Mapping[str, Credential]
        Principal -> its credential (read-only).
    """

    robot_count: int
    by_principal: Mapping[str, Credential]

    @classmethod
    def generate(cls, robot_count: int) -> RigCredentials:
        """Fresh random passwords for the plant and robots ``0 .. robot_count - 1``.

        Raises
        ------
        ValueError
            If ``robot_count`` is not an int in [1, 256].
        """
        principals = _principals(robot_count)
        return cls(robot_count, MappingProxyType({p: Credential(p, _random_password()) for p in principals}))

    @property
    def principals(self) -> tuple[str, ...]:
        """The plant first, then the robots in order."""
        return tuple(self.by_principal)

    def credential(self, principal: str) -> Credential:
        """The credential of ``principal``.

        Raises
        ------
        KeyError
            If there is no such principal in this run.
        """
        return self.by_principal[principal]

    def dictionary_text(self) -> str:
        """The router's dictionary: one ``user:password`` line per principal."""
        return "".join(f"{c.user}:{c.password}\n" for c in self.by_principal.values())

    def access_control(self) -> dict[str, Any]:
        """The router's ``access_control`` section for this fleet (:func:`rig_access_control`)."""
        return rig_access_control(self.robot_count)


def _principals(robot_count: int) -> tuple[str, ...]:
    if isinstance(robot_count, bool) or not isinstance(robot_count, int) or not 1 <= robot_count <= 256:
        raise ValueError(f"robot_count must be an int in [1, 256], got {robot_count!r}")
    return (PLANT_PRINCIPAL, *(robot_principal(k) for k in range(robot_count)))


def _rule(rule_id: str, message: str, flow: str, key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


def rig_access_control(robot_count: int) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for the rig's router: deny by default, allow each
    principal exactly what its process does (see the module docstring).

    Every rule is one message type in one direction (``ingress``: from
    the principal to the router; ``egress``: from the router to it), so
    that a test can remove each one and see what breaks. Subjects match
    by user name (``transport/auth/usrpwd``): only an authenticated
    session has one.

    Raises
    ------
    ValueError
        If ``robot_count`` is not an int in [1, 256].
    """
    principals = _principals(robot_count)
    robots = list(principals[1:])
    rules = [
        # every robot: the neighbour exchange and presence
        _rule("robots-declare-state-subscribers", "declare_subscriber", "ingress", [state_key_all()]),
        _rule("robots-hear-of-state-subscribers", "declare_subscriber", "egress", [state_key_all()]),
        _rule("robots-receive-states", "put", "egress", [state_key_all()]),
        _rule("robots-watch-alive", "declare_liveliness_subscriber", "ingress", [liveliness_key_all()]),
        _rule("robots-receive-alive", "liveliness_token", "egress", [liveliness_key_all()]),
        # the plant: the start-up barrier
        _rule("plant-watch-ready", "declare_liveliness_subscriber", "ingress", [ready_key_all()]),
        _rule("plant-receive-ready", "liveliness_token", "egress", [ready_key_all()]),
    ]
    policies: list[dict[str, Any]] = [
        {"id": "robots", "rules": [r["id"] for r in rules[:5]], "subjects": ["robots"]},
        {"id": PLANT_PRINCIPAL, "rules": [r["id"] for r in rules[5:]], "subjects": [PLANT_PRINCIPAL]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "robots", "usernames": robots},
                                      {"id": PLANT_PRINCIPAL, "usernames": [PLANT_PRINCIPAL]}]
    for k, robot in enumerate(robots):
        own = [_rule(f"{robot}-publish-state", "put", "ingress", [robot_states_key(k)]),
               _rule(f"{robot}-declare-presence", "liveliness_token", "ingress", [liveliness_key(k), ready_key(k)])]
        rules += own
        subjects.append({"id": robot, "usernames": [robot]})
        policies.append({"id": robot, "rules": [r["id"] for r in own], "subjects": [robot]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# --------------------------------------------------------------------------
# Credentials files (I/O)


@dataclass(frozen=True)
class CredentialFiles:
    """Where :func:`write_credentials` put a run's credentials.

    Attributes
    ----------
    directory : Path
        The private directory (mode 0700) holding them.
    dictionary_file : Path
        The router's ``user:password`` dictionary (mode 0600).
    by_principal : Mapping[str, Path]
        Principal -> its own credentials file (mode 0600), for its process's ``--zenoh-credentials``.
    """

    directory: Path
    dictionary_file: Path
    by_principal: Mapping[str, Path]


def _write_private(path: Path, text: str) -> None:
    """Create ``path`` (never reusing or following an existing file) with mode 0600, and write ``text``."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, _PRIVATE_FILE_MODE)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        os.fchmod(f.fileno(), _PRIVATE_FILE_MODE)  # whatever the umask
        f.write(text)


def write_credentials(credentials: RigCredentials, directory: Path) -> CredentialFiles:
    """Write the router's dictionary and one JSON credentials file per principal into ``directory``.

    ``directory`` is created if missing and made mode 0700; it must not
    hold files of these names already (each file is created new, mode 0600).
    Put it where nobody else reads: not in a run directory, which users
    share (the launcher uses a temporary directory removed after the run).

    Raises
    ------
    CredentialError
        If ``directory`` is not a directory owned by this user, or a file exists already.
    """
    directory = Path(directory)
    directory.mkdir(mode=_PRIVATE_DIR_MODE, parents=True, exist_ok=True)
    info = directory.lstat()
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid():
        raise CredentialError(f"{directory} is not a directory of this user")
    directory.chmod(_PRIVATE_DIR_MODE)
    dictionary = directory / DICTIONARY_FILE_NAME
    files = {p: directory / f"{p}.json" for p in credentials.principals}
    try:
        _write_private(dictionary, credentials.dictionary_text())
        for principal, path in files.items():
            c = credentials.credential(principal)
            _write_private(path, json.dumps({"principal": principal, "user": c.user, "password": c.password}) + "\n")
    except FileExistsError as exc:
        raise CredentialError(f"{exc.filename} exists already: credentials are written into a fresh "
                              "directory") from exc
    return CredentialFiles(directory, dictionary, MappingProxyType(files))


def load_credential(path: Path) -> Credential:
    """Read a credentials file written by :func:`write_credentials`.

    Raises
    ------
    CredentialError
        If the file is missing or malformed, or its mode lets anyone but its owner read or write it.
    """
    path = Path(path)
    try:
        info = path.stat()
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CredentialError(f"cannot read the Zenoh credentials file {path}: {exc.strerror}") from exc
    if info.st_mode & 0o077:
        raise CredentialError(f"the Zenoh credentials file {path} has mode {stat.S_IMODE(info.st_mode):04o}: "
                              "it must be readable by its owner only (0600)")
    try:
        content = json.loads(text)
        return Credential(content["user"], content["password"])
    except (ValueError, KeyError, TypeError, CredentialError) as exc:
        raise CredentialError(f"{path} is not a Zenoh credentials file of the rig ({exc!r})") from exc


# --------------------------------------------------------------------------
# Configurations


@dataclass(frozen=True)
class RouterSecurity:
    """What the router enforces: user/password authentication and access control.

    Attributes
    ----------
    dictionary_file : Path
        The ``user:password`` dictionary (``transport/auth/usrpwd/dictionary_file``).
    access_control : Mapping
        Zenoh's ``access_control`` section (:func:`rig_access_control`); None: authentication only.
    """

    dictionary_file: Path
    access_control: Mapping[str, Any] | None

    @classmethod
    def of(cls, credentials: RigCredentials, files: CredentialFiles) -> RouterSecurity:
        """The rig's: the written dictionary and the fleet's access-control policy."""
        return cls(files.dictionary_file, credentials.access_control())


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of a TLS link (``transport/link/tls``).

    On the router: ``certificate`` and ``private_key`` are its own (the
    ``listen_*`` keys, required); ``root_ca_certificate`` verifies client
    certificates when ``mutual`` (mTLS), and only it. On a client:
    ``root_ca_certificate`` verifies the router's certificate (required;
    zenoh also trusts the public Web PKI roots there), whose subject
    alternative names must hold the address connected to (``127.0.0.1``
    here: zenoh verifies the name); ``certificate`` and ``private_key``
    are the client's own, for mTLS (the ``connect_*`` keys; ``mutual`` is
    implied on a client that has them). On a router linked to other routers
    over TLS (a host of a fleet, ``router_config(link_tls=...)``), all four:
    its certificate and key when it listens and, with ``mutual``, when it
    connects; the CA verifies the routers it connects to (their address must
    be a subject alternative name of theirs) and, with ``mutual``, those that
    connect to it.
    """

    root_ca_certificate: Path | None = None
    certificate: Path | None = None
    private_key: Path | None = None
    mutual: bool = False

    def _router_settings(self) -> dict[str, Any]:
        if self.certificate is None or self.private_key is None:
            raise ValueError("a TLS router needs its certificate and private key")
        if self.mutual and self.root_ca_certificate is None:
            raise ValueError("mutual TLS needs the root CA certificate that signed the clients' certificates")
        settings: dict[str, Any] = {"transport/link/tls/listen_certificate": str(self.certificate),
                                    "transport/link/tls/listen_private_key": str(self.private_key),
                                    "transport/link/tls/enable_mtls": self.mutual}
        if self.root_ca_certificate is not None:
            settings["transport/link/tls/root_ca_certificate"] = str(self.root_ca_certificate)
        return settings

    def _client_settings(self) -> dict[str, Any]:
        if self.root_ca_certificate is None:
            raise ValueError("a TLS client needs the root CA certificate that signed the router's certificate")
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("a TLS client certificate needs its private key, and the other way round")
        settings: dict[str, Any] = {"transport/link/tls/root_ca_certificate": str(self.root_ca_certificate),
                                    "transport/link/tls/verify_name_on_connect": True}
        if self.certificate is not None:  # zenoh presents a client certificate only with enable_mtls
            settings["transport/link/tls/enable_mtls"] = True
            settings["transport/link/tls/connect_certificate"] = str(self.certificate)
            settings["transport/link/tls/connect_private_key"] = str(self.private_key)
        return settings

    def _linked_router_settings(self) -> dict[str, Any]:
        if self.root_ca_certificate is None:
            raise ValueError("a router linked to others over TLS needs the root CA certificate that signed theirs")
        settings = self._router_settings()  # listen with its certificate; mutual: verify theirs
        settings["transport/link/tls/verify_name_on_connect"] = True
        if self.mutual:  # and present its own when it connects (zenoh's enable_mtls covers both sides)
            settings["transport/link/tls/connect_certificate"] = str(self.certificate)
            settings["transport/link/tls/connect_private_key"] = str(self.private_key)
        return settings


def _confined_settings(mode: str, listen: list[str], connect: list[str]) -> dict[str, Any]:
    return {"mode": mode, "listen/endpoints": listen, "connect/endpoints": connect,
            "scouting/multicast/enabled": False, "scouting/gossip/enabled": False}


def _config(settings: Mapping[str, Any]) -> zenoh.Config:
    config = zenoh.Config()
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


def router_config(port: int, *, security: RouterSecurity | None = None, tls: TlsFiles | None = None,
                  listen_also: Sequence[str] = (), connect: Sequence[str] = (),
                  lease_s: float | None = None, link_tls: TlsFiles | None = None) -> zenoh.Config:
    """Configuration of the rig's routing session: listens on ``tcp/127.0.0.1:{port}`` only.

    With ``security``: it authenticates every session against the
    dictionary and enforces the access control. With ``tls``: it listens
    on ``tls/127.0.0.1:{port}`` instead, with that certificate.

    A host of a fleet spread over several (``hil.host``): ``listen_also``, further endpoints it listens
    on (``tcp/ADDRESS:PORT`` of the host's own address, for the other hosts' routers), and
    ``connect``, the other routers' endpoints it connects to (zenoh retries until they listen).
    Multicast scouting and gossip stay off: it talks to exactly these endpoints. ``lease_s`` [s]: the
    lease the router announces on its links (zenoh's ``transport/link/tx/lease``, 10 s by default; it
    sends a keep-alive every quarter of it): a peer that hears nothing from it for that long drops the
    link, and with it every liveliness token that came over it. Each side of a link announces its own,
    so a shorter one here leaves its clients' keep-alives as they are. ``link_tls``: the links to the
    other routers are TLS (their endpoints ``tls/...``), with these files (see :class:`TlsFiles`); the
    loopback endpoint, for the host's own processes, stays TCP.

    Raises
    ------
    ValueError
        If ``port`` is not an int in [1, 65535], ``tls`` lacks the router's certificate or key,
        ``link_tls`` any of its three files, both are given, or ``lease_s`` is not in [0.1, 3600] s.
    """
    settings = _confined_settings("router", [loopback_endpoint(port, "tls" if tls else "tcp"), *listen_also],
                                  list(connect))
    # with no scouting and nothing to connect to, open()'s default 500 ms wait for peers is dead time
    settings["scouting/delay"] = 0
    if lease_s is not None:
        if isinstance(lease_s, bool) or not isinstance(lease_s, int | float) or not 0.1 <= lease_s <= 3600:
            raise ValueError(f"lease_s must be in [0.1, 3600] s, got {lease_s!r}")
        settings["transport/link/tx/lease"] = round(lease_s * 1000)
    if security is not None:
        settings["transport/auth/usrpwd/dictionary_file"] = str(security.dictionary_file)
        if security.access_control is not None:
            settings["access_control"] = security.access_control
    if tls is not None and link_tls is not None:
        raise ValueError("tls (on loopback) and link_tls (to other routers): one or the other")
    if tls is not None:
        settings.update(tls._router_settings())
    if link_tls is not None:
        settings.update(link_tls._linked_router_settings())
    return _config(settings)


def client_config(router_port: int, *, credential: Credential | None = None,
                  tls: TlsFiles | None = None) -> zenoh.Config:
    """Configuration of a client session connected to the router on ``tcp/127.0.0.1:{router_port}``.

    The client listens on nothing. With ``credential``, it authenticates
    as that user; with ``tls``, it connects to ``tls/127.0.0.1:{router_port}``
    and verifies the router's certificate against ``tls.root_ca_certificate``.

    Raises
    ------
    ValueError
        If ``router_port`` is not an int in [1, 65535], or ``tls`` lacks the root CA certificate.
    """
    settings = _confined_settings("client", [], [loopback_endpoint(router_port, "tls" if tls else "tcp")])
    if credential is not None:
        settings["transport/auth/usrpwd/user"] = credential.user
        settings["transport/auth/usrpwd/password"] = credential.password
    if tls is not None:
        settings.update(tls._client_settings())
    return _config(settings)


def free_loopback_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (bound to port 0, then released).

    Another process can take it before it is used again: callers retry
    (:class:`ZenohRouter` does).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK_HOST, 0))
        return int(sock.getsockname()[1])


def open_client(router_port: int, *, credential: Credential | None = None,
                tls: TlsFiles | None = None) -> zenoh.Session:
    """Open a client session to the rig's router on ``tcp/127.0.0.1:{router_port}``.

    ``credential``: the principal to authenticate as (the launcher's
    router refuses a session without one); ``tls``: see :func:`client_config`.
    The caller owns the session and must close it (``with open_client(p) as s:``).

    Raises
    ------
    ValueError
        If ``router_port`` is not an int in [1, 65535].
    zenoh.ZError
        If no router answers on that port, or it refuses the session (no
        or wrong credentials, a certificate that does not verify).
    """
    return zenoh.open(client_config(router_port, credential=credential, tls=tls))


def open_client_at(endpoint: str, *, credential: Credential | None = None) -> zenoh.Session:
    """Open a client session to the router at ``endpoint`` (``tcp/HOST:PORT``), any host: the
    standalone firmware's link to a router on another machine (a ``zenohd``, or the one a
    standalone plant hosts). Listens on nothing, no scouting (multicast or gossip): it talks to
    that one endpoint only. Over a network, prefer ``tls/...`` with a router set up as the README's
    "Across machines: TLS" says.

    Raises
    ------
    zenoh.ZError
        If zenoh refuses the endpoint, no router answers there, or it refuses the session.
    """
    settings = _confined_settings("client", [], [endpoint])
    if credential is not None:
        settings["transport/auth/usrpwd/user"] = credential.user
        settings["transport/auth/usrpwd/password"] = credential.password
    return zenoh.open(_config(settings))


class ZenohRouter:
    """The rig's routing session, hosted in the calling process, on a free loopback port.

    >>> with ZenohRouter() as router:  # doctest: +SKIP
    ...     with open_client(router.port) as session:
    ...         ...

    Parameters
    ----------
    port : int, optional
        Listen on this port; by default a free one is chosen, retrying
        ``attempts`` times if another process takes it first.
    attempts : int
        How many free ports to try before giving up (default 5).
    security : RouterSecurity, optional
        Authenticate every session and enforce access control (the
        launcher's router does); by default anyone on loopback may connect
        and publish anything (tools and tests of the link alone).
    tls : TlsFiles, optional
        Listen on ``tls/127.0.0.1:PORT`` with that certificate.
    listen_also, connect : sequence of str
        A host of a fleet over several hosts: see :func:`router_config`.
    lease_s : float, optional
        The lease it announces on its links [s] (see :func:`router_config`); zenoh's 10 s by default.
    link_tls : TlsFiles, optional
        TLS on the links to the other routers, loopback TCP (see :func:`router_config`).

    Attributes
    ----------
    port : int
        TCP port the router listens on (127.0.0.1 only).
    endpoint : str
        Its locator, ``tcp/127.0.0.1:{port}`` (``tls/...`` with ``tls``).
    session : zenoh.Session
        The routing session (open between ``__enter__`` and ``__exit__``).

    Raises
    ------
    ZenohSetupError
        From ``open()``/``__enter__`` if no attempt could listen (or the
        security configuration was refused: a missing dictionary file, say).
    """

    def __init__(self, port: int | None = None, *, attempts: int = 5, security: RouterSecurity | None = None,
                 tls: TlsFiles | None = None, listen_also: Sequence[str] = (), connect: Sequence[str] = (),
                 lease_s: float | None = None, link_tls: TlsFiles | None = None) -> None:
        if port is not None:
            loopback_endpoint(port)  # validates
        if isinstance(attempts, bool) or not isinstance(attempts, int) or attempts < 1:
            raise ValueError(f"attempts must be an int >= 1, got {attempts!r}")
        self._requested_port = port
        self._attempts = 1 if port is not None else attempts
        self._security = security
        self._tls = tls
        self._listen_also = tuple(listen_also)
        self._connect = tuple(connect)
        self._lease_s = lease_s
        self._link_tls = link_tls
        self._session: zenoh.Session | None = None
        self._port: int | None = None

    @property
    def port(self) -> int:
        if self._port is None:
            raise ZenohSetupError("the router is not open")
        return self._port

    @property
    def endpoint(self) -> str:
        return loopback_endpoint(self.port, "tls" if self._tls else "tcp")

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise ZenohSetupError("the router is not open")
        return self._session

    def open(self) -> ZenohRouter:
        """Open the routing session (idempotent); returns ``self``."""
        if self._session is not None:
            return self
        errors: list[str] = []
        for _ in range(self._attempts):
            port = self._requested_port if self._requested_port is not None else free_loopback_port()
            try:
                config = router_config(port, security=self._security, tls=self._tls,
                                       listen_also=self._listen_also, connect=self._connect,
                                       lease_s=self._lease_s, link_tls=self._link_tls)
            except zenoh.ZError as exc:  # zenoh checks every key and value as it is set
                raise ZenohSetupError(f"zenoh refused the router's configuration: {exc}") from exc
            try:
                self._session = zenoh.open(config)
            except zenoh.ZError as exc:  # port taken between probe and bind, most likely
                errors.append(f"{loopback_endpoint(port)}: {exc}")
                continue
            self._port = port
            return self
        where = "loopback" + "".join(f" and {e}" for e in self._listen_also)
        raise ZenohSetupError(f"could not open the Zenoh router on {where}: " + "; ".join(errors))

    def close(self) -> None:
        """Close the routing session (idempotent); clients lose their router."""
        session, self._session, self._port = self._session, None, None
        if session is not None:
            session.close()

    def __enter__(self) -> ZenohRouter:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
