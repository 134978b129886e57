"""Export a run directory to one MCAP file for Foxglove.

    python -m hil.mcap_export RUN_DIR [--out FILE] [--scene-rate HZ] [--no-can]

or :func:`write_mcap`. It reads what the run directory holds (``truth.csv``,
``scenario.toml``, ``summary.json``, ``can/*.log``, ``timing/``, ``trace/``,
``mavlink/*.tlog``) and writes
``RUN_DIR/run.mcap`` (zstd chunks, fully indexed): protobuf messages, the
Foxglove schemas (``foxglove-schemas-protobuf``) where Foxglove has one, and
the project's own (``formation_sil.*``, built at import from descriptors:
no generated code) where it has none. Open it in Foxglove with the layout
shipped beside this module (:func:`layout_path`, ``hil/foxglove_layout.json``,
also attached to the file).

Log time is simulated time [ns since the start of the run]: a truth row's
``t``; for a CAN frame, the time of the plant tick it belongs to (below).
Every channel's messages are in log-time order, and the whole file is
written in log-time order. Channels (``K`` a robot, ``I`` a follower,
``BUS`` a log's name, ``vcanK``):

- ``/tf`` (``foxglove.FrameTransforms``), every tick: ``world`` to each ``robotK`` (axle centre, heading);
- ``/robotK/pose`` (``foxglove.PoseInFrame``), every tick: the truth row's pose, world frame;
- ``/robotK/wheels`` (``formation_sil.WheelState``), every tick: wheel speeds, currents, applied voltages;
- ``/scene/static`` (``foxglove.SceneUpdate``), once: the robots (locked to their frames) with their
  offset points and ``L_min / 2`` discs, and the leader's reference path;
- ``/scene/formation`` (``foxglove.SceneUpdate``), at ``scene_rate_hz``: every pair's line coloured by
  its margin to its bounds, each follower's desired offset point;
- ``/formation/errors/robotI`` (``formation_sil.FormationError``), every tick: distance and bearing
  error to the parent (as ``hil.metrics`` measures them), with the bounds ``zeta1``, ``zeta2``;
- ``/formation/pairs`` (``formation_sil.PairDistances``), every tick: every pair's distance, kind and
  margin (connected pairs to ``L_min`` and ``L_max``, collision pairs to ``L_min``), the bounds;
- ``/objectives`` (``formation_sil.Objectives``), every tick: the objectives as they evolve (margins now
  and their running minima, the pair distances, the formation errors, the voltage limit);
- ``/timing/robotK`` (``formation_sil.FirmwareTiming``), every tick, where the firmware's samples map
  one to one onto the ticks (lockstep): control step and feedback-to-voltage time;
- ``/can/BUS/raw`` (``formation_sil.CanFrame``), every frame of ``can/BUS.log``, in file order;
- ``/can/BUS/NAME`` (``formation_sil.dbc.NAME``), every frame that decodes as DBC message ``NAME``:
  one field per signal (and ``SIGNAL_label`` for signals with value names), generated from the DBC;

each firmware's own view, from its trace (``trace/robotK.trace``, ``runtime.tracelog``; rig and in-process
runs), at each tick's sample time:

- ``/robotK/estimate`` (``foxglove.PoseInFrame``), every tick the firmware computed: its dead-reckoned pose;
- ``/robotK/firmware`` (``formation_sil.FirmwareState``), every such tick: the estimate with wheel speeds,
  its offset point, the voltages it computed, its flags (armed, hold, saturation, a partner lost) and the
  estimate's error against the truth row of the same tick;
- ``/robotI/firmware_errors`` (``formation_sil.FirmwareFormationError``), every tick of a follower: the
  distance and bearing errors as the firmware computes them (``FirmwareCore.formation_errors``; NaN
  without a parent state), beside the truth's;
- ``/robotK/neighbours`` (``formation_sil.NeighbourStates``), at each tick whose neighbour states differ
  from the previous tick's (an exchange): the states it was handed, as received (id, tick, stamp, age,
  every field of the payload);
- ``/robotK/published`` (``formation_sil.NeighbourState``), every state it published;

and the MAVLink router's tlogs (``mavlink/``, ``hil.mavlink_router``; rig runs with MAVLink on), one
``formation_sil.MavlinkMessage`` per packet (name, ids, sequence, target, signed, the fields as JSON text,
the raw frame in hex):

- ``/mavlink/robotK/out``: every message robot K's vehicle sent (source system K + 1);
- ``/mavlink/robotK/in``: every ground-station message targeted at system K + 1;
  ``/mavlink/broadcast/in``: those without a target (or target 0), which go to every vehicle
  (a system that is no robot's: ``/mavlink/systemS/...``).

The decoded status frames (``/can/BUS/DriverStatusRight``, ``...Left``) are
the drivers' status: state (and its DBC label), fault bits, bus voltage,
refused commands. Also in the file: metadata ``run`` (scenario, seed, mode,
controller, how it ended, the time alignments, the cut-short bytes of a
trace or tlog) and attachments: the run's
``scenario.toml``, ``summary.json``, ``report.md``, ``can/bus_stats.json``,
``timing/*.json`` and the layout.

**Time alignment of the CAN logs.** The candump timestamps are the wall
clock at which the medium (or the kernel recorder) received each frame, not
simulated time. Each bus's SYNC frames carry the plant's tick, so a frame is
placed on the simulated axis by the tick it belongs to: a frame the plant
or the emulated drivers send (feedback, status; DBC senders ``Plant``,
``DriverRight``, ``DriverLeft``) at the time of the SYNC that follows it
(the SYNC closes its tick); SYNC(k) at ``k * period``; any other frame (the
firmware's voltage command) at the time of the SYNC before it. A log without
any SYNC falls back to its wall clock less its first frame's. The wall time
stays in each raw frame's ``receive_time`` and in the MCAP publish time.

**Time alignment of the MAVLink messages.** The tlogs stamp each packet with
the wall clock at which the router received it, the clock of the candump
logs. A message is placed at the tick of the last SYNC any bus's log received
before it (the earliest wall time of each SYNC over the buses, a running
maximum): the same clock and the same ticks as the CAN frames, for every
message, from the vehicles or the ground. (The vehicles' ``time_boot_ms``,
which is simulated time, is carried only by some telemetry, never by a ground
station's messages; the tests check the placement against it.) The wall time
stays in ``receive_time`` and the publish time. Without any SYNC: the tlog's
wall clock less its first packet's.

Exceptions: :class:`hil.rundir.RunDirectoryError` for a run directory that
cannot be read (the message names the file); ``OSError`` if the output
cannot be written. ``main`` turns either into one line and exit status 2.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import re
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from operator import itemgetter
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, timestamp_pb2
from google.protobuf.message_factory import GetMessageClass
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.schema import build_file_descriptor_set

from hil.mcap_writer import McapFile
from hil.metrics import SETTLE_S, ZETA_BEARING_RAD, ZETA_DISTANCE_M, TruthView, frame_heading, pair_kinds
from hil.rundir import RunDirectoryError, read_run_directory
from protocols.can_layout import CRC_SIGNAL, CanCodecError, MessageLayout, compile_message
from protocols.firmware_trace import FirmwareTrace, TickFlags
from protocols.neighbour import NeighbourState, NeighbourStatus
from runtime.driver_profiles import driver_profile
from runtime.scenario import Scenario
from runtime.tracelog import read_traces

__all__ = ["DEFAULT_NAME", "LAYOUT_RESOURCE", "SCENE_RATE_HZ", "layout_path", "main", "write_mcap"]

DEFAULT_NAME = "run.mcap"
LAYOUT_RESOURCE = "foxglove_layout.json"
SCENE_RATE_HZ = 50.0  # /scene/formation; a 3D view gains nothing from the 500 Hz control rate
WORLD = "world"
PROFILE = "formation-sil"
# Frames sent before their tick's SYNC: the plant's and the drivers' it emulates (reference, VESC).
_PLANT_SENDERS = frozenset({"Plant", "DriverRight", "DriverLeft", "VescRight", "VescLeft"})
_UINT32 = 1 << 32
_NS = 1_000_000_000


def layout_path() -> Path:
    """The Foxglove layout shipped with the package (``hil/foxglove_layout.json``)."""
    return Path(str(resources.files("hil").joinpath(LAYOUT_RESOURCE)))


# --------------------------------------------------------------------------- the project's own schemas

_D, _U32, _I64, _U64, _STR, _BOOL = "double", "uint32", "int64", "uint64", "string", "bool"
_TS = ".google.protobuf.Timestamp"
_SCALARS = {_D: descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
            _U32: descriptor_pb2.FieldDescriptorProto.TYPE_UINT32,
            _I64: descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
            _U64: descriptor_pb2.FieldDescriptorProto.TYPE_UINT64,
            _STR: descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
            _BOOL: descriptor_pb2.FieldDescriptorProto.TYPE_BOOL}

# message name -> fields (name, type; a type starting with "." is a message, "*" before it: repeated)
_OWN_MESSAGES: dict[str, list[tuple[str, str]]] = {
    "CanFrame": [("timestamp", _TS), ("receive_time", _TS), ("bus", _STR), ("plant_tick", _I64), ("id", _U32),
                 ("extended", _BOOL), ("remote", _BOOL), ("error_frame", _BOOL), ("dlc", _U32), ("data", _STR),
                 ("message", _STR), ("decode_error", _STR)],
    "WheelState": [("timestamp", _TS), ("robot", _U32), ("w_r_rad_s", _D), ("w_l_rad_s", _D), ("i_r_a", _D),
                   ("i_l_a", _D), ("u_r_v", _D), ("u_l_v", _D)],
    "FormationError": [("timestamp", _TS), ("follower", _U32), ("parent", _U32), ("distance_m", _D),
                       ("desired_distance_m", _D), ("distance_error_m", _D), ("bearing_rad", _D),
                       ("desired_bearing_rad", _D), ("bearing_error_rad", _D), ("zeta1_m", _D), ("zeta2_rad", _D)],
    "Pair": [("i", _U32), ("j", _U32), ("name", _STR), ("kind", _STR), ("distance_m", _D), ("margin_m", _D)],
    "PairDistances": [("timestamp", _TS), ("l_min_m", _D), ("l_max_m", _D), ("l_p_m", _D),
                      ("connectivity_margin_m", _D), ("pairs", "*.formation_sil.Pair")],
    "Objectives": [("timestamp", _TS), ("connectivity_margin_m", _D), ("min_connectivity_margin_m", _D),
                   ("connectivity_kept", _BOOL), ("collision_distance_m", _D), ("min_collision_distance_m", _D),
                   ("no_collision", _BOOL), ("min_pair_distance_m", _D), ("min_pair_distance_so_far_m", _D),
                   ("max_distance_error_m", _D), ("max_bearing_error_rad", _D), ("formation_within_bounds", _BOOL),
                   ("steady_max_distance_error_m", _D), ("steady_max_bearing_error_rad", _D),
                   ("at_voltage_limit", _BOOL), ("l_min_m", _D), ("l_max_m", _D), ("zeta1_m", _D),
                   ("zeta2_rad", _D)],
    "FirmwareTiming": [("timestamp", _TS), ("robot", _U32), ("compute_us", _D), ("feedback_to_voltage_us", _D)],
    "FirmwareState": [("timestamp", _TS), ("record_time", _TS), ("robot", _U32), ("tick", _I64), ("x_m", _D),
                      ("y_m", _D), ("theta_rad", _D), ("v_right_rad_s", _D), ("v_left_rad_s", _D), ("hx_m", _D),
                      ("hy_m", _D), ("hvx_m_s", _D), ("hvy_m_s", _D), ("right_v", _D), ("left_v", _D),
                      ("armed", _BOOL), ("hold", _BOOL), ("right_saturated", _BOOL), ("left_saturated", _BOOL),
                      ("neighbour_lost", _BOOL), ("x_error_m", _D), ("y_error_m", _D), ("theta_error_rad", _D),
                      ("position_error_m", _D)],
    "FirmwareFormationError": [("timestamp", _TS), ("follower", _U32), ("parent", _U32), ("tick", _I64),
                               ("parent_known", _BOOL), ("distance_error_m", _D), ("bearing_error_rad", _D),
                               ("truth_distance_error_m", _D), ("truth_bearing_error_rad", _D)],
    "NeighbourState": [("timestamp", _TS), ("robot", _U32), ("tick", _I64), ("stamp_ns", _I64), ("age_s", _D),
                       ("x_m", _D), ("y_m", _D), ("theta_rad", _D), ("hx_m", _D), ("hy_m", _D), ("hvx_m_s", _D),
                       ("hvy_m_s", _D), ("omega_rad_s", _D), ("frame_heading_rad", _D), ("frame_rate_rad_s", _D),
                       ("status", _U32), ("status_label", _STR)],
    "NeighbourStates": [("timestamp", _TS), ("robot", _U32), ("tick", _I64),
                        ("states", "*.formation_sil.NeighbourState")],
    "MavlinkMessage": [("timestamp", _TS), ("receive_time", _TS), ("plant_tick", _I64), ("direction", _STR),
                       ("name", _STR), ("msgid", _U32), ("sysid", _U32), ("compid", _U32), ("seq", _U32),
                       ("target_system", _U32), ("target_component", _U32), ("signed", _BOOL), ("fields_json", _STR),
                       ("raw", _STR)],
}
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _add_message(file: descriptor_pb2.FileDescriptorProto, name: str, fields: list[tuple[str, str]]) -> None:
    message = file.message_type.add(name=name)
    for number, (field_name, kind) in enumerate(fields, 1):
        field = message.field.add(name=field_name, number=number)
        repeated = kind.startswith("*")
        kind = kind.lstrip("*")
        field.label = (descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED if repeated
                       else descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
        if kind.startswith("."):
            field.type = descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE
            field.type_name = kind
        else:
            field.type = _SCALARS[kind]


@dataclass(frozen=True)
class _DbcFrame:
    """One DBC message: its compiled layout, its protobuf class and how to fill it."""

    layout: MessageLayout
    cls: Any
    names: tuple[str, ...]  # the signals in unpack order
    choices: tuple[tuple[int, str, dict[int, str]], ...]  # (index in unpack order, label field, labels)
    plant_side: bool


@dataclass(frozen=True)
class _Schemas:
    own: dict[str, Any]  # name -> protobuf class
    dbc: dict[int, _DbcFrame]  # arbitration id -> frame
    sync_id: int


@cache
def _schemas(dbc_name: str = "robot.dbc") -> _Schemas:
    """The project's protobuf classes: its own messages, and one per message of the run's DBC
    (``protocols/<dbc_name>``, its driver profile's; built once per DBC)."""
    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(timestamp_pb2.DESCRIPTOR.serialized_pb)
    own = descriptor_pb2.FileDescriptorProto(name="formation_sil/export.proto", package="formation_sil",
                                             syntax="proto3", dependency=["google/protobuf/timestamp.proto"])
    for name, fields in _OWN_MESSAGES.items():
        _add_message(own, name, fields)
    pool.Add(own)
    import cantools.database  # deferred: importing cantools pulls in python-can
    from cantools.database.can import Database as CanDatabase

    database = cantools.database.load_string(resources.files("protocols").joinpath(dbc_name).read_text(
        encoding="utf-8"), database_format="dbc", strict=True)
    if not isinstance(database, CanDatabase):
        raise CanCodecError(f"protocols/{dbc_name} is not a CAN database")
    dbc = descriptor_pb2.FileDescriptorProto(name=f"formation_sil/{dbc_name.replace('.', '_')}.proto",
                                             package="formation_sil.dbc", syntax="proto3",
                                             dependency=["google/protobuf/timestamp.proto"])
    plans = []
    for message in database.messages:
        order = [s.name for s in message.signals if s.name != CRC_SIGNAL]
        layout = compile_message(message, order, crc_required=len(order) < len(message.signals),
                                 extended_allowed=True)
        fields = [("timestamp", _TS), ("bus", _STR), ("plant_tick", _I64)]
        choices = []
        for spec in layout.signals:
            if not _IDENTIFIER.fullmatch(spec.name) or spec.name in {name for name, _ in fields}:
                raise CanCodecError(f"DBC signal {message.name}.{spec.name} cannot be a protobuf field name")
            fields.append((spec.name, _I64 if spec.is_raw else _D))
        for index, signal_name in enumerate(order):
            signal = message.get_signal_by_name(signal_name)
            if signal.choices:
                label = f"{signal_name}_label"
                fields.append((label, _STR))
                choices.append((index, label, {int(k): str(v) for k, v in signal.choices.items()}))
        if layout.has_crc:
            fields.append((CRC_SIGNAL, _U32))
        _add_message(dbc, message.name, fields)
        plans.append((layout, tuple(choices), bool(set(message.senders) & _PLANT_SENDERS)))
    pool.Add(dbc)
    own_classes = {name: GetMessageClass(pool.FindMessageTypeByName(f"formation_sil.{name}"))
                   for name in _OWN_MESSAGES}
    frames = {layout.frame_id: _DbcFrame(layout, GetMessageClass(
        pool.FindMessageTypeByName(f"formation_sil.dbc.{layout.name}")),
        tuple(spec.name for spec in layout.signals), choices, plant_side)
        for layout, choices, plant_side in plans}
    return _Schemas(own_classes, frames, database.get_message_by_name("Sync").frame_id)


# --------------------------------------------------------------------------- writing

class _Out:
    """The MCAP writer with one channel per topic, each registered with its schema on first use."""

    def __init__(self, stream: Any) -> None:
        self.writer = McapFile(stream, profile=PROFILE, library=f"formation-sil hil.mcap_export, {_library()}")
        self._schema_ids: dict[str, int] = {}
        self.channels: dict[str, int] = {}

    def channel(self, topic: str, cls: Any) -> int:
        if topic in self.channels:
            return self.channels[topic]
        name = cls.DESCRIPTOR.full_name
        if name not in self._schema_ids:
            self._schema_ids[name] = self.writer.register_schema(
                name=name, encoding=SchemaEncoding.Protobuf,
                data=build_file_descriptor_set(cls).SerializeToString())
        channel_id = self.writer.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf,
                                                  schema_id=self._schema_ids[name])
        self.channels[topic] = channel_id
        return channel_id


