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

The file (SPEC section 6; JSON messages with ``jsonschema`` schemas, zstd chunks)
--------------------------------------------------------------------------------
- Log time = integer nanoseconds from the trajectory's t = 0. Every message's own time stamp
  is ``{sec, nsec}`` and equals its log time.
- ``/joint_states`` (``dmmp.JointTrajectoryPoint``): one message per trajectory sample with
  ``names`` (panda_joint1..7), ``position`` [rad], ``velocity`` [rad/s], ``acceleration``
  [rad/s^2], ``jerk`` [rad/s^3] and ``effort`` [N m] (rigid-body inverse dynamics of
  ``robot.inverse_dynamics``, no friction), 7 numbers each.
- ``/plan`` (``dmmp.PlanMessage``; logs written before the name changed say ``dmmp.Plan``, and
  read the same): one message per plan, at its stamp (0 for the first plan, the
  switch time for a replan); 3-vectors as ``{x, y, z}`` objects, the release time as
  ``{sec, nsec}`` on the log's timeline. The last plan is the one executed.
- ``/tf`` (``foxglove.FrameTransforms``) at 50 Hz: the pose of every frame of
  ``robot.FRAMES`` (link0..link7 = DH frames, flange, hand, tcp) and of the ball, each with
  parent ``world`` (= the robot base frame, z up), so any frame's pose is read directly.
  The ball sits at the TCP until the release and then follows the drag-free flight of the
  plan in effect down to the target height.
- ``/scene`` (``foxglove.SceneUpdate``) at every plan stamp: the target box (0.2 x 0.2 x 0.1 m,
  its top at the target height), the ball (a sphere locked to the ``ball`` frame), the
  predicted flight (a line strip from the release down to the target height, g = 9.81), and
  the arm: SPEC's collision capsules (a cylinder and two spheres each), locked to their link
  frames, so Foxglove's 3D panel shows the arm swinging with no URDF.
- Metadata records (the caller's, e.g. ``command``, ``run``, ``versions``; the writer adds
  ``versions`` when the caller gives none) and JSON attachments (e.g. the model config).

Units rad, m, s, N m; world frame = robot base, z up, gravity -z.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import platform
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
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_JOINTS7 = {"type": "array", "items": {"type": "number"}, "minItems": 7, "maxItems": 7}


