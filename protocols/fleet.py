"""Zenoh keys between the host agents of a fleet spread over several hosts (``hil.host``), version 1.

- ``formation/v1/fleet/host/<name>/present/<digest>``: a liveliness token, held by host ``name``'s agent
  from the moment its router is up until it ends; ``digest``, the first 16 hex digits of the SHA-256 of
  the resolved scenario it runs (every host must run the same one: the agents compare digests before
  they start anything). It going away while the run is on means the host, or the link to it, is gone.
- ``formation/v1/fleet/host/<name>/result``: a queryable, declared once its rig run has ended; the reply
  is UTF-8 JSON ``{"ended": ..., "failure": ..., "ticks": ...}``.
- ``formation/v1/fleet/host/<name>/file/<path>``: a queryable over its run directory (``.../file/**``):
  one reply per file, the key naming its path in the directory (``can/vcan0.log``), the payload its bytes.
- ``formation/v1/fleet/host/<name>/progress``: puts by host ``name``'s agent while its rig runs, a few a
  second: its plant's simulated time [s], as decimal UTF-8 (the coordinator shows the fleet's progress).
- ``formation/v1/fleet/host/<name>/clock``: a queryable, declared by every host's agent while it runs: the
  reply is host ``name``'s wall clock (CLOCK_REALTIME) when it answered, ns since the epoch, as decimal
  UTF-8 (the coordinator compares the hosts' clocks with it, as NTP does: ``hil.host.probe_clock``).
- ``formation/v1/fleet/start/<wall_ns>``: real time only, a liveliness token held by the coordinator's
  plant for the whole run: the fleet's tick 0 is at ``wall_ns`` nanoseconds since the Unix epoch on
  CLOCK_REALTIME (``time.time_ns()``), the one clock that hosts share (through NTP or PTP on real
  machines). Every host's plant starts its own monotonic grid of ticks at that instant.

Host names are those of ``runtime.deployment`` (``[A-Za-z0-9_-]``, 1..32 characters): valid key chunks.
"""

from __future__ import annotations

import re

from protocols.neighbour import KEY_PREFIX

_FLEET = f"{KEY_PREFIX}/fleet/host"
_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")
_DIGEST = re.compile(r"[0-9a-f]{16}")
_PATH_CHUNK = re.compile(r"[A-Za-z0-9_.-]+")
_START = f"{KEY_PREFIX}/fleet/start"
_WALL_NS = re.compile(r"[0-9]{1,20}")


def _name(name: str) -> str:
    if not _NAME.fullmatch(name):
        raise ValueError(f"a host name is 1..32 characters of A-Z, a-z, 0-9, '_' or '-', got {name!r}")
    return name


def host_present_key(name: str, digest: str) -> str:
    """A host agent's presence token: its name and the scenario digest.

    >>> host_present_key("a", "0123456789abcdef")
    'formation/v1/fleet/host/a/present/0123456789abcdef'
    """
    if not _DIGEST.fullmatch(digest):
        raise ValueError(f"a scenario digest is 16 lower-case hex digits, got {digest!r}")
    return f"{_FLEET}/{_name(name)}/present/{digest}"


def host_present_key_all() -> str:
    """Every host's presence token.

    >>> host_present_key_all()
    'formation/v1/fleet/host/*/present/*'
    """
    return f"{_FLEET}/*/present/*"


def parse_host_present_key(key: str) -> tuple[str, str] | None:
    """``(name, digest)`` of a presence key, None for any other key.

    >>> parse_host_present_key("formation/v1/fleet/host/b-2/present/0123456789abcdef")
    ('b-2', '0123456789abcdef')
    >>> parse_host_present_key("formation/v1/fleet/host/b/present/xyz") is None
    True
    """
    parts = key.split("/")
    if len(parts) != 7 or "/".join(parts[:4]) != _FLEET or parts[5] != "present":
        return None
    if not _NAME.fullmatch(parts[4]) or not _DIGEST.fullmatch(parts[6]):
        return None
    return parts[4], parts[6]