def _library() -> str:
    from importlib.metadata import version

    return f"mcap {version('mcap')}, mcap-protobuf-support {version('mcap-protobuf-support')}"


def _stamp(ts: Any, ns: int) -> None:
    ts.seconds, ts.nanos = divmod(ns, _NS)


# A batch: (log time [ns], records), a record (channel id, data, publish time [ns]).
_Record = tuple[int, bytes, int]
_Batch = tuple[int, list[_Record]]


# --------------------------------------------------------------------------- the run directory

@dataclass(frozen=True)
class _Run:
    scenario: Scenario
    truth: np.ndarray
    summary: dict[str, Any]


def _load_run(run: Path) -> _Run:
    return _Run(*read_run_directory(run))


# --------------------------------------------------------------------------- truth-derived channels

def _wrap(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True)
class _Derived:
    """Per-tick figures from the truth table, (ticks,) or (ticks, m) each."""

    hx: np.ndarray
    hy: np.ndarray
    pairs: list[tuple[int, int, str]]
    distance: np.ndarray  # (ticks, pairs)
    margin: np.ndarray  # (ticks, pairs): connected pairs to both bounds, collision pairs to L_min
    followers: list[tuple[int, int, float]]  # (follower, parent, l_d)
    e_distance: np.ndarray  # (ticks, followers)
    bearing: np.ndarray
    desired_bearing: np.ndarray
    e_bearing: np.ndarray
    objectives: dict[str, np.ndarray]


