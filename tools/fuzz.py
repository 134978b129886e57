"""Fuzz every parser of untrusted input: no crash, no hang, every rejection a documented one.

Run ``python -m tools.fuzz [--target NAME|all] [--inputs N] [--seed S] [--max-seconds T]``
(``--list`` names the targets). For each input a target's *oracle* decides:
accepted (fine), rejected with one of the errors the parser documents (fine,
counted by type), or a **finding**: any other exception, a broken documented
property (an accepted payload that does not re-encode to the same bytes, a
reply that is not valid protocol, ...), or a hang (more than
``--input-limit-s`` of CPU time on one input). A finding is printed with the
input and the traceback, reduced to a small reproducer where it reproduces on
a fresh target, and the run goes on; the exit status is 1 if there was any.

Targets (one per parser; the CAN entry is one per profile of :data:`CAN_PROFILES`):

``can-robot``
    ``RobotCanCodec.decode`` of the reference DBC, and what takes the same frame
    off a bus: the firmware's ``FirmwareFrames.accept`` and the plant's
    ``DriverPair.receive``. Documented: ``UnknownFrameError``,
    ``FrameLengthError``, ``FrameCrcError``, ``SignalRangeError`` from
    ``decode``; nothing from the other two. An accepted frame must re-encode
    to a frame that decodes to the same message, and the three must agree.
``can-vesc``
    The same for the VESC bus (``protocols/vesc.dbc``): ``VescCanCodec.decode``,
    ``VescFirmwareFrames.accept``, ``VescPair.receive``; documented
    ``UnknownFrameError``, ``FrameLengthError``, ``SignalRangeError`` (no CRC); the
    emulated VESCs never apply more than their duty limit.
``neighbour``
    A Zenoh sample as the firmware takes it: ``robot_id_from_key`` of the key,
    ``unpack_state`` of the payload. Documented: ``KeyExpressionError``,
    ``PayloadError``. An accepted payload re-packs to the same bytes; an
    accepted key is the canonical key of its robot.
``mavlink``
    ``MavlinkVehicle.receive`` of datagrams a ground station could send (a
    leader, a follower and a leader with signing on). Documented: none, it
    never raises; refusals are counted in its stats, ``handler_errors`` must
    stay 0, every reply must parse as one valid (signed, if signing is on)
    message, every action must carry values within its documented range.
``scenario``
    ``parse_scenario`` of TOML text (``load_scenario`` of a file for some, and
    for every input that is not UTF-8). Documented: ``ScenarioError``. An
    accepted scenario written back with ``to_toml`` parses to an equal one.
``socketcand``
    The CAN medium's ``_Client.data_received`` over a fake transport, with the
    hold-off timer on an event loop of virtual time. Documented: a protocol
    error is the ``< error REASON >`` reply; nothing may escape, the
    catch-all ``< error internal error >`` is a finding, every byte written to
    the client or to a peer on the channel must be a well-formed socketcand
    message, and the channel's meter must count what the peer received.

Why a generator of our own rather than atheris or Hypothesis
------------------------------------------------------------
Every one of these inputs is structured and guarded by an early check: a CRC
over the frame, MAVLink's CRC with its per-message ``CRC_EXTRA``, a length
and version byte, TOML syntax, the socketcand handshake. Random bytes (what a
coverage-guided byte fuzzer starts from) die at that first check almost every
time. So each target builds *valid* inputs (frames from typed messages,
payloads from random states, MAVLink messages of every type packed and signed
with pymavlink, the shipped scenarios and their resolved forms, socketcand
command streams), mutates them at the level of their structure (a field, a
token, a TOML value or line, a command) and at the byte level (bit flips,
interesting integers and doubles, insertions, deletions, splices), and
repairs the integrity check half of the time (CRC-8, MAVLink CRC), so that
mutants reach the checks behind it. Inputs are kept per outcome (accepted or
rejected by each error) and new ones are bred from an outcome drawn
uniformly, so rare outcomes get as many children as common ones: the
oracle's own classification is the guidance, at no cost per input.

atheris (3.0.0 has a manylinux wheel for CPython 3.11) was weighed and not
taken: libFuzzer stops at the first crash, one target per process; its
coverage cannot see into the mypyc-compiled modules (``firmware_py.can_frames``,
``plant.driver``); its instrumentation slows every input several-fold; and it
would add a 35 MB dependency for what a seeded, deterministic generator does
here at 10^4 to 10^5 inputs per second. Hypothesis at volume costs of the
order of a millisecond per example in its own machinery, too slow for a
million inputs per target on two shared cores; the property tests of the
suite remain Hypothesis's. Everything is driven by one ``random.Random`` per
target seeded from ``--seed`` and the target's name: the same seed gives the
same inputs.

Hangs: a SIGPROF interval timer (CPU time, so that a busy shared machine does
not fake one; main thread only) interrupts an input that has used more than
the limit; the CLI also arms ``faulthandler`` so that a process stuck in C
code for ``--stuck-s`` of wall time dumps every thread's traceback and exits 1.
"""

from __future__ import annotations

import argparse
import asyncio
import faulthandler
import math
import os
import random
import re
import signal
import struct
import sys
import tempfile
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Generic, TypeVar

from pymavlink.dialects.v20 import common as mav

import formation_sil_native
from firmware_py.can_frames import FirmwareFrames
from firmware_py.mavlink_vehicle import (
    MAX_MISSION_ITEMS,
    MAX_WAYPOINT_RANGE_M,
    Arm,
    GuidedTarget,
    MavlinkConfig,
    MavlinkVehicle,
    MissionUploaded,
    Mode,
    ParamChanged,
    ParameterTable,
    ParamSpec,
    SetMode,
)
from firmware_py.vesc_frames import VescFirmwareFrames
from hil.vcan_medium import RAW_HOLD_OFF_S, VcanMedium, _Client
from plant.driver import DriverConfig, DriverPair
from plant.vesc import VescConfig, VescPair
from protocols.can_codec import (
    DriverFault,
    DriverState,
    DriverStatus,
    FrameCrcError,
    FrameLengthError,
    RobotCanCodec,
    SignalRangeError,
    Sync,
    UnknownFrameError,
    VoltageCommand,
    Wheel,
    WheelFeedback,
    crc8_sae_j1850,
)
from protocols.neighbour import (
    MAX_ROBOT_ID,
    KeyExpressionError,
    NeighbourState,
    NeighbourStatus,
    PayloadError,
    liveliness_key,
    pack_state,
    ready_key,
    robot_id_from_key,
    state_key,
    unpack_state,
)
from protocols.vesc_codec import SetDuty, VescCanCodec, VescStatus, VescStatus4, VescStatus5
from runtime.scenario import ScenarioError, load_scenario, parse_scenario

__all__ = [
    "CAN_PROFILES",
    "CanProfile",
    "CanTarget",
    "Finding",
    "FuzzTarget",
    "InputTimeout",
    "MavlinkTarget",
    "Mutator",
    "NeighbourTarget",
    "OracleViolation",
    "OutcomePool",
    "ScenarioTarget",
    "SocketcandTarget",
    "TargetReport",
    "Verdict",
    "all_targets",
    "judge",
    "main",
    "minimise",
    "run_target",
]

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[1]
_PACKAGES = ("firmware_py", "plant", "protocols", "runtime", "hil")
# A frame of the project: its source path, or the relative one a mypyc-compiled module's frames carry.
_PROJECT_DIRS = (*(str(ROOT / name) + os.sep for name in _PACKAGES), *(name + "/" for name in _PACKAGES))
ACCEPTED = "accepted"
_TRACEBACK_FRAMES = 15  # innermost frames shown of a finding's traceback

# ======================================================================================== mutation engine

INTERESTING_8 = (0, 1, 2, 0x0F, 0x10, 0x7F, 0x80, 0x81, 0xFE, 0xFF)
INTERESTING_16 = (0, 1, 0xFF, 0x100, 0x7FF, 0x800, 0x7FFF, 0x8000, 0xFFFE, 0xFFFF)
INTERESTING_32 = (0, 1, 0x7FFF_FFFF, 0x8000_0000, 0xFFFF_FFFF, 0x1FFF_FFFF, 0x2000_0000, 0xFFFF, 0x10000)
INTERESTING_DOUBLES = (math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308,
                       1.7976931348623157e308, -1.7976931348623157e308, 3.4028234663852886e38, 3.5e38, 1e-310,
                       2.0**53, 2.0**63, 1.0, -1.0, 0.5, 1e16)
INTERESTING_FLOAT32 = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 2.0, 0.5, 1e-45, 3.4028234663852886e38,
                       -3.4028234663852886e38, 1e9, 65535.0, 2.0**31, 1e-7, 0.001, 100.0, 1000.0)


