"""The plan log: one executed throw in MCAP, its message schemas, the writer and the reader.

``plan.py`` writes a log with :func:`write_log`; ``replay.py`` (and any user) reads it back
with :func:`read_log`. A log holds one throw as the robot would execute it: the joint
trajectory at >= 500 Hz (``plan.py`` writes 1 kHz) with its exact derivatives and the torques,
the plan(s) (target, release, predicted landing, constraint margins, which model made it), the
link frames and a 3D scene for Foxglove, and the run's metadata. This module writes and reads;
it judges nothing (that is ``replay.py``).

Usage::

    import planlog
    log = planlog.read_log("plans/plan.mcap")     # log.t (L,), log.q (L, 7), log.plans, ...

The file (format 2; SPEC section 6; zstd chunks; written by foxglove-sdk's MCAP writer)
--------------------------------------------------------------------------------
- Log time = integer nanoseconds from the trajectory's t = 0. Every message's own time stamp
  equals its log time.
- ``/joint_states`` (``dmmp.JointTrajectoryPoint``, protobuf; the .proto is in
  :func:`joint_state_schema`): one message per trajectory sample, as a robot's joint-state
  stream is, with ``names`` (panda_joint1..7), ``position`` [rad], ``velocity`` [rad/s],
  ``acceleration`` [rad/s^2], ``jerk`` [rad/s^3] and ``effort`` [N m] (rigid-body inverse
  dynamics of ``robot.inverse_dynamics``, no friction), 7 float64 each. Foxglove's plot panel
  draws any of them over time (``/joint_states.position[0]``).
- ``/plan`` (``dmmp.PlanMessage``, JSON with a ``jsonschema``; logs written before the name
  changed say ``dmmp.Plan``, and read the same): one message per plan, at its stamp (0 for the first plan, the
  switch time for a replan); 3-vectors as ``{x, y, z}`` objects, the release time as
  ``{sec, nsec}`` on the log's timeline. The last plan is the one executed.
- ``/tf`` (``foxglove.FrameTransforms``, protobuf, built with foxglove-sdk's own message
  classes and schema) at 50 Hz: the pose of every frame of
  ``robot.FRAMES`` (link0..link7 = DH frames, flange, hand, tcp) and of the ball, each with
  parent ``world`` (= the robot base frame, z up), so any frame's pose is read directly.
  The ball sits at the TCP until the release and then follows the drag-free flight of the
  plan in effect down to the target height.
- ``/scene`` (``foxglove.SceneUpdate``, likewise) at every plan stamp: the target box (0.2 x 0.2 x 0.1 m,
  its top at the target height), the ball (a sphere locked to the ``ball`` frame), the
  predicted flight (a line strip from the release down to the target height, g = 9.81), and
  the arm: SPEC's collision capsules (a cylinder and two spheres each), locked to their link
  frames, so Foxglove's 3D panel shows the arm swinging with no URDF.
- Metadata records (the caller's, e.g. ``command``, ``run``, ``versions``; the writer adds
  ``versions`` when the caller gives none, and ``format``) and JSON attachments (e.g. the
  model config).
- Format 1 logs (every topic in JSON, written before format 2) are read the same.

Units rad, m, s, N m; world frame = robot base, z up, gravity -z.
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import math
import os
import platform
import threading
from dataclasses import dataclass

import numpy as np
import torch

import robot

LIBRARY = "dmmp-throw"
TOPIC_JOINTS = "/joint_states"
TOPIC_PLAN = "/plan"
TOPIC_TF = "/tf"
TOPIC_SCENE = "/scene"
SCHEMA_JOINTS = "dmmp.JointTrajectoryPoint"
SCHEMA_PLAN = "dmmp.PlanMessage"
OLD_SCHEMA_NAMES = {TOPIC_PLAN: ("dmmp.Plan",)}  # earlier names of a schema, still read
FORMAT = "2"  # 2: /joint_states, /tf and /scene in protobuf; 1 (still read): every topic in JSON
READ_ENCODINGS = {"/joint_states": ("protobuf", "json"), "/plan": ("json",)}  # message encodings read
SCHEMA_TF = "foxglove.FrameTransforms"
SCHEMA_SCENE = "foxglove.SceneUpdate"
TOPIC_SCHEMAS = {TOPIC_JOINTS: SCHEMA_JOINTS, TOPIC_PLAN: SCHEMA_PLAN, TOPIC_TF: SCHEMA_TF,
                 TOPIC_SCENE: SCHEMA_SCENE}
MIN_RATE = 500.0  # [Hz] slowest accepted trajectory sample rate
TF_RATE = 50.0  # [Hz] of /tf
WORLD = "world"  # parent frame of every /tf transform: the robot base frame
BALL_FRAME = "ball"
TARGET_BOX = (0.2, 0.2, 0.1)  # [m] size of the target box drawn in /scene; its top is at the target
BALL_RADIUS = 0.02  # [m] drawn and simulated
_NS = 1_000_000_000
_UNIFORM_TOL = 1e-3  # time steps may differ from their mean by this fraction (1 us at 1 kHz)


# --------------------------------------------------------------------------------------
# Messages and schemas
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
    """A plan log read back by :func:`read_log`."""

    t: np.ndarray  # (L,) [s] uniform, from 0
    q: np.ndarray  # (L, 7) [rad]
    dq: np.ndarray  # (L, 7) [rad/s]
    ddq: np.ndarray  # (L, 7) [rad/s^2]
    dddq: np.ndarray  # (L, 7) [rad/s^3]
    effort: np.ndarray  # (L, 7) [N m] as logged
    plans: list  # [PlanMessage], by stamp; the last one is executed
    metadata: dict  # name -> {str: str}
    attachments: dict  # name -> decoded JSON (application/json) or bytes
    path: str = ""


class LogError(ValueError):
    """A file that is not a readable plan log; the message names the file and the problem."""


def _time(sec: float) -> dict:
    ns = _to_ns(sec)
    return {"sec": ns // _NS, "nsec": ns % _NS}


def _to_ns(sec: float) -> int:
    return int(round(float(sec) * _NS))


def _ns_of(stamp: dict) -> int:
    sec, nsec = stamp["sec"], stamp["nsec"]
    if not (isinstance(sec, int) and isinstance(nsec, int) and 0 <= nsec < _NS):
        raise ValueError(f"bad time stamp {stamp!r}: sec and nsec must be integers, 0 <= nsec < 1e9")
    return sec * _NS + nsec


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _from_xyz(d: dict) -> tuple:
    return (float(d["x"]), float(d["y"]), float(d["z"]))


_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}


def _plan_schema() -> dict:
    """The JSON schema of ``/plan`` messages."""
    return {
        "title": SCHEMA_PLAN, "type": "object",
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


def _dumps(obj) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


# --------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------
def _check_trajectory(t, q, dq, ddq, dddq) -> tuple[np.ndarray, ...]:
    """Validated float64 copies of ``t: (L,)`` and the four ``(L, 7)`` arrays."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 3:
        raise ValueError(f"t must be a 1-D time grid of at least 3 samples [s], got shape {t.shape}")
    out = [t]
    for name, x in (("q", q), ("dq", dq), ("ddq", ddq), ("dddq", dddq)):
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (t.shape[0], robot.N_JOINTS):
            raise ValueError(f"{name} must have shape (L, 7) = ({t.shape[0]}, 7) like t, got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or infinite values")
        out.append(x)
    if not np.isfinite(t).all():
        raise ValueError("t contains NaN or infinite values")
    _check_uniform(t, "t")
    return tuple(out)