def _running_min(a: np.ndarray) -> np.ndarray:
    return np.minimum.accumulate(a) if a.size else a


def _derive(s: Scenario, view: TruthView) -> _Derived:
    hx, hy = view.points(s.offset_m)
    b = s.bounds
    kinds = pair_kinds(s, hx[0], hy[0])
    pairs = [(i, j, kind) for (i, j), kind in kinds.items()]
    ticks = len(view.t)
    distance = np.empty((ticks, len(pairs)))
    margin = np.empty_like(distance)
    for c, (i, j, kind) in enumerate(pairs):
        distance[:, c] = np.hypot(hx[:, j] - hx[:, i], hy[:, j] - hy[:, i])
        margin[:, c] = (np.minimum(distance[:, c] - b.l_min_m, b.l_max_m - distance[:, c]) if kind != "collision"
                        else distance[:, c] - b.l_min_m)
    heading = frame_heading(s, view.t)
    followers = []
    e_l, phi, phi_d, e_phi = (np.empty((ticks, len(s.followers))) for _ in range(4))
    for c, spec in enumerate(s.followers):
        child, parent = spec.index, spec.parent
        target = s.target(child)
        followers.append((child, parent, target.l_d_m))
        e_l[:, c] = np.hypot(hx[:, parent] - hx[:, child], hy[:, parent] - hy[:, child]) - target.l_d_m
        phi[:, c] = np.arctan2(hy[:, parent] - hy[:, child], hx[:, parent] - hx[:, child])  # follower to parent
        phi_d[:, c] = _wrap(target.bearing_rad + heading)
        e_phi[:, c] = _wrap(phi[:, c] - target.bearing_rad - heading)
    connected = np.array([kind != "collision" for _, _, kind in pairs], dtype=bool)
    nan = np.full(ticks, np.nan)
    conn_margin = margin[:, connected].min(axis=1) if connected.any() else nan
    coll_distance = distance[:, ~connected].min(axis=1) if (~connected).any() else nan
    min_pair = distance.min(axis=1) if pairs else nan
    max_l = np.abs(e_l).max(axis=1) if followers else np.zeros(ticks)
    max_phi = np.abs(e_phi).max(axis=1) if followers else np.zeros(ticks)
    settled = view.t >= SETTLE_S
    steady_l = np.where(settled, np.maximum.accumulate(np.where(settled, max_l, 0.0)), np.nan)
    steady_phi = np.where(settled, np.maximum.accumulate(np.where(settled, max_phi, 0.0)), np.nan)
    run_conn = _running_min(conn_margin)
    run_coll = _running_min(coll_distance)
    limit = s.nominal.bus_voltage_v
    objectives = {
        "connectivity_margin_m": conn_margin, "min_connectivity_margin_m": run_conn,
        "connectivity_kept": ~(run_conn <= 0.0),  # NaN (no connected pair) keeps it
        "collision_distance_m": coll_distance, "min_collision_distance_m": run_coll,
        "no_collision": ~(run_coll <= b.l_min_m),
        "min_pair_distance_m": min_pair, "min_pair_distance_so_far_m": _running_min(min_pair),
        "max_distance_error_m": max_l, "max_bearing_error_rad": max_phi,
        "formation_within_bounds": (max_l <= ZETA_DISTANCE_M) & (max_phi <= ZETA_BEARING_RAD),
        "steady_max_distance_error_m": steady_l, "steady_max_bearing_error_rad": steady_phi,
        "at_voltage_limit": np.any(np.abs(view.u) >= limit * (1 - 1e-9), axis=(1, 2)),
    }
    return _Derived(hx, hy, pairs, distance, margin, followers, e_l, phi, phi_d, e_phi, objectives)