class Mutator:
    """Byte-level mutations driven by one ``random.Random`` (no global state).

    :meth:`mutate` applies a few random edits: flip a bit, set a byte, write an
    interesting 8/16/32-bit integer or a double (little- or big-endian), add
    a small number to a byte, delete, insert, duplicate or repeat a range,
    truncate, splice in the tail of another input, or write a dictionary token.

    >>> mutator = Mutator(random.Random(1))
    >>> mutator.mutate(b"hello", rounds=0)
    b'hello'
    """

    def __init__(self, rng: random.Random, tokens: Sequence[bytes] = ()) -> None:
        self.rng = rng
        self.tokens = tuple(tokens)

    def rounds(self) -> int:
        """A number of edits, 1 most often: 1 + geometric(1/2), at most 8."""
        n = 1
        while n < 8 and self.rng.random() < 0.5:
            n += 1
        return n

    def mutate(self, data: bytes, *, max_len: int = 4096, rounds: int | None = None,
               others: Sequence[bytes] = ()) -> bytes:
        """``data`` with ``rounds`` edits (default :meth:`rounds`), at most ``max_len`` bytes long."""
        buf = bytearray(data)
        for _ in range(self.rounds() if rounds is None else rounds):
            self._edit(buf, max_len, others)
        del buf[max_len:]
        return bytes(buf)

    def _edit(self, buf: bytearray, max_len: int, others: Sequence[bytes]) -> None:
        rng = self.rng
        op = rng.randrange(16)
        n = len(buf)
        if n == 0 or op >= 13:  # grow
            if op == 13 and others:
                other = rng.choice(others)
                cut_self, cut_other = rng.randint(0, n), rng.randint(0, len(other))
                buf[cut_self:] = other[cut_other:]
            elif op == 14 and self.tokens:
                at = rng.randint(0, n)
                buf[at:at] = rng.choice(self.tokens)
            else:
                at = rng.randint(0, n)
                buf[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
            return
        at = rng.randrange(n)
        if op == 0:
            buf[at] ^= 1 << rng.randrange(8)
        elif op == 1:
            buf[at] = rng.randrange(256)
        elif op == 2:
            buf[at] = rng.choice(INTERESTING_8)
        elif op == 3:
            self._write(buf, at, struct.pack(rng.choice("<>") + "H", rng.choice(INTERESTING_16)))
        elif op == 4:
            self._write(buf, at, struct.pack(rng.choice("<>") + "I", rng.choice(INTERESTING_32)))
        elif op == 5:
            self._write(buf, at - at % 8 if rng.random() < 0.7 else at,
                        struct.pack("<d", rng.choice(INTERESTING_DOUBLES)))
        elif op == 6:
            buf[at] = (buf[at] + rng.choice((-2, -1, 1, 2, 16, -16))) & 0xFF
        elif op == 7:
            del buf[at:at + rng.randint(1, max(1, min(16, n - at)))]
        elif op == 8:
            length = rng.randint(1, min(32, n - at))
            buf[at:at] = buf[at:at + length]
        elif op == 9:
            del buf[rng.randint(0, n):]
        elif op == 10:
            swap = rng.randrange(n)
            buf[at], buf[swap] = buf[swap], buf[at]
        elif op == 11 and self.tokens:
            self._write(buf, at, rng.choice(self.tokens))
        else:  # repeat a range many times: long inputs, past buffer limits
            length = rng.randint(1, min(8, n - at))
            times = rng.randint(2, max(2, min(600, max_len // length)))
            buf[at:at] = buf[at:at + length] * times

    @staticmethod
    def _write(buf: bytearray, at: int, value: bytes) -> None:
        at = max(0, min(at, len(buf) - len(value))) if len(buf) >= len(value) else 0
        buf[at:at + len(value)] = value


class OutcomePool(Generic[T]):
    """Inputs kept per outcome label, at most ``size`` each (reservoir sampling).

    :meth:`pick` draws a label uniformly, then one of its inputs: an outcome
    seen once in a thousand inputs breeds as many mutants as the commonest.
    """

    def __init__(self, size: int = 64) -> None:
        self.size = size
        self._inputs: dict[str, list[T]] = {}
        self._seen: Counter[str] = Counter()
        self._labels: list[str] = []

    def add(self, label: str, inp: T, rng: random.Random) -> None:
        kept = self._inputs.get(label)
        if kept is None:
            kept = self._inputs[label] = []
            self._labels.append(label)
        self._seen[label] += 1
        if len(kept) < self.size:
            kept.append(inp)
        else:
            slot = rng.randrange(self._seen[label])
            if slot < self.size:
                kept[slot] = inp

    def pick(self, rng: random.Random) -> T | None:
        if not self._labels:
            return None
        return rng.choice(self._inputs[rng.choice(self._labels)])

    def __len__(self) -> int:
        return sum(len(kept) for kept in self._inputs.values())


def _chance(rng: random.Random, p: float) -> bool:
    return rng.random() < p


# ======================================================================================== the oracle


class OracleViolation(Exception):
    """A target broke a documented property on an input (``check`` names which, ``detail`` says how)."""

    def __init__(self, check: str, detail: str) -> None:
        super().__init__(f"{check}: {detail}")
        self.check = check
        self.detail = detail


class InputTimeout(BaseException):
    """Raised into a target that has spent more than the limit of CPU time on one input.

    A ``BaseException``, so that a parser's own ``except Exception`` net cannot swallow it.
    """


@dataclass(frozen=True)
class Finding:
    """What went wrong on one input: ``kind`` is ``exception``, ``property`` or ``hang``."""

    kind: str
    signature: str  # equal for the same bug: findings are grouped by it
    summary: str
    detail: str  # the traceback


@dataclass(frozen=True)
class Verdict:
    """The oracle's judgement of one input: its outcome label, and the finding if there is one."""

    label: str
    finding: Finding | None = None


def expect(documented: tuple[type[BaseException], ...], fn: Callable[..., T], *args: Any
           ) -> tuple[T | None, BaseException | None]:
    """``(fn(*args), None)``, or ``(None, error)`` for a documented error; anything else propagates."""
    try:
        return fn(*args), None
    except documented as error:
        return None, error


def rejected(error: BaseException | str) -> str:
    """The outcome label of a rejection: by exception type, or by a reason the target names."""
    return f"rejected: {error if isinstance(error, str) else type(error).__name__}"


def _where(tb: TracebackType | None) -> str:
    """The deepest frame in the project's packages (else the deepest frame): where a bug sits.

    Walks the traceback itself (a RecursionError's is a thousand frames deep: formatting it is slow).
    """
    project: tuple[str, int, str] | None = None
    last: tuple[str, int, str] | None = None
    while tb is not None:
        code = tb.tb_frame.f_code
        if code.co_filename != __file__:  # not the harness (the watchdog's handler is a hang's last frame)
            last = (code.co_filename, tb.tb_lineno, code.co_name)
            if code.co_filename.startswith(_PROJECT_DIRS):
                project = last
        tb = tb.tb_next
    if project is not None:
        path = Path(project[0])
        shown = path.relative_to(ROOT).as_posix() if path.is_absolute() else path.as_posix()
        return f"{shown}:{project[1]} in {project[2]}"
    if last is not None:
        return f"{Path(last[0]).name}:{last[1]} in {last[2]}"
    return "?"


def judge(target: FuzzTarget[T], inp: T) -> Verdict:
    """Run one input through ``target``'s oracle (its :meth:`FuzzTarget.run`) and classify it.

    ``InputTimeout`` and ``KeyboardInterrupt`` propagate; every other exception is a finding.
    """
    try:
        return Verdict(target.run(inp))
    except OracleViolation as violation:
        return Verdict("finding", Finding("property", f"property: {violation.check}", str(violation),
                                          traceback.format_exc(limit=-_TRACEBACK_FRAMES)))
    except (InputTimeout, KeyboardInterrupt):
        raise
    except BaseException as exc:  # a parser that raises SystemExit (or MemoryError) is a finding too
        where = _where(exc.__traceback__)
        summary = f"{type(exc).__name__} at {where}: {str(exc)[:200]}"
        return Verdict("finding", Finding("exception", f"{type(exc).__name__} at {where}", summary,
                                          traceback.format_exc(limit=-_TRACEBACK_FRAMES)))


def _hang_finding(target_name: str, exc: InputTimeout, limit_s: float) -> Finding:
    where = _where(exc.__traceback__)
    return Finding("hang", f"hang in {where.split(':')[0]}", f"more than {limit_s:g} s of CPU time on one "
                   f"input of {target_name}, interrupted at {where}",
                   "".join(traceback.format_exception(exc, limit=-_TRACEBACK_FRAMES)))


def _show_bytes(data: bytes, limit: int = 3000) -> str:
    text = repr(bytes(data))
    if len(text) > limit:
        text = f"{text[:limit]}... ({len(data)} bytes in all)"
    return text


class FuzzTarget(ABC, Generic[T]):
    """One parser under fuzzing: how to build its inputs and how to judge them.

    :meth:`run` is the oracle: it feeds the input to the parser, returns
    ``"accepted"`` or ``rejected(...)`` for a documented rejection, raises
    :class:`OracleViolation` for a broken documented property and lets any
    undocumented exception through (:func:`judge` turns it into a finding).
    """

    name: str = ""
    covers: str = ""
    documented: tuple[str, ...] = ()  # what a rejection may be, for the report

    @abstractmethod
    def reset(self) -> None:
        """Forget all state: a fresh parser (after a hang, and before reproducing a finding)."""

    @abstractmethod
    def generate(self, rng: random.Random, mutator: Mutator, pool: OutcomePool[T]) -> T:
        """The next input: a valid one, a mutant of a valid one, or of one from ``pool``."""

    @abstractmethod
    def run(self, inp: T) -> str:
        """Feed ``inp`` to the parser and judge the outcome (see the class docstring)."""

    @abstractmethod
    def describe(self, inp: T) -> str:
        """``inp`` as text to paste into a reproducer (repr, hex)."""

    def shrink(self, inp: T) -> Iterator[T]:
        """Smaller variants of ``inp``, most promising first (default: none)."""
        return iter(())

    def close(self) -> None:
        """Release what the target holds (an event loop, a temporary directory); default: nothing."""


def _shrink_bytes(data: bytes) -> Iterator[bytes]:
    """``data`` with a chunk removed: halves first, down to single bytes, then bytes simplified."""
    n = len(data)
    size = max(1, n // 2)
    while True:
        for start in range(0, n, size):
            yield data[:start] + data[start + size:]
        if size == 1:
            break
        size = max(1, size // 2)
    for at in range(n):
        if data[at] not in (0x30, 0x00):
            yield data[:at] + (b"0" if 0x30 <= data[at] <= 0x39 else b"\x00") + data[at + 1:]


def _shrink_lines(data: bytes) -> Iterator[bytes]:
    lines = data.splitlines(keepends=True)
    n = len(lines)
    size = max(1, n // 2)
    while n > 1:
        for start in range(0, n, size):
            yield b"".join(lines[:start] + lines[start + size:])
        if size == 1:
            break
        size = max(1, size // 2)


def minimise(target: FuzzTarget[T], inp: T, signature: str, budget_s: float,
             watchdog: _CpuWatchdog | None = None) -> tuple[T, bool]:
    """A smaller input with the same finding signature, on a fresh target each try.

    Returns ``(input, reproduces)``: ``reproduces`` is False if ``inp`` alone, on a
    fresh target, does not give that finding (it needed the inputs before it).
    A hang is not minimised (each try would cost the limit). ``watchdog``, if
    given, interrupts a candidate that hangs.
    """

    def same(candidate: T) -> bool:
        target.reset()
        try:
            if watchdog is not None:
                watchdog.start()
            verdict = judge(target, candidate)
            if watchdog is not None:
                watchdog.stop()
        except InputTimeout:
            if watchdog is not None:
                watchdog.stop()
            return False
        return verdict.finding is not None and verdict.finding.signature == signature

    deadline = time.monotonic() + budget_s
    if signature.startswith("hang") or not same(inp):
        target.reset()
        return inp, signature.startswith("hang")
    best = inp
    improved = True
    while improved and time.monotonic() < deadline:
        improved = False
        for candidate in target.shrink(best):
            if time.monotonic() >= deadline:
                break
            if same(candidate):
                best, improved = candidate, True
                break
    target.reset()
    return best, True


# ======================================================================================== CAN codecs

CanInput = tuple[int, bytes, str]  # arbitration id, data, how the data is passed (bytes/bytearray/memoryview)
_DATA_TYPES: dict[str, Callable[[bytes], Any]] = {"bytes": bytes, "bytearray": bytearray, "memoryview": memoryview}


class CanProfile(ABC):
    """One CAN protocol profile: its codec, valid frames, and the consumers that take its frames off a bus.

    A second profile (a VESC codec, say) is a subclass of this and one more entry in :data:`CAN_PROFILES`.
    """

    name: str = ""
    covers: str = ""
    decode_errors: tuple[type[Exception], ...] = ()

    @abstractmethod
    def codec(self) -> Any:
        """The codec: ``decode(arbitration_id, data) -> message`` and ``encode(message) -> (id, data)``."""

    @abstractmethod
    def frame_ids(self) -> tuple[int, ...]:
        """The arbitration ids the profile defines."""

    @abstractmethod
    def valid_frame(self, rng: random.Random) -> tuple[int, bytes]:
        """A frame the codec encoded from a random valid message."""

    @abstractmethod
    def fix_up(self, arbitration_id: int, data: bytearray) -> None:
        """Make the frame's integrity field (CRC) right again after a mutation, if it has one."""

    @abstractmethod
    def new_consumers(self) -> Any:
        """Fresh state of the consumers (firmware and plant side)."""

    @abstractmethod
    def check_consumers(self, consumers: Any, arbitration_id: int, data: bytes, decoded: object | None) -> None:
        """Feed the frame to every consumer; raise :class:`OracleViolation` where one disagrees with ``decoded``."""


def _pick_float(rng: random.Random, low: float, high: float, lsb: float) -> float:
    r = rng.random()
    if r < 0.15:
        return rng.choice((low, high, 0.0, -0.0 if low < 0 else 0.0))
    return round(rng.uniform(low, high) / lsb) * lsb if r < 0.9 else rng.uniform(low, high)


class RobotProfile(CanProfile):
    """The reference robot bus, ``protocols/robot.dbc``: ``RobotCanCodec``, ``FirmwareFrames``, ``DriverPair``."""

    name = "robot"
    covers = ("CAN profile robot (protocols/robot.dbc): RobotCanCodec.decode, FirmwareFrames.accept (firmware), "
              "DriverPair.receive (plant)")
    decode_errors = (UnknownFrameError, FrameLengthError, FrameCrcError, SignalRangeError)

    def __init__(self) -> None:
        self._codec = RobotCanCodec.load_file()
        ids = self._codec.ids
        self._ids = (ids.sync, ids.motor_voltage_cmd, ids.wheel_feedback_right, ids.wheel_feedback_left,
                     ids.driver_status_right, ids.driver_status_left)
        self._crc_ids = frozenset(self._ids) - {ids.sync}
        self._now_ns = 0

    def codec(self) -> RobotCanCodec:
        return self._codec

    def frame_ids(self) -> tuple[int, ...]:
        return self._ids

    def valid_frame(self, rng: random.Random) -> tuple[int, bytes]:
        kind = rng.randrange(4)
        counter = rng.randrange(256)
        message: Sync | VoltageCommand | WheelFeedback | DriverStatus
        if kind == 0:
            message = Sync(rng.choice((0, 1, 0xFFFF_FFFF, rng.randrange(2**32))), rng.randrange(2**32))
        elif kind == 1:
            message = VoltageCommand(_pick_float(rng, -32.768, 32.767, 0.001), _pick_float(rng, -32.768, 32.767, 0.001),
                                     counter, _chance(rng, 0.8))
        elif kind == 2:
            counts = rng.choice((0, -(2**31), 2**31 - 1, rng.randrange(-(2**31), 2**31)))
            message = WheelFeedback(rng.choice((Wheel.RIGHT, Wheel.LEFT)), counts,
                                    _pick_float(rng, -32.768, 32.767, 0.001), counter)
        else:
            message = DriverStatus(rng.choice((Wheel.RIGHT, Wheel.LEFT)), rng.choice(list(DriverState)),
                                   DriverFault(rng.randrange(16)), _pick_float(rng, 0.0, 655.35, 0.01),
                                   rng.choice((0, 0xFFFF, rng.randrange(0x10000))), counter)
        return self._codec.encode(message)

    def fix_up(self, arbitration_id: int, data: bytearray) -> None:
        if arbitration_id in self._crc_ids and data:
            data[-1] = crc8_sae_j1850(data[:-1])

    def new_consumers(self) -> tuple[FirmwareFrames, DriverPair]:
        return FirmwareFrames(self._codec), DriverPair(self._codec, DriverConfig(bus_voltage_v=12.0))

    def check_consumers(self, consumers: tuple[FirmwareFrames, DriverPair], arbitration_id: int, data: bytes,
                        decoded: object | None) -> None:
        frames, drivers = consumers
        command_id = self._codec.ids.motor_voltage_cmd
        got = frames.accept(arbitration_id, data)
        if arbitration_id == command_id:
            if got is not None:
                raise OracleViolation("FirmwareFrames.accept", f"took its own voltage command as feedback: {got!r}")
        elif got != decoded:
            raise OracleViolation("FirmwareFrames.accept", f"returned {got!r} where decode gives {decoded!r}")
        self._now_ns += 1_000_000
        valid = drivers.receive(arbitration_id, data, self._now_ns)
        if valid is not True and valid is not False:
            raise OracleViolation("DriverPair.receive", f"returned {valid!r}, not a bool")
        if valid and (arbitration_id != command_id or decoded is None):
            raise OracleViolation("DriverPair.receive", "took a frame that is not a valid voltage command")


class VescProfile(CanProfile):
    """The VESC bus, ``protocols/vesc.dbc``: ``VescCanCodec``, ``VescFirmwareFrames``, ``VescPair``."""

    name = "vesc"
    covers = ("CAN profile vesc (protocols/vesc.dbc): VescCanCodec.decode, VescFirmwareFrames.accept (firmware), "
              "VescPair.receive (plant)")
    decode_errors = (UnknownFrameError, FrameLengthError, SignalRangeError)

    def __init__(self) -> None:
        self._codec = VescCanCodec.load_file()
        ids = self._codec.ids
        self._ids = (ids.sync, ids.set_duty_right, ids.set_duty_left, ids.status_right, ids.status_left,
                     ids.status_4_right, ids.status_4_left, ids.status_5_right, ids.status_5_left)
        self._now_ns = 0

    def codec(self) -> VescCanCodec:
        return self._codec

    def frame_ids(self) -> tuple[int, ...]:
        return self._ids

    def valid_frame(self, rng: random.Random) -> tuple[int, bytes]:
        kind = rng.randrange(5)
        wheel = rng.choice((Wheel.RIGHT, Wheel.LEFT))
        int32 = rng.choice((0, -(2**31), 2**31 - 1, rng.randrange(-(2**31), 2**31)))
        message: Sync | SetDuty | VescStatus | VescStatus4 | VescStatus5
        if kind == 0:
            message = Sync(rng.choice((0, 1, 0xFFFF_FFFF, rng.randrange(2**32))), rng.randrange(2**32))
        elif kind == 1:
            message = SetDuty(wheel, _pick_float(rng, -1.0, 1.0, 1e-5))
        elif kind == 2:
            message = VescStatus(wheel, int32, _pick_float(rng, -3276.8, 3276.7, 0.1),
                                 _pick_float(rng, -1.0, 1.0, 1e-3))
        elif kind == 3:
            temp_fet, temp_motor, current_in = (_pick_float(rng, -3276.8, 3276.7, 0.1) for _ in range(3))
            message = VescStatus4(wheel, temp_fet, temp_motor, current_in, _pick_float(rng, -655.36, 655.34, 0.02))
        else:
            message = VescStatus5(wheel, int32, _pick_float(rng, -3276.8, 3276.7, 0.1))
        return self._codec.encode(message)

    def fix_up(self, arbitration_id: int, data: bytearray) -> None:
        """The VESC protocol has no CRC: nothing to repair."""

    def new_consumers(self) -> tuple[VescFirmwareFrames, VescPair]:
        return (VescFirmwareFrames(self._codec, 20.0, 7, 12.0, 0.95),
                VescPair(self._codec, VescConfig(bus_voltage_v=12.0, gear_ratio=20.0)))

    def check_consumers(self, consumers: tuple[VescFirmwareFrames, VescPair], arbitration_id: int, data: bytes,
                        decoded: object | None) -> None:
        frames, vescs = consumers
        commands = self._codec.ids.commands
        got = frames.accept(arbitration_id, data)
        if arbitration_id in commands:
            if got is not None:
                raise OracleViolation("VescFirmwareFrames.accept", f"took its own SET_DUTY as feedback: {got!r}")
        elif got != decoded:
            raise OracleViolation("VescFirmwareFrames.accept", f"returned {got!r} where decode gives {decoded!r}")
        self._now_ns += 1_000_000
        valid = vescs.receive(arbitration_id, data, self._now_ns)
        if valid is not True and valid is not False:
            raise OracleViolation("VescPair.receive", f"returned {valid!r}, not a bool")
        if valid and (arbitration_id not in commands or decoded is None):
            raise OracleViolation("VescPair.receive", "took a frame that is not a valid SET_DUTY")
        right, left = vescs.output(self._now_ns)
        limit = 0.95 * 12.0 + 1e-9
        if not (abs(right) <= limit and abs(left) <= limit):
            raise OracleViolation("VescPair.output", f"applies {right!r}, {left!r} V, beyond the duty limit")


CAN_PROFILES: dict[str, Callable[[], CanProfile]] = {"robot": RobotProfile, "vesc": VescProfile}
"""Every CAN profile to fuzz, by name, one target each (``can-<name>``): a new codec is one more entry."""


class CanTarget(FuzzTarget[CanInput]):
    """A CAN profile's decoder and consumers, fed frames off a bus (see the module docstring)."""

    def __init__(self, profile: CanProfile) -> None:
        self.profile = profile
        self.name = f"can-{profile.name}"
        self.covers = profile.covers
        self.documented = tuple(error.__name__ for error in profile.decode_errors)
        self._codec = profile.codec()
        self._ids = profile.frame_ids()
        self._consumers = profile.new_consumers()

    def reset(self) -> None:
        self._consumers = self.profile.new_consumers()

    def generate(self, rng: random.Random, mutator: Mutator, pool: OutcomePool[CanInput]) -> CanInput:
        base = pool.pick(rng) if _chance(rng, 0.4) else None
        arbitration_id, data = (base[0], base[1]) if base is not None else self.profile.valid_frame(rng)
        if base is None and _chance(rng, 0.1):
            return arbitration_id, data, "bytes"
        if _chance(rng, 0.2):
            arbitration_id = self._mutate_id(rng, arbitration_id)
        if _chance(rng, 0.9):
            data = mutator.mutate(data, max_len=rng.choice((8, 8, 8, 16, 64)))
        if _chance(rng, 0.5):
            fixed = bytearray(data)
            self.profile.fix_up(arbitration_id, fixed)
            data = bytes(fixed)
        kind = "bytes" if _chance(rng, 0.8) else rng.choice(("bytearray", "memoryview"))
        return arbitration_id, data, kind

    def _mutate_id(self, rng: random.Random, arbitration_id: int) -> int:
        r = rng.random()
        if r < 0.4:
            return rng.choice(self._ids)
        if r < 0.6:
            return arbitration_id + rng.choice((-1, 1))
        if r < 0.8:
            return rng.randrange(0x800)
        if r < 0.95:
            return rng.randrange(0x2000_0000)
        return rng.choice((-1, 2**29, 2**32, 2**64, -(2**63)))

    def run(self, inp: CanInput) -> str:
        arbitration_id, data, kind = inp
        codec = self._codec
        decoded, error = expect(self.profile.decode_errors, codec.decode, arbitration_id, _DATA_TYPES[kind](data))
        if error is None:
            try:
                again_id, again = codec.encode(decoded)
            except Exception as exc:
                raise OracleViolation("decoded values re-encode", f"{decoded!r} does not encode: {exc!r}") from exc
            if again_id != arbitration_id or codec.decode(again_id, again) != decoded:
                raise OracleViolation("decoded values re-encode",
                                      f"{decoded!r} encodes to 0x{again_id:X} {again.hex()}, which decodes otherwise")
        self.profile.check_consumers(self._consumers, arbitration_id, bytes(data), decoded)
        return ACCEPTED if error is None else rejected(error)

    def describe(self, inp: CanInput) -> str:
        arbitration_id, data, kind = inp
        return f"arbitration_id=0x{arbitration_id:X}, data={kind}(bytes.fromhex({bytes(data).hex()!r}))"

    def shrink(self, inp: CanInput) -> Iterator[CanInput]:
        arbitration_id, data, kind = inp
        if kind != "bytes":
            yield arbitration_id, data, "bytes"
        for smaller in _shrink_bytes(data):
            yield arbitration_id, smaller, kind


# ======================================================================================== neighbour payload

NeighbourInput = tuple[str, bytes, str]  # key expression, payload, how the payload is passed
_KEY_SEGMENTS = ("0", "1", "255", "256", "-1", "-0", "00", "007", "+1", "1_0", " 1", "1 ", "\u0663", "\u00b2",
                 "*", "**", "$*", "", "4294967296", "9" * 40, "state", "alive", "ready", "robot", "cell",
                 "formation", "v1", "v2", "\udcff", "\x00")


class NeighbourTarget(FuzzTarget[NeighbourInput]):
    """A neighbour-state sample: its key through ``robot_id_from_key``, its payload through ``unpack_state``."""

    name = "neighbour"
    covers = ("neighbour state sample: protocols.neighbour.robot_id_from_key (key expression) and unpack_state "
              "(96-byte payload, with the key's robot id)")
    documented = ("KeyExpressionError", "PayloadError")
    _ERRORS = (KeyExpressionError, PayloadError)

    def reset(self) -> None:
        pass

    @staticmethod
    def _float(rng: random.Random) -> float:
        r = rng.random()
        if r < 0.1:
            return rng.choice((0.0, -0.0, 5e-324, 1.7976931348623157e308, -1e300, 1e-300))
        return rng.uniform(-100.0, 100.0) if r < 0.9 else rng.uniform(-1e12, 1e12)

    def _payload(self, rng: random.Random, robot_id: int) -> bytes:
        f = [self._float(rng) for _ in range(10)]
        state = NeighbourState(robot_id, rng.choice((0, 2**32 - 1, rng.randrange(2**32))),
                               rng.choice((0, -(2**63), 2**63 - 1, rng.randrange(-(2**62), 2**62))),
                               f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8], f[9],
                               NeighbourStatus(rng.randrange(32)))
        return pack_state(state)

    @staticmethod
    def _key(rng: random.Random, robot_id: int) -> str:
        r = rng.random()
        if r < 0.6:
            return state_key(robot_id, (rng.randint(-1000, 1000), rng.randint(-1000, 1000)))
        return liveliness_key(robot_id) if r < 0.8 else ready_key(robot_id)

    @staticmethod
    def _mutate_key(rng: random.Random, mutator: Mutator, key: str) -> str:
        parts = key.split("/")
        for _ in range(mutator.rounds()):
            r = rng.random()
            if r < 0.5 and parts:
                parts[rng.randrange(len(parts))] = rng.choice(_KEY_SEGMENTS)
            elif r < 0.6 and parts:
                del parts[rng.randrange(len(parts))]
            elif r < 0.7:
                parts.insert(rng.randint(0, len(parts)), rng.choice(_KEY_SEGMENTS))
            else:
                raw = mutator.mutate("/".join(parts).encode("utf-8", "surrogatepass"), max_len=256, rounds=1)
                parts = raw.decode("utf-8", "replace").split("/")
        return "/".join(parts)

    def generate(self, rng: random.Random, mutator: Mutator, pool: OutcomePool[NeighbourInput]) -> NeighbourInput:
        base = pool.pick(rng) if _chance(rng, 0.3) else None
        if base is None:
            robot_id = rng.randrange(MAX_ROBOT_ID + 1)
            key_id = robot_id if _chance(rng, 0.8) else rng.randrange(MAX_ROBOT_ID + 1)
            key, payload = self._key(rng, key_id), self._payload(rng, robot_id)
            if _chance(rng, 0.15):
                return key, payload, "bytes"
        else:
            key, payload = base[0], base[1]
        if _chance(rng, 0.4):
            key = self._mutate_key(rng, mutator, key)
        if _chance(rng, 0.7):
            payload = mutator.mutate(payload, max_len=rng.choice((96, 96, 96, 200)))
        return key, payload, "bytes" if _chance(rng, 0.8) else rng.choice(("bytearray", "memoryview"))

    def run(self, inp: NeighbourInput) -> str:
        key, payload, kind = inp
        robot_id, key_error = expect(self._ERRORS, robot_id_from_key, key)
        if key_error is None:
            assert robot_id is not None
            self._check_canonical(key, robot_id)
        state, payload_error = expect(self._ERRORS, unpack_state, _DATA_TYPES[kind](payload), robot_id)
        if payload_error is None:
            assert state is not None
            again = pack_state(state)
            if again != bytes(payload):
                raise OracleViolation("payload round trip", f"re-packs to {again.hex()}")
        if key_error is not None:
            return rejected(key_error)
        return ACCEPTED if payload_error is None else rejected(payload_error)

    @staticmethod
    def _check_canonical(key: str, robot_id: int) -> None:
        if not isinstance(robot_id, int) or not 0 <= robot_id <= MAX_ROBOT_ID:
            raise OracleViolation("robot_id_from_key", f"returned {robot_id!r}")
        if key in (liveliness_key(robot_id), ready_key(robot_id)):
            return
        parts = key.split("/")
        try:
            canonical = state_key(robot_id, (int(parts[3]), int(parts[4]))) if len(parts) == 8 else None
        except ValueError:
            canonical = None
        if key != canonical:
            raise OracleViolation("robot_id_from_key", f"accepted {key!r} (robot {robot_id}), not a canonical key")

    def describe(self, inp: NeighbourInput) -> str:
        key, payload, kind = inp
        return f"key={key!r}, payload={kind}(bytes.fromhex({payload.hex()!r}))"

    def shrink(self, inp: NeighbourInput) -> Iterator[NeighbourInput]:
        key, payload, kind = inp
        for smaller in _shrink_bytes(payload):
            yield key, smaller, kind
        for at in range(len(key)):
            yield key[:at] + key[at + 1:], payload, kind


# ======================================================================================== MAVLink vehicle

MavlinkInput = tuple[int, bytes, float]  # vehicle index, datagram, simulated time step before it [s]
_SYSTEM_ID = 1
_SIGNING_KEY = bytes(range(32))
_WRONG_KEY = bytes(range(1, 33))
_VEHICLES = ("leader", "follower", "leader, signed")
_PARAMS = ("FORM_K1", "FORM_K2", "FORM_K3", "FORM_K4", "FORM_IOTA_A", "FORM_XI_W", "FORM_CURR_LIM")
_HANDLED = ("HEARTBEAT", "RADIO_STATUS", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST",
            "PARAM_REQUEST_READ", "PARAM_SET", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
            "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL", "MISSION_ACK",
            "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
_MSG_CLASSES = {cls.msgname: cls for cls in mav.mavlink_map.values()}
_ALL_CLASSES = tuple(sorted(mav.mavlink_map.values(), key=lambda cls: cls.id))
_COMMANDS = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_REQUEST_MESSAGE,
             mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_DO_REPOSITION,
             mav.MAV_CMD_NAV_WAYPOINT, 0, 65535)
_ORIGIN = (47.397742, 8.545594)
# MAVLink's rejection counters, in the order an input's outcome is named by (the first that grew).
_MAVLINK_REJECTIONS = ("parse_errors", "unknown_messages", "refused_unsigned", "bad_signature", "not_for_us",
                       "unknown_commands", "param_unknown", "param_refused", "mission_errors", "guided_refused",
                       "ignored")
_INT_RANGES = {"uint8_t": (0, 0xFF), "int8_t": (-0x80, 0x7F), "uint16_t": (0, 0xFFFF), "int16_t": (-0x8000, 0x7FFF),
               "uint32_t": (0, 0xFFFF_FFFF), "int32_t": (-(2**31), 2**31 - 1), "uint64_t": (0, 2**64 - 1),
               "int64_t": (-(2**63), 2**63 - 1)}


def _fits(value: object, ftype: str, length: int) -> bool:
    """Whether a hinted value suits a field of that type (the hints go by field name only)."""
    if ftype == "char":
        return isinstance(value, bytes) and len(value) <= max(length, 1)
    if length:
        return False
    if ftype in ("float", "double"):
        return isinstance(value, float)
    bounds = _INT_RANGES[ftype]
    return isinstance(value, int) and bounds[0] <= value <= bounds[1]


def _param_table() -> ParameterTable:
    return ParameterTable([ParamSpec(name, 1.0, 0.001, 100.0) for name in _PARAMS])


def _field_hints(rng: random.Random) -> dict[str, Callable[[], Any]]:
    """Values that reach past a handler's first checks, by field name."""
    choice = rng.choice
    lat, lon = _ORIGIN

    def coordinate() -> float:
        return choice((0.0, 1.0, -5.0, 20000.0, lat, lon, lat + 0.001, lon - 0.001, 91.0, 181.0, *INTERESTING_FLOAT32))

    return {
        "target_system": lambda: choice((_SYSTEM_ID, _SYSTEM_ID, _SYSTEM_ID, 0, 0, 2, 255)),
        "target_component": lambda: choice((1, 1, 0, 190, 25)),
        "command": lambda: choice(_COMMANDS),
        "param1": lambda: choice((0.0, 1.0, 2.0, -1.0, 129.0, 217.0, 0.0, 33.0, 148.0, 30.0, 0.5,
                                  *INTERESTING_FLOAT32)),
        "param2": lambda: choice((0.0, 1.0, 4.0, 10.0, 15.0, 11.0, -1.0, 1000.0, 3600e6, 3.7e9, 2.5,
                                  *INTERESTING_FLOAT32)),
        "param5": coordinate, "param6": coordinate,
        "base_mode": lambda: choice((1, 129, 0, 255, 217, 128)),
        "custom_mode": lambda: choice((4, 10, 15, 0, 11, 2**32 - 1)),
        "param_id": lambda: choice((*(p.encode() for p in _PARAMS), b"UNKNOWN", b"", b"X" * 16, b"\xff\xfe",
                                    b"FORM_K1\x00junk")),
        "param_index": lambda: choice((-1, -1, 0, 1, len(_PARAMS) - 1, len(_PARAMS), 32767, -32768)),
        "param_value": lambda: choice((0.001, 100.0, 50.0, 1.0, 0.1, 100.00001, 0.0009, *INTERESTING_FLOAT32)),
        "count": lambda: choice((0, 1, 2, 3, MAX_MISSION_ITEMS, MAX_MISSION_ITEMS + 1, 65535)),
        "seq": lambda: choice((0, 0, 1, 2, 3, 65535)),
        "mission_type": lambda: choice((0, 0, 0, 0, 1, 2, 255)),
        "frame": lambda: choice((mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 2, 255)),
        "coordinate_frame": lambda: choice((mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_GLOBAL_INT, 5, 0, 3, 11)),
        "type_mask": lambda: choice((0, 0, 0xFFF, 1, 2, 3, 0x0FF8)),
        "lat_int": lambda: choice((int(lat * 1e7), int(lat * 1e7) + 1000, 900_000_000, -(2**31), 2**31 - 1, 0)),
        "lon_int": lambda: choice((int(lon * 1e7), int(lon * 1e7) - 1000, 1_800_000_000, -(2**31), 2**31 - 1, 0)),
        "command_type": lambda: choice((0, 1)),
    }


class MavlinkTarget(FuzzTarget[MavlinkInput]):
    """``MavlinkVehicle.receive`` of a leader, a follower and a signed leader (see the module docstring)."""

    name = "mavlink"
    covers = ("MAVLink vehicle: firmware_py.mavlink_vehicle.MavlinkVehicle.receive of ground-station datagrams "
              "(pymavlink parses, the vehicle handles): a leader, a follower, a leader with signing")
    documented = ("never raises: refusals counted in stats", *(f"stats.{name}" for name in _MAVLINK_REJECTIONS))

    def __init__(self) -> None:
        self._stations = {key: self._station(key) for key in (None, _SIGNING_KEY, _WRONG_KEY)}
        self._hints: dict[str, Callable[[], Any]] | None = None
        self._hints_rng: random.Random | None = None
        self.reset()

    def reset(self) -> None:
        configs = (MavlinkConfig(_SYSTEM_ID, is_leader=True), MavlinkConfig(_SYSTEM_ID, is_leader=False),
                   MavlinkConfig(_SYSTEM_ID, is_leader=True, signing_key=_SIGNING_KEY))
        self._vehicles = [MavlinkVehicle(config, _param_table()) for config in configs]
        self._checkers = [self._checker(config.signing_key) for config in configs]
        self._t_s = 0.0

    @staticmethod
    def _station(key: bytes | None) -> mav.MAVLink:
        station = mav.MAVLink(None, 255, 190)
        if key is not None:
            station.signing.secret_key = key
            station.signing.link_id = 1
            station.signing.sign_outgoing = True
        return station

    @staticmethod
    def _checker(key: bytes | None) -> mav.MAVLink:
        checker = mav.MAVLink(None, 255, 190)
        checker.robust_parsing = True
        if key is not None:
            checker.signing.secret_key = key
        return checker

    # ---------------------------------------------------------------------------------------- generation

    def _value(self, rng: random.Random, ftype: str, length: int) -> Any:
        if ftype == "char":
            r = rng.random()
            size = max(length, 1)
            if r < 0.5:
                text = rng.choice((*(p.encode() for p in _PARAMS), b"hello", b"", b"\xff" * size))
            else:
                text = bytes(rng.randrange(256) for _ in range(rng.randint(0, size)))
            return text[:size] if length else text[:1].ljust(1, b"a")
        if length:
            return [self._value(rng, ftype, 0) for _ in range(length)]
        if ftype in ("float", "double"):
            return rng.choice(INTERESTING_FLOAT32 if ftype == "float" else INTERESTING_DOUBLES) \
                if _chance(rng, 0.4) else rng.uniform(-1e4, 1e4)
        low, high = _INT_RANGES[ftype]
        r = rng.random()
        if r < 0.3:
            return rng.choice((low, high, 0, 1, max(low, -1)))
        return rng.randint(low, high) if r < 0.6 else rng.randint(max(low, -300), min(high, 300))

    def _message(self, rng: random.Random) -> mav.MAVLink_message:
        cls = _MSG_CLASSES[rng.choice(_HANDLED)] if _chance(rng, 0.85) else rng.choice(_ALL_CLASSES)
        if self._hints_rng is not rng:
            self._hints, self._hints_rng = _field_hints(rng), rng
        hints = self._hints
        assert hints is not None
        values = []
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # in wire order
        for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):  # in argument order
            length = lengths[name]
            hint = hints.get(name)
            if hint is not None and _chance(rng, 0.85):
                value = hint()
                values.append(value if _fits(value, ftype, length) else self._value(rng, ftype, length))
            else:
                values.append(self._value(rng, ftype, length))
        return cls(*values)

    def _pack(self, rng: random.Random, message: mav.MAVLink_message, vehicle: int) -> bytes:
        r = rng.random()
        key = (_SIGNING_KEY if r < 0.75 else _WRONG_KEY if r < 0.85 else None) if vehicle == 2 else \
            (None if r < 0.9 else _SIGNING_KEY)
        station = self._stations[key]
        station.seq = rng.randrange(256)
        if key is not None:
            station.signing.timestamp = max(station.signing.timestamp, round(self._t_s * 1e5) + 1)
        try:
            return bytes(message.pack(station, force_mavlink1=_chance(rng, 0.15)))
        except Exception:  # a value pymavlink cannot pack (this generator's limit, not the vehicle's)
            return bytes(station.heartbeat_encode(6, 8, 0, 0, 0).pack(station))

    @staticmethod
    def _fix_crc(data: bytearray) -> None:
        """Recompute the MAVLink CRC of the message at the start of ``data`` (after a mutation)."""
        if len(data) < 8:
            return
        if data[0] == mav.PROTOCOL_MARKER_V2 and len(data) >= 12:
            header, msg_id = 10, data[7] | data[8] << 8 | data[9] << 16
        elif data[0] == mav.PROTOCOL_MARKER_V1:
            header, msg_id = 6, data[5]
        else:
            return
        end = header + data[1]
        cls = mav.mavlink_map.get(msg_id)
        if cls is None or len(data) < end + 2:
            return
        crc = mav.x25crc(bytes(data[1:end]))
        crc.accumulate(bytes((cls.crc_extra,)))
        data[end:end + 2] = struct.pack("<H", crc.crc)

    def generate(self, rng: random.Random, mutator: Mutator, pool: OutcomePool[MavlinkInput]) -> MavlinkInput:
        dt = 0.02 if _chance(rng, 0.97) else rng.choice((0.0, 1.5, 6.0))
        base = pool.pick(rng) if _chance(rng, 0.2) else None
        if base is not None:
            data = mutator.mutate(base[1], max_len=600)
            if _chance(rng, 0.4):
                fixed = bytearray(data)
                self._fix_crc(fixed)
                data = bytes(fixed)
            return base[0], data, dt
        vehicle = rng.randrange(len(_VEHICLES))
        packets = [self._pack(rng, self._message(rng), vehicle) for _ in range(rng.choice((1, 1, 1, 2, 3)))]
        if _chance(rng, 0.35):
            at = rng.randrange(len(packets))
            mutated = bytearray(mutator.mutate(packets[at], max_len=300))
            if _chance(rng, 0.6):
                self._fix_crc(mutated)
            packets[at] = bytes(mutated)
        if _chance(rng, 0.05):
            packets.append(bytes(rng.randrange(256) for _ in range(rng.randint(1, 64))))
        return vehicle, b"".join(packets), dt

    # ---------------------------------------------------------------------------------------- the oracle

    def run(self, inp: MavlinkInput) -> str:
        index, datagram, dt = inp
        vehicle = self._vehicles[index]
        before = dict(vars(vehicle.stats))
        self._t_s += dt
        replies = vehicle.receive(datagram, self._t_s)  # documented never to raise on the datagram
        after = vars(vehicle.stats)
        if after["handler_errors"] != before["handler_errors"]:
            raise OracleViolation("stats.handler_errors stays 0",
                                  "a handler raised on a value no handler anticipated (counted in handler_errors)")
        self._check_replies(index, replies)
        self._check_actions(index, vehicle.take_actions())
        for name in _MAVLINK_REJECTIONS:
            if after[name] != before[name]:
                return rejected(f"stats.{name}")
        return ACCEPTED if after["received"] != before["received"] else rejected("nothing parsed")

    def _check_replies(self, index: int, replies: object) -> None:
        if not isinstance(replies, list):
            raise OracleViolation("replies", f"receive returned {type(replies).__name__}, not a list")
        checker = self._checkers[index]
        for reply in replies:
            if not isinstance(reply, bytes):
                raise OracleViolation("replies", f"a reply is {type(reply).__name__}, not bytes")
            checker.buf, checker.buf_index = bytearray(), 0
            checker.expected_length = mav.HEADER_LEN_V1 + 2
            try:
                messages = checker.parse_buffer(reply) or []
            except mav.MAVError as exc:
                raise OracleViolation("replies", f"reply {reply.hex()} does not parse: {exc}") from exc
            if len(messages) != 1 or isinstance(messages[0], mav.MAVLink_bad_data) or checker.buf_len():
                raise OracleViolation("replies", f"reply {reply.hex()} is not one valid message: {messages!r}")
            if self._vehicles[index].config.signing_key is not None and reply[0] == mav.PROTOCOL_MARKER_V2 \
                    and not reply[2] & mav.MAVLINK_IFLAG_SIGNED:
                raise OracleViolation("replies", f"unsigned reply {reply.hex()} with signing on")

    def _check_actions(self, index: int, actions: list[Any]) -> None:
        vehicle = self._vehicles[index]
        leader = vehicle.config.is_leader
        for action in actions:
            if isinstance(action, Arm):
                ok = isinstance(action.armed, bool)
            elif isinstance(action, SetMode):
                ok = isinstance(action.mode, Mode) and (leader or action.mode is not Mode.GUIDED)
            elif isinstance(action, ParamChanged):
                spec = vehicle.params.spec(action.name)
                ok = math.isfinite(action.value) and spec.minimum <= action.value <= spec.maximum
            elif isinstance(action, MissionUploaded):
                ok = leader and len(action.waypoints) <= MAX_MISSION_ITEMS and all(
                    math.isfinite(x) and math.isfinite(y) and max(abs(x), abs(y)) <= MAX_WAYPOINT_RANGE_M
                    for x, y in action.waypoints)
            elif isinstance(action, GuidedTarget):
                ok = leader and math.isfinite(action.x_m) and math.isfinite(action.y_m) and max(
                    abs(action.x_m), abs(action.y_m)) <= MAX_WAYPOINT_RANGE_M
            else:
                ok = False
            if not ok:
                raise OracleViolation("actions", f"{_VEHICLES[index]} queued {action!r}")

    def describe(self, inp: MavlinkInput) -> str:
        index, datagram, dt = inp
        return (f"vehicle={index} ({_VEHICLES[index]}), {dt:g} s after the previous input, "
                f"datagram=bytes.fromhex({datagram.hex()!r})")

    def shrink(self, inp: MavlinkInput) -> Iterator[MavlinkInput]:
        index, datagram, dt = inp
        for smaller in _shrink_bytes(datagram):
            yield index, smaller, dt


# ======================================================================================== scenario loader

ScenarioInput = tuple[bytes, bool]  # file content, whether it goes through load_scenario (a file)
_TOML_VALUES = ("0", "-1", "1", "2", "0.0", "-0.0", "1e-9", "1e9", "1e308", "1e309", "inf", "-inf", "nan", "+nan",
                "9223372036854775807", "9223372036854775808", "3600.0001", '""', '"x"', '"circle"', '"line"',
                '"waypoints"', '"lemniscate"', '"fuzzy_dsc"', '"desai_lpsi"', '"leader"', '"world"', "true", "false",
                "[]", "[0.0]", "[0.0, 0.0]", "[0.0, 0.0, 0.0]", "[[0.0, 0.0]]", "[[0.0, 0.0], [1.0, 1.0]]",
                '[1, "a"]', "[true, 1.0]", "{}", "{x = 1}", "1979-05-27T07:32:00Z", "07:32:00", "0x7f", "0o17",
                "0b1", "1_000", "'''multi\nline'''", '"\\u00e9"', '"00"' * 40, "64", "65", "254", "255", "256",
                '"' + "ab" * 40 + '"', "0.001", "10000.0", "1e-320")
_PATHOLOGICAL = ("9" * 4400, "1" + "0" * 400, "-" + "9" * 400, "[" * 1200 + "]" * 1200, "{a=" * 400 + "1" + "}" * 400,
                 "1" + "0" * 310 + ".0")
_KEY_LINE = re.compile(r"^(\s*[A-Za-z0-9_.\"-]+\s*=\s*)(.*?)(\s*#.*)?$")
_NUMBER = re.compile(r"^[-+]?(\d[\d_]*)?(\.\d+)?([eE][-+]?\d+)?$")


class ScenarioTarget(FuzzTarget[ScenarioInput]):
    """``parse_scenario`` / ``load_scenario`` of TOML mutants of the shipped scenarios."""

    name = "scenario"
    covers = ("scenario loader: runtime.scenario.parse_scenario of TOML text, load_scenario of a file (every "
              "non-UTF-8 input and some others), mutants of runtime/scenarios/*.toml and their resolved forms")
    documented = ("ScenarioError",)

    def __init__(self) -> None:
        folder = ROOT / "runtime" / "scenarios"
        shipped = [path.read_bytes() for path in sorted(folder.glob("*.toml"))]
        resolved = [parse_scenario(text.decode("utf-8")).to_toml().encode("utf-8") for text in shipped]
        uncommented = [self._uncomment(text) for text in shipped]
        # Without their comments the files parse twice as fast (tomllib is pure Python): mostly those.
        bare = [b"\n".join(line for line in text.splitlines() if not line.lstrip().startswith(b"#"))
                for text in (*shipped, *uncommented)]
        self.seeds = [*shipped, *resolved, *uncommented, *bare, *bare, *resolved]
        self._lines = [line for text in self.seeds for line in text.decode("utf-8").splitlines()]
        self._dir = tempfile.TemporaryDirectory(prefix="fuzz-scenario-")
        self._path = Path(self._dir.name) / "scenario.toml"

    def close(self) -> None:
        self._dir.cleanup()

    @staticmethod
    def _uncomment(text: bytes) -> bytes:
        """The optional sections that the shipped files show commented out, uncommented."""
        out = []
        for line in text.decode("utf-8").splitlines():
            stripped = line.lstrip("# ")
            if line.startswith("# ") and (stripped.startswith("[") or _KEY_LINE.match(stripped)) \
                    and "no default" not in line:
                line = stripped
            out.append(line)
        return "\n".join(out).encode("utf-8")

    def reset(self) -> None:
        pass

    def _value(self, rng: random.Random, old: str) -> str:
        r = rng.random()
        if r < 0.02:
            return rng.choice(_PATHOLOGICAL)
        if r < 0.5 and _NUMBER.match(old.strip()) and old.strip():
            try:
                number = float(old.strip().replace("_", ""))
            except ValueError:
                return rng.choice(_TOML_VALUES)
            ops: tuple[Callable[[float], object], ...] = (
                lambda v: v * 10, lambda v: v / 10, lambda v: -v, lambda v: v + 1, lambda v: v - 1,
                lambda v: math.nextafter(v, math.inf), lambda v: math.nextafter(v, -math.inf), lambda v: 0,
                lambda v: int(v) if math.isfinite(v) else 0, lambda v: v * 1000, lambda v: v / 1000)
            value = rng.choice(ops)(number)
            return repr(value) if isinstance(value, float) and math.isfinite(value) else str(value)
        if r < 0.6 and old.startswith("["):
            return old.replace("[", "[[", 1) + "]" if _chance(rng, 0.5) else old.rstrip("]") + ", 0.0]"
        return rng.choice(_TOML_VALUES)

    def _mutate_lines(self, rng: random.Random, lines: list[str]) -> None:
        op = rng.randrange(11)
        at = rng.randrange(len(lines)) if lines else 0
        if op <= 3 and lines:  # change a value
            candidates = [i for i, line in enumerate(lines)
                          if _KEY_LINE.match(line) and not line.lstrip().startswith("#")]
            if candidates:
                i = rng.choice(candidates)
                match = _KEY_LINE.match(lines[i])
                assert match is not None
                lines[i] = match.group(1) + self._value(rng, match.group(2))
        elif op == 4 and lines:
            del lines[at]
        elif op == 5 and lines:
            lines.insert(at, lines[rng.randrange(len(lines))])
        elif op == 6:
            lines.insert(at, rng.choice(self._lines))
        elif op == 7:  # an unknown key, or a near miss of a known one
            known = [m.group(1).split("=")[0].strip() for m in map(_KEY_LINE.match, lines) if m]
            name = rng.choice(known) if known else "name"
            if name and _chance(rng, 0.7):
                cut = rng.randrange(len(name))
                name = name[:cut] + name[cut + 1:]
            lines.insert(at, f"{name or 'zz'} = {rng.choice(_TOML_VALUES)}")
        elif op == 8:  # another table, or another follower (a copy of one, perturbed below)
            header = rng.choice(("[[followers]]", "[geometry]", "[gains]", "[leader]", "[leader_path]", "[robot]",
                                 "[mavlink]", "[firmware]", "[baseline]", "[nosuch]", "[[gains]]", "[followers]"))
            block = [header]
            if header == "[[followers]]":
                block += [f"parent = {rng.choice((0, 0, 1, 2, 3, 9, -1))}",
                          f"slot_m = [{rng.uniform(-3, 3):.3f}, {rng.uniform(-3, 3):.3f}]",
                          f"initial_pose = [{rng.uniform(-5, 5):.3f}, {rng.uniform(-5, 5):.3f}, "
                          f"{rng.uniform(-3, 3):.2f}]"]
            lines[at:at] = block
        elif op == 9 and lines:
            other = rng.randrange(len(lines))
            lines[at], lines[other] = lines[other], lines[at]
        elif lines:  # a header renamed or removed: its keys join the table before it
            headers = [i for i, line in enumerate(lines) if line.startswith("[")]
            if headers:
                i = rng.choice(headers)
                lines[i] = "" if _chance(rng, 0.5) else lines[i].replace("]", "x]", 1)

    def generate(self, rng: random.Random, mutator: Mutator, pool: OutcomePool[ScenarioInput]) -> ScenarioInput:
        base = pool.pick(rng) if _chance(rng, 0.4) else None
        data = base[0] if base is not None else rng.choice(self.seeds)
        via_file = _chance(rng, 1 / 32)
        if base is None and _chance(rng, 0.1):
            return data, via_file
        r = rng.random()
        if r < 0.8:
            lines = data.decode("utf-8", "replace").splitlines()
            for _ in range(mutator.rounds()):
                self._mutate_lines(rng, lines)
            data = "\n".join(lines).encode("utf-8", "surrogatepass")
        if r >= 0.7:
            data = mutator.mutate(data, max_len=64 * 1024, others=self.seeds)
        return data, via_file

    def run(self, inp: ScenarioInput) -> str:
        data, via_file = inp
        try:
            text: str | None = data.decode("utf-8")
        except UnicodeDecodeError:
            text = None
        if via_file or text is None:
            self._path.write_bytes(data)
            scenario, error = expect((ScenarioError,), load_scenario, self._path)
        else:
            scenario, error = expect((ScenarioError,), parse_scenario, text)
        if error is not None:
            return rejected(error)
        assert scenario is not None
        resolved = scenario.to_toml()
        again, error = expect((ScenarioError,), parse_scenario, resolved, "resolved scenario")
        if error is not None or again != scenario:
            how = f"is refused: {error}" if error is not None else "parses to a different scenario"
            raise OracleViolation("to_toml round trip", f"the resolved scenario {how}")
        return ACCEPTED

    def describe(self, inp: ScenarioInput) -> str:
        data, via_file = inp
        return f"{'file' if via_file else 'text'} content {_show_bytes(data)}"

    def shrink(self, inp: ScenarioInput) -> Iterator[ScenarioInput]:
        data, via_file = inp
        if via_file:
            yield data, False
        for smaller in _shrink_lines(data):
            yield smaller, via_file
        for smaller in _shrink_bytes(data):
            yield smaller, via_file


# ======================================================================================== socketcand parser

SocketcandInput = tuple[tuple[bytes, bool], ...]  # chunks as data_received gets them; True: the hold-off ends first
_CAN_TOKENS = (b"", b"<", b">", b"0", b"7FF", b"7ff", b"800", b"FFF", b"1FFFFFFF", b"20000000", b"FFFFFFFF",
               b"123456789", b"0x1", b"+1", b"-1", b"-0", b"1_0", b"g", b"100", b"ff", b"FF", b"fff", b"9", b"8",
               b"-8", b"08", "\u0663".encode(), b"\xff", b"\x00", b"vcan0", b"vcan1", b"..", b".", b"a" * 15,
               b"a" * 16, b"send", b"open", b"rawmode", b"bcmmode", b"echo", b"frame", b"hi", b"ok", b"error")
_WHITESPACE = (b" ", b" ", b" ", b"  ", b"\t", b"\n", b"\r\n", b"\x0b", b"\x0c", b"\x1c", b"\xa0")
_STAMP = rb"\d+\.\d{6}"
_CLIENT_OUTPUT = re.compile(rb"(?:< (?:hi|ok|echo|error [\x20-\x3b\x3d\x3f-\x7e]*) >)*")
_PEER_OUTPUT = re.compile(rb"< hi >< ok >< ok >(?:< frame (?:[0-9A-F]{3}|[0-9A-F]{8}) " + _STAMP +
                          rb" (?:[0-9A-F]{2}){0,8} >)*")
_FRAME = re.compile(rb"< frame ")
_REASON = re.compile(rb"< error ([^>]*) >")
_BYTES_REPR = re.compile(r"b(['\"]).*?(\1|$)")  # the reply may cut it short
_DATA_COUNT = re.compile(r"with \d+.*$")  # "with N data bytes", however much of it the reply kept


class _VirtualClockLoop(asyncio.SelectorEventLoop):
    """An event loop whose clock only moves when told to: the medium's hold-off timer without waiting."""

    def __init__(self) -> None:
        super().__init__()
        self.now_s = 0.0

    def time(self) -> float:
        return self.now_s


class _Transport:
    """What ``_Client`` needs of an asyncio transport: it records what is written."""

    def __init__(self) -> None:
        self.written: list[bytes] = []
        self.closing = False

    def write(self, data: bytes) -> None:
        self.written.append(bytes(data))

    def is_closing(self) -> bool:
        return self.closing

    def get_extra_info(self, name: str, default: object = None) -> object:
        return default

    def close(self) -> None:
        self.closing = True

    def abort(self) -> None:
        self.closing = True


class SocketcandTarget(FuzzTarget[SocketcandInput]):
    """The medium's ``_Client.data_received``: a fuzzed client, and a peer in raw mode on ``vcan0``."""

    name = "socketcand"
    covers = ("CAN medium's socketcand parser: hil.vcan_medium._Client.data_received (_parse_send, _parse_id, "
              "every command) over a fake transport, a raw-mode peer on vcan0 receiving the frames")
    documented = ("the '< error REASON >' reply",)

    def __init__(self) -> None:
        self._loop = _VirtualClockLoop()

    def reset(self) -> None:
        """A new event loop: an input interrupted (a hang) may have left the old one mid-iteration."""
        self._loop.close()
        self._loop = _VirtualClockLoop()

    def close(self) -> None:
        self._loop.close()

    # ---------------------------------------------------------------------------------------- generation

    @staticmethod
    def _send(rng: random.Random) -> list[bytes]:
        extended = _chance(rng, 0.3)
        can_id = rng.randrange(0x2000_0000) if extended else rng.randrange(0x800)
        ident = b"%08X" % can_id if extended else rng.choice((b"%03X", b"%X", b"%x", b"%03x")) % can_id
        dlc = rng.randrange(9)
        data = [rng.choice((b"%x", b"%02x", b"%X", b"%02X")) % rng.randrange(256) for _ in range(dlc)]
        return [b"send", ident, b"%d" % dlc, *data]

    def _commands(self, rng: random.Random) -> list[list[bytes]]:
        channel = b"vcan0" if _chance(rng, 0.8) else rng.choice((b"vcan1", b"can_0", b"x.y:z-1", b"a" * 15))
        commands = [[b"open", channel]]
        if _chance(rng, 0.9):
            commands.append([b"rawmode"])
        for _ in range(rng.randrange(7)):
            r = rng.random()
            commands.append(self._send(rng) if r < 0.75 else [b"echo"] if r < 0.85 else [b"bcmmode"] if r < 0.93
                            else [b"rawmode"])
        return commands

    @staticmethod
    def _mutate_commands(rng: random.Random, commands: list[list[bytes]]) -> None:
        op = rng.randrange(7)
        at = rng.randrange(len(commands))
        tokens = commands[at]
        if op <= 2 and tokens:
            tokens[rng.randrange(len(tokens))] = rng.choice(_CAN_TOKENS)
        elif op == 3 and tokens:
            del tokens[rng.randrange(len(tokens))]
        elif op == 4:
            tokens.insert(rng.randint(0, len(tokens)), rng.choice(_CAN_TOKENS))
        elif op == 5:
            commands.insert(rng.randint(0, len(commands)), list(rng.choice(commands)))
        elif len(commands) > 1:
            del commands[at]

    @staticmethod
    def _serialise(rng: random.Random, commands: list[list[bytes]]) -> bytes:
        odd = _chance(rng, 0.2)
        out = []
        for tokens in commands:
            space = rng.choice(_WHITESPACE) if odd and _chance(rng, 0.3) else b" "
            out.append(b"<" + space + space.join(tokens) + space + b">")
            if odd and _chance(rng, 0.2):
                out.append(rng.choice((b" ", b"\n", b"junk", b"<", b">", b"< ")))
        return b"".join(out)

    @staticmethod
    def _chunks(rng: random.Random, stream: bytes) -> SocketcandInput:
        if not stream or _chance(rng, 0.3):
            return ((stream, False),)
        cuts = sorted(rng.randint(0, len(stream)) for _ in range(rng.randint(1, 5)))
        bounds = [0, *cuts, len(stream)]
        return tuple((stream[a:b], _chance(rng, 0.3)) for a, b in zip(bounds, bounds[1:], strict=False))

    def generate(self, rng: random.Random, mutator: Mutator, pool: OutcomePool[SocketcandInput]) -> SocketcandInput:
        base = pool.pick(rng) if _chance(rng, 0.3) else None
        if base is not None:
            stream = mutator.mutate(b"".join(chunk for chunk, _ in base), max_len=2048)
            return self._chunks(rng, stream)
        commands = self._commands(rng)
        if _chance(rng, 0.7):
            for _ in range(mutator.rounds()):
                self._mutate_commands(rng, commands)
        stream = self._serialise(rng, commands)
        if _chance(rng, 0.15):
            stream = mutator.mutate(stream, max_len=2048)
        if _chance(rng, 0.02):
            stream += b"< send " + b"1" * rng.choice((500, 520, 600, 2000)) + rng.choice((b" >", b""))
        return self._chunks(rng, stream)

    # ---------------------------------------------------------------------------------------- the oracle

    async def _session(self, inp: SocketcandInput) -> tuple[_Transport, _Transport, int]:
        loop = self._loop
        medium = VcanMedium()
        peer, peer_transport = _Client(medium), _Transport()
        peer.connection_made(peer_transport)  # type: ignore[arg-type]
        peer.data_received(b"< open vcan0 >< rawmode >")
        client, transport = _Client(medium), _Transport()
        client.connection_made(transport)  # type: ignore[arg-type]
        for chunk, hold_off_over in inp:
            if hold_off_over:
                loop.now_s += 2 * RAW_HOLD_OFF_S
                await asyncio.sleep(0)
                await asyncio.sleep(0)
            client.data_received(chunk)
        loop.now_s += 2 * RAW_HOLD_OFF_S  # release what the hold-offs kept
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        client.connection_lost(None)
        peer.connection_lost(None)
        channel = medium._channels.get("vcan0")
        return transport, peer_transport, 0 if channel is None else channel.meter.frames

    def run(self, inp: SocketcandInput) -> str:
        transport, peer_transport, metered = self._loop.run_until_complete(self._session(inp))
        out = b"".join(transport.written)
        peer_out = b"".join(peer_transport.written)
        if not out.startswith(b"< hi >"):
            raise OracleViolation("client output", f"does not start with '< hi >': {out[:80]!r}")
        if not _CLIENT_OUTPUT.fullmatch(out):
            raise OracleViolation("client output", f"not well-formed socketcand replies: {out[:300]!r}")
        reasons = _REASON.findall(out)
        if b"internal error" in reasons:
            raise OracleViolation("no internal error", "the catch-all caught an exception ('< error internal error >')")
        if not _PEER_OUTPUT.fullmatch(peer_out):
            raise OracleViolation("peer output", f"not the handshake then well-formed frames: {peer_out[:300]!r}")
        received = len(_FRAME.findall(peer_out))
        if received != metered:
            raise OracleViolation("bus meter", f"vcan0 metered {metered} frames, the peer received {received}")
        if not reasons:
            return ACCEPTED
        reason = reasons[0].decode("ascii", "replace")
        reason = _DATA_COUNT.sub("with # data bytes", _BYTES_REPR.sub("#", reason))  # the parts echoing the input
        return rejected(f"< error {reason} >")

    def describe(self, inp: SocketcandInput) -> str:
        shown = ", ".join(f"({_show_bytes(chunk, 800)}, {wait})" for chunk, wait in inp)
        return f"chunks (data, hold-off over first) = ({shown},)"

    def shrink(self, inp: SocketcandInput) -> Iterator[SocketcandInput]:
        if len(inp) > 1:
            yield ((b"".join(chunk for chunk, _ in inp), inp[0][1]),)
            for at in range(len(inp)):
                yield inp[:at] + inp[at + 1:]
        for at, (chunk, wait) in enumerate(inp):
            if wait:
                yield inp[:at] + ((chunk, False),) + inp[at + 1:]
            for smaller in _shrink_bytes(chunk):
                yield inp[:at] + ((smaller, wait),) + inp[at + 1:]


def all_targets() -> dict[str, Callable[[], FuzzTarget[Any]]]:
    """Every target by name, as factories (a target loads its parser's resources when built)."""
    targets: dict[str, Callable[[], FuzzTarget[Any]]] = {}
    for name, profile in CAN_PROFILES.items():
        targets[f"can-{name}"] = lambda profile=profile: CanTarget(profile())  # type: ignore[misc]
    targets["neighbour"] = NeighbourTarget
    targets["mavlink"] = MavlinkTarget
    targets["scenario"] = ScenarioTarget
    targets["socketcand"] = SocketcandTarget
    return targets


# ======================================================================================== the harness


@dataclass
class FindingRecord:
    """The first input that gave one finding signature, and how often it came up."""

    finding: Finding
    index: int
    input_text: str
    count: int = 1
    reproduces: bool = True
    minimal_text: str = ""


@dataclass
class TargetReport:
    """What one target's run found: counts, rates, findings by signature."""

    name: str
    covers: str
    inputs: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    findings: int = 0
    distinct: dict[str, FindingRecord] = field(default_factory=dict)
    wall_s: float = 0.0
    shrink_s: float = 0.0
    slowest_s: float = 0.0
    stopped_early: bool = False

    @property
    def rejections(self) -> int:
        return sum(self.rejected.values())

    @property
    def rate(self) -> float:
        """Inputs per second of fuzzing (the time spent minimising findings left out)."""
        busy = self.wall_s - self.shrink_s
        return self.inputs / busy if busy > 0 else 0.0


class _CpuWatchdog:
    """Raises :class:`InputTimeout` into an input that has used more than ``limit_s`` of CPU time.

    A SIGPROF interval timer ticks every tenth of the limit; the handler
    counts the ticks that found the same input running. Main thread only (a
    signal handler); elsewhere, and where SIGPROF does not exist, it does nothing.
    """

    def __init__(self, limit_s: float) -> None:
        self.limit_s = limit_s
        self.current: int | None = None  # the input running, None between inputs
        self._serial = 0
        self._seen: int | None = None
        self._ticks = 0
        self._active = (threading.current_thread() is threading.main_thread() and hasattr(signal, "SIGPROF")
                        and limit_s > 0)
        self._old_handler: Any = None
        self._old_timer: tuple[float, float] = (0.0, 0.0)

    def start(self) -> None:
        """An input starts."""
        self._serial += 1
        self.current = self._serial

    def stop(self) -> None:
        """The input is done."""
        self.current = None

    def _tick(self, signum: int, frame: object) -> None:
        current = self.current
        if current is None or current != self._seen:
            self._seen, self._ticks = current, 0
            return
        self._ticks += 1
        if self._ticks >= 10:
            self._ticks = 0
            raise InputTimeout(self.limit_s)

    def __enter__(self) -> _CpuWatchdog:
        if self._active:
            self._old_handler = signal.signal(signal.SIGPROF, self._tick)
            period = self.limit_s / 10
            self._old_timer = signal.setitimer(signal.ITIMER_PROF, period, period)
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._active:
            signal.setitimer(signal.ITIMER_PROF, *self._old_timer)
            signal.signal(signal.SIGPROF, self._old_handler)


def run_target(target: FuzzTarget[Any], *, inputs: int, seed: int = 0, max_seconds: float | None = None,
               input_limit_s: float = 1.0, shrink_seconds: float = 3.0,
               on_finding: Callable[[TargetReport, FindingRecord], None] | None = None,
               on_progress: Callable[[TargetReport], None] | None = None, progress_every_s: float = 5.0
               ) -> TargetReport:
    """Fuzz ``target`` with ``inputs`` inputs (fewer if ``max_seconds`` of wall time run out).

    The inputs depend only on ``seed`` and the target's name (and, through the
    outcome pool, on the outcomes, which are deterministic too). The first
    input of each finding signature is minimised (``shrink_seconds`` at most)
    and handed to ``on_finding``; ``on_progress`` is called every
    ``progress_every_s`` seconds.
    """
    rng = random.Random(f"formation-sil fuzz/{target.name}/{seed}")
    mutator = Mutator(rng)
    pool: OutcomePool[Any] = OutcomePool()
    report = TargetReport(target.name, target.covers)
    target.reset()
    start = time.monotonic()
    next_progress = start + progress_every_s
    perf = time.perf_counter
    with _CpuWatchdog(input_limit_s) as watchdog:
        for index in range(inputs):
            inp = target.generate(rng, mutator, pool)
            began = perf()
            try:
                watchdog.start()
                verdict = judge(target, inp)
                watchdog.stop()
            except InputTimeout as timeout:
                watchdog.stop()
                verdict = Verdict("finding", _hang_finding(target.name, timeout, input_limit_s))
                target.reset()
            took = perf() - began
            report.slowest_s = max(report.slowest_s, took)
            report.inputs += 1
            if verdict.finding is None:
                if verdict.label == ACCEPTED:
                    report.accepted += 1
                else:
                    report.rejected[verdict.label.removeprefix("rejected: ")] += 1
                pool.add(verdict.label, inp, rng)
            else:
                _record(report, target, verdict.finding, index, inp, shrink_seconds, on_finding, watchdog)
            now = time.monotonic()
            if now >= next_progress:
                next_progress = now + progress_every_s
                report.wall_s = now - start
                if on_progress is not None:
                    on_progress(report)
            if max_seconds is not None and now - start >= max_seconds:
                report.stopped_early = report.inputs < inputs
                break
    report.wall_s = time.monotonic() - start
    return report


def _record(report: TargetReport, target: FuzzTarget[Any], finding: Finding, index: int, inp: Any,
            shrink_seconds: float, on_finding: Callable[[TargetReport, FindingRecord], None] | None,
            watchdog: _CpuWatchdog) -> None:
    report.findings += 1
    known = report.distinct.get(finding.signature)
    if known is not None:
        known.count += 1
        return
    began = time.monotonic()
    minimal, reproduces = minimise(target, inp, finding.signature, shrink_seconds, watchdog)
    report.shrink_s += time.monotonic() - began
    record = FindingRecord(finding, index, target.describe(inp), reproduces=reproduces,
                           minimal_text=target.describe(minimal) if minimal is not inp else "")
    report.distinct[finding.signature] = record
    if on_finding is not None:
        on_finding(report, record)


# ======================================================================================== command line


def _parser(names: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tools.fuzz", description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--target", action="append", metavar="NAME|all",
                        help=f"a target ({', '.join(names)}) or all (the default); repeatable")
    parser.add_argument("--inputs", type=int, default=10_000, metavar="N", help="inputs per target (default 10000)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the generator (default 0)")
    parser.add_argument("--max-seconds", type=float, default=None, metavar="T",
                        help="stop a target after T seconds of wall time, whatever --inputs says")
    parser.add_argument("--input-limit-s", type=float, default=1.0, metavar="S",
                        help="CPU time one input may take before it counts as a hang (default 1.0)")
    parser.add_argument("--shrink-seconds", type=float, default=10.0, metavar="S",
                        help="time to minimise each distinct finding (default 10)")
    parser.add_argument("--stuck-s", type=float, default=120.0, metavar="S",
                        help="wall time without progress after which the process dumps its tracebacks "
                             "and exits 1 (a hang in C code; default 120)")
    parser.add_argument("--list", action="store_true", help="list the targets and exit")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return parser


def _print_finding(report: TargetReport, record: FindingRecord) -> None:
    finding = record.finding
    print(f"\nFINDING in {report.name}, input #{record.index}: {finding.summary}")
    print(f"  input: {record.input_text}")
    if record.minimal_text:
        print(f"  minimal: {record.minimal_text}")
    if not record.reproduces:
        print("  (does not reproduce on a fresh target: it depends on the inputs before it)")
    print("  " + finding.detail.rstrip().replace("\n", "\n  "), flush=True)


def _print_progress(report: TargetReport) -> None:
    print(f"  {report.name}: {report.inputs:,} inputs, {report.rate:,.0f}/s, {report.findings} findings, "
          f"{report.wall_s:.0f} s", file=sys.stderr, flush=True)


def _print_report(report: TargetReport) -> None:
    print(f"\n== {report.name}: {report.covers}")
    distinct = len(report.distinct)
    print(f"   inputs {report.inputs:,}{' (stopped by --max-seconds)' if report.stopped_early else ''}, "
          f"accepted {report.accepted:,}, rejected {report.rejections:,}, "
          f"findings {report.findings:,} ({distinct} distinct)")
    for label, count in report.rejected.most_common():
        print(f"   rejected {count:>11,}  {label}")
    for signature, record in report.distinct.items():
        print(f"   FINDING  {record.count:>11,}  {signature}")
    print(f"   {report.rate:,.0f} inputs/s, wall {report.wall_s:.1f} s"
          f"{f' (of which {report.shrink_s:.1f} s minimising)' if report.shrink_s else ''}, "
          f"slowest input {report.slowest_s * 1e3:.1f} ms", flush=True)


def _print_table(reports: Sequence[TargetReport]) -> None:
    print("\n| target | inputs | accepted | rejected | findings (distinct) | inputs/s | wall [s] |")
    print("|---|---|---|---|---|---|---|")
    for r in reports:
        print(f"| {r.name} | {r.inputs:,} | {r.accepted:,} | {r.rejections:,} | {r.findings:,} ({len(r.distinct)}) "
              f"| {r.rate:,.0f} | {r.wall_s:.1f} |")


def main(argv: Sequence[str] | None = None, *, targets: dict[str, Callable[[], FuzzTarget[Any]]] | None = None
         ) -> int:
    """The CLI; returns the exit status: 0 no finding, 1 findings, 2 bad arguments."""
    registry = all_targets() if targets is None else targets
    parser = _parser(list(registry))
    args = parser.parse_args(argv)
    if args.list:
        for name, factory in registry.items():
            target = factory()
            print(f"{name}: {target.covers}\n    documented rejections: {', '.join(target.documented)}")
            target.close()
        return 0
    wanted = args.target or ["all"]
    names = list(registry) if "all" in wanted else wanted
    unknown = [name for name in names if name not in registry]
    if unknown:
        parser.error(f"unknown target {unknown[0]!r}; targets: {', '.join(registry)}, all")
    if args.inputs < 0:
        parser.error("--inputs must be >= 0")
    print(f"tools.fuzz: seed {args.seed}, {args.inputs:,} inputs per target, input limit {args.input_limit_s:g} s "
          f"CPU; {formation_sil_native.status()}; Python {sys.version.split()[0]}", flush=True)
    reports = []
    stuck_guard = args.stuck_s > 0

    def progress(report: TargetReport) -> None:
        if stuck_guard:
            faulthandler.dump_traceback_later(args.stuck_s, exit=True)
        if not args.quiet:
            _print_progress(report)

    try:
        for name in names:
            if stuck_guard:
                faulthandler.dump_traceback_later(args.stuck_s, exit=True)
            target = registry[name]()
            report = run_target(target, inputs=args.inputs, seed=args.seed, max_seconds=args.max_seconds,
                                input_limit_s=args.input_limit_s, shrink_seconds=args.shrink_seconds,
                                on_finding=_print_finding, on_progress=progress,
                                progress_every_s=5.0)
            target.close()
            _print_report(report)
            reports.append(report)
    finally:
        if stuck_guard:
            faulthandler.cancel_dump_traceback_later()
    _print_table(reports)
    findings = sum(report.findings for report in reports)
    print(f"\n{findings:,} findings" + (f" ({sum(len(r.distinct) for r in reports)} distinct): exit 1" if findings
                                       else ": exit 0"))
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