def _schemas() -> dict:
    """name -> JSON schema of every schema in the file (Foxglove's by their exact names)."""
    joints = {
        "title": SCHEMA_JOINTS, "type": "object",
        "description": "One sample of the planned joint trajectory and its exact time derivatives.",
        "properties": {
            "timestamp": _TIME,
            "names": {"type": "array", "items": {"type": "string"}},
            "position": dict(_JOINTS7, description="[rad]"),
            "velocity": dict(_JOINTS7, description="[rad/s]"),
            "acceleration": dict(_JOINTS7, description="[rad/s^2]"),
            "jerk": dict(_JOINTS7, description="[rad/s^3]"),
            "effort": dict(_JOINTS7, description="[N m] rigid-body inverse dynamics, no friction"),
        },
    }
    plan = {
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
    tf = {
        "title": SCHEMA_TF, "type": "object",
        "properties": {"transforms": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT}}}},
    }
    primitive = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
    cylinder = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR,
                                                 "bottom_scale": {"type": "number"},
                                                 "top_scale": {"type": "number"}}}
    line = {"type": "object", "properties": {
        "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
        "pose": _POSE, "thickness": {"type": "number"}, "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer"}}}}
    any_list = {"type": "array", "items": {"type": "object"}}
    scene = {
        "title": SCHEMA_SCENE, "type": "object",
        "properties": {
            "deletions": any_list,
            "entities": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _TIME, "frame_locked": {"type": "boolean"}, "metadata": any_list,
                "arrows": any_list, "cubes": {"type": "array", "items": primitive},
                "spheres": {"type": "array", "items": primitive},
                "cylinders": {"type": "array", "items": cylinder},
                "lines": {"type": "array", "items": line}, "triangles": any_list, "texts": any_list,
                "models": any_list}}},
        },
    }
    return {SCHEMA_JOINTS: joints, SCHEMA_PLAN: plan, SCHEMA_TF: tf, SCHEMA_SCENE: scene}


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
    for name in ("mcap", "pybullet"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` as (x, y, z, w), w >= 0."""
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # Shepperd: take the largest of 4w^2, 4x^2, 4y^2, 4z^2 for a well-conditioned square root.
    cand = np.stack([1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], 1)
    k = cand.argmax(1)
    out = np.empty((m.shape[0], 4))
    for i in range(m.shape[0]):
        a = m[i]
        s = 2.0 * math.sqrt(max(cand[i, k[i]], 1e-300))
        if k[i] == 0:
            x, y, z, w = a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1], s * s / 4
        elif k[i] == 1:
            x, y, z, w = s * s / 4, a[0, 1] + a[1, 0], a[0, 2] + a[2, 0], a[2, 1] - a[1, 2]
        elif k[i] == 2:
            x, y, z, w = a[0, 1] + a[1, 0], s * s / 4, a[1, 2] + a[2, 1], a[0, 2] - a[2, 0]
        else:
            x, y, z, w = a[0, 2] + a[2, 0], a[1, 2] + a[2, 1], s * s / 4, a[1, 0] - a[0, 1]
        qv = np.array([x, y, z, w]) / s
        out[i] = qv if qv[3] >= 0 else -qv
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


def _scene(pm: PlanMessage, stamp_ns: int) -> dict:
    """SceneUpdate of one plan: target box, ball (locked to the ``ball`` frame), predicted flight."""
    stamp = {"sec": stamp_ns // _NS, "nsec": stamp_ns % _NS}
    identity = {"position": _xyz((0, 0, 0)), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}

    def entity(eid: str, frame: str, locked: bool, **prims) -> dict:
        e = {"timestamp": stamp, "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
             "frame_locked": locked, "metadata": [], "arrows": [], "cubes": [], "spheres": [],
             "cylinders": [], "lines": [], "triangles": [], "texts": [], "models": []}
        e.update(prims)
        return e

    x, y, z = pm.target
    box = {"pose": {"position": _xyz((x, y, z - 0.5 * TARGET_BOX[2])),
                    "orientation": identity["orientation"]},
           "size": _xyz(TARGET_BOX), "color": {"r": 0.55, "g": 0.35, "b": 0.15, "a": 0.8}}
    d = 2 * BALL_RADIUS
    ball = {"pose": identity, "size": _xyz((d, d, d)), "color": {"r": 1.0, "g": 0.4, "b": 0.0, "a": 1.0}}
    t_f = _flight_time(pm.release_position, pm.release_velocity, z)
    s = np.linspace(0.0, 1.0 if t_f is None else t_f, 60)
    points = [_xyz(_ball_point(pm.release_position, pm.release_velocity, si)) for si in s]
    line = {"type": 0, "pose": identity, "thickness": 0.01, "scale_invariant": False, "points": points,
            "color": {"r": 0.1, "g": 0.5, "b": 1.0, "a": 1.0}, "colors": [], "indices": []}
    landing = {"pose": {"position": _xyz(pm.predicted_landing), "orientation": identity["orientation"]},
               "size": _xyz((0.03, 0.03, 0.03)), "color": {"r": 0.1, "g": 0.5, "b": 1.0, "a": 1.0}}
    arm = [entity(f"arm/{name}", frame, True, **prims) for name, frame, prims in _arm_capsules()]
    return {"deletions": [], "entities": [
        entity("target", WORLD, False, cubes=[box]),
        entity("ball", BALL_FRAME, True, spheres=[ball]),
        entity("flight", WORLD, False, lines=[line], spheres=[landing]),
        *arm,
    ]}


ARM_COLOR = {"r": 0.85, "g": 0.85, "b": 0.9, "a": 1.0}  # the Panda's light grey


def _arm_capsules() -> list[tuple[str, str, dict]]:
    """SPEC's collision capsules as Foxglove primitives, each in its link's frame: a cylinder
    from A to B and a sphere at each end, radius r. ``(capsule name, frame, primitives)``.

    Frame-locked to the ``/tf`` frames of the same names, they draw the arm swinging in
    Foxglove's 3D panel with no URDF and no set-up.
    """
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
        orientation = dict(zip("xyzw", quat))
        cylinder = {"pose": {"position": _xyz(0.5 * (a + b)), "orientation": orientation},
                    "size": _xyz((2 * r, 2 * r, length)), "bottom_scale": 1.0, "top_scale": 1.0,
                    "color": ARM_COLOR}
        ends = [{"pose": {"position": _xyz(p), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                 "size": _xyz((2 * r, 2 * r, 2 * r)), "color": ARM_COLOR} for p in (a, b)]
        out.append((name, frame, {"cylinders": [cylinder], "spheres": ends}))
    return out


def write_log(path, t, q, dq, ddq, dddq, plans: list[PlanMessage],
              metadata: dict[str, dict[str, str]] | None = None,
              attachments: dict[str, dict] | None = None) -> str:
    """Write a plan log (format in the module docstring) atomically; return ``path``.

    ``t: (L,) [s]`` uniform from 0 at >= 500 Hz; ``q, dq, ddq, dddq: (L, 7)`` [rad, rad/s,
    rad/s^2, rad/s^3], the exact derivatives; ``plans``: at least one, in time order, the
    executed one last. The effort is computed here (``robot.inverse_dynamics``, float64) and
    the frames with ``robot.forward_kinematics``. ``metadata``: name -> {str: str} (numbers
    are turned into strings); ``versions`` is added when missing. ``attachments``: name ->
    a JSON-serialisable dict, stored as ``application/json``. Raises ``ValueError`` naming
    the bad input.
    """
    from mcap.writer import CompressionType, Writer

    t, q, dq, ddq, dddq = _check_trajectory(t, q, dq, ddq, dddq)
    plans = _check_plans(plans, float(t[-1]))
    metadata = _check_metadata(metadata)
    metadata.setdefault("versions", package_versions())
    attachments = dict(attachments or {})
    blobs = {}
    for name, obj in attachments.items():
        try:
            blobs[name] = _dumps(obj)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"attachments[{name!r}] is not JSON-serialisable without NaN: {exc}") from None

    path = os.fspath(path)
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            try:
                writer.start(profile="", library=LIBRARY)
                channels = {}
                for topic, schema_name in TOPIC_SCHEMAS.items():
                    sid = writer.register_schema(schema_name, "jsonschema", _dumps(_schemas()[schema_name]))
                    channels[topic] = writer.register_channel(topic, "json", sid)
                for name, record in metadata.items():
                    writer.add_metadata(name, record)
                for name, blob in blobs.items():
                    writer.add_attachment(create_time=0, log_time=0, name=name, media_type="application/json",
                                          data=blob)
                for topic, ns, msg in _messages(t, q, dq, ddq, dddq, plans):
                    writer.add_message(channels[topic], log_time=ns, publish_time=ns, data=_dumps(msg))
            finally:
                writer.finish()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)  # never leave half a log behind
        raise
    return path


def _messages(t: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, dddq: np.ndarray,
              plans: list[PlanMessage]):
    """Every message of the log as ``(topic, log time [ns], JSON-able dict)``; inputs as :func:`write_log`."""
    as_t = {"dtype": torch.float64}
    with torch.no_grad():
        effort = robot.inverse_dynamics(torch.tensor(q, **as_t), torch.tensor(dq, **as_t),
                                        torch.tensor(ddq, **as_t)).numpy()  # (L, 7) [N m]
    ns = [_to_ns(x) for x in t]

    def stamp(n: int) -> dict:
        return {"sec": n // _NS, "nsec": n % _NS}

    for pm in plans:
        n = _to_ns(pm.stamp)
        msg = {
            "timestamp": stamp(n), "target": _xyz(pm.target), "release_time": _time(pm.release_time),
            "release_position": _xyz(pm.release_position), "release_velocity": _xyz(pm.release_velocity),
            "predicted_landing": _xyz(pm.predicted_landing), "predicted_error_m": pm.predicted_error_m,
            "constraint_margins": pm.constraint_margins, "model": pm.model}
        if pm.release_window_ms is not None:
            msg["release_window_ms"] = list(pm.release_window_ms)
        if pm.release_window_margin_m is not None:
            msg["release_window_margin_m"] = pm.release_window_margin_m
        if pm.open_command_time is not None:
            msg["open_command_time"] = _time(pm.open_command_time)
        yield TOPIC_PLAN, n, msg
        yield TOPIC_SCENE, n, _scene(pm, n)
    names = list(robot.JOINT_NAMES)
    for i in range(t.shape[0]):
        yield TOPIC_JOINTS, ns[i], {
            "timestamp": stamp(ns[i]), "names": names, "position": q[i].tolist(), "velocity": dq[i].tolist(),
            "acceleration": ddq[i].tolist(), "jerk": dddq[i].tolist(), "effort": effort[i].tolist()}
    # /tf at TF_RATE: the samples nearest to multiples of 1 / TF_RATE.
    h = (t[-1] - t[0]) / (t.shape[0] - 1)
    tf_index = np.unique(np.round(np.arange(0.0, t[-1] + 1e-9, 1.0 / TF_RATE) / h).astype(int))
    tf_index = tf_index[tf_index < t.shape[0]]
    with torch.no_grad():
        kin = robot.forward_kinematics(torch.tensor(q[tf_index], **as_t))
    p_world_frame = kin.p_world_frame.numpy()  # (N, F, 3) [m]
    quat_world_frame = _quaternion(kin.R_world_frame.numpy())  # (N, F, 4) as (x, y, z, w)
    tcp = robot.FRAMES.index("tcp")
    for n, i in enumerate(tf_index):
        transforms = [{"timestamp": stamp(ns[i]), "parent_frame_id": WORLD, "child_frame_id": frame,
                       "translation": _xyz(p_world_frame[n, k]),
                       "rotation": dict(zip("xyzw", quat_world_frame[n, k].tolist()))}
                      for k, frame in enumerate(robot.FRAMES)]
        ball = _ball_position(_plan_at(plans, ns[i]), float(t[i]), p_world_frame[n, tcp])
        transforms.append({"timestamp": stamp(ns[i]), "parent_frame_id": WORLD, "child_frame_id": BALL_FRAME,
                           "translation": _xyz(ball), "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
        yield TOPIC_TF, ns[i], {"transforms": transforms}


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
    if isinstance(exc, KeyError):
        return f"a message lacks the field {exc}; not a plan log of this format"
    return f"cannot be read as a plan log ({detail})"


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
        want = (TOPIC_SCHEMAS[topic], "json")
        names = (want[0], *OLD_SCHEMA_NAMES.get(topic, ()))
        if found.get(topic) not in [(name, "json") for name in names]:
            have = ", ".join(f"{k} ({v[0] or 'no schema'})" for k, v in sorted(found.items())) or "none"
            raise LogError(f"{path}: not a DMMP plan log: needs topic {topic} with schema {want[0]} (JSON); "
                           f"the file has {have} (written by {header.library!r})")

    ns, rows = [], {k: [] for k in ("position", "velocity", "acceleration", "jerk", "effort")}
    plans = []
    for _, channel, message in reader.iter_messages(topics=[TOPIC_JOINTS, TOPIC_PLAN]):
        msg = json.loads(message.data)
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