def _color(c: Any, rgba: tuple[float, float, float, float]) -> None:
    c.r, c.g, c.b, c.a = rgba


_LEADER_RGBA = (0.85, 0.2, 0.2, 0.9)
_FOLLOWER_RGBA = (0.2, 0.45, 0.85, 0.9)
_POINT_RGBA = (1.0, 1.0, 1.0, 1.0)
_DESIRED_RGBA = (0.3, 0.9, 0.3, 0.6)
_OK_RGBA = (0.2, 0.8, 0.2, 1.0)
_NEAR_RGBA = (1.0, 0.75, 0.0, 1.0)
_BROKEN_RGBA = (1.0, 0.1, 0.1, 1.0)
_COLLISION_RGBA = (1.0, 0.5, 0.0, 0.8)


def _static_scene(s: Scenario, t0_ns: int) -> SceneUpdate:
    """The robots in their own frames (cube, heading arrow, offset point, L_min / 2 disc) and the leader's path."""
    update = SceneUpdate()
    half = s.nominal.half_axle_m
    d = s.offset_m
    for k in range(s.robot_count):
        e = update.entities.add(frame_id=f"robot{k}", id=f"robot{k}", frame_locked=True)
        _stamp(e.timestamp, t0_ns)
        rgba = _LEADER_RGBA if k == 0 else _FOLLOWER_RGBA
        cube = e.cubes.add()
        cube.pose.orientation.w = 1.0
        cube.size.x, cube.size.y, cube.size.z = 1.6 * half, 2.0 * half, 0.6 * half
        _color(cube.color, rgba)
        arrow = e.arrows.add(shaft_length=1.2 * half, shaft_diameter=0.15 * half, head_length=0.5 * half,
                             head_diameter=0.35 * half)
        arrow.pose.position.z = 0.35 * half
        arrow.pose.orientation.w = 1.0
        _color(arrow.color, (1.0, 1.0, 1.0, 0.9))
        point = e.spheres.add()
        point.pose.position.x = d
        point.pose.orientation.w = 1.0
        point.size.x = point.size.y = point.size.z = 0.35 * half
        _color(point.color, _POINT_RGBA)
        disc = e.lines.add(type=LinePrimitive.LINE_LOOP, thickness=0.01)
        disc.pose.orientation.w = 1.0
        for a in np.linspace(0.0, 2 * np.pi, 48, endpoint=False).tolist():
            disc.points.add(x=d + 0.5 * s.bounds.l_min_m * math.cos(a), y=0.5 * s.bounds.l_min_m * math.sin(a))
        _color(disc.color, (*rgba[:3], 0.5))
        text = e.texts.add(billboard=True, font_size=14.0, scale_invariant=True,
                           text="leader (robot 0)" if k == 0 else f"robot {k}")
        text.pose.position.z = 2.0 * half
        text.pose.orientation.w = 1.0
        _color(text.color, (1.0, 1.0, 1.0, 1.0))
    path = update.entities.add(frame_id=WORLD, id="leader_path")
    _stamp(path.timestamp, t0_ns)
    line = path.lines.add(type=LinePrimitive.LINE_STRIP, thickness=0.01)
    line.pose.orientation.w = 1.0
    samples = max(2, min(2000, int(s.duration_s * 20) + 1))
    for t in np.linspace(0.0, s.duration_s, samples).tolist():
        p = s.path.sample(t)
        line.points.add(x=p.hx_m, y=p.hy_m)
    _color(line.color, (0.7, 0.7, 0.7, 0.6))
    return update


def _formation_scene(s: Scenario, dv: _Derived, k: int, t_ns: int) -> SceneUpdate:
    """Every pair's line (connected pairs green, amber inside the margin, red out of bounds; collision pairs
    orange when within L_p), and each follower's desired offset point."""
    update = SceneUpdate()
    e = update.entities.add(frame_id=WORLD, id="formation")
    _stamp(e.timestamp, t_ns)
    hx, hy = dv.hx[k], dv.hy[k]
    m = s.bounds.l_p_m - s.bounds.l_min_m  # a collision pair shows once it is within L_p
    warn = s.bounds.connectivity_margin_m
    for c, (i, j, kind) in enumerate(dv.pairs):
        margin = float(dv.margin[k, c])
        if kind == "collision":
            if margin >= m:
                continue
            rgba = _COLLISION_RGBA if margin > 0 else _BROKEN_RGBA
        else:
            rgba = _OK_RGBA if margin >= warn else _NEAR_RGBA if margin > 0 else _BROKEN_RGBA
        line = e.lines.add(type=LinePrimitive.LINE_LIST, thickness=0.02 if kind == "formation" else 0.008)
        line.pose.orientation.w = 1.0
        line.points.add(x=float(hx[i]), y=float(hy[i]))
        line.points.add(x=float(hx[j]), y=float(hy[j]))
        _color(line.color, rgba)
    for c, (_, parent, l_d) in enumerate(dv.followers):
        bearing = float(dv.desired_bearing[k, c])  # follower to parent
        sphere = e.spheres.add()
        sphere.pose.position.x = float(hx[parent]) - l_d * math.cos(bearing)
        sphere.pose.position.y = float(hy[parent]) - l_d * math.sin(bearing)
        sphere.pose.orientation.w = 1.0
        sphere.size.x = sphere.size.y = sphere.size.z = 0.06
        _color(sphere.color, _DESIRED_RGBA)
    return update


def _timing_samples(run: Path, robots: int, ticks: int) -> dict[int, tuple[list[float], list[float]]]:
    """Each firmware's per-tick compute and feedback-to-voltage samples [us], where they map onto the ticks."""
    found = {}
    for k in range(robots):
        path = run / "timing" / f"robot{k}_samples.npz"
        if not path.is_file():
            continue
        try:
            with np.load(path) as samples:
                compute, latency = samples["compute"], samples["feedback_to_voltage"]
        except (OSError, ValueError, KeyError) as exc:
            raise RunDirectoryError(f"{path}: cannot be read: {exc}") from None
        if len(compute) == len(latency) == ticks:  # lockstep: one sample per tick (else not mappable)
            found[k] = ((compute * 1e-3).tolist(), (latency * 1e-3).tolist())
    return found


