"""The execution log: a plan log as the arm ran it, with what the robot measured at every cycle.

``execute.py`` writes one after running a plan log on an arm through libfranka; ``replay.py``
reads it back and judges the measured trajectory beside the planned one. The plan log itself is
never changed: its records (schemas, channels, messages, metadata, attachments) are copied one
by one into the new file, and these are added:

- ``/measured_joint_states`` (``dmmp.MeasuredJointState``, protobuf; the .proto is in
  :func:`measured_schema`): one message per control cycle the robot sent during the throw,
  stamped on the plan's timeline (the robot's own time since the throw's first cycle, so a lost
  cycle is a gap), with ``names`` (the robot's joint names), ``position`` q [rad], ``velocity``
  dq [rad/s] and ``effort`` tau_J [N m] as measured, ``desired_position`` q_d [rad] (the
  command the robot reports it follows) and ``commanded_position`` [rad] (what was sent back in
  that cycle). Foxglove plots them beside ``/joint_states``.
- ``/measured_gripper`` (JSON, ``dmmp.GripperState``): the gripper's measured ``width`` [m] as
  polled during the throw, on the same timeline.
- the metadata record ``execution`` ({str: str}): how the run went (``outcome`` = completed,
  reflex, stopped or failed; the libfranka error, the cycle and sample where it happened; the
  lost cycles; when the gripper was commanded and when its fingers parted; the approach).

Usage::

    import execlog
    ex = execlog.read_execution("runs/plan.exec.mcap")   # None for a plain plan log
    ex.t, ex.q, ex.dq, ex.fingers_parted()

Units rad, rad/s, N m, m, s; the timeline is the plan log's (t = 0 at its first sample).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

import planlog_format as fmt

TOPIC_MEASURED = "/measured_joint_states"
TOPIC_GRIPPER = "/measured_gripper"
SCHEMA_MEASURED = "dmmp.MeasuredJointState"
SCHEMA_GRIPPER = "dmmp.GripperState"
RECORD = "execution"  # the metadata record of the run
MEASURED_FIELDS = ("position", "velocity", "effort", "desired_position", "commanded_position")  # 3..7
PARTED_WIDTH = 0.5e-3  # [m] the fingers have parted once the width grew by this from its start


@dataclass
class Execution:
    """What the robot measured while it ran a throw (``N`` cycles, ``J`` joints, ``G`` gripper reads)."""

    t: np.ndarray  # (N,) [s] on the plan's timeline
    q: np.ndarray  # (N, J) [rad] measured
    dq: np.ndarray  # (N, J) [rad/s] measured
    tau_J: np.ndarray  # (N, J) [N m] measured link-side torques
    q_d: np.ndarray  # (N, J) [rad] the desired position the robot reports
    q_c: np.ndarray  # (N, J) [rad] the position sent back in that cycle
    joint_names: tuple  # (J,)
    gripper_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (G,) [s]
    gripper_width: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (G,) [m]
    info: dict = field(default_factory=dict)  # the ``execution`` metadata record, str -> str
    host_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) [s] host monotonic clock per cycle

    def parting_interval(self, threshold: float = PARTED_WIDTH) -> tuple[float, float] | None:
        """(lo, hi) [s]: the fingers parted after ``lo`` (the last read still closed, or the open command,
        whichever is later) and by ``hi`` (the first read whose width exceeds the first read's by
        ``threshold`` [m]); None when no gripper answered or the fingers never opened."""
        if self.gripper_width.shape[0] < 2:
            return None
        opened = np.flatnonzero(self.gripper_width > self.gripper_width[0] + threshold)
        if not opened.size:
            return None
        hi = float(self.gripper_t[opened[0]])
        lo = float(self.gripper_t[opened[0] - 1]) if opened[0] > 0 else hi
        if self.info.get("gripper_command_time"):
            lo = max(lo, min(float(self.info["gripper_command_time"]), hi))
        return lo, hi

    def fingers_parted(self, threshold: float = PARTED_WIDTH) -> float | None:
        """[s] when the fingers parted: the middle of :meth:`parting_interval` (None without one)."""
        interval = self.parting_interval(threshold)
        return None if interval is None else 0.5 * (interval[0] + interval[1])


def measured_schema() -> bytes:
    """The ``dmmp.MeasuredJointState`` schema, a serialised ``FileDescriptorSet``. In .proto::

    syntax = "proto3";
    package dmmp;
    import "google/protobuf/timestamp.proto";
    message MeasuredJointState {
      google.protobuf.Timestamp timestamp = 1;  // = the message's log time (plan timeline)
      repeated string names = 2;                // the robot's joint names
      repeated double position = 3;             // [rad] measured q
      repeated double velocity = 4;             // [rad/s] measured dq
      repeated double effort = 5;               // [N m] measured tau_J
      repeated double desired_position = 6;     // [rad] q_d as the robot reports it
      repeated double commanded_position = 7;   // [rad] sent back in this cycle
      double host_time = 8;                     // [s] the host's monotonic clock when it arrived
    }
    """
    from google.protobuf import descriptor_pb2, timestamp_pb2

    files = descriptor_pb2.FileDescriptorSet()
    timestamp_pb2.DESCRIPTOR.CopyToProto(files.file.add())
    f = files.file.add(
        name="dmmp/MeasuredJointState.proto",
        package="dmmp",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    msg = f.message_type.add(name="MeasuredJointState")
    F = descriptor_pb2.FieldDescriptorProto
    msg.field.add(
        name="timestamp",
        number=1,
        label=F.LABEL_OPTIONAL,
        type=F.TYPE_MESSAGE,
        type_name=".google.protobuf.Timestamp",
    )
    msg.field.add(name="names", number=2, label=F.LABEL_REPEATED, type=F.TYPE_STRING)
    for number, name in enumerate(MEASURED_FIELDS, start=3):
        msg.field.add(name=name, number=number, label=F.LABEL_REPEATED, type=F.TYPE_DOUBLE)
    msg.field.add(name="host_time", number=8, label=F.LABEL_OPTIONAL, type=F.TYPE_DOUBLE)
    return files.SerializeToString(deterministic=True)


def _gripper_schema() -> bytes:
    return fmt.dumps(
        {
            "title": SCHEMA_GRIPPER,
            "type": "object",
            "properties": {
                "timestamp": {
                    "type": "object",
                    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
                },
                "width": {"type": "number", "description": "measured finger width [m]"},
            },
        }
    )


def columns_at(t: np.ndarray, x: np.ndarray, at: np.ndarray | float) -> np.ndarray:
    """``x: (N, J)`` on ``t: (N,)`` linearly interpolated at ``at`` [s]: (J,) at one time, (M, J) at (M,)."""
    return np.stack([np.interp(at, t, x[:, j]) for j in range(x.shape[1])], axis=-1)


def _check(ex: Execution) -> None:
    n, j = ex.q.shape if ex.q.ndim == 2 else (-1, -1)
    if ex.t.ndim != 1 or ex.t.shape[0] != n or len(ex.joint_names) != j:
        raise ValueError(
            f"an Execution needs t: (N,) and (N, J) arrays with J joint names; got t {ex.t.shape}, "
            f"q {ex.q.shape}, {len(ex.joint_names)} names"
        )
    for name in ("dq", "tau_J", "q_d", "q_c"):
        if getattr(ex, name).shape != ex.q.shape:
            raise ValueError(
                f"Execution.{name} must have shape {ex.q.shape} like q, got {getattr(ex, name).shape}"
            )
    if n and (np.any(np.diff(ex.t) <= 0) or ex.t[0] < 0):
        raise ValueError("Execution.t must be increasing times >= 0 [s] on the plan's timeline")
    if ex.gripper_t.shape != ex.gripper_width.shape:
        raise ValueError("Execution.gripper_t and gripper_width must have the same shape")


def write_execution_log(plan_path: str | os.PathLike, out_path: str | os.PathLike, ex: Execution) -> str:
    """Copy the plan log at ``plan_path`` record by record into ``out_path`` (atomically) and add
    ``ex``'s topics and its ``execution`` record; return ``out_path``. The plan log is only read."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    _check(ex)
    plan_path, out_path = os.fspath(plan_path), os.fspath(out_path)
    if os.path.abspath(plan_path) == os.path.abspath(out_path):
        raise ValueError(f"the execution log must not overwrite its plan log {plan_path}")
    if os.path.dirname(out_path):
        os.makedirs(os.path.dirname(out_path), exist_ok=True)
    cls = fmt.protobuf_class(SCHEMA_MEASURED, measured_schema())
    tmp = out_path + ".tmp"
    try:
        with open(plan_path, "rb") as src, open(tmp, "wb") as dst:
            reader = make_reader(src, validate_crcs=True)
            header = reader.get_header()
            w = Writer(dst)
            w.start(profile=header.profile, library=header.library)
            schema_ids, channel_ids = {}, {}
            summary = reader.get_summary()
            for sid, s in summary.schemas.items():
                schema_ids[sid] = w.register_schema(s.name, s.encoding, bytes(s.data))
            for cid, c in summary.channels.items():
                channel_ids[cid] = w.register_channel(
                    c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata)
                )
            for _, channel, m in reader.iter_messages(log_time_order=True):
                w.add_message(channel_ids[channel.id], m.log_time, bytes(m.data), m.publish_time, m.sequence)
            for md in reader.iter_metadata():
                if md.name != RECORD:
                    w.add_metadata(md.name, dict(md.metadata))
            for a in reader.iter_attachments():
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, bytes(a.data))
            mid = w.register_channel(
                TOPIC_MEASURED, "protobuf", w.register_schema(SCHEMA_MEASURED, "protobuf", measured_schema())
            )
            ns = np.rint(ex.t * fmt.NS).astype(np.int64)
            for k in range(ex.t.shape[0]):
                msg = cls(
                    names=list(ex.joint_names),
                    position=ex.q[k].tolist(),
                    velocity=ex.dq[k].tolist(),
                    effort=ex.tau_J[k].tolist(),
                    desired_position=ex.q_d[k].tolist(),
                    commanded_position=ex.q_c[k].tolist(),
                    host_time=float(ex.host_t[k]) if ex.host_t.shape[0] == ex.t.shape[0] else 0.0,
                )
                msg.timestamp.seconds, msg.timestamp.nanos = int(ns[k] // fmt.NS), int(ns[k] % fmt.NS)
                w.add_message(mid, int(ns[k]), msg.SerializeToString(), int(ns[k]))
            gid = w.register_channel(
                TOPIC_GRIPPER, "json", w.register_schema(SCHEMA_GRIPPER, "jsonschema", _gripper_schema())
            )
            for tg, width in zip(ex.gripper_t.tolist(), ex.gripper_width.tolist()):
                n = int(round(max(tg, 0.0) * fmt.NS))
                w.add_message(gid, n, fmt.dumps({"timestamp": fmt.time_json(n / fmt.NS), "width": width}), n)
            w.add_metadata(RECORD, {str(k): str(v) for k, v in ex.info.items()})
            w.finish()
        os.replace(tmp, out_path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return out_path


def read_execution(path: str | os.PathLike) -> Execution | None:
    """The :class:`Execution` in the log at ``path``, or None when it is a plan log nobody ran.
    Raises ``planlog.LogError`` (a ``ValueError``) for a file whose measured topics are unreadable."""
    from mcap.reader import make_reader

    path = os.fspath(path)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()} if summary else set()
        if TOPIC_MEASURED not in topics:
            return None
        info = {}
        for md in reader.iter_metadata():
            if md.name == RECORD:
                info = dict(md.metadata)
        t, rows, names, gt, gw, ht = [], {k: [] for k in MEASURED_FIELDS}, (), [], [], []
        decoders = {}
        for schema, channel, m in reader.iter_messages(
            topics=[TOPIC_MEASURED, TOPIC_GRIPPER], log_time_order=True
        ):
            if channel.topic == TOPIC_GRIPPER:
                msg = json.loads(m.data)
                gt.append(m.log_time / fmt.NS)
                gw.append(float(msg["width"]))
                continue
            if schema.id not in decoders:
                decoders[schema.id] = fmt.protobuf_class(schema.name, bytes(schema.data))
            msg = decoders[schema.id].FromString(m.data)
            names = tuple(msg.names)
            t.append(m.log_time / fmt.NS)
            ht.append(msg.host_time)
            for k in MEASURED_FIELDS:
                rows[k].append(list(getattr(msg, k)))
    width = len(names) if t else 0
    arrays = {k: np.array(v, dtype=np.float64).reshape(len(t), width) for k, v in rows.items()}
    if any(a.shape[1] != len(names) for a in arrays.values()):
        raise fmt.LogError(f"{path}: {TOPIC_MEASURED} messages must hold one value per joint in every field")
    return Execution(
        t=np.array(t),
        q=arrays["position"],
        dq=arrays["velocity"],
        tau_J=arrays["effort"],
        q_d=arrays["desired_position"],
        q_c=arrays["commanded_position"],
        joint_names=names,
        gripper_t=np.array(gt),
        gripper_width=np.array(gw),
        info=info,
        host_t=np.array(ht),
    )
