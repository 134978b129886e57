"""Neighbour-state schema and key expressions; purity of the protocols package."""

from __future__ import annotations

import ast
import dataclasses
import doctest
import math
import pkgutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

import protocols
import protocols.neighbour
from protocols.neighbour import (
    KEY_PREFIX,
    PAYLOAD_SIZE,
    SCHEMA_VERSION,
    KeyExpressionError,
    NeighbourState,
    NeighbourStatus,
    PayloadError,
    cell_of,
    cell_states_key,
    cells_around,
    liveliness_key,
    liveliness_key_all,
    pack_state,
    ready_key,
    ready_key_all,
    robot_id_from_key,
    robot_states_key,
    state_key,
    state_key_all,
    unpack_state,
)

FLOAT_FIELDS = [field.name for field in dataclasses.fields(NeighbourState)][3:-1]
FLOAT_OFFSET = 16  # version, id, status, tick, stamp_ns come first

finite = st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from(
    [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
     -1.7976931348623157e308, math.pi])
statuses = st.sets(st.sampled_from([flag for flag in NeighbourStatus if flag])).map(
    lambda flags: NeighbourStatus(sum(flags)))
states = st.builds(
    NeighbourState,
    robot_id=st.integers(0, 255),
    tick=st.integers(0, 2**32 - 1),
    stamp_ns=st.integers(-(2**63), 2**63 - 1),
    **{name: finite for name in FLOAT_FIELDS},
    status=statuses,
)


def example(**changes: object) -> NeighbourState:
    base = NeighbourState(robot_id=1, tick=7, stamp_ns=14_000_000, x_m=1.0, y_m=2.0,
                          theta_rad=0.5, hx_m=1.2, hy_m=2.1, hvx_m_s=0.1, hvy_m_s=-0.1,
                          omega_rad_s=0.01, frame_heading_rad=0.0, frame_rate_rad_s=0.0)
    return dataclasses.replace(base, **changes)


def bits(state: NeighbourState) -> tuple:
    """Field values with floats as their IEEE-754 bit patterns (tells -0.0 from 0.0)."""
    return tuple(struct.pack("<d", v) if isinstance(v, float) else v
                 for v in dataclasses.astuple(state))


@given(states)
def test_payload_round_trips_bit_exactly(state: NeighbourState) -> None:
    payload = pack_state(state)
    assert len(payload) == PAYLOAD_SIZE == 96 and payload[0] == SCHEMA_VERSION
    decoded = unpack_state(payload, expected_robot_id=state.robot_id)
    assert decoded == state and bits(decoded) == bits(state)
    assert type(decoded.status) is NeighbourStatus
    assert pack_state(decoded) == payload


def test_layout_is_the_documented_one() -> None:
    state = example(robot_id=9, tick=0x01020304, stamp_ns=-2, status=NeighbourStatus.HOLD)
    payload = pack_state(state)
    assert payload[:16] == bytes([1, 9, 2, 0, 4, 3, 2, 1]) + (-2).to_bytes(8, "little", signed=True)
    assert struct.unpack_from("<10d", payload, FLOAT_OFFSET) == tuple(
        getattr(state, name) for name in FLOAT_FIELDS)


@pytest.mark.parametrize("length", [0, 1, 95, 97, 192])
def test_wrong_length_is_refused(length: int) -> None:
    payload = (pack_state(example()) * 2)[:length]
    with pytest.raises(PayloadError, match="96 bytes"):
        unpack_state(payload)


@pytest.mark.parametrize("version", [0, 2, 255])
def test_wrong_version_is_refused(version: int) -> None:
    payload = bytearray(pack_state(example()))
    payload[0] = version
    with pytest.raises(PayloadError, match="version"):
        unpack_state(bytes(payload))


@pytest.mark.parametrize("index", range(len(FLOAT_FIELDS)))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_are_refused_both_ways(index: int, bad: float) -> None:
    name = FLOAT_FIELDS[index]
    with pytest.raises(PayloadError, match=name):
        pack_state(example(**{name: bad}))
    payload = bytearray(pack_state(example()))
    struct.pack_into("<d", payload, FLOAT_OFFSET + 8 * index, bad)
    with pytest.raises(PayloadError, match=name):
        unpack_state(bytes(payload))


def test_unknown_status_bits_are_refused_both_ways() -> None:
    payload = bytearray(pack_state(example()))
    payload[2] = 0x20
    with pytest.raises(PayloadError, match="status"):
        unpack_state(bytes(payload))
    with pytest.raises(PayloadError, match="status"):
        pack_state(example(status=NeighbourStatus(0x40)))


@pytest.mark.parametrize("changes", [
    {"robot_id": 256}, {"robot_id": -1}, {"robot_id": True}, {"robot_id": 1.0},
    {"tick": 2**32}, {"tick": -1}, {"stamp_ns": 2**63}, {"x_m": "1.0"},
])
def test_out_of_range_fields_are_refused_on_pack(changes: dict) -> None:
    with pytest.raises(PayloadError, match=next(iter(changes))):
        pack_state(example(**changes))