def _truth_batches(out: _Out, run: _Run, view: TruthView, dv: _Derived,
                   timing: dict[int, tuple[list[float], list[float]]], scene_every: int) -> Iterator[_Batch]:
    s, own = run.scenario, _schemas().own
    n = s.robot_count
    times = np.round(view.t * 1e9).astype(np.int64).tolist()
    x, y = view.x.tolist(), view.y.tolist()
    w, i_a, u = view.w.tolist(), view.i.tolist(), view.u.tolist()
    half = (view.theta * 0.5)
    qz, qw = np.sin(half).tolist(), np.cos(half).tolist()

    tf_id = out.channel("/tf", FrameTransforms)
    tf = FrameTransforms()
    for k in range(n):
        tf.transforms.add(parent_frame_id=WORLD, child_frame_id=f"robot{k}")
    pose_ids = [out.channel(f"/robot{k}/pose", PoseInFrame) for k in range(n)]
    poses = [PoseInFrame(frame_id=WORLD) for _ in range(n)]
    wheel_ids = [out.channel(f"/robot{k}/wheels", own["WheelState"]) for k in range(n)]
    wheels = [own["WheelState"](robot=k) for k in range(n)]
    static_id = out.channel("/scene/static", SceneUpdate)
    scene_id = out.channel("/scene/formation", SceneUpdate)
    error_ids = [out.channel(f"/formation/errors/robot{child}", own["FormationError"])
                 for child, _, _ in dv.followers]
    errors = [own["FormationError"](follower=child, parent=parent, desired_distance_m=l_d,
                                    zeta1_m=ZETA_DISTANCE_M, zeta2_rad=ZETA_BEARING_RAD)
              for child, parent, l_d in dv.followers]
    b = s.bounds
    pairs_id = out.channel("/formation/pairs", own["PairDistances"])
    pairs = own["PairDistances"](l_min_m=b.l_min_m, l_max_m=b.l_max_m, l_p_m=b.l_p_m,
                                 connectivity_margin_m=b.connectivity_margin_m)
    for i, j, kind in dv.pairs:
        pairs.pairs.add(i=i, j=j, name=f"{i}-{j}", kind=kind)
    objectives_id = out.channel("/objectives", own["Objectives"])
    objectives = own["Objectives"](l_min_m=b.l_min_m, l_max_m=b.l_max_m, zeta1_m=ZETA_DISTANCE_M,
                                   zeta2_rad=ZETA_BEARING_RAD)
    timing_ids = {k: out.channel(f"/timing/robot{k}", own["FirmwareTiming"]) for k in sorted(timing)}
    timings = {k: own["FirmwareTiming"](robot=k) for k in timing}

    e_l, bearing, bearing_d = dv.e_distance.tolist(), dv.bearing.tolist(), dv.desired_bearing.tolist()
    e_b = dv.e_bearing.tolist()
    distance, margin = dv.distance.tolist(), dv.margin.tolist()
    obj = {name: values.tolist() for name, values in dv.objectives.items()}
    obj_items = list(obj.items())
    for k, t_ns in enumerate(times):
        records: list[_Record] = []
        add = records.append
        if k == 0:
            add((static_id, _static_scene(s, t_ns).SerializeToString(), t_ns))
        xs, ys, zs, ws = x[k], y[k], qz[k], qw[k]
        for r, transform in enumerate(tf.transforms):
            _stamp(transform.timestamp, t_ns)
            transform.translation.x, transform.translation.y = xs[r], ys[r]
            transform.rotation.z, transform.rotation.w = zs[r], ws[r]
        add((tf_id, tf.SerializeToString(), t_ns))
        wk, ik, uk = w[k], i_a[k], u[k]
        for r in range(n):
            pose = poses[r]
            _stamp(pose.timestamp, t_ns)
            pose.pose.position.x, pose.pose.position.y = xs[r], ys[r]
            pose.pose.orientation.z, pose.pose.orientation.w = zs[r], ws[r]
            add((pose_ids[r], pose.SerializeToString(), t_ns))
            wheel = wheels[r]
            _stamp(wheel.timestamp, t_ns)
            (wheel.w_r_rad_s, wheel.w_l_rad_s), (wheel.i_r_a, wheel.i_l_a) = wk[r], ik[r]
            wheel.u_r_v, wheel.u_l_v = uk[r]
            add((wheel_ids[r], wheel.SerializeToString(), t_ns))
        for c, error in enumerate(errors):
            _stamp(error.timestamp, t_ns)
            error.distance_m = error.desired_distance_m + e_l[k][c]
            error.distance_error_m = e_l[k][c]
            error.bearing_rad, error.desired_bearing_rad = bearing[k][c], bearing_d[k][c]
            error.bearing_error_rad = e_b[k][c]
            add((error_ids[c], error.SerializeToString(), t_ns))
        _stamp(pairs.timestamp, t_ns)
        for c, pair in enumerate(pairs.pairs):
            pair.distance_m, pair.margin_m = distance[k][c], margin[k][c]
        add((pairs_id, pairs.SerializeToString(), t_ns))
        _stamp(objectives.timestamp, t_ns)
        for name, values in obj_items:
            setattr(objectives, name, values[k])
        add((objectives_id, objectives.SerializeToString(), t_ns))
        for r, sample in timings.items():
            _stamp(sample.timestamp, t_ns)
            sample.compute_us, sample.feedback_to_voltage_us = timing[r][0][k], timing[r][1][k]
            add((timing_ids[r], sample.SerializeToString(), t_ns))
        if k % scene_every == 0 or k == len(times) - 1:
            add((scene_id, _formation_scene(s, dv, k, t_ns).SerializeToString(), t_ns))
        yield t_ns, records


# --------------------------------------------------------------------------- CAN logs

# The candump -L lines python-can's CanutilsLogWriter writes for classic data frames.
_CANDUMP_LINE = re.compile(r"\((\d+)\.(\d{1,9})\) (\S+) ([0-9A-Fa-f]{3}|[01][0-9A-Fa-f]{7})#((?:[0-9A-Fa-f]{2}){0,8})"
                           r"(?: [RT])?")


class _Frame(NamedTuple):
    wall_ns: int  # the candump timestamp [ns since the epoch]
    channel: str
    can_id: int
    extended: bool
    remote: bool
    error: bool
    dlc: int
    data: bytes


def _read_log(path: Path) -> tuple[Iterator[_Frame], int]:
    """The frames of one candump log, in file order (parsed as they are taken), and the number of
    cut-short lines dropped (0 or 1).

    Lines of classic data frames are parsed here (python-can's reader builds a ``can.Message`` per line,
    several times the cost); any other line (remote, error, FD frames) goes through python-can's
    ``CanutilsLogReader``. A last line without an end of line (a process stopped mid-write) is dropped
    and counted.

    Raises
    ------
    RunDirectoryError
        If the file cannot be read (here) or, when the frames are taken, a line is not a candump ``-L``
        line (naming the line).
    """
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise RunDirectoryError(f"{path}: cannot be read: {exc}") from None
    dropped = 0
    if text and not text.endswith("\n"):
        text, dropped = text[: text.rfind("\n") + 1], 1
    return _parse_lines(path, text), dropped


def _parse_lines(path: Path, text: str) -> Iterator[_Frame]:
    match = _CANDUMP_LINE.fullmatch
    fromhex = bytes.fromhex
    for number, line in enumerate(text.splitlines(), 1):
        m = match(line)
        if m is not None:
            sec, frac, channel, ident, data_hex = m.groups()
            data = fromhex(data_hex)
            yield _Frame(int(sec) * _NS + int(frac.ljust(9, "0")), channel, int(ident, 16), len(ident) > 3,
                         False, False, len(data), data)
        elif line.strip():
            yield from _parse_python_can(path, number, line)


def _parse_python_can(path: Path, number: int, line: str) -> list[_Frame]:
    import io

    from can.io.canutils import CanutilsLogReader

    try:
        with CanutilsLogReader(io.StringIO(line + "\n")) as reader:
            messages = list(reader)
    except (ValueError, IndexError) as exc:
        raise RunDirectoryError(f"{path} line {number}: not a candump -L line ({exc}): {line[:60]!r}") from None
    return [_Frame(round(m.timestamp * _NS), str(m.channel if m.channel is not None else path.stem),
                   m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.dlc,
                   bytes(m.data or b"")) for m in messages]


def _ts(ns: int) -> dict[str, int]:
    seconds, nanos = divmod(ns, _NS)
    return {"seconds": seconds, "nanos": nanos}


