"""The plan log: one executed throw in MCAP, written by :func:`write_log` and read by :func:`read_log`.

``plan.py`` (through ``logwriter.py``) writes a log; ``replay.py`` (and any user) reads it back.
A log holds one throw as the robot would execute it: the joint trajectory at >= 500 Hz
(``plan.py`` writes 1 kHz) with its analytic derivatives (``planner.ExecutedThrow``: within 5e-6
of each one's largest value where the check summed them in float32) and the torques, the
plan(s) (target, release, predicted landing, constraint margins, which model made it), the
robot it was planned for (name, description fingerprint, joint names), the link frames and a
3D scene for Foxglove, and the run's metadata. This module writes and reads; it judges nothing
(that is ``replay.py``).

Usage::

    import planlog, robots
    d = robots.PANDA
    planlog.write_log("plans/mine.mcap", t, q, dq, ddq, dddq, [plan], robot_name=d.name,
                      robot_fingerprint=d.fingerprint(), joint_names=d.joint_names)
    log = planlog.read_log("plans/mine.mcap")     # log.t (L,), log.q (L, 7), log.plans, log.robot

Where things are: the topics, message types (:class:`PlanMessage`, :class:`Log`,
:class:`LogError`), schemas and message codec are ``planlog_format.py`` (its docstring is the
file format, SPEC section 6); the Foxglove drawing (``/tf``, ``/scene``) is ``planlog_scene.py``.
Their public names are re-exported here. A log without a ``robot`` metadata record was written
before robots were recorded and reads as the Panda's (``Log.robot_note`` says so).

Units rad, m, s, N m; world frame = robot base, z up, gravity -z. Shapes: L samples, J joints.
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import math
import os
import platform
import threading

import numpy as np
import torch

import planlog_format as fmt
import planlog_scene
import robot
import robots
from planlog_format import (BALL_RADIUS, FORMAT, JOINT_FIELDS, LIBRARY, MIN_RATE, OLD_SCHEMA_NAMES,
                            SCHEMA_JOINTS, SCHEMA_PLAN, TOPIC_JOINTS, TOPIC_PLAN, TOPIC_SCENE, TOPIC_SCHEMAS,
                            TOPIC_TF, Log, LogError, PlanMessage, encode_joint_states, joint_state_schema,
                            plan_json)

__all__ = ["BALL_RADIUS", "FORMAT", "JOINT_FIELDS", "LIBRARY", "MIN_RATE", "OLD_SCHEMA_NAMES",
           "SCHEMA_JOINTS", "SCHEMA_PLAN", "TOPIC_JOINTS", "TOPIC_PLAN", "TOPIC_SCENE", "TOPIC_SCHEMAS",
           "TOPIC_TF", "Log", "LogError", "PlanMessage", "encode_joint_states", "joint_state_schema",
           "plan_json", "package_versions", "read_log", "warm_up", "write_log"]

_UNIFORM_TOL = 1e-3  # time steps may differ from their mean by this fraction (1 us at 1 kHz)


# --------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------
def _check_trajectory(t: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, dddq: np.ndarray,
                      dof: int) -> tuple[np.ndarray, ...]:
    """Validated float64 copies of ``t: (L,)`` and the four ``(L, dof)`` arrays."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 3:
        raise ValueError(f"t must be a 1-D time grid of at least 3 samples [s], got shape {t.shape}")
    out = [t]
    for name, x in (("q", q), ("dq", dq), ("ddq", ddq), ("dddq", dddq)):
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (t.shape[0], dof):
            raise ValueError(f"{name} must have shape (L, {dof}) = ({t.shape[0]}, {dof}) like t, "
                             f"got {x.shape}")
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


def _vector(x: object, name: str) -> tuple:
    v = np.asarray(x, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z), got {x!r}")
    return tuple(float(c) for c in v)


def _check_plans(plans: list, t_end: float) -> list[PlanMessage]:
    if not isinstance(plans, (list, tuple)) or len(plans) == 0:
        raise ValueError("plans must be a non-empty list of PlanMessage (the executed plan last)")
    finite = fmt.finite
    out, last = [], -math.inf
    for k, pm in enumerate(plans):
        name = f"plans[{k}]"
        if not isinstance(pm, PlanMessage):
            raise ValueError(f"{name} must be a PlanMessage, got {type(pm).__name__}")
        for attr in ("stamp", "release_time", "predicted_error_m"):
            finite(getattr(pm, attr), f"{name}.{attr}")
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
            margins[key] = finite(value, f"{name}.constraint_margins[{key!r}]")
        model = dict(pm.model)
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in model.items()):
            raise ValueError(f"{name}.model must map str to str, got {model!r}")
        window = None
        if pm.release_window_ms is not None:
            window = tuple(finite(x, f"{name}.release_window_ms") for x in pm.release_window_ms)
            if len(window) != 2 or min(window) < 0:
                raise ValueError(f"{name}.release_window_ms = {pm.release_window_ms!r}; accepted: "
                                 "[early, late], both >= 0 [ms]")
        margin = None if pm.release_window_margin_m is None else finite(
            pm.release_window_margin_m, f"{name}.release_window_margin_m")
        opens = None
        if pm.open_command_time is not None:
            opens = finite(pm.open_command_time, f"{name}.open_command_time")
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