def test_payload_from_another_robot_is_refused() -> None:
    payload = pack_state(example(robot_id=3))
    assert unpack_state(payload, expected_robot_id=3).robot_id == 3
    with pytest.raises(PayloadError, match="robot 3"):
        unpack_state(payload, expected_robot_id=4)


def test_key_expressions() -> None:
    assert KEY_PREFIX == "formation/v1"
    assert state_key(0, (0, 0)) == "formation/v1/cell/0/0/robot/0/state"
    assert state_key(9, (-12, 3)) == "formation/v1/cell/-12/3/robot/9/state"
    assert cell_states_key((-1, 2)) == "formation/v1/cell/-1/2/robot/*/state"
    assert robot_states_key(7) == "formation/v1/cell/*/*/robot/7/state"
    assert state_key_all() == "formation/v1/cell/*/*/robot/*/state"
    assert liveliness_key(255) == "formation/v1/robot/255/alive"
    assert liveliness_key_all() == "formation/v1/robot/*/alive"
    assert ready_key(7) == "formation/v1/robot/7/ready"
    assert ready_key_all() == "formation/v1/robot/*/ready"
    assert robot_id_from_key(state_key(42, (-5, 0))) == 42
    for bad_cell in ((0.5, 0), (True, 0), ("1", 2)):
        with pytest.raises(KeyExpressionError):
            state_key(1, bad_cell)  # type: ignore[arg-type]
    for make in (lambda j: state_key(j, (0, 0)), liveliness_key, ready_key):
        assert robot_id_from_key(make(42)) == 42
        for bad in (-1, 256, True, "3"):
            with pytest.raises(KeyExpressionError):
                make(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("key", [
    "formation/v1/robot/*/state", "formation/v1/robot/03/state", "formation/v1/robot/256/alive",
    "formation/v2/robot/1/state", "x/formation/v1/robot/1/state", "formation/v1/robot/1/pose",
    "formation/v1/robot/1/state/extra", "formation/v1/robot/\u00b2/state", "",
    "formation/v1/robot/1/state", "formation/v1/cell/0/0/robot/1/alive", "formation/v1/cell/01/0/robot/1/state",
    "formation/v1/cell/-0/0/robot/1/state", "formation/v1/cell/*/0/robot/1/state", "formation/v1/cell/0/robot/1/state",
    "formation/v1/cell/*/*/robot/1/state",
])
def test_foreign_keys_are_refused(key: str) -> None:
    with pytest.raises(KeyExpressionError):
        robot_id_from_key(key)


def test_docstring_examples() -> None:
    assert doctest.testmod(protocols.neighbour).failed == 0


# -- purity of the whole protocols package ------------------------------------------------

FORBIDDEN = {"can", "zenoh", "pymavlink", "time", "os", "socket", "logging"}
PACKAGE = Path(protocols.__file__).parent
MODULES = sorted(f"protocols.{info.name}" for info in pkgutil.iter_modules([str(PACKAGE)]))


def runtime_imports(node: ast.AST) -> set[str]:
    """Top-level names of the modules ``node`` imports, outside ``if TYPE_CHECKING:``."""
    if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING":
        return runtime_imports(ast.Module(body=node.orelse, type_ignores=[]))
    if isinstance(node, ast.Import):
        return {alias.name.split(".")[0] for alias in node.names}
    if isinstance(node, ast.ImportFrom) and node.module and not node.level:
        return {node.module.split(".")[0]}
    return set().union(*map(runtime_imports, ast.iter_child_nodes(node)))


@pytest.mark.parametrize("module", MODULES)
def test_module_source_imports_no_io(module: str) -> None:
    source = (PACKAGE / f"{module.split('.')[-1]}.py").read_text(encoding="utf-8")
    assert not runtime_imports(ast.parse(source)) & FORBIDDEN


def test_importing_the_codecs_loads_no_io_modules() -> None:
    code = ("import sys, protocols.can_codec, protocols.can_layout, protocols.neighbour; "
            "print(' '.join(sorted(sys.modules)))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True, cwd=PACKAGE.parent, timeout=60)
    loaded = {name.split(".")[0] for name in result.stdout.split()}
    assert not loaded & {"can", "zenoh", "pymavlink", "socket", "logging", "cantools"}


@given(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(0.1, 100.0))
def test_a_cell_and_its_neighbours_hold_every_point_within_one_cell_size(x: float, y: float, size: float) -> None:
    """What the spatial subscriptions rely on: with cells of ``L_max``, everything within
    ``L_max`` of a robot is in the 3x3 cells around the robot's own."""
    around = set(cells_around(cell_of(x, y, size), 1))
    for angle in range(0, 360, 15):
        px, py = x + 0.999 * size * math.cos(math.radians(angle)), y + 0.999 * size * math.sin(math.radians(angle))
        assert cell_of(px, py, size) in around
    assert len(cells_around((0, 0), 2)) == 25 and (2, -2) in cells_around((0, 0), 2)