class _BusExport:
    """One bus's channels: each frame raw on ``/can/BUS/raw`` and, when it decodes, on ``/can/BUS/NAME``."""

    def __init__(self, out: _Out, bus: str, dbc_name: str) -> None:
        schemas = _schemas(dbc_name)
        self.out, self.bus = out, bus
        self.dbc, self.sync_id = schemas.dbc, schemas.sync_id
        self.raw_cls = schemas.own["CanFrame"]
        self.raw_id = out.channel(f"/can/{bus}/raw", self.raw_cls)
        self.decoded_ids: dict[int, int] = {}

    def decode(self, frame: _Frame) -> tuple[_DbcFrame | None, tuple[Any, ...] | None, str]:
        """The frame's DBC message and values, or why it does not decode."""
        if frame.remote or frame.error:
            return None, None, "not a classic data frame"
        spec = self.dbc.get(frame.can_id)
        if spec is None or spec.layout.is_extended != frame.extended:
            return None, None, f"unknown arbitration id 0x{frame.can_id:03X}"
        try:
            return spec, spec.layout.unpack(frame.data), ""
        except CanCodecError as exc:
            return None, None, str(exc)

    def records(self, frame: _Frame, spec: _DbcFrame | None, values: tuple[Any, ...] | None, error: str,
                tick: int, t_ns: int) -> list[_Record]:
        stamp = _ts(t_ns)
        raw = self.raw_cls(timestamp=stamp, receive_time=_ts(frame.wall_ns), bus=frame.channel, plant_tick=tick,
                           id=frame.can_id, extended=frame.extended, remote=frame.remote, error_frame=frame.error,
                           dlc=frame.dlc, data=frame.data.hex().upper(),
                           message=spec.layout.name if spec is not None else "", decode_error=error)
        records: list[_Record] = [(self.raw_id, raw.SerializeToString(), frame.wall_ns)]
        if spec is None or values is None:
            return records
        channel_id = self.decoded_ids.get(frame.can_id)
        if channel_id is None:
            channel_id = self.decoded_ids[frame.can_id] = self.out.channel(f"/can/{self.bus}/{spec.layout.name}",
                                                                           spec.cls)
        fields = dict(zip(spec.names, values, strict=True))
        for index, label, labels in spec.choices:
            fields[label] = labels.get(int(values[index]), "")
        if spec.layout.has_crc:
            fields[CRC_SIGNAL] = frame.data[-1]
        decoded = spec.cls(timestamp=stamp, bus=frame.channel, plant_tick=tick, **fields)
        records.append((channel_id, decoded.SerializeToString(), frame.wall_ns))
        return records

    def batches(self, frames: Iterable[_Frame], period_ns: int) -> Iterator[_Batch]:
        """The frames placed on the simulated axis by their tick (module docstring), as batches in time order."""
        pending: list[tuple[_Frame, _DbcFrame | None, tuple[Any, ...] | None, str]] = []
        tick: int | None = None  # of the last SYNC, unwrapped
        last_raw = 0
        records = self.records
        for frame in frames:
            spec, values, error = self.decode(frame)
            if values is not None and frame.can_id == self.sync_id:
                raw_tick = int(values[0])
                tick = raw_tick if tick is None else tick + ((raw_tick - last_raw) % _UINT32)
                last_raw = raw_tick
                t_ns = tick * period_ns
                batch: list[_Record] = []
                for item in pending:  # the plant's frames of this tick, sent before its SYNC
                    batch += records(*item, tick, t_ns)
                pending.clear()
                batch += records(frame, spec, values, error, tick, t_ns)
                yield t_ns, batch
            elif tick is None or (spec is not None and spec.plant_side):
                pending.append((frame, spec, values, error))
            else:
                yield tick * period_ns, records(frame, spec, values, error, tick, tick * period_ns)
        if pending and tick is not None:  # the plant stopped before this tick's SYNC
            yield tick * period_ns, [r for item in pending for r in records(*item, tick, tick * period_ns)]
        elif pending:  # no SYNC at all: the log's own clock
            first = pending[0][0].wall_ns
            for item in pending:
                t_ns = max(0, item[0].wall_ns - first)
                yield t_ns, records(*item, -1, t_ns)


# --------------------------------------------------------------------------- firmware traces

def _read_traces(run: Path, robots: int) -> dict[int, FirmwareTrace]:
    """Every firmware trace the run directory holds (``trace/robotK.trace``), by robot; one that is
    there but cannot be used is the run directory's error."""
    found, problems = read_traces(run, robots)
    if problems:
        path, why = next(iter(problems.items()))
        raise RunDirectoryError(f"{path}: {why}")
    return found


def _status_label(status: int) -> str:
    return "|".join(flag.name or "" for flag in NeighbourStatus if flag and status & flag) or "OK"


def _neighbour_fields(state: NeighbourState, t_ns: int, period_ns: int) -> dict[str, Any]:
    """A ``formation_sil.NeighbourState``'s fields; its timestamp is the publishing tick's, ``age_s`` its age
    at ``t_ns``."""
    return {"timestamp": _ts(state.tick * period_ns), "robot": state.robot_id, "tick": state.tick,
            "stamp_ns": state.stamp_ns, "age_s": (t_ns - state.stamp_ns) * 1e-9, "x_m": state.x_m, "y_m": state.y_m,
            "theta_rad": state.theta_rad, "hx_m": state.hx_m, "hy_m": state.hy_m, "hvx_m_s": state.hvx_m_s,
            "hvy_m_s": state.hvy_m_s, "omega_rad_s": state.omega_rad_s,
            "frame_heading_rad": state.frame_heading_rad, "frame_rate_rad_s": state.frame_rate_rad_s,
            "status": int(state.status), "status_label": _status_label(int(state.status))}


def _trace_batches(out: _Out, run: _Run, view: TruthView, dv: _Derived, k: int,
                   trace: FirmwareTrace) -> Iterator[_Batch]:
    """Robot ``k``'s own view, tick by tick (module docstring): estimate, state, formation errors, the
    neighbour states it was handed (when they change) and the states it published."""
    own = _schemas().own
    period = trace.period_ns
    estimate_id = out.channel(f"/robot{k}/estimate", PoseInFrame)
    state_id = out.channel(f"/robot{k}/firmware", own["FirmwareState"])
    follower = next(((c, parent) for c, (child, parent, _) in enumerate(dv.followers) if child == k), None)
    errors_id = out.channel(f"/robot{k}/firmware_errors", own["FirmwareFormationError"]) if follower else None
    neighbours_id = out.channel(f"/robot{k}/neighbours", own["NeighbourStates"]) if trace.neighbours else None
    published_id = out.channel(f"/robot{k}/published", own["NeighbourState"]) if trace.published else None
    rows = len(view.t)
    values = trace.values
    ticks, t_ns_all, wall_all, flags_all = (a.tolist() for a in (trace.ticks, trace.t_ns, trace.wall_ns, trace.flags))
    xs, ys, th = values[:, 0], values[:, 1], values[:, 2]
    qz, qw = np.sin(0.5 * th).tolist(), np.cos(0.5 * th).tolist()
    idx = np.clip(trace.ticks, 0, max(rows - 1, 0))
    in_truth = (trace.ticks < rows).tolist()
    dx, dy = xs - view.x[idx, k], ys - view.y[idx, k]
    dth = _wrap(th - view.theta[idx, k])
    err = np.column_stack([dx, dy, dth, np.hypot(dx, dy)]).tolist()
    truth_e = (np.column_stack([dv.e_distance[idx, follower[0]], dv.e_bearing[idx, follower[0]]]).tolist()
               if follower else None)
    rows_v = values.tolist()
    pose = PoseInFrame(frame_id=WORLD)
    state = own["FirmwareState"](robot=k)
    error = own["FirmwareFormationError"](follower=k, parent=follower[1]) if follower else None
    neighbours = list(trace.neighbours)
    published = list(trace.published)
    n_at = p_at = 0
    nan = math.nan
    for r, tick in enumerate(ticks):
        t_ns, wall_ns = t_ns_all[r], wall_all[r]
        records: list[_Record] = []
        add = records.append
        while n_at < len(neighbours) and neighbours[n_at][0] <= tick:
            n_tick, states = neighbours[n_at]
            n_at += 1
            if n_tick == tick and neighbours_id is not None:
                msg = own["NeighbourStates"](timestamp=_ts(t_ns), robot=k, tick=tick,
                                             states=[_neighbour_fields(st, t_ns, period) for st in states])
                add((neighbours_id, msg.SerializeToString(), wall_ns))
        v = rows_v[r]
        _stamp(pose.timestamp, t_ns)
        pose.pose.position.x, pose.pose.position.y = v[0], v[1]
        pose.pose.orientation.z, pose.pose.orientation.w = qz[r], qw[r]
        add((estimate_id, pose.SerializeToString(), wall_ns))
        _stamp(state.timestamp, t_ns)
        _stamp(state.record_time, wall_ns)
        state.tick = tick
        (state.x_m, state.y_m, state.theta_rad, state.v_right_rad_s, state.v_left_rad_s, state.hx_m, state.hy_m,
         state.hvx_m_s, state.hvy_m_s) = v[:9]
        state.right_v, state.left_v = v[11], v[12]
        f = flags_all[r]
        state.armed, state.hold = bool(f & TickFlags.ARMED), bool(f & TickFlags.HOLD)
        state.right_saturated = bool(f & TickFlags.RIGHT_SATURATED)
        state.left_saturated = bool(f & TickFlags.LEFT_SATURATED)
        state.neighbour_lost = bool(f & TickFlags.NEIGHBOUR_LOST)
        e = err[r] if in_truth[r] else (nan, nan, nan, nan)
        state.x_error_m, state.y_error_m, state.theta_error_rad, state.position_error_m = e
        add((state_id, state.SerializeToString(), wall_ns))
        if error is not None and errors_id is not None and truth_e is not None:
            _stamp(error.timestamp, t_ns)
            error.tick = tick
            error.distance_error_m, error.bearing_error_rad = v[9], v[10]
            error.parent_known = not math.isnan(v[9])
            error.truth_distance_error_m, error.truth_bearing_error_rad = truth_e[r] if in_truth[r] else (nan, nan)
            add((errors_id, error.SerializeToString(), wall_ns))
        while p_at < len(published) and published[p_at][0] <= tick:
            p_tick, st = published[p_at]
            p_at += 1
            if published_id is not None:
                msg = own["NeighbourState"](**_neighbour_fields(st, p_tick * period, period))
                add((published_id, msg.SerializeToString(), wall_ns))
        yield t_ns, records