def _check_uniform(t: np.ndarray, what: str) -> float:
    """Raise ``ValueError`` unless ``t`` starts at 0, is uniform and at >= MIN_RATE; return its step."""
    if abs(t[0]) > 1e-9:
        raise ValueError(f"{what} must start at 0 s, starts at {t[0]:.9g} s")
    steps = np.diff(t)
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    if h <= 0 or np.abs(steps - h).max() > _UNIFORM_TOL * h:
        raise ValueError(f"{what} must be uniform and increasing: steps range from {steps.min():.9g} s "
                         f"to {steps.max():.9g} s")
    if 1.0 / h < MIN_RATE * (1 - 1e-9):
        raise ValueError(f"{what} is sampled at {1.0 / h:.6g} Hz; logs need at least {MIN_RATE:g} Hz "
                         "(plan.py writes 1 kHz)")
    return float(h)


def _vector(x, name: str) -> tuple:
    v = np.asarray(x, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z), got {x!r}")
    return tuple(float(c) for c in v)


def _finite(value, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return x


def _check_plans(plans, t_end: float) -> list[PlanMessage]:
    if not isinstance(plans, (list, tuple)) or len(plans) == 0:
        raise ValueError("plans must be a non-empty list of PlanMessage (the executed plan last)")
    out, last = [], -math.inf
    for k, pm in enumerate(plans):
        name = f"plans[{k}]"
        if not isinstance(pm, PlanMessage):
            raise ValueError(f"{name} must be a PlanMessage, got {type(pm).__name__}")
        for attr in ("stamp", "release_time", "predicted_error_m"):
            _finite(getattr(pm, attr), f"{name}.{attr}")
        if not -1e-9 <= pm.stamp <= t_end + 1e-9:
            raise ValueError(f"{name}.stamp = {pm.stamp} s lies outside the trajectory [0, {t_end:.6g}] s")
        if pm.stamp < last:
            raise ValueError(f"{name}.stamp = {pm.stamp} s comes before the previous plan's {last} s; "
                             "give the plans in time order")
        if not 0.0 <= pm.release_time <= t_end:
            raise ValueError(f"{name}.release_time = {pm.release_time} s lies outside the trajectory "
                             f"[0, {t_end:.6g}] s")
        margins = {}
        for key, value in dict(pm.constraint_margins).items():
            if not isinstance(key, str):
                raise ValueError(f"{name}.constraint_margins must map category names to numbers, "
                                 f"got key {key!r}")
            margins[key] = _finite(value, f"{name}.constraint_margins[{key!r}]")
        model = dict(pm.model)
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in model.items()):
            raise ValueError(f"{name}.model must map str to str, got {model!r}")
        window = None
        if pm.release_window_ms is not None:
            window = tuple(_finite(x, f"{name}.release_window_ms") for x in pm.release_window_ms)
            if len(window) != 2 or min(window) < 0:
                raise ValueError(f"{name}.release_window_ms = {pm.release_window_ms!r}; accepted: "
                                 "[early, late], both >= 0 [ms]")
        margin = None if pm.release_window_margin_m is None else _finite(
            pm.release_window_margin_m, f"{name}.release_window_margin_m")
        opens = None
        if pm.open_command_time is not None:
            opens = _finite(pm.open_command_time, f"{name}.open_command_time")
            if not 0.0 <= opens <= pm.release_time:
                raise ValueError(f"{name}.open_command_time = {opens} s; accepted: [0, release_time = "
                                 f"{pm.release_time}] s")
        out.append(PlanMessage(
            stamp=float(pm.stamp), target=_vector(pm.target, f"{name}.target"),
            release_time=float(pm.release_time),
            release_position=_vector(pm.release_position, f"{name}.release_position"),
            release_velocity=_vector(pm.release_velocity, f"{name}.release_velocity"),
            predicted_landing=_vector(pm.predicted_landing, f"{name}.predicted_landing"),
            predicted_error_m=float(pm.predicted_error_m), constraint_margins=margins, model=model,
            release_window_ms=window, release_window_margin_m=margin, open_command_time=opens))
        last = pm.stamp
    return out