def _check_metadata(metadata: dict | None) -> dict[str, dict[str, str]]:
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


def _check_robot(robot_name: object, robot_fingerprint: object,
                 joint_names: object) -> tuple[robot.RobotDescription, str, tuple]:
    """The description of ``robot_name``, the fingerprint and the joint names, checked."""
    if not isinstance(robot_name, str):
        raise ValueError(f"robot_name must be a robot's name (str), got {robot_name!r}")
    try:
        description = robots.get(robot_name)
    except ValueError as exc:
        raise ValueError(f"robot_name: {exc}") from None
    if not isinstance(robot_fingerprint, str) or not robot_fingerprint:
        raise ValueError(f"robot_fingerprint must be the description's fingerprint() (a non-empty str), "
                         f"got {robot_fingerprint!r}")
    names = tuple(joint_names) if isinstance(joint_names, (list, tuple)) else None
    if (names is None or len(names) != description.dof or len(set(names)) != len(names)
            or not all(isinstance(n, str) and n and len(n.encode()) < 128 for n in names)):
        raise ValueError(f"joint_names must be {description.dof} distinct names (str, under 128 bytes) "
                         f"for the {description.name}'s joints, e.g. {description.joint_names}; "
                         f"got {joint_names!r}")
    return description, robot_fingerprint, names


def package_versions() -> dict[str, str]:
    """Versions of Python and the packages a log depends on (no imports of them needed)."""
    out = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__}
    for name in ("mcap", "foxglove-sdk", "protobuf", "pybullet"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# --------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------
def write_log(path: str | os.PathLike, t: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
              dddq: np.ndarray, plans: list[PlanMessage], metadata: dict[str, dict[str, str]] | None = None,
              attachments: dict[str, dict] | None = None, effort: np.ndarray | None = None, *,
              robot_name: str, robot_fingerprint: str, joint_names: tuple) -> str:
    """Write a plan log (format in ``planlog_format``) atomically; return ``path``.

    ``t: (L,) [s]`` uniform from 0 at >= 500 Hz; ``q, dq, ddq, dddq: (L, J)`` [rad, rad/s,
    rad/s^2, rad/s^3], the analytic derivatives, J the robot's joints; ``plans``: at least one, in
    time order, the executed one last. The robot (required): ``robot_name`` (``robots.get``
    knows it), ``robot_fingerprint`` (its description's ``fingerprint()`` as planned) and
    ``joint_names: (J,)``, the names of the ``/joint_states`` messages; all three go to the
    ``robot`` metadata record. ``effort: (L, J)`` [N m]: the torques of every sample, as
    ``robot.inverse_dynamics`` gives them in float64 (``planner.ExecutedThrow.effort`` is
    exactly that); computed here for that robot's model when not given. The frames come from
    ``robot.forward_kinematics`` of the same model. ``metadata``: name -> {str: str} (numbers
    are turned into strings); ``versions`` is added when missing, and ``format`` and ``robot``
    (the writer's own) always, in place of any caller record of those names (so a log read back
    writes again as it is). ``attachments``: name -> a JSON-serialisable dict, stored as
    ``application/json``. Raises ``ValueError`` naming the bad input.
    """
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    description, fingerprint, names = _check_robot(robot_name, robot_fingerprint, joint_names)
    model = description.model
    t, q, dq, ddq, dddq = _check_trajectory(t, q, dq, ddq, dddq, description.dof)
    if effort is None:
        with torch.no_grad():
            effort = robot.inverse_dynamics(*(torch.tensor(x) for x in (q, dq, ddq)), model).numpy()
    effort = np.asarray(effort, dtype=np.float64)
    if effort.shape != q.shape or not np.isfinite(effort).all():
        raise ValueError(f"effort must be finite with shape (L, J) = {q.shape} like q, got {effort.shape}")
    plans = _check_plans(plans, float(t[-1]))
    metadata = _check_metadata(metadata)
    metadata.setdefault("versions", package_versions())
    metadata["format"] = {"planlog": FORMAT, "library": LIBRARY}  # the writer's own: a read log re-writes
    metadata[fmt.ROBOT_RECORD] = fmt.robot_record(description.name, fingerprint, names)
    blobs = {}
    for name, obj in dict(attachments or {}).items():
        try:
            blobs[name] = fmt.dumps(obj)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"attachments[{name!r}] is not JSON-serialisable without NaN: {exc}") from None

    path = os.fspath(path)
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    # One writer thread, LZ4: a log is written beside the planner, not instead of it. On a 5 s
    # throw, 26 ms of the writer's CPU and 1.74 MB against 31 ms and 1.51 MB with level-1 zstd
    # (float64 samples barely compress), so that the writer keeps up with answers back to back.
    options = MCAPWriteOptions(compression=MCAPCompression.Lz4, compression_threads=0,
                               profile="")
    with _SINK_LOCK:  # the channels are shared: one log at a time per process
        channels = _sink()
        try:
            writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=channels["context"],
                                        writer_options=options)
            try:
                _write_messages(channels, writer, t, (q, dq, ddq, dddq, effort), names, plans, metadata,
                                blobs, model)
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

    context = foxglove.Context()

    def channel(topic: str, encoding: str, schema: object) -> object:
        return foxglove.Channel(topic, message_encoding=encoding, context=context, schema=schema)

    drawn = planlog_scene.schemas()
    return {
        "context": context,
        TOPIC_JOINTS: channel(TOPIC_JOINTS, "protobuf", foxglove.Schema(
            name=fmt.SCHEMA_JOINTS, encoding="protobuf", data=joint_state_schema())),
        TOPIC_PLAN: channel(TOPIC_PLAN, "json", foxglove.Schema(
            name=fmt.SCHEMA_PLAN, encoding="jsonschema", data=fmt.dumps(fmt.plan_schema(fmt.SCHEMA_PLAN)))),
        TOPIC_TF: channel(TOPIC_TF, "protobuf", drawn[TOPIC_TF]),
        TOPIC_SCENE: channel(TOPIC_SCENE, "protobuf", drawn[TOPIC_SCENE]),
    }