# --------------------------------------------------------------------------- MAVLink

_MAVLINK_V1, _MAVLINK_V2 = 0xFE, 0xFD
_SIGNED = 0x01


class _Tlog(NamedTuple):
    direction: str  # "out": sent by a vehicle; "in": sent by a ground station
    path: Path
    packets: list[tuple[int, bytes]]  # (wall time [us since the epoch], raw frame)
    cut_short_bytes: int


def _split_tlog(data: bytes) -> tuple[list[tuple[int, bytes]], int]:
    """The (timestamp, frame) packets of a tlog, framed by the MAVLink header's length; a partial
    last packet is dropped and counted. Raises ValueError at bytes that are not a frame."""
    packets = []
    at, size = 0, len(data)
    while at + 8 < size:
        stamp = int.from_bytes(data[at:at + 8], "big")
        marker = data[at + 8]
        if marker == _MAVLINK_V2:
            if at + 11 > size:
                break
            length = 12 + data[at + 9] + (13 if data[at + 10] & _SIGNED else 0)
        elif marker == _MAVLINK_V1:
            length = 8 + data[at + 9]
        else:
            raise ValueError(f"byte {at + 8}: 0x{marker:02X} does not start a MAVLink frame")
        if at + 8 + length > size:
            break
        packets.append((stamp, data[at + 8:at + 8 + length]))
        at += 8 + length
    return packets, size - at


def _read_tlogs(run: Path) -> list[_Tlog]:
    """The MAVLink router's tlogs (``mavlink/``; see ``hil.mavlink_router``)."""
    from hil.mavlink_router import TLOG_FROM_GROUND, TLOG_FROM_VEHICLES

    found = []
    for name, direction in ((TLOG_FROM_VEHICLES, "out"), (TLOG_FROM_GROUND, "in")):
        path = run / "mavlink" / name
        if not path.is_file():
            continue
        try:
            packets, cut = _split_tlog(path.read_bytes())
        except (OSError, ValueError) as exc:
            raise RunDirectoryError(f"{path}: cannot be read: {exc}") from None
        found.append(_Tlog(direction, path, packets, cut))
    return found


_SYNC_LINE = r"^\((\d+)\.(\d{1,9})\) \S+ %03X#([0-9A-Fa-f]{2,16})"