def _check_metadata(metadata) -> dict[str, dict[str, str]]:
    """Caller metadata with scalar values turned into strings (MCAP metadata is str -> str)."""
    out = {}
    for name, record in (metadata or {}).items():
        if not isinstance(name, str) or not isinstance(record, dict):
            raise ValueError(f"metadata must map names to {{str: str}} records, got {name!r}: {record!r}")
        entry = {}
        for key, value in record.items():
            if not isinstance(key, str) or not isinstance(value, (str, int, float, bool)):
                raise ValueError(f"metadata[{name!r}] must map str to str (or a number), "
                                 f"got {key!r}: {value!r}")
            entry[key] = value if isinstance(value, str) else str(value)
        out[name] = entry
    return out


def package_versions() -> dict[str, str]:
    """Versions of Python and the packages a log depends on (no imports of them needed)."""
    out = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__}
    for name in ("mcap", "foxglove-sdk", "protobuf", "pybullet"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` as (x, y, z, w), w >= 0."""
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # Shepperd: from the largest of 4w^2, 4x^2, 4y^2, 4z^2, for a well-conditioned square root.
    cand = np.stack([1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], 1)
    k = cand.argmax(1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, k[:, None], 1)[:, 0], 1e-300))  # (N,)
    big = s * s / 4
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    options = np.stack([  # (4 cases, N, xyzw)
        np.stack([d21, d02, d10, big], 1),
        np.stack([big, s01, s02, d21], 1),
        np.stack([s01, big, s12, d02], 1),
        np.stack([s02, s12, big, d10], 1)])
    out = options[k, np.arange(m.shape[0])] / s[:, None]
    out *= np.where(out[:, 3:] >= 0, 1.0, -1.0)
    return out.reshape(*R.shape[:-2], 4)


def _flight_time(p0, v0, h: float, gravity: float = robot.PANDA.gravity) -> float | None:
    """Drag-free flight time [s] until the ball from ``p0, v0: (3,)`` comes down through z = h, or None."""
    vz, D = v0[2], v0[2] ** 2 + 2 * gravity * (p0[2] - h)
    if D < 0:
        return None
    t = (vz + math.sqrt(D)) / gravity
    return t if t > 0 else None


def _ball_point(p0, v0, s: float, gravity: float = robot.PANDA.gravity) -> np.ndarray:
    """Drag-free position (3,) [m] at ``s`` seconds after leaving ``p0`` with ``v0``."""
    return np.asarray(p0) + np.asarray(v0) * s - np.array([0.0, 0.0, 0.5 * gravity * s * s])


def _plan_at(plans: list[PlanMessage], ns: int) -> PlanMessage:
    """The plan in effect at log time ``ns``: the last one stamped at or before it."""
    current = plans[0]
    for pm in plans:
        if _to_ns(pm.stamp) <= ns:
            current = pm
    return current


def _ball_position(pm: PlanMessage, t: float, p_tcp: np.ndarray) -> np.ndarray:
    """Where /tf puts the ball at time t: at the TCP before release, then the plan's predicted flight."""
    if t < pm.release_time:
        return p_tcp
    s = t - pm.release_time
    t_f = _flight_time(pm.release_position, pm.release_velocity, pm.target[2])
    if t_f is not None:
        s = min(s, t_f)
    return _ball_point(pm.release_position, pm.release_velocity, s)


def _fg():
    """Foxglove's message classes (foxglove-sdk), imported when a log is written."""
    import foxglove.messages as fm

    return fm


def _stamp(ns: int):
    return _fg().Timestamp(sec=ns // _NS, nsec=ns % _NS)


def _pose(position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0)):
    fm = _fg()
    x, y, z = (float(c) for c in position)
    qx, qy, qz, qw = (float(c) for c in orientation)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


def _vec(v):
    return _fg().Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _color(r: float, g: float, b: float, a: float):
    return _fg().Color(r=r, g=g, b=b, a=a)


def _scene(pm: PlanMessage, stamp_ns: int):
    """``foxglove.SceneUpdate`` of one plan: target box, ball (locked to the ``ball`` frame),
    predicted flight and the arm's capsules (locked to their link frames)."""
    fm = _fg()

    def entity(eid: str, frame: str, locked: bool, **prims):
        return fm.SceneEntity(timestamp=_stamp(stamp_ns), frame_id=frame, id=eid,
                              lifetime=fm.Duration(sec=0, nsec=0), frame_locked=locked, **prims)

    x, y, z = pm.target
    box = fm.CubePrimitive(pose=_pose((x, y, z - 0.5 * TARGET_BOX[2])), size=_vec(TARGET_BOX),
                           color=_color(0.55, 0.35, 0.15, 0.8))
    d = 2 * BALL_RADIUS
    ball = fm.SpherePrimitive(pose=_pose(), size=_vec((d, d, d)), color=_color(1.0, 0.4, 0.0, 1.0))
    t_f = _flight_time(pm.release_position, pm.release_velocity, z)
    s = np.linspace(0.0, 1.0 if t_f is None else t_f, 60)
    points = [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
              for p in (_ball_point(pm.release_position, pm.release_velocity, si) for si in s)]
    blue = _color(0.1, 0.5, 1.0, 1.0)
    line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(), thickness=0.01,
                            scale_invariant=False, points=points, color=blue)
    landing = fm.SpherePrimitive(pose=_pose(pm.predicted_landing), size=_vec((0.03, 0.03, 0.03)), color=blue)
    arm = [entity(f"arm/{name}", frame, True, **prims) for name, frame, prims in _arm_capsules()]
    return fm.SceneUpdate(entities=[
        entity("target", WORLD, False, cubes=[box]),
        entity("ball", BALL_FRAME, True, spheres=[ball]),
        entity("flight", WORLD, False, lines=[line], spheres=[landing]),
        *arm,
    ])


ARM_COLOR = (0.85, 0.85, 0.9, 1.0)  # (r, g, b, a): the Panda's light grey


def _arm_capsules() -> list[tuple[str, str, dict]]:
    """SPEC's collision capsules as Foxglove primitives, each in its link's frame: a cylinder
    from A to B and a sphere at each end, radius r. ``(capsule name, frame, primitives)``.

    Frame-locked to the ``/tf`` frames of the same names, they draw the arm swinging in
    Foxglove's 3D panel with no URDF and no set-up.
    """
    fm = _fg()
    out = []
    for name, frame, r, a, b in robot.PANDA.capsules:
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        axis = b - a
        length = float(np.linalg.norm(axis))
        z = axis / length
        # the rotation taking the cylinder's z axis onto A -> B: about z x d by the angle between them
        cross, cos = np.cross([0.0, 0.0, 1.0], z), float(z[2])
        if np.linalg.norm(cross) < 1e-12:
            quat = (0.0, 0.0, 0.0, 1.0) if cos > 0 else (1.0, 0.0, 0.0, 0.0)
        else:
            half = 0.5 * math.acos(max(-1.0, min(1.0, cos)))
            u = cross / np.linalg.norm(cross) * math.sin(half)
            quat = (float(u[0]), float(u[1]), float(u[2]), math.cos(half))
        cylinder = fm.CylinderPrimitive(pose=_pose(0.5 * (a + b), quat), size=_vec((2 * r, 2 * r, length)),
                                        bottom_scale=1.0, top_scale=1.0, color=_color(*ARM_COLOR))
        ends = [fm.SpherePrimitive(pose=_pose(p), size=_vec((2 * r, 2 * r, 2 * r)), color=_color(*ARM_COLOR))
                for p in (a, b)]
        out.append((name, frame, {"cylinders": [cylinder], "spheres": ends}))
    return out


# --------------------------------------------------------------------------------------
# /joint_states in protobuf: the schema (a FileDescriptorSet) and a vectorised encoder
# --------------------------------------------------------------------------------------
JOINT_FIELDS = ("position", "velocity", "acceleration", "jerk", "effort")  # field numbers 3..7


def joint_state_schema() -> bytes:
    """The ``dmmp.JointTrajectoryPoint`` schema as MCAP stores a protobuf schema: a serialised
    ``google.protobuf.FileDescriptorSet`` holding the message and its dependency. In .proto::

        syntax = "proto3";
        package dmmp;
        import "google/protobuf/timestamp.proto";
        message JointTrajectoryPoint {
          google.protobuf.Timestamp timestamp = 1;  // = the message's log time
          repeated string names = 2;                // panda_joint1 .. panda_joint7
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


def _encode_joint_states(ns: np.ndarray, columns: tuple) -> list[bytes]:
    """Every ``/joint_states`` message, encoded at once: ``(L,)`` byte strings, in sample order.

    ``ns: (L,)`` [ns] time stamps; ``columns``: the five ``(L, 7)`` float64 arrays of
    ``JOINT_FIELDS``. The bytes are what protobuf's own serialiser writes for the same message
    (fields in number order, packed doubles, zero timestamp fields omitted; the tests compare
    the two), built with numpy a block at a time instead of one message object per sample.
    """
    L = ns.shape[0]
    sec, nsec = ns // _NS, ns % _NS
    # The timestamp field: 0x0A, its length, then 0x08 sec and 0x10 nsec, each only when non-zero.
    sv, sn = _varints(sec)
    nv, nn = _varints(nsec)
    sn, nn = np.where(sec > 0, sn + 1, 0), np.where(nsec > 0, nn + 1, 0)
    inner = sn + nn  # < 128: one length byte
    head = np.zeros((L, 24), dtype=np.uint8)
    head[:, 0], head[:, 1] = 0x0A, inner
    for tag, start, v, n in ((0x08, np.full(L, 2), sv, sn), (0x10, 2 + sn, nv, nn)):
        present = n > 0
        head[np.flatnonzero(present), start[present]] = tag
        for k in range(10):
            rows = np.flatnonzero(present & (k < n - 1))
            head[rows, start[rows] + 1 + k] = v[rows, k]
    head_len = 2 + inner
    # The body, the same length for every sample: the names, then five packed fields of 7 doubles.
    names = b"".join(b"\x12" + bytes([len(s)]) + s.encode() for s in robot.JOINT_NAMES)
    field = 2 + 8 * robot.N_JOINTS
    width = len(names) + len(JOINT_FIELDS) * field
    out = [b""] * L
    for hl in np.unique(head_len).tolist():  # a few distinct head lengths: one block each
        rows = np.flatnonzero(head_len == hl)
        block = np.empty((rows.shape[0], hl + width), dtype=np.uint8)
        block[:, :hl] = head[rows, :hl]
        o = hl
        block[:, o:o + len(names)] = np.frombuffer(names, dtype=np.uint8)
        o += len(names)
        for number, x in enumerate(columns, start=3):
            block[:, o], block[:, o + 1] = (number << 3) | 2, 8 * robot.N_JOINTS
            block[:, o + 2:o + field] = np.ascontiguousarray(x[rows], dtype="<f8").view(np.uint8)
            o += field
        data, size = block.tobytes(), hl + width
        for k, i in enumerate(rows.tolist()):
            out[i] = data[k * size:(k + 1) * size]
    return out


def write_log(path, t, q, dq, ddq, dddq, plans: list[PlanMessage],
              metadata: dict[str, dict[str, str]] | None = None,
              attachments: dict[str, dict] | None = None, effort=None) -> str:
    """Write a plan log (format in the module docstring) atomically; return ``path``.

    ``t: (L,) [s]`` uniform from 0 at >= 500 Hz; ``q, dq, ddq, dddq: (L, 7)`` [rad, rad/s,
    rad/s^2, rad/s^3], the exact derivatives; ``plans``: at least one, in time order, the
    executed one last. ``effort: (L, 7)`` [N m]: the torques of every sample, as
    ``robot.inverse_dynamics`` gives them in float64 (``planner.ExecutedThrow.effort`` is
    exactly that); computed here when not given. The frames come from
    ``robot.forward_kinematics``. ``metadata``: name -> {str: str} (numbers are turned into
    strings); ``versions`` is added when missing, and ``format`` (this writer's planlog format
    and library) always, in place of any caller record of that name (so a log read back writes
    again as it is). ``attachments``: name -> a JSON-serialisable dict, stored as
    ``application/json``. Raises ``ValueError`` naming the bad input.
    """
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    t, q, dq, ddq, dddq = _check_trajectory(t, q, dq, ddq, dddq)
    if effort is None:
        with torch.no_grad():
            effort = robot.inverse_dynamics(*(torch.tensor(x) for x in (q, dq, ddq))).numpy()
    effort = np.asarray(effort, dtype=np.float64)
    if effort.shape != q.shape or not np.isfinite(effort).all():
        raise ValueError(f"effort must be finite with shape (L, 7) = {q.shape} like q, got {effort.shape}")
    plans = _check_plans(plans, float(t[-1]))
    metadata = _check_metadata(metadata)
    metadata.setdefault("versions", package_versions())
    metadata["format"] = {"planlog": FORMAT, "library": LIBRARY}  # the writer's own: a read log re-writes
    blobs = {}
    for name, obj in dict(attachments or {}).items():
        try:
            blobs[name] = _dumps(obj)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"attachments[{name!r}] is not JSON-serialisable without NaN: {exc}") from None

    path = os.fspath(path)
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    # One writer thread, level-1 zstd: float64 samples barely compress further, and a log is
    # written beside the planner, not instead of it.
    options = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_level=1, compression_threads=0,
                               profile="")
    with _SINK_LOCK:  # the channels are shared: one log at a time per process
        channels = _sink()
        try:
            writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=channels["context"],
                                        writer_options=options)
            try:
                _write_messages(channels, writer, t, (q, dq, ddq, dddq, effort), plans, metadata, blobs)
            finally:
                writer.close()
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)  # never leave half a log behind
            raise
    return path


_SINK_LOCK = threading.Lock()


@functools.cache
def _sink() -> dict:
    """The process's Foxglove context and its four channels (topic -> channel, and "context"),
    made once and reused by every log: each ``open_mcap`` on the context records them afresh,
    while channels made per log would stay registered in foxglove-sdk for the process's life."""
    import foxglove

    fm = _fg()
    context = foxglove.Context()

    def channel(topic: str, encoding: str, schema):
        return foxglove.Channel(topic, message_encoding=encoding, context=context, schema=schema)

    return {
        "context": context,
        TOPIC_JOINTS: channel(TOPIC_JOINTS, "protobuf", foxglove.Schema(
            name=SCHEMA_JOINTS, encoding="protobuf", data=joint_state_schema())),
        TOPIC_PLAN: channel(TOPIC_PLAN, "json", foxglove.Schema(
            name=SCHEMA_PLAN, encoding="jsonschema", data=_dumps(_plan_schema()))),
        TOPIC_TF: channel(TOPIC_TF, "protobuf", fm.FrameTransforms.get_schema()),
        TOPIC_SCENE: channel(TOPIC_SCENE, "protobuf", fm.SceneUpdate.get_schema()),
    }


def _write_messages(channels: dict, writer, t: np.ndarray, columns: tuple, plans: list[PlanMessage],
                    metadata: dict, blobs: dict) -> None:
    """Every record of the log into ``writer`` (a ``foxglove.MCAPWriter`` on the channels' context)."""
    fm = _fg()
    for name, record in metadata.items():
        writer.write_metadata(name, record)
    for name, blob in blobs.items():
        writer.attach(log_time=0, create_time=0, name=name, media_type="application/json", data=blob)

    for pm in plans:
        n = _to_ns(pm.stamp)
        channels[TOPIC_PLAN].log(_dumps(_plan_json(pm, n)), log_time=n)
        channels[TOPIC_SCENE].log(_scene(pm, n).encode(), log_time=n)
    ns = np.rint(t * _NS).astype(np.int64)
    log = channels[TOPIC_JOINTS].base.log  # the SDK's own call, without its per-message type dispatch
    for data, n in zip(_encode_joint_states(ns, columns), ns.tolist()):
        log(data, n, None)
    # /tf at TF_RATE: the samples nearest to multiples of 1 / TF_RATE.
    q = columns[0]
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    tf_index = np.unique(np.round(np.arange(0.0, t[-1] + 1e-9, 1.0 / TF_RATE) / h).astype(int))
    tf_index = tf_index[tf_index < t.shape[0]]
    with torch.no_grad():
        kin = robot.forward_kinematics(torch.from_numpy(q[tf_index]))
    p_world_frame = kin.p_world_frame.numpy()  # (N, F, 3) [m]
    quat_world_frame = _quaternion(kin.R_world_frame.numpy())  # (N, F, 4) as (x, y, z, w)
    tcp = robot.FRAMES.index("tcp")
    Vector3, Quaternion, Transform = fm.Vector3, fm.Quaternion, fm.FrameTransform
    for k, i in enumerate(tf_index.tolist()):
        n = int(ns[i])
        stamp = _stamp(n)
        ball = _ball_position(_plan_at(plans, n), float(t[i]), p_world_frame[k, tcp])
        poses = [*zip(p_world_frame[k].tolist(), quat_world_frame[k].tolist()),
                 (ball.tolist(), [0.0, 0.0, 0.0, 1.0])]
        transforms = [Transform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=frame,
                                translation=Vector3(x=p[0], y=p[1], z=p[2]),
                                rotation=Quaternion(x=r[0], y=r[1], z=r[2], w=r[3]))
                      for frame, (p, r) in zip((*robot.FRAMES, BALL_FRAME), poses)]
        channels[TOPIC_TF].log(fm.FrameTransforms(transforms=transforms).encode(), log_time=n)


def _plan_json(pm: PlanMessage, n: int) -> dict:
    """The ``/plan`` message of ``pm`` stamped ``n`` [ns]."""
    msg = {
        "timestamp": {"sec": n // _NS, "nsec": n % _NS}, "target": _xyz(pm.target),
        "release_time": _time(pm.release_time), "release_position": _xyz(pm.release_position),
        "release_velocity": _xyz(pm.release_velocity), "predicted_landing": _xyz(pm.predicted_landing),
        "predicted_error_m": pm.predicted_error_m, "constraint_margins": pm.constraint_margins,
        "model": pm.model}
    if pm.release_window_ms is not None:
        msg["release_window_ms"] = list(pm.release_window_ms)
    if pm.release_window_margin_m is not None:
        msg["release_window_margin_m"] = pm.release_window_margin_m
    if pm.open_command_time is not None:
        msg["open_command_time"] = _time(pm.open_command_time)
    return msg


def warm_up() -> None:
    """Import what writing needs and write (then delete) a tiny log, so that a long-lived writer
    process's first real log costs what every later one does."""
    import tempfile

    t = np.arange(3) / 1000.0
    z = np.zeros((3, robot.N_JOINTS))
    pm = PlanMessage(stamp=0.0, target=(1.5, 0.0, 0.1), release_time=0.001,
                     release_position=(0.5, 0.0, 0.5), release_velocity=(2.0, 0.0, 2.0),
                     predicted_landing=(1.5, 0.0, 0.1), predicted_error_m=0.0,
                     constraint_margins={}, model={})
    with tempfile.TemporaryDirectory() as folder:
        write_log(os.path.join(folder, "warm-up.mcap"), t, z, z, z, z, [pm], metadata={"versions": {}})


# --------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------
def _read_errors() -> tuple:
    """Exception types that mean "this file cannot be decoded as a plan log"."""
    import struct

    from mcap.exceptions import McapError

    errors = [McapError, ValueError, KeyError, TypeError, IndexError, AttributeError, EOFError,
              struct.error, UnicodeDecodeError]
    try:
        import zstandard

        errors.append(zstandard.ZstdError)
    except ImportError:
        pass
    from google.protobuf.message import DecodeError

    errors.append(DecodeError)
    return tuple(errors)


def read_log(path) -> Log:
    """Read a plan log written by :func:`write_log`; raise :class:`LogError` for anything else.

    Returns arrays ``t: (L,)``, ``q, dq, ddq, dddq, effort: (L, 7)``, the plans in time order,
    metadata and attachments. Chunk CRCs are validated; message log times must equal the
    messages' own time stamps, and the joint samples must be uniform from t = 0 at >= 500 Hz.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise LogError(f"{path}: no such file")
    if os.path.isdir(path):
        raise LogError(f"{path}: is a directory, expected an .mcap plan log")
    if os.path.getsize(path) == 0:
        raise LogError(f"{path}: empty file, not an MCAP plan log")
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise LogError(f"{path}: cannot open ({exc.strerror})") from None
    with f:
        try:
            return _read(f, path)
        except LogError:
            raise
        except _read_errors() as exc:
            raise LogError(f"{path}: {_describe(exc)}") from None


def _describe(exc: Exception) -> str:
    """A user-facing reason for a decoding failure."""
    import struct

    from mcap.exceptions import EndOfFile, InvalidMagic, RecordLengthLimitExceeded

    detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if isinstance(exc, InvalidMagic):
        return "not an MCAP file (it does not start with the MCAP magic bytes)"
    if isinstance(exc, (EndOfFile, RecordLengthLimitExceeded, EOFError, struct.error)):
        return (f"truncated or corrupt MCAP file: it ends inside a record ({detail}); "
                "was the writer interrupted?")
    if type(exc).__name__ in ("CRCValidationError", "ZstdError"):
        return f"corrupt MCAP file: a data chunk fails its check ({detail})"
    if isinstance(exc, (json.JSONDecodeError, UnicodeDecodeError)):
        return f"a message is not valid JSON ({detail})"
    if type(exc).__name__ == "DecodeError":
        return f"a message does not decode with its protobuf schema ({detail})"
    if isinstance(exc, KeyError):
        return f"a message lacks the field {exc}; not a plan log of this format"
    return f"cannot be read as a plan log ({detail})"


def _decoder(schema, encoding: str):
    """``bytes -> dict`` for one channel: JSON, or protobuf through the schema stored in the file
    (protobuf's own parser, so the reader shares no code with the writer's encoder)."""
    if encoding == "json":
        return json.loads
    cls = _protobuf_class(schema.name, bytes(schema.data))

    def decode(data: bytes) -> dict:
        m = cls.FromString(data)
        out = {"timestamp": {"sec": int(m.timestamp.seconds), "nsec": int(m.timestamp.nanos)},
               "names": list(m.names)}
        for key in JOINT_FIELDS:
            out[key] = list(getattr(m, key))
        return out

    return decode


def _protobuf_class(name: str, data: bytes):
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


def _read(f, path: str) -> Log:
    from mcap.reader import make_reader

    reader = make_reader(f, validate_crcs=True)
    header = reader.get_header()
    summary = reader.get_summary()
    if summary is None:
        raise LogError(f"{path}: truncated or unfinished MCAP file (no summary section); was the writer "
                       "interrupted?")
    found = {}
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        found[channel.topic] = (schema.name if schema is not None else "", channel.message_encoding)
    for topic in (TOPIC_JOINTS, TOPIC_PLAN):
        names = (TOPIC_SCHEMAS[topic], *OLD_SCHEMA_NAMES.get(topic, ()))
        accepted = [(name, enc) for name in names for enc in READ_ENCODINGS[topic]]
        if found.get(topic) not in accepted:
            have = ", ".join(f"{k} ({v[0] or 'no schema'}, {v[1] or 'no encoding'})"
                             for k, v in sorted(found.items())) or "none"
            want = " or ".join(READ_ENCODINGS[topic])
            raise LogError(f"{path}: not a DMMP plan log: needs topic {topic} with schema "
                           f"{TOPIC_SCHEMAS[topic]} ({want}); the file has {have} (written by "
                           f"{header.library!r})")

    ns, rows = [], {k: [] for k in ("position", "velocity", "acceleration", "jerk", "effort")}
    plans = []
    decode = {}  # schema id -> the message decoder of its channel
    for schema, channel, message in reader.iter_messages(topics=[TOPIC_JOINTS, TOPIC_PLAN]):
        if channel.schema_id not in decode:
            decode[channel.schema_id] = _decoder(schema, channel.message_encoding)
        msg = decode[channel.schema_id](message.data)
        stamp = _ns_of(msg["timestamp"])
        if stamp != message.log_time:
            raise LogError(f"{path}: a {channel.topic} message is logged at {message.log_time} ns but "
                           f"stamped {stamp} ns; log times must equal the message time stamps")
        if channel.topic == TOPIC_JOINTS:
            if list(msg["names"]) != list(robot.JOINT_NAMES):
                raise LogError(f"{path}: joint names {msg['names']} at {stamp} ns; expected "
                               f"{', '.join(robot.JOINT_NAMES)}")
            ns.append(stamp)
            for key, out in rows.items():
                out.append(msg[key])
        else:
            plans.append(PlanMessage(
                stamp=stamp / _NS, target=_from_xyz(msg["target"]),
                release_time=_ns_of(msg["release_time"]) / _NS,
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
                open_command_time=(_ns_of(msg["open_command_time"]) / _NS
                                   if "open_command_time" in msg else None)))
    if len(ns) < 3:
        raise LogError(f"{path}: {len(ns)} samples on {TOPIC_JOINTS}; a plan log needs a trajectory")
    if not plans:
        raise LogError(f"{path}: no message on {TOPIC_PLAN}; a plan log needs at least one plan")
    expected = summary.statistics.channel_message_counts if summary.statistics else {}
    for cid, channel in summary.channels.items():
        if channel.topic in (TOPIC_JOINTS, TOPIC_PLAN) and cid in expected:
            got = len(ns) if channel.topic == TOPIC_JOINTS else len(plans)
            if got != expected[cid]:
                raise LogError(f"{path}: {got} messages on {channel.topic}, the summary counts "
                               f"{expected[cid]}")
    t = np.array(ns, dtype=np.float64) / _NS
    try:
        _check_uniform(t, TOPIC_JOINTS + " time stamps")
    except ValueError as exc:
        raise LogError(f"{path}: {exc}") from None
    for k, pm in enumerate(plans):
        if not 0.0 <= pm.release_time <= t[-1]:
            raise LogError(f"{path}: plan {k} releases at {pm.release_time} s, outside the logged "
                           f"trajectory [0, {t[-1]:.6g}] s")
    arrays = {}
    for key, values in rows.items():
        a = np.array(values, dtype=np.float64)
        if a.shape != (t.shape[0], robot.N_JOINTS) or not np.isfinite(a).all():
            raise LogError(f"{path}: {TOPIC_JOINTS} field {key!r} must hold 7 finite numbers per sample")
        arrays[key] = a
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    attachments = {}
    for a in reader.iter_attachments():
        attachments[a.name] = json.loads(a.data) if a.media_type == "application/json" else bytes(a.data)
    return Log(t=t, q=arrays["position"], dq=arrays["velocity"], ddq=arrays["acceleration"],
               dddq=arrays["jerk"], effort=arrays["effort"], plans=plans, metadata=metadata,
               attachments=attachments, path=path)
