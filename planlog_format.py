"""The plan log's format: its topics, message types and schemas, and the codec of its messages.

``planlog.py`` writes and reads the files with what is defined here; ``planlog_scene.py`` draws
the Foxglove topics. Nothing here touches a file or a robot model.

The file (format 2; SPEC section 6; zstd chunks; written by foxglove-sdk's MCAP writer)
--------------------------------------------------------------------------------
- Log time = integer nanoseconds from the trajectory's t = 0. Every message's own time stamp
  equals its log time.
- ``/joint_states`` (``dmmp.JointTrajectoryPoint``, protobuf; the .proto is in
  :func:`joint_state_schema`): one message per trajectory sample, as a robot's joint-state
  stream is, with ``names`` (the robot's joint names, as the ``robot`` metadata record lists
  them), ``position`` [rad], ``velocity`` [rad/s], ``acceleration`` [rad/s^2], ``jerk``
  [rad/s^3] and ``effort`` [N m] (rigid-body inverse dynamics of ``robot.inverse_dynamics``
  for the log's robot, no friction), one float64 per joint each. Foxglove's plot panel draws
  any of them over time (``/joint_states.position[0]``).
- ``/plan`` (``dmmp.PlanMessage``, JSON with a ``jsonschema``; logs written before the name
  changed say ``dmmp.Plan``, and read the same): one message per plan, at its stamp (0 for the
  first plan, the switch time for a replan); 3-vectors as ``{x, y, z}`` objects, the release
  time as ``{sec, nsec}`` on the log's timeline. The last plan is the one executed.
- ``/tf`` and ``/scene`` (Foxglove's own protobuf messages): the link frames, the ball and the
  3D scene, drawn by ``planlog_scene.py`` (its docstring says what they hold).
- Metadata records (the caller's, e.g. ``command``, ``run``, ``versions``; the writer adds
  ``versions`` when the caller gives none, and always its own ``format`` and ``robot``:
  ``{name, fingerprint, joint_names}``, the joint names as a JSON list) and JSON attachments
  (e.g. the model config).
- Logs without a ``robot`` record were written before robots were recorded: they are the
  Panda's (:data:`LEGACY_ROBOT`). Format 1 logs (every topic in JSON, written before format 2)
  are read the same.

Units rad, m, s, N m; world frame = robot base, z up, gravity -z. Shapes: L samples, J joints.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

LIBRARY = "dmmp-throw"
TOPIC_JOINTS = "/joint_states"
TOPIC_PLAN = "/plan"
TOPIC_TF = "/tf"
TOPIC_SCENE = "/scene"
SCHEMA_JOINTS = "dmmp.JointTrajectoryPoint"
SCHEMA_PLAN = "dmmp.PlanMessage"
SCHEMA_TF = "foxglove.FrameTransforms"
SCHEMA_SCENE = "foxglove.SceneUpdate"
OLD_SCHEMA_NAMES = {TOPIC_PLAN: ("dmmp.Plan",)}  # earlier names of a schema, still read
FORMAT = "2"  # 2: /joint_states, /tf and /scene in protobuf; 1 (still read): every topic in JSON
READ_ENCODINGS = {TOPIC_JOINTS: ("protobuf", "json"), TOPIC_PLAN: ("json",)}  # message encodings read
TOPIC_SCHEMAS = {TOPIC_JOINTS: SCHEMA_JOINTS, TOPIC_PLAN: SCHEMA_PLAN, TOPIC_TF: SCHEMA_TF,
                 TOPIC_SCENE: SCHEMA_SCENE}
ROBOT_RECORD = "robot"  # the metadata record naming the log's robot (the writer's own)
# A log without a robot record is from before robots were recorded, when every log was the
# Panda's: that is the compatibility rule, not a default.
LEGACY_ROBOT = "panda"
MIN_RATE = 500.0  # [Hz] slowest accepted trajectory sample rate
TF_RATE = 50.0  # [Hz] of /tf
WORLD = "world"  # parent frame of every /tf transform: the robot base frame
BALL_FRAME = "ball"
TARGET_BOX = (0.2, 0.2, 0.1)  # [m] size of the target box drawn in /scene; its top is at the target
BALL_RADIUS = 0.02  # [m] drawn and simulated
NS = 1_000_000_000  # nanoseconds per second
JOINT_FIELDS = ("position", "velocity", "acceleration", "jerk", "effort")  # field numbers 3..7


# --------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------
@dataclass
class PlanMessage:
    """One message on ``/plan``: what the planner decided, and what it predicts."""

    stamp: float  # [s] log time (0 for the first plan, the switch time for a replan)
    target: tuple  # (x, y, z) [m] box centre top, robot base frame (= PyBullet world)
    release_time: float  # [s] on the log's timeline
    release_position: tuple  # (3,) [m] TCP at release
    release_velocity: tuple  # (3,) [m/s] TCP linear velocity at release
    predicted_landing: tuple  # (3,) [m] where the ball comes down through z = target z
    predicted_error_m: float  # [m] distance from predicted_landing to the target in that plane
    constraint_margins: dict  # category -> worst normalised constraint value (<= 0 satisfied)
    model: dict  # str -> str: model name, checkpoint path and sha256, stage, ...
    # The release window: the ball lands within the tolerance minus release_window_margin_m for
    # every release in [release_time - early, release_time + late]. None in logs written before it.
    release_window_ms: tuple | None = None  # (early, late) [ms], both >= 0
    release_window_margin_m: float | None = None  # [m]
    open_command_time: float | None = None  # [s] log time to command the gripper open (release - lead)


@dataclass
class Log:
    """A plan log read back by ``planlog.read_log``."""

    t: np.ndarray  # (L,) [s] uniform, from 0
    q: np.ndarray  # (L, J) [rad]
    dq: np.ndarray  # (L, J) [rad/s]
    ddq: np.ndarray  # (L, J) [rad/s^2]
    dddq: np.ndarray  # (L, J) [rad/s^3]
    effort: np.ndarray  # (L, J) [N m] as logged
    plans: list  # [PlanMessage], by stamp; the last one is executed
    metadata: dict  # name -> {str: str}
    attachments: dict  # name -> decoded JSON (application/json) or bytes
    path: str = ""
    robot: str = LEGACY_ROBOT  # the robot the log was written for (robots.get(robot))
    robot_fingerprint: str = ""  # its description's fingerprint when written; "" in older logs
    joint_names: tuple = field(default=())  # (J,) as in /joint_states
    robot_note: str = ""  # how the robot was decided, when the log does not record it


class LogError(ValueError):
    """A file that is not a readable plan log; the message names the file and the problem."""


# --------------------------------------------------------------------------------------
# Time stamps and vectors in JSON
# --------------------------------------------------------------------------------------
def to_ns(sec: float) -> int:
    """Seconds -> integer nanoseconds (rounded)."""
    return int(round(float(sec) * NS))


def time_json(sec: float) -> dict:
    """``{sec, nsec}`` of a time [s]."""
    ns = to_ns(sec)
    return {"sec": ns // NS, "nsec": ns % NS}


def ns_of(stamp: dict) -> int:
    """Integer nanoseconds of a ``{sec, nsec}`` stamp; ``ValueError`` for a malformed one."""
    sec, nsec = stamp["sec"], stamp["nsec"]
    if not (isinstance(sec, int) and isinstance(nsec, int) and 0 <= nsec < NS):
        raise ValueError(f"bad time stamp {stamp!r}: sec and nsec must be integers, 0 <= nsec < 1e9")
    return sec * NS + nsec


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _from_xyz(d: dict) -> tuple:
    return (float(d["x"]), float(d["y"]), float(d["z"]))


def dumps(obj: object) -> bytes:
    """Compact JSON bytes; ``ValueError`` for NaN or infinity, which JSON cannot hold."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def finite(value: object, name: str) -> float:
    """``value`` as a finite float, else ``ValueError`` naming ``name``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return x


# --------------------------------------------------------------------------------------
# /plan: JSON with a JSON schema
# --------------------------------------------------------------------------------------
_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}


def plan_schema(title: str = SCHEMA_PLAN) -> dict:
    """The JSON schema of ``/plan`` messages."""
    return {
        "title": title, "type": "object",
        "description": "A throw plan; 3-vectors as {x, y, z} in the robot base frame [m, m/s].",
        "properties": {
            "timestamp": _TIME,
            "target": _VEC3,
            "release_time": dict(_TIME, description="on the log's timeline"),
            "release_position": _VEC3,
            "release_velocity": _VEC3,
            "predicted_landing": _VEC3,
            "predicted_error_m": {"type": "number"},
            "constraint_margins": {"type": "object", "additionalProperties": {"type": "number"},
                                   "description": "category -> worst normalised row (<= 0 satisfied)"},
            "model": {"type": "object", "additionalProperties": {"type": "string"}},
            "release_window_ms": {"type": "array", "items": {"type": "number", "minimum": 0},
                                  "minItems": 2, "maxItems": 2,
                                  "description": "[early, late] [ms]: every release in [release_time - "
                                                 "early, release_time + late] lands within the tolerance "
                                                 "minus release_window_margin_m"},
            "release_window_margin_m": {"type": "number"},
            "open_command_time": dict(_TIME, description="when to command the gripper open, on the log's "
                                                         "timeline (release_time - the gripper's lead)"),
        },
    }


def plan_json(pm: PlanMessage, n: int) -> dict:
    """The ``/plan`` message of ``pm`` stamped ``n`` [ns]."""
    msg = {
        "timestamp": {"sec": n // NS, "nsec": n % NS}, "target": _xyz(pm.target),
        "release_time": time_json(pm.release_time), "release_position": _xyz(pm.release_position),
        "release_velocity": _xyz(pm.release_velocity), "predicted_landing": _xyz(pm.predicted_landing),
        "predicted_error_m": pm.predicted_error_m, "constraint_margins": pm.constraint_margins,
        "model": pm.model}
    if pm.release_window_ms is not None:
        msg["release_window_ms"] = list(pm.release_window_ms)
    if pm.release_window_margin_m is not None:
        msg["release_window_margin_m"] = pm.release_window_margin_m
    if pm.open_command_time is not None:
        msg["open_command_time"] = time_json(pm.open_command_time)
    return msg


def plan_from_json(msg: dict, stamp: int) -> PlanMessage:
    """The :class:`PlanMessage` of a decoded ``/plan`` message stamped ``stamp`` [ns]."""
    return PlanMessage(
        stamp=stamp / NS, target=_from_xyz(msg["target"]),
        release_time=ns_of(msg["release_time"]) / NS,
        release_position=_from_xyz(msg["release_position"]),
        release_velocity=_from_xyz(msg["release_velocity"]),
        predicted_landing=_from_xyz(msg["predicted_landing"]),
        predicted_error_m=float(msg["predicted_error_m"]),
        constraint_margins={str(k): float(v) for k, v in msg["constraint_margins"].items()},
        model={str(k): str(v) for k, v in msg["model"].items()},
        release_window_ms=(tuple(float(x) for x in msg["release_window_ms"])
                           if "release_window_ms" in msg else None),
        release_window_margin_m=(float(msg["release_window_margin_m"])
                                 if "release_window_margin_m" in msg else None),
        open_command_time=(ns_of(msg["open_command_time"]) / NS if "open_command_time" in msg else None))


# --------------------------------------------------------------------------------------
# The robot record (metadata)
# --------------------------------------------------------------------------------------
def robot_record(name: str, fingerprint: str, joint_names: tuple) -> dict[str, str]:
    """The ``robot`` metadata record: ``{name, fingerprint, joint_names (a JSON list)}``."""
    return {"name": name, "fingerprint": fingerprint, "joint_names": json.dumps(list(joint_names))}


def parse_robot_record(record: dict) -> tuple[str, str, tuple]:
    """``(name, fingerprint, joint_names)`` of a ``robot`` record; ``ValueError`` saying what is wrong."""
    missing = [k for k in ("name", "fingerprint", "joint_names") if k not in record]
    if missing:
        raise ValueError(f"its {ROBOT_RECORD!r} metadata record lacks {', '.join(missing)}")
    try:
        names = json.loads(record["joint_names"])
    except json.JSONDecodeError:
        names = None
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise ValueError(f"its {ROBOT_RECORD!r} metadata record's joint_names must be a JSON list of "
                         f"strings, got {record['joint_names']!r}")
    return str(record["name"]), str(record["fingerprint"]), tuple(names)


# --------------------------------------------------------------------------------------
# /joint_states in protobuf: the schema (a FileDescriptorSet), a vectorised encoder, a decoder
# --------------------------------------------------------------------------------------
def joint_state_schema() -> bytes:
    """The ``dmmp.JointTrajectoryPoint`` schema as MCAP stores a protobuf schema: a serialised
    ``google.protobuf.FileDescriptorSet`` holding the message and its dependency. In .proto::

        syntax = "proto3";
        package dmmp;
        import "google/protobuf/timestamp.proto";
        message JointTrajectoryPoint {
          google.protobuf.Timestamp timestamp = 1;  // = the message's log time
          repeated string names = 2;                // the robot's joint names (e.g. panda_joint1..7)
          repeated double position = 3;             // [rad]
          repeated double velocity = 4;             // [rad/s]
          repeated double acceleration = 5;         // [rad/s^2]
          repeated double jerk = 6;                 // [rad/s^3]
          repeated double effort = 7;               // [N m] rigid-body inverse dynamics, no friction
        }
    """
    from google.protobuf import descriptor_pb2, timestamp_pb2

    files = descriptor_pb2.FileDescriptorSet()
    timestamp_pb2.DESCRIPTOR.CopyToProto(files.file.add())
    f = files.file.add(name="dmmp/JointTrajectoryPoint.proto", package="dmmp", syntax="proto3",
                       dependency=["google/protobuf/timestamp.proto"])
    msg = f.message_type.add(name="JointTrajectoryPoint")
    F = descriptor_pb2.FieldDescriptorProto
    msg.field.add(name="timestamp", number=1, label=F.LABEL_OPTIONAL, type=F.TYPE_MESSAGE,
                  type_name=".google.protobuf.Timestamp")
    msg.field.add(name="names", number=2, label=F.LABEL_REPEATED, type=F.TYPE_STRING)
    for number, name in enumerate(JOINT_FIELDS, start=3):
        msg.field.add(name=name, number=number, label=F.LABEL_REPEATED, type=F.TYPE_DOUBLE)
    return files.SerializeToString(deterministic=True)


def _varints(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Protobuf base-128 varints of ``x: (N,)`` non-negative integers: bytes ``(N, 10)`` uint8 and
    lengths ``(N,)``."""
    x = np.asarray(x, dtype=np.uint64)
    out = np.zeros((x.shape[0], 10), dtype=np.uint8)
    n = np.ones(x.shape[0], dtype=np.int64)
    for k in range(10):
        rest = x >> np.uint64(7 * (k + 1))
        more = rest != 0
        low = ((x >> np.uint64(7 * k)) & np.uint64(0x7F)).astype(np.uint8)
        out[:, k] = low | (more.astype(np.uint8) << 7)
        n += more
    return out, n