def _sync_clock(run: Path, dbc_name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(wall_ns, tick)``, both ascending: for each plant tick the earliest wall time at which any bus's
    candump log received its SYNC (a running maximum, so that the map is monotone), SYNC as the run's
    DBC ``dbc_name`` defines it. Empty without logs."""
    schemas = _schemas(dbc_name)
    layout = schemas.dbc[schemas.sync_id].layout
    pattern = re.compile(_SYNC_LINE % schemas.sync_id, re.MULTILINE)
    first: dict[int, int] = {}
    for path in sorted((run / "can").glob("*.log")):
        try:
            text = path.read_text(encoding="ascii")
        except (OSError, UnicodeDecodeError) as exc:
            raise RunDirectoryError(f"{path}: cannot be read: {exc}") from None
        tick: int | None = None
        last_raw = 0
        for m in pattern.finditer(text):
            try:
                raw = int(layout.unpack(bytes.fromhex(m.group(3)))[0])
            except CanCodecError:
                continue
            tick = raw if tick is None else tick + ((raw - last_raw) % _UINT32)
            last_raw = raw
            wall = int(m.group(1)) * _NS + int(m.group(2).ljust(9, "0"))
            if wall < first.get(tick, wall + 1):
                first[tick] = wall
    ticks = np.array(sorted(first), dtype=np.int64)
    walls = np.maximum.accumulate(np.array([first[t] for t in ticks.tolist()], dtype=np.int64)) if first else \
        np.empty(0, dtype=np.int64)
    return walls, ticks


def _json_value(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if isinstance(value, list):
        return [_json_value(v) for v in value]
    return value


def _mavlink_topic(tlog: _Tlog, msg: Any, robots: int) -> tuple[str, int]:
    """The channel of a message and its target system (0: none). A vehicle's message goes to its robot's
    ``out``; a ground station's to its target robot's ``in``, or ``/mavlink/broadcast/in`` without one."""
    target = getattr(msg, "target_system", None)
    target = int(target) if isinstance(target, int) else 0
    if tlog.direction == "out":
        system = msg.get_srcSystem()
    else:
        system = target
        if system == 0:
            return "/mavlink/broadcast/in", 0
    name = f"robot{system - 1}" if 1 <= system <= robots else f"system{system}"
    return f"/mavlink/{name}/{tlog.direction}", target


def _mavlink_batches(out: _Out, tlogs: list[_Tlog], clock: tuple[np.ndarray, np.ndarray],
                     s: Scenario) -> Iterator[_Batch]:
    """Every tlog packet as a ``formation_sil.MavlinkMessage``, placed on the simulated axis by the SYNC
    clock (module docstring), in time order."""
    from pymavlink.dialects.v20 import common as mavlink2  # the dialect explicitly, never via mavutil

    cls = _schemas().own["MavlinkMessage"]
    walls, ticks = clock
    first_us = min((p[0][0] for t in tlogs for p in [t.packets] if p), default=0)
    items: list[tuple[int, int, int, bytes, int]] = []  # (t_ns, order, channel, data, wall time [ns])
    order = 0
    for tlog in tlogs:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        for stamp_us, frame in tlog.packets:
            decoded = parser.parse_buffer(frame) or []
            msg = next((m for m in decoded if not isinstance(m, mavlink2.MAVLink_bad_data)), None)
            wall_ns = stamp_us * 1000
            if ticks.size:
                at = int(np.searchsorted(walls, wall_ns, side="right")) - 1
                tick = int(ticks[max(at, 0)])
                t_ns = tick * s.period_ns
            else:  # no SYNC to map through: the tlog's own clock from its first packet
                tick, t_ns = -1, max(0, (stamp_us - first_us) * 1000)
            signed = frame[0] == _MAVLINK_V2 and bool(frame[2] & _SIGNED)
            seq = frame[4] if frame[0] == _MAVLINK_V2 else frame[2]
            if msg is None:
                topic, target = f"/mavlink/undecoded/{tlog.direction}", 0
                fields: dict[str, Any] = {"name": "", "msgid": 0, "sysid": 0, "compid": 0, "fields_json": "{}"}
            else:
                topic, target = _mavlink_topic(tlog, msg, s.robot_count)
                content = {k: _json_value(v) for k, v in msg.to_dict().items() if k != "mavpackettype"}
                fields = {"name": msg.get_type(), "msgid": msg.get_msgId(), "sysid": msg.get_srcSystem(),
                          "compid": msg.get_srcComponent(), "fields_json": json.dumps(content, allow_nan=False)}
            target_component = getattr(msg, "target_component", 0) if msg is not None else 0
            record = cls(timestamp=_ts(t_ns), receive_time=_ts(wall_ns), plant_tick=tick, direction=tlog.direction,
                         seq=seq, target_system=target,
                         target_component=target_component if isinstance(target_component, int) else 0,
                         signed=signed, raw=frame.hex().upper(), **fields)
            items.append((t_ns, order, out.channel(topic, cls), record.SerializeToString(), wall_ns))
            order += 1
    items.sort(key=itemgetter(0, 1))
    for t_ns, _, channel_id, data, wall_ns in items:
        yield t_ns, [(channel_id, data, wall_ns)]


# --------------------------------------------------------------------------- the export

def write_mcap(run_dir: Path, out: Path | None = None, *, scene_rate_hz: float = SCENE_RATE_HZ,
               can: bool = True) -> Path:
    """Write the MCAP file of a run directory; return its path.

    Parameters
    ----------
    run_dir : Path
        A run directory (``truth.csv``, ``scenario.toml``, ``summary.json``; ``can/*.log``, ``timing/`` and
        ``mavlink/*.tlog`` where the rig wrote them: an in-process run has none, and its file has no CAN,
        timing or MAVLink channels; ``trace/`` where the firmware wrote their traces).
    out : Path, optional
        The file to write; default ``run_dir / "run.mcap"``. Written to a temporary file beside it and
        renamed: an export that fails leaves no partial file.
    scene_rate_hz : float
        Rate of ``/scene/formation`` in simulated time [Hz], at most the control rate (every other
        channel is written at its own rate: every tick or every frame).
    can : bool
        Export the CAN logs (raw and decoded). False leaves them out (most of the file and of the time).

    Raises
    ------
    RunDirectoryError
        If ``run_dir`` is not a run directory or one of its files cannot be read (the message names it).
    ValueError
        If ``scene_rate_hz`` is not positive.
    OSError
        If ``out`` cannot be written.
    """
    if not scene_rate_hz > 0:
        raise ValueError(f"scene_rate_hz must be > 0 Hz, got {scene_rate_hz}")
    run_dir = Path(run_dir)
    out = run_dir / DEFAULT_NAME if out is None else Path(out)
    run = _load_run(run_dir)
    s = run.scenario
    logs = sorted((run_dir / "can").glob("*.log")) if can else []
    bus_frames = {}
    dropped = {}
    for path in logs:
        bus_frames[path.stem], dropped[path.stem] = _read_log(path)
    scene_every = max(1, round(s.control_rate_hz / scene_rate_hz))
    timing = _timing_samples(run_dir, s.robot_count, len(run.truth))
    traces = _read_traces(run_dir, s.robot_count)
    mavlink = _read_tlogs(run_dir)
    partial = out.with_name(f".{out.name}.partial")
    try:
        with open(partial, "wb") as stream:
            mcap = _Out(stream)
            view = TruthView.of(run.truth, s.robot_count)
            dv = _derive(s, view)
            streams = [_truth_batches(mcap, run, view, dv, timing, scene_every)]
            streams += [_trace_batches(mcap, run, view, dv, k, trace) for k, trace in traces.items()]
            dbc_name = driver_profile(s).dbc
            streams += [_BusExport(mcap, bus, dbc_name).batches(frames, s.period_ns)
                        for bus, frames in bus_frames.items()]
            if mavlink:
                streams.append(_mavlink_batches(mcap, mavlink, _sync_clock(run_dir, dbc_name), s))
            add = mcap.writer.add_message
            for t_ns, records in heapq.merge(*streams, key=itemgetter(0)):
                for channel_id, data, publish_ns in records:
                    add(channel_id, t_ns, data, publish_ns)
            # After the data (metadata and attachments may sit anywhere): the count of cut-short lines is known.
            _write_attachments(mcap.writer, run_dir, run, dropped, scene_every,
                               {k: t.cut_short_bytes for k, t in traces.items()},
                               {t.path.name: t.cut_short_bytes for t in mavlink})
            mcap.writer.finish()
        os.replace(partial, out)
    finally:
        if partial.exists():
            partial.unlink()
    return out


def _write_attachments(writer: McapFile, run_dir: Path, run: _Run, dropped: dict[str, int], scene_every: int,
                       trace_cut: dict[int, int], tlog_cut: dict[str, int]) -> None:
    s, summary = run.scenario, run.summary
    meta = {key: str(summary.get(key, "")) for key in ("scenario", "seed", "mode", "controller", "ended",
                                                         "all_pass", "simulated_s", "wall_s", "build")}
    meta.update({
        "robots": str(s.robot_count), "period_ns": str(s.period_ns),
        "log_time": "simulated time [ns since the start of the run]",
        "can_alignment": "frame at the tick it belongs to (plant and driver frames: the SYNC after them; others: "
                         "the SYNC before them); candump wall time in receive_time and the publish time",
        "scene_every_ticks": str(scene_every),
        "trace_alignment": "each firmware tick at its sample time (tick x period); its wall time in record_time",
        "mavlink_alignment": "wall clock of the router's tlog mapped through the CAN logs' SYNC frames: a message "
                             "at the tick of the last SYNC received before it; wall time in receive_time",
    })
    meta.update({f"trace_cut_short_bytes_robot{k}": str(n) for k, n in trace_cut.items() if n})
    meta.update({f"tlog_cut_short_bytes_{name}": str(n) for name, n in tlog_cut.items() if n})
    meta.update({f"can_cut_short_lines_{bus}": str(n) for bus, n in dropped.items() if n})
    writer.add_metadata("run", meta)
    files = [run_dir / name for name in ("scenario.toml", "summary.json", "report.md")]
    files += [run_dir / "can" / "bus_stats.json", *sorted((run_dir / "timing").glob("*.json"))]
    media = {".toml": "application/toml", ".json": "application/json", ".md": "text/markdown"}
    for path in files:
        if path.is_file():
            writer.add_attachment(str(path.relative_to(run_dir)), media[path.suffix], path.read_bytes())
    writer.add_attachment(LAYOUT_RESOURCE, "application/json", layout_path().read_bytes())


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.mcap_export DIR [--out FILE]``: 0 written, 2 bad run directory or output."""
    parser = argparse.ArgumentParser(prog="python -m hil.mcap_export",
                                     description="Export a run directory to one MCAP file for Foxglove.")
    parser.add_argument("run_dir", type=Path, help="the run directory")
    parser.add_argument("--out", type=Path, help=f"the MCAP file (default RUN_DIR/{DEFAULT_NAME})")
    parser.add_argument("--scene-rate", type=float, default=SCENE_RATE_HZ,
                        help=f"rate of /scene/formation [Hz of simulated time] (default {SCENE_RATE_HZ:g})")
    parser.add_argument("--no-can", action="store_true", help="leave the CAN logs out")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")
    args = parser.parse_args(argv)
    if not args.scene_rate > 0:
        parser.error(f"--scene-rate must be > 0 Hz, got {args.scene_rate}")
    start = time.monotonic()
    try:
        path = write_mcap(args.run_dir, args.out, scene_rate_hz=args.scene_rate, can=not args.no_can)
    except RunDirectoryError as exc:
        print(f"mcap_export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mcap_export: cannot write {exc.filename or args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        size = path.stat().st_size
        print(f"wrote {path} ({size / 1e6:.1f} MB) in {time.monotonic() - start:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