def _write_messages(channels: dict, writer: object, t: np.ndarray, columns: tuple, names: tuple,
                    plans: list[PlanMessage], metadata: dict, blobs: dict, model: robot.ArmModel) -> None:
    """Every record of the log into ``writer`` (a ``foxglove.MCAPWriter`` on the channels' context)."""
    for name, record in metadata.items():
        writer.write_metadata(name, record)
    for name, blob in blobs.items():
        writer.attach(log_time=0, create_time=0, name=name, media_type="application/json", data=blob)

    for pm in plans:
        n = fmt.to_ns(pm.stamp)
        channels[TOPIC_PLAN].log(fmt.dumps(plan_json(pm, n)), log_time=n)
        channels[TOPIC_SCENE].log(planlog_scene.scene_message(pm, n, model), log_time=n)
    ns = np.rint(t * fmt.NS).astype(np.int64)
    log = channels[TOPIC_JOINTS].base.log  # the SDK's own call, without its per-message type dispatch
    for data, n in zip(encode_joint_states(ns, columns, names), ns.tolist()):
        log(data, n, None)
    for n, data in planlog_scene.frame_transforms(t, columns[0], plans, model):
        channels[TOPIC_TF].log(data, log_time=n)


def warm_up(description: robot.RobotDescription | None = None) -> None:
    """Import what writing needs and write (then delete) a tiny log, so that a long-lived writer
    process's first real log costs what every later one does. ``description``: the robot whose
    logs will be written; None warms up for every robot of ``robots.DESCRIPTIONS``."""
    import tempfile

    t = np.arange(3) / 1000.0
    pm = PlanMessage(stamp=0.0, target=(1.5, 0.0, 0.1), release_time=0.001,
                     release_position=(0.5, 0.0, 0.5), release_velocity=(2.0, 0.0, 2.0),
                     predicted_landing=(1.5, 0.0, 0.1), predicted_error_m=0.0,
                     constraint_margins={}, model={})
    chosen = list(robots.DESCRIPTIONS.values()) if description is None else [description]
    with tempfile.TemporaryDirectory() as folder:
        for d in chosen:
            z = np.tile(np.asarray(d.ready, dtype=np.float64), (3, 1))
            zero = np.zeros_like(z)
            write_log(os.path.join(folder, f"warm-up-{d.name}.mcap"), t, z, zero, zero, zero, [pm],
                      metadata={"versions": {}}, robot_name=d.name, robot_fingerprint=d.fingerprint(),
                      joint_names=d.joint_names)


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