def host_result_key(name: str) -> str:
    """Host ``name``'s result, a queryable once its rig run has ended.

    >>> host_result_key("a")
    'formation/v1/fleet/host/a/result'
    """
    return f"{_FLEET}/{_name(name)}/result"


def host_progress_key(name: str) -> str:
    """Host ``name``'s progress: its plant's simulated time.

    >>> host_progress_key("b")
    'formation/v1/fleet/host/b/progress'
    """
    return f"{_FLEET}/{_name(name)}/progress"


def host_progress_key_all() -> str:
    """Every host's progress.

    >>> host_progress_key_all()
    'formation/v1/fleet/host/*/progress'
    """
    return f"{_FLEET}/*/progress"


def parse_host_progress_key(key: str) -> str | None:
    """The host name of a progress key, None for any other key.

    >>> parse_host_progress_key("formation/v1/fleet/host/b-2/progress"), parse_host_progress_key("x/progress")
    ('b-2', None)
    """
    parts = key.split("/")
    if len(parts) != 6 or "/".join(parts[:4]) != _FLEET or parts[5] != "progress" or not _NAME.fullmatch(parts[4]):
        return None
    return parts[4]


def host_clock_key(name: str) -> str:
    """Host ``name``'s wall clock, a queryable.

    >>> host_clock_key("b")
    'formation/v1/fleet/host/b/clock'
    """
    return f"{_FLEET}/{_name(name)}/clock"


def host_files_key(name: str) -> str:
    """Every file of host ``name``'s run directory (a query of it gets one reply per file).

    >>> host_files_key("a")
    'formation/v1/fleet/host/a/file/**'
    """
    return f"{_FLEET}/{_name(name)}/file/**"


def host_file_key(name: str, path: str) -> str:
    """One file of host ``name``'s run directory, ``path`` relative to it.

    >>> host_file_key("a", "can/vcan0.log")
    'formation/v1/fleet/host/a/file/can/vcan0.log'
    """
    chunks = path.split("/")
    if not all(_PATH_CHUNK.fullmatch(c) and c not in (".", "..") for c in chunks):
        raise ValueError(f"a run-directory path of plain names, got {path!r}")
    return f"{_FLEET}/{_name(name)}/file/{path}"


def file_path_of(name: str, key: str) -> str | None:
    """The run-directory path a file reply's key names, None if it is not one of host ``name``'s files
    (or names ``..``, or anything but plain names).

    >>> file_path_of("a", "formation/v1/fleet/host/a/file/timing/plant.json")
    'timing/plant.json'
    >>> file_path_of("a", "formation/v1/fleet/host/a/file/../etc") is None
    True
    """
    prefix = f"{_FLEET}/{_name(name)}/file/"
    if not key.startswith(prefix):
        return None
    path = key[len(prefix):]
    try:
        host_file_key(name, path)
    except ValueError:
        return None
    return path


def fleet_start_key(wall_ns: int) -> str:
    """The fleet's start instant (real time): tick 0 at ``wall_ns`` [ns since the Unix epoch, CLOCK_REALTIME].

    >>> fleet_start_key(1_767_225_600_000_000_000)
    'formation/v1/fleet/start/1767225600000000000'
    """
    if isinstance(wall_ns, bool) or not isinstance(wall_ns, int) or not 0 < wall_ns < 2**63:
        raise ValueError(f"a start instant is a positive int of ns since the epoch, got {wall_ns!r}")
    return f"{_START}/{wall_ns}"


def fleet_start_key_all() -> str:
    """Every start-instant token.

    >>> fleet_start_key_all()
    'formation/v1/fleet/start/*'
    """
    return f"{_START}/*"


def parse_fleet_start_key(key: str) -> int | None:
    """The instant [ns since the epoch] of a start key, None for any other key.

    >>> parse_fleet_start_key("formation/v1/fleet/start/1767225600000000000")
    1767225600000000000
    >>> parse_fleet_start_key("formation/v1/fleet/start/soon") is None
    True
    """
    prefix = f"{_START}/"
    if not key.startswith(prefix) or not _WALL_NS.fullmatch(key[len(prefix):]):
        return None
    wall_ns = int(key[len(prefix):])
    return wall_ns if 0 < wall_ns < 2**63 else None