def _timestamp_fields(ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Field 1 of ``ns: (N,)`` [ns] as a ``google.protobuf.Timestamp``: 0x0A, its length, then 0x08
    seconds and 0x10 nanoseconds, each only when non-zero; bytes ``(N, 24)`` uint8 and lengths ``(N,)``."""
    N = ns.shape[0]
    sec, nsec = ns // NS, ns % NS
    sv, sn = _varints(sec)
    nv, nn = _varints(nsec)
    sn, nn = np.where(sec > 0, sn + 1, 0), np.where(nsec > 0, nn + 1, 0)
    inner = sn + nn  # < 128: one length byte
    head = np.zeros((N, 24), dtype=np.uint8)
    head[:, 0], head[:, 1] = 0x0A, inner
    for tag, start, v, n in ((0x08, np.full(N, 2), sv, sn), (0x10, 2 + sn, nv, nn)):
        present = n > 0
        head[np.flatnonzero(present), start[present]] = tag
        for k in range(10):
            rows = np.flatnonzero(present & (k < n - 1))
            head[rows, start[rows] + 1 + k] = v[rows, k]
    return head, 2 + inner


def _scatter_rows(out: list, rows: np.ndarray, block: np.ndarray) -> None:
    """``out[rows[j]] = bytes of block[j]`` for each row of ``block: (len(rows), width)`` uint8."""
    data, width = block.tobytes(), block.shape[1]
    for j, k in enumerate(rows.tolist()):
        out[k] = data[j * width:(j + 1) * width]


def encode_joint_states(ns: np.ndarray, columns: tuple, names: tuple) -> list[bytes]:
    """Every ``/joint_states`` message, encoded at once: ``(L,)`` byte strings, in sample order.

    ``ns: (L,)`` [ns] time stamps; ``columns``: the five ``(L, J)`` float64 arrays of
    ``JOINT_FIELDS``; ``names: (J,)`` the joint names, each under 128 bytes in UTF-8. The bytes
    are what protobuf's own serialiser writes for the same message (fields in number order,
    packed doubles, zero timestamp fields omitted; the tests compare the two), built with numpy
    a block at a time instead of one message object per sample.
    """
    L, J = ns.shape[0], len(names)
    head, head_len = _timestamp_fields(ns)
    # The body, the same length for every sample: the names, then five packed fields of J doubles.
    encoded = [s.encode() for s in names]
    if any(len(s) >= 128 for s in encoded) or 8 * J >= 128:
        raise ValueError("joint names must be under 128 bytes each, and at most 15 joints")
    names_bytes = b"".join(b"\x12" + bytes([len(s)]) + s for s in encoded)
    field_len = 2 + 8 * J
    width = len(names_bytes) + len(JOINT_FIELDS) * field_len
    out = [b""] * L
    for hl in np.unique(head_len).tolist():  # a few distinct head lengths: one block each
        rows = np.flatnonzero(head_len == hl)
        block = np.empty((rows.shape[0], hl + width), dtype=np.uint8)
        block[:, :hl] = head[rows, :hl]
        o = hl
        block[:, o:o + len(names_bytes)] = np.frombuffer(names_bytes, dtype=np.uint8)
        o += len(names_bytes)
        for number, x in enumerate(columns, start=3):
            block[:, o], block[:, o + 1] = (number << 3) | 2, 8 * J
            block[:, o + 2:o + field_len] = np.ascontiguousarray(x[rows], dtype="<f8").view(np.uint8)
            o += field_len
        _scatter_rows(out, rows, block)
    return out


def encode_frame_transforms(ns: np.ndarray, parent: str, children: tuple, p: np.ndarray,
                            quat: np.ndarray) -> list[bytes]:
    """Every ``/tf`` message, encoded at once: ``(N,)`` byte strings of ``foxglove.FrameTransforms``.

    ``ns: (N,)`` [ns] time stamps; ``children: (F,)`` the frames, each a transform from ``parent``;
    ``p: (N, F, 3)`` [m] their positions and ``quat: (N, F, 4)`` their rotations (x, y, z, w). The
    bytes are what foxglove-sdk's own encoder writes for the same messages (its ``FrameTransforms(
    ...).encode()``: fields in number order, a double or a timestamp field only when non-zero, the
    two sub-messages always; the tests compare the two), built a frame and a pattern of zeros at a
    time with numpy instead of five message objects per transform.
    """
    N, F = p.shape[0], len(children)
    if p.shape != (N, F, 3) or quat.shape != (N, F, 4):
        raise ValueError(f"p must be (N, F, 3) and quat (N, F, 4) with F = {F}, got {p.shape}, {quat.shape}")
    stamp, stamp_len = _timestamp_fields(ns)
    vals = np.ascontiguousarray(np.concatenate([p, quat], 2), dtype="<f8")  # (N, F, 7)
    raw = vals.view(np.uint8).reshape(N, F, 7, 8)
    pattern = ((vals != 0.0) * (1 << np.arange(7))).sum(2)  # (N, F): the doubles written (-0.0 omitted too)
    parent_field = b"\x12" + bytes([len(parent.encode())]) + parent.encode()
    heads = []  # each transform's parent and child fields
    for child in children:
        head = parent_field + b"\x1a" + bytes([len(child.encode())]) + child.encode()
        if len(head) > 1000:
            raise ValueError(f"frame names must be under 500 bytes, got {parent!r} and {child!r}")
        heads.append(np.frombuffer(head, dtype=np.uint8))
    out = [b""] * N
    # one block per distinct (timestamp length, pattern of every frame): every message in it has the
    # same layout, so each column is filled for all of them at once
    groups, which = np.unique(np.concatenate([stamp_len[:, None], pattern], 1), axis=0, return_inverse=True)
    for g, (hl, *patterns) in enumerate(groups.tolist()):
        rows = np.flatnonzero(which.reshape(-1) == g)
        layout = [[i for i in range(7) if bits >> i & 1] for bits in patterns]
        sizes = [hl + len(h) + 4 + 9 * len(on) for h, on in zip(heads, layout)]
        # field 1 of FrameTransforms (one transform): 0x0A and the transform's length, a varint
        prefixes = [bytes([0x0A, n]) if n < 128 else bytes([0x0A, n & 0x7F | 0x80, n >> 7]) for n in sizes]
        width = sum(len(x) + n for x, n in zip(prefixes, sizes))
        block = np.empty((rows.shape[0], width), dtype=np.uint8)
        o = 0
        for f, (h, on, prefix) in enumerate(zip(heads, layout, prefixes)):
            block[:, o:o + len(prefix)] = np.frombuffer(prefix, dtype=np.uint8)
            o += len(prefix)
            block[:, o:o + hl] = stamp[rows, :hl]
            o += hl
            block[:, o:o + len(h)] = h
            o += len(h)
            v3, q4 = [i for i in on if i < 3], [i for i in on if i >= 3]
            for tag, members, first in ((0x22, v3, 0), (0x2A, q4, 3)):
                block[:, o], block[:, o + 1] = tag, 9 * len(members)
                o += 2
                for i in members:  # tags 0x09, 0x11, 0x19, 0x21: fields 1-4, 64-bit
                    block[:, o] = ((i - first + 1) << 3) | 1
                    block[:, o + 1:o + 9] = raw[rows, f, i]
                    o += 9
        _scatter_rows(out, rows, block)
    return out


def protobuf_class(name: str, data: bytes) -> type:
    """The message class ``name`` from a serialised ``FileDescriptorSet`` (an MCAP protobuf schema)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    try:
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    except KeyError:
        raise ValueError(f"its protobuf schema does not define {name}") from None


def message_decoder(schema_name: str, schema_data: bytes, encoding: str) -> Callable[[bytes], dict]:
    """``bytes -> dict`` for one channel: JSON, or a ``/joint_states`` message through the schema
    stored in the file (protobuf's own parser, so the reader shares no code with the encoder)."""
    if encoding == "json":
        return json.loads
    cls = protobuf_class(schema_name, schema_data)

    def decode(data: bytes) -> dict:
        m = cls.FromString(data)
        out = {"timestamp": {"sec": int(m.timestamp.seconds), "nsec": int(m.timestamp.nanos)},
               "names": list(m.names)}
        for key in JOINT_FIELDS:
            out[key] = list(getattr(m, key))
        return out

    return decode