def read_log(path: str | os.PathLike) -> Log:
    """Read a plan log written by :func:`write_log`; raise :class:`LogError` for anything else.

    Returns arrays ``t: (L,)``, ``q, dq, ddq, dddq, effort: (L, J)``, the plans in time order,
    metadata, attachments and the robot (``Log.robot``, ``robot_fingerprint``, ``joint_names``;
    a log without a ``robot`` record is the Panda's, and ``robot_note`` says why). Chunk CRCs are
    validated; message log times must equal the messages' own time stamps, the joint names those
    of the robot record, and the joint samples must be uniform from t = 0 at >= 500 Hz.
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
        except RuntimeError as exc:  # the lz4 binding's decompression errors are plain RuntimeErrors
            if not str(exc).startswith("LZ4F_"):
                raise
            raise LogError(f"{path}: corrupt MCAP file: a data chunk fails its check "
                           f"(RuntimeError: {exc})") from None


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


def _robot_of(metadata: dict, path: str) -> tuple[str, str, tuple, str]:
    """``(robot, fingerprint, joint names, note)`` from the log's metadata."""
    record = metadata.get(fmt.ROBOT_RECORD)
    if record is None:
        legacy = robots.get(fmt.LEGACY_ROBOT)
        note = (f"the log records no robot: it was written before robots were recorded, when every log "
                f"was the {legacy.name}'s, and is read as the {legacy.name}'s")
        return legacy.name, "", tuple(legacy.joint_names), note
    try:
        name, fingerprint, names = fmt.parse_robot_record(record)
    except ValueError as exc:
        raise LogError(f"{path}: {exc}") from None
    return name, fingerprint, names, ""


def _read(f: object, path: str) -> Log:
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
        accepted = [(name, enc) for name in names for enc in fmt.READ_ENCODINGS[topic]]
        if found.get(topic) not in accepted:
            have = ", ".join(f"{k} ({v[0] or 'no schema'}, {v[1] or 'no encoding'})"
                             for k, v in sorted(found.items())) or "none"
            want = " or ".join(fmt.READ_ENCODINGS[topic])
            raise LogError(f"{path}: not a DMMP plan log: needs topic {topic} with schema "
                           f"{TOPIC_SCHEMAS[topic]} ({want}); the file has {have} (written by "
                           f"{header.library!r})")
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    robot_name, fingerprint, joint_names, note = _robot_of(metadata, path)

    ns, rows = [], {k: [] for k in JOINT_FIELDS}
    plans = []
    decode = {}  # schema id -> the message decoder of its channel
    for schema, channel, message in reader.iter_messages(topics=[TOPIC_JOINTS, TOPIC_PLAN]):
        if channel.schema_id not in decode:
            decode[channel.schema_id] = fmt.message_decoder(schema.name, bytes(schema.data),
                                                            channel.message_encoding)
        msg = decode[channel.schema_id](message.data)
        stamp = fmt.ns_of(msg["timestamp"])
        if stamp != message.log_time:
            raise LogError(f"{path}: a {channel.topic} message is logged at {message.log_time} ns but "
                           f"stamped {stamp} ns; log times must equal the message time stamps")
        if channel.topic == TOPIC_JOINTS:
            if tuple(msg["names"]) != joint_names:
                raise LogError(f"{path}: joint names {msg['names']} at {stamp} ns; expected the "
                               f"{robot_name}'s {', '.join(joint_names)}")
            ns.append(stamp)
            for key, out in rows.items():
                out.append(msg[key])
        else:
            plans.append(fmt.plan_from_json(msg, stamp))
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
    t = np.array(ns, dtype=np.float64) / fmt.NS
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
        if a.shape != (t.shape[0], len(joint_names)) or not np.isfinite(a).all():
            raise LogError(f"{path}: {TOPIC_JOINTS} field {key!r} must hold {len(joint_names)} finite "
                           "numbers per sample")
        arrays[key] = a
    attachments = {}
    for a in reader.iter_attachments():
        attachments[a.name] = (json.loads(a.data) if a.media_type == "application/json"
                               else bytes(a.data))
    return Log(t=t, q=arrays["position"], dq=arrays["velocity"], ddq=arrays["acceleration"],
               dddq=arrays["jerk"], effort=arrays["effort"], plans=plans, metadata=metadata,
               attachments=attachments, path=path, robot=robot_name, robot_fingerprint=fingerprint,
               joint_names=joint_names, robot_note=note)
